"""The aggregate of a benchmark over training seeds: ``<output_dir>/results.json`` and ``report.md``.

``lerobot-fbwm-bench --train_seeds='[0,1,2]'`` runs the whole benchmark once per seed in
``<output_dir>/seed_<k>/`` (its own ``lerobot-train --seed=k``, the same demos, validation and test seeds),
then writes this aggregate. It re-aggregates finished seed directories without running anything:

    python -m lerobot_fbwm.bench.aggregate outputs/bench_seeds [--seeds 0 1 2] [--rows base ours]

Seeds whose presets differ (a later seed run with fewer rows) pool only the rows named by ``--rows``, each
of which every seed ran; the report lists the pooled rows and the preset fields that differ.

For every method row, decomposition (oracle, Monte-Carlo, world-model variant) row and value row, per
split: the per-seed rates, the pooled rate over every episode with its 95 % Wilson interval, the mean
± sd across seeds, and won / lost against Base pooled over the seeds with the stratified exact test
(``stats.pooled_mcnemar``, ``stats.STRATIFIED_TEST``), with the minimum detectable effect of that row's
pairs. The report's first paragraph gives the minimum detectable effect of Ours − Base OOD and the pooled
Ours vs Base OOD, and says where a per-seed result does not repeat. The shape is
``schema.AggregateResults``. Pure functions of the seeds' ``results.json`` files.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from lerobot_fbwm.bench.methods import METHOD_LABELS
from lerobot_fbwm.bench.schema import (
    AGGREGATE_KIND,
    AGGREGATE_SCHEMA_VERSION,
    AggregateResults,
    BenchResults,
    check_aggregate,
    load_results,
)
from lerobot_fbwm.bench.stats import (
    ALL_TIES_CONVENTION,
    MDE_ALPHA,
    MDE_POWER,
    STRATIFIED_TEST,
    mcnemar_exact,
    mcnemar_power,
    mean_sd,
    minimum_detectable_effect,
    pooled_mcnemar,
    summary_from_counts,
)
from lerobot_fbwm.bench.tables import command_section, markdown_table

SEED_DIR = "seed_{}"
_SEED_DIR_PATTERN = re.compile(r"^seed_(\d+)$")
REPORT_FILE = "report.md"
RESULTS_FILE = "results.json"
GROUPS = ("methods", "oracle", "value")
GROUP_TITLES = {
    "methods": "Methods",
    "oracle": "Decomposition rows (oracle, Monte-Carlo, world-model variants)",
    "value": "Value rows",
}
SPLITS = ("ood", "id")
BASE, OURS = "base", "ours"


def seed_dir(output_dir: Path, seed: int) -> Path:
    return Path(output_dir) / SEED_DIR.format(seed)


def find_seeds(output_dir: Path) -> list[int]:
    """The training seeds with a finished run (``seed_<k>/results.json``) under ``output_dir``, sorted."""
    found = []
    for path in Path(output_dir).iterdir():
        match = _SEED_DIR_PATTERN.match(path.name)
        if match and path.is_dir() and (path / RESULTS_FILE).is_file():
            found.append(int(match.group(1)))
    return sorted(found)


def _row_groups(results: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """One run's rows by group: its methods, its decomposition rows and its value rows (the deployable
    ones, then the perfect-model ``oracle_rows`` where the run has them, marked as oracle rows)."""
    value = results.get("value") or {}
    oracle_values = {name: {**row, "oracle": True} for name, row in (value.get("oracle_rows") or {}).items()}
    return {
        "methods": dict(results.get("methods") or {}),
        "oracle": dict(results.get("oracle") or {}),
        "value": {**(value.get("rows") or {}), **oracle_values},
    }


def _ordered_names(group: str, runs: Sequence[Mapping[str, Any]]) -> list[str]:
    """Row names of a group in every seed's order (canonical methods first), each once."""
    names: list[str] = []
    for run in runs:
        names += [n for n in _row_groups(run)[group] if n not in names]
    if group == "methods":
        names = [n for n in METHOD_LABELS if n in names] + [n for n in names if n not in METHOD_LABELS]
    return names


