"""The robot link's security (issue 32), over loopback only: loopback by default, CURVE keys on both sockets,
one operator at a time, and the joint limits enforced by the bridge itself.

Fast cases run ``BridgeServer`` in a thread with the scripted fake backend of ``test_bridge_server``;
the acceptance cases run ``bridge.py --backend=sim`` as a subprocess (the simulated arm) with keys on.
"""

from __future__ import annotations

import contextlib
import json
import math
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zmq
import zmq.auth

from lerobot_fbwm.robot import bridge
from lerobot_fbwm.robot import protocol as P
from lerobot_fbwm.robot.links import (
    BridgeAuthError,
    BridgeBusyError,
    BridgeClient,
    BridgeConnectionError,
    StateStream,
)
from lerobot_fbwm.robot.loopback import SimBridgeProcess, free_port
from lerobot_fbwm.robot.r1lite_follower import R1LiteFollower
from lerobot_fbwm.robot.safety import (
    ACTION_KEYS,
    JOINT_LOWER,
    JOINT_UPPER,
    make_safe_target,
    target_to_action,
)
from tests.robot.test_bridge_server import HOME, FakeBackend, ServerThread, _poll_until_raises, _wait_until

CONNECT_TIMEOUT_S = 3.0


@pytest.fixture(scope="module")
def keys(tmp_path_factory) -> P.KeyFiles:
    return P.write_keys(tmp_path_factory.mktemp("keys"))


@pytest.fixture(scope="module")
def other_keys(tmp_path_factory) -> P.KeyFiles:
    """Another `keys` run: its server key is the wrong one, its client key is not allowed."""
    return P.write_keys(tmp_path_factory.mktemp("other_keys"))


def _key_flags(keys: P.KeyFiles) -> dict[str, str]:
    return {"server_public_key": str(keys.server_public), "client_key": str(keys.client_secret)}


