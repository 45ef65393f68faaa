"""`lerobot-train --policy.type=fbwm` end to end: logs, ready checkpoint, wrap path, save/load, Hub."""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
from pathlib import Path
from unittest.mock import patch

import pytest
import torch
from safetensors.torch import load_file, save_file

from lerobot_fbwm.policy.base_policy import base_policy_stats
from lerobot_fbwm.policy.expert_memory import EXPERT_MEMORY_FILE
from lerobot_fbwm.policy.modeling_fbwm import FeedbackGuidedDiffusionPolicy
from lerobot_fbwm.policy.processor_fbwm import make_fbwm_pre_post_processors
from tests.fbwm_helpers import (
    TINY_POLICY_FLAGS,
    FolderHub,
    diffusion_flags,
    observation,
    pretrained_dir,
    read_json,
    run_cli,
    train_tiny,
)

pytestmark = pytest.mark.slow
STEPS = 6


def _train(
    dataset: tuple[str, str], output_dir: Path, policy_type: str = "fbwm", extra: list[str] = ()
) -> Path:
    policy_flags = TINY_POLICY_FLAGS if policy_type == "fbwm" else diffusion_flags()
    return train_tiny(dataset, output_dir, STEPS, policy_type, policy_flags, extra)


@pytest.fixture(scope="module")
def state_checkpoint(state_dataset, tmp_path_factory) -> Path:
    return _train(state_dataset, tmp_path_factory.mktemp("train") / "state")


def _normalizer_state(checkpoint: Path) -> dict[str, torch.Tensor]:
    return load_file(next(checkpoint.glob("policy_preprocessor_step_*_normalizer_processor.safetensors")))


def _select_chunk(policy, obs, seed: int = 0) -> torch.Tensor:
    policy.reset()
    torch.manual_seed(seed)
    with torch.inference_mode():
        return torch.stack(
            [policy.select_action(dict(obs)) for _ in range(policy.config.n_action_steps)], dim=1
        )


def test_train_state_logs_losses_and_writes_ready_checkpoint(state_dataset, tmp_path, capfd):
    checkpoint = _train(state_dataset, tmp_path / "run")
    logs = "".join(capfd.readouterr())
    dp = [float(v) for v in re.findall(r"dp_loss:([0-9.]+)", logs)]
    wm = [float(v) for v in re.findall(r"wm_loss:([0-9.]+)", logs)]
    assert len(dp) == STEPS and len(wm) == STEPS, logs[-2000:]
    assert all(v > 0 for v in dp + wm), (dp, wm)
    files = {p.name for p in checkpoint.iterdir()}
    assert {"config.json", "model.safetensors", EXPERT_MEMORY_FILE, "policy_preprocessor.json"} <= files
    policy = FeedbackGuidedDiffusionPolicy.from_pretrained(checkpoint)
    # Memory = every frame of the 4 x 30-frame dataset, encoded with the final encoder.
    assert len(policy.expert_memory) == 120
    assert policy.expert_memory.metadata["train_step"] == str(STEPS)
    assert int(policy.train_step) == STEPS
    assert policy.config.guidance == "off"  # the shipped default (configuration_fbwm.py says why)
    dataset_actions = read_json(Path(state_dataset[1]) / "meta" / "info.json")["features"]["action"]["names"]
    assert policy.config.action_feature_names == dataset_actions  # kept for lerobot-rollout and eval checks
    policy.record_evaluation()
    chunk = _select_chunk(policy, observation(batch_size=2))
    assert chunk.shape == (2, 4, 4) and torch.isfinite(chunk).all()
    assert policy.guide.last_chunk_energy is not None


