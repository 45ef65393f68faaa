"""Online world modelling: fine-tune the world model on the guided policy's own rollouts.

Online World Modeling (Parthasarathy et al. 2025, arXiv 2512.09929): the world model is trained on
expert transitions, then queried on the chunks guidance proposes, which it has never seen. Each round
(``run_online_rounds``) rolls the current checkpoint out guided and records the episodes
(``record_guided_rollouts``), merges them with the training data and fine-tunes the world model with the
policy frozen (``online_round``), and optionally refits the OOD gate and the calibrated gain on unguided
rollouts (``rollouts.calibrate_checkpoint_on_rollouts``). The command line is
``lerobot-fbwm-online-wm`` (``scripts/online_wm.py``, whose docstring gives the steps in full).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from tqdm import tqdm

from lerobot_fbwm.bench.training import demo_episode_count, train_world_model
from lerobot_fbwm.policy.configuration_fbwm import GUIDANCE_FIELDS, FeedbackGuidedDiffusionConfig
from lerobot_fbwm.policy.value import SUCCESS_FEATURE

if TYPE_CHECKING:
    from lerobot.envs.configs import EnvConfig

logger = logging.getLogger(__name__)


def check_round_counts(rounds: int, episodes: int, steps: int, unperturbed_share: float) -> None:
    if rounds < 1 or episodes < 1 or steps < 1:
        raise ValueError(
            f"--rounds, --episodes and --steps must be >= 1, got {rounds}, {episodes} and {steps}."
        )
    if not 0.0 <= unperturbed_share <= 1.0:
        raise ValueError(f"--unperturbed_share must lie in [0, 1], got {unperturbed_share}.")


def guidance_of(config: FeedbackGuidedDiffusionConfig) -> dict[str, Any]:
    """The guidance fields of a config: the method the rollouts run."""
    return {name: getattr(config, name) for name in GUIDANCE_FIELDS}


def record_guided_rollouts(
    checkpoint: Path,
    env_configs: list[tuple[EnvConfig, list[int]]],
    guidance: dict[str, Any],
    repo_id: str,
    root: Path,
    batch_size: int,
    progress: bool = True,
) -> dict[str, Any]:
    """Roll ``checkpoint`` out with ``guidance`` on each (env, seeds) and write every episode (executed
    actions, failures kept) to a new LeRobot dataset at ``root``."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_fbwm.sim.rollouts import RolloutRecorder

    if root.exists():
        shutil.rmtree(root)
    first = env_configs[0][0]
    dataset = LeRobotDataset.create(
        repo_id,
        fps=first.fps,
        features={**first.dataset_features(False), **SUCCESS_FEATURE},
        root=root,
        use_videos=False,
        robot_type=first.type,
    )
    successes, frames = [], 0
    total = sum(len(seeds) for _, seeds in env_configs)
    with tqdm(total=total, desc="recording guided rollouts", disable=not progress) as bar:
        for env_cfg, seeds in env_configs:
            recorder = RolloutRecorder(checkpoint, env_cfg, batch_size)
            try:
                for episode, success in recorder.record(seeds, guidance):
                    for frame in episode:
                        dataset.add_frame({**frame, "task": env_cfg.task_description})
                    dataset.save_episode()
                    successes.append(success)
                    frames += len(episode)
                    bar.update(1)
            finally:
                recorder.close()
    dataset.finalize()
    return {
        "repo_id": repo_id,
        "root": str(root),
        "episodes": len(successes),
        "successes": int(sum(successes)),
        "frames": frames,
        "success_rate": sum(successes) / len(successes),
    }


@torch.no_grad()
def world_model_error(checkpoint: Path, repo_id: str, root: str | Path | None) -> float:
    """The world model's one-step latent error (1/D)||z_{t+T_a} - f(z_t, A_t)||^2 over every executed
    chunk of a dataset, with the checkpoint's own encoder and processors."""
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_fbwm.policy.calibration import demo_residual_chains, encode_demonstrations, open_demo_dataset
    from lerobot_fbwm.policy.modeling_fbwm import FeedbackGuidedDiffusionPolicy

    policy = FeedbackGuidedDiffusionPolicy.from_pretrained(str(checkpoint)).eval()
    preprocessor, _ = make_pre_post_processors(
        policy.config,
        pretrained_path=str(checkpoint),
        preprocessor_overrides={"device_processor": {"device": str(policy.config.device)}},
    )
    dataset = open_demo_dataset(repo_id, root, policy.config.n_action_steps, video_backend="pyav")
    encoded = encode_demonstrations(policy, dataset, preprocessor, policy.config.calibration_batch_size)
    chains = demo_residual_chains(policy, *encoded)
    residuals = torch.cat([c for c in chains if len(c)])
    return float(residuals.pow(2).mean())


