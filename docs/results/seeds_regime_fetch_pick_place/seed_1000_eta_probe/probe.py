"""Throwaway probe (run: MUJOCO_GL=egl python probe.py 0.01; then 0.03): seed 1000's Fetch-regime checkpoint, Ours at the committed run's eta (0.01) vs the re-tuned 0.03."""

import json
import sys
from pathlib import Path

from lerobot_fbwm.bench.pipeline import make_env_config
from lerobot_fbwm.bench.presets import OOD_JOINT_NOISE_STD, TEST_SEED
from lerobot_fbwm.sim.rollouts import PolicyEvaluator

ckpt = Path("/work/runs/seeds_regime_fetch/seed_1000/train/fbwm/checkpoints/last/pretrained_model")
seeds = list(range(TEST_SEED, TEST_SEED + 100))
envs = {
    "id": make_env_config("fetch_pick_place", 0.0),
    "ood": make_env_config("fetch_pick_place", OOD_JOINT_NOISE_STD),
}
g = {
    "guidance_form": "step",
    "guidance_step": float(sys.argv[1]),
    "guidance_steps": 3,
    "feedback_gain": 0.5,
    "action_aware_beta": 0.5,
    "guidance": "feedback",
}
out = {}
for s in ("id", "ood"):
    ev = PolicyEvaluator(ckpt, {s: envs[s]}, 50)
    try:
        r = ev.evaluate(s, seeds, g)
    finally:
        ev.close()
    out[s] = [bool(x) for x in r.successes]
    print(s, sum(out[s]), flush=True)
with open(f"/work/runs/probe_eta/eta_{sys.argv[1]}.json", "w") as f:
    json.dump({"guidance": g, "successes": out}, f)
