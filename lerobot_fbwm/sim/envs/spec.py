"""Interface facts of the simulated envs (ids, tasks, vector names), importable without mujoco.

The env configs, the gym registration and the dataset collector need these before (or without) an env
being built, so they live here rather than in the modules that import mujoco / gymnasium-robotics.
"""

from __future__ import annotations

import functools
import importlib.util
import json
from dataclasses import dataclass
from importlib import resources

import gymnasium as gym
import numpy as np

from lerobot_fbwm.sim.envs._render import validate_image_size

# ---------------------------------------------------------------------------------------- R1-Lite
R1LITE_CONTROL_HZ = 10
R1LITE_JOINT_NAMES: tuple[str, ...] = tuple(f"right_arm_joint{i}" for i in range(1, 7))
# Named like the robot plugin's features, so sim and real datasets share names.
R1LITE_ACTION_NAMES: tuple[str, ...] = (*(f"{name}.pos" for name in R1LITE_JOINT_NAMES), "gripper.pos")
R1LITE_DELTA_ACTION_NAMES: tuple[str, ...] = (
    *(f"{name}.delta" for name in R1LITE_JOINT_NAMES),
    "gripper.pos",
)
R1LITE_STATE_NAMES = R1LITE_ACTION_NAMES
R1LITE_CAMERAS: tuple[str, ...] = ("head", "wrist")
R1LITE_ACTION_MODES = ("absolute", "delta")
OBS_TYPES = ("state", "pixels_agent_pos")


@dataclass(frozen=True)
class R1LiteTask:
    """One R1-Lite task: ``num_objects`` cube -> pad placements, in order."""

    gym_id: str
    num_objects: int
    max_episode_steps: int
    description: str


R1LITE_TASKS: dict[str, R1LiteTask] = {
    "pick_place": R1LiteTask(
        "lerobot_fbwm/R1LitePickPlace-v0", 1, 80, "Pick up the red cube and place it on the green pad."
    ),
    "two_stage": R1LiteTask(
        "lerobot_fbwm/R1LiteTwoStage-v0",
        2,
        160,
        "Put the red cube on the green pad, then put the blue cube on the yellow pad.",
    ),
}


def r1lite_task(task: str) -> R1LiteTask:
    if task not in R1LITE_TASKS:
        raise ValueError(f"unknown r1lite task {task!r}; choose one of {sorted(R1LITE_TASKS)}")
    return R1LITE_TASKS[task]


def r1lite_action_names(action_mode: str) -> tuple[str, ...]:
    """Absolute mode: joint targets ``<joint>.pos``; delta mode: ``<joint>.delta``; gripper always absolute."""
    if action_mode not in R1LITE_ACTION_MODES:
        raise ValueError(f"unknown action_mode {action_mode!r}; choose one of {R1LITE_ACTION_MODES}")
    return R1LITE_ACTION_NAMES if action_mode == "absolute" else R1LITE_DELTA_ACTION_NAMES


def r1lite_environment_state_names(num_objects: int) -> list[str]:
    """Per cube: position and 4x-yaw features (a cube looks the same every 90 degrees); per pad: xy;
    with several cubes also the number placed so far (``stage``)."""
    names = [f"cube{i}_{k}" for i in range(num_objects) for k in ("x", "y", "z", "sin4yaw", "cos4yaw")]
    names += [f"pad{i}_{k}" for i in range(num_objects) for k in ("x", "y")]
    if num_objects > 1:
        names.append("stage")
    return names


# ------------------------------------------------------------------------------------------ Fetch
FETCH_CONTROL_HZ = 25  # 20 substeps x 2 ms
FETCH_CAMERAS: tuple[str, ...] = ("front",)


@dataclass(frozen=True)
class FetchTask:
    gym_id: str
    upstream_id: str
    max_episode_steps: int
    description: str


FETCH_TASKS: dict[str, FetchTask] = {
    "pick_and_place": FetchTask(
        "lerobot_fbwm/FetchPickAndPlace-v4",
        "FetchPickAndPlace-v4",
        50,
        "Pick up the black block and move it to the red target in the air or on the table.",
    ),
    "push": FetchTask(
        "lerobot_fbwm/FetchPush-v4",
        "FetchPush-v4",
        50,
        "Push the black block across the table onto the red target.",
    ),
}
FETCH_ACTION_NAMES: tuple[str, ...] = ("dx", "dy", "dz", "gripper")
FETCH_AGENT_POS_NAMES: tuple[str, ...] = (
    *(f"grip_{a}" for a in "xyz"),
    "finger_l",
    "finger_r",
    *(f"grip_v{a}" for a in "xyz"),
    "finger_l_vel",
    "finger_r_vel",
)
FETCH_ENVIRONMENT_STATE_NAMES: tuple[str, ...] = (
    *(f"object_{a}" for a in "xyz"),
    *(f"object_rot_{a}" for a in "xyz"),
    *(f"object_rel_v{a}" for a in "xyz"),  # relative to the gripper, as in gymnasium-robotics
    *(f"object_w{a}" for a in "xyz"),
    *(f"goal_{a}" for a in "xyz"),
)


