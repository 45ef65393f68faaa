"""Bridge server <-> robot plugin over loopback ZMQ with a scripted fake backend (no mujoco, no ROS).

Covers: connect timeout message, state/image/command flow, hold on disconnect, the bridge-side
command watchdog, passthrough enforcement, the plugin's state/camera watchdogs, and protocol errors
on both ends.
"""

from __future__ import annotations

import io
import json
import re
import threading
import time

import numpy as np
import pytest
import zmq
from PIL import Image

from lerobot_fbwm.robot import R1LiteCameraConfig, R1LiteFollowerConfig
from lerobot_fbwm.robot import protocol as P
from lerobot_fbwm.robot.bridge import ArmState, Backend, BridgeServer, Frame, ImageData, Target, check_bridge
from lerobot_fbwm.robot.links import (
    BridgeClient,
    BridgeConnectionError,
    BridgeRejectedError,
    CommandNotDeliveredError,
    CommandNotExecutedError,
    StateStream,
    WatchdogError,
)
from lerobot_fbwm.robot.loopback import free_port
from lerobot_fbwm.robot.r1lite_follower import R1LiteFollower
from lerobot_fbwm.robot.safety import ACTION_KEYS, target_to_action
from lerobot_fbwm.robot.teleoperators import R1LitePassthroughConfig
from lerobot_fbwm.robot.teleoperators.r1lite import R1LitePassthrough

HOME = np.array([0.0, 1.5, -1.5, 0.0, 0.0, 0.0])
# Conditions are polled, never slept for: a slow (or busy) machine only makes a test take longer.
DEADLINE_S = 5.0
POLL_S = 0.01


def _wait_until(condition, timeout_s: float = DEADLINE_S) -> bool:
    """Poll ``condition()`` every POLL_S until it is true (True) or ``timeout_s`` has passed (False)."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(POLL_S)
    return True


def _poll_until_raises(call, timeout_s: float = DEADLINE_S) -> None:
    """Call ``call()`` every POLL_S until it raises (the exception propagates) or ``timeout_s`` passes."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        call()
        time.sleep(POLL_S)


def _reported_age(error: BaseException) -> float:
    """The staleness a WatchdogError reports ("... for 0.31 s ...")."""
    match = re.search(r" for (\d+\.\d+) s", str(error))
    assert match, str(error)
    return float(match.group(1))


def _jpeg(color: tuple[int, int, int], size: tuple[int, int] = (64, 48)) -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", size, color).save(buf, format="JPEG")
    return buf.getvalue()


class FakeBackend(Backend):
    """Publishes a fresh state every tick while ``alive``; records every target it is sent."""

    name = "fake"
    rate_hz = 100.0

    def __init__(self) -> None:
        super().__init__(["head"])
        self.alive = True
        self.cameras_alive = True
        self.q = HOME.copy()
        self.counter = 0
        self.cmd_seq = -1
        self.targets: list[tuple[list[float], float]] = []
        self.teleop: Target | None = None
        self.frame = Frame(ImageData("jpeg", _jpeg((200, 10, 10)), time.time()), 1)

    def start(self) -> None: ...

    def stop(self) -> None: ...

    def tick(self) -> float:
        if self.alive:
            self.counter += 1
        if self.cameras_alive:
            self.frame = Frame(self.frame.image, self.frame.counter + 1)
        return 0.01

    def latest_state(self) -> ArmState | None:
        return ArmState(list(self.q), 40.0, time.time(), self.counter, self.cmd_seq) if self.counter else None

    def latest_frame(self, camera: str) -> Frame | None:
        return self.frame

    def latest_teleop_target(self) -> Target | None:
        return self.teleop

    def send_targets(self, q: list[float], gripper: float, cmd_seq: int) -> None:
        self.targets.append((list(q), gripper))
        self.q = np.asarray(q)  # a perfect position controller
        self.cmd_seq = cmd_seq


