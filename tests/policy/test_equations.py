"""Every equation of docs/method.md, pinned against hand computations."""

from __future__ import annotations

import pytest
import torch

from lerobot_fbwm.policy.controllability import (
    action_aware_weights,
    controllability_weights,
    normalize_weights,
    uniformly_spaced_indices,
)
from lerobot_fbwm.policy.expert_memory import ExpertLatentMemory
from lerobot_fbwm.policy.guidance import control_energy
from lerobot_fbwm.policy.observer import FeedbackObserver, check_feedback_gain
from lerobot_fbwm.policy.world_model import LatentWorldModel


def test_observer_first_observation_sets_belief_and_zero_residual():
    observer = FeedbackObserver(0.5, 1.0, latent_dim=3, record=True)
    z0 = torch.tensor([[1.0, 2.0, 3.0], [0.0, -1.0, 4.0]])
    residual = observer.observe(z0)
    assert torch.equal(observer.belief, z0)
    assert torch.equal(residual, torch.zeros(2, 3))


def test_observer_update_and_residual_match_method_equations():
    gain, dt = torch.tensor([0.5, 0.25]), 0.8
    observer = FeedbackObserver(gain.tolist(), dt, latent_dim=2, record=True)
    z0 = torch.tensor([[1.0, -1.0]])
    observer.observe(z0)
    f0 = torch.tensor([[1.5, -0.5]])  # f(z_0, A_0)
    observer.advance(z0, f0)
    # e_0 = 0 so z_bar_1 = z_bar_0 + dt * (f0 - z0) / dt = f0
    assert torch.allclose(observer.belief, f0)
    z1 = torch.tensor([[1.7, -0.2]])
    e1 = observer.observe(z1)
    assert torch.allclose(e1, z1 - f0)
    # Corrected prediction z_fb = f(z_1, A) + dt L e_1.
    f1 = torch.tensor([[2.0, 0.0]])
    assert torch.allclose(observer.corrected_prediction(f1), f1 + dt * gain * e1)
    # Belief update with v_hat = (f1 - z1)/dt + L e1:  z_bar_2 = z_bar_1 + dt * v_hat.
    observer.advance(z1, f1)
    expected = f0 + dt * ((f1 - z1) / dt + gain * e1)
    assert torch.allclose(observer.belief, expected)
    # Error dynamics: e_2 = (I - dt L) e_1 + d_1 with d_1 = z_2 - f(z_1, A_1).
    z2 = torch.tensor([[2.4, 0.1]])
    e2 = observer.observe(z2)
    assert torch.allclose(e2, (1 - dt * gain) * e1 + (z2 - f1), atol=1e-6)


def _run_constant_residual(gain: float, dt: float, residual: torch.Tensor, steps: int):
    """z_{t+1} = f(z_t, A_t) + d: a world model that is always off by the same d."""
    observer = FeedbackObserver(gain, dt, latent_dim=residual.numel(), record=True)
    z = torch.zeros(1, residual.numel())
    observer.observe(z)
    for _ in range(steps):
        prediction = z + 0.1  # f(z_t, A_t)
        observer.advance(z, prediction)
        z = prediction + residual
        observer.observe(z)
    return observer


def test_constant_residual_corrected_error_vanishes_open_loop_error_stays():
    d = torch.tensor([0.3, -0.2, 0.05])
    observer = _run_constant_residual(gain=0.6, dt=1.0, residual=d, steps=60)
    errors = observer.prediction_errors()
    assert errors["feedback_mse"].shape == (60, 1)
    assert errors["feedback_mse"][-1].item() < 1e-10
    assert errors["open_loop_mse"][-1].item() == pytest.approx((d**2).mean().item(), rel=1e-5)
    assert errors["feedback_mse"][0].item() == pytest.approx(errors["open_loop_mse"][0].item())
    # e_t -> (dt L)^-1 d
    assert torch.allclose(observer.residual[0], d / 0.6, atol=1e-5)


def test_rollout_errors_open_loop_belief_accumulates_feedback_belief_stays_bounded():
    """Open-loop belief (L = 0) error after k steps is k * d; the feedback belief error is e_k."""
    d = torch.tensor([0.3, -0.2, 0.05])
    observer = _run_constant_residual(gain=0.6, dt=1.0, residual=d, steps=40)
    errors = observer.prediction_errors()
    rollout_open, rollout_fb = errors["open_loop_rollout_mse"][:, 0], errors["feedback_rollout_mse"][:, 0]
    steps = torch.arange(1, 41, dtype=torch.float32)
    assert torch.allclose(rollout_open, steps**2 * (d**2).mean(), rtol=1e-4)  # ||k d||^2 / D
    assert rollout_fb[0].item() == pytest.approx(rollout_open[0].item())  # e_0 = 0: same first step
    # e_k -> (dt L)^-1 d, so the feedback belief error converges to ||d / 0.6||^2 / D.
    assert rollout_fb[-1].item() == pytest.approx(((d / 0.6) ** 2).mean().item(), rel=1e-4)
    assert torch.allclose(observer.history["feedback_belief"][-1], observer.belief)
    assert torch.allclose(observer.history["open_loop_belief"][-1], observer.open_loop_belief)
    # The rollout error of the belief equals the residual the observer carries.
    assert rollout_fb[-1].item() == pytest.approx((observer.residual**2).mean().item())


