"""The report's section on guiding toward success: the Monte-Carlo oracle rows, the learned value's
calibration and rows, and their targets, all read from ``results.json`` (``oracle`` and ``value``)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from lerobot_fbwm.bench.stats import SIGNIFICANCE, success_summary
from lerobot_fbwm.bench.studies.rows import MC_ROWS
from lerobot_fbwm.bench.tables import (
    Column,
    _diagnostic_cell,
    _paired_cell,
    fmt,
    markdown_table,
    render,
    success_cell,
)
from lerobot_fbwm.bench.targets import (
    _TOLERANCE,
    MEASURED,
    MET,
    MISSED,
    NOT_EVALUATED,
    TargetCheck,
    base_rate_on_same_starts,
)

# Targets of the value rows, as fractions.
VALUE_GAIN_OVER_BASE = 0.15
VALUE_MOONSHOT_GAIN = 0.25
VALUE_ID_DROP_ALLOWED = 0.03
# The share of the Monte-Carlo own-sample headroom the learned value must realise.
VALUE_HEADROOM_SHARE = 0.5
# The deployable value rows (``value.rows``) a target may pick from; the baselines are not guidance.
DEPLOYABLE_VALUE_ROWS = ("rank_value", "rank_value_wide", "rank_value_h2", "ours_value")

MC_DIAGNOSTIC_COLUMNS = [
    Column("Candidates, ranked by", lambda e: e["label"]),
    Column("decisions", _diagnostic_cell("decisions")),
    Column("some succeed", _diagnostic_cell("some_succeed")),
    Column("all succeed", _diagnostic_cell("all_succeed")),
    Column("executed ≠ candidate 0", _diagnostic_cell("not_candidate_0")),
    Column("Spearman ρ (−E_ctrl, MC success)", _diagnostic_cell("spearman_energy_success")),
    Column("Spearman ρ (V, MC success)", _diagnostic_cell("spearman_value_success")),
    Column("s / episode", _diagnostic_cell("seconds_per_episode")),
]
VALUE_ROW_COLUMNS = [
    Column("Row", lambda e: e["label"]),
    Column("OOD success [95% CI]", lambda e: success_cell(e.get("ood"))),
    Column("vs Base OOD (won / lost, McNemar)", _paired_cell("ood")),
    Column("ID success [95% CI]", lambda e: success_cell(e.get("id"))),
    Column("vs Base ID", _paired_cell("id")),
]


def _rate(entry: Mapping[str, Any] | None, split: str) -> float | None:
    return ((entry or {}).get(split) or {}).get("rate")


def _base(results: Mapping[str, Any], split: str) -> float | None:
    return ((results["methods"].get("base") or {}).get(split) or {}).get("rate")


def _mc_rows(results: Mapping[str, Any]) -> dict[str, Any]:
    return {name: row for name, row in (results["oracle"] or {}).items() if name in MC_ROWS}


def _oracle_row_lines(results: Mapping[str, Any], oracle_rows: Mapping[str, Any]) -> list[str]:
    """The perfect-model value rows, beside Base and the MC own-sample row on the same (oracle) seeds."""
    if not oracle_rows:
        return []
    episodes = next(iter(oracle_rows.values()))["ood"]["episodes"]
    base = results["methods"].get("base") or {}
    entries = [
        {
            "label": f"— (Base, `guidance=off`, first {episodes} test seeds)",
            **{s: success_summary(base[s]["outcomes"][:episodes]) for s in ("id", "ood") if s in base},
        },
        *({**row, "label": row.get("label", n)} for n, row in oracle_rows.items()),
    ]
    mc = _mc_rows(results).get("rank_mc_oracle")
    if mc is not None and mc["ood"]["episodes"] == episodes:
        entries.append({**mc, "label": MC_ROWS["rank_mc_oracle"].label})
    return [
        f"The learned value with a perfect one-chunk world model, on the first {episodes} test seeds: the "
        "policy's own samples ranked by V of the simulator's next latent. Beside the value rows above "
        "(V of the world model's prediction) it separates the value's ranking from the world model's error.",
        "",
        render(VALUE_ROW_COLUMNS, entries),
        "",
    ]


def best_value_row(results: Mapping[str, Any], split: str = "ood") -> tuple[str, dict] | None:
    """The deployable value row with the highest ``split`` success."""
    rows = (results["value"] or {}).get("rows") or {}
    rated = [
        (n, r)
        for n, r in rows.items()
        if n.partition("@")[0] in DEPLOYABLE_VALUE_ROWS and _rate(r, split) is not None
    ]
    return max(rated, key=lambda item: item[1][split]["rate"]) if rated else None


def value_targets(results: Mapping[str, Any]) -> list[TargetCheck]:
    """The targets of guiding toward success, each with its numbers; NOT EVALUATED where rows are absent."""
    checks: list[TargetCheck] = []
    own = (_mc_rows(results).get("rank_mc_oracle") or {}).get("ood")
    if own is None:
        checks.append(TargetCheck("Monte-Carlo own-sample headroom (OOD)", NOT_EVALUATED, "no MC rows"))
        headroom = None
    else:
        base_mc = base_rate_on_same_starts(own)
        headroom = own["rate"] - base_mc
        checks.append(
            TargetCheck(
                "Monte-Carlo own-sample headroom (OOD)",
                MEASURED,
                f"rank_mc_oracle {own['rate']:.2f} vs Base {base_mc:.2f} on {own['episodes']} episodes"
                f": {100 * headroom:+.0f} points",
            )
        )
    value = results["value"] or {}
    rows = value.get("rows") or {}
    best = best_value_row(results)
    base_ood, base_id = _base(results, "ood"), _base(results, "id")
    name = "Deployable value row ≥ Base + 15 OOD, p < 0.05, ID ≥ Base − 3, ≥ Filtered BC and Rollout guidance"
    if best is None or base_ood is None or base_id is None:
        checks.append(TargetCheck(name, NOT_EVALUATED, "no value rows"))
    else:
        row_name, row = best
        variant = row_name.partition("@")[2]
        gaps = []
        ood, id_rate = row["ood"]["rate"], _rate(row, "id")
        p_value = row["ood"].get("mcnemar_p_vs_base")
        if ood + _TOLERANCE < base_ood + VALUE_GAIN_OVER_BASE:
            gaps.append(f"OOD {ood:.2f} is {100 * (ood - base_ood):+.0f} points over Base {base_ood:.2f}.")
        if p_value is None or p_value >= SIGNIFICANCE:
            gaps.append(f"McNemar p = {fmt(p_value)}.")
        if id_rate is None or id_rate + _TOLERANCE < base_id - VALUE_ID_DROP_ALLOWED:
            gaps.append(f"ID {fmt(id_rate)} against Base {base_id:.2f}.")
        for baseline in ("filtered_bc", "rollout_guidance"):
            other = _rate(rows.get(f"{baseline}@{variant}"), "ood")
            if other is None:
                gaps.append(f"{baseline} on the same rollouts was not run.")
            elif ood + _TOLERANCE < other:
                gaps.append(f"{baseline} on the same rollouts reaches {other:.2f} OOD.")
        detail = (
            f"best: {row.get('label', row_name)}, OOD {ood:.2f} (p = {fmt(p_value)}), ID {fmt(id_rate)}; "
            f"Base {base_ood:.2f} / {base_id:.2f} (one task; the target asks for two)"
        )
        checks.append(TargetCheck(name, MISSED if gaps else MET, detail, " ".join(gaps) or None))
    name = "Learned value realises ≥ half of the MC own-sample headroom (OOD)"
    if headroom is None or best is None or base_ood is None:
        checks.append(TargetCheck(name, NOT_EVALUATED, "needs the MC rows and the value rows"))
    else:
        gain = best[1]["ood"]["rate"] - base_ood
        share = gain / headroom if headroom > _TOLERANCE else None
        ok = share is not None and share + _TOLERANCE >= VALUE_HEADROOM_SHARE
        checks.append(
            TargetCheck(
                name,
                MET if ok else MISSED,
                f"{100 * gain:+.0f} of {100 * headroom:+.0f} points (share {fmt(share)})",
                None if ok else f"The best value row realises {fmt(share)} of the MC headroom.",
            )
        )
    name = "Moonshot: learned value over noisy copies ≥ Base + 25 OOD"
    wide = [r for n, r in rows.items() if n.startswith("rank_value_wide@") and _rate(r, "ood") is not None]
    if not wide or base_ood is None:
        checks.append(TargetCheck(name, NOT_EVALUATED, "no rank_value_wide rows"))
    else:
        top = max(r["ood"]["rate"] for r in wide)
        ok = top + _TOLERANCE >= base_ood + VALUE_MOONSHOT_GAIN
        checks.append(
            TargetCheck(
                name,
                MET if ok else MISSED,
                f"{top:.2f} vs Base {base_ood:.2f}",
                None if ok else f"{100 * (top - base_ood):+.0f} points.",
            )
        )
    return checks


def _calibration_rows(variants: Mapping[str, Any]) -> list[list[str]]:
    rows = []
    for name, variant in variants.items():
        for split, held in (variant.get("held_out") or {}).items():
            cal = held.get("calibration") or {}
            start = held.get("start_value_calibration") or {}
            rows.append(
                [
                    f"{variant.get('label', name)}",
                    split.upper(),
                    fmt(held.get("episodes")),
                    fmt(cal.get("brier")),
                    fmt(cal.get("ece")),
                    fmt(start.get("brier")),
                    fmt(held.get("auroc_failure_start_value")),
                ]
            )
    return rows


def _reliability_line(variants: Mapping[str, Any]) -> list[str]:
    lines = []
    for name, variant in variants.items():
        held = (variant.get("held_out") or {}).get("ood") or {}
        table = (held.get("calibration") or {}).get("reliability") or []
        if table:
            cells = ", ".join(
                f"[{b['bin'][0]:.1f}, {b['bin'][1]:.1f}): {b['predicted']:.2f} → {b['observed']:.2f} (n = {b['count']})"
                for b in table
            )
            lines.append(f"- {variant.get('label', name)}, OOD, predicted → observed per bin: {cells}.")
    return lines


def _goal_lines(variants: Mapping[str, Any]) -> list[str]:
    """The hypothesis for the paper's energy on goal tasks, measured on the Base test rollouts."""
    for variant in variants.values():
        lines = []
        for split, held in (variant.get("held_out") or {}).items():
            found = held.get("goal_mismatch")
            if found:
                lines.append(
                    f"- {split.upper()}: over {found['latents']} visited latents, the nearest expert frame (the one "
                    f"E_ctrl pulls toward) carries a goal {found['nearest_frame_goal_distance_m'] * 100:.1f} cm away "
                    f"on average, more than 5 cm for {100 * found['nearest_frame_other_goal_share']:.0f} % of them; "
                    f"the demo frame with the closest goal is {found['closest_demo_goal_distance_m'] * 100:.1f} cm away."
                )
        if lines:
            return [
                "**Why the paper's energy misses on a goal task** (the regime report's hypothesis, tested): the goal "
                "is drawn per episode, and the nearest expert frame may carry another episode's goal.",
                "",
                *lines,
                "",
            ]
    return []


