"""The calibrated feedback gain: AR(1) one-step error, its minimiser, and calibration end to end."""

from __future__ import annotations

import pytest
import torch

from lerobot_fbwm.policy.feedback_gain import (
    ar1_one_step_error,
    calibrate_gain,
    one_step_errors,
    optimal_scaled_gain,
    residual_chains,
)
from lerobot_fbwm.policy.observer import FeedbackObserver, check_feedback_gain


def _ar1_chains(
    rho: float, dim: int = 3, num: int = 200, length: int = 60, seed: int = 0
) -> list[torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    noise = torch.randn(num, length, dim, generator=generator, dtype=torch.float64) * (1 - rho**2) ** 0.5
    chains = torch.zeros_like(noise)
    chains[:, 0] = torch.randn(num, dim, generator=generator, dtype=torch.float64)
    for t in range(1, length):
        chains[:, t] = rho * chains[:, t - 1] + noise[:, t]
    return list(chains)


def test_white_residual_gets_zero_gain_and_no_loss():
    result = calibrate_gain(_ar1_chains(0.0))
    assert result["scaled_gain"].abs().max() == 0
    assert result["rho"].abs().max() < 0.05
    assert result["measured_reduction"] == pytest.approx(0.0, abs=1e-9)


def test_constant_residual_approaches_the_persistent_bias_gain():
    # dt * L = 1 cancels a constant residual after one step (e_{t+1} = (1 - dt L) e_t + d).
    bias = torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64)
    result = calibrate_gain([bias.expand(40, 3).clone() for _ in range(10)])
    assert torch.allclose(result["rho"], torch.ones(3))
    assert torch.allclose(result["scaled_gain"], torch.ones(3), atol=0.01)
    assert result["measured_reduction"] > 0.9
    for rho in (0.9, 0.99, 0.999):
        assert abs(float(optimal_scaled_gain(torch.tensor([rho]))[0]) - 1) < 1.2 * (1 - rho) + 0.006


def test_ar1_error_formula_matches_the_observer_recursion():
    for rho in (0.3, 0.7, 0.9):
        chains = _ar1_chains(rho, dim=1, num=400, length=200, seed=1)
        for g in (0.2, 0.6, 1.0):
            open_loop, corrected = one_step_errors(chains, torch.tensor([g]))
            assert float(corrected / open_loop) == pytest.approx(float(ar1_one_step_error(g, rho)), rel=0.05)


def test_gain_is_zero_up_to_one_third_and_never_worse_than_open_loop():
    rho = torch.linspace(-0.5, 0.99, 60)
    gain = optimal_scaled_gain(rho)
    assert (gain[rho <= 1 / 3 - 1e-3] == 0).all() and (gain[rho > 0.4] > 0).all()
    assert (ar1_one_step_error(gain, rho.clamp(min=0)) <= 1 + 1e-9).all()
    # Persistent residuals: the measured one-step reduction is positive and close to the prediction.
    result = calibrate_gain(_ar1_chains(0.8, seed=2))
    assert result["measured_reduction"] > 0.2
    assert result["measured_reduction"] == pytest.approx(result["predicted_reduction"], abs=0.05)


def test_residual_chains_follow_episodes_and_gaps():
    residuals = torch.arange(12, dtype=torch.float32)[:, None]
    episodes = torch.tensor([0] * 7 + [1] * 5)
    available = torch.ones(12, dtype=torch.bool)
    available[4] = False
    chains = [c[:, 0].tolist() for c in residual_chains(residuals, available, episodes, stride=2)]
    # episode 0: offsets 0 (0, 2, [4 missing], 6) and 1 (1, 3, 5); episode 1: 7, 9, 11 and 8, 10.
    assert sorted(chains) == sorted([[0.0, 2.0], [1.0, 3.0, 5.0], [7.0, 9.0, 11.0], [8.0, 10.0]])


def test_zero_gain_allowed_per_dimension_all_zero_only_when_calibrated():
    assert check_feedback_gain([0.0, 0.5], 1.0).tolist() == [0.0, 0.5]
    with pytest.raises(ValueError, match="guidance=open_loop"):
        check_feedback_gain([0.0, 0.0], 1.0)
    observer = FeedbackObserver(torch.zeros(2), 1.0, 2, allow_all_zero=True)
    observer.observe(torch.ones(1, 2))
    assert observer.correction().abs().max() == 0


def test_rollout_calibration_refits_the_gain_and_gate_on_rollout_residuals():
    from types import SimpleNamespace

    from lerobot_fbwm.policy.calibration import calibrate_on_rollouts
    from lerobot_fbwm.policy.expert_memory import ExpertLatentMemory

    dim = 3
    memory = ExpertLatentMemory(dim)
    memory.set(torch.zeros(4, dim), torch.ones(dim), {"gain_source": "demo residuals of local/demos"})
    memory.set_calibration(feedback_gain_dt=torch.zeros(dim), gate_distances=torch.tensor([0.1, 0.2]))
    policy = SimpleNamespace(expert_memory=memory)
    latents = torch.tensor([[3.0, 4.0, 0.0], [0.0, 0.0, 2.0]])
    # A persistent residual in dims 0-1 (rho 0.9), white in dim 2: only dims 0-1 are fed back.
    chains = [
        torch.stack([c[:, 0], c[:, 1], w[:, 0]], -1)
        for c, w in zip(
            _ar1_chains(0.9, dim=2, num=100), _ar1_chains(0.0, dim=1, num=100, seed=3), strict=True
        )
    ]
    summary = calibrate_on_rollouts(policy, latents, chains, "100 unguided rollouts")
    gain = memory.feedback_gain_dt
    assert (gain[:2] > 0.5).all() and gain[2] == 0
    assert torch.allclose(memory.gate_distances, torch.tensor([2.0, 5.0]))
    assert memory.metadata["gain_source"] == memory.metadata["gate_source"] == "100 unguided rollouts"
    assert summary["gain"]["dims_fed_back"] == 2 and summary["gain"]["reduction"] > 0.2
    assert summary["demo_gain_reduction"] == pytest.approx(0.0, abs=1e-12)  # the demo gain was 0
    assert summary["demo_q95"] == pytest.approx(0.195) and summary["rollout_q95"] == pytest.approx(4.85)

    # Episodes shorter than two executed chunks give no residual pair: the gain stays, the gate moves.
    before = memory.feedback_gain_dt.clone()
    summary = calibrate_on_rollouts(policy, latents * 2, [torch.ones(1, dim)], "short rollouts")
    assert summary["gain"] is None and torch.equal(memory.feedback_gain_dt, before)
    assert memory.metadata["gain_source"] == (
        "100 unguided rollouts (not refitted: short rollouts ran under two executed chunks)"
    )
    assert torch.allclose(memory.gate_distances, torch.tensor([4.0, 10.0]))
    with pytest.raises(ValueError, match="non-empty"):
        calibrate_on_rollouts(policy, torch.empty(0, dim), chains, "none")
