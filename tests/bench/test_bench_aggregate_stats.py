"""The statistics of the training-seed aggregate (``bench/stats.py``) against hand-worked examples, and the
aggregate (``bench/aggregate.py``) of synthetic and committed runs: no training."""

from __future__ import annotations

import copy
import json
import math
import random
from pathlib import Path

import pytest

from lerobot_fbwm.bench import aggregate, schema, stats

ROOT = Path(__file__).resolve().parents[2]
# A committed run with method, decomposition, Monte-Carlo and value rows.
COMMITTED = ROOT / "docs" / "results" / "regime_fetch_pick_place_value" / "results.json"


def _binomial_tail(n: int, p: float, at_least: int) -> float:
    return sum(math.comb(n, k) * p**k * (1 - p) ** (n - k) for k in range(at_least, n + 1))


# ---------------------------------------------------------------------------------------- exact tests
def test_one_sided_counts_give_the_hand_worked_p_values():
    # 5 won / 0 lost: 2 * 0.5^5 = 0.0625 (not significant); 6 / 0: 2 * 0.5^6 = 0.03125.
    assert stats.mcnemar_p(5, 0) == 0.0625
    assert stats.mcnemar_p(6, 0) == 0.03125
    assert stats.mcnemar_p(0, 6) == 0.03125
    assert stats.mcnemar_p(0, 0) == 1.0
    # 15 won / 5 lost: the 100 episodes with 20 discordant pairs (p = 0.041 < 0.05).
    assert stats.mcnemar_p(15, 5) == pytest.approx(2 * sum(math.comb(20, k) for k in range(6)) / 2**20)
    assert stats.mcnemar_p(15, 5) < 0.05 < stats.mcnemar_p(14, 6)
    # Pooled over two seeds: 3 / 0 and 2 / 0 is 5 / 0, 3 / 0 twice is 6 / 0.
    seed_a = ([1, 1, 1, 0], [0, 0, 0, 0])
    seed_b = ([1, 1, 0, 1], [0, 0, 0, 1])
    pooled = stats.pooled_mcnemar([seed_a, seed_b])
    assert (pooled["a_only"], pooled["b_only"], pooled["episodes"], pooled["strata"]) == (5, 0, 8, 2)
    assert pooled["p_value"] == 0.0625
    assert stats.pooled_mcnemar([seed_a, seed_a])["p_value"] == 0.03125


def test_pooled_mcnemar_equals_mcnemar_on_the_concatenated_pairs():
    rng = random.Random(0)
    strata = []
    for size in (20, 35, 50):
        a = [int(rng.random() < 0.5) for _ in range(size)]
        b = [int(rng.random() < 0.4) for _ in range(size)]
        strata.append((a, b))
    pooled = stats.pooled_mcnemar(strata)
    concatenated = stats.mcnemar_exact(sum((a for a, _ in strata), []), sum((b for _, b in strata), []))
    assert {k: pooled[k] for k in concatenated} == concatenated
    with pytest.raises(ValueError, match="differ in length"):
        stats.pooled_mcnemar([([1, 0], [1])])


def test_mean_sd_is_the_sample_spread():
    mean, sd = stats.mean_sd([0.3, 0.5, 0.4])
    assert mean == pytest.approx(0.4) and sd == pytest.approx(0.1)
    assert stats.mean_sd([0.7]) == (0.7, None)
    assert stats.mean_sd([0.2, 0.2]) == (0.2, 0.0)
    with pytest.raises(ValueError):
        stats.mean_sd([])


