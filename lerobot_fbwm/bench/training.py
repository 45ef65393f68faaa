"""In-process ``lerobot-train`` runs: the bench's trainings and the online world-model rounds, and the
frozen-policy world-model training both of them use (``train_world_model``)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from lerobot_fbwm.policy.configuration_fbwm import WINDOW_FIELDS, FeedbackGuidedDiffusionConfig

if TYPE_CHECKING:
    from collections.abc import Sequence


def loader_workers(steps: int) -> int:
    """Two loader workers overlap data loading with compute; tiny runs skip their start-up.

    A state batch of 32 costs a worker ~0.15 s (LeRobotDataset reads each delta key through a new
    datasets column, ~5 ms per item) against a ~0.1 s one-thread update, so one worker kept the update
    waiting (data_s 0.05-0.06 s per step). With two, 300 quick-preset steps took 45-48 s against 48-53 s
    (2 cores, alternated). The batches are the same: the sampler runs in the main process."""
    return 2 if steps >= 500 else 0


# The training seed of every ``lerobot-train`` run inside ``training_seed(k)`` (None: lerobot-train's own
# default, 1000): a bench run with ``--train_seeds`` sets it once around all its stages, so it reaches the
# policy runs, the world-model rounds, the ensemble and the value head alike.
_TRAIN_SEED: ContextVar[int | None] = ContextVar("fbwm_train_seed", default=None)


@contextmanager
def training_seed(seed: int | None) -> Iterator[None]:
    """Every ``run_lerobot_train`` inside the block gets ``--seed=<seed>`` unless its flags hold one."""
    token = _TRAIN_SEED.set(seed)
    try:
        yield
    finally:
        _TRAIN_SEED.reset(token)


def seeded_args(args: list[str]) -> list[str]:
    """``args`` with ``--seed`` of the enclosing ``training_seed`` block appended (flags that set one win)."""
    seed = _TRAIN_SEED.get()
    if seed is None or any(a == "--seed" or a.startswith("--seed=") for a in args):
        return list(args)
    return [*args, f"--seed={seed}"]


def train_args_record(output_dir: Path) -> Path:
    """Beside a run's ``output_dir`` (lerobot-train refuses to start in an existing one): the flags it was
    started with, so an interrupted run resumes only when asked for the very same training."""
    return output_dir.with_name(f"{output_dir.name}.train_args.json")


@contextmanager
def command_line(argv: list[str]) -> Iterator[None]:
    """``sys.argv`` is ``argv`` inside the block."""
    saved = sys.argv
    sys.argv = argv
    try:
        yield
    finally:
        sys.argv = saved


def training_record(args: list[str]) -> dict[str, Any]:
    """What a resume must match: the flags, and a digest of the dataset's ``meta/`` (info, stats, episodes),
    so a dataset written again at the same root with other episodes is trained on from scratch."""
    root = next((a.split("=", 1)[1] for a in args if a.startswith("--dataset.root=")), None)
    digest = hashlib.sha256()
    meta = Path(root) / "meta" if root else None
    for path in sorted(meta.rglob("*")) if meta and meta.is_dir() else ():
        if path.is_file():
            digest.update(str(path.relative_to(meta)).encode())
            digest.update(path.read_bytes())
    return {"args": list(args), "dataset_meta_sha256": digest.hexdigest()}


def resumable_checkpoint(output_dir: Path, args: list[str]) -> Path | None:
    """The last checkpoint of an interrupted run of exactly ``args`` (and the same dataset) in
    ``output_dir``, or None.

    A run started with other flags or on other data, one that never saved, or one whose last save lacks
    its training state (optimizer, scheduler, RNG, step) is not resumed: it is trained again from scratch.
    """
    record = train_args_record(output_dir)
    last = output_dir / "checkpoints" / "last"
    if not record.is_file() or json.loads(record.read_text()) != training_record(args):
        return None
    if not (last / "training_state" / "training_step.json").is_file():
        return None
    if not (last / "pretrained_model" / "train_config.json").is_file():
        return None
    return last.resolve()


def training_threads(current: int, workers: int) -> int:
    """Torch threads for a training with ``workers`` loader workers: a core each for the workers, at
    most the ``current`` thread count, at least one."""
    return max(1, min(current, (os.cpu_count() or 1) - workers))


def run_lerobot_train(args: list[str], output_dir: Path, workers: int) -> Path:
    """``lerobot-train <args>`` in process (the config parsed from the flags, ``--output_dir`` among them,
    and ``--seed`` from an enclosing ``training_seed`` block); ``workers``: its ``--num_workers``. Returns
    the last checkpoint's ``pretrained_model``.

    A run of the same flags and dataset that was interrupted after a checkpoint resumes from it with
    lerobot-train's own ``--resume`` (weights, optimizer, scheduler, RNG and the sampler's position); anything else left
    in ``output_dir`` is removed first, since lerobot-train refuses to reuse it.
    """
    import draccus
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.scripts.lerobot_train import train
    from lerobot.utils.import_utils import register_third_party_plugins

    # What lerobot-train's main() does first: plugin discovery, so --policy.type=fbwm resolves.
    register_third_party_plugins()
    args = seeded_args(args)
    checkpoint = resumable_checkpoint(output_dir, args)
    if checkpoint is None and output_dir.exists():
        shutil.rmtree(output_dir)
    if checkpoint is None:
        output_dir.parent.mkdir(parents=True, exist_ok=True)
        train_args_record(output_dir).write_text(json.dumps(training_record(args)))
        cfg = draccus.parse(TrainPipelineConfig, args=args)
    else:  # what lerobot-train --resume=true --config_path=<checkpoint> does: the checkpoint's own config
        cfg = TrainPipelineConfig.from_pretrained(checkpoint / "pretrained_model", cli_args=["--resume=true"])
    # validate() reads --config_path (the checkpoint to resume) and --policy.path from sys.argv, which the
    # bench's own command line never holds: it gets the resume's alone.
    argv = [sys.argv[0]] + (
        [] if checkpoint is None else [f"--config_path={checkpoint / 'pretrained_model'}"]
    )
    # Each loader worker takes a core: with torch's default one thread per core they fight, and
    # OpenMP's spinning made the update 2x slower (2 cores, 1 worker: 0.41-0.46 s vs 0.19 s per update,
    # 200 steps in 130 s vs 91 s). Never more threads than the process already has: a process given one
    # (OMP_NUM_THREADS=1 beside another on the same cores, e.g. a pytest-xdist worker) keeps one.
    threads = torch.get_num_threads()
    torch.set_num_threads(training_threads(threads, workers))
    try:
        with command_line(argv):
            train(cfg)
    finally:
        torch.set_num_threads(threads)
    return output_dir / "checkpoints" / "last" / "pretrained_model"


# fbwm fields the fine-tuning sets itself, or that LeRobot fills in (action names) or adopts from the
# wrapped checkpoint (the normalisation mapping).
_SET_BY_THE_ROUND = (
    "base_policy_path",
    "freeze_base_policy",
    "load_base_world_model",
    "world_model_only_from_episode",
    "wm_start_step",
    "action_feature_names",
    "normalization_mapping",
)

# Diffusion fields that are not architecture (so not adopted from the wrapped checkpoint) but that the
# fine-tuned checkpoint must keep: its sampler and its data windows.
_KEPT_DIFFUSION_FIELDS = ("num_inference_steps", "drop_n_last_frames", "pretrained_backbone_weights")

# LeRobot's diffusion LR schedule warms up over 500 steps; a round of a few hundred steps would spend
# most of it warming up.
MAX_WARMUP_SHARE = 0.1


def _flag_value(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, list | tuple):
        return "[" + ",".join(_flag_value(v) for v in value) + "]"
    if isinstance(value, str):  # quoted: the flags are read as YAML, where a bare `off` is False
        return json.dumps(value)
    return str(value)


def world_model_training_flags(
    checkpoint: Path,
    config: FeedbackGuidedDiffusionConfig,
    demo_episodes: int,
    steps: int,
    load_world_model: bool = True,
    overrides: dict[str, Any] | None = None,
) -> list[str]:
    """``lerobot-train`` flags that train ``checkpoint``'s world model with its policy frozen and every
    other setting (world-model size, losses, guidance defaults, memory) as the checkpoint has it, except
    ``overrides`` (fbwm field -> value, e.g. ``wm_ensemble_size``). ``load_world_model``: continue from
    the checkpoint's world model (online rounds) instead of training a new one from scratch."""
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    diffusion_fields = {f.name for f in dataclasses.fields(DiffusionConfig)}
    kept = [
        f.name
        for f in dataclasses.fields(FeedbackGuidedDiffusionConfig)
        if (f.name not in diffusion_fields and f.name not in _SET_BY_THE_ROUND)
        or f.name in (*WINDOW_FIELDS, *_KEPT_DIFFUSION_FIELDS)
    ]
    values = {name: getattr(config, name) for name in kept} | (overrides or {})
    warmup = min(config.scheduler_warmup_steps, int(steps * MAX_WARMUP_SHARE))
    return [
        "--policy.type=fbwm",
        f"--policy.device={config.device}",
        "--policy.push_to_hub=false",
        f"--policy.base_policy_path={checkpoint}",
        f"--policy.load_base_world_model={_flag_value(load_world_model)}",
        "--policy.freeze_base_policy=true",
        # The wrapped world model is trained already (or the policy is): no warm-up without its loss.
        "--policy.wm_start_step=0",
        f"--policy.world_model_only_from_episode={demo_episodes}",
        f"--policy.scheduler_warmup_steps={warmup}",
        *(f"--policy.{name}={_flag_value(value)}" for name, value in values.items()),
    ]


