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

from lerobot_fbwm.robots.loopback import SimBridgeProcess  # noqa: E402
from lerobot_fbwm.soak.checkpoint import torch_threads_env  # noqa: E402
from lerobot_fbwm.soak.faults import FaultInjector, make_plan  # noqa: E402
from lerobot_fbwm.soak.report import (  # noqa: E402
    parse_range,
    print_rows,
    recording_rows,
    run_settings,
    run_soak_script,
    summarize_recording,
)
from lerobot_fbwm.soak.runner import run_soak  # noqa: E402

REPO_ID = "local/soak_record"
TASK = "Pick up the red cube and place it on the green pad."


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=200, help="episodes to end up with in the dataset")
    p.add_argument("--faults", type=int, default=20, help="bridge faults over the run")
    p.add_argument("--episode_time_s", type=float, default=2.0)
    p.add_argument("--fps", type=int, default=10)
    p.add_argument("--image_size", type=int, default=32, help="two cameras (head, wrist) of this size")
    p.add_argument("--video", action="store_true", help="store the cameras as video (LeRobot's default)")
    p.add_argument("--watchdog_s", type=float, default=0.5, help="--robot.watchdog_timeout_s")
    p.add_argument("--stall_s", type=parse_range, default=(0.2, 2.0), help="LOW,HIGH length of a stall")
    p.add_argument(
        "--downtime_s", type=parse_range, default=(0.2, 1.5), help="LOW,HIGH bridge downtime after a kill"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--torch_threads", type=int, default=1, help="torch threads of the child processes (OMP_NUM_THREADS)"
    )
    p.add_argument("--nice", type=int, default=0, help="run the recording sessions under nice -n N")
    p.add_argument("--skip_frame_loading", action="store_true", help="check the tables, decode no frame")
    p.add_argument("--work_dir", type=Path, default=None, help="dataset and logs (default: a temp dir)")
    p.add_argument("--output", type=Path, default=Path("outputs/soak/soak_record.json"))
    return p


def check_args(args: argparse.Namespace) -> None:
    problems = []
    if args.episodes < 2:
        problems.append(f"--episodes must be >= 2, got {args.episodes}")
    if args.faults < 0:
        problems.append(f"--faults must be >= 0, got {args.faults}")
    if args.episode_time_s <= 0 or args.fps <= 0 or args.watchdog_s <= 0:
        problems.append("--episode_time_s, --fps and --watchdog_s must be > 0")
    if args.image_size < 8:
        problems.append(f"--image_size must be >= 8, got {args.image_size}")
    if args.torch_threads < 1:
        problems.append(f"--torch_threads must be >= 1, got {args.torch_threads}")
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
    events, bridge_events, fault_log = (
        logs / "probe.jsonl",
        logs / "bridge_events.jsonl",
        logs / "faults.jsonl",
    )
    bridge = SimBridgeProcess(
        f"--sim-image-size={args.image_size}x{args.image_size}",
        f"--sim-seed={args.seed}",
        log_path=logs / "bridge.log",
        event_log=bridge_events,
    )
    plan = make_plan(
        args.seed, args.faults, max(1, args.episodes - 1), args.episode_time_s, args.stall_s, args.downtime_s
    )
    injector = FaultInjector(bridge, fault_log)
    per_episode_s = args.episode_time_s * 3 + 10  # a loaded 2-core machine saves slowly
    started = time.time()
    bridge.start()
    try:
        soak = run_soak(
            bridge,
            injector,
            plan,
            events,
            lambda resume, n: record_argv(args, bridge, root, resume, n),
            remaining=lambda: args.episodes - episodes_on_disk(root),
            resume_possible=lambda: (root / "meta" / "info.json").exists(),
            log_dir=logs,
            session_timeout_s=lambda n: 90 + n * per_episode_s,
            max_sessions=args.faults + 10,
            nice=args.nice,
            env=torch_threads_env(args.torch_threads),
        )
    finally:
        bridge.stop()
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
