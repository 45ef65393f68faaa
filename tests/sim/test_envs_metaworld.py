"""The metaworld_ood env: any MetaWorld v3 task, its scenes, the persisting OOD offset, the exact state
copy, MetaWorld's experts, the collector on it, and the installed versions the project names."""

from __future__ import annotations

import os
import pickle
import random
import re
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from metaworld.env_dict import ALL_V3_ENVIRONMENTS  # .ci/setup installs MetaWorld (the [metaworld] extra)

from lerobot_fbwm.bench.studies.oracle import copy_sim_state, flatten_observation, verify_state_copy
from lerobot_fbwm.policy.value import SUCCESS_KEY
from lerobot_fbwm.scripts import collect as collect_script
from lerobot_fbwm.sim.envs import MetaWorldOODEnvConfig
from lerobot_fbwm.sim.envs import spec as env_spec
from lerobot_fbwm.sim.envs.experts import make_expert, rollout_expert
from lerobot_fbwm.sim.envs.metaworld_ood import MT1_SEED, MetaWorldOODEnv, mt1_tasks
from lerobot_fbwm.sim.envs.spec import (
    METAWORLD_AGENT_POS_NAMES,
    METAWORLD_ENVIRONMENT_STATE_NAMES,
    METAWORLD_MUJOCO,
    METAWORLD_VERSION,
    metaworld_task_descriptions,
)
from tests.fbwm_helpers import run_cli

ROOT = Path(__file__).resolve().parents[2]
GOAL = slice(-3, None)  # the goal inside environment_state
OBJECTS = slice(0, 14)  # up to two objects' positions and quaternions
# The tasks of the expert-success test: a grasp and carry, a push, an articulated object.
EXPERT_TASKS = ("pick-place-v3", "push-v3", "drawer-open-v3")


def test_installed_versions_are_the_ones_named() -> None:
    """metaworld is installed without its mujoco==3.3.0 pin, beside the mujoco every report records."""
    assert metadata.version("metaworld") == METAWORLD_VERSION
    assert metadata.version("mujoco").startswith(f"{METAWORLD_MUJOCO}.")
    assert f'--no-deps "metaworld=={METAWORLD_VERSION}"' in (ROOT / ".ci" / "setup").read_text()
    assert f"metaworld=={METAWORLD_VERSION}" in (ROOT / "README.md").read_text()
    assert f"metaworld=={METAWORLD_VERSION}" in (ROOT / "pyproject.toml").read_text()


def test_lerobot_names_the_same_50_tasks_as_metaworld() -> None:
    assert sorted(metaworld_task_descriptions()) == sorted(ALL_V3_ENVIRONMENTS)
    assert len(ALL_V3_ENVIRONMENTS) == 50


def _tasks_chosen_now(count: int) -> list[str]:
    """``count`` of the 50 tasks, drawn afresh each run (FBWM_METAWORLD_TASK_SEED repeats a draw)."""
    seed = int(os.environ.get("FBWM_METAWORLD_TASK_SEED", random.SystemRandom().randrange(2**31)))
    print(f"FBWM_METAWORLD_TASK_SEED={seed}")
    return random.Random(seed).sample(sorted(ALL_V3_ENVIRONMENTS), count)


def test_any_v3_task_builds_resets_steps_and_renders() -> None:
    tasks = _tasks_chosen_now(5)
    for index, task in enumerate(tasks):
        name = f"metaworld-{task}" if index % 2 else task  # LeRobot's names and bare ones
        cfg = MetaWorldOODEnvConfig(
            task=name, obs_type="pixels_agent_pos", image_size=64, joint_noise_std=0.1
        )
        assert cfg.gym_kwargs["task"] == task
        assert tuple(cfg.features["pixels/corner2"].shape) == (64, 64, 3)
        env = cfg.make_env()
        try:
            observation, info = env.reset(seed=3)
            assert observation["agent_pos"].shape == (4,), task
            frame = observation["pixels"]["corner2"]
            assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8, task
            assert frame.std() > 10, task  # a scene, not a blank buffer
            assert info["joint_offset"].shape == (7,) and not info["is_success"]
            for _ in range(3):
                observation, reward, terminated, truncated, info = env.step(env.action_space.sample())
                assert np.isfinite(reward) and isinstance(info["is_success"], bool), task
            rendered = env.render()
            assert rendered.shape == (64, 64, 3), task
            np.testing.assert_array_equal(rendered, observation["pixels"]["corner2"])
            base = env.unwrapped
            assert base.environment_state().shape == (len(METAWORLD_ENVIRONMENT_STATE_NAMES),) == (35,)
            # the goal in the observation is MetaWorld's target
            np.testing.assert_allclose(base.environment_state()[GOAL], base.sawyer._target_pos, atol=1e-6)
        finally:
            env.close()