def test_train_with_camera(camera_dataset, tmp_path, capfd):
    checkpoint = _train(camera_dataset, tmp_path / "cam")
    logs = "".join(capfd.readouterr())
    assert "wm_loss:" in logs and "dp_loss:" in logs
    policy = FeedbackGuidedDiffusionPolicy.from_pretrained(checkpoint)
    assert policy.config.latent_dim == 4 + 2 + 2 * 8  # state + env + 8 keypoints x 2
    assert len(policy.expert_memory) == 60
    chunk = _select_chunk(policy, observation(batch_size=1, image_size=32))
    assert torch.isfinite(chunk).all()


def test_wrap_trained_diffusion_checkpoint_trains_only_world_model(state_dataset, tmp_path, capfd):
    base = _train(state_dataset, tmp_path / "base", policy_type="diffusion")
    capfd.readouterr()
    wrapped = _train(state_dataset, tmp_path / "wrapped", extra=[f"--policy.base_policy_path={base}"])
    logs = "".join(capfd.readouterr())
    # Only the world model trains: the frozen U-Net is not run at all (no dp_loss to log).
    assert "wm_loss:" in logs and "dp_loss:" not in logs
    base_weights, wrapped_weights = (
        load_file(base / "model.safetensors"),
        load_file(wrapped / "model.safetensors"),
    )
    diffusion_keys = [k for k in base_weights if k.startswith("diffusion.")]
    assert diffusion_keys and all(torch.equal(base_weights[k], wrapped_weights[k]) for k in diffusion_keys)
    initial = FeedbackGuidedDiffusionPolicy(FeedbackGuidedDiffusionPolicy.from_pretrained(wrapped).config)
    assert any(
        not torch.equal(v, initial.state_dict()[k])
        for k, v in wrapped_weights.items()
        if k.startswith("world_model.")
    )
    policy = FeedbackGuidedDiffusionPolicy.from_pretrained(wrapped)
    assert torch.isfinite(_select_chunk(policy, observation())).all()
    # The frozen policy keeps the normalisation it was trained with: its mapping (LeRobot's diffusion
    # default has no ENV entry, fbwm's normalises ENV MIN_MAX) and its stats.
    base_mapping = json.loads((base / "config.json").read_text())["normalization_mapping"]
    assert "ENV" not in base_mapping
    assert {k: v.value for k, v in policy.config.normalization_mapping.items()} == base_mapping
    saved_steps = json.loads((wrapped / "policy_preprocessor.json").read_text())["steps"]
    saved_map = next(s for s in saved_steps if s["registry_name"] == "normalizer_processor")["config"][
        "norm_map"
    ]
    assert "ENV" not in saved_map
    assert _normalizer_state(wrapped).keys() == _normalizer_state(base).keys()
    assert all(torch.equal(v, _normalizer_state(base)[k]) for k, v in _normalizer_state(wrapped).items())
    # A plain diffusion checkpoint has no world model to start from.
    with pytest.raises(ValueError, match="needs an fbwm checkpoint"):
        FeedbackGuidedDiffusionPolicy(
            dataclasses.replace(policy.config, base_policy_path=str(base), load_base_world_model=True)
        )


@pytest.mark.parametrize("freeze", [True, False])
def test_warm_start_from_fbwm_checkpoint_loads_policy_and_world_model(state_checkpoint, freeze):
    base = FeedbackGuidedDiffusionPolicy.from_pretrained(state_checkpoint)
    config = dataclasses.replace(
        base.config,
        base_policy_path=str(state_checkpoint),
        freeze_base_policy=freeze,
        load_base_world_model=True,
    )
    policy = FeedbackGuidedDiffusionPolicy(config)
    base_state, state = base.state_dict(), policy.state_dict()
    loaded = [k for k in base_state if k.startswith(("diffusion.", "world_model."))]
    assert any(k.startswith("world_model.") for k in loaded)
    assert all(torch.equal(base_state[k], state[k]) for k in loaded)
    assert int(policy.train_step) == 0 and int(base.train_step) == STEPS  # a new run, not a resume
    assert policy.policy_frozen is freeze
    assert all(p.requires_grad is not freeze for p in policy.diffusion.parameters())
    assert len(policy.get_optim_params()) == (1 if freeze else 2)
    # Processors for a new dataset: the wrapped checkpoint's stats, not the new dataset's.
    other = {
        key: {k: v + 5.0 for k, v in stats.items()}
        for key, stats in base_policy_stats(str(state_checkpoint)).items()
    }
    preprocessor, postprocessor = make_fbwm_pre_post_processors(config, other)
    normalizer = next(s for s in preprocessor.steps if type(s).__name__ == "NormalizerProcessorStep")
    for step in (normalizer, postprocessor.steps[0]):
        assert step.state_dict().keys() == _normalizer_state(state_checkpoint).keys()
        assert all(
            torch.equal(v, _normalizer_state(state_checkpoint)[k]) for k, v in step.state_dict().items()
        )


