"""Transports between the ``r1lite_follower`` plugin and an arm: ZeroMQ to the bridge, or the in-process sim.

Both speak in the arm's own units (rad, raw gripper stroke); the robot class does the safety checks
and unit mapping, so every transport gets identical treatment.
"""

from __future__ import annotations

import abc
import io
import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

try:
    import zmq
except ImportError as err:  # the robot link's transport: the [robot] extra
    from lerobot_fbwm.extras import missing_extra_error

    raise missing_extra_error("robot", "The r1lite_follower robot link") from err

from lerobot_fbwm.robot import protocol as P

logger = logging.getLogger(__name__)


class LinkError(ConnectionError):
    """Base class of transport errors (a ``ConnectionError``, as LeRobot's device errors are)."""


class BridgeConnectionError(LinkError):
    """``connect()`` could not reach the bridge, or the bridge serves nothing."""


class WatchdogError(LinkError):
    """State (or a camera) went stale: commanding has been stopped.

    ``detected_at`` is the ``time.monotonic()`` at which the staleness was first noticed (by the
    receiver thread, even while the control loop is busy, e.g. inside a slow policy call).
    """

    def __init__(self, message: str, detected_at: float | None = None) -> None:
        super().__init__(message)
        self.detected_at = time.monotonic() if detected_at is None else detected_at


class BridgeAuthError(BridgeConnectionError):
    """The bridge answers, but the CURVE handshake fails: a wrong or missing key (the message says which)."""


class BridgeRejectedError(LinkError):
    """The bridge answered with an ``error`` message (wrong mode, unsupported request, ...)."""


class BridgeBusyError(BridgeRejectedError):
    """Another session holds the arm (one operator at a time): nothing of this session is executed."""


class CommandNotDeliveredError(LinkError):
    """A command could not be handed to the bridge (no connection: bridge gone, network down).

    Raised by ``send_action`` instead of pretending the arm got the target, so LeRobot records no frame
    for an action the arm never received; the robot stays faulted until it reconnects. ``detected_at``
    (``time.monotonic()``) as for :class:`WatchdogError`: whichever notices a dead bridge first ends the run.
    """

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.detected_at = time.monotonic()


class CommandNotExecutedError(LinkError):
    """The bridge did not confirm that the arm got a command: it dropped it as stale (``reason``
    ``"stale"``), or no confirmation came within the watchdog window (``"unconfirmed"``: the bridge or the
    network stalled, or the bridge died after taking it).

    Raised by ``send_action`` before it returns, so LeRobot records no frame for that command; the robot
    stays faulted (latched) until it reconnects. ``seq``: the command's sequence number; ``detected_at``
    as for :class:`WatchdogError`.
    """

    def __init__(self, message: str, seq: int, reason: str) -> None:
        super().__init__(message)
        self.seq, self.reason = seq, reason
        self.detected_at = time.monotonic()


@dataclass
class TeleopSample:
    q: np.ndarray
    gripper: float
    stamp: float


@dataclass
class StateSample:
    """One arm state, in the arm's units, with the local monotonic time it arrived."""

    q: np.ndarray
    gripper: float
    stamp: float
    cmd_seq: int
    received: float
    teleop: TeleopSample | None = None


def decode_image(data: bytes, height: int, width: int) -> np.ndarray:
    """JPEG/PNG bytes -> HxWx3 uint8 at the requested size."""
    from PIL import Image

    img = Image.open(io.BytesIO(data))
    img.draft("RGB", (width, height))  # JPEG: decode at 1/2..1/8 scale directly, much faster for 1280x720
    img = img.convert("RGB")
    if img.size != (width, height):
        img = img.resize((width, height), Image.BILINEAR)
    return np.array(img, dtype=np.uint8)  # a writable copy: torch.from_numpy warns on read-only arrays


