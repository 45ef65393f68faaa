"""lerobot-fbwm-check-guidance's numbers, recomputed by hand on a tiny policy and dataset (no training)."""

from __future__ import annotations

import pytest
import torch

from lerobot_fbwm.policy.calibration import encode_demonstrations, open_demo_dataset
from lerobot_fbwm.policy.controllability import action_aware_weights
from lerobot_fbwm.policy.guidance import control_energy
from lerobot_fbwm.policy.processor_fbwm import make_fbwm_pre_post_processors
from lerobot_fbwm.scripts.check_guidance import (
    OneStepError,
    check_dataset_features,
    check_guidance,
    spearman,
    verdict_text,
)
from tests.fbwm_helpers import tiny_policy


@pytest.fixture(scope="module")
def setup(state_dataset):
    policy = tiny_policy(feedback_gain=0.5)
    dataset = open_demo_dataset(*state_dataset, policy.config.n_action_steps)
    preprocessor, _ = make_fbwm_pre_post_processors(policy.config, dataset.meta.stats)
    policy.expert_memory.set_calibration(gate_distances=torch.linspace(0.5, 2.5, 21))
    return policy, dataset, preprocessor


def test_the_numbers_match_a_direct_computation(setup):
    policy, dataset, preprocessor = setup
    check = check_guidance(policy, dataset, preprocessor, gate_quantile=0.5, min_reduction=0.05)
    latents, chunks, valid, episodes = encode_demonstrations(policy, dataset, preprocessor, 256)
    stride = policy.config.n_action_steps  # 4; episodes of 30 frames, 4 of them
    assert (check.episodes, check.frames) == (4, 120)

    # Open loop: every frame whose executed chunk is unpadded and whose z_{t+4} lies in its episode.
    index = torch.arange(len(latents))
    following = (index + stride).clamp(max=len(latents) - 1)
    has_next = valid & (index + stride < len(latents)) & (episodes[following] == episodes)
    with torch.no_grad():
        residual = latents[following] - policy.world_model(latents, chunks)
    assert check.with_gain.chunks == int(has_next.sum())
    assert check.with_gain.open_loop == pytest.approx(float(residual[has_next].pow(2).mean()), rel=1e-5)

    # With feedback: the observer's residual e_{t+1} = (1 - g) e_t + d_t along frames 4 apart.
    g, corrected = 0.5, []
    for episode in range(4):
        for offset in range(stride):
            rows = [i for i in range(episode * 30 + offset, (episode + 1) * 30, stride) if has_next[i]]
            e = torch.zeros(latents.shape[1])
            for i in rows:
                corrected.append(residual[i] - g * e)
                e = (1 - g) * e + residual[i]
    feedback = float(torch.stack(corrected).pow(2).mean())
    assert check.with_gain.feedback == pytest.approx(feedback, rel=1e-5)
    assert check.with_gain.reduction == pytest.approx(1 - feedback / check.with_gain.open_loop, rel=1e-5)
    assert check.gain == "feedback_gain=0.5"
    assert check.with_fitted_gain is not None and check.with_fitted_gain.chunks == check.with_gain.chunks

    # The gate: chunk starts (every 4th frame of an episode) beyond the median stored distance (1.5).
    starts = [e * 30 + k for e in range(4) for k in range(0, 30, stride)]
    distance = policy.expert_memory.nearest_distance(latents[starts])
    assert check.chunk_starts == len(starts) and check.gate_threshold == pytest.approx(1.5)
    assert check.gate_active_share == pytest.approx(float((distance > 1.5).float().mean()))

    # The energy of the executed chunks and of the states they reached.
    scored = [i for i in starts if has_next[i]]
    weights = action_aware_weights(policy.expert_memory.controllability, policy.config.action_aware_beta)
    with torch.no_grad():
        energy = control_energy(
            policy.world_model(latents[scored], chunks[scored]), policy.expert_memory, weights
        )
    reached = control_energy(latents[[i + stride for i in scored]], policy.expert_memory, weights)
    assert check.energy_median == pytest.approx(float(energy.median()), rel=1e-5)
    assert check.reached_energy_median == pytest.approx(float(reached.median()), rel=1e-5)
    assert check.energy_rank_correlation == pytest.approx(spearman(energy, reached))
    assert check.worth_trying == (check.with_gain.reduction >= 0.05)


def test_a_calibrated_gain_is_read_from_the_memory(setup):
    policy, dataset, preprocessor = setup
    policy.configure_guidance(feedback_gain="calibrated")
    try:
        dims = policy.config.latent_dim
        policy.expert_memory.set_calibration(feedback_gain_dt=torch.zeros(dims))
        check = check_guidance(policy, dataset, preprocessor)
    finally:
        policy.configure_guidance(feedback_gain=0.5)
    assert check.gain.startswith("calibrated")
    assert check.with_gain.reduction == pytest.approx(0.0, abs=1e-9)  # a zero gain corrects nothing
    assert not check.worth_trying and "keep --policy.guidance=off" in check.verdict
    assert check.gate_quantile == 0.95  # the checkpoint sets no gate quantile


def test_spearman_on_hand_cases():
    assert spearman(
        torch.tensor([1.0, 2.0, 3.0, 4.0]), torch.tensor([10.0, 20.0, 30.0, 40.0])
    ) == pytest.approx(1)
    assert spearman(torch.tensor([1.0, 2.0, 3.0]), torch.tensor([3.0, 2.0, 1.0])) == pytest.approx(-1)
    assert spearman(torch.tensor([1.0, 2.0]), torch.tensor([1.0, 2.0])) is None


def test_verdicts():
    good, bad = OneStepError(10, 1.0, 0.8, 0.2), OneStepError(10, 1.0, 1.1, -0.1)
    worth, text = verdict_text(good, "feedback_gain=0.5", None, 0.05)
    assert worth and "lowers the one-step latent error by 20%" in text and "guidance=feedback" in text
    worth, text = verdict_text(bad, "feedback_gain=0.5", good, 0.05)
    assert (
        not worth
        and "raises it by 10.0%" in text
        and "fitted on half of these episodes lowers it by 20%" in text
    )
    worth, text = verdict_text(OneStepError(10, 1.0, None, None), "calibrated (none stored)", good, 0.05)
    assert worth and "a fitted gain" in text
    worth, text = verdict_text(OneStepError(10, 1.0, 0.98, 0.02), "feedback_gain=0.5", None, 0.05)
    assert not worth and "only 2.0%" in text and "the bar is 5%" in text


def test_a_dataset_without_the_checkpoints_features_is_refused(setup):
    policy = setup[0]
    features = {
        "observation.state": {"shape": [4]},
        "observation.environment_state": {"shape": [2]},
        "action": {"shape": [4]},
    }
    check_dataset_features(policy.config, features)
    with pytest.raises(ValueError, match="no `observation.environment_state`"):
        check_dataset_features(policy.config, {k: v for k, v in features.items() if "environment" not in k})
    with pytest.raises(ValueError, match=r"`action` has shape \(3,\) in the dataset but \(4,\)"):
        check_dataset_features(policy.config, {**features, "action": {"shape": [3]}})
