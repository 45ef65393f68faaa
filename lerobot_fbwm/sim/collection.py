"""Scripted-expert episodes of the simulated tasks written as a LeRobot v3 dataset.

The options (seeds, kept failures, the post-success tail, demo styles) are those of the
``lerobot-fbwm-collect`` command (``scripts/collect.py``, whose docstring explains each); the bench and
the tests call :func:`collect` directly. With ``action_noise_std`` the episodes are *perturbed
execution*: every step executes the expert's action plus Gaussian noise of that std (clipped to the
action space) and the frame records the executed action, world-model-only training data.
"""

from __future__ import annotations

import json
import logging
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from tqdm import tqdm

from lerobot_fbwm.policy.value import SUCCESS_FEATURE, SUCCESS_KEY
from lerobot_fbwm.sim.envs.configs import SimEnvConfig
from lerobot_fbwm.sim.envs.experts import PerturbedExpert, make_expert, rollout_expert

logger = logging.getLogger(__name__)

# The bench policies' horizon (16 actions): every frame up to the success step can start a sample.
DEFAULT_POST_SUCCESS_STEPS = 16
# The env a collected dataset comes from (type, task, scene, OOD sigma, demo style), beside LeRobot's own
# meta/info.json (which drops keys it does not know) so that it travels with the dataset to the Hub.
ENV_METADATA_FILE = "meta/fbwm_env.json"


def read_env_metadata(root: str | Path) -> dict[str, Any] | None:
    """The env a dataset at ``root`` was collected in (``ENV_METADATA_FILE``); None for other datasets."""
    path = Path(root) / ENV_METADATA_FILE
    return json.loads(path.read_text()) if path.exists() else None


@dataclass
class EpisodeTrace:
    """What the variety measures need from one kept episode (up to its success step)."""

    steps: int
    phase_steps: dict[str, int]
    path_length_m: float


def _spread(values: Sequence[float]) -> dict[str, float]:
    array = np.asarray(values, dtype=np.float64)
    mean = float(array.mean())
    return {"mean": mean, "std": float(array.std()), "cv": float(array.std() / mean) if mean else 0.0}


@dataclass
class CollectSummary:
    dataset: LeRobotDataset
    episodes_kept: int
    episodes_attempted: int
    successes: int
    elapsed_s: float
    traces: list[EpisodeTrace] = field(default_factory=list)

    def variety(self) -> dict[str, Any]:
        """Spread of the kept episodes: their length and gripper path length (mean, std, cv = std /
        mean), and per expert phase the spread of its duration (episodes without the phase count 0)."""
        if not self.traces:
            return {}
        phases = sorted({name for trace in self.traces for name in trace.phase_steps})
        return {
            "episodes": len(self.traces),
            "steps": _spread([t.steps for t in self.traces]),
            "path_length_m": _spread([t.path_length_m for t in self.traces]),
            "phase_steps": {n: _spread([t.phase_steps.get(n, 0) for t in self.traces]) for n in phases},
        }

    @property
    def success_rate(self) -> float:
        return self.successes / max(self.episodes_attempted, 1)

    @property
    def episodes_per_min(self) -> float:
        return 60.0 * self.episodes_attempted / max(self.elapsed_s, 1e-9)

    def line(self) -> str:
        return (
            f"kept {self.episodes_kept}/{self.episodes_attempted} episodes "
            f"(expert success rate {self.success_rate:.1%}), {self.dataset.num_frames} frames, "
            f"{self.episodes_per_min:.1f} episodes/min -> {self.dataset.root}"
        )


def _observation_value(observation: dict[str, Any], env_key: str) -> np.ndarray:
    """Look up an env feature key; ``pixels/<cam>`` addresses ``observation["pixels"][cam]``."""
    value: Any = observation
    for part in env_key.split("/"):
        value = value[part]
    return value