def fetch_task_name(task: str) -> str:
    """Short task name (``pick_and_place`` / ``push``) for a short name or a gymnasium id."""
    aliases = {name: name for name in FETCH_TASKS} | {"pick_place": "pick_and_place"}
    aliases |= {t.upstream_id: name for name, t in FETCH_TASKS.items()}
    aliases |= {t.gym_id: name for name, t in FETCH_TASKS.items()}
    if task not in aliases:
        valid = sorted(t.upstream_id for t in FETCH_TASKS.values())
        raise ValueError(f"unknown fetch task {task!r}; choose one of {valid} (or pick_and_place / push)")
    return aliases[task]


# ---------------------------------------------------------------------------------------- scenes
# How much of the scene (objects, goals) is drawn per episode. ``wide``: each task's own sampling (Fetch's
# object and target within +-15 cm, r1lite's cubes and pads over their boxes). ``narrow``: the paper's
# Robomimic setting, where only the arm start is perturbed OOD: every goal at one pose, every object
# within +-3 cm of one pose (r1lite's cube yaw within +-10 degrees), as Robomimic's Lift randomises its
# cube. ``fixed``: one scene for every episode. The draws come from the env's seeded RNG, so a seed gives
# the same scene in every row of a bench run.
SCENES = ("wide", "narrow", "fixed")
NARROW_OBJECT_HALF_RANGE_M = 0.03
NARROW_YAW_HALF_RANGE_RAD = float(np.deg2rad(10.0))


def validate_scene(scene: str) -> str:
    if scene not in SCENES:
        raise ValueError(f"unknown scene {scene!r}; choose one of {SCENES}")
    return scene


# -------------------------------------------------------------------------------------- MetaWorld
# MetaWorld v3 (``lerobot_fbwm.sim.envs.metaworld``): frame_skip 5 x 2.5 ms = 80 Hz, LeRobot's metaworld fps.
METAWORLD_CONTROL_HZ = 80
METAWORLD_MAX_EPISODE_STEPS = 500  # MetaWorld's max_path_length, LeRobot's episode length
METAWORLD_GYM_ID = "lerobot_fbwm/MetaWorld-v3"
METAWORLD_CAMERAS: tuple[str, ...] = ("corner2",)  # LeRobot's metaworld camera
METAWORLD_SCENES = ("mt1", "fixed")
METAWORLD_NUM_VARIATIONS = 50  # task variations per task of MetaWorld's MT1 benchmark (its _N_GOALS)
# The MetaWorld release the env is built and tested on, installed without its mujoco pin beside the mujoco
# minor release every committed report records (pyproject.toml's [metaworld] extra says why).
METAWORLD_VERSION = "3.1.2"
METAWORLD_MUJOCO = "3.11"
METAWORLD_EXTRA_HINT = (
    "the metaworld_ood env needs MetaWorld: install this package's [metaworld] extra, "
    f"`pip install 'lerobot_policy_fbwm[metaworld]'`, then `pip install --no-deps metaworld=={METAWORLD_VERSION}` "
    f"(it pins mujoco==3.3.0; this project runs mujoco {METAWORLD_MUJOCO}, see pyproject.toml), "
    "or run `bash .ci/setup` in a checkout"
)
METAWORLD_ACTION_NAMES: tuple[str, ...] = ("dx", "dy", "dz", "gripper")
# LeRobot's metaworld ``agent_pos``: the first 4 of MetaWorld's 39 state dims.
METAWORLD_AGENT_POS_NAMES: tuple[str, ...] = ("hand_x", "hand_y", "hand_z", "gripper_opening")
_OBJECT_NAMES = tuple(f"object{i}_{k}" for i in range(2) for k in ("x", "y", "z", "q0", "q1", "q2", "q3"))
# The other 35 dims of MetaWorld's state, in its order: up to two objects (position, quaternion; zero
# padded), the previous frame's hand, gripper and objects (MetaWorld's frame stack), the goal.
METAWORLD_ENVIRONMENT_STATE_NAMES: tuple[str, ...] = (
    *_OBJECT_NAMES,
    *(f"prev_{name}" for name in (*METAWORLD_AGENT_POS_NAMES, *_OBJECT_NAMES)),
    "goal_x",
    "goal_y",
    "goal_z",
)


@dataclass(frozen=True)
class MetaWorldTask:
    name: str  # MetaWorld's, e.g. pick-place-v3
    gym_id: str
    max_episode_steps: int
    description: str


