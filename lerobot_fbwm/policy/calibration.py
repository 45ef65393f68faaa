"""Build the expert latent memory and the controllability weights from a demonstration dataset.

Used when ``lerobot-train`` saves a checkpoint (so it is ready for guided inference) and by
``lerobot-fbwm-calibrate``. Every frame is encoded with the policy's final encoder, in eval mode.
The same pass stores the calibrated feedback gain (``policy/feedback_gain.py``, from the one-step residuals
of the world model on the demos) and the held-out nearest-expert distances of the OOD gate;
``calibrate_on_rollouts`` refits both on the policy's own unguided rollouts.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Protocol

import torch
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import ACTION
from torch import Tensor
from tqdm import tqdm

from lerobot_fbwm.policy.configuration_fbwm import FeedbackGuidedDiffusionConfig
from lerobot_fbwm.policy.controllability import controllability_weights, uniformly_spaced_indices
from lerobot_fbwm.policy.expert_memory import ExpertLatentMemory
from lerobot_fbwm.policy.feedback_gain import calibrate_gain, one_step_reduction, residual_chains
from lerobot_fbwm.policy.world_model import LatentWorldModel


class CalibratedPolicy(Protocol):
    """What calibration needs of the policy (FeedbackGuidedDiffusionPolicy), so that the policy module
    can import this one without a cycle."""

    config: FeedbackGuidedDiffusionConfig
    world_model: LatentWorldModel
    expert_memory: ExpertLatentMemory
    train_step: Tensor
    training: bool

    def encode_frames(self, frames: dict[str, Tensor]) -> Tensor: ...

    def train(self, mode: bool = True) -> Any: ...

    def eval(self) -> Any: ...


CONTROLLABILITY_SEED = 0
# Demo frames whose held-out nearest-expert distance is measured for the OOD gate's threshold.
GATE_QUERY_FRAMES = 2000


def open_demo_dataset(
    repo_id: str, root: str | Path | None, chunk_length: int, video_backend: str | None = None
) -> LeRobotDataset:
    """Single observation frames plus the executed action chunk that starts at each frame."""
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    delta_timestamps = {ACTION: [i / meta.fps for i in range(chunk_length)]}
    return LeRobotDataset(repo_id, root=root, delta_timestamps=delta_timestamps, video_backend=video_backend)


def load_policy_and_demos(
    policy_cfg: Any, repo_id: str, root: str | Path | None, video_backend: str | None = None
) -> tuple[Any, Any, LeRobotDataset]:
    """(fbwm policy of ``policy_cfg.pretrained_path``, its preprocessor, the demo dataset with the executed
    chunk of each frame): what calibrating a checkpoint reads."""
    # The class through LeRobot's registry: modeling_fbwm imports this module.
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    source = str(policy_cfg.pretrained_path)
    policy = get_policy_class(policy_cfg.type).from_pretrained(source, config=policy_cfg)
    preprocessor, _ = make_pre_post_processors(
        policy_cfg,
        pretrained_path=source,
        preprocessor_overrides={"device_processor": {"device": policy_cfg.device}},
    )
    dataset = open_demo_dataset(repo_id, root, policy_cfg.n_action_steps, video_backend=video_backend)
    return policy, preprocessor, dataset


@torch.no_grad()
def encode_demonstrations(
    policy: CalibratedPolicy, dataset: LeRobotDataset, preprocessor: Any, batch_size: int
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Latents z = psi(o) of every frame, its executed chunk, whether that chunk is unpadded, and
    the frame's episode index."""
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=0)
    latents, chunks, valid, episodes = [], [], [], []
    # Runs at every checkpoint save; the bar shows on a terminal only (disable=None), not in CI logs.
    for batch in tqdm(loader, desc="fbwm: encoding demos", unit="batch", leave=False, disable=None):
        episodes.append(torch.as_tensor(batch["episode_index"]).reshape(-1).cpu())
        batch = preprocessor(batch)
        frames = {k: v[:, None] for k, v in batch.items() if k in policy.config.input_features}
        latents.append(policy.encode_frames(frames)[:, 0])
        chunks.append(batch[ACTION])
        pad = batch.get(f"{ACTION}_is_pad")
        valid.append(torch.ones(len(batch[ACTION]), dtype=torch.bool) if pad is None else ~pad.any(-1).cpu())
    return torch.cat(latents), torch.cat(chunks), torch.cat(valid), torch.cat(episodes)


