"""`lerobot-fbwm-bench --preset=quick` end to end in a seconds-scale form (every stage and plot)."""

from __future__ import annotations

import json
import re

import pytest

from lerobot_fbwm.bench.cli import run_bench
from tests.fbwm_helpers import TINY_BENCH

pytestmark = pytest.mark.slow

TINY = [
    *TINY_BENCH,
    "--rollout_baselines=true",
    "--rollout_checkpoints=2",
    "--rollout_episodes=2",
    "--retrain_steps=2",
    "--oracle_candidates=3",
    "--wm_data_episodes=2",
    "--online_rounds=1",
    "--online_episodes=2",
    "--online_steps=2",
    "--ensemble_members=2",
    "--ensemble_steps=2",
    "--ensemble_gate=2.0",
    "--value_episodes=2",
    "--value_steps=2",
    # One value variant (both are the same stages over other rollouts): half the value study's CI time.
    "--value_variants=[mixed]",
    "--mc_episodes=1",
    "--mc_rows=[rank_mc_oracle,rank_mc_oracle_wide]",
    "--mc_horizon_chunks=1",
    "--scene=narrow",
    "--oracle_retrievals=[context]",
]
PLOTS = (
    "latent_mse.png",
    "latent_trajectories.png",
    "controllability.png",
    "success.png",
    "residual_bound.png",
    "validation_success.png",
)
GUIDED = {"std_guidance", "feedback_wm", "ours", "rollout_guidance"}


@pytest.fixture(scope="module")
def bench_run(tmp_path_factory):
    from lerobot_fbwm.sim.envs.r1lite import R1LiteEnv

    output_dir = tmp_path_factory.mktemp("bench") / "quick"
    analysis = output_dir.parent / "analysis.md"
    analysis.write_text("Two demos and two training steps cannot make a policy.\n")
    built = ENVS_BUILT.setdefault("scenes", [])
    original = R1LiteEnv.__init__

    def recording_init(self, *args, **kwargs):
        original(self, *args, **kwargs)
        built.append(self.scene)

    # Every env of the run is built in this process (collection, calibration, tuning, evaluation,
    # oracle and Monte-Carlo rows): each one's scene is recorded.
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(R1LiteEnv, "__init__", recording_init)
        results = run_bench([*TINY, f"--output_dir={output_dir}", f"--analysis={analysis}"])
    return output_dir, results


ENVS_BUILT: dict[str, list[str]] = {}


def test_the_scene_reaches_every_env_and_the_records(bench_run):
    output_dir, results = bench_run
    scenes = ENVS_BUILT["scenes"]
    assert len(scenes) > 10 and set(scenes) == {"narrow"}
    assert results["regime"]["scene"] == "narrow" and results["regime"]["ood_joint_noise_std"] == 0.1
    assert {env["scene"] for env in results["config"]["env"].values()} == {"narrow"}
    assert results["config"]["preset"]["scene"] == "narrow"
    demos = json.loads((output_dir / "stages" / "collect_demos.json").read_text())["result"]
    recorded = json.loads((output_dir / "data" / "demos" / "meta" / "fbwm_env.json").read_text())
    assert recorded["scene"] == "narrow" and recorded["type"] == "r1lite_sim"
    assert recorded["demo_style"] == demos["demo_style"]
    # --episode_length caps the policy's envs, not the experts': their demos run to success, past the cap.
    assert {env["episode_length"] for env in results["config"]["env"].values()} == {24}
    assert demos["variety"]["steps"]["mean"] > 24
    report = (output_dir / "report.md").read_text()
    assert "Scene: narrow scene, OOD σ = 0.1 rad." in report.split("## Versions")[0]


