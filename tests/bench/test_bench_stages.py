"""The bench's stage cache (bench/stages.py): a record is read back only for the inputs it was computed
from; a changed input re-runs its stage and everything downstream and says why; a stage reads only the
preset fields it declares. No policy, no env: stages of constructed functions."""

from __future__ import annotations

import contextlib
import json
from dataclasses import dataclass

import pytest

from lerobot_fbwm.bench.pipeline import Benchmark
from lerobot_fbwm.bench.presets import PRESETS
from lerobot_fbwm.bench.stages import SCRATCH_HASH_FILE, PresetView, Stage, StageRunner


@dataclass
class _Preset:
    episodes: int = 2
    grid: tuple = (0.0, 0.1)
    steps: int = 10


class _Chain:
    """collect -> train -> tune -> evaluate, each counting its calls; train reads ``steps``, tune ``grid``,
    evaluate ``episodes`` (and the tuning)."""

    def __init__(self) -> None:
        self.calls: list[str] = []
        self.preset = _Preset()

    def _call(self, name: str, value):
        self.calls.append(name)
        return value

    def stages(self) -> list[Stage]:
        return [
            Stage("collect", lambda r: self._call("collect", {"root": "data"})),
            Stage(
                "train", lambda r: self._call("train", f"ckpt-{self.preset.steps}"), ("steps",), ("collect",)
            ),
            Stage(
                "tune", lambda r: self._call("tune", {"chosen": max(self.preset.grid)}), ("grid",), ("train",)
            ),
            Stage(
                "evaluate",
                lambda r: self._call("evaluate", [r["tune"]["chosen"]] * self.preset.episodes),
                ("episodes",),
                ("train", "tune"),
            ),
        ]

    def run(self, tmp_path, context=None, **changes) -> dict:
        self.preset = _Preset(**changes)
        self.calls = []
        full = self.preset

        @contextlib.contextmanager
        def reading(view):
            self.preset = view
            try:
                yield
            finally:
                self.preset = full

        return StageRunner(tmp_path, self.stages(), context or {"env": "id"}, full, reading).run_all()


def test_an_unchanged_rerun_reads_every_record_back(tmp_path):
    chain = _Chain()
    first = chain.run(tmp_path)
    assert chain.calls == ["collect", "train", "tune", "evaluate"]
    assert chain.run(tmp_path) == first and chain.calls == []
    record = json.loads((tmp_path / "stages" / "evaluate.json").read_text())
    assert record["inputs"]["episodes"] == 2 and set(record["inputs"]) == {
        "context",
        "episodes",
        "stage:train",
        "stage:tune",
    }
    assert len(record["inputs_hash"]) == 64


def test_a_changed_field_reruns_its_stage_and_everything_downstream_and_says_why(tmp_path, capsys):
    chain = _Chain()
    chain.run(tmp_path)
    capsys.readouterr()
    found = chain.run(tmp_path, grid=(0.0, 0.3), episodes=3)
    assert chain.calls == ["tune", "evaluate"]
    assert found["evaluate"] == [0.3, 0.3, 0.3]
    out = capsys.readouterr().out
    assert "[stage 1/4] collect: done earlier, skipped" in out
    assert "[stage 2/4] train: done earlier, skipped" in out
    assert "[stage 3/4] tune: inputs changed (grid), re-running" in out
    assert "[stage 4/4] evaluate: inputs changed (episodes, tune), re-running" in out
    assert "inputs changed (grid), re-running" in (tmp_path / "stage_log.txt").read_text()
    # Only the evaluation's own field: the tuning is read back.
    chain.run(tmp_path, grid=(0.0, 0.3), episodes=4)
    assert chain.calls == ["evaluate"]
    # A changed context (the env config) re-runs everything.
    chain.run(tmp_path, grid=(0.0, 0.3), episodes=4, context={"env": "scene=wide"})
    assert chain.calls == ["collect", "train", "tune", "evaluate"]


def test_a_downstream_stage_follows_a_recomputed_upstream_even_with_the_same_result(tmp_path, capsys):
    chain = _Chain()
    chain.run(tmp_path)
    (tmp_path / "stages" / "train.json").unlink()  # deleting a record recomputes it
    capsys.readouterr()
    chain.run(tmp_path)
    # The checkpoint path reads the same, but the weights behind it are new: what reads it re-runs.
    assert chain.calls == ["train", "tune", "evaluate"]
    assert "tune: inputs changed (train), re-running" in capsys.readouterr().out


