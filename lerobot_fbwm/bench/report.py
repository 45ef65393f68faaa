"""Markdown report and plain-text summary of a benchmark run, from its ``results.json``: the sections' prose
around the tables of ``tables.py`` and the target checks of ``targets.py``, and the plots.

Everything here is a pure function of the results dict, so a report can be regenerated (or a test
can build one) without rerunning the benchmark. Parts a run did not measure (methods not run, no
trajectory: ``None`` or empty in ``schema.BenchResults``) are left out of the tables and plots, and the
report says so.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from lerobot_fbwm.bench.methods import METHOD_LABELS
from lerobot_fbwm.bench.plots import (
    plot_controllability,
    plot_latent_mse,
    plot_latent_trajectories,
    plot_residual_bound,
    plot_success,
    plot_validation_success,
)
from lerobot_fbwm.bench.schema import BenchResults, require_version
from lerobot_fbwm.bench.stats import residual_bound, strength_curve, top_count, top_share
from lerobot_fbwm.bench.studies.oracle_report import section_decomposition, section_retrieval
from lerobot_fbwm.bench.studies.value_report import section_value
from lerobot_fbwm.bench.tables import (
    DIAGNOSTIC_HEADERS,
    HYPERPARAMETER_LABELS,
    MSE_HEADERS,
    OWN_ROLLOUT_HEADERS,
    RHO_HEADERS,
    ROLLOUT_MSE_HEADERS,
    SUCCESS_HEADERS,
    command_section,
    diagnostic_rows,
    fmt,
    hyperparameter_rows,
    markdown_table,
    mse_line,
    mse_rows,
    nearest_distance_lines,
    own_rollout_rows,
    phase_table,
    rho_rows,
    scene_phrase,
    success_rows,
    text_table,
)
from lerobot_fbwm.bench.targets import (
    INCONCLUSIVE,
    MISSED,
    STATUSES,
    check_targets,
    missing_methods,
    oracle_headroom,
    paired_lines,
    paired_tests,
    summarised_methods,
)
from lerobot_fbwm.policy.field_names import STRENGTH_FIELD

# What the tests and callers read from here besides write_report / format_table.
__all__ = [
    "METHOD_LABELS",
    "PLOT_FILES",
    "SUCCESS_HEADERS",
    "check_targets",
    "format_table",
    "paired_tests",
    "summarised_methods",
    "tuning_curves",
    "write_report",
]

# METHOD_LABELS (bench/methods.py) gives the canonical method keys in the order of the paper's
# tables, with labels for entries that lack one. (The rollout-enhanced world model itself is a
# latent-MSE row, "ood_rollout_wm", not a policy.)
VERSION_KEYS = ("python", "torch", "lerobot", "mujoco", "lerobot_policy_fbwm")
PLOT_FILES = {
    "latent_mse": "latent_mse.png",
    "latent_trajectories": "latent_trajectories.png",
    "controllability": "controllability.png",
    "success": "success.png",
    "residual_bound": "residual_bound.png",
    "validation_success": "validation_success.png",
}
REPORT_FILE = "report.md"


def format_table(results: BenchResults) -> str:
    """The plain-text summary the CLI prints: success table, latent-MSE line and the target tally."""
    results = require_version(results)
    methods = summarised_methods(results)
    lines = [
        f"{results['task']} ({results['preset']} preset): "
        "success rate, rate (successes/episodes) [95% Wilson CI]",
        text_table(SUCCESS_HEADERS, success_rows(methods)) if methods else "No method was evaluated.",
    ]
    if missing := missing_methods(methods):
        lines.append(f"Not run: {', '.join(missing)}")
    lines += paired_lines(methods)
    if results["latent_mse_one_step"]:
        lines.append(mse_line(results, "latent_mse_one_step", ", one-step"))
    if results["latent_mse_one_step_calibrated"]:
        lines.append(mse_line(results, "latent_mse_one_step_calibrated", ", one-step, calibrated gain"))
    lines.append(mse_line(results, kind=", rollout"))
    if (found := oracle_headroom(results)) and "oracle" in found:
        learned = found.get("learned") or {}
        lines.append(
            f"Oracle headroom (OOD, {fmt(found['oracle'].get('episodes'))} episodes): Base {found['base']:.2f}, "
            f"best oracle row {found['oracle']['rate']:.2f} ({found['oracle']['row']}), best learned row "
            f"{fmt(learned.get('rate'))} ({learned.get('row', '—')})"
        )
    statuses = [check.status for check in check_targets(results)]
    lines.append("Targets: " + ", ".join(f"{statuses.count(s)} {s}" for s in STATUSES))
    return "\n".join(lines)


def _section_header(results: Mapping[str, Any]) -> list[str]:
    versions = results["versions"]
    version_keys = [*VERSION_KEYS, *(k for k in versions if k not in VERSION_KEYS)]
    seeds = results["seeds"]
    scene = [f"Scene: {scene_phrase(results['regime'])}.", ""] if results["regime"] else []
    return [
        f"# FBWM benchmark: {results['task']} ({results['preset']} preset)",
        "",
        *scene,
        *command_section(str(results["command"])),
        "## Versions",
        "",
        markdown_table(["Package", "Version"], [[k, str(versions.get(k, "unknown"))] for k in version_keys]),
        "",
        "## Config",
        "",
        "```json",
        json.dumps(results["config"], indent=2, default=str),
        "```",
        "",
        *_regime_lines(results),
        "## Seeds",
        "",
        f"- Validation (guidance tuning only), {len(seeds['validation'])} seeds: `{seeds['validation']}`",
        f"- Test (every reported number), {len(seeds['test'])} seeds: `{seeds['test']}`",
        "",
    ]


def _regime_lines(results: Mapping[str, Any]) -> list[str]:
    """What the policy observes, from how many demos of which style, and how varied the demos are."""
    regime = results["regime"]
    if not regime:
        return []
    lines = [
        "## Regime",
        "",
        f"- Observations: {regime['observations']} (+ proprioception); "
        f"{regime['num_demos']} demos, {regime['demo_style']} style; {scene_phrase(regime)}.",
    ]
    variety = results["config"]["demos"]["variety"]
    if variety:
        steps, path = variety["steps"], variety["path_length_m"]
        phases = ", ".join(
            f"{name} {spread['mean']:.1f} ± {spread['std']:.1f}"
            for name, spread in variety["phase_steps"].items()
        )
        lines += [
            f"- Demo variety ({variety['episodes']} episodes, mean ± std): length {steps['mean']:.1f} ± "
            f"{steps['std']:.1f} steps, gripper path {path['mean']:.3f} ± {path['std']:.3f} m; "
            f"steps per phase: {phases}.",
        ]
    return [*lines, ""]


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
        markdown_table(SUCCESS_HEADERS, success_rows(methods)) if methods else "No method was evaluated.",
        "",
    ]
    if missing := missing_methods(methods):
        lines += [f"Not run: {', '.join(missing)}.", ""]
    if paired := paired_lines(methods):
        lines += [
            "Paired test episodes (same seeds for every method):",
            "",
            *[f"- {line}" for line in paired],
            "",
        ]
    lines += [images["success"], "", "## Latent prediction MSE (open-loop vs feedback world model)", ""]
    latent_mse = results["latent_mse"]
    one_step = results["latent_mse_one_step"]
    lines += ["Along the base policy's rollouts, per executed chunk.", ""]
    if one_step:
        lines += [
            "**One-step** (what the guidance energy depends on): f(z_t, A) against the corrected "
            "z_fb(A) = f(z_t, A) + δt·L·e_t, both from the observed z_t; feedback helps here only as far "
            "as the one-step residual d_t persists from one chunk to the next.",
            "",
            markdown_table(MSE_HEADERS, mse_rows(one_step)),
            "",
        ]
    if calibrated := results["latent_mse_one_step_calibrated"] or {}:
        first = next(iter(calibrated.values()))
        lines += [
            "**One-step, calibrated gain** (`--policy.feedback_gain=calibrated`): the same Base rollouts, "
            "corrected with the per-dimension AR(1) gain instead of L, fitted on "
            f"{first.get('gain_source') or 'unknown data'} and fed back on {fmt(first.get('dims_fed_back'))} "
            f"of {fmt(first.get('dims'))} latent dimensions.",
            "",
            markdown_table(MSE_HEADERS, mse_rows(calibrated)),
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
        markdown_table(ROLLOUT_MSE_HEADERS, mse_rows(latent_mse, white_reference=True))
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
    weights = results["controllability"]["weights"]
    if _can_plot_weights(weights):
        lines.append(
            f"{len(weights)} latent dimensions; the top 5 % ({top_count(len(weights), 0.05)} dims) hold "
            f"{100 * top_share(weights, 0.05):.1f} % of the total weight."
        )
    lines += ["", images["controllability"], "", "## Feedback residual", ""]
    residual = results["residual"]
    bound = _residual_bound_value(residual)
    norms = [float(n) for n in residual.get("norms") or []]
    if norms and bound is not None:
        tail = norms[len(norms) * 3 // 4 :]
        lines.append(
            f"γ = {fmt(residual.get('gamma'))}, L = {fmt(residual.get('gain'))}, bound γ/λ_min(L) = {bound:.4g}. "
            f"Over {len(norms)} control steps: max ‖e_t‖ = {max(norms):.4g}, final {norms[-1]:.4g}; "
            f"last quarter max {max(tail):.4g} ({'within' if max(tail) <= bound else 'above'} the bound)."
        )
    lines += ["", images["residual_bound"], ""]
    return lines


def _section_tuning(results: Mapping[str, Any], images: Mapping[str, str]) -> list[str]:
    tuned = results["tuning"]["methods"]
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
        chosen = tuning["chosen"]
        settings = ", ".join(f"{HYPERPARAMETER_LABELS.get(k, k)} = {fmt(v)}" for k, v in chosen.items())
        score = tuning["validation_success"]
        suffix = f" (validation success {fmt(score)})" if score is not None else ""
        lines += [f"### {METHOD_LABELS.get(method, method)}", "", f"Chosen: {settings}{suffix}.", ""]
        if tuning["no_gain"]:
            lines += [
                f"**No gain**: no guided setting beats strength 0 (validation success "
                f"{fmt(tuning['strength_zero_success'])}) on validation; the best guided setting is "
                "evaluated and reported anyway.",
                "",
            ]
        if tuning["grid"]:
            lines += [markdown_table(*hyperparameter_rows(tuning)), ""]
    return lines


def _section_diagnostics(results: Mapping[str, Any]) -> list[str]:
    diagnostics = results["diagnostics"]
    methods = diagnostics["methods"]
    lines = ["## Guidance diagnostics", ""]
    if not methods:
        return [*lines, "No guidance diagnostics recorded.", ""]
    lines += [
        f"Per guided method and test split ({fmt(diagnostics['test_episodes'])} episodes each). "
        f"Measured on the {diagnostics['probe']}",
        "",
        "guidance / ε: RMS of the guidance term over that of the predicted noise (`score` form only); "
        "clip fraction: share of x̂0 entries outside the clip range; step size: accepted step of the "
        "`step` form; gate active: share of the observations inside the episodes that the OOD gate "
        "lets guidance act on; nearest-expert distance: mean ‖z_t − z^E_i*‖ at the chunk starts inside "
        "the episodes.",
        "",
        markdown_table(DIAGNOSTIC_HEADERS, diagnostic_rows(methods)),
        "",
    ]
    if nearest := nearest_distance_lines(methods):
        lines += ["Nearest-expert distance of the observed latents, ID vs OOD:", "", *nearest, ""]
    if own := own_rollout_rows(results):
        lines += [
            "Along each method's own test rollouts (Base included): the world model's one-step error "
            "‖f(z_t, A_exec) − z_{t+T_a}‖² / D on the chunks the method executed, and the mean "
            "nearest-expert distance of the latents observed at the chunk starts inside the episodes. "
            "Guidance lowers the energy of the world model's *prediction*; a one-step error above Base's "
            "says the guided chunks leave the data the world model was trained on, and the distance says "
            "where the policy actually went.",
            "",
            markdown_table(OWN_ROLLOUT_HEADERS, own),
            "",
        ]
    if phases := phase_table(results):
        lines += [
            "Where each method's test episodes stopped (`sim/envs/phases.py`): the task phase reached, read "
            "from the object states of each episode replayed from its seed and executed actions (never "
            "observed by the policy on image tasks); a failed episode counts under the last phase it reached.",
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
        markdown_table(RHO_HEADERS, rho_rows(methods)),
        "",
    ]
    return lines


def _strength_field(grid: list[Mapping[str, Any]]) -> str | None:
    fields = [f for f in STRENGTH_FIELD.values() if any(f in row for row in grid)]
    return fields[0] if fields else None


def tuning_curves(results: Mapping[str, Any]) -> tuple[str | None, dict[str, dict]]:
    """(strength field, label -> {"points", "chosen"}) of every tuned method with a grid."""
    tuned = results["tuning"]["methods"]
    curves, field = {}, None
    for method, tuning in tuned.items():
        grid = tuning["grid"]
        strength = _strength_field(grid)
        if strength is None:
            continue
        field = field or strength
        episodes = int(tuning["validation_episodes"])
        curves[METHOD_LABELS.get(method, method)] = {
            "points": strength_curve(grid, strength, episodes),
            "chosen": tuning["chosen"].get(strength),
        }
    return field, {label: curve for label, curve in curves.items() if curve["points"]}


def _section_targets(results: Mapping[str, Any]) -> list[str]:
    checks = check_targets(results)
    lines = ["## Targets", ""]
    lines += [
        markdown_table(
            ["Target", "Status", "Numbers"], [[c.name, f"**{c.status}**", c.detail] for c in checks]
        ),
        "",
    ]
    missed = [c for c in checks if c.status in (MISSED, INCONCLUSIVE) and c.gap]
    if missed:
        lines += ["### Why targets were missed", ""]
        lines += [f"- {c.gap}" for c in missed]
        analysis = results["analysis"]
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
    latent_mse = results["latent_mse"]
    one_step = results["latent_mse_one_step"]
    task = str(results["task"])
    trajectory = results["trajectory"]
    weights = results["controllability"]["weights"]
    residual = results["residual"]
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


def write_report(results: BenchResults, output_dir: Path) -> dict[str, Path]:
    """Write every plot whose data is present and ``report.md`` into ``output_dir``.

    Returns name -> path of everything written (``report`` plus the plot names of ``PLOT_FILES``).
    Results of another schema version are refused (``schema.require_version``: convert them first).
    """
    results = require_version(results)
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
        *section_decomposition(results),
        *section_retrieval(results),
        *section_value(results),
        *_section_weights_and_residual(results, images),
        *_section_tuning(results, images),
        *_section_diagnostics(results),
        *_section_targets(results),
    ]
    report_path = output_dir / REPORT_FILE
    report_path.write_text("\n".join(lines).rstrip() + "\n", encoding="utf-8")
    return {"report": report_path, **written}