def _not_repeated(seeds: Sequence[int], per_seed: Mapping[str, Any], pooled: Mapping[str, Any]) -> list[str]:
    """Why a row's per-seed comparison with Base does not repeat over the seeds (empty: it does).

    A seed with p < alpha that the pooled test does not confirm, and seeds whose differences (won - lost)
    have opposite signs.
    """
    if len(seeds) < 2:
        return []
    reasons = []
    entries = [(seed, per_seed[str(seed)]) for seed in seeds]
    pooled_text = f"{pooled['won']} won / {pooled['lost']} lost, p = {pooled['p_value']:.3g}"
    if pooled["p_value"] >= MDE_ALPHA:
        for seed, entry in entries:
            if entry["mcnemar_p_vs_base"] < MDE_ALPHA:
                reasons.append(
                    f"p < {MDE_ALPHA:g} on seed {seed} ({entry['won_vs_base']} won / {entry['lost_vs_base']} "
                    f"lost, p = {entry['mcnemar_p_vs_base']:.3g}) but not pooled over {len(seeds)} seeds "
                    f"({pooled_text})"
                )
    differences = {seed: entry["won_vs_base"] - entry["lost_vs_base"] for seed, entry in entries}
    if any(d > 0 for d in differences.values()) and any(d < 0 for d in differences.values()):
        signs = ", ".join(f"{d:+d} on seed {seed}" for seed, d in differences.items())
        reasons.append(f"opposite signs across seeds (won − lost: {signs})")
    return reasons


def aggregate_split(
    entries: Mapping[int, Mapping[str, Any]], base: Mapping[int, Sequence[int]] | None
) -> dict[str, Any]:
    """One row on one split over the seeds in ``entries`` (seed -> the run's split entry with its
    ``outcomes``); ``base``: seed -> Base's outcomes on that split (None for Base itself). A row run on
    fewer episodes than Base (the decomposition rows' first test seeds) pairs with Base's first ones."""
    seeds = sorted(entries)
    per_seed: dict[str, Any] = {}
    strata = []
    for seed in seeds:
        outcomes = [int(bool(o)) for o in entries[seed]["outcomes"]]
        row = {"successes": sum(outcomes), "episodes": len(outcomes)}
        row["rate"] = row["successes"] / row["episodes"] if row["episodes"] else 0.0
        row.update(won_vs_base=None, lost_vs_base=None, mcnemar_p_vs_base=None)
        if base is not None:
            paired = list(base[seed])
            if len(outcomes) > len(paired):
                raise ValueError(
                    f"Seed {seed}: a row has {len(outcomes)} episodes, Base only {len(paired)} to pair them with."
                )
            paired = paired[: len(outcomes)]
            found = mcnemar_exact(outcomes, paired)
            row.update(
                won_vs_base=found["a_only"], lost_vs_base=found["b_only"], mcnemar_p_vs_base=found["p_value"]
            )
            strata.append((outcomes, paired))
        per_seed[str(seed)] = row
    successes = sum(r["successes"] for r in per_seed.values())
    episodes = sum(r["episodes"] for r in per_seed.values())
    rates = [per_seed[str(seed)]["rate"] for seed in seeds]
    mean, sd = mean_sd(rates)
    vs_base = None
    not_repeated: list[str] = []
    if base is not None:
        pooled = pooled_mcnemar(strata)
        pairs = pooled["episodes"]
        base_successes = sum(sum(paired) for _, paired in strata)
        discordance = (pooled["a_only"] + pooled["b_only"]) / pairs if pairs else 0.0
        vs_base = {
            "won": pooled["a_only"],
            "lost": pooled["b_only"],
            "pairs": pairs,
            "p_value": pooled["p_value"],
            "base_rate": base_successes / pairs if pairs else 0.0,
            "difference": (successes - base_successes) / pairs if pairs else 0.0,
            "discordance_rate": discordance,
            "mde": minimum_detectable_effect(pairs, discordance),
        }
        not_repeated = _not_repeated(seeds, per_seed, vs_base)
    pooled_rate = summary_from_counts(successes, episodes)
    return {
        "seeds": seeds,
        "per_seed_rates": rates,
        "per_seed": per_seed,
        "pooled": {k: pooled_rate[k] for k in ("successes", "episodes", "rate", "ci95")},
        "mean": mean,
        "sd": sd,
        "vs_base": vs_base,
        "not_repeated": not_repeated,
    }