class Link(abc.ABC):
    """What the robot needs from a transport."""

    @abc.abstractmethod
    def connect(self) -> None: ...

    @abc.abstractmethod
    def close(self, hold: bool) -> None:
        """Release the transport; with ``hold`` first ask the arm to hold its measured position."""

    @abc.abstractmethod
    def fresh_state(self) -> StateSample:
        """Latest state; raises ``WatchdogError`` if it is older than the link's watchdog timeout."""

    @abc.abstractmethod
    def images(self, sizes: dict[str, tuple[int, int]], max_age_s: float) -> dict[str, np.ndarray]:
        """Latest frame per camera at ``sizes[name] = (height, width)``."""

    @abc.abstractmethod
    def send_targets(self, q: np.ndarray, gripper: float) -> int:
        """Send absolute targets and return once the arm has them; returns the command's sequence number.

        Raises a ``LinkError`` (``CommandNotExecutedError``, ``CommandNotDeliveredError``) when the arm
        may not have got them: the caller must then not record the action as executed.
        """

    @abc.abstractmethod
    def describe(self) -> str: ...


# ---- ZeroMQ ------------------------------------------------------------------------------------------


def _connect_help(host: str, state_port: int, cmd_port: int) -> str:
    return (
        "Check: (1) the bridge is running on the robot (`python3 bridge.py --backend=ros2`, see docs/real_robot.md) "
        "or locally (`lerobot-fbwm-bridge --backend=sim`); (2) --robot.host/--robot.state_port/"
        f"--robot.cmd_port ({host}:{state_port}/{cmd_port}) match the bridge's --bind/--state-port/--cmd-port "
        "(the bridge binds 127.0.0.1 unless started with --bind and CURVE keys, see docs/real_robot.md, Security); "
        f"(3) no firewall blocks TCP {state_port} and {cmd_port} (`nc -vz {host} {cmd_port}`); "
        f"(4) `lerobot-fbwm-bridge --check {host}` from this machine."
    )


def resolve_keys(keys: P.ClientKeys | None | str) -> P.ClientKeys | None:
    """``"env"``: the keys named by ``$LEROBOT_FBWM_BRIDGE_SERVER_KEY`` / ``$LEROBOT_FBWM_BRIDGE_CLIENT_KEY``
    (for clients without key options of their own); otherwise ``keys`` as given (None: no CURVE)."""
    if not isinstance(keys, str):
        return keys
    try:
        return P.client_keys_from(None, None)
    except P.KeyFileError as e:
        raise BridgeAuthError(str(e)) from e


