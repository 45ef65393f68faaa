"""PNG plots of a benchmark run (800 x 500 px at 100 dpi), drawn from ``results.json`` parts.

Figures are built with ``matplotlib.figure.Figure`` and saved through the Agg canvas, never through
``pyplot``: no global figure registry to leak, no GUI backend needed on headless machines.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

try:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
except ModuleNotFoundError as err:
    from lerobot_fbwm.extras import missing_extra_error

    raise missing_extra_error("bench", "The benchmark's plots") from err

from lerobot_fbwm.bench.stats import complete_summary, entry_reduction, fit_pca_plane, top_count, top_share

FIGSIZE_IN = (8.0, 5.0)
DPI = 100

# One colour per role across all plots (colour-blind friendly, Dark2 palette).
COLORS = {
    "ground_truth": "#333333",
    "open_loop": "#d95f02",
    "feedback": "#1b9e77",
    "open_loop_rollout": "#d95f02",
    "feedback_rollout": "#1b9e77",
    "id": "#7570b3",
    "ood": "#e7298a",
    "bound": "#e6302b",
}
TRAJECTORY_LABELS = {
    "ground_truth": "ground truth (encoder)",
    "open_loop_rollout": "base WM rollout (open-loop belief, L = 0)",
    "feedback_rollout": "feedback WM belief",
    # One-step predictions, plotted only when a trajectory has no rollout (beliefs).
    "open_loop": "base WM one-step f(z_t, A)",
    "feedback": "feedback WM one-step z_fb(A)",
}
ROLLOUT_KEYS = ("open_loop_rollout", "feedback_rollout")
# Above this max/min ratio linear bars make the small ones invisible, so switch to a log axis.
LOG_SCALE_SPREAD = 50.0


def _new_figure() -> tuple[Figure, Any]:
    figure = Figure(figsize=FIGSIZE_IN, dpi=DPI, layout="constrained")
    FigureCanvasAgg(figure)
    return figure, figure.add_subplot()


def _save(figure: Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=DPI, format="png")
    return path


def _ood_mse_entry(task_entry: Mapping[str, Any]) -> Mapping[str, Any]:
    """Accept a task's ``latent_mse`` dict (``{"ood": {...}, ...}``) or its OOD entry itself."""
    return task_entry if "open_loop" in task_entry else task_entry["ood"]


def plot_latent_mse(
    results_by_task: dict[str, dict], path: str | Path, one_step_by_task: dict[str, dict] | None = None
) -> Path:
    """Grouped bars per task: open-loop vs feedback WM latent MSE along the OOD rollouts.

    ``results_by_task[task]`` is that task's ``results["latent_mse"]`` (or its ``"ood"`` entry), the
    rollout (accumulated) errors; ``one_step_by_task`` adds a second group per task with the one-step
    errors. Each pair is annotated with the reduction ``1 - MSE_fb / MSE_open``.
    """
    groups: list[tuple[str, Mapping[str, Any]]] = []
    for task, entry in results_by_task.items():
        if one_step_by_task and task in one_step_by_task:
            groups.append((f"{task}\nrollout", _ood_mse_entry(entry)))
            groups.append((f"{task}\none-step", _ood_mse_entry(one_step_by_task[task])))
        else:
            groups.append((task, _ood_mse_entry(entry)))
    entries = [entry for _, entry in groups]
    open_loop = np.array([float(e["open_loop"]) for e in entries])
    feedback = np.array([float(e["feedback"]) for e in entries])
    figure, axes = _new_figure()
    x = np.arange(len(groups))
    width = 0.38
    for offset, heights, label, color in (
        (-width / 2, open_loop, "base WM (open-loop)", COLORS["open_loop"]),
        (width / 2, feedback, "feedback WM", COLORS["feedback"]),
    ):
        bars = axes.bar(x + offset, heights, width, label=label, color=color)
        axes.bar_label(bars, fmt="%.3g", label_type="center", color="white", fontweight="bold")
    values = np.concatenate([open_loop, feedback])
    positive = values[values > 0]
    log_scale = bool(positive.size) and positive.max() / positive.min() > LOG_SCALE_SPREAD
    if log_scale:
        axes.set_yscale("log")
    for position, entry, top in zip(x, entries, np.maximum(open_loop, feedback), strict=True):
        reduction = entry_reduction(entry)
        if reduction is not None:
            axes.annotate(
                f"reduction {100 * reduction:.1f} %",
                (position, top),
                xytext=(0, 4),
                textcoords="offset points",
                ha="center",
                va="bottom",
                fontweight="bold",
            )
    axes.set_xticks(x, [name for name, _ in groups])
    axes.set_xlim(-0.9, len(groups) - 0.1)  # keeps a single task's bars from filling the whole width
    axes.set_ylabel("latent prediction MSE" + (" (log scale)" if log_scale else ""))
    axes.set_title("Latent prediction MSE along OOD rollouts: open-loop vs feedback world model")
    axes.margins(y=0.15)
    axes.legend()
    return _save(figure, path)