def test_context_retrieval_rows_and_the_retrieved_goal_error(bench_run):
    from lerobot_fbwm.bench.studies.rows import ORACLE_ROWS

    output_dir, results = bench_run
    for name in ORACLE_ROWS:
        row = results["oracle"][f"{name}@context"]
        assert row["label"].endswith("[context retrieval]")
        assert row["ood"]["episodes"] == 2
    stage = json.loads((output_dir / "stages" / "oracle_context_ood.json").read_text())["result"]
    assert all(r["guidance"]["expert_retrieval"] == "context" for r in stage["rows"].values())
    retrieval = results["retrieval"]
    assert set(retrieval) >= {"latent", "context"} and retrieval["context_demos"] == 1
    assert retrieval["context_source"] == "observation.environment_state"
    for name in ("latent", "context"):
        entry = retrieval[name]
        assert entry["latents"] > 0
        # Narrow: the pads are fixed, so every expert frame shares the episode's goal.
        assert (
            entry["nearest_frame_goal_distance_m"] == 0.0 and entry["nearest_frame_other_goal_share"] == 0.0
        )
    assert "## Expert retrieval" in (output_dir / "report.md").read_text()


def test_results_json_has_every_method_with_intervals(bench_run):
    output_dir, results = bench_run
    saved = json.loads((output_dir / "results.json").read_text())
    assert saved["methods"].keys() == results["methods"].keys()
    expected = {"base", "std_guidance", "feedback_wm", "ours", "rollout_guidance", "mixed_bc", "filtered_bc"}
    assert set(saved["methods"]) == expected
    for method in saved["methods"].values():
        for setting in ("id", "ood"):
            entry = method[setting]
            assert entry["episodes"] == 2
            assert entry["rate"] == entry["successes"] / 2
            low, high = entry["ci95"]
            assert 0.0 <= low <= entry["rate"] <= high <= 1.0
    assert set(saved["seeds"]["validation"]).isdisjoint(saved["seeds"]["test"])
    tuned = saved["tuning"]["methods"]
    assert set(tuned) == {"std_guidance", "feedback_wm", "ours"}
    for tuning in tuned.values():
        assert len(tuning["grid"]) == 2  # strength 0 and one guided strength, one value for everything else
        assert tuning["grid"][0]["guidance_step"] == 0.0
        assert tuning["chosen"]["guidance_step"] == 0.1 and tuning["chosen"]["guidance_form"] == "step"
        assert isinstance(tuning["no_gain"], bool)
    assert set(tuned["std_guidance"]["grid"][0]) == {
        "guidance_step",
        "guided_denoising_steps",
        "validation_success",
    }
    assert tuned["std_guidance"]["chosen"]["action_aware_beta"] == 0.0
    # Each method is evaluated with its own settings; Rollout guidance with those of Std. guidance.
    for method, source in (
        ("std_guidance", "std_guidance"),
        ("rollout_guidance", "std_guidance"),
        ("ours", "ours"),
    ):
        stage = json.loads((output_dir / "stages" / f"eval_{method}_ood.json").read_text())["result"]
        assert stage["guidance"]["guidance_step"] == tuned[source]["chosen"]["guidance_step"]
        assert stage["guidance"]["guidance_form"] == "step"


def test_latent_mse_and_residual_are_consistent(bench_run):
    _, results = bench_run
    for kind in ("latent_mse", "latent_mse_one_step"):
        for setting in ("id", "ood"):
            mse = results[kind][setting]
            assert mse["steps"] > 0 and mse["open_loop"] > 0
            assert mse["reduction"] == pytest.approx(1 - mse["feedback"] / mse["open_loop"])
    # Same chunks for both kinds of error.
    assert results["latent_mse"]["ood"]["steps"] == results["latent_mse_one_step"]["ood"]["steps"]
    # The calibrated gain's one-step error on the same Base chunks, from their residuals offline: its
    # open-loop part is the observer's own; the gain was fitted on 2 unguided ID rollouts of their own.
    calibration = results["calibration"]
    assert calibration["source"] == "2 unguided rollouts in r1lite_sim/pick_place from seed 40000"
    assert calibration["num_latents"] >= 2
    for setting in ("id", "ood"):
        calibrated, one_step = (
            results["latent_mse_one_step_calibrated"][setting],
            results["latent_mse_one_step"][setting],
        )
        assert calibrated["steps"] == one_step["steps"]
        assert calibrated["open_loop"] == pytest.approx(one_step["open_loop"], rel=1e-4)
        assert calibrated["reduction"] == pytest.approx(1 - calibrated["feedback"] / calibrated["open_loop"])
        assert calibrated["gain_source"] == calibration["source"]
    residual = results["residual"]
    assert residual["norms"][0] == 0.0  # e_0 = 0 at the episode start
    assert residual["bound"] == pytest.approx(residual["gamma"] / residual["gain"])
    trajectory = results["trajectory"]
    assert len(trajectory["ground_truth"]) == len(trajectory["open_loop"]) + 1 == len(residual["norms"])
    assert (
        len(trajectory["open_loop_rollout"])
        == len(trajectory["feedback_rollout"])
        == len(trajectory["open_loop"])
    )
    latent_dim = len(results["controllability"]["weights"])
    assert all(len(z) == latent_dim for z in trajectory["ground_truth"])


