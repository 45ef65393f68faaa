"""Wire protocol between the ``r1lite_follower`` robot plugin and the robot-side bridge.

This module is deliberately dependency-free (standard library only at import, Python >= 3.10; the CURVE
key helpers import pyzmq when called) because it is copied to the robot next to ``bridge.py`` and runs
under the robot's own ROS Python. It is also the one source of the arm's limits (``JOINT_LOWER`` /
``JOINT_UPPER``, the gripper range, ``DEFAULT_MAX_RELATIVE_TARGET``) and of the clamp that applies them
(``clamp_target``): the plugin (``safety.py``) and the bridge enforce the same numbers.

Transport (ZeroMQ, two sockets, both bound by the bridge, on 127.0.0.1 unless told otherwise):

* ``state`` stream: bridge ``PUB`` -> plugin ``SUB`` (default port ``DEFAULT_STATE_PORT``, 5555).
  Carries ``state`` and ``image`` messages as fast as the bridge gets them.
* ``command`` channel: plugin ``DEALER`` -> bridge ``ROUTER`` (default port ``DEFAULT_CMD_PORT``,
  5556). Carries requests (``hello``, ``expert``, ``reset``, and ``command``: an ``ack`` once executed,
  an ``error`` when not), which get exactly one reply each, and the one-way messages ``hold`` and
  ``bye``, which get a reply only when the bridge rejects them (an ``error``).
  DEALER/ROUTER rather than REQ/REP, because a REQ socket wedges when the peer dies mid-request.

Security: with ``--server-key`` / ``--allowed-clients`` both sockets use ZeroMQ's CURVE mechanism
(Curve25519 authentication and encryption, ``zmq.auth``): a client whose public key is not in the
allowed-clients directory completes no handshake, so it gets no state and no command of it is read.
``write_keys`` makes the key files (``lerobot-fbwm-bridge keys --out DIR``); ``load_server_keys`` and
``load_client_keys`` read them.

Every message is one ZeroMQ multipart message: frame 0 is a UTF-8 JSON object (the header and body),
the remaining frames are binary blobs (for ``image``: exactly one, the compressed image bytes, e.g.
JPEG as published by the robot's ``sensor_msgs/CompressedImage`` topics). Header fields, present in
every message:

=========  ======  ==========================================================================
``v``      int     protocol version; receivers reject any other value (``VersionMismatchError``)
``type``   str     one of ``MESSAGE_TYPES``
``t``      float   sender wall-clock time (``time.time()``) when the message was built
``seq``    int     per-sender counter, strictly increasing
``sid``    str     sender session id (random per process start): a restarted sender resets ``seq``
=========  ======  ==========================================================================

Body fields per type (all angles in rad, gripper as a stroke in the robot's units, ``stamp`` is the
source time of the data, e.g. the ROS header stamp):

* ``state``: ``q`` (6 floats), ``gripper`` (float), ``stamp`` (float), ``cmd_seq`` (int: ``seq`` of
  the last command applied before this state was sampled, -1 if none), ``mode`` (str),
  optionally ``teleop`` = ``{"q": [6], "gripper": float, "stamp": float}`` (passthrough mode: the
  targets the robot's own teleoperation published on ``/motion_target/*``).
* ``image``: ``camera`` (str), ``format`` (str, e.g. ``"jpeg"``), ``stamp`` (float); 1 blob.
* ``hello``: ``client`` (str), ``mode`` (str: ``"command"`` or ``"passthrough"``), optionally
  ``max_command_age_s`` (float > 0: the plugin's state-watchdog window; the bridge then drops commands
  that arrive older than that and holds once its target is older than that, see ``CommandClock``), and
  ``control`` (bool, default true in command mode): the session claims the arm (see below).
* ``welcome`` (reply to ``hello``): ``backend`` (str), ``mode`` (str), ``cameras`` (list of str),
  ``joint_names`` (list of str), ``rate_hz`` (float, nominal state rate), optionally ``command_acks``
  (bool: the bridge answers every executed ``command`` with an ``ack``; bridges before it did not, and
  the plugin refuses to command through them).
* ``command``: ``q`` (6 floats), ``gripper`` (float): absolute targets; reply ``ack`` once executed.
* ``hold``: no body: command the last measured position (used when the plugin disconnects).
* ``bye``: no body: the session gives the arm up (sent when the plugin disconnects).
* ``expert`` (sim backend only): no body; reply ``expert_action`` = ``q``, ``gripper``, ``done``
  (bool), ``episode`` (int).
* ``reset`` (sim backend only): ``seed`` (int or null); reply ``ack``.
* ``ack``: ``reply_to`` (int). ``error``: ``reply_to`` (int or null), ``code`` (str), ``message`` (str).

Replies carry ``reply_to`` = the request's ``seq``. A ``command`` the bridge executed (handed to the arm's
controller, after the clamp) is answered with ``ack``; the plugin's ``send_action`` returns only once it has
it, so LeRobot never records a frame whose command the arm did not get. A ``command`` that arrives later
than the session's maximum command age (a stalled network delivering a backlog) is not executed: the bridge
holds and answers ``error`` with code ``stale``. ``NaN``/``inf`` can never be encoded (JSON is
written with ``allow_nan=False``) so a non-finite target cannot reach the robot by accident; a hand-made
one is refused on decoding (``NonFiniteValueError``; the bridge answers ``unsafe``).

One operator at a time: the first session whose ``hello`` claims the arm (``control``) holds it; the
``hello``, ``command``, ``hold`` and ``reset`` of any other session get ``error`` ``busy`` until the
holder sends ``bye`` or is silent for longer than its maximum command age. Sessions with
``control: false`` (the connection check, the sim's scripted expert) may still read state and ask for
the expert's action.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

PROTOCOL_VERSION = 1
N_ARM_JOINTS = 6

# Default TCP ports of the two sockets; the bridge, the robot plugin and the teleoperators all use these.
DEFAULT_STATE_PORT = 5555
DEFAULT_CMD_PORT = 5556

# ---- the arm's limits: one source for the plugin (safety.py) and the bridge ------------------------

# Right-arm joint limits in rad, from Galaxea's public R1 Lite URDF (urdf_r1lite_2025.urdf; the 2026
# A1X URDF has the same right-arm numbers). See shared notes "sim-and-robot" section 5.3.
JOINT_LOWER: tuple[float, ...] = (-2.8623, 0.01745, -3.2986, -1.5533, -1.5533, -2.8623)
JOINT_UPPER: tuple[float, ...] = (2.8623, 3.1241, -0.01745, 1.5533, 1.5533, 2.8623)
# Gripper stroke: 0 = closed, 100 = fully open (the plugin's units, and the robot's by default).
GRIPPER_MIN, GRIPPER_MAX = 0.0, 100.0
# Per-step cap on |target - measured| per joint (rad): the plugin's --robot.max_relative_target
# default and the bridge's --max-relative-target default.
DEFAULT_MAX_RELATIVE_TARGET = 0.5

STATE = "state"
IMAGE = "image"
HELLO = "hello"
WELCOME = "welcome"
COMMAND = "command"
HOLD = "hold"
BYE = "bye"
EXPERT = "expert"
EXPERT_ACTION = "expert_action"
RESET = "reset"
ACK = "ack"
ERROR = "error"

MODE_COMMAND = "command"
MODE_PASSTHROUGH = "passthrough"
MODES = (MODE_COMMAND, MODE_PASSTHROUGH)

# Error codes carried by ``error`` replies.
ERR_MODE = "mode"  # command sent to a bridge in passthrough mode (or mode mismatch at hello)
ERR_UNSUPPORTED = "unsupported"  # e.g. ``expert`` on the ROS backend
ERR_BAD_REQUEST = "bad_request"  # malformed / invalid message
ERR_STALE = "stale"  # a command that arrived older than the maximum command age: dropped
ERR_BUSY = "busy"  # another session holds the arm
ERR_UNSAFE = "unsafe"  # a non-finite target: refused, nothing is sent

# Environment variables naming the key files of every client on this PC that has no key option of its
# own (the teleoperators, the connection check): the bridge's public key and this client's secret key.
ENV_SERVER_PUBLIC_KEY = "LEROBOT_FBWM_BRIDGE_SERVER_KEY"
ENV_CLIENT_KEY = "LEROBOT_FBWM_BRIDGE_CLIENT_KEY"


class ProtocolError(ValueError):
    """Base class for every protocol violation."""


class VersionMismatchError(ProtocolError):
    """The peer speaks another protocol version."""


class MalformedMessageError(ProtocolError):
    """The frames do not form a valid message."""


class OutOfOrderError(ProtocolError):
    """A message is older than one already received from the same sender."""


class NonFiniteValueError(MalformedMessageError):
    """A field holds NaN or +-inf (only a hand-made message can: the encoder refuses them)."""


# ---- field validators --------------------------------------------------------------------------


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _finite_number(x: Any) -> bool:
    return _is_number(x) and math.isfinite(x)


def _joint_vector(x: Any) -> bool:
    return isinstance(x, list) and len(x) == N_ARM_JOINTS and all(_finite_number(v) for v in x)


def _int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _optional_int(x: Any) -> bool:
    return x is None or _int(x)


def _str(x: Any) -> bool:
    return isinstance(x, str)


def _str_list(x: Any) -> bool:
    return isinstance(x, list) and all(isinstance(v, str) for v in x)


def _mode(x: Any) -> bool:
    return x in MODES


def _positive_number(x: Any) -> bool:
    return _finite_number(x) and x > 0


def _teleop(x: Any) -> bool:
    return (
        isinstance(x, dict)
        and _joint_vector(x.get("q"))
        and _finite_number(x.get("gripper"))
        and _finite_number(x.get("stamp"))
    )


# (required fields -> validator, optional fields -> validator, number of blobs)
_SCHEMAS: dict[str, tuple[dict[str, Any], dict[str, Any], int]] = {
    STATE: (
        {
            "q": _joint_vector,
            "gripper": _finite_number,
            "stamp": _finite_number,
            "cmd_seq": _int,
            "mode": _mode,
        },
        {"teleop": _teleop},
        0,
    ),
    IMAGE: ({"camera": _str, "format": _str, "stamp": _finite_number}, {}, 1),
    HELLO: (
        {"client": _str, "mode": _mode},
        {"max_command_age_s": _positive_number, "control": lambda x: isinstance(x, bool)},
        0,
    ),
    WELCOME: (
        {
            "reply_to": _int,
            "backend": _str,
            "mode": _mode,
            "cameras": _str_list,
            "joint_names": _str_list,
            "rate_hz": _finite_number,
        },
        {"command_acks": lambda x: isinstance(x, bool)},
        0,
    ),
    COMMAND: ({"q": _joint_vector, "gripper": _finite_number}, {}, 0),
    HOLD: ({}, {}, 0),
    BYE: ({}, {}, 0),
    EXPERT: ({}, {}, 0),
    EXPERT_ACTION: (
        {
            "reply_to": _int,
            "q": _joint_vector,
            "gripper": _finite_number,
            "done": lambda x: isinstance(x, bool),
            "episode": _int,
        },
        {},
        0,
    ),
    RESET: ({"seed": _optional_int}, {}, 0),
    ACK: ({"reply_to": _int}, {}, 0),
    ERROR: ({"reply_to": _optional_int, "code": _str, "message": _str}, {}, 0),
}
MESSAGE_TYPES = tuple(_SCHEMAS)
_HEADER = {"v": _int, "type": _str, "t": _finite_number, "seq": _int, "sid": _str}


@dataclass
class Message:
    """A decoded, validated message."""

    type: str
    t: float
    seq: int
    sid: str
    body: dict[str, Any]
    blobs: list[bytes] = field(default_factory=list)


def _has_non_finite(x: Any) -> bool:
    if isinstance(x, float):
        return not math.isfinite(x)
    if isinstance(x, (list, tuple)):
        return any(_has_non_finite(v) for v in x)
    if isinstance(x, dict):
        return any(_has_non_finite(v) for v in x.values())
    return False


def _invalid(msg_type: str, name: str, value: Any) -> MalformedMessageError:
    error = NonFiniteValueError if _has_non_finite(value) else MalformedMessageError
    return error(f"{msg_type!r} message has an invalid {name!r}: {value!r}")


def _validate(msg_type: str, body: dict[str, Any], n_blobs: int) -> None:
    if msg_type not in _SCHEMAS:
        raise MalformedMessageError(f"unknown message type {msg_type!r}; expected one of {MESSAGE_TYPES}")
    required, optional, want_blobs = _SCHEMAS[msg_type]
    for name, ok in required.items():
        if name not in body:
            raise MalformedMessageError(f"{msg_type!r} message is missing field {name!r}")
        if not ok(body[name]):
            raise _invalid(msg_type, name, body[name])
    for name, ok in optional.items():
        if name in body and not ok(body[name]):
            raise _invalid(msg_type, name, body[name])
    if n_blobs != want_blobs:
        raise MalformedMessageError(f"{msg_type!r} message needs {want_blobs} binary frame(s), got {n_blobs}")


def new_session_id() -> str:
    return os.urandom(6).hex()


class Encoder:
    """Builds messages for one sender: stamps ``v``, ``t``, a strictly increasing ``seq`` and ``sid``."""

    def __init__(self, sid: str | None = None) -> None:
        self.sid = sid or new_session_id()
        self._seq = 0

    @property
    def last_seq(self) -> int:
        return self._seq

    def encode(self, msg_type: str, body: dict[str, Any] | None = None, blobs: tuple = ()) -> list[bytes]:
        """Validate and serialise; returns the frames to send. Raises ``MalformedMessageError``."""
        body = dict(body or {})
        _validate(msg_type, body, len(blobs))
        self._seq += 1
        header = {
            "v": PROTOCOL_VERSION,
            "type": msg_type,
            "t": time.time(),
            "seq": self._seq,
            "sid": self.sid,
        }
        overlap = set(header) & set(body)
        if overlap:
            raise MalformedMessageError(f"body fields {sorted(overlap)} clash with header fields")
        try:
            head = json.dumps({**header, **body}, allow_nan=False, separators=(",", ":")).encode("utf-8")
        except (TypeError, ValueError) as e:  # NaN/inf or a non-JSON value
            raise MalformedMessageError(f"cannot encode {msg_type!r} message: {e}") from e
        return [head, *(bytes(b) for b in blobs)]


def decode(frames: list[bytes]) -> Message:
    """Parse and validate one multipart message. Raises a ``ProtocolError`` subclass."""
    if not frames:
        raise MalformedMessageError("empty message (no frames)")
    try:
        obj = json.loads(bytes(frames[0]).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise MalformedMessageError(f"header frame is not UTF-8 JSON: {e}") from e
    if not isinstance(obj, dict):
        raise MalformedMessageError(f"header frame must be a JSON object, got {type(obj).__name__}")
    # Check the version first so that a newer/older peer gets the most useful error.
    if "v" not in obj:
        raise MalformedMessageError("message has no protocol version field 'v'")
    if obj["v"] != PROTOCOL_VERSION:
        raise VersionMismatchError(
            f"protocol version mismatch: peer speaks v{obj['v']!r}, this side speaks v{PROTOCOL_VERSION}. "
            "Copy bridge.py and protocol.py from the same lerobot_fbwm release as the plugin to the robot."
        )
    for name, ok in _HEADER.items():
        if name not in obj or not ok(obj[name]):
            raise MalformedMessageError(
                f"message header field {name!r} is missing or invalid: {obj.get(name)!r}"
            )
    body = {k: v for k, v in obj.items() if k not in _HEADER}
    _validate(obj["type"], body, len(frames) - 1)
    return Message(
        type=obj["type"],
        t=float(obj["t"]),
        seq=obj["seq"],
        sid=obj["sid"],
        body=body,
        blobs=[bytes(b) for b in frames[1:]],
    )


class OrderChecker:
    """Rejects messages that are not newer than the last one accepted from the same sender.

    ``seq`` must strictly increase and ``t`` must not go backwards per sender session (``sid``); a
    sender that restarts gets a new ``sid`` and so starts a new sequence. Several senders may share
    one checker (the bridge serves the robot plugin and a teleoperator at the same time).
    """

    MAX_SENDERS = 64

    def __init__(self) -> None:
        self._last: dict[str, tuple[int, float]] = {}

    def check(self, msg: Message) -> bool:
        """Raise ``OutOfOrderError`` for a stale message; return True for the first message of a sender."""
        last = self._last.pop(msg.sid, None)
        if last is not None:
            last_seq, last_t = last
            error = None
            if msg.seq <= last_seq:
                error = f"seq {msg.seq} after seq {last_seq}"
            elif msg.t < last_t:
                error = f"timestamp {msg.t:.6f} is {last_t - msg.t:.6f} s older than the previous message"
            if error:
                self._last[msg.sid] = last
                raise OutOfOrderError(f"out-of-order {msg.type!r} message from sender {msg.sid}: {error}")
        self._last[msg.sid] = (msg.seq, msg.t)  # re-inserted last: the dict stays in recency order
        while len(self._last) > self.MAX_SENDERS:
            self._last.pop(next(iter(self._last)))
        return last is None


class CommandClock:
    """How long ago a sender sent a message, on the receiver's clock, whatever the offset of the two clocks.

    ``t`` is the sender's wall clock, so ``received - t`` is the transit time plus the (unknown) clock
    offset between the two machines. Per sender session the smallest value seen stands for the offset plus
    the fastest transit; a message's age is how much later than that it arrived. A network or process
    stall that delivers a backlog therefore shows as an age of about the stall's length, even when the
    robot's and the PC's clocks differ by minutes. The first messages of a session set the baseline, so a
    backlog that arrives before anything else from a new sender is not recognised (a sender always starts
    with ``hello``, a request it waits for).
    """

    MAX_SENDERS = 64

    def __init__(self) -> None:
        self._baseline: dict[str, float] = {}

    def age(self, msg: Message, received: float) -> float:
        """Seconds between the sending of ``msg`` and ``received`` (receiver wall clock), >= 0."""
        lag = received - msg.t
        baseline = self._baseline.pop(msg.sid, None)
        if baseline is None or lag < baseline:
            baseline = lag
        self._baseline[msg.sid] = baseline  # re-inserted last: the dict stays in recency order
        while len(self._baseline) > self.MAX_SENDERS:
            self._baseline.pop(next(iter(self._baseline)))
        return lag - baseline


# ---- limits ------------------------------------------------------------------------------------------


@dataclass
class ClampedTarget:
    """What ``clamp_target`` made of a target, and which clamps changed it."""

    q: list[float]
    gripper: float
    clipped_to_limits: bool
    capped_by_max_relative_target: bool


def _clip(x: float, lo: float, hi: float) -> float:
    return min(max(x, lo), hi)


def clamp_target(
    q: Sequence[float],
    gripper: float,
    q_measured: Sequence[float] | None,
    max_relative_target: float | None,
    lower: Sequence[float] = JOINT_LOWER,
    upper: Sequence[float] = JOINT_UPPER,
    gripper_min: float = GRIPPER_MIN,
    gripper_max: float = GRIPPER_MAX,
) -> ClampedTarget:
    """Clamp to the joint limits, then cap the per-step change relative to the measured position.

    The caller has refused non-finite values. The cap comes after the limit clamp so that the result is
    both within the limits and within ``max_relative_target`` of where the arm really is (measured, not
    last commanded: a lagging arm must not be yanked towards a target the policy keeps repeating).
    """
    requested = [float(x) for x in q]
    clipped = [_clip(x, lo, hi) for x, lo, hi in zip(requested, lower, upper, strict=True)]
    g = _clip(float(gripper), gripper_min, gripper_max)
    limits_hit = clipped != requested or g != gripper
    capped = False
    if max_relative_target is not None and q_measured is not None:
        if max_relative_target <= 0:
            raise ValueError(f"max_relative_target must be > 0 or None, got {max_relative_target}")
        out = []
        for x, m, lo_limit, hi_limit in zip(clipped, q_measured, lower, upper, strict=True):
            lo, hi = max(m - max_relative_target, lo_limit), min(m + max_relative_target, hi_limit)
            if lo > hi:
                # Measured so far outside the limits that the cap window misses them: the nearest limit
                # is the only acceptable target.
                lo = hi = _clip(m, lo_limit, hi_limit)
            out.append(_clip(x, lo, hi))
        capped = out != clipped
        clipped = out
    return ClampedTarget(clipped, g, limits_hit, capped)


# ---- CURVE keys (zmq.auth certificate files) ----------------------------------------------------------


@dataclass(frozen=True)
class KeyFiles:
    """Where ``write_keys`` put the files, and which side needs which.

    Robot (bridge): ``server_secret`` (``--server-key``) and ``allowed_clients`` (``--allowed-clients``).
    PC (plugin): ``server_public`` (``--robot.server_public_key``) and ``client_secret``
    (``--robot.client_key``).
    """

    server_secret: Path
    allowed_clients: Path
    server_public: Path
    client_secret: Path


def write_keys(out_dir: str | Path, client: str = "client") -> KeyFiles:
    """A server keypair and a client keypair in zmq.auth's certificate format, laid out per machine.

    ``OUT/robot/`` is what the robot needs (the server's keypair and the allowed clients' public keys),
    ``OUT/pc/`` what the PC needs (the server's public key and the client's secret key). An existing
    server keypair is kept, so running it again with another ``client`` name adds a client.
    """
    import zmq.auth

    out = Path(out_dir)
    robot, pc = out / "robot", out / "pc"
    allowed = robot / "allowed_clients"
    for d in (robot, pc, allowed):
        d.mkdir(parents=True, exist_ok=True)
    server_secret = robot / "server.key_secret"
    if not server_secret.exists():
        zmq.auth.create_certificates(str(robot), "server")
    shutil.copy(robot / "server.key", pc / "server.key")
    client_secret = pc / f"{client}.key_secret"
    if client_secret.exists():
        raise FileExistsError(f"{client_secret} exists: pick another client name (--client NAME)")
    zmq.auth.create_certificates(str(pc), client)
    # The client's public half belongs on the robot only: it is what the bridge allows.
    shutil.move(str(pc / f"{client}.key"), str(allowed / f"{client}.key"))
    for secret in (server_secret, client_secret):
        secret.chmod(0o600)  # secret keys: readable by their owner only, like an ssh key
    return KeyFiles(server_secret, allowed, pc / "server.key", client_secret)


class KeyFileError(ValueError):
    """A key file is missing, unreadable or of the wrong kind (public where a secret key is needed)."""


def _load(path: str | Path, what: str, need_secret: bool) -> tuple[bytes, bytes | None]:
    import zmq.auth

    path = Path(path).expanduser()
    if not path.is_file():
        raise KeyFileError(f"{what} {path}: no such file")
    try:
        public, secret = zmq.auth.load_certificate(str(path))
    except (OSError, ValueError) as e:
        raise KeyFileError(f"{what} {path} is not a zmq.auth certificate file: {e}") from e
    if need_secret and secret is None:
        raise KeyFileError(
            f"{what} {path} holds only a public key: give the matching .key_secret file "
            "(written by `lerobot-fbwm-bridge keys --out DIR`)"
        )
    return public, secret


@dataclass(frozen=True)
class ServerKeys:
    """The bridge's keypair and the directory of the client public keys it accepts."""

    public: bytes
    secret: bytes
    allowed_clients: Path
    allowed: tuple[bytes, ...]


