"""Serving through LeRobot's async inference: the executed-action replay, the deferred belief update,
single-frame chunks, and a loopback policy_server + robot_client run on the sim follower arm."""

from __future__ import annotations

import logging
import os
import re
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from lerobot_fbwm.policy.observer import FeedbackObserver
from lerobot_fbwm.robot.serving import ClientQueueReplay, align_chunk_to_client, register_async_inference
from tests.fbwm_helpers import (
    TINY_POLICY_FLAGS,
    TINY_TRAIN_FLAGS,
    observation,
    pretrained_dir,
    run_cli,
    run_lerobot_train,
    tiny_policy,
)

ACTION_DIM = 4


def _actions(values: list[float]) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float32)[:, None].expand(-1, ACTION_DIM).clone()


# ---------------------------------------------------------------------------------- the replay
def test_replay_merges_overlapping_chunks_like_the_client():
    replay = ClientQueueReplay("weighted_average")  # 0.3 * old + 0.7 * new
    executed, upcoming = replay.executed_until(0)  # the first observation: nothing has run
    assert executed is None and upcoming is None
    replay.add_chunk(0, _actions([0, 1, 2, 3]))  # the first chunk runs from timestep 0
    executed, upcoming = replay.executed_until(1)  # actions 0 and 1 ran
    assert executed[:, 0].tolist() == [0, 1] and upcoming[:, 0].tolist() == [2, 3]
    replay.add_chunk(1, _actions([10, 20, 30, 40]))  # timestep 1 ran already: dropped
    executed, upcoming = replay.executed_until(3)
    assert executed[:, 0].tolist() == pytest.approx([0.3 * 2 + 0.7 * 20, 0.3 * 3 + 0.7 * 30])
    assert upcoming[:, 0].tolist() == [40]
    replay.reset()
    assert replay.executed_until(5) == (None, None) and replay.latest == 5


def test_replay_latest_only_takes_the_newest_chunk():
    replay = ClientQueueReplay("latest_only")
    replay.add_chunk(0, _actions([0, 1, 2, 3]))
    replay.executed_until(0)
    replay.add_chunk(0, _actions([9, 8, 7, 6]))  # timestep 0 ran: only 1..3 are replaced
    executed, _ = replay.executed_until(3)
    assert executed[:, 0].tolist() == [8, 7, 6]


def test_replay_refuses_an_unknown_aggregate_function():
    with pytest.raises(ValueError, match="Unknown aggregate function 'median'"):
        ClientQueueReplay("median")


def test_aligned_chunks_run_whole_and_unaligned_ones_lose_their_first_action():
    for align in (True, False):
        replay = ClientQueueReplay("latest_only")
        ran: list[float] = []
        timestep = 0
        for first in (0.0, 100.0, 200.0):  # chunks [first, first + 1, first + 2, first + 3]
            executed, _ = replay.executed_until(timestep)
            ran += [] if executed is None else executed[:, 0].tolist()
            chunk = _actions([first + i for i in range(4)])[None]
            if align:
                chunk = align_chunk_to_client(chunk, replay.drops(timestep))
            replay.add_chunk(timestep, chunk[0])
            timestep = max(replay.queue)  # the client runs the queue empty, then observes
        executed, _ = replay.executed_until(timestep)
        ran += executed[:, 0].tolist()
        if align:  # the first chunk is never dropped; later ones run whole, from their first action
            assert ran == [0, 1, 2, 3, 100, 101, 102, 103, 200, 201, 202, 203]
        else:
            assert ran == [0, 1, 2, 3, 101, 102, 103, 201, 202, 203]