def section_value(results: Mapping[str, Any]) -> list[str]:
    """The report's section (empty where the results have neither MC rows nor a value)."""
    mc, value = _mc_rows(results), results["value"] or {}
    if not mc and not value:
        return []
    setup = (results["oracle_config"] or {}).get("mc") or {}
    lines = ["## Guiding toward success: the Monte-Carlo oracle and a learned value", ""]
    if mc:
        checks = setup.get("self_check") or {}
        exact = all((c or {}).get("exact") for c in checks.values()) if checks else None
        lines += [
            "**Monte-Carlo rows** rank the same candidates by their *outcome*: each candidate's chunk runs in "
            "an exact copy of the simulator, then the unguided base policy plays the episode out there "
            f"(to its end{'' if setup.get('horizon_chunks') is None else ' or ' + fmt(setup.get('horizon_chunks')) + ' chunks'}), "
            f"all candidates of a decision in one batch with the same prior noise, {fmt(setup.get('draws'))} "
            "draw(s) per candidate; success first, then earlier success, then the true one-chunk energy. "
            "They need the simulator and are oracles. Self-check (the lookahead of the live chunk, in the "
            f"live batch shape, reproduces the live episodes): {'exact' if exact else 'FAILED' if exact is False else '—'}"
            + "".join(
                f"; {split.upper()} oracle-shape action deviation "
                f"{fmt(((c or {}).get('copies_shape') or {}).get('max_action_deviation'))}"
                for split, c in checks.items()
            )
            + ".",
            "",
            render(MC_DIAGNOSTIC_COLUMNS, [{**row, "label": row.get("label", n)} for n, row in mc.items()]),
            "",
        ]
    variants = value.get("variants") or {}
    if variants:
        config = value.get("config") or {}
        lines += [
            "**The learned success value** V(z) is a head on the policy's latent ψ, trained by `lerobot-train` "
            f"with the policy and the world model frozen ({fmt(config.get('steps'))} steps) on the demos plus "
            f"the base policy's own unguided rollouts ({fmt(config.get('episodes_per_split'))} per split of "
            f"starts, seeds {config.get('seeds')}; never validation or test seeds), failures included. Target: "
            f"{config.get('target')}. Calibration on the Base test rollouts, which no value saw: Brier score "
            "and expected calibration error of V at every chunk start against the realised success-to-go, "
            "the Brier score of V(z_0) for episode success, and the AUROC of −V(z_0) for failure.",
            "",
            markdown_table(
                [
                    "Value trained on",
                    "split",
                    "episodes",
                    "Brier",
                    "ECE",
                    "Brier V(z_0)",
                    "AUROC −V(z_0), failure",
                ],
                _calibration_rows(variants),
            ),
            "",
            *_reliability_line(variants),
            "",
            *_goal_lines(variants),
        ]
    rows = value.get("rows") or {}
    if rows:
        base = {"label": "— (Base, `guidance=off`)", **(results["methods"].get("base") or {})}
        entries = [base, *({**row, "label": row.get("label", n)} for n, row in rows.items())]
        baselines = any(n.partition("@")[0] not in DEPLOYABLE_VALUE_ROWS for n in rows)
        lines += [
            "Value rows on every test seed (McNemar against Base on the same episodes): sample-and-rank by −V "
            "over the policy's own samples and over noisy copies (`--policy.energy=value "
            "--policy.num_candidates=N [--policy.candidate_noise=σ]`), Ours' guidance with the value's energy "
            "(tuned on validation seeds)"
            + (
                ", and the rollout-data baselines retrained on the same rollouts."
                if baselines
                else "; the rollout-data baselines on the same rollouts were not run (`--value_baselines=false`)."
            ),
            "",
            render(VALUE_ROW_COLUMNS, entries),
            "",
        ]
    lines += _oracle_row_lines(results, value.get("oracle_rows") or {})
    checks = value_targets(results)
    lines += [
        "Targets of guiding toward success:",
        "",
        markdown_table(
            ["Target", "Status", "Numbers"], [[c.name, f"**{c.status}**", c.detail] for c in checks]
        ),
        "",
    ]
    gaps = [f"- {c.name}: {c.gap}" for c in checks if c.gap]
    if gaps:
        lines += gaps + [""]
    return lines
