"""The bench's training runs save the intermediate checkpoints that the rollout-data baselines roll out."""

from __future__ import annotations

import pytest
from lerobot.common.train_utils import should_save_checkpoint

from lerobot_fbwm.bench.presets import PRESETS
from lerobot_fbwm.bench.training_runs import rollout_save_freq, train_args


def _saved_steps(steps: int, save_freq: int) -> list[int]:
    """The steps lerobot-train saves a checkpoint at (every ``save_freq`` steps and the last)."""
    return [step for step in range(1, steps + 1) if should_save_checkpoint(step, save_freq, steps)]


@pytest.mark.parametrize(
    ("steps", "checkpoints", "intermediate"),
    [
        (4000, 2, [1333, 2666]),  # the regime preset: steps // k saved only 2000 before the final step
        (8000, 3, [2000, 4000, 6000]),  # the full preset: steps // k saved 7998, two steps before the end
        (1000, 1, [500]),
        (2, 2, [1]),  # fewer steps than checkpoints: every step before the last
    ],
)
def test_the_saves_before_the_final_one_are_the_requested_intermediate_checkpoints(
    steps, checkpoints, intermediate
):
    saved = _saved_steps(steps, rollout_save_freq(steps, checkpoints))
    assert saved[-1] == steps
    # The pipeline rolls out the first ``rollout_checkpoints`` saves before the final one.
    assert saved[:-1][:checkpoints] == intermediate


def test_train_args_pass_the_rollout_save_freq(tmp_path):
    preset = PRESETS["regime"]
    args = train_args(("local/demos", tmp_path), tmp_path / "train", preset.train_steps, preset)
    assert f"--save_freq={preset.train_steps // (preset.rollout_checkpoints + 1)}" in args
    assert "--save_freq=1333" in args


def test_a_training_takes_no_more_threads_than_its_process_has(monkeypatch):
    from lerobot_fbwm.bench import training

    monkeypatch.setattr(training.os, "cpu_count", lambda: 4)
    # A pytest-xdist worker (OMP_NUM_THREADS=1) keeps its one thread: two threads per worker on shared
    # cores made OpenMP spin against the other worker (a 2-step training took 87 s instead of 11 s).
    assert training.training_threads(1, 0) == 1
    # A process of its own: a core for each loader worker, the rest for torch, at least one.
    assert training.training_threads(4, 0) == 4
    assert training.training_threads(4, 2) == 2
    assert training.training_threads(4, 6) == 1
    assert training.training_threads(8, 0) == 4
