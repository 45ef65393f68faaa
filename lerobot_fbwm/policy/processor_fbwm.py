"""Pre/post-processors of the ``fbwm`` policy: LeRobot's diffusion normalisation steps.

Before normalising, every input is checked (present, shape, dtype, finite) with an error that names
the feature and both shapes (:class:`CheckInputsStep`).

The world model, the expert memory and the guidance all work in the policy's normalised spaces, so
they use exactly the normalisation the diffusion policy uses, with one robustness fix: a feature
dimension that is (nearly) constant in the demonstrations, e.g. a joint the expert never moves and
that only jitters by 1e-3 rad, gets the typical scale of its feature instead of its own tiny range.
Otherwise an out-of-distribution value there (a perturbed start) becomes ~100 (or ~1e7 for an exactly
constant dim, LeRobot's 1e-8 denominator) in the policy input and the latent, while every other
input is in [-1, 1].

After normalisation, MIN_MAX observation vectors (state, environment state) are clamped to the demo
range plus a margin, ``[-1 - m, 1 + m]`` with ``m = input_clip_margin``: a state the demos never reach,
such as a gripper that closed on nothing (stroke 0 against a demo minimum of 43.6, -2.5 normalised),
reaches the policy near the edge of what it was trained on instead of far outside it. The default
margin of 1 leaves the OOD protocol unchanged: none of 200 r1lite starts at sigma = 0.1 rad is clamped
(joint 2 reaches 1.62 normalised; with a margin of 0.5, 1.5 % of its values were), 0.9 % at 0.3 rad.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from lerobot.configs import FeatureType, NormalizationMode, PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    ObservationProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStepRegistry,
)
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines

from lerobot_fbwm.policy.base_policy import base_policy_stats
from lerobot_fbwm.policy.configuration_fbwm import FeedbackGuidedDiffusionConfig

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


def check_inputs(
    observation: dict[str, Any], shapes: dict[str, list[int]] | dict[str, tuple[int, ...]]
) -> None:
    """Raise a named error for a missing, mis-shaped, non-numeric or non-finite input in ``observation``."""
    for key, shape in shapes.items():
        if key not in observation:
            raise KeyError(
                f"Observation is missing `{key}`; the policy expects {sorted(shapes)} "
                f"(got {sorted(k for k in observation if k.startswith('observation'))})."
            )
        value = observation[key]
        if not isinstance(value, torch.Tensor):
            raise TypeError(f"Observation `{key}` must be a tensor, got {type(value).__name__}.")
        received = tuple(value.shape)
        if received[len(received) - len(shape) :] != tuple(shape) or len(received) > len(shape) + 2:
            raise ValueError(
                f"Observation `{key}` has shape {received}; the policy expects {tuple(shape)} per "
                "frame (with optional batch and time dims). Check the env / robot features and "
                "camera sizes against the checkpoint's input_features."
            )
        if not (value.is_floating_point() or value.dtype == torch.uint8):
            raise TypeError(
                f"Observation `{key}` has dtype {value.dtype}; expected floats (or uint8 images)."
            )
        if value.is_floating_point() and not torch.isfinite(value).all():
            raise ValueError(
                f"Observation `{key}` contains NaN or inf values; refusing to act on it (check the sensor)."
            )


@ProcessorStepRegistry.register(name="fbwm_check_inputs")
@dataclass
class CheckInputsStep(ObservationProcessorStep):
    """Refuse a missing, mis-shaped, non-numeric or non-finite input before it is normalised.

    LeRobot's normaliser would otherwise fail with a bare broadcasting error that names neither the
    feature nor the shapes (or silently normalise NaNs). ``shapes`` maps each input key to its shape
    per frame; leading batch / time dims are allowed.
    """

    shapes: dict[str, list[int]] = field(default_factory=dict)

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        check_inputs(observation, self.shapes)
        return observation

    def get_config(self) -> dict[str, Any]:
        return {"shapes": {key: list(shape) for key, shape in self.shapes.items()}}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


@ProcessorStepRegistry.register(name="fbwm_clamp_normalized_inputs")
@dataclass
class ClampNormalizedInputsStep(ObservationProcessorStep):
    """Clamp normalised observation vectors ``keys`` to ``[-1 - margin, 1 + margin]`` (MIN_MAX units)."""

    keys: list[str] = field(default_factory=list)
    margin: float = 1.0

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        bound = 1.0 + self.margin
        for key in self.keys:
            if key in observation:
                observation[key] = observation[key].clamp(-bound, bound)
        return observation

    def get_config(self) -> dict[str, Any]:
        return {"keys": list(self.keys), "margin": self.margin}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


def clamped_input_keys(config: FeedbackGuidedDiffusionConfig) -> list[str]:
    """The MIN_MAX-normalised state / environment-state inputs (clamping is defined in those units)."""
    return [
        key
        for key, feature in config.input_features.items()
        if feature.type in (FeatureType.STATE, FeatureType.ENV)
        and config.normalization_mapping.get(feature.type.value) is NormalizationMode.MIN_MAX
    ]


def make_fbwm_pre_post_processors(
    config: FeedbackGuidedDiffusionConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Diffusion's steps (same registry names, so CLI overrides keep working), widened stats, then the
    clamp of normalised state inputs.

    When a trained policy is wrapped (``base_policy_path``), its own saved stats are used as they are,
    since its weights were trained with them (and were widened then if it is an fbwm checkpoint).
    """
    if config.base_policy_path is not None:
        stats = base_policy_stats(config.base_policy_path)
    else:
        stats = widen_degenerate_stats(config, dataset_stats)
    steps = make_default_policy_processor_steps(config, stats)
    check = CheckInputsStep({key: list(f.shape) for key, f in config.input_features.items()})
    input_steps = [steps.rename_observations, check, steps.add_batch_dim, steps.to_device, steps.normalize]
    if config.input_clip_margin is not None:
        input_steps.append(ClampNormalizedInputsStep(clamped_input_keys(config), config.input_clip_margin))
    return make_policy_processor_pipelines(
        input_steps=input_steps, output_steps=[steps.unnormalize, steps.to_cpu]
    )
