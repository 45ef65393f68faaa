"""Build the expert latent memory and the controllability weights from a demonstration dataset.

Used when ``lerobot-train`` saves a checkpoint (so it is ready for guided inference) and by
``lerobot-fbwm-calibrate``. Every frame is encoded with the policy's final encoder, in eval mode.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import ACTION
from torch import Tensor

from lerobot_fbwm.controllability import controllability_weights, uniformly_spaced_indices

if TYPE_CHECKING:
    from lerobot_fbwm.modeling_fbwm import FeedbackGuidedDiffusionPolicy

CONTROLLABILITY_SEED = 0


def open_demo_dataset(
    repo_id: str, root: str | Path | None, chunk_length: int, video_backend: str | None = None
) -> LeRobotDataset:
    """Single observation frames plus the executed action chunk that starts at each frame."""
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    delta_timestamps = {ACTION: [i / meta.fps for i in range(chunk_length)]}
    return LeRobotDataset(repo_id, root=root, delta_timestamps=delta_timestamps, video_backend=video_backend)


@torch.no_grad()
def encode_demonstrations(
    policy: FeedbackGuidedDiffusionPolicy, dataset: LeRobotDataset, preprocessor: Any, batch_size: int
) -> tuple[Tensor, Tensor, Tensor]:
    """Latents z = psi(o) of every frame, its executed chunk and whether that chunk is unpadded."""
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=0)
    latents, chunks, valid = [], [], []
    for batch in loader:
        batch = preprocessor(batch)
        frames = {k: v[:, None] for k, v in batch.items() if k in policy.config.input_features}
        latents.append(policy.encode_frames(frames)[:, 0])
        chunks.append(batch[ACTION])
        pad = batch.get(f"{ACTION}_is_pad")
        valid.append(torch.ones(len(batch[ACTION]), dtype=torch.bool) if pad is None else ~pad.any(-1).cpu())
    return torch.cat(latents), torch.cat(chunks), torch.cat(valid)


def calibrate_policy(
    policy: FeedbackGuidedDiffusionPolicy, dataset: LeRobotDataset, preprocessor: Any
) -> dict[str, float]:
    """Fill ``policy.expert_memory`` (latents + raw controllability weights) from demonstrations."""
    cfg = policy.config
    was_training = policy.training
    policy.eval()
    try:
        latents, chunks, valid = encode_demonstrations(
            policy, dataset, preprocessor, cfg.calibration_batch_size
        )
        if cfg.memory_max_frames is not None:
            keep = uniformly_spaced_indices(len(latents), cfg.memory_max_frames).to(latents.device)
            memory_latents = latents[keep]
        else:
            memory_latents = latents
        state_index = uniformly_spaced_indices(len(latents), cfg.controllability_num_states).to(
            latents.device
        )
        candidate_chunks = chunks[valid.to(chunks.device)]
        if len(candidate_chunks) < 2:
            candidate_chunks = chunks
        generator = torch.Generator().manual_seed(CONTROLLABILITY_SEED)
        # K demo chunks per state, drawn independently for every state (a ~ A_demo).
        picks = torch.randint(
            len(candidate_chunks), (len(state_index), cfg.controllability_num_actions), generator=generator
        ).to(chunks.device)
        raw = torch.stack(
            [
                controllability_weights(policy.world_model, latents[i : i + 1], candidate_chunks[p])
                for i, p in zip(state_index.tolist(), picks, strict=True)
            ]
        ).mean(0)
    finally:
        policy.train(was_training)
    metadata = {
        "dataset_repo_id": dataset.repo_id,
        "num_frames": str(len(latents)),
        "num_episodes": str(dataset.num_episodes),
        "train_step": str(int(policy.train_step)),
    }
    policy.expert_memory.set(memory_latents, raw, metadata)
    summary = {
        "memory_size": float(len(memory_latents)),
        "controllability_max_over_mean": float(raw.max() / raw.mean()),
    }
    logging.info(
        "fbwm expert memory: %d latents from %s; weights max/mean %.2f",
        len(memory_latents),
        dataset.repo_id,
        summary["controllability_max_over_mean"],
    )
    return summary
