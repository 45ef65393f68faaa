"""Benchmark reporting: statistics by hand, the report's tables and targets, and real PNG plots."""

from __future__ import annotations

import copy
import math
import re

import numpy as np
import pytest
from matplotlib import image as mpimg

from lerobot_fbwm.bench import plots, report, stats
from lerobot_fbwm.bench.schema import SCHEMA_VERSION

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _split(successes: int, episodes: int = 10) -> dict:
    return stats.summary_from_counts(successes, episodes)


def _results(ood: dict[str, int], id_: dict[str, int], reduction_mse: tuple[float, float]) -> dict:
    """A complete synthetic results.json; ``ood``/``id_`` map method key -> successes out of 10."""
    rng = np.random.default_rng(0)
    truth = np.cumsum(rng.normal(size=(20, 6)), axis=0)
    open_loop_mse, feedback_mse = reduction_mse
    return {
        "schema_version": SCHEMA_VERSION,
        "task": "r1lite_pick_place",
        "preset": "quick",
        "regime": None,
        "calibration": None,
        "own_rollouts": {},
        "oracle": None,
        "oracle_config": None,
        "wm_variants": None,
        "value": None,
        "stage_seconds": {},
        "analysis": None,
        "command": "lerobot-fbwm-bench --preset=quick --task=r1lite_pick_place --output_dir=out",
        "versions": {
            "python": "3.12.1",
            "torch": "2.7.0",
            "lerobot": "0.6.1",
            "mujoco": "3.3.0",
            "lerobot_policy_fbwm": "0.1.0",
        },
        "config": {"demos": 12, "train_steps": 300, "sigma": 0.1},
        "seeds": {"validation": [100, 101, 102], "test": [0, 1, 2, 3]},
        "tuning": {
            "methods": {
                "std_guidance": {
                    "grid": [
                        {"guidance_scale": 0.0, "guided_denoising_steps": 5, "validation_success": 0.2},
                        {"guidance_scale": 1.0, "guided_denoising_steps": 5, "validation_success": 0.3},
                        {"guidance_scale": 3.0, "guided_denoising_steps": 5, "validation_success": 0.2},
                    ],
                    "chosen": {
                        "guidance_scale": 1.0,
                        "guided_denoising_steps": 5,
                        "feedback_gain": 0.5,
                        "action_aware_beta": 0.0,
                    },
                    "validation_success": 0.3,
                    "strength_zero_success": 0.2,
                    "no_gain": False,
                    "validation_episodes": 10,
                },
                "ours": {
                    "grid": [
                        {
                            "guidance_scale": 1.0,
                            "guided_denoising_steps": 5,
                            "feedback_gain": 0.5,
                            "action_aware_beta": 0.5,
                            "validation_success": 0.4,
                        },
                        {
                            "guidance_scale": 3.0,
                            "guided_denoising_steps": 10,
                            "feedback_gain": 1.5,
                            "action_aware_beta": 0.75,
                            "validation_success": 0.6,
                        },
                    ],
                    "chosen": {
                        "guidance_scale": 3.0,
                        "guided_denoising_steps": 10,
                        "feedback_gain": 1.5,
                        "action_aware_beta": 0.75,
                    },
                    "validation_success": 0.6,
                    "strength_zero_success": 0.2,
                    "no_gain": False,
                    "validation_episodes": 10,
                },
            },
        },
        "methods": {
            key: {"label": report.METHOD_LABELS[key], "id": _split(id_[key]), "ood": _split(ood[key])}
            for key in ood
        },
        "latent_mse": {
            "ood": {
                "open_loop": open_loop_mse,
                "feedback": feedback_mse,
                "reduction": stats.mse_reduction(open_loop_mse, feedback_mse),
                "episodes": 10,
                "white_residual_reduction": 0.528,
            },
            "id": {"open_loop": 0.004, "feedback": 0.002, "reduction": 0.5, "episodes": 10},
        },
        "latent_mse_one_step": {
            "ood": {"open_loop": 0.002, "feedback": 0.0025, "reduction": -0.25, "episodes": 10},
        },
        "latent_mse_one_step_calibrated": {
            split: {
                "open_loop": 0.002,
                "feedback": 0.002 * (1 - reduction),
                "reduction": reduction,
                "episodes": 10,
                "dims_fed_back": 3,
                "dims": 40,
                "gain_source": "20 unguided rollouts in r1lite_sim/pick_place from seed 40000",
            }
            for split, reduction in (("ood", 0.1), ("id", 0.0))
        },
        "controllability": {"weights": list(np.geomspace(5.0, 0.01, 40))},
        "trajectory": {
            "ground_truth": truth.tolist(),
            "open_loop": (truth + np.linspace(0, 3, 20)[:, None]).tolist(),
            "feedback": (truth + 0.1).tolist(),
            "open_loop_rollout": (truth[1:] + np.linspace(0, 3, 19)[:, None]).tolist(),
            "feedback_rollout": (truth[1:] + 0.1).tolist(),
        },
        "residual": {
            "norms": list(0.2 * (1 - np.exp(-np.arange(25) / 4))),
            "gamma": 0.3,
            "gain": 1.5,
            "bound": 0.2,
        },
        "diagnostics": {
            "probe": "first executed chunk of every test episode, same noise, guided vs strength 0.",
            "test_episodes": 4,
            "methods": {
                "std_guidance": {
                    "label": "Std. guidance",
                    "id": _diagnostics(0.4),
                    "ood": _diagnostics(1.2),
                    "residual_autocorrelation": None,
                },
                "ours": {
                    "label": "+ Action-aware (ours)",
                    "id": _diagnostics(0.5),
                    "ood": _diagnostics(1.5),
                    "residual_autocorrelation": {
                        "dims": 40,
                        "mean": 0.3,
                        "min": -0.1,
                        "max": 0.9,
                        "persistent_fraction": 0.25,
                        "values": [0.3] * 40,
                    },
                },
            },
        },
    }


