"""``guidance_steps`` (tau_g) is now ``guided_denoising_steps``: the old name still works, with a warning,
on the command line, in configure_guidance and in a checkpoint saved before the rename."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from tests.fbwm_helpers import tiny_config, tiny_policy

OLD_CHECKPOINT = Path(__file__).parents[1] / "data" / "tiny_fbwm_checkpoint"


def test_the_old_name_sets_the_new_field_with_a_warning():
    with pytest.warns(FutureWarning, match="guided_denoising_steps"):
        config = tiny_config(guidance_steps=5)
    assert config.guided_denoising_steps == 5 and config.guidance_steps is None
    with pytest.raises(ValueError, match="guided_denoising_steps"):  # validated under its new name
        tiny_config(guided_denoising_steps=11)  # 10 denoising steps


def test_configure_guidance_takes_the_old_name():
    policy = tiny_policy()
    with pytest.warns(FutureWarning, match="guided_denoising_steps"):
        policy.configure_guidance(guidance="feedback", guidance_steps=2)
    assert policy.config.guided_denoising_steps == 2


def test_the_old_cli_flag_parses_into_the_new_field():
    import draccus

    from lerobot_fbwm.policy.configuration_fbwm import FeedbackGuidedDiffusionConfig

    with pytest.warns(FutureWarning):
        config = draccus.parse(FeedbackGuidedDiffusionConfig, args=["--guidance_steps=4"])
    assert config.guided_denoising_steps == 4


def test_a_checkpoint_saved_before_the_rename_loads_with_its_value():
    from lerobot_fbwm.policy.modeling_fbwm import FeedbackGuidedDiffusionPolicy

    saved = json.loads((OLD_CHECKPOINT / "config.json").read_text())
    assert "guided_denoising_steps" not in saved  # written before the rename
    with pytest.warns(FutureWarning):
        policy = FeedbackGuidedDiffusionPolicy.from_pretrained(str(OLD_CHECKPOINT))
    assert policy.config.guided_denoising_steps == saved["guidance_steps"]
    assert policy.config.guidance_steps is None
    assert isinstance(policy.diffusion.unet, torch.nn.Module)
