"""Soak ``lerobot-fbwm-policy-server``: two robot clients connect and disconnect, the server restarts.

    python examples/soak_serving.py [--chunks 2000] [--restarts 2] [--checkpoint DIR] \
        [--output docs/results/soak_serving.json]

The server runs as its own process on 127.0.0.1; the clients are LeRobot's ``RobotClient`` (in this
process, each on its own follower arm with the in-process ``sim`` transport). Seeded from ``--seed``, the
two clients take turns: each connection runs ``--chunks_per_connection`` chunks and disconnects, and
every so often (``--overlap``) the other client connects while the first still runs. ``--restarts`` times,
at evenly spread chunk counts, the server is killed (SIGKILL) mid-connection and started again; the
client that was connected keeps running for ``--after_kill_s`` (what its robot does then is measured)
then against the restarted server until it is refused (LeRobot's client never connects again by itself),
and is then restarted, as a person would. Measured:

- the server's resident memory, sampled every 0.5 s, per server process after ``--warmup_chunks``
  (flat: within +-10 %), and the chunk latency (observation sent -> chunk received, p50 / p99) over the
  first and the last quarter of the chunks;
- every connection starts its own observer (the server's ``fbwm: connection #k observation n`` lines run
  1, 2, 3, ... per connection) and no client ever receives a chunk computed from an observation it did
  not send;
- what a client's robot does after the server died (actions executed after the kill, and when the last)
  and once it is back (told to restart, no action executed).

Without ``--checkpoint`` it records demos and trains a tiny fbwm (one 32x32 ``head`` camera) first.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import random
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from a checkout
    sys.path.insert(0, str(ROOT))

from tools.soak.checkpoint import build_checkpoint, torch_threads_env  # noqa: E402
from tools.soak.probe import rss_mb  # noqa: E402
from tools.soak.report import print_rows, run_settings, run_soak_script  # noqa: E402
from tools.soak.runner import RssSampler  # noqa: E402

OBSERVATION_LINE = re.compile(r"fbwm: connection #(\d+) observation (\d+) \(timestep (-?\d+)\)")
RESET_LINE = re.compile(r"fbwm: observer reset for connection #(\d+) \(observations seen: (\d+)\)")
REFUSED_LINE = re.compile(r"fbwm: refusing (\w+) from")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--chunks", type=int, default=2000, help="chunks the clients receive in total")
    p.add_argument("--restarts", type=int, default=2, help="server kills + restarts, evenly spread")
    p.add_argument("--chunks_per_connection", default="15,45", help="LOW,HIGH chunks a connection runs")
    p.add_argument("--overlap", type=float, default=0.25, help="share of hand-overs where both clients run")
    p.add_argument("--fps", type=int, default=30, help="the clients' control rate")
    p.add_argument("--actions_per_chunk", type=int, default=4)
    p.add_argument("--chunk_size_threshold", type=float, default=0.5)
    p.add_argument("--image_size", type=int, default=32)
    p.add_argument(
        "--cameras", default="head", help="the follower's cameras, comma-separated (as the checkpoint)"
    )
    p.add_argument("--warmup_chunks", type=int, default=30, help="per server process, before RSS is tracked")
    p.add_argument("--after_kill_s", type=float, default=3.0, help="how long a client runs on after a kill")
    p.add_argument(
        "--after_restart_s",
        type=float,
        default=1.0,
        help="how long the old client runs on against the restarted server once it was refused",
    )
    p.add_argument(
        "--checkpoint", type=Path, default=None, help="an fbwm pretrained_model directory (head camera)"
    )
    p.add_argument("--train_steps", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--torch_threads", type=int, default=1, help="torch threads of the child processes (OMP_NUM_THREADS)"
    )
    p.add_argument("--nice", type=int, default=0, help="run the server under nice -n N")
    p.add_argument("--work_dir", type=Path, default=None)
    p.add_argument("--output", type=Path, default=Path("outputs/soak/soak_serving.json"))
    return p


def check_args(args: argparse.Namespace) -> tuple[int, int]:
    problems = []
    try:
        low, high = (int(x) for x in args.chunks_per_connection.split(","))
    except ValueError:
        low, high = 0, -1
    if not 1 <= low <= high:
        problems.append(
            f"--chunks_per_connection must be LOW,HIGH with 1 <= LOW <= HIGH, got {args.chunks_per_connection!r}"
        )
    if args.chunks < 10:
        problems.append(f"--chunks must be >= 10, got {args.chunks}")
    if args.restarts < 0 or not 0 <= args.overlap <= 1:
        problems.append("--restarts must be >= 0 and --overlap in [0, 1]")
    if args.fps <= 0 or args.actions_per_chunk < 2:
        problems.append("--fps must be > 0 and --actions_per_chunk >= 2")
    if not args.cameras or any(not name for name in args.cameras.split(",")):
        problems.append(f"--cameras must name cameras, comma-separated, got {args.cameras!r}")
    if args.checkpoint is not None and not (args.checkpoint / "config.json").is_file():
        problems.append(
            f"--checkpoint {args.checkpoint} has no config.json: pass a pretrained_model directory"
        )
    if args.torch_threads < 1:
        problems.append(f"--torch_threads must be >= 1, got {args.torch_threads}")
    if problems:
        raise SystemExit("soak_serving: " + "; ".join(problems))
    return low, high


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class ServerProcess:
    """``lerobot-fbwm-policy-server`` on 127.0.0.1:``port`` (the same port across restarts)."""

    def __init__(self, work: Path, port: int, fps: int, nice: int, env: dict[str, str] | None = None) -> None:
        self.work, self.port, self.fps, self.nice = work, port, fps, nice
        self.env = env or {}
        self.proc: subprocess.Popen | None = None
        self.logs: list[Path] = []

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None and self.proc.poll() is None else None

    def start(self, timeout_s: float = 120.0) -> None:
        log = self.work / f"server_{len(self.logs)}.log"
        self.logs.append(log)
        argv = [sys.executable, "-m", "lerobot_fbwm.robot.serving", "--host=127.0.0.1", f"--port={self.port}"]
        argv += [f"--fps={self.fps}", "--inference_latency=0", "--obs_queue_timeout=1"]
        if self.nice:
            argv = ["nice", "-n", str(self.nice), *argv]
        env = {**os.environ, "PYTHONUNBUFFERED": "1", **self.env}
        with open(log, "wb") as out:
            self.proc = subprocess.Popen(argv, cwd=self.work, env=env, stdout=out, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(
                    f"the policy server exited ({self.proc.returncode}): {log.read_text()[-2000:]}"
                )
            with socket.socket() as sock:
                if sock.connect_ex(("127.0.0.1", self.port)) == 0:
                    return
            time.sleep(0.2)
        raise TimeoutError(f"the policy server did not listen within {timeout_s} s")

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(timeout=10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.kill()


@dataclass
class Connection:
    """One RobotClient connection, instrumented: observations sent, chunks received, actions executed."""

    name: str
    index: int
    sent: set[float] = field(default_factory=set)
    chunks: list[tuple[float, float]] = field(default_factory=list)  # (received, observation timestamp)
    foreign_chunks: int = 0  # chunks computed from an observation this client never sent
    actions: list[float] = field(default_factory=list)  # times actions reached the robot
    started: float = 0.0
    stopped: float | None = None


class ClientRun:
    """LeRobot's RobotClient with its two threads, on its own in-process sim arm."""

    def __init__(
        self, args: argparse.Namespace, checkpoint: Path, port: int, conn: Connection, seed: int
    ) -> None:
        import grpc
        from lerobot.async_inference.configs import RobotClientConfig
        from lerobot.async_inference.robot_client import RobotClient
        from lerobot.transport import services_pb2_grpc
        from lerobot.transport.utils import grpc_channel_options

        from lerobot_fbwm.robot.config_r1lite_follower import R1LiteCameraConfig, R1LiteFollowerConfig

        robot = R1LiteFollowerConfig(
            transport="sim",
            cameras={
                name: R1LiteCameraConfig(width=args.image_size, height=args.image_size)
                for name in args.cameras.split(",")
            },
            sim_id=f"soak-{conn.name}-{conn.index}",
            sim_seed=seed,
        )
        config = RobotClientConfig(
            policy_type="fbwm",
            pretrained_name_or_path=str(checkpoint),
            robot=robot,
            actions_per_chunk=args.actions_per_chunk,
            server_address=f"127.0.0.1:{port}",
            fps=args.fps,
            chunk_size_threshold=args.chunk_size_threshold,
        )
        self.conn = conn
        self.client = client = RobotClient(config)
        # Two robot clients on two machines have two connections; in one process gRPC would share one
        # (one peer address for both), so give each client a connection of its own.
        client.channel.close()
        options = grpc_channel_options(initial_backoff=f"{config.environment_dt:.4f}s")
        client.channel = grpc.insecure_channel(
            client.server_address, [*options, ("grpc.use_local_subchannel_pool", 1)]
        )
        client.stub = services_pb2_grpc.AsyncInferenceStub(client.channel)
        send_observation, aggregate = client.send_observation, client._aggregate_action_queues
        send_action = client.robot.send_action

        def recording_send_observation(obs):
            conn.sent.add(obs.get_timestamp())
            return send_observation(obs)

        def recording_aggregate(incoming, *a, **k):
            if incoming:
                stamp = incoming[0].get_timestamp()
                conn.chunks.append((time.time(), stamp))
                if stamp not in conn.sent:
                    conn.foreign_chunks += 1
            return aggregate(incoming, *a, **k)

        def recording_send_action(action):
            conn.actions.append(time.time())
            return send_action(action)

        client.send_observation = recording_send_observation
        client._aggregate_action_queues = recording_aggregate
        client.robot.send_action = recording_send_action
        conn.started = time.time()
        if not client.start():
            raise RuntimeError(f"client {conn.name} could not connect to 127.0.0.1:{port}")
        self.threads = [
            threading.Thread(target=client.receive_actions, daemon=True),
            threading.Thread(target=client.control_loop, kwargs={"task": "soak"}, daemon=True),
        ]
        for thread in self.threads:
            thread.start()

    def stop(self) -> None:
        # Let the control thread finish its tick before RobotClient.stop() disconnects the robot under it.
        self.client.shutdown_event.set()
        self.threads[1].join(timeout=15)
        self.client.stop()
        for thread in self.threads:
            thread.join(timeout=15)
        self.conn.stopped = time.time()


