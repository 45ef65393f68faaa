"""Pre/post-processors of the ``fbwm`` policy: LeRobot's diffusion normalisation steps.

The world model, the expert memory and the guidance all work in the policy's normalised spaces, so
they use exactly the normalisation the diffusion policy uses, with one robustness fix: a feature
dimension that is constant in the demonstrations (e.g. a joint the expert never moves) gets a unit
half-range instead of LeRobot's 1e-8 denominator, so an out-of-distribution value there (a perturbed
start) stays on the scale of the other inputs instead of becoming ~1e7.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.configs import NormalizationMode
from lerobot.policies.diffusion.processor_diffusion import make_diffusion_pre_post_processors
from lerobot.processor import PolicyAction, PolicyProcessorPipeline

from lerobot_fbwm.configuration_fbwm import FeedbackGuidedDiffusionConfig

# Half-width given to constant dimensions (in the feature's own units, e.g. rad for joints).
DEGENERATE_HALF_RANGE = 1.0


def widen_degenerate_stats(
    config: FeedbackGuidedDiffusionConfig, dataset_stats: dict[str, dict[str, Any]] | None
) -> dict[str, dict[str, Any]] | None:
    """Copy of ``dataset_stats`` where zero-range (MIN_MAX) / zero-std (MEAN_STD) dims get a unit scale."""
    if dataset_stats is None:
        return None
    features = {**config.input_features, **config.output_features}
    widened = {key: dict(stats) for key, stats in dataset_stats.items()}
    for key, feature in features.items():
        mode = config.normalization_mapping.get(feature.type.value)
        stats = widened.get(key)
        if stats is None:
            continue
        if mode is NormalizationMode.MIN_MAX and "min" in stats and "max" in stats:
            low, high = torch.as_tensor(stats["min"]).clone(), torch.as_tensor(stats["max"]).clone()
            constant = (high - low) <= 1e-6
            stats["min"] = torch.where(constant, low - DEGENERATE_HALF_RANGE, low)
            stats["max"] = torch.where(constant, high + DEGENERATE_HALF_RANGE, high)
        elif mode is NormalizationMode.MEAN_STD and "std" in stats:
            std = torch.as_tensor(stats["std"]).clone()
            stats["std"] = torch.where(std <= 1e-6, torch.full_like(std, DEGENERATE_HALF_RANGE), std)
    return widened


def make_fbwm_pre_post_processors(
    config: FeedbackGuidedDiffusionConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Diffusion's steps (same registry names, so CLI overrides keep working), widened stats."""
    return make_diffusion_pre_post_processors(config, widen_degenerate_stats(config, dataset_stats))