def _diagnostics(nearest_distance: float) -> dict:
    return {
        "first_chunk": {
            "episodes": 4,
            "action_change": 0.012,
            "action_change_physical": 0.0034,
            "energy_guided": 0.08,
            "energy_unguided": 0.1,
            "energy_ratio": 0.8,
        },
        "sampler": {
            "guidance_to_eps_ratio": 0.05,
            "clip_fraction": 0.0,
            "gate_active": None,
            "nearest_distance": nearest_distance,
            "step_size": None,
        },
        "gate_quantile": None,
    }


@pytest.fixture
def meeting_results() -> dict:
    # Ours = Base + 10 points exactly, and 0.2 + 0.1 > 0.3 in floats: the edge case must count as met.
    ood = {
        "base": 2,
        "std_guidance": 3,
        "feedback_wm": 3,
        "ours": 3,
        "rollout_guidance": 3,
        "mixed_bc": 1,
        "filtered_bc": 2,
    }
    id_ = {
        "base": 9,
        "std_guidance": 9,
        "feedback_wm": 9,
        "ours": 9,
        "rollout_guidance": 9,
        "mixed_bc": 7,
        "filtered_bc": 8,
    }
    # 91.7 % on the rollout metric: 82 % beyond the 52.8 % that white residuals give.
    return _results(ood, id_, (0.012, 0.001))


@pytest.fixture
def missing_results() -> dict:
    ood = {"base": 4, "std_guidance": 6, "feedback_wm": 3, "ours": 5}
    id_ = {"base": 9, "std_guidance": 9, "feedback_wm": 8, "ours": 5}
    results = _results(ood, id_, (0.010, 0.005))
    results["seeds"]["validation"] = [0, 100]  # seed 0 leaks into the test set
    results["latent_mse_one_step_calibrated"]["id"]["reduction"] = -0.05
    results["analysis"] = "The world model was trained for too few steps to generalise."
    return results


def _target_statuses(markdown: str) -> dict[str, str]:
    """Target name -> status, parsed from the report's targets table."""
    section = markdown.split("## Targets", 1)[1]
    rows = [line.split("|") for line in section.splitlines() if line.startswith("| ") and "**" in line]
    return {cells[1].strip(): cells[2].strip().strip("*") for cells in rows}


def _table_row(markdown: str, first_cell: str) -> str:
    return next(line for line in markdown.splitlines() if line.startswith(f"| {first_cell} |"))


# ---- statistics ------------------------------------------------------------------------------------


def test_wilson_interval_matches_hand_computed_values():
    assert stats.wilson_interval(7, 10) == pytest.approx((0.3968, 0.8922), abs=1e-3)
    # z^2/(n + z^2) closed forms at the edges: 3.8416 / 13.8416 = 0.27754.
    assert stats.wilson_interval(0, 10) == pytest.approx((0.0, 0.27754), abs=1e-4)
    assert stats.wilson_interval(10, 10) == pytest.approx((0.72246, 1.0), abs=1e-4)
    assert stats.wilson_interval(0, 0) == (0.0, 1.0)
    assert stats.wilson_interval(50, 100, z=1.0) == pytest.approx((0.4502, 0.5498), abs=1e-3)
    with pytest.raises(ValueError):
        stats.wilson_interval(11, 10)


def test_success_summary_counts_and_interval():
    summary = stats.success_summary([True] * 7 + [False] * 3)
    assert (summary["successes"], summary["episodes"], summary["rate"]) == (7, 10, 0.7)
    assert summary["ci95"] == pytest.approx([0.3968, 0.8922], abs=1e-3)
    assert summary["outcomes"] == [1] * 7 + [0] * 3
    assert stats.success_summary([]) == {
        "successes": 0,
        "episodes": 0,
        "rate": 0.0,
        "ci95": [0.0, 1.0],
        "outcomes": [],
    }


