"""Scripted experts for every simulated task (they read privileged simulator state).

Python use::

    expert = make_expert(env)          # env: a gym.make(...) env or its unwrapped R1LiteEnv / FetchOODEnv
    obs, info = env.reset(seed=0); expert.reset()
    action = expert.act(obs)           # in the env's action mode

The R1-Lite expert additionally offers :meth:`R1LiteExpert.absolute_targets` (6 absolute joint targets
+ gripper stroke for the current sim state), which the ``r1lite_scripted`` teleoperator forwards to the
robot plugin's sim transport.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, Protocol

import gymnasium as gym
import numpy as np

from lerobot_fbwm.sim.envs.spec import FETCH_ACTION_NAMES


class Expert(Protocol):
    """What every scripted expert offers."""

    action_names: tuple[str, ...]

    def seed(self, seed: int | None) -> None: ...  # the next reset's draw (varied style)

    def reset(self) -> None: ...

    @property
    def phase_name(self) -> str: ...

    def act(self, observation: Any = None) -> np.ndarray: ...


# Demo styles: "scripted" (deterministic, the existing rows) and "varied" (what a proficient human
# teleoperator varies, drawn per episode from the seed given to ``expert.seed``).
DEMO_STYLES = ("scripted", "varied")


def check_demo_style(style: str) -> str:
    if style not in DEMO_STYLES:
        raise ValueError(f"unknown demo style {style!r}; choose one of {list(DEMO_STYLES)}")
    return style


def make_expert(env: gym.Env, style: str = "scripted") -> Expert:
    """The scripted expert for ``env`` (any of this package's envs, wrapped or not), in demo ``style``."""
    from lerobot_fbwm.sim.envs.r1lite import R1LiteEnv

    check_demo_style(style)
    base = env.unwrapped
    if isinstance(base, R1LiteEnv):
        return R1LiteExpert(base, style)
    from lerobot_fbwm.sim.envs.fetch import FetchOODEnv

    if isinstance(base, FetchOODEnv):
        if base.task_name == "push":
            if style != "scripted":
                raise ValueError("FetchPush has only the scripted demo style")
            return FetchPushExpert(base)
        return FetchPickAndPlaceExpert(base, style)
    if type(base).__name__ == "MetaWorldOODEnv":  # without importing MetaWorld for the other envs
        return MetaWorldExpert(base, style)
    raise TypeError(f"no scripted expert for {type(base).__name__}")


class PerturbedExpert:
    """An expert whose executed action is its own plus N(0, diag(std^2)) noise, clipped to the action
    space: what follows an action off the demonstrations (off-manifold world-model data). The expert
    keeps planning from the state it reaches, so the episode stays near the task while its actions
    leave the demonstrated ones. ``seed(s)`` starts the noise of one episode."""

    def __init__(self, expert: Expert, std: Sequence[float] | float, action_space: gym.spaces.Box):
        self.expert = expert
        self.action_names = expert.action_names
        self.std = np.broadcast_to(np.asarray(std, dtype=np.float64), action_space.shape).copy()
        if not np.all(np.isfinite(self.std)) or np.any(self.std < 0):
            raise ValueError(
                f"action noise std must be finite and >= 0 per dimension, got {self.std.tolist()}"
            )
        self.low, self.high = action_space.low, action_space.high
        self.rng = np.random.default_rng(0)

    def seed(self, seed: int | None) -> None:
        self.rng = np.random.default_rng(seed)
        self.expert.seed(seed)

    def reset(self) -> None:
        self.expert.reset()

    @property
    def phase_name(self) -> str:
        return self.expert.phase_name

    def act(self, observation: Any = None) -> np.ndarray:
        action = np.asarray(self.expert.act(observation))
        noisy = action + self.std * self.rng.standard_normal(action.shape)
        return np.clip(noisy, self.low, self.high).astype(action.dtype)


def rollout_expert(
    env: gym.Env,
    expert: Expert,
    seed: int | None,
    on_step: Callable[[dict[str, Any], np.ndarray], None] | None = None,
    max_steps: int | None = None,
    post_success_steps: int = 0,
) -> tuple[bool, int]:
    """One expert episode until termination, truncation or ``max_steps``: ``(success, steps)``.

    ``max_steps`` defaults to the registered cap (``env.spec``) or else the task's own cap, so an env
    built without gymnasium's TimeLimit still ends. ``on_step(observation, action)`` sees each observation with
    the action taken from it. After a success the expert keeps acting for ``post_success_steps`` more
    steps (it finishes its retreat, then holds still), ignoring the env's termination and time limit,
    so that the final phase of the task can be the *current* frame of a training sample; ``steps``
    counts the episode up to its success only.
    """
    if max_steps is None and env.spec is not None:
        max_steps = env.spec.max_episode_steps
    if max_steps is None:
        max_steps = env.unwrapped.task_max_episode_steps
    if post_success_steps < 0:
        raise ValueError(f"post_success_steps must be >= 0, got {post_success_steps}")
    observation, _ = env.reset(seed=seed)
    expert.reset()
    success, steps = False, 0
    while steps < max_steps:
        action = expert.act(observation)
        if on_step is not None:
            on_step(observation, action)
        observation, _, terminated, truncated, info = env.step(action)
        success, steps = bool(info["is_success"]), steps + 1
        if terminated or truncated:
            break
    if success and on_step is not None:
        # The unwrapped env: gymnasium's TimeLimit would truncate the tail of a late success.
        base = env.unwrapped
        for _ in range(post_success_steps):
            action = expert.act(observation)
            on_step(observation, action)
            observation, *_ = base.step(action)
    return success, steps


# --------------------------------------------------------------------------------------- R1-Lite
class _Phase(IntEnum):
    HOVER = 0  # above the cube, gripper open, fingers aligned with the cube's yaw
    DESCEND = 1
    CLOSE = 2
    LIFT = 3
    CARRY = 4  # above the pad
    LOWER = 5
    RELEASE = 6  # open, then retreat upwards
    DONE = 7  # every cube placed: hold still


@dataclass(frozen=True)
class R1LiteVariation:
    """What one R1-Lite demo varies; the defaults are the scripted style's constants.

    ``step_m``: the Cartesian step cap (the speed), scaled per phase by ``phase_speed``. ``via_point``:
    offset (m) from the first hover point of a point visited first (approach direction and height).
    ``grasp_offset``: grasp point relative to the cube centre, along x, y (within what the 10 cm open
    fingers still close on). ``pause_share``: the chance of a 1-3 step pause at each phase change.
    ``reapproach``: the first descent aims ``miss`` (m) beside the cube, stops half-way down and goes back
    to the hover point.
    """

    step_m: float = 0.04
    phase_speed: tuple[float, ...] = (1.0,) * 8
    hover_height: float = 0.10
    carry_height: float = 0.12
    via_point: tuple[float, float, float] = (0.0, 0.0, 0.0)
    grasp_offset: tuple[float, float] = (0.0, 0.0)
    close_steps: int = 4
    pause_share: float = 0.0
    reapproach: bool = False
    miss: tuple[float, float] = (0.0, 0.0)

    @classmethod
    def draw(cls, rng: np.random.Generator) -> R1LiteVariation:
        """A proficient teleoperator's episode (measured: >= 95 % success ID and at sigma = 0.1)."""
        angle, miss_angle = rng.uniform(0.0, 2 * np.pi, 2)
        radius = rng.uniform(0.0, 0.08) if rng.random() < 0.7 else 0.0
        return cls(
            step_m=float(rng.uniform(0.025, 0.05)),
            phase_speed=tuple(float(v) for v in rng.uniform(0.7, 1.0, 8)),
            hover_height=float(rng.uniform(0.07, 0.14)),
            carry_height=float(rng.uniform(0.09, 0.16)),
            via_point=(radius * np.cos(angle), radius * np.sin(angle), float(rng.uniform(0.0, 0.06))),
            grasp_offset=tuple(float(v) for v in rng.uniform(-0.006, 0.006, 2)),
            close_steps=int(rng.integers(3, 7)),
            pause_share=0.25,
            reapproach=bool(rng.random() < 0.15),
            miss=(0.025 * np.cos(miss_angle), 0.025 * np.sin(miss_angle)),
        )


class R1LiteExpert:
    """Closed-loop Cartesian waypoints (hover, descend, close, lift, carry, lower, release) per cube, in
    task order, turned into joint targets by damped-least-squares IK. Steps are capped at 4 cm.

    ``style="varied"`` draws an :class:`R1LiteVariation` per episode from the seed given to
    :meth:`seed` (call it before :meth:`reset`); ``"scripted"`` always uses the defaults.
    """

    RELEASE_STEPS = 3
    WAYPOINT_TIMEOUT = 25  # steps before accepting the closest reachable hover/carry waypoint

    def __init__(self, env: Any, style: str = "scripted") -> None:
        from lerobot_fbwm.sim.envs import r1lite

        self._r1 = r1lite
        self.env = env.unwrapped
        self.action_names = self.env.action_names
        self.style = check_demo_style(style)
        self._rng = np.random.default_rng(0)
        self.variation = R1LiteVariation()
        self.reset()

    def seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)

    def reset(self) -> None:
        if self.style == "varied":
            self.variation = R1LiteVariation.draw(self._rng)
        self.phase, self.object_index, self._phase_steps, self._pause = _Phase.HOVER, 0, 0, 0
        self._via_pending = any(self.variation.via_point)
        self._reapproach_pending = self.variation.reapproach
        self._q_cmd: np.ndarray | None = None

    @property
    def phase_name(self) -> str:
        return self.phase.name.lower()

    def act(self, observation: Any = None) -> np.ndarray:
        """Action in the env's action mode (``delta``: targets minus the measured joints)."""
        target = self.absolute_targets()
        if self.env.action_mode == "delta":
            target[:6] -= self.env.joint_positions()
        return target.astype(np.float32)

    def absolute_targets(self) -> np.ndarray:
        """6 absolute joint targets (rad) + gripper stroke (0..100) for the current sim state."""
        env, r1 = self.env, self._r1
        if self._q_cmd is None:
            self._q_cmd = env.joint_positions()
        if self.phase == _Phase.DONE:
            return np.append(self._q_cmd, r1.GRIPPER_OPEN)
        cube = env.cube_position(self.object_index)
        pad = env.pad_position(self.object_index)
        waypoint, gripper = self._waypoint(cube, pad)
        if self._pause:  # hold the last joint targets
            self._pause -= 1
            return np.append(self._q_cmd, gripper)
        grip = env.grip_position()
        delta = waypoint - grip
        distance = float(np.linalg.norm(delta))
        step = self.variation.step_m * self.variation.phase_speed[self.phase]
        next_point = grip + delta * min(1.0, step / max(distance, 1e-9))
        yaw = (env.cube_yaw(self.object_index) + np.pi / 4) % (np.pi / 2) - np.pi / 4
        self._q_cmd = env.kinematics.solve(
            next_point,
            r1.gripper_down_quat(yaw),
            self._q_cmd,
            iters=30,
            approach_axis_only=self.phase >= _Phase.LIFT,  # after the grasp only "pointing down" matters
        )
        self._phase_steps += 1
        self._advance(distance, cube)
        return np.append(self._q_cmd, gripper)

    def _waypoint(self, cube: np.ndarray, pad: np.ndarray) -> tuple[np.ndarray, float]:
        r1, phase, v = self._r1, self.phase, self.variation
        grasp_z = r1.CUBE_HALF - 0.004
        place_z = r1.CUBE_HALF + 0.01
        closed = r1.GRIPPER_CLOSED
        grasp = cube + np.array([*v.grasp_offset, 0.0])
        if self._reapproach_pending:
            grasp[:2] += v.miss
        table = {
            _Phase.HOVER: (grasp, v.hover_height, r1.GRIPPER_OPEN),
            _Phase.DESCEND: (grasp, grasp_z, r1.GRIPPER_OPEN),
            _Phase.CLOSE: (grasp, grasp_z, closed),
            _Phase.LIFT: (cube, v.carry_height, closed),
            _Phase.CARRY: (pad, v.carry_height, closed),
            _Phase.LOWER: (pad, place_z, closed),
        }
        if phase == _Phase.RELEASE:  # open in place first, then back off upwards
            height = place_z if self._phase_steps < self.RELEASE_STEPS else v.carry_height
            return np.array([pad[0], pad[1], height]), r1.GRIPPER_OPEN
        anchor, height, gripper = table[phase]
        point = np.array([anchor[0], anchor[1], height])
        if phase == _Phase.HOVER and self._via_pending:
            point += np.asarray(v.via_point)
        return point, gripper

    def _next(self, phase: _Phase) -> None:
        self.phase, self._phase_steps = phase, 0
        share = self.variation.pause_share
        if share and self._rng.random() < share:
            self._pause = int(self._rng.integers(1, 4))

    def _advance(self, distance: float, cube: np.ndarray) -> None:
        phase, k, dropped = self.phase, self._phase_steps, cube[2] < self._r1.CUBE_HALF + 0.005
        if phase in (_Phase.HOVER, _Phase.CARRY) and k > self.WAYPOINT_TIMEOUT:
            distance = 0.0
        tolerance = 0.012 if phase in (_Phase.DESCEND, _Phase.LOWER) else 0.02
        if phase == _Phase.HOVER and self._via_pending and distance < 0.03:
            self._via_pending, self._phase_steps = False, 0  # via-point passed: now the hover point
        elif (
            phase == _Phase.DESCEND
            and self._reapproach_pending
            and (self.env.grip_position()[2] < (self.variation.hover_height + self._r1.CUBE_HALF) / 2)
        ):
            self._reapproach_pending = False  # misaligned: back up and line up again
            self._next(_Phase.HOVER)
        elif phase == _Phase.CLOSE:
            if k >= self.variation.close_steps:
                self._next(_Phase.LIFT)
        elif phase in (_Phase.LIFT, _Phase.CARRY) and dropped and k > 6:
            self._next(_Phase.HOVER)  # the cube slipped out: grasp it again
        elif phase == _Phase.RELEASE:
            if k > self.RELEASE_STEPS and distance < 0.02:
                self.object_index += 1
                self._via_pending = False
                self._next(
                    _Phase.HOVER if self.object_index < self.env.task_spec.num_objects else _Phase.DONE
                )
        elif distance < tolerance:
            self._next(_Phase(phase + 1))