# --------------------------------------------------------------------------- power and detectable effect
def test_power_matches_the_trinomial_enumeration():
    """Exact power by enumerating every (won, lost, tied) outcome of n pairs."""

    def enumerated(n: int, delta: float, d: float) -> float:
        q = max(d, delta)
        win, loss, tie = (q + delta) / 2, (q - delta) / 2, 1 - q
        total = 0.0
        for won in range(n + 1):
            for lost in range(n + 1 - won):
                tied = n - won - lost
                ways = math.factorial(n) // (
                    math.factorial(won) * math.factorial(lost) * math.factorial(tied)
                )
                if stats.mcnemar_p(won, lost) <= 0.05:
                    total += ways * win**won * loss**lost * tie**tied
        return total

    for n, delta, d in [(12, 0.3, 0.5), (20, 0.2, 0.3), (25, 0.4, 0.1), (15, 0.5, 0.0), (30, 0.1, 0.6)]:
        assert stats.mcnemar_power(n, delta, d) == pytest.approx(enumerated(n, delta, d), abs=1e-12)
    # Symmetric in the sign of the difference; nothing to detect without discordance or pairs.
    assert stats.mcnemar_power(30, -0.2, 0.3) == stats.mcnemar_power(30, 0.2, 0.3)
    assert stats.mcnemar_power(30, 0.0, 0.0) == 0.0 and stats.mcnemar_power(0, 0.5, 0.5) == 0.0


@pytest.mark.parametrize("pairs", [20, 100])
def test_all_ties_mde_needs_six_wins_of_six(pairs):
    """No discordant pair observed: d = Δ, every discordant pair a win, and the test rejects from 6 of 6
    (2 * 0.5^6 = 0.031 <= 0.05 < 2 * 0.5^5 = 0.0625), so the MDE is the smallest Δ on the grid with
    P(Bin(n, Δ) >= 6) >= 0.8."""
    expected = next(
        round(i * 0.001, 12) for i in range(1, 1001) if _binomial_tail(pairs, round(i * 0.001, 12), 6) >= 0.8
    )
    found = stats.minimum_detectable_effect(pairs, 0.0)
    assert found == expected
    assert stats.mcnemar_power(pairs, found, 0.0) == pytest.approx(_binomial_tail(pairs, found, 6))
    below = round(found - 0.001, 12)
    assert _binomial_tail(pairs, below, 6) < 0.8 <= stats.mcnemar_power(pairs, found, 0.0)


def test_mde_shrinks_with_episodes_and_grows_with_discordance():
    small, medium, large = (stats.minimum_detectable_effect(n, 0.2) for n in (100, 300, 900))
    assert small > medium > large > 0
    assert stats.minimum_detectable_effect(300, 0.1) < medium < stats.minimum_detectable_effect(300, 0.4)
    # The grid point found is the first one with power >= 0.8.
    assert (
        stats.mcnemar_power(300, medium, 0.2)
        >= 0.8
        > stats.mcnemar_power(300, round(medium - 0.001, 12), 0.2)
    )
    # Fewer than 6 pairs can never reach p <= 0.05.
    assert stats.minimum_detectable_effect(5, 0.0) is None
    assert stats.minimum_detectable_effect(2, 0.5) is None


@pytest.mark.parametrize(
    "pairs, discordance", [(6, 0.0), (20, 0.05), (40, 0.275), (75, 0.5), (100, 0.12), (150, 1.0)]
)
def test_the_mde_search_finds_the_first_grid_point_that_a_scan_finds(pairs, discordance):
    """The bisection returns what a scan of the whole grid from 0.001 up returns (its definition)."""
    scanned = next(
        (
            round(i * 0.001, 12)
            for i in range(1, 1001)
            if stats.mcnemar_power(pairs, round(i * 0.001, 12), discordance) >= 0.8
        ),
        None,
    )
    assert scanned is not None
    assert stats.minimum_detectable_effect(pairs, discordance) == scanned


