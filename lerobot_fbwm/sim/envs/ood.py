"""The out-of-distribution start protocol shared by every simulated env.

After the env's normal reset the arm joints are perturbed::

    q_tilde = clip(q + eps, q_min, q_max),   eps ~ N(0, sigma^2 I),   sigma = joint_noise_std

(the paper uses sigma = 0.1 rad). The noise comes from its own generator, seeded from the reset seed,
so a seed gives the same scene (objects, goals) with and without noise, and every method evaluated
with the same seeds sees the same perturbed starts. The offset actually applied (after clipping) is
reported in ``info["joint_offset"]``.
"""

from __future__ import annotations

import numpy as np

# Mixed into the seed so the perturbation stream is independent of the env's own scene RNG,
# which gymnasium seeds with the bare reset seed.
_OOD_STREAM_KEY = 0x00D_57A27


def validate_noise_std(joint_noise_std: float) -> float:
    """Return sigma as a float, rejecting negative or non-finite values."""
    sigma = float(joint_noise_std)
    if not np.isfinite(sigma) or sigma < 0:
        raise ValueError(f"joint_noise_std must be a finite value >= 0 (rad), got {joint_noise_std!r}")
    return sigma


class JointPerturbation:
    """Gaussian initial-joint noise with its own seeded generator.

    The same seed always draws the same standard-normal direction, so perturbations at different
    sigmas are scaled copies of one another (before clipping).
    """

    def __init__(self, joint_noise_std: float) -> None:
        self.joint_noise_std = validate_noise_std(joint_noise_std)
        self._rng = np.random.default_rng()

    def reseed(self, seed: int | None) -> None:
        """Seed from the env's reset seed; ``None`` keeps drawing from the current stream."""
        if seed is not None:
            self._rng = np.random.default_rng([int(seed), _OOD_STREAM_KEY])

    def perturb(self, q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(q_tilde, offset)`` with ``offset = q_tilde - q`` (after clipping to the limits).

        Unlimited joints take ``-inf`` / ``+inf`` bounds.
        """
        q = np.asarray(q, dtype=np.float64)
        # Draw even when sigma == 0 so that the stream position does not depend on sigma.
        eps = self._rng.standard_normal(q.shape) * self.joint_noise_std
        q_tilde = np.clip(q + eps, lower, upper)
        return q_tilde, q_tilde - q

    def info(self, offset: np.ndarray) -> dict[str, np.ndarray | float]:
        """The reset-info entries every env reports."""
        return {"joint_offset": offset.astype(np.float32), "joint_noise_std": self.joint_noise_std}
