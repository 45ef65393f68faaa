"""The numbers a record or rollout soak reports, and the table it prints."""

from __future__ import annotations

import argparse
import json
import platform
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tools.soak import checks
from tools.soak.runner import SoakRun


def parse_range(text: str) -> tuple[float, float]:
    """``"LOW,HIGH"`` seconds, for argparse."""
    try:
        low, high = (float(x) for x in text.split(","))
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected LOW,HIGH seconds, got {text!r}") from e
    if not 0 <= low <= high:
        raise argparse.ArgumentTypeError(f"need 0 <= LOW <= HIGH, got {text!r}")
    return low, high


def add_bridge_soak_arguments(
    p: argparse.ArgumentParser, episodes: int, faults: int, episodes_help: str, sessions: str
) -> None:
    """The options a record and a rollout soak share: length, cameras, watchdog, the fault plan, the
    child processes' threads and niceness."""
    p.add_argument("--episodes", type=int, default=episodes, help=episodes_help)
    p.add_argument("--faults", type=int, default=faults, help="bridge faults over the run")
    p.add_argument("--episode_time_s", type=float, default=2.0)
    p.add_argument("--fps", type=int, default=10)
    p.add_argument("--image_size", type=int, default=32, help="two cameras (head, wrist) of this size")
    p.add_argument("--watchdog_s", type=float, default=0.5, help="--robot.watchdog_timeout_s")
    p.add_argument("--stall_s", type=parse_range, default=(0.2, 2.0), help="LOW,HIGH length of a stall")
    p.add_argument(
        "--downtime_s", type=parse_range, default=(0.2, 1.5), help="LOW,HIGH bridge downtime after a kill"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--torch_threads", type=int, default=1, help="torch threads of the child processes (OMP_NUM_THREADS)"
    )
    p.add_argument("--nice", type=int, default=0, help=f"run the {sessions} sessions under nice -n N")
    p.add_argument(
        "--cpu_hog",
        type=int,
        default=0,
        help=f"N busy-looping processes beside the {sessions} sessions (a loaded host; at --nice)",
    )
    p.add_argument("--skip_frame_loading", action="store_true", help="check the tables, decode no frame")


def bridge_soak_problems(args: argparse.Namespace, min_image_size: int, why: str = "") -> list[str]:
    """What is wrong with the shared options (``add_bridge_soak_arguments``)."""
    problems = []
    if args.episodes < 2:
        problems.append(f"--episodes must be >= 2, got {args.episodes}")
    if args.faults < 0:
        problems.append(f"--faults must be >= 0, got {args.faults}")
    if args.episode_time_s <= 0 or args.fps <= 0 or args.watchdog_s <= 0:
        problems.append("--episode_time_s, --fps and --watchdog_s must be > 0")
    if args.image_size < min_image_size:
        problems.append(f"--image_size must be >= {min_image_size}{why}, got {args.image_size}")
    if args.torch_threads < 1:
        problems.append(f"--torch_threads must be >= 1, got {args.torch_threads}")
    if args.cpu_hog < 0:
        problems.append(f"--cpu_hog must be >= 0, got {args.cpu_hog}")
    return problems


def summarize_rss(samples: list[float]) -> dict[str, Any] | None:
    """First, last and largest of a series of RSS samples (MiB) and the drift last / first - 1."""
    if not samples:
        return None
    first = samples[0]
    return {
        "first_mb": first,
        "last_mb": samples[-1],
        "max_mb": max(samples),
        "drift": samples[-1] / first - 1,
    }


def summarize_load(samples: list[float]) -> dict[str, float] | None:
    """Least, median and largest 1-minute load average sampled during the sessions."""
    if not samples:
        return None
    return {"min": min(samples), "median": checks.percentile(samples, 50), "max": max(samples)}


def rss_text(rss: dict[str, Any] | None) -> str:
    if not rss:
        return "-"
    return f"{rss['first_mb']:.0f} -> {rss['last_mb']:.0f} MiB ({100 * rss['drift']:+.1f} %)"


