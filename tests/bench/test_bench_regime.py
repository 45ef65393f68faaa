"""`lerobot-fbwm-bench --preset=regime` on the Fetch image task, end to end at a seconds scale."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from lerobot_fbwm.bench.cli import run_bench

pytestmark = pytest.mark.slow

TINY_REGIME = [
    "--preset=regime",
    "--task=fetch_pick_place_images",
    "--num_demos=2",
    "--train_steps=2",
    "--batch_size=4",
    "--eval_episodes=1",
    "--validation_episodes=1",
    "--eval_batch_size=2",
    "--guidance_strengths=[0,0.1]",
    "--rollout_baselines=false",
    "--calibration_episodes=1",
    "--episode_length=24",  # of the task's 50: the 2-step policy never succeeds
    # What these tests check is the regime's data, camera and policy inputs: the decomposition, Monte-Carlo
    # and value stages (the preset's 100 value rollouts per split made this the suite's longest file) are
    # left to test_bench_pipeline.py, which checks them.
    "--oracle_candidates=2",
    "--oracle_episodes=1",
    "--mc_oracle=false",
    "--value_episodes=0",
]


@pytest.fixture(scope="module")
def regime_run(tmp_path_factory):
    output_dir = tmp_path_factory.mktemp("bench") / "regime"
    return output_dir, run_bench([*TINY_REGIME, f"--output_dir={output_dir}"])


def test_regime_is_written_with_the_demo_variety(regime_run):
    output_dir, results = regime_run
    saved = json.loads((output_dir / "results.json").read_text())
    assert saved["regime"] == {
        "observations": "images",
        "num_demos": 2,
        "demo_style": "varied",
        "scene": "wide",
        "ood_joint_noise_std": 0.1,
    }
    variety = saved["config"]["demos"]["variety"]
    assert variety["episodes"] == 2 and variety["steps"]["mean"] > 0
    assert {"hover", "descend", "close", "carry"} <= set(variety["phase_steps"])
    assert saved["config"]["env"]["ood"]["obs_type"] == "pixels_agent_pos"
    assert "Regime" in (output_dir / "report.md").read_text()


def test_regime_policy_sees_the_cpu_sized_camera_and_no_object_state(regime_run):
    output_dir, _ = regime_run
    config = json.loads(
        (
            output_dir / "train" / "fbwm" / "checkpoints" / "last" / "pretrained_model" / "config.json"
        ).read_text()
    )
    assert set(config["input_features"]) == {"observation.state", "observation.images.front"}
    assert config["input_features"]["observation.images.front"]["shape"] == [3, 64, 64]
    assert config["crop_shape"] == [56, 56]
    assert config["pretrained_backbone_weights"] is None
    assert Path(output_dir / "results.json").exists()