def test_mcnemar_exact_hand_computed_tables():
    # 8 discordant pairs, 7 won by A: p = 2 * (C(8,0) + C(8,1)) / 2^8 = 18 / 256.
    a = [1] * 7 + [0] + [1] * 5 + [0] * 3
    b = [0] * 7 + [1] + [1] * 5 + [0] * 3
    test = stats.mcnemar_exact(a, b)
    assert (test["a_only"], test["b_only"], test["episodes"]) == (7, 1, 16)
    assert test["p_value"] == pytest.approx(18 / 256)
    # 10 to 0: p = 2 / 2^10; a balanced table and no discordant pair give p = 1.
    assert stats.mcnemar_exact([1] * 10, [0] * 10)["p_value"] == pytest.approx(2 / 1024)
    assert stats.mcnemar_exact([1, 0, 1, 0], [0, 1, 0, 1])["p_value"] == 1.0
    assert stats.mcnemar_exact([1, 1, 0], [1, 1, 0]) == {
        "a_only": 0,
        "b_only": 0,
        "episodes": 3,
        "p_value": 1.0,
    }
    # Symmetric in its arguments, apart from which side is A.
    swapped = stats.mcnemar_exact(b, a)
    assert (swapped["a_only"], swapped["b_only"], swapped["p_value"]) == (1, 7, test["p_value"])
    with pytest.raises(ValueError, match="differ in length"):
        stats.mcnemar_exact([1, 0], [1])


def test_report_and_table_give_paired_mcnemar_lines(missing_results):
    results = copy.deepcopy(missing_results)
    results["methods"]["ours"]["ood"]["outcomes"] = [1] * 5 + [0] * 5
    results["methods"]["base"]["ood"]["outcomes"] = [0] * 4 + [1] + [0] * 5
    tests = report.paired_tests(report.summarised_methods(results))
    assert [(t["a"], t["b"], t["split"]) for t in tests] == [("ours", "base", "ood")]
    assert (tests[0]["a_only"], tests[0]["b_only"]) == (4, 0) and tests[0]["p_value"] == pytest.approx(2 / 16)
    table = report.format_table(results)
    assert "vs Base (OOD): 4 episodes won by" in table and "exact McNemar p = 0.125" in table


def test_mse_reduction_top_share_and_bound_hand_cases():
    assert stats.mse_reduction(0.012, 0.003) == pytest.approx(0.75)
    assert stats.mse_reduction(0.01, 0.02) == pytest.approx(-1.0)  # a worse feedback model is negative
    with pytest.raises(ValueError):
        stats.mse_reduction(0.0, 0.1)
    weights = [10.0] + [1.0] * 19
    assert stats.top_share(weights) == pytest.approx(10 / 29)  # 5 % of 20 dims = 1 dim
    assert stats.top_share(weights, fraction=0.1) == pytest.approx(11 / 29)  # 2 dims
    assert stats.top_share([3.0, 1.0]) == pytest.approx(0.75)  # at least one dim
    assert stats.top_count(60, 0.05) == 3  # 0.05 * 60 is 3.0000000000000004 in floats
    assert stats.residual_bound(0.5, 0.1) == pytest.approx(0.2)
    assert stats.residual_bound([0.5, 2.0, 1.0], 0.3) == pytest.approx(0.6)
    with pytest.raises(ValueError):
        stats.residual_bound([1.0, 0.0], 0.3)


def test_residual_bound_holds_for_the_error_dynamics():
    # e_{t+1} = (I - dt L) e_t + dt * Delta_t with ||Delta_t|| = gamma (docs/method.md): the tail stays under the bound.
    rng = np.random.default_rng(1)
    dt, gain, gamma = 0.5, np.array([0.5, 1.0, 1.5]), 0.3
    error, norms = np.zeros(3), []
    for _ in range(400):
        delta = rng.normal(size=3)
        error = (1 - dt * gain) * error + dt * gamma * delta / np.linalg.norm(delta)
        norms.append(np.linalg.norm(error))
    bound = stats.residual_bound(gain.tolist(), gamma)
    assert max(norms[100:]) <= bound
    # A constant residual along the slowest axis reaches the bound: it is tight.
    error = np.zeros(3)
    for _ in range(400):
        error = (1 - dt * gain) * error + dt * gamma * np.array([1.0, 0.0, 0.0])
    assert np.linalg.norm(error) == pytest.approx(bound, rel=1e-6)


# ---- report ----------------------------------------------------------------------------------------


