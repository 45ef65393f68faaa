"""Fetch tasks from gymnasium-robotics (``FetchPickAndPlace-v4``, ``FetchPush-v4``) with the OOD start
protocol, mapped to LeRobot observation keys.

* :class:`OODFetchPickAndPlace` / :class:`OODFetchPush` subclass the gymnasium-robotics envs: after the
  normal reset they perturb the 7 arm joints (:mod:`lerobot_fbwm.sim.envs.ood`) and move the mocap target
  onto the perturbed gripper, so the mocap weld does not pull the arm back (Fetch is driven by a mocap
  weld; its ``initial_qpos`` does not contain the arm).
* :class:`FetchOODEnv` is the LeRobot-facing env: ``agent_pos`` (gripper position, finger positions,
  gripper linear velocity, finger velocities), ``environment_state`` (object position, rotation,
  linear and angular velocity, desired goal) and optionally ``pixels = {"front": HxWx3}`` from a
  close-up free camera. Action: 4-D end-effector displacement + gripper, in [-1, 1]. 25 Hz; the
  episode terminates on success; gymnasium's TimeLimit truncates at 50 steps.

mujoco is pinned below 3.12: from 3.12 on, gymnasium-robotics 1.4.2's joint helpers compare the joint
type enum with ``numpy.int32`` and every Fetch env dies in an ``AssertionError``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from lerobot_fbwm.sim.envs._render import import_mujoco, rendering_backend_error
from lerobot_fbwm.sim.envs.ood import JointPerturbation
from lerobot_fbwm.sim.envs.spec import (
    FETCH_ACTION_NAMES,
    FETCH_AGENT_POS_NAMES,
    FETCH_CAMERAS,
    FETCH_CONTROL_HZ,
    FETCH_ENVIRONMENT_STATE_NAMES,
    FETCH_TASKS,
    NARROW_OBJECT_HALF_RANGE_M,
    fetch_task_name,
    observation_space,
    validate_env_arguments,
    validate_scene,
)

mujoco = import_mujoco()

try:
    from gymnasium_robotics.envs.fetch.pick_and_place import MujocoFetchPickAndPlaceEnv
    from gymnasium_robotics.envs.fetch.push import MujocoFetchPushEnv
    from gymnasium_robotics.utils import mujoco_utils
except ModuleNotFoundError as err:
    from lerobot_fbwm.extras import missing_extra_error

    raise missing_extra_error("sim", "The Fetch envs (--env.type=fetch_ood)") from err

ARM_JOINT_NAMES: tuple[str, ...] = tuple(
    f"robot0:{name}_joint"
    for name in (
        "shoulder_pan",
        "shoulder_lift",
        "upperarm_roll",
        "elbow_flex",
        "forearm_roll",
        "wrist_flex",
        "wrist_roll",
    )
)
# Close-up free camera facing the robot across the table (the default one is 2.5 m away: the block is
# ~2 px at 96 px; here ~6 px, and the air goals of PickAndPlace stay in view).
CLOSEUP_CAMERA = {
    "distance": 0.8,
    "azimuth": 180.0,
    "elevation": -48.0,
    "lookat": np.array([1.3, 0.75, 0.48]),
}
# Slices of gymnasium-robotics' 25-D "observation" vector (fetch_env.py, _get_obs).
_GRIP_POS, _OBJ_POS, _GRIPPER_STATE = slice(0, 3), slice(3, 6), slice(9, 11)
_OBJ_ROT, _OBJ_VELP, _OBJ_VELR = slice(11, 14), slice(14, 17), slice(17, 20)
_GRIP_VELP, _GRIPPER_VEL = slice(20, 23), slice(23, 25)
# The one scene of ``narrow`` / ``fixed`` (sim/envs/spec.py SCENES), relative to the initial gripper position as
# gymnasium-robotics samples its own (object xy within +-15 cm, target within +-15 cm): the block 10 cm to
# the gripper's right, the target 10 cm to its left, 15 cm above the table (PickAndPlace) or on it (Push).
NOMINAL_OBJECT_OFFSET_XY = np.array([0.0, -0.10])
NOMINAL_GOAL_OFFSET_XY = np.array([0.0, 0.10])
NOMINAL_GOAL_HEIGHT_M = {"pick_and_place": 0.15, "push": 0.0}


class _OODFetchMixin:
    """Initial-joint perturbation for a gymnasium-robotics Fetch env (put first in the bases)."""

    model: Any
    data: Any

    task_name: str

    def __init__(self, joint_noise_std: float = 0.0, scene: str = "wide", **kwargs: Any) -> None:
        self.joint_perturbation = JointPerturbation(joint_noise_std)
        self.last_joint_offset = np.zeros(len(ARM_JOINT_NAMES))
        self.scene = validate_scene(scene)
        super().__init__(**kwargs)

    def _initialize_simulation(self) -> None:
        super()._initialize_simulation()  # type: ignore[misc]
        ids = [mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in ARM_JOINT_NAMES]
        self._arm_qadr = np.array([self.model.jnt_qposadr[j] for j in ids])
        limited = np.array([bool(self.model.jnt_limited[j]) for j in ids])
        ranges = self.model.jnt_range[ids]
        # three roll joints have no limits: clipping is a no-op for them
        self.arm_lower = np.where(limited, ranges[:, 0], -np.inf)
        self.arm_upper = np.where(limited, ranges[:, 1], np.inf)
        # cheaper offscreen rendering (measured ~2x): no anti-aliasing, no shadows
        self.model.vis.quality.offsamples = 0
        self.model.light_castshadow[:] = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        self.joint_perturbation.reseed(seed)
        return super().reset(seed=seed, options=options)  # type: ignore[misc]

    def _reset_sim(self) -> bool:
        if not super()._reset_sim():  # type: ignore[misc]
            return False
        if self.scene != "wide":
            self._place_nominal_object()
        q = self.data.qpos[self._arm_qadr].copy()
        q_tilde, self.last_joint_offset = self.joint_perturbation.perturb(q, self.arm_lower, self.arm_upper)
        self.data.qpos[self._arm_qadr] = q_tilde
        self.data.qvel[:] = 0.0
        mujoco.mj_forward(self.model, self.data)
        # move the mocap target onto the perturbed gripper, otherwise the weld drags it back
        mujoco_utils.reset_mocap2body_xpos(self.model, self.data)
        mujoco.mj_forward(self.model, self.data)
        return True

    def _place_nominal_object(self) -> None:
        """``narrow`` / ``fixed``: the block at the nominal pose (``narrow``: within +-3 cm of it, drawn
        from the env's seeded RNG after the wide draw the parent made)."""
        xy = self.initial_gripper_xpos[:2] + NOMINAL_OBJECT_OFFSET_XY
        if self.scene == "narrow":
            half = NARROW_OBJECT_HALF_RANGE_M
            xy = xy + self.np_random.uniform(-half, half, size=2)
        qpos = mujoco_utils.get_joint_qpos(self.model, self.data, "object0:joint")
        qpos[:2] = xy
        mujoco_utils.set_joint_qpos(self.model, self.data, "object0:joint", qpos)
        mujoco.mj_forward(self.model, self.data)

    def _sample_goal(self) -> np.ndarray:
        """The target: gymnasium-robotics' draw (``wide``), or the one nominal target."""
        if self.scene == "wide":
            return super()._sample_goal()  # type: ignore[misc]
        goal = self.initial_gripper_xpos[:3].copy()
        goal[:2] += NOMINAL_GOAL_OFFSET_XY
        goal[2] = self.height_offset + NOMINAL_GOAL_HEIGHT_M[self.task_name]
        return goal


class OODFetchPickAndPlace(_OODFetchMixin, MujocoFetchPickAndPlaceEnv):
    """``FetchPickAndPlace-v4`` with the OOD start perturbation."""

    task_name = "pick_and_place"


class OODFetchPush(_OODFetchMixin, MujocoFetchPushEnv):
    """``FetchPush-v4`` with the OOD start perturbation."""

    task_name = "push"


_FETCH_CLASSES = {"pick_and_place": OODFetchPickAndPlace, "push": OODFetchPush}


class FetchOODEnv(gym.Env):
    """A perturbable Fetch task with LeRobot observation keys (see the module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": FETCH_CONTROL_HZ}

    def __init__(
        self,
        task: str = "pick_and_place",
        obs_type: str = "state",
        joint_noise_std: float = 0.0,
        image_height: int = 96,
        image_width: int = 96,
        render_mode: str | None = "rgb_array",
        scene: str = "wide",
    ) -> None:
        self.task_name = fetch_task_name(task)
        validate_env_arguments(obs_type, render_mode, image_height, image_width)
        self.obs_type, self.render_mode = obs_type, render_mode
        # LeRobot's rollout probes every sub-env for both ``task`` and ``task_description``
        # (envs.utils.check_env_attributes_and_types); a missing attribute kills an AsyncVectorEnv worker.
        self.task = self.task_name
        self.task_description = FETCH_TASKS[self.task_name].description
        self.task_max_episode_steps = FETCH_TASKS[self.task_name].max_episode_steps
        self.fetch = _FETCH_CLASSES[self.task_name](
            joint_noise_std=joint_noise_std,
            scene=scene,
            render_mode="rgb_array",
            width=int(image_width),
            height=int(image_height),
            default_camera_config=CLOSEUP_CAMERA,
        )
        self.joint_noise_std = self.fetch.joint_perturbation.joint_noise_std
        self.scene = self.fetch.scene
        self.action_names = FETCH_ACTION_NAMES
        self.action_space = gym.spaces.Box(-1.0, 1.0, (len(FETCH_ACTION_NAMES),), np.float32)
        sizes = (len(FETCH_AGENT_POS_NAMES), len(FETCH_ENVIRONMENT_STATE_NAMES))
        image_size = (int(image_height), int(image_width))
        self.observation_space = observation_space(obs_type, *sizes, FETCH_CAMERAS, image_size)
        self._raw: dict[str, np.ndarray] = {}

    def environment_state_names(self) -> list[str]:
        return list(FETCH_ENVIRONMENT_STATE_NAMES)

    def privileged_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(gripper position, object position, desired goal) for the scripted experts."""
        observation = self._raw["observation"]
        return observation[_GRIP_POS].copy(), observation[_OBJ_POS].copy(), self._raw["desired_goal"].copy()

    def grip_position(self) -> np.ndarray:
        """The gripper's position (m), as :meth:`R1LiteEnv.grip_position`."""
        return self._raw["observation"][_GRIP_POS].copy()

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        self._raw, _ = self.fetch.reset(seed=seed)
        offset = self.fetch.last_joint_offset
        info = {"is_success": False, **self.fetch.joint_perturbation.info(offset)}
        return self._observation(), info

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        action = np.clip(np.asarray(action, dtype=np.float64).reshape(len(FETCH_ACTION_NAMES)), -1.0, 1.0)
        self._raw, reward, _, _, fetch_info = self.fetch.step(action)
        success = bool(fetch_info["is_success"])
        return self._observation(), float(reward), success, False, {"is_success": success}

    def _observation(self) -> dict[str, Any]:
        raw = self._raw["observation"]
        agent_pos = np.concatenate([raw[_GRIP_POS], raw[_GRIPPER_STATE], raw[_GRIP_VELP], raw[_GRIPPER_VEL]])
        obs: dict[str, Any] = {"agent_pos": agent_pos.astype(np.float32)}
        if self.obs_type == "state":
            obs["environment_state"] = self.environment_state()
        else:
            obs["pixels"] = {FETCH_CAMERAS[0]: self._render_frame()}
        return obs

    def environment_state(self) -> np.ndarray:
        """The privileged object and goal state (``FETCH_ENVIRONMENT_STATE_NAMES``), whatever the
        observation type: the ``state`` observation, and the bench's failure phases on image tasks."""
        raw = self._raw["observation"]
        parts = [raw[_OBJ_POS], raw[_OBJ_ROT], raw[_OBJ_VELP], raw[_OBJ_VELR], self._raw["desired_goal"]]
        return np.concatenate(parts).astype(np.float32)

    def _render_frame(self) -> np.ndarray:
        try:
            return self.fetch.render()
        except Exception as exc:  # mujoco.FatalError / GL errors: no usable OpenGL platform
            raise rendering_backend_error(exc) from exc

    def render(self) -> np.ndarray | None:
        return None if self.render_mode is None else self._render_frame()

    def close(self) -> None:
        # Closing explicitly avoids an EGLError traceback from GLContext.__del__ at interpreter exit.
        self.fetch.close()