def test_state_observation_is_lerobots_agent_pos_and_the_rest_of_the_39_dims() -> None:
    cfg = MetaWorldOODEnvConfig(task="push-v3")
    assert cfg.fps == 80 and cfg.max_episode_steps == 500
    assert cfg.vector_names()["agent_pos"] == list(METAWORLD_AGENT_POS_NAMES)
    assert cfg.features_map == {
        "action": "action",
        "agent_pos": "observation.state",
        "environment_state": "observation.environment_state",
    }
    env = cfg.make_env()
    try:
        observation, _ = env.reset(seed=0)
        raw = env.unwrapped.privileged_state()
        assert raw.shape == (39,)
        np.testing.assert_allclose(observation["agent_pos"], raw[:4], rtol=1e-6)
        np.testing.assert_allclose(observation["environment_state"], raw[4:], rtol=1e-6)
    finally:
        env.close()


def test_bad_names_and_settings_get_clear_errors() -> None:
    with pytest.raises(ValueError, match="unknown MetaWorld task 'pick-place-v2'") as info:
        MetaWorldOODEnvConfig(task="pick-place-v2")
    assert all(name in str(info.value) for name in ALL_V3_ENVIRONMENTS)  # every valid name is listed
    with pytest.raises(ValueError, match="unknown MetaWorld task 'metaworld-nope'"):
        MetaWorldOODEnv(task="metaworld-nope")
    with pytest.raises(ValueError, match="unknown MetaWorld scene 'wide'"):
        MetaWorldOODEnvConfig(scene="wide")
    with pytest.raises(ValueError, match=r"scene_index must be in \[0, 50\)"):
        MetaWorldOODEnvConfig(scene="fixed", scene_index=50)
    with pytest.raises(ValueError, match="scene=mt1 draws a new one"):
        MetaWorldOODEnvConfig(scene="mt1", scene_index=3)
    with pytest.raises(ValueError, match="fixed 80 Hz"):
        MetaWorldOODEnvConfig(fps=30)


def test_without_metaworld_the_error_names_the_extra(monkeypatch) -> None:
    real = env_spec.importlib.util.find_spec
    monkeypatch.setattr(
        env_spec.importlib.util, "find_spec", lambda name, *a: None if name == "metaworld" else real(name, *a)
    )
    with pytest.raises(ImportError, match=re.escape("lerobot_policy_fbwm[metaworld]")):
        MetaWorldOODEnvConfig()


def _goals(env: MetaWorldOODEnv, seeds: list[int]) -> np.ndarray:
    return np.stack([env.reset(seed=s)[0]["environment_state"][GOAL] for s in seeds])


def test_fixed_is_one_mt1_variation_every_episode_and_mt1_is_metaworlds_sampling() -> None:
    seeds = [0, 1, 2, 3]
    fixed = MetaWorldOODEnv(task="reach-v3", scene="fixed", scene_index=7)
    goals = _goals(fixed, seeds)
    assert np.ptp(goals, axis=0).max() == 0.0  # the same goal in every episode
    variation = pickle.loads(mt1_tasks("reach-v3")[7].data)["rand_vec"]  # MetaWorld's own task record
    np.testing.assert_allclose(goals[0], variation[-3:], atol=1e-6)
    other = MetaWorldOODEnv(task="reach-v3", scene="fixed", scene_index=8)
    assert np.abs(_goals(other, [0])[0] - goals[0]).max() > 1e-3
    mt1 = MetaWorldOODEnv(task="reach-v3", scene="mt1")
    sampled = _goals(mt1, seeds)
    assert len({tuple(g) for g in sampled}) == len(seeds)  # a new goal per episode...
    np.testing.assert_array_equal(sampled, _goals(mt1, seeds))  # ...seeded
    # ...and MetaWorld's own seeded draw, as LeRobot's metaworld env sets it up
    reference = ALL_V3_ENVIRONMENTS["reach-v3"]()
    reference.set_task(mt1_tasks("reach-v3")[0])
    reference._freeze_rand_vec, reference.seeded_rand_vec = False, True
    for seed, goal in zip(seeds, sampled, strict=True):
        reference.seed(seed)
        reference.reset()
        np.testing.assert_allclose(goal, reference._target_pos, atol=1e-6)
    space = reference.goal_space
    assert np.all(sampled >= space.low - 1e-6) and np.all(sampled <= space.high + 1e-6)
    assert MT1_SEED == 42  # LeRobot's
    for env in (fixed, other, mt1, reference):
        env.close()


