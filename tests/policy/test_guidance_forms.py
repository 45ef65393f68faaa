"""Guidance forms, the belief variant, sample-and-rank and the OOD gate (docs/method.md)."""

from __future__ import annotations

import pytest
import torch

from lerobot_fbwm.policy.calibration import held_out_distances
from lerobot_fbwm.policy.expert_memory import ExpertLatentMemory
from tests.fbwm_helpers import last_action_of_two_chunks, observation, tiny_policy

BATCH = 4
# The bench's sampler (deterministic DDIM); tests that need DDPM's noise seed it.
DDIM = {"noise_scheduler_type": "DDIM", "num_inference_steps": 10}


def _first_chunk(policy, noise: torch.Tensor, **fields) -> tuple[torch.Tensor, torch.Tensor]:
    """The first executed chunk (normalised actions) and its energy, from a fresh episode."""
    for key, value in fields.items():
        setattr(policy.config, key, value)
    policy.reset()
    obs = observation(batch_size=BATCH)
    torch.manual_seed(0)  # DDPM draws noise at every step
    with torch.inference_mode():
        batch = {k: torch.stack([v, v], dim=1) for k, v in obs.items()}  # n_obs_steps = 2 equal frames
        cond = policy.diffusion._prepare_global_conditioning(batch)
        actions = policy.diffusion.conditional_sample(BATCH, cond, noise=noise.clone())
    guide = policy.guide
    return guide.executed_chunk(actions), guide.last_chunk_energy.clone()


@pytest.fixture(params=["DDIM", "DDPM"])
def policy_and_noise(request):
    policy = tiny_policy(seed=2, noise_scheduler_type=request.param)
    noise = torch.randn(BATCH, policy.config.horizon, 4, generator=torch.Generator().manual_seed(5))
    return policy, noise


@pytest.mark.parametrize(
    ("form", "strength_field", "strengths"),
    [("score", "guidance_scale", [1.0, 2.0, 4.0]), ("step", "guidance_step", [0.05, 0.1, 0.2, 0.4])],
)
def test_each_form_moves_the_chunk_monotonically_and_lowers_the_energy(
    policy_and_noise, form, strength_field, strengths
):
    policy, noise = policy_and_noise
    off, off_energy = _first_chunk(policy, noise, guidance="off")
    changes = []
    for strength in strengths:
        guided, energy = _first_chunk(
            policy, noise, guidance="feedback", guidance_form=form, **{strength_field: strength}
        )
        changes.append(float((guided - off).abs().mean()))
        assert energy.mean() < off_energy.mean(), (form, strength, energy, off_energy)
    assert changes[0] > 1e-3
    assert all(a < b for a, b in zip(changes, changes[1:], strict=False)), changes


@pytest.mark.parametrize(("form", "strength_field"), [("score", "guidance_scale"), ("step", "guidance_step")])
def test_strength_zero_reproduces_off_bit_for_bit(policy_and_noise, form, strength_field):
    policy, noise = policy_and_noise
    off, off_energy = _first_chunk(policy, noise, guidance="off")
    zero, zero_energy = _first_chunk(
        policy, noise, guidance="feedback", guidance_form=form, **{strength_field: 0.0}
    )
    assert torch.equal(off, zero) and torch.equal(off_energy, zero_energy)


def test_step_form_step_size_is_in_action_units_and_never_raises_the_energy_of_x0():
    policy = tiny_policy(seed=3, guidance_form="step", guidance_step=0.1)
    guide = policy.guide
    policy.reset()
    guide.begin_chunk(torch.randn(BATCH, 2 * policy.config.latent_dim))
    x0 = torch.rand(BATCH, policy.config.horizon, 4) * 1.6 - 0.8
    shift = guide.descent_step(x0)
    executed = guide.executed_chunk(shift)
    rms = executed.pow(2).mean(dim=(1, 2)).sqrt()
    # Each accepted step has RMS eta / 2^k over the executed chunk and leaves the rest of the horizon alone.
    for value in rms[rms > 0].tolist():
        assert any(abs(value - 0.1 / 2**k) < 1e-5 for k in range(7)), value
    assert shift[:, : guide.chunk_start].abs().max() == 0 and shift[:, guide.chunk_end :].abs().max() == 0
    assert (guide.energy(x0 + shift) <= guide.energy(x0)).all()
    assert (rms > 0).any()


