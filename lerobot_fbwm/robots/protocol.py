"""Wire protocol between the ``r1lite_follower`` robot plugin and the robot-side bridge.

This module is deliberately dependency-free (standard library only, Python >= 3.10) because it is
copied to the robot next to ``bridge.py`` and runs under the robot's own ROS Python.

Transport (ZeroMQ, two sockets, both bound by the bridge):

* ``state`` stream: bridge ``PUB`` -> plugin ``SUB`` (default port ``DEFAULT_STATE_PORT``, 5555).
  Carries ``state`` and ``image`` messages as fast as the bridge gets them.
* ``command`` channel: plugin ``DEALER`` -> bridge ``ROUTER`` (default port ``DEFAULT_CMD_PORT``,
  5556). Carries requests (``hello``, ``expert``, ``reset``), which get exactly one reply each, and
  the one-way messages ``command`` and ``hold``, which get a reply only when the bridge rejects them
  (an ``error``).
  DEALER/ROUTER rather than REQ/REP, because a REQ socket wedges when the peer dies mid-request.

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
  that arrive older than that and holds once its target is older than that, see ``CommandClock``).
* ``welcome`` (reply to ``hello``): ``backend`` (str), ``mode`` (str), ``cameras`` (list of str),
  ``joint_names`` (list of str), ``rate_hz`` (float, nominal state rate).
* ``command``: ``q`` (6 floats), ``gripper`` (float): absolute targets.
* ``hold``: no body: command the last measured position (used when the plugin disconnects).
* ``expert`` (sim backend only): no body; reply ``expert_action`` = ``q``, ``gripper``, ``done``
  (bool), ``episode`` (int).
* ``reset`` (sim backend only): ``seed`` (int or null); reply ``ack``.
* ``ack``: ``reply_to`` (int). ``error``: ``reply_to`` (int or null), ``code`` (str), ``message`` (str).

Replies carry ``reply_to`` = the request's ``seq``. A ``command`` that arrives later than the session's
maximum command age (a stalled network delivering a backlog) is not executed: the bridge holds and answers
``error`` with code ``stale``. ``NaN``/``inf`` can never be encoded (JSON is
written with ``allow_nan=False``) so a non-finite target cannot reach the robot by accident.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field
from typing import Any

PROTOCOL_VERSION = 1
N_ARM_JOINTS = 6

# Default TCP ports of the two sockets; the bridge, the robot plugin and the teleoperators all use these.
DEFAULT_STATE_PORT = 5555
DEFAULT_CMD_PORT = 5556

STATE = "state"
IMAGE = "image"
HELLO = "hello"
WELCOME = "welcome"
COMMAND = "command"
HOLD = "hold"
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


class ProtocolError(ValueError):
    """Base class for every protocol violation."""


class VersionMismatchError(ProtocolError):
    """The peer speaks another protocol version."""


class MalformedMessageError(ProtocolError):
    """The frames do not form a valid message."""


class OutOfOrderError(ProtocolError):
    """A message is older than one already received from the same sender."""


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
    HELLO: ({"client": _str, "mode": _mode}, {"max_command_age_s": _positive_number}, 0),
    WELCOME: (
        {
            "reply_to": _int,
            "backend": _str,
            "mode": _mode,
            "cameras": _str_list,
            "joint_names": _str_list,
            "rate_hz": _finite_number,
        },
        {},
        0,
    ),
    COMMAND: ({"q": _joint_vector, "gripper": _finite_number}, {}, 0),
    HOLD: ({}, {}, 0),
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


def _validate(msg_type: str, body: dict[str, Any], n_blobs: int) -> None:
    if msg_type not in _SCHEMAS:
        raise MalformedMessageError(f"unknown message type {msg_type!r}; expected one of {MESSAGE_TYPES}")
    required, optional, want_blobs = _SCHEMAS[msg_type]
    for name, ok in required.items():
        if name not in body:
            raise MalformedMessageError(f"{msg_type!r} message is missing field {name!r}")
        if not ok(body[name]):
            raise MalformedMessageError(f"{msg_type!r} message has an invalid {name!r}: {body[name]!r}")
    for name, ok in optional.items():
        if name in body and not ok(body[name]):
            raise MalformedMessageError(f"{msg_type!r} message has an invalid {name!r}: {body[name]!r}")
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
