"""Seeded bridge faults: kill and restart (a crashed robot computer), pause and resume (a stalled network).

A plan fixes, from one seed, how many faults happen and where: fault ``i`` strikes ``offset_s`` seconds
after the ``attempt``-th episode attempt (counted over the whole run, retries included) started
recording, so it can land mid-episode, while an episode is saved, or as the next session connects. The
injector carries the faults out on a :class:`~lerobot_fbwm.robot.loopback.SimBridgeProcess` in a thread
of its own and records when each one began and ended.
"""

from __future__ import annotations

import json
import random
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from lerobot_fbwm.robot.loopback import SimBridgeProcess

KINDS = ("kill", "stall")


@dataclass
class FaultSpec:
    """One planned fault: ``kind`` ``"kill"`` (SIGKILL, then a restart after ``duration_s``) or ``"stall"``
    (SIGSTOP for ``duration_s``, then SIGCONT), ``offset_s`` after episode attempt ``attempt`` started."""

    kind: str
    attempt: int
    offset_s: float
    duration_s: float


@dataclass
class FaultRecord:
    """What happened: wall-clock ``start`` / ``end`` (bridge answering again), the bridge's ``pid``."""

    kind: str
    start: float
    end: float | None = None
    pid: int | None = None
    duration_s: float = 0.0
    attempt: int = -1
    error: str | None = None


def make_plan(
    seed: int,
    faults: int,
    attempts: int,
    episode_time_s: float,
    stall_s: tuple[float, float] = (0.2, 2.0),
    downtime_s: tuple[float, float] = (0.2, 1.5),
    kinds: tuple[str, ...] = KINDS,
) -> list[FaultSpec]:
    """``faults`` faults over the first ``attempts`` episode attempts (at most one per attempt when
    ``faults <= attempts``), kinds alternating over a seeded shuffle so that both occur."""
    if faults < 0 or attempts <= 0:
        raise ValueError(f"need faults >= 0 and attempts > 0, got faults={faults}, attempts={attempts}")
    if unknown := sorted(set(kinds) - set(KINDS)):
        raise ValueError(f"unknown fault kinds {unknown}; expected some of {KINDS}")
    rng = random.Random(seed)
    if faults <= attempts:
        slots = sorted(rng.sample(range(attempts), faults))
    else:
        slots = sorted(rng.randrange(attempts) for _ in range(faults))
    kind_cycle = [kinds[i % len(kinds)] for i in range(faults)]
    rng.shuffle(kind_cycle)
    plan = []
    for slot, kind in zip(slots, kind_cycle, strict=True):
        # Up to 30 % past the episode's end: the fault may strike while the episode is saved.
        offset = rng.uniform(0.0, 1.3 * episode_time_s)
        low, high = stall_s if kind == "stall" else downtime_s
        plan.append(FaultSpec(kind, slot, round(offset, 3), round(rng.uniform(low, high), 3)))
    return plan


@dataclass
class FaultInjector:
    """Carries out faults on ``bridge`` in a background thread, one at a time."""

    bridge: SimBridgeProcess
    log_path: Path | None = None
    records: list[FaultRecord] = field(default_factory=list)
    # How long a (re)started bridge may take to answer: 24-76 s measured for a restart at a load average
    # of 5-11 on 2 cores (importing mujoco and the plugin), 2-5 s on an idle machine.
    ready_timeout_s: float = 300.0

    def __post_init__(self) -> None:
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    @property
    def busy(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def inject(self, spec: FaultSpec, delay_s: float = 0.0) -> None:
        """Start ``spec`` after ``delay_s`` (in the background); one fault at a time."""
        if self.busy:
            raise RuntimeError("a fault is still in progress")
        self._thread = threading.Thread(target=self._run, args=(spec, delay_s), daemon=True)
        self._thread.start()

    def wait(self, timeout_s: float | None = None) -> None:
        """Block until the fault in progress is over (the bridge answers again); by default at most the
        bridge's ``ready_timeout_s`` and a minute more (the longest downtime or stall)."""
        if timeout_s is None:
            timeout_s = self.ready_timeout_s + 60.0
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                raise TimeoutError(f"the fault in progress did not end within {timeout_s} s")

    def _run(self, spec: FaultSpec, delay_s: float) -> None:
        time.sleep(max(0.0, delay_s))
        record = FaultRecord(spec.kind, time.time(), pid=self.bridge.pid, duration_s=spec.duration_s)
        record.attempt = spec.attempt
        try:
            if spec.kind == "kill":
                self.bridge.kill()
                time.sleep(spec.duration_s)
                self.bridge.start(self.ready_timeout_s)  # returns once the new bridge answers hello
            else:
                self.bridge.pause()
                time.sleep(spec.duration_s)
                self.bridge.resume()
        except Exception as e:  # reported in the run's summary, never swallowed silently
            record.error = f"{type(e).__name__}: {e}"
        record.end = time.time()
        with self._lock:
            self.records.append(record)
        if self.log_path is not None:
            with open(self.log_path, "a", encoding="utf-8") as f:
                f.write(json.dumps(asdict(record)) + "\n")

    def windows(self) -> list[tuple[float, float, str]]:
        """(start, end, kind) of every finished fault."""
        with self._lock:
            return [(r.start, r.end or r.start, r.kind) for r in self.records]
