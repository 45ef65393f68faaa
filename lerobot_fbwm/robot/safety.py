"""Plugin-side safety for the R1 Lite right arm: joint limits, per-step caps, non-finite refusal.

These checks run in the LeRobot process before anything is sent, for every transport, so a bad
policy output never depends on the robot-side bridge or controller to be caught. The bridge enforces
the same limits again on the robot (for clients that are not this plugin): the numbers and the clamp
live in ``protocol.py``, which the bridge imports on the robot without numpy or LeRobot.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from lerobot_fbwm.robot import protocol as P

JOINT_NAMES: tuple[str, ...] = tuple(f"right_arm_joint{i}" for i in range(1, 7))
JOINT_KEYS: tuple[str, ...] = tuple(f"{name}.pos" for name in JOINT_NAMES)
GRIPPER_KEY = "gripper.pos"
ACTION_KEYS: tuple[str, ...] = (*JOINT_KEYS, GRIPPER_KEY)

# Right-arm joint limits in rad (Galaxea's R1 Lite URDF), as arrays; the one source is protocol.py.
JOINT_LOWER = np.array(P.JOINT_LOWER)
JOINT_UPPER = np.array(P.JOINT_UPPER)
# Gripper stroke as the plugin sees it: 0 = closed, 100 = fully open (the sim's convention; the
# robot's raw units are mapped onto it with ``gripper_raw_max`` / ``gripper_invert``).
GRIPPER_MIN, GRIPPER_MAX = P.GRIPPER_MIN, P.GRIPPER_MAX
DEFAULT_MAX_RELATIVE_TARGET = P.DEFAULT_MAX_RELATIVE_TARGET


class UnsafeActionError(ValueError):
    """An action that must not be sent (non-finite, missing or unknown keys)."""


@dataclass
class SafeTarget:
    """A target that passed the checks, and what the clamps changed."""

    q: np.ndarray  # (6,) rad
    gripper: float
    clipped_to_limits: bool
    capped_by_max_relative_target: bool


def action_to_arrays(action: Mapping[str, float]) -> tuple[np.ndarray, float]:
    """Turn a LeRobot action dict into (q[6], gripper), refusing missing/unknown/non-finite values."""
    missing = [k for k in ACTION_KEYS if k not in action]
    unknown = [k for k in action if k not in ACTION_KEYS]
    if missing or unknown:
        raise UnsafeActionError(
            f"refusing action: missing keys {missing}, unknown keys {unknown}; expected exactly {list(ACTION_KEYS)}"
        )
    bad: dict[str, object] = {}
    values: dict[str, float] = {}
    for key in ACTION_KEYS:
        try:
            value = float(action[key])
        except (TypeError, ValueError):
            bad[key] = action[key]
            continue
        if not math.isfinite(value):
            bad[key] = value
        values[key] = value
    if bad:
        raise UnsafeActionError(
            f"refusing to send a non-finite or non-numeric action {bad}; nothing was sent and the arm keeps "
            "its previous target. Check the policy output (normalisation stats, NaN in the observation)."
        )
    return np.array([values[k] for k in JOINT_KEYS]), values[GRIPPER_KEY]


def make_safe_target(
    q_target: np.ndarray,
    gripper_target: float,
    q_measured: np.ndarray | None,
    max_relative_target: float | None,
    lower: np.ndarray = JOINT_LOWER,
    upper: np.ndarray = JOINT_UPPER,
) -> SafeTarget:
    """Clamp to the joint limits, then cap the per-step change relative to the measured position.

    The same clamp as the bridge's (``protocol.clamp_target``): the cap comes after the limit clamp so
    that the result is both within the limits and within ``max_relative_target`` of where the arm
    really is (measured, not last commanded: a lagging arm must not be yanked towards a target the
    policy keeps repeating).
    """
    q = np.asarray(q_target, dtype=np.float64)
    if q.shape != (len(JOINT_NAMES),) or not np.all(np.isfinite(q)) or not math.isfinite(gripper_target):
        raise UnsafeActionError(f"refusing target q={q!r} gripper={gripper_target!r}: need 6 finite joints")
    measured = None if q_measured is None else np.asarray(q_measured, dtype=np.float64).tolist()
    out = P.clamp_target(
        q.tolist(),
        float(gripper_target),
        measured,
        max_relative_target,
        np.asarray(lower, dtype=np.float64).tolist(),
        np.asarray(upper, dtype=np.float64).tolist(),
    )
    return SafeTarget(
        q=np.array(out.q),
        gripper=out.gripper,
        clipped_to_limits=out.clipped_to_limits,
        capped_by_max_relative_target=out.capped_by_max_relative_target,
    )


def gripper_from_raw(raw: float, raw_max: float = 100.0, invert: bool = False) -> float:
    """The robot's gripper units (0..raw_max) -> the plugin's stroke (0 closed .. 100 open)."""
    stroke = raw / raw_max * 100.0
    return 100.0 - stroke if invert else stroke


def gripper_to_raw(stroke: float, raw_max: float = 100.0, invert: bool = False) -> float:
    """Inverse of :func:`gripper_from_raw`."""
    stroke = 100.0 - stroke if invert else stroke
    return stroke / 100.0 * raw_max


def target_to_action(q: np.ndarray, gripper: float) -> dict[str, float]:
    """(q[6], gripper) -> LeRobot action dict, in ``ACTION_KEYS`` order."""
    return {**{k: float(v) for k, v in zip(JOINT_KEYS, q, strict=True)}, GRIPPER_KEY: float(gripper)}
