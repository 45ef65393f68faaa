"""``lerobot-fbwm-check-guidance``: is guidance worth trying on a robot, judged without a simulator.

    lerobot-fbwm-check-guidance --policy.path=outputs/train/fbwm/checkpoints/last/pretrained_model \\
        --dataset.repo_id=user/rollouts [--dataset.root=DIR] [--gate_quantile=0.95] [--json_path=FILE]

The dataset holds the policy's own rollouts, recorded on the robot with ``lerobot-record
--policy.path=<this checkpoint>`` or ``lerobot-rollout`` (unguided is fine: the world model is judged on
what the policy really executed). The world model never trained on them, so every number is held out:

- the one-step latent error (1/D)||z_{t+T_a} - z_pred||^2 of each executed chunk, without feedback
  (z_pred = f(z_t, A_t)) and with it (z_pred = f(z_t, A_t) + dt L e_t, the observer's residual run along
  each episode), with the checkpoint's gain and with a per-dimension gain fitted on the other half of
  the episodes (``feedback_gain.calibrate_gain``);
- the OOD gate's activation share: the chunk starts farther from the expert memory than the gate's
  threshold (a quantile of the in-distribution distances calibration stored);
- the energy E_ctrl of the policy's executed chunks, of where they really led (E of z_{t+T_a}), and the
  rank correlation between the two: how well the energy guidance descends tracks real outcomes.

It ends with a verdict: feedback is worth trying when it lowers the one-step error by at least
``min_reduction``. The encoding, the residual chains and the gain fit are calibration's own
(``policy/calibration.py``, ``policy/feedback_gain.py``); the energy is guidance's (``guidance.control_energy``).
Python use: :func:`check_guidance`.
"""

# No `from __future__ import annotations`: lerobot's parser.wrap and draccus read real annotation types.
import json
import logging
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from lerobot.configs import FeatureType, parser
from lerobot.configs.default import DatasetConfig
from lerobot.configs.policies import PreTrainedConfig
from lerobot.utils.import_utils import register_third_party_plugins
from torch import Tensor

from lerobot_fbwm.policy.configuration_fbwm import CALIBRATED_GAIN
from lerobot_fbwm.scripts._checkpoint import fbwm_policy_config, load_policy_and_dataset

# Below this one-step error reduction feedback is not worth a robot session.
MIN_REDUCTION = 0.05
# The gate's quantile when the checkpoint sets none (the value the bench's gated settings use).
DEFAULT_GATE_QUANTILE = 0.95


@dataclass
class CheckGuidanceConfig:
    # The policy's own rollouts (lerobot-record / lerobot-rollout output) with the checkpoint's features.
    dataset: DatasetConfig
    policy: PreTrainedConfig | None = None
    device: str | None = None
    # The OOD gate's quantile; default: the checkpoint's guidance_gate_quantile, else 0.95.
    gate_quantile: float | None = None
    # The verdict's bar: the share by which feedback must lower the one-step error.
    min_reduction: float = MIN_REDUCTION
    # Also write every number as JSON here.
    json_path: Path | None = None

    def __post_init__(self) -> None:
        self.policy = fbwm_policy_config("lerobot-fbwm-check-guidance", self.device)
        if self.gate_quantile is not None and not 0.0 < self.gate_quantile < 1.0:
            raise ValueError(f"--gate_quantile must lie in (0, 1), got {self.gate_quantile}.")
        if not 0.0 <= self.min_reduction < 1.0:
            raise ValueError(f"--min_reduction must lie in [0, 1), got {self.min_reduction}.")

    @classmethod
    def __get_path_fields__(cls) -> list[str]:
        return ["policy"]


@dataclass
class OneStepError:
    """Mean one-step latent MSE over the executed chunks, open loop and with a feedback gain."""

    chunks: int
    open_loop: float
    feedback: float | None
    reduction: float | None  # 1 - feedback / open_loop