class BridgeClient:
    """Request/reply and one-way messages on the bridge's command channel (DEALER -> ROUTER)."""

    # How often a command's wait for its ack looks at the caller's ``check`` (the state watchdog).
    COMMAND_CHECK_S = 0.02

    def __init__(
        self,
        ctx: zmq.Context | None,
        host: str,
        cmd_port: int,
        client: str,
        mode: str,
        keys: P.ClientKeys | None | str = "env",
    ) -> None:
        """``ctx=None``: the client owns a context of its own and terminates it on ``close()``.
        ``keys``: CURVE keys, None for none, ``"env"`` for those the environment names (``resolve_keys``)."""
        self.host, self.cmd_port, self.client, self.mode = host, cmd_port, client, mode
        self.keys = resolve_keys(keys)
        self._own_ctx = zmq.Context() if ctx is None else None
        ctx = ctx or self._own_ctx
        self.endpoint = f"tcp://{host}:{cmd_port}"
        self._encoder = P.Encoder()
        self._order = P.OrderChecker()
        self._lock = threading.Lock()
        self._sock = ctx.socket(zmq.DEALER)
        self._sock.setsockopt(zmq.LINGER, 0)
        # IMMEDIATE: never queue commands for a bridge that is not connected, so a restarted bridge
        # cannot receive a burst of stale targets. Small HWM for the same reason.
        self._sock.setsockopt(zmq.IMMEDIATE, 1)
        self._sock.setsockopt(zmq.SNDHWM, 4)
        if self.keys is not None:
            self.keys.apply(self._sock)
        # Until the first reply: tells a key mistake (handshake refused) from a bridge that is not there.
        self._watch: P.HandshakeWatch | None = P.HandshakeWatch(self._sock)
        self._sock.connect(self.endpoint)
        self.welcome: dict[str, Any] | None = None

    def _check_handshake(self, gave_up: bool = False) -> None:
        if self._watch is not None:
            problem = self._watch.problem(self.endpoint, self.keys, gave_up)
            if problem is not None:
                raise BridgeAuthError(problem)

    def handshake_refused(self) -> bool:
        """Whether the bridge refused the security handshake (a key mistake), as opposed to not having
        completed it yet."""
        return self._watch is not None and self._watch.failure is not None

    def _handshake_ok(self) -> None:
        if self._watch is not None:
            self._watch.close()
            self._watch = None

    def _send(self, msg_type: str, body: dict[str, Any] | None = None) -> int | None:
        """Send without blocking; returns the seq, or None when the bridge is not connected."""
        frames = self._encoder.encode(msg_type, body)
        try:
            self._sock.send_multipart(frames, zmq.NOBLOCK)
        except zmq.Again:
            return None
        return self._encoder.last_seq

    def _recv(self) -> P.Message:
        msg = P.decode(self._sock.recv_multipart())
        self._order.check(msg)
        return msg

    def _raise_if_error(self, msg: P.Message) -> None:
        if msg.type == P.ERROR:
            error = BridgeBusyError if msg.body["code"] == P.ERR_BUSY else BridgeRejectedError
            raise error(f"bridge at {self.endpoint} refused: {msg.body['message']} ({msg.body['code']})")

    def _drain(self) -> None:
        while self._sock.poll(timeout=0):
            msg = self._recv()
            self._raise_if_error(msg)
            logger.debug("ignoring late %s reply", msg.type)

    def drain(self) -> None:
        """Raise for any error the bridge sent about earlier one-way messages."""
        with self._lock:
            self._drain()

    def command(
        self, body: dict[str, Any], timeout_s: float, check: Callable[[], object] | None = None
    ) -> int | None:
        """Send a ``command`` and wait until the bridge confirms it executed it (its ``ack``).

        Returns the command's seq, or None when the bridge is not connected (nothing was sent). Raises
        :class:`CommandNotExecutedError` when the bridge dropped it as stale or sent no confirmation within
        ``timeout_s`` of the send (the bridge executes no command older than the session's window, so the
        caller passes that window), and ``BridgeRejectedError`` (``BridgeBusyError``) when it refused it.
        ``check`` is called every ``COMMAND_CHECK_S`` while waiting; whatever it raises (the state
        watchdog) ends the wait. Only the ``ack`` counts as executed: never an inference from timing.
        """
        with self._lock:
            self._drain()  # an error about an earlier message (a refused hold) is raised first
            sent_at = time.monotonic()
            seq = self._send(P.COMMAND, body)
            if seq is None:
                return None
            while (remaining := sent_at + timeout_s - time.monotonic()) > 0:
                if not self._sock.poll(timeout=min(remaining, self.COMMAND_CHECK_S) * 1000):
                    if check is not None:
                        check()
                    continue
                msg = self._recv()
                if msg.body.get("reply_to") != seq:
                    self._raise_if_error(msg)  # about an earlier message
                    continue  # a late reply to an earlier request
                if msg.type == P.ACK:
                    return seq
                if msg.type == P.ERROR and msg.body["code"] == P.ERR_STALE:
                    raise CommandNotExecutedError(
                        f"the bridge at {self.endpoint} dropped command seq {seq} as stale: "
                        f"{msg.body['message']}",
                        seq,
                        "stale",
                    )
                self._raise_if_error(msg)
                raise BridgeRejectedError(
                    f"unexpected reply {msg.type!r} to command seq {seq} from {self.endpoint}"
                )
        raise CommandNotExecutedError(
            f"the bridge at {self.endpoint} did not confirm command seq {seq} within {timeout_s:.2f} s "
            "(the watchdog window): the bridge or the network stalled, or the bridge died",
            seq,
            "unconfirmed",
        )

    def request(self, msg_type: str, body: dict[str, Any] | None = None, timeout_s: float = 2.0) -> P.Message:
        """Send a request and wait for its reply (retrying the send while the bridge is unreachable)."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            seq = None
            while seq is None:
                seq = self._send(msg_type, body)
                if seq is None:
                    # Not connected: a refused handshake (a key mistake) says so at once, not at the deadline.
                    self._check_handshake()
                    if time.monotonic() > deadline:
                        self._check_handshake(gave_up=True)
                        raise TimeoutError(f"bridge at {self.endpoint} is not reachable (no connection)")
                    time.sleep(0.02)
            while (remaining := deadline - time.monotonic()) > 0:
                if not self._sock.poll(timeout=remaining * 1000):
                    break
                msg = self._recv()
                self._handshake_ok()
                self._raise_if_error(msg)  # also a rejection of an earlier one-way message
                if msg.body.get("reply_to") != seq:
                    continue  # a late reply to an earlier request that timed out
                return msg
        raise TimeoutError(
            f"no reply to {msg_type!r} from the bridge at {self.endpoint} within {timeout_s:.1f} s"
        )

    def hello(
        self, timeout_s: float, max_command_age_s: float | None = None, control: bool = False
    ) -> dict[str, Any]:
        """``max_command_age_s``: the bridge drops this session's commands that arrive older than that,
        and holds once its target is older (see ``protocol.CommandClock``). ``control``: claim the arm
        (a ``BridgeBusyError`` when another session holds it); a session without it may read and ask for
        the sim's expert, never command."""
        body: dict[str, Any] = {"client": self.client, "mode": self.mode, "control": bool(control)}
        if max_command_age_s is not None:
            body["max_command_age_s"] = float(max_command_age_s)
        reply = self.request(P.HELLO, body, timeout_s)
        if reply.type != P.WELCOME:
            raise BridgeRejectedError(f"unexpected reply {reply.type!r} to hello from {self.endpoint}")
        self.welcome = reply.body
        return reply.body

    def send_oneway(self, msg_type: str, body: dict[str, Any] | None = None) -> int | None:
        with self._lock:
            return self._send(msg_type, body)

    def close(self) -> None:
        if self._watch is not None:
            self._watch.close()
            self._watch = None
        # A little linger: a last hold / bye already handed to a connected bridge gets out. (IMMEDIATE
        # queues nothing for a bridge that is gone, so this never waits for one.)
        self._sock.close(linger=200)
        if self._own_ctx is not None:
            self._own_ctx.term()


