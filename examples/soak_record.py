"""Soak ``lerobot-record`` through the sim bridge while the bridge is killed, restarted and stalled.

    python examples/soak_record.py [--episodes 200] [--faults 20] [--episode_time_s 2] [--seed 0] \
        [--output docs/results/soak_record.json]

``lerobot-record`` records with ``--robot.type=r1lite_follower`` over ZeroMQ from a ``lerobot-fbwm-bridge
--backend=sim`` on 127.0.0.1 and the ``r1lite_scripted`` teleoperator. A seeded fault plan kills the
bridge (SIGKILL, restarted on the same ports after a short downtime) or freezes it (SIGSTOP, SIGCONT after
0.2-2 s: a network stall) at random moments of random episodes. A fault ends the recording (LeRobot's
record loop stops at the first robot error); the run then resumes it with ``--resume=true`` once the
bridge answers, until ``--episodes`` episodes are saved. It then checks, with ``LeRobotDataset``:

- every episode the recorder saved is on disk, complete and loadable, bit-equal to what was recorded
  (none lost, none corrupted), and nothing else is (no half-written episode, no leftover frames);
- frame counts match the episode lengths; timestamps are ``frame_index / fps`` and strictly increasing;
- no saved frame's action failed to reach the arm (every saved frame's command was executed by the bridge),
  and which saved frames were captured while the bridge was down or frozen;
- every command the arm executed was younger than the watchdog window, and how long the arm at most
  tracked a target older than that (the bridge's ``--event-log``);
- no session hung; the recorder's and the bridge's resident memory.

Prints a table and writes the JSON report to ``--output``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from a checkout
    sys.path.insert(0, str(ROOT))

from lerobot_fbwm.robot.loopback import SimBridgeProcess  # noqa: E402
from tools.soak.checkpoint import torch_threads_env  # noqa: E402
from tools.soak.report import (  # noqa: E402
    add_bridge_soak_arguments,
    bridge_soak_problems,
    print_rows,
    recording_rows,
    run_settings,
    run_soak_script,
    summarize_recording,
)
from tools.soak.runner import bridge_soak  # noqa: E402

REPO_ID = "local/soak_record"
TASK = "Pick up the red cube and place it on the green pad."


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_bridge_soak_arguments(p, 200, 20, "episodes to end up with in the dataset", "recording")
    p.add_argument("--video", action="store_true", help="store the cameras as video (LeRobot's default)")
    p.add_argument("--work_dir", type=Path, default=None, help="dataset and logs (default: a temp dir)")
    p.add_argument("--output", type=Path, default=Path("outputs/soak/soak_record.json"))
    return p


def check_args(args: argparse.Namespace) -> None:
    problems = bridge_soak_problems(args, 8)
    if problems:
        raise SystemExit("soak_record: " + "; ".join(problems))


def record_argv(
    args: argparse.Namespace, bridge: SimBridgeProcess, root: Path, resume: bool, episodes: int
) -> list[str]:
    size = args.image_size
    cameras = f"{{head: {{width: {size}, height: {size}}}, wrist: {{width: {size}, height: {size}}}}}"
    return [
        "lerobot-record",
        "--robot.type=r1lite_follower",
        "--robot.transport=zmq",
        "--robot.host=127.0.0.1",
        f"--robot.state_port={bridge.state_port}",
        f"--robot.cmd_port={bridge.cmd_port}",
        f"--robot.cameras={cameras}",
        f"--robot.watchdog_timeout_s={args.watchdog_s}",
        "--teleop.type=r1lite_scripted",
        f"--teleop.cmd_port={bridge.cmd_port}",
        f"--dataset.repo_id={REPO_ID}",
        f"--dataset.root={root}",
        "--dataset.push_to_hub=false",
        f"--dataset.num_episodes={episodes}",
        f"--dataset.episode_time_s={args.episode_time_s}",
        "--dataset.reset_time_s=0",
        f"--dataset.fps={args.fps}",
        f"--dataset.single_task={TASK}",
        f"--dataset.video={'true' if args.video else 'false'}",
        "--play_sounds=false",
        f"--resume={'true' if resume else 'false'}",
    ]


def episodes_on_disk(root: Path) -> int:
    info = root / "meta" / "info.json"
    return json.loads(info.read_text())["total_episodes"] if info.exists() else 0


def run(args: argparse.Namespace) -> dict[str, Any]:
    check_args(args)
    work = args.work_dir or Path(tempfile.mkdtemp(prefix="soak_record_"))
    work.mkdir(parents=True, exist_ok=True)
    root, logs = work / "dataset", work / "logs"
    logs.mkdir(exist_ok=True)
    started = time.time()
    soak, plan = bridge_soak(
        args,
        logs,
        lambda bridge, resume, n: record_argv(args, bridge, root, resume, n),
        remaining=lambda: args.episodes - episodes_on_disk(root),
        resume_possible=lambda: (root / "meta" / "info.json").exists(),
        base_timeout_s=90,
        threads_env=torch_threads_env(args.torch_threads),
    )
    wall_s = time.time() - started
    summary, _ = summarize_recording(
        REPO_ID, root, logs, args.watchdog_s, soak, load_frames=not args.skip_frame_loading
    )
    return {
        **run_settings(args),
        "wall_s": wall_s,
        "episodes_target": args.episodes,
        **summary,
        "plan": [vars(s) for s in plan],
        "work_dir": str(work),
    }


def print_table(report: dict[str, Any]) -> None:
    rows = [*recording_rows(report), ("wall time", f"{report['wall_s']:.0f} s")]
    print_rows(
        f"soak_record: {report['episodes_target']} episodes of {report['settings']['episode_time_s']} s", rows
    )


def main(argv: list[str] | None = None) -> dict[str, Any]:
    return run_soak_script(argv, build_parser, run, print_table)


if __name__ == "__main__":
    main()
