"""``lerobot-fbwm-online-wm``: fine-tune the world model on the guided policy's own rollouts.

    lerobot-fbwm-online-wm --policy.path=outputs/train/fbwm/checkpoints/last/pretrained_model \\
        --policy.guidance=feedback --policy.guidance_step=0 --policy.num_candidates=16 \\
        --policy.candidate_noise=0.2 \\
        --dataset.repo_id=local/demos --dataset.root=DIR \\
        --env.type=fetch --env.task=FetchPickAndPlace-v4 --env.joint_noise_std=0.1 \\
        --rounds=3 --episodes=50 --steps=1000 --output_dir=outputs/online_wm \\
        [--unperturbed_share=0.5] [--calibration_episodes=20] [--batch_size=64]

Online World Modeling (Parthasarathy et al. 2025, arXiv 2512.09929): the world model is trained on
expert transitions, then queried on the chunks guidance proposes, which it has never seen. Each round
k = 1 .. ``rounds``:

1. roll out the current checkpoint *guided* (the ``--policy.*`` guidance fields) on ``episodes`` seeds
   of ``--env`` (the share ``unperturbed_share`` of them with ``joint_noise_std = 0``) and record them,
   with the actions that were executed and failures kept, as ``<output_dir>/round_<k>/rollouts``;
2. merge the training dataset and every round's rollouts so far into ``round_<k>/data`` (the training
   episodes first);
3. ``lerobot-train --policy.type=fbwm --policy.base_policy_path=<current>
   --policy.load_base_world_model=true --policy.freeze_base_policy=true
   --policy.world_model_only_from_episode=<demo episodes>`` for ``steps``: the diffusion policy is frozen,
   the world model continues from the current one and learns what really followed the chunks it
   ranked; the expert memory is rebuilt from the demos alone;
4. with ``calibration_episodes`` > 0, refit the OOD gate and the calibrated feedback gain on unguided
   rollouts in the unperturbed env (``lerobot-fbwm-calibrate --rollout_env``: the gain depends on the
   world model's residuals, which the round changed).

The next round rolls out the new checkpoint. Each round reports the world model's one-step latent error
on its own rollouts before and after its fine-tuning, and the rollouts' success rate.

On a robot, record the guided policy with ``lerobot-record`` (``--policy.path=<this checkpoint>``) and
pass that dataset as ``--recorded.repo_id=... --recorded.root=...`` instead of ``--env``: one round
fine-tunes on it. Python use: :func:`run_online_rounds`, :func:`online_round`.
"""

# No `from __future__ import annotations`: lerobot's parser.wrap and draccus read real annotation types.
import dataclasses
import json
import logging
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from lerobot.configs import parser
from lerobot.configs.default import DatasetConfig
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.configs import EnvConfig
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.utils.import_utils import register_third_party_plugins
from tqdm import tqdm

from lerobot_fbwm.configuration_fbwm import GUIDANCE_FIELDS, WINDOW_FIELDS, FeedbackGuidedDiffusionConfig
from lerobot_fbwm.value import SUCCESS_FEATURE

logger = logging.getLogger(__name__)

# fbwm fields the fine-tuning sets itself, or that LeRobot fills in (action names) or adopts from the
# wrapped checkpoint (the normalisation mapping).
_SET_BY_THE_ROUND = (
    "base_policy_path",
    "freeze_base_policy",
    "load_base_world_model",
    "world_model_only_from_episode",
    "wm_start_step",
    "action_feature_names",
    "normalization_mapping",
)
# Diffusion fields that are not architecture (so not adopted from the wrapped checkpoint) but that the
# fine-tuned checkpoint must keep: its sampler and its data windows.
_KEPT_DIFFUSION_FIELDS = ("num_inference_steps", "drop_n_last_frames", "pretrained_backbone_weights")
# LeRobot's diffusion LR schedule warms up over 500 steps; a round of a few hundred steps would spend
# most of it warming up.
MAX_WARMUP_SHARE = 0.1


@dataclass
class RecordedDatasetConfig:
    """Guided rollouts recorded elsewhere (``lerobot-record`` on the robot)."""

    repo_id: str
    root: str | None = None