def online_round(
    checkpoint: Path,
    training_data: tuple[str, Path],
    rollouts: list[dict[str, Any]],
    round_dir: Path,
    steps: int,
    batch_size: int,
    train_flags: Sequence[str] = (),
) -> dict[str, Any]:
    """Steps 2-3 of a round: merge the training data with ``rollouts`` (every round's so far, this one
    last) and fine-tune ``checkpoint``'s world model on it with the policy frozen. Returns the new
    checkpoint and the world model's error on this round's rollouts before and after."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.dataset_tools import merge_datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    config = PreTrainedConfig.from_pretrained(str(checkpoint))
    training = LeRobotDataset(training_data[0], root=training_data[1])
    demo_episodes = demo_episode_count(config, training.num_episodes)
    data_root = round_dir / "data"
    if data_root.exists():
        shutil.rmtree(data_root)
    sources = [training, *(LeRobotDataset(r["repo_id"], root=r["root"]) for r in rollouts)]
    repo_id = f"local/online_wm_{round_dir.name}"
    merge_datasets(sources, repo_id, data_root)
    latest = rollouts[-1]
    before = world_model_error(checkpoint, latest["repo_id"], latest["root"])
    tuned = train_world_model(
        checkpoint,
        (repo_id, data_root),
        round_dir / "train",
        steps,
        batch_size,
        demo_episodes,
        train_flags=train_flags,
    )
    after = world_model_error(tuned, latest["repo_id"], latest["root"])
    return {
        "checkpoint": str(tuned),
        "data": {
            "repo_id": repo_id,
            "root": str(data_root),
            "episodes": sum(s.num_episodes for s in sources),
        },
        "demo_episodes": demo_episodes,
        "wm_error_before": before,
        "wm_error_after": after,
    }


def unperturbed(env: EnvConfig) -> EnvConfig:
    """``env`` without the initial-joint perturbation (as it is, for an env that has none)."""
    return dataclasses.replace(env, joint_noise_std=0.0) if hasattr(env, "joint_noise_std") else env


def rollout_envs(
    env: EnvConfig, seeds: list[int], unperturbed_share: float
) -> list[tuple[EnvConfig, list[int]]]:
    """The first ``unperturbed_share`` of the seeds in ``env`` without joint noise, the rest in ``env``."""
    count = round(len(seeds) * unperturbed_share)
    if count and not hasattr(env, "joint_noise_std"):
        raise ValueError(f"--unperturbed_share needs an env with `joint_noise_std`; {env.type} has none.")
    parts = []
    if count:
        parts.append((unperturbed(env), seeds[:count]))
    if count < len(seeds):
        parts.append((env, seeds[count:]))
    return parts


def run_online_rounds(
    checkpoint: Path,
    training_data: tuple[str, Path],
    env: EnvConfig,
    guidance: dict[str, Any],
    output_dir: Path,
    rounds: int,
    episodes: int,
    steps: int,
    batch_size: int,
    first_seed: int,
    unperturbed_share: float = 0.0,
    rollout_batch_size: int = 10,
    calibration_episodes: int = 0,
    train_flags: Sequence[str] = (),
    progress: bool = True,
) -> dict[str, Any]:
    """Every round (module docstring); returns the per-round summaries and the final checkpoint."""
    from lerobot_fbwm.sim.rollouts import calibrate_checkpoint_on_rollouts

    check_round_counts(rounds, episodes, steps, unperturbed_share)
    output_dir = Path(output_dir)
    history, rollouts, current = [], [], Path(checkpoint)
    for index in range(1, rounds + 1):
        round_dir = output_dir / f"round_{index}"
        start = first_seed + (index - 1) * 1000
        seeds = list(range(start, start + episodes))
        recorded = record_guided_rollouts(
            current,
            rollout_envs(env, seeds, unperturbed_share),
            guidance,
            f"local/online_wm_rollouts_{index}",
            round_dir / "rollouts",
            rollout_batch_size,
            progress,
        )
        rollouts.append(recorded)
        summary = online_round(current, training_data, rollouts, round_dir, steps, batch_size, train_flags)
        current = Path(summary["checkpoint"])
        if calibration_episodes:
            calibration_env = unperturbed(env)
            calibration_seeds = list(range(start + 500, start + 500 + calibration_episodes))
            calibrated = calibrate_checkpoint_on_rollouts(
                current, calibration_env, calibration_seeds, rollout_batch_size
            )
            summary["calibration"] = {k: v for k, v in calibrated.items() if k != "path"}
        summary["rollouts"] = recorded
        history.append(summary)
        logger.info(
            "online world model, round %d: %d rollouts (success %.2f); world-model error on them %.4f -> %.4f",
            index,
            recorded["episodes"],
            recorded["success_rate"],
            summary["wm_error_before"],
            summary["wm_error_after"],
        )
    result = {"rounds": history, "checkpoint": str(current), "guidance": guidance}
    output_dir.mkdir(parents=True, exist_ok=True)
    (output_dir / "online_wm.json").write_text(json.dumps(result, indent=2, default=str))
    return result