@dataclass
class GuidanceCheck:
    repo_id: str
    episodes: int
    frames: int
    chunk_starts: int
    gain: str  # which gain ``with_gain`` used
    with_gain: OneStepError
    with_fitted_gain: OneStepError | None  # None below two episodes with two executed chunks
    gate_quantile: float
    gate_threshold: float | None  # None: the memory holds no in-distribution distances
    gate_active_share: float | None
    energy_median: float
    energy_p90: float
    reached_energy_median: float
    energy_rank_correlation: float | None
    min_reduction: float
    worth_trying: bool
    verdict: str


def check_dataset_features(config: PreTrainedConfig, features: dict[str, dict]) -> None:
    """Refuse a dataset that lacks a feature of the checkpoint, or holds it with another shape."""
    recorded = sorted(k for k in features if k.startswith("observation.") or k == "action")
    for key, feature in {**config.input_features, **config.output_features}.items():
        if key not in features:
            raise ValueError(
                f"The dataset has no `{key}`, which the checkpoint was trained on; it records {recorded}."
            )
        shape = tuple(features[key]["shape"])
        if feature.type is FeatureType.VISUAL and len(shape) == 3:
            shape = (shape[2], shape[0], shape[1])  # datasets store (H, W, C), policies (C, H, W)
        if shape != tuple(feature.shape):
            raise ValueError(
                f"`{key}` has shape {shape} in the dataset but {tuple(feature.shape)} in the checkpoint."
            )


def spearman(a: Tensor, b: Tensor) -> float | None:
    """Rank correlation of two 1-D tensors (None below 3 values or for a constant one)."""
    if a.numel() < 3:
        return None
    ranks = [x.argsort().argsort().double() for x in (a, b)]
    ranks = [r - r.mean() for r in ranks]
    scale = (ranks[0].norm() * ranks[1].norm()).item()
    return None if scale == 0 else float((ranks[0] * ranks[1]).sum() / scale)


def _one_step(chains: list[Tensor], scaled_gain: Tensor | None) -> OneStepError:
    from lerobot_fbwm.policy.feedback_gain import one_step_errors

    steps, dims = sum(len(c) for c in chains), chains[0].shape[-1]
    gain = torch.zeros(dims) if scaled_gain is None else scaled_gain
    open_loop, corrected = one_step_errors(chains, gain)
    open_mse = float(open_loop.sum()) / (steps * dims)
    if scaled_gain is None:
        return OneStepError(steps, open_mse, None, None)
    feedback_mse = float(corrected.sum()) / (steps * dims)
    return OneStepError(steps, open_mse, feedback_mse, 1 - feedback_mse / max(open_mse, 1e-12))


def _fitted_gain_error(chains_by_fold: list[list[Tensor]]) -> OneStepError | None:
    """Two-fold: the gain fitted on one half of the episodes, measured on the other, then the reverse."""
    from lerobot_fbwm.policy.feedback_gain import calibrate_gain, one_step_errors

    if not all(chains_by_fold):
        return None
    steps, open_sum, corrected_sum = 0, 0.0, 0.0
    for fit, measure in ((0, 1), (1, 0)):
        gain = calibrate_gain(chains_by_fold[fit])["scaled_gain"]
        open_loop, corrected = one_step_errors(chains_by_fold[measure], gain)
        open_sum, corrected_sum = open_sum + float(open_loop.sum()), corrected_sum + float(corrected.sum())
        steps += sum(len(c) for c in chains_by_fold[measure])
    dims = chains_by_fold[0][0].shape[-1]
    return OneStepError(
        steps,
        open_sum / (steps * dims),
        corrected_sum / (steps * dims),
        1 - corrected_sum / max(open_sum, 1e-12),
    )


def _configured_gain(policy: Any) -> tuple[Tensor | None, str]:
    """dt * L as ``guidance=feedback`` would run it with this checkpoint, and how to name it."""
    from lerobot_fbwm.policy.observer import gain_vector

    cfg = policy.config
    if cfg.feedback_gain == CALIBRATED_GAIN:
        stored = policy.expert_memory.feedback_gain_dt.detach().cpu()
        if stored.numel() == 0:
            return None, "calibrated (none stored in the expert memory)"
        return stored, f"calibrated ({policy.expert_memory.metadata.get('gain_source', 'stored')})"
    gain = gain_vector(cfg.feedback_gain, cfg.latent_dim) * cfg.feedback_dt
    shown = cfg.feedback_gain if isinstance(cfg.feedback_gain, int | float) else "per-dimension list"
    return gain, f"feedback_gain={shown}"


