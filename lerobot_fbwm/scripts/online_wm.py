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
fine-tunes on it. Python use: :func:`lerobot_fbwm.bench.studies.online_world_model.run_online_rounds`,
:func:`lerobot_fbwm.bench.studies.online_world_model.online_round`.
"""

# No `from __future__ import annotations`: lerobot's parser.wrap and draccus read real annotation types.
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lerobot.configs import parser
from lerobot.configs.default import DatasetConfig
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.configs import EnvConfig
from lerobot.utils.import_utils import register_third_party_plugins

from lerobot_fbwm.bench.studies.online_world_model import (
    check_round_counts,
    guidance_of,
    online_round,
    run_online_rounds,
)
from lerobot_fbwm.scripts._checkpoint import fbwm_policy_config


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
        self.policy = fbwm_policy_config("lerobot-fbwm-online-wm", self.device)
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
