"""MetaWorld v3 tasks (any of the 50) with the OOD start protocol, mapped to LeRobot observation keys.

:class:`MetaWorldOODEnv` wraps MetaWorld's own Sawyer env of the task (``metaworld.env_dict``), so its
physics, object and goal sampling, scripted experts (``metaworld.policies``) and success test
(``info["success"]``) are MetaWorld's, untouched:

* observation ``agent_pos``: LeRobot's metaworld ``agent_pos``, the first 4 of MetaWorld's 39 state dims
  (hand xyz, gripper opening 0..1); ``environment_state`` (obs_type ``state``): the other 35 (objects,
  the previous frame MetaWorld stacks, the goal; ``spec.METAWORLD_ENVIRONMENT_STATE_NAMES``);
  ``pixels = {"corner2": HxWx3}`` (obs_type ``pixels_agent_pos``): LeRobot's camera, pose and image
  orientation, rendered at the image's size without shadows, reflections or anti-aliasing (a 96 px frame:
  10 ms on an unloaded CPU core, 170-200 ms with MetaWorld's defaults; docs/envs.md).
* action: 4-D, hand displacement (x 1 cm) + gripper effort, in [-1, 1]. 80 Hz. The episode terminates on
  success; gymnasium's TimeLimit truncates at 500 steps (MetaWorld's own limit is lifted, so the
  collector's post-success tail and longer ``episode_length`` run).
* ``scene="mt1"``: MetaWorld's own object and goal sampling every episode, seeded by the reset seed
  (``seeded_rand_vec``, as LeRobot's metaworld env); ``scene="fixed"``: the task variation
  ``scene_index`` of MetaWorld's MT1 benchmark (LeRobot's seed 42) in every episode.
* ``joint_noise_std``: after MetaWorld's reset the 7 Sawyer arm joints are perturbed
  (:mod:`lerobot_fbwm.sim.envs.ood`) and the mocap target is moved onto the perturbed hand, so the mocap weld
  does not pull the hand back (it would within 10 steps). Only the hand's orientation returns: MetaWorld
  commands a fixed one at every step.
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium as gym
import numpy as np

from lerobot_fbwm.sim.envs._render import import_mujoco, rendering_backend_error
from lerobot_fbwm.sim.envs.ood import JointPerturbation
from lerobot_fbwm.sim.envs.spec import (
    METAWORLD_ACTION_NAMES,
    METAWORLD_AGENT_POS_NAMES,
    METAWORLD_CAMERAS,
    METAWORLD_CONTROL_HZ,
    METAWORLD_ENVIRONMENT_STATE_NAMES,
    METAWORLD_MAX_EPISODE_STEPS,
    metaworld_task,
    metaworld_task_name,
    observation_space,
    require_metaworld,
    validate_env_arguments,
    validate_metaworld_scene,
)

mujoco = import_mujoco()
require_metaworld()

import metaworld  # noqa: E402
from metaworld.env_dict import ALL_V3_ENVIRONMENTS  # noqa: E402

ARM_JOINT_NAMES: tuple[str, ...] = tuple(f"right_j{i}" for i in range(7))
# LeRobot's metaworld env (lerobot/envs/metaworld.py) builds MT1 with this seed, and moves the corner2
# camera (whose images come out upside down and mirrored) to this position.
MT1_SEED = 42
CORNER2_POSITION = (0.75, 0.075, 0.7)
# Model arrays MetaWorld's resets rewrite per episode (goal sites, object bodies): the state copy needs them.
RESET_MODEL_FIELDS = ("body_pos", "body_quat", "site_pos", "site_quat")
_NOT_COPIED = frozenset({"model", "data", "mujoco_renderer"})


@functools.cache
def mt1_tasks(task: str) -> tuple[Any, ...]:
    """The 50 task variations of MetaWorld's MT1 benchmark for ``task`` (built once per process, ~1 s)."""
    return tuple(metaworld.MT1(task, seed=MT1_SEED).train_tasks)