class ServerThread:
    def __init__(
        self, backend: Backend, mode: str = P.MODE_COMMAND, command_timeout_s: float = 5.0, **server_kwargs
    ) -> None:
        """``server_kwargs``: more ``BridgeServer`` arguments (``curve``, ``event_log``, ...)."""
        self.backend = backend
        self.state_port, self.cmd_port = free_port(), free_port()
        self.server = BridgeServer(
            backend,
            mode,
            "127.0.0.1",
            self.state_port,
            self.cmd_port,
            command_timeout_s=command_timeout_s,
            **server_kwargs,
        )
        self.stop_event = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        try:
            self.server.serve(self.stop_event, duration_s=60)
        finally:
            self.server.close()

    def stop(self) -> None:
        self.stop_event.set()
        self.thread.join(timeout=5)

    def robot_config(self, **kwargs) -> R1LiteFollowerConfig:
        defaults = {"cameras": {"head": R1LiteCameraConfig(32, 24)}, "connect_timeout_s": 5.0}
        return R1LiteFollowerConfig(
            state_port=self.state_port, cmd_port=self.cmd_port, **{**defaults, **kwargs}
        )


@pytest.fixture
def bridge():
    server = ServerThread(FakeBackend())
    yield server
    server.stop()


def test_connect_timeout_says_what_to_check():
    port = free_port()
    robot = R1LiteFollower(R1LiteFollowerConfig(state_port=free_port(), cmd_port=port, connect_timeout_s=0.5))
    start = time.monotonic()
    with pytest.raises(BridgeConnectionError) as err:
        robot.connect()
    # It gives up on its own (the bound only rules out a hang or the 10 s default connect_timeout_s).
    assert time.monotonic() - start < DEADLINE_S
    text = str(err.value)
    for needle in ("within 0.5 s", f"127.0.0.1:{port}", "bridge is running", "firewall", "--robot.host"):
        assert needle in text, text
    assert not robot.is_connected


def test_observation_command_and_hold_on_disconnect(bridge):
    robot = R1LiteFollower(bridge.robot_config(max_relative_target=0.1))
    robot.connect()
    obs = robot.get_observation()
    assert obs["head"].shape == (24, 32, 3) and np.abs(obs["head"].astype(int) - (200, 10, 10)).max() < 15
    np.testing.assert_allclose([obs[k] for k in ACTION_KEYS[:6]], HOME)
    assert obs["gripper.pos"] == 40.0
    sent = robot.send_action(target_to_action(HOME + 1.0, 20.0))
    np.testing.assert_allclose([sent[k] for k in ACTION_KEYS[:6]], HOME + 0.1)
    assert _wait_until(lambda: bridge.backend.targets)
    q, g = bridge.backend.targets[0]
    np.testing.assert_allclose(q, [sent[k] for k in ACTION_KEYS[:6]])
    assert g == 20.0
    # The next state carries the command's seq: "fresh" = sampled after the command arrived.
    command_seq = robot.link._client._encoder.last_seq
    state = robot.link.wait_for_command(command_seq, timeout_s=2.0)
    assert state is not None and state.cmd_seq == command_seq
    robot.disconnect()
    assert _wait_until(lambda: len(bridge.backend.targets) >= 2)
    assert len(bridge.backend.targets) == 2  # the hold: measured position re-commanded
    np.testing.assert_allclose(bridge.backend.targets[1][0], q)


def test_bridge_holds_when_the_plugin_stops_commanding():
    server = ServerThread(FakeBackend(), command_timeout_s=0.2)
    try:
        robot = R1LiteFollower(server.robot_config(cameras={}))
        robot.connect()
        robot.send_action(target_to_action(HOME + 0.05, 30.0))
        # The plugin "crashed": no more commands. After command_timeout_s the bridge holds.
        assert _wait_until(lambda: len(server.backend.targets) >= 2), server.backend.targets
        np.testing.assert_allclose(server.backend.targets[1][0], HOME + 0.05)
        # Once, not every command_timeout_s: over three more timeouts nothing else is sent. (A slow
        # machine runs fewer server loops in this window, so it can only see fewer targets, never more.)
        quiet_until = time.monotonic() + 3 * server.server.command_timeout_s
        _wait_until(lambda: len(server.backend.targets) > 2 or time.monotonic() > quiet_until)
        assert len(server.backend.targets) == 2, server.backend.targets
        robot.disconnect()
    finally:
        server.stop()


