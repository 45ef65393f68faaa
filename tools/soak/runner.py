"""Run a LeRobot recording CLI session after session against the sim bridge while faults strike it.

Each session is one process (``python -m tools.soak.probe -- lerobot-record|lerobot-rollout ...``),
as a person runs it: it records until a fault ends it (LeRobot's record and rollout loops stop at the
first robot error), and the next session resumes the same dataset with ``--resume=true``, once the bridge
answers again, asking for the episodes still missing. Faults strike at the planned offsets after the
planned episode attempts (:func:`tools.soak.faults.make_plan`).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from lerobot_fbwm.robot.loopback import SimBridgeProcess
from lerobot_fbwm.robot.protocol import write_keys
from tools.soak.faults import FaultInjector, FaultSpec, make_plan
from tools.soak.probe import rss_mb

# The checkout holding tools/ (the harness is not installed with the plugin).
REPO_ROOT = Path(__file__).resolve().parents[2]


class EventTail:
    """Reads the JSON lines appended to a file since the last call."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._offset = self.path.stat().st_size if self.path.exists() else 0
        self._partial = ""

    def read(self) -> list[dict[str, Any]]:
        if not self.path.exists():
            return []
        with open(self.path, encoding="utf-8") as f:
            f.seek(self._offset)
            text = f.read()
            self._offset = f.tell()
        lines = (self._partial + text).split("\n")
        self._partial = lines.pop()  # an incomplete last line waits for the rest
        out = []
        for line in lines:
            if line.strip():
                try:
                    out.append(json.loads(line))
                except json.JSONDecodeError:
                    continue
        return out


class PeriodicSampler:
    """Calls ``_sample()`` every ``period_s`` in a thread; keeps ``(t, *row)`` of every row it returns."""

    def __init__(self, period_s: float = 1.0) -> None:
        self.period_s = period_s
        self.samples: list[tuple[Any, ...]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _sample(self) -> tuple[Any, ...] | None:
        raise NotImplementedError

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            row = self._sample()
            if row is not None:
                self.samples.append((time.time(), *row))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


class RssSampler(PeriodicSampler):
    """A process's resident memory, ``samples`` = (t, pid, MiB) (``pid`` may change)."""

    def __init__(self, pid: Callable[[], int | None], period_s: float = 1.0) -> None:
        self._pid = pid
        super().__init__(period_s)

    def _sample(self) -> tuple[int, float] | None:
        pid = self._pid()
        value = rss_mb(pid) if pid is not None else None
        return None if value is None else (pid, value)


class LoadSampler(PeriodicSampler):
    """The host's 1-minute load average, ``samples`` = (t, load): how busy the machine was."""

    def _sample(self) -> tuple[float]:
        return (os.getloadavg()[0],)


@contextlib.contextmanager
def cpu_hog(processes: int, nice: int = 0) -> Iterator[list[subprocess.Popen]]:
    """``processes`` busy-looping processes beside the block (a CPU-bound neighbour, like
    ``stress-ng --cpu N``), under ``nice -n nice``; killed when the block ends. Yields them."""
    cmd = [sys.executable, "-c", "while True: pass"]
    if nice:
        cmd = ["nice", "-n", str(nice), *cmd]
    hogs = [subprocess.Popen(cmd) for _ in range(processes)]
    try:
        yield hogs
    finally:
        for hog in hogs:
            hog.kill()
        for hog in hogs:
            hog.wait()


# LeRobot's start-up until the robot connects: 155-185 s measured at a load average of 9-12 on 2 cores
# (imports, the dataset, the policy), 5-20 s on an idle machine.
STARTUP_TIMEOUT_S = 600.0


def session_deadline(
    started: float, connected_at: float | None, session_timeout_s: float, startup_timeout_s: float
) -> float:
    """When a session counts as hung: ``startup_timeout_s`` after its process ``started`` while its robot
    has not connected, else ``session_timeout_s`` after it connected (both ``time.monotonic()``)."""
    if connected_at is None:
        return started + startup_timeout_s
    return connected_at + session_timeout_s


@dataclass
class SessionResult:
    index: int
    resume: bool
    episodes_asked: int
    returncode: int | None
    seconds: float
    hung: bool = False
    error_tail: str = ""


@dataclass
class SoakRun:
    """What the loop did; the checks read the logs it names."""

    sessions: list[SessionResult] = field(default_factory=list)
    attempts: int = 0
    faults_planned: int = 0
    faults_done: int = 0
    unplanned_bridge_exits: int = 0
    bridge_rss: list[tuple[float, int, float]] = field(default_factory=list)
    host_load: list[tuple[float, float]] = field(default_factory=list)  # (t, 1-minute load average)
    seconds: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "bridge_rss": None, "host_load": None}


