"""``lerobot-fbwm-bench --train_seeds``: one complete run per training seed in ``seed_<k>/`` (each
``lerobot-train --seed=k``), resumed per seed, and the aggregate at the top. The end-to-end tests share
one seconds-scale bench: first ``--train_seeds=[0]``, then ``--train_seeds=[0,1]`` in the same directory;
a copy of its seed-0 run is re-run with other test episodes and another tuning grid (the stage cache)."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

from lerobot_fbwm.bench.cli import parse_config, run_bench
from lerobot_fbwm.bench.presets import PRESETS
from lerobot_fbwm.bench.training import seeded_args, training_seed
from lerobot_fbwm.bench.training_runs import train_args
from tests.fbwm_helpers import TINY_BENCH

# The pipeline test's tiny bench without the stages that do not change with the seed: no rollout
# baselines, world-model data, online rounds, ensemble or value rows; decomposition and Monte-Carlo rows
# on the first test episode.
SMALL = [
    *TINY_BENCH,
    "--rollout_baselines=false",
    "--oracle_candidates=2",
    "--oracle_episodes=1",
    "--value_episodes=0",
    "--mc_episodes=1",
    "--mc_horizon_chunks=1",
    "--progress=false",
]


# ------------------------------------------------------------------------------------ flags, no training
def _refusal(argv: list[str]) -> str:
    """Why a config is refused (draccus wraps __post_init__'s ValueError in its ParsingError)."""
    with pytest.raises(Exception) as info:  # noqa: B017
        parse_config(argv)
    cause = info.value if isinstance(info.value, ValueError) else info.value.__cause__
    assert isinstance(cause, ValueError), info.value
    return str(cause)


def test_train_seeds_flag_parses_and_refuses_bad_lists(tmp_path):
    cfg = parse_config([f"--output_dir={tmp_path}", "--train_seeds=[0,1,2]"])
    assert cfg.train_seeds == [0, 1, 2] and cfg.resolved_preset().train_seed is None
    assert parse_config([f"--output_dir={tmp_path}"]).train_seeds is None
    for bad in ("[0,0]", "[]", "[-1]"):
        assert "distinct seeds" in _refusal([f"--output_dir={tmp_path}", f"--train_seeds={bad}"])
    assert "not both" in _refusal([f"--output_dir={tmp_path}", "--train_seeds=[0,1]", "--train_seed=3"])


def test_every_training_run_gets_the_seed_and_the_default_run_none():
    preset = PRESETS["quick"]
    dataset = ("local/demos", Path("data"))
    # The flags hold no --seed: the pipeline's training_seed block adds it to every run, and without one
    # (the single default run) lerobot-train keeps its default, as before.
    args = train_args(dataset, Path("out"), 10, preset.with_overrides(train_seed=2))
    assert not [a for a in args if a.startswith("--seed")]
    assert seeded_args(args) == args
    with training_seed(2):
        assert seeded_args(args) == [*args, "--seed=2"]
    flags = ["--steps=2"]
    assert seeded_args(flags) == flags
    with training_seed(4):
        assert seeded_args(flags) == ["--steps=2", "--seed=4"]
        assert seeded_args(["--seed=7"]) == ["--seed=7"]  # an explicit seed wins
        with training_seed(None):
            assert seeded_args(flags) == flags
    assert seeded_args(flags) == flags


# ------------------------------------------------------------------------------------------ end to end
def _skipped(log: str) -> set[str]:
    return {line.split("] ")[1].split(":")[0] for line in log.splitlines() if "done earlier, skipped" in line}


def _ran(log: str) -> set[str]:
    return {line.split("] ")[1].split(":")[0] for line in log.splitlines() if line.endswith(": running")}


@pytest.fixture(scope="module")
def seeded_bench(tmp_path_factory):
    output_dir = tmp_path_factory.mktemp("bench_seeds") / "run"
    first = run_bench([*SMALL, "--train_seeds=[0]", f"--output_dir={output_dir}"])
    log_after_first = (output_dir / "seed_0" / "stage_log.txt").read_text()
    second = run_bench([*SMALL, "--train_seeds=[0,1]", f"--output_dir={output_dir}"])
    return output_dir, first, log_after_first, second


@pytest.mark.slow
def test_each_seed_is_a_complete_run_and_the_aggregate_sits_on_top(seeded_bench):
    output_dir, first, _, found = seeded_bench
    assert first["train_seeds"] == [0]
    for seed in (0, 1):
        results = json.loads((output_dir / f"seed_{seed}" / "results.json").read_text())
        assert results["schema_version"] and results["config"]["preset"]["train_seed"] == seed
        assert (output_dir / f"seed_{seed}" / "report.md").is_file()
    saved = json.loads((output_dir / "results.json").read_text())
    assert saved == found
    assert saved["kind"] == "fbwm-bench-aggregate" and saved["train_seeds"] == [0, 1]
    assert set(saved["methods"]) == {"base", "std_guidance", "feedback_wm", "ours"}
    assert {"rank_oracle", "rank_mc_oracle"} <= set(saved["oracle"]) and saved["value"] == {}
    for group in ("methods", "oracle"):
        for name, row in saved[group].items():
            for split in ("id", "ood"):
                entry = row[split]
                assert entry["seeds"] == [0, 1] and len(entry["per_seed_rates"]) == 2
                assert set(entry["per_seed"]) == {"0", "1"}
                pooled = entry["pooled"]
                assert pooled["episodes"] == sum(e["episodes"] for e in entry["per_seed"].values())
                low, high = pooled["ci95"]
                assert 0.0 <= low <= pooled["rate"] <= high <= 1.0
                assert (
                    entry["mean"] == pytest.approx(sum(entry["per_seed_rates"]) / 2)
                    and entry["sd"] is not None
                )
                if name == "base" and group == "methods":
                    assert entry["vs_base"] is None
                    continue
                paired = entry["vs_base"]
                assert {"won", "lost", "pairs", "p_value", "mde", "discordance_rate"} <= set(paired)
                assert paired["pairs"] == pooled["episodes"]
    mde = saved["mde"]
    assert mde["pairs"] == 4 and mde["split"] == "ood" and mde["comparison"] == "ours - base"
    assert mde["mde"] is None  # 4 pairs never reach p <= 0.05
    report = (output_dir / "report.md").read_text()
    assert report.split("\n\n")[1] == saved["headline"] and "Minimum detectable effect" in saved["headline"]


@pytest.mark.slow
def test_each_seeds_lerobot_train_used_that_seed(seeded_bench):
    output_dir = seeded_bench[0]
    for seed in (0, 1):
        configs = sorted((output_dir / f"seed_{seed}" / "train").rglob("train_config.json"))
        assert configs
        assert {json.loads(c.read_text())["seed"] for c in configs} == {seed}


@pytest.mark.slow
def test_rerunning_with_more_seeds_skips_the_finished_seeds_stages(seeded_bench):
    output_dir, _, log_after_first, _ = seeded_bench
    log = (output_dir / "seed_0" / "stage_log.txt").read_text()
    assert log.startswith(log_after_first)
    resumed = log[len(log_after_first) :]
    assert _ran(log_after_first) and _skipped(resumed) == _ran(log_after_first)
    assert not _ran(resumed)
    # Seed 1 ran every stage once.
    assert _ran((output_dir / "seed_1" / "stage_log.txt").read_text()) == _ran(log_after_first)


@pytest.mark.slow
def test_a_rerun_with_other_test_episodes_and_grid_reruns_tuning_and_evaluation_only(
    seeded_bench, tmp_path, capsys
):
    output_dir = seeded_bench[0]
    copy = tmp_path / "rerun"
    shutil.copytree(output_dir / "seed_0", copy)
    before = json.loads((copy / "results.json").read_text())
    changed = [flag for flag in SMALL if not flag.startswith(("--eval_episodes=", "--guidance_strengths="))]
    capsys.readouterr()
    results = run_bench(
        [
            *changed,
            "--eval_episodes=1",
            "--guidance_strengths=[0,0.2]",
            "--mc_oracle=false",  # out of this re-run's plan: two minutes of CI; their cache is the same
            "--train_seed=0",
            f"--output_dir={copy}",
        ]
    )
    out = capsys.readouterr().out
    rerun = dict(re.findall(r"\] (\S+): inputs changed \(([^)]*)\), re-running", out))
    skipped = set(re.findall(r"\] (\S+): done earlier, skipped", out))
    # Collection, training and the policy's calibration are read back; what reads the test episodes or
    # the tuning re-runs, and says why.
    assert skipped == {"collect_demos", "train_fbwm", "calibrate_own_rollouts"}
    evaluations = {
        f"eval_{m}_{s}" for m in ("base", "std_guidance", "feedback_wm", "ours") for s in ("id", "ood")
    }
    assert set(rerun) == {"tune_guidance", "oracle_id", "oracle_ood", *evaluations}
    assert rerun["tune_guidance"] == "guidance_strengths"
    assert rerun["eval_base_id"] == "eval_episodes, tune_guidance"
    assert not re.search(r"\] \S+: running", out)
    # The report agrees with its config: 1 test episode per row (the fewest: the re-run's cost), the grid.
    assert before["methods"]["base"]["ood"]["episodes"] == 2
    assert results["config"]["preset"]["eval_episodes"] == 1
    for method in results["methods"].values():
        assert method["id"]["episodes"] == method["ood"]["episodes"] == 1
    for tuning in results["tuning"]["methods"].values():
        assert [point["guidance_step"] for point in tuning["grid"]] == [0.0, 0.2]
    assert results["oracle"]["rank_oracle"]["ood"]["episodes"] == 1  # the first oracle_episodes test seeds
    assert "rank_mc_oracle" not in results["oracle"] and "[stage 1/14]" in out
