"""Statistics behind the benchmark report: success intervals, paired tests (per run and pooled over
training seeds), their power and minimum detectable effect, MSE reduction, weight shares, bounds, PCA,
tuning curves.

Pure functions of plain numbers / numpy arrays, so the report can be rebuilt from ``results.json``
alone and every number in it is checkable by hand.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

# Paired differences below this exact McNemar p count as significant in the reports' reading.
SIGNIFICANCE = 0.05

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
    return {
        "a_only": a_only,
        "b_only": b_only,
        "episodes": len(outcomes_a),
        "p_value": mcnemar_p(a_only, b_only),
    }


def mcnemar_p(a_only: int, b_only: int) -> float:
    """The exact two-sided McNemar p of ``a_only`` against ``b_only`` discordant pairs:
    ``min(1, 2 P[Bin(a_only + b_only, 1/2) <= min(a_only, b_only)])`` (1.0 without a discordant pair)."""
    if a_only < 0 or b_only < 0:
        raise ValueError(f"Discordant counts must be >= 0, got {a_only} and {b_only}.")
    discordant = a_only + b_only
    tail = sum(math.comb(discordant, k) for k in range(min(a_only, b_only) + 1)) / 2**discordant
    return min(1.0, 2 * tail)


# How the pooled test below is stratified, as the aggregate report states it.
STRATIFIED_TEST = (
    "exact McNemar on the discordant pairs pooled over the training seeds. For 1:1 matched pairs the "
    "Cochran–Mantel–Haenszel test stratified by pair reduces to McNemar's, and under H0 every discordant "
    "pair is a fair coin whatever its seed (the seeds' own success rates enter only through which pairs "
    "are discordant), so the wins among all D discordant pairs are exactly Bin(D, 1/2) given D: pooling "
    "the discordant pairs across seeds is the exact conditional test stratified by seed (and by pair)."
)


def pooled_mcnemar(strata: Sequence[tuple[Sequence[int], Sequence[int]]]) -> dict:
    """The stratified exact test of A against B over strata (training seeds) of paired outcomes.

    ``strata``: per seed, A's and B's outcomes on the same episodes. A's and B's discordant pairs are
    summed over the seeds and tested with the exact McNemar test (``STRATIFIED_TEST`` says why that is
    the exact stratified conditional test); the result equals ``mcnemar_exact`` on the concatenated pairs.
    Returns ``a_only``, ``b_only``, ``episodes`` (pairs), ``strata`` and ``p_value``.
    """
    a_only = b_only = episodes = 0
    for outcomes_a, outcomes_b in strata:
        found = mcnemar_exact(outcomes_a, outcomes_b)
        a_only, b_only = a_only + found["a_only"], b_only + found["b_only"]
        episodes += found["episodes"]
    return {
        "a_only": a_only,
        "b_only": b_only,
        "episodes": episodes,
        "strata": len(strata),
        "p_value": mcnemar_p(a_only, b_only),
    }


def mean_sd(values: Sequence[float]) -> tuple[float, float | None]:
    """Mean and sample standard deviation (n - 1 in the denominator) of per-seed values; the sd is None
    for a single value (a spread needs two)."""
    data = [float(v) for v in values]
    if not data:
        raise ValueError("mean_sd needs at least one value.")
    mean = math.fsum(data) / len(data)
    if len(data) < 2:
        return mean, None
    return mean, math.sqrt(math.fsum((v - mean) ** 2 for v in data) / (len(data) - 1))


@functools.lru_cache(maxsize=64)
def _critical_counts(pairs: int, alpha: float) -> np.ndarray:
    """Per number of discordant pairs D = 0..pairs, the largest k with the exact two-sided McNemar
    p(k, D - k) <= alpha (so the test rejects when min(wins, losses) <= k); -1 where none does."""
    critical = np.full(pairs + 1, -1, dtype=np.int64)
    for discordant in range(pairs + 1):
        total, cumulative, term = 2**discordant, 0, 1
        for k in range(discordant // 2 + 1):
            cumulative += term  # C(D, k)
            term = term * (discordant - k) // (k + 1)
            if min(1.0, 2 * (cumulative / total)) > alpha:  # mcnemar_p's own arithmetic
                break
            critical[discordant] = k
    critical.flags.writeable = False
    return critical


def _log_binomial(n: np.ndarray, k: np.ndarray, p: float, log_factorial: np.ndarray) -> np.ndarray:
    """log P[Bin(n, p) = k] elementwise (``-inf`` where k > n), exact at p = 0 and p = 1."""
    valid = (k >= 0) & (k <= n)
    kk, rest = np.where(valid, k, 0), np.where(valid, n - k, 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        log_p, log_q = math.log(p) if p > 0 else -math.inf, math.log1p(-p) if p < 1 else -math.inf
        terms = np.where(kk > 0, kk * log_p, 0.0) + np.where(rest > 0, rest * log_q, 0.0)
    found = log_factorial[np.where(valid, n, 0)] - log_factorial[kk] - log_factorial[rest] + terms
    return np.where(valid, found, -math.inf)


def mcnemar_power(pairs: int, delta: float, discordance: float, alpha: float = 0.05) -> float:
    """Exact power of the two-sided exact McNemar test at level ``alpha`` over ``pairs`` paired episodes
    when the true success difference is ``delta`` (A - B, in rate units) and the discordance rate is
    ``discordance``.

    A pair is discordant with probability q = max(discordance, |delta|) (a difference |delta| needs at
    least that many discordant pairs), and a discordant pair is a win with probability
    (1 + |delta| / q) / 2, so that P(win) - P(loss) = delta. The number discordant is D ~ Bin(pairs, q),
    the wins given D are Bin(D, (1 + |delta| / q) / 2), and the test rejects where its exact p <= alpha;
    the power sums those probabilities exactly (terms below 1e-16 left out).
    """
    if pairs < 0 or not 0 <= discordance <= 1 or not -1 <= delta <= 1:
        raise ValueError(
            f"Need pairs >= 0, discordance in [0, 1], delta in [-1, 1]; got {pairs}, {discordance}, {delta}."
        )
    effect = abs(delta)
    q = max(discordance, effect)
    if pairs == 0 or q == 0:
        return 0.0
    win = (1.0 + effect / q) / 2.0
    log_factorial = np.concatenate([[0.0], np.cumsum(np.log(np.arange(1, pairs + 1, dtype=np.float64)))])
    counts = np.arange(pairs + 1)
    weight = np.exp(_log_binomial(np.full(pairs + 1, pairs), counts, q, log_factorial))
    critical = _critical_counts(pairs, float(alpha))
    keep = (weight > 1e-16) & (critical >= 0)
    if not keep.any():
        return 0.0
    discordant, k = counts[keep][:, None], critical[keep][:, None]
    wins = np.arange(int(discordant.max()) + 1)[None, :]
    probability = np.exp(_log_binomial(discordant, wins, win, log_factorial))
    rejects = (wins <= discordant) & ((wins <= k) | (wins >= discordant - k))
    return float(min(1.0, (weight[keep] * (probability * rejects).sum(axis=1)).sum()))


# The aggregate report's design: two-sided exact McNemar at 5 %, power 80 %, a 0.1-point grid.
MDE_ALPHA, MDE_POWER, MDE_STEP = 0.05, 0.8, 0.001
# What an observed discordance of 0 (all pairs tied) means for the minimum detectable effect.
ALL_TIES_CONVENTION = "no pair discordant, so d = Δ is taken: the best case, every discordant pair a win"


def minimum_detectable_effect(
    pairs: int,
    discordance: float,
    alpha: float = MDE_ALPHA,
    power: float = MDE_POWER,
    step: float = MDE_STEP,
) -> float | None:
    """The smallest difference Δ (rate units, on a grid of ``step``) that the exact two-sided McNemar
    test at ``alpha`` detects with at least ``power`` over ``pairs`` pairs at the observed
    ``discordance`` rate (``mcnemar_power``; a discordance of 0 gives d = Δ, ``ALL_TIES_CONVENTION``).
    None when no Δ <= 1 reaches ``power`` (too few pairs: the test needs 6 discordant pairs at 5 %).
    """
    if not 0 < step <= 1:
        raise ValueError(f"`step` must be in (0, 1], got {step}.")
    return _minimum_detectable_effect(int(pairs), float(discordance), float(alpha), float(power), float(step))


@functools.lru_cache(maxsize=4096)
def _minimum_detectable_effect(
    pairs: int, discordance: float, alpha: float, power: float, step: float
) -> float | None:
    """The grid search of ``minimum_detectable_effect``, by bisection: the power grows with Δ (the win
    probability (1 + Δ/q)/2 >= 1/2 grows, and past Δ = d so do the discordant pairs), so the smallest grid
    point that reaches ``power`` is found in ~10 power evaluations instead of a scan of the grid."""

    def reaches(index: int) -> bool:
        return mcnemar_power(pairs, round(index * step, 12), discordance, alpha) >= power

    low, high = 0, int(round(1 / step))  # reaches(low) is taken as False (Δ = 0 has power <= alpha)
    if not reaches(high):
        return None
    while high - low > 1:
        middle = (low + high) // 2
        low, high = (low, middle) if reaches(middle) else (middle, high)
    return round(high * step, 12)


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