def train_world_model(
    checkpoint: Path,
    dataset: tuple[str, Path | str],
    output_dir: Path,
    steps: int,
    batch_size: int,
    demo_episodes: int,
    load_world_model: bool = True,
    overrides: dict[str, Any] | None = None,
    train_flags: Sequence[str] = (),
) -> Path:
    """One frozen-policy ``lerobot-train`` run of ``checkpoint``'s world model on ``dataset`` (its first
    ``demo_episodes`` build the expert memory); returns the new checkpoint."""
    from lerobot.configs.policies import PreTrainedConfig

    config = PreTrainedConfig.from_pretrained(str(checkpoint))
    flags = [
        *world_model_training_flags(checkpoint, config, demo_episodes, steps, load_world_model, overrides),
        f"--dataset.repo_id={dataset[0]}",
        f"--dataset.root={dataset[1]}",
        "--dataset.video_backend=pyav",
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        f"--save_freq={steps}",
        f"--log_freq={max(1, steps // 10)}",
        f"--num_workers={loader_workers(steps)}",
        "--env_eval_freq=0",
        "--wandb.enable=false",
        f"--output_dir={output_dir}",
        *train_flags,
    ]
    return run_lerobot_train(flags, output_dir, loader_workers(steps))


def demo_episode_count(config: FeedbackGuidedDiffusionConfig, dataset_episodes: int) -> int:
    """Episodes of the training dataset that are demos: the expert memory's, never the rollouts'."""
    start = config.world_model_only_from_episode
    return dataset_episodes if start is None else min(start, dataset_episodes)
