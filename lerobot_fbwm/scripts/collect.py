"""``lerobot-fbwm-collect``: scripted-expert demonstrations of a simulated task as a LeRobot v3 dataset.

Example::

    lerobot-fbwm-collect --env.type=r1lite_sim --env.task=pick_place --num_episodes=50 \\
        --dataset.repo_id=local/r1lite_pick --dataset.root=DIR \\
        [--env.joint_noise_std=0] [--env.obs_type=pixels_agent_pos] [--keep_failed=true] [--seed=0] \\
        [--post_success_steps=16] [--action_noise_std='[0.05]']

``--env.*`` flags are the ones ``lerobot-eval`` takes (same ``EnvConfig`` registry). Episode ``i`` is
reset with seed ``seed + i``; only successful episodes are written unless ``--keep_failed=true``, and
attempts go on until ``num_episodes`` are kept (at most ``max_attempts``). A successful episode goes on
for ``post_success_steps`` more frames after its success step (the expert finishes its retreat and then
holds still; the env's termination is ignored there): LeRobot's diffusion sampler drops the last
``drop_n_last_frames`` frames of every episode as sample starts, so without that tail the final phase of
the task (lower, release) would never be the current frame of a training sample. Keep it at least the
policy's ``horizon``; 0 ends episodes at the success step. The loop runs as fast as the
simulator allows (not paced to real time). Python use: :func:`collect`.

``--demo_style=varied`` draws, per episode from its seed, what a proficient teleoperator varies: the
approach direction and height (a via-point), the speed profile, the grasp offset, short pauses and an
occasional corrective re-approach (``envs/experts.py``: ``FetchPickVariation``, ``R1LiteVariation``).
The default ``scripted`` style is deterministic. The summary's ``variety()`` measures the spread: per
phase of the expert, the std of its duration over the kept episodes, and the std / mean of the episode
length and of the gripper's path length.

``--action_noise_std`` (one value, or one per action dimension, in the env's action units) records
*perturbed-execution* episodes instead of demonstrations: every step executes the expert's action plus
Gaussian noise of that std (clipped to the action space), and the frame records the action that was
executed, so the data says what follows an action off the demonstrations. Such episodes are training
data for the world model only: append them after the demos (``lerobot_fbwm.bench`` merges them) and
train with ``--policy.world_model_only_from_episode=<number of demo episodes>``, which keeps them out of
the diffusion loss and out of the expert memory. Failed episodes are kept like successful ones when
``--keep_failed=true`` (their dynamics are as true).
"""

# No `from __future__ import annotations`: lerobot's parser.wrap and draccus read real annotation types.
import logging
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from lerobot.configs import parser
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.envs.configs import EnvConfig
from tqdm import tqdm

from lerobot_fbwm.envs.configs import R1LiteSimEnvConfig, SimEnvConfig
from lerobot_fbwm.envs.experts import PerturbedExpert, make_expert, rollout_expert
from lerobot_fbwm.value import SUCCESS_FEATURE, SUCCESS_KEY

logger = logging.getLogger(__name__)

# The bench policies' horizon (16 actions): every frame up to the success step can start a sample.
DEFAULT_POST_SUCCESS_STEPS = 16


@dataclass
class CollectDatasetConfig:
    repo_id: str = "local/fbwm_sim_demos"
    # Local directory of the dataset (must not exist yet); None: $HF_LEROBOT_HOME/<repo_id>.
    root: str | None = None
    # Store camera streams as MP4 (True) or as PNG images (False).
    video: bool = True


@dataclass
class CollectConfig:
    env: EnvConfig = field(default_factory=R1LiteSimEnvConfig)
    dataset: CollectDatasetConfig = field(default_factory=CollectDatasetConfig)
    # Episodes to write into the dataset.
    num_episodes: int = 50
    # Also write failed expert episodes (then every attempt is kept).
    keep_failed: bool = False
    # Episode i is reset with seed + i.
    seed: int = 0
    # Give up after this many attempts; None: 2 * num_episodes + 10.
    max_attempts: int | None = None
    # Frames recorded after the success step (expert retreats / holds); >= the policy's horizon.
    post_success_steps: int = DEFAULT_POST_SUCCESS_STEPS
    # Perturbed execution (world-model-only data): Gaussian noise std added to every executed action,
    # one value or one per action dimension, in the env's action units; None records clean demos.
    action_noise_std: list[float] | None = None
    # Demo style: scripted (deterministic) or varied (seeded per episode; see the module docstring).
    demo_style: str = "scripted"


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
    finally:
        env.close()
    if kept < num_episodes:
        logger.warning("only %d of %d episodes kept after %d attempts", kept, num_episodes, attempted)
    return CollectSummary(dataset, kept, attempted, successes, elapsed, traces)


@parser.wrap()
def collect_cli(cfg: CollectConfig) -> CollectSummary:
    summary = collect(
        cfg.env,
        cfg.num_episodes,
        cfg.dataset.repo_id,
        cfg.dataset.root,
        keep_failed=cfg.keep_failed,
        seed=cfg.seed,
        use_videos=cfg.dataset.video,
        max_attempts=cfg.max_attempts,
        post_success_steps=cfg.post_success_steps,
        action_noise_std=cfg.action_noise_std,
        demo_style=cfg.demo_style,
    )
    print(summary.line())
    return summary


def main() -> None:
    logging.basicConfig(level=logging.INFO)
    collect_cli()


if __name__ == "__main__":
    main()