def test_state_watchdog_stops_commanding_and_names_host_and_port(bridge):
    robot = R1LiteFollower(bridge.robot_config(cameras={}, watchdog_timeout_s=0.3))
    robot.connect()
    robot.get_observation()
    bridge.backend.alive = False  # the bridge stops publishing state
    with pytest.raises(WatchdogError) as err:
        _poll_until_raises(robot.get_observation)
    # Tripped because the state went stale for longer than watchdog_timeout_s, not spuriously.
    assert _reported_age(err.value) >= 0.3
    text = str(err.value)
    assert f"tcp://127.0.0.1:{bridge.state_port}" in text and "stopped commanding" in text
    assert "bridge process is still running" in text
    # Latched: even after the data resumes, nothing is sent until reconnecting.
    bridge.backend.alive = True
    resumed_at = time.monotonic()
    assert _wait_until(lambda: robot.link.latest_state().received > resumed_at)  # fresh data again
    n = len(bridge.backend.targets)
    with pytest.raises(WatchdogError):
        robot.send_action(target_to_action(HOME, 50.0))
    assert len(bridge.backend.targets) == n
    robot.disconnect()
    robot.connect()  # a fresh connection clears the latch
    robot.send_action(target_to_action(HOME, 50.0))
    robot.disconnect()


def test_camera_watchdog(bridge):
    robot = R1LiteFollower(bridge.robot_config(image_timeout_s=0.3))
    robot.connect()
    robot.get_observation()
    bridge.backend.cameras_alive = False
    with pytest.raises(WatchdogError, match="no fresh image from camera 'head'") as err:
        _poll_until_raises(robot.get_observation)
    assert _reported_age(err.value) >= 0.3  # stale for longer than image_timeout_s
    robot.disconnect()


def test_passthrough_mode_is_enforced_on_both_sides():
    backend = FakeBackend()
    server = ServerThread(backend, mode=P.MODE_PASSTHROUGH)
    try:
        commanding = R1LiteFollower(server.robot_config(cameras={}))
        with pytest.raises(BridgeRejectedError, match="runs in mode 'passthrough'"):
            commanding.connect()
        robot = R1LiteFollower(server.robot_config(cameras={}, mode="passthrough"))
        robot.connect()
        teleop = R1LitePassthrough(
            R1LitePassthroughConfig(
                state_port=server.state_port, cmd_port=server.cmd_port, gripper_invert=True
            )
        )
        teleop.connect()
        first = teleop.get_action()  # no vendor target yet: the measured pose
        np.testing.assert_allclose([first[k] for k in ACTION_KEYS[:6]], HOME)
        assert first["gripper.pos"] == 60.0  # inverted raw 40
        backend.teleop = Target(list(HOME + 0.2), 25.0, time.time())
        latest: dict = {}

        def teleop_target_arrived() -> bool:
            latest["action"] = teleop.get_action()
            return np.allclose([latest["action"][k] for k in ACTION_KEYS[:6]], HOME + 0.2)

        assert _wait_until(teleop_target_arrived), latest
        action = latest["action"]
        np.testing.assert_allclose([action[k] for k in ACTION_KEYS[:6]], HOME + 0.2)
        assert action["gripper.pos"] == 75.0
        assert robot.send_action(action) == action  # recorded as-is, never sent
        # Even a hand-crafted command is refused by the bridge.
        with zmq.Context() as ctx:
            client = BridgeClient(ctx, "127.0.0.1", server.cmd_port, "rogue", P.MODE_PASSTHROUGH)
            client.hello(timeout_s=2.0)
            client.send_oneway(P.COMMAND, {"q": list(HOME), "gripper": 0.0})
            with pytest.raises(BridgeRejectedError, match="passthrough mode.*refused"):
                _poll_until_raises(client.drain)  # the bridge's error reply arrives
            client.close()
        robot.disconnect()
        teleop.disconnect()
        assert backend.targets == []
    finally:
        server.stop()


def test_bridge_rejects_bad_client_messages(bridge):
    with zmq.Context() as ctx:
        sock = ctx.socket(zmq.DEALER)
        sock.connect(f"tcp://127.0.0.1:{bridge.cmd_port}")
        replies = []
        old = P.Encoder(sid="old-client")
        for frames in (
            [b'{"v": 99, "type": "hello"}'],
            [b"not json"],
            old.encode(P.HELLO, {"client": "x", "mode": "command"}),
            [old.encode(P.HOLD)[0].replace(b'"seq":2', b'"seq":1')],  # a replayed seq
            old.encode(P.EXPERT),  # the fake backend has no expert
        ):
            sock.send_multipart(frames)
            assert sock.poll(2000)
            replies.append(P.decode(sock.recv_multipart()).body)
        sock.close(linger=0)
    assert "VersionMismatchError" in replies[0]["message"] and "v99" in replies[0]["message"]
    assert "MalformedMessageError" in replies[1]["message"]
    assert replies[2]["backend"] == "fake"
    assert "OutOfOrderError" in replies[3]["message"]
    assert replies[4]["code"] == P.ERR_UNSUPPORTED and "sim backend only" in replies[4]["message"]


