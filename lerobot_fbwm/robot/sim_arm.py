"""The simulated R1-Lite-style arm behind the ``sim`` transport and the bridge's ``--backend=sim``.

One :class:`SimArm` = one MuJoCo scene (``lerobot_fbwm.sim.envs.r1lite.R1LiteEnv``) + its scripted expert,
driven through the same low-level interface as the real arm (absolute joint targets + gripper stroke,
one control period per command). mujoco is imported only when a SimArm is built.

In-process sharing: ``lerobot-record`` builds the robot and the teleoperator separately, and the
teleoperator's ``get_action()`` gets no observation, so the ``r1lite_scripted`` teleoperator finds
the robot's scene through :func:`acquire_sim` / :func:`lookup_sim`, keyed by the ``sim_id`` that both
configs carry.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from typing import Any

import numpy as np


class SimArm:
    """Simulated arm + scene + scripted expert with automatic scene resets between expert episodes."""

    def __init__(
        self,
        image_size: tuple[int, int] | None = (96, 96),
        cameras: Sequence[str] = ("head", "wrist"),
        seed: int = 0,
        joint_noise: float = 0.0,
        task: str = "pick_place",
        hold_steps_after_done: int = 5,
    ) -> None:
        from lerobot_fbwm.sim.envs.experts import R1LiteExpert
        from lerobot_fbwm.sim.envs.r1lite import CONTROL_HZ, R1LiteEnv

        height, width = image_size or (96, 96)
        self.env = R1LiteEnv(
            task=task,
            obs_type="state",
            action_mode="absolute",
            joint_noise_std=joint_noise,
            image_height=height,
            image_width=width,
            render_mode=None,
        )
        self.expert = R1LiteExpert(self.env)
        self.image_size = image_size
        self.cameras = list(cameras) if image_size else []
        self.control_period_s = 1.0 / CONTROL_HZ
        self.max_episode_steps = self.env.task_spec.max_episode_steps
        self.hold_steps_after_done = hold_steps_after_done
        self.base_seed = seed
        self.episode = -1
        self._steps = 0
        self._done_steps = 0
        self.lock = threading.RLock()  # robot and teleop may touch the scene from different threads
        self.reset(seed)

    # ---- the arm's low-level interface ----
    def joint_positions(self) -> np.ndarray:
        return self.env.joint_positions()

    def gripper_position(self) -> float:
        return float(self.env.gripper_position())

    def apply(self, q_target: Sequence[float], gripper: float) -> None:
        """Command absolute targets and advance one control period."""
        with self.lock:
            self.env.apply_joint_targets(np.asarray(q_target, dtype=np.float64), float(gripper))
            self._steps += 1

    def render(self) -> dict[str, np.ndarray]:
        if not self.cameras:
            return {}
        with self.lock:
            frames = self.env.render_cameras(self.image_size)
        return {name: np.ascontiguousarray(frames[name]) for name in self.cameras}

    # ---- scene / expert ----
    def reset(self, seed: int | None = None) -> None:
        """New scene: ``seed`` or, by default, ``base_seed + episode index`` (reproducible sequence)."""
        with self.lock:
            self.episode += 1
            self.env.reset(seed=self.base_seed + self.episode if seed is None else seed)
            self.expert.reset()
            self._steps = 0
            self._done_steps = 0

    @property
    def expert_done(self) -> bool:
        return self.expert.phase.name == "DONE"

    def expert_action(self, autoreset: bool = True) -> dict[str, Any]:
        """The expert's absolute targets for the current state.

        With ``autoreset`` the scene is reset once the expert has finished and held still for
        ``hold_steps_after_done`` periods, or after the task's episode cap.
        """
        with self.lock:
            if self.expert_done:
                self._done_steps += 1
            if autoreset and (
                self._done_steps > self.hold_steps_after_done or self._steps >= self.max_episode_steps
            ):
                self.reset()
            target = self.expert.absolute_targets()
            return {
                "q": [float(x) for x in target[:6]],
                "gripper": float(target[6]),
                "done": self.expert_done,
                "episode": self.episode,
            }

    def close(self) -> None:
        self.env.close()


_registry: dict[str, tuple[SimArm, int]] = {}
_registry_lock = threading.Lock()


def acquire_sim(sim_id: str, **kwargs: Any) -> SimArm:
    """The scene registered under ``sim_id``, built with ``kwargs`` on first use (reference counted)."""
    with _registry_lock:
        sim, refs = _registry.get(sim_id, (None, 0))
        if sim is None:
            sim = SimArm(**kwargs)
        _registry[sim_id] = (sim, refs + 1)
        return sim


def lookup_sim(sim_id: str) -> SimArm | None:
    with _registry_lock:
        entry = _registry.get(sim_id)
        return entry[0] if entry else None


def release_sim(sim_id: str) -> None:
    """Drop one reference; the scene is closed when the last user releases it."""
    with _registry_lock:
        sim, refs = _registry.get(sim_id, (None, 0))
        if sim is None:
            return
        if refs <= 1:
            del _registry[sim_id]
            sim.close()
        else:
            _registry[sim_id] = (sim, refs - 1)