def test_belief_variant_prediction_follows_its_equation():
    policy = tiny_policy(seed=4, feedback_gain=0.6)
    observer = policy.observer
    policy.reset()
    with torch.inference_mode():
        for step in range(3):  # the world model mispredicts these observations: e_t != 0
            policy.select_action(observation(batch_size=2, seed=10 + step))
            for _ in range(policy.config.n_action_steps - 1):
                policy.select_action(observation(batch_size=2, seed=10 + step))
    z = torch.randn(2, policy.config.latent_dim)
    observer.observe(z)
    e, belief = observer.residual, observer.belief
    assert e.abs().max() > 0
    chunk = torch.rand(2, policy.config.n_action_steps, 4)
    with torch.no_grad():
        f = policy.world_model(z, chunk)
    dt, gain = observer.dt, observer.gain
    # z_fb,belief(A) = z_bar_t + dt * v_hat_t(A), with v_hat_t(A) = (f(z_t, A) - z_t) / dt + L e_t.
    expected_belief = belief + dt * ((f - z) / dt + gain * e)
    assert torch.allclose(f + observer.correction("belief"), expected_belief, atol=1e-5)
    # The main-text form: z_fb(A) = f(z_t, A) + dt L e_t.
    assert torch.allclose(f + observer.correction("observation"), f + dt * gain * e)
    # For dt L = I the belief form is the open-loop prediction; the observation form is f + e_t.
    observer.gain = torch.full_like(gain, 1.0 / dt)
    assert observer.correction("belief").abs().max() < 1e-6
    assert torch.allclose(observer.correction("observation"), e)


def test_belief_and_observation_sources_guide_differently():
    policy = tiny_policy(seed=4, feedback_gain=0.6, guidance_scale=5.0)
    noise = torch.randn(1, policy.config.horizon, 4, generator=torch.Generator().manual_seed(1))
    last = {}
    for source in ("observation", "belief"):
        policy.config.feedback_source = source
        last[source] = last_action_of_two_chunks(policy, noise)
    assert not torch.allclose(last["observation"], last["belief"])


def test_sample_and_rank_picks_the_lowest_energy_candidate():
    policy = tiny_policy(seed=6, guidance="feedback", guidance_scale=0.0, num_candidates=5, **DDIM)
    num = 5
    noise = torch.randn(BATCH * num, policy.config.horizon, 4, generator=torch.Generator().manual_seed(8))
    obs = observation(batch_size=BATCH)
    with torch.inference_mode():
        batch = {k: torch.stack([v, v], dim=1) for k, v in obs.items()}
        cond = policy.diffusion._prepare_global_conditioning(batch)
        policy.reset()
        picked = policy.diffusion.conditional_sample(BATCH, cond, noise=noise.clone())
        energies = policy.guide.last_candidate_energies
        # The same candidates, unranked: the off policy on the observations repeated num times.
        policy.config.guidance = "off"
        policy.reset()
        candidates = policy.diffusion.conditional_sample(
            BATCH * num, cond.repeat_interleave(num, 0), noise=noise
        )
        policy.config.guidance = "feedback"
        policy.reset()
        policy.guide.begin_chunk(cond)
        recomputed = policy.guide.energy(candidates).reshape(BATCH, num)
    assert energies.shape == (BATCH, num)
    assert torch.allclose(energies, recomputed, atol=1e-5)
    best = candidates.reshape(BATCH, num, *candidates.shape[1:])[torch.arange(BATCH), recomputed.argmin(1)]
    assert torch.allclose(picked, best)
    assert (energies.min(1).values < energies.max(1).values).all()  # the ranking had a choice
    with pytest.raises(ValueError, match="the noise must hold batch_size \\* 5 = 20 rows"):
        policy.diffusion.conditional_sample(BATCH, cond, noise=noise[:BATCH])


def _conditioning(policy, batch_size: int = BATCH) -> torch.Tensor:
    obs = observation(batch_size=batch_size)
    batch = {k: torch.stack([v, v], dim=1) for k, v in obs.items()}
    return policy.diffusion._prepare_global_conditioning(batch)


def test_candidate_noise_zero_with_one_candidate_is_off_bit_for_bit():
    policy = tiny_policy(seed=6, **DDIM)
    noise = torch.randn(BATCH, policy.config.horizon, 4, generator=torch.Generator().manual_seed(2))
    chunks = {}
    for name, fields in {
        "off": {"guidance": "off"},
        "rank": {
            "guidance": "feedback",
            "guidance_step": 0.0,
            "guidance_scale": 0.0,
            "num_candidates": 1,
            "candidate_noise": 0.0,
        },
    }.items():
        policy.configure_guidance(**fields)
        with torch.inference_mode():
            chunks[name] = policy.diffusion.conditional_sample(
                BATCH, _conditioning(policy), noise=noise.clone()
            )
    assert torch.equal(chunks["off"], chunks["rank"])


