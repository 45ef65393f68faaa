"""Guided sampling under inference mode, equivalence with LeRobot's DiffusionPolicy, bad input."""

from __future__ import annotations

import pytest
import torch
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

from tests.fbwm_helpers import last_action_of_two_chunks, observation, tiny_policy


def _chunk(policy, obs, mode: str, noise: torch.Tensor, **overrides) -> tuple[torch.Tensor, torch.Tensor]:
    policy.config.guidance = mode
    for key, value in overrides.items():
        setattr(policy.config, key, value)
    policy.reset()
    with torch.inference_mode():
        first = policy.select_action(dict(obs), noise=noise.clone())
        rest = [policy.select_action(dict(obs)) for _ in range(policy.config.n_action_steps - 1)]
    return torch.stack([first, *rest], dim=1), policy.guide.last_chunk_energy.clone()


@pytest.mark.parametrize("image_size", [None, 32])
def test_feedback_guidance_differs_and_lowers_energy_under_inference_mode(image_size):
    policy = tiny_policy(image_size=image_size, guidance_scale=5.0)
    obs = observation(batch_size=3, image_size=image_size)
    noise = torch.randn(3, policy.config.horizon, 4, generator=torch.Generator().manual_seed(0))
    unguided, unguided_energy = _chunk(policy, obs, "off", noise)
    guided, guided_energy = _chunk(policy, obs, "feedback", noise)
    assert unguided.shape == guided.shape == (3, policy.config.n_action_steps, 4)
    assert (guided - unguided).abs().max() > 1e-3
    assert (guided_energy < unguided_energy).all(), (guided_energy, unguided_energy)


def test_x0_gradient_variant_also_lowers_energy():
    policy = tiny_policy(guidance_scale=5.0, guidance_grad="x0")
    obs = observation(batch_size=2)
    noise = torch.randn(2, policy.config.horizon, 4, generator=torch.Generator().manual_seed(3))
    _, unguided_energy = _chunk(policy, obs, "off", noise)
    _, guided_energy = _chunk(policy, obs, "feedback", noise)
    assert (guided_energy < unguided_energy).all()


def test_feedback_and_open_loop_differ_once_residual_is_nonzero():
    policy = tiny_policy(guidance_scale=5.0, feedback_gain=0.9)
    noise = torch.randn(1, policy.config.horizon, 4, generator=torch.Generator().manual_seed(1))
    chunks = {}
    for mode in ("open_loop", "feedback"):
        policy.config.guidance = mode
        chunks[mode] = last_action_of_two_chunks(policy, noise)
    assert policy.observer.residual.abs().max() > 0
    assert not torch.allclose(chunks["open_loop"], chunks["feedback"])


def test_off_reproduces_lerobot_diffusion_policy():
    policy = tiny_policy()
    policy.config.guidance = "off"
    base_config = DiffusionConfig(
        **{f: getattr(policy.config, f) for f in DiffusionConfig.__dataclass_fields__ if f != "type"}
    )
    base = DiffusionPolicy(base_config).eval()
    missing, unexpected = base.load_state_dict(policy.state_dict(), strict=False)
    assert not missing and all(k.startswith(("world_model.", "train_step")) for k in unexpected)
    obs = observation(batch_size=2)
    outputs = []
    for model in (policy, base):
        model.reset()
        torch.manual_seed(7)
        with torch.inference_mode():
            outputs.append(torch.stack([model.select_action(dict(obs)) for _ in range(6)]))
    assert torch.equal(outputs[0], outputs[1])


def test_the_guided_sampler_is_built_as_its_class_with_lerobots_initial_weights():
    from lerobot_fbwm.policy.guidance import GuidedDiffusionModel
    from lerobot_fbwm.policy.modeling_fbwm import FeedbackGuidedDiffusionPolicy

    config = tiny_policy().config
    base_config = DiffusionConfig(
        **{f: getattr(config, f) for f in DiffusionConfig.__dataclass_fields__ if f != "type"}
    )
    torch.manual_seed(3)
    base = DiffusionPolicy(base_config)
    torch.manual_seed(3)
    policy = FeedbackGuidedDiffusionPolicy(config)
    # Built as the subclass (no class swap), with exactly the weights of LeRobot's own seeded build.
    assert type(policy.diffusion) is GuidedDiffusionModel
    base_state, state = base.diffusion.state_dict(), policy.diffusion.state_dict()
    assert base_state.keys() == state.keys()
    assert all(torch.equal(base_state[k], state[k]) for k in base_state)


