"""The README's "Your own LeRobot dataset" commands, run as written on a dataset that is none of the bench's.

The dataset is built with LeRobot's own API and feature names of its own: a 5-D `observation.state`, a
3-D action and one 32 px camera. The README's commands run as subprocesses (lerobot-train made tiny);
the commands that need a robot (lerobot-rollout) are checked to be there, not run. Datasets that lack
what the policy needs fail in lerobot-train with an error naming the feature.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.fbwm_helpers import TINY_POLICY_FLAGS, TINY_TRAIN_FLAGS, run_lerobot_train

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
STATE_NAMES = ["base_yaw", "shoulder", "elbow", "wrist", "gripper"]
ACTION_NAMES = ["shoulder_vel", "elbow_vel", "gripper_cmd"]
FPS = 10
# README flags the tiny run replaces (the test trains 2 steps on CPU).
REPLACED_TRAIN_FLAGS = ("--steps", "--policy.device", "--batch_size")


def make_arm_dataset(
    repo_id: str,
    root: Path,
    episodes: int = 4,
    length: int = 24,
    seed: int = 0,
    drift: float = 0.0,
    state_shape: tuple[int, ...] = (5,),
    image_side: int | None = 32,
    with_action: bool = True,
) -> Path:
    """A planar two-joint arm with a gripper: a smooth reach to a random target per episode. ``drift``
    adds a constant joint velocity that the actions do not command (the kind of persistent model error
    that feedback corrects)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {"observation.state": {"dtype": "float32", "shape": state_shape, "names": None}}
    if state_shape == (5,):
        features["observation.state"]["names"] = STATE_NAMES
    if with_action:
        features["action"] = {"dtype": "float32", "shape": (3,), "names": ACTION_NAMES}
    if image_side is not None:
        features["observation.images.cam"] = {
            "dtype": "image",
            "shape": (image_side, image_side, 3),
            "names": ["height", "width", "channels"],
        }
    dataset = LeRobotDataset.create(repo_id, fps=FPS, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(seed)
    for _ in range(episodes):
        joints = rng.uniform(-0.5, 0.5, 2)
        target = rng.uniform(-1.0, 1.0, 2)
        gripper = 0.0
        for step in range(length):
            velocity = np.clip(0.3 * (target - joints), -0.2, 0.2)
            grip_cmd = 1.0 if step > length // 2 else 0.0
            state = np.array([0.1, joints[0], joints[1], joints[0] + joints[1], gripper], dtype=np.float32)
            frame = {"observation.state": np.resize(state, state_shape).astype(np.float32), "task": "reach"}
            if with_action:
                frame["action"] = np.array([*velocity, grip_cmd], dtype=np.float32)
            if image_side is not None:
                image = np.zeros((image_side, image_side, 3), dtype=np.uint8)
                tip = np.array(
                    [np.cos(joints[0]) + np.cos(joints.sum()), np.sin(joints[0]) + np.sin(joints.sum())]
                )
                pixel = ((tip / 4 + 0.5) * (image_side - 1)).astype(int).clip(0, image_side - 1)
                image[pixel[1], pixel[0]] = 255
                image[..., 1] = int(255 * gripper)
                frame["observation.images.cam"] = image
            dataset.add_frame(frame)
            joints = joints + velocity + drift
            gripper = 0.8 * gripper + 0.2 * grip_cmd
        dataset.save_episode()
    dataset.finalize()
    return root


def readme_commands() -> list[list[str]]:
    """The shell commands of the README's first bash block under "Your own LeRobot dataset"."""
    text = (ROOT / "README.md").read_text()
    section = text.split("## Your own LeRobot dataset", 1)[1].split("\n## ", 1)[0]
    block = re.search(r"```bash\n(.*?)```", section, re.S).group(1)
    joined = re.sub(r"\\\n\s*", " ", block)
    return [
        shlex.split(line)
        for line in joined.splitlines()
        if line.strip() and not line.lstrip().startswith("#")
    ]


def _run(command: list[str], cwd: Path) -> str:
    executable = Path(sys.executable).with_name(command[0])
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    done = subprocess.run(
        [str(executable), *command[1:]], cwd=cwd, env=env, capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, (
        f"{shlex.join(command)} failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    )
    return done.stdout + done.stderr


def test_the_readme_commands_train_calibrate_and_check_guidance_on_a_dataset_of_ones_own(tmp_path):
    commands = readme_commands()
    programs = [c[0] for c in commands]
    assert programs == [
        "lerobot-train",
        "lerobot-fbwm-calibrate",
        "lerobot-rollout",
        "lerobot-fbwm-check-guidance",
        "lerobot-rollout",
    ], programs
    make_arm_dataset("me/my_demos", tmp_path / "data" / "my_demos")
    # Recorded rollouts stand in for lerobot-rollout's output: the same features, other starts, and the
    # drift a real arm adds to what the demos showed.
    make_arm_dataset("me/my_rollouts", tmp_path / "data" / "my_rollouts", seed=1, drift=0.02)

    train = [f for f in commands[0] if not f.startswith(REPLACED_TRAIN_FLAGS)]
    logs = _run([*train, *TINY_POLICY_FLAGS, *TINY_TRAIN_FLAGS, "--steps=2", "--save_freq=2"], tmp_path)
    assert "wm_loss" in logs
    checkpoint = tmp_path / "outputs" / "train" / "my_fbwm" / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((checkpoint / "config.json").read_text())
    assert config["input_features"]["observation.state"]["shape"] == [5]
    assert config["output_features"]["action"]["shape"] == [3]
    assert config["action_feature_names"] == ACTION_NAMES
    assert (checkpoint / "expert_memory.safetensors").is_file()

    memory = checkpoint / "expert_memory.safetensors"
    before = memory.stat().st_mtime_ns
    out = _run(commands[1], tmp_path)
    assert "96 expert latents from 4 episodes of me/my_demos" in out and memory.stat().st_mtime_ns > before

    check = [*commands[3], f"--json_path={tmp_path / 'check.json'}"]
    out = _run(check, tmp_path)
    report = json.loads((tmp_path / "check.json").read_text())
    assert report["repo_id"] == "me/my_rollouts" and (report["episodes"], report["frames"]) == (4, 96)
    assert report["chunk_starts"] == 4 * 6  # a chunk every n_action_steps = 4 frames of 24
    assert report["with_gain"]["open_loop"] > 0 and report["with_gain"]["feedback"] > 0
    assert report["gain"] == "feedback_gain=0.5"
    assert 0.0 <= report["gate_active_share"] <= 1.0 and report["gate_threshold"] > 0
    assert report["energy_median"] >= 0 and report["reached_energy_median"] >= 0
    # A 2-step world model predicts "nothing moves", so the residual is the smooth motion itself: it
    # persists from chunk to chunk, and feedback removes a share of it well above the 5 % bar (20 % here).
    assert report["with_gain"]["reduction"] > 0.1 and report["worth_trying"]
    fitted = report["with_fitted_gain"]
    assert fitted["chunks"] == report["with_gain"]["chunks"] and fitted["open_loop"] > 0
    assert f"verdict: {report['verdict']}" in out and "worth trying --policy.guidance=feedback" in out


@pytest.mark.parametrize(
    ("broken", "message"),
    [
        (
            {"with_action": False},
            r"needs a 1-D `action` output feature, got no output feature \(the dataset has no `action`\)",
        ),
        ({"state_shape": (5, 2)}, r"Input feature `observation.state` must be a vector, got shape \(5, 2\)"),
        ({"image_side": 16}, r"Camera `observation.images.cam` gives 16 px images .* at least 32 px"),
    ],
    ids=["no action", "2-D state", "16 px camera"],
)
def test_lerobot_train_names_what_a_bad_dataset_lacks(broken, message, tmp_path):
    root = make_arm_dataset("me/bad", tmp_path / "bad", episodes=1, length=12, **broken)
    flags = ["--policy.type=fbwm", "--dataset.repo_id=me/bad", f"--dataset.root={root}"]
    flags += [*TINY_POLICY_FLAGS, *TINY_TRAIN_FLAGS, "--steps=1", f"--output_dir={tmp_path / 'train'}"]
    with pytest.raises(ValueError, match=message):
        run_lerobot_train(flags)
