"""The benchmark's methods, in one table: label, guidance switches, tuning, checkpoint.

Every other bench module reads the methods from ``METHODS`` (docs/method.md, "Baselines and
ablations"). The order is the order of the paper's tables and of the report.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

# Placeholder in ``Method.tuned_fields`` for the strength field of the run's guidance form.
STRENGTH = "strength"
# The checkpoint of the base ``lerobot-train`` run (every method that is not retrained runs on it).
BASE_CHECKPOINT = "base"
# The unguided base policy: its rollouts give the latent-MSE tables and the residual plot.
BASE_METHOD = "base"
# Its checkpoint holds the rollout-enhanced world model (the latent-MSE row ``ood_rollout_wm``).
ROLLOUT_WM_METHOD = "rollout_guidance"


@dataclass(frozen=True)
class Retraining:
    """How a rollout-data baseline gets its own checkpoint from the final base one.

    ``data``: ``"all"`` (demos + all rollouts) or ``"success"`` (demos + successful rollouts);
    ``flags``: ``lerobot-train`` flags added to the warm start from the base checkpoint;
    ``calibrate_on_demos``: rebuild its expert memory from the demos alone afterwards (guidance pulls
    towards *expert* latents).
    """

    data: str
    flags: tuple[str, ...] = ()
    calibrate_on_demos: bool = False


@dataclass(frozen=True)
class Method:
    """One row of the results table.

    ``guidance``: the config switches that define the method (``configure_guidance`` fields); they
    win over the tuned values. ``tuned_fields``: the fields tuned for it on validation seeds,
    (strength, tau_g) first (searched as a grid), then each other one in turn; empty for a method that
    is not tuned. ``tuning_source``: the method whose tuned settings it runs with when it is not tuned
    itself. ``retraining``: set for a rollout-data baseline, which runs on its own checkpoint.
    """

    name: str
    label: str
    guidance: Mapping[str, Any]
    tuned_fields: tuple[str, ...] = ()
    tuning_source: str | None = None
    retraining: Retraining | None = None
    description: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "guidance", MappingProxyType(dict(self.guidance)))
        if bool(self.tuned_fields) == (self.tuning_source is not None):
            raise ValueError(f"Method {self.name!r}: give either tuned_fields or a tuning_source.")

    @property
    def guided(self) -> bool:
        return self.guidance.get("guidance", "feedback") != "off"

    @property
    def tuned(self) -> bool:
        return bool(self.tuned_fields)

    @property
    def settings_from(self) -> str:
        """The method whose tuning result gives this method's settings."""
        return self.name if self.tuned else str(self.tuning_source)

    @property
    def rollout_baseline(self) -> bool:
        return self.retraining is not None

    @property
    def checkpoint(self) -> str:
        """``BASE_CHECKPOINT`` or the name of its own (retrained) checkpoint."""
        return self.name if self.retraining else BASE_CHECKPOINT


# Rollout-data baselines start from the final base checkpoint, policy and world model.
_FINE_TUNE_POLICY = ("--policy.freeze_base_policy=false",)

METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        # Unguided methods only use L, for the observer that measures the latent MSE along their rollouts.
        Method("base", "Base", {"guidance": "off"}, tuning_source="ours"),
        Method(
            "std_guidance",
            "Std. guidance",
            {"guidance": "open_loop", "action_aware_beta": 0.0},
            tuned_fields=(STRENGTH, "guided_denoising_steps"),
        ),
        Method(
            "feedback_wm",
            "+ Feedback WM",
            {"guidance": "feedback", "action_aware_beta": 0.0},
            tuned_fields=(STRENGTH, "guided_denoising_steps", "feedback_gain"),
        ),
        Method(
            "ours",
            "+ Action-aware (ours)",
            {"guidance": "feedback"},
            tuned_fields=(STRENGTH, "guided_denoising_steps", "feedback_gain", "action_aware_beta"),
        ),
        # Paper appendix: Std. guidance on the rollout-enhanced world model (same policy, frozen), with
        # the settings tuned for Std. guidance.
        Method(
            "rollout_guidance",
            "Rollout guidance",
            {"guidance": "open_loop", "action_aware_beta": 0.0},
            tuning_source="std_guidance",
            retraining=Retraining("all", ("--policy.memory_on_save=false",), calibrate_on_demos=True),
        ),
        Method(
            "mixed_bc",
            "Mixed BC",
            {"guidance": "off"},
            tuning_source="ours",
            retraining=Retraining("all", _FINE_TUNE_POLICY),
        ),
        Method(
            "filtered_bc",
            "Filtered BC",
            {"guidance": "off"},
            tuning_source="ours",
            retraining=Retraining("success", _FINE_TUNE_POLICY),
        ),
    )
}

# Method key -> report label (also for results that lack a label).
METHOD_LABELS = {name: m.label for name, m in METHODS.items()}


def tuned_methods() -> list[Method]:
    return [m for m in METHODS.values() if m.tuned]


def rollout_baselines() -> list[Method]:
    return [m for m in METHODS.values() if m.rollout_baseline]


def methods_to_run(rollout_data_baselines: bool) -> list[Method]:
    """The methods a run evaluates, in table order."""
    return [m for m in METHODS.values() if rollout_data_baselines or not m.rollout_baseline]


def guidance_for(method: Method, tuned_settings: Mapping[str, Any]) -> dict[str, Any]:
    """The guidance config of ``method``: the tuned settings, then the method's own switches."""
    return {**tuned_settings, **method.guidance}
