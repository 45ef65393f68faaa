"""What the soak runs assert, from three logs and the dataset on disk.

- the probe's events (``tools.soak.probe``): what the recording process observed, sent, recorded
  and saved, per session (one LeRobot process; a fault ends it and the next one resumes);
- the bridge's ``--event-log``: every command it executed or dropped, with its age, and every hold;
- the fault records (``tools.soak.faults``): when the bridge was down or frozen;
- the dataset, read back with LeRobot's own ``LeRobotDataset``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    """The JSON lines of ``path`` (a missing file is empty; a line cut short by a kill is skipped)."""
    path = Path(path)
    if not path.exists():
        return []
    rows = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


# ---- the probe's view ---------------------------------------------------------------------------------


@dataclass
class ProbeFrame:
    """One ``add_frame`` and the observation / command of the same control tick."""

    t: float
    episode: int
    index: int
    state: list[float] | None
    action: list[float] | None
    obs_t: float | None = None  # when get_observation returned
    state_received: float | None = None  # when the state it used arrived from the bridge
    seq: int | None = None  # the command sent in this tick (None: send_action sent nothing)
    sid: str | None = None  # the bridge-client session that sent it
    confirm_s: float | None = None  # from sending the command to the bridge's ack of it


@dataclass
class ProbeEpisode:
    session: int
    episode: int
    frames: list[ProbeFrame]
    saved_at: float
    interrupted: bool  # saved while an exception was propagating (LeRobot's rollout keeps such episodes)


@dataclass
class Session:
    index: int
    pid: int | None
    start: float
    end: float | None = None
    error: str | None = None
    sids: list[str] = field(default_factory=list)
    episodes: list[ProbeEpisode] = field(default_factory=list)
    discarded_frames: int = 0  # frames recorded into an episode that was never saved
    resets: list[dict[str, Any]] = field(default_factory=list)
    selects: list[dict[str, Any]] = field(default_factory=list)
    policy_events: list[tuple[str, dict[str, Any]]] = field(default_factory=list)
    send_errors: list[str] = field(default_factory=list)
    rss_mb: list[float] = field(default_factory=list)


def parse_probe(events: list[dict[str, Any]]) -> list[Session]:
    """Group the probe's events into sessions, episodes and frames."""
    sessions: list[Session] = []
    current: Session | None = None
    buffer: list[ProbeFrame] = []
    last_obs: dict[str, Any] | None = None
    last_send: dict[str, Any] | None = None
    sid: str | None = None

    def close() -> None:
        if current is not None:
            current.discarded_frames += len(buffer)

    for ev in events:
        kind = ev["event"]
        if kind == "session":
            close()
            current = Session(len(sessions), ev.get("pid"), ev["t"])
            sessions.append(current)
            buffer, last_obs, last_send, sid = [], None, None, None
            continue
        if current is None:
            continue
        if kind == "connect":
            sid = ev.get("sid")
            if sid:
                current.sids.append(sid)
        elif kind == "obs":
            last_obs, last_send = ev, None
        elif kind == "send":
            last_send = ev
        elif kind == "send_error":
            current.send_errors.append(ev["error"])
        elif kind == "frame":
            frame = ProbeFrame(
                ev["t"], ev["episode"], ev["index"], ev.get("state"), ev.get("action"), sid=sid
            )
            if last_obs is not None:
                frame.obs_t, frame.state_received = last_obs["t"], last_obs.get("state_received")
            if last_send is not None:
                frame.seq, frame.confirm_s = last_send["seq"], last_send.get("confirm_s")
            buffer.append(frame)
        elif kind == "save":
            current.episodes.append(
                ProbeEpisode(current.index, ev["episode"], buffer, ev["t"], bool(ev.get("during_exception")))
            )
            if ev.get("rss_mb") is not None:
                current.rss_mb.append(ev["rss_mb"])
            buffer = []
        elif kind == "clear":
            current.discarded_frames += len(buffer)
            buffer = []
        elif kind in ("reset", "select"):
            (current.resets if kind == "reset" else current.selects).append(ev)
            current.policy_events.append((kind, ev))
        elif kind == "exit":
            current.end, current.error = ev["t"], ev.get("error")
    close()
    return sessions


def saved_episodes(sessions: list[Session]) -> list[ProbeEpisode]:
    return [episode for session in sessions for episode in session.episodes]


# ---- the dataset --------------------------------------------------------------------------------------


@dataclass
class EpisodeCheck:
    index: int
    length: int
    status: str  # "ok" or what is wrong
    interrupted: bool = False


