"""lerobot-fbwm-collect: the datasets it writes open with LeRobotDataset and train LeRobot's diffusion."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_fbwm.envs import FetchOODEnvConfig, R1LiteSimEnvConfig
from lerobot_fbwm.scripts import collect as collect_script
from lerobot_fbwm.scripts.collect import collect, collect_dataset
from tests.fbwm_helpers import TINY_TRAIN_FLAGS, pretrained_dir, run_cli, run_lerobot_train
from tests.test_eval_e2e import POLICY_TRAIN_FLAGS


@pytest.fixture(scope="module")
def pixel_dataset(tmp_path_factory) -> tuple[str, Path]:
    """Two R1-Lite pick-place demos with head + wrist videos, written through the CLI entry point."""
    root = tmp_path_factory.mktemp("collect") / "r1lite_pixels"
    argv = [
        "lerobot-fbwm-collect",
        "--env.type=r1lite_sim",
        "--env.task=pick_place",
        "--env.obs_type=pixels_agent_pos",
        "--env.image_size=64",
        "--num_episodes=2",
        "--dataset.repo_id=local/r1lite_pick_pixels",
        f"--dataset.root={root}",
        "--seed=3",
    ]
    run_cli(collect_script.main, argv)
    return "local/r1lite_pick_pixels", root


def test_cli_writes_a_video_dataset_with_the_env_features(pixel_dataset, capsys) -> None:
    repo_id, root = pixel_dataset
    dataset = LeRobotDataset(repo_id, root=root)
    assert dataset.num_episodes == 2 and dataset.fps == 10
    features = dataset.meta.features
    for cam in ("head", "wrist"):
        spec = features[f"observation.images.{cam}"]
        assert spec["dtype"] == "video" and tuple(spec["shape"]) == (64, 64, 3)
        assert spec["names"] == ["height", "width", "channels"]
        assert (root / "videos" / f"observation.images.{cam}").is_dir()
    assert tuple(features["observation.state"]["shape"]) == (7,)
    assert tuple(features["action"]["shape"]) == (7,)
    assert "observation.environment_state" not in features
    item = dataset[0]
    assert tuple(item["observation.images.head"].shape) == (3, 64, 64)
    assert item["task"] == R1LiteSimEnvConfig().task_description
    # episodes end at success, so every demo is shorter than the 80-step cap
    lengths = [dataset.meta.episodes[i]["length"] for i in range(2)]
    assert all(10 < n < 80 for n in lengths)


def test_state_dataset_for_fetch_and_summary(tmp_path) -> None:
    cfg = FetchOODEnvConfig(task="FetchPush-v4", joint_noise_std=0.1)
    summary = collect(cfg, 3, "local/fetch_push", tmp_path / "push", seed=0, progress=False)
    assert summary.episodes_kept == 3 and summary.successes >= 3
    assert summary.episodes_per_min > 0 and "episodes/min" in summary.line()
    dataset = LeRobotDataset("local/fetch_push", root=tmp_path / "push")
    features = dataset.meta.features
    assert tuple(features["observation.environment_state"]["shape"]) == (15,)
    assert features["observation.environment_state"]["names"][-3:] == ["goal_x", "goal_y", "goal_z"]
    assert tuple(features["observation.state"]["shape"]) == (10,)
    assert tuple(features["action"]["shape"]) == (4,)
    actions = np.stack([dataset[i]["action"].numpy() for i in range(len(dataset))])
    assert np.all(np.abs(actions) <= 1.0)  # the Fetch action range


def test_failed_episodes_are_dropped_unless_kept(tmp_path) -> None:
    too_short = R1LiteSimEnvConfig(episode_length=5)  # the expert needs ~37 steps
    dropped = collect(too_short, 2, "local/dropped", tmp_path / "dropped", max_attempts=3, progress=False)
    assert (dropped.episodes_kept, dropped.episodes_attempted, dropped.successes) == (0, 3, 0)
    kept = collect(too_short, 2, "local/kept", tmp_path / "kept", keep_failed=True, progress=False)
    assert (kept.episodes_kept, kept.episodes_attempted) == (2, 2)
    dataset = LeRobotDataset("local/kept", root=tmp_path / "kept")
    assert dataset.num_episodes == 2 and dataset.num_frames == 10


def test_collect_dataset_is_seeded(tmp_path) -> None:
    cfg = R1LiteSimEnvConfig(joint_noise_std=0.1)
    first = collect_dataset(cfg, 1, "local/a", tmp_path / "a", seed=7, progress=False)
    second = collect_dataset(cfg, 1, "local/b", tmp_path / "b", seed=7, progress=False)
    np.testing.assert_array_equal(
        first[0]["observation.state"].numpy(), second[0]["observation.state"].numpy()
    )
    np.testing.assert_array_equal(
        first[5]["observation.environment_state"].numpy(), second[5]["observation.environment_state"].numpy()
    )


def test_bad_collect_arguments(tmp_path) -> None:
    with pytest.raises(ValueError, match="num_episodes"):
        collect(R1LiteSimEnvConfig(), 0, "local/none", tmp_path / "none")


@pytest.mark.slow
@pytest.mark.parametrize("policy_type", sorted(POLICY_TRAIN_FLAGS))
def test_collected_pixel_dataset_trains(policy_type: str, pixel_dataset, tmp_path) -> None:
    repo_id, root = pixel_dataset
    run_lerobot_train(
        [
            *POLICY_TRAIN_FLAGS[policy_type],
            "--policy.crop_shape=[56,56]",
            f"--dataset.repo_id={repo_id}",
            f"--dataset.root={root}",
            *TINY_TRAIN_FLAGS,
            "--batch_size=4",
            "--steps=2",
            f"--output_dir={tmp_path / 'train'}",
        ]
    )
    checkpoint = pretrained_dir(tmp_path / "train")
    assert (checkpoint / "model.safetensors").is_file()
    config = json.loads((checkpoint / "config.json").read_text())
    assert config["type"] == policy_type
    assert {"observation.images.head", "observation.images.wrist"} <= set(config["input_features"])