def plot_latent_trajectories(trajectory: dict, path: str | Path) -> Path:
    """Ground-truth / open-loop WM / feedback WM latents of one episode in one shared PCA plane.

    ``trajectory`` maps ``ground_truth`` (T + 1 latents) and the predictions (T each) to arrays:
    the rollouts ``open_loop_rollout`` / ``feedback_rollout`` when present (drawn from z_0, where
    both beliefs start), else the one-step ``open_loop`` / ``feedback``; missing keys are skipped.
    """
    predicted = ROLLOUT_KEYS if any(trajectory.get(k) for k in ROLLOUT_KEYS) else ("open_loop", "feedback")
    names = [name for name in ("ground_truth", *predicted) if trajectory.get(name) is not None]
    if not names:
        raise ValueError(f"No trajectory to plot; expected some of {list(TRAJECTORY_LABELS)}.")
    arrays = [np.asarray(trajectory[name], dtype=np.float64) for name in names]
    if trajectory.get("ground_truth") and predicted == ROLLOUT_KEYS:
        start = np.asarray(trajectory["ground_truth"][:1], dtype=np.float64)
        arrays = [
            a if n == "ground_truth" else np.concatenate([start, a])
            for n, a in zip(names, arrays, strict=True)
        ]
    plane = fit_pca_plane(arrays)
    figure, axes = _new_figure()
    for name, array in zip(names, arrays, strict=True):
        points = plane.project(array)
        color = COLORS[name]
        axes.plot(points[:, 0], points[:, 1], "-", color=color, lw=1.8, label=TRAJECTORY_LABELS[name])
        axes.plot(*points[0], "o", color=color, ms=9, mec="black")
        axes.plot(*points[-1], "X", color=color, ms=9, mec="black")
    # Proxy artists so the marker meaning appears once in the legend, not once per trajectory.
    axes.plot([], [], "o", color="white", mec="black", ms=8, label="start")
    axes.plot([], [], "X", color="white", mec="black", ms=8, label="end")
    ratio = plane.explained_variance_ratio
    axes.set_xlabel(f"PC 1 ({100 * ratio[0]:.0f} % of variance)")
    axes.set_ylabel(f"PC 2 ({100 * ratio[1]:.0f} % of variance)")
    axes.set_title("Latent trajectories of one OOD episode (shared PCA plane)")
    axes.legend(loc="best")
    return _save(figure, path)


def plot_controllability(weights: list[float], path: str | Path) -> Path:
    """Controllability weights sorted in descending order on a log scale, with the top-5 % share."""
    values = np.sort(np.asarray(weights, dtype=np.float64))[::-1]
    share = top_share(values, 0.05)
    num_top = top_count(values.size, 0.05)
    # A log axis cannot show zeros: draw them at a floor well below the smallest positive weight.
    positive = values[values > 0]
    floor = positive.min() * 1e-2 if positive.size else 1e-12
    figure, axes = _new_figure()
    ranks = np.arange(1, values.size + 1)
    axes.plot(ranks, np.maximum(values, floor), "o-", ms=3, color=COLORS["feedback"], label="weight $w_j$")
    axes.axvspan(
        0.5,
        num_top + 0.5,
        color=COLORS["open_loop"],
        alpha=0.2,
        label=f"top 5 %: {100 * share:.1f} % of total",
    )
    axes.set_yscale("log")
    axes.set_xlabel("latent dimension (sorted by weight)")
    axes.set_ylabel("controllability weight (log scale)")
    axes.set_title(
        f"Action-aware weights: top 5 % of dims ({num_top}/{values.size}) hold {100 * share:.1f} % of the weight"
    )
    axes.legend()
    return _save(figure, path)


def _rate_and_error(entry: Mapping[str, Any] | None) -> tuple[float, float, float]:
    """Bar height and asymmetric error (below, above) from a success entry; NaN when absent."""
    entry = complete_summary(entry)
    if not entry or entry.get("rate") is None:
        return float("nan"), 0.0, 0.0
    rate = float(entry["rate"])
    low, high = entry.get("ci95") or (rate, rate)
    return rate, max(0.0, rate - low), max(0.0, high - rate)


