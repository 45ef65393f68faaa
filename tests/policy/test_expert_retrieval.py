"""``--policy.expert_retrieval=context``: the energy's expert frame comes from the demos of the live
episode's context (docs/method.md, "Expert retrieval")."""

from __future__ import annotations

import pytest
import torch

from lerobot_fbwm.policy.calibration import context_dims, demo_contexts
from lerobot_fbwm.policy.expert_memory import ExpertLatentMemory
from lerobot_fbwm.policy.guidance import control_energy
from tests.fbwm_helpers import STATE_DIM, observation, tiny_config, tiny_policy


def _two_goal_memory() -> ExpertLatentMemory:
    """Latent [arm x, arm y, goal x, goal y]: demo 0 reaches along y = 1 toward goal (0.2, 0.2), demo 1
    along y = 0 toward goal (0, 0). The context is the goal (a small range, as a normalised goal
    drawn over a few cm)."""
    memory = ExpertLatentMemory(4)
    arm = torch.linspace(-1, 1, 5)
    demo0 = torch.stack([arm, torch.ones(5), torch.full((5,), 0.2), torch.full((5,), 0.2)], dim=1)
    demo1 = torch.stack([arm, torch.zeros(5), torch.zeros(5), torch.zeros(5)], dim=1)
    memory.set(torch.cat([demo0, demo1]), torch.ones(4))
    frame_demo = torch.tensor([0] * 5 + [1] * 5)
    memory.set_context(frame_demo, torch.tensor([[0.2, 0.2], [0.0, 0.0]]), torch.tensor([2, 3]))
    return memory


def test_context_retrieval_finds_the_same_goal_frame_where_latent_finds_another():
    memory = _two_goal_memory()
    # A live episode toward goal (0.2, 0.2) whose arm sits on demo 1's path, far off demo 0's: the
    # nearest latent overall is demo 1's (another goal); the nearest of the same-goal demo is demo 0's.
    query = torch.tensor([[0.0, 0.0, 0.2, 0.2]])
    start = torch.tensor([[-1.0, 0.0, 0.2, 0.2]])
    latent_index, latent_nearest = memory.nearest(query)
    demos = memory.nearest_demos(start, 1)
    context_index, nearest = memory.nearest(query, demos)
    assert demos.tolist() == [[0]]
    assert int(latent_index) == 7 and latent_nearest[0, 2:].tolist() == [0.0, 0.0]  # demo 1, goal (0, 0)
    assert int(context_index) == 2 and nearest[0, 2:].tolist() == pytest.approx([0.2, 0.2])
    weights = torch.ones(4)
    assert control_energy(query, memory, weights, demos) > control_energy(query, memory, weights)
    # K = 2 demos: the search covers both, so it finds the latent retrieval's frame again.
    assert int(memory.nearest(query, memory.nearest_demos(start, 2))[0]) == int(latent_index)


def test_the_memory_file_keeps_the_contexts_and_refuses_a_part_of_them(tmp_path):
    memory = _two_goal_memory()
    path = memory.save(tmp_path)
    loaded = ExpertLatentMemory(4)
    loaded.load(path)
    assert loaded.has_context and loaded.num_demos == 2
    assert loaded.frame_demo.tolist() == memory.frame_demo.tolist()
    assert loaded.context_dims.tolist() == [2, 3]
    with pytest.raises(ValueError, match="frame_demo must give one demo per expert latent"):
        loaded.set_context(torch.tensor([0, 1]), torch.zeros(2, 2), torch.tensor([2, 3]))
    with pytest.raises(ValueError, match="context_dims must be latent dimensions"):
        loaded.set_context(torch.zeros(10, dtype=torch.long), torch.zeros(1, 1), torch.tensor([4]))


