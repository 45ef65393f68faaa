"""LeRobot env configs: ``--env.type=r1lite_sim``, ``--env.type=fetch_ood`` and ``--env.type=metaworld_ood``.

All three build their vector envs directly (no ``gym_<type>`` package lookup) and declare ``features`` /
``features_map`` that match both what ``preprocess_observation`` produces at eval time and what
``lerobot-fbwm-collect`` writes into datasets:

=====================  ===================================  ==========================
env observation key    LeRobot key                          when
=====================  ===================================  ==========================
``agent_pos``          ``observation.state``                always
``environment_state``  ``observation.environment_state``    ``obs_type=state``
``pixels/<cam>``       ``observation.images.<cam>``         ``obs_type=pixels_agent_pos``
=====================  ===================================  ==========================

Cameras: ``head`` and ``wrist`` (r1lite_sim), ``front`` (fetch_ood), ``corner2`` (metaworld_ood). In ``state`` mode the privileged
object state replaces the images (LeRobot's diffusion policy needs one of the two).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium as gym
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

from lerobot_fbwm.extras import require_extra
from lerobot_fbwm.sim.envs._render import default_gl_backend
from lerobot_fbwm.sim.envs.ood import validate_noise_std
from lerobot_fbwm.sim.envs.spec import (
    FETCH_ACTION_NAMES,
    FETCH_AGENT_POS_NAMES,
    FETCH_CAMERAS,
    FETCH_CONTROL_HZ,
    FETCH_ENVIRONMENT_STATE_NAMES,
    FETCH_TASKS,
    METAWORLD_ACTION_NAMES,
    METAWORLD_AGENT_POS_NAMES,
    METAWORLD_CAMERAS,
    METAWORLD_CONTROL_HZ,
    METAWORLD_ENVIRONMENT_STATE_NAMES,
    R1LITE_CAMERAS,
    R1LITE_CONTROL_HZ,
    R1LITE_STATE_NAMES,
    fetch_task_name,
    metaworld_task,
    r1lite_action_names,
    r1lite_environment_state_names,
    r1lite_task,
    require_metaworld,
    validate_env_arguments,
    validate_metaworld_scene,
    validate_scene,
)


def make_sim_env(gym_id: str, max_episode_steps: int, kwargs: dict[str, Any]) -> gym.Env:
    """Build one registered env (module-level so AsyncVectorEnv can pickle a partial of it)."""
    import lerobot_fbwm.sim.envs  # noqa: F401  (registers the gym ids in a fresh worker process)

    return gym.make(gym_id, max_episode_steps=max_episode_steps, disable_env_checker=True, **kwargs)


@dataclass
class SimEnvConfig(EnvConfig):
    """What both simulated env configs share: OOD noise, observation type, camera size, vector envs."""

    obs_type: str = "state"  # "state" | "pixels_agent_pos"
    joint_noise_std: float = 0.0  # sigma of the initial-joint perturbation (rad); paper: 0.1
    image_size: int = 96  # square camera images, at least 32 px
    episode_length: int | None = None  # None: the task's default cap
    # How much of the scene is drawn per episode: wide (the task's own sampling), narrow (one goal, objects
    # within +-3 cm: the paper's setting) or fixed (one scene); sim/envs/spec.py SCENES.
    scene: str = "wide"

    def __post_init__(self) -> None:
        require_extra("sim", f"--env.type={self.type}")
        self._resolve_task()
        self._validate_scene()
        validate_env_arguments(self.obs_type, "rgb_array", self.image_size, self.image_size)
        self.joint_noise_std = validate_noise_std(self.joint_noise_std)
        if self.fps != self.control_hz:
            raise ValueError(f"{self.type} runs at a fixed {self.control_hz} Hz; got fps={self.fps}")
        if self.episode_length is not None and self.episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {self.episode_length}")
        if self.uses_pixels:
            default_gl_backend()  # before anything imports mujoco
        self.features, self.features_map = self._policy_features()

    # -- per env type
    control_hz: ClassVar[int]
    cameras: ClassVar[tuple[str, ...]]
    # _resolve_task sets self._task: an R1LiteTask / FetchTask (gym_id, max_episode_steps, description)

    def _resolve_task(self) -> None:
        """Validate ``task`` and set ``self._task``."""
        raise NotImplementedError

    def _validate_scene(self) -> None:
        """Validate ``scene`` (sim/envs/spec.py SCENES; an env type with other scenes overrides this)."""
        validate_scene(self.scene)

    def vector_names(self) -> dict[str, list[str]]:
        """Entry names of the vector features: ``agent_pos``, ``environment_state``, ``action``."""
        raise NotImplementedError

    def check_policy_action_names(self, names: list[str] | None) -> None:
        """Raise if a policy trained on the actions ``names`` (its config's ``action_feature_names``; None:
        unknown, not checked) does not act in this env's action space."""
        expected = self.vector_names()[ACTION]
        if names is not None and list(names) != expected:
            raise ValueError(
                f"the policy was trained on the actions {list(names)}, but {self.type} task {self.task!r} "
                f"takes {expected}; evaluate it in the action space it was trained in"
                + (" (--env.action_mode)" if hasattr(self, "action_mode") else "")
            )

    # -- shared
    @property
    def gym_id(self) -> str:
        return self._task.gym_id

    @property
    def max_episode_steps(self) -> int:
        return self.episode_length or self._task.max_episode_steps

    @property
    def task_description(self) -> str:
        return self._task.description

    @property
    def gym_kwargs(self) -> dict[str, Any]:
        """Constructor arguments of the env (both env classes take these)."""
        return {
            "obs_type": self.obs_type,
            "joint_noise_std": self.joint_noise_std,
            "image_height": self.image_size,
            "image_width": self.image_size,
            "scene": self.scene,
        }

    @property
    def uses_pixels(self) -> bool:
        return self.obs_type == "pixels_agent_pos"

    def _policy_features(self) -> tuple[dict[str, PolicyFeature], dict[str, str]]:
        names = self.vector_names()
        features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(len(names[ACTION]),)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(len(names["agent_pos"]),)),
        }
        features_map = {ACTION: ACTION, "agent_pos": OBS_STATE}
        if self.uses_pixels:
            for cam in self.cameras:
                shape = (self.image_size, self.image_size, 3)
                features[f"pixels/{cam}"] = PolicyFeature(type=FeatureType.VISUAL, shape=shape)
                features_map[f"pixels/{cam}"] = f"{OBS_IMAGES}.{cam}"
        else:
            size = len(names["environment_state"])
            features["environment_state"] = PolicyFeature(type=FeatureType.ENV, shape=(size,))
            features_map["environment_state"] = OBS_ENV_STATE
        return features, features_map

    def dataset_features(self, use_videos: bool = True) -> dict[str, dict[str, Any]]:
        """``LeRobotDataset.create`` feature spec for episodes of this env (same keys as ``features_map``)."""
        names = self.vector_names()
        spec: dict[str, dict[str, Any]] = {}
        for key, feature in self.features.items():
            dataset_key = self.features_map[key]
            if feature.type is FeatureType.VISUAL:
                visual_dtype = "video" if use_videos else "image"
                spec[dataset_key] = {
                    "dtype": visual_dtype,
                    "shape": feature.shape,
                    "names": ["height", "width", "channels"],
                }
            else:
                spec[dataset_key] = {"dtype": "float32", "shape": feature.shape, "names": list(names[key])}
        return spec

    def make_env(self) -> gym.Env:
        """One env, wrapped in gymnasium's TimeLimit (for collectors and tests)."""
        return make_sim_env(self.gym_id, self.max_episode_steps, self.gym_kwargs)

    def create_envs(
        self, n_envs: int, use_async_envs: bool = False
    ) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        factory = functools.partial(make_sim_env, self.gym_id, self.max_episode_steps, self.gym_kwargs)
        kwargs: dict[str, Any] = {"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}
        if use_async_envs and n_envs > 1:
            vec: gym.vector.VectorEnv = gym.vector.AsyncVectorEnv(
                [factory] * n_envs, context="forkserver", **kwargs
            )
        else:
            vec = gym.vector.SyncVectorEnv([factory] * n_envs, **kwargs)
        return {self.type: {0: vec}}


@EnvConfig.register_subclass("r1lite_sim")
@dataclass
class R1LiteSimEnvConfig(SimEnvConfig):
    """R1-Lite-style arm (``lerobot_fbwm.sim.envs.r1lite``): ``--env.task=pick_place|two_stage``."""

    task: str | None = "pick_place"
    fps: int = R1LITE_CONTROL_HZ
    action_mode: str = "absolute"  # "absolute" (default, the bench's) | "delta"

    control_hz: ClassVar[int] = R1LITE_CONTROL_HZ
    cameras: ClassVar[tuple[str, ...]] = R1LITE_CAMERAS

    def __post_init__(self) -> None:
        r1lite_action_names(self.action_mode)  # validates
        super().__post_init__()

    def _resolve_task(self) -> None:
        self._task = r1lite_task(str(self.task))

    @property
    def gym_kwargs(self) -> dict[str, Any]:
        return {**super().gym_kwargs, "action_mode": self.action_mode}

    def vector_names(self) -> dict[str, list[str]]:
        return {
            "agent_pos": list(R1LITE_STATE_NAMES),
            "environment_state": r1lite_environment_state_names(self._task.num_objects),
            ACTION: list(r1lite_action_names(self.action_mode)),
        }


@EnvConfig.register_subclass("fetch_ood")
@dataclass
class FetchOODEnvConfig(SimEnvConfig):
    """gymnasium-robotics Fetch with OOD starts: ``--env.task=FetchPickAndPlace-v4|FetchPush-v4``
    (or ``pick_and_place`` / ``push``)."""

    task: str | None = "FetchPickAndPlace-v4"
    fps: int = FETCH_CONTROL_HZ

    control_hz: ClassVar[int] = FETCH_CONTROL_HZ
    cameras: ClassVar[tuple[str, ...]] = FETCH_CAMERAS

    def _resolve_task(self) -> None:
        self._task_name = fetch_task_name(str(self.task))
        self._task = FETCH_TASKS[self._task_name]

    def vector_names(self) -> dict[str, list[str]]:
        return {
            "agent_pos": list(FETCH_AGENT_POS_NAMES),
            "environment_state": list(FETCH_ENVIRONMENT_STATE_NAMES),
            ACTION: list(FETCH_ACTION_NAMES),
        }


@EnvConfig.register_subclass("metaworld_ood")
@dataclass
class MetaWorldOODEnvConfig(SimEnvConfig):
    """Any MetaWorld v3 task with OOD starts (``lerobot_fbwm.sim.envs.metaworld_ood``):
    ``--env.task=pick-place-v3`` or LeRobot's ``metaworld-pick-place-v3``; ``--env.scene=mt1`` (MetaWorld's
    seeded object and goal sampling every episode) or ``fixed`` (MT1's variation ``--env.scene_index``
    in every episode). Needs the ``[metaworld]`` extra."""

    task: str | None = "pick-place-v3"
    fps: int = METAWORLD_CONTROL_HZ
    scene: str = "mt1"  # "mt1" | "fixed"
    scene_index: int = 0  # the variation of scene=fixed, 0..49

    control_hz: ClassVar[int] = METAWORLD_CONTROL_HZ
    cameras: ClassVar[tuple[str, ...]] = METAWORLD_CAMERAS

    def __post_init__(self) -> None:
        require_metaworld()
        super().__post_init__()

    def _validate_scene(self) -> None:
        validate_metaworld_scene(self.scene, self.scene_index)

    def _resolve_task(self) -> None:
        self._task = metaworld_task(str(self.task))
        self._task_name = self._task.name

    @property
    def gym_kwargs(self) -> dict[str, Any]:
        return {
            **super().gym_kwargs,
            "task": self._task_name,
            "scene": self.scene,
            "scene_index": self.scene_index,
        }

    def vector_names(self) -> dict[str, list[str]]:
        return {
            "agent_pos": list(METAWORLD_AGENT_POS_NAMES),
            "environment_state": list(METAWORLD_ENVIRONMENT_STATE_NAMES),
            ACTION: list(METAWORLD_ACTION_NAMES),
        }
