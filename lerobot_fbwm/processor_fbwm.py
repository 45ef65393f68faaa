"""Pre/post-processors of the ``fbwm`` policy: LeRobot's diffusion normalisation steps.

The world model, the expert memory and the guidance all work in the policy's normalised spaces, so
they use exactly the normalisation the diffusion policy uses, with one robustness fix: a feature
dimension that is (nearly) constant in the demonstrations, e.g. a joint the expert never moves and
that only jitters by 1e-3 rad, gets the typical scale of its feature instead of its own tiny range.
Otherwise an out-of-distribution value there (a perturbed start) becomes ~100 (or ~1e7 for an exactly
constant dim, LeRobot's 1e-8 denominator) in the policy input and the latent, while every other
input is in [-1, 1].
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.configs import NormalizationMode
from lerobot.policies.diffusion.processor_diffusion import make_diffusion_pre_post_processors
from lerobot.processor import PolicyAction, PolicyProcessorPipeline

from lerobot_fbwm.base_policy import base_policy_stats
from lerobot_fbwm.configuration_fbwm import FeedbackGuidedDiffusionConfig

# Half-width given to constant dimensions of a feature whose dims are all constant (feature units).
DEGENERATE_HALF_RANGE = 1.0


def _degenerate_dims(scale: torch.Tensor, min_ratio: float) -> tuple[torch.Tensor, float]:
    """(mask of dims below ``min_ratio`` x the feature's median scale or ~0, the scale they take)."""
    typical = float(scale.median())
    degenerate = (scale <= 1e-6) | (scale < min_ratio * typical)
    return degenerate, typical if typical > 1e-6 else 2.0 * DEGENERATE_HALF_RANGE


def widen_degenerate_stats(
    config: FeedbackGuidedDiffusionConfig, dataset_stats: dict[str, dict[str, Any]] | None
) -> dict[str, dict[str, Any]] | None:
    """Copy of ``dataset_stats`` where (nearly) constant input dims get their feature's median scale.

    A dim is degenerate when its range (MIN_MAX) or std (MEAN_STD) is <= 1e-6 or below
    ``config.normalization_min_range_ratio`` times the median over the feature's dims; it keeps its
    centre and takes the median range / std (a unit half-range if the whole feature is constant).
    """
    if dataset_stats is None:
        return None
    # Inputs only: a tiny action range cannot blow up (the postprocessor multiplies by it), and
    # widening it would turn the policy's small output errors into motion the demos never had.
    features = config.input_features
    widened = {key: dict(stats) for key, stats in dataset_stats.items()}
    ratio = config.normalization_min_range_ratio
    for key, feature in features.items():
        mode = config.normalization_mapping.get(feature.type.value)
        stats = widened.get(key)
        if stats is None:
            continue
        if mode is NormalizationMode.MIN_MAX and "min" in stats and "max" in stats:
            low = torch.as_tensor(stats["min"], dtype=torch.float64)
            high = torch.as_tensor(stats["max"], dtype=torch.float64)
            degenerate, span = _degenerate_dims(high - low, ratio)
            centre = (high + low) / 2
            stats["min"] = torch.where(degenerate, centre - span / 2, low).float()
            stats["max"] = torch.where(degenerate, centre + span / 2, high).float()
        elif mode is NormalizationMode.MEAN_STD and "std" in stats:
            std = torch.as_tensor(stats["std"], dtype=torch.float64)
            degenerate, typical = _degenerate_dims(std, ratio)
            stats["std"] = torch.where(degenerate, torch.full_like(std, typical), std).float()
    return widened


def make_fbwm_pre_post_processors(
    config: FeedbackGuidedDiffusionConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Diffusion's steps (same registry names, so CLI overrides keep working), widened stats.

    When a trained policy is wrapped (``base_policy_path``), its own saved stats are used as they are,
    since its weights were trained with them (and were widened then if it is an fbwm checkpoint).
    """
    if config.base_policy_path is not None:
        return make_diffusion_pre_post_processors(config, base_policy_stats(config.base_policy_path))
    return make_diffusion_pre_post_processors(config, widen_degenerate_stats(config, dataset_stats))
