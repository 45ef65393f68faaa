"""lerobot-fbwm-collect: the datasets it writes open with LeRobotDataset and train LeRobot's diffusion."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_fbwm.scripts import collect as collect_script
from lerobot_fbwm.sim.collection import collect
from lerobot_fbwm.sim.envs import FetchOODEnvConfig, R1LiteSimEnvConfig
from tests.fbwm_helpers import TINY_TRAIN_FLAGS, pretrained_dir, run_cli, run_lerobot_train
from tests.sim.test_eval_e2e import POLICY_TRAIN_FLAGS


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
    # episodes end 16 frames (the post-success tail) after their success step, well under the 80-step cap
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


def test_collect_is_seeded(tmp_path) -> None:
    cfg = R1LiteSimEnvConfig(joint_noise_std=0.1)
    first = collect(cfg, 1, "local/a", tmp_path / "a", seed=7, progress=False).dataset
    second = collect(cfg, 1, "local/b", tmp_path / "b", seed=7, progress=False).dataset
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


class _PhaseRecorder:
    """Wraps the R1-Lite expert and notes its phase at every action it takes."""

    def __init__(self, expert) -> None:
        self.expert, self.phases = expert, []
        self.action_names = expert.action_names

    def reset(self) -> None:
        self.expert.reset()

    def act(self, observation=None):
        self.phases.append(int(self.expert.phase))
        return self.expert.act(observation)


def test_post_success_tail_length_content_and_flag(tmp_path) -> None:
    cfg = R1LiteSimEnvConfig(action_mode="delta")  # an arm at rest then records zero deltas
    with_tail = collect(
        cfg, 1, "local/tail", tmp_path / "tail", seed=2, post_success_steps=16, progress=False
    )
    without = collect(
        cfg, 1, "local/no_tail", tmp_path / "no_tail", seed=2, post_success_steps=0, progress=False
    )
    n_tail, n_plain = with_tail.dataset.num_frames, without.dataset.num_frames
    assert n_tail == n_plain + 16  # the episode ends at its success step without the tail
    tail = with_tail.dataset.hf_dataset
    plain = without.dataset.hf_dataset
    # Same seed: the frames up to the success step are identical.
    np.testing.assert_array_equal(
        np.stack(tail["observation.state"][:n_plain]), np.stack(plain["observation.state"][:n_plain])
    )
    # Tail content: the cube stays on its pad, the gripper stays open and the arm comes to rest.
    env_state = np.stack(tail["observation.environment_state"][n_plain:])
    pad_xy = env_state[:, 5:7]
    assert np.all(np.linalg.norm(env_state[:, :2] - pad_xy, axis=1) < 0.03)
    actions = np.stack(tail["action"][n_plain:])
    assert np.all(actions[:, 6] == 100.0)
    assert np.abs(actions[-4:, :6]).max() < 0.01
    with pytest.raises(ValueError, match="post_success_steps"):
        collect(cfg, 1, "local/bad", tmp_path / "bad", post_success_steps=-1, progress=False)


@pytest.mark.parametrize(("post_success_steps", "all_reachable"), [(16, True), (0, False)])
def test_every_expert_phase_is_a_training_sample_with_the_tail(post_success_steps, all_reachable) -> None:
    """LeRobot's sampler drops the last drop_n_last_frames frames as sample starts (bench: 7)."""
    from lerobot.datasets.sampler import EpisodeAwareSampler

    from lerobot_fbwm.sim.envs.experts import make_expert, rollout_expert

    env = R1LiteSimEnvConfig().make_env()
    recorder = _PhaseRecorder(make_expert(env))
    frames: list[int] = []
    success, steps = rollout_expert(
        env,
        recorder,
        4,
        on_step=lambda o, a: frames.append(len(frames)),
        post_success_steps=post_success_steps,
    )
    env.close()
    assert success and len(frames) == steps + post_success_steps
    sampler = EpisodeAwareSampler([0], [len(frames)], drop_n_last_frames=7)
    starts = set(iter(sampler))
    task_phases = set(recorder.phases[:steps])  # the phases of the task itself (up to its success)
    sampled_phases = {recorder.phases[i] for i in starts if i < steps}
    assert task_phases >= {0, 1, 2, 3, 4, 5, 6}  # hover ... release all occur before success
    assert (sampled_phases == task_phases) is all_reachable


def test_perturbed_execution_records_the_executed_actions(tmp_path) -> None:
    """--action_noise_std: the recorded actions are the noisy ones the env executed (replaying them from
    the same seed reproduces every recorded observation), seeded per episode, and they leave the expert's."""
    cfg = FetchOODEnvConfig(task="FetchPickAndPlace-v4")
    datasets = {}
    for name, std in (("clean", None), ("noisy", [0.3]), ("noisy_again", [0.3])):
        summary = collect(
            cfg,
            2,
            f"local/{name}",
            tmp_path / name,
            seed=7,
            use_videos=False,
            keep_failed=True,
            progress=False,
            post_success_steps=0,
            action_noise_std=std,
        )
        assert summary.episodes_kept == 2
        datasets[name] = LeRobotDataset(f"local/{name}", root=tmp_path / name)

    def episode(dataset: LeRobotDataset, index: int, key: str) -> np.ndarray:
        start, end = (dataset.meta.episodes[index][k] for k in ("dataset_from_index", "dataset_to_index"))
        return np.stack([dataset.hf_dataset[i][key].numpy() for i in range(start, end)])

    clean, noisy = (episode(datasets[n], 0, "action") for n in ("clean", "noisy"))
    steps = min(len(clean), len(noisy))
    assert np.abs(noisy[:steps] - clean[:steps]).mean() > 0.1  # the executed actions left the expert's
    assert np.all(np.abs(noisy) <= 1.0)  # clipped to Fetch's action space
    np.testing.assert_array_equal(noisy, episode(datasets["noisy_again"], 0, "action"))  # seeded
    assert not np.array_equal(episode(datasets["noisy"], 1, "action")[:5], noisy[:5])  # per episode
    # Replaying the recorded actions open loop from the same seed reproduces the recorded observations.
    env = cfg.make_env()
    try:
        observation, _ = env.reset(seed=7)
        states = episode(datasets["noisy"], 0, "observation.state")
        for t, action in enumerate(noisy):
            np.testing.assert_allclose(observation["agent_pos"], states[t], atol=1e-6)
            observation, *_ = env.step(action)
    finally:
        env.close()
    with pytest.raises(ValueError, match="finite and >= 0"):
        collect(
            cfg, 1, "local/bad", tmp_path / "bad", use_videos=False, progress=False, action_noise_std=[-1.0]
        )