@dataclass(frozen=True)
class ClientKeys:
    """A client's keypair and the bridge's public key it expects, and where they came from (for errors)."""

    server_public: bytes
    public: bytes
    secret: bytes
    server_public_path: str
    client_path: str
    server_option: str = "--robot.server_public_key"
    client_option: str = "--robot.client_key"

    def apply(self, sock: Any) -> None:
        """Make ``sock`` (a zmq socket, before ``connect``) a CURVE client of the bridge."""
        sock.curve_serverkey = self.server_public
        sock.curve_publickey = self.public
        sock.curve_secretkey = self.secret


def load_server_keys(server_key: str | Path, allowed_clients: str | Path) -> ServerKeys:
    """``--server-key`` (the server's ``.key_secret``) and ``--allowed-clients`` (a directory of ``.key``)."""
    import zmq.auth

    public, secret = _load(server_key, "--server-key", need_secret=True)
    directory = Path(allowed_clients).expanduser()
    if not directory.is_dir():
        raise KeyFileError(f"--allowed-clients {directory}: no such directory")
    allowed = tuple(zmq.auth.load_certificates(str(directory)))
    if not allowed:
        raise KeyFileError(
            f"--allowed-clients {directory} holds no client public key (*.key): copy the client.key of "
            "every PC that may connect there"
        )
    assert secret is not None
    return ServerKeys(public, secret, directory, allowed)


