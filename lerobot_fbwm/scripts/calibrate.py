"""``lerobot-fbwm-calibrate``: (re)build the expert latent memory and controllability weights.

    lerobot-fbwm-calibrate --policy.path=outputs/train/.../pretrained_model \
        --dataset.repo_id=user/demos [--dataset.root=DIR] [--output_dir=DIR]

For a checkpoint trained elsewhere or on other demonstrations. Writes ``expert_memory.safetensors``
into the checkpoint directory (or ``--output_dir``, which then gets a full copy of the checkpoint).
"""

import logging
import shutil
from dataclasses import dataclass
from pathlib import Path

from lerobot.configs import parser
from lerobot.configs.default import DatasetConfig
from lerobot.configs.policies import PreTrainedConfig
from lerobot.utils.import_utils import register_third_party_plugins

from lerobot_fbwm.expert_memory import EXPERT_MEMORY_FILE


@dataclass
class CalibrateConfig:
    dataset: DatasetConfig
    policy: PreTrainedConfig | None = None
    # Where to write the calibrated checkpoint; defaults to the (local) policy directory itself.
    output_dir: Path | None = None
    device: str | None = None

    def __post_init__(self) -> None:
        policy_path = parser.get_path_arg("policy")
        if not policy_path:
            raise ValueError(
                "lerobot-fbwm-calibrate needs --policy.path=<fbwm checkpoint dir or Hub repo id>."
            )
        self.policy = PreTrainedConfig.from_pretrained(
            policy_path, cli_overrides=parser.get_cli_overrides("policy")
        )
        self.policy.pretrained_path = Path(policy_path)
        if self.policy.type != "fbwm":
            raise ValueError(f"--policy.path must be an fbwm checkpoint, got a `{self.policy.type}` policy.")
        if self.output_dir is None:
            if not Path(policy_path).is_dir():
                raise ValueError("The policy comes from the Hub: pass --output_dir for the calibrated copy.")
            self.output_dir = Path(policy_path)
        if self.device is not None:
            self.policy.device = self.device

    @classmethod
    def __get_path_fields__(cls) -> list[str]:
        return ["policy"]


def calibrate_checkpoint(cfg: CalibrateConfig) -> Path:
    """Load the checkpoint and its preprocessor, encode the dataset, write the memory file."""
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_fbwm.calibration import open_demo_dataset
    from lerobot_fbwm.modeling_fbwm import FeedbackGuidedDiffusionPolicy

    source = str(cfg.policy.pretrained_path)
    policy = FeedbackGuidedDiffusionPolicy.from_pretrained(source, config=cfg.policy)
    preprocessor, _ = make_pre_post_processors(
        cfg.policy,
        pretrained_path=source,
        preprocessor_overrides={"device_processor": {"device": cfg.policy.device}},
    )
    dataset = open_demo_dataset(
        cfg.dataset.repo_id,
        cfg.dataset.root,
        cfg.policy.n_action_steps,
        video_backend=cfg.dataset.video_backend,
    )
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
    return path


@parser.wrap()
def calibrate(cfg: CalibrateConfig) -> Path:
    return calibrate_checkpoint(cfg)


def main() -> None:
    logging.basicConfig(level=logging.INFO)
    register_third_party_plugins()
    calibrate()


__all__ = ["CalibrateConfig", "EXPERT_MEMORY_FILE", "calibrate_checkpoint", "main"]


if __name__ == "__main__":
    main()