class StateStream:
    """Background subscriber to the bridge's state/image stream; keeps only the latest of each."""

    def __init__(
        self,
        ctx: zmq.Context,
        host: str,
        state_port: int,
        watchdog_timeout_s: float | None = None,
        keys: P.ClientKeys | None = None,
    ) -> None:
        self.endpoint = f"tcp://{host}:{state_port}"
        self.watchdog_timeout_s = watchdog_timeout_s
        # Set (latched) by the receiver thread once the state is older than the timeout, so the link
        # refuses to command from that moment on, even if the control loop only looks much later.
        self.tripped_at: float | None = None
        self.tripped_age = 0.0
        self._sock = ctx.socket(zmq.SUB)
        self._sock.setsockopt(zmq.LINGER, 0)
        self._sock.setsockopt(zmq.RCVHWM, 32)
        self._sock.setsockopt(zmq.SUBSCRIBE, b"")
        if keys is not None:
            keys.apply(self._sock)
        self._sock.connect(self.endpoint)
        self._order = P.OrderChecker()
        self._lock = threading.Lock()
        self._new_state = threading.Condition(self._lock)
        self._state: StateSample | None = None
        self._images: dict[str, tuple[bytes, float, int]] = {}  # camera -> (bytes, received, counter)
        self._fatal: Exception | None = None
        self.dropped = 0
        self.states_received = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="r1lite-state", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        last_warning = 0.0
        while not self._stop.is_set():
            self._check_watchdog()
            if not self._sock.poll(timeout=20):
                continue
            try:
                msg = P.decode(self._sock.recv_multipart())
                if self._order.check(msg) and self.states_received:
                    logger.warning("bridge at %s restarted (new session %s)", self.endpoint, msg.sid)
            except P.VersionMismatchError as e:
                with self._lock:
                    self._fatal = e
                continue
            except P.ProtocolError as e:  # drop it: stale or broken data must not overwrite good data
                self.dropped += 1
                if time.monotonic() - last_warning > 5.0:
                    last_warning = time.monotonic()
                    logger.warning("dropped a message from %s: %s", self.endpoint, e)
                continue
            self._store(msg)

    def _check_watchdog(self) -> None:
        if self.watchdog_timeout_s is None or self.tripped_at is not None:
            return
        with self._lock:
            state = self._state
        if state is None:  # before the first state: connect() reports that case
            return
        age = time.monotonic() - state.received
        if age > self.watchdog_timeout_s:
            self.tripped_at, self.tripped_age = time.monotonic(), age
            logger.error("no state from %s for %.2f s: commanding stopped", self.endpoint, age)

    def _store(self, msg: P.Message) -> None:
        now = time.monotonic()
        body = msg.body
        if msg.type == P.STATE:
            teleop = body.get("teleop")
            sample = StateSample(
                q=np.asarray(body["q"], dtype=np.float64),
                gripper=float(body["gripper"]),
                stamp=float(body["stamp"]),
                cmd_seq=int(body["cmd_seq"]),
                received=now,
                teleop=TeleopSample(np.asarray(teleop["q"]), float(teleop["gripper"]), teleop["stamp"])
                if teleop
                else None,
            )
            with self._lock:
                self._state = sample
                self.states_received += 1
                self._new_state.notify_all()
        elif msg.type == P.IMAGE:
            with self._lock:
                counter = self._images.get(body["camera"], (b"", 0.0, 0))[2] + 1
                self._images[body["camera"]] = (msg.blobs[0], now, counter)

    def _check_fatal(self) -> None:
        if self._fatal is not None:
            raise BridgeConnectionError(f"bridge at {self.endpoint}: {self._fatal}")

    def latest_state(self) -> StateSample | None:
        with self._lock:
            self._check_fatal()
            return self._state

    def wait_for_command(self, cmd_seq: int, timeout_s: float) -> StateSample | None:
        """Block until a state sampled after command ``cmd_seq`` arrives (None on timeout)."""
        with self._lock:
            self._new_state.wait_for(
                lambda: (
                    self._fatal is not None or (self._state is not None and self._state.cmd_seq >= cmd_seq)
                ),
                timeout_s,
            )
            self._check_fatal()
            return self._state if self._state is not None and self._state.cmd_seq >= cmd_seq else None

    def latest_image(self, camera: str) -> tuple[bytes, float, int] | None:
        with self._lock:
            self._check_fatal()
            return self._images.get(camera)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self._sock.close()