@dataclass
class OnlineWorldModelConfig:
    # The checkpoint's training dataset (demos first; perturbed-execution episodes after them, if any).
    dataset: DatasetConfig
    output_dir: Path
    # The env the guided policy is rolled out in (one of this plugin's sims, e.g. the OOD env).
    env: EnvConfig | None = None
    # Or: guided rollouts recorded on a robot (then one round, no rollouts here).
    recorded: RecordedDatasetConfig | None = None
    policy: PreTrainedConfig | None = None
    rounds: int = 3
    episodes: int = 50
    unperturbed_share: float = 0.0
    steps: int = 1000
    batch_size: int = 64
    first_seed: int = 60_000
    rollout_batch_size: int = 10
    calibration_episodes: int = 0
    device: str | None = None
    # Extra lerobot-train flags for every round (e.g. --num_workers=1).
    train_flags: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        policy_path = parser.get_path_arg("policy")
        if not policy_path:
            raise ValueError("lerobot-fbwm-online-wm needs --policy.path=<fbwm checkpoint dir>.")
        self.policy = PreTrainedConfig.from_pretrained(
            policy_path, cli_overrides=parser.get_cli_overrides("policy")
        )
        self.policy.pretrained_path = Path(policy_path)
        if self.policy.type != "fbwm":
            raise ValueError(f"--policy.path must be an fbwm checkpoint, got a `{self.policy.type}` policy.")
        if self.device is not None:
            self.policy.device = self.device
        if (self.env is None) == (self.recorded is None):
            raise ValueError(
                "Pass either --env.* (roll out in a sim) or --recorded.* (rollouts recorded on a robot)."
            )
        if self.recorded is not None and self.rounds != 1:
            raise ValueError(
                "A recorded dataset is one round: pass --rounds=1 (record again for the next one)."
            )
        check_round_counts(self.rounds, self.episodes, self.steps, self.unperturbed_share)

    @classmethod
    def __get_path_fields__(cls) -> list[str]:
        return ["policy"]


def check_round_counts(rounds: int, episodes: int, steps: int, unperturbed_share: float) -> None:
    if rounds < 1 or episodes < 1 or steps < 1:
        raise ValueError(
            f"--rounds, --episodes and --steps must be >= 1, got {rounds}, {episodes} and {steps}."
        )
    if not 0.0 <= unperturbed_share <= 1.0:
        raise ValueError(f"--unperturbed_share must lie in [0, 1], got {unperturbed_share}.")


def guidance_of(config: FeedbackGuidedDiffusionConfig) -> dict[str, Any]:
    """The guidance fields of a config: the method the rollouts run."""
    return {name: getattr(config, name) for name in GUIDANCE_FIELDS}


def _flag_value(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, list | tuple):
        return "[" + ",".join(_flag_value(v) for v in value) + "]"
    if isinstance(value, str):  # quoted: the flags are read as YAML, where a bare `off` is False
        return json.dumps(value)
    return str(value)


def world_model_training_flags(
    checkpoint: Path,
    config: FeedbackGuidedDiffusionConfig,
    demo_episodes: int,
    steps: int,
    load_world_model: bool = True,
    overrides: dict[str, Any] | None = None,
) -> list[str]:
    """``lerobot-train`` flags that train ``checkpoint``'s world model with its policy frozen and every
    other setting (world-model size, losses, guidance defaults, memory) as the checkpoint has it, except
    ``overrides`` (fbwm field -> value, e.g. ``wm_ensemble_size``). ``load_world_model``: continue from
    the checkpoint's world model (online rounds) instead of training a new one from scratch."""
    diffusion_fields = {f.name for f in dataclasses.fields(DiffusionConfig)}
    kept = [
        f.name
        for f in dataclasses.fields(FeedbackGuidedDiffusionConfig)
        if (f.name not in diffusion_fields and f.name not in _SET_BY_THE_ROUND)
        or f.name in (*WINDOW_FIELDS, *_KEPT_DIFFUSION_FIELDS)
    ]
    values = {name: getattr(config, name) for name in kept} | (overrides or {})
    warmup = min(config.scheduler_warmup_steps, int(steps * MAX_WARMUP_SHARE))
    return [
        "--policy.type=fbwm",
        f"--policy.device={config.device}",
        "--policy.push_to_hub=false",
        f"--policy.base_policy_path={checkpoint}",
        f"--policy.load_base_world_model={_flag_value(load_world_model)}",
        "--policy.freeze_base_policy=true",
        # The wrapped world model is trained already (or the policy is): no warm-up without its loss.
        "--policy.wm_start_step=0",
        f"--policy.world_model_only_from_episode={demo_episodes}",
        f"--policy.scheduler_warmup_steps={warmup}",
        *(f"--policy.{name}={_flag_value(value)}" for name, value in values.items()),
    ]


