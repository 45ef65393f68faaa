"""Where a test episode stopped: the task phase it reached, read from its observed object states.

A diagnostic for the analysis of a missed success target: a perturbed start that spoils the grasp
calls for a different fix than one that drops the object on the way. Each classifier takes one
episode's ``observation.environment_state`` in physical units, (T, S) up to its last observation, and
whether it succeeded. The states are replayed from the episode's seed and executed actions in the same
env (:func:`replayed_environment_states`; the simulators are deterministic), which reports them through
``environment_state()``: on image tasks the policy never observes them, and on every task the vector
env's observation after an episode's final action is already the next scene's reset.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from lerobot_fbwm.sim.envs.r1lite import CUBE_HALF, PLACE_TOLERANCE
from lerobot_fbwm.sim.envs.spec import FETCH_ENVIRONMENT_STATE_NAMES, r1lite_environment_state_names

SUCCESS = "success"
LIFT_HEIGHT = 0.02  # m above the resting height that counts as lifted
MOVE_DISTANCE = 0.02  # m an object must move to count as touched
FETCH_GOAL_TOLERANCE = 0.05  # m, gymnasium-robotics' distance_threshold
FETCH_GOAL_IN_AIR = 0.05  # m above the object's resting height

PhaseClassifier = Callable[[np.ndarray, bool], str]


def r1lite_phase(num_objects: int) -> PhaseClassifier:
    """Placements completed, then the next cube's phase: never lifted, lifted but never over its pad,
    over its pad but not placed, or resting on its pad but not released."""
    names = r1lite_environment_state_names(num_objects)
    stage_column = names.index("stage") if "stage" in names else None

    def classify(states: np.ndarray, success: bool) -> str:
        if success:
            return SUCCESS
        placed = int(round(float(states[-1, stage_column]))) if stage_column is not None else 0
        k = min(placed, num_objects - 1)
        cube = states[:, [names.index(f"cube{k}_{a}") for a in "xyz"]]
        pad = states[:, [names.index(f"pad{k}_{a}") for a in "xy"]]
        distance = np.linalg.norm(cube[:, :2] - pad, axis=-1)
        lifted = cube[:, 2] > CUBE_HALF + LIFT_HEIGHT
        prefix = f"{placed} placed, then cube {k + 1} " if num_objects > 1 else ""
        if not lifted.any():
            return prefix + "never lifted"
        if not (lifted & (distance < PLACE_TOLERANCE)).any():
            return prefix + "lifted, never over its pad"
        if distance[-1] < PLACE_TOLERANCE and cube[-1, 2] < CUBE_HALF + 0.01:
            return prefix + "on its pad, not released"
        return prefix + "over its pad, not placed"

    return classify


def fetch_phase(states: np.ndarray, success: bool) -> str:
    """Never moved the block; left it on the table under a goal in the air; moved it but missed."""
    if success:
        return SUCCESS
    names = list(FETCH_ENVIRONMENT_STATE_NAMES)
    block = states[:, [names.index(f"object_{a}") for a in "xyz"]]
    goal = states[-1, [names.index(f"goal_{a}") for a in "xyz"]]
    if np.linalg.norm(block - block[0], axis=-1).max() < MOVE_DISTANCE:
        return "block never moved"
    lifted = (block[:, 2] > block[0, 2] + LIFT_HEIGHT).any()
    if goal[2] > block[0, 2] + FETCH_GOAL_IN_AIR and not lifted:
        return "goal in the air, block never lifted"
    return "block moved, goal missed"


def replayed_environment_states(env: Any, seed: int, actions: np.ndarray) -> np.ndarray:
    """The privileged state of an episode, (T + 1, S), replayed from its ``seed`` and its T executed
    ``actions`` (env units) in ``env``, one env of the episode's own config (``make_env()``), reused
    across episodes: ``reset(seed)`` restores the whole simulation. The very same config, cameras
    included: rendering runs ``mj_forward``, which changes the solver's warm start, so a camera-less
    twin drifts by millimetres."""
    env.reset(seed=seed)
    states = [env.unwrapped.environment_state()]
    for action in np.asarray(actions):
        env.step(action)
        states.append(env.unwrapped.environment_state())
    return np.stack(states)


def phase_classifier(env_type: str, task: str) -> PhaseClassifier | None:
    """The classifier of a bench task's env (state or image observations alike), or None."""
    if env_type == "r1lite_sim":
        return r1lite_phase(2 if task == "two_stage" else 1)
    if env_type == "fetch_ood" and "PickAndPlace" in task:
        return fetch_phase
    return None