class ZmqLink(Link):
    """The arm behind ``lerobot-fbwm-bridge`` (real robot, or the bridge's sim backend)."""

    def __init__(
        self,
        host: str,
        state_port: int,
        cmd_port: int,
        mode: str,
        cameras: Sequence[str],
        connect_timeout_s: float,
        watchdog_timeout_s: float,
        client: str = "r1lite_follower",
        server_public_key: str | None = None,
        client_key: str | None = None,
    ) -> None:
        """``server_public_key`` / ``client_key``: CURVE key files (neither: those the environment names,
        if any, see ``protocol.client_keys_from``)."""
        self.host, self.state_port, self.cmd_port = host, state_port, cmd_port
        self.server_public_key, self.client_key = server_public_key, client_key
        self.mode, self.cameras, self.client = mode, list(cameras), client
        self.connect_timeout_s, self.watchdog_timeout_s = connect_timeout_s, watchdog_timeout_s
        self._ctx: zmq.Context | None = None
        self._client: BridgeClient | None = None
        self._stream: StateStream | None = None
        self._decoded: dict[str, tuple[int, tuple[int, int], np.ndarray]] = {}

    def describe(self) -> str:
        return (
            f"the R1 Lite bridge at tcp://{self.host}:{self.state_port} (state) / :{self.cmd_port} (commands)"
        )

    def connect(self) -> None:
        try:
            keys = P.client_keys_from(self.server_public_key, self.client_key)
        except P.KeyFileError as e:
            raise BridgeAuthError(f"cannot connect to {self.describe()}: {e}") from e
        self._ctx = zmq.Context()
        self._client = BridgeClient(self._ctx, self.host, self.cmd_port, self.client, self.mode, keys)
        self._stream = StateStream(self._ctx, self.host, self.state_port, self.watchdog_timeout_s, keys)
        deadline = time.monotonic() + self.connect_timeout_s
        try:
            # The watchdog window doubles as the bridge's limit on command age: no command older than the
            # window is executed, and the arm holds once its target is older than that. A commanding robot
            # claims the arm: a BridgeBusyError while another session holds it.
            welcome = self._client.hello(
                self.connect_timeout_s,
                max_command_age_s=self.watchdog_timeout_s,
                control=self.mode == P.MODE_COMMAND,
            )
            if self.mode == P.MODE_COMMAND and not welcome.get("command_acks", False):
                raise BridgeConnectionError(
                    f"{self.describe()} does not confirm the commands it executes (a bridge.py older than "
                    "this plugin), so a recording could keep frames whose command the arm never got. Copy "
                    "this version's lerobot_fbwm/robot/bridge.py and protocol.py to the robot and restart "
                    "the bridge (docs/real_robot.md, section 1)."
                )
            missing = [c for c in self.cameras if c not in welcome["cameras"]]
            if missing:
                raise BridgeConnectionError(
                    f"{self.describe()} serves cameras {welcome['cameras']} but the robot config wants {missing}. "
                    "Start the bridge with those cameras (--camera NAME=TOPIC) or change --robot.cameras."
                )
            self._wait_for_first_data(deadline)
        except TimeoutError as e:
            self.close(hold=False)
            raise BridgeConnectionError(
                f"could not connect to {self.describe()} within {self.connect_timeout_s:.1f} s ({e}). "
                + _connect_help(self.host, self.state_port, self.cmd_port)
            ) from e
        except Exception:
            self.close(hold=False)
            raise
        logger.info("connected to %s (%s)", self.describe(), welcome)

    def _wait_for_first_data(self, deadline: float) -> None:
        assert self._stream is not None
        while time.monotonic() < deadline:
            have_state = self._stream.latest_state() is not None
            missing = [c for c in self.cameras if self._stream.latest_image(c) is None]
            if have_state and not missing:
                return
            time.sleep(0.01)
        what = (
            "no arm state"
            if self._stream.latest_state() is None
            else "no images from cameras " + str(missing)
        )
        raise TimeoutError(
            f"the bridge answered but sent {what}: check that HDAS publishes /hdas/feedback_arm_right and "
            "/hdas/feedback_gripper_right and the camera topics (`ros2 topic hz ...` on the robot)"
        )

    def _require(self) -> tuple[BridgeClient, StateStream]:
        if self._client is None or self._stream is None:
            raise LinkError("the link is not connected")
        return self._client, self._stream

    def fresh_state(self) -> StateSample:
        _, stream = self._require()
        state = stream.latest_state()
        now = time.monotonic()
        age = float("inf") if state is None else now - state.received
        if stream.tripped_at is not None or age > self.watchdog_timeout_s:
            detected_at = stream.tripped_at if stream.tripped_at is not None else now
            if stream.tripped_at is not None:
                # Latched by the receiver thread, maybe while this loop was busy: report that staleness,
                # not the age of whatever arrived since.
                stale = (
                    f"for {stream.tripped_age:.2f} s, {now - stream.tripped_at:.2f} s ago "
                    "(latched: nothing is sent until the robot reconnects)"
                )
            else:
                stale = f"for {age:.2f} s"
            raise WatchdogError(
                f"no fresh arm state from {self.describe()} {stale} "
                f"(watchdog_timeout_s={self.watchdog_timeout_s}); stopped commanding the arm. Check that the "
                f"bridge process is still running, the network link to {self.host}, and that HDAS still "
                "publishes /hdas/feedback_arm_right on the robot.",
                detected_at=detected_at,
            )
        return state

    def images(self, sizes: dict[str, tuple[int, int]], max_age_s: float) -> dict[str, np.ndarray]:
        _, stream = self._require()
        out: dict[str, np.ndarray] = {}
        for camera, size in sizes.items():
            latest = stream.latest_image(camera)
            age = float("inf") if latest is None else time.monotonic() - latest[1]
            if latest is None or age > max_age_s:
                raise WatchdogError(
                    f"no fresh image from camera {camera!r} via {self.describe()} for {age:.2f} s; check the "
                    "camera driver on the robot (`ros2 topic hz` on its compressed topic) and --image-rate."
                )
            data, _, counter = latest
            cached = self._decoded.get(camera)
            if cached is None or cached[0] != counter or cached[1] != size:  # decode each frame once
                cached = (counter, size, decode_image(data, *size))
                self._decoded[camera] = cached
            out[camera] = cached[2]
        return out

    def send_targets(self, q: np.ndarray, gripper: float) -> int:
        client, _ = self._require()
        body = {"q": [float(x) for x in q], "gripper": float(gripper)}
        try:
            # Returns once the bridge executed it; a tripped state watchdog ends the wait at once.
            seq = client.command(body, self.watchdog_timeout_s, check=self.fresh_state)
        except CommandNotExecutedError as e:
            raise CommandNotExecutedError(
                f"{e}; stopped commanding {self.describe()}, and LeRobot records no frame for this command. "
                f"Check that the bridge process is still running and the network link to {self.host}, then "
                "reconnect (restart the LeRobot command, with --resume=true to keep recording into the same "
                "dataset).",
                e.seq,
                e.reason,
            ) from e
        if seq is None:
            raise CommandNotDeliveredError(
                f"could not send the command: {self.describe()} is not connected (the bridge stopped or the "
                f"network to {self.host} is down); stopped commanding the arm. Check that the bridge process "
                "is still running, then reconnect (restart the LeRobot command, with --resume=true to keep "
                "recording into the same dataset)."
            )
        return seq

    def request(self, msg_type: str, body: dict[str, Any] | None = None, timeout_s: float = 2.0) -> P.Message:
        client, _ = self._require()
        return client.request(msg_type, body, timeout_s)

    def latest_state(self) -> StateSample | None:
        _, stream = self._require()
        return stream.latest_state()

    def wait_for_command(self, cmd_seq: int, timeout_s: float) -> StateSample | None:
        """The first state that reflects command ``cmd_seq`` (for latency measurements)."""
        _, stream = self._require()
        return stream.wait_for_command(cmd_seq, timeout_s)

    def close(self, hold: bool) -> None:
        if self._client is not None:
            if hold:
                self._client.send_oneway(P.HOLD)  # best effort: a dead bridge holds by its own watchdog
            # Give the arm up at once (best effort: otherwise the bridge frees it after the watchdog window).
            self._client.send_oneway(P.BYE)
            self._client.close()
            self._client = None
        if self._stream is not None:
            self._stream.close()
            self._stream = None
        if self._ctx is not None:
            self._ctx.term()
            self._ctx = None