def train_world_model(
    checkpoint: Path,
    dataset: tuple[str, Path | str],
    output_dir: Path,
    steps: int,
    batch_size: int,
    demo_episodes: int,
    load_world_model: bool = True,
    overrides: dict[str, Any] | None = None,
    train_flags: list[str] = (),
) -> Path:
    """One frozen-policy ``lerobot-train`` run of ``checkpoint``'s world model on ``dataset`` (its first
    ``demo_episodes`` build the expert memory); returns the new checkpoint."""
    from lerobot_fbwm.training import loader_workers, run_lerobot_train

    config = PreTrainedConfig.from_pretrained(str(checkpoint))
    flags = [
        *world_model_training_flags(checkpoint, config, demo_episodes, steps, load_world_model, overrides),
        f"--dataset.repo_id={dataset[0]}",
        f"--dataset.root={dataset[1]}",
        "--dataset.video_backend=pyav",
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        f"--save_freq={steps}",
        f"--log_freq={max(1, steps // 10)}",
        f"--num_workers={loader_workers(steps)}",
        "--env_eval_freq=0",
        "--wandb.enable=false",
        f"--output_dir={output_dir}",
        *train_flags,
    ]
    return run_lerobot_train(flags, output_dir, loader_workers(steps))


def demo_episode_count(config: FeedbackGuidedDiffusionConfig, dataset_episodes: int) -> int:
    """Episodes of the training dataset that are demos: the expert memory's, never the rollouts'."""
    start = config.world_model_only_from_episode
    return dataset_episodes if start is None else min(start, dataset_episodes)


def record_guided_rollouts(
    checkpoint: Path,
    env_configs: list[tuple[EnvConfig, list[int]]],
    guidance: dict[str, Any],
    repo_id: str,
    root: Path,
    batch_size: int,
    progress: bool = True,
) -> dict[str, Any]:
    """Roll ``checkpoint`` out with ``guidance`` on each (env, seeds) and write every episode (executed
    actions, failures kept) to a new LeRobot dataset at ``root``."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_fbwm.bench.evaluate import RolloutRecorder

    if root.exists():
        shutil.rmtree(root)
    first = env_configs[0][0]
    dataset = LeRobotDataset.create(
        repo_id,
        fps=first.fps,
        features={**first.dataset_features(False), **SUCCESS_FEATURE},
        root=root,
        use_videos=False,
        robot_type=first.type,
    )
    successes, frames = [], 0
    total = sum(len(seeds) for _, seeds in env_configs)
    with tqdm(total=total, desc="recording guided rollouts", disable=not progress) as bar:
        for env_cfg, seeds in env_configs:
            recorder = RolloutRecorder(checkpoint, env_cfg, batch_size)
            try:
                for episode, success in recorder.record(seeds, guidance):
                    for frame in episode:
                        dataset.add_frame({**frame, "task": env_cfg.task_description})
                    dataset.save_episode()
                    successes.append(success)
                    frames += len(episode)
                    bar.update(1)
            finally:
                recorder.close()
    dataset.finalize()
    return {
        "repo_id": repo_id,
        "root": str(root),
        "episodes": len(successes),
        "frames": frames,
        "success_rate": sum(successes) / len(successes),
    }


@torch.no_grad()
def world_model_error(checkpoint: Path, repo_id: str, root: str | Path | None) -> float:
    """The world model's one-step latent error (1/D)||z_{t+T_a} - f(z_t, A_t)||^2 over every executed
    chunk of a dataset, with the checkpoint's own encoder and processors."""
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_fbwm.calibration import demo_residual_chains, encode_demonstrations, open_demo_dataset
    from lerobot_fbwm.modeling_fbwm import FeedbackGuidedDiffusionPolicy

    policy = FeedbackGuidedDiffusionPolicy.from_pretrained(str(checkpoint)).eval()
    preprocessor, _ = make_pre_post_processors(
        policy.config,
        pretrained_path=str(checkpoint),
        preprocessor_overrides={"device_processor": {"device": str(policy.config.device)}},
    )
    dataset = open_demo_dataset(repo_id, root, policy.config.n_action_steps, video_backend="pyav")
    encoded = encode_demonstrations(policy, dataset, preprocessor, policy.config.calibration_batch_size)
    chains = demo_residual_chains(policy, *encoded)
    residuals = torch.cat([c for c in chains if len(c)])
    return float(residuals.pow(2).mean())


