"""The README's results table, generated from the committed reports (docs/results/*/results.json).

    python examples/results_table.py            # print the table (markdown)
    python examples/results_table.py --write    # put it into README.md between its markers
    python examples/results_table.py --check    # exit 1 if README.md's table is not this output

One row per committed report: Base's success in distribution / out of distribution, the guided row with
the best OOD success (every guided method, every deployable sample-and-rank row and every guided row of
the learned success value, with its exact McNemar p against Base on the same starts), the headroom a
perfect world model would add OOD (the best simulator-oracle row with the paper's energy minus Base on
the oracle's starts; bench/targets.py, ``oracle_headroom``), and the headroom of ranking the policy's own
samples by their Monte-Carlo outcome (``rank_mc_oracle``, where the report has it). Beside each best
guided row's p, its minimum detectable effect (MDE): the smallest OOD gain over Base that its pairs detect
with power 0.8 at α = 0.05 at their observed discordance (``stats.minimum_detectable_effect``), so a "no
gain" reads against the smallest gain the design could have seen.

A folder whose ``results.json`` is a training-seed aggregate (``--train_seeds``, bench/aggregate.py) gives
one row of pooled numbers: every rate over all seeds' episodes, each p the exact McNemar test on the pairs
pooled over the seeds, each headroom a row's pooled rate minus Base's on the same pairs; Base's rates and
the best guided row's OOD rate carry their 95 % Wilson intervals.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from lerobot_fbwm.bench.methods import METHODS
from lerobot_fbwm.bench.schema import check_aggregate, is_aggregate, load_results
from lerobot_fbwm.bench.stats import mcnemar_exact, minimum_detectable_effect
from lerobot_fbwm.bench.tables import scene_phrase
from lerobot_fbwm.bench.targets import OUTCOME_ORACLE_PREFIX, base_rate_on_same_starts, oracle_headroom

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"
README = ROOT / "README.md"
BEGIN = "<!-- results-table: python examples/results_table.py --write -->"
END = "<!-- /results-table -->"
HEADERS = [
    "task",
    "regime",
    "Base ID / OOD",
    "best guided row: ID / OOD (p; MDE)",
    "perfect-model headroom (OOD)",
    "outcome-ranking headroom (OOD)",
]
# Guided rows of the learned success value (bench/studies/value_rows.py); its rollout baselines are not guidance.
VALUE_GUIDED = {
    "rank_value": "rank {n} samples by V",
    "rank_value_wide": "rank 1 + {m} copies by V",
    "ours_value": "Ours + V",
}


def regime(results: Mapping[str, Any], seeds: int | None = None) -> str:
    """The preset, its demos, what the run added to the world model, and the test episodes per split
    (times the training seeds of an aggregate)."""
    preset = results["config"]["preset"]
    parts = [results["preset"]]
    if results["regime"]:
        setting = results["regime"]
        parts.append(f"{setting['num_demos']} {setting['demo_style']} demos, {setting['observations']}")
        parts.append(scene_phrase(setting, always_sigma=False))
    else:
        parts.append(f"{preset['num_demos']} demos")
    if preset.get("wm_data_episodes"):
        parts.append(f"+{preset['wm_data_episodes']} perturbed episodes for the WM")
    if any(flag.startswith("--policy.wm_adversarial") for flag in preset.get("policy_flags", [])):
        parts.append("adversarial WM")
    variants = results["wm_variants"] or {}
    if variants.get("online"):
        parts.append(f"{len(variants['online']['rounds'])} online-WM rounds")
    if variants.get("ensemble"):
        parts.append(f"{variants['ensemble']['members']}-WM ensemble")
    episodes = results["methods"]["base"]["ood"]["episodes"]
    parts.append(f"{episodes} episodes" if seeds is None else f"{seeds} training seeds × {episodes} episodes")
    return ", ".join(parts)


# Short names of the sample-and-rank rows (bench/studies/oracle.py) for N candidates; a row not listed keeps its
# report label.
RANK_ROWS = {
    "rank_wm": "rank {n} samples",
    "rank_wm_wide": "rank 1 sample + {m} noisy copies",
    "rank_oracle": "rank {n} samples",
    "rank_oracle_wide": "rank 1 sample + {m} noisy copies",
}
WM_VARIANTS = {"online": "online WM", "ensemble": "WM ensemble"}


def rank_label(key: str, row: Mapping[str, Any], candidates: int) -> str:
    name, _, variant = key.partition("@")
    if name not in RANK_ROWS:
        return row["label"]
    label = RANK_ROWS[name].format(n=candidates, m=candidates - 1)
    return label + (f", {WM_VARIANTS.get(variant, variant)}" if variant else "")


def method_label(key: str, row: Mapping[str, Any]) -> str:
    return "Ours" if key == "ours" else row["label"].removeprefix("+ ")


def guided_rows(
    methods: Mapping[str, Any], oracle: Mapping[str, Any], value: Mapping[str, Any], candidates: int
) -> list[tuple[str, str, Mapping[str, Any]]]:
    """(group, label, row) of every guided row: the guided methods, the deployable sample-and-rank rows
    (ranked by the learned energy) and the guided rows of the learned value."""
    found = [
        ("methods", method_label(k, r), r) for k, r in methods.items() if k in METHODS and METHODS[k].guided
    ]
    found += [("oracle", rank_label(k, r, candidates), r) for k, r in oracle.items() if not r["oracle"]]
    for key, row in value.items():
        name, _, variant = key.partition("@")
        if name in VALUE_GUIDED and not row.get("oracle", False):
            label = VALUE_GUIDED[name].format(n=candidates, m=candidates - 1) + f" ({variant} starts)"
            found.append(("value", label, row))
    return found


def mde_text(mde: float | None) -> str:
    """A minimum detectable effect in points; "none" where no gain reaches the power on those pairs."""
    return "MDE none" if mde is None else f"MDE {100 * mde:+.0f}"


def best_guided(results: Mapping[str, Any]) -> dict[str, Any]:
    """The guided row with the highest OOD success (ties: higher ID, then table order), with its p and the
    minimum detectable effect of its OOD pairs with Base."""
    base = results["methods"]["base"]
    candidates = results["oracle_config"]["candidates"] if results["oracle_config"] else 0
    rows = []
    value_rows = (results.get("value") or {}).get("rows") or {}
    for group, label, row in guided_rows(results["methods"], results["oracle"] or {}, value_rows, candidates):
        if group == "methods":
            found = mcnemar_exact(row["ood"]["outcomes"], base["ood"]["outcomes"])
            p, discordant = found["p_value"], found["a_only"] + found["b_only"]
        else:
            p = row["ood"]["mcnemar_p_vs_base"]
            discordant = row["ood"]["won_vs_base"] + row["ood"]["lost_vs_base"]
        pairs = row["ood"]["episodes"]
        mde = minimum_detectable_effect(pairs, discordant / pairs)
        rows.append({"label": label, "id": row["id"]["rate"], "ood": row["ood"]["rate"], "p": p, "mde": mde})
    return max(rows, key=lambda r: (r["ood"], r["id"]))  # max keeps the first of equal rows


def starts_note(episodes: int, total: int) -> str:
    """How many of the test starts a decomposition row ran on, where it ran on fewer than the methods."""
    return f", {episodes} of {total} starts" if episodes < total else ""


def outcome_headroom(results: Mapping[str, Any]) -> str:
    """``rank_mc_oracle`` minus Base on the same OOD starts, or a dash."""
    own = ((results["oracle"] or {}).get("rank_mc_oracle") or {}).get("ood")
    if own is None:
        return "—"
    gain = own["rate"] - base_rate_on_same_starts(own)
    note = starts_note(own["episodes"], results["methods"]["base"]["ood"]["episodes"])
    return f"{100 * gain:+.0f} points (p = {own['mcnemar_p_vs_base']:.2g}{note})"


def table_row(results: Mapping[str, Any]) -> list[str]:
    base = results["methods"]["base"]
    best = best_guided(results)
    headroom = oracle_headroom(results, "ood")
    room = "—"
    if headroom is not None and "oracle" in headroom:
        best_oracle = headroom["oracle"]
        label = rank_label(best_oracle["row"], best_oracle, results["oracle_config"]["candidates"])
        note = starts_note(best_oracle["episodes"], base["ood"]["episodes"])
        room = f"{100 * headroom['headroom']:+.0f} points ({label}{note})"
    return [
        results["task"],
        regime(results),
        f"{base['id']['rate']:.2f} / {base['ood']['rate']:.2f}",
        f"{best['label']}: {best['id']:.2f} / {best['ood']:.2f} (p = {best['p']:.2g}; {mde_text(best['mde'])})",
        room,
        outcome_headroom(results),
    ]


def _pooled(split: Mapping[str, Any]) -> float:
    return split["pooled"]["rate"]


def _pooled_text(split: Mapping[str, Any]) -> str:
    """A pooled rate with its 95 % Wilson interval."""
    low, high = split["pooled"]["ci95"]
    return f"{_pooled(split):.2f} [{low:.2f}, {high:.2f}]"


def aggregate_row(results: Mapping[str, Any], first_seed: Mapping[str, Any]) -> list[str]:
    """``table_row`` for a training-seed aggregate; ``first_seed``: its first seed's results (the config)."""
    candidates = first_seed["oracle_config"]["candidates"] if first_seed["oracle_config"] else 0
    guided = [
        (label, row)
        for _, label, row in guided_rows(results["methods"], results["oracle"], results["value"], candidates)
        if "ood" in row and "id" in row
    ]
    label, best = max(guided, key=lambda item: (_pooled(item[1]["ood"]), _pooled(item[1]["id"])))
    energy_oracles = [
        (name, row)
        for name, row in results["oracle"].items()
        if row["oracle"] and not name.startswith(OUTCOME_ORACLE_PREFIX) and "ood" in row
    ]
    base = results["methods"]["base"]
    total = base["ood"]["pooled"]["episodes"]
    room = "—"
    if energy_oracles:
        name, row = max(energy_oracles, key=lambda item: item[1]["ood"]["vs_base"]["difference"])
        versus = row["ood"]["vs_base"]
        room = (
            f"{100 * versus['difference']:+.0f} points ({rank_label(name, row, candidates)}"
            f"{starts_note(versus['pairs'], total)})"
        )
    outcome = "—"
    if "ood" in (mc := results["oracle"].get("rank_mc_oracle") or {}):
        versus = mc["ood"]["vs_base"]
        outcome = (
            f"{100 * versus['difference']:+.0f} points (p = {versus['p_value']:.2g}"
            f"{starts_note(versus['pairs'], total)})"
        )
    return [
        first_seed["task"],
        regime(first_seed, seeds=len(results["train_seeds"])),
        f"{_pooled_text(base['id'])} / {_pooled_text(base['ood'])}",
        f"{label}: {_pooled(best['id']):.2f} / {_pooled_text(best['ood'])} "
        f"(p = {best['ood']['vs_base']['p_value']:.2g}; {mde_text(best['ood']['vs_base']['mde'])})",
        room,
        outcome,
    ]


