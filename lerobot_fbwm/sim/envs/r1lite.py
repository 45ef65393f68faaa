"""R1-Lite-style right arm on a table, in plain MuJoCo: ``pick_place`` and ``two_stage`` tasks.

Kinematics source: Galaxea's public R1 Lite URDF (``userguide-galaxea/URDF``, files
``R1Lite/urdf_r1lite_2025.urdf`` and ``R1Lite/urdf_r1lite_2026/urdf_r1lite_2026_a1x.urdf``; the right-arm
numbers are identical in both), as transcribed in ``shared/notes/sim-and-robot.md`` §5.3. Only the joint
origins, axes and limits are used (kinematic facts); the links are primitive capsules, no meshes.

=====================  ====  =========  =========
joint                  axis  lower      upper
=====================  ====  =========  =========
right_arm_joint1       z     -2.8623    2.8623
right_arm_joint2       y      0.017453  3.1241
right_arm_joint3       y     -3.2986   -0.017453
right_arm_joint4       y     -1.5533    1.5533
right_arm_joint5       z     -1.5533    1.5533
right_arm_joint6       x     -2.8623    2.8623
gripper fingers 1/2    y     0 / -0.05  0.05 / 0 m  (prismatic, coupled)
=====================  ====  =========  =========

Interface (mirrors the real robot's ``/motion_target/target_joint_state_arm_right`` and gripper topics):

* observation ``agent_pos``: 6 measured joint positions (rad) + gripper stroke (0 closed .. 100 open);
  ``environment_state`` (obs_type ``state``): the privileged object state; ``pixels`` (obs_type
  ``pixels_agent_pos``): ``{"head": HxWx3, "wrist": HxWx3}`` uint8.
* action (7): ``absolute`` = 6 joint targets (rad) + gripper stroke; ``delta`` = 6 targets relative to
  the measured joints + absolute gripper stroke. ``absolute`` is the default: policies trained on it
  succeed far more often (delta errors integrate), and the real arm takes absolute targets. Under
  ``delta`` an initial-joint perturbation persists in the arm's pose; under ``absolute`` it reaches the
  policy through its observation (an absolute controller replaying demo targets erases it in one step).
* 10 Hz control. The episode terminates on success; gymnasium's TimeLimit truncates at 80 steps
  (``pick_place``) or 160 (``two_stage``).

Low-level API used by the robot plugin's sim transport: :meth:`R1LiteEnv.joint_positions`,
:meth:`R1LiteEnv.gripper_position`, :meth:`R1LiteEnv.apply_joint_targets`,
:meth:`R1LiteEnv.render_cameras`, and the constants :data:`JOINT_LOWER` / :data:`JOINT_UPPER`.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from lerobot_fbwm.sim.envs._render import import_mujoco, rendering_backend_error
from lerobot_fbwm.sim.envs.ood import JointPerturbation
from lerobot_fbwm.sim.envs.spec import (
    NARROW_OBJECT_HALF_RANGE_M,
    NARROW_YAW_HALF_RANGE_RAD,
    R1LITE_ACTION_NAMES,
    R1LITE_CAMERAS,
    R1LITE_CONTROL_HZ,
    R1LITE_JOINT_NAMES,
    R1LITE_STATE_NAMES,
    R1LITE_TASKS,
    observation_space,
    r1lite_action_names,
    r1lite_environment_state_names,
    r1lite_task,
    validate_env_arguments,
    validate_scene,
)

mujoco = import_mujoco()

JOINT_NAMES = R1LITE_JOINT_NAMES
JOINT_LOWER = np.array([-2.8623, 0.0174533, -3.2986467, -1.5533467, -1.5533467, -2.8623467])
JOINT_UPPER = np.array([2.8623, 3.1241467, -0.0174533, 1.5533467, 1.5533467, 2.8623467])
GRIPPER_CLOSED, GRIPPER_OPEN = 0.0, 100.0  # stroke units of /hdas/feedback_gripper_right
FINGER_TRAVEL_M = 0.05  # one finger's travel at stroke 100
ACTION_NAMES = R1LITE_ACTION_NAMES
STATE_NAMES = R1LITE_STATE_NAMES
CAMERA_NAMES = R1LITE_CAMERAS
CONTROL_HZ = R1LITE_CONTROL_HZ
TASKS = R1LITE_TASKS
# Largest joint step a delta action may request per control period (rad); the scripted expert's
# largest is about 1.23 rad (re-orienting the wrist to the second cube's yaw in two_stage).
MAX_DELTA_RAD = np.pi / 2

CUBE_HALF = 0.025  # 5 cm cubes: about 7 px wide in the 96 px head view
PAD_RADIUS = 0.04
PLACE_TOLERANCE = 0.03  # cube centre within 3 cm (xy) of the pad centre
GRIPPER_OPEN_THRESHOLD = 75.0  # stroke above which the fingers clear a 5 cm cube
# The one scene of ``narrow`` / ``fixed`` (sim/envs/spec.py SCENES), per number of cubes: cube and pad centres
# (xy, m) inside the wide boxes, apart by more than the wide sampler's minimum distances even with the
# narrow scene's +-3 cm, at yaw 0.
NOMINAL_CUBES = {1: ((0.28, -0.09),), 2: ((0.24, -0.15), (0.33, -0.01))}
NOMINAL_PADS = {1: ((0.28, 0.15),), 2: ((0.24, 0.11), (0.34, 0.20))}
CUBE_COLORS = ("0.9 0.15 0.15 1", "0.15 0.3 0.9 1")  # red, blue (see the task descriptions)
PAD_COLORS = ("0.1 0.7 0.2 1", "0.95 0.8 0.1 1")  # green, yellow


def _object_xml(index: int) -> str:
    return f"""
    <body name="cube{index}" pos="{0.3 + 0.1 * index} -0.1 {CUBE_HALF}">
      <freejoint name="cube{index}"/>
      <geom name="cube{index}" type="box" size="{CUBE_HALF} {CUBE_HALF} {CUBE_HALF}" rgba="{CUBE_COLORS[index]}"
            density="400" friction="1.5 0.01 0.001" condim="4"/>
    </body>
    <site name="pad{index}" pos="{0.3 + 0.1 * index} 0.15 0.001" type="cylinder" size="{PAD_RADIUS} 0.001"
          rgba="{PAD_COLORS[index]}"/>"""


def build_mjcf(num_objects: int, offscreen_size: int = 640) -> str:
    """MJCF of the arm, gripper, table, ``num_objects`` cubes and pads, and the two cameras."""
    objects = "".join(_object_xml(i) for i in range(num_objects))
    lo, hi = JOINT_LOWER, JOINT_UPPER
    return f"""
