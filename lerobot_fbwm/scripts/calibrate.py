"""``lerobot-fbwm-calibrate``: (re)build the expert latent memory and controllability weights.

    lerobot-fbwm-calibrate --policy.path=outputs/train/.../pretrained_model \
        --dataset.repo_id=user/demos [--dataset.root=DIR] [--output_dir=DIR] \
        [--rollout_env.type=r1lite_sim --rollout_env.task=pick_place --rollout_episodes=20]

For a checkpoint trained elsewhere or on other demonstrations. Writes ``expert_memory.safetensors``
into the checkpoint directory (or ``--output_dir``, which then gets a full copy of the checkpoint).
With ``--rollout_env`` (an unperturbed, in-distribution env) the OOD gate's reference distances and the
calibrated feedback gain come from the policy's own unguided rollouts there instead of the demos.
"""

import logging
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lerobot.configs import parser
from lerobot.configs.default import DatasetConfig
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.configs import EnvConfig
from lerobot.utils.import_utils import register_third_party_plugins

from lerobot_fbwm.policy.expert_memory import EXPERT_MEMORY_FILE
from lerobot_fbwm.scripts._checkpoint import fbwm_policy_config, load_policy_and_dataset
from lerobot_fbwm.sim.rollouts import calibrate_checkpoint_on_rollouts


@dataclass
class CalibrateConfig:
    dataset: DatasetConfig
    policy: PreTrainedConfig | None = None
    # Where to write the calibrated checkpoint; defaults to the (local) policy directory itself.
    output_dir: Path | None = None
    device: str | None = None
    # The OOD gate and the feedback gain from the policy's own unguided rollouts in this env (in
    # distribution: no perturbation).
    rollout_env: EnvConfig | None = None
    rollout_episodes: int = 20
    rollout_first_seed: int = 30_000
    rollout_batch_size: int = 10

    def __post_init__(self) -> None:
        self.policy = fbwm_policy_config("lerobot-fbwm-calibrate")
        policy_path = str(self.policy.pretrained_path)
        if self.output_dir is None:
            if not Path(policy_path).is_dir():
                raise ValueError("The policy comes from the Hub: pass --output_dir for the calibrated copy.")
            self.output_dir = Path(policy_path)
        if self.device is not None:
            self.policy.device = self.device
        if self.rollout_env is not None and self.rollout_episodes < 1:
            raise ValueError(f"--rollout_episodes must be at least 1, got {self.rollout_episodes}.")

    @classmethod
    def __get_path_fields__(cls) -> list[str]:
        return ["policy"]


def calibrate_checkpoint(cfg: CalibrateConfig) -> Path:
    """Load the checkpoint and its preprocessor, encode the dataset, write the memory file."""
    source = str(cfg.policy.pretrained_path)
    policy, preprocessor, dataset = load_policy_and_dataset(cfg.policy, cfg.dataset)
    summary = policy.calibrate(dataset, preprocessor)
    output_dir = Path(cfg.output_dir)
    if Path(source).is_dir() and output_dir.resolve() != Path(source).resolve():
        shutil.copytree(source, output_dir, dirs_exist_ok=True)
    output_dir.mkdir(parents=True, exist_ok=True)
    path = policy.expert_memory.save(output_dir)
    print(
        f"fbwm calibration: {int(summary['memory_size'])} expert latents from {dataset.num_episodes} episodes of "
        f"{cfg.dataset.repo_id}; controllability max/mean {summary['controllability_max_over_mean']:.2f}; "
        f"wrote {path}"
    )
    if cfg.rollout_env is not None:
        calibrate_on_own_rollouts(cfg, output_dir)
    return path


def calibrate_on_own_rollouts(cfg: CalibrateConfig, checkpoint: Path) -> dict[str, Any]:
    """``--rollout_env``: the gate's distances and the feedback gain from the policy's own rollouts."""
    seeds = list(range(cfg.rollout_first_seed, cfg.rollout_first_seed + cfg.rollout_episodes))
    summary = calibrate_checkpoint_on_rollouts(
        checkpoint, cfg.rollout_env, seeds, cfg.rollout_batch_size, config=cfg.policy
    )
    demo = summary["demo_q95"]
    print(
        f"fbwm OOD gate: {summary['num_latents']} latents from {summary['source']}; 0.95 quantile of the "
        f"nearest-expert distance {summary['rollout_q95']:.3f} (held-out demo frames: "
        f"{'—' if demo is None else f'{demo:.3f}'})"
    )
    gain = summary["gain"]
    if gain is None:
        print("fbwm feedback gain: no episode ran two executed chunks; the demo gain stays.")
    else:
        demo_gain = summary["demo_gain_reduction"]
        print(
            f"fbwm feedback gain: fed back on {gain['dims_fed_back']}/{gain['dims']} latent dims, mean dt*L "
            f"{gain['mean_scaled_gain']:.3f}; one-step latent MSE on these rollouts {-gain['reduction']:+.1%} "
            f"(demo-calibrated gain: {'—' if demo_gain is None else f'{-demo_gain:+.1%}'})"
        )
    print(f"wrote {summary['path']}")
    return summary


@parser.wrap()
def calibrate(cfg: CalibrateConfig) -> Path:
    return calibrate_checkpoint(cfg)


def main() -> None:
    logging.basicConfig(level=logging.INFO)
    register_third_party_plugins()
    calibrate()


__all__ = [
    "CalibrateConfig",
    "EXPERT_MEMORY_FILE",
    "calibrate_checkpoint",
    "calibrate_checkpoint_on_rollouts",
    "calibrate_on_own_rollouts",
    "main",
]


if __name__ == "__main__":
    main()
