"""In-process ``lerobot-train`` runs: the bench's trainings and the online world-model rounds."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import torch


def loader_workers(steps: int) -> int:
    """One loader worker overlaps data loading with compute; tiny runs skip its start-up."""
    return 1 if steps >= 500 else 0


def run_lerobot_train(args: list[str], output_dir: Path, workers: int) -> Path:
    """``lerobot-train <args>`` in process (the config parsed from the flags, ``--output_dir`` among them);
    ``workers``: its ``--num_workers``. Returns the last checkpoint's ``pretrained_model``."""
    import draccus
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.scripts.lerobot_train import train
    from lerobot.utils.import_utils import register_third_party_plugins

    # What lerobot-train's main() does first: plugin discovery, so --policy.type=fbwm resolves.
    register_third_party_plugins()
    if output_dir.exists():  # a run interrupted before its stage finished: lerobot-train refuses to reuse it
        shutil.rmtree(output_dir)
    cfg = draccus.parse(TrainPipelineConfig, args=args)
    # The loader worker takes a core: with torch's default one thread per core the two fight, and
    # OpenMP's spinning made the update 2x slower (2 cores, 1 worker: 0.41-0.46 s vs 0.19 s per update,
    # 200 steps in 130 s vs 91 s).
    threads = torch.get_num_threads()
    torch.set_num_threads(max(1, (os.cpu_count() or 1) - workers))
    try:
        # parser.wrap passes a parsed config through; validate() still reads --policy.path from sys.argv,
        # which the bench's own command line never holds.
        train(cfg)
    finally:
        torch.set_num_threads(threads)
    return output_dir / "checkpoints" / "last" / "pretrained_model"
