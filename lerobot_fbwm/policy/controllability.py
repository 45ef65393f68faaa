"""Action-aware (controllability) weights (docs/method.md, Eqs. weight_calcu and weight_normalize).

    w_j       = (1/M) sum_i Var_{a ~ A_demo}( [f(z_i, a)]_j )   M demo states, K demo action chunks
    w_bar_j   = w_j / (mean_k w_k + 1e-8)
    w_j^beta  = 1 + beta (w_bar_j - 1)                          beta = 0 gives uniform weights

Latent dimensions the actions can move get more weight in the guidance energy.
"""

from __future__ import annotations

import torch
from torch import Tensor

from lerobot_fbwm.policy.world_model import LatentWorldModel

NORMALIZATION_EPS = 1e-8


def uniformly_spaced_indices(num_items: int, num_samples: int) -> Tensor:
    """``num_samples`` indices spread evenly over ``range(num_items)`` (all of them if fewer)."""
    if num_items <= num_samples:
        return torch.arange(num_items)
    return torch.linspace(0, num_items - 1, num_samples).round().long()


@torch.no_grad()
def controllability_weights(world_model: LatentWorldModel, states: Tensor, action_chunks: Tensor) -> Tensor:
    """Raw weights w_j: per-dimension variance of f(z_i, a) over demo chunks a, averaged over states z_i.

    Args:
        states: (M, D) demo latents z_i.
        action_chunks: (K, T, A) demo action chunks, normalised like the policy's actions.
    Returns:
        (D,) non-negative weights.
    """
    num_states, num_chunks = states.shape[0], action_chunks.shape[0]
    if num_chunks < 2:
        raise ValueError("Controllability needs at least 2 action chunks to measure a variance.")
    latents = states[:, None, :].expand(num_states, num_chunks, states.shape[-1])
    chunks = action_chunks[None].expand(num_states, *action_chunks.shape)
    predictions = world_model(latents, chunks)  # (M, K, D)
    # Population variance over the action samples a ~ A_demo, then the mean over the M states.
    return predictions.var(dim=1, unbiased=False).mean(dim=0)


def normalize_weights(raw_weights: Tensor) -> Tensor:
    """w_bar_j = w_j / (mean_k w_k + 1e-8)."""
    return raw_weights / (raw_weights.mean() + NORMALIZATION_EPS)


def action_aware_weights(raw_weights: Tensor, beta: float) -> Tensor:
    """w_j^(beta) = 1 + beta (w_bar_j - 1); uniform (all ones) for beta = 0."""
    return 1.0 + beta * (normalize_weights(raw_weights) - 1.0)