# ------------------------------------------------------------------------------------------ aggregate
def _run(seed: int, base: list[int], ours: list[int], oracle: list[int], value: list[int]) -> dict:
    """A minimal one-seed results dict: what the aggregate reads."""

    def split(outcomes):
        return {"outcomes": outcomes, "successes": sum(outcomes), "episodes": len(outcomes)}

    return {
        "task": "r1lite_pick_place",
        "preset": "quick",
        "command": "lerobot-fbwm-bench --train_seeds=[0,1]",
        "seeds": {"validation": [10000], "test": list(range(20000, 20000 + len(base)))},
        "config": {"preset": {"train_seed": seed}},
        "stage_seconds": {"train_fbwm": 60.0 + seed, "eval": 30.0},
        "methods": {
            "ours": {"label": "Ours", "id": split(ours), "ood": split(ours)},
            "base": {"label": "Base", "id": split(base), "ood": split(base)},
        },
        "oracle": {"rank_mc_oracle": {"label": "MC oracle", "oracle": True, "ood": split(oracle)}},
        "value": {
            "rows": {"rank_value@mixed": {"label": "Value", "id": split(value), "ood": split(value)}},
            "oracle_rows": {"rank_value_oracle@mixed": {"label": "Value oracle", "ood": split(oracle)}},
        },
    }


# Seed 0: Ours 7 won / 0 lost on 20 episodes (p = 0.016); seed 1: 1 won / 3 lost: seed 0's p < 0.05
# does not repeat pooled (8 / 3, p = 0.23), and the two seeds' signs are opposite.
BASE_0 = [0] * 10 + [1] * 10
OURS_0 = [1] * 7 + [0] * 3 + [1] * 10
BASE_1 = [1] * 3 + [0] * 7 + [1] * 10
OURS_1 = [0] * 3 + [1] + [0] * 6 + [1] * 10
ORACLE_0, ORACLE_1 = [1] * 5, [1, 1, 1, 0, 0]  # the first 5 test seeds only


@pytest.fixture
def synthetic():
    runs = {
        0: _run(0, BASE_0, OURS_0, ORACLE_0, BASE_0),
        1: _run(1, BASE_1, OURS_1, ORACLE_1, BASE_1),
    }
    return runs, aggregate.aggregate(runs)


def test_aggregate_keys_rates_and_pooled_tests(synthetic):
    runs, found = synthetic
    assert found["kind"] == schema.AGGREGATE_KIND
    assert found["aggregate_schema_version"] == schema.AGGREGATE_SCHEMA_VERSION
    assert found["train_seeds"] == [0, 1] and found["seed_dirs"] == {"0": "seed_0", "1": "seed_1"}
    assert found["seed_seconds"] == {"0": 90.0, "1": 91.0}
    assert set(found) >= {"methods", "oracle", "value", "mde", "not_repeated", "headline", "stratified_test"}
    assert list(found["methods"]) == ["base", "ours"]  # canonical order
    ours = found["methods"]["ours"]["ood"]
    assert ours["seeds"] == [0, 1]
    assert ours["per_seed_rates"] == [17 / 20, 11 / 20]
    assert ours["per_seed"]["0"]["won_vs_base"] == 7 and ours["per_seed"]["0"]["lost_vs_base"] == 0
    assert ours["per_seed"]["0"]["mcnemar_p_vs_base"] == pytest.approx(2 / 2**7)
    assert ours["pooled"]["successes"] == 28 and ours["pooled"]["episodes"] == 40
    assert ours["pooled"]["ci95"] == pytest.approx(list(stats.wilson_interval(28, 40)))
    mean, sd = stats.mean_sd([17 / 20, 11 / 20])
    assert ours["mean"] == pytest.approx(mean) and ours["sd"] == pytest.approx(sd)
    paired = ours["vs_base"]
    assert (paired["won"], paired["lost"], paired["pairs"]) == (8, 3, 40)
    assert paired["p_value"] == stats.mcnemar_p(8, 3)
    assert paired["base_rate"] == pytest.approx(23 / 40) and paired["difference"] == pytest.approx(5 / 40)
    assert paired["discordance_rate"] == pytest.approx(11 / 40)
    assert paired["mde"] == stats.minimum_detectable_effect(40, 11 / 40)
    assert found["methods"]["base"]["ood"]["vs_base"] is None
    # The Monte-Carlo row ran on the first 5 test seeds: paired with Base's first 5 of each seed.
    mc = found["oracle"]["rank_mc_oracle"]
    assert mc["oracle"] is True and "id" not in mc
    assert (mc["ood"]["vs_base"]["won"], mc["ood"]["vs_base"]["lost"], mc["ood"]["vs_base"]["pairs"]) == (
        5,
        0,
        10,
    )
    # The value row equals Base: all ties, and the all-ties MDE.
    value = found["value"]["rank_value@mixed"]["ood"]["vs_base"]
    assert (value["won"], value["lost"], value["p_value"]) == (0, 0, 1.0)
    assert value["mde"] == stats.minimum_detectable_effect(40, 0.0)
    # The perfect-model value rows join the value group as oracle rows.
    assert list(found["value"]) == ["rank_value@mixed", "rank_value_oracle@mixed"]
    assert found["value"]["rank_value_oracle@mixed"]["oracle"] is True
    assert found["value"]["rank_value_oracle@mixed"]["ood"]["vs_base"]["pairs"] == 10
    mde = found["mde"]
    assert mde["pairs"] == 40 and mde["discordant"] == 11 and mde["mde"] == paired["mde"]
    assert mde["power_at_mde"] >= 0.8 and mde["convention"] is None
    assert schema.check_aggregate(json.loads(json.dumps(found))) == found


