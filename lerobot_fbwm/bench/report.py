"""Markdown report, plain-text table and target checks of a benchmark run, from its ``results.json``.

Everything here is a pure function of the results dict, so a report can be regenerated (or a test
can build one) without rerunning the benchmark. Optional parts that are missing (methods not run,
no trajectory, ...) are left out of the tables and plots, and the report says so.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lerobot_fbwm.bench.methods import METHOD_LABELS
from lerobot_fbwm.bench.phases import SUCCESS
from lerobot_fbwm.bench.plots import (
    plot_controllability,
    plot_latent_mse,
    plot_latent_trajectories,
    plot_residual_bound,
    plot_success,
    plot_validation_success,
)
from lerobot_fbwm.bench.stats import (
    complete_summary,
    entry_reduction,
    mcnemar_exact,
    residual_bound,
    strength_curve,
    top_count,
    top_share,
)
from lerobot_fbwm.configuration_fbwm import STRENGTH_FIELD

# METHOD_LABELS (bench/methods.py) gives the canonical method keys in the order of the paper's
# tables, with labels for entries that lack one. (The rollout-enhanced world model itself is a
# latent-MSE row, "ood_rollout_wm", not a policy.)
VERSION_KEYS = ("python", "torch", "lerobot", "mujoco", "lerobot_policy_fbwm")
HYPERPARAMETER_LABELS = {
    "guidance_scale": "λ (guidance_scale)",
    "guidance_step": "η (guidance_step)",
    "guidance_steps": "τ_g (guidance_steps)",
    "feedback_gain": "L (feedback_gain)",
    "action_aware_beta": "β (action_aware_beta)",
    "validation_success": "validation success",
}

# The paper's targets, as fractions (10 points = 0.10).
MSE_REDUCTION_TARGET = 0.70
OOD_GAIN_OVER_BASE = 0.10
ID_DROP_ALLOWED = 0.03
# Rates are k/n floats: 0.5 >= 0.4 + 0.1 must hold although 0.4 + 0.1 > 0.5 in binary floating point.
_TOLERANCE = 1e-9

MET, MISSED, NOT_EVALUATED, INCONCLUSIVE = "MET", "MISSED", "NOT EVALUATED", "INCONCLUSIVE"
STATUSES = (MET, MISSED, INCONCLUSIVE, NOT_EVALUATED)
# A success comparison says nothing about guidance when the base policy fails in distribution.
MIN_BASE_ID_SUCCESS = 0.5

PLOT_FILES = {
    "latent_mse": "latent_mse.png",
    "latent_trajectories": "latent_trajectories.png",
    "controllability": "controllability.png",
    "success": "success.png",
    "residual_bound": "residual_bound.png",
    "validation_success": "validation_success.png",
}
REPORT_FILE = "report.md"


# --------------------------------------------------------------------------------------------------
# Normalising the results dict


def summarised_methods(results: Mapping[str, Any]) -> dict[str, dict]:
    """The methods that were run, canonical ones first, each with a label and summarised splits."""
    methods = results.get("methods") or {}
    ordered = [k for k in METHOD_LABELS if k in methods] + [k for k in methods if k not in METHOD_LABELS]
    return {
        key: {
            "label": methods[key].get("label") or METHOD_LABELS.get(key, key),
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


def _paired_lines(methods: Mapping[str, dict]) -> list[str]:
    labels = {key: entry["label"] for key, entry in methods.items()}
    return [
        f"{labels[t['a']]} vs {labels[t['b']]} ({t['split'].upper()}): {t['a_only']} episodes won by "
        f"{labels[t['a']]} alone, {t['b_only']} by {labels[t['b']]} alone, exact McNemar p = {t['p_value']:.3g}"
        for t in paired_tests(methods)
    ]


def _missing_methods(methods: Mapping[str, Any]) -> list[str]:
    return [label for key, label in METHOD_LABELS.items() if key not in methods]


def _rate(methods: Mapping[str, dict], key: str, split: str) -> float | None:
    entry = methods.get(key, {}).get(split)
    return None if not entry or entry.get("rate") is None else float(entry["rate"])


# --------------------------------------------------------------------------------------------------
# Targets


@dataclass(frozen=True)
class TargetCheck:
    """One target: its status (MET / MISSED / INCONCLUSIVE / NOT EVALUATED), the numbers, the gap."""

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
    name = f"OOD latent-MSE reduction ≥ {100 * MSE_REDUCTION_TARGET:.0f} %"
    entry = (results.get("latent_mse") or {}).get("ood")
    reduction = entry_reduction(entry) if entry else None
    if reduction is None:
        return TargetCheck(name, NOT_EVALUATED, "no OOD latent-MSE measurement in the results")
    detail = f"rollout reduction {100 * reduction:.1f} % (open-loop {_fmt(entry.get('open_loop'))}, feedback {_fmt(entry.get('feedback'))})"
    if entry.get("white_residual_reduction") is not None:
        detail += f", white-residual reference {_percent(entry['white_residual_reduction'])}"
    one_step = (results.get("latent_mse_one_step") or {}).get("ood")
    if one_step and entry_reduction(one_step) is not None:
        detail = f"one-step reduction {100 * entry_reduction(one_step):.1f} %; {detail}"
    gaps = []
    if reduction < MSE_REDUCTION_TARGET - _TOLERANCE:
        gaps.append(
            f"The feedback world model reduces the OOD latent prediction MSE by {100 * reduction:.1f} %, "
            f"{100 * (MSE_REDUCTION_TARGET - reduction):.1f} points short of the {100 * MSE_REDUCTION_TARGET:.0f} % target."
        )
    return _verdict(name, detail, gaps)


def _check_calibrated_one_step(results: Mapping[str, Any], methods: Mapping[str, dict]) -> TargetCheck:
    name = "One-step latent-MSE reduction ≥ 0 with the calibrated gain"
    table = results.get("latent_mse_one_step_calibrated") or {}
    reductions = {split: entry_reduction(entry) for split, entry in table.items()}
    reductions = {split: r for split, r in reductions.items() if r is not None}
    if not reductions:
        return TargetCheck(name, NOT_EVALUATED, "no calibrated-gain one-step measurement in the results")
    source = next(iter(table.values())).get("gain_source") or "unknown data"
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
    seeds = results.get("seeds") or {}
    validation, test = seeds.get("validation") or [], seeds.get("test") or []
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


# --------------------------------------------------------------------------------------------------
# Tables


def _fmt(value: Any) -> str:
    if value is None:
        return "—"
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_fmt(v) for v in value) + "]"
    return str(value)


def success_cell(summary: Mapping[str, Any] | None) -> str:
    """``0.70 (7/10) [0.40, 0.89]``: rate, counts and 95 % Wilson interval; ``—`` when not evaluated."""
    if not summary or summary.get("rate") is None:
        return "—"
    text = f"{float(summary['rate']):.2f}"
    if "successes" in summary and "episodes" in summary:
        text += f" ({summary['successes']}/{summary['episodes']})"
    if summary.get("ci95"):
        low, high = summary["ci95"]
        text += f" [{low:.2f}, {high:.2f}]"
    return text


SUCCESS_HEADERS = ["Method", "ID success [95% CI]", "OOD success [95% CI]"]
MSE_HEADERS = ["Split", "Episodes", "Open-loop MSE", "Feedback MSE", "Reduction"]
ROLLOUT_MSE_HEADERS = [*MSE_HEADERS, "White-residual reference"]
MSE_SPLIT_LABELS = {"ood": "OOD", "id": "ID", "ood_rollout_wm": "OOD, rollout-enhanced WM"}


def _success_rows(methods: Mapping[str, dict]) -> list[list[str]]:
    return [[m["label"], success_cell(m["id"]), success_cell(m["ood"])] for m in methods.values()]


def _percent(value: float | None) -> str:
    return "—" if value is None else f"{100 * value:.1f} %"


def _reduction_text(entry: Mapping[str, Any]) -> str:
    return _percent(entry_reduction(entry))


def _mse_rows(latent_mse: Mapping[str, Any], white_reference: bool = False) -> list[list[str]]:
    splits = [s for s in ("ood", "id") if s in latent_mse] + [s for s in latent_mse if s not in ("ood", "id")]
    rows = []
    for split in splits:
        entry = latent_mse[split]
        row = [
            MSE_SPLIT_LABELS.get(split, split),
            _fmt(entry.get("episodes")),
            _fmt(entry.get("open_loop")),
            _fmt(entry.get("feedback")),
            _reduction_text(entry),
        ]
        rows.append([*row, _percent(entry.get("white_residual_reduction"))] if white_reference else row)
    return rows


def _markdown_table(headers: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(cell.replace("|", "\\|") for cell in row) + " |" for row in rows]
    return "\n".join(lines)


def _text_table(headers: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(row[i]) for row in [headers, *rows]) for i in range(len(headers))]

    def render(cells: list[str]) -> str:
        return " | ".join(c.ljust(w) for c, w in zip(cells, widths, strict=True)).rstrip()

    return "\n".join([render(headers), "-+-".join("-" * w for w in widths), *map(render, rows)])


def _mse_line(results: Mapping[str, Any], key: str = "latent_mse", kind: str = "") -> str:
    entry = (results.get(key) or {}).get("ood")
    if not entry:
        return f"Latent MSE{kind} (OOD): not measured"
    episodes = f", {entry['episodes']} episodes" if entry.get("episodes") is not None else ""
    white = entry.get("white_residual_reduction")
    return (
        f"Latent MSE{kind} (OOD{episodes}): open-loop {_fmt(entry.get('open_loop'))}, "
        f"feedback {_fmt(entry.get('feedback'))}, reduction {_reduction_text(entry)}"
        + ("" if white is None else f" (white-residual reference {_percent(white)})")
    )


def format_table(results: Mapping[str, Any]) -> str:
    """The plain-text summary the CLI prints: success table, latent-MSE line and the target tally."""
    methods = summarised_methods(results)
    lines = [
        f"{results.get('task', 'unknown task')} ({results.get('preset', 'unknown')} preset): "
        "success rate, rate (successes/episodes) [95% Wilson CI]",
        _text_table(SUCCESS_HEADERS, _success_rows(methods)) if methods else "No method was evaluated.",
    ]
    if missing := _missing_methods(methods):
        lines.append(f"Not run: {', '.join(missing)}")
    lines += _paired_lines(methods)
    if results.get("latent_mse_one_step"):
        lines.append(_mse_line(results, "latent_mse_one_step", ", one-step"))
    if results.get("latent_mse_one_step_calibrated"):
        lines.append(_mse_line(results, "latent_mse_one_step_calibrated", ", one-step, calibrated gain"))
    lines.append(_mse_line(results, kind=", rollout"))
    statuses = [check.status for check in check_targets(results)]
    lines.append("Targets: " + ", ".join(f"{statuses.count(s)} {s}" for s in STATUSES))
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------------
# Report


def _hyperparameter_rows(tuning: Mapping[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Tuning grid as a table; the chosen configuration is marked in the first column."""
    grid = tuning.get("grid") or []
    chosen = tuning.get("chosen") or {}
    keys = list(dict.fromkeys(k for row in grid for k in row))
    # Metrics (validation_*) are results of a configuration, not part of its identity.
    identity = [k for k in keys if not k.startswith("validation")]
    headers = ["chosen", *(HYPERPARAMETER_LABELS.get(k, k) for k in keys)]
    rows = [
        [
            "✓" if chosen and all(row.get(k) == chosen.get(k) for k in identity) else "",
            *(_fmt(row.get(k)) for k in keys),
        ]
        for row in grid
    ]
    return headers, rows