# ----------------------------------------------------------------------------------------- Fetch
def _toward(target: np.ndarray, grip: np.ndarray, gain: float = 10.0) -> np.ndarray:
    """Proportional end-effector displacement command, saturated to the action range."""
    return np.clip((target - grip) * gain, -1.0, 1.0)


class _FetchExpert:
    action_names = FETCH_ACTION_NAMES

    def __init__(self, env: Any) -> None:
        self.env = env.unwrapped
        self.reset()

    def seed(self, seed: int | None) -> None:
        """Scripted style: nothing to draw."""

    def reset(self) -> None:
        raise NotImplementedError

    def act(self, observation: Any = None) -> np.ndarray:
        grip, obj, goal = self.env.privileged_state()
        return self._act(grip, obj, goal).astype(np.float32)

    def _act(self, grip: np.ndarray, obj: np.ndarray, goal: np.ndarray) -> np.ndarray:
        raise NotImplementedError


@dataclass(frozen=True)
class FetchPickVariation:
    """What one Fetch pick-and-place demo varies; the defaults are the scripted style's constants.

    ``via_point``: offset (m) from the hover point of a point visited first (approach direction and
    height; zero: straight to the hover point). ``grasp_offset``: grasp point relative to the block
    centre. ``gain`` / ``speed_cap``: the proportional gain and the saturation of each displacement
    command (the speed profile); each phase also scales the cap by its own ``phase_speed`` factor.
    ``lift_height``: lift this far above the grasp before carrying (0: carry straight). ``pause_share``:
    the chance of a 1-3 step pause at each phase change. ``reapproach``: the first descent aims
    ``miss`` (m) beside the block, stops half-way down and goes back to the hover point (a correction).
    """

    hover_height: float = 0.06
    via_point: tuple[float, float, float] = (0.0, 0.0, 0.0)
    grasp_offset: tuple[float, float, float] = (0.0, 0.0, -0.005)
    gain: float = 10.0
    speed_cap: float = 1.0
    phase_speed: tuple[float, ...] = (1.0,) * 6
    close_steps: int = 3
    lift_height: float = 0.0
    pause_share: float = 0.0
    reapproach: bool = False
    miss: tuple[float, float] = (0.0, 0.0)

    @classmethod
    def draw(cls, rng: np.random.Generator) -> FetchPickVariation:
        """A proficient teleoperator's episode (measured: >= 95 % success ID and at sigma = 0.1)."""
        angle = rng.uniform(0.0, 2 * np.pi)
        radius = rng.uniform(0.0, 0.06) if rng.random() < 0.7 else 0.0
        miss_angle = rng.uniform(0.0, 2 * np.pi)
        return cls(
            hover_height=float(rng.uniform(0.04, 0.10)),
            via_point=(radius * np.cos(angle), radius * np.sin(angle), float(rng.uniform(0.01, 0.06))),
            grasp_offset=(*rng.uniform(-0.008, 0.008, 2), float(rng.uniform(-0.012, 0.0))),
            gain=float(rng.uniform(8.0, 16.0)),
            speed_cap=float(rng.uniform(0.7, 1.0)),
            phase_speed=tuple(float(v) for v in rng.uniform(0.8, 1.0, 6)),
            close_steps=int(rng.integers(2, 5)),
            lift_height=float(rng.uniform(0.0, 0.06)) if rng.random() < 0.5 else 0.0,
            pause_share=0.25,
            reapproach=bool(rng.random() < 0.15),
            miss=(0.015 * np.cos(miss_angle), 0.015 * np.sin(miss_angle)),
        )