def test_a_per_seed_result_that_does_not_repeat_is_named(synthetic):
    _, found = synthetic
    reasons = [n for n in found["not_repeated"] if n["row"] == "ours" and n["split"] == "ood"]
    assert any("on seed 0" in n["reason"] and "but not pooled" in n["reason"] for n in reasons)
    assert any("opposite signs" in n["reason"] for n in reasons)
    assert found["methods"]["ours"]["ood"]["not_repeated"] == [n["reason"] for n in reasons]
    headline = found["headline"]
    assert headline.startswith("**Pooled over 2 training seed(s), OOD:** Ours 0.70 (28/40)")
    assert "8 won / 3 lost" in headline and "Minimum detectable effect" in headline
    assert "does not repeat" in headline
    report = aggregate.format_report(found)
    first_paragraph = report.split("\n\n")[1]
    assert first_paragraph == headline
    assert f"{100 * found['mde']['mde']:+.1f} points" in first_paragraph
    assert "Cochran–Mantel–Haenszel" in report and "## Not repeated" in report
    # Repeating seeds: no entry.
    runs = {0: _run(0, BASE_0, OURS_0, ORACLE_0, BASE_0), 1: _run(1, BASE_0, OURS_0, ORACLE_0, BASE_0)}
    repeated = aggregate.aggregate(runs)
    assert repeated["not_repeated"] == [] and "repeats across the seeds" in repeated["headline"]


def test_all_ties_mde_states_its_convention():
    runs = {s: _run(s, BASE_0, BASE_0, ORACLE_0, BASE_0) for s in (0, 1, 2)}
    found = aggregate.aggregate(runs)
    assert found["mde"]["discordant"] == 0
    assert found["mde"]["convention"] == stats.ALL_TIES_CONVENTION
    assert found["mde"]["mde"] == stats.minimum_detectable_effect(60, 0.0)
    assert "all ties" in found["headline"]


def test_aggregate_refuses_runs_that_do_not_pair():
    other = _run(1, BASE_0, OURS_0, ORACLE_0, BASE_0)
    other["seeds"]["test"] = [1, 2]
    with pytest.raises(ValueError, match="do not pair"):
        aggregate.aggregate({0: _run(0, BASE_0, OURS_0, ORACLE_0, BASE_0), 1: other})
    with pytest.raises(ValueError, match="--seed=5"):
        aggregate.aggregate({1: _run(5, BASE_0, OURS_0, ORACLE_0, BASE_0)})