def load_client_keys(
    server_public_key: str | Path,
    client_key: str | Path,
    options: tuple[str, str] = ("--robot.server_public_key", "--robot.client_key"),
) -> ClientKeys:
    """The bridge's ``server.key`` and this client's ``.key_secret``; ``options`` name them in errors."""
    server_public, _ = _load(server_public_key, options[0], need_secret=False)
    public, secret = _load(client_key, options[1], need_secret=True)
    assert secret is not None
    return ClientKeys(server_public, public, secret, str(server_public_key), str(client_key), *options)


def client_keys_from(
    server_public_key: str | None,
    client_key: str | None,
    options: tuple[str, str] = ("--robot.server_public_key", "--robot.client_key"),
) -> ClientKeys | None:
    """Keys from the two options, else from ``ENV_SERVER_PUBLIC_KEY`` / ``ENV_CLIENT_KEY``; None: no CURVE.

    The environment serves the clients that have no key options of their own (the teleoperators).
    """
    if server_public_key is None and client_key is None:
        server_public_key = os.environ.get(ENV_SERVER_PUBLIC_KEY) or None
        client_key = os.environ.get(ENV_CLIENT_KEY) or None
        options = (f"${ENV_SERVER_PUBLIC_KEY}", f"${ENV_CLIENT_KEY}")
        if server_public_key is None and client_key is None:
            return None
    if server_public_key is None or client_key is None:
        raise KeyFileError(
            f"CURVE needs both the bridge's public key ({options[0]}) and this client's secret key "
            f"({options[1]}); got only one"
        )
    return load_client_keys(server_public_key, client_key, options)


