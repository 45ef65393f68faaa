"""Statistics behind the benchmark report: success intervals, MSE reduction, weight shares, bounds, PCA,
tuning curves.

Pure functions of plain numbers / numpy arrays, so the report can be rebuilt from ``results.json``
alone and every number in it is checkable by hand.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

# Guards ``floor(fraction * num_dims)`` against float noise such as 0.05 * 60 = 3.0000000000000004.
_FLOOR_SLACK = 1e-9


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial rate (95 % for z = 1.96).

    Chosen over the normal interval because it stays inside [0, 1] and is not degenerate at
    0/n or n/n, which small benchmark episode counts hit often. ``n = 0`` carries no
    information, so the interval is the whole of [0, 1].
    """
    if n < 0 or not 0 <= successes <= max(n, 0):
        raise ValueError(f"Need 0 <= successes <= n, got successes={successes}, n={n}.")
    if n == 0:
        return 0.0, 1.0
    rate = successes / n
    z2 = z * z
    denominator = 1.0 + z2 / n
    centre = (rate + z2 / (2 * n)) / denominator
    half_width = z * math.sqrt(rate * (1.0 - rate) / n + z2 / (4 * n * n)) / denominator
    return max(0.0, centre - half_width), min(1.0, centre + half_width)


def summary_from_counts(successes: int, episodes: int) -> dict:
    """``{"successes", "episodes", "rate", "ci95"}`` from counts (rate 0.0 when there are no episodes)."""
    low, high = wilson_interval(successes, episodes)
    rate = successes / episodes if episodes else 0.0
    return {"successes": successes, "episodes": episodes, "rate": rate, "ci95": [low, high]}


def complete_summary(split: Mapping[str, Any] | None) -> dict | None:
    """A success entry with ``rate`` / ``ci95`` filled from its counts where missing (stored values win)."""
    if not split:
        return None
    if "successes" in split and "episodes" in split:
        return {**summary_from_counts(int(split["successes"]), int(split["episodes"])), **split}
    return dict(split)


def success_summary(successes: list[bool]) -> dict:
    """Success count, rate, 95 % Wilson interval, and the per-episode outcomes (for paired tests)."""
    return {
        **summary_from_counts(sum(bool(s) for s in successes), len(successes)),
        "outcomes": [int(bool(s)) for s in successes],
    }


def strength_curve(grid: Sequence[Mapping[str, Any]], strength_field: str, episodes: int) -> list[dict]:
    """Validation success against strength from a tuning grid, with 95 % Wilson intervals.

    Several grid rows share a strength (tau_g, L, beta vary); each strength gets its best row, the
    point the search could choose there. Rates are k/n over ``episodes`` validation episodes, so the
    count is recovered as round(rate * n). Sorted by strength.
    """
    best: dict[float, float] = {}
    for row in grid:
        if row.get(strength_field) is None or row.get("validation_success") is None:
            continue
        strength, rate = float(row[strength_field]), float(row["validation_success"])
        best[strength] = max(best.get(strength, -math.inf), rate)
    curve = []
    for strength in sorted(best):
        successes = min(max(round(best[strength] * episodes), 0), max(episodes, 0))
        low, high = wilson_interval(successes, max(episodes, 0))
        curve.append(
            {"strength": strength, "rate": best[strength], "successes": successes, "ci95": [low, high]}
        )
    return curve


def mcnemar_exact(outcomes_a: Sequence[int], outcomes_b: Sequence[int]) -> dict:
    """Exact two-sided McNemar test on paired binary outcomes (same episodes, same seeds).

    Only discordant pairs count: ``a_only`` episodes succeed with A alone, ``b_only`` with B alone;
    under H0 each discordant pair is a fair coin, so p = min(1, 2 P[Bin(a_only + b_only, 1/2) <= min]).
    """
    if len(outcomes_a) != len(outcomes_b):
        raise ValueError(f"Paired outcomes differ in length: {len(outcomes_a)} vs {len(outcomes_b)}.")
    a_only = sum(1 for a, b in zip(outcomes_a, outcomes_b, strict=True) if a and not b)
    b_only = sum(1 for a, b in zip(outcomes_a, outcomes_b, strict=True) if b and not a)
    discordant = a_only + b_only
    tail = sum(math.comb(discordant, k) for k in range(min(a_only, b_only) + 1)) / 2**discordant
    return {"a_only": a_only, "b_only": b_only, "episodes": len(outcomes_a), "p_value": min(1.0, 2 * tail)}


def white_residual_reduction(gain_dt: float | Sequence[float], chunks_per_episode: Sequence[int]) -> float:
    """The rollout MSE reduction that white one-step residuals would give, for comparison.

    With e_{k+1} = (I - dt L) e_k + d_k and the open-loop error e^ol_{k+1} = e^ol_k + d_k (both 0 at the
    start), white d_k of variance s^2 per dimension give E|e^ol_k|^2 = k s^2 and
    E|e_k|^2 = s^2 sum_{i<k} (1 - g)^(2i) after k chunks, g = dt L. Averaged over the chunks k = 1..n of
    every episode as the measured rollout MSE is; dimensions of a diagonal gain weigh equally (for a
    scalar gain s^2 cancels). A random walk against a low-pass filter: large by construction.
    """
    counts = [int(n) for n in chunks_per_episode if int(n) > 0]
    if not counts:
        raise ValueError("Need at least one episode with a chunk.")
    gains = np.atleast_1d(np.asarray(gain_dt, dtype=np.float64))
    if np.any(gains < 0) or np.any(gains >= 2):
        raise ValueError(f"dt * L must lie in [0, 2) (a stable observer), got {gains.tolist()}.")
    k = np.arange(1, max(counts) + 1)
    decay = (1.0 - gains[:, None]) ** 2  # (dims, 1)
    # sum_{i<k} decay^i, the i = 0 term included; decay = 1 (no feedback) gives k.
    partial = np.cumsum(decay ** (k[None, :] - 1), axis=1).mean(axis=0)
    weights = np.zeros(len(k))
    for n in counts:
        weights[:n] += 1
    return float(1.0 - (weights * partial).sum() / (weights * k).sum())


