"""Run a LeRobot CLI with a probe that logs what the robot, the dataset and the policy do.

    python -m tools.soak.probe --events=EVENTS.jsonl -- lerobot-record --robot.type=r1lite_follower ...
    python -m tools.soak.probe --events=EVENTS.jsonl -- lerobot-rollout --policy.path=... ...

The CLI is LeRobot's own ``main()`` (plugin discovery included); the probe only wraps methods to observe
them, and never changes what they do or return. Events (one JSON object per line, appended and flushed at
once, so a crash loses nothing already logged; ``t`` is ``time.time()``):

==============  ======================================================================================
``session``     ``pid``, ``argv``
``connect``     the robot connected: ``sid`` (its bridge-client sender id), ``watchdog_s``
``obs``         ``get_observation`` returned: ``state_received`` (wall time the state arrived),
                ``state_stamp`` (the bridge's sample time), ``cmd_seq`` (last command the state reflects)
``send``        ``send_action`` sent command ``seq`` and the bridge confirmed it; ``state_age`` of the state
                the safety checks used, ``confirm_s`` from the send to the bridge's ``ack``
``send_error``  ``send_action`` raised ``error``
``frame``       ``add_frame``: ``episode``, ``index``, ``state`` / ``action`` (the values given to LeRobot)
``save``        ``save_episode`` done: ``episode``, ``length``, ``during_exception`` (saved by a ``finally``
                while an exception propagated), ``rss_mb``; ``save_error``: it raised (``error``)
``clear``       ``clear_episode_buffer`` (a discarded episode)
``reset``       the fbwm policy was reset: ``held`` = latents its observer held just before
``select``      ``select_action`` returned: ``observed`` = latents the observer holds now
``exit``        the CLI returned (``error``: null) or raised (``error``: its type and message)
==============  ======================================================================================
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

CLIS = {
    "lerobot-record": "lerobot.scripts.lerobot_record",
    "lerobot-rollout": "lerobot.scripts.lerobot_rollout",
}


class EventWriter:
    """Thread-safe JSON-lines writer, flushed per line."""

    def __init__(self, path: Path) -> None:
        self._file = open(path, "a", buffering=1, encoding="utf-8")  # noqa: SIM115
        self._lock = threading.Lock()

    def write(self, event: str, **fields: Any) -> None:
        line = json.dumps({"event": event, "t": time.time(), **fields})
        with self._lock:
            self._file.write(line + "\n")


def rss_mb(pid: int | str = "self") -> float | None:
    """Resident memory of a process in MiB (Linux ``/proc``), None when unavailable."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _wall(monotonic_time: float) -> float:
    """A ``time.monotonic()`` instant on the wall clock (``time.time()``)."""
    return time.time() - (time.monotonic() - monotonic_time)


def _wrap(owner: type, name: str, make: Callable[[Callable], Callable]) -> None:
    original = getattr(owner, name)
    wrapped = make(original)
    wrapped.__wrapped__ = original
    setattr(owner, name, wrapped)


def _vector(value: Any) -> list[float] | None:
    try:
        import numpy as np

        return [float(x) for x in np.asarray(value, dtype=np.float64).reshape(-1)]
    except (TypeError, ValueError):
        return None