def _error_tail(log: Path, n: int = 1500) -> str:
    text = log.read_text(errors="replace") if log.exists() else ""
    lines = [line for line in text.splitlines() if "Error" in line or "Traceback" in line or "raise" in line]
    return "\n".join(lines[-6:])[-n:]


def run_soak(
    bridge: SimBridgeProcess,
    injector: FaultInjector,
    plan: list[FaultSpec],
    events_path: Path,
    make_argv: Callable[[bool, int], list[str]],
    remaining: Callable[[], int],
    resume_possible: Callable[[], bool],
    log_dir: Path,
    session_timeout_s: Callable[[int], float],
    max_sessions: int,
    nice: int = 0,
    on_session_end: Callable[[SessionResult], None] | None = None,
    env: dict[str, str] | None = None,
    startup_timeout_s: float = STARTUP_TIMEOUT_S,
) -> SoakRun:
    """Run sessions until ``remaining()`` is 0 (or ``max_sessions``), injecting ``plan`` on the way.

    ``make_argv(resume, episodes)`` builds the CLI's argv (starting with ``lerobot-record`` or
    ``lerobot-rollout``); ``resume_possible()`` says whether the dataset exists yet; ``env`` is added to
    the sessions' environment. A session hangs when its robot has not connected ``startup_timeout_s``
    after the process started (LeRobot's imports, dataset and policy loading), or has not ended
    ``session_timeout_s(episodes)`` after the robot connected: the episodes' own clock starts there, so a
    slow start on a loaded host is not taken for a hang in the recording.
    """
    run = SoakRun(faults_planned=len(plan))
    pending = sorted(plan, key=lambda s: s.attempt)
    due: list[tuple[float, FaultSpec]] = []
    started = time.monotonic()
    sampler = RssSampler(lambda: bridge.pid if bridge.is_running() else None)
    load = LoadSampler(period_s=2.0)
    tail = EventTail(events_path)
    # The probe runs as ``python -m tools.soak.probe``: the checkout's root goes on the sessions' path so
    # that it resolves whatever the caller's working directory.
    path = os.pathsep.join(p for p in (str(REPO_ROOT), os.environ.get("PYTHONPATH")) if p)
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": path, **(env or {})}

    connected: list[float] = []  # when the running session's robot connected (monotonic)

    def poll_events() -> None:
        for ev in tail.read():
            if ev["event"] == "connect":
                connected.append(time.monotonic())
            if ev["event"] == "frame" and ev["index"] == 0:  # a new episode attempt starts recording
                while pending and pending[0].attempt == run.attempts:
                    spec = pending.pop(0)
                    due.append((time.monotonic() + spec.offset_s, spec))
                run.attempts += 1

    def fire_due() -> None:
        if due and not injector.busy and time.monotonic() >= due[0][0]:
            _, spec = due.pop(0)
            injector.inject(spec)
            run.faults_done += 1

    try:
        for index in range(max_sessions):
            left = remaining()
            if left <= 0:
                break
            injector.wait()  # the bridge answers again before a person restarts the recording
            if not bridge.is_running():
                run.unplanned_bridge_exits += 1
                bridge.start(injector.ready_timeout_s)
            resume = resume_possible()
            argv = make_argv(resume, left)
            log = log_dir / f"session_{index:03d}.log"
            cmd = [sys.executable, "-m", "tools.soak.probe", f"--events={events_path}", "--", *argv]
            if nice:
                cmd = ["nice", "-n", str(nice), *cmd]
            t0 = time.monotonic()
            with open(log, "wb") as out:
                proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env)
            hung = False
            connected.clear()
            while proc.poll() is None:
                poll_events()
                fire_due()
                connected_at = connected[0] if connected else None
                if time.monotonic() > session_deadline(
                    t0, connected_at, session_timeout_s(left), startup_timeout_s
                ):
                    hung = True
                    proc.send_signal(signal.SIGINT)  # what a person does first: Ctrl-C
                    try:
                        proc.wait(timeout=30)
                    except subprocess.TimeoutExpired:
                        proc.kill()
                        proc.wait()
                    break
                time.sleep(0.05)
            poll_events()
            result = SessionResult(index, resume, left, proc.returncode, time.monotonic() - t0, hung)
            if proc.returncode != 0:
                result.error_tail = _error_tail(log)
            run.sessions.append(result)
            if on_session_end is not None:
                on_session_end(result)
            # Faults due while no session runs (e.g. the last one ended early) still strike: the next
            # session then connects to a bridge that is down or frozen.
            while due and remaining() > 0:
                fire_due()
                if not due:
                    break
                time.sleep(0.05)
        injector.wait()
    finally:
        sampler.stop()
        load.stop()
        run.bridge_rss, run.host_load = sampler.samples, load.samples
        run.seconds = time.monotonic() - started
    return run