def report_row(path: Path) -> tuple[str, list[str]]:
    """A committed report's task and table row: a single run, or a training-seed aggregate."""
    raw = json.loads(path.read_text())
    if not is_aggregate(raw):
        results = load_results(path)
        return results["task"], table_row(results)
    results = check_aggregate(raw, str(path))
    first = path.parent / results["seed_dirs"][str(results["train_seeds"][0])] / "results.json"
    return results["task"], aggregate_row(results, load_results(first))


def results_table(results_dir: Path = RESULTS) -> str:
    found = [report_row(path) for path in sorted(results_dir.glob("*/results.json"))]
    # Grouped by task; within a task, the report folders' order (full, quick..., regime).
    rows = [row for _, row in sorted(found, key=lambda item: item[0])]
    lines = ["| " + " | ".join(HEADERS) + " |", "|" + "---|" * len(HEADERS)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def readme_table(text: str) -> str:
    """The table between the README's markers."""
    if BEGIN not in text or END not in text:
        raise ValueError(f"README.md lacks the results-table markers {BEGIN!r} ... {END!r}.")
    return text.split(BEGIN, 1)[1].split(END, 1)[0].strip("\n")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--write", action="store_true", help="replace the table in README.md")
    mode.add_argument("--check", action="store_true", help="exit 1 if README.md's table differs")
    args = parser.parse_args()
    table = results_table()
    if args.write:
        text = README.read_text()
        before, after = text.split(BEGIN, 1)[0], text.split(END, 1)[1]
        README.write_text(f"{before}{BEGIN}\n{table}\n{END}{after}")
    elif args.check:
        if readme_table(README.read_text()) != table:
            print("README.md's results table differs: run python examples/results_table.py --write")
            return 1
    else:
        print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