class FetchPickAndPlaceExpert(_FetchExpert):
    """Hover over the block, descend, close, carry to the goal; retry if the block drops.

    ``style="varied"`` draws a :class:`FetchPickVariation` per episode from the seed given to
    :meth:`seed` (call it before :meth:`reset`); ``"scripted"`` always uses the defaults.
    """

    VIA, HOVER, DESCEND, CLOSE, LIFT, CARRY = range(6)
    VIA_TIMEOUT = 8  # steps: a via-point is a passing point, not a target to settle on
    PHASE_NAMES = ("via", "hover", "descend", "close", "lift", "carry")

    def __init__(self, env: Any, style: str = "scripted") -> None:
        self.style = check_demo_style(style)
        self._rng = np.random.default_rng(0)
        self.variation = FetchPickVariation()
        super().__init__(env)

    def seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)

    def reset(self) -> None:
        if self.style == "varied":
            self.variation = FetchPickVariation.draw(self._rng)
        self._reapproach_pending = self.variation.reapproach
        self._start(self.VIA if any(self.variation.via_point) else self.HOVER, pause=False)
        self._gripper = 1.0

    @property
    def phase_name(self) -> str:
        return self.PHASE_NAMES[self.phase]

    def _start(self, phase: int, pause: bool = True) -> None:
        self.phase, self._phase_steps = phase, 0
        share = self.variation.pause_share
        self._pause = int(self._rng.integers(1, 4)) if pause and share and self._rng.random() < share else 0

    def _move(self, target: np.ndarray, grip: np.ndarray) -> np.ndarray:
        v = self.variation
        cap = v.speed_cap * v.phase_speed[self.phase]
        return np.clip((target - grip) * v.gain, -cap, cap)

    def _act(self, grip: np.ndarray, obj: np.ndarray, goal: np.ndarray) -> np.ndarray:
        v, action = self.variation, np.zeros(4)
        if self._pause:  # hold still, gripper as it was
            self._pause -= 1
            action[3] = self._gripper
            return action
        hover = obj + np.array([0.0, 0.0, v.hover_height])
        self._phase_steps += 1
        if self.phase == self.VIA:
            target = hover + np.asarray(v.via_point)
            action[:3], action[3] = self._move(target, grip), 1.0
            if np.linalg.norm(target - grip) < 0.02 or self._phase_steps >= self.VIA_TIMEOUT:
                self._start(self.HOVER)
        elif self.phase == self.HOVER:
            action[:3], action[3] = self._move(hover, grip), 1.0
            if np.linalg.norm((hover - grip)[:2]) < 0.01 and abs(hover[2] - grip[2]) < 0.02:
                self._start(self.DESCEND)
        elif self.phase == self.DESCEND:
            target = obj + np.asarray(v.grasp_offset)
            if self._reapproach_pending:
                target[:2] += v.miss
            action[:3], action[3] = self._move(target, grip), 1.0
            if self._reapproach_pending and grip[2] - obj[2] < v.hover_height / 2:
                self._reapproach_pending = False  # misaligned: back up and line up again
                self._start(self.HOVER)
            elif np.linalg.norm(target - grip) < 0.01:
                self._start(self.CLOSE, pause=False)
        elif self.phase == self.CLOSE:
            action[:3], action[3] = self._move(obj, grip), -1.0
            if self._phase_steps >= v.close_steps:
                self._lift_z = obj[2] + v.lift_height  # fixed: the block rises with the gripper
                self._start(self.LIFT if v.lift_height else self.CARRY)
        elif self.phase == self.LIFT:
            target = np.array([grip[0], grip[1], self._lift_z])
            action[:3], action[3] = self._move(target, grip), -1.0
            if abs(target[2] - grip[2]) < 0.02:
                self._start(self.CARRY)
        else:  # carry: move the block (not the gripper) onto the goal
            action[:3], action[3] = self._move(goal + (grip - obj), grip), -1.0
        if self.phase >= self.LIFT and np.linalg.norm(obj - grip) > 0.04:
            self._reapproach_pending = False
            self._start(self.VIA if any(v.via_point) else self.HOVER, pause=False)  # dropped: again
        self._gripper = action[3]
        return action


