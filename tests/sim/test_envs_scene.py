"""``--env.scene``: wide is the task's own sampling bit for bit, narrow and fixed change only the scene."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lerobot_fbwm.sim.envs.configs import FetchOODEnvConfig, R1LiteSimEnvConfig
from lerobot_fbwm.sim.envs.spec import NARROW_OBJECT_HALF_RANGE_M, NARROW_YAW_HALF_RANGE_RAD

# Resets of seeds 0, 1, 2 (agent_pos then environment_state) written by the envs before scenes existed.
GOLDEN = json.loads((Path(__file__).parents[1] / "data" / "wide_scene_resets.json").read_text())
SEEDS = (0, 1, 2, 3, 4, 5)


def _configs(noise: float = 0.0, scene: str = "wide") -> list:
    return [
        R1LiteSimEnvConfig(task="pick_place", joint_noise_std=noise, scene=scene),
        R1LiteSimEnvConfig(task="two_stage", joint_noise_std=noise, scene=scene),
        FetchOODEnvConfig(joint_noise_std=noise, scene=scene),
    ]


def _resets(cfg, seeds=SEEDS) -> tuple[np.ndarray, np.ndarray]:
    env = cfg.make_env()
    try:
        observations = [env.reset(seed=seed)[0] for seed in seeds]
    finally:
        env.close()
    return (
        np.stack([o["agent_pos"] for o in observations]),
        np.stack([o["environment_state"] for o in observations]),
    )


def _columns(cfg, prefix: str) -> list[int]:
    return [i for i, name in enumerate(cfg.vector_names()["environment_state"]) if name.startswith(prefix)]


@pytest.mark.parametrize("noise", [0.0, 0.1])
def test_wide_is_the_sampling_of_before_scenes_bit_for_bit(noise):
    for cfg in _configs(noise):
        agent, state = _resets(cfg, (0, 1, 2))
        expected = np.asarray(GOLDEN[f"{cfg.type}:{cfg.task}:{noise}"], dtype=np.float32)
        np.testing.assert_array_equal(np.concatenate([agent, state], axis=1), expected)


@pytest.mark.parametrize("scene", ["narrow", "fixed"])
def test_narrow_and_fixed_hold_the_goal_and_keep_the_arm_protocol(scene):
    for cfg in _configs(0.1, scene):
        agent, state = _resets(cfg)
        wide_agent, wide_state = _resets(type(cfg)(task=cfg.task, joint_noise_std=0.1))
        goal = _columns(cfg, "goal_") + _columns(cfg, "pad")
        assert goal, cfg
        # One goal in every episode, where wide draws a new one per seed.
        assert np.ptp(state[:, goal], axis=0).max() == 0.0
        assert np.ptp(wide_state[:, goal], axis=0).min() > 0.01
        # The arm's start (and its OOD perturbation) is the same as wide's for the same seed.
        np.testing.assert_allclose(agent[:, :6], wide_agent[:, :6], atol=1e-6)


def test_narrow_objects_stay_in_their_box_and_fixed_is_one_scene():
    for narrow_cfg, fixed_cfg in zip(_configs(0.0, "narrow"), _configs(0.0, "fixed"), strict=True):
        _, narrow = _resets(narrow_cfg, range(30))
        _, fixed = _resets(fixed_cfg)
        assert np.ptp(fixed, axis=0).max() == 0.0  # objects, goals: nothing varies
        for prefix in ("cube0_", "cube1_", "object_"):
            xy = [
                c
                for c in _columns(narrow_cfg, prefix)
                if narrow_cfg.vector_names()["environment_state"][c][-1] in "xy"
            ]
            if not xy:
                continue
            offset = narrow[:, xy[:2]] - fixed[0, xy[:2]]
            assert np.abs(offset).max() <= NARROW_OBJECT_HALF_RANGE_M + 1e-6
            assert np.abs(offset).max() > NARROW_OBJECT_HALF_RANGE_M / 3  # it does vary
        if narrow_cfg.type == "r1lite_sim":
            sin4, cos4 = (_columns(narrow_cfg, "cube0_sin4yaw")[0], _columns(narrow_cfg, "cube0_cos4yaw")[0])
            yaw = np.arctan2(narrow[:, sin4], narrow[:, cos4]) / 4
            assert np.abs(yaw).max() <= NARROW_YAW_HALF_RANGE_RAD + 1e-5


def test_a_scene_draw_is_seeded_and_a_bad_scene_is_refused():
    cfg = _configs(0.0, "narrow")[0]
    np.testing.assert_array_equal(_resets(cfg, (7, 8))[1], _resets(cfg, (7, 8))[1])
    with pytest.raises(ValueError, match="unknown scene 'narow'"):
        R1LiteSimEnvConfig(scene="narow")
