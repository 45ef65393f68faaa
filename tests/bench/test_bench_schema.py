"""results.json's declared shape (bench/schema.py): the committed reports in the current schema and
re-rendered with the same tables, the converter, the refusal of older results and cached stages, and the
bench's declared stage plan."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest

from lerobot_fbwm.bench import schema
from lerobot_fbwm.bench.pipeline import Benchmark
from lerobot_fbwm.bench.presets import PRESETS
from lerobot_fbwm.bench.report import write_report
from lerobot_fbwm.bench.stages import Stage, StageRunner

RESULTS = Path(__file__).resolve().parents[2] / "docs" / "results"
COMMITTED = sorted(RESULTS.glob("*/results.json"))
# Reports whose report.md the current renderer wrote (the older ones predate the rollout-MSE target's
# white-residual reference, so their target row reads as it was then).
RERENDERED = (
    "regime_fetch_pick_place",
    "regime_fetch_pick_place_images",
    "regime_fetch_pick_place_value",
    "regime_r1lite_pick_place_value",
    "regime_r1lite_two_stage",
)


def tables(markdown: str) -> list[str]:
    """The markdown tables of a report, each as its lines joined."""
    found, current = [], []
    for line in [*markdown.splitlines(), ""]:
        if line.startswith("|"):
            current.append(line)
        elif current:
            found.append("\n".join(current))
            current = []
    return found


def test_every_committed_report_is_in_the_current_schema():
    assert len(COMMITTED) >= 2
    for path in COMMITTED:
        raw = json.loads(path.read_text())
        if schema.is_aggregate(raw):  # a --train_seeds run: the aggregate and each seed's own run
            found = schema.check_aggregate(raw, str(path))
            for seed_dir in found["seed_dirs"].values():
                schema.load_results(path.parent / seed_dir / "results.json")
            continue
        results = schema.load_results(path)
        assert results["schema_version"] == schema.SCHEMA_VERSION, path


@pytest.mark.parametrize("name", RERENDERED)
def test_a_committed_report_rerenders_with_the_same_tables(name, tmp_path):
    results = schema.load_results(RESULTS / name / "results.json")
    written = write_report(results, tmp_path)
    committed = tables((RESULTS / name / "report.md").read_text())
    assert len(committed) > 10
    assert tables(written["report"].read_text()) == committed


def _version_one(results: dict) -> dict:
    """What the bench wrote before results.json was versioned: the same keys, later stages' absent."""
    old = copy.deepcopy(results)
    for key in ("schema_version", "value", "wm_variants", "analysis", "regime"):
        old.pop(key)
    old["oracle_config"].pop("mc")
    return old


def test_upgrade_fills_what_was_not_measured_and_keeps_every_measured_value():
    current = schema.load_results(RESULTS / RERENDERED[0] / "results.json")
    old = _version_one(current)
    upgraded = schema.upgrade(old)
    assert upgraded["schema_version"] == schema.SCHEMA_VERSION
    assert upgraded["value"] is None and upgraded["wm_variants"] is None and upgraded["regime"] is None
    assert upgraded["oracle_config"]["mc"] is None
    kept = {k: v for k, v in upgraded.items() if k in old}
    kept["oracle_config"] = {k: v for k, v in kept["oracle_config"].items() if k != "mc"}
    assert kept == old
    assert schema.upgrade(upgraded) == upgraded  # the current version is left as it is


def test_the_renderer_refuses_older_results_and_names_the_converter(tmp_path):
    old = _version_one(schema.load_results(RESULTS / RERENDERED[0] / "results.json"))
    with pytest.raises(schema.SchemaError, match="--upgrade"):
        write_report(old, tmp_path)
    incomplete = schema.upgrade(old)
    del incomplete["oracle_config"]["mc"]
    with pytest.raises(schema.SchemaError, match=r"oracle_config\.mc"):
        schema.check_results(incomplete)