def test_plugin_rejects_a_bridge_of_another_protocol_version():
    port = free_port()
    with zmq.Context() as ctx:
        pub = ctx.socket(zmq.PUB)
        pub.bind(f"tcp://127.0.0.1:{port}")
        stream = StateStream(ctx, "127.0.0.1", port)
        try:
            deadline = time.monotonic() + DEADLINE_S
            while time.monotonic() < deadline:
                pub.send_multipart([b'{"v": 2, "type": "state", "t": 1.0, "seq": 1, "sid": "new"}'])
                time.sleep(0.02)
                try:
                    stream.latest_state()
                except BridgeConnectionError as e:
                    assert "protocol version mismatch" in str(e)
                    break
            else:
                pytest.fail("version mismatch was not reported")
        finally:
            stream.close()
            pub.close(linger=0)


def test_check_client_reports_what_the_bridge_serves(bridge):
    report = check_bridge("127.0.0.1", bridge.state_port, bridge.cmd_port, P.MODE_COMMAND, seconds=0.5)
    assert report["welcome"]["backend"] == "fake" and report["welcome"]["cameras"] == ["head"]
    assert report["rates_hz"]["state"] > 10 and report["image_bytes"]["head"] > 100
    assert report["last_state"]["q"] == pytest.approx(list(HOME))
    with pytest.raises(TimeoutError, match="is the bridge running"):
        check_bridge("127.0.0.1", free_port(), free_port(), P.MODE_COMMAND, seconds=0.3)


# ---- faults: a lost link, a stalled network, a latched watchdog (found by examples/soak_*.py) ----------


def test_a_command_that_cannot_be_delivered_raises_and_latches():
    """A bridge that is gone: send_action refuses at once (so no frame is recorded for an action the arm
    never got), well before the state watchdog would notice, and the robot stays faulted."""
    server = ServerThread(FakeBackend())
    robot = R1LiteFollower(server.robot_config(cameras={}, watchdog_timeout_s=30.0))
    robot.connect()
    robot.send_action(target_to_action(HOME, 50.0))
    assert _wait_until(lambda: server.backend.targets)
    server.stop()  # the bridge closes its sockets: the plugin's connection goes away
    with pytest.raises(CommandNotDeliveredError, match="is not connected") as err:
        _poll_until_raises(lambda: robot.send_action(target_to_action(HOME, 50.0)))
    assert "--resume=true" in str(err.value)
    with pytest.raises(CommandNotDeliveredError):  # latched: the next observation raises it too
        robot.get_observation()
    robot.disconnect()


def _command_frames(encoder: P.Encoder, q, sent_at: float | None = None) -> list[bytes]:
    """A command as the plugin encodes it, optionally as if it had been sent at wall time ``sent_at``."""
    frames = encoder.encode(P.COMMAND, {"q": list(q), "gripper": 10.0})
    if sent_at is None:
        return frames
    head = json.loads(frames[0])
    head["t"] = sent_at
    return [json.dumps(head).encode(), *frames[1:]]


def test_a_stale_command_backlog_is_dropped_and_the_arm_holds():
    backend = FakeBackend()
    server = ServerThread(backend, command_timeout_s=5.0)
    try:
        with zmq.Context() as ctx:
            sock = ctx.socket(zmq.DEALER)
            sock.connect(f"tcp://127.0.0.1:{server.cmd_port}")
            enc = P.Encoder()
            # The plugin announces its watchdog window: the bridge's limit for this session (< 5 s).
            sock.send_multipart(
                enc.encode(P.HELLO, {"client": "t", "mode": "command", "max_command_age_s": 0.3})
            )
            assert sock.poll(2000) and P.decode(sock.recv_multipart()).type == P.WELCOME
            fresh = _command_frames(enc, HOME + 0.1)
            sent = json.loads(fresh[0])["t"]
            sock.send_multipart(fresh)  # executed, and acknowledged with its seq
            assert sock.poll(2000)
            ack = P.decode(sock.recv_multipart())
            assert ack.type == P.ACK and ack.body["reply_to"] == json.loads(fresh[0])["seq"], ack
            assert len(backend.targets) == 1  # the ack comes after the backend has the target
            # A stalled network: the next command, sent right after, arrives a second late.
            time.sleep(1.0)
            sock.send_multipart(_command_frames(enc, HOME + 0.5, sent_at=sent + 0.01))
            assert sock.poll(2000)
            reply = P.decode(sock.recv_multipart()).body
            assert reply["code"] == P.ERR_STALE and "not executed" in reply["message"], reply
            assert _wait_until(lambda: len(backend.targets) >= 2)
            np.testing.assert_allclose(backend.targets[-1][0], HOME + 0.1)  # a hold, never HOME + 0.5
            assert not any(np.allclose(q, HOME + 0.5) for q, _ in backend.targets)
            sock.close(linger=0)
    finally:
        server.stop()


