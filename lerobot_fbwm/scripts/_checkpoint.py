"""What the checkpoint-reading CLIs share: the ``--policy.path`` fbwm config, and the loaded policy with its
preprocessor and a dataset."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from lerobot.configs import parser
from lerobot.configs.policies import PreTrainedConfig


def fbwm_policy_config(command: str, device: str | None = None) -> PreTrainedConfig:
    """The config of the checkpoint named by ``--policy.path`` with the other ``--policy.*`` flags over it;
    refuses a missing path and a policy that is not fbwm."""
    policy_path = parser.get_path_arg("policy")
    if not policy_path:
        raise ValueError(f"{command} needs --policy.path=<fbwm checkpoint dir or Hub repo id>.")
    config = PreTrainedConfig.from_pretrained(policy_path, cli_overrides=parser.get_cli_overrides("policy"))
    config.pretrained_path = Path(policy_path)
    if config.type != "fbwm":
        raise ValueError(f"--policy.path must be an fbwm checkpoint, got a `{config.type}` policy.")
    if device is not None:
        config.device = device
    return config


def load_policy_and_dataset(policy_cfg: Any, dataset_cfg: Any) -> tuple[Any, Any, Any]:
    """(policy, its preprocessor, the dataset with the world model's look-ahead frame)."""
    from lerobot_fbwm.policy.calibration import load_policy_and_demos

    return load_policy_and_demos(
        policy_cfg, dataset_cfg.repo_id, dataset_cfg.root, video_backend=dataset_cfg.video_backend
    )