def test_contexts_come_from_each_demo_first_frame_at_the_env_state_dims():
    cfg = tiny_config()
    dims, source = context_dims(cfg, torch.rand(cfg.latent_dim))
    assert source == "observation.environment_state"
    assert dims.tolist() == list(range(STATE_DIM, cfg.latent_dim))
    latents = torch.arange(6 * cfg.latent_dim, dtype=torch.float32).reshape(6, cfg.latent_dim)
    episodes = torch.tensor([3, 3, 3, 7, 7, 7])
    frame_demo, contexts = demo_contexts(latents, episodes, episodes[[0, 2, 4]], dims)
    assert frame_demo.tolist() == [0, 0, 1]
    torch.testing.assert_close(contexts, latents[[0, 3]][:, dims])


def test_without_env_state_the_context_is_the_least_controllable_dims():
    from lerobot.configs import FeatureType, PolicyFeature

    cfg = tiny_config(
        input_features={
            "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
            "observation.images.cam": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
        }
    )
    weights = torch.arange(cfg.latent_dim, dtype=torch.float32).flip(0)  # the last dims move least
    dims, source = context_dims(cfg, weights)
    assert "least controllable" in source
    assert dims.tolist() == list(range(cfg.latent_dim - len(dims), cfg.latent_dim)) and len(dims) >= 1


def test_a_guided_policy_with_context_retrieval_searches_its_episode_demos_only():
    policy = tiny_policy(expert_retrieval="context", num_candidates=4, guidance_scale=1.0)
    memory, latent_dim = policy.expert_memory, policy.config.latent_dim
    # 8 demos of 8 frames; demo d's context is its own env-state slice.
    memory.set(torch.randn(64, latent_dim), torch.rand(latent_dim) + 0.1)
    dims = torch.arange(STATE_DIM, latent_dim)
    memory.set_context(torch.arange(64) // 8, torch.randn(8, len(dims)), dims)
    obs = observation(batch_size=3)
    policy.reset()
    torch.manual_seed(0)
    with torch.no_grad():
        context_action = policy.select_action({k: v.clone() for k, v in obs.items()}, noise=None)
    demos = policy.guide.episode_demos
    assert demos.shape == (3, 1)
    start = policy.guide.latent  # the episode's first latent: the context was read from it
    expected = torch.cdist(start[:, dims], memory.demo_contexts).argmin(-1)
    assert demos[:, 0].tolist() == expected.tolist()
    # Its energy is the distance to the frames of those demos only.
    prediction = torch.randn(3, latent_dim)
    allowed = control_energy(prediction, memory, policy.guide.weights(), demos)
    assert torch.allclose(policy.guide.expert_energy(prediction, policy.guide.weights()), allowed)
    # Same noise, latent retrieval: the guided chunk is another one.
    torch.manual_seed(0)
    policy.configure_guidance(expert_retrieval="latent")
    with torch.no_grad():
        latent_action = policy.select_action({k: v.clone() for k, v in obs.items()}, noise=None)
    assert policy.guide.episode_demos is None
    assert not torch.allclose(latent_action, context_action)
    policy.reset()
    assert policy.guide.episode_demos is None


def test_context_retrieval_on_a_memory_without_contexts_is_refused(tmp_path):
    from lerobot_fbwm.policy.modeling_fbwm import FeedbackGuidedDiffusionPolicy

    policy = tiny_policy()
    assert not policy.expert_memory.has_context
    with pytest.raises(ValueError, match="holds no episode contexts.*lerobot-fbwm-calibrate"):
        policy.configure_guidance(expert_retrieval="context")
    assert policy.config.expert_retrieval == "latent"  # nothing was switched
    policy.save_pretrained(tmp_path)
    config = tiny_config(expert_retrieval="context")
    with pytest.raises(ValueError, match="holds no episode contexts"):
        FeedbackGuidedDiffusionPolicy.from_pretrained(tmp_path, config=config)
    # Unguided, the same checkpoint loads: there is nothing to retrieve for.
    unguided = tiny_config(expert_retrieval="context", guidance="off")
    assert FeedbackGuidedDiffusionPolicy.from_pretrained(tmp_path, config=unguided).config.guidance == "off"
