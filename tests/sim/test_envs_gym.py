"""gymnasium's env checker and the LeRobot-eval contract for every registered env."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import lerobot_fbwm.sim.envs  # noqa: F401  (registers the gym ids)
from lerobot_fbwm.sim.envs.spec import FETCH_TASKS, METAWORLD_GYM_ID, R1LITE_TASKS

# gym id -> (agent_pos size, environment_state size, cameras, max steps, render fps)
EXPECTED = {
    R1LITE_TASKS["pick_place"].gym_id: (7, 7, ("head", "wrist"), 80, 10),
    R1LITE_TASKS["two_stage"].gym_id: (7, 15, ("head", "wrist"), 160, 10),
    FETCH_TASKS["pick_and_place"].gym_id: (10, 15, ("front",), 50, 25),
    FETCH_TASKS["push"].gym_id: (10, 15, ("front",), 50, 25),
    METAWORLD_GYM_ID: (4, 35, ("corner2",), 500, 80),  # its default task, pick-place-v3
}


def test_every_registered_env_is_covered() -> None:
    registered = {env_id for env_id in gym.registry if env_id.startswith("lerobot_fbwm/")}
    assert registered == set(EXPECTED)


# gymnasium recommends finite, normalised boxes; measured joint and object states are unbounded
@pytest.mark.filterwarnings("ignore:.*infinity:UserWarning", "ignore:.*symmetric and normalized:UserWarning")
@pytest.mark.parametrize("gym_id", sorted(EXPECTED))
@pytest.mark.parametrize("obs_type", ["state", "pixels_agent_pos"])
def test_gymnasium_env_checker(gym_id: str, obs_type: str) -> None:
    state_size, env_state_size, cameras, max_steps, fps = EXPECTED[gym_id]
    env = gym.make(gym_id, obs_type=obs_type, joint_noise_std=0.1)
    try:
        check_env(env.unwrapped, skip_render_check=False)
        obs, info = env.reset(seed=0)
        assert obs["agent_pos"].shape == (state_size,) and obs["agent_pos"].dtype == np.float32
        if obs_type == "state":
            assert obs["environment_state"].shape == (env_state_size,)
            assert "pixels" not in obs
        else:
            assert {cam: img.shape for cam, img in obs["pixels"].items()} == {
                cam: (96, 96, 3) for cam in cameras
            }
            assert all(img.dtype == np.uint8 for img in obs["pixels"].values())
            assert "environment_state" not in obs
        assert info["is_success"] is False and info["joint_noise_std"] == 0.1
        frame = env.render()
        assert frame.shape == (96, 96, 3) and frame.dtype == np.uint8
        assert env.spec.max_episode_steps == max_steps and env.metadata["render_fps"] == fps
        assert env.unwrapped.task_description
    finally:
        env.close()
