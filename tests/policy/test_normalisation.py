"""What the policy sees: ENV features normalised, out-of-range inputs clamped, saved processor state."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from lerobot.configs import NormalizationMode
from safetensors.torch import load_file

from lerobot_fbwm.policy.processor_fbwm import make_fbwm_pre_post_processors
from tests.fbwm_helpers import tiny_config

STATS = {
    "observation.state": {"min": np.array([-1.0, -1.0, 0.0, 43.6]), "max": np.array([1.0, 1.0, 2.0, 100.0])},
    # Object / goal positions in metres: a 0.2 m wide workspace.
    "observation.environment_state": {"min": np.array([0.2, -0.2]), "max": np.array([0.4, 0.0])},
    "action": {"min": np.full(4, -1.0), "max": np.full(4, 1.0)},
}


def test_fresh_config_normalises_environment_state_min_max():
    config = tiny_config()
    assert config.normalization_mapping["ENV"] is NormalizationMode.MIN_MAX
    preprocessor, _ = make_fbwm_pre_post_processors(config, STATS)
    batch = {
        "observation.state": torch.tensor([[0.0, 0.0, 1.0, 71.8]]),
        "observation.environment_state": torch.tensor([[0.35, -0.15]]),
    }
    env = preprocessor(batch)["observation.environment_state"][0]
    # Raw metres would be (0.35, -0.15); MIN_MAX over the demo range gives (0.5, -0.5).
    assert env.tolist() == pytest.approx([0.5, -0.5], abs=1e-6)


def test_environment_state_uses_the_near_constant_rule_too():
    config = tiny_config()
    stats = {
        **STATS,
        "observation.environment_state": {"min": np.array([0.2, 0.025]), "max": np.array([0.4, 0.025])},
    }
    preprocessor, _ = make_fbwm_pre_post_processors(config, stats)
    batch = {
        "observation.state": torch.zeros(1, 4),
        "observation.environment_state": torch.tensor([[0.3, 0.075]]),
    }
    env = preprocessor(batch)["observation.environment_state"][0]
    # dim 1 (a cube height that never changed) is widened instead of divided by 1e-8; with two dims the
    # median (torch's lower middle of 0 and 0.2) is 0 too, so it takes the unit half-range: 0.05 m -> 0.05.
    assert env.tolist() == pytest.approx([0.0, 0.05], abs=1e-5)


def test_out_of_range_gripper_is_clamped_to_the_demo_range_plus_margin():
    config = tiny_config()
    preprocessor, _ = make_fbwm_pre_post_processors(config, STATS)
    closed_on_nothing = torch.tensor([[0.0, 0.05, 1.0, 0.0]])  # gripper 0 against a demo minimum of 43.6
    batch = {
        "observation.state": closed_on_nothing,
        "observation.environment_state": torch.tensor([[0.3, -0.1]]),
    }
    state = preprocessor(batch)["observation.state"][0]
    assert state[3].item() == pytest.approx(-1.0 - config.input_clip_margin)  # -2.55 without the clamp
    assert state[:3].tolist() == pytest.approx([0.0, 0.05, 0.0], abs=1e-6)  # in-range dims untouched
    config.input_clip_margin = None
    preprocessor, _ = make_fbwm_pre_post_processors(config, STATS)
    assert preprocessor(batch)["observation.state"][0, 3].item() == pytest.approx(
        -1 - 2 * 43.6 / 56.4, rel=1e-5
    )


def test_clip_margin_is_validated():
    with pytest.raises(ValueError, match="input_clip_margin"):
        tiny_config(input_clip_margin=-0.1)


def test_saved_processor_keeps_env_normalisation_and_the_clamp(tmp_path):
    from lerobot.processor import PolicyProcessorPipeline

    config = tiny_config()
    preprocessor, _ = make_fbwm_pre_post_processors(config, STATS)
    preprocessor.save_pretrained(tmp_path)
    saved = json.loads((tmp_path / "policy_preprocessor.json").read_text())
    names = [step["registry_name"] for step in saved["steps"]]
    assert names[-2:] == ["normalizer_processor", "fbwm_clamp_normalized_inputs"]
    normalizer = saved["steps"][names.index("normalizer_processor")]
    assert normalizer["config"]["norm_map"]["ENV"] == "MIN_MAX"
    stats = load_file(tmp_path / normalizer["state_file"])
    assert torch.allclose(stats["observation.environment_state.min"], torch.tensor([0.2, -0.2]))
    clamp = saved["steps"][-1]["config"]
    assert clamp == {"keys": ["observation.state", "observation.environment_state"], "margin": 1.0}
    reloaded = PolicyProcessorPipeline.from_pretrained(tmp_path, config_filename="policy_preprocessor.json")
    batch = {
        "observation.state": torch.tensor([[0.0, 0.0, 1.0, 0.0]]),
        "observation.environment_state": torch.tensor([[0.35, -0.15]]),
    }
    out = reloaded(batch)
    assert out["observation.environment_state"][0].tolist() == pytest.approx([0.5, -0.5], abs=1e-6)
    assert out["observation.state"][0, 3].item() == pytest.approx(-2.0)