def summarize_recording(
    repo_id: str,
    root: Path,
    logs: Path,
    watchdog_s: float,
    soak: SoakRun,
    load_frames: bool = True,
) -> tuple[dict[str, Any], list[checks.Session]]:
    """The dataset, frame, command and session numbers common to the record and rollout soaks.

    ``logs`` holds ``probe.jsonl``, ``bridge_events.jsonl`` and ``faults.jsonl``.
    """
    sessions = checks.parse_probe(checks.read_jsonl(logs / "probe.jsonl"))
    saved = checks.saved_episodes(sessions)
    faults = checks.read_jsonl(logs / "faults.jsonl")
    if (root / "meta" / "info.json").exists():
        dataset = checks.check_dataset(repo_id, root, saved, load_frames=load_frames)
    else:
        dataset = {"total_episodes": 0, "lost": list(range(len(saved)))}
    bridge_view = checks.bridge_report(checks.read_jsonl(logs / "bridge_events.jsonl"), faults, watchdog_s)
    frames = checks.unanswered_frames(saved, bridge_view.pop("applied"), faults)
    gaps = [
        b.obs_t - a.obs_t
        for episode in saved
        for a, b in zip(episode.frames, episode.frames[1:], strict=False)
        if a.obs_t is not None and b.obs_t is not None
    ]
    confirm = [f.confirm_s for episode in saved for f in episode.frames if f.confirm_s is not None]
    complete = [e for e in saved if not e.interrupted]
    lengths = [len(e.frames) for e in complete]
    errors: dict[str, int] = {}
    for session in sessions:
        if session.error:
            key = session.error.split(":")[0]
            errors[key] = errors.get(key, 0) + 1
    summary = {
        "episodes_on_disk": dataset.get("total_episodes", 0),
        "episodes_saved_by_recorder": len(saved),
        "episodes_complete": len(complete),
        "episodes_interrupted_kept": len(saved) - len(complete),
        "episodes_lost": len(dataset.get("lost", [])),
        "episodes_corrupted": len(dataset.get("corrupted", [])),
        "episodes_unexpected": len(dataset.get("unexpected", [])),
        "dataset_problems": dataset.get("dataset_problems", []),
        "leftover_temp_files": dataset.get("leftover_temp_files", 0),
        "episode_length_min": min(lengths) if lengths else None,
        "episode_length_max": max(lengths) if lengths else None,
        "faults_planned": soak.faults_planned,
        "faults_done": soak.faults_done,
        "fault_kinds": {k: sum(f["kind"] == k for f in faults) for k in ("kill", "stall")},
        "fault_errors": [f["error"] for f in faults if f.get("error")],
        "faults": faults,
        "sessions": len(soak.sessions),
        "sessions_hung": sum(s.hung for s in soak.sessions),
        "session_errors": errors,
        "unplanned_bridge_exits": soak.unplanned_bridge_exits,
        "episode_attempts": soak.attempts,
        "frames_saved": sum(len(e.frames) for e in saved),
        "frames_discarded": sum(s.discarded_frames for s in sessions),
        "frames_never_executed": len(frames["never_executed"]),
        "frames_never_executed_in_complete_episodes": len(frames["never_executed_in_complete_episodes"]),
        "frames_captured_during_fault": len(frames["captured_during_fault"]),
        "frame_details": frames,
        "max_frame_gap_s": max(gaps) if gaps else None,
        "command_confirm_ms": {
            "p50": 1000 * checks.percentile(confirm, 50) if confirm else None,
            "p99": 1000 * checks.percentile(confirm, 99) if confirm else None,
            "max": 1000 * max(confirm) if confirm else None,
        },
        "commands": bridge_view,
        "watchdog_s": watchdog_s,
        "recorder_rss_per_session": [summarize_rss(s.rss_mb) for s in sessions if s.rss_mb],
        "bridge_rss_mb": summarize_rss([v for _, _, v in soak.bridge_rss]),
        "host_load_1min": summarize_load([v for _, v in soak.host_load]),
        "episode_checks": dataset.get("episodes", []),
        "session_results": [vars(s) for s in soak.sessions],
    }
    return summary, sessions


