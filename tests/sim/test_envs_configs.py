"""LeRobot env configs: CLI parsing, features that match the runtime observations, vector envs, errors."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from dataclasses import dataclass

import draccus
import gymnasium as gym
import numpy as np
import pytest
from lerobot.configs import FeatureType
from lerobot.envs.configs import EnvConfig
from lerobot.envs.utils import env_to_policy_features, preprocess_observation

from lerobot_fbwm.sim.envs import FetchOODEnvConfig, MetaWorldOODEnvConfig, R1LiteSimEnvConfig


@dataclass
class _EnvOnly:
    env: EnvConfig


def _parse_env(args: list[str]) -> EnvConfig:
    """Parse ``--env.*`` flags the way lerobot-eval / lerobot-fbwm-collect do."""
    return draccus.parse(_EnvOnly, args=[f"--env.{a.removeprefix('--')}" for a in args]).env


def test_cli_flags_select_and_configure_the_envs() -> None:
    cfg = _parse_env(
        ["--type=r1lite_sim", "--task=two_stage", "--obs_type=pixels_agent_pos", "--joint_noise_std=0.1"]
        + ["--image_size=64", "--action_mode=absolute", "--episode_length=100"]
    )
    assert isinstance(cfg, R1LiteSimEnvConfig)
    assert (cfg.gym_id, cfg.max_episode_steps, cfg.fps) == ("lerobot_fbwm/R1LiteTwoStage-v0", 100, 10)
    assert cfg.gym_kwargs == {
        "obs_type": "pixels_agent_pos",
        "action_mode": "absolute",
        "joint_noise_std": 0.1,
        "image_height": 64,
        "image_width": 64,
        "scene": "wide",
    }
    assert _parse_env(["--type=r1lite_sim", "--scene=narrow"]).gym_kwargs["scene"] == "narrow"
    fetch = _parse_env(["--type=fetch_ood", "--task=FetchPush-v4"])
    assert isinstance(fetch, FetchOODEnvConfig)
    assert (fetch.gym_id, fetch.max_episode_steps, fetch.fps) == ("lerobot_fbwm/FetchPush-v4", 50, 25)
    assert _parse_env(["--type=fetch_ood", "--task=push"]).gym_id == fetch.gym_id


@pytest.mark.parametrize(
    "cfg",
    [
        R1LiteSimEnvConfig(),
        R1LiteSimEnvConfig(task="two_stage", obs_type="pixels_agent_pos", image_size=48),
        FetchOODEnvConfig(),
        FetchOODEnvConfig(task="FetchPush-v4", obs_type="pixels_agent_pos", image_size=64),
        MetaWorldOODEnvConfig(task="metaworld-door-open-v3", scene="fixed", scene_index=3),
        MetaWorldOODEnvConfig(obs_type="pixels_agent_pos", image_size=48),
    ],
    ids=lambda c: f"{c.type}-{c.task}-{c.obs_type}",
)
def test_features_match_runtime_observations(cfg) -> None:
    """What the config declares is exactly what preprocess_observation produces from the vector env."""
    envs = cfg.create_envs(n_envs=2, use_async_envs=False)
    vec = envs[cfg.type][0]
    try:
        obs, info = vec.reset(seed=[0, 1])
        batch = preprocess_observation(obs)
        declared = env_to_policy_features(cfg)
        action = declared.pop("action")
        assert set(batch) == set(declared)
        for key, feature in declared.items():
            assert tuple(batch[key].shape[1:]) == feature.shape, key
        assert action.type is FeatureType.ACTION and vec.single_action_space.shape == action.shape
        assert vec.call("_max_episode_steps")[0] == cfg.max_episode_steps
        assert list(vec.call("task_description")) == [cfg.task_description] * 2
        assert info["joint_offset"].shape[0] == 2
        dataset_features = cfg.dataset_features(use_videos=True)
        assert set(dataset_features) == set(declared) | {"action"}
        for key, spec in dataset_features.items():
            if spec["dtype"] == "video":
                assert spec["names"] == ["height", "width", "channels"]
            else:
                assert len(spec["names"]) == spec["shape"][0], key
        vec.step(np.stack([vec.single_action_space.sample()] * 2))
    finally:
        vec.close()


@pytest.mark.slow
def test_async_vector_env_matches_sync() -> None:
    """lerobot-eval's default (use_async_envs=true): workers rebuild the env from a picklable factory."""
    cfg = R1LiteSimEnvConfig(joint_noise_std=0.1)
    async_vec = cfg.create_envs(2, use_async_envs=True)[cfg.type][0]
    sync_vec = cfg.create_envs(2, use_async_envs=False)[cfg.type][0]
    try:
        assert isinstance(async_vec, gym.vector.AsyncVectorEnv)
        async_obs, async_info = async_vec.reset(seed=[3, 4])
        sync_obs, sync_info = sync_vec.reset(seed=[3, 4])
        np.testing.assert_array_equal(async_obs["agent_pos"], sync_obs["agent_pos"])
        np.testing.assert_array_equal(async_info["joint_offset"], sync_info["joint_offset"])
        action = np.zeros((2, 7), dtype=np.float32)
        action[:, 6] = 100.0
        np.testing.assert_allclose(
            async_vec.step(action)[0]["agent_pos"], sync_vec.step(action)[0]["agent_pos"]
        )
    finally:
        async_vec.close()
        sync_vec.close()


