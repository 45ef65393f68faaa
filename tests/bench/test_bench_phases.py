"""Task phases of test episodes, from their replayed object states (sim/envs/phases.py)."""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_fbwm.sim.envs.phases import SUCCESS, fetch_phase, phase_classifier, r1lite_phase
from lerobot_fbwm.sim.envs.r1lite import CUBE_HALF
from lerobot_fbwm.sim.envs.spec import FETCH_ENVIRONMENT_STATE_NAMES, r1lite_environment_state_names


def _r1lite(cube_path: list[tuple[float, float, float]], pad=(0.3, 0.1), num_objects=1, stage=0.0):
    names = r1lite_environment_state_names(num_objects)
    states = np.zeros((len(cube_path), len(names)))
    k = int(stage)
    for t, xyz in enumerate(cube_path):
        for a, v in zip("xyz", xyz, strict=True):
            states[t, names.index(f"cube{k}_{a}")] = v
        states[t, names.index(f"pad{k}_x")], states[t, names.index(f"pad{k}_y")] = pad
    if num_objects > 1:
        states[:, names.index("stage")] = stage
    return states


REST, UP = CUBE_HALF, CUBE_HALF + 0.05


def test_r1lite_pick_place_phases():
    classify = r1lite_phase(1)
    assert classify(_r1lite([(0.2, -0.1, REST)] * 3), True) == SUCCESS
    assert classify(_r1lite([(0.2, -0.1, REST)] * 3), False) == "never lifted"
    assert classify(_r1lite([(0.2, -0.1, REST), (0.25, 0.0, UP)]), False) == "lifted, never over its pad"
    over_then_dropped = [(0.2, -0.1, REST), (0.3, 0.1, UP), (0.3, 0.2, REST)]
    assert classify(_r1lite(over_then_dropped), False) == "over its pad, not placed"
    on_pad = [(0.2, -0.1, REST), (0.3, 0.1, UP), (0.31, 0.1, REST)]
    assert classify(_r1lite(on_pad), False) == "on its pad, not released"


def test_r1lite_two_stage_phase_names_the_cube_after_the_placements():
    classify = r1lite_phase(2)
    first_placed = _r1lite([(0.2, -0.1, REST), (0.25, 0.0, UP)], pad=(0.3, 0.2), num_objects=2, stage=1.0)
    assert classify(first_placed, False) == "1 placed, then cube 2 lifted, never over its pad"
    assert (
        classify(_r1lite([(0.2, -0.1, REST)] * 2, num_objects=2), False)
        == "0 placed, then cube 1 never lifted"
    )


def _fetch(block_path: list[tuple[float, float, float]], goal: tuple[float, float, float]) -> np.ndarray:
    names = list(FETCH_ENVIRONMENT_STATE_NAMES)
    states = np.zeros((len(block_path), len(names)))
    for t, xyz in enumerate(block_path):
        for a, v in zip("xyz", xyz, strict=True):
            states[t, names.index(f"object_{a}")] = v
            states[t, names.index(f"goal_{a}")] = goal["xyz".index(a)]
    return states


def test_fetch_phases():
    table = 0.425
    assert fetch_phase(_fetch([(1.3, 0.7, table)] * 3, (1.4, 0.8, table)), False) == "block never moved"
    slid = [(1.3, 0.7, table), (1.35, 0.75, table)]
    assert fetch_phase(_fetch(slid, (1.4, 0.8, table + 0.2)), False) == "goal in the air, block never lifted"
    assert fetch_phase(_fetch(slid, (1.4, 0.8, table)), False) == "block moved, goal missed"
    assert fetch_phase(_fetch(slid, (1.4, 0.8, table)), True) == SUCCESS


def test_classifier_per_bench_task():
    assert phase_classifier("r1lite_sim", "pick_place") is not None
    assert phase_classifier("fetch_ood", "FetchPickAndPlace-v4") is fetch_phase
    assert phase_classifier("fetch_ood", "FetchPush-v4") is None


@pytest.mark.parametrize("num_objects", [1, 2])
def test_r1lite_classifier_reads_the_env_state_columns_it_claims(num_objects):
    # A cube lifted straight over its pad and set down, not released: every column it reads matters.
    path = [(0.3, 0.1, REST), (0.3, 0.1, UP), (0.3, 0.1, REST)]
    phase = r1lite_phase(num_objects)(_r1lite(path, num_objects=num_objects), False)
    assert phase.endswith("on its pad, not released")


@pytest.mark.parametrize("task", ["fetch_pick_place_images", "r1lite_pick_place_images"])
def test_image_episodes_replay_to_their_own_states(task: str) -> None:
    """The phases of an image task come from replaying its seed and executed actions: exactly the
    states the episode went through, although its observations never held them."""
    from lerobot_fbwm.bench.pipeline import make_env_config
    from lerobot_fbwm.sim.envs.phases import replayed_environment_states

    images = make_env_config(task, 0.1, image_size=32)
    env = images.make_env()
    space = env.action_space
    rng = np.random.default_rng(0)
    actions = np.clip(
        np.cumsum(0.2 * rng.standard_normal((12, *space.shape)), axis=0) + space.sample(),
        space.low,
        space.high,
    ).astype(np.float32)
    observation, _ = env.reset(seed=7)
    assert "environment_state" not in observation
    states, arm = [env.unwrapped.environment_state()], [observation["agent_pos"]]
    for action in actions:
        observation, *_ = env.step(action)
        states.append(env.unwrapped.environment_state())
        arm.append(observation["agent_pos"])
    env.close()
    assert np.abs(arm[-1] - arm[0]).max() > 1e-3  # the arm moved
    replay_env = images.make_env()
    other = replayed_environment_states(replay_env, 8, actions[::-1])  # the env is reused across episodes
    replayed = replayed_environment_states(replay_env, 7, actions)
    replay_env.close()
    assert replayed.shape == (13, len(states[0]))
    np.testing.assert_array_equal(replayed, np.stack(states))
    assert np.abs(other - replayed).max() > 0