def recording_rows(report: dict[str, Any]) -> list[tuple[str, Any]]:
    """The table rows shared by the record and rollout soaks."""
    c = report["commands"]
    age_max = c["command_age_max_ms"]
    gap = report["max_frame_gap_s"]
    return [
        ("episodes on disk / target", f"{report['episodes_on_disk']} / {report['episodes_target']}"),
        (
            "complete / interrupted (kept by LeRobot)",
            f"{report['episodes_complete']} / {report['episodes_interrupted_kept']}",
        ),
        ("episodes lost", report["episodes_lost"]),
        ("episodes corrupted", report["episodes_corrupted"]),
        (
            "half-written / unexpected episodes",
            report["episodes_unexpected"] + len(report["dataset_problems"]),
        ),
        ("leftover temp files", report["leftover_temp_files"]),
        (
            "complete episode length (frames)",
            f"{report['episode_length_min']}..{report['episode_length_max']}",
        ),
        (
            "faults done / planned (kill, stall)",
            f"{report['faults_done']} / {report['faults_planned']} ({report['fault_kinds']['kill']}, {report['fault_kinds']['stall']})",
        ),
        ("sessions (hung)", f"{report['sessions']} ({report['sessions_hung']})"),
        ("session errors", ", ".join(f"{k} x{v}" for k, v in report["session_errors"].items()) or "-"),
        (
            "frames saved / discarded with their episode",
            f"{report['frames_saved']} / {report['frames_discarded']}",
        ),
        (
            "saved frames whose command never reached the arm (in complete episodes)",
            f"{report['frames_never_executed']} ({report['frames_never_executed_in_complete_episodes']})",
        ),
        ("send_action's wait for the bridge's ack p50 / p99 / max", _ms(report["command_confirm_ms"])),
        ("saved frames captured while the bridge was down/frozen", report["frames_captured_during_fault"]),
        ("longest wall-clock gap between saved frames", "-" if gap is None else f"{gap * 1000:.0f} ms"),
        ("commands executed (dropped as stale)", f"{c['commands_executed']} ({c['commands_dropped_stale']})"),
        ("oldest command executed", "-" if age_max is None else f"{age_max:.1f} ms"),
        ("longest time on a target older than the watchdog", f"{c['stale_acting_max_s'] * 1000:.1f} ms"),
        ("watchdog window", f"{report['watchdog_s'] * 1000:.0f} ms"),
        ("bridge RSS first -> last", rss_text(report["bridge_rss_mb"])),
        ("host load average (1 min) min / median / max", _load_text(report["host_load_1min"])),
    ]


def _ms(stats: dict[str, float | None]) -> str:
    if stats["p50"] is None:
        return "-"
    return f"{stats['p50']:.1f} / {stats['p99']:.1f} / {stats['max']:.1f} ms"


def _load_text(load: dict[str, float] | None) -> str:
    return "-" if not load else f"{load['min']:.1f} / {load['median']:.1f} / {load['max']:.1f}"


def print_rows(title: str, rows: list[tuple[str, Any]]) -> None:
    width = max(len(k) for k, _ in rows)
    print(title)
    for key, value in rows:
        print(f"  {key:<{width}}  {value}")


def run_settings(args: argparse.Namespace) -> dict[str, Any]:
    """The ``settings`` (the script's arguments) and ``machine`` entries every soak report starts with."""
    return {
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "machine": {"platform": platform.platform(), "python": platform.python_version()},
    }


def run_soak_script(
    argv: list[str] | None,
    build_parser: Callable[[], argparse.ArgumentParser],
    run: Callable[[argparse.Namespace], dict[str, Any]],
    print_table: Callable[[dict[str, Any]], None],
) -> dict[str, Any]:
    """A soak script's ``main``: parse, run, print the table, write the JSON report to ``--output``."""
    args = build_parser().parse_args(argv)
    report = run(args)
    print_table(report)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(report, indent=1))
    print(f"wrote {args.output}")
    return report