def test_write_report_writes_real_pngs_and_tables_from_the_numbers(meeting_results, tmp_path):
    written = report.write_report(meeting_results, tmp_path / "out")
    assert set(written) == {"report", *report.PLOT_FILES}
    for name, filename in report.PLOT_FILES.items():
        path = written[name]
        assert path == tmp_path / "out" / filename
        assert path.read_bytes()[:8] == PNG_MAGIC
        pixels = mpimg.imread(path)
        assert pixels.shape[:2] == (500, 800)
        assert pixels[..., :3].std() > 0.01  # something was drawn, not a blank canvas

    markdown = written["report"].read_text()
    assert "# FBWM benchmark: r1lite_pick_place (quick preset)" in markdown
    assert meeting_results["command"] in markdown
    assert "| mujoco | 3.3.0 |" in markdown and '"train_steps": 300' in markdown
    assert "`[100, 101, 102]`" in markdown and "`[0, 1, 2, 3]`" in markdown
    assert _table_row(markdown, "Base") == "| Base | 0.90 (9/10) [0.60, 0.98] | 0.20 (2/10) [0.06, 0.51] |"
    assert "0.30 (3/10) [0.11, 0.60]" in _table_row(markdown, "+ Action-aware (ours)")
    rollout = markdown.split("**Rollout**", 1)[1]
    assert _table_row(rollout, "OOD") == "| OOD | 10 | 0.012 | 0.001 | 91.7 % | 52.8 % |"
    assert "Not run" not in markdown
    # Tuning: the chosen configuration is the marked row.
    # Tuning: one section per guided method; its chosen configuration is the marked row.
    assert "### Std. guidance" in markdown and "### + Action-aware (ours)" in markdown
    assert "λ (guidance_scale) = 3" in markdown and "(validation success 0.6)." in markdown
    chosen_rows = [line for line in markdown.splitlines() if line.startswith("| ✓ |")]
    assert chosen_rows == ["| ✓ | 1 | 5 | 0.3 |", "| ✓ | 3 | 10 | 1.5 | 0.75 | 0.6 |"]
    assert "top 5 % (2 dims) hold" in markdown
    for filename in report.PLOT_FILES.values():
        assert f"]({filename})" in markdown


def test_targets_met_case(meeting_results, tmp_path):
    markdown = report.write_report(meeting_results, tmp_path)["report"].read_text()
    statuses = _target_statuses(markdown)
    assert len(statuses) == 6
    assert set(statuses.values()) == {"MET"}
    assert (
        "ID +0.0 %, OOD +10.0 % along the Base test rollouts (gain fitted on 20 unguided rollouts in "
        "r1lite_sim/pick_place from seed 40000)" in markdown
    )
    assert (
        "fitted on 20 unguided rollouts in r1lite_sim/pick_place from seed 40000 and fed back on 3 of 40"
        in (markdown)
    )
    assert "Why targets were missed" not in markdown


def test_targets_missed_case_names_the_gaps(missing_results, tmp_path):
    markdown = report.write_report(missing_results, tmp_path)["report"].read_text()
    statuses = _target_statuses(markdown)
    assert statuses == {
        "OOD latent-MSE reduction ≥ 70 % beyond white residuals": "MISSED",
        "One-step latent-MSE reduction ≥ 0 with the calibrated gain": "MISSED",
        "OOD success: Ours ≥ Base + 10 points and ≥ Std. guidance": "MISSED",
        "ID success: Ours ≥ Base − 3 points": "MISSED",
        "Ablation ordering (OOD): Base ≤ + Feedback WM ≤ + Action-aware": "MISSED",
        "Guidance tuned on validation seeds disjoint from the test seeds": "MISSED",
    }
    analysis = markdown.split("### Why targets were missed", 1)[1]
    assert "by -5.9 %, 75.9 points short of the 70 % target" in analysis
    assert "(0.50) is 10.0 points below Std. guidance (0.60)" in analysis  # Base + 10 points itself is met
    assert "40.0 points below Base (0.90)" in analysis
    assert "+ Feedback WM (0.30) is 10.0 points below Base (0.40)" in analysis
    assert "Seeds [0]" in analysis
    assert "With the calibrated gain the ID one-step latent MSE rises by 5.0 %." in analysis
    assert missing_results["analysis"] in analysis
    # Only the rollout / BC baselines were not run: the report says so and draws the rest.
    assert "Not run: Rollout guidance, Mixed BC, Filtered BC." in markdown