def verdict_text(
    with_gain: OneStepError, gain_name: str, fitted: OneStepError | None, min_reduction: float
) -> tuple[bool, str]:
    """Whether feedback is worth trying, judged on the checkpoint's gain (the fitted one without it)."""
    judged, name = (with_gain, gain_name) if with_gain.reduction is not None else (fitted, "a fitted gain")
    if judged is None or judged.reduction is None:
        return False, "no: no feedback gain to measure (calibrate the checkpoint, or record more episodes)."
    reduction = judged.reduction
    if reduction >= min_reduction:
        return True, (
            f"feedback ({name}) lowers the one-step latent error by {reduction:.0%}: worth trying "
            "--policy.guidance=feedback, against --policy.guidance=off on the same starts."
        )
    change = f"lowers it by only {reduction:.1%}" if reduction > 0 else f"raises it by {-reduction:.1%}"
    hint = ""
    if judged is with_gain and fitted is not None and fitted.reduction >= min_reduction:
        hint = (
            f" A gain fitted on half of these episodes lowers it by {fitted.reduction:.0%} on the other half."
        )
    return False, (
        f"no: feedback ({name}) {change} (the bar is {min_reduction:.0%}); keep --policy.guidance=off.{hint}"
    )


@torch.no_grad()
def check_guidance(
    policy: Any,
    dataset: Any,
    preprocessor: Any,
    gate_quantile: float | None = None,
    min_reduction: float = MIN_REDUCTION,
) -> GuidanceCheck:
    """The numbers and the verdict for ``policy`` (an fbwm policy with its expert memory) on ``dataset``
    (``calibration.open_demo_dataset`` of the policy's recorded rollouts)."""
    from lerobot_fbwm.policy.calibration import demo_residual_chains, encode_demonstrations
    from lerobot_fbwm.policy.controllability import action_aware_weights
    from lerobot_fbwm.policy.expert_memory import CALIBRATE_HINT
    from lerobot_fbwm.policy.guidance import control_energy

    cfg, memory = policy.config, policy.expert_memory
    if memory.is_empty:
        raise ValueError(
            f"The checkpoint has no expert memory, which the gate and the energy need. {CALIBRATE_HINT}"
        )
    check_dataset_features(cfg, dataset.meta.features)
    policy.eval()
    latents, chunks, valid, episodes = encode_demonstrations(
        policy, dataset, preprocessor, cfg.calibration_batch_size
    )
    stride = cfg.n_action_steps
    # Frame positions inside their episode: a recorded rollout sampled a chunk every n_action_steps.
    first_frame = {int(e): i for i, e in reversed(list(enumerate(episodes.tolist())))}
    position = torch.arange(len(episodes)) - torch.tensor([first_frame[int(e)] for e in episodes])
    following = (torch.arange(len(latents)) + stride).clamp(max=len(latents) - 1)
    has_next = (
        valid & (torch.arange(len(latents)) + stride < len(latents)) & (episodes[following] == episodes)
    )

    chains = demo_residual_chains(policy, latents, chunks, valid, episodes)
    if not chains:
        raise ValueError(
            f"No episode of {dataset.repo_id} runs two executed chunks ({2 * stride} frames): "
            "the one-step error cannot be measured. Record longer episodes."
        )
    gain, gain_name = _configured_gain(policy)
    with_gain = _one_step(chains, gain)
    # Alternate episodes into two folds, so the fitted gain is always measured on episodes it never saw.
    fold_of = {e: i % 2 for i, e in enumerate(sorted(set(episodes.tolist())))}
    folds = torch.tensor([fold_of[e] for e in episodes.tolist()])
    chains_by_fold = []
    for fold in (0, 1):
        rows = (folds == fold).nonzero().squeeze(-1)
        chains_by_fold.append(
            demo_residual_chains(policy, latents[rows], chunks[rows], valid[rows], episodes[rows])
            if len(rows)
            else []
        )
    with_fitted_gain = _fitted_gain_error(chains_by_fold)

    starts = (position % stride == 0).nonzero().squeeze(-1)
    quantile = gate_quantile or cfg.guidance_gate_quantile or DEFAULT_GATE_QUANTILE
    threshold = memory.gate_threshold(quantile) if memory.gate_distances.numel() else None
    distances = memory.nearest_distance(latents[starts.to(latents.device)]).cpu()
    active = None if threshold is None else float((distances > threshold).float().mean())

    scored = starts[has_next[starts]].to(latents.device)
    weights = action_aware_weights(memory.controllability, cfg.action_aware_beta)
    predicted = policy.world_model(latents[scored], chunks[scored])
    energy = control_energy(predicted, memory, weights).cpu()
    reached = control_energy(latents[following[scored.cpu()].to(latents.device)], memory, weights).cpu()

    worth, verdict = verdict_text(with_gain, gain_name, with_fitted_gain, min_reduction)
    return GuidanceCheck(
        repo_id=dataset.repo_id,
        episodes=len(fold_of),
        frames=len(latents),
        chunk_starts=len(starts),
        gain=gain_name,
        with_gain=with_gain,
        with_fitted_gain=with_fitted_gain,
        gate_quantile=quantile,
        gate_threshold=threshold,
        gate_active_share=active,
        energy_median=float(energy.median()) if energy.numel() else float("nan"),
        energy_p90=float(torch.quantile(energy, 0.9)) if energy.numel() else float("nan"),
        reached_energy_median=float(reached.median()) if reached.numel() else float("nan"),
        energy_rank_correlation=spearman(energy, reached),
        min_reduction=min_reduction,
        worth_trying=worth,
        verdict=verdict,
    )


