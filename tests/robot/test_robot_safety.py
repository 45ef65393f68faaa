"""Plugin-side safety: limit clamps, per-step caps, NaN refusal, and the robot's use of them (sim transport)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from lerobot.robots.utils import make_robot_from_config
from lerobot.teleoperators.utils import make_teleoperator_from_config

from lerobot_fbwm.robot import R1LiteCameraConfig, R1LiteFollowerConfig
from lerobot_fbwm.robot.r1lite_follower import R1LiteFollower
from lerobot_fbwm.robot.safety import (
    ACTION_KEYS,
    JOINT_LOWER,
    JOINT_UPPER,
    UnsafeActionError,
    action_to_arrays,
    gripper_from_raw,
    gripper_to_raw,
    make_safe_target,
    target_to_action,
)
from lerobot_fbwm.robot.teleoperators import R1LitePassthroughConfig, R1LiteScriptedConfig
from lerobot_fbwm.robot.teleoperators.r1lite import R1LitePassthrough, R1LiteScripted

MID = (JOINT_LOWER + JOINT_UPPER) / 2


def test_targets_are_clamped_to_the_urdf_joint_limits():
    far = JOINT_UPPER + 1.0
    safe = make_safe_target(far, 150.0, q_measured=None, max_relative_target=None)
    np.testing.assert_allclose(safe.q, JOINT_UPPER)
    assert safe.gripper == 100.0 and safe.clipped_to_limits and not safe.capped_by_max_relative_target
    safe = make_safe_target(JOINT_LOWER - 0.3, -5.0, q_measured=None, max_relative_target=None)
    np.testing.assert_allclose(safe.q, JOINT_LOWER)
    assert safe.gripper == 0.0
    inside = make_safe_target(MID, 40.0, q_measured=MID, max_relative_target=0.1)
    np.testing.assert_array_equal(inside.q, MID)
    assert not inside.clipped_to_limits and not inside.capped_by_max_relative_target


def test_change_per_step_is_capped_relative_to_the_measured_position():
    target = MID + np.array([0.5, -0.5, 0.05, 0.0, 0.3, -0.01])
    safe = make_safe_target(target, 50.0, q_measured=MID, max_relative_target=0.2)
    np.testing.assert_allclose(safe.q - MID, [0.2, -0.2, 0.05, 0.0, 0.2, -0.01])
    assert safe.capped_by_max_relative_target
    # Cap and limits together: measured next to the upper limit, target beyond it.
    near_upper = JOINT_UPPER - 0.05
    safe = make_safe_target(JOINT_UPPER + 1.0, 50.0, q_measured=near_upper, max_relative_target=0.2)
    np.testing.assert_allclose(safe.q, JOINT_UPPER)
    # Measured far outside the limits (bad encoder): the nearest limit, never outside it.
    safe = make_safe_target(MID, 50.0, q_measured=JOINT_LOWER - 1.0, max_relative_target=0.2)
    np.testing.assert_allclose(safe.q, JOINT_LOWER)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf"), "fast", None])
def test_non_finite_or_non_numeric_actions_are_refused(bad):
    action = {**target_to_action(MID, 50.0), "right_arm_joint3.pos": bad}
    with pytest.raises(UnsafeActionError, match=r"refusing to send a non-finite.*right_arm_joint3\.pos"):
        action_to_arrays(action)


def test_missing_or_unknown_action_keys_are_refused():
    action = target_to_action(MID, 50.0)
    del action["gripper.pos"]
    with pytest.raises(UnsafeActionError, match=r"missing keys \['gripper.pos'\]"):
        action_to_arrays(action)
    with pytest.raises(UnsafeActionError, match=r"unknown keys \['elbow.pos'\]"):
        action_to_arrays({**target_to_action(MID, 50.0), "elbow.pos": 0.0})


def test_gripper_units_map_both_ways():
    assert gripper_from_raw(30.0) == 30.0
    assert gripper_from_raw(0.02, raw_max=0.05) == pytest.approx(40.0)
    assert gripper_from_raw(10.0, invert=True) == 90.0
    for raw_max, invert in [(100.0, False), (0.05, False), (255.0, True)]:
        assert gripper_to_raw(
            gripper_from_raw(0.3 * raw_max, raw_max, invert), raw_max, invert
        ) == pytest.approx(0.3 * raw_max)


def test_plugin_limits_match_the_simulated_arm():
    from lerobot_fbwm.sim.envs import r1lite

    np.testing.assert_allclose(JOINT_LOWER, r1lite.JOINT_LOWER, atol=1e-4)
    np.testing.assert_allclose(JOINT_UPPER, r1lite.JOINT_UPPER, atol=1e-4)
    assert tuple(ACTION_KEYS) == tuple(r1lite.ACTION_NAMES)


def test_lerobot_factories_find_the_device_classes():
    robot = make_robot_from_config(R1LiteFollowerConfig(cameras={}))
    assert isinstance(robot, R1LiteFollower) and robot.cameras == {}
    assert robot.observation_features == dict.fromkeys(ACTION_KEYS, float)
    assert isinstance(make_teleoperator_from_config(R1LiteScriptedConfig()), R1LiteScripted)
    assert isinstance(make_teleoperator_from_config(R1LitePassthroughConfig()), R1LitePassthrough)


def test_config_validation_errors():
    with pytest.raises(ValueError, match="transport must be one of"):
        R1LiteFollowerConfig(transport="serial")
    with pytest.raises(ValueError, match="passthrough records the robot's own teleoperation"):
        R1LiteFollowerConfig(transport="sim", mode="passthrough")
    with pytest.raises(ValueError, match="max_relative_target must be > 0"):
        R1LiteFollowerConfig(max_relative_target=0.0)


@pytest.fixture
def sim_robot():
    config = R1LiteFollowerConfig(
        transport="sim",
        sim_id="safety-test",
        max_relative_target=0.1,
        cameras={"wrist": R1LiteCameraConfig(48, 32)},
    )
    robot = R1LiteFollower(config)
    robot.connect()
    yield robot
    if robot.is_connected:
        robot.disconnect()


def _measured(robot: R1LiteFollower) -> np.ndarray:
    obs = robot.get_observation()
    return np.array([obs[k] for k in ACTION_KEYS[:6]])


def test_sim_robot_observation_and_capped_action(sim_robot):
    obs = sim_robot.get_observation()
    assert set(obs) == set(sim_robot.observation_features)
    assert obs["wrist"].shape == (32, 48, 3) and obs["wrist"].dtype == np.uint8
    before = _measured(sim_robot)
    sent = sim_robot.send_action(target_to_action(before + 1.0, 0.0))
    sent_q = np.array([sent[k] for k in ACTION_KEYS[:6]])
    np.testing.assert_allclose(np.abs(sent_q - before), 0.1, atol=1e-9)  # every joint capped to 0.1 rad
    np.testing.assert_allclose(sim_robot.link.sim.env.data.ctrl[:6], sent_q)  # exactly that was applied


def test_sim_robot_refuses_nan_without_stepping_the_sim(sim_robot):
    before = _measured(sim_robot)
    steps = sim_robot.link.sim._steps
    with pytest.raises(UnsafeActionError, match="non-finite"):
        sim_robot.send_action(target_to_action(np.full(6, np.nan), 50.0))
    assert sim_robot.link.sim._steps == steps
    np.testing.assert_array_equal(_measured(sim_robot), before)


def test_scripted_teleop_drives_the_shared_sim_scene(sim_robot):
    teleop = make_teleoperator_from_config(R1LiteScriptedConfig(transport="sim", sim_id="safety-test"))
    teleop.connect()
    for _ in range(3):
        sim_robot.get_observation()
        action = teleop.get_action()
        assert set(action) == set(ACTION_KEYS) and all(np.isfinite(list(action.values())))
        sim_robot.send_action(action)
    assert teleop.episode == 1  # reset on connect -> a fresh scene
    teleop.disconnect()
    with pytest.raises(ConnectionError, match="no simulated arm with sim_id='nowhere'"):
        other = make_teleoperator_from_config(R1LiteScriptedConfig(transport="sim", sim_id="nowhere"))
        other.connect()
        other.get_action()


def test_registration_is_cheap():
    """Importing the plugin registers the configs without loading zmq, mujoco or the device modules."""
    code = (
        "import sys, lerobot_fbwm; "
        "print(sorted(m for m in sys.modules if m.startswith(('lerobot_fbwm.robot', 'lerobot_fbwm.teleop'))), "
        "'mujoco' in sys.modules, 'zmq' in sys.modules)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    modules, mujoco_loaded, zmq_loaded = out.stdout.strip().rsplit(" ", 2)
    assert modules == str(
        [
            "lerobot_fbwm.robot",
            "lerobot_fbwm.robot.config_r1lite_follower",
            "lerobot_fbwm.robot.protocol",  # standard library only: the default ports live there
            "lerobot_fbwm.robot.teleoperators",
            "lerobot_fbwm.robot.teleoperators.config_r1lite",
        ]
    )
    assert (mujoco_loaded, zmq_loaded) == ("False", "False")
