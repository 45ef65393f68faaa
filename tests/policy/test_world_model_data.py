"""World-model-only training data (``world_model_only_from_episode``): perturbed-execution episodes train
the world model and never reach the diffusion loss or the expert memory."""

from __future__ import annotations

import pytest
import torch

from lerobot_fbwm.policy.calibration import open_demo_dataset
from tests.fbwm_helpers import GOAL_DIM, STATE_DIM, tiny_policy

EPISODES = torch.tensor([0, 1, 0, 2, 3, 2])  # episodes >= 2 are world-model-only below
WORLD_MODEL_ONLY = EPISODES >= 2


def _training_batch(policy, world_model_only_actions: float, episodes: torch.Tensor = EPISODES) -> dict:
    cfg, rows = policy.config, len(episodes)
    generator = torch.Generator().manual_seed(0)
    frames = cfg.n_obs_steps + 1
    action = torch.rand(rows, cfg.horizon, STATE_DIM, generator=generator) * 2 - 1
    action[episodes >= 2] = world_model_only_actions
    return {
        "observation.state": torch.rand(rows, frames, STATE_DIM, generator=generator),
        "observation.environment_state": torch.rand(rows, frames, GOAL_DIM, generator=generator),
        "observation.state_is_pad": torch.zeros(rows, frames, dtype=torch.bool),
        "action": action,
        "action_is_pad": torch.zeros(rows, cfg.horizon, dtype=torch.bool),
        "episode_index": episodes.clone(),
    }


def _losses(policy, batch: dict) -> tuple[float, float]:
    torch.manual_seed(3)  # the diffusion loss draws its noise and timesteps
    _, logs = policy.forward(batch)
    return logs["dp_loss"], logs["wm_loss"]


def test_world_model_only_rows_never_reach_the_diffusion_loss():
    policy = tiny_policy(world_model_only_from_episode=2).train()
    dp_small, wm_small = _losses(policy, _training_batch(policy, 0.0))
    dp_huge, wm_huge = _losses(policy, _training_batch(policy, 50.0))
    assert dp_small == dp_huge  # whatever those rows' actions, the diffusion loss is the same
    assert wm_small != wm_huge  # while the world model trains on them
    # The control: without the option the diffusion loss changes with those rows' actions.
    plain = tiny_policy().train()
    plain.load_state_dict(policy.state_dict())
    assert _losses(plain, _training_batch(plain, 0.0))[0] != _losses(plain, _training_batch(plain, 50.0))[0]


def test_a_batch_of_world_model_only_rows_trains_the_world_model_alone():
    policy = tiny_policy(world_model_only_from_episode=2).train()
    loss, logs = policy.forward(_training_batch(policy, 1.0, episodes=torch.tensor([2, 3, 2])))
    assert logs["dp_loss"] == 0.0
    loss.backward()
    assert all(p.grad is None or not p.grad.any() for p in policy.diffusion.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.world_model.parameters())


def test_world_model_only_needs_the_episode_index_and_a_demo_first():
    policy = tiny_policy(world_model_only_from_episode=2).train()
    batch = _training_batch(policy, 0.0)
    del batch["episode_index"]
    with pytest.raises(ValueError, match="episode_index"):
        policy.forward(batch)
    with pytest.raises(ValueError, match=">= 1"):
        tiny_policy(world_model_only_from_episode=0)


def test_expert_memory_is_built_from_the_demo_episodes_only(state_dataset):
    """4 episodes x 30 frames: with episodes >= 3 world-model-only, the memory holds 3 x 30 latents."""
    sizes = {}
    for start in (None, 3):
        policy = tiny_policy(
            world_model_only_from_episode=start, controllability_num_states=20, controllability_num_actions=8
        )
        policy.calibrate(open_demo_dataset(*state_dataset, policy.config.n_action_steps), lambda batch: batch)
        sizes[start] = len(policy.expert_memory)
    assert sizes == {None: 120, 3: 90}