def test_command_age_ignores_a_constant_clock_offset():
    """A PC whose clock is minutes off the robot's: ages are relative to the session's fastest message."""
    clock = P.CommandClock()
    enc = P.Encoder()

    def message(sent: float) -> P.Message:
        msg = P.decode(enc.encode(P.HOLD))
        msg.t = sent
        return msg

    offset = -300.0  # the sender's clock is 5 min behind
    now = 1000.0
    assert clock.age(message(now + offset - 0.002), now) == 0.0  # the hello sets the baseline
    assert clock.age(message(now + offset + 0.1 - 0.001), now + 0.1) == pytest.approx(0.0, abs=1e-9)
    assert clock.age(message(now + offset + 0.2), now + 1.7) == pytest.approx(1.499)  # 1.5 s late
    other = P.Encoder()  # another sender has its own baseline
    late = P.decode(other.encode(P.HOLD))
    late.t = now + 10.0
    assert clock.age(late, now + 2.0) == 0.0


def test_the_bridge_holds_once_the_target_is_older_than_the_plugins_window():
    backend = FakeBackend()
    server = ServerThread(backend, command_timeout_s=5.0)  # the bridge alone would wait 5 s
    try:
        robot = R1LiteFollower(server.robot_config(cameras={}, watchdog_timeout_s=0.3))
        robot.connect()
        robot.send_action(target_to_action(HOME + 0.05, 30.0))
        sent = time.monotonic()
        assert _wait_until(lambda: len(backend.targets) >= 2, timeout_s=3.0), backend.targets
        held_after = time.monotonic() - sent
        assert 0.25 < held_after < 2.0, held_after  # the plugin's 0.3 s window, not the bridge's 5 s
        robot.disconnect()
    finally:
        server.stop()


def test_a_latched_watchdog_reports_the_staleness_it_tripped_on(bridge):
    robot = R1LiteFollower(bridge.robot_config(cameras={}, watchdog_timeout_s=0.3))
    robot.connect()
    robot.get_observation()
    bridge.backend.alive = False
    assert _wait_until(lambda: robot.link._stream.tripped_at is not None)
    bridge.backend.alive = True  # data resumes: the state is fresh again, the trip stays latched
    assert _wait_until(lambda: time.monotonic() - robot.link.latest_state().received < 0.05)
    with pytest.raises(WatchdogError, match="latched") as err:
        robot.get_observation()
    assert _reported_age(err.value) >= 0.3  # the staleness at the trip, not the fresh state's age
    robot.disconnect()


# ---- every recorded frame's command was executed: the bridge acknowledges each command -----------------


class StallableBackend(FakeBackend):
    """A fake backend whose ``tick`` can block the bridge's whole loop, like SIGSTOP of the process."""

    def __init__(self) -> None:
        super().__init__()
        self.running = threading.Event()
        self.running.set()
        self.stalled = threading.Event()  # set once the bridge's loop is blocked

    def tick(self) -> float:
        if not self.running.is_set():
            self.stalled.set()
            self.running.wait()
            self.stalled.clear()
        return super().tick()

    def stall(self) -> None:
        """Block the bridge's loop; returns once it is blocked (nothing is read from then on)."""
        self.running.clear()
        assert self.stalled.wait(DEADLINE_S)