def test_noisy_copies_denoise_one_chunk_and_rank_it_with_its_copies():
    num, sigma = 6, 0.3
    policy = tiny_policy(seed=6, **DDIM)
    noise = torch.randn(BATCH, policy.config.horizon, 4, generator=torch.Generator().manual_seed(3))
    rows_denoised = []
    hook = policy.diffusion.unet.register_forward_hook(
        lambda m, args, out: rows_denoised.append(out.shape[0])
    )
    with torch.inference_mode():
        cond = _conditioning(policy)
        policy.configure_guidance(guidance="off")
        clean = policy.diffusion.conditional_sample(BATCH, cond, noise=noise.clone())
        policy.configure_guidance(
            guidance="feedback",
            guidance_step=0.0,
            guidance_scale=0.0,
            num_candidates=num,
            candidate_noise=sigma,
        )
        rows_denoised.clear()
        picked = policy.diffusion.conditional_sample(
            BATCH, cond, generator=torch.Generator().manual_seed(9), noise=noise.clone()
        )
        energies = policy.guide.last_candidate_energies
        candidates = policy.guide.noisy_candidates(clean, torch.Generator().manual_seed(9))
        recomputed = policy.guide.energy(candidates).reshape(BATCH, num)
    hook.remove()
    assert set(rows_denoised) == {BATCH}  # one U-Net row per observation, not N
    candidates = candidates.reshape(BATCH, num, *clean.shape[1:])
    assert torch.equal(candidates[:, 0], clean)  # the policy's own sample is candidate 0
    copies = candidates[:, 1:] - clean[:, None]
    clip = policy.config.clip_sample_range
    unclipped = candidates[:, 1:].abs() < clip
    assert 0.2 < copies[unclipped].std().item() < 0.4  # N(0, sigma^2) where not clipped
    assert candidates.abs().max() <= clip
    assert torch.allclose(energies, recomputed, atol=1e-5)
    assert torch.equal(picked, candidates[torch.arange(BATCH), recomputed.argmin(1)])
    assert (recomputed.argmin(1) > 0).any()  # a copy won somewhere: the proposals widened the choice
    with pytest.raises(ValueError, match="denoises 1 chunk\\(s\\) per observation"):
        policy.diffusion.conditional_sample(BATCH, cond, noise=noise.repeat(num, 1, 1))


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"candidate_noise": 0.1, "num_candidates": 1}, "num_candidates` >= 2"),
        ({"candidate_noise": -0.1, "num_candidates": 4}, "finite value >= 0"),
        ({"candidate_noise": float("nan"), "num_candidates": 4}, "finite value >= 0"),
    ],
)
def test_candidate_noise_refuses_bad_settings(fields, message):
    policy = tiny_policy(seed=6)
    with pytest.raises(ValueError, match=message):
        policy.configure_guidance(guidance="feedback", **fields)


def _episodes(num: int, frames: int, dim: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    starts = torch.randn(num, 1, dim, generator=generator)
    walk = (0.1 * torch.randn(num, frames, dim, generator=generator)).cumsum(1)
    return (starts + walk).reshape(-1, dim), torch.arange(num).repeat_interleave(frames)


def test_gate_is_off_in_distribution_at_the_stated_rate():
    dim, quantile = 6, 0.9
    latents, episodes = _episodes(60, 40, dim, seed=0)
    memory = ExpertLatentMemory(dim)
    memory.set(latents, torch.ones(dim))
    memory.set_calibration(gate_distances=held_out_distances(latents, episodes, latents, episodes))
    threshold = memory.gate_threshold(quantile)
    held_out, _ = _episodes(30, 40, dim, seed=1)  # new episodes from the same distribution
    active = (memory.nearest_distance(held_out) > threshold).float().mean().item()
    assert abs(active - (1 - quantile)) < 0.07, active
    far = held_out + 3.0  # far from every demo
    assert (memory.nearest_distance(far) > threshold).float().mean().item() > 0.9


def test_gate_switches_guidance_per_observation(policy_and_noise):
    policy, noise = policy_and_noise
    off, _ = _first_chunk(policy, noise, guidance="off")
    guided, _ = _first_chunk(policy, noise, guidance="feedback", guidance_scale=4.0)
    memory = policy.expert_memory
    for form, field, strength in (("score", "guidance_scale", 4.0), ("step", "guidance_step", 0.2)):
        memory.set_calibration(gate_distances=torch.full((10,), 1e6))  # everything is in distribution
        gated_off, _ = _first_chunk(
            policy,
            noise,
            guidance="feedback",
            guidance_form=form,
            guidance_gate_quantile=0.95,
            **{field: strength},
        )
        assert torch.equal(gated_off, off), form
        memory.set_calibration(gate_distances=torch.zeros(10))  # everything is out of distribution
        gated_on, _ = _first_chunk(policy, noise, guidance="feedback", **{field: strength})
        ungated, _ = _first_chunk(
            policy, noise, guidance="feedback", guidance_gate_quantile=None, **{field: strength}
        )
        assert torch.allclose(gated_on, ungated) and not torch.allclose(gated_on, off), form
        policy.config.guidance_gate_quantile = 0.95
    assert not torch.allclose(guided, off)


def test_gate_without_stored_distances_names_the_calibrate_command():
    policy = tiny_policy(guidance_gate_quantile=0.95)
    with pytest.raises(ValueError, match="lerobot-fbwm-calibrate"), torch.inference_mode():
        policy.select_action(observation())
