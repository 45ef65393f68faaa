"""`lerobot-eval` with LeRobot's default eval settings (async vector envs, several envs per batch) on
every simulated env type and task the package ships."""

from __future__ import annotations

import json

import gymnasium as gym
import pytest
from lerobot.configs.default import EvalConfig

from tests.conftest import SIM_TASKS
from tests.fbwm_helpers import run_cli

pytestmark = pytest.mark.slow
EPISODES = BATCH = 2


def test_lerobot_defaults_use_async_envs():
    assert EvalConfig().use_async_envs is True


@pytest.mark.parametrize(("env_type", "task"), SIM_TASKS)
def test_lerobot_eval_with_default_async_envs(env_type, task, sim_checkpoints, tmp_path, monkeypatch):
    from lerobot.scripts import lerobot_eval

    created = []
    original_init = gym.vector.AsyncVectorEnv.__init__

    def spy_init(self, env_fns, *args, **kwargs):
        created.append(len(env_fns))
        original_init(self, env_fns, *args, **kwargs)

    monkeypatch.setattr(gym.vector.AsyncVectorEnv, "__init__", spy_init)
    argv = [
        "lerobot-eval",
        f"--policy.path={sim_checkpoints[(env_type, task)]['checkpoint']}",
        "--policy.device=cpu",
        f"--env.type={env_type}",
        f"--env.task={task}",
        "--env.joint_noise_std=0.1",
        "--env.episode_length=6",  # short episodes: resets, chunking and bookkeeping, not task success
        f"--eval.n_episodes={EPISODES}",
        f"--eval.batch_size={BATCH}",
        f"--output_dir={tmp_path / 'eval'}",
    ]
    run_cli(lerobot_eval.main, argv)
    assert created == [BATCH]  # LeRobot's default: one AsyncVectorEnv of BATCH worker processes
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == EPISODES
    (group,) = info["per_task"]
    assert group["task_group"] == env_type
    assert len(group["metrics"]["successes"]) == EPISODES