def plot_success(methods: dict, path: str | Path) -> Path:
    """Success-rate bars with 95 % Wilson intervals, in-distribution and OOD side by side per method.

    ``methods`` is ``results["methods"]``; splits with only ``successes``/``episodes`` are summarised
    here, and a split that is absent leaves a gap instead of a bar.
    """
    keys = list(methods)
    figure, axes = _new_figure()
    x = np.arange(len(keys))
    width = 0.38
    for offset, split, label in (
        (-width / 2, "id", "in-distribution"),
        (width / 2, "ood", "OOD (perturbed starts)"),
    ):
        rates, below, above = zip(*(_rate_and_error(methods[k].get(split)) for k in keys), strict=True)
        axes.bar(
            x + offset,
            rates,
            width,
            yerr=[below, above],
            capsize=4,
            color=COLORS[split],
            label=label,
            error_kw={"elinewidth": 1.2},
        )
    axes.set_xticks(x, [methods[k].get("label", k) for k in keys], rotation=20, ha="right")
    # Head room above 1.0 so the legend never covers an interval.
    axes.set_ylim(0.0, 1.2)
    axes.set_yticks(np.linspace(0.0, 1.0, 6))
    axes.set_ylabel("success rate")
    axes.set_title("Success rate with 95 % Wilson intervals")
    axes.legend(loc="upper center", ncol=2)
    axes.grid(axis="y", alpha=0.3)
    return _save(figure, path)


def plot_residual_bound(residual_norms: list[float], bound: float, path: str | Path) -> Path:
    """Feedback residual norm over the control steps of one episode against its asymptotic bound."""
    norms = np.asarray(residual_norms, dtype=np.float64)
    figure, axes = _new_figure()
    axes.plot(np.arange(norms.size), norms, "o-", ms=3, color=COLORS["feedback"], label=r"$\|e_t\|$")
    axes.axhline(
        bound, ls="--", color=COLORS["bound"], label=rf"bound $\gamma/\lambda_{{\min}}(L)$ = {bound:.3g}"
    )
    axes.set_xlabel("control step t (one executed chunk)")
    axes.set_ylabel(r"feedback residual $\|e_t\|$")
    axes.set_title(r"Feedback residual $\|e_t\|$ over one episode vs its bound")
    axes.set_ylim(bottom=0.0)
    axes.legend()
    return _save(figure, path)


# One colour per tuned method in the tuning plot (Dark2, after the colours used above).
METHOD_PALETTE = ("#d95f02", "#7570b3", "#1b9e77", "#e7298a", "#66a61e", "#e6ab02")


def plot_validation_success(
    curves: Mapping[str, Mapping[str, Any]], strength_label: str, path: str | Path
) -> Path:
    """Validation success against guidance strength per tuned method, with 95 % Wilson intervals.

    ``curves[label]`` holds ``points`` (``stats.strength_curve``: strength, rate, ci95 per strength)
    and optionally ``chosen``, the strength the search chose (drawn as a star). Strengths sit on
    evenly spaced ticks (the grids are log-spaced and hold 0); methods are offset a little so their
    intervals do not overlap.
    """
    strengths = sorted({float(p["strength"]) for c in curves.values() for p in c["points"]})
    if not strengths:
        raise ValueError("No tuning points to plot.")
    index = {s: i for i, s in enumerate(strengths)}
    figure, axes = _new_figure()
    spread = 0.3
    for k, (label, curve) in enumerate(curves.items()):
        offset = (k - (len(curves) - 1) / 2) * spread / max(len(curves), 1)
        points = curve["points"]
        x = np.array([index[float(p["strength"])] for p in points]) + offset
        rates = np.array([float(p["rate"]) for p in points])
        below = np.maximum(0.0, rates - np.array([p["ci95"][0] for p in points]))
        above = np.maximum(0.0, np.array([p["ci95"][1] for p in points]) - rates)
        color = METHOD_PALETTE[k % len(METHOD_PALETTE)]
        axes.errorbar(x, rates, yerr=[below, above], fmt="o-", capsize=4, color=color, label=label)
        chosen = curve.get("chosen")
        if chosen is not None and float(chosen) in index:
            at = next(i for i, p in enumerate(points) if float(p["strength"]) == float(chosen))
            axes.plot(x[at], rates[at], "*", ms=16, color=color, mec="black", zorder=5)
    axes.plot([], [], "*", ms=12, color="white", mec="black", label="chosen")
    axes.set_xticks(range(len(strengths)), [f"{s:g}" for s in strengths])
    axes.set_xlim(-0.5, len(strengths) - 0.5)
    axes.set_xlabel(f"guidance strength {strength_label} (0 = unguided)")
    # A little room below 0 so markers at a zero rate stay visible.
    axes.set_ylim(-0.04, 1.2)
    axes.set_yticks(np.linspace(0.0, 1.0, 6))
    axes.set_ylabel("validation success (OOD), best setting at each strength")
    axes.set_title("Tuning: validation success against guidance strength, 95 % Wilson intervals")
    # Methods first, the marker's meaning last (matplotlib lists plain lines before error bars).
    handles, labels = axes.get_legend_handles_labels()
    order = sorted(range(len(labels)), key=lambda i: labels[i] == "chosen")
    axes.legend(
        [handles[i] for i in order], [labels[i] for i in order], loc="upper center", ncol=min(4, len(labels))
    )
    axes.grid(axis="y", alpha=0.3)
    return _save(figure, path)