def test_missing_methods_and_optional_parts_are_left_out(meeting_results, tmp_path):
    results = copy.deepcopy(meeting_results)
    results["methods"] = {
        "base": results["methods"]["base"],
        "ours": {"label": report.METHOD_LABELS["ours"], "ood": {"successes": 7, "episodes": 10}},
    }
    # What a run that did not measure these parts writes (schema.BenchResults).
    results |= {
        "trajectory": {},
        "controllability": {"weights": []},
        "residual": {},
        "tuning": {"methods": {}},
        "analysis": None,
        "diagnostics": {"probe": "", "test_episodes": 0, "methods": {}},
    }
    results["latent_mse"]["ood_rollout_wm"] = {"open_loop": 0.02, "feedback": 0.004}  # reduction computed
    written = report.write_report(results, tmp_path)
    assert set(written) == {"report", "latent_mse", "success"}
    markdown = written["report"].read_text()
    # Counts alone are enough: rate and interval are computed (7/10 -> [0.40, 0.89]).
    assert (
        _table_row(markdown, "+ Action-aware (ours)")
        == "| + Action-aware (ours) | — | 0.70 (7/10) [0.40, 0.89] |"
    )
    assert "Not run: Std. guidance, + Feedback WM," in markdown
    assert "_No latent trajectories plot: data not in the results._" in markdown
    assert "No guidance diagnostics recorded." in markdown and "No tuning recorded." in markdown
    assert (
        _table_row(markdown, "OOD, rollout-enhanced WM")
        == "| OOD, rollout-enhanced WM | — | 0.02 | 0.004 | 80.0 % | — |"
    )
    statuses = _target_statuses(markdown)
    assert statuses["OOD latent-MSE reduction ≥ 70 % beyond white residuals"] == "MET"
    assert statuses["OOD success: Ours ≥ Base + 10 points and ≥ Std. guidance"] == "NOT EVALUATED"
    assert statuses["ID success: Ours ≥ Base − 3 points"] == "NOT EVALUATED"
    assert "Std. guidance" in _table_row(markdown, "OOD success: Ours ≥ Base + 10 points and ≥ Std. guidance")


def test_format_table_prints_the_numbers(missing_results):
    table = report.format_table(missing_results)
    lines = table.splitlines()
    header = next(line for line in lines if line.startswith("Method"))
    assert re.split(r"\s*\|\s*", header) == report.SUCCESS_HEADERS
    ours = next(line for line in lines if line.startswith("+ Action-aware (ours)"))
    assert re.split(r"\s*\|\s*", ours)[1:] == ["0.50 (5/10) [0.24, 0.76]", "0.50 (5/10) [0.24, 0.76]"]
    assert "Latent MSE, rollout (OOD, 10 episodes): open-loop 0.01, feedback 0.005, reduction 50.0 %" in table
    assert (
        "Latent MSE, one-step, calibrated gain (OOD, 10 episodes): open-loop 0.002, feedback 0.0018, "
        "reduction 10.0 %" in table
    )
    assert "Targets: 0 MET, 6 MISSED, 0 INCONCLUSIVE, 0 NOT EVALUATED" in table


def test_success_targets_are_inconclusive_without_a_working_base_policy(meeting_results):
    zero = copy.deepcopy(meeting_results)
    for method in zero["methods"].values():
        for split in ("id", "ood"):
            if split in method:
                method[split] = {"successes": 0, "episodes": 20}
    statuses = {c.name: c for c in report.check_targets(zero)}
    success_targets = [n for n in statuses if "success" in n or "Ablation" in n]
    assert len(success_targets) == 3
    for name in success_targets:
        assert statuses[name].status == "INCONCLUSIVE"
        assert "every compared success rate is 0" in statuses[name].detail
    assert "3 INCONCLUSIVE" in report.format_table(zero).splitlines()[-1]

    weak = copy.deepcopy(meeting_results)
    weak["methods"]["base"]["id"] = {"successes": 9, "episodes": 20}  # 0.45 < 0.5
    weak["methods"]["ours"]["id"] = {"successes": 9, "episodes": 20}
    checks = {c.name: c for c in report.check_targets(weak)}
    assert checks["ID success: Ours ≥ Base − 3 points"].status == "INCONCLUSIVE"
    assert "Base ID success 0.45 < 0.50" in checks["ID success: Ours ≥ Base − 3 points"].detail
    # Targets that do not compare success rates keep their verdict.
    assert checks["OOD latent-MSE reduction ≥ 70 % beyond white residuals"].status == "MET"


def test_plot_latent_mse_accepts_several_tasks(tmp_path):
    path = plots.plot_latent_mse(
        {
            "r1lite_pick_place": {"ood": {"open_loop": 0.012, "feedback": 0.003}},
            "fetch_ood": {"open_loop": 2.0, "feedback": 0.4, "reduction": 0.8},  # an OOD entry directly
        },
        tmp_path / "mse.png",
    )
    assert path.read_bytes()[:8] == PNG_MAGIC
    assert mpimg.imread(path).shape[:2] == (500, 800)
    assert math.isclose(stats.entry_reduction({"open_loop": 0.012, "feedback": 0.003}), 0.75)