def test_send_action_returns_once_the_arm_has_the_command_and_a_stall_records_nothing():
    backend = StallableBackend()
    server = ServerThread(backend, command_timeout_s=5.0)
    try:
        robot = R1LiteFollower(server.robot_config(cameras={}, watchdog_timeout_s=0.3))
        robot.connect()
        robot.send_action(target_to_action(HOME + 0.05, 30.0))
        assert len(backend.targets) == 1  # no wait: send_action returned after the bridge's ack
        backend.stall()  # the bridge stalls, as under SIGSTOP or a stalled network
        started = time.monotonic()
        # No ack, and no state: the state watchdog ends the wait, or the window does, whichever is first.
        with pytest.raises((WatchdogError, CommandNotExecutedError)):
            robot.send_action(target_to_action(HOME + 0.1, 30.0))
        assert time.monotonic() - started < 0.3 + 0.25  # within the watchdog window (and a poll)
        # The state watchdog may end the wait before the window: resume once the command is older than it.
        time.sleep(max(0.0, started + 0.35 - time.monotonic()))
        backend.running.set()
        # The backlog is older than the window when the bridge resumes: dropped, never executed.
        assert _wait_until(lambda: len(backend.targets) >= 2)  # the bridge's hold
        assert not any(np.allclose(q, HOME + 0.1) for q, _ in backend.targets), backend.targets
        with pytest.raises((WatchdogError, CommandNotExecutedError)):  # latched until the robot reconnects
            robot.get_observation()
        robot.disconnect()
    finally:
        backend.running.set()
        server.stop()


def test_only_the_ack_counts_a_command_without_one_raises_and_latches(monkeypatch):
    """The state keeps coming, the arm even gets the target, but no ack arrives (lost, or the bridge died
    after taking it): send_action cannot know, so it raises and LeRobot records no frame for it."""
    original = BridgeServer._reply

    def reply_without_acks(self, identity: bytes, msg_type: str, body: dict) -> None:
        if msg_type != P.ACK:
            original(self, identity, msg_type, body)

    monkeypatch.setattr(BridgeServer, "_reply", reply_without_acks)
    server = ServerThread(FakeBackend())
    try:
        robot = R1LiteFollower(server.robot_config(cameras={}, watchdog_timeout_s=0.3))
        robot.connect()
        started = time.monotonic()
        with pytest.raises(CommandNotExecutedError, match="did not confirm command seq") as err:
            robot.send_action(target_to_action(HOME + 0.05, 30.0))
        assert time.monotonic() - started >= 0.3  # it waited the watchdog window for the ack
        assert err.value.reason == "unconfirmed"
        text = str(err.value)
        for needle in (
            "within 0.30 s",
            f"tcp://127.0.0.1:{server.state_port}",
            "stopped commanding",
            "--resume",
        ):
            assert needle in text, text
        with pytest.raises(CommandNotExecutedError):  # latched until the robot reconnects
            robot.get_observation()
        robot.disconnect()
    finally:
        server.stop()


def test_a_command_the_bridge_drops_as_stale_raises_at_once():
    backend = StallableBackend()
    server = ServerThread(backend, command_timeout_s=0.2)  # the bridge's own window is the shorter one
    try:
        robot = R1LiteFollower(server.robot_config(cameras={}, watchdog_timeout_s=3.0))
        robot.connect()
        backend.stall()
        threading.Timer(0.6, backend.running.set).start()  # a 0.6 s stall: the command arrives stale
        with pytest.raises(CommandNotExecutedError, match="dropped command seq .* as stale") as err:
            robot.send_action(target_to_action(HOME + 0.1, 30.0))
        assert err.value.reason == "stale" and "not executed" in str(err.value)
        assert not any(np.allclose(q, HOME + 0.1) for q, _ in backend.targets), backend.targets
        robot.disconnect()
    finally:
        backend.running.set()
        server.stop()


def test_the_plugin_refuses_to_command_through_a_bridge_that_does_not_confirm_commands(monkeypatch):
    """A bridge.py from before command acks (still on the robot): a commanding robot says what to copy."""
    original = BridgeServer._reply

    def old_bridge_reply(self, identity: bytes, msg_type: str, body: dict) -> None:
        if msg_type == P.WELCOME:
            body = {k: v for k, v in body.items() if k != "command_acks"}
        original(self, identity, msg_type, body)

    monkeypatch.setattr(BridgeServer, "_reply", old_bridge_reply)
    server = ServerThread(FakeBackend())
    try:
        robot = R1LiteFollower(server.robot_config(cameras={}))
        with pytest.raises(BridgeConnectionError, match="does not confirm the commands") as err:
            robot.connect()
        assert "bridge.py and protocol.py to the robot" in str(err.value) and not robot.is_connected
    finally:
        server.stop()
