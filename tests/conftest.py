"""Test-wide setup: offline Hub, private LeRobot home, CPU rendering, tiny datasets."""

from __future__ import annotations

import os
import tempfile

# Must happen before huggingface_hub / lerobot are imported (both read these at import time).
_HOME = tempfile.mkdtemp(prefix="fbwm_tests_home_")
os.environ["HF_HUB_OFFLINE"] = "1"
os.environ.setdefault("HF_LEROBOT_HOME", os.path.join(_HOME, "lerobot"))
os.environ.setdefault("HF_HOME", os.path.join(_HOME, "hf"))
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")
os.environ.setdefault("WANDB_MODE", "disabled")

import pytest  # noqa: E402

from tests.fbwm_helpers import make_synthetic_dataset  # noqa: E402


@pytest.fixture(scope="session")
def state_dataset(tmp_path_factory) -> tuple[str, str]:
    """A tiny state-only reaching dataset (observation.state + environment_state)."""
    root = tmp_path_factory.mktemp("datasets") / "state"
    make_synthetic_dataset("local/fbwm_state", root, num_episodes=4, episode_length=30, image_size=None)
    return "local/fbwm_state", str(root)


@pytest.fixture(scope="session")
def camera_dataset(tmp_path_factory) -> tuple[str, str]:
    """The same task with one 32x32 camera (stored as images, no video codec needed)."""
    root = tmp_path_factory.mktemp("datasets") / "camera"
    make_synthetic_dataset("local/fbwm_camera", root, num_episodes=3, episode_length=20, image_size=32)
    return "local/fbwm_camera", str(root)


# Every simulated env type and task the package ships (lerobot-eval's --env.type / --env.task).
SIM_TASKS = [
    ("r1lite_sim", "pick_place"),
    ("r1lite_sim", "two_stage"),
    ("fetch_ood", "FetchPickAndPlace-v4"),
    ("fetch_ood", "FetchPush-v4"),
]


@pytest.fixture(scope="session")
def sim_checkpoints(tmp_path_factory) -> dict[tuple[str, str], dict[str, str]]:
    """Per simulated task: two expert demos (``repo_id``, ``root``) and a tiny fbwm ``checkpoint``
    trained two steps on them."""
    from lerobot.envs.configs import EnvConfig

    from lerobot_fbwm.scripts.collect import collect
    from tests.fbwm_helpers import train_tiny

    checkpoints = {}
    for env_type, task in SIM_TASKS:
        base = tmp_path_factory.mktemp(f"{env_type}_{task}")
        env_cfg = EnvConfig.get_choice_class(env_type)(task=task)
        repo_id = f"local/{env_type}_{task}".replace("-", "_")
        collect(env_cfg, 2, repo_id, base / "demos", progress=False)
        checkpoint = train_tiny((repo_id, str(base / "demos")), base / "train", 2)
        checkpoints[(env_type, task)] = {
            "checkpoint": str(checkpoint),
            "repo_id": repo_id,
            "root": str(base / "demos"),
        }
    return checkpoints
