"""The README stays short, its results table is the committed reports' (examples/results_table.py), and its
figure and links (and those of the docs it links) resolve."""

from __future__ import annotations

import importlib.util
import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
# The docs the README hands its detail to: each has links, and they must resolve too.
HANDOFF_DOCS = [
    README,
    ROOT / "docs" / "configuration.md",
    ROOT / "docs" / "training.md",
    ROOT / "docs" / "results" / "README.md",
    ROOT / "examples" / "README.md",
]
# With the results index and its one page per study, whose links must resolve as well.
LINKED_DOCS = [*HANDOFF_DOCS, *sorted(set((ROOT / "docs" / "results").glob("*.md")) - set(HANDOFF_DOCS))]
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def _results_table_module():
    spec = importlib.util.spec_from_file_location("results_table", ROOT / "examples" / "results_table.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def github_anchor(heading: str) -> str:
    """GitHub's heading id: lower case, punctuation dropped (hyphens and underscores kept), spaces to -."""
    text = re.sub(r"[`*]", "", heading.strip().lower())
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors(markdown: Path) -> set[str]:
    text = re.sub(r"```.*?```", "", markdown.read_text(), flags=re.S)
    return {github_anchor(m.group(1)) for m in re.finditer(r"^#{1,6} (.+)$", text, re.M)}


def test_the_readme_is_at_most_150_lines_with_its_sections_in_order():
    text = README.read_text()
    assert len(text.splitlines()) <= 150
    sections = re.findall(r"^## (.+)$", text, re.M)
    assert sections == [
        "Results",
        "Install",
        "Quick start in simulation",
        "Your own LeRobot dataset",
        "Methods as config switches",
        "Repository map",
        "Tests",
        "Licence",
    ]
    assert "arxiv.org/abs/" in text and "@article{" in text and "**Status.**" in text


def test_the_readme_table_is_the_generated_one():
    module = _results_table_module()
    table = module.results_table()
    assert module.readme_table(README.read_text()) == table
    rows = table.splitlines()[2:]
    assert len(rows) == len(list((ROOT / "docs" / "results").glob("*/results.json")))
    # The regime report's row, recomputed from its outcomes: Base 56 / 32, Ours 63 / 34, p = 0.77; 12 of
    # its 100 OOD pairs discordant, so a gain under +10 points (9.8) is not detected with power 0.8.
    assert (
        "| fetch_pick_place | regime, 40 varied demos, state, wide scene, 100 episodes | 0.56 / 0.32 | "
        "Ours: 0.63 / 0.34 (p = 0.77; MDE +10) | +4 points (rank 16 samples) | — |" in rows
    )


def test_a_training_seed_aggregate_gets_one_row_of_pooled_numbers(tmp_path):
    from lerobot_fbwm.bench import aggregate
    from lerobot_fbwm.bench.stats import mcnemar_exact, minimum_detectable_effect, wilson_interval

    module = _results_table_module()
    single = ROOT / "docs" / "results" / "regime_r1lite_pick_place_value" / "results.json"
    first = json.loads(single.read_text())
    second = json.loads(single.read_text())
    second["config"]["preset"]["train_seed"] = 1
    second["methods"]["ours"]["ood"]["outcomes"] = [1] * len(first["methods"]["ours"]["ood"]["outcomes"])
    seeds = tmp_path / "results" / "seeds"
    for seed, run in ((0, first), (1, second)):
        (seeds / f"seed_{seed}").mkdir(parents=True)
        (seeds / f"seed_{seed}" / "results.json").write_text(json.dumps(run))
    assert aggregate.main([str(seeds)]) == 0
    (tmp_path / "results" / "single").mkdir()
    (tmp_path / "results" / "single" / "results.json").write_text(single.read_text())

    rows = [line.split(" | ") for line in module.results_table(tmp_path / "results").splitlines()[2:]]
    assert len(rows) == 2
    pooled = next(row for row in rows if "training seeds" in row[1])
    alone = next(row for row in rows if "training seeds" not in row[1])
    assert pooled[1].endswith("2 training seeds × 100 episodes") and alone[1].endswith(", 100 episodes")
    # Base is the same run twice: the same rates, the pooled ones with the Wilson interval of 106/200, 100/200.
    assert alone[2] == "0.53 / 0.50"
    assert pooled[2] == "0.53 [0.46, 0.60] / 0.50 [0.43, 0.57]"
    # Ours: the second seed succeeds everywhere OOD, so it is the best guided row, with the pooled pairs' p
    # and their minimum detectable effect.
    ours, base = first["methods"]["ours"], first["methods"]["base"]
    successes = sum(ours["ood"]["outcomes"]) + 100
    low, high = wilson_interval(successes, 200)
    found = mcnemar_exact(ours["ood"]["outcomes"] + [1] * 100, base["ood"]["outcomes"] * 2)
    mde = minimum_detectable_effect(200, (found["a_only"] + found["b_only"]) / 200)
    assert pooled[3] == (
        f"Ours: {ours['id']['rate']:.2f} / {successes / 200:.2f} [{low:.2f}, {high:.2f}] "
        f"(p = {found['p_value']:.2g}; MDE {100 * mde:+.0f})"
    )
    # The headrooms are differences on the same pairs: equal to the single run's, with the pooled p; the
    # decomposition rows ran on the first 50 of the 100 test starts per seed, and the cells say so.
    assert alone[4].endswith(", 50 of 100 starts)")
    assert pooled[4] == alone[4].replace("50 of 100 starts", "100 of 200 starts")
    assert pooled[5].startswith(alone[5].split(" (")[0]) and pooled[5].endswith(", 100 of 200 starts) |")


def test_a_stale_table_is_reported(tmp_path, monkeypatch, capsys):
    module = _results_table_module()
    stale = tmp_path / "README.md"
    stale.write_text(f"x\n{module.BEGIN}\n| old |\n{module.END}\n")
    monkeypatch.setattr(module, "README", stale)
    monkeypatch.setattr("sys.argv", ["results_table.py", "--check"])
    assert module.main() == 1 and "differs" in capsys.readouterr().out
    monkeypatch.setattr("sys.argv", ["results_table.py", "--write"])
    assert module.main() == 0
    assert module.readme_table(stale.read_text()) == module.results_table()


@pytest.mark.parametrize("doc", LINKED_DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_figures_and_relative_links_resolve(doc: Path):
    text = re.sub(r"```.*?```", "", doc.read_text(), flags=re.S)
    links = [m.group(1) for m in LINK.finditer(text)]
    assert links or doc not in HANDOFF_DOCS, f"{doc} has no links"
    for link in links:
        if re.match(r"[a-z]+://", link) or link.startswith("mailto:"):
            continue
        path, _, anchor = link.partition("#")
        target = (doc.parent / path).resolve() if path else doc
        assert target.exists(), f"{doc.name}: {link} does not exist"
        if anchor and target.suffix == ".md":
            assert anchor in anchors(target), f"{doc.name}: {link}: no heading #{anchor}"


def test_the_readme_keeps_its_two_self_contained_commands():
    text = README.read_text()
    assert (
        "bash .ci/setup && MUJOCO_GL=egl .venv/bin/lerobot-fbwm-bench --preset=quick "
        "--task=r1lite_pick_place --output_dir=outputs/bench_quick" in text
    )
    full = 'bash .ci/setup && MUJOCO_GL=egl HF_HUB_OFFLINE=1 .venv/bin/python -m pytest -q -m ""'
    assert full in text and full in (ROOT / ".ci" / "run").read_text()


def _literal(text: str):
    """A documented default (`null`, `true`, `0.5`, `off`) as the Python value the config holds."""
    return {"null": None, "true": True, "false": False}.get(text, text)


def test_the_documented_defaults_are_the_configs():
    """docs/configuration.md's defaults, read from its tables, equal FeedbackGuidedDiffusionConfig's."""
    import dataclasses

    from lerobot_fbwm.policy.configuration_fbwm import FeedbackGuidedDiffusionConfig

    defaults = {
        f.name: f.default
        for f in dataclasses.fields(FeedbackGuidedDiffusionConfig)
        if f.default is not dataclasses.MISSING
    }
    checked = 0
    for line in (ROOT / "docs" / "configuration.md").read_text().splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if len(cells) < 3 or not cells[0].startswith("`"):
            continue
        names = re.findall(r"`([a-z_]+)`", cells[0])
        values = re.findall(r"`([^`]+)`", cells[1])
        literal_cell = re.fullmatch(r"`[^`]+`(, `[^`]+`)*", cells[1])
        if not literal_cell or len(values) != len(names) or not all(n in defaults for n in names):
            continue  # a default described in words (e.g. "filled by `lerobot-train`")
        for name, value in zip(names, values, strict=True):
            expected = defaults[name]
            documented = _literal(value)
            if isinstance(expected, bool) or expected is None:
                assert documented is expected, (name, value)
            elif isinstance(expected, int | float):
                assert float(documented) == expected, (name, value)
            else:
                assert documented == expected, (name, value)
            checked += 1
    assert checked >= 35