@torch.no_grad()
def demo_residual_chains(
    policy: CalibratedPolicy, latents: Tensor, chunks: Tensor, valid: Tensor, episodes: Tensor
) -> list[Tensor]:
    """d_t = z_{t+1} - f(z_t, A_t) along the demos, one executed chunk apart, as per-episode chains."""
    stride = policy.config.n_action_steps
    following = torch.arange(len(latents)) + stride
    inside = following < len(latents)
    following = following.clamp(max=len(latents) - 1)
    available = valid.cpu() & inside & (episodes[following] == episodes)
    residuals = torch.zeros_like(latents)
    for start in range(0, len(latents), policy.config.calibration_batch_size):
        rows = slice(start, start + policy.config.calibration_batch_size)
        prediction = policy.world_model(latents[rows], chunks[rows])
        residuals[rows] = latents[following[rows].to(latents.device)] - prediction
    return residual_chains(residuals.cpu(), available, episodes, stride)


def held_out_distances(
    latents: Tensor,
    episodes: Tensor,
    memory_latents: Tensor,
    memory_episodes: Tensor,
    max_queries: int = GATE_QUERY_FRAMES,
) -> Tensor:
    """Nearest-expert distance of demo frames with their own episode left out of the memory.

    These are the distances a new in-distribution state has to the memory, which sets the OOD gate's
    threshold. Empty for a single-episode dataset.
    """
    if memory_episodes.unique().numel() < 2:
        return torch.empty(0)
    queries = uniformly_spaced_indices(len(latents), max_queries)
    memory = memory_latents.double()
    distances = []
    for block in queries.split(256):
        squared = torch.cdist(latents[block.to(latents.device)].double(), memory).pow(2)
        same_episode = episodes[block][:, None] == memory_episodes[None, :]
        squared[same_episode.to(squared.device)] = float("inf")
        distances.append(squared.min(dim=1).values.sqrt().float().cpu())
    return torch.cat(distances)


# Without an environment state, the episode context is this share of the latent dimensions, the ones the
# actions move least (lowest raw controllability): what the arm cannot change within an episode.
CONTEXT_LOW_CONTROLLABILITY_SHARE = 0.25


def context_dims(config: FeedbackGuidedDiffusionConfig, raw_weights: Tensor) -> tuple[Tensor, str]:
    """The latent dimensions of the episode context (the goal and the objects' start poses) and where
    they come from: the ``observation.environment_state`` slice of psi (its last dims) where the policy
    observes one, else the least controllable dims."""
    latent_dim = config.latent_dim
    if config.env_state_feature:
        size = config.env_state_feature.shape[0]
        return torch.arange(latent_dim - size, latent_dim), "observation.environment_state"
    count = max(1, round(CONTEXT_LOW_CONTROLLABILITY_SHARE * latent_dim))
    dims = raw_weights.detach().cpu().argsort()[:count].sort().values
    return dims, f"the {count} least controllable latent dims (no observation.environment_state)"


def demo_contexts(
    latents: Tensor, episodes: Tensor, memory_episodes: Tensor, dims: Tensor
) -> tuple[Tensor, Tensor]:
    """Each memory latent's demo (0 .. E-1 over the memory's episodes) and each demo's context: its first
    frame's latent at ``dims`` (E, C)."""
    demos = memory_episodes.unique(sorted=True)
    frame_demo = torch.searchsorted(demos, memory_episodes)
    first = torch.stack([(episodes == e).nonzero()[0, 0] for e in demos])
    return frame_demo, latents[first.to(latents.device)][:, dims.to(latents.device)].cpu()