class FetchPushExpert(_FetchExpert):
    """Lift, go behind the block on the block->goal line, descend, push while correcting sideways
    drift; hold still once the block is near the goal."""

    BEHIND_M = 0.075  # how far behind the block centre the gripper starts pushing
    # Stiffer than the default gain of 10: set-up moves converge in fewer steps, which leaves time to
    # re-approach after a long push loses contact (100 episodes: 96 % -> 100 % in-distribution).
    SETUP_GAIN = 20.0

    def reset(self) -> None:
        self.mode = "approach"

    @property
    def phase_name(self) -> str:
        return self.mode

    def _act(self, grip: np.ndarray, obj: np.ndarray, goal: np.ndarray) -> np.ndarray:
        to_goal = (goal - obj)[:2]
        distance = float(np.linalg.norm(to_goal))
        direction = to_goal / (distance + 1e-8)
        pre_push = np.array([*(obj[:2] - direction * self.BEHIND_M), obj[2] - 0.01])
        action = np.zeros(4)
        action[3] = -1.0  # fingers closed: a flat pusher
        rel = (grip - obj)[:2]
        along = float(rel @ direction)
        sideways = rel - along * direction
        if self.mode == "push" and (np.linalg.norm(sideways) > 0.04 or along > -0.015):
            self.mode = "approach"  # lost contact or got ahead of the block: set up again
        if distance < 0.03 or (self.mode == "push" and distance < 0.045):
            return action
        if self.mode == "approach":
            target = pre_push.copy()
            target[2] = obj[2] + 0.05
            if grip[2] < obj[2] + 0.04 and np.linalg.norm((grip - target)[:2]) > 0.02:
                target = grip.copy()  # lift first so the block is not knocked over
                target[2] = obj[2] + 0.06
            action[:3] = _toward(target, grip, self.SETUP_GAIN)
            if np.linalg.norm((grip - pre_push)[:2]) < 0.015:
                self.mode = "descend"
        elif self.mode == "descend":
            action[:3] = _toward(pre_push, grip, self.SETUP_GAIN)
            if abs(grip[2] - pre_push[2]) < 0.015:
                self.mode = "push"
        else:
            target = np.array([*(goal[:2] - direction * 0.045), obj[2] - 0.01])
            action[:3] = np.clip((target - grip) * 6.0, -0.7, 0.7) * min(1.0, distance / 0.08 + 0.2)
            action[:2] -= np.clip(sideways * 15.0, -0.4, 0.4)
        return action