def _events(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


@pytest.fixture
def curve_bridge(keys, tmp_path):
    server = ServerThread(
        FakeBackend(),
        curve=P.load_server_keys(keys.server_secret, keys.allowed_clients),
        event_log=str(tmp_path / "events.jsonl"),
    )
    server.events_path = tmp_path / "events.jsonl"
    yield server
    server.stop()


# ---- binding ---------------------------------------------------------------------------------------------


def test_the_default_bind_is_loopback():
    assert bridge.build_parser().parse_args([]).bind == "127.0.0.1"
    import inspect

    assert inspect.signature(bridge.BridgeServer).parameters["bind"].default == "127.0.0.1"
    for host in ("127.0.0.1", "127.0.0.2", "::1", "localhost"):
        assert bridge.is_loopback(host), host
    for host in ("0.0.0.0", "*", "192.168.1.20", "eth0", "::"):
        assert not bridge.is_loopback(host), host


@pytest.mark.parametrize("bind", ["0.0.0.0", "*", "192.168.1.20"])
def test_a_non_loopback_bind_without_keys_exits_with_an_error_before_binding(bind, tmp_path):
    # The plain script, as on the robot: argument checks come before the backend starts or a socket binds.
    script = Path(bridge.__file__)
    done = subprocess.run(
        [sys.executable, str(script), "--backend=ros2", f"--bind={bind}", f"--event-log={tmp_path / 'e'}"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2, done.stderr
    for needle in ("refusing to bind", "--server-key", "--allowed-clients", "--insecure", "keys --out"):
        assert needle in done.stderr, done.stderr
    assert not (tmp_path / "e").exists()  # nothing started
    with pytest.raises(bridge.InsecureBindError):  # the server refuses too, before it creates a socket
        bridge.BridgeServer(FakeBackend(), bind=bind, state_port=free_port(), cmd_port=free_port())


def test_only_keys_or_insecure_allow_a_non_loopback_bind(keys):
    bridge.check_bind_security("0.0.0.0", have_keys=True, insecure=False)
    bridge.check_bind_security("0.0.0.0", have_keys=False, insecure=True)
    with pytest.raises(SystemExit, match="go together"):
        bridge.server_keys(bridge.build_parser().parse_args([f"--server-key={keys.server_secret}"]))
    with pytest.raises(SystemExit, match="holds only a public key"):
        bridge.server_keys(
            bridge.build_parser().parse_args(
                [f"--server-key={keys.server_public}", f"--allowed-clients={keys.allowed_clients}"]
            )
        )


def test_insecure_warns_loudly_and_logs_it(monkeypatch, tmp_path, caplog):
    # Tests never bind a non-loopback interface: let 127.0.0.1 stand for one.
    monkeypatch.setattr(bridge, "is_loopback", lambda host: False)
    log = tmp_path / "events.jsonl"
    with pytest.raises(bridge.InsecureBindError):
        bridge.BridgeServer(FakeBackend(), state_port=free_port(), cmd_port=free_port())
    server = bridge.BridgeServer(
        FakeBackend(), state_port=free_port(), cmd_port=free_port(), event_log=str(log), insecure=True
    )
    server.close()
    assert "INSECURE" in caplog.text and "anyone who can reach" in caplog.text
    events = [e["event"] for e in _events(log)]
    assert events[:2] == ["start", "insecure"]
    assert _events(log)[0]["security"] == "none"


# ---- keys ------------------------------------------------------------------------------------------------


def test_the_key_tool_writes_zmq_auth_certificates(tmp_path, capsys):
    out = tmp_path / "keys"
    assert bridge.main(["keys", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "--server-key" in printed and "--robot.client_key" in printed
    server_public, server_secret = zmq.auth.load_certificate(str(out / "robot" / "server.key_secret"))
    assert server_secret is not None
    assert zmq.auth.load_certificate(str(out / "pc" / "server.key")) == (server_public, None)
    client_public, client_secret = zmq.auth.load_certificate(str(out / "pc" / "client.key_secret"))
    assert client_secret is not None
    assert zmq.auth.load_certificates(str(out / "robot" / "allowed_clients")) == {client_public: True}
    assert not (out / "pc" / "client.key").exists()  # the client's public key lives on the robot
    for secret in (out / "robot" / "server.key_secret", out / "pc" / "client.key_secret"):
        assert stat.S_IMODE(secret.stat().st_mode) == 0o600
    with pytest.raises(SystemExit, match="exists"):
        bridge.main(["keys", "--out", str(out)])
    # A second PC: a new client key, the same server key.
    assert bridge.main(["keys", "--out", str(out), "--client", "pc2"]) == 0
    assert zmq.auth.load_certificate(str(out / "pc" / "server.key"))[0] == server_public
    assert len(zmq.auth.load_certificates(str(out / "robot" / "allowed_clients"))) == 2


def test_robot_config_takes_both_key_files_or_neither(keys):
    from lerobot_fbwm.robot import R1LiteFollowerConfig

    with pytest.raises(ValueError, match="go together"):
        R1LiteFollowerConfig(server_public_key=str(keys.server_public))
    config = R1LiteFollowerConfig(**_key_flags(keys))
    assert config.client_key == str(keys.client_secret)


# ---- CURVE against the fake backend ----------------------------------------------------------------------


def test_an_allowed_client_works_as_before(curve_bridge, keys):
    robot = R1LiteFollower(curve_bridge.robot_config(**_key_flags(keys)))
    robot.connect()
    obs = robot.get_observation()
    np.testing.assert_allclose([obs[k] for k in ACTION_KEYS[:6]], HOME)
    robot.send_action(target_to_action(HOME + 0.05, 30.0))
    assert _wait_until(lambda: curve_bridge.backend.targets)
    np.testing.assert_allclose(curve_bridge.backend.targets[0][0], HOME + 0.05)
    robot.disconnect()
    # The event log names the key of the PC that held the arm.
    hello = next(e for e in _events(curve_bridge.events_path) if e["event"] == "hello" and e["control"])
    assert hello["key"] == zmq.auth.load_certificate(str(keys.client_secret))[0].decode()
    assert _events(curve_bridge.events_path)[0]["security"] == "curve"


@pytest.mark.parametrize(
    ("which", "needles"),
    [
        ("wrong_server_key", ("CURVE handshake", "--robot.server_public_key", "server.key")),
        ("unlisted_client_key", ("refused this client's key", "--robot.client_key", "--allowed-clients")),
        ("no_keys", ("requires CURVE keys", "--robot.server_public_key", "--robot.client_key")),
    ],
)
def test_a_key_mistake_fails_at_connect_with_what_to_check(curve_bridge, keys, other_keys, which, needles):
    flags = {
        "wrong_server_key": {
            "server_public_key": str(other_keys.server_public),
            "client_key": str(keys.client_secret),
        },
        "unlisted_client_key": {
            "server_public_key": str(keys.server_public),
            "client_key": str(other_keys.client_secret),
        },
        "no_keys": {},
    }[which]
    robot = R1LiteFollower(
        curve_bridge.robot_config(cameras={}, connect_timeout_s=CONNECT_TIMEOUT_S, **flags)
    )
    start = time.monotonic()
    with pytest.raises(BridgeAuthError) as err:
        robot.connect()
    assert time.monotonic() - start < CONNECT_TIMEOUT_S + 0.5  # within the connect timeout, never a hang
    assert isinstance(err.value, BridgeConnectionError)
    for needle in needles:
        assert needle in str(err.value), str(err.value)
    assert not robot.is_connected and curve_bridge.backend.targets == []
    assert _wait_until(
        lambda: any(e["event"] == "connection_refused" for e in _events(curve_bridge.events_path))
    )


def test_keys_against_a_bridge_without_curve_say_so(keys):
    server = ServerThread(FakeBackend())
    try:
        robot = R1LiteFollower(
            server.robot_config(cameras={}, connect_timeout_s=CONNECT_TIMEOUT_S, **_key_flags(keys))
        )
        with pytest.raises(BridgeAuthError, match="does not use CURVE"):
            robot.connect()
    finally:
        server.stop()


def test_a_missing_key_file_is_named(curve_bridge, tmp_path, keys):
    robot = R1LiteFollower(
        curve_bridge.robot_config(
            cameras={}, server_public_key=str(tmp_path / "nope.key"), client_key=str(keys.client_secret)
        )
    )
    with pytest.raises(BridgeAuthError, match=r"--robot.server_public_key .*nope.key: no such file"):
        robot.connect()


def test_teleop_style_clients_take_their_keys_from_the_environment(curve_bridge, keys, monkeypatch):
    monkeypatch.setenv(P.ENV_SERVER_PUBLIC_KEY, str(keys.server_public))
    monkeypatch.setenv(P.ENV_CLIENT_KEY, str(keys.client_secret))
    client = BridgeClient(None, "127.0.0.1", curve_bridge.cmd_port, "teleop", P.MODE_COMMAND)
    try:
        assert client.hello(timeout_s=CONNECT_TIMEOUT_S)["backend"] == "fake"
    finally:
        client.close()
    report = bridge.check_bridge(
        "127.0.0.1", curve_bridge.state_port, curve_bridge.cmd_port, P.MODE_COMMAND, 0.3, keys=client.keys
    )
    assert report["rates_hz"]["state"] > 5


def test_the_check_cli_takes_key_options(curve_bridge, keys, capsys):
    ports = [f"--state-port={curve_bridge.state_port}", f"--cmd-port={curve_bridge.cmd_port}"]
    keyed = [f"--server-public-key={keys.server_public}", f"--client-key={keys.client_secret}"]
    assert bridge.main(["--check", "127.0.0.1", *ports, *keyed]) == 0
    assert "'backend': 'fake'" in capsys.readouterr().out
    with pytest.raises(ConnectionRefusedError, match="requires CURVE keys"):
        bridge.main(["--check", "127.0.0.1", *ports])


# ---- one operator at a time --------------------------------------------------------------------------------


def test_a_second_session_is_busy_until_the_first_says_bye(curve_bridge, keys):
    first = R1LiteFollower(curve_bridge.robot_config(cameras={}, **_key_flags(keys)))
    first.connect()
    second = R1LiteFollower(curve_bridge.robot_config(cameras={}, **_key_flags(keys)))
    with pytest.raises(BridgeBusyError, match="held by another session.*r1lite_follower") as err:
        second.connect()
    assert "(busy)" in str(err.value)
    # Allowed clients may still read the state meanwhile (a session without control: the check).
    report = bridge.check_bridge(
        "127.0.0.1",
        curve_bridge.state_port,
        curve_bridge.cmd_port,
        P.MODE_COMMAND,
        0.3,
        keys=P.load_client_keys(keys.server_public, keys.client_secret),
    )
    assert report["rates_hz"]["state"] > 5
    first.send_action(target_to_action(HOME + 0.02, 30.0))
    first.disconnect()  # hold + bye: the arm is free at once
    second.connect()
    second.send_action(target_to_action(HOME + 0.04, 30.0))
    assert _wait_until(lambda: any(np.allclose(q, HOME + 0.04) for q, _ in curve_bridge.backend.targets))
    second.disconnect()
    events = _events(curve_bridge.events_path)
    assert [e["why"] for e in events if e["event"] == "release"][:1] == ["bye"]
    assert any(e["event"] == "refused" and e["reason"] == "busy" for e in events)


def test_a_silent_holder_loses_the_arm_and_its_next_command_is_busy(curve_bridge, keys):
    first = R1LiteFollower(curve_bridge.robot_config(cameras={}, watchdog_timeout_s=0.3, **_key_flags(keys)))
    first.connect()
    first.send_action(target_to_action(HOME + 0.02, 30.0))
    second = R1LiteFollower(curve_bridge.robot_config(cameras={}, **_key_flags(keys)))
    with pytest.raises(BridgeBusyError):
        second.connect()
    time.sleep(0.4)  # the holder says nothing for longer than its 0.3 s window
    second.connect()
    n = len(curve_bridge.backend.targets)
    # The first one's commands are refused now; the plugin raises the busy error on its next call.
    with pytest.raises(BridgeBusyError):
        _poll_until_raises(lambda: first.send_action(target_to_action(HOME + 0.3, 30.0)))
    assert not any(np.allclose(q, HOME + 0.3) for q, _ in curve_bridge.backend.targets[n:])
    first.disconnect()
    second.disconnect()
    assert any(
        e["event"] == "release" and e["why"].startswith("silent") for e in _events(curve_bridge.events_path)
    )


# ---- limits on the robot side ------------------------------------------------------------------------------


def _raw_session(ctx: zmq.Context, port: int, keys: P.ClientKeys | None) -> tuple[zmq.Socket, P.Encoder]:
    """A hand-made client: no plugin, no safety.py between it and the bridge."""
    sock = ctx.socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    if keys is not None:
        keys.apply(sock)
    sock.connect(f"tcp://127.0.0.1:{port}")
    enc = P.Encoder()
    sock.send_multipart(enc.encode(P.HELLO, {"client": "raw", "mode": P.MODE_COMMAND}))
    assert sock.poll(3000), "no welcome"
    assert P.decode(sock.recv_multipart()).type == P.WELCOME
    return sock, enc


def _raw_command(enc: P.Encoder, q_text: str, gripper_text: str = "10.0") -> list[bytes]:
    """A command whose numbers are written as JSON text (NaN / Infinity / 1e999 included)."""
    header = json.loads(enc.encode(P.HOLD)[0])
    header["type"] = P.COMMAND
    head = json.dumps(header)[:-1] + f', "q": {q_text}, "gripper": {gripper_text}}}'
    return [head.encode()]


def _send_and_reply(sock: zmq.Socket, frames: list[bytes]) -> dict | None:
    sock.send_multipart(frames)
    return P.decode(sock.recv_multipart()).body if sock.poll(500) else None


def test_non_finite_and_out_of_limit_targets_sent_directly_are_refused_or_clamped(curve_bridge, keys):
    backend = curve_bridge.backend
    with zmq.Context() as ctx:
        sock, enc = _raw_session(
            ctx, curve_bridge.cmd_port, P.load_client_keys(keys.server_public, keys.client_secret)
        )
        for q, g in [
            ("[NaN, 1.5, -1.5, 0, 0, 0]", "10.0"),
            ("[Infinity, 1.5, -1.5, 0, 0, 0]", "10.0"),
            ("[0, 1.5, -1.5, 0, 0, -Infinity]", "10.0"),
            ("[0, 1.5, -1.5, 0, 0, 1e999]", "10.0"),  # parses as inf
            ("[0, 1.5, -1.5, 0, 0, 0]", "NaN"),
        ]:
            reply = _send_and_reply(sock, _raw_command(enc, q, g))
            assert reply is not None and reply["code"] == P.ERR_UNSAFE and "non-finite" in reply["message"], q
        assert backend.targets == []
        # Far outside the limits and far from the measured HOME: limits, then the 0.5 rad per-step cap.
        far = [10.0, -10.0, 10.0, 0.2, -0.2, 0.0]
        reply = _send_and_reply(sock, _raw_command(enc, json.dumps(far), "150.0"))
        assert reply is not None and set(reply) == {"reply_to"}, reply  # an ack: executed, clamped
        assert _wait_until(lambda: backend.targets)
        q, g = backend.targets[-1]
        expected = make_safe_target(np.array(far), 150.0, HOME, P.DEFAULT_MAX_RELATIVE_TARGET)
        np.testing.assert_allclose(q, expected.q)
        assert g == 100.0
        assert np.all(np.abs(np.asarray(q) - HOME) <= P.DEFAULT_MAX_RELATIVE_TARGET + 1e-12)
        assert np.all(np.asarray(q) >= JOINT_LOWER) and np.all(np.asarray(q) <= JOINT_UPPER)
        sock.close()
    counts = curve_bridge.server.counts
    assert counts["refused_non_finite"] == 5
    assert counts["clamped_joint_limits"] == 1 and counts["clamped_max_relative_target"] == 1
    curve_bridge.stop()
    events = _events(curve_bridge.events_path)
    assert sum(e["event"] == "refused" and e["reason"] == "non_finite" for e in events) == 5
    (clamp,) = [e for e in events if e["event"] == "clamp"]
    assert clamp["by"] == ["joint_limits", "max_relative_target"] and clamp["requested"]["q"] == far
    assert events[-1]["event"] == "stop" and events[-1]["counts"]["refused_non_finite"] == 5


def test_the_clamp_has_one_source():
    """safety.py's arrays are protocol.py's numbers, and the plugin's clamp is the bridge's."""
    from lerobot_fbwm.robot import safety
    from lerobot_fbwm.robot.config_r1lite_follower import R1LiteFollowerConfig

    assert tuple(safety.JOINT_LOWER) == P.JOINT_LOWER and tuple(safety.JOINT_UPPER) == P.JOINT_UPPER
    assert R1LiteFollowerConfig().max_relative_target == P.DEFAULT_MAX_RELATIVE_TARGET
    assert bridge.build_parser().parse_args([]).max_relative_target == P.DEFAULT_MAX_RELATIVE_TARGET
    rng = np.random.default_rng(0)
    for _ in range(200):
        q = rng.uniform(-4, 4, 6)
        measured = rng.uniform(-4, 4, 6)
        g = float(rng.uniform(-50, 150))
        plugin = make_safe_target(q, g, measured, 0.3)
        robot = P.clamp_target(list(q), g, list(measured), 0.3)
        np.testing.assert_array_equal(plugin.q, robot.q)
        assert plugin.gripper == robot.gripper
        assert (plugin.clipped_to_limits, plugin.capped_by_max_relative_target) == (
            robot.clipped_to_limits,
            robot.capped_by_max_relative_target,
        )


# ---- acceptance on the simulated arm behind bridge.py --backend=sim -----------------------------------------


@pytest.fixture(scope="module")
def sim_bridge(keys, tmp_path_factory):
    logs = tmp_path_factory.mktemp("sim_bridge")
    with SimBridgeProcess(
        "--no-cameras", keys=keys, log_path=logs / "bridge.log", event_log=logs / "events.jsonl"
    ) as sim:
        sim.events_path = logs / "events.jsonl"
        yield sim


def _observer_state(sim: SimBridgeProcess) -> np.ndarray:
    """The arm's joints, read by an allowed client that never commands."""
    with zmq.Context() as ctx:
        stream = StateStream(ctx, "127.0.0.1", sim.state_port, keys=sim.client_keys())
        try:
            assert _wait_until(lambda: stream.latest_state() is not None, timeout_s=10)
            return stream.latest_state().q.copy()
        finally:
            stream.close()


@pytest.mark.parametrize("client", ["no_key", "unlisted_key"])
def test_a_client_without_an_allowed_key_gets_no_state_and_cannot_move_the_sim_arm(
    sim_bridge, other_keys, client
):
    keys = None
    if client == "unlisted_key":  # the right server key, a client key the bridge does not list
        keys = P.load_client_keys(sim_bridge.keys.server_public, other_keys.client_secret)
    before = _observer_state(sim_bridge)
    with zmq.Context() as ctx:
        sub = ctx.socket(zmq.SUB)
        dealer = ctx.socket(zmq.DEALER)
        for sock in (sub, dealer):
            sock.setsockopt(zmq.LINGER, 0)
            if keys is not None:
                keys.apply(sock)
        sub.setsockopt(zmq.SUBSCRIBE, b"")
        sub.connect(f"tcp://127.0.0.1:{sim_bridge.state_port}")
        dealer.connect(f"tcp://127.0.0.1:{sim_bridge.cmd_port}")
        enc = P.Encoder()
        target = list(np.clip(before + 0.4, JOINT_LOWER, JOINT_UPPER))
        # The rogue keeps trying for 1.5 s (zmq reconnects, and finds no peer to queue for: Again).
        for i in range(15):
            frames = (
                enc.encode(P.HELLO, {"client": "rogue", "mode": P.MODE_COMMAND})
                if i == 0
                else enc.encode(P.COMMAND, {"q": target, "gripper": 0.0})
            )
            with contextlib.suppress(zmq.Again):
                dealer.send_multipart(frames, zmq.NOBLOCK)
            time.sleep(0.1)
        got_state = sub.poll(500)
        got_reply = dealer.poll(0)
        sub.close()
        dealer.close()
    assert not got_state and not got_reply
    after = _observer_state(sim_bridge)
    np.testing.assert_allclose(after, before, atol=1e-3)  # the rogue target was 0.4 rad away
    events = _events(sim_bridge.events_path)
    assert not any(e.get("client") == "rogue" for e in events)
    assert any(e["event"] == "connection_refused" for e in events)


def test_the_sim_arm_refuses_or_clamps_direct_targets_and_serves_one_operator(sim_bridge):
    keys = sim_bridge.client_keys()
    with zmq.Context() as ctx:
        sock, enc = _raw_session(ctx, sim_bridge.cmd_port, keys)
        before = _observer_state(sim_bridge)
        for q in ("[NaN, 0, 0, 0, 0, 0]", "[Infinity, 0, 0, 0, 0, 0]", "[0, 0, 0, 0, 0, -Infinity]"):
            reply = _send_and_reply(sock, _raw_command(enc, q))
            assert reply is not None and reply["code"] == P.ERR_UNSAFE
        np.testing.assert_allclose(_observer_state(sim_bridge), before, atol=1e-3)
        # Out of the limits and 3 rad away: the arm is sent at most 0.5 rad from where it is.
        far = list(before + np.array([3.0, -3.0, 0.0, 0.0, 0.0, 0.0]))
        reply = _send_and_reply(sock, _raw_command(enc, json.dumps(far)))
        assert reply is not None and set(reply) == {"reply_to"}, reply  # an ack: executed, clamped
        # A second operator is refused while this session holds the arm (a plugin: BridgeBusyError).
        robot = R1LiteFollower(_sim_robot_config(sim_bridge))
        with pytest.raises(BridgeBusyError):
            robot.connect()
        sock.send_multipart(enc.encode(P.BYE))
        assert _wait_until(lambda: _connects(robot), timeout_s=5)
        robot.disconnect()
        sock.close()
    events = _events(sim_bridge.events_path)
    clamp = [e for e in events if e["event"] == "clamp"][-1]
    applied = np.asarray(clamp["applied"]["q"])
    assert "max_relative_target" in clamp["by"]
    assert np.all(np.abs(applied - before) <= P.DEFAULT_MAX_RELATIVE_TARGET + 0.05)  # measured moves a little
    assert sum(e["event"] == "refused" and e["reason"] == "non_finite" for e in events) >= 3
    assert any(e["event"] == "refused" and e["reason"] == "busy" for e in events)
    assert math.isfinite(applied.sum())


def _sim_robot_config(sim: SimBridgeProcess):
    from lerobot_fbwm.robot import R1LiteFollowerConfig

    return R1LiteFollowerConfig(
        state_port=sim.state_port,
        cmd_port=sim.cmd_port,
        cameras={},
        connect_timeout_s=5.0,
        server_public_key=str(sim.keys.server_public),
        client_key=str(sim.keys.client_secret),
    )


def _connects(robot: R1LiteFollower) -> bool:
    try:
        robot.connect()
    except BridgeBusyError:
        return False
    return True


def test_the_scripted_teleop_takes_its_own_key_options(sim_bridge, other_keys):
    from lerobot_fbwm.robot.teleoperators.config_r1lite import R1LiteScriptedConfig
    from lerobot_fbwm.robot.teleoperators.r1lite import R1LiteScripted

    keys = sim_bridge.keys
    teleop = R1LiteScripted(
        R1LiteScriptedConfig(
            cmd_port=sim_bridge.cmd_port,
            server_public_key=str(keys.server_public),
            client_key=str(keys.client_secret),
        )
    )
    teleop.connect()
    try:
        assert set(teleop.get_action()) == set(teleop.action_features)
    finally:
        teleop.disconnect()
    # A key that is not allowed is refused at connect, naming the option to check.
    stranger = R1LiteScripted(
        R1LiteScriptedConfig(
            cmd_port=sim_bridge.cmd_port,
            server_public_key=str(keys.server_public),
            client_key=str(other_keys.client_secret),
            request_timeout_s=1.0,
        )
    )
    with pytest.raises(BridgeAuthError):
        stranger.connect()