<mujoco model="r1lite_right_arm_table">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual>
    <global offwidth="{offscreen_size}" offheight="{offscreen_size}"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.5 0.5 0.5" diffuse="0.5 0.5 0.5"/>
  </visual>
  <default>
    <joint damping="2" armature="0.02"/>
    <geom contype="1" conaffinity="1" friction="1 0.005 0.0001" rgba="0.8 0.84 0.9 1"/>
    <!-- arm links (contype 2) collide with the table and cubes, not with each other -->
    <default class="link"><geom type="capsule" size="0.03" density="600" contype="2" conaffinity="1"/></default>
    <default class="finger"><geom type="box" friction="2 0.01 0.001" condim="4" rgba="0.2 0.2 0.2 1"
                                  density="800" contype="2" conaffinity="1"/></default>
    <default class="vis"><geom contype="0" conaffinity="0"/></default>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.35 0.35 0.38" rgb2="0.3 0.3 0.33" width="64" height="64"/>
    <material name="grid" texture="grid" texrepeat="8 8"/>
  </asset>
  <worldbody>
    <light pos="0.4 0 1.5" dir="0 0 -1" diffuse="0.7 0.7 0.7" castshadow="false"/>
    <geom name="floor" type="plane" size="2 2 0.01" pos="0 0 -0.75" material="grid"/>
    <geom name="table" type="box" size="0.45 0.45 0.02" pos="0.45 0 -0.02" rgba="0.55 0.45 0.35 1"/>
    <body name="pedestal">
      <geom class="vis" type="cylinder" size="0.06 0.11" pos="0 0 0.11" rgba="0.3 0.3 0.3 1"/>
      <body name="right_arm_base_link" pos="0 0 0.22">
        <geom class="vis" type="cylinder" size="0.045 0.03" pos="0 0 0.03" rgba="0.3 0.3 0.3 1"/>
        <body name="right_arm_link1" pos="0 0 0.08605" gravcomp="1">
          <joint name="right_arm_joint1" axis="0 0 1" range="{lo[0]} {hi[0]}"/>
          <geom class="link" fromto="0 0 -0.03 0 0 0.05"/>
          <body name="right_arm_link2" pos="0 0.03075 0.04925" gravcomp="1">
            <joint name="right_arm_joint2" axis="0 1 0" range="{lo[1]} {hi[1]}"/>
            <geom class="link" fromto="0 0 0 -0.3 0 0"/>
            <body name="right_arm_link3" pos="-0.3 0.00025 0" gravcomp="1">
              <joint name="right_arm_joint3" axis="0 1 0" range="{lo[2]} {hi[2]}"/>
              <geom class="link" size="0.025" fromto="0 0 0 0.1747 0 0.075485"/>
              <body name="right_arm_link4" pos="0.1747 0.0005 0.075485" gravcomp="1">
                <joint name="right_arm_joint4" axis="0 1 0" range="{lo[3]} {hi[3]}"/>
                <geom class="link" size="0.022" fromto="0 0 0 0.08 -0.0315 0.0405"/>
                <body name="right_arm_link5" pos="0.08 -0.0315 0.0405" gravcomp="1">
                  <joint name="right_arm_joint5" axis="0 0 1" range="{lo[4]} {hi[4]}"/>
                  <geom class="link" size="0.02" fromto="0 0 0 0.0225 0 -0.0405"/>
                  <body name="right_arm_link6" pos="0.022503 0 -0.0405" gravcomp="1">
                    <joint name="right_arm_joint6" axis="1 0 0" range="{lo[5]} {hi[5]}"/>
                    <geom type="cylinder" size="0.025 0.02" pos="0.02 0 0" euler="0 1.5708 0" contype="2" conaffinity="1"/>
                    <body name="right_gripper_link" pos="0.08165 0 0" gravcomp="1">
                      <geom type="box" size="0.03 0.045 0.025" rgba="0.3 0.3 0.3 1" contype="2" conaffinity="1"/>
                      <camera name="wrist" pos="0.035 0 0.055" xyaxes="0 -1 0 0.25 0 0.97" fovy="75"/>
                      <site name="grip" pos="0.085 0 0" size="0.005" rgba="1 0 0 0"/>
                      <body name="right_gripper_finger_link1" pos="0.03689 0 0" gravcomp="1">
                        <joint name="right_gripper_finger_joint1" type="slide" axis="0 1 0" range="0 {FINGER_TRAVEL_M}" damping="5"/>
                        <geom class="finger" size="0.03 0.006 0.012" pos="0.03 0.006 0"/>
                      </body>
                      <body name="right_gripper_finger_link2" pos="0.03689 0 0" gravcomp="1">
                        <joint name="right_gripper_finger_joint2" type="slide" axis="0 1 0" range="-{FINGER_TRAVEL_M} 0" damping="5"/>
                        <geom class="finger" size="0.03 0.006 0.012" pos="0.03 -0.006 0"/>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>{objects}
    <!-- head camera: high on the robot's left (where the R1 Lite's head sits relative to its right arm),
         looking down at the workspace, so the arm does not hide the cubes and pads -->
    <camera name="head" pos="0.05 0.55 0.60" mode="targetbody" target="workspace_center" fovy="38"/>
    <body name="workspace_center" pos="0.30 0.0 0.0"/>
  </worldbody>
  <equality>
    <joint joint1="right_gripper_finger_joint2" joint2="right_gripper_finger_joint1" polycoef="0 -1 0 0 0" solref="0.005 1"/>
  </equality>
  <actuator>
    <position name="a1" joint="right_arm_joint1" kp="400" kv="40" ctrlrange="{lo[0]} {hi[0]}"/>
    <position name="a2" joint="right_arm_joint2" kp="600" kv="60" ctrlrange="{lo[1]} {hi[1]}"/>
    <position name="a3" joint="right_arm_joint3" kp="400" kv="40" ctrlrange="{lo[2]} {hi[2]}"/>
    <position name="a4" joint="right_arm_joint4" kp="200" kv="20" ctrlrange="{lo[3]} {hi[3]}"/>
    <position name="a5" joint="right_arm_joint5" kp="150" kv="15" ctrlrange="{lo[4]} {hi[4]}"/>
    <position name="a6" joint="right_arm_joint6" kp="100" kv="10" ctrlrange="{lo[5]} {hi[5]}"/>
    <position name="gripper" joint="right_gripper_finger_joint1" kp="300" kv="10" ctrlrange="0 {FINGER_TRAVEL_M}" forcerange="-30 30"/>
  </actuator>
