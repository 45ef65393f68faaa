"""`lerobot-train --policy.type=fbwm` under DDP: two CPU processes (gloo), launched with torchrun.

`accelerate launch --cpu --num_processes=2` starts a single process on CPU, so the test launches
LeRobot's unmodified `lerobot-train` script with `torchrun`, which sets the environment accelerate reads.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from lerobot.policies import make_pre_post_processors
from safetensors.torch import load_file

from lerobot_fbwm.policy.calibration import open_demo_dataset
from lerobot_fbwm.policy.expert_memory import EXPERT_MEMORY_FILE
from lerobot_fbwm.policy.modeling_fbwm import FeedbackGuidedDiffusionPolicy
from tests.fbwm_helpers import (
    TINY_POLICY_FLAGS,
    TINY_TRAIN_FLAGS,
    diffusion_flags,
    observation,
    pretrained_dir,
    train_tiny,
)

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not torch.distributed.is_gloo_available(), reason="needs torch.distributed gloo"),
]
PROCESSES, BATCH, STEPS = 2, 2, 4
LEROBOT_TRAIN = Path(sys.executable).with_name("lerobot-train")


def _torchrun_train(dataset: tuple[str, str], output_dir: Path, extra: list[str]) -> str:
    """`torchrun --nproc_per_node=2 lerobot-train --policy.type=fbwm ...`; returns the logs."""
    repo_id, root = dataset
    command = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        f"--nproc_per_node={PROCESSES}",
        str(LEROBOT_TRAIN),
        "--policy.type=fbwm",
        *TINY_POLICY_FLAGS,
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}",
        *TINY_TRAIN_FLAGS,
        f"--batch_size={BATCH}",
        f"--steps={STEPS}",
        f"--save_freq={STEPS}",
        f"--output_dir={output_dir}",
        *extra,
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    logs = done.stdout + done.stderr
    assert done.returncode == 0, logs[-4000:]
    return logs


def _memory_tensors(policy: FeedbackGuidedDiffusionPolicy, directory: Path) -> dict[str, torch.Tensor]:
    directory.mkdir(parents=True, exist_ok=True)
    return load_file(str(policy.expert_memory.save(directory)))


def _single_process_rebuild(checkpoint: Path, dataset: tuple[str, str], tmp: Path):
    """The same weights in one process, with the memory and weights rebuilt here from the demos."""
    policy = FeedbackGuidedDiffusionPolicy.from_pretrained(checkpoint)
    preprocessor, _ = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    policy.calibrate(open_demo_dataset(*dataset, policy.config.n_action_steps), preprocessor)
    return policy, _memory_tensors(policy, tmp)


def _first_action(policy: FeedbackGuidedDiffusionPolicy) -> torch.Tensor:
    policy.eval().reset()
    noise = torch.randn(1, policy.config.horizon, 4, generator=torch.Generator().manual_seed(0))
    torch.manual_seed(0)  # the DDPM sampler draws its posterior noise from the global generator
    with torch.inference_mode():
        return policy.select_action(observation(batch_size=1), noise=noise)


def _check_memory_matches_a_single_process_build(checkpoint: Path, dataset, tmp_path: Path) -> None:
    saved = FeedbackGuidedDiffusionPolicy.from_pretrained(checkpoint)
    saved_tensors = load_file(str(checkpoint / EXPERT_MEMORY_FILE))
    rebuilt, rebuilt_tensors = _single_process_rebuild(checkpoint, dataset, tmp_path / "rebuilt")
    assert saved_tensors.keys() == rebuilt_tensors.keys()
    for key, value in saved_tensors.items():
        torch.testing.assert_close(value, rebuilt_tensors[key], msg=key)
    # Every frame of the 4 x 30-frame dataset, once: the memory was built on one process only.
    assert len(saved.expert_memory) == 120
    torch.testing.assert_close(_first_action(saved), _first_action(rebuilt))


def test_two_process_training_of_a_fresh_fbwm(state_dataset, tmp_path):
    # wm_start_step: the world model gets no gradient in the first steps (DDP must allow unused params).
    logs = _torchrun_train(state_dataset, tmp_path / "ddp", ["--policy.wm_start_step=2"])
    assert f"Effective batch size: {BATCH} x {PROCESSES} = {BATCH * PROCESSES}" in logs
    checkpoint = pretrained_dir(tmp_path / "ddp")
    policy = FeedbackGuidedDiffusionPolicy.from_pretrained(checkpoint)
    assert int(policy.train_step) == STEPS
    assert all(not key.startswith("module.") for key in load_file(str(checkpoint / "model.safetensors")))
    _check_memory_matches_a_single_process_build(checkpoint, state_dataset, tmp_path)


def test_two_process_training_around_a_frozen_diffusion_checkpoint(state_dataset, tmp_path):
    base = train_tiny(state_dataset, tmp_path / "base", 2, "diffusion", diffusion_flags())
    _torchrun_train(state_dataset, tmp_path / "ddp", [f"--policy.base_policy_path={base}"])
    checkpoint = pretrained_dir(tmp_path / "ddp")
    base_weights = load_file(str(base / "model.safetensors"))
    weights = load_file(str(checkpoint / "model.safetensors"))
    diffusion_keys = [k for k in base_weights if k.startswith("diffusion.")]
    assert diffusion_keys and all(torch.equal(base_weights[k], weights[k]) for k in diffusion_keys)
    _check_memory_matches_a_single_process_build(checkpoint, state_dataset, tmp_path)