def test_report_leads_with_one_step_and_gives_the_white_residual_reference(meeting_results, tmp_path):
    markdown = report.write_report(meeting_results, tmp_path)["report"].read_text()
    one_step, rollout = markdown.split("**Rollout**", 1)
    assert (
        "**One-step**" in one_step
        and _table_row(one_step, "OOD") == "| OOD | 10 | 0.002 | 0.0025 | -25.0 % |"
    )
    assert _table_row(rollout, "OOD") == "| OOD | 10 | 0.012 | 0.001 | 91.7 % | 52.8 % |"
    assert _table_row(rollout, "ID") == "| ID | 10 | 0.004 | 0.002 | 50.0 % | — |"  # no reference stored
    # The target is checked on the rollout numbers; the one-step reduction leads, the reference follows.
    target = _table_row(markdown, "OOD latent-MSE reduction ≥ 70 % beyond white residuals")
    assert "one-step reduction -25.0 %; rollout reduction 91.7 %" in target
    assert "white-residual reference 52.8 %, beyond it 82.3 %" in target
    table = report.format_table(meeting_results)
    assert (
        "Latent MSE, one-step (OOD, 10 episodes): open-loop 0.002, feedback 0.0025, reduction -25.0 %"
        in table
    )


def test_trajectory_plot_prefers_the_rollouts_and_starts_them_at_z0(meeting_results, tmp_path, monkeypatch):
    drawn = {}
    original = plots.fit_pca_plane

    def spy(arrays):
        drawn["lengths"] = [len(a) for a in arrays]
        drawn["starts"] = [np.asarray(a[0]) for a in arrays]
        return original(arrays)

    monkeypatch.setattr(plots, "fit_pca_plane", spy)
    plots.plot_latent_trajectories(meeting_results["trajectory"], tmp_path / "t.png")
    truth = np.asarray(meeting_results["trajectory"]["ground_truth"])
    assert drawn["lengths"] == [len(truth)] * 3  # ground truth + two beliefs, each from z_0
    for start in drawn["starts"]:
        np.testing.assert_allclose(start, truth[0])


# ---- tuning curve and diagnostics ------------------------------------------------------------------


def test_strength_curve_takes_the_best_row_per_strength_with_wilson_intervals():
    grid = [
        {"guidance_step": 0.0, "guided_denoising_steps": 3, "validation_success": 0.2},
        {"guidance_step": 0.1, "guided_denoising_steps": 3, "validation_success": 0.3},
        {"guidance_step": 0.1, "guided_denoising_steps": 10, "validation_success": 0.5},
        {"guidance_step": 0.03, "guided_denoising_steps": 3, "validation_success": 0.4},
        {"guidance_step": 0.1, "feedback_gain": 0.8, "validation_success": 0.4},
    ]
    curve = stats.strength_curve(grid, "guidance_step", 10)
    assert [(p["strength"], p["rate"], p["successes"]) for p in curve] == [
        (0.0, 0.2, 2),
        (0.03, 0.4, 4),
        (0.1, 0.5, 5),
    ]
    assert curve[2]["ci95"] == list(stats.wilson_interval(5, 10))
    assert stats.strength_curve(grid, "guidance_scale", 10) == []


def test_tuning_curves_and_plot_come_from_the_stored_grid(meeting_results, tmp_path):
    field, curves = report.tuning_curves(meeting_results)
    assert field == "guidance_scale" and set(curves) == {"Std. guidance", "+ Action-aware (ours)"}
    std = curves["Std. guidance"]
    assert [p["strength"] for p in std["points"]] == [0.0, 1.0, 3.0] and std["chosen"] == 1.0
    assert std["points"][1]["ci95"] == list(stats.wilson_interval(3, 10))
    assert std["points"][1]["successes"] == 3  # round(0.3 * 10 validation episodes)
    path = plots.plot_validation_success(curves, "λ", tmp_path / "v.png")
    pixels = mpimg.imread(path)
    assert pixels.shape[:2] == (500, 800) and pixels[..., :3].std() > 0.01


def test_report_gives_the_guidance_diagnostics(meeting_results, tmp_path):
    markdown = report.write_report(meeting_results, tmp_path)["report"].read_text()
    section = markdown.split("## Guidance diagnostics", 1)[1].split("## Targets", 1)[0]
    assert meeting_results["diagnostics"]["probe"] in section and "(4 episodes each)" in section
    assert (
        _table_row(section, "+ Action-aware (ours) | OOD")
        == "| + Action-aware (ours) | OOD | 0.012 | 0.0034 | 0.08 | 0.1 | 0.8 | 0.05 | 0 | — | no gate | 1.5 |"
    )
    assert "- + Action-aware (ours): ID 0.5, OOD 1.5 (3.00× ID)" in section
    assert "- Std. guidance: ID 0.4, OOD 1.2 (3.00× ID)" in section
    rho = section.split("Lag-1 autocorrelation", 1)[1]
    assert (
        _table_row(rho, "+ Action-aware (ours)") == "| + Action-aware (ours) | 40 | 0.3 | -0.1 | 0.9 | 25 % |"
    )
    assert _table_row(rho, "Std. guidance").startswith(
        "| Std. guidance | — | not stored with this checkpoint"
    )
    # A configured gate reports its activation rate.
    gated = copy.deepcopy(meeting_results)
    gated["diagnostics"]["methods"]["ours"]["ood"]["gate_quantile"] = 0.95
    gated["diagnostics"]["methods"]["ours"]["ood"]["sampler"]["gate_active"] = 0.25
    markdown = report.write_report(gated, tmp_path)["report"].read_text()
    assert "| 0.25 | 1.5 |" in _table_row(markdown, "+ Action-aware (ours) | OOD")


