"""Online world modelling (``lerobot-fbwm-online-wm``): guided rollouts, then a frozen-policy fine-tune of
the world model on them, round after round."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from lerobot_fbwm.bench.studies.online_world_model import (
    check_round_counts,
    rollout_envs,
    run_online_rounds,
    world_model_error,
)
from lerobot_fbwm.bench.training import demo_episode_count, world_model_training_flags

EPISODES, STEPS = 2, 40
GUIDED = {  # the deployable ranking: 1 sample + 2 noisy copies, ranked by the learned energy
    "guidance": "feedback",
    "guidance_form": "step",
    "guidance_step": 0.0,
    "num_candidates": 3,
    "candidate_noise": 0.2,
}


def _env(joint_noise_std: float = 0.1):
    from lerobot_fbwm.sim.envs.configs import R1LiteSimEnvConfig

    return R1LiteSimEnvConfig(task="pick_place", joint_noise_std=joint_noise_std, episode_length=30)


def _weights(checkpoint: str | Path, prefix: str) -> dict[str, torch.Tensor]:
    return {
        k: v
        for k, v in load_file(str(Path(checkpoint) / "model.safetensors")).items()
        if k.startswith(prefix)
    }


@pytest.fixture(scope="module")
def two_rounds(sim_checkpoints, tmp_path_factory):
    run = sim_checkpoints[("r1lite_sim", "pick_place")]
    output = tmp_path_factory.mktemp("online_wm")
    result = run_online_rounds(
        Path(run["checkpoint"]),
        (run["repo_id"], Path(run["root"])),
        _env(),
        GUIDED,
        output,
        rounds=2,
        episodes=EPISODES,
        steps=STEPS,
        batch_size=8,
        first_seed=60_000,
        unperturbed_share=0.5,
        rollout_batch_size=2,
        progress=False,
    )
    return run, output, result


def test_each_round_adds_its_guided_rollouts_and_lowers_the_world_model_error_on_them(two_rounds):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    run, output, result = two_rounds
    demos = LeRobotDataset(run["repo_id"], root=run["root"]).num_episodes
    assert len(result["rounds"]) == 2
    for index, summary in enumerate(result["rounds"], start=1):
        rollouts = summary["rollouts"]
        assert rollouts["episodes"] == EPISODES and rollouts["frames"] >= EPISODES
        recorded = LeRobotDataset(rollouts["repo_id"], root=rollouts["root"])
        assert recorded.num_episodes == EPISODES and recorded.num_frames == rollouts["frames"]
        # The merged training set: the original episodes, then every round's rollouts so far.
        merged = LeRobotDataset(summary["data"]["repo_id"], root=summary["data"]["root"])
        assert merged.num_episodes == demos + index * EPISODES == summary["data"]["episodes"]
        assert summary["demo_episodes"] == demos
        assert summary["wm_error_after"] < summary["wm_error_before"], summary
    # The next round rolls out the previous round's checkpoint: its error before is measured on it.
    first, second = result["rounds"]
    again = world_model_error(
        Path(first["checkpoint"]), second["rollouts"]["repo_id"], second["rollouts"]["root"]
    )
    assert again == pytest.approx(second["wm_error_before"], rel=1e-5)
    assert json.loads((output / "online_wm.json").read_text())["checkpoint"] == result["checkpoint"]


def test_the_policy_stays_frozen_and_the_memory_stays_the_demos(two_rounds):
    from lerobot_fbwm.policy.modeling_fbwm import FeedbackGuidedDiffusionPolicy

    run, _, result = two_rounds
    start, final = run["checkpoint"], result["checkpoint"]
    before, after = _weights(start, "diffusion."), _weights(final, "diffusion.")
    assert before.keys() == after.keys() and all(torch.equal(before[k], after[k]) for k in before)
    wm_before, wm_after = _weights(start, "world_model."), _weights(final, "world_model.")
    assert any(not torch.equal(wm_before[k], wm_after[k]) for k in wm_before)
    original = FeedbackGuidedDiffusionPolicy.from_pretrained(start)
    tuned = FeedbackGuidedDiffusionPolicy.from_pretrained(final)
    # Same demo latents (the encoder is frozen and the rollouts stay out of the memory).
    assert len(tuned.expert_memory) == len(original.expert_memory)
    assert torch.allclose(tuned.expert_memory.latents, original.expert_memory.latents, atol=1e-5)
    # The fine-tuned checkpoint keeps the start's settings, the shipped guidance default included.
    for name in ("wm_dim", "wm_depth", "n_action_steps", "horizon", "guidance", "num_inference_steps"):
        assert getattr(tuned.config, name) == getattr(original.config, name), name


def test_the_cli_fine_tunes_on_rollouts_recorded_elsewhere(two_rounds, tmp_path):
    from lerobot_fbwm.scripts import online_wm
    from tests.fbwm_helpers import run_cli

    run, _, result = two_rounds
    recorded = result["rounds"][0]["rollouts"]
    run_cli(
        online_wm.main,
        [
            "lerobot-fbwm-online-wm",
            f"--policy.path={run['checkpoint']}",
            f"--dataset.repo_id={run['repo_id']}",
            f"--dataset.root={run['root']}",
            f"--recorded.repo_id={recorded['repo_id']}",
            f"--recorded.root={recorded['root']}",
            "--rounds=1",
            f"--steps={STEPS}",
            "--batch_size=8",
            f"--output_dir={tmp_path / 'out'}",
        ],
    )
    summary = json.loads((tmp_path / "out" / "online_wm.json").read_text())["rounds"][0]
    assert summary["wm_error_after"] < summary["wm_error_before"]
    assert Path(summary["checkpoint"], "model.safetensors").is_file()


def test_round_settings_and_training_flags(tmp_path):
    # A unit test of the flag building: the config alone, no trained checkpoint (the tests above train).
    from tests.fbwm_helpers import tiny_config

    with pytest.raises(ValueError, match="--rounds, --episodes and --steps"):
        check_round_counts(0, 1, 1, 0.0)
    with pytest.raises(ValueError, match="unperturbed_share"):
        check_round_counts(1, 1, 1, 1.5)
    parts = rollout_envs(_env(0.1), list(range(10)), 0.3)
    assert [(p[0].joint_noise_std, p[1]) for p in parts] == [(0.0, [0, 1, 2]), (0.1, list(range(3, 10)))]
    checkpoint = tmp_path / "pretrained_model"
    config = tiny_config()
    flags = world_model_training_flags(checkpoint, config, 2, 200)
    assert "--policy.freeze_base_policy=true" in flags and "--policy.load_base_world_model=true" in flags
    assert f"--policy.base_policy_path={checkpoint}" in flags
    assert "--policy.world_model_only_from_episode=2" in flags and "--policy.wm_start_step=0" in flags
    assert f"--policy.wm_dim={config.wm_dim}" in flags and f"--policy.horizon={config.horizon}" in flags
    assert "--policy.scheduler_warmup_steps=20" in flags
    config.world_model_only_from_episode = 5
    assert demo_episode_count(config, 12) == 5
    config.world_model_only_from_episode = None
    assert demo_episode_count(config, 12) == 12