def test_oracle_rows_have_success_paired_tests_and_diagnostics(bench_run):
    from lerobot_fbwm.bench.studies.oracle import STATE_COPY_TOLERANCE
    from lerobot_fbwm.bench.studies.rows import ORACLE_ROWS

    output_dir, results = bench_run
    setup = results["oracle_config"]
    assert setup["candidates"] == 3 and setup["episodes"] == 2
    assert setup["state_copy_max_deviation"] < STATE_COPY_TOLERANCE
    base = results["methods"]["base"]
    for split in ("id", "ood"):
        assert setup["base"][split]["outcomes"] == base[split]["outcomes"][:2]
    variant_rows = {
        f"{row}@{variant}" for row in ("rank_wm", "rank_wm_wide") for variant in ("online", "ensemble")
    }
    variant_rows |= {f"{row}@context" for row in ORACLE_ROWS}
    assert set(results["oracle"]) == set(ORACLE_ROWS) | variant_rows | {
        "rank_mc_oracle",
        "rank_mc_oracle_wide",
    }
    for name, row in results["oracle"].items():
        name = name.partition("@")[0]
        if name.startswith("rank_mc"):
            continue  # test_monte_carlo_rows_and_value_rows
        assert row["oracle"] == (ORACLE_ROWS[name].rank_by == "true")
        for split in ("id", "ood"):
            entry = row[split]
            assert entry["episodes"] == 2 and 0 <= entry["successes"] <= 2
            assert entry["rate"] == entry["successes"] / 2
            assert 0 <= entry["mcnemar_p_vs_base"] <= 1
            assert entry["won_vs_base"] + entry["lost_vs_base"] <= 2
        diagnostics = row["diagnostics"]
        assert diagnostics["decisions"] > 0
        # An untrained policy's 3 samples, or its sample and 2 noisy copies, always differ.
        assert diagnostics["candidate_spread"] > 0 and diagnostics["true_energy_spread"] >= 0
        assert diagnostics["spearman_within"] is None or -1 <= diagnostics["spearman_within"] <= 1
        assert 0 <= diagnostics["top1"] <= 1 and diagnostics["regret"] >= 0
        assert diagnostics["wm_error_policy"] > 0
        assert (diagnostics["wm_error_wide"] is not None) == ORACLE_ROWS[name].wide
        assert set(diagnostics["auroc_failure_energy"]) == {"mean_along_episode", "start"}
        assert "diagnostics_id" in row
    report = (output_dir / "report.md").read_text()
    assert "## Where can guidance win? The simulator as a perfect world model" in report
    for row in ORACLE_ROWS.values():
        assert row.label in report
    assert "[online-WM rounds]" in report and "[WM ensemble" in report