def test_the_joint_offset_persists() -> None:
    clean = MetaWorldOODEnv(task="pick-place-v3")
    noisy = MetaWorldOODEnv(task="pick-place-v3", joint_noise_std=0.1)
    initial = []
    try:
        for seed in range(6):
            obs_clean, _ = clean.reset(seed=seed)
            obs_noisy, info = noisy.reset(seed=seed)
            # the same scene (objects, goal) with and without noise
            for part in (OBJECTS, GOAL):
                np.testing.assert_allclose(
                    obs_noisy["environment_state"][part], obs_clean["environment_state"][part], atol=1e-6
                )
            gap = np.linalg.norm(obs_noisy["agent_pos"][:3] - obs_clean["agent_pos"][:3])
            for _ in range(10):
                obs_clean, *_ = clean.step(np.zeros(4))
                obs_noisy, *_ = noisy.step(np.zeros(4))
            later = np.linalg.norm(obs_noisy["agent_pos"][:3] - obs_clean["agent_pos"][:3])
            assert later > 0.5 * gap, (seed, gap, later)
            assert np.abs(info["joint_offset"]).max() > 1e-3
            initial.append(gap)
    finally:
        clean.close()
        noisy.close()
    assert np.mean(initial) > 0.03  # sigma = 0.1 rad moves the hand by several cm


@pytest.mark.parametrize("task", EXPERT_TASKS)
def test_the_state_copy_is_exact_over_100_steps(task: str) -> None:
    for scene, sigma in (("mt1", 0.1), ("fixed", 0.0)):
        cfg = MetaWorldOODEnvConfig(task=task, scene=scene, joint_noise_std=sigma)
        assert verify_state_copy(cfg.make_env, seed=11, num_chunks=13, chunk=8) == 0.0  # 104 steps
    # Into an env that has only been reset (the oracle's shadow), from one 20 steps into its episode.
    cfg = MetaWorldOODEnvConfig(task=task, joint_noise_std=0.1)
    live, fresh = cfg.make_env(), cfg.make_env()
    try:
        live.reset(seed=1)
        fresh.reset(seed=2)
        actions = np.random.default_rng(0).uniform(-1, 1, (120, 4)).astype(np.float32)
        for action in actions[:20]:
            live.step(action)
        copy_sim_state(live, fresh)
        for action in actions[20:]:
            expected, got = live.unwrapped.step(action)[0], fresh.unwrapped.step(action)[0]
            np.testing.assert_array_equal(flatten_observation(got), flatten_observation(expected))
    finally:
        live.close()
        fresh.close()


@pytest.mark.slow
@pytest.mark.parametrize("style", ["scripted", "varied"])
@pytest.mark.parametrize("task", EXPERT_TASKS)
def test_expert_success_on_20_episodes(task: str, style: str) -> None:
    env = MetaWorldOODEnvConfig(task=task, joint_noise_std=0.1).make_env()
    expert = make_expert(env, style)
    successes = 0
    try:
        for seed in range(1000, 1020):
            expert.seed(seed)
            success, steps = rollout_expert(env, expert, seed)
            successes += success
            assert not success or steps < 300
    finally:
        env.close()
    assert successes >= 18, f"{task} {style}: {successes}/20"


def test_collect_cli_writes_metaworld_demos_with_success_labels(tmp_path) -> None:
    root = tmp_path / "demos"
    argv = [
        "lerobot-fbwm-collect",
        "--env.type=metaworld_ood",
        "--env.task=metaworld-reach-v3",
        "--num_episodes=2",
        "--demo_style=varied",
        "--dataset.repo_id=local/mw_reach",
        f"--dataset.root={root}",
        "--dataset.video=false",
        "--post_success_steps=4",
    ]
    run_cli(collect_script.main, argv)
    dataset = LeRobotDataset("local/mw_reach", root=root)
    assert dataset.num_episodes == 2 and dataset.fps == 80
    features = dataset.meta.features
    assert features["observation.state"]["names"] == list(METAWORLD_AGENT_POS_NAMES)
    assert tuple(features["observation.environment_state"]["shape"]) == (35,)
    assert tuple(features["action"]["shape"]) == (4,)
    assert dataset.meta.robot_type == "metaworld_ood"
    for episode in range(2):
        start, end = (dataset.meta.episodes[episode][k] for k in ("dataset_from_index", "dataset_to_index"))
        flags = np.array([bool(dataset.hf_dataset[i][SUCCESS_KEY]) for i in range(start, end)])
        assert flags[-1] and not flags[0] and (flags.sum() == 5)  # the success step and the 4-step tail
    actions = np.stack(dataset.hf_dataset["action"])
    assert np.abs(actions).max() <= 1.0
    assert dataset[0]["task"] == metaworld_task_descriptions()["reach-v3"]
