"""A per-dimension feedback gain calibrated from demo residuals (docs/method.md "Calibrated gain").

Project choice, beyond the paper. With the one-step residual d_t = z_{t+1} - f(z_t, A_t) modelled per
latent dimension as AR(1), d_t = rho d_{t-1} + w_t (unit variance), and g = dt * l, the observer's
residual is e_t = sum_k (1 - g)^k d_{t-1-k}, and the corrected one-step error d_t - g e_t has variance

    J(g; rho) = 1 - 2 g rho / (1 - (1-g) rho) + g (1 + (1-g) rho) / ((2 - g)(1 - (1-g) rho))

relative to the open-loop error (J(0) = 1). The calibrated gain is g* = argmin_g J on [0, 2): 0 for a
white residual (in fact for every rho <= 1/3), and g* -> 1 (deadbeat, l = 1/dt: the persistent-bias
gain that cancels a constant residual after one step) as rho -> 1. rho is the uncentred lag-1
autocorrelation, so a constant bias counts as persistence.
"""

from __future__ import annotations

import torch
from torch import Tensor

# Candidate values of g = dt * l searched for the minimum of J (stable range [0, 2)).
GAIN_GRID = torch.linspace(0.0, 1.99, 400, dtype=torch.float64)


def ar1_one_step_error(scaled_gain: Tensor, rho: Tensor) -> Tensor:
    """J(g; rho): corrected over open-loop one-step error variance under an AR(1) residual."""
    g, r = torch.as_tensor(scaled_gain, dtype=torch.float64), torch.as_tensor(rho, dtype=torch.float64)
    a = 1 - g
    return 1 - 2 * g * r / (1 - a * r) + g * (1 + a * r) / ((2 - g) * (1 - a * r))


def optimal_scaled_gain(rho: Tensor) -> Tensor:
    """g* = argmin J(g; rho) per dimension; 0 where rho <= 0 (no persistence to feed back)."""
    rho = torch.as_tensor(rho, dtype=torch.float64).clamp(max=1 - 1e-6)
    errors = ar1_one_step_error(GAIN_GRID[:, None], rho.clamp(min=0)[None, :])  # (G, D)
    gain = GAIN_GRID[errors.argmin(dim=0)]
    return torch.where(rho > 0, gain, torch.zeros_like(gain))


def lag_one_autocorrelation(residuals: Tensor, next_residuals: Tensor) -> Tensor:
    """Uncentred lag-1 autocorrelation per dimension from pairs (d_t, d_{t+1}), each (N, D)."""
    numerator = (residuals * next_residuals).sum(0)
    denominator = (residuals.pow(2).sum(0) * next_residuals.pow(2).sum(0)).sqrt()
    return numerator / denominator.clamp(min=1e-12)


def residual_chains(residuals: Tensor, available: Tensor, episode_index: Tensor, stride: int) -> list[Tensor]:
    """Sequences d_0, d_1, ... of residuals one control step (``stride`` frames) apart, per episode.

    Args:
        residuals: (N, D) residual at each frame (anything where not ``available``).
        available: (N,) whether frame i has a residual.
        episode_index: (N,) episode of each frame, frames of an episode contiguous and in order.
    """
    chains = []
    episodes = episode_index.tolist()
    starts = [i for i in range(len(episodes)) if i == 0 or episodes[i] != episodes[i - 1]]
    bounds = list(zip(starts, [*starts[1:], len(episodes)], strict=True))
    for start, end in bounds:
        for offset in range(start, min(start + stride, end)):
            frames = list(range(offset, end, stride))
            chain: list[int] = []
            for frame in frames:
                if available[frame]:
                    chain.append(frame)
                    continue
                if len(chain) > 1:
                    chains.append(residuals[chain])
                chain = []
            if len(chain) > 1:
                chains.append(residuals[chain])
    return chains


def one_step_errors(chains: list[Tensor], scaled_gain: Tensor) -> tuple[Tensor, Tensor]:
    """Per-dimension sums of squared one-step errors, open loop (d_t) and corrected (d_t - g e_t).

    Runs the observer's residual recursion e_{t+1} = (1 - g) e_t + d_t along every chain (e_0 = 0).
    """
    length = max(len(c) for c in chains)
    padded = torch.zeros(len(chains), length, chains[0].shape[-1], dtype=torch.float64)
    mask = torch.zeros(len(chains), length, 1, dtype=torch.float64)
    for row, chain in enumerate(chains):
        padded[row, : len(chain)] = chain.to(torch.float64)
        mask[row, : len(chain)] = 1.0
    g = scaled_gain.to(torch.float64)
    residual = torch.zeros_like(padded[:, 0])
    open_loop = torch.zeros_like(g.expand(padded.shape[-1]))
    corrected = torch.zeros_like(open_loop)
    for t in range(length):
        d, valid = padded[:, t], mask[:, t]
        open_loop = open_loop + (valid * d**2).sum(0)
        corrected = corrected + (valid * (d - g * residual) ** 2).sum(0)
        residual = (1 - g) * residual + d
    return open_loop, corrected


def one_step_reduction(chains: list[Tensor], scaled_gain: Tensor) -> float:
    """Measured 1 - MSE_corrected / MSE_open-loop of the one-step prediction along ``chains``."""
    open_loop, corrected = one_step_errors(chains, scaled_gain)
    return float(1 - corrected.sum() / open_loop.sum().clamp(min=1e-12))


def calibrate_gain(chains: list[Tensor]) -> dict[str, Tensor | float]:
    """rho per dimension, g*, and the one-step MSE reduction J predicts and the chains measure."""
    if not chains:
        raise ValueError(
            "No two consecutive control steps with a residual in the demos: episodes are shorter than "
            "two executed chunks, so the feedback gain cannot be calibrated."
        )
    chains = [c.to(torch.float64) for c in chains]
    pairs = torch.cat([c[:-1] for c in chains]), torch.cat([c[1:] for c in chains])
    rho = lag_one_autocorrelation(*pairs)
    gain = optimal_scaled_gain(rho)
    return {
        "scaled_gain": gain.float(),
        "rho": rho.float(),
        "predicted_reduction": float(1 - ar1_one_step_error(gain, rho.clamp(0, 1 - 1e-6)).mean()),
        "measured_reduction": one_step_reduction(chains, gain),
    }
