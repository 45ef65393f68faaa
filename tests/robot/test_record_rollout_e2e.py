"""End to end on loopback: lerobot-record and lerobot-rollout through the bridge's sim backend.

bridge.py runs as a plain-script subprocess (``--backend=sim``) on 127.0.0.1 with CURVE keys on, as on
the robot; LeRobot's own CLIs run in-process via ``main()`` under a patched ``sys.argv`` (so plugin
discovery is exercised too). The robot gets its keys as ``--robot.*`` options, the teleoperators from
the environment (``LEROBOT_FBWM_BRIDGE_SERVER_KEY`` / ``LEROBOT_FBWM_BRIDGE_CLIENT_KEY``).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from unittest.mock import patch

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_fbwm.policy.modeling_fbwm import FeedbackGuidedDiffusionPolicy
from lerobot_fbwm.robot import protocol as P
from lerobot_fbwm.robot.links import CommandNotDeliveredError, CommandNotExecutedError, WatchdogError
from lerobot_fbwm.robot.loopback import SimBridgeProcess
from lerobot_fbwm.robot.safety import ACTION_KEYS, JOINT_LOWER, JOINT_UPPER
from tests.fbwm_helpers import TINY_POLICY_FLAGS, TINY_TRAIN_FLAGS, pretrained_dir, run_cli, run_lerobot_train

pytestmark = pytest.mark.slow

FPS = 10
IMAGE = 32  # the smallest size the policy's ResNet accepts; keeps rendering and training cheap
CAMERAS = f"{{head: {{width: {IMAGE}, height: {IMAGE}}}, wrist: {{width: {IMAGE}, height: {IMAGE}}}}}"
# The robot's state watchdog: long enough that a bridge starved of CPU by the other test workers for a
# moment does not trip it, short enough to show a kill is detected within it.
WATCHDOG_S = 1.0


def _robot_flags(bridge: SimBridgeProcess) -> list[str]:
    return [
        "--robot.type=r1lite_follower",
        "--robot.transport=zmq",
        "--robot.host=127.0.0.1",
        f"--robot.state_port={bridge.state_port}",
        f"--robot.cmd_port={bridge.cmd_port}",
        f"--robot.cameras={CAMERAS}",
        f"--robot.watchdog_timeout_s={WATCHDOG_S}",
        *bridge.robot_flags(),
    ]


def _dataset_flags(repo_id: str, root: Path, episodes: int, seconds: float) -> list[str]:
    return [
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}",
        "--dataset.push_to_hub=false",
        f"--dataset.num_episodes={episodes}",
        f"--dataset.episode_time_s={seconds}",
        "--dataset.reset_time_s=0",
        f"--dataset.fps={FPS}",
        "--dataset.single_task=Pick up the red cube and place it on the green pad.",
        "--dataset.video=false",
        "--play_sounds=false",
    ]


@pytest.fixture(scope="module")
def keys(tmp_path_factory) -> P.KeyFiles:
    """One keypair per side for every bridge of this module; the teleoperators read them from the env."""
    files = P.write_keys(tmp_path_factory.mktemp("keys"))
    with pytest.MonkeyPatch.context() as env:
        env.setenv(P.ENV_SERVER_PUBLIC_KEY, str(files.server_public))
        env.setenv(P.ENV_CLIENT_KEY, str(files.client_secret))
        yield files


def _start_bridge(tmp: Path, keys: P.KeyFiles) -> SimBridgeProcess:
    return SimBridgeProcess(
        f"--sim-image-size={IMAGE}x{IMAGE}", log_path=tmp / "bridge.log", keys=keys
    ).start()


@pytest.fixture(scope="module")
def sim_bridge(tmp_path_factory, keys):
    bridge = _start_bridge(tmp_path_factory.mktemp("bridge"), keys)
    yield bridge
    bridge.stop()


@pytest.fixture(scope="module")
def demos(sim_bridge, tmp_path_factory) -> Path:
    from lerobot.scripts import lerobot_record

    root = tmp_path_factory.mktemp("record") / "demos"
    run_cli(
        lerobot_record.main,
        [
            "lerobot-record",
            *_robot_flags(sim_bridge),
            "--teleop.type=r1lite_scripted",
            f"--teleop.cmd_port={sim_bridge.cmd_port}",
            *_dataset_flags("local/x", root, episodes=2, seconds=1.5),
        ],
    )
    return root


def _episode_lengths(dataset: LeRobotDataset) -> list[int]:
    return [int(n) for n in dataset.meta.episodes["length"]]


def test_record_two_episodes_through_the_bridge(demos, sim_bridge):
    assert "CURVE, 1 allowed client key(s)" in sim_bridge.log_tail(100_000)  # keys were on
    dataset = LeRobotDataset("local/x", root=demos, video_backend="pyav")
    assert dataset.num_episodes == 2 and dataset.fps == FPS
    # 1.5 s at 10 fps; fewer frames only if this shared CPU stalls the loop.
    assert all(4 <= n <= 16 for n in _episode_lengths(dataset)), _episode_lengths(dataset)
    features = dataset.features
    assert features["observation.state"]["names"] == list(ACTION_KEYS)
    assert features["action"]["names"] == list(ACTION_KEYS)
    for camera in ("head", "wrist"):
        assert features[f"observation.images.{camera}"]["shape"] == (IMAGE, IMAGE, 3)
        assert features[f"observation.images.{camera}"]["dtype"] == "image"
    frames = [dataset[i] for i in range(len(dataset))]
    states = np.stack([f["observation.state"].numpy() for f in frames])
    actions = np.stack([f["action"].numpy() for f in frames])
    assert np.all(actions[:, :6] >= JOINT_LOWER - 1e-5) and np.all(actions[:, :6] <= JOINT_UPPER + 1e-5)
    assert np.abs(np.diff(states[:, :6], axis=0)).max() > 0.01  # the expert really moved the arm
    head = frames[0]["observation.images.head"]
    assert tuple(head.shape) == (3, IMAGE, IMAGE) and float(head.std()) > 0.01  # a rendered scene, not blank


@pytest.fixture(scope="module")
def checkpoint(demos, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("train") / "fbwm"
    run_lerobot_train(
        [
            "--policy.type=fbwm",
            "--dataset.repo_id=local/x",
            f"--dataset.root={demos}",
            *TINY_POLICY_FLAGS,
            *TINY_TRAIN_FLAGS,
            "--steps=2",
            "--save_freq=2",
            f"--output_dir={out}",
        ]
    )
    return pretrained_dir(out)


def _rollout_argv(
    checkpoint: Path, bridge: SimBridgeProcess, root: Path, episodes: int, seconds: float
) -> list[str]:
    return [
        "lerobot-rollout",
        f"--policy.path={checkpoint}",
        *_robot_flags(bridge),
        "--strategy.type=episodic",
        "--strategy.reset_to_initial_position=false",
        "--return_to_initial_position=false",
        f"--fps={FPS}",
        "--device=cpu",
        *_dataset_flags("local/rollout_x", root, episodes, seconds),
    ]


class ObserverSpy:
    """Wraps the fbwm policy's reset/select_action and logs how many latents the observer held.

    ``events``: ("reset", latents held just before the reset) / ("select", latents held after the call).
    """

    def __init__(self) -> None:
        self.events: list[tuple[str, int]] = []
        self.violations: list[str] = []

    @property
    def resets(self) -> list[int]:
        return [i for i, (kind, _) in enumerate(self.events) if kind == "reset"]

    def patches(self):
        reset, select = FeedbackGuidedDiffusionPolicy.reset, FeedbackGuidedDiffusionPolicy.select_action

        def spy_reset(policy, *args, **kwargs):
            observer = getattr(policy, "observer", None)
            held = observer.num_observed if observer is not None else 0
            reset(policy, *args, **kwargs)
            if observer is None:  # DiffusionPolicy.__init__ calls reset() before the observer exists
                return
            self.events.append(("reset", held))
            if observer.initialized or observer.num_observed:
                self.violations.append(f"observer not cleared by reset #{len(self.resets)}")

        def spy_select(policy, *args, **kwargs):
            out = select(policy, *args, **kwargs)
            self.events.append(("select", policy.observer.num_observed))
            return out

        return (
            patch.object(FeedbackGuidedDiffusionPolicy, "reset", spy_reset),
            patch.object(FeedbackGuidedDiffusionPolicy, "select_action", spy_select),
        )


def test_rollout_two_episodes_resets_the_observer_at_each_episode_start(checkpoint, sim_bridge, tmp_path):
    from lerobot.scripts import lerobot_rollout

    spy = ObserverSpy()
    root = tmp_path / "rollout"
    reset_patch, select_patch = spy.patches()
    with reset_patch, select_patch:
        run_cli(lerobot_rollout.main, _rollout_argv(checkpoint, sim_bridge, root, episodes=2, seconds=2.5))

    dataset = LeRobotDataset("local/rollout_x", root=root, video_backend="pyav")
    lengths = _episode_lengths(dataset)
    assert dataset.num_episodes == 2 and all(n >= 1 for n in lengths), lengths
    assert spy.violations == []
    # Resets: strategy setup, then one at the start of each episode; selects in between.
    kinds = [kind for kind, _ in spy.events]
    assert kinds[:2] == ["reset", "reset"] and kinds.count("reset") == 3, kinds
    first, second = spy.resets[1], spy.resets[2]
    episode0_selects = second - first - 1
    assert episode0_selects == lengths[0]  # one policy call per recorded frame, then the reset
    assert spy.events[second][1] > 0  # the observer had accumulated latents from episode 0 ...
    assert spy.events[second + 1] == ("select", 1)  # ... and episode 1 starts from a fresh belief
    assert len(kinds) - second - 1 == lengths[1]


def test_killing_the_bridge_mid_rollout_fails_fast_and_keeps_saved_episodes(checkpoint, keys, tmp_path):
    from lerobot.scripts import lerobot_rollout

    bridge = _start_bridge(tmp_path, keys)
    root = tmp_path / "rollout"
    killed_at: list[float] = []
    saved_frames: list[int] = []
    save_episode = LeRobotDataset.save_episode

    def save_and_schedule_kill(dataset, *args, **kwargs):
        result = save_episode(dataset, *args, **kwargs)
        if not saved_frames:  # after the first saved episode, kill the bridge 0.5 s into the next one
            saved_frames.append(dataset.meta.total_frames)
            threading.Timer(0.5, lambda: (killed_at.append(time.monotonic()), bridge.kill())).start()
        return result

    try:
        with (
            patch.object(LeRobotDataset, "save_episode", save_and_schedule_kill),
            # The state watchdog, the first command that finds the bridge gone, or a command the dead bridge
            # never confirmed: whichever comes first.
            pytest.raises((WatchdogError, CommandNotDeliveredError, CommandNotExecutedError)) as err,
        ):
            run_cli(lerobot_rollout.main, _rollout_argv(checkpoint, bridge, root, episodes=3, seconds=3.0))
    finally:
        bridge.stop()

    text = str(err.value)
    assert killed_at, f"The robot gave up before the bridge was killed: {text}"
    assert f"tcp://127.0.0.1:{bridge.state_port}" in text and "stopped commanding" in text
    # Detected (and commanding stopped) by the receiver thread within the watchdog time, even if the
    # control loop was inside a slow policy call at that moment.
    detection_s = err.value.detected_at - killed_at[0]
    assert 0 < detection_s < WATCHDOG_S + 0.25, detection_s
    # The episode saved before the kill is intact: same frames, every one readable.
    dataset = LeRobotDataset("local/rollout_x", root=root, video_backend="pyav")
    assert dataset.num_episodes >= 1 and _episode_lengths(dataset)[0] == saved_frames[0]
    frames = [dataset[i] for i in range(len(dataset))]
    assert all(tuple(f["observation.images.wrist"].shape) == (3, IMAGE, IMAGE) for f in frames)
    assert all(np.isfinite(f["action"].numpy()).all() for f in frames)


def test_record_passthrough_of_the_robots_own_teleoperation(keys, tmp_path):
    """Bridge in passthrough mode (the sim expert plays the vendor's VR teleop); the plugin sends nothing."""
    from lerobot.scripts import lerobot_record

    bridge = SimBridgeProcess(
        f"--sim-image-size={IMAGE}x{IMAGE}", mode="passthrough", log_path=tmp_path / "b.log", keys=keys
    )
    root = tmp_path / "passthrough"
    bridge.start()
    try:
        run_cli(
            lerobot_record.main,
            [
                "lerobot-record",
                *_robot_flags(bridge),
                "--robot.mode=passthrough",
                "--teleop.type=r1lite_passthrough",
                f"--teleop.state_port={bridge.state_port}",
                f"--teleop.cmd_port={bridge.cmd_port}",
                *_dataset_flags("local/passthrough", root, episodes=1, seconds=1.5),
            ],
        )
    finally:
        bridge.stop()
    dataset = LeRobotDataset("local/passthrough", root=root, video_backend="pyav")
    assert dataset.num_episodes == 1 and dataset.num_frames >= 8
    frames = [dataset[i] for i in range(len(dataset))]
    states = np.stack([f["observation.state"].numpy() for f in frames])
    actions = np.stack([f["action"].numpy() for f in frames])
    assert np.abs(np.diff(states[:, :6], axis=0)).max() > 0.01  # the vendor teleop moved the arm
    assert np.abs(actions[:, :6] - states[:, :6]).max() > 0.01  # targets, not a copy of the measurements
    log = bridge.log_tail(100_000)
    assert "rejecting" not in log and "client asked to hold" not in log  # no command ever reached the bridge


def test_record_with_the_in_process_sim_transport_state_only(tmp_path):
    from lerobot.scripts import lerobot_record

    root = tmp_path / "sim"
    run_cli(
        lerobot_record.main,
        [
            "lerobot-record",
            "--robot.type=r1lite_follower",
            "--robot.transport=sim",
            "--robot.sim_id=record-test",
            "--robot.cameras={}",
            "--teleop.type=r1lite_scripted",
            "--teleop.transport=sim",
            "--teleop.sim_id=record-test",
            *_dataset_flags("local/sim", root, episodes=1, seconds=1.0),
        ],
    )
    dataset = LeRobotDataset("local/sim", root=root, video_backend="pyav")
    assert not [k for k in dataset.features if k.startswith("observation.images")]
    assert dataset.features["observation.state"]["shape"] == (7,) and dataset.num_frames >= 6
