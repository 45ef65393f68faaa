"""The world-model ensemble: members, loss, disagreement, its penalty and gate (docs/method.md)."""

from __future__ import annotations

import copy

import pytest
import torch

from lerobot_fbwm.policy.guidance import control_energy
from lerobot_fbwm.policy.world_model import (
    LatentWorldModel,
    WorldModelEnsemble,
    disagreement,
    ensemble_loss,
    make_world_model,
    per_sample_loss,
)
from tests.fbwm_helpers import observation, tiny_config

BATCH, MEMBERS = 4, 3
MEMBER = {"latent_dim": 6, "action_dim": 2, "chunk_length": 3, "width": 16, "depth": 1, "heads": 2}
DDIM = {"noise_scheduler_type": "DDIM", "num_inference_steps": 10}


def _spread_members(model: WorldModelEnsemble, std: float = 0.3, seed: int = 0) -> WorldModelEnsemble:
    """Members that predict something (the output layer starts at zero, i.e. 'nothing moves')."""
    torch.manual_seed(seed)
    for member in model.members:
        torch.nn.init.normal_(member.delta_out.weight, std=std)
    return model


def _inputs(seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    latent = torch.randn(BATCH, MEMBER["latent_dim"], generator=generator)
    actions = torch.randn(BATCH, MEMBER["chunk_length"], MEMBER["action_dim"], generator=generator)
    return latent, actions


def test_disagreement_is_zero_for_identical_members_and_positive_otherwise():
    model = _spread_members(WorldModelEnsemble(MEMBERS, **MEMBER))
    latent, actions = _inputs()
    weights = torch.rand(MEMBER["latent_dim"]) + 0.1
    with torch.no_grad():
        spread = disagreement(model.member_predictions(latent, actions), weights)
        identical = copy.deepcopy(model)
        for member in identical.members[1:]:
            member.load_state_dict(identical.members[0].state_dict())
        same = disagreement(identical.member_predictions(latent, actions), weights)
    assert spread.shape == (BATCH,) and (spread > 1e-4).all()
    assert torch.equal(same, torch.zeros(BATCH))
    # A single model is an ensemble of one: no disagreement.
    single = LatentWorldModel(**MEMBER)
    assert torch.equal(disagreement(single.member_predictions(latent, actions), weights), torch.zeros(BATCH))


def test_ensemble_predicts_the_members_mean_and_its_loss_is_the_members_mean_loss():
    model = _spread_members(WorldModelEnsemble(MEMBERS, **MEMBER))
    latent, actions = _inputs()
    target = torch.randn(BATCH, MEMBER["latent_dim"])
    with torch.no_grad():
        each = [member(latent, actions) for member in model.members]
        assert torch.allclose(model(latent, actions), torch.stack(each).mean(0), atol=1e-6)
        expected = torch.stack([per_sample_loss(p, target) for p in each]).mean(0)
        assert torch.allclose(ensemble_loss(model, latent, actions, target), expected, atol=1e-6)
        # Not the loss of the mean prediction (members erring in opposite directions would cancel there).
        assert (
            ensemble_loss(model, latent, actions, target) > per_sample_loss(model(latent, actions), target)
        ).all()
    # Members start different (own initialisation), so they disagree once trained on the same data.
    first, second = (m.latent_in.weight for m in model.members[:2])
    assert not torch.equal(first, second)
    with pytest.raises(ValueError, match=">= 2 members"):
        WorldModelEnsemble(1, **MEMBER)
    assert isinstance(make_world_model(1, **MEMBER), LatentWorldModel)


def test_penalised_energy_is_the_members_mean_energy_at_penalty_one():
    """E_ctrl(mean) + U = mean_k sum_j w_j (f_k,j - n_j)^2 with n the expert latent nearest the mean."""
    from lerobot_fbwm.policy.expert_memory import ExpertLatentMemory

    model = _spread_members(WorldModelEnsemble(MEMBERS, **MEMBER))
    latent, actions = _inputs()
    memory = ExpertLatentMemory(MEMBER["latent_dim"])
    memory.set(torch.randn(32, MEMBER["latent_dim"]), torch.rand(MEMBER["latent_dim"]) + 0.1)
    weights = memory.controllability / memory.controllability.sum()
    with torch.no_grad():
        members = model.member_predictions(latent, actions)
        _, nearest = memory.nearest(members.mean(0))
        penalised = control_energy(members.mean(0), memory, weights) + disagreement(members, weights)
        per_member = (weights * (members - nearest) ** 2).sum(-1).mean(0)
    assert torch.allclose(penalised, per_member, atol=1e-5)


def _ensemble_policy(seed: int = 0, **overrides):
    from lerobot_fbwm.policy.modeling_fbwm import FeedbackGuidedDiffusionPolicy

    torch.manual_seed(seed)
    fields = {"guidance_form": "step", **DDIM, **overrides}
    policy = FeedbackGuidedDiffusionPolicy(tiny_config(None, wm_ensemble_size=MEMBERS, **fields))
    _spread_members(policy.world_model, seed=seed)
    latent_dim = policy.config.latent_dim
    policy.expert_memory.set(torch.randn(64, latent_dim), torch.rand(latent_dim) + 0.1)
    policy.record_evaluation(True)
    return policy.eval()


def _conditioning(policy) -> torch.Tensor:
    obs = observation(batch_size=BATCH)
    return policy.diffusion._prepare_global_conditioning({k: torch.stack([v, v], 1) for k, v in obs.items()})


def test_an_ensemble_policy_trains_every_member_and_saves_them(tmp_path):
    from lerobot_fbwm.policy.modeling_fbwm import FeedbackGuidedDiffusionPolicy

    policy = _ensemble_policy().train()
    horizon, n_obs = policy.config.horizon, policy.config.n_obs_steps
    generator = torch.Generator().manual_seed(0)
    batch = {
        "observation.state": torch.rand(BATCH, n_obs + 1, 4, generator=generator),
        "observation.environment_state": torch.rand(BATCH, n_obs + 1, 2, generator=generator),
        "action": torch.rand(BATCH, horizon, 4, generator=generator) * 2 - 1,
        "action_is_pad": torch.zeros(BATCH, horizon, dtype=torch.bool),
    }
    loss, logs = policy.forward(batch)
    loss.backward()
    for member in policy.world_model.members:
        assert member.delta_out.weight.grad is not None and member.delta_out.weight.grad.abs().sum() > 0
    keys = [k for k in policy.state_dict() if k.startswith("world_model.")]
    assert all(k.startswith("world_model.members.") for k in keys)
    assert {k.split(".")[2] for k in keys} == {str(i) for i in range(MEMBERS)}
    policy.save_pretrained(tmp_path)
    loaded = FeedbackGuidedDiffusionPolicy.from_pretrained(tmp_path)
    assert loaded.config.wm_ensemble_size == MEMBERS
    for a, b in zip(policy.world_model.members, loaded.world_model.members, strict=True):
        assert torch.equal(a.delta_out.weight, b.delta_out.weight)
    # A one-model policy keeps the one-model keys (checkpoints from before the ensemble still load).
    single = FeedbackGuidedDiffusionPolicy(tiny_config(None))
    assert any(k.startswith("world_model.latent_in.") for k in single.state_dict())


def test_the_penalty_enters_the_energy_and_lowers_the_chosen_chunks_disagreement():
    num, sigma = 8, 0.4
    rank = {"guidance": "feedback", "guidance_step": 0.0, "num_candidates": num, "candidate_noise": sigma}
    policy = _ensemble_policy(seed=1, **rank)
    noise = torch.randn(BATCH, policy.config.horizon, 4, generator=torch.Generator().manual_seed(3))
    chosen = {}
    with torch.inference_mode():
        cond = _conditioning(policy)
        for penalty in (0.0, 50.0):
            policy.configure_guidance(disagreement_penalty=penalty)
            picked = policy.diffusion.conditional_sample(
                BATCH, cond, generator=torch.Generator().manual_seed(9), noise=noise.clone()
            )
            guide = policy.guide
            guide.begin_chunk(cond)
            chosen[penalty] = (picked, guide.disagreement(picked), guide.last_candidate_energies.clone())
        guide.config.disagreement_penalty = 0.0
        plain = guide.energy(picked)
        guide.config.disagreement_penalty = 2.0
        assert torch.allclose(guide.energy(picked), plain + 2.0 * guide.disagreement(picked), atol=1e-5)
    assert guide.diagnostics.pop()["disagreement"] > 0  # the executed chunks' U, recorded per chunk
    assert not torch.equal(chosen[0.0][0], chosen[50.0][0])
    assert chosen[50.0][1].mean() < chosen[0.0][1].mean()


def test_the_gate_refuses_candidates_and_steps_the_members_disagree_on():
    num, sigma = 8, 0.4
    rank = {"guidance": "feedback", "guidance_step": 0.0, "num_candidates": num, "candidate_noise": sigma}
    policy = _ensemble_policy(seed=1, **rank)
    noise = torch.randn(BATCH, policy.config.horizon, 4, generator=torch.Generator().manual_seed(3))
    with torch.inference_mode():
        cond = _conditioning(policy)
        policy.configure_guidance(disagreement_gate=1.0)
        picked = policy.diffusion.conditional_sample(
            BATCH, cond, generator=torch.Generator().manual_seed(9), noise=noise.clone()
        )
        guide = policy.guide
        clean = _unranked(policy, cond, noise)
        policy.reset()  # the observer as the sampler saw it: a fresh episode
        guide.begin_chunk(cond)
        candidates = guide.noisy_candidates(clean, torch.Generator().manual_seed(9)).reshape(
            BATCH, num, policy.config.horizon, 4
        )
        spread = guide.disagreement(candidates.reshape(-1, policy.config.horizon, 4)).reshape(BATCH, num)
        energies = guide.energy(candidates.reshape(-1, policy.config.horizon, 4)).reshape(BATCH, num)
    trusted = spread <= spread[:, :1]
    expected = torch.where(trusted, energies, torch.full_like(energies, float("inf"))).argmin(1)
    assert torch.equal(picked, candidates[torch.arange(BATCH), expected])
    assert (~trusted[:, 1:]).any()  # the gate had something to refuse
    refused = guide.diagnostics.pop()["disagreement_refused"]
    assert refused is not None and 0 < refused <= 1
    # The step form: a gate at kappa -> 0 refuses every step that raises the disagreement at all.
    step = _ensemble_policy(seed=1, guidance="feedback", guidance_step=0.2)
    with torch.inference_mode():
        cond = _conditioning(step)
        step.guide.begin_chunk(cond)
        x0 = torch.rand(BATCH, step.config.horizon, 4) * 1.6 - 0.8
        free = step.guide.descent_step(x0)
        step.configure_guidance(disagreement_gate=1e-6)
        step.guide.begin_chunk(cond)
        gated = step.guide.descent_step(x0)
        moved = step.guide.disagreement(x0 + gated)
        base = step.guide.disagreement(x0)
    assert free.abs().sum() > 0
    assert ((gated.abs().flatten(1).sum(1) == 0) | (moved <= 1e-6 * base)).all()
    assert gated.abs().sum() < free.abs().sum()


def _unranked(policy, cond: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    fields = {k: getattr(policy.config, k) for k in ("guidance", "num_candidates", "candidate_noise")}
    policy.config.guidance = "off"
    try:
        return policy.diffusion.conditional_sample(BATCH, cond, noise=noise.clone())
    finally:
        for key, value in fields.items():
            setattr(policy.config, key, value)


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"disagreement_penalty": 1.0}, "wm_ensemble_size=1"),
        ({"disagreement_gate": 2.0}, "wm_ensemble_size=1"),
        ({"wm_ensemble_size": 3, "disagreement_penalty": -1.0}, "disagreement_penalty"),
        ({"wm_ensemble_size": 3, "disagreement_gate": 0.0}, "disagreement_gate"),
        ({"wm_ensemble_size": 3, "disagreement_gate": 2.0, "guidance_form": "score"}, "score form"),
        ({"wm_ensemble_size": 0}, "wm_ensemble_size"),
    ],
)
def test_bad_ensemble_settings_are_refused(fields, message):
    with pytest.raises(ValueError, match=message):
        tiny_config(None, **fields)