def test_warm_start_flags_need_a_base_policy_path(state_checkpoint):
    config = FeedbackGuidedDiffusionPolicy.from_pretrained(state_checkpoint).config
    for flags in ({"load_base_world_model": True}, {"freeze_base_policy": False}):
        with pytest.raises(ValueError, match="base_policy_path"):
            dataclasses.replace(config, base_policy_path=None, **flags)


def test_save_load_same_actions(state_checkpoint, tmp_path):
    policy = FeedbackGuidedDiffusionPolicy.from_pretrained(state_checkpoint)
    policy.save_pretrained(tmp_path / "copy")
    reloaded = FeedbackGuidedDiffusionPolicy.from_pretrained(tmp_path / "copy")
    obs = observation(batch_size=2, seed=5)
    assert torch.equal(_select_chunk(policy, obs, seed=3), _select_chunk(reloaded, obs, seed=3))
    assert torch.equal(policy.expert_memory.latents, reloaded.expert_memory.latents)


def test_push_to_fake_hub_and_load_by_repo_id(state_dataset, tmp_path, monkeypatch):
    from huggingface_hub import constants

    hub = FolderHub(tmp_path / "hub_cache")
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(hub.cache_dir))
    repo_id = "fbwm-tests/tiny-policy"
    with (
        patch("huggingface_hub.HfApi.create_repo", lambda self, repo_id, **kw: hub.create_repo(repo_id)),
        patch("huggingface_hub.HfApi.upload_folder", lambda self, **kw: hub.upload_folder(**kw)),
        patch("huggingface_hub.ModelCard.validate", lambda self, *a, **kw: None),
    ):
        _train(
            state_dataset,
            tmp_path / "run",
            extra=["--policy.push_to_hub=true", f"--policy.repo_id={repo_id}"],
        )
    pushed = hub.files(repo_id)
    needed = {
        "config.json",
        "model.safetensors",
        EXPERT_MEMORY_FILE,
        "policy_preprocessor.json",
        "policy_postprocessor.json",
    }
    assert needed <= pushed, pushed
    assert any(name.startswith("policy_preprocessor_step") for name in pushed)
    from_hub = FeedbackGuidedDiffusionPolicy.from_pretrained(repo_id, cache_dir=str(hub.cache_dir))
    local = FeedbackGuidedDiffusionPolicy.from_pretrained(pretrained_dir(tmp_path / "run"))
    assert len(from_hub.expert_memory) == len(local.expert_memory) > 0
    obs = observation()
    assert torch.equal(_select_chunk(from_hub, obs), _select_chunk(local, obs))