def test_white_residual_reduction_matches_the_closed_form():
    # dt L = 0.3 over 6 and 9 chunks: the +53 % and +65 % a white residual gives (random walk vs filter).
    assert stats.white_residual_reduction(0.3, [6]) == pytest.approx(0.5282, abs=1e-4)
    assert stats.white_residual_reduction(0.3, [9]) == pytest.approx(0.6496, abs=1e-4)
    # Two chunks, g = 0.5: E|e|^2 = 1, 1.25 against 1, 2.
    assert stats.white_residual_reduction(0.5, [2]) == pytest.approx(1 - 2.25 / 3)
    assert stats.white_residual_reduction(0.0, [5, 7]) == pytest.approx(0.0)  # no feedback, no reduction
    # Episodes pool their chunks; a diagonal gain averages its dimensions.
    pooled = stats.white_residual_reduction(0.3, [6, 9])
    assert stats.white_residual_reduction(0.3, [6]) < pooled < stats.white_residual_reduction(0.3, [9])
    diagonal = stats.white_residual_reduction([0.3, 0.0], [6])
    assert 0.0 < diagonal < stats.white_residual_reduction(0.3, [6])


def test_white_residual_reduction_matches_a_simulation():
    rng = np.random.default_rng(0)
    g, chunks, runs = 0.4, 7, 20000
    d = rng.standard_normal((runs, chunks))
    open_loop, feedback = np.zeros(runs), np.zeros(runs)
    ol_sq, fb_sq = 0.0, 0.0
    for k in range(chunks):
        open_loop, feedback = open_loop + d[:, k], (1 - g) * feedback + d[:, k]
        ol_sq, fb_sq = ol_sq + (open_loop**2).mean(), fb_sq + (feedback**2).mean()
    assert stats.white_residual_reduction(g, [chunks]) == pytest.approx(1 - fb_sq / ol_sq, abs=0.01)


def test_white_residual_reduction_refuses_unstable_gains_and_empty_episodes():
    with pytest.raises(ValueError, match=r"dt \* L must lie in \[0, 2\)"):
        stats.white_residual_reduction(2.0, [4])
    with pytest.raises(ValueError, match="at least one episode"):
        stats.white_residual_reduction(0.3, [0])


def test_phase_table_lists_where_each_methods_episodes_stopped(meeting_results, tmp_path):
    results = copy.deepcopy(meeting_results)
    results["own_rollouts"] = {
        "base": {
            "label": "Base",
            "id": {"one_step_mse": 0.01, "phases": {"success": 9, "never lifted": 1}},
            "ood": {
                "one_step_mse": 0.05,
                "phases": {"success": 2, "never lifted": 7, "over its pad, not placed": 1},
            },
        },
        "ours": {
            "label": "+ Action-aware (ours)",
            "ood": {"one_step_mse": 0.06, "phases": {"success": 3, "never lifted": 7}},
        },
    }
    markdown = report.write_report(results, tmp_path)["report"].read_text()
    assert "| Method (split) | success | never lifted | over its pad, not placed |" in markdown
    assert "| Base (ID) | 9 | 1 | 0 |" in markdown
    assert "| Base (OOD) | 2 | 7 | 1 |" in markdown
    assert "| + Action-aware (ours) (OOD) | 3 | 7 | 0 |" in markdown
    results["own_rollouts"]["base"]["id"]["phases"] = None
    results["own_rollouts"]["base"]["ood"]["phases"] = None
    results["own_rollouts"]["ours"]["ood"]["phases"] = None
    assert "Method (split)" not in report.write_report(results, tmp_path)["report"].read_text()


def _oracle_row(label: str, is_oracle: bool, ood: int, won: int, lost: int, rho: float) -> dict:
    return {
        "label": label,
        "oracle": is_oracle,
        "ood": {**_split(ood), "mcnemar_p_vs_base": 0.5, "won_vs_base": won, "lost_vs_base": lost},
        "id": {**_split(8), "mcnemar_p_vs_base": 1.0, "won_vs_base": 0, "lost_vs_base": 0},
        "diagnostics": {
            "decisions": 70,
            "candidate_spread": 0.1,
            "true_energy_spread": 0.2,
            "true_outcome_variance": 0.04,
            "spearman_within": rho,
            "top1": 0.25,
            "regret": 0.3,
            "wm_error_policy": 0.03,
            "wm_error_wide": 0.08,
            "auroc_failure_energy": {"mean_along_episode": 0.7, "start": 0.6},
        },
    }


