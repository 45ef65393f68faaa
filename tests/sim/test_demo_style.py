"""The varied demo style: seeded, reproducible, varied, and still a proficient expert."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

import lerobot_fbwm.sim.envs  # noqa: F401  (registers the gym ids)
from lerobot_fbwm.sim.collection import collect
from lerobot_fbwm.sim.envs.configs import FetchOODEnvConfig
from lerobot_fbwm.sim.envs.experts import (
    FetchPickVariation,
    R1LiteVariation,
    make_expert,
    rollout_expert,
)

PICK_TASKS = {
    "fetch": ("lerobot_fbwm/FetchPickAndPlace-v4", {}),
    "r1lite": ("lerobot_fbwm/R1LitePickPlace-v0", {"action_mode": "absolute"}),
}


def _episode(gym_id: str, kwargs: dict, style: str, seed: int, sigma: float = 0.0):
    env = gym.make(gym_id, joint_noise_std=sigma, **kwargs)
    expert = make_expert(env, style)
    actions: list[np.ndarray] = []
    expert.seed(seed)
    success, steps = rollout_expert(env, expert, seed, on_step=lambda _, a: actions.append(a.copy()))
    env.close()
    return success, steps, np.stack(actions), expert.variation


@pytest.mark.parametrize("task", sorted(PICK_TASKS))
def test_varied_style_is_seeded_and_reproducible(task: str) -> None:
    gym_id, kwargs = PICK_TASKS[task]
    first = _episode(gym_id, kwargs, "varied", seed=3)
    again = _episode(gym_id, kwargs, "varied", seed=3)
    other = _episode(gym_id, kwargs, "varied", seed=4)
    np.testing.assert_array_equal(first[2], again[2])
    assert first[3] == again[3]
    assert first[3] != other[3]  # another seed, another demonstrator
    # The same scene (seed 3) demonstrated in the two styles: different actions.
    scripted = _episode(gym_id, kwargs, "scripted", seed=3)
    assert scripted[3] == type(scripted[3])()  # the scripted style is the defaults
    assert scripted[2].shape != first[2].shape or not np.allclose(scripted[2], first[2])


@pytest.mark.parametrize("sigma", [0.0, 0.1])
@pytest.mark.parametrize("task", sorted(PICK_TASKS))
def test_varied_experts_still_succeed(task: str, sigma: float) -> None:
    gym_id, kwargs = PICK_TASKS[task]
    env = gym.make(gym_id, joint_noise_std=sigma, **kwargs)
    expert = make_expert(env, "varied")
    outcomes = []
    for seed in range(40):
        expert.seed(seed)
        outcomes.append(rollout_expert(env, expert, seed)[0])
    env.close()
    # >= 95 % on 200 episodes (measured: Fetch 99.5 % ID / 98 % at 0.1, r1lite 100 % / 99 %); 40 here.
    assert np.mean(outcomes) >= 0.925, np.mean(outcomes)


def test_scripted_style_ignores_the_seed() -> None:
    gym_id, kwargs = PICK_TASKS["fetch"]
    a = _episode(gym_id, kwargs, "scripted", seed=5)
    env = gym.make(gym_id)
    expert = make_expert(env)  # the default style, never seeded
    actions: list[np.ndarray] = []
    rollout_expert(env, expert, 5, on_step=lambda _, x: actions.append(x.copy()))
    env.close()
    np.testing.assert_array_equal(a[2], np.stack(actions))


def test_variations_draw_within_their_ranges() -> None:
    rng = np.random.default_rng(0)
    fetch = [FetchPickVariation.draw(rng) for _ in range(200)]
    assert all(np.abs(v.grasp_offset[:2]).max() <= 0.008 for v in fetch)
    assert 0.05 < np.mean([v.reapproach for v in fetch]) < 0.3
    assert any(v.lift_height for v in fetch) and not all(v.lift_height for v in fetch)
    r1 = [R1LiteVariation.draw(rng) for _ in range(200)]
    assert min(v.step_m for v in r1) >= 0.025 and max(v.step_m for v in r1) <= 0.05
    assert {v.close_steps for v in r1} <= set(range(3, 7))
    assert dataclasses.replace(R1LiteVariation()) == R1LiteVariation()


def test_unknown_style_and_push_refuse() -> None:
    env = gym.make("lerobot_fbwm/FetchPickAndPlace-v4")
    with pytest.raises(ValueError, match="unknown demo style 'human'"):
        make_expert(env, "human")
    env.close()
    push = gym.make("lerobot_fbwm/FetchPush-v4")
    with pytest.raises(ValueError, match="only the scripted demo style"):
        make_expert(push, "varied")
    push.close()


def test_collect_measures_the_variety(tmp_path) -> None:
    env = FetchOODEnvConfig(task="FetchPickAndPlace-v4")
    spreads = {}
    for style in ("scripted", "varied"):
        summary = collect(env, 8, f"local/{style}", tmp_path / style, demo_style=style, use_videos=False)
        variety = summary.variety()
        assert variety["episodes"] == 8 == summary.episodes_kept
        assert sum(p["mean"] for p in variety["phase_steps"].values()) == pytest.approx(
            variety["steps"]["mean"]
        )
        spreads[style] = variety
    assert set(spreads["varied"]["phase_steps"]) >= {"hover", "descend", "close", "carry"}
    # The varied demos spread their length and path several times more than the scripted ones.
    assert spreads["varied"]["steps"]["std"] > 1.5 * spreads["scripted"]["steps"]["std"]
    assert spreads["varied"]["path_length_m"]["std"] > 1.5 * spreads["scripted"]["path_length_m"]["std"]
