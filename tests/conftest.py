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
