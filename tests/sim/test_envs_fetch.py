"""OOD Fetch envs: perturbation (persists thanks to the mocap re-sync), errors."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from lerobot_fbwm.sim.envs.fetch import FetchOODEnv

pytestmark = pytest.mark.filterwarnings("ignore:.*infinity:UserWarning")
GOAL = slice(12, 15)  # desired goal inside environment_state
OBJECT = slice(0, 3)


@pytest.mark.parametrize("task", ["pick_and_place", "push"])
def test_same_seed_same_scene_and_perturbation_holds(task: str) -> None:
    clean, noisy = FetchOODEnv(task=task), FetchOODEnv(task=task, joint_noise_std=0.1)
    displacement = []
    for seed in range(8):
        obs_clean, _ = clean.reset(seed=seed)
        obs_noisy, info = noisy.reset(seed=seed)
        state_clean, state_noisy = obs_clean["environment_state"], obs_noisy["environment_state"]
        np.testing.assert_allclose(state_noisy[OBJECT], state_clean[OBJECT], atol=1e-9)
        np.testing.assert_allclose(state_noisy[GOAL], state_clean[GOAL], atol=1e-9)
        gap = np.linalg.norm(obs_noisy["agent_pos"][:3] - obs_clean["agent_pos"][:3])
        for _ in range(5):  # zero actions: the mocap was moved onto the perturbed gripper, so it stays
            obs_noisy, *_ = noisy.step(np.zeros(4))
            obs_clean, *_ = clean.step(np.zeros(4))
        later_gap = np.linalg.norm(obs_noisy["agent_pos"][:3] - obs_clean["agent_pos"][:3])
        assert later_gap > 0.5 * gap
        displacement.append(gap)
        arm_q = noisy.fetch.data.qpos[noisy.fetch._arm_qadr]
        assert np.all(arm_q >= noisy.fetch.arm_lower) and np.all(arm_q <= noisy.fetch.arm_upper)
        assert np.abs(info["joint_offset"]).max() > 1e-3
    assert np.mean(displacement) > 0.03  # sigma = 0.1 rad moves the gripper by several cm
    clean.close()
    noisy.close()


def test_offset_std_matches_sigma() -> None:
    env = FetchOODEnv(joint_noise_std=0.1)
    offsets = np.stack([env.reset(seed=s)[1]["joint_offset"] for s in range(120)])
    env.close()
    unclipped = offsets[:, [2, 4, 6]]  # the three roll joints have no limits
    # relative standard error of the std of 360 normals: 3.7 %; +-15 % is 4 SE
    assert abs(unclipped.std() / 0.1 - 1.0) < 0.15
    assert offsets.std() < 0.1 * 1.15  # clipping only ever shrinks the offsets


def test_bad_arguments_raise_clear_errors() -> None:
    with pytest.raises(ValueError, match="unknown fetch task 'FetchSlide-v4'"):
        FetchOODEnv(task="FetchSlide-v4")
    with pytest.raises(ValueError, match="joint_noise_std"):
        FetchOODEnv(joint_noise_std=-1.0)
    with pytest.raises(ValueError, match="at least 32x32"):
        FetchOODEnv(obs_type="pixels_agent_pos", image_height=24, image_width=24)
    assert FetchOODEnv(task="FetchPush-v4").task_name == FetchOODEnv(task="push").task_name == "push"


def test_async_vector_env_passes_lerobots_attribute_check_and_steps() -> None:
    """lerobot-eval's default vector env: LeRobot probes every sub-env for ``task`` and
    ``task_description``; a missing one kills the AsyncVectorEnv worker and the next step crashes."""
    import gymnasium as gym
    from lerobot.envs.utils import check_env_attributes_and_types

    from lerobot_fbwm.sim.envs.configs import FetchOODEnvConfig

    cfg = FetchOODEnvConfig(task="FetchPush-v4", joint_noise_std=0.1)
    vec = cfg.create_envs(n_envs=2, use_async_envs=True)[cfg.type][0]
    try:
        assert isinstance(vec, gym.vector.AsyncVectorEnv)
        vec.reset(seed=[0, 1])
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env_attributes_and_types(vec)  # it only warns (and sets its own filter)
        assert not [w for w in caught if "task_description' and 'task'" in str(w.message)]
        assert list(vec.get_attr("task")) == ["push", "push"]
        assert list(vec.call("task_description")) == [cfg.task_description] * 2
        obs, reward, terminated, truncated, _ = vec.step(np.zeros((2, 4), dtype=np.float32))
        assert obs["agent_pos"].shape == (2, 10) and reward.shape == terminated.shape == (2,)
    finally:
        vec.close()
