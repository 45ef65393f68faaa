"""A tiny fbwm checkpoint on the sim follower arm's features, for the rollout and serving soaks."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

TASK = "Pick up the red cube and place it on the green pad."
# A tiny fbwm: the soak measures robustness, not task success.
TINY_POLICY = [
    "--policy.device=cpu",
    "--policy.push_to_hub=false",
    "--policy.down_dims=[16,32]",
    "--policy.horizon=8",
    "--policy.n_obs_steps=2",
    "--policy.n_action_steps=4",
    "--policy.num_train_timesteps=10",
    "--policy.guided_denoising_steps=3",
    "--policy.wm_dim=32",
    "--policy.wm_heads=2",
    "--policy.wm_depth=1",
    "--policy.spatial_softmax_num_keypoints=8",
    "--policy.drop_n_last_frames=0",
    "--policy.controllability_num_states=20",
    "--policy.controllability_num_actions=8",
]
# Offline, CPU-sized lerobot-train settings of that tiny policy's runs.
TINY_TRAIN = [
    "--dataset.video_backend=pyav",
    "--batch_size=8",
    "--num_workers=0",
    "--log_freq=1",
    "--wandb.enable=false",
    "--env_eval_freq=0",
]


def cameras(size: int, names: tuple[str, ...] = ("head", "wrist")) -> str:
    """``--robot.cameras`` for square cameras of ``size`` pixels."""
    return "{" + ", ".join(f"{name}: {{width: {size}, height: {size}}}" for name in names) + "}"


def torch_threads_env(threads: int) -> dict[str, str]:
    """Environment for a child process that should run torch with ``threads`` intra-op threads.

    A soak runs the bridge, a LeRobot process and maybe a policy server at once on few cores: with torch's
    default threads one fbwm chunk of the tiny soak policy took 2-4 s of CPU on a busy 2-core machine
    instead of 45 ms with one thread (OpenMP threads spinning against each other).
    """
    return {"OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}


def _run(cmd: list[str], log: Path, nice: int, env: dict[str, str] | None = None) -> None:
    if nice:
        cmd = ["nice", "-n", str(nice), *cmd]
    with open(log, "wb") as out:
        done = subprocess.run(
            cmd, stdout=out, stderr=subprocess.STDOUT, env={**os.environ, **(env or {})}, check=False
        )
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[:4])} ... failed (exit {done.returncode}), see {log}")


def build_checkpoint(
    work: Path,
    camera_names: tuple[str, ...] = ("head", "wrist"),
    image_size: int = 32,
    fps: int = 10,
    episode_time_s: float = 2.0,
    demo_episodes: int = 2,
    train_steps: int = 2,
    demos: Path | None = None,
    repo_id: str = "local/soak_demos",
    nice: int = 0,
    torch_threads: int = 1,
) -> Path:
    """Record ``demo_episodes`` scripted demos with the follower's in-process sim transport (unless
    ``demos`` names a dataset already recorded from the same robot features) and train a tiny fbwm on
    them for ``train_steps``; returns its ``pretrained_model`` directory."""
    if demos is None:
        demos = work / "demos"
        _run(
            [
                sys.executable,
                "-m",
                "lerobot.scripts.lerobot_record",
                "--robot.type=r1lite_follower",
                "--robot.transport=sim",
                "--robot.sim_id=soak_demos",
                f"--robot.cameras={cameras(image_size, camera_names)}",
                "--teleop.type=r1lite_scripted",
                "--teleop.transport=sim",
                "--teleop.sim_id=soak_demos",
                f"--dataset.repo_id={repo_id}",
                f"--dataset.root={demos}",
                "--dataset.push_to_hub=false",
                f"--dataset.num_episodes={demo_episodes}",
                f"--dataset.episode_time_s={episode_time_s}",
                "--dataset.reset_time_s=0",
                f"--dataset.fps={fps}",
                f"--dataset.single_task={TASK}",
                "--dataset.video=false",
                "--play_sounds=false",
            ],
            work / "demos.log",
            nice,
            torch_threads_env(torch_threads),
        )
    out = work / "train"
    _run(
        [
            sys.executable,
            "-m",
            "lerobot.scripts.lerobot_train",
            "--policy.type=fbwm",
            f"--dataset.repo_id={repo_id}",
            f"--dataset.root={demos}",
            *TINY_POLICY,
            *TINY_TRAIN,
            f"--steps={train_steps}",
            f"--save_freq={train_steps}",
            f"--output_dir={out}",
        ],
        work / "train.log",
        nice,
        torch_threads_env(torch_threads),
    )
    return out / "checkpoints" / "last" / "pretrained_model"