def bridge_soak(
    args: Any,
    logs: Path,
    make_argv: Callable[[SimBridgeProcess, bool, int], list[str]],
    remaining: Callable[[], int],
    resume_possible: Callable[[], bool],
    base_timeout_s: float,
    threads_env: dict[str, str] | None = None,
) -> tuple[SoakRun, list[FaultSpec]]:
    """A record or rollout soak: the sim bridge, the seeded fault plan of ``args`` (``seed``, ``faults``,
    ``episodes``, ``episode_time_s``, ``stall_s``, ``downtime_s``, ``image_size``, ``nice``) and the
    sessions of ``make_argv(bridge, resume, episodes)`` until ``remaining()`` is 0, with ``cpu_hog``
    busy processes beside them (at the sessions' niceness)."""
    # CURVE keys on, as on a real robot: the robot gets them as options, the scripted teleop from the env.
    bridge = SimBridgeProcess(
        f"--sim-image-size={args.image_size}x{args.image_size}",
        f"--sim-seed={args.seed}",
        log_path=logs / "bridge.log",
        event_log=logs / "bridge_events.jsonl",
        keys=write_keys(logs / "keys"),
    )
    plan = make_plan(
        args.seed, args.faults, max(1, args.episodes - 1), args.episode_time_s, args.stall_s, args.downtime_s
    )
    injector = FaultInjector(bridge, logs / "faults.jsonl")
    per_episode_s = args.episode_time_s * 3 + 10  # a loaded 2-core machine saves slowly
    with cpu_hog(args.cpu_hog, args.nice):
        bridge.start(injector.ready_timeout_s)
        try:
            soak = run_soak(
                bridge,
                injector,
                plan,
                logs / "probe.jsonl",
                lambda resume, n: [*make_argv(bridge, resume, n), *bridge.robot_flags()],
                remaining=remaining,
                resume_possible=resume_possible,
                log_dir=logs,
                session_timeout_s=lambda n: base_timeout_s + n * per_episode_s,
                max_sessions=args.faults + 10,
                nice=args.nice,
                env={**(threads_env or {}), **bridge.client_env()},
            )
        finally:
            bridge.stop()
    return soak, plan