@pytest.mark.parametrize("gain", [0.2, 0.5, 1.0])
def test_residual_bound_gamma_over_lambda_min(gain):
    """With ||Delta|| <= gamma (velocity residual, d = dt*Delta), lim ||e|| <= gamma / lambda_min(L)."""
    dt, gamma = 0.5, 0.4
    generator = torch.Generator().manual_seed(0)
    observer = FeedbackObserver(gain, dt, latent_dim=2, record=True)
    z = torch.zeros(1, 2)
    observer.observe(z)
    worst = 0.0
    for step in range(400):
        delta = torch.randn(1, 2, generator=generator)
        delta = gamma * delta / delta.norm() * torch.rand(1, generator=generator)
        prediction = z + 0.05
        observer.advance(z, prediction)
        z = prediction + dt * delta
        observer.observe(z)
        if step > 300:
            worst = max(worst, observer.residual.norm().item())
    assert worst <= gamma / gain + 1e-6
    assert worst > 0.05 * gamma / gain  # the bound is not vacuous for this disturbance


@pytest.mark.parametrize(("gain", "dt"), [(2.0, 1.0), (0.0, 1.0), (-0.1, 1.0), (1.0, 2.5), ([0.5, 4.0], 0.5)])
def test_unstable_gains_refused(gain, dt):
    with pytest.raises(ValueError, match="spectral radius"):
        check_feedback_gain(gain, dt)


def test_stable_gain_accepted_and_per_dimension_length_checked():
    assert check_feedback_gain([0.5, 1.5], 1.0).tolist() == [0.5, 1.5]
    with pytest.raises(ValueError, match="one per latent dimension"):
        check_feedback_gain([0.5, 0.5, 0.5], 1.0, latent_dim=2)
    with pytest.raises(ValueError, match="feedback_dt"):
        check_feedback_gain(0.5, 0.0)


def test_config_refuses_unstable_gain_and_bad_beta_and_steps():
    from tests.fbwm_helpers import tiny_config

    with pytest.raises(ValueError, match="spectral radius"):
        tiny_config(feedback_gain=2.5)
    with pytest.raises(ValueError, match=r"beta\) must lie in \[0, 1\]"):
        tiny_config(action_aware_beta=1.5)
    with pytest.raises(ValueError, match="guided_denoising_steps"):
        tiny_config(guided_denoising_steps=11)  # 10 denoising steps
    with pytest.raises(ValueError, match="guidance"):
        tiny_config(guidance="closed_loop")


def test_weights_formula_hand_computed():
    # A "world model" that is linear in the action: f(z, a) = z + [2 a_0, 0.5 a_0, 0].
    class Linear(LatentWorldModel):
        def forward(self, latent, actions):
            a = actions[..., 0, 0]
            return latent + torch.stack([2 * a, 0.5 * a, torch.zeros_like(a)], dim=-1)

    model = Linear(latent_dim=3, action_dim=1, chunk_length=1)
    states = torch.zeros(5, 3)
    chunks = torch.tensor([-1.0, 1.0]).reshape(2, 1, 1)  # Var(a) = 1 (population)
    raw = controllability_weights(model, states, chunks)
    assert torch.allclose(raw, torch.tensor([4.0, 0.25, 0.0]))
    mean = (4.0 + 0.25) / 3
    assert torch.allclose(normalize_weights(raw), torch.tensor([4.0, 0.25, 0.0]) / (mean + 1e-8))
    beta = 0.5
    expected = 1 + beta * (torch.tensor([4.0, 0.25, 0.0]) / (mean + 1e-8) - 1)
    assert torch.allclose(action_aware_weights(raw, beta), expected)
    assert torch.equal(action_aware_weights(raw, 0.0), torch.ones(3))


def test_uniformly_spaced_indices():
    assert uniformly_spaced_indices(10, 3).tolist() == [0, 4, 9]  # linspace(0, 9, 3) = 0, 4.5, 9
    assert uniformly_spaced_indices(3, 200).tolist() == [0, 1, 2]


def test_nearest_neighbour_matches_brute_force():
    generator = torch.Generator().manual_seed(0)
    memory = ExpertLatentMemory(latent_dim=16)
    latents = torch.randn(5000, 16, generator=generator)
    memory.set(latents, torch.ones(16))
    queries = torch.randn(7, 3, 16, generator=generator)
    indices, nearest = memory.nearest(queries)
    brute = torch.cdist(queries.reshape(-1, 16).double(), latents.double()).argmin(-1).reshape(7, 3)
    assert torch.equal(indices, brute)
    assert torch.equal(nearest, latents[brute])


def test_control_energy_is_weighted_distance_to_nearest():
    memory = ExpertLatentMemory(latent_dim=2)
    memory.set(torch.tensor([[0.0, 0.0], [10.0, 10.0]]), torch.ones(2))
    prediction = torch.tensor([[1.0, 2.0], [9.0, 12.0]], requires_grad=True)
    weights = torch.tensor([3.0, 0.5])
    energy = control_energy(prediction, memory, weights)
    assert torch.allclose(energy, torch.tensor([3 * 1 + 0.5 * 4, 3 * 1 + 0.5 * 4.0]))
    (gradient,) = torch.autograd.grad(energy.sum(), prediction)
    assert torch.allclose(gradient, torch.tensor([[6.0, 2.0], [-6.0, 2.0]]))


def test_world_model_rejects_a_chunk_of_the_wrong_length():
    model = LatentWorldModel(latent_dim=3, action_dim=2, chunk_length=4, width=16, heads=2, depth=1)
    with pytest.raises(ValueError, match="action chunks of shape"):
        model(torch.randn(5, 3), torch.randn(5, 3, 2))