def test_observer_is_reset_and_records_prediction_errors():
    policy = tiny_policy(guidance="feedback")
    with torch.inference_mode():
        for step in range(3 * policy.config.n_action_steps):
            policy.select_action(observation(batch_size=2, seed=step))
    errors = policy.observer.prediction_errors()
    assert errors["open_loop_mse"].shape == (2, 2)  # 3 chunks -> 2 completed one-step predictions
    assert (errors["open_loop_mse"] > 0).all()
    policy.reset()
    assert not policy.observer.initialized
    assert policy.observer.prediction_errors()["open_loop_mse"].numel() == 0


def test_a_deployed_policy_keeps_no_history_and_skips_the_energy_record():
    from lerobot_fbwm.policy.modeling_fbwm import FeedbackGuidedDiffusionPolicy

    fresh = FeedbackGuidedDiffusionPolicy(tiny_policy().config)
    assert fresh.observer.record is False and fresh.guide.record is False  # the default is deployment
    policy = tiny_policy(guidance="feedback", record=False)
    chunks = 100
    with torch.inference_mode():
        for step in range(chunks * policy.config.n_action_steps):
            policy.select_action(observation(batch_size=1, seed=step % 7))
    assert policy.observer.num_observed == chunks
    assert all(len(values) == 0 for values in policy.observer.history.values())
    assert policy.guide.last_chunk_energy is None
    # Switching recording on (as the bench's evaluator does) survives a gain change and records.
    policy.record_evaluation()
    policy.configure_guidance(feedback_gain=0.3)
    with torch.inference_mode():
        for step in range(2 * policy.config.n_action_steps):
            policy.select_action(observation(batch_size=1, seed=step))
    assert len(policy.observer.history["latent"]) == 2 and policy.guide.last_chunk_energy is not None


def test_guidance_without_memory_names_the_calibrate_command():
    policy = tiny_policy(memory_size=0, guidance="feedback")
    with pytest.raises(RuntimeError, match="lerobot-fbwm-calibrate"), torch.inference_mode():
        policy.select_action(observation())
    policy.config.guidance = "off"
    policy.reset()
    with torch.inference_mode():
        assert policy.select_action(observation()).shape == (2, 4)


def test_nan_observation_is_refused():
    policy = tiny_policy()
    obs = observation()
    obs["observation.state"][0, 1] = float("nan")
    with pytest.raises(ValueError, match=r"observation.state.*NaN"), torch.inference_mode():
        policy.select_action(obs)


@pytest.mark.parametrize(
    ("key", "shape"), [("observation.state", (2, 5)), ("observation.images.cam", (2, 3, 40, 32))]
)
def test_wrong_observation_shape_is_refused(key, shape):
    policy = tiny_policy(image_size=32)
    obs = observation(image_size=32)
    obs[key] = torch.zeros(shape)
    with pytest.raises(ValueError, match=key.replace(".", r"\.")), torch.inference_mode():
        policy.select_action(obs)


def test_missing_observation_key_is_refused():
    policy = tiny_policy()
    obs = observation()
    del obs["observation.environment_state"]
    with pytest.raises(KeyError, match="environment_state"):
        policy.select_action(obs)


def test_config_refuses_features_the_policy_cannot_use():
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_fbwm.policy.modeling_fbwm import FeedbackGuidedDiffusionPolicy
    from tests.fbwm_helpers import tiny_config

    small = tiny_config(image_size=16)
    with pytest.raises(ValueError, match="at least 32 px"):
        FeedbackGuidedDiffusionPolicy(small)
    no_state = tiny_config()
    del no_state.input_features["observation.state"]
    with pytest.raises(ValueError, match="observation.state"):
        FeedbackGuidedDiffusionPolicy(no_state)
    bad_gain = tiny_config(feedback_gain=[0.5, 0.5])
    with pytest.raises(ValueError, match="latent has 6 dimensions"):
        FeedbackGuidedDiffusionPolicy(bad_gain)
    depth = tiny_config()
    depth.input_features["observation.images.depth"] = PolicyFeature(FeatureType.VISUAL, (1, 32, 32))
    with pytest.raises(ValueError, match="RGB"):
        FeedbackGuidedDiffusionPolicy(depth)