# ---- what happened to a client's security handshake ---------------------------------------------------


class HandshakeWatch:
    """Follows a client socket's ZMTP handshakes through a socket monitor (create it before ``connect``).

    Tells apart "nothing answers" (no TCP connection) from "the bridge answers but the security handshake
    fails", and why it fails, so a key mistake is reported as one, at once, instead of as a timeout.
    """

    def __init__(self, sock: Any) -> None:
        import zmq

        self._zmq = zmq
        self._sock = sock
        mask = (
            zmq.EVENT_CONNECTED
            | zmq.EVENT_HANDSHAKE_SUCCEEDED
            | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL
            | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
            | zmq.EVENT_HANDSHAKE_FAILED_AUTH
        )
        self._monitor: Any = sock.get_monitor_socket(mask)
        self.connected = False  # a TCP connection was made at least once
        self.succeeded = False
        # ("auth" | "protocol" | "no_detail", event value) -> how many times; zmq retries every ~0.1 s.
        self.failures: dict[tuple[str, int], int] = {}

    def poll(self) -> None:
        """Read the events that arrived so far."""
        from zmq.utils.monitor import recv_monitor_message

        zmq = self._zmq
        kinds = {
            zmq.EVENT_HANDSHAKE_FAILED_AUTH: "auth",
            zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL: "protocol",
            zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL: "no_detail",
        }
        while self._monitor is not None and self._monitor.poll(0):
            event = recv_monitor_message(self._monitor)
            kind = int(event["event"])
            if kind == zmq.EVENT_CONNECTED:
                self.connected = True
            elif kind == zmq.EVENT_HANDSHAKE_SUCCEEDED:
                self.succeeded = True
                self.failures.clear()
            elif kind in kinds:
                failure = (kinds[kind], int(event["value"]))
                self.failures[failure] = self.failures.get(failure, 0) + 1

    @property
    def failure(self) -> tuple[str, int] | None:
        """The most telling failure seen: the peer's refusal or a mechanism mismatch, else one without
        detail (what a wrong server key gives, and a mismatch now and then, when the peer hangs up before
        its greeting is read), once it repeated: a later attempt may tell more."""
        for failure in self.failures:
            if failure[0] != "no_detail":
                return failure
        repeated = [f for f, n in self.failures.items() if n >= 3]
        return repeated[0] if repeated else None

    def problem(self, endpoint: str, keys: ClientKeys | None, gave_up: bool = False) -> str | None:
        """What to tell the user about a failed handshake (None: none failed); ``gave_up``: the caller's
        deadline passed, so a TCP connection without a completed handshake counts as a failure too."""
        self.poll()
        failure = self.failure
        if failure is None and not (gave_up and self.connected and not self.succeeded):
            return None
        kind, value = failure or ("no_detail", 0)
        mismatch = getattr(self._zmq, "PROTOCOL_ERROR_ZMTP_MECHANISM_MISMATCH", 0x11000002)
        if kind == "auth":
            return (
                f"the bridge at {endpoint} refused this client's key {keys.client_path if keys else ''} "
                f"({keys.client_option if keys else 'no key'}): its public half is not in the bridge's "
                "--allowed-clients directory. Copy the matching public key (DIR/robot/allowed_clients/*.key from "
                "`lerobot-fbwm-bridge keys --out DIR`) into that directory on the robot and restart the bridge."
            )
        if keys is None:  # a client without keys fails only against a bridge that requires them
            return (
                f"the bridge at {endpoint} requires CURVE keys and this client has none: set "
                "--robot.server_public_key=DIR/pc/server.key and --robot.client_key=DIR/pc/client.key_secret "
                f"(or ${ENV_SERVER_PUBLIC_KEY} and ${ENV_CLIENT_KEY}); see docs/real_robot.md, Security."
            )
        if kind == "protocol" and value == mismatch:
            return (
                f"the bridge at {endpoint} does not use CURVE but this client has keys ({keys.server_option}, "
                f"{keys.client_option}): start the bridge with --server-key and --allowed-clients, or connect "
                "without keys."
            )
        return (
            f"the CURVE handshake with the bridge at {endpoint} failed: check {keys.server_option}="
            f"{keys.server_public_path}; it must be the server.key written together with the bridge's "
            "--server-key (server.key_secret) by the same `lerobot-fbwm-bridge keys` run. (A bridge started "
            "without --server-key does not use CURVE: then connect without keys.)"
        )

    def close(self) -> None:
        if self._monitor is not None:
            # Ignore a socket already closed: the monitor goes with it.
            with contextlib.suppress(self._zmq.ZMQError):
                self._sock.disable_monitor()
            self._monitor.close(linger=0)
            self._monitor = None
