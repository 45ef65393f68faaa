"""The feedback residual through LeRobot's async inference vs the synchronous path, on the sim follower arm.

    python examples/benchmark_serving.py [--checkpoint <fbwm ckpt trained on r1lite_follower features>] \
        [--episodes 3] [--steps 60] [--output outputs/benchmarks/serving.json]

Without ``--checkpoint`` it records ``--demo_episodes`` scripted episodes from the follower's ``sim``
transport (one 32x32 head camera) with ``lerobot-record`` and trains an fbwm on them for ``--train_steps``.
Then, for the same sim seeds, it runs each episode of ``--steps`` control steps

- synchronously, as ``lerobot-rollout`` does (``predict_action``: the policy's ``select_action`` on each
  frame, the robot runs every sampled chunk whole);
- through ``lerobot-fbwm-policy-server`` (in-process, 127.0.0.1) and LeRobot's ``RobotClient``, with the
  client's ``--chunk_size_threshold`` 0 (whole chunks) and 0.5 (overlapping, merged chunks), each with the
  server's three fbwm switches: chunk alignment (off: LeRobot's stamping, the client drops each chunk's
  first action), the repeated current frame (off: the policy stacks frames a chunk apart) and the
  executed-action replay (off: the observer assumes every sampled chunk ran whole); all off is LeRobot's
  own behaviour.

and prints, per setting, the observations per episode, the actions executed between observations and
the mean feedback residual ‖e_t‖ (the observer's belief error when a latent arrives; smaller is better).
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import re
import socket
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from unittest.mock import patch

import numpy as np
import torch

FPS = 10
IMAGE = 32
CAMERAS = f"{{head: {{width: {IMAGE}, height: {IMAGE}}}}}"
# The server's fbwm switches: align_chunks, repeat_current_frame, replay_executed_actions.
SWITCHES = ("aligned", "repeated frame", "replay")
# (client chunk_size_threshold, switches): LeRobot's behaviour (all off), then the switches one by one.
SERVED_SETTINGS = [
    (0.0, (False, False, False)),
    (0.0, (True, False, False)),
    (0.0, (True, True, False)),
    (0.0, (True, True, True)),
    (0.5, (False, False, False)),
    (0.5, (False, False, True)),
    (0.5, (True, True, False)),
    (0.5, (True, True, True)),
]
RESIDUAL_LINE = re.compile(
    r"fbwm: connection #(\d+) observation (\d+) \(timestep (\d+)\) residual norm ([\d.]+)"
)


def run_cli(main, argv: list[str]) -> None:
    with patch.object(sys, "argv", argv):
        main()


def build_checkpoint(work: Path, demo_episodes: int, train_steps: int, episode_time_s: float) -> Path:
    from lerobot.scripts import lerobot_record, lerobot_train

    root = work / "demos"
    run_cli(
        lerobot_record.main,
        [
            "lerobot-record",
            "--robot.type=r1lite_follower",
            "--robot.transport=sim",
            f"--robot.cameras={CAMERAS}",
            "--robot.sim_id=bench_record",
            "--teleop.type=r1lite_scripted",
            "--teleop.transport=sim",
            "--teleop.sim_id=bench_record",
            "--dataset.repo_id=local/serving_demos",
            f"--dataset.root={root}",
            "--dataset.push_to_hub=false",
            f"--dataset.num_episodes={demo_episodes}",
            f"--dataset.episode_time_s={episode_time_s}",
            "--dataset.reset_time_s=0",
            f"--dataset.fps={FPS}",
            "--dataset.single_task=pick",
            "--dataset.video=false",
            "--play_sounds=false",
        ],
    )
    out = work / "train"
    run_cli(
        lerobot_train.main,
        [
            "lerobot-train",
            "--policy.type=fbwm",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            "--policy.pretrained_backbone_weights=null",
            "--policy.use_group_norm=true",
            "--policy.down_dims=[32,64]",
            "--policy.horizon=16",
            "--policy.n_obs_steps=2",
            "--policy.n_action_steps=8",
            "--policy.drop_n_last_frames=7",
            "--policy.noise_scheduler_type=DDIM",
            "--policy.num_train_timesteps=100",
            "--policy.num_inference_steps=10",
            "--policy.prediction_type=sample",
            "--policy.spatial_softmax_num_keypoints=16",
            "--dataset.repo_id=local/serving_demos",
            f"--dataset.root={root}",
            "--dataset.video_backend=pyav",
            "--batch_size=16",
            "--num_workers=0",
            f"--steps={train_steps}",
            f"--save_freq={train_steps}",
            f"--log_freq={max(train_steps // 4, 1)}",
            "--wandb.enable=false",
            "--env_eval_freq=0",
            f"--output_dir={out}",
        ],
    )
    return out / "checkpoints" / "last" / "pretrained_model"


def robot_config(seed: int, tag: str):
    from lerobot_fbwm.robot.config_r1lite_follower import R1LiteCameraConfig, R1LiteFollowerConfig

    cameras = {"head": R1LiteCameraConfig(width=IMAGE, height=IMAGE)}
    return R1LiteFollowerConfig(transport="sim", cameras=cameras, sim_id=f"{tag}{seed}", sim_seed=seed)


def run_synchronous(checkpoint: Path, seed: int, steps: int) -> dict:
    """One episode on lerobot-rollout's path; the residual norms of its chunks after the first."""
    from lerobot.common.control_utils import predict_action
    from lerobot.policies import make_pre_post_processors
    from lerobot.robots import make_robot_from_config
    from lerobot.utils.feature_utils import build_dataset_frame, hw_to_dataset_features

    from lerobot_fbwm.policy.modeling_fbwm import FeedbackGuidedDiffusionPolicy

    policy = FeedbackGuidedDiffusionPolicy.from_pretrained(checkpoint).eval()
    policy.record_evaluation()
    preprocessor, postprocessor = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    robot = make_robot_from_config(robot_config(seed, "sync"))
    robot.connect()
    features = hw_to_dataset_features(robot.observation_features, "observation", use_video=False)
    names = list(robot.action_features)
    policy.reset()
    torch.manual_seed(seed)  # the diffusion noise, as on the served path
    try:
        for _ in range(steps):
            frame = build_dataset_frame(features, robot.get_observation(), prefix="observation")
            action = predict_action(
                frame, policy, torch.device("cpu"), preprocessor, postprocessor, False, "pick"
            )
            robot.send_action(
                {name: float(v) for name, v in zip(names, action.squeeze(0).tolist(), strict=True)}
            )
    finally:
        robot.disconnect()
    norms = [float(n.max()) for n in policy.observer.history["residual_norm"][1:]]
    return {"residual_norms": norms, "actions_between": [policy.config.n_action_steps] * len(norms)}


