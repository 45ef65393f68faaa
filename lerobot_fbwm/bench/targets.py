"""The paper's targets, checked from a benchmark's results dict, and the normalised view of its methods
that the checks and the report read. Nothing here is hard-coded: every status follows from the numbers.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from lerobot_fbwm.bench.methods import METHOD_LABELS
from lerobot_fbwm.bench.stats import complete_summary, entry_reduction, mcnemar_exact
from lerobot_fbwm.bench.tables import MSE_SPLIT_LABELS, fmt, percent

# The paper's targets, as fractions (10 points = 0.10).
MSE_REDUCTION_TARGET = 0.70
OOD_GAIN_OVER_BASE = 0.10
ID_DROP_ALLOWED = 0.03
# Rates are k/n floats: 0.5 >= 0.4 + 0.1 must hold although 0.4 + 0.1 > 0.5 in binary floating point.
_TOLERANCE = 1e-9

MET, MISSED, NOT_EVALUATED, INCONCLUSIVE = "MET", "MISSED", "NOT EVALUATED", "INCONCLUSIVE"
STATUSES = (MET, MISSED, INCONCLUSIVE, NOT_EVALUATED)
# A target that asks for a number to be measured, not for it to reach a bound (the oracle's headroom).
MEASURED = "MEASURED"
# A success comparison says nothing about guidance when the base policy fails in distribution.
MIN_BASE_ID_SUCCESS = 0.5


def summarised_methods(results: Mapping[str, Any]) -> dict[str, dict]:
    """The methods that were run, canonical ones first, each with a label and summarised splits."""
    methods = results["methods"] or {}
    ordered = [k for k in METHOD_LABELS if k in methods] + [k for k in methods if k not in METHOD_LABELS]
    return {
        key: {
            "label": methods[key]["label"],
            "id": complete_summary(methods[key].get("id")),
            "ood": complete_summary(methods[key].get("ood")),
        }
        for key in ordered
    }


# Paired comparisons on the test episodes: (A, B) method keys.
PAIRED_COMPARISONS = (("ours", "base"), ("ours", "std_guidance"))


def paired_tests(methods: Mapping[str, dict]) -> list[dict]:
    """Exact McNemar tests of ``PAIRED_COMPARISONS`` per split, where both sides kept their outcomes."""
    tests = []
    for a, b in PAIRED_COMPARISONS:
        for split in ("id", "ood"):
            left, right = (methods.get(k, {}).get(split) or {} for k in (a, b))
            if "outcomes" in left and "outcomes" in right and len(left["outcomes"]) == len(right["outcomes"]):
                tests.append(
                    {"a": a, "b": b, "split": split, **mcnemar_exact(left["outcomes"], right["outcomes"])}
                )
    return tests


def paired_lines(methods: Mapping[str, dict]) -> list[str]:
    labels = {key: entry["label"] for key, entry in methods.items()}
    return [
        f"{labels[t['a']]} vs {labels[t['b']]} ({t['split'].upper()}): {t['a_only']} episodes won by "
        f"{labels[t['a']]} alone, {t['b_only']} by {labels[t['b']]} alone, exact McNemar p = {t['p_value']:.3g}"
        for t in paired_tests(methods)
    ]


def missing_methods(methods: Mapping[str, Any]) -> list[str]:
    return [label for key, label in METHOD_LABELS.items() if key not in methods]


def _rate(methods: Mapping[str, dict], key: str, split: str) -> float | None:
    entry = methods.get(key, {}).get(split)
    return None if not entry or entry.get("rate") is None else float(entry["rate"])


@dataclass(frozen=True)
class TargetCheck:
    """One target: its status (MET / MISSED / INCONCLUSIVE / NOT EVALUATED / MEASURED), the numbers, the
    gap."""

    name: str
    status: str
    detail: str
    gap: str | None = None


def _verdict(name: str, detail: str, gaps: list[str]) -> TargetCheck:
    """MET when no gap was found, else MISSED with the gap sentences."""
    return TargetCheck(name, MISSED if gaps else MET, detail, " ".join(gaps) or None)


def _points(delta: float) -> str:
    return f"{100 * delta:+.1f} points"


def _inconclusive(methods: Mapping[str, dict], rates: list[float]) -> str | None:
    """Why a success comparison carries no evidence (all rates 0, or Base fails ID), or None."""
    base_id = _rate(methods, "base", "id")
    if all(rate == 0 for rate in rates):
        return "every compared success rate is 0"
    if base_id is not None and base_id < MIN_BASE_ID_SUCCESS:
        return f"Base ID success {base_id:.2f} < {MIN_BASE_ID_SUCCESS:.2f}: no policy worth guiding"
    return None


def _success_verdict(
    name: str, detail: str, gaps: list[str], methods: Mapping[str, dict], rates: list[float]
) -> TargetCheck:
    """Like _verdict, but INCONCLUSIVE (with the reason) where the rates carry no evidence."""
    reason = _inconclusive(methods, rates)
    if reason:
        return TargetCheck(name, INCONCLUSIVE, f"{detail}; {reason}", " ".join(gaps) or None)
    return _verdict(name, detail, gaps)


def _require(methods: Mapping[str, dict], split: str, keys: tuple[str, ...]) -> str | None:
    """Why a target cannot be evaluated (methods or splits missing), or None when it can."""
    absent = [METHOD_LABELS.get(k, k) for k in keys if _rate(methods, k, split) is None]
    return f"needs {split.upper()} results of {', '.join(absent)} (not run)" if absent else None


def _check_mse_reduction(results: Mapping[str, Any], methods: Mapping[str, dict]) -> TargetCheck:
    """The rollout reduction counts beyond what white residuals give by construction: with gain L, a
    feedback observer whose one-step residuals are white already removes ``white_residual_reduction``
    of the rollout MSE (stats.white_residual_reduction). The target is on the rest: the feedback MSE is
    at most 30 % of what white residuals would leave, 1 - (1 - r) / (1 - r_white) >= 70 %."""
    name = f"OOD latent-MSE reduction ≥ {100 * MSE_REDUCTION_TARGET:.0f} % beyond white residuals"
    entry = (results["latent_mse"] or {}).get("ood")
    reduction = entry_reduction(entry) if entry else None
    if reduction is None:
        return TargetCheck(name, NOT_EVALUATED, "no OOD latent-MSE measurement in the results")
    white = entry.get("white_residual_reduction")
    excess = reduction if white is None or white >= 1 else 1 - (1 - reduction) / (1 - white)
    detail = f"rollout reduction {100 * reduction:.1f} % (open-loop {fmt(entry.get('open_loop'))}, feedback {fmt(entry.get('feedback'))})"
    if white is not None:
        detail += f", white-residual reference {percent(white)}, beyond it {100 * excess:.1f} %"
    else:
        detail += " (no white-residual reference: the raw rollout reduction counts)"
    one_step = (results["latent_mse_one_step"] or {}).get("ood")
    if one_step and entry_reduction(one_step) is not None:
        detail = f"one-step reduction {100 * entry_reduction(one_step):.1f} %; {detail}"
    gaps = []
    if excess < MSE_REDUCTION_TARGET - _TOLERANCE:
        gaps.append(
            f"Beyond what white residuals give, the feedback world model reduces the OOD latent rollout MSE "
            f"by {100 * excess:.1f} %, {100 * (MSE_REDUCTION_TARGET - excess):.1f} points short of the "
            f"{100 * MSE_REDUCTION_TARGET:.0f} % target."
        )
    return _verdict(name, detail, gaps)


def _check_calibrated_one_step(results: Mapping[str, Any], methods: Mapping[str, dict]) -> TargetCheck:
    name = "One-step latent-MSE reduction ≥ 0 with the calibrated gain"
    table = results["latent_mse_one_step_calibrated"] or {}
    reductions = {split: entry_reduction(entry) for split, entry in table.items()}
    reductions = {split: r for split, r in reductions.items() if r is not None}
    if not reductions:
        return TargetCheck(name, NOT_EVALUATED, "no calibrated-gain one-step measurement in the results")
    source = next(iter(table.values()))["gain_source"] or "unknown data"
    parts = [f"{MSE_SPLIT_LABELS.get(k, k)} {100 * r:+.1f} %" for k, r in sorted(reductions.items())]
    detail = f"{', '.join(parts)} along the Base test rollouts (gain fitted on {source})"
    gaps = [
        f"With the calibrated gain the {MSE_SPLIT_LABELS.get(k, k)} one-step latent MSE rises by {-100 * r:.1f} %."
        for k, r in reductions.items()
        if r < -_TOLERANCE
    ]
    return _verdict(name, detail, gaps)


def _check_ood_success(results: Mapping[str, Any], methods: Mapping[str, dict]) -> TargetCheck:
    name = f"OOD success: Ours ≥ Base + {100 * OOD_GAIN_OVER_BASE:.0f} points and ≥ Std. guidance"
    missing = _require(methods, "ood", ("base", "std_guidance", "ours"))
    if missing:
        return TargetCheck(name, NOT_EVALUATED, missing)
    ours, base, std = (_rate(methods, k, "ood") for k in ("ours", "base", "std_guidance"))
    detail = f"Ours {ours:.2f} vs Base {base:.2f} ({_points(ours - base)}) and Std. guidance {std:.2f} ({_points(ours - std)})"
    gaps = []
    if ours < base + OOD_GAIN_OVER_BASE - _TOLERANCE:
        gaps.append(
            f"OOD success of Ours ({ours:.2f}) is {100 * (base + OOD_GAIN_OVER_BASE - ours):.1f} points short of "
            f"Base + {100 * OOD_GAIN_OVER_BASE:.0f} points ({base + OOD_GAIN_OVER_BASE:.2f})."
        )
    if ours < std - _TOLERANCE:
        gaps.append(
            f"OOD success of Ours ({ours:.2f}) is {100 * (std - ours):.1f} points below Std. guidance ({std:.2f})."
        )
    return _success_verdict(name, detail, gaps, methods, [ours, base, std])


def _check_id_success(results: Mapping[str, Any], methods: Mapping[str, dict]) -> TargetCheck:
    name = f"ID success: Ours ≥ Base − {100 * ID_DROP_ALLOWED:.0f} points"
    missing = _require(methods, "id", ("base", "ours"))
    if missing:
        return TargetCheck(name, NOT_EVALUATED, missing)
    ours, base = _rate(methods, "ours", "id"), _rate(methods, "base", "id")
    detail = f"Ours {ours:.2f} vs Base {base:.2f} ({_points(ours - base)})"
    gaps = []
    if ours < base - ID_DROP_ALLOWED - _TOLERANCE:
        gaps.append(
            f"In-distribution success of Ours ({ours:.2f}) is {100 * (base - ours):.1f} points below Base ({base:.2f}); "
            f"at most {100 * ID_DROP_ALLOWED:.0f} points are allowed."
        )
    return _success_verdict(name, detail, gaps, methods, [ours, base])


def _check_ablation(results: Mapping[str, Any], methods: Mapping[str, dict]) -> TargetCheck:
    name = "Ablation ordering (OOD): Base ≤ + Feedback WM ≤ + Action-aware"
    chain = ("base", "feedback_wm", "ours")
    missing = _require(methods, "ood", chain)
    if missing:
        return TargetCheck(name, NOT_EVALUATED, missing)
    rates = [_rate(methods, k, "ood") for k in chain]
    labels = [methods[k]["label"] for k in chain]
    detail = " → ".join(f"{label} {rate:.2f}" for label, rate in zip(labels, rates, strict=True))
    gaps = [
        f"{labels[i + 1]} ({rates[i + 1]:.2f}) is {100 * (rates[i] - rates[i + 1]):.1f} points below {labels[i]} ({rates[i]:.2f})."
        for i in range(len(chain) - 1)
        if rates[i + 1] < rates[i] - _TOLERANCE
    ]
    return _success_verdict(name, detail, gaps, methods, rates)


def _check_seeds(results: Mapping[str, Any], methods: Mapping[str, dict]) -> TargetCheck:
    name = "Guidance tuned on validation seeds disjoint from the test seeds"
    validation, test = results["seeds"]["validation"], results["seeds"]["test"]
    if not validation or not test:
        return TargetCheck(name, NOT_EVALUATED, "the validation or test seed set is not recorded")
    shared = sorted(set(validation) & set(test))
    detail = f"{len(validation)} validation seeds, {len(test)} test seeds, {len(shared)} in common"
    gaps = [f"Seeds {shared} are in both the validation and the test set."] if shared else []
    return _verdict(name, detail, gaps)


TARGET_CHECKS: tuple[Callable[[Mapping[str, Any], Mapping[str, dict]], TargetCheck], ...] = (
    _check_mse_reduction,
    _check_calibrated_one_step,
    _check_ood_success,
    _check_id_success,
    _check_ablation,
    _check_seeds,
)


def check_targets(results: Mapping[str, Any]) -> list[TargetCheck]:
    """Evaluate every target from the numbers in ``results`` (nothing is hard-coded)."""
    methods = summarised_methods(results)
    return [check(results, methods) for check in TARGET_CHECKS]


# The Monte-Carlo rows rank by outcome, not by the energy: a headroom of their own (bench/studies/value_report.py).
OUTCOME_ORACLE_PREFIX = "rank_mc_"


def base_rate_on_same_starts(entry: Mapping[str, Any]) -> float:
    """Base's success rate on the starts of one split of a row (``entry``: rate, episodes, won / lost
    against Base), from the row's paired counts. A row run on fewer starts than the oracle's (the
    Monte-Carlo rows' ``--mc_episodes``) is compared with Base on its own starts, not on the oracle's."""
    return entry["rate"] - (entry["won_vs_base"] - entry["lost_vs_base"]) / entry["episodes"]


def oracle_headroom(results: Mapping[str, Any], split: str = "ood") -> dict[str, Any] | None:
    """The decomposition's reading: Base on the oracle episodes, the best energy-oracle row (the headroom
    is its rate minus Base's: a perfect world model with the paper's energy) and the best deployable
    (learned-energy) row, with the share of the headroom it realises (None where there is no headroom).
    None without oracle rows."""
    oracle = {n: r for n, r in (results["oracle"] or {}).items() if not n.startswith(OUTCOME_ORACLE_PREFIX)}
    setup = results["oracle_config"]
    base = setup["base"][split]["rate"] if setup is not None and split in setup["base"] else None
    rated = {name: row for name, row in oracle.items() if (row.get(split) or {}).get("rate") is not None}
    if not rated or base is None:
        return None

    def best(is_oracle: bool) -> tuple[str, dict] | None:
        rows = [(n, r) for n, r in rated.items() if r["oracle"] == is_oracle]
        return max(rows, key=lambda item: item[1][split]["rate"]) if rows else None

    found: dict[str, Any] = {"split": split, "base": float(base)}
    for key, is_oracle in (("oracle", True), ("learned", False)):
        if (pick := best(is_oracle)) is not None:
            name, row = pick
            found[key] = {"row": name, "label": row["label"], **row[split]}
    if "oracle" in found:
        found["headroom"] = found["oracle"]["rate"] - found["base"]
        if "learned" in found and found["headroom"] > _TOLERANCE:
            found["realised"] = (found["learned"]["rate"] - found["base"]) / found["headroom"]
    return found
