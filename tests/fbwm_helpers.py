"""Shared helpers for the policy tests: synthetic datasets, tiny configs, CLI runners, a fake Hub."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path
from types import SimpleNamespace
from unittest.mock import patch

import numpy as np
import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from tools.soak.checkpoint import TINY_POLICY, TINY_TRAIN

STATE_DIM, GOAL_DIM = 4, 2
FPS = 10

# Flags that make lerobot-train tiny, offline and CPU-only (shared with the soak scripts' checkpoint).
TINY_POLICY_FLAGS = TINY_POLICY


def diffusion_flags() -> list[str]:
    """TINY_POLICY_FLAGS for a plain `--policy.type=diffusion` run (the same network, no fbwm fields)."""
    fbwm_only = (
        "--policy.guidance",
        "--policy.guided_",
        "--policy.wm_",
        "--policy.controllability",
        "--policy.push_to_hub",
    )
    flags = [f for f in TINY_POLICY_FLAGS if not f.startswith(fbwm_only)]
    return [
        *flags,
        "--policy.push_to_hub=false",
        "--policy.pretrained_backbone_weights=null",
        "--policy.use_group_norm=true",
    ]


TINY_TRAIN_FLAGS = TINY_TRAIN


def make_synthetic_dataset(
    repo_id: str, root: Path, num_episodes: int, episode_length: int, image_size: int | None
):
    """A point-tracking task: state = (x, y, vx, vy), env state = goal, action pushes the point."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": None},
        "observation.environment_state": {"dtype": "float32", "shape": (GOAL_DIM,), "names": None},
        "action": {"dtype": "float32", "shape": (STATE_DIM,), "names": None},
    }
    if image_size is not None:
        features["observation.images.cam"] = {
            "dtype": "image",
            "shape": (image_size, image_size, 3),
            "names": ["height", "width", "channels"],
        }
    dataset = LeRobotDataset.create(repo_id, fps=FPS, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for _ in range(num_episodes):
        position = rng.uniform(-1, 1, 2)
        goal = rng.uniform(-1, 1, 2)
        velocity = np.zeros(2)
        for step in range(episode_length):
            # Track a point circling the goal, so the state keeps moving for the whole episode.
            waypoint = goal + 0.5 * np.array([np.cos(0.4 * step), np.sin(0.4 * step)])
            push = np.clip(waypoint - position, -0.2, 0.2)
            action = np.concatenate([push, push * 0.5]).astype(np.float32)
            frame = {
                "observation.state": np.concatenate([position, velocity]).astype(np.float32),
                "observation.environment_state": goal.astype(np.float32),
                "action": action,
                "task": "reach the goal",
            }
            if image_size is not None:
                image = np.zeros((image_size, image_size, 3), dtype=np.uint8)
                px = ((position + 1) / 2 * (image_size - 1)).astype(int).clip(0, image_size - 1)
                image[px[1], px[0]] = 255
                frame["observation.images.cam"] = image
            dataset.add_frame(frame)
            velocity = push
            position = position + push
        dataset.save_episode()
    dataset.finalize()
    return dataset


def tiny_config(image_size: int | None = None, **overrides):
    from lerobot_fbwm.policy.configuration_fbwm import FeedbackGuidedDiffusionConfig

    inputs = {
        "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
        "observation.environment_state": PolicyFeature(FeatureType.ENV, (GOAL_DIM,)),
    }
    if image_size is not None:
        inputs["observation.images.cam"] = PolicyFeature(FeatureType.VISUAL, (3, image_size, image_size))
    kwargs = dict(
        input_features=inputs,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (STATE_DIM,))},
        device="cpu",
        horizon=8,
        n_obs_steps=2,
        n_action_steps=4,
        down_dims=(16, 32),
        num_train_timesteps=10,
        guided_denoising_steps=3,
        guidance="feedback",  # the shipped default is off; the unit tests test the guided policy
        guidance_form="score",  # the unit tests that set guidance_scale test the paper's form
        wm_dim=32,
        wm_heads=2,
        wm_depth=1,
        spatial_softmax_num_keypoints=8,
    )
    kwargs.update(overrides)
    return FeedbackGuidedDiffusionConfig(**kwargs)


def tiny_policy(
    image_size: int | None = None, memory_size: int = 64, seed: int = 0, record: bool = True, **overrides
):
    """A tiny fbwm policy with a non-trivial (random) world model and a random expert memory.

    ``record``: keep the evaluation-only records (observer history, chunk energy) as the bench does.
    """
    from lerobot_fbwm.policy.modeling_fbwm import FeedbackGuidedDiffusionPolicy

    torch.manual_seed(seed)
    policy = FeedbackGuidedDiffusionPolicy(tiny_config(image_size, **overrides))
    torch.nn.init.normal_(policy.world_model.delta_out.weight, std=0.3)
    if memory_size:
        latent_dim = policy.config.latent_dim
        policy.expert_memory.set(torch.randn(memory_size, latent_dim), torch.rand(latent_dim) + 0.1)
    policy.record_evaluation(record)
    return policy.eval()


