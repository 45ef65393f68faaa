"""The example benchmarks run at a tiny size and write what they print."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

# Every test here runs an example script end to end in a fresh interpreter (10-40 s each on 2 cores):
# the full suite runs them, the developer's loop skips them.
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]


def test_benchmark_training_writes_both_policies_and_the_breakdown(tmp_path):
    output = tmp_path / "training.json"
    argv = [
        sys.executable,
        str(ROOT / "examples" / "benchmark_training.py"),
        "--steps=8",
        "--warmup=2",
        "--rounds=1",
        "--episodes=2",
        "--batch_size=8",
        "--breakdown=2",
        f"--output={output}",
    ]
    done = subprocess.run(
        argv, cwd=tmp_path, env=os.environ.copy(), capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert "fbwm/diff" in done.stdout and "part by part" in done.stdout
    report = json.loads(output.read_text())
    for policy in ("diffusion", "fbwm"):
        assert set(report["median_s"][policy]) == {"update_s", "step_s"}
        assert all(0 < v < 60 for v in report["median_s"][policy].values())
    ratio = report["ratio_fbwm_over_diffusion"]["update_s"]
    assert ratio == report["median_s"]["fbwm"]["update_s"] / report["median_s"]["diffusion"]["update_s"]
    parts = report["fbwm_breakdown_s"]
    assert {"U-Net forward (dp_loss)", "world model forward (encode + predict)", "optimizer step"} <= set(
        parts
    )


def _example_process(
    name: str, args: list[str], cwd: Path, timeout: int = 600
) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / "examples" / name), *args],
        cwd=cwd,
        env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "HF_HUB_OFFLINE": "1"},
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _run_example(name: str, args: list[str], cwd: Path, timeout: int = 600) -> str:
    done = _example_process(name, args, cwd, timeout)
    assert done.returncode == 0, (done.stdout[-2000:], done.stderr[-3000:])
    return done.stdout


def test_benchmark_latency_lists_every_mode_and_writes_json(tmp_path):
    from examples.benchmark_latency import ENSEMBLE_MODES, MODES

    output = tmp_path / "latency.json"
    argv = ["--repeats=1", "--down_dims", "16", "32", "--memory_size=200", "--schedulers", "DDIM-10"]
    stdout = _run_example(
        "benchmark_latency.py",
        [*argv, "--guided_denoising_steps=3", "--wm_ensemble_size=3", f"--output={output}"],
        tmp_path,
    )
    report = json.loads(output.read_text())
    assert report["guided_denoising_steps"] == 3 and report["wm_ensemble_size"] == 3
    rows = report["select_action"]
    timed = set(MODES) | set(ENSEMBLE_MODES)
    assert {r["mode"] for r in rows} == timed >= {"off", "feedback", "step", "rank N=8", "step+ens"}
    assert len(rows) == 2 * len(timed)  # state and cameras
    assert {r["wm_ensemble_size"] for r in rows if r["mode"] in ENSEMBLE_MODES} == {3}
    for row in rows:
        assert row["p50_ms"] > 0 and row["ratio_vs_off_p50"] > 0
        assert row["mode"] in stdout
    assert len(report["nearest_neighbour"]) == 4 and "nearest neighbour over 200 latents" in stdout


def test_guidance_strength_table_on_a_trained_checkpoint(state_dataset, tmp_path):
    from tests.fbwm_helpers import train_tiny

    checkpoint = train_tiny(state_dataset, tmp_path / "train", steps=4)
    repo_id, root = state_dataset
    output = tmp_path / "strength.json"
    argv = [
        f"--policy_path={checkpoint}",
        f"--dataset_repo_id={repo_id}",
        f"--dataset_root={root}",
        "--frames=6",
        "--guided_denoising_steps",
        "3",
        f"--output={output}",
    ]
    stdout = _run_example("guidance_strength.py", argv, tmp_path)
    report = json.loads(output.read_text())
    forms = {(r["form"], r["strength"]) for r in report["rows"]}
    assert ("score", 0.5) in forms and ("step", 0.1) in forms and len(forms) == 9
    for row in report["rows"]:
        assert row["mean_abs_change"] >= 0 and row["energy"] >= 0 and row["mean_abs_change_physical"] >= 0
        if row["form"] == "step":  # every accepted step lowers the energy
            assert row["step_size"] is not None and 0 <= row["step_size"] <= row["strength"] + 1e-6
    assert "x off" in stdout


def test_collect_throughput_and_expert_success_run_tiny(tmp_path):
    throughput = tmp_path / "throughput.json"
    _run_example(
        "collect_throughput.py",
        ["--state-episodes=2", "--pixel-episodes=1", f"--output={throughput}"],
        tmp_path,
    )
    runs = json.loads(throughput.read_text())
    assert len(runs) == 2 and all(r["episodes"] >= 1 for r in runs)
    success = tmp_path / "success.json"
    stdout = _run_example(
        "expert_success.py", ["--episodes=1", "--sigmas", "0.0", f"--output={success}"], tmp_path
    )
    rows = json.loads(success.read_text())
    assert rows and all(0 <= r["success_rate"] <= 1 and r["episodes"] == 1 for r in rows)
    assert "wrote" in stdout


def test_benchmark_bridge_latency_runs_tiny(tmp_path):
    output = tmp_path / "bridge.json"
    stdout = _run_example(
        "benchmark_bridge_latency.py",
        ["--rates", "15", "--commands=5", "--image-size=32", f"--out={output}"],
        tmp_path,
    )
    report = json.loads(output.read_text())
    assert (
        report["results"][0]["rate_hz"] == 15.0
        and report["results"][0]["command_to_fresh_state"]["p50_ms"] > 0
    )
    assert "target p50" in stdout


def test_eval_throughput_table_for_sync_and_async_envs(sim_checkpoints, tmp_path):
    output = tmp_path / "throughput.json"
    argv = [
        f"--policy=r1lite_sim:pick_place={sim_checkpoints[('r1lite_sim', 'pick_place')]['checkpoint']}",
        f"--policy=fetch_ood:FetchPush-v4={sim_checkpoints[('fetch_ood', 'FetchPush-v4')]['checkpoint']}",
        "--env_arg=r1lite_sim.episode_length=6",
        "--env_arg=fetch_ood.episode_length=6",
        "--guidance=off",
        "--batch_sizes",
        "1",
        "2",
        "--episodes=2",
        f"--output={output}",
    ]
    stdout = _run_example("benchmark_eval_throughput.py", argv, tmp_path)
    report = json.loads(output.read_text())
    settings = {(r["env"], r["batch_size"], r["vector_env"]) for r in report["rows"]}
    for env in ("r1lite_sim:pick_place", "fetch_ood:FetchPush-v4"):
        assert {(env, 1, "sync"), (env, 2, "sync"), (env, 2, "async")} <= settings
        assert env in report["fastest"] and f"fastest on {env}" in stdout
    assert all(r["episodes"] == 2 and r["episodes_per_minute"] > 0 for r in report["rows"])


def test_energy_shares_split_the_distance_over_named_dim_groups(sim_checkpoints, tmp_path):
    run = sim_checkpoints[("fetch_ood", "FetchPickAndPlace-v4")]
    output = tmp_path / "shares.json"
    argv = [
        f"--policy_path={run['checkpoint']}",
        f"--dataset_repo_id={run['repo_id']}",
        f"--dataset_root={run['root']}",
        "--env_type=fetch_ood",
        "--env_task=FetchPickAndPlace-v4",
        "--frames=40",
        "--starts=3",
        f"--output={output}",
    ]
    stdout = _run_example("energy_shares.py", argv, tmp_path)
    groups = json.loads(output.read_text())["groups"]
    assert set(groups) == {"end effector", "gripper", "object", "goal"}
    assert sum(g["dims"] for g in groups.values()) == 10 + 15  # agent_pos + environment_state
    for kind in ("nearest_neighbour_share", "energy_share"):
        for setting in ("id", "ood"):
            total = sum(g[kind][setting] for g in groups.values())
            assert abs(total - 1.0) < 1e-4, (kind, setting, total)
    assert all(name in stdout for name in groups)


def test_benchmark_serving_compares_the_served_and_synchronous_residuals(tmp_path):
    output = tmp_path / "serving.json"
    args = ["--demo_episodes=2", "--episode_time_s=1.5", "--train_steps=2", "--episodes=1", "--steps=20"]
    args += [f"--output={output}", f"--work_dir={tmp_path / 'work'}"]
    stdout = _run_example("benchmark_serving.py", args, tmp_path)
    assert "mean ‖e‖" in stdout
    results = json.loads(output.read_text())["results"]
    assert len(results) == 9
    sync = results["synchronous (lerobot-rollout path)"]
    assert sync["actions_between_observations"] == 8  # n_action_steps: each chunk runs whole
    # Whole chunks through the server: LeRobot's client drops each chunk's first action (stamped with
    # the observation's own timestep), so 7 actions run between two observations; aligned chunks run 8.
    stock = "served, threshold {}, aligned off, repeated frame off, replay off"
    assert 7 <= results[stock.format(0.0)]["actions_between_observations"] < 8  # 8 before the 2nd obs, then 7
    for switches in (
        "aligned on, repeated frame off, replay off",
        "aligned on, repeated frame on, replay on",
    ):
        assert results[f"served, threshold 0.0, {switches}"]["actions_between_observations"] == 8
    merged = results["served, threshold 0.5, aligned on, repeated frame on, replay on"]
    assert merged["actions_between_observations"] < 8 and merged["observations_per_episode"] > 3
    for row in results.values():
        assert row["mean_residual_norm"] > 0 and math.isfinite(row["mean_residual_norm"])


def test_guidance_settings_compares_off_and_the_defaults_on_shared_seeds(sim_checkpoints, tmp_path):
    from lerobot_fbwm.bench.stats import mcnemar_exact

    output = tmp_path / "settings.json"
    checkpoint = sim_checkpoints[("r1lite_sim", "pick_place")]["checkpoint"]
    args = [
        f"--checkpoint={checkpoint}",
        "--episodes=2",
        "--batch_size=2",
        "--ood_joint_noise_std=0.15",
        f"--output={output}",
    ]
    stdout = _run_example("guidance_settings.py", args, tmp_path)
    report = json.loads(output.read_text())
    assert list(report["settings"]) == ["off", "defaults, guidance on", "defaults, guidance on, 0.95 gate"]
    assert report["shipped_defaults"]["guidance"] == "off" and report["seeds"] == [10000, 10001]
    assert report["ood_joint_noise_std"] == 0.15
    off, on = report["settings"]["off"], report["settings"]["defaults, guidance on"]
    for split in ("id", "ood"):
        assert len(off[f"outcomes_{split}"]) == 2 and sum(off[f"outcomes_{split}"]) / 2 == off[split]
        assert f"mcnemar_vs_first_{split}" not in off  # the first setting is the reference
        assert on[f"mcnemar_vs_first_{split}"] == mcnemar_exact(
            on[f"outcomes_{split}"], off[f"outcomes_{split}"]
        )
    for row in report["settings"].values():
        assert 0.0 <= row["id"] <= 1.0 and 0.0 <= row["ood"] <= 1.0
        assert row["visited_distance_id"] > 0 and row["visited_distance_ood"] > 0  # unguided rows too
        assert row["wm_error_id"] > 0 and row["wm_error_ood"] > 0
    gated = report["settings"]["defaults, guidance on, 0.95 gate"]
    assert 0.0 <= gated["gate_active_id"] <= 1.0 and report["settings"]["off"]["gate_active_id"] is None
    assert "defaults, guidance on" in stdout


def test_candidate_ranking_metrics_read_the_first_ranked_candidate_and_the_within_auroc():
    from examples.candidate_scorer_probe import candidate_features, ranking_metrics
    from lerobot_fbwm.bench.studies.oracle import MonteCarloDecision

    success = np.array([[1, 0, 0, 1], [0, 0, 0, 0], [1, 1, 1, 1], [0, 1, 0, 0]], float)
    scores = np.array([[0.9, 0.1, 0.2, 0.3], [1, 0, 0, 0], [0, 0, 0, 1], [0.5, 0.4, 0.6, 0.1]])
    found = ranking_metrics(success, scores)
    # Mixed: decisions 0 and 3; ranked first: candidate 0 (succeeds), then 2 (fails). All four: 1, 0, 1, 0.
    assert found["mixed_decisions"] == 2
    assert found["top1_success_mixed"] == 0.5 and found["top1_success_all"] == 0.5
    # Within AUROC: decision 0, both successes outscore both failures (1); decision 3, the success beats
    # one failure of three (1/3).
    assert found["within_auroc_mixed"] == pytest.approx(2 / 3)
    assert ranking_metrics(success[1:3], scores[1:3])["top1_success_mixed"] is None

    decision = MonteCarloDecision(
        success=np.array([1.0, 0.0, 1.0]),
        steps=np.array([3.0, np.inf, 4.0]),
        learned_energy=np.zeros(3),
        value=None,
        chosen=0,
        latent=np.array([1.0, 2.0]),
        predicted=np.array([[1.5, 2.0], [1.0, 1.0], [0.0, 2.0]]),
        chunks=np.arange(12.0).reshape(3, 2, 2),
    )
    features, labels = candidate_features([decision])
    assert features.shape == (3, 2 + 2 + 4 + 4) and labels.tolist() == [1.0, 0.0, 1.0]
    assert features[1, :4].tolist() == [1.0, 2.0, 0.0, -1.0]  # z_t, then z_pred - z_t
    assert features[0, 4:8].abs().sum() == 0 and features[2, 4:8].tolist() == [8.0] * 4  # A - A_0


def test_within_concordance_is_the_auroc_for_binary_labels_and_grades_mean_labels():
    from examples.candidate_scorer_probe import ranking_metrics, within_concordance
    from lerobot_fbwm.bench.studies.oracle import auroc

    scores = np.array([0.3, 0.9, 0.1, 0.9])
    binary = np.array([1.0, 0.0, 0.0, 1.0])
    assert within_concordance(scores, binary) == auroc(scores, binary > 0.5) == 0.625
    # Means of 4 draws, mixed with no label above 1/2 (the case the 0/1 AUROC cannot read): the pairs
    # (0.25 > 0) are (0, 2) and (1, 2) and (3, 2); candidate 2 scores lowest, so all three are concordant.
    assert within_concordance(scores, np.array([0.25, 0.25, 0.0, 0.25])) == 1.0
    assert within_concordance(scores, np.full(4, 0.5)) is None
    # A decision whose candidates all scored 1/2 over their draws is not mixed: nothing to rank there.
    found = ranking_metrics(np.array([[0.5, 0.5, 0.5], [0.25, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]] * 2))
    assert found["mixed_decisions"] == 1 and found["top1_success_mixed"] == 0.0
    assert found["within_auroc_mixed"] == 0.25  # (0 over 1: discordant, 0 over 2: a tie)


def test_the_split_half_ceiling_ranks_by_some_draws_and_reads_the_others():
    from examples.candidate_scorer_probe import split_half_metrics
    from lerobot_fbwm.bench.studies.oracle import MonteCarloDecision

    def decision(draws: list[list[int]]) -> MonteCarloDecision:
        found = np.array(draws, float)
        return MonteCarloDecision(
            found.mean(1), found[:, 0], np.zeros(len(found)), None, 0, draw_success=found
        )

    # Candidate 1 succeeds in both halves, candidate 0 in neither: the ceiling finds it both ways.
    # The second decision: candidate 0 wins its first half only, candidate 2 its second half only.
    found = split_half_metrics([decision([[0, 0], [1, 1], [0, 0]]), decision([[1, 0], [0, 0], [0, 1]])])
    ceiling = found["MC mean of 1 other draw(s) (the ceiling)"]
    own = found["candidate 0, read on the same halves"]
    # Ranked by half a, read on half b: decision 1 -> candidate 1 (1), decision 2 -> candidate 0 (0);
    # the other way: 1 and candidate 2 (0). Both decisions are mixed on either half.
    assert ceiling["top1_success_mixed"] == 0.5 and ceiling["mixed_decisions"] == 2
    # Candidate 0 on half b: 0 and 0; on half a: 0 and 1.
    assert own["top1_success_mixed"] == 0.25
    with pytest.raises(ValueError, match="mc_draws >= 2"):
        split_half_metrics([decision([[1], [0], [0]])])


def test_candidate_scorer_probe_labels_the_value_seeds_and_reads_every_scorer(sim_checkpoints, tmp_path):
    checkpoint = sim_checkpoints[("r1lite_sim", "pick_place")]["checkpoint"]
    output = tmp_path / "probe.json"
    argv = [
        f"--checkpoint={checkpoint}",
        "--train_episodes=2",
        "--held_out_episodes=2",
        "--batch_size=2",
        "--candidates=3",
        "--epochs=3",
        "--mc_draws=2",
        "--mc_horizon_chunks=1",  # continuations of one chunk: the test reads the plumbing, not the labels
        f"--output={output}",
    ]
    cache = tmp_path / "decisions.pkl"
    stdout = _run_example("candidate_scorer_probe.py", [*argv, f"--decisions_cache={cache}"], tmp_path)
    report = json.loads(output.read_text())
    assert cache.exists() and not report["decisions_from_cache"] and report["learning_curve"] == []
    # A second run reads the labelled decisions instead of running the MC rows, and scores them the same;
    # its learning curve fits the MLPs on the first half of the training decisions and on all of them.
    _run_example(
        "candidate_scorer_probe.py", [*argv, f"--decisions_cache={cache}", "--learning_curve=0.5,1"], tmp_path
    )
    again = json.loads(output.read_text())
    assert again["decisions_from_cache"] and again["scorers"] == report["scorers"]
    half, full = again["learning_curve"]
    assert half["training_decisions"] == round(report["train_decisions"] / 2)
    assert full["training_decisions"] == report["train_decisions"]
    # All the training decisions: the same fit (same seed) as the scorer read above.
    assert full["BCE"] == report["scorers"]["MLP on MC labels (BCE)"]
    assert half["listwise"]["decisions"] == report["held_out_decisions"]
    fallback = report["own_sample_failure"]
    assert 0.0 <= fallback["decisions_where_it_fails"] <= 1.0
    for key in (
        "failure_auroc_held_out",
        "random_copy_success_where_it_fails",
        "best_copy_success_where_it_fails",
    ):
        assert fallback[key] is None or 0.0 <= fallback[key] <= 1.0
    if fallback["best_copy_success_where_it_fails"] is not None:  # the best copy is one of the copies
        assert fallback["best_copy_success_where_it_fails"] >= fallback["random_copy_success_where_it_fails"]
    # Decisions labelled otherwise are refused, not scored as if they matched.
    refused = _example_process(
        "candidate_scorer_probe.py", [*argv, "--candidates=4", f"--decisions_cache={cache}"], tmp_path
    )
    assert refused.returncode != 0 and "holds decisions labelled by" in refused.stderr
    # The value's perturbed starts, never validation or test seeds.
    assert report["train_seeds"] == [75000, 75001] and report["held_out_seeds"] == [75002, 75003]
    assert report["train_decisions"] > 0 and report["held_out_decisions"] > 0
    scorers = report["scorers"]
    assert {"candidate 0 (the policy's sample)", "-E_ctrl (learned energy)", "MLP on MC labels (BCE)"} <= set(
        scorers
    )
    assert (
        scorers["MLP on MC labels (listwise), its training decisions"]["decisions"]
        == report["train_decisions"]
    )
    assert scorers["MLP on MC labels (BCE)"]["decisions"] == report["held_out_decisions"]
    # Two draws per candidate: the labels are their means, and the split-half ceiling is read.
    assert report["mc_draws"] == 2 and 0.0 <= report["mc_row_success"]["held_out"] <= 1.0
    assert scorers["MC mean of 1 other draw(s) (the ceiling)"]["decisions"] == report["held_out_decisions"]
    assert "top-1 success" in stdout