@pytest.mark.slow
def test_lerobot_train_keeps_world_model_only_episodes_apart(state_dataset, tmp_path):
    """Through lerobot-train: the episode index reaches the policy, training runs, and the checkpoint's
    memory holds the demo episodes' frames only."""
    from lerobot_fbwm.policy.modeling_fbwm import FeedbackGuidedDiffusionPolicy
    from tests.fbwm_helpers import train_tiny

    checkpoint = train_tiny(
        state_dataset, tmp_path / "train", steps=2, extra=["--policy.world_model_only_from_episode=3"]
    )
    policy = FeedbackGuidedDiffusionPolicy.from_pretrained(checkpoint)
    assert policy.config.world_model_only_from_episode == 3
    assert len(policy.expert_memory) == 90


def test_adversarial_inputs_follow_the_fgsm_definition():
    """One FGSM step from a uniform start, inside the adaptive radii, that raises the one-step loss above
    the clean loss and above a random perturbation of the same size."""
    from lerobot_fbwm.policy.world_model import (
        LatentWorldModel,
        adversarial_inputs,
        adversarial_radii,
        masked_mean,
        per_sample_loss,
    )

    torch.manual_seed(0)
    model = LatentWorldModel(latent_dim=6, action_dim=3, chunk_length=4, width=32, depth=1, heads=2)
    torch.nn.init.normal_(model.delta_out.weight, std=0.3)
    latent, actions = torch.randn(64, 6), torch.rand(64, 4, 3) * 2 - 1
    target = latent + 0.1 * torch.randn(64, 6)
    latent_eps, action_eps = adversarial_radii(latent, actions, 0.05, 0.1)
    assert latent_eps == pytest.approx(0.05 * latent.std(dim=-1).mean().item())
    assert action_eps == pytest.approx(0.1 * actions.reshape(64, -1).std(dim=-1).mean().item())
    adv_latent, adv_actions = adversarial_inputs(model, latent, actions, target, 0.05, 0.1)
    assert not adv_latent.requires_grad and not adv_actions.requires_grad
    assert (adv_latent - latent).abs().max() <= latent_eps + 1e-6
    assert (adv_actions - actions).abs().max() <= action_eps + 1e-6
    # From a uniform start, a step of 1.25 eps along the gradient's sign ends on the ball's surface unless
    # it started more than eps / 4 on the other side: in 5/8 of the entries.
    on_surface = ((adv_latent - latent).abs() > latent_eps - 1e-6).float().mean().item()
    assert 0.5 < on_surface < 0.75

    def loss(z, a):
        return masked_mean(per_sample_loss(model(z, a), target), None).item()

    random_latent = latent + latent_eps * torch.randint(0, 2, latent.shape).mul(2).sub(1)
    random_actions = actions + action_eps * torch.randint(0, 2, actions.shape).mul(2).sub(1)
    assert loss(adv_latent, adv_actions) > loss(random_latent, random_actions) > 0
    assert loss(adv_latent, adv_actions) > loss(latent, actions)


def test_adversarial_option_changes_the_world_model_loss_and_zero_keeps_it():
    batch_policy = tiny_policy().train()
    batch = _training_batch(batch_policy, 0.0)
    losses = {}
    for factors in ((0.0, 0.0), (0.05, 0.05)):
        policy = tiny_policy(wm_adversarial_latent_factor=factors[0], wm_adversarial_action_factor=factors[1])
        policy.load_state_dict(batch_policy.state_dict())
        policy.train()
        losses[factors] = _losses(policy, batch)
    assert losses[(0.0, 0.0)] == _losses(batch_policy, batch)  # factors 0: the plain loss, bit for bit
    assert losses[(0.05, 0.05)][1] > losses[(0.0, 0.0)][1]  # the worst case in the ball costs more
    assert losses[(0.05, 0.05)][0] == losses[(0.0, 0.0)][0]  # and the diffusion loss is untouched
    with pytest.raises(ValueError, match="wm_adversarial_action_factor"):
        tiny_policy(wm_adversarial_action_factor=-0.1)