def _section_header(results: Mapping[str, Any]) -> list[str]:
    versions = results.get("versions") or {}
    version_keys = [*VERSION_KEYS, *(k for k in versions if k not in VERSION_KEYS)]
    seeds = results.get("seeds") or {}
    return [
        f"# FBWM benchmark: {results.get('task', 'unknown task')} ({results.get('preset', 'unknown')} preset)",
        "",
        "## Command",
        "",
        "```bash",
        str(results.get("command", "(not recorded)")),
        "```",
        "",
        "## Versions",
        "",
        _markdown_table(["Package", "Version"], [[k, str(versions.get(k, "unknown"))] for k in version_keys]),
        "",
        "## Config",
        "",
        "```json",
        json.dumps(results.get("config", {}), indent=2, default=str),
        "```",
        "",
        "## Seeds",
        "",
        f"- Validation (guidance tuning only), {len(seeds.get('validation') or [])} seeds: "
        f"`{seeds.get('validation', 'not recorded')}`",
        f"- Test (every reported number), {len(seeds.get('test') or [])} seeds: `{seeds.get('test', 'not recorded')}`",
        "",
    ]


def _section_results(
    results: Mapping[str, Any], methods: Mapping[str, dict], images: Mapping[str, str]
) -> list[str]:
    lines = [
        "## Success rates",
        "",
        "Rate (successes/episodes) [95 % Wilson interval] on the test seeds.",
        "",
    ]
    lines += [
        _markdown_table(SUCCESS_HEADERS, _success_rows(methods)) if methods else "No method was evaluated.",
        "",
    ]
    if missing := _missing_methods(methods):
        lines += [f"Not run: {', '.join(missing)}.", ""]
    if paired := _paired_lines(methods):
        lines += [
            "Paired test episodes (same seeds for every method):",
            "",
            *[f"- {line}" for line in paired],
            "",
        ]
    lines += [images["success"], "", "## Latent prediction MSE (open-loop vs feedback world model)", ""]
    latent_mse = results.get("latent_mse") or {}
    one_step = results.get("latent_mse_one_step") or {}
    lines += ["Along the base policy's rollouts, per executed chunk.", ""]
    if one_step:
        lines += [
            "**One-step** (what the guidance energy depends on): f(z_t, A) against the corrected "
            "z_fb(A) = f(z_t, A) + δt·L·e_t, both from the observed z_t; feedback helps here only as far "
            "as the one-step residual d_t persists from one chunk to the next.",
            "",
            _markdown_table(MSE_HEADERS, _mse_rows(one_step)),
            "",
        ]
    if calibrated := results.get("latent_mse_one_step_calibrated") or {}:
        first = next(iter(calibrated.values()))
        lines += [
            "**One-step, calibrated gain** (`--policy.feedback_gain=calibrated`): the same Base rollouts, "
            "corrected with the per-dimension AR(1) gain instead of L, fitted on "
            f"{first.get('gain_source') or 'unknown data'} and fed back on {_fmt(first.get('dims_fed_back'))} "
            f"of {_fmt(first.get('dims'))} latent dimensions.",
            "",
            _markdown_table(MSE_HEADERS, _mse_rows(calibrated)),
            "",
        ]
    lines += [
        "**Rollout** (the paper's Base WM vs Feedback WM): the open-loop belief z_ol, propagated with "
        "the world model's velocity and no feedback (L = 0), against the feedback belief z̄; both start "
        "at z_0 and their errors are accumulated since the episode start (z − z_ol = Σ d_k, z − z̄ = e_t). "
        "This compares a random walk with a low-pass filter, so it is large even when feedback predicts "
        "nothing: the last column is the reduction that white (unpredictable) one-step residuals would "
        "give with the same L, δt and chunks per episode (`stats.white_residual_reduction`).",
        "",
        _markdown_table(ROLLOUT_MSE_HEADERS, _mse_rows(latent_mse, white_reference=True))
        if latent_mse
        else "Not measured.",
        "",
    ]
    lines += [
        "Reduction = 1 − MSE_feedback / MSE_open-loop.",
        "",
        images["latent_mse"],
        "",
        images["latent_trajectories"],
        "",
    ]
    return lines


