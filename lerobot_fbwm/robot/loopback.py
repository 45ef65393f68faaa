"""Run the bridge's sim backend in a subprocess on 127.0.0.1: for tests, the latency benchmark and dry runs."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

try:
    import zmq
except ImportError as err:  # the robot link's transport: the [robot] extra
    from lerobot_fbwm.extras import missing_extra_error

    raise missing_extra_error("robot", "The r1lite_follower robot link") from err

from lerobot_fbwm.robot import protocol as P
from lerobot_fbwm.robot.links import BridgeAuthError, BridgeClient

BRIDGE_SCRIPT = Path(__file__).with_name("bridge.py")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class SimBridgeProcess:
    """``bridge.py --backend=sim`` as a child process; a context manager that always reaps it."""

    def __init__(
        self,
        *extra_args: str,
        mode: str = P.MODE_COMMAND,
        log_path: Path | None = None,
        event_log: Path | None = None,
        keys: P.KeyFiles | None = None,
    ) -> None:
        """``event_log``: the bridge's ``--event-log`` (commands, drops and holds; appended across restarts).
        ``keys``: serve with CURVE (``protocol.write_keys``); clients then need ``robot_flags()`` /
        ``client_env()``."""
        self.state_port, self.cmd_port = free_port(), free_port()
        self.mode = mode
        self.keys = keys
        self.args = [
            sys.executable,
            str(BRIDGE_SCRIPT),  # run as a plain script, exactly as on the robot
            "--backend=sim",
            "--bind=127.0.0.1",
            f"--state-port={self.state_port}",
            f"--cmd-port={self.cmd_port}",
            f"--mode={mode}",
            *([f"--event-log={event_log}"] if event_log else []),
            *(
                [f"--server-key={keys.server_secret}", f"--allowed-clients={keys.allowed_clients}"]
                if keys
                else []
            ),
            *extra_args,
        ]
        self.log_path = log_path
        self.proc: subprocess.Popen | None = None
        self.starts = 0

    def robot_flags(self, prefix: str = "--robot.") -> list[str]:
        """The key options of a LeRobot robot connecting to this bridge (none without keys)."""
        if self.keys is None:
            return []
        return [
            f"{prefix}server_public_key={self.keys.server_public}",
            f"{prefix}client_key={self.keys.client_secret}",
        ]

    def client_env(self) -> dict[str, str]:
        """The environment that gives this bridge's client key to clients without key options (teleops)."""
        if self.keys is None:
            return {}
        return {
            P.ENV_SERVER_PUBLIC_KEY: str(self.keys.server_public),
            P.ENV_CLIENT_KEY: str(self.keys.client_secret),
        }

    def client_keys(self) -> P.ClientKeys | None:
        if self.keys is None:
            return None
        return P.load_client_keys(self.keys.server_public, self.keys.client_secret)

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    def is_running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def start(self, ready_timeout_s: float = 90.0) -> SimBridgeProcess:
        """Start the bridge (again, on the same ports after ``kill``) and wait until it answers."""
        if self.is_running():
            raise RuntimeError(f"the sim bridge (pid {self.pid}) is already running")
        env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "LP_NUM_THREADS": "1"}
        # Appended: the log of a restarted bridge follows the one of the process it replaces.
        log = open(self.log_path, "ab" if self.starts else "wb") if self.log_path else subprocess.DEVNULL  # noqa: SIM115
        self.proc = subprocess.Popen(self.args, env=env, stdout=log, stderr=subprocess.STDOUT)
        self.starts += 1
        if self.log_path:
            log.close()
        try:
            self._wait_ready(ready_timeout_s)
        except BaseException:
            self.stop()  # a bridge that never came up is not left running (__exit__ never runs for it)
            raise
        return self

    def _wait_ready(self, timeout_s: float) -> None:
        """Block until the bridge answers ``hello`` (its first import of mujoco/lerobot takes seconds)."""
        ctx = zmq.Context()
        client = BridgeClient(
            ctx, "127.0.0.1", self.cmd_port, "loopback-ready-check", self.mode, self.client_keys()
        )
        deadline = time.monotonic() + timeout_s
        try:
            while time.monotonic() < deadline:
                if self.proc.poll() is not None:
                    raise RuntimeError(
                        f"the sim bridge exited with code {self.proc.returncode}: {self.log_tail()}"
                    )
                try:
                    client.hello(timeout_s=0.5)  # control=false: the check never takes the arm
                    return
                except TimeoutError:
                    continue
                except BridgeAuthError:
                    # Connected, but the handshake was not through when this try gave up: a bridge still
                    # starting on a loaded machine. A refusal the client saw is a key mistake, and final.
                    if client.handshake_refused():
                        raise
            raise TimeoutError(f"the sim bridge did not answer within {timeout_s} s: {self.log_tail()}")
        finally:
            client.close()
            ctx.term()

    def log_tail(self, n: int = 2000) -> str:
        if self.log_path and self.log_path.exists():
            return self.log_path.read_text(errors="replace")[-n:]
        return "(no log)"

    def kill(self) -> None:
        """SIGKILL: the bridge dies without holding or saying goodbye, like a crashed robot computer."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(timeout=10)

    def pause(self) -> None:
        """SIGSTOP: the bridge freezes with its sockets open, as on a stalled network (nothing answers,
        nothing is refused, whatever the plugin sends queues up)."""
        if self.is_running():
            self.proc.send_signal(signal.SIGSTOP)

    def resume(self) -> None:
        """SIGCONT after ``pause``: the bridge runs on and receives the backlog."""
        if self.is_running():
            self.proc.send_signal(signal.SIGCONT)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.resume()  # a paused process would not act on SIGTERM
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.kill()

    def __enter__(self) -> SimBridgeProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