class _Lines(logging.Handler):
    def __init__(self) -> None:
        super().__init__()
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(record.getMessage())


def start_local_server(replay: bool, align: bool, repeat: bool):
    from lerobot_fbwm.robot.serving import FeedbackPolicyServerConfig, start_server

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    config = FeedbackPolicyServerConfig(
        host="127.0.0.1",
        port=port,
        fps=FPS,
        inference_latency=0.0,
        replay_executed_actions=replay,
        align_chunks=align,
        repeat_current_frame=repeat,
    )
    return start_server(config), port


def run_served(
    checkpoint: Path, seed: int, steps: int, threshold: float, align: bool, repeat: bool, replay: bool
) -> dict:
    """One episode through the server: ``steps`` actions executed, residuals from the server's log."""
    from lerobot.async_inference.configs import RobotClientConfig
    from lerobot.async_inference.robot_client import RobotClient

    torch.manual_seed(seed)  # the server samples in this process, chunk after chunk
    server, port = start_local_server(replay, align, repeat)
    lines = _Lines()
    logging.getLogger("policy_server").addHandler(lines)
    client = RobotClient(
        RobotClientConfig(
            policy_type="fbwm",
            pretrained_name_or_path=str(checkpoint),
            robot=robot_config(seed, f"served{threshold}{align}{repeat}{replay}"),
            actions_per_chunk=8,
            server_address=f"127.0.0.1:{port}",
            fps=FPS,
            chunk_size_threshold=threshold,
        )
    )
    try:
        assert client.start(), "the client could not reach the server"
        threads = [
            threading.Thread(target=client.receive_actions, daemon=True),
            threading.Thread(target=client.control_loop, kwargs={"task": "pick"}, daemon=True),
        ]
        for thread in threads:
            thread.start()
        deadline = time.monotonic() + 30 + 2 * steps / FPS
        while client.latest_action < steps - 1 and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        client.stop()
        server.stop(grace=None)
        logging.getLogger("policy_server").removeHandler(lines)
    parsed = [m.groups() for m in map(RESIDUAL_LINE.search, lines.lines) if m]
    timesteps = [int(t) for _, _, t, _ in parsed]
    timesteps[:1] = [-1]  # the first observation precedes every action (the client stamps it 0)
    norms = [float(n) for _, _, _, n in parsed]
    return {"residual_norms": norms[1:], "actions_between": list(np.diff(timesteps).tolist())}