def report_lines(check: GuidanceCheck) -> list[str]:
    def error_line(label: str, error: OneStepError) -> str:
        feedback = "—" if error.feedback is None else f"{error.feedback:.4g} ({-error.reduction:+.1%})"
        return f"  {label:<46} {feedback}"

    lines = [
        f"fbwm guidance check on {check.repo_id}: {check.episodes} episodes, {check.frames} frames, "
        f"{check.chunk_starts} chunk starts",
        "one-step latent error of the executed chunks (held out: the world model never trained on them)",
        f"  {'without feedback':<46} {check.with_gain.open_loop:.4g}",
        error_line(f"with feedback, {check.gain}", check.with_gain),
    ]
    if check.with_fitted_gain is not None:
        lines.append(error_line("with a gain fitted on the other half of episodes", check.with_fitted_gain))
    if check.gate_threshold is None:
        lines.append(
            "OOD gate: the expert memory holds no in-distribution distances (calibrate the checkpoint)"
        )
    else:
        lines.append(
            f"OOD gate at the {check.gate_quantile:g} quantile (distance {check.gate_threshold:.3g}): active on "
            f"{check.gate_active_share:.0%} of the chunk starts"
        )
    rho = "—" if check.energy_rank_correlation is None else f"{check.energy_rank_correlation:.2f}"
    lines.append(
        f"energy of the policy's chunks: median {check.energy_median:.3g}, 90th percentile "
        f"{check.energy_p90:.3g}; of the states they reached: median {check.reached_energy_median:.3g}; "
        f"rank correlation {rho}"
    )
    lines.append(f"verdict: {check.verdict}")
    return lines


def run_check(cfg: CheckGuidanceConfig) -> GuidanceCheck:
    policy, preprocessor, dataset = load_policy_and_dataset(cfg.policy, cfg.dataset)
    check = check_guidance(policy, dataset, preprocessor, cfg.gate_quantile, cfg.min_reduction)
    print("\n".join(report_lines(check)))
    if cfg.json_path is not None:
        Path(cfg.json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(cfg.json_path).write_text(json.dumps(asdict(check), indent=2))
    return check


@parser.wrap()
def check_guidance_cli(cfg: CheckGuidanceConfig) -> GuidanceCheck:
    return run_check(cfg)


def main() -> None:
    logging.basicConfig(level=logging.INFO)
    register_third_party_plugins()
    check_guidance_cli()


__all__ = ["CheckGuidanceConfig", "GuidanceCheck", "OneStepError", "check_guidance", "main", "run_check"]


if __name__ == "__main__":
    main()
