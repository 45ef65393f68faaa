"""Pre/post-processors of the ``fbwm`` policy: LeRobot's diffusion normalisation steps, unchanged.

The world model, the expert memory and the guidance all work in the policy's normalised spaces, so
they need exactly the normalisation the diffusion policy uses.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.policies.diffusion.processor_diffusion import make_diffusion_pre_post_processors
from lerobot.processor import PolicyAction, PolicyProcessorPipeline

from lerobot_fbwm.configuration_fbwm import FeedbackGuidedDiffusionConfig


def make_fbwm_pre_post_processors(
    config: FeedbackGuidedDiffusionConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Same steps (and registry names) as the diffusion policy, so CLI overrides keep working."""
    return make_diffusion_pre_post_processors(config, dataset_stats)