def online_round(
    checkpoint: Path,
    training_data: tuple[str, Path],
    rollouts: list[dict[str, Any]],
    round_dir: Path,
    steps: int,
    batch_size: int,
    train_flags: list[str] = (),
) -> dict[str, Any]:
    """Steps 2-3 of a round: merge the training data with ``rollouts`` (every round's so far, this one
    last) and fine-tune ``checkpoint``'s world model on it with the policy frozen. Returns the new
    checkpoint and the world model's error on this round's rollouts before and after."""
    from lerobot.datasets.dataset_tools import merge_datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    config = PreTrainedConfig.from_pretrained(str(checkpoint))
    training = LeRobotDataset(training_data[0], root=training_data[1])
    demo_episodes = demo_episode_count(config, training.num_episodes)
    data_root = round_dir / "data"
    if data_root.exists():
        shutil.rmtree(data_root)
    sources = [training, *(LeRobotDataset(r["repo_id"], root=r["root"]) for r in rollouts)]
    repo_id = f"local/online_wm_{round_dir.name}"
    merge_datasets(sources, repo_id, data_root)
    latest = rollouts[-1]
    before = world_model_error(checkpoint, latest["repo_id"], latest["root"])
    tuned = train_world_model(
        checkpoint,
        (repo_id, data_root),
        round_dir / "train",
        steps,
        batch_size,
        demo_episodes,
        train_flags=train_flags,
    )
    after = world_model_error(tuned, latest["repo_id"], latest["root"])
    return {
        "checkpoint": str(tuned),
        "data": {
            "repo_id": repo_id,
            "root": str(data_root),
            "episodes": sum(s.num_episodes for s in sources),
        },
        "demo_episodes": demo_episodes,
        "wm_error_before": before,
        "wm_error_after": after,
    }


def unperturbed(env: EnvConfig) -> EnvConfig:
    """``env`` without the initial-joint perturbation (as it is, for an env that has none)."""
    return dataclasses.replace(env, joint_noise_std=0.0) if hasattr(env, "joint_noise_std") else env


def rollout_envs(
    env: EnvConfig, seeds: list[int], unperturbed_share: float
) -> list[tuple[EnvConfig, list[int]]]:
    """The first ``unperturbed_share`` of the seeds in ``env`` without joint noise, the rest in ``env``."""
    count = round(len(seeds) * unperturbed_share)
    if count and not hasattr(env, "joint_noise_std"):
        raise ValueError(f"--unperturbed_share needs an env with `joint_noise_std`; {env.type} has none.")
    parts = []
    if count:
        parts.append((unperturbed(env), seeds[:count]))
    if count < len(seeds):
        parts.append((env, seeds[count:]))
    return parts


