"""Tables of a benchmark report: cell formatting, Markdown and plain-text rendering, and one row builder
per table. Pure functions of the results dict; the prose around them lives in ``report.py``.

A table is a list of headers and a row builder. The decomposition table is declarative
(``DECOMPOSITION_COLUMNS``): its rows are ``oracle.ORACLE_ROWS`` (plus Base), so a new oracle row or a
new diagnostic is one entry in a table, not more report code.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from lerobot_fbwm.bench.stats import entry_reduction

HYPERPARAMETER_LABELS = {
    "guidance_scale": "λ (guidance_scale)",
    "guidance_step": "η (guidance_step)",
    "guided_denoising_steps": "τ_g (guided_denoising_steps)",
    "guidance_steps": "τ_g (guidance_steps)",  # its name in results written before the rename
    "feedback_gain": "L (feedback_gain)",
    "action_aware_beta": "β (action_aware_beta)",
    "validation_success": "validation success",
}


# What a run that predates the scene and sigma options ran (bench/presets.py defaults).
DEFAULT_SCENE, DEFAULT_OOD_SIGMA = "wide", 0.1


def scene_phrase(regime: Mapping[str, Any], always_sigma: bool = True) -> str:
    """``narrow scene, OOD σ = 0.1 rad``: the envs' scene and the OOD split's sigma of a run's regime
    (``always_sigma=False`` leaves out the paper's sigma)."""
    scene = regime.get("scene", DEFAULT_SCENE)
    sigma = regime.get("ood_joint_noise_std", DEFAULT_OOD_SIGMA)
    if always_sigma or sigma != DEFAULT_OOD_SIGMA:
        return f"{scene} scene, OOD σ = {sigma:g} rad"
    return f"{scene} scene"


def fmt(value: Any) -> str:
    if value is None:
        return "—"
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(fmt(v) for v in value) + "]"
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


# The phase classifier's name for a success (sim/envs/phases.py SUCCESS; a test keeps them equal): the
# tables read it from results.json, without the sims.
SUCCESS_PHASE = "success"
SUCCESS_HEADERS = ["Method", "ID success [95% CI]", "OOD success [95% CI]"]
MSE_HEADERS = ["Split", "Episodes", "Open-loop MSE", "Feedback MSE", "Reduction"]
ROLLOUT_MSE_HEADERS = [*MSE_HEADERS, "White-residual reference"]
MSE_SPLIT_LABELS = {"ood": "OOD", "id": "ID", "ood_rollout_wm": "OOD, rollout-enhanced WM"}


def success_rows(methods: Mapping[str, dict]) -> list[list[str]]:
    return [[m["label"], success_cell(m["id"]), success_cell(m["ood"])] for m in methods.values()]


def percent(value: float | None) -> str:
    return "—" if value is None else f"{100 * value:.1f} %"


def reduction_text(entry: Mapping[str, Any]) -> str:
    return percent(entry_reduction(entry))


def mse_rows(latent_mse: Mapping[str, Any], white_reference: bool = False) -> list[list[str]]:
    splits = [s for s in ("ood", "id") if s in latent_mse] + [s for s in latent_mse if s not in ("ood", "id")]
    rows = []
    for split in splits:
        entry = latent_mse[split]
        row = [
            MSE_SPLIT_LABELS.get(split, split),
            fmt(entry.get("episodes")),
            fmt(entry.get("open_loop")),
            fmt(entry.get("feedback")),
            reduction_text(entry),
        ]
        rows.append([*row, percent(entry.get("white_residual_reduction"))] if white_reference else row)
    return rows


def markdown_table(headers: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(cell.replace("|", "\\|") for cell in row) + " |" for row in rows]
    return "\n".join(lines)


def text_table(headers: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(row[i]) for row in [headers, *rows]) for i in range(len(headers))]

    def render(cells: list[str]) -> str:
        return " | ".join(c.ljust(w) for c, w in zip(cells, widths, strict=True)).rstrip()

    return "\n".join([render(headers), "-+-".join("-" * w for w in widths), *map(render, rows)])


def mse_line(results: Mapping[str, Any], key: str = "latent_mse", kind: str = "") -> str:
    entry = (results[key] or {}).get("ood")
    if not entry:
        return f"Latent MSE{kind} (OOD): not measured"
    episodes = f", {entry['episodes']} episodes" if entry.get("episodes") is not None else ""
    white = entry.get("white_residual_reduction")
    return (
        f"Latent MSE{kind} (OOD{episodes}): open-loop {fmt(entry.get('open_loop'))}, "
        f"feedback {fmt(entry.get('feedback'))}, reduction {reduction_text(entry)}"
        + ("" if white is None else f" (white-residual reference {percent(white)})")
    )


def hyperparameter_rows(tuning: Mapping[str, Any]) -> tuple[list[str], list[list[str]]]:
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
            *(fmt(row.get(k)) for k in keys),
        ]
        for row in grid
    ]
    return headers, rows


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


def diagnostic_rows(methods: Mapping[str, Mapping[str, Any]]) -> list[list[str]]:
    rows = []
    for entry in methods.values():
        for split in ("id", "ood"):
            found = entry.get(split)
            if not found:
                continue
            chunk = found.get("first_chunk") or {}
            sampler = found.get("sampler") or {}
            gate = sampler.get("gate_active")
            gate_text = fmt(gate) if gate is not None or found.get("gate_quantile") is not None else "no gate"
            rows.append(
                [
                    entry["label"],
                    split.upper(),
                    *(
                        fmt(chunk.get(k))
                        for k in (
                            "action_change",
                            "action_change_physical",
                            "energy_guided",
                            "energy_unguided",
                            "energy_ratio",
                        )
                    ),
                    *(fmt(sampler.get(k)) for k in ("guidance_to_eps_ratio", "clip_fraction", "step_size")),
                    gate_text,
                    fmt(sampler.get("nearest_distance")),
                ]
            )
    return rows