def test_fbwm_is_registered_with_the_policy_server(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # importing LeRobot's server module creates ./logs
    from lerobot.async_inference import constants, policy_server

    register_async_inference()
    register_async_inference()
    assert policy_server.SUPPORTED_POLICIES.count("fbwm") == 1 and "diffusion" in constants.SUPPORTED_POLICIES


# ---------------------------------------------------------------------------------- the observer
def test_fractional_advance_is_a_shorter_step_of_the_velocity_form():
    dim, dt = 3, 1.0
    full, part = FeedbackObserver(0.5, dt, dim), FeedbackObserver(0.5, dt, dim)
    z0, z1 = torch.zeros(1, dim), torch.tensor([[0.2, -0.1, 0.0]])
    prediction = torch.tensor([[1.0, 2.0, -1.0]])
    for observer in (full, part):
        observer.observe(z0)
        observer.advance(z0, torch.zeros(1, dim))
        observer.observe(z1)  # e_1 = z1
    full.advance(z1, prediction)
    part.advance(z1, prediction, fraction=0.25)
    corrected = (prediction - z1) / dt + 0.5 * z1  # v + L e
    assert torch.allclose(full.belief, 0 + dt * corrected)
    assert torch.allclose(part.belief, 0 + 0.25 * dt * corrected)
    with pytest.raises(ValueError, match=r"`fraction` must be in \(0, 1\]"):
        part.advance(z1, prediction, fraction=0.0)


def _two_chunks(policy, report=None) -> torch.Tensor:
    """Two chunks on two observations; returns the residual e_1 the second observation gave."""
    policy.reset()
    torch.manual_seed(0)  # DDPM's steps draw noise too
    noise = torch.zeros(1, policy.config.horizon, ACTION_DIM)
    policy.predict_action_chunk(observation(batch_size=1, seed=0), noise=noise)
    if report is not None:
        policy.report_executed_actions(*report)
    policy.predict_action_chunk(observation(batch_size=1, seed=1), noise=noise)
    return policy.observer.residual.clone()


def test_served_update_without_a_report_equals_the_synchronous_one():
    policy = tiny_policy(guidance="feedback")
    synchronous = _two_chunks(policy)
    policy.serve_async()
    assert torch.equal(_two_chunks(policy), synchronous)


def test_served_update_uses_the_executed_actions():
    policy = tiny_policy(guidance="feedback")
    policy.serve_async()
    n = policy.config.n_action_steps
    base = _two_chunks(policy)
    different = _two_chunks(policy, (torch.full((n, ACTION_DIM), 0.9), None))
    partial = _two_chunks(policy, (torch.full((n // 2, ACTION_DIM), 0.9), torch.zeros(n, ACTION_DIM)))
    assert not torch.allclose(base, different) and not torch.allclose(different, partial)
    # The same report reproduces the same residual: the update is a function of what ran.
    assert torch.equal(
        partial, _two_chunks(policy, (torch.full((n // 2, ACTION_DIM), 0.9), torch.zeros(n, 4)))
    )
    with pytest.raises(ValueError, match=r"executed actions must be \(k, 4\)"):
        policy.report_executed_actions(torch.zeros(2, 3))
    fresh = tiny_policy()
    with pytest.raises(RuntimeError, match="needs serve_async"):
        fresh.report_executed_actions(torch.zeros(2, ACTION_DIM))


def test_an_empty_report_keeps_the_belief_and_an_early_report_is_dropped():
    policy = tiny_policy(guidance="feedback")
    policy.serve_async()
    policy.report_executed_actions(torch.full((4, ACTION_DIM), 0.9))  # before any chunk: dropped
    policy.predict_action_chunk(observation(batch_size=1, seed=0))
    assert policy.guide._executed is None
    belief = policy.observer.belief.clone()
    policy.report_executed_actions(torch.empty(0, ACTION_DIM))  # nothing ran since that chunk
    policy.predict_action_chunk(observation(batch_size=1, seed=1))
    assert torch.equal(policy.observer.belief, belief)
    # The second latent's residual is against the unmoved belief.
    assert torch.allclose(policy.observer.residual, policy.guide.latent - belief)


def test_a_single_frame_chunk_equals_the_select_action_chunk():
    """A policy server sends the current frame alone; the policy queues it as select_action does."""
    noise = torch.randn(1, 8, ACTION_DIM, generator=torch.Generator().manual_seed(3))
    policy = tiny_policy(guidance="feedback")
    chunks = []
    for call in ("select", "served"):
        policy.reset()
        torch.manual_seed(0)
        actions = []
        for step in range(2):
            frame = observation(batch_size=1, seed=step)
            if call == "served":
                actions.append(policy.predict_action_chunk(frame, noise=noise.clone()))
            else:
                actions.append(policy.select_action(frame, noise=noise.clone()))
                policy._queues["action"].clear()  # the next frame starts a new chunk, as served
        chunks.append(actions)
    # select_action returns the chunk's first action; the served chunk starts with it.
    for selected, served in zip(chunks[0], chunks[1], strict=True):
        assert torch.allclose(selected, served[:, 0])
    assert chunks[1][0].shape == (1, 4, ACTION_DIM)


def test_a_served_policy_conditions_on_the_current_frame_repeated():
    """One frame per chunk reaches a server: stacking it with the last served frame would put frames a
    chunk apart; served, the policy repeats the current frame as at an episode start."""
    noise = torch.randn(1, 8, ACTION_DIM, generator=torch.Generator().manual_seed(3))
    first, current = observation(batch_size=1, seed=0), observation(batch_size=1, seed=1)
    policy = tiny_policy(guidance="off")  # the chunk then depends on the conditioning and the noise alone
    policy.reset()
    torch.manual_seed(0)  # the sampler's own steps draw noise too
    episode_start = policy.predict_action_chunk(current, noise=noise.clone())
    chunks = {}
    for repeat in (True, False):
        policy.serve_async(repeat_current_frame=repeat)
        policy.predict_action_chunk(first, noise=noise.clone())
        torch.manual_seed(0)
        chunks[repeat] = policy.predict_action_chunk(current, noise=noise.clone())
        stacked = torch.stack(list(policy._queues["observation.state"]), dim=1)
        expected = [current, current] if repeat else [first, current]
        assert torch.equal(stacked, torch.stack([o["observation.state"] for o in expected], dim=1))
    assert torch.allclose(chunks[True], episode_start)
    assert not torch.allclose(chunks[False], episode_start)


# ---------------------------------------------------------------------------------- loopback
FPS = 10
IMAGE = 32  # one small camera: a diffusion policy needs an image or an environment state


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _robot_config(seed: int = 0):
    from lerobot_fbwm.robot.config_r1lite_follower import R1LiteCameraConfig, R1LiteFollowerConfig

    cameras = {"head": R1LiteCameraConfig(width=IMAGE, height=IMAGE)}
    return R1LiteFollowerConfig(transport="sim", cameras=cameras, sim_id=f"serve{seed}", sim_seed=seed)


@pytest.fixture(scope="module")
def robot_checkpoint(tmp_path_factory) -> Path:
    """A tiny fbwm trained on two scripted episodes recorded from the follower's sim transport."""
    from lerobot.scripts import lerobot_record

    root = tmp_path_factory.mktemp("serve_record") / "demos"
    run_cli(
        lerobot_record.main,
        [
            "lerobot-record",
            "--robot.type=r1lite_follower",
            "--robot.transport=sim",
            f"--robot.cameras={{head: {{width: {IMAGE}, height: {IMAGE}}}}}",
            "--robot.sim_id=serve_record",
            "--teleop.type=r1lite_scripted",
            "--teleop.transport=sim",
            "--teleop.sim_id=serve_record",
            "--dataset.repo_id=local/serve",
            f"--dataset.root={root}",
            "--dataset.push_to_hub=false",
            "--dataset.num_episodes=2",
            "--dataset.episode_time_s=1.5",
            "--dataset.reset_time_s=0",
            f"--dataset.fps={FPS}",
            "--dataset.single_task=pick",
            "--dataset.video=false",
            "--play_sounds=false",
        ],
    )
    out = tmp_path_factory.mktemp("serve_train") / "fbwm"
    run_lerobot_train(
        [
            "--policy.type=fbwm",
            "--dataset.repo_id=local/serve",
            f"--dataset.root={root}",
            *TINY_POLICY_FLAGS,
            *TINY_TRAIN_FLAGS,
            "--steps=2",
            "--save_freq=2",
            f"--output_dir={out}",
        ]
    )
    return pretrained_dir(out)


class ServerProcess:
    """``python -m lerobot_fbwm.robot.serving`` on 127.0.0.1, logging to a file."""

    def __init__(self, cwd: Path):
        self.port = _free_port()
        self.log_path = cwd / "server.log"
        env = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONUNBUFFERED": "1"}
        argv = [sys.executable, "-m", "lerobot_fbwm.robot.serving", "--host=127.0.0.1", f"--port={self.port}"]
        argv += [f"--fps={FPS}", "--inference_latency=0", "--obs_queue_timeout=1"]
        self.process = subprocess.Popen(
            argv, cwd=cwd, env=env, stdout=self.log_path.open("w"), stderr=subprocess.STDOUT
        )
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            assert self.process.poll() is None, self.log()
            with socket.socket() as sock:
                if sock.connect_ex(("127.0.0.1", self.port)) == 0:
                    return
            time.sleep(0.2)
        raise AssertionError(f"policy server did not listen within 60 s:\n{self.log()}")

    def log(self) -> str:
        return self.log_path.read_text()

    def kill(self) -> None:
        self.process.kill()
        self.process.wait(timeout=10)


class ClientRun:
    """LeRobot's RobotClient in-process, its two threads started; records every action sent."""

    def __init__(self, checkpoint: Path, port: int, seed: int = 0):
        from lerobot.async_inference.configs import RobotClientConfig
        from lerobot.async_inference.robot_client import RobotClient

        config = RobotClientConfig(
            policy_type="fbwm",
            pretrained_name_or_path=str(checkpoint),
            robot=_robot_config(seed),
            actions_per_chunk=4,
            server_address=f"127.0.0.1:{port}",
            fps=FPS,
            chunk_size_threshold=0.5,
        )
        self.client = RobotClient(config)
        self.sent: list[dict[str, float]] = []
        send = self.client.robot.send_action

        def recording_send(action):
            self.sent.append(dict(action))
            return send(action)

        self.client.robot.send_action = recording_send
        assert self.client.start()
        self.threads = [
            threading.Thread(target=self.client.receive_actions, daemon=True),
            threading.Thread(target=self.client.control_loop, kwargs={"task": "pick"}, daemon=True),
        ]
        for thread in self.threads:
            thread.start()

    def wait_for_actions(self, count: int, timeout_s: float = 60) -> None:
        deadline = time.monotonic() + timeout_s
        while len(self.sent) < count and time.monotonic() < deadline:
            time.sleep(0.1)
        assert len(self.sent) >= count, f"only {len(self.sent)} actions reached the robot"

    def joints(self) -> np.ndarray:
        """The sim arm's joints, read without rendering (EGL contexts belong to the control thread)."""
        from lerobot_fbwm.robot.sim_arm import lookup_sim

        arm = lookup_sim(self.client.robot.config.sim_id)
        return np.append(arm.joint_positions(), arm.gripper_position())

    def stop(self) -> None:
        self.client.stop()
        for thread in self.threads:
            thread.join(timeout=10)


@pytest.mark.slow
def test_policy_server_loopback_resets_the_observer_and_survives_a_killed_server(
    robot_checkpoint, tmp_path, monkeypatch
):
    monkeypatch.chdir(tmp_path)  # LeRobot's async loggers write ./logs
    server = ServerProcess(tmp_path)
    try:
        for connection in (1, 2):
            run = ClientRun(robot_checkpoint, server.port, seed=connection)
            run.wait_for_actions(12)
            run.stop()
            actions = np.array([[a[k] for k in sorted(a)] for a in run.sent])
            assert np.isfinite(actions).all() and actions.shape[1] == 7
        log = server.log()
        assert "fbwm: observer reset for connection #1 (observations seen: 0)" in log
        assert "fbwm: observer reset for connection #2 (observations seen: 0)" in log
        # Each connection's observer counts its observations from 1 again, one per chunk.
        counts: dict[int, list[int]] = {1: [], 2: []}
        for connection, count in re.findall(r"fbwm: connection #(\d) observation (\d+) ", log):
            counts[int(connection)].append(int(count))
        for seen in counts.values():
            assert len(seen) >= 3 and seen == list(range(1, len(seen) + 1)), counts

        run = ClientRun(robot_checkpoint, server.port, seed=3)
        run.wait_for_actions(6)
        errors: list[str] = []
        handler = _ListHandler(errors)
        logging.getLogger("robot_client").addHandler(handler)
        server.kill()
        # The client drains what it holds (at most one chunk; its observation sends now block in
        # gRPC retries), then nothing refills its queue.
        deadline = time.monotonic() + 30
        while run.client.actions_available() and time.monotonic() < deadline:
            time.sleep(0.2)
        time.sleep(0.5)  # the last action popped is sent right after
        count, before = len(run.sent), run.joints()
        time.sleep(2.0)
        assert len(run.sent) == count, "actions kept coming after the server died"
        assert np.allclose(run.joints(), before, atol=1e-3), "the arm moved without a server"
        logging.getLogger("robot_client").removeHandler(handler)
        run.stop()
        assert any("UNAVAILABLE" in line or "Error" in line for line in errors), errors
    finally:
        if server.process.poll() is None:
            server.kill()


class _ListHandler(logging.Handler):
    def __init__(self, lines: list[str]):
        super().__init__()
        self.lines = lines

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(record.getMessage())


# ---------------------------------------------------------------------------------- one session at a time
class FakeContext:
    """The two things the servicer methods use of a gRPC context: the peer, and abort (which raises)."""

    def __init__(self, peer: str):
        self._peer = peer
        self.aborted: tuple | None = None

    def peer(self) -> str:
        return self._peer

    def abort(self, code, details):
        self.aborted = (code, details)
        raise RuntimeError(f"aborted: {details}")


def _server(tmp_path, monkeypatch, **config):
    from lerobot_fbwm.robot.serving import FeedbackPolicyServerConfig, make_server_class

    monkeypatch.chdir(tmp_path)  # LeRobot's server module writes ./logs
    register_async_inference()
    cfg = FeedbackPolicyServerConfig(host="127.0.0.1", port=_free_port(), obs_queue_timeout=0.01, **config)
    return make_server_class()(cfg)


def _refused(call, context: FakeContext) -> str:
    import grpc

    with pytest.raises(RuntimeError, match="aborted"):
        call(context)
    code, details = context.aborted
    assert code == grpc.StatusCode.FAILED_PRECONDITION
    return details


def test_the_server_serves_only_the_client_that_connected_last(tmp_path, monkeypatch):
    """LeRobot's server shares one queue and one policy among all callers: a second client got chunks
    computed from the first client's observations (examples/soak_serving.py found 6 in 150 chunks)."""
    from lerobot.async_inference.helpers import TimedObservation
    from lerobot.transport import services_pb2

    from lerobot_fbwm.robot.serving import StaleSessionError

    server = _server(tmp_path, monkeypatch)
    empty = services_pb2.Empty()
    # A server that restarted has no session: an old client is told to restart, not silently ignored.
    details = _refused(lambda c: server.GetActions(empty, c), FakeContext("ipv4:10.0.0.1:4000"))
    assert "restarted after this robot client connected" in details and "Restart the robot client" in details
    server.Ready(empty, FakeContext("ipv4:10.0.0.1:4000"))
    server.Ready(empty, FakeContext("ipv4:10.0.0.2:5000"))  # a second robot: it takes the session
    for call in (
        lambda c: server.SendObservations(iter(()), c),
        lambda c: server.GetActions(empty, c),
        lambda c: server.SendPolicyInstructions(services_pb2.PolicySetup(data=b""), c),
    ):
        details = _refused(call, FakeContext("ipv4:10.0.0.1:4000"))
        assert "ipv4:10.0.0.2:5000" in details and "replaced this one" in details
    assert server.refused == {"GetActions": 2, "SendObservations": 1, "SendPolicyInstructions": 1}
    # An observation still uploading when its client was replaced never enters the queue ...
    obs = TimedObservation(timestamp=time.time(), observation={}, timestep=0, must_go=True)
    server._caller.peer = "ipv4:10.0.0.1:4000"
    assert not server._enqueue_observation(obs) and server.observation_queue.empty()
    server._caller.peer = "ipv4:10.0.0.2:5000"
    assert server._enqueue_observation(obs) and obs.fbwm_session == server.connections
    # ... and one queued before a new Ready never reaches the new session's policy and observer.
    server.Ready(empty, FakeContext("ipv4:10.0.0.2:5001"))
    with pytest.raises(StaleSessionError, match="has replaced it"):
        server._predict_action_chunk(obs)


@pytest.mark.slow
def test_a_reconnecting_client_reuses_the_loaded_policy_with_a_fresh_observer(
    robot_checkpoint, tmp_path, monkeypatch
):
    """Reloading the policy at every connection grew the server's memory by ~19 % over 23 connections
    (examples/soak_serving.py); the same policy is now reset instead, and reloaded when its files change."""
    import pickle

    from lerobot.async_inference.helpers import RemotePolicyConfig, map_robot_keys_to_lerobot_features
    from lerobot.transport import services_pb2

    from lerobot_fbwm.robot.r1lite_follower import R1LiteFollower

    server = _server(tmp_path, monkeypatch)
    features = map_robot_keys_to_lerobot_features(R1LiteFollower(_robot_config()))
    specs = RemotePolicyConfig("fbwm", str(robot_checkpoint), features, 4, "cpu")
    setup = services_pb2.PolicySetup(data=pickle.dumps(specs))
    empty = services_pb2.Empty()
    policies = []
    for peer in ("ipv4:10.0.0.1:4000", "ipv4:10.0.0.2:5000"):
        context = FakeContext(peer)
        server.Ready(empty, context)
        server.SendPolicyInstructions(setup, context)
        policies.append(server.policy)
        assert server.policy.observer.num_observed == 0 and not server.policy.observer.initialized
        server.policy.predict_action_chunk(observation_for(server))  # the connection observes once
        assert server.policy.observer.num_observed == 1
    assert policies[0] is policies[1] and server.policy_loads == 1
    weights = robot_checkpoint / "model.safetensors"
    os.utime(weights, ns=(weights.stat().st_atime_ns, weights.stat().st_mtime_ns + 1_000_000_000))
    context = FakeContext("ipv4:10.0.0.2:5000")
    server.Ready(empty, context)
    server.SendPolicyInstructions(setup, context)  # the checkpoint changed on disk: loaded again
    assert server.policy is not policies[0] and server.policy_loads == 2


def observation_for(server) -> dict[str, torch.Tensor]:
    """A normalised batch of one observation for the loaded policy (state + the head camera)."""
    policy = server.policy
    batch = {"observation.state": torch.zeros(1, 7)}
    for key in policy.config.image_features:
        batch[key] = torch.rand(1, 3, IMAGE, IMAGE)
    return batch