def install(events: EventWriter) -> None:
    """Wrap the robot, the dataset writer and (when importable) the fbwm policy."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_fbwm.robot.links import ZmqLink
    from lerobot_fbwm.robot.r1lite_follower import R1LiteFollower

    def connect(original):
        def probe(self, *args, **kwargs):
            result = original(self, *args, **kwargs)
            client = getattr(self.link, "_client", None)
            sid = client._encoder.sid if client is not None else None
            events.write("connect", sid=sid, watchdog_s=self.config.watchdog_timeout_s)
            return result

        return probe

    def fresh_state(original):
        def probe(self):
            state = original(self)
            self._probe_state = state
            return state

        return probe

    def get_observation(original):
        def probe(self):
            obs = original(self)
            state = getattr(self, "_probe_state", None)
            if state is not None:
                events.write(
                    "obs",
                    state_received=_wall(state.received),
                    state_stamp=state.stamp,
                    cmd_seq=state.cmd_seq,
                )
            return obs

        return probe

    def send_targets(original):
        def probe(self, q, gripper):
            start = time.monotonic()
            seq = original(self, q, gripper)  # returns once the bridge confirmed the command
            self._probe_seq, self._probe_confirm_s = seq, time.monotonic() - start
            return seq

        return probe

    def send_action(original):
        def probe(self, action):
            self.link._probe_seq = None
            try:
                sent = original(self, action)
            except Exception as e:
                events.write("send_error", error=f"{type(e).__name__}: {e}")
                raise
            state = getattr(self, "_probe_state", None)
            seq = getattr(self.link, "_probe_seq", None)
            if seq is not None:
                events.write(
                    "send",
                    seq=seq,
                    state_age=None if state is None else time.monotonic() - state.received,
                    confirm_s=getattr(self.link, "_probe_confirm_s", None),
                )
            return sent

        return probe

    _wrap(R1LiteFollower, "connect", connect)
    _wrap(R1LiteFollower, "_fresh_state", fresh_state)
    _wrap(R1LiteFollower, "get_observation", get_observation)
    _wrap(R1LiteFollower, "send_action", send_action)
    _wrap(ZmqLink, "send_targets", send_targets)

    def add_frame(original):
        def probe(self, frame):
            buffer = self.writer.episode_buffer if self.writer is not None else None
            index = buffer["size"] if buffer else 0
            episode = int(buffer["episode_index"]) if buffer else self.meta.total_episodes
            state, action = _vector(frame.get("observation.state")), _vector(frame.get("action"))
            original(self, frame)
            events.write("frame", episode=episode, index=index, state=state, action=action)

        return probe

    def save_episode(original):
        def probe(self, *args, **kwargs):
            buffer = self.writer.episode_buffer if self.writer is not None else None
            length = buffer["size"] if buffer else 0
            episode = self.meta.total_episodes
            try:
                result = original(self, *args, **kwargs)
            except Exception as e:
                events.write("save_error", episode=episode, length=length, error=f"{type(e).__name__}: {e}")
                raise
            # In LeRobot's rollout, a `finally` saves the episode an exception interrupted: flag those.
            in_flight = sys.exc_info()[1]
            events.write(
                "save",
                episode=episode,
                length=length,
                during_exception=None if in_flight is None else f"{type(in_flight).__name__}: {in_flight}",
                rss_mb=rss_mb(),
            )
            return result

        return probe

    def clear_episode_buffer(original):
        def probe(self, *args, **kwargs):
            events.write("clear")
            return original(self, *args, **kwargs)

        return probe

    _wrap(LeRobotDataset, "add_frame", add_frame)
    _wrap(LeRobotDataset, "save_episode", save_episode)
    _wrap(LeRobotDataset, "clear_episode_buffer", clear_episode_buffer)

    try:
        from lerobot_fbwm.policy.modeling_fbwm import FeedbackGuidedDiffusionPolicy
    except ImportError:  # pragma: no cover - the policy is part of the package
        return

    def reset(original):
        def probe(self, *args, **kwargs):
            observer = getattr(self, "observer", None)
            held = observer.num_observed if observer is not None else None
            result = original(self, *args, **kwargs)
            if observer is not None:  # DiffusionPolicy.__init__ resets before the observer exists
                events.write(
                    "reset", held=held, cleared=not observer.initialized and not observer.num_observed
                )
            return result

        return probe

    def select_action(original):
        def probe(self, *args, **kwargs):
            result = original(self, *args, **kwargs)
            events.write("select", observed=self.observer.num_observed)
            return result

        return probe

    _wrap(FeedbackGuidedDiffusionPolicy, "reset", reset)
    _wrap(FeedbackGuidedDiffusionPolicy, "select_action", select_action)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--" not in argv:
        raise SystemExit(
            "usage: python -m tools.soak.probe --events=PATH -- <lerobot-record|lerobot-rollout> ARGS"
        )
    split = argv.index("--")
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--events", required=True, type=Path, help="JSON-lines file the events are appended to"
    )
    args = parser.parse_args(argv[:split])
    cli_argv = argv[split + 1 :]
    if not cli_argv or cli_argv[0] not in CLIS:
        raise SystemExit(f"the command after -- must be one of {sorted(CLIS)}, got {cli_argv[:1]}")
    import importlib

    events = EventWriter(args.events)
    events.write("session", pid=os.getpid(), argv=cli_argv)
    install(events)
    module = importlib.import_module(CLIS[cli_argv[0]])
    sys.argv = cli_argv
    try:
        module.main()
    except BaseException as e:
        events.write("exit", error=f"{type(e).__name__}: {e}")
        raise
    events.write("exit", error=None)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