def mse_reduction(open_loop_mse: float, feedback_mse: float) -> float:
    """Relative reduction ``1 - MSE_fb / MSE_open`` of the latent prediction error (docs/method.md)."""
    if not (math.isfinite(open_loop_mse) and math.isfinite(feedback_mse)):
        raise ValueError(f"MSEs must be finite, got open-loop {open_loop_mse}, feedback {feedback_mse}.")
    if open_loop_mse <= 0 or feedback_mse < 0:
        raise ValueError(
            f"Need open-loop MSE > 0 and feedback MSE >= 0, got {open_loop_mse} and {feedback_mse}."
        )
    return 1.0 - feedback_mse / open_loop_mse


def entry_reduction(entry: Mapping[str, Any]) -> float | None:
    """The reduction of a ``latent_mse`` split entry: its stored value, else computed; None if undefined.

    The stored value wins so the report shows exactly what the pipeline measured.
    """
    if entry.get("reduction") is not None:
        return float(entry["reduction"])
    open_loop, feedback = entry.get("open_loop"), entry.get("feedback")
    if open_loop is None or feedback is None or float(open_loop) <= 0:
        return None
    return mse_reduction(float(open_loop), float(feedback))


def top_count(num_dims: int, fraction: float) -> int:
    """How many dimensions make up the top ``fraction`` (floor, but at least one)."""
    if not 0 < fraction <= 1:
        raise ValueError(f"`fraction` must be in (0, 1], got {fraction}.")
    return max(1, math.floor(fraction * num_dims + _FLOOR_SLACK))


def top_share(weights: Sequence[float], fraction: float = 0.05) -> float:
    """Share of the total weight held by the ``fraction`` of dimensions with the largest weights."""
    values = np.asarray(weights, dtype=np.float64).ravel()
    if values.size == 0:
        raise ValueError("`weights` is empty.")
    if (values < 0).any() or not np.isfinite(values).all():
        raise ValueError("Controllability weights must be finite and non-negative.")
    total = values.sum()
    if total <= 0:
        raise ValueError("Controllability weights sum to zero; the share is undefined.")
    top = np.sort(values)[::-1][: top_count(values.size, fraction)]
    return float(top.sum() / total)


def residual_bound(gain: float | list[float], gamma: float) -> float:
    """Asymptotic bound ``gamma / lambda_min(L)`` on the feedback residual norm ``||e_t||``.

    ``gamma`` bounds the velocity residual ``||Delta|| = ||d_t|| / dt``; ``L`` is the (scalar or
    diagonal) feedback gain, so its smallest eigenvalue is its smallest entry.
    """
    gains = np.atleast_1d(np.asarray(gain, dtype=np.float64))
    if gains.size == 0 or not np.isfinite(gains).all() or (gains <= 0).any():
        raise ValueError(f"The feedback gain must be positive definite, got {gains.tolist()}.")
    if gamma < 0:
        raise ValueError(f"`gamma` bounds a norm and must be >= 0, got {gamma}.")
    return float(gamma / gains.min())


@dataclass(frozen=True)
class PcaPlane:
    """A 2-D principal plane: ``project(x) = (x - mean) @ components.T``."""

    mean: np.ndarray  # (D,)
    components: np.ndarray  # (2, D), orthonormal rows
    explained_variance_ratio: np.ndarray  # (2,)

    def project(self, array: np.ndarray) -> np.ndarray:
        return (np.asarray(array, dtype=np.float64) - self.mean) @ self.components.T


def fit_pca_plane(arrays: list[np.ndarray]) -> PcaPlane:
    """Fit one PCA plane on the rows of all ``(T_i, D)`` arrays together (centred, numpy SVD)."""
    matrices = [np.asarray(a, dtype=np.float64) for a in arrays]
    if not matrices or any(m.ndim != 2 or m.shape[0] == 0 for m in matrices):
        raise ValueError("PCA needs at least one non-empty (T, D) array.")
    dims = {m.shape[1] for m in matrices}
    if len(dims) != 1:
        raise ValueError(f"All trajectories must share the latent dimension, got {sorted(dims)}.")
    stacked = np.concatenate(matrices, axis=0)
    mean = stacked.mean(axis=0)
    _, singular_values, right_vectors = np.linalg.svd(stacked - mean, full_matrices=False)
    components = right_vectors[:2]
    # Fix each axis' sign (largest |loading| positive) so plots do not flip between runs.
    pivots = components[np.arange(len(components)), np.abs(components).argmax(axis=1)]
    components = components * np.where(pivots < 0, -1.0, 1.0)[:, None]
    variance = singular_values**2
    ratio = variance[:2] / variance.sum() if variance.sum() > 0 else np.zeros(len(components))
    # A 1-D latent has a single component: pad with a zero axis so the plane is always 2-D.
    pad = 2 - len(components)
    components = np.vstack([components, np.zeros((pad, stacked.shape[1]))])
    return PcaPlane(mean, components, np.concatenate([ratio, np.zeros(pad)]))
