"""The scripts' CLIs (lerobot-fbwm-calibrate, -check-guidance, -online-wm) on an untrained tiny checkpoint:
no lerobot-train run, so they stay in the fast loop (tests/policy/test_own_dataset.py and tests/bench/test_online_wm.py
run them after training)."""

from __future__ import annotations

import json

import pytest

from lerobot_fbwm.policy.calibration import open_demo_dataset
from lerobot_fbwm.policy.expert_memory import EXPERT_MEMORY_FILE
from lerobot_fbwm.policy.modeling_fbwm import FeedbackGuidedDiffusionPolicy
from lerobot_fbwm.policy.processor_fbwm import make_fbwm_pre_post_processors
from tests.fbwm_helpers import run_cli, tiny_policy


@pytest.fixture
def checkpoint(state_dataset, tmp_path):
    """A saved tiny fbwm with its processors and no expert memory, as a checkpoint directory."""
    policy = tiny_policy(memory_size=0)
    directory = tmp_path / "pretrained_model"
    policy.save_pretrained(directory)
    stats = open_demo_dataset(*state_dataset, policy.config.n_action_steps).meta.stats
    for pipeline in make_fbwm_pre_post_processors(policy.config, stats):
        pipeline.save_pretrained(directory)
    assert not (directory / EXPERT_MEMORY_FILE).exists()
    return directory


def test_calibrate_writes_the_memory_then_check_guidance_reads_it(
    checkpoint, state_dataset, tmp_path, capsys
):
    from lerobot_fbwm.scripts import calibrate, check_guidance

    repo_id, root = state_dataset
    dataset_flags = [f"--dataset.repo_id={repo_id}", f"--dataset.root={root}"]
    run_cli(calibrate.main, ["lerobot-fbwm-calibrate", f"--policy.path={checkpoint}", *dataset_flags])
    assert "120 expert latents from 4 episodes of local/fbwm_state" in capsys.readouterr().out
    policy = FeedbackGuidedDiffusionPolicy.from_pretrained(checkpoint)
    memory = policy.expert_memory
    assert len(memory) == 120 and memory.metadata["dataset_repo_id"] == repo_id
    assert memory.gate_distances.numel() > 0 and memory.feedback_gain_dt.numel() == policy.config.latent_dim

    report = tmp_path / "check.json"
    argv = ["lerobot-fbwm-check-guidance", f"--policy.path={checkpoint}", *dataset_flags]
    run_cli(check_guidance.main, [*argv, "--policy.feedback_gain=0.3", f"--json_path={report}"])
    out = capsys.readouterr().out
    numbers = json.loads(report.read_text())
    assert numbers["gain"] == "feedback_gain=0.3" and numbers["frames"] == 120
    assert numbers["gate_quantile"] == 0.95 and numbers["gate_threshold"] == pytest.approx(
        memory.gate_threshold(0.95)
    )
    assert f"verdict: {numbers['verdict']}" in out


def _refusal(main, argv: list[str]) -> str:
    """The error a CLI stops with (draccus wraps the config's own ValueError: both messages)."""
    with pytest.raises(Exception) as caught:  # noqa: B017 (the message is checked below)
        run_cli(main, argv)
    return f"{caught.value} {caught.value.__cause__}"


def test_the_commands_refuse_what_they_cannot_use(checkpoint, state_dataset):
    from lerobot_fbwm.scripts import calibrate, check_guidance

    repo_id, root = state_dataset
    dataset_flags = [f"--dataset.repo_id={repo_id}", f"--dataset.root={root}"]
    check = ["lerobot-fbwm-check-guidance", *dataset_flags]
    assert "needs --policy.path" in _refusal(check_guidance.main, check)
    with_path = [*check, f"--policy.path={checkpoint}"]
    assert "--gate_quantile must lie in (0, 1)" in _refusal(
        check_guidance.main, [*with_path, "--gate_quantile=1.5"]
    )
    # Not calibrated yet: the gate and the energy need the expert memory.
    assert "has no expert memory" in _refusal(check_guidance.main, with_path)
    assert "needs --policy.path" in _refusal(calibrate.main, ["lerobot-fbwm-calibrate", *dataset_flags])


def test_online_wm_cli_refuses_what_it_cannot_run_and_prints_its_rounds(
    checkpoint, state_dataset, tmp_path, capsys
):
    from lerobot_fbwm.scripts import online_wm

    repo_id, root = state_dataset
    base = ["lerobot-fbwm-online-wm", f"--dataset.repo_id={repo_id}", f"--dataset.root={root}"]
    base.append(f"--output_dir={tmp_path / 'online'}")
    assert "needs --policy.path" in _refusal(online_wm.main, base)
    with_path = [*base, f"--policy.path={checkpoint}"]
    assert "Pass either --env.*" in _refusal(online_wm.main, with_path)
    recorded = [*with_path, f"--recorded.repo_id={repo_id}", f"--recorded.root={root}"]
    assert "A recorded dataset is one round" in _refusal(online_wm.main, [*recorded, "--rounds=2"])

    rounds = [
        {"rollouts": {"episodes": 4, "success_rate": 0.5}, "wm_error_before": 0.2, "wm_error_after": 0.1}
    ]
    online_wm.print_rounds({"rounds": rounds, "checkpoint": "ckpt"})
    out = capsys.readouterr().out.splitlines()
    assert out[1].split() == ["1", "4", "0.50", "0.2000", "0.1000"] and out[2] == "final checkpoint: ckpt"