def test_a_record_without_inputs_is_kept_with_a_warning_and_checked_from_then_on(tmp_path, capsys):
    chain = _Chain()
    chain.run(tmp_path)
    for path in (tmp_path / "stages").glob("*.json"):  # what the bench cached before input hashes
        record = json.loads(path.read_text())
        path.write_text(json.dumps({k: record[k] for k in ("result", "seconds", "schema_version")}))
    capsys.readouterr()
    chain.run(tmp_path)
    assert chain.calls == []
    out = capsys.readouterr().out
    assert out.count("cached before its inputs were recorded; kept") == 4 and "delete " in out
    assert all("inputs_hash" in json.loads(p.read_text()) for p in (tmp_path / "stages").glob("*.json"))
    chain.run(tmp_path, episodes=5)
    assert chain.calls == ["evaluate"]


def test_kept_partial_work_of_other_inputs_is_removed(tmp_path, capsys):
    scratch = tmp_path / "stages" / "mc.rows"
    seen = []

    def run(fn, **changes) -> None:
        stage = Stage("mc", fn, ("episodes",), scratch=scratch)
        StageRunner(tmp_path, [stage], {}, _Preset(**changes)).run_all()

    def cut_off(r):
        (scratch / "row.json").write_text("{}")
        raise KeyboardInterrupt

    def finish(r):
        seen.append(sorted(p.name for p in scratch.iterdir()))

    with pytest.raises(KeyboardInterrupt):
        run(cut_off)
    run(finish)  # resumed with the same inputs: the kept row stays, and goes with the record
    assert seen == [[SCRATCH_HASH_FILE, "row.json"]] and not scratch.exists()
    (tmp_path / "stages" / "mc.json").unlink()
    with pytest.raises(KeyboardInterrupt):
        run(cut_off)
    capsys.readouterr()
    run(finish, episodes=3)  # resumed with other inputs: the row is discarded
    assert seen[-1] == [SCRATCH_HASH_FILE]
    assert "is for other inputs; removed" in capsys.readouterr().out
    # Kept rows from before inputs were recorded (no marker) are resumed from.
    (tmp_path / "stages" / "mc.json").unlink()
    scratch.mkdir()
    (scratch / "row.json").write_text("{}")
    run(finish, episodes=3)
    assert seen[-1] == [SCRATCH_HASH_FILE, "row.json"]
    assert "predates recorded inputs; resumed from it" in capsys.readouterr().out


def test_a_stage_reads_only_its_declared_fields_and_upstream_results(tmp_path):
    view = PresetView(_Preset(), ("episodes",), "evaluate")
    assert view.episodes == 2
    with pytest.raises(
        AttributeError, match="Stage evaluate reads preset field 'steps', which it does not declare"
    ):
        view.steps  # noqa: B018
    with pytest.raises(ValueError, match=r"Stage b reads \['c'\], which do not run before it"):
        StageRunner(tmp_path, [Stage("b", lambda r: 1, after=("c",)), Stage("c", lambda r: 2)])
    with pytest.raises(ValueError, match="declared twice"):
        StageRunner(tmp_path, [Stage("a", lambda r: 1), Stage("a", lambda r: 2)])
    # A disabled stage is out of the plan, and may not be read.
    runner = StageRunner(tmp_path, [Stage("a", lambda r: 1, enabled=False), Stage("b", lambda r: 2)])
    assert runner.plan == ["b"] and runner.total == 1


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_bench_stage_reads_stages_that_run_before_it(name, tmp_path):
    # Every option on: the declared list is checked when the runner is built (StageRunner).
    preset = PRESETS[name].with_overrides(
        wm_data_episodes=2,
        online_rounds=1,
        ensemble_members=2,
        value_episodes=2,
        rollout_baselines=True,
        oracle_retrievals=["context"],
    )
    bench = Benchmark("r1lite_pick_place", name, preset, tmp_path, "test", progress=False)
    plan = bench.stage_plan()
    assert len(plan) == len(set(plan)) and plan[0] == "collect_demos" and plan[-1].startswith("eval_")
    assert {
        "merge_wm_data",
        "online_wm",
        "train_wm_ensemble",
        "oracle_context_ood",
        "retrieval_goal_error",
    } <= set(plan)
    off = PRESETS[name].with_overrides(mc_oracle=False, rollout_baselines=False, value_episodes=0)
    fewer = Benchmark("r1lite_pick_place", name, off, tmp_path / "off", "test", progress=False).stage_plan()
    assert not {"oracle_mc_id", "record_rollouts", "record_value_rollouts"} & set(fewer)