def nearest_distance_lines(methods: Mapping[str, Mapping[str, Any]]) -> list[str]:
    lines = []
    for entry in methods.values():
        distances = {
            s: ((entry.get(s) or {}).get("sampler") or {}).get("nearest_distance") for s in ("id", "ood")
        }
        if distances["id"] is None or distances["ood"] is None:
            continue
        ratio = f" ({distances['ood'] / distances['id']:.2f}× ID)" if distances["id"] > 0 else ""
        lines.append(f"- {entry['label']}: ID {fmt(distances['id'])}, OOD {fmt(distances['ood'])}{ratio}")
    return lines


def rho_rows(methods: Mapping[str, Mapping[str, Any]]) -> list[list[str]]:
    rows = []
    for entry in methods.values():
        label = entry["label"]
        rho = entry["residual_autocorrelation"]
        if not rho:
            rows.append([label, "—", "not stored with this checkpoint's memory", "—", "—", "—"])
            continue
        share = rho.get("persistent_fraction")
        rows.append(
            [
                label,
                fmt(rho.get("dims")),
                *(fmt(rho.get(k)) for k in ("mean", "min", "max")),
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


def own_rollout_rows(results: Mapping[str, Any]) -> list[list[str]]:
    rows = []
    for entry in (results["own_rollouts"] or {}).values():
        splits = [entry.get(s) or {} for s in ("id", "ood")]
        rows.append(
            [
                entry["label"],
                *(fmt(split.get("one_step_mse")) for split in splits),
                *(fmt(split.get("visited_distance")) for split in splits),
            ]
        )
    return rows


def phase_table(results: Mapping[str, Any]) -> str | None:
    """Episodes per task phase reached, one row per method and split, success first; None if unrecorded."""
    rows, phases = [], {}
    for entry in (results["own_rollouts"] or {}).values():
        for split in ("id", "ood"):
            counts = (entry.get(split) or {}).get("phases")
            if counts:
                label = entry["label"]
                rows.append((f"{label} ({split.upper()})", counts))
                phases.update(dict.fromkeys(counts))
    if not rows:
        return None
    order = sorted(phases, key=lambda p: (p != SUCCESS_PHASE, p))
    return markdown_table(
        ["Method (split)", *order], [[name, *(str(c.get(p, 0)) for p in order)] for name, c in rows]
    )


# --------------------------------------------------------------------------------------------------
# Declarative tables: a column is a header and a cell function of one entry.


@dataclass(frozen=True)
class Column:
    header: str
    cell: Callable[[Mapping[str, Any]], str]


def render(columns: list[Column], entries: list[Mapping[str, Any]]) -> str:
    return markdown_table([c.header for c in columns], [[c.cell(e) for c in columns] for e in entries])


def _paired_cell(split: str) -> Callable[[Mapping[str, Any]], str]:
    def cell(entry: Mapping[str, Any]) -> str:
        found = entry.get(split) or {}
        if found.get("mcnemar_p_vs_base") is None:
            return "—"
        return f"{found['won_vs_base']} / {found['lost_vs_base']}, p = {found['mcnemar_p_vs_base']:.3g}"

    return cell


def _diagnostic_cell(key: str, sub: str | None = None) -> Callable[[Mapping[str, Any]], str]:
    def cell(entry: Mapping[str, Any]) -> str:
        value = (entry.get("diagnostics") or {}).get(key)
        return fmt(value.get(sub) if sub and isinstance(value, Mapping) else value)

    return cell


# Success of each decomposition row (``oracle.<row>``, Base first as ``{"label", "id", "ood"}``).
DECOMPOSITION_COLUMNS = [
    Column("Candidates, ranked by", lambda e: e["label"]),
    Column("OOD success [95% CI]", lambda e: success_cell(e.get("ood"))),
    Column("vs Base OOD (won / lost, McNemar)", _paired_cell("ood")),
    Column("ID success [95% CI]", lambda e: success_cell(e.get("id"))),
    Column("vs Base ID", _paired_cell("id")),
]
# What each row measured along its OOD rollouts (``oracle.<row>.diagnostics``).
RANKING_DIAGNOSTIC_COLUMNS = [
    Column("Candidates, ranked by", lambda e: e["label"]),
    Column("decisions", _diagnostic_cell("decisions")),
    Column("candidate spread", _diagnostic_cell("candidate_spread")),
    Column("true-energy spread", _diagnostic_cell("true_energy_spread")),
    Column("true-outcome variance", _diagnostic_cell("true_outcome_variance")),
    Column("Spearman ρ within", _diagnostic_cell("spearman_within")),
    Column("top-1", _diagnostic_cell("top1")),
    Column("regret", _diagnostic_cell("regret")),
    Column("WM error, policy's", _diagnostic_cell("wm_error_policy")),
    Column("WM error, copies", _diagnostic_cell("wm_error_wide")),
    Column("AUROC mean E", _diagnostic_cell("auroc_failure_energy", "mean_along_episode")),
    Column("AUROC start E", _diagnostic_cell("auroc_failure_energy", "start")),
]


def command_section(command: str) -> list[str]:
    """A report's "Command" section: the command that wrote it, as a bash block."""
    return ["## Command", "", "```bash", command, "```", ""]
