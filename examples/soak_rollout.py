"""Soak ``lerobot-rollout`` of an fbwm checkpoint through the sim bridge while the bridge is killed and stalled.

    python examples/soak_rollout.py [--episodes 50] [--faults 5] [--episode_time_s 2] [--checkpoint DIR] \
        [--output docs/results/soak_rollout.json]

``lerobot-rollout --strategy.type=episodic`` runs the fbwm policy (``--policy.guidance=feedback``: the
observer's belief steers every chunk) on ``--robot.type=r1lite_follower`` over ZeroMQ from a
``lerobot-fbwm-bridge --backend=sim`` on 127.0.0.1, recording every episode. The same seeded faults as
``soak_record.py`` end sessions; the run resumes with ``--resume=true`` until ``--episodes`` complete
episodes are recorded. LeRobot's episodic strategy keeps the episode a fault interrupted (it saves the
frames recorded so far); those are counted apart. Checked, besides everything ``soak_record.py`` checks:

- the fbwm observer: every reset clears it, and the first chunk of every episode, the first after a fault
  included, starts from one observed latent (no belief carried over from before the fault);
- the arm executed no command older than the watchdog window, and dropped the stale backlog a stall left.

Without ``--checkpoint`` it records ``--demo_episodes`` scripted demos with the follower's in-process sim
transport and trains a tiny fbwm on them for ``--train_steps`` (``--demos``: use an existing dataset).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from a checkout
    sys.path.insert(0, str(ROOT))

from lerobot_fbwm.robot.loopback import SimBridgeProcess  # noqa: E402
from tools.soak import checks  # noqa: E402
from tools.soak.checkpoint import TASK, build_checkpoint, cameras, torch_threads_env  # noqa: E402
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

REPO_ID = "local/rollout_soak"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_bridge_soak_arguments(p, 50, 5, "complete episodes to end up with", "rollout")
    p.add_argument("--guidance", default="feedback", help="--policy.guidance of the rollout")
    p.add_argument("--checkpoint", type=Path, default=None, help="an fbwm pretrained_model directory")
    p.add_argument("--demos", type=Path, default=None, help="train on this r1lite_follower dataset (root)")
    p.add_argument("--demos_repo_id", default="local/soak_demos")
    p.add_argument("--demo_episodes", type=int, default=2)
    p.add_argument("--train_steps", type=int, default=2)
    p.add_argument(
        "--work_dir", type=Path, default=None, help="datasets, checkpoint and logs (default: temp)"
    )
    p.add_argument("--output", type=Path, default=Path("outputs/soak/soak_rollout.json"))
    return p


def check_args(args: argparse.Namespace) -> None:
    problems = bridge_soak_problems(args, 32, " (the policy's ResNet)")
    if args.checkpoint is not None and not (args.checkpoint / "config.json").is_file():
        problems.append(
            f"--checkpoint {args.checkpoint} has no config.json: pass a pretrained_model directory"
        )
    if args.demos is not None and not (args.demos / "meta" / "info.json").is_file():
        problems.append(f"--demos {args.demos} is not a LeRobot dataset (no meta/info.json)")
    if problems:
        raise SystemExit("soak_rollout: " + "; ".join(problems))


def rollout_argv(
    args: argparse.Namespace,
    checkpoint: Path,
    bridge: SimBridgeProcess,
    root: Path,
    resume: bool,
    episodes: int,
) -> list[str]:
    return [
        "lerobot-rollout",
        f"--policy.path={checkpoint}",
        f"--policy.guidance={args.guidance}",
        "--robot.type=r1lite_follower",
        "--robot.transport=zmq",
        "--robot.host=127.0.0.1",
        f"--robot.state_port={bridge.state_port}",
        f"--robot.cmd_port={bridge.cmd_port}",
        f"--robot.cameras={cameras(args.image_size)}",
        f"--robot.watchdog_timeout_s={args.watchdog_s}",
        "--strategy.type=episodic",
        "--strategy.reset_to_initial_position=false",
        "--return_to_initial_position=false",
        f"--fps={args.fps}",
        "--device=cpu",
        f"--dataset.repo_id={REPO_ID}",
        f"--dataset.root={root}",
        "--dataset.push_to_hub=false",
        f"--dataset.num_episodes={episodes}",
        f"--dataset.episode_time_s={args.episode_time_s}",
        "--dataset.reset_time_s=0",
        f"--dataset.fps={args.fps}",
        f"--dataset.single_task={TASK}",
        "--dataset.video=false",
        "--play_sounds=false",
        f"--resume={'true' if resume else 'false'}",
    ]


def complete_episodes(events: Path) -> int:
    """Episodes the rollout saved normally (not the ones LeRobot saves when a fault interrupts them)."""
    return sum(
        not e.interrupted for e in checks.saved_episodes(checks.parse_probe(checks.read_jsonl(events)))
    )


def run(args: argparse.Namespace) -> dict[str, Any]:
    check_args(args)
    work = args.work_dir or Path(tempfile.mkdtemp(prefix="soak_rollout_"))
    work.mkdir(parents=True, exist_ok=True)
    root, logs = work / "rollout", work / "logs"
    logs.mkdir(exist_ok=True)
    started = time.time()
    checkpoint = args.checkpoint or build_checkpoint(
        work,
        image_size=args.image_size,
        fps=args.fps,
        episode_time_s=args.episode_time_s,
        demo_episodes=args.demo_episodes,
        train_steps=args.train_steps,
        demos=args.demos,
        repo_id=args.demos_repo_id,
        nice=args.nice,
        torch_threads=args.torch_threads,
    )
    events = logs / "probe.jsonl"
    soak_started = time.time()
    soak, plan = bridge_soak(
        args,
        logs,
        lambda bridge, resume, n: rollout_argv(args, checkpoint, bridge, root, resume, n),
        remaining=lambda: args.episodes - complete_episodes(events),
        resume_possible=lambda: (root / "meta" / "info.json").exists(),
        base_timeout_s=120,
        threads_env=torch_threads_env(args.torch_threads),
    )
    soak_s = time.time() - soak_started
    summary, sessions = summarize_recording(
        REPO_ID, root, logs, args.watchdog_s, soak, load_frames=not args.skip_frame_loading
    )
    return {
        **run_settings(args),
        "wall_s": time.time() - started,
        "soak_s": soak_s,
        "checkpoint": str(checkpoint),
        "episodes_target": args.episodes,
        **summary,
        "observer": checks.observer_report(sessions),
        "plan": [vars(s) for s in plan],
        "work_dir": str(work),
    }


def print_table(report: dict[str, Any]) -> None:
    observer = report["observer"]
    rows = [
        *recording_rows(report),
        ("observer resets (not cleared)", f"{observer['resets']} ({observer['resets_not_cleared']})"),
        (
            "episode starts with a carried-over belief",
            f"{len(observer['belief_carried_over'])} of {observer['episode_starts_checked']}",
        ),
        ("wall time (soak only)", f"{report['wall_s']:.0f} s ({report['soak_s']:.0f} s)"),
    ]
    print_rows(
        f"soak_rollout: {report['episodes_target']} episodes of {report['settings']['episode_time_s']} s",
        rows,
    )


def main(argv: list[str] | None = None) -> dict[str, Any]:
    return run_soak_script(argv, build_parser, run, print_table)


if __name__ == "__main__":
    main()