@functools.cache
def metaworld_task_descriptions() -> dict[str, str]:
    """The 50 MetaWorld v3 task names and their descriptions, from LeRobot's own metaworld env config
    (``lerobot/envs/metaworld_config.json``; readable without MetaWorld installed)."""
    text = resources.files("lerobot.envs").joinpath("metaworld_config.json").read_text()
    return dict(json.loads(text)["TASK_DESCRIPTIONS"])


def metaworld_task_name(task: str) -> str:
    """MetaWorld's v3 name (``pick-place-v3``) for LeRobot's name (``metaworld-pick-place-v3``) or a bare one."""
    valid = metaworld_task_descriptions()
    name = task.removeprefix("metaworld-")
    if name not in valid:
        raise ValueError(
            f"unknown MetaWorld task {task!r}; choose one of the {len(valid)} v3 tasks "
            f"(bare or with LeRobot's 'metaworld-' prefix): {sorted(valid)}"
        )
    return name


def metaworld_task(task: str) -> MetaWorldTask:
    name = metaworld_task_name(task)
    return MetaWorldTask(
        name, METAWORLD_GYM_ID, METAWORLD_MAX_EPISODE_STEPS, metaworld_task_descriptions()[name]
    )


def validate_metaworld_scene(scene: str, scene_index: int) -> None:
    if scene not in METAWORLD_SCENES:
        raise ValueError(f"unknown MetaWorld scene {scene!r}; choose one of {METAWORLD_SCENES}")
    if not 0 <= int(scene_index) < METAWORLD_NUM_VARIATIONS:
        raise ValueError(
            f"scene_index must be in [0, {METAWORLD_NUM_VARIATIONS}) (one of MT1's task variations), "
            f"got {scene_index}"
        )
    if scene == "mt1" and scene_index != 0:
        raise ValueError(
            f"scene_index={scene_index} picks the variation of scene=fixed; scene=mt1 draws a new one "
            "every episode (leave scene_index at 0)"
        )


def require_metaworld() -> None:
    """Raise an ImportError naming the extra when MetaWorld is not installed."""
    if importlib.util.find_spec("metaworld") is None:
        raise ImportError(METAWORLD_EXTRA_HINT)


# ------------------------------------------------------------------------------ shared checks
def validate_env_arguments(
    obs_type: str, render_mode: str | None, image_height: int, image_width: int
) -> None:
    """Constructor checks every env shares: observation type, render mode, camera size."""
    if obs_type not in OBS_TYPES:
        raise ValueError(f"unknown obs_type {obs_type!r}; choose one of {OBS_TYPES}")
    if render_mode not in (None, "rgb_array"):
        raise ValueError(f"render_mode must be 'rgb_array' or None, got {render_mode!r}")
    validate_image_size(image_height, image_width)


def observation_space(
    obs_type: str,
    agent_pos_size: int,
    environment_state_size: int,
    cameras: tuple[str, ...],
    image_size: tuple[int, int],
) -> gym.spaces.Dict:
    """Every env's observation space: ``agent_pos``, then ``environment_state`` (obs_type ``state``) or
    ``pixels = {camera: HxWx3 uint8}``."""
    spaces: dict[str, gym.spaces.Space] = {
        "agent_pos": gym.spaces.Box(-np.inf, np.inf, (agent_pos_size,), np.float32)
    }
    if obs_type == "state":
        spaces["environment_state"] = gym.spaces.Box(-np.inf, np.inf, (environment_state_size,), np.float32)
    else:
        image = gym.spaces.Box(0, 255, (*image_size, 3), np.uint8)
        spaces["pixels"] = gym.spaces.Dict({cam: image for cam in cameras})
    return gym.spaces.Dict(spaces)


# ---------------------------------------------------------------------------------- registration
def register_gym_envs() -> None:
    """Register every env with gymnasium by string entry point (mujoco loads on first gym.make)."""
    entry_points = (
        (R1LITE_TASKS, "lerobot_fbwm.sim.envs.r1lite:R1LiteEnv"),
        (FETCH_TASKS, "lerobot_fbwm.sim.envs.fetch:FetchOODEnv"),
    )
    for tasks, entry_point in entry_points:
        for name, task in tasks.items():
            if task.gym_id not in gym.registry:
                gym.register(
                    task.gym_id,
                    entry_point=entry_point,
                    max_episode_steps=task.max_episode_steps,
                    kwargs={"task": name},
                )
    if METAWORLD_GYM_ID not in gym.registry:  # one id for every task: ``task`` is a constructor argument
        gym.register(
            METAWORLD_GYM_ID,
            entry_point="lerobot_fbwm.sim.envs.metaworld_ood:MetaWorldOODEnv",
            max_episode_steps=METAWORLD_MAX_EPISODE_STEPS,
        )