def test_the_converter_command_upgrades_files_in_place(tmp_path, capsys):
    path = tmp_path / "results.json"
    path.write_text(json.dumps(_version_one(schema.load_results(RESULTS / RERENDERED[0] / "results.json"))))
    assert schema.main([str(path)]) == 1  # a check without --upgrade refuses version 1
    assert schema.main(["--upgrade", str(path)]) == 0
    assert "schema version 1 -> 2" in capsys.readouterr().out
    assert schema.load_results(path)["schema_version"] == schema.SCHEMA_VERSION


def _evaluation_stage() -> dict:
    return {
        key: None
        for key in schema.EvaluationStage.__required_keys__
        if key not in ("summary", "latent_mse", "latent_mse_one_step", "controllability", "guidance")
    } | {
        "summary": {"successes": 0, "episodes": 0, "rate": 0.0, "ci95": [0.0, 1.0], "outcomes": []},
        "latent_mse": {},
        "latent_mse_one_step": {},
        "controllability": [],
        "guidance": {},
    }


def test_a_stage_cached_by_an_older_bench_is_refused_with_how_to_rerun_it(tmp_path):
    stage = Stage("eval_base_id", lambda r: pytest.fail("a cached stage does not run"))
    runner = StageRunner(tmp_path, [stage])
    stale = _evaluation_stage()
    del stale["visited_distance"]  # what an evaluation cached before that key existed holds
    (runner.dir / "eval_base_id.json").write_text(json.dumps({"result": stale, "seconds": 1.0}))
    with pytest.raises(schema.SchemaError, match=r"visited_distance.*delete .*eval_base_id\.json"):
        runner.run(stage)


def test_a_complete_unversioned_stage_is_read_and_new_stages_are_versioned(tmp_path):
    stages = [
        Stage("eval_base_id", lambda r: pytest.fail("a cached stage does not run")),
        Stage("train_fbwm", lambda r: "checkpoint"),
    ]
    runner = StageRunner(tmp_path, stages)
    complete = _evaluation_stage()
    (runner.dir / "eval_base_id.json").write_text(json.dumps({"result": complete, "seconds": 1.0}))
    assert runner.run_all() == {"eval_base_id": complete, "train_fbwm": "checkpoint"}
    record = json.loads((runner.dir / "train_fbwm.json").read_text())
    assert record["schema_version"] == schema.SCHEMA_VERSION


def test_a_stage_scratch_folder_outlives_a_failed_run_and_goes_with_the_record(tmp_path):
    # A Monte-Carlo stage keeps its finished rows in a scratch folder: a run cut off keeps them for the
    # resume, and once the stage's record exists they go, so that deleting the record recomputes it.
    scratch = tmp_path / "stages" / "oracle_mc_id.rows"

    def cut_off(upstream) -> None:
        (scratch / "rank_mc_oracle.json").write_text("{}")
        raise KeyboardInterrupt

    def resume(upstream) -> dict:
        assert (scratch / "rank_mc_oracle.json").exists()  # the same inputs: the kept row is kept
        return {"rows": 2}

    with pytest.raises(KeyboardInterrupt):
        StageRunner(tmp_path, [Stage("oracle_mc_id", cut_off, scratch=scratch)]).run_all()
    assert (scratch / "rank_mc_oracle.json").exists()
    assert not (tmp_path / "stages" / "oracle_mc_id.json").exists()
    resumed = StageRunner(tmp_path, [Stage("oracle_mc_id", resume, scratch=scratch)])
    assert resumed.run_all() == {"oracle_mc_id": {"rows": 2}}
    assert not scratch.exists()
    assert json.loads((resumed.dir / "oracle_mc_id.json").read_text())["result"] == {"rows": 2}


def test_the_progress_total_is_the_declared_plan(tmp_path):
    for name, preset in PRESETS.items():
        bench = Benchmark("fetch_pick_place", name, preset, tmp_path / name, "test", progress=False)
        plan = bench.stage_plan()
        declared = [s.name for s in bench.declared_stages() if s.enabled]
        assert bench.stages.total == len(plan) and plan == declared and plan[0] == "collect_demos"
