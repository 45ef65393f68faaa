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
simulator allows (not paced to real time). Python use: :func:`lerobot_fbwm.sim.collection.collect`.

``--demo_style=varied`` draws, per episode from its seed, what a proficient teleoperator varies: the
approach direction and height (a via-point), the speed profile, the grasp offset, short pauses and an
occasional corrective re-approach (``sim/envs/experts.py``: ``FetchPickVariation``, ``R1LiteVariation``).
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
from dataclasses import dataclass, field

from lerobot.configs import parser
from lerobot.envs.configs import EnvConfig

from lerobot_fbwm.sim.collection import DEFAULT_POST_SUCCESS_STEPS, CollectSummary, collect
from lerobot_fbwm.sim.envs.configs import R1LiteSimEnvConfig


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


# ``collect`` stays importable from here, as the module docstring's Python use names it.
__all__ = ["CollectConfig", "CollectDatasetConfig", "CollectSummary", "collect", "collect_cli", "main"]