def test_monte_carlo_rows_and_value_rows(bench_run):
    from lerobot_fbwm.bench.studies.value_rows import VALUE_VARIANTS

    variants = {"mixed"}  # --value_variants
    from lerobot_fbwm.policy.modeling_fbwm import FeedbackGuidedDiffusionPolicy

    output_dir, results = bench_run
    mc = results["oracle_config"]["mc"]
    assert mc["episodes"] == 1 and mc["draws"] == 1
    for split in ("id", "ood"):
        check = mc["self_check"][split]
        assert check["exact"] and check["live_shape"]["max_action_deviation"] == 0.0
        # The rows kept while the stage ran (for a resume) went once its record was written.
        assert (output_dir / "stages" / f"oracle_mc_{split}.json").exists()
        assert not (output_dir / "stages" / f"oracle_mc_{split}.rows").exists()
    for name in ("rank_mc_oracle", "rank_mc_oracle_wide"):
        row = results["oracle"][name]
        assert row["oracle"] is True
        assert row["ood"]["episodes"] == 1 and 0 <= row["ood"]["mcnemar_p_vs_base"] <= 1
        found = row["diagnostics"]
        assert found["decisions"] > 0 and found["seconds_per_episode"] > 0
        assert 0 <= found["all_succeed"] <= found["some_succeed"] <= 1
        assert 0 <= found["not_candidate_0"] <= 1
    value = results["value"]
    rollouts = value["rollouts"]
    assert rollouts["id"]["seeds"] == [70000, 70001] and rollouts["ood"]["seeds"] == [75000, 75001]
    assert set(value["variants"]) == variants and variants < set(VALUE_VARIANTS)
    assert value["variants"]["mixed"]["rollout_episodes"] == 4  # 2 ID + 2 OOD rollouts
    # The rollouts carry LeRobot's per-frame success label, consistent with their outcomes.
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_fbwm.policy.value import SUCCESS_KEY, EpisodeOutcomes

    for part in rollouts.values():
        recorded = LeRobotDataset(part["repo_id"], root=part["root"])
        assert SUCCESS_KEY in recorded.meta.features
        columns = recorded.hf_dataset.select_columns(["episode_index", "index", SUCCESS_KEY])
        outcomes = EpisodeOutcomes.from_columns(
            columns["episode_index"], columns["index"], columns[SUCCESS_KEY]
        )
        assert int(outcomes.succeeded.sum()) == part["successes"]
    for variant in value["variants"].values():
        policy = FeedbackGuidedDiffusionPolicy.from_pretrained(variant["checkpoint"])
        assert policy.value is not None and not policy.expert_memory.is_empty
        for split in ("id", "ood"):
            held = variant["held_out"][split]
            # The value's held-out episodes are Base's test episodes: the same policy, the same outcomes.
            assert [int(s) for s in held["successes"]] == results["methods"]["base"][split]["outcomes"]
            assert 0 <= held["calibration"]["brier"] <= 1 and held["calibration"]["count"] > 0
    rows = value["rows"]
    expected = {
        f"{row}@{variant}"
        for row in (
            "rank_value",
            "rank_value_wide",
            "rank_value_h2",
            "ours_value",
            "filtered_bc",
            "rollout_guidance",
        )
        for variant in variants
    }
    assert set(rows) == expected
    assert rows["rank_value@mixed"]["guidance"]["energy"] == "value"
    assert rows["rank_value_wide@mixed"]["guidance"]["candidate_noise"] > 0
    assert rows["rank_value_h2@mixed"]["guidance"]["value_horizon_chunks"] == 2
    assert rows["rank_value@mixed"]["guidance"]["value_horizon_chunks"] == 0
    assert rows["ours_value@mixed"]["tuning"]["chosen"]["guidance_form"] == "step"
    oracle_rows = value["oracle_rows"]
    assert set(oracle_rows) == {f"rank_value_oracle@{variant}" for variant in variants}
    assert oracle_rows["rank_value_oracle@mixed"]["guidance"]["energy"] == "value"
    for row in [*rows.values(), *oracle_rows.values()]:
        for split in ("id", "ood"):
            assert row[split]["episodes"] == 2 and 0 <= row[split]["mcnemar_p_vs_base"] <= 1
    assert oracle_rows["rank_value_oracle@mixed"]["diagnostics_ood"]["decisions"] > 0
    report = (output_dir / "report.md").read_text()
    assert "## Guiding toward success: the Monte-Carlo oracle and a learned value" in report
    assert "Filtered BC on the value's rollouts [rollouts from ID and perturbed starts]" in report
    assert "Learned value realises ≥ half of the MC own-sample headroom" in report
    assert "learned value of the true next latent (oracle) [rollouts from ID and perturbed starts]" in report