def test_decomposition_table_and_headroom_come_from_the_oracle_rows(meeting_results, tmp_path):
    from lerobot_fbwm.bench.targets import oracle_headroom

    results = copy.deepcopy(meeting_results)
    assert oracle_headroom(results) is None  # no oracle rows: nothing to read
    results["oracle_config"] = {
        "candidates": 16,
        "candidate_noise": 0.1,
        "episodes": 10,
        "settings_from": "ours",
        "state_copy_max_deviation": 0.0,
        "base": {"id": _split(8), "ood": _split(3)},
    }
    results["oracle"] = {
        "rank_oracle": _oracle_row("own samples, true", True, 4, 1, 0, 0.1),
        "rank_oracle_wide": _oracle_row("widened, true", True, 7, 5, 1, 0.2),
        "rank_wm": _oracle_row("own samples, learned", False, 3, 0, 0, 0.1),
        "rank_wm_wide": _oracle_row("widened, learned", False, 5, 3, 1, 0.65),
    }
    found = oracle_headroom(results)
    assert found["base"] == 0.3 and found["oracle"]["row"] == "rank_oracle_wide"
    assert found["headroom"] == pytest.approx(0.4)
    assert found["learned"]["row"] == "rank_wm_wide" and found["realised"] == pytest.approx(0.5)
    markdown = report.write_report(results, tmp_path)["report"].read_text()
    assert "## Where can guidance win?" in markdown
    row = _table_row(markdown, "widened, true")
    assert "0.70 (7/10)" in row and "5 / 1, p = 0.5" in row
    assert "a headroom of +40 points" in markdown and "50 % of the headroom" in markdown
    assert "ρ = 0.65" in markdown and "2.00× the variance of their true outcomes" in markdown
    assert "Oracle headroom (OOD, 10 episodes): Base 0.30, best oracle row 0.70" in report.format_table(
        results
    )


def test_rollout_reduction_counts_only_beyond_the_white_residual_reference(meeting_results):
    # The FetchPickAndPlace report's numbers: 85.2 % on the rollout metric, 66.9 % from white residuals
    # alone; beyond them 1 - 0.148 / 0.331 = 55 %, short of 70 %.
    entry = meeting_results["latent_mse"]["ood"]
    entry.update(open_loop=1.0, feedback=0.148, reduction=0.852, white_residual_reduction=0.669)
    check = {c.name: c for c in report.check_targets(meeting_results)}[
        "OOD latent-MSE reduction ≥ 70 % beyond white residuals"
    ]
    assert check.status == "MISSED"
    assert "beyond it 55.3 %" in check.detail
    entry.update(feedback=0.05, reduction=0.95)  # 1 - 0.05 / 0.331 = 84.9 %
    check = {c.name: c for c in report.check_targets(meeting_results)}[check.name]
    assert check.status == "MET" and "beyond it 84.9 %" in check.detail


def test_the_mc_headroom_compares_with_base_on_the_mc_rows_own_starts():
    """The Monte-Carlo rows may run on fewer starts than the oracle's (``--mc_episodes``): their headroom is
    against Base on those starts. On the committed two-stage report the MC rows ran on 20 starts (Base
    10/20 there) and the oracle on 50 (Base 21/50); on Fetch both on 50."""
    from pathlib import Path

    from lerobot_fbwm.bench.schema import load_results
    from lerobot_fbwm.bench.studies.value_report import value_targets
    from lerobot_fbwm.bench.targets import base_rate_on_same_starts

    results_dir = Path(__file__).resolve().parents[2] / "docs" / "results"
    two_stage = load_results(results_dir / "regime_r1lite_two_stage" / "results.json")
    own = two_stage["oracle"]["rank_mc_oracle"]["ood"]
    assert (own["successes"], own["episodes"]) == (12, 20)
    assert two_stage["oracle_config"]["base"]["ood"]["rate"] == 0.42
    assert base_rate_on_same_starts(own) == pytest.approx(
        sum(two_stage["methods"]["base"]["ood"]["outcomes"][:20]) / 20
    )
    checks = {c.name: c for c in value_targets(two_stage)}
    assert checks["Monte-Carlo own-sample headroom (OOD)"].detail == (
        "rank_mc_oracle 0.60 vs Base 0.50 on 20 episodes: +10 points"
    )
    assert checks["Learned value realises ≥ half of the MC own-sample headroom (OOD)"].detail.startswith(
        "+4 of +10 points"
    )
    fetch = load_results(results_dir / "regime_fetch_pick_place_value" / "results.json")
    checks = {c.name: c for c in value_targets(fetch)}
    assert checks["Monte-Carlo own-sample headroom (OOD)"].detail == (
        "rank_mc_oracle 0.60 vs Base 0.36 on 50 episodes: +24 points"
    )
