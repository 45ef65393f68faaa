"""The learned success value (value.py) and guidance with it (``--policy.energy``): targets, calibration,
configuration errors, the energy forms, and training it with ``lerobot-train`` on a labelled dataset."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lerobot_fbwm.bench.studies.oracle import auroc
from lerobot_fbwm.policy.value import SUCCESS_FEATURE, SUCCESS_KEY, EpisodeOutcomes, calibration
from tests.fbwm_helpers import (
    GOAL_DIM,
    STATE_DIM,
    last_action_of_two_chunks,
    observation,
    pretrained_dir,
    run_lerobot_train,
    tiny_policy,
    train_tiny,
)


def test_success_to_go_targets_by_hand():
    # Dataset-wide frame indices: episode 0 is frames 0-13 and succeeds first at frame 10, episode 1
    # (frames 14-18) never, episode 2 (frames 19-28) first at frame 21; T_a = 8, gamma = 0.5.
    labels = [f >= 10 for f in range(14)] + [False] * 5 + [f >= 2 for f in range(10)]
    outcomes = EpisodeOutcomes.from_columns([0] * 14 + [1] * 5 + [2] * 10, list(range(29)), labels)
    assert outcomes.first_success.tolist() == [10, -1, 21]
    assert outcomes.succeeded.tolist() == [True, False, True]
    episodes = torch.tensor([0, 0, 0, 0, 0, 1, 2, 2])
    targets = outcomes.targets(episodes, torch.tensor([0, 2, 3, 10, 13, 18, 19, 28]), 0.5, 8)
    # ceil(10/8) = 2 chunks to go, ceil(8/8) = 1, ceil(7/8) = 1, then done; a failed episode is 0.
    assert targets.tolist() == [0.25, 0.5, 0.5, 1.0, 1.0, 0.0, 0.5, 1.0]
    # Labels may be (1,) arrays, as LeRobot datasets store them.
    again = EpisodeOutcomes.from_columns([0, 0], [0, 1], [np.array([False]), np.array([True])])
    assert again.first_success.tolist() == [1]


def test_calibration_by_hand():
    found = calibration([0.05, 0.15, 0.95, 0.85], [0.0, 1.0, 1.0, 1.0], bins=2)
    assert found["brier"] == pytest.approx((0.05**2 + 0.85**2 + 0.05**2 + 0.15**2) / 4)
    low, high = found["reliability"]
    assert (low["count"], low["predicted"], low["observed"]) == (2, pytest.approx(0.1), 0.5)
    assert (high["count"], high["predicted"], high["observed"]) == (2, pytest.approx(0.9), 1.0)
    assert found["ece"] == pytest.approx(0.5 * 0.4 + 0.5 * 0.1)
    assert calibration([], [])["brier"] is None


def test_value_energy_needs_a_value():
    with pytest.raises(ValueError, match="value_head=false"):
        tiny_policy(energy="value")
    policy = tiny_policy()
    with pytest.raises(ValueError, match="has none"):
        policy.configure_guidance(energy="mixed")
    with pytest.raises(ValueError, match="value_gate_threshold"):
        policy.configure_guidance(value_gate_threshold=0.5)
    with pytest.raises(ValueError, match="num_candidates >= 2"):
        tiny_policy(value_head=True, energy="value", value_horizon_chunks=1)
    with pytest.raises(ValueError, match="`energy` must be one of"):
        tiny_policy(value_head=True, energy="success")


def test_a_value_free_checkpoint_refuses_the_value_energy(tmp_path):
    from lerobot_fbwm.policy.modeling_fbwm import FeedbackGuidedDiffusionPolicy

    tiny_policy().save_pretrained(tmp_path / "ckpt")
    loaded = FeedbackGuidedDiffusionPolicy.from_pretrained(tmp_path / "ckpt")
    assert loaded.value is None
    with pytest.raises(ValueError, match="Train one on rollouts"):
        loaded.configure_guidance(energy="value")
    # A config asking for a value whose weights the checkpoint lacks is refused by name.
    config = loaded.config
    config.value_head = True
    with pytest.raises(ValueError, match="success value"):
        FeedbackGuidedDiffusionPolicy.from_pretrained(tmp_path / "ckpt", config=config)


def _begin(policy, obs: dict) -> None:
    """One control step on ``obs`` (a frame repeated n_obs_steps times): the guide takes z_t."""
    cond = policy.diffusion._prepare_global_conditioning({k: torch.stack([v, v], 1) for k, v in obs.items()})
    policy.guide.begin_chunk(cond)


def _value_policy(**overrides):
    policy = tiny_policy(seed=3, value_head=True, **overrides)
    torch.manual_seed(11)
    for parameter in policy.value.parameters():  # a value that varies over the latents
        torch.nn.init.normal_(parameter, std=0.5)
    return policy


def test_value_energy_at_zero_strength_equals_off_bit_for_bit():
    noise = torch.randn(1, 8, STATE_DIM, generator=torch.Generator().manual_seed(2))
    policy = _value_policy(guidance_scale=0.0, energy="value")

    def run() -> torch.Tensor:
        torch.manual_seed(0)  # the DDPM sampler's own draws
        return last_action_of_two_chunks(policy, noise)

    zero = run()
    policy.configure_guidance(guidance="off")
    off = run()
    assert torch.equal(zero, off)
    # And with strength the value's guidance changes the action (the step form, on the last steps).
    policy.configure_guidance(guidance="feedback", guidance_form="step", guidance_step=0.3, energy="value")
    assert not torch.allclose(run(), off)


def test_value_guidance_raises_the_predicted_value_of_the_executed_chunk():
    policy = _value_policy(guidance_form="step", guidance_step=0.3, energy="value")
    guide = policy.guide
    obs = observation(batch_size=4)
    noise = torch.randn(4, 8, STATE_DIM, generator=torch.Generator().manual_seed(4))

    def chunk_value(**fields) -> torch.Tensor:
        policy.configure_guidance(**fields)
        torch.manual_seed(0)
        with torch.inference_mode():
            actions = policy.diffusion.generate_actions(
                {k: torch.stack([v, v], 1) for k, v in obs.items()}, noise=noise.clone()
            )
        # generate_actions returns the executed slice; pad it back into a horizon for the world model.
        full = torch.zeros(4, policy.config.horizon, STATE_DIM)
        full[:, guide.chunk_start : guide.chunk_end] = actions
        with torch.inference_mode():
            return guide.value(guide.predict(guide.latent, guide.guidance_correction(), full))

    guided = chunk_value(guidance_step=0.3)
    unguided = chunk_value(guidance_step=0.0)
    assert guided.mean() > unguided.mean() + 1e-4


def test_sample_and_rank_with_the_value_runs_the_highest_value_candidate():
    batch, num = 3, 5
    policy = _value_policy(guidance_scale=0.0, num_candidates=num, energy="value")
    guide = policy.guide
    obs = observation(batch_size=batch)
    with torch.inference_mode():
        _begin(policy, obs)
        samples = torch.randn(batch * num, 8, STATE_DIM, generator=torch.Generator().manual_seed(5))
        picked = guide.pick_candidates(samples)
        values = guide.value(guide.predict(guide.latent, guide.guidance_correction(), samples)).reshape(
            batch, num
        )
    best = values.argmax(1)
    assert torch.equal(picked, samples.reshape(batch, num, 8, -1)[torch.arange(batch), best])
    assert torch.equal(guide.last_choice, best)
    # mixed: E_ctrl - lambda_V V; a huge lambda_V ranks by the value alone.
    policy.configure_guidance(energy="mixed", value_weight=1e6)
    with torch.inference_mode():
        _begin(policy, obs)
        assert torch.equal(guide.pick_candidates(samples), picked)


@pytest.mark.parametrize("confident", [True, False])
def test_the_value_gate_leaves_confident_observations_unguided(confident):
    batch, num = 3, 4
    policy = _value_policy(guidance_scale=0.0, num_candidates=num, energy="value", value_gate_threshold=0.5)
    guide = policy.guide
    # V(z_t) ~ 1 everywhere (confident) or ~ 0; the candidates' values still differ through the net.
    torch.nn.init.constant_(policy.value.net[-1].bias, 30.0 if confident else -30.0)
    obs = observation(batch_size=batch)
    samples = torch.randn(batch * num, 8, STATE_DIM, generator=torch.Generator().manual_seed(6))
    with torch.inference_mode():
        _begin(policy, obs)
        assert guide.gate is not None and bool(guide.gate.any()) != confident
        picked = guide.pick_candidates(samples)
        logits = policy.value.logits(guide.predict(guide.latent, guide.guidance_correction(), samples))
    first = samples.reshape(batch, num, 8, -1)[:, 0]
    if confident:  # the unguided first candidate everywhere
        assert torch.equal(picked, first)
    else:  # ranked: the highest value (logit) runs
        best = logits.reshape(batch, num).argmax(1)
        assert torch.equal(picked, samples.reshape(batch, num, 8, -1)[torch.arange(batch), best])
        assert not torch.equal(picked, first)


def test_the_imagined_horizon_rolls_the_base_policy_on_predicted_latents():
    batch, num = 2, 3
    policy = _value_policy(guidance_scale=0.0, num_candidates=num, energy="value", value_horizon_chunks=1)
    guide = policy.guide
    obs = observation(batch_size=batch)
    samples = torch.randn(batch * num, 8, STATE_DIM, generator=torch.Generator().manual_seed(7))
    with torch.inference_mode():
        _begin(policy, obs)
        guide.generator = torch.Generator().manual_seed(9)
        guide.base_sampler = lambda c, prior: super(
            type(policy.diffusion), policy.diffusion
        ).conditional_sample(c.shape[0], c, None, prior)
        torch.manual_seed(1)  # the DDPM sampler's own draws, the same in both
        energy, _ = guide.scored(
            guide.latent, guide.guidance_correction(), samples, guide.weights(), horizon=1
        )
        # By hand: the predicted latent, the base policy's chunk conditioned on (z_t, z_pred), its outcome.
        latent = guide.rows(guide.latent, batch * num)
        predicted = guide.predict(guide.latent, guide.guidance_correction(), samples)
        prior = torch.randn((1, 8, STATE_DIM), generator=torch.Generator().manual_seed(9))
        torch.manual_seed(1)
        chunk = guide.base_sampler(
            torch.cat([latent, predicted], -1), prior.expand(batch * num, -1, -1).contiguous()
        )
        final = policy.world_model(predicted, guide.executed_chunk(chunk))
        one_step, _ = guide.scored(
            guide.latent, guide.guidance_correction(), samples, guide.weights(), horizon=0
        )
        expected = -guide.value(final)
    assert torch.allclose(energy, expected)
    assert not torch.allclose(energy, one_step)


def _labelled_dataset(root, episodes: int = 12, length: int = 24):
    """The point task, with a per-frame success label: episodes whose goal lies right of 0 succeed
    (from frame 12 on), the others fail, so the goal in the latent tells them apart."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": None},
        "observation.environment_state": {"dtype": "float32", "shape": (GOAL_DIM,), "names": None},
        "action": {"dtype": "float32", "shape": (STATE_DIM,), "names": None},
        **SUCCESS_FEATURE,
    }
    dataset = LeRobotDataset.create(
        "local/value_labels", fps=10, features=features, root=root, use_videos=False
    )
    rng = np.random.default_rng(0)
    outcomes = []
    for episode in range(episodes):
        goal = np.array([(1 if episode % 2 else -1) * rng.uniform(0.3, 1.0), rng.uniform(-1, 1)])
        position = rng.uniform(-1, 1, 2)
        success = goal[0] > 0
        outcomes.append(success)
        for step in range(length):
            push = np.clip(goal - position, -0.1, 0.1)
            dataset.add_frame(
                {
                    "observation.state": np.concatenate([position, push]).astype(np.float32),
                    "observation.environment_state": goal.astype(np.float32),
                    "action": np.concatenate([push, push]).astype(np.float32),
                    SUCCESS_KEY: np.array([bool(success and step >= 12)]),
                    "task": "reach",
                }
            )
            position = position + push
        dataset.save_episode()
    dataset.finalize()
    return dataset, outcomes


