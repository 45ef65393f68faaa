"""The core install is the policy: it loads and guides without the [sim], [robot] and [bench] extras, and
asking for an env, the robot or the bench without its extra names the extra to install."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

CHECKPOINT = Path(__file__).parents[1] / "data" / "tiny_fbwm_checkpoint"
# What the extras bring: blocked, so that importing any of them fails as on a core-only install.
BLOCKED = ("mujoco", "gymnasium_robotics", "zmq", "matplotlib")


def _run_without_extras(code: str) -> subprocess.CompletedProcess:
    block = f"import sys\nfor name in {BLOCKED!r}:\n    sys.modules[name] = None\n"
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    return subprocess.run(
        [sys.executable, "-c", block + textwrap.dedent(code)],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
        cwd=Path(__file__).parents[2],
    )


def test_the_policy_loads_and_guides_without_any_extra():
    found = _run_without_extras(
        f"""
        import torch
        from lerobot.policies.factory import get_policy_class
        from lerobot.utils.import_utils import register_third_party_plugins

        register_third_party_plugins()  # as LeRobot's CLIs do: finds lerobot_policy_fbwm
        policy_class = get_policy_class("fbwm")
        policy = policy_class.from_pretrained({str(CHECKPOINT)!r}).eval()
        assert policy.config.guidance == "feedback" and not policy.expert_memory.is_empty
        features = policy.config.input_features
        obs = {{k: torch.rand(1, *f.shape) * 2 - 1 for k, f in features.items()}}
        actions = {{}}
        for mode in ("feedback", "off"):
            policy.configure_guidance(guidance=mode, guidance_scale=10.0)
            torch.manual_seed(0)
            with torch.no_grad():
                actions[mode] = policy.select_action({{k: v.clone() for k, v in obs.items()}})
        assert torch.isfinite(actions["feedback"]).all()
        print("shape", tuple(actions["feedback"].shape))
        print("differs", float((actions["feedback"] - actions["off"]).abs().max()))
        print("blocked", [m for m in {BLOCKED!r} if sys.modules.get(m) is not None])
        """
    )
    assert found.returncode == 0, found.stderr[-3000:]
    lines = dict(line.split(" ", 1) for line in found.stdout.strip().splitlines())
    assert lines["shape"] == "(1, 4)"
    assert float(lines["differs"]) > 0  # guidance acted: the guided action is another one
    assert lines["blocked"] == "[]"  # nothing brought the extras' modules in


# What a user asks for, and the extra it needs.
ASKED = {
    "from lerobot_fbwm.sim.envs.configs import R1LiteSimEnvConfig; R1LiteSimEnvConfig()": "sim",
    "from lerobot_fbwm.sim.envs.configs import FetchOODEnvConfig; FetchOODEnvConfig()": "sim",
    "from lerobot_fbwm.bench.cli import run_bench; run_bench(['--output_dir=/tmp/never'])": "bench",
    "import lerobot_fbwm.robot.r1lite_follower": "robot",
}


def test_asking_for_an_env_the_robot_or_the_bench_names_its_extra():
    found = _run_without_extras(
        f"""
        import lerobot_fbwm  # registration itself needs no extra
        for code in {list(ASKED)!r}:
            try:
                exec(code)
            except ImportError as err:
                print("ImportError:", err)
            else:
                print("no error:", code)
        """
    )
    assert found.returncode == 0, found.stderr[-3000:]
    lines = found.stdout.strip().splitlines()
    assert len(lines) == len(ASKED)
    for line, extra in zip(lines, ASKED.values(), strict=True):
        assert line.startswith("ImportError:"), line
        assert f"needs the [{extra}] extra" in line
        assert f"pip install 'lerobot_policy_fbwm[{extra}]'" in line


def test_a_report_renders_from_results_json_without_torch_lerobot_or_the_sims():
    """Re-rendering a committed report needs the bench's own modules and matplotlib, not torch, LeRobot,
    mujoco or zmq: its tables come out as committed."""
    run = "regime_fetch_pick_place"
    code = textwrap.dedent(
        f"""
        import sys, tempfile
        for name in ("torch", "lerobot", "mujoco", "gymnasium_robotics", "zmq", "metaworld"):
            sys.modules[name] = None
        from pathlib import Path
        from lerobot_fbwm.bench.report import write_report
        from lerobot_fbwm.bench.schema import load_results
        results = load_results(Path("docs/results/{run}/results.json"))
        written = write_report(results, Path(tempfile.mkdtemp()))
        print("".join(line + "\\n" for line in written["report"].read_text().splitlines() if line.startswith("|")))
        """
    )
    root = Path(__file__).resolve().parents[2]
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=root)
    assert done.returncode == 0, done.stderr[-3000:]
    committed = [
        line
        for line in (root / "docs" / "results" / run / "report.md").read_text().splitlines()
        if line.startswith("|")
    ]
    assert len(committed) > 20
    assert done.stdout.splitlines()[: len(committed)] == committed


def test_the_tables_name_for_success_is_the_phase_classifiers():
    from lerobot_fbwm.bench.tables import SUCCESS_PHASE
    from lerobot_fbwm.sim.envs.phases import SUCCESS

    assert SUCCESS_PHASE == SUCCESS