def observation(batch_size: int = 2, image_size: int | None = None, seed: int = 1) -> dict[str, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    obs = {
        "observation.state": torch.rand(batch_size, STATE_DIM, generator=generator) * 2 - 1,
        "observation.environment_state": torch.rand(batch_size, GOAL_DIM, generator=generator) * 2 - 1,
    }
    if image_size is not None:
        obs["observation.images.cam"] = torch.rand(batch_size, 3, image_size, image_size, generator=generator)
    return obs


def last_action_of_two_chunks(policy, noise: torch.Tensor) -> torch.Tensor:
    """A fresh episode of two chunks on changing observations (the world model mispredicts them,
    so e_t != 0 in the second chunk); returns the last action."""
    policy.reset()
    with torch.inference_mode():
        for step in range(2 * policy.config.n_action_steps):
            action = policy.select_action(observation(batch_size=1, seed=step), noise=noise.clone())
    return action


def run_cli(main, argv: list[str]) -> None:
    """Run a LeRobot-style CLI `main()` in-process with the given argv (goes through plugin discovery)."""
    with patch.object(sys, "argv", argv):
        main()


def run_lerobot_train(argv: list[str]) -> None:
    from lerobot.scripts import lerobot_train

    run_cli(lerobot_train.main, ["lerobot-train", *argv])


def pretrained_dir(output_dir: Path) -> Path:
    return Path(output_dir) / "checkpoints" / "last" / "pretrained_model"


def train_tiny(
    dataset: tuple[str, str],
    output_dir: Path,
    steps: int,
    policy_type: str = "fbwm",
    policy_flags: list[str] = TINY_POLICY_FLAGS,
    extra: list[str] = (),
) -> Path:
    """A tiny offline `lerobot-train` run that saves once at the end; returns its pretrained_model dir."""
    repo_id, root = dataset
    run_lerobot_train(
        [
            f"--policy.type={policy_type}",
            f"--dataset.repo_id={repo_id}",
            f"--dataset.root={root}",
            *policy_flags,
            *TINY_TRAIN_FLAGS,
            f"--steps={steps}",
            f"--save_freq={steps}",
            f"--output_dir={output_dir}",
            *extra,
        ]
    )
    return pretrained_dir(output_dir)


class FolderHub:
    """A fake Hub: `upload_folder` writes into the local HF cache layout, so the real (offline)
    `hf_hub_download` / `from_pretrained` by repo id read back exactly what was pushed."""

    def __init__(self, cache_dir: Path):
        self.cache_dir = Path(cache_dir)
        self.commits = 0

    def snapshot(self, repo_id: str) -> Path:
        return self.cache_dir / f"models--{repo_id.replace('/', '--')}" / "snapshots" / "fake-commit"

    def create_repo(self, repo_id: str, *args, **kwargs):
        self.snapshot(repo_id).mkdir(parents=True, exist_ok=True)
        refs = self.cache_dir / f"models--{repo_id.replace('/', '--')}" / "refs"
        refs.mkdir(parents=True, exist_ok=True)
        (refs / "main").write_text("fake-commit")
        from huggingface_hub import RepoUrl

        return RepoUrl(f"https://huggingface.co/{repo_id}")

    def upload_folder(
        self,
        *,
        repo_id: str,
        folder_path,
        path_in_repo: str | None = None,
        allow_patterns=None,
        ignore_patterns=None,
        **kwargs,
    ):
        from huggingface_hub.utils import filter_repo_objects

        self.create_repo(repo_id)
        folder = Path(folder_path)
        files = [p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()]
        kept = filter_repo_objects(files, allow_patterns=allow_patterns, ignore_patterns=ignore_patterns)
        destination = self.snapshot(repo_id) / (path_in_repo or "")
        for name in kept:
            target = destination / name
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(folder / name, target)
        self.commits += 1
        return self._commit_info(repo_id)

    def _commit_info(self, repo_id: str) -> SimpleNamespace:
        from huggingface_hub import RepoUrl

        url = RepoUrl(f"https://huggingface.co/{repo_id}")
        return SimpleNamespace(repo_url=url, commit_url=f"{url}/commit/fake-commit", oid="fake-commit")

    def upload_file(self, *, path_or_fileobj, path_in_repo: str, repo_id: str, **kwargs):
        self.create_repo(repo_id)
        target = self.snapshot(repo_id) / path_in_repo
        target.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(path_or_fileobj, str | Path):
            shutil.copy2(path_or_fileobj, target)
        else:
            target.write_bytes(
                path_or_fileobj if isinstance(path_or_fileobj, bytes) else path_or_fileobj.read()
            )
        self.commits += 1
        return self._commit_info(repo_id)

    def files(self, repo_id: str) -> set[str]:
        root = self.snapshot(repo_id)
        return {p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file()}


def read_json(path: Path) -> dict:
    return json.loads(Path(path).read_text())


# lerobot-fbwm-bench's quick preset in a seconds-scale form (two demos, two training steps, two episodes):
# the base of the tiny bench runs of the tests, which add the stages they check.
TINY_BENCH = [
    "--preset=quick",
    "--task=r1lite_pick_place",
    "--num_demos=2",
    "--train_steps=2",
    "--batch_size=8",
    "--eval_episodes=2",
    "--validation_episodes=2",
    "--eval_batch_size=2",
    "--guidance_strengths=[0,0.1]",
    "--calibration_episodes=2",
    # Three chunks per policy episode: a 2-step policy never succeeds, so each runs to the cap (80 steps
    # otherwise); the expert demos keep the task's.
    "--episode_length=24",
]
