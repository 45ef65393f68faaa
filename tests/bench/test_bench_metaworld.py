"""``lerobot-fbwm-bench --task=metaworld:<name>``: the seconds-scale bench of tests/bench/test_bench_seeds.py on
a MetaWorld task, end to end (demos from MetaWorld's expert, training, tuning, every method row, the
decomposition and Monte-Carlo rows on the exact state copy, the report)."""

from __future__ import annotations

import json

import pytest

from lerobot_fbwm.bench.cli import parse_config, run_bench
from lerobot_fbwm.bench.presets import task_observations, task_spec
from lerobot_fbwm.bench.studies.oracle import STATE_COPY_TOLERANCE
from lerobot_fbwm.sim.envs import spec as env_spec
from tests.bench.test_bench_seeds import SMALL, _refusal

TASK = "metaworld:coffee-button-v3"
# MetaWorld's 500-step episodes would make every failed test episode of a 2-step policy 500 steps long;
# the bench's own episodes are MetaWorld's, this CI run caps them where the expert of this task still
# succeeds (27-35 steps, docs/envs.md).
EPISODE_CAP = 60


def test_metaworld_tasks_resolve_and_bad_names_are_refused(tmp_path):
    assert task_spec("metaworld:metaworld-door-open-v3") == {
        "type": "metaworld_ood",
        "task": "door-open-v3",
        "obs_type": "state",
        "scene": "mt1",
    }
    assert task_observations(TASK) == "state"
    refusal = _refusal([f"--output_dir={tmp_path}", "--task=metaworld:pick-place-v2"])
    assert "Unknown --task='metaworld:pick-place-v2'" in refusal and "pick-place-v3" in refusal
    assert "metaworld:<task>" in _refusal([f"--output_dir={tmp_path}", "--task=pusht"])
    assert parse_config([f"--output_dir={tmp_path}", f"--task={TASK}", "--preset=regime"]).task == TASK


@pytest.fixture(scope="module")
def metaworld_bench(tmp_path_factory):
    output_dir = tmp_path_factory.mktemp("bench_metaworld") / "run"
    argv = [a for a in SMALL if not a.startswith("--task=")]
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(env_spec, "METAWORLD_MAX_EPISODE_STEPS", EPISODE_CAP)
        results = run_bench([*argv, f"--task={TASK}", f"--output_dir={output_dir}"])
    return output_dir, results


@pytest.mark.slow
def test_the_tiny_bench_runs_on_a_metaworld_task(metaworld_bench):
    output_dir, results = metaworld_bench
    saved = json.loads((output_dir / "results.json").read_text())
    assert saved["task"] == TASK
    assert saved["config"]["env"]["ood"] == {
        "task": "coffee-button-v3",
        "joint_noise_std": 0.1,
        "obs_type": "state",
        "scene": "mt1",
        "episode_length": 24,  # --episode_length (SMALL); the expert's demos ran to EPISODE_CAP
    }
    demos = saved["config"]["demos"]
    assert demos["kept"] == 2 and demos["expert_success_rate"] > 0.5
    assert set(saved["methods"]) == {"base", "std_guidance", "feedback_wm", "ours"}
    for method in saved["methods"].values():
        assert method["id"]["episodes"] == method["ood"]["episodes"] == 2
    assert saved["oracle_config"]["state_copy_max_deviation"] < STATE_COPY_TOLERANCE
    assert {"rank_oracle", "rank_mc_oracle"} <= set(saved["oracle"])
    for split in ("id", "ood"):  # the Monte-Carlo lookahead replays the live rollout in its copies
        assert saved["oracle_config"]["mc"]["self_check"][split]["exact"]
    report = (output_dir / "report.md").read_text()
    assert report.startswith(f"# FBWM benchmark: {TASK} (quick preset)\n\nScene: mt1 scene, OOD σ = 0.1 rad.")