def _on(flag: bool) -> str:
    return "on" if flag else "off"


def summarise(runs: list[dict]) -> dict:
    norms = [n for run in runs for n in run["residual_norms"]]
    between = [k for run in runs for k in run["actions_between"]]
    return {
        "observations_per_episode": statistics.mean(len(run["residual_norms"]) + 1 for run in runs),
        "actions_between_observations": statistics.mean(between) if between else None,
        "mean_residual_norm": statistics.mean(norms) if norms else None,
        "episodes": len(runs),
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--checkpoint", type=Path, default=None)
    parser.add_argument("--demo_episodes", type=int, default=20)
    parser.add_argument("--train_steps", type=int, default=1500)
    parser.add_argument(
        "--episode_time_s", type=float, default=6.0, help="per recorded demo (one expert run)"
    )
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--steps", type=int, default=60, help="control steps per episode")
    parser.add_argument("--output", type=Path, default=Path("outputs/benchmarks/serving.json"))
    parser.add_argument(
        "--work_dir", type=Path, default=None, help="demos and training (default: a new temp dir)"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)

    work = args.work_dir or Path(tempfile.mkdtemp(prefix="fbwm_serving_"))
    checkpoint = args.checkpoint or build_checkpoint(
        work, args.demo_episodes, args.train_steps, args.episode_time_s
    )
    seeds = list(range(100, 100 + args.episodes))
    settings = {"synchronous (lerobot-rollout path)": lambda s: run_synchronous(checkpoint, s, args.steps)}
    for threshold, switches in SERVED_SETTINGS:
        name = f"served, threshold {threshold}, " + ", ".join(
            f"{label} {_on(flag)}" for label, flag in zip(SWITCHES, switches, strict=True)
        )
        settings[name] = lambda s, t=threshold, f=switches: run_served(checkpoint, s, args.steps, t, *f)
    results = {name: summarise([run(seed) for seed in seeds]) for name, run in settings.items()}

    print(f"\n{'setting':<72} {'obs/ep':>7} {'actions between':>16} {'mean ‖e‖':>9}")
    for name, row in results.items():
        between = row["actions_between_observations"]
        norm = row["mean_residual_norm"]
        print(
            f"{name:<72} {row['observations_per_episode']:>7.1f} "
            f"{'—' if between is None else f'{between:.2f}':>16} {'—' if norm is None else f'{norm:.4f}':>9}"
        )
    args.output.parent.mkdir(parents=True, exist_ok=True)
    report = {
        "checkpoint": str(args.checkpoint) if args.checkpoint else f"trained here: {args.train_steps} steps",
        "episodes": args.episodes,
        "steps": args.steps,
        "seeds": seeds,
        "machine": {"platform": platform.platform(), "torch": torch.__version__},
        "results": results,
    }
    args.output.write_text(json.dumps(report, indent=2))
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
