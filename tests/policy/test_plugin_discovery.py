"""LeRobot discovers the plugin by its distribution name, from an editable install and from a wheel."""

from __future__ import annotations

import subprocess
import sys
import sysconfig
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PROBE = textwrap.dedent(
    """
    import json, sys
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.envs.configs import EnvConfig
    from lerobot.utils.import_utils import register_third_party_plugins
    before = "fbwm" in PreTrainedConfig.get_known_choices()
    register_third_party_plugins()
    import lerobot_fbwm
    print(json.dumps({
        "before": before,
        "policy": "fbwm" in PreTrainedConfig.get_known_choices(),
        "envs": sorted(k for k in EnvConfig.get_known_choices() if k in ("r1lite_sim", "fetch_ood")),
        "file": lerobot_fbwm.__file__,
    }))
    """
)


def _probe(python: str, cwd: Path) -> dict:
    import json

    out = subprocess.run([python, "-c", PROBE], cwd=cwd, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def _pip(*args: str) -> None:
    done = subprocess.run([sys.executable, "-m", "pip", *args], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]


def test_editable_or_installed_package_is_discovered(tmp_path):
    result = _probe(sys.executable, tmp_path)  # run outside the repo so only the installed copy is seen
    assert result["before"] is False
    assert result["policy"] is True
    assert result["envs"] == ["fetch_ood", "r1lite_sim"]


@pytest.mark.slow
def test_wheel_install_is_discovered(tmp_path):
    wheel_dir = tmp_path / "wheels"
    _pip("wheel", "--no-deps", "--no-build-isolation", "-w", str(wheel_dir), str(REPO))
    (wheel,) = wheel_dir.glob("lerobot_policy_fbwm-*.whl")
    import zipfile

    names = zipfile.ZipFile(wheel).namelist()
    assert "lerobot_policy_fbwm/__init__.py" in names and "lerobot_fbwm/policy/modeling_fbwm.py" in names
    assert not any(n.startswith("lerobot_fbwm/_plugin") for n in names)
    assert not any(n.startswith("tests/") for n in names)
    # A fresh venv that sees the current environment's packages through a .pth file (which does not
    # activate this checkout's editable finder) and gets the wheel installed into its own site-packages.
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    site = Path(
        subprocess.run(
            [python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    )
    (site / "parent_env.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    _pip("install", "--no-deps", "--no-index", "--target", str(site), str(wheel))
    result = _probe(str(python), tmp_path)
    assert result["policy"] is True and result["envs"] == ["fetch_ood", "r1lite_sim"]
    assert result["file"].startswith(str(site)), result["file"]