def test_seeds_of_different_designs_pool_only_the_chosen_rows_and_the_report_says_so():
    cheaper = _run(1, BASE_1, OURS_1, ORACLE_1, BASE_1)
    cheaper["config"]["preset"].update(mc_oracle=False, oracle_episodes=1)
    del cheaper["value"]["rows"]["rank_value@mixed"]
    runs = {0: _run(0, BASE_0, OURS_0, ORACLE_0, BASE_0), 1: cheaper}
    assert aggregate.design_differences(runs) == {
        "mc_oracle": {"0": None, "1": False},
        "oracle_episodes": {"0": None, "1": 1},
    }
    with pytest.raises(ValueError, match=r"differ in \['mc_oracle', 'oracle_episodes'\].*--rows"):
        aggregate.aggregate(runs)
    with pytest.raises(ValueError, match=r"'rank_value@mixed' is not in the runs of seed\(s\) \[1\]"):
        aggregate.aggregate(runs, rows=["base", "rank_value@mixed"])
    found = aggregate.aggregate(runs, rows=["base", "ours"])
    assert list(found["methods"]) == ["base", "ours"] and found["oracle"] == {} and found["value"] == {}
    assert found["methods"]["ours"]["ood"]["vs_base"]["won"] == 8  # the same pooled test as every row
    assert found["rows"] == ["base", "ours"] and found["design_differences"]["oracle_episodes"]["1"] == 1
    report = aggregate.format_report(schema.check_aggregate(json.loads(json.dumps(found))))
    design = report.split("## Design\n\n")[1].split("\n\n")[0]
    assert "`base`, `ours`" in design and "`oracle_episodes` differs: seed 0: `null`, seed 1: `1`" in design
    # One design: every row, and no design section.
    same = aggregate.aggregate({0: runs[0], 1: _run(1, BASE_1, OURS_1, ORACLE_1, BASE_1)})
    assert same["rows"] is None and same["design_differences"] == {}
    assert "## Design" not in aggregate.format_report(same)


def test_cli_reaggregates_committed_seed_dirs_and_the_checkers_tell_the_kinds_apart(tmp_path, capsys):
    results = json.loads(COMMITTED.read_text())
    second = copy.deepcopy(results)
    second["config"]["preset"]["train_seed"] = 1
    second["methods"]["ours"]["ood"]["outcomes"][:10] = [1] * 10
    for seed, run in ((0, results), (1, second)):
        (tmp_path / f"seed_{seed}").mkdir()
        (tmp_path / f"seed_{seed}" / "results.json").write_text(json.dumps(run))
    (tmp_path / "seed_2").mkdir()  # unfinished: no results.json, left out
    assert aggregate.find_seeds(tmp_path) == [0, 1]
    assert aggregate.main([str(tmp_path)]) == 0
    assert "Minimum detectable effect" in capsys.readouterr().out
    found = aggregate.load_aggregate(tmp_path / "results.json")
    assert found["train_seeds"] == [0, 1]
    assert {"rank_mc_oracle", "rank_mc_oracle_wide", "rank_oracle"} <= set(found["oracle"])
    assert set(found["value"]) == set(results["value"]["rows"])
    assert found["methods"]["ours"]["ood"]["per_seed_rates"][0] == results["methods"]["ours"]["ood"]["rate"]
    assert (tmp_path / "report.md").read_text().startswith("# FBWM benchmark over training seeds")
    with pytest.raises(schema.SchemaError, match="aggregate of several training seeds"):
        schema.load_results(tmp_path / "results.json")
    with pytest.raises(schema.SchemaError, match="not a training-seed aggregate"):
        schema.check_aggregate(results)
    assert schema.main([str(tmp_path / "results.json")]) == 0
    with pytest.raises(FileNotFoundError):
        aggregate.load_seed_results(tmp_path / "seed_2")