def test_non_finite_actions_never_leave_the_policy():
    policy = tiny_policy(guidance="off")
    with torch.no_grad():
        next(policy.diffusion.unet.parameters()).fill_(float("nan"))  # a broken denoiser
    with pytest.raises(RuntimeError, match="non-finite actions"), torch.inference_mode():
        policy.select_action(observation())
    assert len(policy._queues["action"]) == 0  # nothing was queued for later calls either


def test_constant_training_dimension_does_not_explode_out_of_distribution():
    import numpy as np

    from lerobot_fbwm.policy.processor_fbwm import make_fbwm_pre_post_processors
    from tests.fbwm_helpers import tiny_config

    config = tiny_config()
    stats = {
        "observation.state": {"min": np.array([0.0, -1.0, -1.0, 0.0]), "max": np.array([0.0, 1.0, 1.0, 2.0])},
        "observation.environment_state": {"min": np.array([-1.0, -1.0]), "max": np.array([1.0, 1.0])},
        "action": {"min": np.full(4, -1.0), "max": np.full(4, 1.0)},
    }
    preprocessor, _ = make_fbwm_pre_post_processors(config, stats)
    batch = {
        "observation.state": torch.tensor([[0.1, 0.5, 0.0, 1.0]]),
        "observation.environment_state": torch.zeros(1, 2),
    }
    normalized = preprocessor(batch)["observation.state"][0]
    # dim 0 was constant (0) in the demos: it takes the median range 2, so 0.1 maps to 0.1, not 0.1 / 1e-8.
    assert normalized[0].item() == pytest.approx(0.1)
    assert normalized[1:].tolist() == pytest.approx([0.5, 0.0, 0.0])  # ordinary dims: LeRobot's MIN_MAX


def test_nearly_constant_training_dimension_gets_its_feature_scale():
    """A joint the expert never moves but that jitters by 1e-3 (r1lite joint 5) must not become ~100."""
    import numpy as np

    from lerobot_fbwm.policy.processor_fbwm import make_fbwm_pre_post_processors
    from tests.fbwm_helpers import tiny_config

    config = tiny_config()
    stats = {
        # ranges 1.6e-3, 2, 2, 1 -> median 1 (torch's lower middle): dim 0 is 1.6e-3 / 1 < 1 %.
        "observation.state": {
            "min": np.array([-8e-4, -1.0, -1.0, 0.0]),
            "max": np.array([8e-4, 1.0, 1.0, 1.0]),
        },
        "observation.environment_state": {"min": np.array([-1.0, -1.0]), "max": np.array([1.0, 1.0])},
        "action": {"min": np.array([-8e-4, -1.0, -1.0, -1.0]), "max": np.array([8e-4, 1.0, 1.0, 1.0])},
    }
    preprocessor, postprocessor = make_fbwm_pre_post_processors(config, stats)
    batch = {
        "observation.state": torch.tensor([[0.1, 0.5, 0.0, 0.5]]),
        "observation.environment_state": torch.zeros(1, 2),
    }
    normalized = preprocessor(batch)["observation.state"][0]
    # dim 0: centre 0, new range 1 -> 0.1 rad maps to 0.2 instead of 0.1 / 8e-4 = 125.
    assert normalized[0].item() == pytest.approx(0.2, abs=1e-6)
    assert normalized[1:].tolist() == pytest.approx([0.5, 0.0, 0.0])
    # Actions keep the demo range: the policy cannot move that joint more than the demos did.
    action = postprocessor(torch.tensor([[0.5, 0.5, 0.5, 0.5]]))
    assert action[0].tolist() == pytest.approx([4e-4, 0.5, 0.5, 0.5], abs=1e-6)

    config.normalization_min_range_ratio = 0.0  # only exactly constant dims are widened then
    config.input_clip_margin = None  # (the clamp would hold it at 2, see test_normalisation.py)
    preprocessor, _ = make_fbwm_pre_post_processors(config, stats)
    assert preprocessor(batch)["observation.state"][0, 0].item() == pytest.approx(0.1 / 8e-4, rel=1e-4)