def design_differences(runs: Mapping[int, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """The preset fields (``config.preset``, the training seed aside) whose values differ between the
    seeds' runs: field -> seed (as a string) -> that run's value. Empty for one design."""
    presets = {seed: dict(run["config"]["preset"] or {}) for seed, run in runs.items()}
    fields = sorted({k for preset in presets.values() for k in preset} - {"train_seed"})
    return {
        field: {str(seed): presets[seed].get(field) for seed in sorted(presets)}
        for field in fields
        if len({json.dumps(presets[seed].get(field), sort_keys=True) for seed in presets}) > 1
    }


def _check_rows(
    runs: Mapping[int, Mapping[str, Any]], rows: Sequence[str] | None, differences: Mapping[str, Any]
) -> None:
    """Seeds of different designs (``differences``, from ``design_differences``) pool only chosen rows
    (``rows``), each of which every seed ran."""
    if differences and rows is None:
        raise ValueError(
            f"The seeds' runs differ in {sorted(differences)}: pooling every row would mix designs. Choose "
            "the rows to pool that every seed ran alike (--rows, e.g. --rows base ours)."
        )
    for name in rows or ():
        lacking = [s for s, run in runs.items() if not any(name in g for g in _row_groups(run).values())]
        if lacking:
            raise ValueError(
                f"Row {name!r} is not in the runs of seed(s) {sorted(lacking)}: it cannot be pooled."
            )


def _check_runs(runs: Mapping[int, Mapping[str, Any]]) -> None:
    """The seeds' runs must be one design: the same task, preset and test seeds, each its own seed."""
    first_seed = min(runs)
    first = runs[first_seed]
    for seed, run in runs.items():
        for key in ("task", "preset"):
            if run[key] != first[key]:
                raise ValueError(f"Seed {seed} ran {key} {run[key]!r}, seed {first_seed} {first[key]!r}.")
        if run["seeds"]["test"] != first["seeds"]["test"]:
            raise ValueError(
                f"Seed {seed} has other test seeds than seed {first_seed}: its episodes do not pair."
            )
        used = (run["config"]["preset"] or {}).get("train_seed")
        if used is not None and used != seed:
            raise ValueError(f"{SEED_DIR.format(seed)} was trained with --seed={used}.")


def aggregate(
    runs: Mapping[int, BenchResults], command: str | None = None, rows: Sequence[str] | None = None
) -> AggregateResults:
    """The aggregate (``schema.AggregateResults``) of ``runs``: training seed -> that run's results.

    ``rows``: pool only these rows (each on every seed). Seeds whose presets differ (e.g. a later seed run
    without the decomposition rows) pool only chosen rows; the differences are recorded and reported."""
    if not runs:
        raise ValueError("Nothing to aggregate: no seed's results.")
    _check_runs(runs)
    differences = design_differences(runs)
    _check_rows(runs, rows, differences)
    seeds = sorted(runs)
    ordered = [runs[s] for s in seeds]
    groups: dict[str, dict[str, Any]] = {}
    for group in GROUPS:
        pooled_rows: dict[str, Any] = {}
        for name in _ordered_names(group, ordered):
            if rows is not None and name not in rows:
                continue
            present = {
                s: _row_groups(runs[s])[group][name] for s in seeds if name in _row_groups(runs[s])[group]
            }
            first = next(iter(present.values()))
            row: dict[str, Any] = {
                "label": first.get("label", name),
                "oracle": bool(first.get("oracle", False)),
            }
            for split in ("id", "ood"):
                entries = {
                    s: e[split]
                    for s, e in present.items()
                    if (e.get(split) or {}).get("outcomes") is not None
                }
                if not entries:
                    continue
                is_base = group == "methods" and name == BASE
                base = None
                if not is_base:
                    base = {}
                    for s in entries:
                        found = ((runs[s]["methods"].get(BASE) or {}).get(split) or {}).get("outcomes")
                        if found is None:
                            raise ValueError(f"Seed {s} has no Base {split.upper()} outcomes to pair with.")
                        base[s] = found
                row[split] = aggregate_split(entries, base)
            pooled_rows[name] = row
        groups[group] = pooled_rows
    not_repeated = [
        {"group": group, "row": name, "label": row["label"], "split": split, "reason": reason}
        for group in GROUPS
        for name, row in groups[group].items()
        for split in SPLITS
        if split in row
        for reason in row[split]["not_repeated"]
    ]
    results: dict[str, Any] = {
        "kind": AGGREGATE_KIND,
        "aggregate_schema_version": AGGREGATE_SCHEMA_VERSION,
        "task": ordered[0]["task"],
        "preset": ordered[0]["preset"],
        "command": command or ordered[0]["command"],
        "train_seeds": seeds,
        "seed_dirs": {str(s): SEED_DIR.format(s) for s in seeds},
        "seed_seconds": {str(s): float(sum((runs[s].get("stage_seconds") or {}).values())) for s in seeds},
        "test_seeds": list(ordered[0]["seeds"]["test"]),
        "alpha": MDE_ALPHA,
        "power": MDE_POWER,
        "stratified_test": STRATIFIED_TEST,
        **groups,
        "mde": _ours_mde(groups["methods"]),
        "not_repeated": not_repeated,
        "rows": None if rows is None else list(rows),
        "design_differences": differences,
    }
    results["headline"] = headline(results)
    return check_aggregate(results, "the aggregate")


def _ours_mde(methods: Mapping[str, Any]) -> dict[str, Any] | None:
    """The minimum detectable effect of Ours − Base OOD over the pooled pairs (None without both rows)."""
    paired = ((methods.get(OURS) or {}).get("ood") or {}).get("vs_base")
    if not paired:
        return None
    discordant = paired["won"] + paired["lost"]
    mde = paired["mde"]
    return {
        "comparison": "ours - base",
        "split": "ood",
        "pairs": paired["pairs"],
        "discordant": discordant,
        "discordance_rate": paired["discordance_rate"],
        "alpha": MDE_ALPHA,
        "power": MDE_POWER,
        "mde": mde,
        "power_at_mde": None
        if mde is None
        else mcnemar_power(paired["pairs"], mde, paired["discordance_rate"]),
        "convention": ALL_TIES_CONVENTION if discordant == 0 else None,
    }


# ------------------------------------------------------------------------------------------- the report
def _points(delta: float | None, digits: int = 0) -> str:
    return "—" if delta is None else f"{100 * delta:+.{digits}f} points"


def _rate_text(split: Mapping[str, Any]) -> str:
    pooled = split["pooled"]
    low, high = pooled["ci95"]
    return f"{pooled['rate']:.2f} ({pooled['successes']}/{pooled['episodes']}) [{low:.2f}, {high:.2f}]"


def _mean_sd_text(split: Mapping[str, Any]) -> str:
    return f"{split['mean']:.2f}" + ("" if split["sd"] is None else f" ± {split['sd']:.2f}")


def _mde_sentence(results: Mapping[str, Any]) -> str:
    found = results["mde"]
    if not found:
        return "There is no Ours and Base OOD pair of rows, so no minimum detectable effect of Ours − Base."
    design = (
        f"{len(results['train_seeds'])} training seed(s) × {len(results['test_seeds'])} test episodes, "
        f"{found['pairs']} OOD pairs, observed discordance {found['discordance_rate']:.2f}"
    )
    if found["convention"]:
        design += f"; all ties: {found['convention']}"
    if found["mde"] is None:
        return (
            f"**Minimum detectable effect:** none. This design ({design}) cannot reach power "
            f"{found['power']:g} at α = {found['alpha']:g} for any difference."
        )
    return (
        f"**Minimum detectable effect:** this design ({design}) detects an Ours − Base OOD difference of "
        f"{_points(found['mde'], 1)} or more with power {found['power']:g} (exact two-sided McNemar, "
        f"α = {found['alpha']:g}); a smaller difference reads as not detected, not as absent."
    )


def _best_oracle(results: Mapping[str, Any], split: str = "ood") -> tuple[str, Mapping[str, Any]] | None:
    rated = [(n, r) for n, r in results["oracle"].items() if r["oracle"] and split in r]
    return max(rated, key=lambda item: item[1][split]["pooled"]["rate"]) if rated else None


def headline(results: Mapping[str, Any]) -> str:
    """The report's first paragraph: the pooled Ours vs Base OOD, the minimum detectable effect, the
    best oracle row, and whether the per-seed results repeat."""
    seeds = len(results["train_seeds"])
    methods = results["methods"]
    base, ours = (methods.get(k, {}).get("ood") for k in (BASE, OURS))
    parts = []
    if base and ours and ours["vs_base"]:
        paired = ours["vs_base"]
        verdict = "significant" if paired["p_value"] < results["alpha"] else "not significant"
        parts.append(
            f"**Pooled over {seeds} training seed(s), OOD:** Ours {_rate_text(ours)} against Base "
            f"{_rate_text(base)}, {_points(paired['difference'])} on the same {paired['pairs']} episodes, "
            f"{paired['won']} won / {paired['lost']} lost, stratified exact McNemar p = {paired['p_value']:.3g} "
            f"({verdict} at {results['alpha']:g})."
        )
    else:
        parts.append(f"**Pooled over {seeds} training seed(s):** no Ours and Base OOD rows to compare.")
    parts.append(_mde_sentence(results))
    if found := _best_oracle(results):
        name, row = found
        paired = row["ood"]["vs_base"]
        parts.append(
            f"The best oracle row OOD ({row['label']}) pools to {_rate_text(row['ood'])}, "
            f"{_points(paired['difference'])} against Base on its {paired['pairs']} episodes "
            f"(p = {paired['p_value']:.3g})."
        )
    ours_reasons = [
        f"{n['split'].upper()}: {n['reason']}"
        for n in results["not_repeated"]
        if n["row"] == OURS and n["group"] == "methods"
    ]
    if ours_reasons:
        parts.append(f"Ours vs Base does not repeat across the seeds ({'; '.join(ours_reasons)}).")
    count = len(results["not_repeated"])
    if seeds < 2:
        parts.append("With one training seed there is nothing to repeat.")
    elif count:
        parts.append(f"{count} per-seed result(s) do not repeat (listed under *Not repeated*).")
    else:
        parts.append(
            "Every per-seed comparison with Base repeats across the seeds (no seed-only p < 0.05, no opposite signs)."
        )
    return " ".join(parts)


TABLE_HEADERS = [
    "Row",
    "Split",
    "Per-seed rates",
    "Pooled [95% CI]",
    "Mean ± sd",
    "vs Base pooled (won / lost, p)",
    "MDE",
]


def _table_rows(rows: Mapping[str, Any]) -> list[list[str]]:
    table = []
    for row in rows.values():
        for split in SPLITS:
            if split not in row:
                continue
            entry = row[split]
            rates = " / ".join(f"{r:.2f}" for r in entry["per_seed_rates"])
            paired = entry["vs_base"]
            versus = (
                "—"
                if paired is None
                else f"{_points(paired['difference'])}: {paired['won']} / {paired['lost']}, p = {paired['p_value']:.3g}"
            )
            mde = "—" if paired is None else "none" if paired["mde"] is None else _points(paired["mde"], 1)
            table.append(
                [row["label"], split.upper(), rates, _rate_text(entry), _mean_sd_text(entry), versus, mde]
            )
    return table


def _design_section(results: Mapping[str, Any]) -> list[str]:
    """Where the seeds' runs differ in design, which rows were pooled and which preset fields differ."""
    differences = results.get("design_differences") or {}  # absent from aggregates written before it
    if not differences and results.get("rows") is None:
        return []
    lines = ["## Design", ""]
    if results.get("rows") is not None:
        lines.append(
            f"- Pooled rows (`--rows`): {', '.join(f'`{r}`' for r in results['rows'])}; the others are left out."
        )
    lines += [
        f"- `{field}` differs: " + ", ".join(f"seed {seed}: `{json.dumps(v)}`" for seed, v in values.items())
        for field, values in differences.items()
    ]
    return [*lines, ""]


def format_report(results: AggregateResults) -> str:
    """``report.md`` of an aggregate."""
    seeds = results["train_seeds"]
    lines = [
        f"# FBWM benchmark over training seeds: {results['task']} ({results['preset']} preset)",
        "",
        results["headline"],
        "",
        *_design_section(results),
        "## Not repeated",
        "",
    ]
    if results["not_repeated"]:
        lines += [
            f"- {n['label']} ({n['group']}, {n['split'].upper()}): {n['reason']}"
            for n in results["not_repeated"]
        ]
    else:
        lines.append(
            "Nothing: no per-seed result that the pooled one contradicts."
            if len(seeds) > 1
            else "One seed only."
        )
    lines += [
        "",
        *command_section(str(results["command"])),
        "## Seeds",
        "",
        f"- Training seeds (`lerobot-train --seed`): `{seeds}`, each a complete run in its directory:",
        *[
            f"  - [{results['seed_dirs'][str(s)]}]({results['seed_dirs'][str(s)]}/report.md), "
            f"{results['seed_seconds'][str(s)] / 60:.1f} min of stages"
            for s in seeds
        ],
        f"- Wall time of the stages, all seeds: {sum(results['seed_seconds'].values()) / 60:.1f} min.",
        f"- Test seeds (the same in every run, so the episodes pair across rows within a seed), "
        f"{len(results['test_seeds'])}: `{results['test_seeds'][0]}`…`{results['test_seeds'][-1]}`"
        if results["test_seeds"]
        else "- No test seeds.",
        "",
        "## How the seeds are pooled",
        "",
        "- *Per-seed rates*: each seed's successes / episodes, in the order of the training seeds.",
        "- *Pooled*: the successes over every seed's episodes together, with the 95 % Wilson interval.",
        "- *Mean ± sd*: of the per-seed rates (sample sd, n − 1).",
        f"- *vs Base pooled*: won / lost against Base on the same episodes, summed over the seeds; the test is "
        f"{results['stratified_test']}",
        f"- *MDE*: the smallest difference (row − Base) that this row's pairs detect with power "
        f"{results['power']:g} at α = {results['alpha']:g} (exact two-sided McNemar, exact power: D ~ Bin(n, "
        "max(d, Δ)) discordant pairs of n at the observed discordance rate d, wins | D ~ Bin(D, (1 + Δ / "
        f"max(d, Δ)) / 2), a 0.1-point grid); all ties: {ALL_TIES_CONVENTION}; none: no difference "
        "reaches that power (fewer than 6 pairs can never give p <= 0.05).",
        "",
    ]
    for group in GROUPS:
        rows = results[group]
        if not rows:
            continue
        lines += [f"## {GROUP_TITLES[group]}", "", markdown_table(TABLE_HEADERS, _table_rows(rows)), ""]
    return "\n".join(lines)


def load_seed_results(output_dir: Path, seeds: Sequence[int] | None = None) -> dict[int, BenchResults]:
    """Each seed's ``seed_<k>/results.json`` (all the finished ones when ``seeds`` is None)."""
    chosen = find_seeds(output_dir) if seeds is None else list(seeds)
    if not chosen:
        raise FileNotFoundError(f"No {SEED_DIR.format('<k>')}/{RESULTS_FILE} under {output_dir}.")
    return {seed: load_results(seed_dir(output_dir, seed) / RESULTS_FILE) for seed in chosen}


def write_aggregate(
    output_dir: Path,
    seeds: Sequence[int] | None = None,
    command: str | None = None,
    rows: Sequence[str] | None = None,
) -> AggregateResults:
    """Aggregate the seeds under ``output_dir`` into its ``results.json`` and ``report.md``."""
    output_dir = Path(output_dir)
    results = aggregate(load_seed_results(output_dir, seeds), command, rows)
    (output_dir / RESULTS_FILE).write_text(json.dumps(results, indent=2) + "\n")
    (output_dir / REPORT_FILE).write_text(format_report(results) + "\n")
    return results


def load_aggregate(path: Path | str) -> AggregateResults:
    return check_aggregate(json.loads(Path(path).read_text()), str(path))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Re-aggregate the seed_<k>/ runs of a --train_seeds bench.")
    parser.add_argument(
        "output_dir", type=Path, help="the bench's --output_dir, holding seed_<k>/results.json"
    )
    parser.add_argument(
        "--seeds", type=int, nargs="+", help="the training seeds (default: every finished one)"
    )
    parser.add_argument(
        "--rows",
        nargs="+",
        help="pool only these rows (e.g. base std_guidance feedback_wm ours); needed where the seeds' "
        "presets differ",
    )
    args = parser.parse_args(argv)
    results = write_aggregate(args.output_dir, args.seeds, rows=args.rows)
    print(results["headline"])
    print(f"wrote {args.output_dir / RESULTS_FILE} and {args.output_dir / REPORT_FILE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