</mujoco>
"""


def gripper_down_quat(yaw: float) -> np.ndarray:
    """Orientation with the gripper's approach axis (x) pointing down and its finger axis at ``yaw``."""
    finger_axis = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    approach = np.array([0.0, 0.0, -1.0])
    rotation = np.stack([approach, finger_axis, np.cross(approach, finger_axis)], axis=1)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, rotation.flatten())
    return quat


class R1LiteKinematics:
    """Damped-least-squares IK for the ``grip`` site, on a private copy of the model data."""

    def __init__(self, model: Any, arm_qpos_adr: np.ndarray, arm_dof_adr: np.ndarray, grip_site: int):
        self.model = model
        self._data = mujoco.MjData(model)
        self._qadr, self._dadr, self._site = arm_qpos_adr, arm_dof_adr, grip_site
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))

    def solve(
        self,
        position: np.ndarray,
        quat: np.ndarray,
        q0: np.ndarray,
        iters: int = 60,
        damping: float = 1e-3,
        approach_axis_only: bool = False,
    ) -> np.ndarray:
        """Joint vector within the limits that puts the grip site at ``position`` / ``quat``.

        With ``approach_axis_only`` only the gripper's pointing-down axis is enforced (yaw is free),
        which is what carrying an already grasped cube needs.
        """
        data, q = self._data, np.array(q0, dtype=np.float64)
        err_rot = np.zeros(3)
        for _ in range(iters):
            data.qpos[self._qadr] = q
            mujoco.mj_kinematics(self.model, data)
            mujoco.mj_comPos(self.model, data)
            err_pos = position - data.site_xpos[self._site]
            site_rot = data.site_xmat[self._site].reshape(3, 3)
            if approach_axis_only:
                err_rot = np.cross(site_rot[:, 0], np.array([0.0, 0.0, -1.0]))
            else:
                current, inverse, diff = np.zeros(4), np.zeros(4), np.zeros(4)
                mujoco.mju_mat2Quat(current, data.site_xmat[self._site])
                mujoco.mju_negQuat(inverse, current)
                mujoco.mju_mulQuat(diff, quat, inverse)
                mujoco.mju_quat2Vel(err_rot, diff, 1.0)
            if np.linalg.norm(err_pos) < 1e-4 and np.linalg.norm(err_rot) < 1e-3:
                break
            mujoco.mj_jacSite(self.model, data, self._jacp, self._jacr, self._site)
            # rotation is down-weighted: position accuracy matters more for grasping
            jac = np.vstack([self._jacp[:, self._dadr], 0.5 * self._jacr[:, self._dadr]])
            err = np.concatenate([err_pos, 0.5 * err_rot])
            step = jac.T @ np.linalg.solve(jac @ jac.T + damping * np.eye(6), err)
            q = np.clip(q + np.clip(step, -0.3, 0.3), JOINT_LOWER, JOINT_UPPER)
        return q


