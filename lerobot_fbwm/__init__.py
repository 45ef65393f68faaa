"""lerobot_fbwm: a LeRobot plugin that guides a diffusion policy with a feedback world model.

Importing this package registers, with LeRobot's registries:
- the policy type ``fbwm`` (``--policy.type=fbwm``),
- the simulated envs ``r1lite_sim`` and ``fetch_ood`` (``--env.type=...``),
- the robot ``r1lite_follower`` and the teleoperators ``r1lite_scripted`` / ``r1lite_passthrough``,
- the processor step ``fbwm_clamp_normalized_inputs`` that saved fbwm pipelines name.
"""

import importlib.util

# Registration needs LeRobot, and LeRobot needs torch. Without them (re-rendering a bench report from
# results.json, which reads plain JSON) there is nothing to register, and the policy names raise on use.
if importlib.util.find_spec("torch") is not None and importlib.util.find_spec("lerobot") is not None:
    # Registration side effects, one import per role (no mujoco, zmq or bench import).
    from lerobot_fbwm.policy import processor_fbwm  # noqa: F401
    from lerobot_fbwm.policy.configuration_fbwm import FeedbackGuidedDiffusionConfig
    from lerobot_fbwm.robot import teleoperators  # noqa: F401
    from lerobot_fbwm.sim import envs  # noqa: F401

__all__ = ["FeedbackGuidedDiffusionConfig", "FeedbackGuidedDiffusionPolicy"]
__version__ = "0.1.0"


def __getattr__(name: str):
    # The policy class pulls in torch/diffusers; load it on first use only.
    if name == "FeedbackGuidedDiffusionPolicy":
        from lerobot_fbwm.policy.modeling_fbwm import FeedbackGuidedDiffusionPolicy

        return FeedbackGuidedDiffusionPolicy
    if name == "FeedbackGuidedDiffusionConfig":  # only without LeRobot: this import raises and says so
        from lerobot_fbwm.policy.configuration_fbwm import FeedbackGuidedDiffusionConfig

        return FeedbackGuidedDiffusionConfig
    raise AttributeError(name)