def test_world_model_variants_have_their_own_checkpoints(bench_run):
    from lerobot_fbwm.policy.modeling_fbwm import FeedbackGuidedDiffusionPolicy

    output_dir, results = bench_run
    variants = results["wm_variants"]
    online, ensemble = variants["online"], variants["ensemble"]
    (round_one,) = online["rounds"]
    assert round_one["rollouts"]["episodes"] == 2 and round_one["wm_error_before"] > 0
    assert online["guidance"]["num_candidates"] == 3 and online["guidance"]["candidate_noise"] > 0
    tuned = FeedbackGuidedDiffusionPolicy.from_pretrained(online["checkpoint"])
    members = FeedbackGuidedDiffusionPolicy.from_pretrained(ensemble["checkpoint"])
    assert tuned.config.wm_ensemble_size == 1 and members.config.wm_ensemble_size == 2
    assert ensemble["disagreement_gate"] == 2.0 and ensemble["calibration"]["num_latents"] > 0
    # Their rows ran with their own checkpoint and the ensemble's penalty and gate.
    stage = json.loads((output_dir / "stages" / "oracle_ensemble_ood.json").read_text())["result"]
    assert set(stage["rows"]) == {"rank_wm", "rank_wm_wide"}


def test_world_model_data_is_appended_and_kept_from_the_policy(bench_run):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_fbwm.policy.modeling_fbwm import FeedbackGuidedDiffusionPolicy

    output_dir, _ = bench_run
    stages = output_dir / "stages"
    demos = json.loads((stages / "collect_demos.json").read_text())["result"]
    world_model = json.loads((stages / "collect_wm_data.json").read_text())["result"]
    merged = json.loads((stages / "merge_wm_data.json").read_text())["result"]
    assert world_model["episodes"] == 2 and len(world_model["action_noise_std"]) == 7
    assert all(s > 0 for s in world_model["action_noise_std"])
    assert merged["world_model_only_from_episode"] == demos["kept"] == 2
    dataset = LeRobotDataset(merged["repo_id"], root=merged["root"])
    assert dataset.num_episodes == 4
    checkpoint = json.loads((stages / "train_fbwm.json").read_text())["result"]
    policy = FeedbackGuidedDiffusionPolicy.from_pretrained(checkpoint)
    assert policy.config.world_model_only_from_episode == 2
    demo_frames = sum(dataset.meta.episodes[i]["length"] for i in range(2))
    assert len(policy.expert_memory) == demo_frames < dataset.num_frames


