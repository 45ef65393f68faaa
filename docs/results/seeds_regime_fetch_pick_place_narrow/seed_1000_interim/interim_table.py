"""The interim table of a bench run that has not finished: every finished eval_<method>_<split> stage record,
paired with Base on the same test starts (exact McNemar, the bench's own statistics). Provenance for the
numbers quoted while the run goes on; the run's own report replaces it when it finishes.

    python docs/results/seeds_regime_fetch_pick_place_narrow/seed_1000_interim/interim_table.py <stages dir>
"""

import json
import sys
from pathlib import Path

from lerobot_fbwm.bench.methods import METHOD_LABELS
from lerobot_fbwm.bench.stats import mcnemar_exact, minimum_detectable_effect, success_summary

stages = Path(sys.argv[1] if len(sys.argv) > 1 else Path(__file__).parent / "stages")


def outcomes(method: str, split: str) -> list[int] | None:
    path = stages / f"eval_{method}_{split}.json"
    return json.loads(path.read_text())["result"]["summary"]["outcomes"] if path.exists() else None


def cells(method: str, split: str) -> tuple[str, str]:
    """(the rate with its Wilson interval, the paired comparison with Base) of one finished stage."""
    found, base = outcomes(method, split), outcomes("base", split)
    if found is None:
        return "(running)", "—"
    summary = success_summary(found)
    low, high = summary["ci95"]
    rate = f"{summary['rate']:.2f} [{low:.2f}, {high:.2f}]"
    if method == "base":
        return rate, "—"
    test = mcnemar_exact(found, base)
    discordant = test["a_only"] + test["b_only"]
    mde = minimum_detectable_effect(len(found), discordant / len(found))
    paired = f"{test['a_only']} / {test['b_only']}, p = {test['p_value']:.2g}"
    return rate, paired + (f", MDE +{100 * mde:.0f}" if mde is not None and split == "ood" else "")


print("| method | ID | OOD | OOD vs Base: won / lost, McNemar p, MDE | ID vs Base: won / lost, p |")
print("|---|---|---|---|---|")
for method, label in METHOD_LABELS.items():
    (id_rate, id_paired), (ood_rate, ood_paired) = cells(method, "id"), cells(method, "ood")
    print(f"| {label} | {id_rate} | {ood_rate} | {ood_paired} | {id_paired} |")

# The decomposition rows (bench/studies/oracle.py) on the first test starts, with latent and with context
# retrieval, paired with Base's outcomes on the same starts.
from lerobot_fbwm.bench.studies.rows import ORACLE_ROWS  # noqa: E402

print()
print("| decomposition row | retrieval | ID (vs Base) | OOD | OOD vs Base: won / lost, p |")
print("|---|---|---|---|---|")
for name, row in ORACLE_ROWS.items():
    for retrieval, prefix in (("latent", "oracle"), ("context", "oracle_context")):
        cells_of = {}
        for split in ("id", "ood"):
            path = stages / f"{prefix}_{split}.json"
            if not path.exists():
                cells_of[split] = None
                continue
            found = [int(x) for x in json.loads(path.read_text())["result"]["rows"][name]["successes"]]
            base = outcomes("base", split)[: len(found)]
            cells_of[split] = (found, base, mcnemar_exact(found, base))
        if cells_of["ood"] is None:
            continue
        found, base, test = cells_of["ood"]
        id_found, id_base, _ = cells_of["id"]
        print(
            f"| {row.label} | {retrieval} | {sum(id_found) / len(id_found):.2f} ({sum(id_base) / len(id_base):.2f}) "
            f"| {sum(found) / len(found):.2f} (Base {sum(base) / len(base):.2f}, {len(found)} starts) "
            f"| {test['a_only']} / {test['b_only']}, p = {test['p_value']:.2g} |"
        )