# ------------------------------------------------------------------------------------- MetaWorld
@dataclass(frozen=True)
class MetaWorldVariation:
    """What one MetaWorld demo varies around MetaWorld's scripted policy; the defaults are that policy.

    MetaWorld's 50 policies are memoryless functions of the state, so the variation is applied to their
    output, the same way for every task: ``via_point``: offset (m) from the start of the hand of a point
    visited first (at most ``via_steps`` steps, gripper as the policy commands); ``speed``: scale of the
    hand displacement; ``noise_std``: Gaussian noise on the displacement, per step; ``pause_share``: the
    chance, per step, of a 1-3 step pause (hand still, gripper held).
    """

    via_point: tuple[float, float, float] = (0.0, 0.0, 0.0)
    via_steps: int = 0
    speed: float = 1.0
    noise_std: float = 0.0
    pause_share: float = 0.0

    @classmethod
    def draw(cls, rng: np.random.Generator) -> MetaWorldVariation:
        """A proficient teleoperator's episode (docs/envs.md has the measured success)."""
        angle = rng.uniform(0.0, 2 * np.pi)
        radius = rng.uniform(0.02, 0.06) if rng.random() < 0.7 else 0.0
        return cls(
            via_point=(radius * np.cos(angle), radius * np.sin(angle), float(rng.uniform(0.0, 0.04)))
            if radius
            else (0.0, 0.0, 0.0),
            via_steps=12 if radius else 0,
            speed=float(rng.uniform(0.7, 1.0)),
            noise_std=float(rng.uniform(0.0, 0.1)),
            pause_share=0.02,
        )