def run_online_rounds(
    checkpoint: Path,
    training_data: tuple[str, Path],
    env: EnvConfig,
    guidance: dict[str, Any],
    output_dir: Path,
    rounds: int,
    episodes: int,
    steps: int,
    batch_size: int,
    first_seed: int,
    unperturbed_share: float = 0.0,
    rollout_batch_size: int = 10,
    calibration_episodes: int = 0,
    train_flags: list[str] = (),
    progress: bool = True,
) -> dict[str, Any]:
    """Every round (module docstring); returns the per-round summaries and the final checkpoint."""
    from lerobot_fbwm.scripts.calibrate import calibrate_checkpoint_on_rollouts

    check_round_counts(rounds, episodes, steps, unperturbed_share)
    output_dir = Path(output_dir)
    history, rollouts, current = [], [], Path(checkpoint)
    for index in range(1, rounds + 1):
        round_dir = output_dir / f"round_{index}"
        start = first_seed + (index - 1) * 1000
        seeds = list(range(start, start + episodes))
        recorded = record_guided_rollouts(
            current,
            rollout_envs(env, seeds, unperturbed_share),
            guidance,
            f"local/online_wm_rollouts_{index}",
            round_dir / "rollouts",
            rollout_batch_size,
            progress,
        )
        rollouts.append(recorded)
        summary = online_round(current, training_data, rollouts, round_dir, steps, batch_size, train_flags)
        current = Path(summary["checkpoint"])
        if calibration_episodes:
            calibration_env = unperturbed(env)
            calibration_seeds = list(range(start + 500, start + 500 + calibration_episodes))
            calibrated = calibrate_checkpoint_on_rollouts(
                current, calibration_env, calibration_seeds, rollout_batch_size
            )
            summary["calibration"] = {k: v for k, v in calibrated.items() if k != "path"}
        summary["rollouts"] = recorded
        history.append(summary)
        logger.info(
            "online world model, round %d: %d rollouts (success %.2f); world-model error on them %.4f -> %.4f",
            index,
            recorded["episodes"],
            recorded["success_rate"],
            summary["wm_error_before"],
            summary["wm_error_after"],
        )
    result = {"rounds": history, "checkpoint": str(current), "guidance": guidance}
    output_dir.mkdir(parents=True, exist_ok=True)
    (output_dir / "online_wm.json").write_text(json.dumps(result, indent=2, default=str))
    return result


def print_rounds(result: dict[str, Any]) -> None:
    print(f"{'round':>5} {'episodes':>8} {'success':>8} {'WM error before':>16} {'after':>8}")
    for index, summary in enumerate(result["rounds"], start=1):
        rollouts = summary.get("rollouts") or {}
        print(
            f"{index:>5} {rollouts.get('episodes', '-'):>8} {rollouts.get('success_rate', float('nan')):>8.2f} "
            f"{summary['wm_error_before']:>16.4f} {summary['wm_error_after']:>8.4f}"
        )
    print(f"final checkpoint: {result['checkpoint']}")


@parser.wrap()
def online_world_model(cfg: OnlineWorldModelConfig) -> dict[str, Any]:
    checkpoint = Path(cfg.policy.pretrained_path)
    training_data = (cfg.dataset.repo_id, Path(cfg.dataset.root) if cfg.dataset.root else None)
    if cfg.recorded is not None:
        recorded = {"repo_id": cfg.recorded.repo_id, "root": cfg.recorded.root}
        summary = online_round(
            checkpoint,
            training_data,
            [recorded],
            Path(cfg.output_dir) / "round_1",
            cfg.steps,
            cfg.batch_size,
            cfg.train_flags,
        )
        result = {"rounds": [summary], "checkpoint": summary["checkpoint"], "guidance": None}
        Path(cfg.output_dir).mkdir(parents=True, exist_ok=True)
        (Path(cfg.output_dir) / "online_wm.json").write_text(json.dumps(result, indent=2, default=str))
    else:
        result = run_online_rounds(
            checkpoint,
            training_data,
            cfg.env,
            guidance_of(cfg.policy),
            cfg.output_dir,
            cfg.rounds,
            cfg.episodes,
            cfg.steps,
            cfg.batch_size,
            cfg.first_seed,
            cfg.unperturbed_share,
            cfg.rollout_batch_size,
            cfg.calibration_episodes,
            cfg.train_flags,
        )
    print_rounds(result)
    return result


def main() -> None:
    register_third_party_plugins()
    online_world_model()


if __name__ == "__main__":
    main()
