"""The bench's training runs: one ``lerobot-train`` of an fbwm policy with the preset's flags, and the
demo-only expert memory of a checkpoint (``lerobot-fbwm-calibrate`` on the demos). The pipeline and the
value stages both train through here."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from lerobot_fbwm.bench.presets import BenchPreset
from lerobot_fbwm.bench.training import loader_workers, run_lerobot_train


def rollout_save_freq(steps: int, checkpoints: int) -> int:
    """``--save_freq`` that leaves ``checkpoints`` saves strictly before the final one (lerobot-train saves
    every ``save_freq`` steps and at the last): steps // (k + 1). steps // k put the k-th save on the final
    step when k divides it (the regime preset: 4000 steps, k = 2, one intermediate checkpoint)."""
    return max(1, steps // (max(1, checkpoints) + 1))


def train_args(
    dataset: tuple[str, Path], output_dir: Path, steps: int, preset: BenchPreset, extra: Sequence[str] = ()
) -> list[str]:
    """The ``lerobot-train`` flags of one bench training run. Its ``--seed`` comes from the pipeline's
    ``training.training_seed`` block, which reaches every training run of a stage."""
    # Intermediate checkpoints feed the rollout-data baselines (also when those run in a later resume).
    save_freq = rollout_save_freq(steps, preset.rollout_checkpoints)
    return [
        "--policy.type=fbwm",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        *preset.policy_flags,
        f"--dataset.repo_id={dataset[0]}",
        f"--dataset.root={dataset[1]}",
        "--dataset.video_backend=pyav",
        f"--steps={steps}",
        f"--batch_size={preset.batch_size}",
        f"--save_freq={save_freq}",
        f"--log_freq={max(1, steps // 10)}",
        # Loader workers overlap data loading with compute (training.loader_workers); tiny runs skip them.
        f"--num_workers={loader_workers(steps)}",
        "--env_eval_freq=0",
        "--wandb.enable=false",
        f"--output_dir={output_dir}",
        *extra,
    ]


def train_policy(
    dataset: tuple[str, Path], output_dir: Path, steps: int, preset: BenchPreset, extra: Sequence[str] = ()
) -> Path:
    """One bench ``lerobot-train --policy.type=fbwm`` run (``train_args``)."""
    return run_lerobot_train(
        train_args(dataset, output_dir, steps, preset, extra), output_dir, loader_workers(steps)
    )


def calibrate_on_demos(checkpoint: str, demos: dict[str, Any]) -> str:
    """The checkpoint's expert memory rebuilt from the demo set alone (what ``lerobot-fbwm-calibrate`` on
    the demos writes), in process: a subprocess of the CLI cost ~15 s of imports per call."""
    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_fbwm.policy.calibration import load_policy_and_demos

    config = PreTrainedConfig.from_pretrained(checkpoint)
    config.pretrained_path = Path(checkpoint)
    policy, preprocessor, dataset = load_policy_and_demos(
        config, demos["repo_id"], demos["root"], video_backend="pyav"
    )
    policy.calibrate(dataset, preprocessor)
    return str(policy.expert_memory.save(Path(checkpoint)))
