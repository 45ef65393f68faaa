"""The plugin's command-line tools, each a LeRobot-style draccus CLI installed as a console script:

- ``lerobot-fbwm-collect`` (``collect.py``): scripted-expert demos, or perturbed-execution episodes for
  the world model, in the simulated tasks, written as a LeRobot dataset;
- ``lerobot-fbwm-calibrate`` (``calibrate.py``): rebuild a checkpoint's expert memory, controllability
  weights, calibrated gain and OOD-gate distances from demos (or from its own rollouts in a simulator);
- ``lerobot-fbwm-check-guidance`` (``check_guidance.py``): judge from recorded rollouts, without a
  simulator, whether feedback guidance is worth trying;
- ``lerobot-fbwm-online-wm`` (``online_wm.py``): rounds of guided rollouts, each followed by a
  frozen-policy fine-tune of the world model on them.

Training, evaluation and deployment are LeRobot's own ``lerobot-train``, ``lerobot-eval`` and
``lerobot-rollout``; the benchmark is ``lerobot-fbwm-bench`` (``lerobot_fbwm.bench``).
"""