class ErrorCounter(logging.Handler):
    """Counts the robot client's ERROR lines by their gRPC status (UNAVAILABLE, FAILED_PRECONDITION, ...)."""

    def __init__(self) -> None:
        super().__init__(level=logging.ERROR)
        self.counts: dict[str, int] = {}
        self.examples: dict[str, str] = {}
        self.told_to_restart = 0  # "... was restarted after this robot client connected ..."

    def emit(self, record: logging.LogRecord) -> None:
        text = record.getMessage()
        match = re.search(r"StatusCode\.(\w+)", text)
        key = match.group(1) if match else text.split(":")[0][:60]
        if "no client session" in text:
            self.told_to_restart += 1
        self.counts[key] = self.counts.get(key, 0) + 1
        self.examples.setdefault(key, text[:400])


def _pct(values: list[float], q: float) -> float | None:
    if not values:
        return None
    values = sorted(values)
    return values[min(len(values) - 1, int(round(q / 100 * (len(values) - 1))))]


def parse_server_log(text: str) -> dict[str, Any]:
    """Per connection: its reset line and the observer counts of its chunks; refused requests."""
    connections: dict[int, dict[str, Any]] = {}
    for number, seen in RESET_LINE.findall(text):
        connections.setdefault(int(number), {"reset_seen": None, "counts": []})["reset_seen"] = int(seen)
    for number, count, _ in OBSERVATION_LINE.findall(text):
        connections.setdefault(int(number), {"reset_seen": None, "counts": []})["counts"].append(int(count))
    refused: dict[str, int] = {}
    for method in REFUSED_LINE.findall(text):
        refused[method] = refused.get(method, 0) + 1
    return {"connections": connections, "refused": refused}