def check_dataset(
    repo_id: str, root: Path, expected: list[ProbeEpisode], load_frames: bool = True
) -> dict[str, Any]:
    """Read the dataset back with ``LeRobotDataset`` and hold every episode against the probe's record.

    An episode is ``ok`` when its rows are exactly one contiguous block of the length its metadata says,
    ``frame_index`` runs 0..n-1, ``timestamp`` is ``frame_index / fps`` (so strictly increasing), the state
    and action are finite and bit-equal to what the recording process handed to ``add_frame``, and (with
    ``load_frames``) every frame, images included, decodes. ``lost``: saved by the recording process but
    not on disk; ``unexpected``: on disk but never saved by it (e.g. a half-written leftover).
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    report: dict[str, Any] = {"episodes": [], "lost": [], "unexpected": [], "corrupted": []}
    dataset = LeRobotDataset(repo_id, root=root, video_backend="pyav")
    meta = dataset.meta
    fps = meta.fps
    columns = ["episode_index", "frame_index", "timestamp", "index", "observation.state", "action"]
    table = dataset.hf_dataset.select_columns(columns).with_format("numpy")[:]
    rows = {key: np.asarray(table[key]) for key in columns}
    report["total_episodes"], report["total_frames"] = meta.total_episodes, meta.total_frames
    problems_total: list[str] = []
    if len(rows["index"]) != meta.total_frames:
        problems_total.append(f"{len(rows['index'])} rows on disk, info.json says {meta.total_frames}")
    if not np.array_equal(rows["index"], np.arange(len(rows["index"]))):
        problems_total.append("the global index is not 0..N-1 in order")
    on_disk = sorted({int(e) for e in rows["episode_index"]})
    listed = list(range(meta.total_episodes))
    if on_disk != listed:
        problems_total.append(
            f"episodes with rows {on_disk[:5]}... differ from the metadata's 0..{len(listed) - 1}"
        )
    report["dataset_problems"] = problems_total

    for episode in listed:
        info = meta.episodes[episode]
        length = int(info["length"])
        start, stop = int(info["dataset_from_index"]), int(info["dataset_to_index"])
        problems = []
        mask = rows["episode_index"] == episode
        where = np.flatnonzero(mask)
        if len(where) != length or stop - start != length:
            problems.append(f"{len(where)} rows, metadata length {length}, range {start}:{stop}")
        elif not np.array_equal(where, np.arange(start, stop)):
            problems.append("rows are not the contiguous block the metadata names")
        else:
            frame_index = rows["frame_index"][where]
            timestamps = rows["timestamp"][where].astype(np.float64)
            if not np.array_equal(frame_index, np.arange(length)):
                problems.append("frame_index is not 0..n-1")
            if length > 1 and not np.all(np.diff(timestamps) > 0):
                problems.append("timestamps are not strictly increasing")
            if not np.allclose(timestamps, np.arange(length) / fps, atol=1e-4):
                problems.append(f"timestamps are not frame_index / {fps}")
            state, action = rows["observation.state"][where], rows["action"][where]
            if not (np.isfinite(state).all() and np.isfinite(action).all()):
                problems.append("non-finite state or action")
            if episode < len(expected):
                probe = expected[episode]
                if len(probe.frames) != length:
                    problems.append(
                        f"the recording process saved {len(probe.frames)} frames, the dataset has {length}"
                    )
                else:
                    want_state = np.asarray([f.state for f in probe.frames], dtype=np.float32)
                    want_action = np.asarray([f.action for f in probe.frames], dtype=np.float32)
                    if not np.array_equal(state.astype(np.float32), want_state):
                        problems.append("observation.state differs from what was recorded")
                    if not np.array_equal(action.astype(np.float32), want_action):
                        problems.append("action differs from what was recorded")
        if not problems and load_frames:
            try:
                for i in range(start, stop):
                    item = dataset[i]
                    for key in meta.camera_keys:
                        image = item[key]
                        if not bool(np.isfinite(image.numpy()).all()):
                            raise ValueError(f"{key} of frame {i} is not finite")
            except Exception as e:  # a frame that cannot be decoded is a corrupted episode
                problems.append(f"frame {i} does not load: {type(e).__name__}: {e}")
        interrupted = episode < len(expected) and expected[episode].interrupted
        check = EpisodeCheck(episode, length, "ok" if not problems else "; ".join(problems), interrupted)
        report["episodes"].append(check.__dict__)
        if problems:
            report["corrupted"].append(episode)
        if episode >= len(expected):
            report["unexpected"].append(episode)
    report["lost"] = list(range(meta.total_episodes, len(expected)))
    leftovers = sorted(str(p.relative_to(root)) for p in (Path(root) / "images").rglob("*") if p.is_file())
    report["leftover_temp_files"] = len(leftovers)
    return report


# ---- the bridge's view ----------------------------------------------------------------------------------


def _minus_windows(start: float, end: float, windows: list[tuple[float, float]]) -> float:
    """Length of [start, end] outside the given windows (times the bridge was frozen)."""
    if end <= start:
        return 0.0
    total = end - start
    for w_start, w_end in windows:
        overlap = min(end, w_end) - max(start, w_start)
        if overlap > 0:
            total -= overlap
    return max(0.0, total)


def bridge_report(
    bridge_events: list[dict[str, Any]], faults: list[dict[str, Any]], default_window_s: float
) -> dict[str, Any]:
    """Ages of the commands the arm executed, commands dropped as stale, holds, and the longest time the
    arm tracked a target older than its session's window (the plugin's watchdog window), not counting
    time the bridge was frozen (a paused sim arm does not move)."""
    kills = {f["pid"]: f["start"] for f in faults if f["kind"] == "kill" and f.get("pid") is not None}
    frozen = [(f["start"], f["end"] or f["start"]) for f in faults if f["kind"] == "stall"]
    processes: list[list[dict[str, Any]]] = []
    for ev in bridge_events:
        if ev["event"] == "start" or not processes:
            processes.append([])
        processes[-1].append(ev)
    windows: dict[str, float] = {}
    applied: set[tuple[str, int]] = set()
    ages: list[float] = []
    dropped: list[dict[str, Any]] = []
    holds: dict[str, int] = {}
    stale_acting = 0.0
    worst: dict[str, Any] | None = None
    for events in processes:
        pid = events[0].get("pid") if events[0]["event"] == "start" else None
        end_of_process = kills.get(pid, events[-1]["t"])
        for i, ev in enumerate(events):
            kind = ev["event"]
            if kind == "hello":
                windows[ev["sid"]] = ev["max_command_age_s"]
            elif kind == "hold":
                why = ev["why"].split(":")[0].split(" 0")[0].split(" 1")[0]
                holds[why] = holds.get(why, 0) + 1
            elif kind == "command" and not ev["applied"]:
                dropped.append(ev)
            elif kind == "command":
                applied.add((ev["sid"], ev["seq"]))
                ages.append(ev["age"])
                window = windows.get(ev["sid"], default_window_s)
                sent = ev["t"] - ev["age"]
                until = next(
                    (e["t"] for e in events[i + 1 :] if e["event"] in ("command", "hold", "stop")),
                    end_of_process,
                )
                stale = _minus_windows(max(ev["t"], sent + window), until, frozen)
                if stale > stale_acting:
                    stale_acting = stale
                    worst = {
                        "sid": ev["sid"],
                        "seq": ev["seq"],
                        "sent": sent,
                        "until": until,
                        "window_s": window,
                    }
    return {
        "bridge_processes": len(processes),
        "commands_executed": len(ages),
        "command_age_p50_ms": 1000 * float(np.median(ages)) if ages else None,
        "command_age_max_ms": 1000 * max(ages) if ages else None,
        "commands_dropped_stale": len(dropped),
        "dropped_age_max_ms": 1000 * max(e["age"] for e in dropped) if dropped else None,
        "holds": holds,
        "stale_acting_max_s": stale_acting,
        "stale_acting_worst": worst,
        "applied": applied,
    }


def unanswered_frames(
    episodes: list[ProbeEpisode], applied: set[tuple[str, int]], faults: list[dict[str, Any]]
) -> dict[str, Any]:
    """Saved frames whose command the arm never executed (the bridge was gone, frozen or dropped it as
    stale), by the bridge's own event log, not by what the plugin believed; those of them in complete
    (not interrupted) episodes; and saved frames captured while the bridge was down or frozen."""
    windows = [(f["start"], f["end"] or f["start"], f["kind"]) for f in faults]
    never_executed, during_fault = [], []
    for episode in episodes:
        for frame in episode.frames:
            where = {"episode": episode.episode, "index": frame.index, "interrupted": episode.interrupted}
            if frame.seq is not None and (frame.sid, frame.seq) not in applied:
                never_executed.append(where)
            t = frame.obs_t if frame.obs_t is not None else frame.t
            for start, end, kind in windows:
                if start < t < end:
                    during_fault.append({**where, "fault": kind})
    return {
        "never_executed": never_executed,
        "never_executed_in_complete_episodes": [f for f in never_executed if not f["interrupted"]],
        "captured_during_fault": during_fault,
    }


def observer_report(sessions: list[Session]) -> dict[str, Any]:
    """fbwm observer resets: every reset clears the belief, and the first chunk after each reset (so the
    first of every session, i.e. after every fault) starts from one observed latent."""
    resets = sum(len(s.resets) for s in sessions)
    not_cleared = sum(1 for s in sessions for r in s.resets if not r.get("cleared"))
    carried_over: list[dict[str, Any]] = []
    fresh_starts = 0
    for session in sessions:
        after_reset = True  # a new process: nothing can have been observed yet
        for kind, ev in session.policy_events:
            if kind == "reset":
                after_reset = True
            elif after_reset:
                after_reset = False
                if ev["observed"] == 1:
                    fresh_starts += 1
                else:
                    carried_over.append({"session": session.index, "observed": ev["observed"], "t": ev["t"]})
    return {
        "resets": resets,
        "resets_not_cleared": not_cleared,
        "episode_starts_checked": fresh_starts + len(carried_over),
        "belief_carried_over": carried_over,
    }


def percentile(values: list[float], q: float) -> float | None:
    if not values:
        return None
    return float(np.percentile(np.asarray(values, dtype=np.float64), q))


def finite_or_none(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else x