def _rollout(
    env: Any, expert: Any, seed: int, observation_keys: dict[str, str], post_success_steps: int
) -> tuple[list[dict], bool, EpisodeTrace]:
    """One expert episode as dataset frames (observation before each action), whether it succeeded,
    and its trace."""
    frames: list[dict[str, Any]] = []
    phases: list[str] = []
    grips: list[np.ndarray] = []

    def record(observation: dict[str, Any], action: np.ndarray) -> None:
        frame = {key: _observation_value(observation, env_key) for env_key, key in observation_keys.items()}
        frames.append({**frame, "action": np.asarray(action, dtype=np.float32)})
        # The phase the action was chosen in, the gripper where it was chosen.
        phases.append(expert.phase_name)
        grips.append(env.unwrapped.grip_position())

    success, steps = rollout_expert(env, expert, seed, on_step=record, post_success_steps=post_success_steps)
    # LeRobot's per-frame label: the task is done after this frame's action (sticky, so the expert's
    # post-success frames count as done).
    for index, frame in enumerate(frames):
        frame[SUCCESS_KEY] = np.array([success and index >= steps - 1])
    path = np.linalg.norm(np.diff(np.asarray(grips[: steps + 1]), axis=0), axis=-1).sum()
    trace = EpisodeTrace(steps, dict(Counter(phases[:steps])), float(path))
    return frames, success, trace


def collect(
    env_cfg: SimEnvConfig,
    num_episodes: int,
    repo_id: str,
    root: str | Path | None = None,
    *,
    keep_failed: bool = False,
    seed: int = 0,
    use_videos: bool = True,
    max_attempts: int | None = None,
    progress: bool = True,
    post_success_steps: int = DEFAULT_POST_SUCCESS_STEPS,
    action_noise_std: Sequence[float] | float | None = None,
    demo_style: str = "scripted",
) -> CollectSummary:
    """Roll out the scripted expert of ``env_cfg``'s task and write the kept episodes to a new dataset.

    ``action_noise_std``: record perturbed-execution episodes (see the module docstring); the noise of
    episode ``i`` is seeded with ``seed + i``, like its scene. ``demo_style``: ``scripted`` or ``varied``
    (each episode's variation is drawn from the same seed).
    """
    if not isinstance(env_cfg, SimEnvConfig):
        raise TypeError(f"--env.type={env_cfg.type} has no scripted expert; use r1lite_sim or fetch_ood")
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    max_attempts = max_attempts if max_attempts is not None else 2 * num_episodes + 10
    env = env_cfg.make_env()
    try:
        expert = make_expert(env, demo_style)
        if action_noise_std is not None:
            expert = PerturbedExpert(expert, action_noise_std, env.action_space)
        dataset = LeRobotDataset.create(
            repo_id=repo_id,
            fps=env_cfg.fps,
            features={**env_cfg.dataset_features(use_videos), **SUCCESS_FEATURE},
            root=root,
            robot_type=env_cfg.type,
            use_videos=use_videos,
        )
        observation_keys = {k: v for k, v in env_cfg.features_map.items() if k != "action"}
        task = env_cfg.task_description
        kept = attempted = successes = 0
        traces: list[EpisodeTrace] = []
        start = time.perf_counter()
        with tqdm(
            total=num_episodes, desc=f"collecting {env_cfg.type}/{env_cfg.task}", disable=not progress
        ) as bar:
            while kept < num_episodes and attempted < max_attempts:
                expert.seed(seed + attempted)
                frames, success, trace = _rollout(
                    env, expert, seed + attempted, observation_keys, post_success_steps
                )
                attempted += 1
                successes += success
                if success or keep_failed:
                    for frame in frames:
                        dataset.add_frame({**frame, "task": task})
                    dataset.save_episode()
                    traces.append(trace)
                    kept += 1
                    bar.update(1)
                bar.set_postfix(attempted=attempted, success=f"{successes / attempted:.0%}")
        dataset.finalize()
        elapsed = time.perf_counter() - start
        env_metadata = {
            "type": env_cfg.type,
            "task": str(env_cfg.task),
            "scene": env_cfg.scene,
            "joint_noise_std": env_cfg.joint_noise_std,
            "obs_type": env_cfg.obs_type,
            "demo_style": demo_style,
            "action_noise_std": None if action_noise_std is None else np.asarray(action_noise_std).tolist(),
            "seed": seed,
        }
        (Path(dataset.root) / ENV_METADATA_FILE).write_text(json.dumps(env_metadata, indent=2) + "\n")
    finally:
        env.close()
    if kept < num_episodes:
        logger.warning("only %d of %d episodes kept after %d attempts", kept, num_episodes, attempted)
    return CollectSummary(dataset, kept, attempted, successes, elapsed, traces)