def test_report_and_plots_written(bench_run):
    output_dir, results = bench_run
    for name in PLOTS:
        data = (output_dir / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5_000, name
    report = (output_dir / "report.md").read_text()
    assert results["command"] in report
    saved = json.loads((output_dir / "results.json").read_text())
    assert saved["analysis"] == "Two demos and two training steps cannot make a policy."
    assert "Filtered BC" in report and "Rollout guidance" in report
    for name in PLOTS:
        assert f"]({name})" in report


def test_guidance_diagnostics_are_recorded_for_every_guided_method(bench_run):
    import math

    output_dir, results = bench_run
    saved = json.loads((output_dir / "results.json").read_text())
    diagnostics = saved["diagnostics"]
    assert diagnostics["test_episodes"] == 2 and "same noise" in diagnostics["probe"]
    assert set(diagnostics["methods"]) == GUIDED  # unguided methods have nothing to diagnose
    for entry in diagnostics["methods"].values():
        for setting in ("id", "ood"):
            chunk, sampler = entry[setting]["first_chunk"], entry[setting]["sampler"]
            assert chunk["episodes"] == 2
            for key in ("action_change", "action_change_physical", "energy_guided", "energy_unguided"):
                assert math.isfinite(chunk[key]) and chunk[key] >= 0, key
            assert chunk["energy_ratio"] == pytest.approx(chunk["energy_guided"] / chunk["energy_unguided"])
            assert 0.0 <= sampler["clip_fraction"] <= 1.0
            assert 0.0 <= sampler["step_size"] <= 0.1 + 1e-6  # eta, accumulated in float32
            assert math.isfinite(sampler["nearest_distance"]) and sampler["nearest_distance"] >= 0
            # No gate configured, and the step form adds no noise-relative guidance term.
            assert entry[setting]["gate_quantile"] is None and sampler["gate_active"] is None
            assert sampler["guidance_to_eps_ratio"] is None
        rho = entry["residual_autocorrelation"]
        if rho is not None:
            assert rho["dims"] == len(saved["controllability"]["weights"]) == len(rho["values"])
            assert all(math.isfinite(v) for v in rho["values"]) and 0.0 <= rho["persistent_fraction"] <= 1.0
            assert rho["min"] <= rho["mean"] <= rho["max"]
    report = (output_dir / "report.md").read_text()
    assert "## Guidance diagnostics" in report and "Nearest-expert distance of the observed latents" in report
    assert "| + Action-aware (ours) | OOD |" in report
    assert "](validation_success.png)" in report
    # Visited states for every method, Base included: positive, finite distances from the episodes.
    own = saved["own_rollouts"]
    assert set(own) == set(saved["methods"])
    for entry in own.values():
        for split in ("id", "ood"):
            assert math.isfinite(entry[split]["visited_distance"]) and entry[split]["visited_distance"] > 0
            assert math.isfinite(entry[split]["one_step_mse"]) and entry[split]["one_step_mse"] >= 0
    # Base's row is the latent-MSE table's one-step number.
    assert own["base"]["ood"]["one_step_mse"] == saved["latent_mse_one_step"]["ood"]["open_loop"]
    # Every episode is classified by the phase it reached; successes count as "success".
    for key, entry in own.items():
        for split in ("id", "ood"):
            phases = entry[split]["phases"]
            assert sum(phases.values()) == 2
            assert phases.get("success", 0) == saved["methods"][key][split]["successes"]
    assert "Where each method's test episodes stopped" in report
    assert "Along each method's own test rollouts" in report and "| Base |" in report
    # The rollout reduction comes with what white residuals would give over the same chunks.
    for split in ("id", "ood"):
        entry = saved["latent_mse"][split]
        assert sum(entry["chunks_per_episode"]) == entry["steps"] and len(entry["chunks_per_episode"]) == 2
        assert 0.0 < entry["white_residual_reduction"] < 1.0
    assert "White-residual reference" in report


def test_rollout_baselines_warm_start_from_base_and_guide_towards_demos(bench_run):
    from safetensors import safe_open

    output_dir, _ = bench_run
    base = output_dir / "train" / "fbwm" / "checkpoints" / "last" / "pretrained_model"
    for name, frozen in (("mixed_bc", False), ("filtered_bc", False), ("rollout_guidance", True)):
        checkpoint = output_dir / "train" / name / "checkpoints" / "last" / "pretrained_model"
        config = json.loads((checkpoint / "config.json").read_text())
        assert config["base_policy_path"] == str(base) and config["load_base_world_model"] is True
        assert config["freeze_base_policy"] is frozen
    demos = json.loads((output_dir / "stages" / "collect_demos.json").read_text())["result"]
    memory = output_dir / "train" / "rollout_guidance" / "checkpoints" / "last" / "pretrained_model"
    with safe_open(str(memory / "expert_memory.safetensors"), framework="pt") as handle:
        assert handle.metadata()["dataset_repo_id"] == demos["repo_id"]
        assert int(handle.metadata()["num_episodes"]) == demos["kept"]


def test_methods_share_the_diffusion_noise_on_the_same_starts(bench_run):
    """Common random numbers: strength-0 guidance reproduces the unguided rollouts exactly (both forms)."""
    import numpy as np

    from lerobot_fbwm.bench.pipeline import make_env_config
    from lerobot_fbwm.sim.rollouts import PolicyEvaluator

    output_dir, _ = bench_run
    checkpoint = output_dir / "train" / "fbwm" / "checkpoints" / "last" / "pretrained_model"
    evaluator = PolicyEvaluator(checkpoint, {"ood": make_env_config("r1lite_pick_place", 0.1)}, 2)
    try:
        seeds = [20_000, 20_001]
        off = evaluator.evaluate("ood", seeds, {"guidance": "off"})
        runs = {
            (form, strength): evaluator.evaluate(
                "ood", seeds, {"guidance": "feedback", "guidance_form": form, field: strength}
            )
            for form, field, strong in (("score", "guidance_scale", 50.0), ("step", "guidance_step", 0.3))
            for strength in (0.0, strong)
        }
    finally:
        evaluator.close()
    key = "open_loop_rollout_mse"

    def same(a, b) -> bool:
        return all(np.array_equal(x, y) for x, y in zip(a.latent_mse[key], b.latent_mse[key], strict=True))

    assert same(off, runs[("score", 0.0)]) and same(off, runs[("step", 0.0)])
    assert not same(off, runs[("score", 50.0)]) and not same(off, runs[("step", 0.3)])


def test_rerun_skips_finished_stages(bench_run, capsys):
    output_dir, results = bench_run
    again = run_bench([*TINY, f"--output_dir={output_dir}"])
    out = capsys.readouterr().out
    # Every stage of the declared plan (its length is the progress total) comes from the cache.
    total = int(re.search(r"\[stage 1/(\d+)\]", out).group(1))
    assert not re.search(r"\] \S+: running", out) and out.count("done earlier, skipped") == total
    assert again["methods"] == results["methods"]


def test_first_chunk_probe_is_exactly_zero_unguided_and_scales_to_physical_units(bench_run):
    import torch
    from lerobot.utils.constants import ACTION

    from lerobot_fbwm.bench.pipeline import make_env_config
    from lerobot_fbwm.sim.rollouts import PolicyEvaluator

    output_dir, _ = bench_run
    checkpoint = output_dir / "train" / "fbwm" / "checkpoints" / "last" / "pretrained_model"
    evaluator = PolicyEvaluator(checkpoint, {"ood": make_env_config("r1lite_pick_place", 0.1)}, 2)
    seeds = [20_000, 20_001, 20_002]  # a partial last batch: padding must not count
    base = {"guidance": "feedback", "guidance_form": "step"}
    try:
        zero = evaluator.first_chunk_probe("ood", seeds, {**base, "guidance_step": 0.0})
        strong = evaluator.first_chunk_probe("ood", seeds, {**base, "guidance_step": 0.3})
        stats = next(s.stats[ACTION] for s in evaluator.postprocessor.steps if getattr(s, "stats", None))
        assert evaluator.policy.config.guidance_step == 0.3  # the probe leaves the evaluated settings on
    finally:
        evaluator.close()
    assert zero["episodes"] == 3
    assert zero["action_change"] == zero["action_change_physical"] == 0.0  # strength 0 is bit for bit
    assert zero["energy_ratio"] == pytest.approx(1.0)
    assert strong["action_change"] > 0
    assert strong["energy_unguided"] == pytest.approx(zero["energy_unguided"])  # same noise, same starts
    # MIN_MAX actions: a physical change is the normalised one times half the demo range per dimension.
    half_range = (torch.as_tensor(stats["max"]) - torch.as_tensor(stats["min"])).float() / 2
    assert (
        float(half_range.min()) * strong["action_change"] - 1e-6
        <= strong["action_change_physical"]
        <= float(half_range.max()) * strong["action_change"] + 1e-6
    )


def test_calibrate_takes_the_gate_and_the_gain_from_the_policys_own_unguided_rollouts(
    bench_run, tmp_path, capsys
):
    import torch

    from lerobot_fbwm.policy.feedback_gain import calibrate_gain
    from lerobot_fbwm.policy.modeling_fbwm import FeedbackGuidedDiffusionPolicy
    from lerobot_fbwm.scripts import calibrate
    from lerobot_fbwm.sim.envs.configs import R1LiteSimEnvConfig
    from lerobot_fbwm.sim.rollouts import PolicyEvaluator
    from tests.fbwm_helpers import run_cli

    output_dir, _ = bench_run
    base = output_dir / "train" / "fbwm" / "checkpoints" / "last" / "pretrained_model"
    demos = json.loads((output_dir / "stages" / "collect_demos.json").read_text())["result"]
    gated = tmp_path / "gated"
    argv = [
        "lerobot-fbwm-calibrate",
        f"--policy.path={base}",
        f"--dataset.repo_id={demos['repo_id']}",
        f"--dataset.root={demos['root']}",
        f"--output_dir={gated}",
        "--rollout_env.type=r1lite_sim",
        "--rollout_env.task=pick_place",
        "--rollout_env.action_mode=absolute",  # as the bench trains it
        "--rollout_env.episode_length=20",
        "--rollout_first_seed=30000",
        "--rollout_episodes=2",
        "--rollout_batch_size=2",
    ]
    # The bench already refitted its checkpoint on rollouts: the demo-only reference is rebuilt here.
    demo_only = tmp_path / "demo_only"
    run_cli(calibrate.main, [*argv[:4], f"--output_dir={demo_only}"])
    run_cli(calibrate.main, argv)
    printed = capsys.readouterr().out
    assert "fbwm OOD gate: 6 latents from 2 unguided rollouts in r1lite_sim/pick_place" in printed
    assert "fbwm feedback gain: fed back on" in printed
    from_demos = FeedbackGuidedDiffusionPolicy.from_pretrained(demo_only).expert_memory
    memory = FeedbackGuidedDiffusionPolicy.from_pretrained(gated).expert_memory
    assert torch.allclose(memory.latents, from_demos.latents, atol=1e-5)  # the memory itself is unchanged
    # Two 20-step episodes the 2-step policy cannot finish: chunk starts at steps 0, 8 and 16 of each.
    assert memory.gate_distances.numel() == 6 and from_demos.gate_distances.numel() != 6
    assert memory.metadata["gate_source"].startswith("2 unguided rollouts in r1lite_sim/pick_place")
    assert memory.metadata["gain_source"] == memory.metadata["gate_source"]
    assert from_demos.metadata["gate_source"].startswith("held-out demo frames")
    assert from_demos.metadata["gain_source"].startswith("demo residuals")
    assert (memory.gate_distances > 0).all() and torch.equal(
        memory.gate_distances, memory.gate_distances.sort().values
    )
    # The gate fires on at most 1 - q of the very states it was calibrated on.
    threshold = memory.gate_threshold(0.8)
    assert (memory.gate_distances > threshold).float().mean() <= 0.2 + 1e-6
    # The gain is the one fitted on those rollouts' residuals: the same seeds rolled out again (the
    # evaluator seeds the noise per batch) give two residuals d_0, d_1 per episode and the same fit.
    env = R1LiteSimEnvConfig(task="pick_place", action_mode="absolute", episode_length=20)
    evaluator = PolicyEvaluator(gated, {"id": env}, batch_size=2)
    try:
        latents, chains = evaluator.observed_rollouts("id", [30000, 30001])
    finally:
        evaluator.close()
    assert latents.shape[0] == 6 and [tuple(c.shape) for c in chains] == [(2, latents.shape[1])] * 2
    refit = calibrate_gain(chains)
    assert torch.allclose(memory.residual_autocorrelation, refit["rho"], atol=1e-4)
    assert torch.allclose(memory.feedback_gain_dt, refit["scaled_gain"], atol=1e-4)
    with pytest.raises(Exception) as refused:  # noqa: B017  (draccus wraps __post_init__'s ValueError)
        run_cli(calibrate.main, [*argv[:-2], "--rollout_episodes=0"])
    assert "--rollout_episodes must be at least 1, got 0" in str(refused.value.__cause__ or refused.value)