def test_missing_or_corrupt_world_model_tensors_are_refused(state_checkpoint, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(state_checkpoint, broken)
    weights = load_file(broken / "model.safetensors")
    save_file(
        {k: v for k, v in weights.items() if not k.startswith("world_model.")}, broken / "model.safetensors"
    )
    with pytest.raises(ValueError, match="holds no world model"):
        FeedbackGuidedDiffusionPolicy.from_pretrained(broken)
    nan_weights = dict(weights)
    key = next(k for k in weights if k.startswith("world_model."))
    nan_weights[key] = torch.full_like(weights[key], float("nan"))
    save_file(nan_weights, broken / "model.safetensors")
    with pytest.raises(ValueError, match="NaN or inf"):
        FeedbackGuidedDiffusionPolicy.from_pretrained(broken)
    (broken / "model.safetensors").write_bytes((state_checkpoint / "model.safetensors").read_bytes()[:200])
    with pytest.raises(ValueError, match="corrupt or unreadable"):
        FeedbackGuidedDiffusionPolicy.from_pretrained(broken)


def test_missing_memory_file_then_calibrate_command(state_checkpoint, state_dataset, tmp_path):
    from lerobot_fbwm.scripts import calibrate

    stripped = tmp_path / "no_memory"
    shutil.copytree(state_checkpoint, stripped)
    (stripped / EXPERT_MEMORY_FILE).unlink()
    policy = FeedbackGuidedDiffusionPolicy.from_pretrained(stripped)
    assert policy.expert_memory.is_empty
    policy.configure_guidance(guidance="feedback")  # guidance needs the memory (off, the default, does not)
    with pytest.raises(RuntimeError, match="lerobot-fbwm-calibrate"), torch.inference_mode():
        policy.select_action(observation())
    (stripped / EXPERT_MEMORY_FILE).write_bytes(b"not a safetensors file")
    with pytest.raises(ValueError, match="corrupt or unreadable.*lerobot-fbwm-calibrate"):
        FeedbackGuidedDiffusionPolicy.from_pretrained(stripped)

    repo_id, root = state_dataset
    (stripped / EXPERT_MEMORY_FILE).unlink()
    run_cli(
        calibrate.main,
        [
            "lerobot-fbwm-calibrate",
            f"--policy.path={stripped}",
            f"--dataset.repo_id={repo_id}",
            f"--dataset.root={root}",
        ],
    )
    recalibrated = FeedbackGuidedDiffusionPolicy.from_pretrained(stripped)
    original = FeedbackGuidedDiffusionPolicy.from_pretrained(state_checkpoint)
    assert torch.allclose(recalibrated.expert_memory.latents, original.expert_memory.latents, atol=1e-5)
    assert torch.allclose(
        recalibrated.expert_memory.controllability, original.expert_memory.controllability, rtol=1e-4
    )
    assert read_json(stripped / "config.json")["type"] == "fbwm"


def test_checkpoint_memory_holds_calibrated_gain_and_gate_distances(state_checkpoint, tmp_path):
    from safetensors.torch import load_file, save_file

    policy = FeedbackGuidedDiffusionPolicy.from_pretrained(state_checkpoint)
    memory = policy.expert_memory
    latent_dim = policy.config.latent_dim
    assert memory.feedback_gain_dt.shape == (latent_dim,) and memory.residual_autocorrelation.shape == (
        latent_dim,
    )
    assert ((memory.feedback_gain_dt >= 0) & (memory.feedback_gain_dt < 2)).all()
    # Gain 0 exactly where the residual's lag-1 autocorrelation is at most 1/3 (feedback_gain.py).
    assert (memory.feedback_gain_dt[memory.residual_autocorrelation <= 0.33] == 0).all()
    assert (
        memory.gate_distances.numel() > 0 and (memory.gate_distances[1:] >= memory.gate_distances[:-1]).all()
    )
    assert 0 < memory.gate_threshold(0.5) <= memory.gate_threshold(0.95)

    policy.configure_guidance(guidance="feedback", feedback_gain="calibrated", guidance_gate_quantile=0.95)
    assert torch.allclose(policy.observer.gain, memory.feedback_gain_dt / policy.config.feedback_dt)
    chunk = _select_chunk(policy, observation(batch_size=2))
    assert chunk.shape == (2, 4, 4) and torch.isfinite(chunk).all()

    # A format-1 memory (no calibration tensors) cannot serve `calibrated` or the gate.
    old = tmp_path / "old_memory"
    shutil.copytree(state_checkpoint, old)
    tensors = load_file(old / EXPERT_MEMORY_FILE)
    save_file({k: tensors[k] for k in ("latents", "controllability")}, old / EXPERT_MEMORY_FILE)
    old_policy = FeedbackGuidedDiffusionPolicy.from_pretrained(old)
    old_policy.configure_guidance(guidance="feedback", feedback_gain="calibrated")
    with (
        pytest.raises(ValueError, match="no calibrated gain.*lerobot-fbwm-calibrate"),
        torch.inference_mode(),
    ):
        old_policy.select_action(observation())
    old_policy.configure_guidance(feedback_gain=0.5, guidance_gate_quantile=0.9)
    with (
        pytest.raises(ValueError, match="held-out demo distances.*lerobot-fbwm-calibrate"),
        torch.inference_mode(),
    ):
        old_policy.select_action(observation())


_IO_EVENTS: list[tuple] | None = None  # the audit hook below records only while this is a list


def _record_io(event: str, args: tuple) -> None:
    if _IO_EVENTS is not None and (
        event in ("open", "os.listdir", "os.scandir", "urllib.Request") or event.startswith("socket.")
    ):
        _IO_EVENTS.append((event, str(args[0])[:120] if args else ""))


def test_config_construction_does_no_file_or_network_io(state_checkpoint):
    import sys

    from lerobot_fbwm.policy.configuration_fbwm import FeedbackGuidedDiffusionConfig

    global _IO_EVENTS
    FeedbackGuidedDiffusionConfig()  # the validation's lazy imports read files once; not what is tested
    sys.addaudithook(_record_io)
    _IO_EVENTS = []
    try:
        wrapped = FeedbackGuidedDiffusionConfig(base_policy_path=str(state_checkpoint))
        FeedbackGuidedDiffusionConfig(base_policy_path="someone/a-diffusion-policy-on-the-hub")
        dataclasses.replace(wrapped, guidance_step=0.2, feedback_gain=[0.5, 0.3])
        events, _IO_EVENTS = _IO_EVENTS, None
    finally:
        _IO_EVENTS = None
    assert events == []
    # The architecture is left as given until the policy adopts it: construction read nothing.
    assert (
        wrapped.down_dims != FeedbackGuidedDiffusionPolicy.from_pretrained(state_checkpoint).config.down_dims
    )


def test_unreachable_base_checkpoint_is_a_clear_error_at_policy_construction(tmp_path):
    from tests.fbwm_helpers import tiny_config

    config = tiny_config(base_policy_path=str(tmp_path / "no-such-checkpoint"))  # constructing is fine
    with pytest.raises(ValueError, match=r"`base_policy_path` .*no-such-checkpoint.* cannot be read"):
        FeedbackGuidedDiffusionPolicy(config)


def test_wrapping_adopts_the_architecture_and_names_window_flags(state_checkpoint):
    trained = FeedbackGuidedDiffusionPolicy.from_pretrained(state_checkpoint).config
    config = dataclasses.replace(
        trained, base_policy_path=str(state_checkpoint), down_dims=(8, 16), kernel_size=3
    )
    policy = FeedbackGuidedDiffusionPolicy(config)
    assert tuple(policy.config.down_dims) == tuple(trained.down_dims)
    assert policy.config.kernel_size == trained.kernel_size
    mismatched = dataclasses.replace(config, horizon=2 * trained.horizon)
    with pytest.raises(ValueError, match=rf"pass --policy.horizon={trained.horizon}"):
        FeedbackGuidedDiffusionPolicy(mismatched)
    with pytest.raises(ValueError, match="only switches the guidance fields"):
        policy.configure_guidance(horizon=2 * trained.horizon)