def _section_weights_and_residual(results: Mapping[str, Any], images: Mapping[str, str]) -> list[str]:
    lines = ["## Controllability weights", ""]
    weights = (results.get("controllability") or {}).get("weights") or []
    if _can_plot_weights(weights):
        lines.append(
            f"{len(weights)} latent dimensions; the top 5 % ({top_count(len(weights), 0.05)} dims) hold "
            f"{100 * top_share(weights, 0.05):.1f} % of the total weight."
        )
    lines += ["", images["controllability"], "", "## Feedback residual", ""]
    residual = results.get("residual") or {}
    bound = _residual_bound_value(residual)
    norms = [float(n) for n in residual.get("norms") or []]
    if norms and bound is not None:
        tail = norms[len(norms) * 3 // 4 :]
        lines.append(
            f"γ = {_fmt(residual.get('gamma'))}, L = {_fmt(residual.get('gain'))}, bound γ/λ_min(L) = {bound:.4g}. "
            f"Over {len(norms)} control steps: max ‖e_t‖ = {max(norms):.4g}, final {norms[-1]:.4g}; "
            f"last quarter max {max(tail):.4g} ({'within' if max(tail) <= bound else 'above'} the bound)."
        )
    lines += ["", images["residual_bound"], ""]
    return lines


def _section_tuning(results: Mapping[str, Any], images: Mapping[str, str]) -> list[str]:
    tuned = (results.get("tuning") or {}).get("methods") or {}
    lines = ["## Guidance hyper-parameters", ""]
    if not tuned:
        return [*lines, "No tuning recorded.", ""]
    lines += [
        "Each guided method is tuned on its own on the OOD validation seeds (a coordinate search: the "
        "(λ, τ_g) grid, then L, then β, over the fields the method uses). Rollout guidance uses the "
        "Std. guidance settings; unguided methods use the L of Ours for the observer that measures "
        "their latent MSE.",
        "",
        "Validation success against guidance strength, per tuned method: at each strength the best "
        "setting the search visited (τ_g, L, β), with its 95 % Wilson interval; the star marks the "
        "chosen strength.",
        "",
        images["validation_success"],
        "",
    ]
    for method, tuning in tuned.items():
        chosen = tuning.get("chosen") or {}
        settings = ", ".join(f"{HYPERPARAMETER_LABELS.get(k, k)} = {_fmt(v)}" for k, v in chosen.items())
        score = tuning.get("validation_success")
        suffix = f" (validation success {_fmt(score)})" if score is not None else ""
        lines += [f"### {METHOD_LABELS.get(method, method)}", "", f"Chosen: {settings}{suffix}.", ""]
        if tuning.get("no_gain"):
            lines += [
                f"**No gain**: no guided setting beats strength 0 (validation success "
                f"{_fmt(tuning.get('strength_zero_success'))}) on validation; the best guided setting is "
                "evaluated and reported anyway.",
                "",
            ]
        if tuning.get("grid"):
            lines += [_markdown_table(*_hyperparameter_rows(tuning)), ""]
    return lines


DIAGNOSTIC_HEADERS = [
    "Method",
    "Split",
    "mean \\|ΔA\\| (normalised)",
    "mean \\|ΔA\\| (physical)",
    "E guided",
    "E unguided",
    "E guided / unguided",
    "guidance / ε",
    "clip fraction",
    "step size",
    "gate active",
    "nearest-expert distance",
]
RHO_HEADERS = ["Method", "Dims", "mean ρ", "min ρ", "max ρ", "share ρ > 1/3"]


def _diagnostic_rows(methods: Mapping[str, Mapping[str, Any]]) -> list[list[str]]:
    rows = []
    for key, entry in methods.items():
        for split in ("id", "ood"):
            found = entry.get(split)
            if not found:
                continue
            chunk = found.get("first_chunk") or {}
            sampler = found.get("sampler") or {}
            gate = sampler.get("gate_active")
            gate_text = (
                _fmt(gate) if gate is not None or found.get("gate_quantile") is not None else "no gate"
            )
            rows.append(
                [
                    entry.get("label") or METHOD_LABELS.get(key, key),
                    split.upper(),
                    *(
                        _fmt(chunk.get(k))
                        for k in (
                            "action_change",
                            "action_change_physical",
                            "energy_guided",
                            "energy_unguided",
                            "energy_ratio",
                        )
                    ),
                    *(_fmt(sampler.get(k)) for k in ("guidance_to_eps_ratio", "clip_fraction", "step_size")),
                    gate_text,
                    _fmt(sampler.get("nearest_distance")),
                ]
            )
    return rows


def _nearest_distance_lines(methods: Mapping[str, Mapping[str, Any]]) -> list[str]:
    lines = []
    for key, entry in methods.items():
        distances = {
            s: ((entry.get(s) or {}).get("sampler") or {}).get("nearest_distance") for s in ("id", "ood")
        }
        if distances["id"] is None or distances["ood"] is None:
            continue
        ratio = f" ({distances['ood'] / distances['id']:.2f}× ID)" if distances["id"] > 0 else ""
        lines.append(
            f"- {entry.get('label') or METHOD_LABELS.get(key, key)}: ID {_fmt(distances['id'])}, "
            f"OOD {_fmt(distances['ood'])}{ratio}"
        )
    return lines


def _rho_rows(methods: Mapping[str, Mapping[str, Any]]) -> list[list[str]]:
    rows = []
    for key, entry in methods.items():
        label = entry.get("label") or METHOD_LABELS.get(key, key)
        rho = entry.get("residual_autocorrelation")
        if not rho:
            rows.append([label, "—", "not stored with this checkpoint's memory", "—", "—", "—"])
            continue
        share = rho.get("persistent_fraction")
        rows.append(
            [
                label,
                _fmt(rho.get("dims")),
                *(_fmt(rho.get(k)) for k in ("mean", "min", "max")),
                "—" if share is None else f"{100 * share:.0f} %",
            ]
        )
    return rows


OWN_ROLLOUT_HEADERS = [
    "Method",
    "one-step WM error ID",
    "one-step WM error OOD",
    "visited distance ID",
    "visited distance OOD",
]


def _own_rollout_rows(results: Mapping[str, Any]) -> list[list[str]]:
    rows = []
    for key, entry in (results.get("own_rollouts") or {}).items():
        splits = [entry.get(s) or {} for s in ("id", "ood")]
        rows.append(
            [
                entry.get("label") or METHOD_LABELS.get(key, key),
                *(_fmt(split.get("one_step_mse")) for split in splits),
                *(_fmt(split.get("visited_distance")) for split in splits),
            ]
        )
    return rows


def _phase_table(results: Mapping[str, Any]) -> str | None:
    """Episodes per task phase reached, one row per method and split, success first; None if unrecorded."""
    rows, phases = [], {}
    for key, entry in (results.get("own_rollouts") or {}).items():
        for split in ("id", "ood"):
            counts = (entry.get(split) or {}).get("phases")
            if counts:
                label = entry.get("label") or METHOD_LABELS.get(key, key)
                rows.append((f"{label} ({split.upper()})", counts))
                phases.update(dict.fromkeys(counts))
    if not rows:
        return None
    order = sorted(phases, key=lambda p: (p != SUCCESS, p))
    return _markdown_table(
        ["Method (split)", *order], [[name, *(str(c.get(p, 0)) for p in order)] for name, c in rows]
    )


def _section_diagnostics(results: Mapping[str, Any]) -> list[str]:
    diagnostics = results.get("diagnostics") or {}
    methods = diagnostics.get("methods") or {}
    lines = ["## Guidance diagnostics", ""]
    if not methods:
        return [*lines, "No guidance diagnostics recorded.", ""]
    lines += [
        f"Per guided method and test split ({_fmt(diagnostics.get('test_episodes'))} episodes each). "
        f"Measured on the {diagnostics.get('probe', 'first chunk of every test episode')}",
        "",
        "guidance / ε: RMS of the guidance term over that of the predicted noise (`score` form only); "
        "clip fraction: share of x̂0 entries outside the clip range; step size: accepted step of the "
        "`step` form; gate active: share of the observations inside the episodes that the OOD gate "
        "lets guidance act on; nearest-expert distance: mean ‖z_t − z^E_i*‖ at the chunk starts inside "
        "the episodes.",
        "",
        _markdown_table(DIAGNOSTIC_HEADERS, _diagnostic_rows(methods)),
        "",
    ]
    if nearest := _nearest_distance_lines(methods):
        lines += ["Nearest-expert distance of the observed latents, ID vs OOD:", "", *nearest, ""]
    if own := _own_rollout_rows(results):
        lines += [
            "Along each method's own test rollouts (Base included): the world model's one-step error "
            "‖f(z_t, A_exec) − z_{t+T_a}‖² / D on the chunks the method executed, and the mean "
            "nearest-expert distance of the latents observed at the chunk starts inside the episodes. "
            "Guidance lowers the energy of the world model's *prediction*; a one-step error above Base's "
            "says the guided chunks leave the data the world model was trained on, and the distance says "
            "where the policy actually went.",
            "",
            _markdown_table(OWN_ROLLOUT_HEADERS, own),
            "",
        ]
    if phases := _phase_table(results):
        lines += [
            "Where each method's test episodes stopped (`bench/phases.py`): the task phase reached, read "
            "from the observed object states; a failed episode counts under the last phase it reached.",
            "",
            phases,
            "",
        ]
    lines += [
        "Lag-1 autocorrelation ρ of the world model's one-step residual per latent dimension, as the "
        "checkpoint's expert memory stores it (from the data its calibrated gain was fitted on: the "
        "`calibration` entry of results.json); feedback can help the one-step "
        "prediction only where the residual persists (the calibrated gain is 0 wherever ρ ≤ 1/3).",
        "",
        _markdown_table(RHO_HEADERS, _rho_rows(methods)),
        "",
    ]
    return lines


def _strength_field(grid: list[Mapping[str, Any]]) -> str | None:
    fields = [f for f in STRENGTH_FIELD.values() if any(f in row for row in grid)]
    return fields[0] if fields else None


def tuning_curves(results: Mapping[str, Any]) -> tuple[str | None, dict[str, dict]]:
    """(strength field, label -> {"points", "chosen"}) of every tuned method with a grid."""
    tuned = (results.get("tuning") or {}).get("methods") or {}
    fallback = len((results.get("seeds") or {}).get("validation") or [])
    curves, field = {}, None
    for method, tuning in tuned.items():
        grid = tuning.get("grid") or []
        strength = _strength_field(grid)
        if strength is None:
            continue
        field = field or strength
        episodes = int(tuning.get("validation_episodes") or fallback)
        curves[METHOD_LABELS.get(method, method)] = {
            "points": strength_curve(grid, strength, episodes),
            "chosen": (tuning.get("chosen") or {}).get(strength),
        }
    return field, {label: curve for label, curve in curves.items() if curve["points"]}


def _section_targets(results: Mapping[str, Any]) -> list[str]:
    checks = check_targets(results)
    lines = ["## Targets", ""]
    lines += [
        _markdown_table(
            ["Target", "Status", "Numbers"], [[c.name, f"**{c.status}**", c.detail] for c in checks]
        ),
        "",
    ]
    missed = [c for c in checks if c.status in (MISSED, INCONCLUSIVE) and c.gap]
    if missed:
        lines += ["### Why targets were missed", ""]
        lines += [f"- {c.gap}" for c in missed]
        analysis = results.get("analysis")
        lines += ["", analysis if analysis else "No further analysis was recorded with these results.", ""]
    return lines


def _can_plot_weights(weights: list[float]) -> bool:
    return bool(weights) and sum(weights) > 0


def _residual_bound_value(residual: Mapping[str, Any]) -> float | None:
    if residual.get("bound") is not None:
        return float(residual["bound"])
    if residual.get("gain") is None or residual.get("gamma") is None:
        return None
    return residual_bound(residual["gain"], float(residual["gamma"]))


def _make_plots(results: Mapping[str, Any], methods: Mapping[str, dict], output_dir: Path) -> dict[str, Path]:
    """Draw every plot whose data is present; absent ones are simply not drawn."""
    latent_mse = results.get("latent_mse") or {}
    one_step = results.get("latent_mse_one_step") or {}
    task = str(results.get("task", "task"))
    trajectory = results.get("trajectory") or {}
    weights = (results.get("controllability") or {}).get("weights") or []
    residual = results.get("residual") or {}
    bound = _residual_bound_value(residual)
    ood_mse = latent_mse.get("ood") or {}
    strength_field, curves = tuning_curves(results)
    strength_labels = {"guidance_scale": "λ", "guidance_step": "η"}
    jobs: dict[str, tuple[bool, Callable[[Path], Path]]] = {
        "latent_mse": (
            ood_mse.get("open_loop") is not None and ood_mse.get("feedback") is not None,
            lambda p: plot_latent_mse(
                {task: latent_mse}, p, {task: one_step} if one_step.get("ood") else None
            ),
        ),
        "latent_trajectories": (
            any(trajectory.get(k) for k in ("ground_truth", "open_loop", "feedback")),
            lambda p: plot_latent_trajectories(trajectory, p),
        ),
        "controllability": (_can_plot_weights(weights), lambda p: plot_controllability(weights, p)),
        "success": (bool(methods), lambda p: plot_success(methods, p)),
        "residual_bound": (
            bool(residual.get("norms")) and bound is not None,
            lambda p: plot_residual_bound(residual["norms"], bound, p),
        ),
        "validation_success": (
            bool(curves),
            lambda p: plot_validation_success(curves, strength_labels.get(strength_field, ""), p),
        ),
    }
    return {
        name: draw(output_dir / PLOT_FILES[name]) for name, (available, draw) in jobs.items() if available
    }


def write_report(results: dict, output_dir: Path) -> dict[str, Path]:
    """Write every plot whose data is present and ``report.md`` into ``output_dir``.

    Returns name -> path of everything written (``report`` plus the plot names of ``PLOT_FILES``).
    """
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    methods = summarised_methods(results)
    written = _make_plots(results, methods, output_dir)
    images = {
        name: f"![{name.replace('_', ' ')}]({PLOT_FILES[name]})"
        if name in written
        else f"_No {name.replace('_', ' ')} plot: data not in the results._"
        for name in PLOT_FILES
    }
    lines = [
        *_section_header(results),
        *_section_results(results, methods, images),
        *_section_weights_and_residual(results, images),
        *_section_tuning(results, images),
        *_section_diagnostics(results),
        *_section_targets(results),
    ]
    report_path = output_dir / REPORT_FILE
    report_path.write_text("\n".join(lines).rstrip() + "\n", encoding="utf-8")
    return {"report": report_path, **written}
