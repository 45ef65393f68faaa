"""Wrapping an already trained plain LeRobot ``diffusion`` checkpoint (frozen) inside ``fbwm``."""

from __future__ import annotations

import json
import os
from pathlib import Path

from huggingface_hub import hf_hub_download
from huggingface_hub.constants import SAFETENSORS_SINGLE_FILE
from huggingface_hub.errors import HfHubHTTPError, LocalEntryNotFoundError
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from safetensors.torch import load_file
from torch import Tensor

CONFIG_NAME = "config.json"
PREPROCESSOR_CONFIG = "policy_preprocessor.json"
NORMALIZER_STEP = "normalizer_processor"


def resolve_checkpoint_file(
    path_or_repo_id: str, filename: str, required: bool = True, revision: str | None = None
) -> Path | None:
    """Local path of ``filename`` inside a checkpoint directory or Hub repo (None if absent and optional)."""
    if os.path.isdir(path_or_repo_id):
        candidate = Path(path_or_repo_id) / filename
        if candidate.is_file():
            return candidate
        if required:
            raise FileNotFoundError(
                f"`{filename}` is missing from the checkpoint directory {path_or_repo_id}."
            )
        return None
    try:
        return Path(hf_hub_download(repo_id=path_or_repo_id, filename=filename, revision=revision))
    except (HfHubHTTPError, LocalEntryNotFoundError, ValueError, OSError) as err:
        if required:
            raise FileNotFoundError(
                f"Could not get `{filename}` of `{path_or_repo_id}`: not a local directory, and the Hub "
                f"download failed ({type(err).__name__}: {err})."
            ) from err
        return None


# Checkpoints whose `diffusion.*` weights can be wrapped: plain diffusion, or another fbwm checkpoint
# (to retrain only its world model, e.g. on extra data).
WRAPPABLE_POLICY_TYPES = ("diffusion", "fbwm")


def load_base_diffusion_config(path_or_repo_id: str, required: bool = True) -> DiffusionConfig | None:
    """The (Diffusion)Config of a wrappable checkpoint, refusing other policy types."""
    config_file = resolve_checkpoint_file(path_or_repo_id, CONFIG_NAME, required=required)
    if config_file is None:
        return None
    policy_type = json.loads(config_file.read_text()).get("type")
    if policy_type not in WRAPPABLE_POLICY_TYPES:
        raise ValueError(
            f"`base_policy_path` must point to a LeRobot `diffusion` (or `fbwm`) checkpoint; "
            f"{path_or_repo_id} holds a `{policy_type}` policy."
        )
    return PreTrainedConfig.from_pretrained(str(config_file.parent))


def base_policy_weights_file(path_or_repo_id: str) -> Path:
    return resolve_checkpoint_file(path_or_repo_id, SAFETENSORS_SINGLE_FILE, required=True)


def base_policy_stats(path_or_repo_id: str) -> dict[str, dict[str, Tensor]]:
    """The normalisation stats the wrapped policy was trained with (its saved normalizer step).

    A wrapped policy must see its inputs scaled exactly as in its own training, whatever dataset the
    world model is now trained on.
    """
    config_file = resolve_checkpoint_file(path_or_repo_id, PREPROCESSOR_CONFIG)
    steps = json.loads(config_file.read_text()).get("steps", [])
    state_files = [s.get("state_file") for s in steps if s.get("registry_name") == NORMALIZER_STEP]
    if not state_files or not state_files[0]:
        raise ValueError(
            f"{path_or_repo_id}/{PREPROCESSOR_CONFIG} has no `{NORMALIZER_STEP}` step with saved stats; "
            "cannot reproduce the wrapped policy's normalisation."
        )
    stats: dict[str, dict[str, Tensor]] = {}
    for flat_key, tensor in load_file(str(resolve_checkpoint_file(path_or_repo_id, state_files[0]))).items():
        key, stat_name = flat_key.rsplit(".", 1)
        stats.setdefault(key, {})[stat_name] = tensor
    return stats