def views_mujoco_memory(value: Any) -> bool:
    """Whether ``value`` is a numpy view of MuJoCo's own buffers (an ``MjData`` / ``MjModel`` array)."""
    root = value
    while isinstance(root, np.ndarray) and root.base is not None:
        root = root.base
    return isinstance(value, np.ndarray) and not isinstance(root, np.ndarray)


class MetaWorldOODEnv(gym.Env):
    """A MetaWorld v3 task with OOD starts and LeRobot observation keys (see the module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": METAWORLD_CONTROL_HZ}

    def __init__(
        self,
        task: str = "pick-place-v3",
        obs_type: str = "state",
        joint_noise_std: float = 0.0,
        image_height: int = 96,
        image_width: int = 96,
        render_mode: str | None = "rgb_array",
        scene: str = "mt1",
        scene_index: int = 0,
    ) -> None:
        self.task_name = metaworld_task_name(task)
        validate_env_arguments(obs_type, render_mode, image_height, image_width)
        validate_metaworld_scene(scene, scene_index)
        self.obs_type, self.render_mode = obs_type, render_mode
        self.scene, self.scene_index = scene, int(scene_index)
        # LeRobot's rollout probes every sub-env for ``task`` and ``task_description``.
        self.task = self.task_name
        self.task_description = metaworld_task(self.task_name).description
        self.task_max_episode_steps = METAWORLD_MAX_EPISODE_STEPS
        self.image_size = (int(image_height), int(image_width))

        self.sawyer = ALL_V3_ENVIRONMENTS[self.task_name]()
        self.sawyer.set_task(mt1_tasks(self.task_name)[self.scene_index])  # goal observable (MT1)
        if scene == "mt1":
            self.sawyer._freeze_rand_vec = False
            self.sawyer.seeded_rand_vec = True
        self.sawyer.max_path_length = np.iinfo(np.int64).max  # gymnasium's TimeLimit truncates instead
        model = self.sawyer.model
        ids = [model.joint(name).id for name in ARM_JOINT_NAMES]
        self._arm_qadr = model.jnt_qposadr[ids].copy()
        self._arm_dofadr = model.jnt_dofadr[ids].copy()
        self.arm_lower, self.arm_upper = model.jnt_range[ids, 0].copy(), model.jnt_range[ids, 1].copy()
        self._hand_id = model.body("hand").id
        self._camera_id = model.camera(METAWORLD_CAMERAS[0]).id
        model.cam_pos[self._camera_id] = CORNER2_POSITION
        # Fast offscreen rendering: a buffer of the image's size, no shadows, reflections or multisampling.
        model.vis.global_.offwidth, model.vis.global_.offheight = self.image_size[1], self.image_size[0]
        model.light_castshadow[:] = 0
        model.mat_reflectance[:] = 0.0
        model.vis.quality.offsamples = 0
        self._renderer: Any = None

        self.joint_perturbation = JointPerturbation(joint_noise_std)
        self.joint_noise_std = self.joint_perturbation.joint_noise_std
        self.last_joint_offset = np.zeros(len(ARM_JOINT_NAMES))
        self.action_names = METAWORLD_ACTION_NAMES
        self.action_space = gym.spaces.Box(-1.0, 1.0, (len(METAWORLD_ACTION_NAMES),), np.float32)
        sizes = (len(METAWORLD_AGENT_POS_NAMES), len(METAWORLD_ENVIRONMENT_STATE_NAMES))
        self.observation_space = observation_space(obs_type, *sizes, METAWORLD_CAMERAS, self.image_size)
        self._raw = np.zeros(4 + len(METAWORLD_ENVIRONMENT_STATE_NAMES))

    # ------------------------------------------------------------------ privileged state
    def environment_state_names(self) -> list[str]:
        return list(METAWORLD_ENVIRONMENT_STATE_NAMES)

    def privileged_state(self) -> np.ndarray:
        """MetaWorld's 39-D state, a copy (its door-open expert edits its observation in place)."""
        return self._raw.copy()

    def grip_position(self) -> np.ndarray:
        """The hand's position (m), as :meth:`R1LiteEnv.grip_position`."""
        return self._raw[:3].copy()

    def environment_state(self) -> np.ndarray:
        """Objects, previous frame and goal (``METAWORLD_ENVIRONMENT_STATE_NAMES``), whatever the
        observation type."""
        return self._raw[4:].astype(np.float32)

    def copied_attributes(self) -> list[tuple[Any, str]]:
        """(object, attribute) pairs of the Python state a step reads, for ``bench.oracle.copy_sim_state``:
        every attribute of MetaWorld's env (its RNG included) except the model, the data, the renderer and
        arrays that view MuJoCo's memory (the copied ``MjData`` / model fields already hold those), and
        this env's last state."""
        names = [
            name
            for name, value in vars(self.sawyer).items()
            if name not in _NOT_COPIED and not views_mujoco_memory(value)
        ]
        return [(self, "_raw"), *((self.sawyer, name) for name in names)]

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        self.joint_perturbation.reseed(seed)
        if seed is not None:
            self.sawyer.seed(seed)  # scene mt1: MetaWorld's seeded object and goal draw
        self._raw, _ = self.sawyer.reset()
        data = self.sawyer.data
        q = data.qpos[self._arm_qadr].copy()
        # Drawn at sigma = 0 too, so the stream position does not depend on sigma; applied only when
        # sigma > 0, so the in-distribution env is MetaWorld's own.
        q_tilde, self.last_joint_offset = self.joint_perturbation.perturb(q, self.arm_lower, self.arm_upper)
        if self.joint_noise_std > 0:
            self._raw = self._move_arm(q_tilde)
        info = {"is_success": False, **self.joint_perturbation.info(self.last_joint_offset)}
        return self._observation(), info

    def _move_arm(self, q_tilde: np.ndarray) -> np.ndarray:
        """Set the arm joints, move the mocap target onto the hand; MetaWorld's state there."""
        sawyer, data = self.sawyer, self.sawyer.data
        data.qpos[self._arm_qadr] = q_tilde
        data.qvel[self._arm_dofadr] = 0.0
        mujoco.mj_forward(sawyer.model, data)
        data.mocap_pos[0] = data.xpos[self._hand_id]
        data.mocap_quat[0] = data.xquat[self._hand_id]
        mujoco.mj_forward(sawyer.model, data)
        # MetaWorld's reset observation for the new pose: both stacked frames are the current one.
        sawyer._prev_obs = sawyer._get_curr_obs_combined_no_goal()
        return sawyer._get_obs()

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        action = np.asarray(action, dtype=np.float32).reshape(len(METAWORLD_ACTION_NAMES))
        self._raw, reward, _, _, info = self.sawyer.step(np.clip(action, -1.0, 1.0))
        success = bool(info["success"])
        return self._observation(), float(reward), success, False, {"is_success": success}

    def _observation(self) -> dict[str, Any]:
        obs: dict[str, Any] = {"agent_pos": self._raw[:4].astype(np.float32)}
        if self.obs_type == "state":
            obs["environment_state"] = self.environment_state()
        else:
            obs["pixels"] = {METAWORLD_CAMERAS[0]: self._render_frame()}
        return obs

    def _render_frame(self) -> np.ndarray:
        try:
            if self._renderer is None:  # created on first use: in the vector env's worker, not its parent
                self._renderer = mujoco.Renderer(self.sawyer.model, *self.image_size)
            self._renderer.update_scene(self.sawyer.data, camera=self._camera_id)
            frame = self._renderer.render()
        except Exception as exc:  # mujoco.FatalError / GL errors: no usable OpenGL platform
            raise rendering_backend_error(exc) from exc
        return np.ascontiguousarray(frame[::-1, ::-1])  # corner2 renders upside down and mirrored

    def render(self) -> np.ndarray | None:
        return None if self.render_mode is None else self._render_frame()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.sawyer.close()