# ---- in-process sim -----------------------------------------------------------------------------------


class SimLink(Link):
    """The simulated arm in this process, stepped once per command (lock-step, deterministic)."""

    def __init__(
        self,
        sim_id: str,
        cameras: Sequence[str],
        image_size: tuple[int, int] | None,
        seed: int,
        joint_noise: float,
        task: str,
    ) -> None:
        self.sim_id = sim_id
        self._kwargs = {
            "image_size": image_size,
            "cameras": list(cameras),
            "seed": seed,
            "joint_noise": joint_noise,
            "task": task,
        }
        self.sim: Any = None
        self._seq = 0

    def describe(self) -> str:
        return f"the in-process sim arm (sim_id={self.sim_id!r})"

    def connect(self) -> None:
        from lerobot_fbwm.robot.sim_arm import acquire_sim

        self.sim = acquire_sim(self.sim_id, **self._kwargs)

    def fresh_state(self) -> StateSample:
        sim = self.sim
        return StateSample(
            sim.joint_positions(), sim.gripper_position(), time.time(), self._seq, time.monotonic()
        )

    def images(self, sizes: dict[str, tuple[int, int]], max_age_s: float) -> dict[str, np.ndarray]:
        frames = self.sim.render()
        out = {}
        for camera, (height, width) in sizes.items():
            frame = frames[camera]
            if frame.shape[:2] != (height, width):
                from PIL import Image

                frame = np.asarray(Image.fromarray(frame).resize((width, height), Image.BILINEAR))
            out[camera] = frame
        return out

    def send_targets(self, q: np.ndarray, gripper: float) -> int:
        self.sim.apply(q, gripper)
        self._seq += 1
        return self._seq

    def close(self, hold: bool) -> None:
        from lerobot_fbwm.robot.sim_arm import release_sim

        if self.sim is not None:
            if hold:
                self.sim.apply(self.sim.joint_positions(), self.sim.gripper_position())
            release_sim(self.sim_id)
            self.sim = None
