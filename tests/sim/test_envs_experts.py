"""Scripted experts solve every task in-distribution and from sigma = 0.1 perturbed starts."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import lerobot_fbwm.sim.envs  # noqa: F401  (registers the gym ids)
from lerobot_fbwm.sim.envs.experts import R1LiteExpert, make_expert, rollout_expert
from lerobot_fbwm.sim.envs.spec import FETCH_TASKS, R1LITE_TASKS

GYM_IDS = [t.gym_id for t in R1LITE_TASKS.values()] + [t.gym_id for t in FETCH_TASKS.values()]
SEEDS = (11, 12, 13)


@pytest.mark.parametrize("sigma", [0.0, 0.1])
@pytest.mark.parametrize("gym_id", GYM_IDS)
def test_expert_succeeds(gym_id: str, sigma: float) -> None:
    env = gym.make(gym_id, joint_noise_std=sigma)
    expert = make_expert(env)
    results = [rollout_expert(env, expert, seed) for seed in SEEDS]
    env.close()
    assert all(success for success, _ in results), results
    # success ends the episode (terminated) well before the cap
    assert max(steps for _, steps in results) < env.spec.max_episode_steps


def test_r1lite_expert_in_both_action_modes_and_absolute_targets() -> None:
    absolute = gym.make("lerobot_fbwm/R1LitePickPlace-v0", action_mode="absolute", joint_noise_std=0.1)
    delta = gym.make("lerobot_fbwm/R1LitePickPlace-v0", action_mode="delta", joint_noise_std=0.1)
    abs_expert, delta_expert = R1LiteExpert(absolute), R1LiteExpert(delta)
    absolute.reset(seed=5)
    delta.reset(seed=5)
    for _ in range(10):
        abs_action = abs_expert.act()
        delta_action = delta_expert.act()
        measured = delta.unwrapped.joint_positions()
        # the same absolute targets, expressed relative to the measured joints in delta mode
        np.testing.assert_allclose(delta_action[:6] + measured, abs_action[:6], atol=1e-5)
        assert delta_action[6] == abs_action[6]
        absolute.step(abs_action)
        delta.step(delta_action)
    targets = delta_expert.absolute_targets()
    assert targets.shape == (7,) and 0.0 <= targets[6] <= 100.0
    absolute.close()
    delta.close()


def test_make_expert_refuses_an_env_without_one() -> None:
    with pytest.raises(TypeError, match="no scripted expert"):
        make_expert(gym.make("CartPole-v1"))


def test_rollout_ends_at_the_task_cap_without_a_time_limit_wrapper() -> None:
    from lerobot_fbwm.sim.envs.fetch import FetchOODEnv

    env = FetchOODEnv(task="push")  # built directly: no gymnasium TimeLimit
    expert = make_expert(env)
    frames = []
    success, steps = rollout_expert(
        env, expert, seed=0, on_step=lambda obs, action: frames.append(action), max_steps=3
    )
    assert (success, steps, len(frames)) == (False, 3, 3)
    success, steps = rollout_expert(env, expert, seed=0)
    assert success and steps < env.task_max_episode_steps == 50
    env.close()
