"""The bridge wire protocol: round trips, and clear errors for bad versions, frames and ordering."""

from __future__ import annotations

import json

import pytest

from lerobot_fbwm.robot import protocol as P

STATE_BODY = {
    "q": [0.0, 1.0, -1.0, 0.1, 0.2, 0.3],
    "gripper": 50.0,
    "stamp": 12.5,
    "cmd_seq": 3,
    "mode": "command",
}


def _frames(**header) -> list[bytes]:
    base = {"v": P.PROTOCOL_VERSION, "type": P.STATE, "t": 1.0, "seq": 1, "sid": "abc", **STATE_BODY}
    base.update(header)
    return [json.dumps({k: v for k, v in base.items() if v is not ...}).encode()]


def test_round_trip_stamps_every_message():
    enc = P.Encoder(sid="s1")
    first = P.decode(enc.encode(P.STATE, STATE_BODY))
    image = P.decode(
        enc.encode(P.IMAGE, {"camera": "head", "format": "jpeg", "stamp": 1.0}, (b"\xff\xd8jpeg",))
    )
    assert (first.type, first.seq, first.sid, first.body) == (P.STATE, 1, "s1", STATE_BODY)
    assert image.seq == 2 and image.t >= first.t and image.blobs == [b"\xff\xd8jpeg"]
    teleop = {**STATE_BODY, "teleop": {"q": [0.0] * 6, "gripper": 10.0, "stamp": 2.0}}
    assert P.decode(enc.encode(P.STATE, teleop)).body["teleop"]["gripper"] == 10.0


def test_version_mismatch_is_rejected_with_a_clear_error():
    with pytest.raises(
        P.VersionMismatchError, match=r"peer speaks v2, this side speaks v1.*same lerobot_fbwm release"
    ):
        P.decode(_frames(v=2))


@pytest.mark.parametrize(
    ("frames", "match"),
    [
        ([], "empty message"),
        ([b"\xff\xfe"], "not UTF-8 JSON"),
        ([b"[1, 2]"], "must be a JSON object"),
        (_frames(v=...), "no protocol version"),
        (_frames(seq="7"), "header field 'seq'"),
        (_frames(type="launch"), "unknown message type 'launch'"),
        (_frames(q=[0.0] * 5), "invalid 'q'"),
        (_frames(gripper=None), "invalid 'gripper'"),
        (_frames(cmd_seq=...), "missing field 'cmd_seq'"),
        (_frames(mode="drive"), "invalid 'mode'"),
        (_frames(teleop={"q": [0.0] * 6}), "invalid 'teleop'"),
        ([*_frames(), b"unexpected blob"], "needs 0 binary frame"),
    ],
)
def test_malformed_messages_raise(frames, match):
    with pytest.raises(P.MalformedMessageError, match=match):
        P.decode(frames)


def test_encoder_refuses_non_finite_and_invalid_bodies():
    enc = P.Encoder()
    with pytest.raises(P.MalformedMessageError, match="invalid 'q'"):
        enc.encode(P.COMMAND, {"q": [0.0, float("nan"), 0, 0, 0, 0], "gripper": 1.0})
    with pytest.raises(P.MalformedMessageError, match="invalid 'gripper'"):
        enc.encode(P.COMMAND, {"q": [0.0] * 6, "gripper": float("inf")})
    with pytest.raises(P.MalformedMessageError, match="needs 1 binary frame"):
        enc.encode(P.IMAGE, {"camera": "head", "format": "jpeg", "stamp": 1.0})
    assert enc.last_seq == 0  # nothing was stamped for refused messages


def test_out_of_order_seq_and_timestamps_are_rejected():
    checker = P.OrderChecker()
    msg = P.decode(_frames(seq=5, t=10.0))
    assert checker.check(msg) is True  # first message of this sender
    with pytest.raises(P.OutOfOrderError, match="seq 5 after seq 5"):
        checker.check(P.decode(_frames(seq=5, t=11.0)))
    with pytest.raises(P.OutOfOrderError, match="seq 4 after seq 5"):
        checker.check(P.decode(_frames(seq=4, t=11.0)))
    with pytest.raises(P.OutOfOrderError, match=r"timestamp 9\.000000 is 1\.000000 s older"):
        checker.check(P.decode(_frames(seq=6, t=9.0)))
    assert checker.check(P.decode(_frames(seq=6, t=10.5))) is False  # still accepted after the rejects


def test_order_checker_tracks_senders_separately_and_accepts_a_restart():
    checker = P.OrderChecker()
    for seq in (1, 2):
        for sid in ("robot", "teleop"):
            checker.check(P.decode(_frames(seq=seq, t=float(seq), sid=sid)))
    # A restarted sender has a new session id and starts counting again.
    assert checker.check(P.decode(_frames(seq=1, t=0.5, sid="robot-restarted"))) is True


def test_bye_and_the_hello_control_flag_round_trip():
    enc = P.Encoder()
    assert P.decode(enc.encode(P.BYE)).type == P.BYE
    hello = P.decode(enc.encode(P.HELLO, {"client": "c", "mode": "command", "control": False}))
    assert hello.body["control"] is False
    with pytest.raises(P.MalformedMessageError, match="invalid 'control'"):
        enc.encode(P.HELLO, {"client": "c", "mode": "command", "control": "yes"})


@pytest.mark.parametrize("number", ["NaN", "Infinity", "-Infinity", "1e999"])
def test_a_hand_made_non_finite_command_is_refused_on_decoding(number):
    head = (
        f'{{"v": {P.PROTOCOL_VERSION}, "type": "command", "t": 1.0, "seq": 1, "sid": "x", '
        f'"q": [0, 0, {number}, 0, 0, 0], "gripper": 1.0}}'
    )
    with pytest.raises(P.NonFiniteValueError, match="invalid 'q'"):
        P.decode([head.encode()])
    with pytest.raises(P.MalformedMessageError) as err:  # a short vector is malformed, not non-finite
        P.decode([head.replace(f", {number}", "").encode()])
    assert not isinstance(err.value, P.NonFiniteValueError)


def test_clamp_target_limits_then_caps_relative_to_the_measured_position():
    mid = [(lo + hi) / 2 for lo, hi in zip(P.JOINT_LOWER, P.JOINT_UPPER, strict=True)]
    out = P.clamp_target([hi + 1 for hi in P.JOINT_UPPER], 120.0, None, None)
    assert out.q == list(P.JOINT_UPPER) and out.gripper == P.GRIPPER_MAX and out.clipped_to_limits
    out = P.clamp_target([m + 1 for m in mid], 50.0, mid, 0.25)
    assert out.q == pytest.approx([m + 0.25 for m in mid]) and out.capped_by_max_relative_target
    assert not out.clipped_to_limits
    # Measured far outside the limits: the nearest limit, never outside it.
    low = [lo - 1 for lo in P.JOINT_LOWER]
    assert P.clamp_target(mid, 50.0, low, 0.2).q == list(P.JOINT_LOWER)
    assert P.clamp_target(mid, 150.0, None, None, gripper_max=80.0).gripper == 80.0
    with pytest.raises(ValueError, match="max_relative_target must be > 0"):
        P.clamp_target(mid, 50.0, mid, 0.0)