_HOME_GRIP_POSITION = np.array([0.22, 0.0, 0.20])
_home_cache: dict[str, np.ndarray] = {}


def home_joint_positions(kinematics: R1LiteKinematics) -> np.ndarray:
    """In-distribution start: gripper 20 cm above the table, pointing down (solved once per process)."""
    if "q" not in _home_cache:
        guess = np.array([0.0, 2.2, -1.9, -0.3, 0.0, 0.0])
        _home_cache["q"] = kinematics.solve(_HOME_GRIP_POSITION, gripper_down_quat(0.0), guess, iters=300)
    return _home_cache["q"].copy()


def _cube_yaw(rotation: np.ndarray) -> float:
    """Yaw of the cube's x-axis projected on the table plane (robust to small tilts)."""
    return float(np.arctan2(rotation[1, 0], rotation[0, 0]))


class R1LiteEnv(gym.Env):
    """R1-Lite-style right arm, gripper, table, cubes and pads (see the module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(
        self,
        task: str = "pick_place",
        obs_type: str = "state",
        action_mode: str = "absolute",
        joint_noise_std: float = 0.0,
        image_height: int = 96,
        image_width: int = 96,
        render_mode: str | None = "rgb_array",
        render_height: int | None = None,
        render_width: int | None = None,
        scene: str = "wide",
    ) -> None:
        self.task_spec = r1lite_task(task)
        self.scene = validate_scene(scene)
        self.action_names = r1lite_action_names(action_mode)
        validate_env_arguments(obs_type, render_mode, image_height, image_width)
        self.task, self.obs_type, self.action_mode, self.render_mode = (
            task,
            obs_type,
            action_mode,
            render_mode,
        )
        self.task_description = self.task_spec.description
        self.task_max_episode_steps = self.task_spec.max_episode_steps
        self.image_size = (int(image_height), int(image_width))
        self.render_size = (render_height or image_height, render_width or image_width)
        self._perturbation = JointPerturbation(joint_noise_std)
        self.joint_noise_std = self._perturbation.joint_noise_std

        n = self.task_spec.num_objects
        self.model = mujoco.MjModel.from_xml_string(
            build_mjcf(n, max(640, *self.image_size, *self.render_size))
        )
        self.data = mujoco.MjData(self.model)
        self.n_substeps = round(1.0 / CONTROL_HZ / self.model.opt.timestep)
        joint_ids = [self._id(mujoco.mjtObj.mjOBJ_JOINT, name) for name in JOINT_NAMES]
        self._arm_qadr = np.array([self.model.jnt_qposadr[j] for j in joint_ids])
        self._arm_dadr = np.array([self.model.jnt_dofadr[j] for j in joint_ids])
        self._finger_qadr = [
            self.model.jnt_qposadr[self._id(mujoco.mjtObj.mjOBJ_JOINT, f"right_gripper_finger_joint{i}")]
            for i in (1, 2)
        ]
        self._cube_qadr = [
            self.model.jnt_qposadr[self._id(mujoco.mjtObj.mjOBJ_JOINT, f"cube{i}")] for i in range(n)
        ]
        self._cube_body = [self._id(mujoco.mjtObj.mjOBJ_BODY, f"cube{i}") for i in range(n)]
        self._pad_site = [self._id(mujoco.mjtObj.mjOBJ_SITE, f"pad{i}") for i in range(n)]
        self.grip_site = self._id(mujoco.mjtObj.mjOBJ_SITE, "grip")
        self.kinematics = R1LiteKinematics(self.model, self._arm_qadr, self._arm_dadr, self.grip_site)
        self.home_q = home_joint_positions(self.kinematics)
        self._renderers: dict[tuple[int, int], Any] = {}
        self._stage = 0  # number of cube -> pad placements completed, in order
        self._out_of_order = False

        self.action_space = self._make_action_space()
        self.observation_space = self._make_observation_space()

    # ----------------------------------------------------------------- spaces and names
    def _id(self, kind: Any, name: str) -> int:
        return mujoco.mj_name2id(self.model, kind, name)

    def _make_action_space(self) -> gym.spaces.Box:
        if self.action_mode == "absolute":
            low, high = JOINT_LOWER, JOINT_UPPER
        else:
            low, high = np.full(6, -MAX_DELTA_RAD), np.full(6, MAX_DELTA_RAD)
        return gym.spaces.Box(
            np.append(low, GRIPPER_CLOSED).astype(np.float32),
            np.append(high, GRIPPER_OPEN).astype(np.float32),
            dtype=np.float32,
        )

    def _make_observation_space(self) -> gym.spaces.Dict:
        sizes = (len(STATE_NAMES), len(self.environment_state_names()))
        return observation_space(self.obs_type, *sizes, CAMERA_NAMES, self.image_size)

    def environment_state_names(self) -> list[str]:
        """Names of the ``environment_state`` entries (used as dataset feature names)."""
        return r1lite_environment_state_names(self.task_spec.num_objects)

    # ----------------------------------------------------------------- low-level API
    def joint_positions(self) -> np.ndarray:
        """Measured arm joint positions (rad), shape (6,)."""
        return self.data.qpos[self._arm_qadr].copy()

    def gripper_position(self) -> float:
        """Measured gripper stroke, 0 (closed) .. 100 (fully open)."""
        return float(self.data.qpos[self._finger_qadr[0]] / FINGER_TRAVEL_M * GRIPPER_OPEN)

    def apply_joint_targets(self, q_target: np.ndarray, gripper: float) -> None:
        """Command absolute joint targets (rad, clipped to the limits) and a gripper stroke (0..100),
        then advance one control period (0.1 s)."""
        self.data.ctrl[:6] = np.clip(np.asarray(q_target, dtype=np.float64), JOINT_LOWER, JOINT_UPPER)
        self.data.ctrl[6] = np.clip(gripper, GRIPPER_CLOSED, GRIPPER_OPEN) / GRIPPER_OPEN * FINGER_TRAVEL_M
        mujoco.mj_step(self.model, self.data, nstep=self.n_substeps)

    def render_cameras(self, size: int | tuple[int, int] | None = None) -> dict[str, np.ndarray]:
        """Render every camera at ``size`` ((height, width) or a square side; default: image size)."""
        height, width = self.image_size if size is None else (size, size) if isinstance(size, int) else size
        renderer = self._renderer(height, width)
        frames = {}
        for cam in CAMERA_NAMES:
            renderer.update_scene(self.data, camera=cam)
            frames[cam] = renderer.render()
        return frames

    def _renderer(self, height: int, width: int) -> Any:
        if (height, width) not in self._renderers:
            try:
                self._renderers[(height, width)] = mujoco.Renderer(self.model, height, width)
            except Exception as exc:  # mujoco.FatalError / GL errors: no usable OpenGL platform
                raise rendering_backend_error(exc) from exc
        return self._renderers[(height, width)]

    # ----------------------------------------------------------------- privileged state (experts)
    def cube_position(self, index: int) -> np.ndarray:
        return self.data.qpos[self._cube_qadr[index] : self._cube_qadr[index] + 3].copy()

    def cube_yaw(self, index: int) -> float:
        return _cube_yaw(self.data.xmat[self._cube_body[index]].reshape(3, 3))

    def pad_position(self, index: int) -> np.ndarray:
        return self.model.site_pos[self._pad_site[index]].copy()

    def grip_position(self) -> np.ndarray:
        return self.data.site_xpos[self.grip_site].copy()

    @property
    def stage(self) -> int:
        """How many cubes have been placed on their pads, in order."""
        return self._stage

    # ----------------------------------------------------------------- gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        self._perturbation.reseed(seed)
        mujoco.mj_resetData(self.model, self.data)
        self._place_objects()
        q, offset = self._perturbation.perturb(self.home_q, JOINT_LOWER, JOINT_UPPER)
        self.data.qpos[self._arm_qadr] = q
        for sign, adr in zip((1.0, -1.0), self._finger_qadr, strict=True):
            self.data.qpos[adr] = sign * FINGER_TRAVEL_M
        self.data.ctrl[:6] = q
        self.data.ctrl[6] = FINGER_TRAVEL_M
        mujoco.mj_forward(self.model, self.data)
        self._stage, self._out_of_order = 0, False
        info = {"is_success": False, **self._perturbation.info(offset)}
        return self._observation(), info

    def _place_objects(self) -> None:
        """Cube poses and pad positions of this episode's scene, from the scene RNG: drawn over the wide
        boxes (rejection keeps them apart), or around the one nominal scene (``narrow``, ``fixed``)."""
        n, rng = self.task_spec.num_objects, self.np_random
        if self.scene == "wide":
            cubes = _sample_separated(rng, n, (0.20, 0.36), (-0.20, 0.02), min_distance=0.10)
            pads = _sample_separated(rng, n, (0.20, 0.36), (0.08, 0.22), min_distance=0.11)
            yaws = [rng.uniform(-np.pi / 4, np.pi / 4) for _ in range(n)]
        else:
            cubes, pads = [np.array(c) for c in NOMINAL_CUBES[n]], [np.array(p) for p in NOMINAL_PADS[n]]
            yaws = [0.0] * n
            if self.scene == "narrow":
                half, yaw_half = NARROW_OBJECT_HALF_RANGE_M, NARROW_YAW_HALF_RANGE_RAD
                cubes = [c + rng.uniform(-half, half, size=2) for c in cubes]
                yaws = [rng.uniform(-yaw_half, yaw_half) for _ in range(n)]
        for i in range(n):
            yaw = yaws[i]
            adr = self._cube_qadr[i]
            self.data.qpos[adr : adr + 3] = [*cubes[i], CUBE_HALF]
            self.data.qpos[adr + 3 : adr + 7] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
            self.model.site_pos[self._pad_site[i]][:2] = pads[i]

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        action = np.asarray(action, dtype=np.float64).reshape(7)
        q_target = action[:6]
        if self.action_mode == "delta":
            q_target = self.joint_positions() + np.clip(q_target, -MAX_DELTA_RAD, MAX_DELTA_RAD)
        self.apply_joint_targets(q_target, float(action[6]))
        success = self._update_progress()
        info = {"is_success": success}
        if self.task_spec.num_objects > 1:
            info["stage"] = self._stage
        return self._observation(), float(success), success, False, info

    def cube_on_pad(self, index: int) -> bool:
        """Cube ``index`` rests on the table within the tolerance of pad ``index``."""
        cube = self.cube_position(index)
        near = np.linalg.norm(cube[:2] - self.pad_position(index)[:2]) < PLACE_TOLERANCE
        return bool(near and cube[2] < CUBE_HALF + 0.01)

    def _update_progress(self) -> bool:
        """Advance the in-order placement stage; success = every cube placed, in order, and released."""
        released = self.gripper_position() > GRIPPER_OPEN_THRESHOLD
        n = self.task_spec.num_objects
        # a later cube resting on its pad before the earlier ones were placed breaks the order
        if any(self.cube_on_pad(i) for i in range(self._stage + 1, n)):
            self._out_of_order = True
        while self._stage < n and released and self.cube_on_pad(self._stage):
            self._stage += 1
        placed = all(self.cube_on_pad(i) for i in range(n))
        return bool(self._stage == n and placed and released and not self._out_of_order)

    def _observation(self) -> dict[str, Any]:
        obs: dict[str, Any] = {
            "agent_pos": np.append(self.joint_positions(), self.gripper_position()).astype(np.float32)
        }
        if self.obs_type == "state":
            obs["environment_state"] = self.environment_state()
        else:
            obs["pixels"] = self.render_cameras(self.image_size)
        return obs

    def environment_state(self) -> np.ndarray:
        """The privileged object state (``environment_state_names``), whatever the observation type:
        the ``state`` observation, and the bench's failure phases on image tasks."""
        n = self.task_spec.num_objects
        values: list[float] = []
        for i in range(n):
            yaw = self.cube_yaw(i)  # the cube looks the same every 90 degrees, hence 4 * yaw
            values += [*self.cube_position(i), np.sin(4 * yaw), np.cos(4 * yaw)]
        for i in range(n):
            values += list(self.pad_position(i)[:2])
        if n > 1:
            values.append(float(self._stage))
        return np.asarray(values, dtype=np.float32)

    def render(self) -> np.ndarray | None:
        """Head-camera frame (HxWx3 uint8) at the render size, for videos."""
        if self.render_mode is None:
            return None
        renderer = self._renderer(*self.render_size)
        renderer.update_scene(self.data, camera="head")
        return renderer.render()

    def close(self) -> None:
        # Closing explicitly avoids an EGLError traceback from GLContext.__del__ at interpreter exit.
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()


def _sample_separated(
    rng: np.random.Generator,
    count: int,
    x_range: tuple[float, float],
    y_range: tuple[float, float],
    min_distance: float,
) -> list[np.ndarray]:
    """``count`` xy points in the box, pairwise at least ``min_distance`` apart (rejection sampling).

    Early points can leave no room for the later ones (a first pad near the centre of the pad box),
    so after ``_MAX_CANDIDATES`` rejected candidates the whole set is drawn again.
    """
    for _ in range(_MAX_RESTARTS):
        points: list[np.ndarray] = []
        rejected = 0
        while len(points) < count and rejected < _MAX_CANDIDATES:
            candidate = np.array([rng.uniform(*x_range), rng.uniform(*y_range)])
            if all(np.linalg.norm(candidate - p) >= min_distance for p in points):
                points.append(candidate)
            else:
                rejected += 1
        if len(points) == count:
            return points
    raise ValueError(
        f"Could not place {count} points {min_distance} apart in x {x_range}, y {y_range} "
        f"after {_MAX_RESTARTS} attempts."
    )


_MAX_CANDIDATES = 1000
_MAX_RESTARTS = 100