def test_the_value_trains_on_labelled_rollouts_and_separates_success_from_failure(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_fbwm.bench.training import world_model_training_flags
    from lerobot_fbwm.policy.modeling_fbwm import FeedbackGuidedDiffusionPolicy

    dataset, outcomes = _labelled_dataset(tmp_path / "data")
    base = train_tiny(("local/value_labels", str(tmp_path / "data")), tmp_path / "base", 2)
    config = FeedbackGuidedDiffusionPolicy.from_pretrained(base).config
    flags = world_model_training_flags(
        base, config, 12, 300, True, {"value_head": True, "freeze_world_model": True, "memory_on_save": False}
    )
    out = tmp_path / "value"
    run_lerobot_train(
        [
            *flags,
            "--dataset.repo_id=local/value_labels",
            f"--dataset.root={tmp_path / 'data'}",
            "--steps=300",
            "--batch_size=32",
            "--save_freq=300",
            "--num_workers=0",
            "--env_eval_freq=0",
            "--wandb.enable=false",
            f"--output_dir={out}",
        ]
    )
    trained = FeedbackGuidedDiffusionPolicy.from_pretrained(pretrained_dir(out))
    original = FeedbackGuidedDiffusionPolicy.from_pretrained(base)
    # Policy and world model frozen: the same tensors; only the value was trained.
    for name, tensor in original.state_dict().items():
        if name.startswith(("diffusion.", "world_model.")):
            assert torch.equal(tensor, trained.state_dict()[name]), name
    from lerobot_fbwm.policy.processor_fbwm import make_fbwm_pre_post_processors

    stats = LeRobotDataset("local/value_labels", root=tmp_path / "data").meta.stats
    preprocessor, _ = make_fbwm_pre_post_processors(trained.config, stats)
    frames = LeRobotDataset("local/value_labels", root=tmp_path / "data")
    start_values = []
    for episode in range(len(outcomes)):
        item = frames[int(frames.meta.episodes["dataset_from_index"][episode])]
        batch = preprocessor({k: v[None] for k, v in item.items() if k.startswith("observation.")})
        latent = trained.encode_frames({k: batch[k][:, None] for k in trained.config.input_features})[:, 0]
        start_values.append(float(trained.value(latent)))
    assert auroc(start_values, outcomes) > 0.9
    assert np.mean([v for v, s in zip(start_values, outcomes, strict=True) if s]) > 0.5
    assert np.mean([v for v, s in zip(start_values, outcomes, strict=True) if not s]) < 0.3


def test_collected_demos_carry_the_per_frame_success_label(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.envs.configs import EnvConfig

    from lerobot_fbwm.sim.collection import collect

    cfg = EnvConfig.get_choice_class("r1lite_sim")(task="pick_place")
    collect(
        cfg, 1, "local/labelled", tmp_path / "demos", progress=False, use_videos=False, post_success_steps=5
    )
    dataset = LeRobotDataset("local/labelled", root=tmp_path / "demos")
    assert dataset.meta.features[SUCCESS_KEY]["dtype"] == "bool"
    labels = [bool(v) for v in dataset.hf_dataset[SUCCESS_KEY]]
    # False until the success step, then True for it and the 5 post-success frames.
    assert labels == [False] * (len(labels) - 6) + [True] * 6


def test_imagined_chunks_take_their_own_denoising_steps():
    policy = _value_policy(
        num_candidates=2, energy="value", value_horizon_chunks=1, value_horizon_denoising_steps=1
    )
    diffusion = policy.diffusion
    own = diffusion.num_inference_steps
    cond = torch.randn(3, 2 * policy.config.latent_dim)
    prior = torch.randn(3, 8, STATE_DIM, generator=torch.Generator().manual_seed(3))
    with torch.inference_mode():
        torch.manual_seed(0)
        coarse = diffusion._imagined_chunk(cond, prior.clone())
        assert len(diffusion.noise_scheduler.timesteps) == 1 and diffusion.num_inference_steps == own
        policy.config.value_horizon_denoising_steps = None
        torch.manual_seed(0)
        full = diffusion._imagined_chunk(cond, prior.clone())
        assert len(diffusion.noise_scheduler.timesteps) == own
    assert coarse.shape == full.shape and not torch.allclose(coarse, full)
    with pytest.raises(ValueError, match="value_horizon_denoising_steps"):
        policy.configure_guidance(value_horizon_denoising_steps=0)