def test_state_mode_carries_environment_state_and_pixels_mode_does_not() -> None:
    state = R1LiteSimEnvConfig(task="two_stage")
    pixels = R1LiteSimEnvConfig(obs_type="pixels_agent_pos")
    assert state.features_map["environment_state"] == "observation.environment_state"
    assert state.features["environment_state"].shape == (15,)  # 2 cubes x 5 + 2 pads x 2 + stage
    assert "environment_state" not in pixels.features
    assert pixels.features_map["pixels/head"] == "observation.images.head"
    assert pixels.features["pixels/wrist"].shape == (96, 96, 3)


def test_config_errors() -> None:
    with pytest.raises(ValueError, match="unknown r1lite task"):
        R1LiteSimEnvConfig(task="stack_three")
    with pytest.raises(ValueError, match="unknown fetch task"):
        FetchOODEnvConfig(task="FetchSlide-v4")
    with pytest.raises(ValueError, match="joint_noise_std"):
        R1LiteSimEnvConfig(joint_noise_std=-0.05)
    with pytest.raises(ValueError, match="at least 32x32"):
        FetchOODEnvConfig(obs_type="pixels_agent_pos", image_size=31)
    with pytest.raises(ValueError, match="fixed 10 Hz"):
        R1LiteSimEnvConfig(fps=30)
    with pytest.raises(ValueError, match="action_mode"):
        R1LiteSimEnvConfig(action_mode="torque")


def test_policy_action_names_must_match_the_env_action_space() -> None:
    absolute, delta = R1LiteSimEnvConfig(), R1LiteSimEnvConfig(action_mode="delta")
    absolute_names = absolute.vector_names()["action"]
    assert absolute_names[0].endswith(".pos") and delta.vector_names()["action"][0].endswith(".delta")
    absolute.check_policy_action_names(absolute_names)
    absolute.check_policy_action_names(None)  # a checkpoint from before the names were kept
    with pytest.raises(ValueError, match=r"trained on the actions .*\.delta.*--env\.action_mode"):
        absolute.check_policy_action_names(delta.vector_names()["action"])
    fetch = FetchOODEnvConfig()
    with pytest.raises(ValueError, match="fetch_ood task 'FetchPickAndPlace-v4' takes"):
        fetch.check_policy_action_names(absolute_names)


def _run_python(code: str, env_update: dict[str, str | None]) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    for key, value in env_update.items():
        if value is None:
            env.pop(key, None)
        else:
            env[key] = value
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], env=env, capture_output=True, text=True, timeout=120
    )


def test_missing_rendering_backend_says_what_to_install() -> None:
    # GLFW without a display is what an unconfigured headless machine gets
    out = _run_python(
        """
        from lerobot_fbwm.sim.envs.r1lite import R1LiteEnv
        from lerobot_fbwm.sim.envs._render import RenderingBackendError
        try:
            R1LiteEnv(obs_type="pixels_agent_pos").reset(seed=0)
        except RenderingBackendError as e:
            print("ERROR:", e)
        """,
        {"MUJOCO_GL": "glfw", "DISPLAY": None, "WAYLAND_DISPLAY": None},
    )
    assert out.returncode == 0, out.stderr[-2000:]
    message = out.stdout
    assert "MUJOCO_GL='glfw'" in message
    assert "MUJOCO_GL=egl" in message and "libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0" in message
    assert "MUJOCO_GL=osmesa" in message and "libosmesa6" in message


def test_import_is_light_and_pixels_default_to_egl_when_mujoco_gl_is_unset() -> None:
    out = _run_python(
        """
        import os, sys
        import lerobot_fbwm
        # registration must stay cheap: mujoco / gymnasium-robotics load when an env is built
        assert "mujoco" not in sys.modules and "gymnasium_robotics" not in sys.modules
        from lerobot_fbwm.sim.envs import R1LiteSimEnvConfig
        cfg = R1LiteSimEnvConfig(obs_type="pixels_agent_pos", image_size=32)
        env = cfg.make_env()
        obs, _ = env.reset(seed=0)
        print(os.environ["MUJOCO_GL"], obs["pixels"]["head"].shape)
        env.close()
        """,
        {"MUJOCO_GL": None},
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split()[-4:] == ["egl", "(32,", "32,", "3)"]


@pytest.mark.parametrize("task", ["fetch_pick_place_images", "r1lite_pick_place_images"])
def test_image_bench_tasks_observe_no_privileged_state(task: str) -> None:
    """Cameras plus proprioception: no object, cube, pad or goal entry reaches the policy, and what the
    state vector holds does not move when only the scene does."""
    from lerobot_fbwm.bench.pipeline import make_env_config
    from lerobot_fbwm.bench.presets import task_observations

    assert task_observations(task) == "images"
    cfg = make_env_config(task, 0.0, image_size=64)
    assert cfg.image_size == 64
    assert set(cfg.features) == {"action", "agent_pos", *(f"pixels/{cam}" for cam in cfg.cameras)}
    assert "observation.environment_state" not in cfg.features_map.values()
    state_names = cfg.vector_names()["agent_pos"]
    assert not [n for n in state_names if any(w in n for w in ("object", "cube", "pad", "goal", "stage"))]
    env = cfg.make_env()
    try:
        first, _ = env.reset(seed=1)
        second, _ = env.reset(seed=2)  # another scene, the same (unperturbed) robot start
    finally:
        env.close()
    assert set(first) == {"agent_pos", "pixels"}
    np.testing.assert_allclose(first["agent_pos"], second["agent_pos"], atol=1e-6)
    cam = cfg.cameras[0]
    assert first["pixels"][cam].shape == (64, 64, 3)
    assert np.abs(first["pixels"][cam].astype(int) - second["pixels"][cam]).mean() > 0.5
