"""The example benchmarks run at a tiny size and write what they print."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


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
