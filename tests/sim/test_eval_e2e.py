"""End to end: expert demos -> lerobot-train -> lerobot-eval with sigma = 0.1 starts, on r1lite_sim and on a MetaWorld task.

The policy type is a parameter: add an entry to POLICY_TRAIN_FLAGS to run the same pipeline for it.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from lerobot_fbwm.sim.collection import collect
from lerobot_fbwm.sim.envs import R1LiteSimEnvConfig
from tests.fbwm_helpers import TINY_POLICY_FLAGS, TINY_TRAIN_FLAGS, pretrained_dir, run_cli, run_lerobot_train

# lerobot-train flags for a tiny CPU policy of each type (lerobot notes §4.6).
POLICY_TRAIN_FLAGS: dict[str, list[str]] = {
    "diffusion": [
        "--policy.type=diffusion",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--policy.pretrained_backbone_weights=null",
        "--policy.use_group_norm=true",
        "--policy.down_dims=[32,64]",
        "--policy.horizon=8",
        "--policy.n_action_steps=4",
        "--policy.num_train_timesteps=10",
    ],
    "fbwm": ["--policy.type=fbwm", *TINY_POLICY_FLAGS],
}
EVAL_EPISODES = 2
EVAL_EPISODE_LENGTH = 20  # enough to exercise resets, chunking and success bookkeeping, kept short for CI


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> tuple[str, Path]:
    root = tmp_path_factory.mktemp("e2e") / "demos"
    summary = collect(R1LiteSimEnvConfig(task="pick_place"), 6, "local/e2e_demos", root, progress=False)
    assert summary.episodes_kept == 6
    return "local/e2e_demos", root


def _train_tiny(policy_type: str, demos: tuple[str, Path], tmp_path: Path) -> Path:
    """Two lerobot-train steps of a tiny policy on the collected demos; returns the run directory."""
    repo_id, root = demos
    train_dir = tmp_path / "train"
    run_lerobot_train(
        [
            *POLICY_TRAIN_FLAGS[policy_type],
            f"--dataset.repo_id={repo_id}",
            f"--dataset.root={root}",
            *TINY_TRAIN_FLAGS,
            "--batch_size=4",
            "--steps=2",
            f"--output_dir={train_dir}",
        ]
    )
    return train_dir


def _eval_argv(
    train_dir: Path, eval_dir: Path, episodes: int, env: tuple[str, ...] = ("--env.type=r1lite_sim",)
) -> list[str]:
    """lerobot-eval on ``env`` (default r1lite_sim) with sigma = 0.1 starts, two envs per batch, short
    episodes."""
    return [
        "lerobot-eval",
        f"--policy.path={pretrained_dir(train_dir)}",
        "--policy.device=cpu",
        *env,
        "--env.joint_noise_std=0.1",
        f"--env.episode_length={EVAL_EPISODE_LENGTH}",
        f"--eval.n_episodes={episodes}",
        "--eval.batch_size=2",
        "--eval.use_async_envs=false",
        f"--output_dir={eval_dir}",
    ]


@pytest.mark.slow
@pytest.mark.parametrize("policy_type", sorted(POLICY_TRAIN_FLAGS))
def test_train_then_eval_with_perturbed_starts(policy_type: str, demos, tmp_path) -> None:
    from lerobot.scripts import lerobot_eval

    train_dir, eval_dir = _train_tiny(policy_type, demos, tmp_path), tmp_path / "eval"
    run_cli(lerobot_eval.main, _eval_argv(train_dir, eval_dir, EVAL_EPISODES))
    info = json.loads((eval_dir / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == EVAL_EPISODES
    assert 0.0 <= overall["pc_success"] <= 100.0
    (task,) = info["per_task"]
    assert task["task_group"] == "r1lite_sim"
    metrics = task["metrics"]
    assert len(metrics["successes"]) == len(metrics["sum_rewards"]) == EVAL_EPISODES
    # success is counted by eval from info["is_success"]; rewards are 1 only on success steps
    assert all(reward <= EVAL_EPISODE_LENGTH for reward in metrics["sum_rewards"])
    assert len(overall["video_paths"]) == EVAL_EPISODES
    assert all(Path(p).is_file() and Path(p).stat().st_size > 0 for p in overall["video_paths"])


@pytest.mark.slow
def test_lerobot_eval_resets_fbwm_observer_for_every_batch(demos, tmp_path, monkeypatch) -> None:
    """4 episodes in batches of 2: lerobot-eval's rollout() must clear the feedback state twice."""
    import inspect

    from lerobot.scripts import lerobot_eval

    from lerobot_fbwm.policy.modeling_fbwm import FeedbackGuidedDiffusionPolicy

    train_dir, eval_dir = _train_tiny("fbwm", demos, tmp_path), tmp_path / "eval"
    resets: list[dict] = []
    original_reset = FeedbackGuidedDiffusionPolicy.reset

    def spying_reset(self) -> None:
        live_before = hasattr(self, "observer") and self.observer.initialized
        steps_before = self.observer.num_observed if hasattr(self, "observer") else 0
        original_reset(self)
        if inspect.stack()[1].function == "rollout":
            resets.append(
                {"live_before": live_before, "steps_before": steps_before, "after": self.observer.initialized}
            )

    monkeypatch.setattr(FeedbackGuidedDiffusionPolicy, "reset", spying_reset)
    run_cli(lerobot_eval.main, _eval_argv(train_dir, eval_dir, 4))
    assert len(resets) == 2
    assert all(not r["after"] for r in resets)  # the observer starts every batch uninitialised
    # The second batch's reset cleared the belief built during the first batch (one latent per chunk).
    assert resets[1]["live_before"] and resets[1]["steps_before"] == EVAL_EPISODE_LENGTH // 4
    info = json.loads((eval_dir / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 4


@pytest.mark.slow
def test_collect_train_then_lerobot_eval_on_a_metaworld_task(tmp_path) -> None:
    """MetaWorld's scripted expert -> lerobot-train -> lerobot-eval --env.type=metaworld_ood, the task by
    LeRobot's name, from perturbed starts in the fixed scene."""
    pytest.importorskip("metaworld")
    from lerobot.scripts import lerobot_eval

    from lerobot_fbwm.sim.envs import MetaWorldOODEnvConfig

    root = tmp_path / "demos"
    summary = collect(
        MetaWorldOODEnvConfig(task="pick-place-v3", scene="fixed"),
        3,
        "local/e2e_metaworld",
        root,
        progress=False,
    )
    assert summary.episodes_kept == 3
    train_dir, eval_dir = _train_tiny("fbwm", ("local/e2e_metaworld", root), tmp_path), tmp_path / "eval"
    env = ("--env.type=metaworld_ood", "--env.task=metaworld-pick-place-v3", "--env.scene=fixed")
    run_cli(lerobot_eval.main, _eval_argv(train_dir, eval_dir, EVAL_EPISODES, env))
    info = json.loads((eval_dir / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == EVAL_EPISODES
    (task,) = info["per_task"]
    assert task["task_group"] == "metaworld_ood"
    metrics = task["metrics"]
    assert len(metrics["successes"]) == EVAL_EPISODES and all(
        s in (True, False) for s in metrics["successes"]
    )
    assert len(info["overall"]["video_paths"]) == EVAL_EPISODES