class MetaWorldExpert:
    """MetaWorld's own scripted policy of the task (``metaworld.policies.ENV_POLICY_MAP``), clipped to
    the action space. ``style="varied"`` draws a :class:`MetaWorldVariation` per episode from the seed given
    to :meth:`seed` (call it before :meth:`reset`); ``"scripted"`` is MetaWorld's policy as it is."""

    VIA_TOLERANCE = 0.01  # m
    VIA_GAIN = 10.0  # MetaWorld's policies use 10-25

    def __init__(self, env: Any, style: str = "scripted") -> None:
        from metaworld.policies import ENV_POLICY_MAP

        self.env = env.unwrapped
        self.action_names = self.env.action_names
        self.style = check_demo_style(style)
        self.policy = ENV_POLICY_MAP[self.env.task_name]()
        self._rng = np.random.default_rng(0)
        self.variation = MetaWorldVariation()
        self.reset()

    def seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)

    def reset(self) -> None:
        if self.style == "varied":
            self.variation = MetaWorldVariation.draw(self._rng)
        self._via: np.ndarray | None = None
        self._via_steps, self._pause, self._gripper = 0, 0, 0.0
        self._phase = "policy"

    @property
    def phase_name(self) -> str:
        return self._phase

    def act(self, observation: Any = None) -> np.ndarray:
        state = self.env.privileged_state()  # a copy: the door-open policy edits its input in place
        action = np.clip(np.asarray(self.policy.get_action(state), dtype=np.float64), -1.0, 1.0)
        v, hand = self.variation, state[:3]
        if self._via is None:
            self._via = hand + np.asarray(v.via_point)
        if self._pause:  # hold still, gripper as it was
            self._pause -= 1
            self._phase = "pause"
            return np.array([0.0, 0.0, 0.0, self._gripper], dtype=np.float32)
        if self._via_steps < v.via_steps and np.linalg.norm(self._via - hand) > self.VIA_TOLERANCE:
            self._via_steps += 1
            self._phase = "via"
            action[:3] = np.clip((self._via - hand) * self.VIA_GAIN, -1.0, 1.0)
        else:
            self._via_steps = v.via_steps  # passed: the policy from here on
            self._phase = "policy"
        action[:3] *= v.speed
        if v.noise_std:
            action[:3] += v.noise_std * self._rng.standard_normal(3)
        if v.pause_share and self._rng.random() < v.pause_share:
            self._pause = int(self._rng.integers(1, 4))
        self._gripper = float(action[3])
        return np.clip(action, -1.0, 1.0).astype(np.float32)