def calibrate_on_rollouts(
    policy: CalibratedPolicy, latents: Tensor, residual_chains: list[Tensor], source: str
) -> dict[str, Any]:
    """Recalibrate the OOD gate and the feedback gain from the policy's own unguided in-distribution
    rollouts, instead of the demos.

    ``latents`` (N, D): the latents observed at the chunk starts; ``residual_chains``: per episode, its
    one-step residuals d_i (k, D) along the executed chunks. The gate's reference becomes the states this
    policy reaches unguided. The gain is refitted (``feedback_gain.calibrate_gain``) on the residuals of
    those rollouts: on its own training demos the world model's residual is white, so a demo-calibrated
    gain is ~0, while along rollouts the residual persists. Episodes shorter than two executed chunks give
    no residual pair; with none at all the demo gain stays and ``gain_source`` says so.

    Returns the 0.95 quantile of both gate references (demo: None when absent), the rollout gain's
    summary, and the one-step reduction of the demo gain on the same rollouts (None without one).
    """
    memory = policy.expert_memory
    if memory.is_empty:
        raise ValueError("Calibrating on rollouts needs the expert memory first (calibrate on demos).")
    if latents.ndim != 2 or latents.shape[0] == 0:
        raise ValueError(f"Rollout latents must be a non-empty (N, D) tensor, got {tuple(latents.shape)}.")
    demo_q95 = memory.gate_threshold(0.95) if memory.gate_distances.numel() else None
    with torch.no_grad():
        distances = memory.nearest_distance(latents.to(memory.latents.device))
    memory.set_calibration(gate_distances=distances)
    memory.metadata["gate_source"] = source
    summary: dict[str, Any] = {
        "rollout_q95": memory.gate_threshold(0.95),
        "demo_q95": demo_q95,
        "num_latents": len(latents),
    }
    chains = [c.detach().cpu() for c in residual_chains if len(c) > 1]
    if not chains:
        summary["gain"] = None
        previous = memory.metadata.get("gain_source", "demos")
        memory.metadata["gain_source"] = f"{previous} (not refitted: {source} ran under two executed chunks)"
        return summary
    demo_gain = memory.feedback_gain_dt.detach().cpu()
    summary["demo_gain_reduction"] = one_step_reduction(chains, demo_gain) if demo_gain.numel() else None
    gain = calibrate_gain(chains)
    memory.set_calibration(feedback_gain_dt=gain["scaled_gain"], residual_autocorrelation=gain["rho"])
    memory.metadata["gain_source"] = source
    summary["gain"] = {
        "reduction": gain["measured_reduction"],
        "mean_scaled_gain": float(gain["scaled_gain"].mean()),
        "dims_fed_back": int((gain["scaled_gain"] > 0).sum()),
        "dims": int(gain["scaled_gain"].numel()),
        "residual_pairs": sum(len(c) - 1 for c in chains),
    }
    return summary


def calibrate_policy(
    policy: CalibratedPolicy, dataset: LeRobotDataset, preprocessor: Any
) -> dict[str, float]:
    """Fill ``policy.expert_memory`` (latents + raw controllability weights) from demonstrations."""
    cfg = policy.config
    was_training = policy.training
    policy.eval()
    try:
        latents, chunks, valid, episodes = encode_demonstrations(
            policy, dataset, preprocessor, cfg.calibration_batch_size
        )
        if cfg.world_model_only_from_episode is not None:
            # Perturbed-execution episodes are not demonstrations: guidance pulls towards expert states.
            demo = episodes < cfg.world_model_only_from_episode
            if not demo.any():
                raise ValueError(
                    f"Every episode of {dataset.repo_id} has an index >= world_model_only_from_episode = "
                    f"{cfg.world_model_only_from_episode}: there is no demonstration to build the memory from."
                )
            latents, chunks = latents[demo.to(latents.device)], chunks[demo.to(chunks.device)]
            valid, episodes = valid[demo], episodes[demo]
        if cfg.memory_max_frames is not None:
            keep = uniformly_spaced_indices(len(latents), cfg.memory_max_frames).to(latents.device)
            memory_latents, memory_episodes = latents[keep], episodes[keep.cpu()]
        else:
            memory_latents, memory_episodes = latents, episodes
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
        dims, context_source = context_dims(cfg, raw)
        frame_demo, contexts = demo_contexts(latents, episodes, memory_episodes, dims)
        chains = demo_residual_chains(policy, latents, chunks, valid, episodes)
        gain = calibrate_gain(chains) if chains else None
        gate_distances = held_out_distances(latents, episodes, memory_latents, memory_episodes)
    finally:
        policy.train(was_training)
    metadata = {
        "dataset_repo_id": dataset.repo_id,
        "num_frames": str(len(latents)),
        "num_episodes": str(dataset.num_episodes),
        "train_step": str(int(policy.train_step)),
        "gate_source": f"held-out demo frames of {dataset.repo_id}",
        "gain_source": f"demo residuals of {dataset.repo_id}",
        "context_source": context_source,
    }
    policy.expert_memory.set(memory_latents, raw, metadata)
    policy.expert_memory.set_context(frame_demo, contexts, dims)
    summary = {
        "memory_size": float(len(memory_latents)),
        "controllability_max_over_mean": float(raw.max() / raw.mean()),
    }
    if gain is not None:
        policy.expert_memory.set_calibration(
            feedback_gain_dt=gain["scaled_gain"], residual_autocorrelation=gain["rho"]
        )
        summary["calibrated_gain_mean"] = float(gain["scaled_gain"].mean() / cfg.feedback_dt)
        summary["calibrated_one_step_reduction"] = gain["measured_reduction"]
    else:
        logging.warning("fbwm: demos too short for two control steps; no calibrated feedback gain stored.")
    if gate_distances.numel():
        policy.expert_memory.set_calibration(gate_distances=gate_distances)
    logging.info(
        "fbwm expert memory: %d latents from %s; weights max/mean %.2f",
        len(memory_latents),
        dataset.repo_id,
        summary["controllability_max_over_mean"],
    )
    return summary