def run(args: argparse.Namespace) -> dict[str, Any]:
    low, high = check_args(args)
    work = args.work_dir or Path(tempfile.mkdtemp(prefix="soak_serving_"))
    work.mkdir(parents=True, exist_ok=True)
    started = time.time()
    checkpoint = args.checkpoint or build_checkpoint(
        work,
        camera_names=tuple(args.cameras.split(",")),
        image_size=args.image_size,
        train_steps=args.train_steps,
        nice=args.nice,
        torch_threads=args.torch_threads,
    )
    rng = random.Random(args.seed)
    import torch

    torch.set_num_threads(args.torch_threads)  # the clients run in this process
    restart_at = [round(args.chunks * (i + 1) / (args.restarts + 1)) for i in range(args.restarts)]
    server = ServerProcess(work, free_port(), args.fps, args.nice, torch_threads_env(args.torch_threads))
    connections: list[Connection] = []
    kills: list[dict[str, Any]] = []
    overlaps = 0
    errors = ErrorCounter()
    with contextlib.chdir(work):  # LeRobot's async loggers write ./logs
        server.start()
        sampler = RssSampler(lambda: server.pid, period_s=0.5)
        logging.getLogger("robot_client").addHandler(errors)
        server_chunks = [0]  # chunks served by each server process
        server_rss_marks: list[tuple[float, int]] = []  # (time, server process) when warm-up ended
        soak_started = time.time()
        try:
            total = 0
            current: ClientRun | None = None
            names = ["A", "B"]
            turn = 0
            while total < args.chunks:
                name = names[turn % 2]
                conn = Connection(name, len(connections))
                connections.append(conn)
                new = ClientRun(args, checkpoint, server.port, conn, seed=args.seed * 1000 + conn.index)
                if current is not None:  # an overlapping hand-over: both ran for a moment
                    overlaps += 1
                    time.sleep(rng.uniform(0.3, 1.0))
                    current.stop()
                current, turn = new, turn + 1
                quota = rng.randint(low, high)
                before = len(conn.chunks)
                restart_now = False
                while len(conn.chunks) - before < quota and total + len(conn.chunks) - before < args.chunks:
                    served_now = server_chunks[-1] + len(conn.chunks) - before
                    if served_now >= args.warmup_chunks and len(server_rss_marks) < len(server_chunks):
                        server_rss_marks.append((time.time(), len(server_chunks) - 1))  # warm-up over
                    if restart_at and total + len(conn.chunks) - before >= restart_at[0]:
                        restart_now = True
                        break
                    if time.time() - conn.started > 120 + quota:
                        raise TimeoutError(
                            f"connection {conn.index} got only {len(conn.chunks)} chunks in 120 s"
                        )
                    time.sleep(0.02)
                served = len(conn.chunks) - before
                total += served
                server_chunks[-1] += served
                if restart_now:
                    restart_at.pop(0)
                    killed_at = time.time()
                    server.kill()
                    actions_before = len(conn.actions)
                    time.sleep(args.after_kill_s)
                    after = [t for t in conn.actions if t > killed_at]
                    quiet = sum(t > time.time() - 1.0 for t in conn.actions)
                    # The old client runs on: LeRobot's client never connects again by itself.
                    told_before = errors.told_to_restart
                    server.start()
                    restarted_at = time.time()
                    # Its gRPC channel reconnects with backoff (1 s, x1.6, ...): wait until it is told.
                    while errors.told_to_restart == told_before and time.time() - restarted_at < 60:
                        time.sleep(0.1)
                    told_after_s = time.time() - restarted_at
                    time.sleep(args.after_restart_s)
                    kills.append(
                        {
                            "at_chunk": total,
                            "actions_before_kill": actions_before,
                            "actions_after_kill": len(after),
                            "last_action_after_kill_s": (after[-1] - killed_at) if after else 0.0,
                            "actions_in_the_last_second": quiet,
                            "actions_after_restart": sum(t > restarted_at for t in conn.actions),
                            "told_to_restart": errors.told_to_restart - told_before,
                            "told_after_s": told_after_s,
                        }
                    )
                    current.stop()
                    current = None
                    server_chunks.append(0)
                elif total < args.chunks and rng.random() >= args.overlap:
                    current.stop()
                    current = None
            if current is not None:
                current.stop()
        finally:
            logging.getLogger("robot_client").removeHandler(errors)
            sampler.stop()
            server.stop()
        soak_s = time.time() - soak_started

    # ---- checks ----
    per_process_rss = []
    pids = []
    for _, pid, _ in sampler.samples:
        if pid not in pids:
            pids.append(pid)
    for process, pid in enumerate(pids):
        mark = next((t for t, p in server_rss_marks if p == process), None)
        values = [v for t, p, v in sampler.samples if p == pid and (mark is None or t >= mark)]
        if mark is None or len(values) < 2:
            continue
        first = values[0]
        per_process_rss.append(
            {
                "process": process,
                "chunks": server_chunks[process] if process < len(server_chunks) else None,
                "first_mb": first,
                "last_mb": values[-1],
                "min_mb": min(values),
                "max_mb": max(values),
                "drift": values[-1] / first - 1,
                "spread": (max(values) - min(values)) / first,
            }
        )
    observer_problems = []
    connections_checked = 0
    refused: dict[str, int] = {}
    for log in server.logs:
        parsed = parse_server_log(log.read_text(errors="replace"))
        for method, count in parsed["refused"].items():
            refused[method] = refused.get(method, 0) + count
        for number, info in parsed["connections"].items():
            connections_checked += 1
            counts = info["counts"]
            if info["reset_seen"] not in (0, None) or counts != list(range(1, len(counts) + 1)):
                observer_problems.append(
                    {"log": log.name, "connection": number, **info, "counts": counts[:20]}
                )
    chunks = sorted((received, received - stamp) for c in connections for received, stamp in c.chunks)
    latencies = [lat * 1000 for _, lat in chunks]
    quarter = max(1, len(latencies) // 4)
    first_q, last_q = latencies[:quarter], latencies[-quarter:]
    report = {
        **run_settings(args),
        "wall_s": time.time() - started,
        "soak_s": soak_s,
        "checkpoint": str(checkpoint),
        "chunks": len(latencies),
        "connections": len(connections),
        "overlapping_handovers": overlaps,
        "server_processes": len(server.logs),
        "server_restarts": len(kills),
        "latency_ms": {
            "p50": _pct(latencies, 50),
            "p99": _pct(latencies, 99),
            "first_quarter_p50": _pct(first_q, 50),
            "first_quarter_p99": _pct(first_q, 99),
            "last_quarter_p50": _pct(last_q, 50),
            "last_quarter_p99": _pct(last_q, 99),
        },
        "server_rss": per_process_rss,
        "server_rss_max_abs_drift": max((abs(r["drift"]) for r in per_process_rss), default=None),
        "server_rss_max_spread": max((r["spread"] for r in per_process_rss), default=None),
        "connections_checked": connections_checked,
        "observer_problems": observer_problems,
        "foreign_chunks": sum(c.foreign_chunks for c in connections),
        "refused": refused,
        "kills": kills,
        "client_errors": errors.counts,
        "client_error_examples": errors.examples,
        "client_rss_mb": rss_mb(),
        # Every 5th sample (2.5 s apart): seconds since the soak started, server process, MiB.
        "server_rss_series": [
            (round(t - soak_started, 1), pids.index(pid), round(v, 1)) for t, pid, v in sampler.samples[::5]
        ],
        "connection_starts_s": [round(c.started - soak_started, 1) for c in connections],
        "per_connection_chunks": [len(c.chunks) for c in connections],
        "work_dir": str(work),
    }
    return report


def print_table(report: dict[str, Any]) -> None:
    lat = report["latency_ms"]

    def ms(x: float | None) -> str:
        return "-" if x is None else f"{x:.1f}"

    rss = report["server_rss"]
    rows = [
        (
            "chunks / connections (overlapping) / server processes",
            f"{report['chunks']} / {report['connections']} ({report['overlapping_handovers']}) / {report['server_processes']}",
        ),
        ("chunk latency p50 / p99 (ms)", f"{ms(lat['p50'])} / {ms(lat['p99'])}"),
        ("  first quarter p50 / p99", f"{ms(lat['first_quarter_p50'])} / {ms(lat['first_quarter_p99'])}"),
        ("  last quarter p50 / p99", f"{ms(lat['last_quarter_p50'])} / {ms(lat['last_quarter_p99'])}"),
        *(
            (
                f"server {r['process']} RSS after warm-up ({r['chunks']} chunks)",
                f"{r['first_mb']:.0f} -> {r['last_mb']:.0f} MiB ({100 * r['drift']:+.1f} %, spread {100 * r['spread']:.1f} %)",
            )
            for r in rss
        ),
        (
            "connections checked / observer problems",
            f"{report['connections_checked']} / {len(report['observer_problems'])}",
        ),
        ("chunks from another client's observation", report["foreign_chunks"]),
        (
            "requests refused by the server",
            ", ".join(f"{k} x{v}" for k, v in report["refused"].items()) or "-",
        ),
        (
            "after a kill: actions run, last one after (s)",
            ", ".join(
                f"{k['actions_after_kill']}, {k['last_action_after_kill_s']:.2f}" for k in report["kills"]
            )
            or "-",
        ),
        (
            "old client vs the restarted server: actions, told to restart",
            ", ".join(f"{k['actions_after_restart']}, {k['told_to_restart']}" for k in report["kills"])
            or "-",
        ),
        ("client errors", ", ".join(f"{k} x{v}" for k, v in report["client_errors"].items()) or "-"),
        ("wall time (soak only)", f"{report['wall_s']:.0f} s ({report['soak_s']:.0f} s)"),
    ]
    print_rows(
        f"soak_serving: {report['settings']['chunks']} chunks, {report['settings']['restarts']} restarts",
        rows,
    )


def main(argv: list[str] | None = None) -> dict[str, Any]:
    return run_soak_script(argv, build_parser, run, print_table)


if __name__ == "__main__":
    main()
