"""Throughput of ``lerobot-fbwm-collect`` (expert rollouts + LeRobot v3 dataset writing), on this machine.

    python examples/collect_throughput.py [--state-episodes 200] [--pixel-episodes 40] [--output FILE]

Targets on 2 CPU cores: >= 200 episodes/min state-only, >= 20 episodes/min with two 96x96 cameras
(MP4). Each run writes a fresh dataset into a temporary directory.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from lerobot_fbwm.sim.collection import collect  # noqa: E402
from lerobot_fbwm.sim.envs import R1LiteSimEnvConfig  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="pick_place", choices=["pick_place", "two_stage"])
    parser.add_argument("--state-episodes", type=int, default=200)
    parser.add_argument("--pixel-episodes", type=int, default=40)
    parser.add_argument("--output", default=None, help="also write the numbers as JSON")
    args = parser.parse_args()
    runs = [
        ("state", R1LiteSimEnvConfig(task=args.task, joint_noise_std=0.1), args.state_episodes),
        (
            "pixels 2x96x96 (mp4)",
            R1LiteSimEnvConfig(task=args.task, joint_noise_std=0.1, obs_type="pixels_agent_pos"),
            args.pixel_episodes,
        ),
    ]
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, cfg, episodes in runs:
            root = Path(tmp) / name.split()[0]
            summary = collect(cfg, episodes, f"local/throughput_{root.name}", root, progress=False)
            results.append(
                {
                    "run": name,
                    "task": args.task,
                    "episodes": summary.episodes_kept,
                    "frames": summary.dataset.num_frames,
                    "elapsed_s": summary.elapsed_s,
                    "episodes_per_min": summary.episodes_per_min,
                    "success_rate": summary.success_rate,
                }
            )
            print(f"{name:22s} {summary.episodes_per_min:8.1f} episodes/min  ({summary.line()})", flush=True)
    if args.output:
        Path(args.output).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
