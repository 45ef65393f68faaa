"""The bridge's ``--backend=sim``: the simulated R1-Lite-style arm served like a robot.

Kept out of ``bridge.py`` because it needs the full lerobot_fbwm install (mujoco, Pillow, numpy),
while ``bridge.py`` and ``protocol.py`` are copied to the robot alone. ``bridge.make_backend``
imports this module only for ``--backend=sim`` (also when ``bridge.py`` runs as a plain script, as
``lerobot_fbwm.robot.loopback`` does: then this class subclasses the package's copy of ``Backend``,
which is fine because the server only duck-types its backend, and ``SimBackend`` serves every request
itself, so no ``UnsupportedRequest`` crosses the two copies).
"""

from __future__ import annotations

import io
import time
from collections.abc import Sequence
from typing import Any

from PIL import Image

from lerobot_fbwm.robot import protocol as P
from lerobot_fbwm.robot.bridge import ArmState, Backend, Frame, ImageData, Target
from lerobot_fbwm.robot.sim_arm import SimArm


def encode_jpeg(rgb: Any, quality: int = 90) -> bytes:
    """HxWx3 uint8 -> JPEG bytes (the robot's cameras publish JPEG already)."""
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


class SimBackend(Backend):
    """The simulated arm in real time: one control period per tick, like a robot that never waits.

    In passthrough mode the scripted expert plays the role of the vendor's teleoperation: it drives
    the arm itself and its targets are forwarded as the ``teleop`` field.
    """

    name = "sim"

    def __init__(
        self,
        mode: str = P.MODE_COMMAND,
        image_size: tuple[int, int] | None = (96, 96),
        cameras: Sequence[str] = ("head", "wrist"),
        seed: int = 0,
        joint_noise: float = 0.0,
        rate_hz: float | None = None,
    ) -> None:
        super().__init__(cameras if image_size else [])
        self.mode = mode
        self.requested_rate_hz = rate_hz
        self.image_size = image_size
        self.seed = seed
        self.joint_noise = joint_noise
        self.sim: Any = None
        self._next_tick = 0.0
        self._target: tuple[list[float], float, int] | None = None
        self._state: ArmState | None = None
        self._frames: dict[str, Frame] = {}
        self._teleop: Target | None = None
        self._counter = 0
        self._render_pending = False

    def start(self) -> None:
        self.sim = SimArm(
            image_size=self.image_size, cameras=self.cameras, seed=self.seed, joint_noise=self.joint_noise
        )
        # Real-time ticks at the sim's control rate unless told otherwise (e.g. 15 Hz to mimic the robot's
        # policy rate; each tick still advances one sim control period).
        self.rate_hz = self.requested_rate_hz or 1.0 / self.sim.control_period_s
        self._sample_state(time.time())
        self._render()
        self._next_tick = time.monotonic()

    def stop(self) -> None:
        if self.sim is not None:
            self.sim.close()

    def _sample_state(self, stamp: float) -> None:
        self._counter += 1
        cmd_seq = self._target[2] if self._target else -1
        self._state = ArmState(
            [float(x) for x in self.sim.joint_positions()],
            self.sim.gripper_position(),
            stamp,
            self._counter,
            cmd_seq,
        )

    def _render(self) -> None:
        stamp = self._state.stamp
        for camera, rgb in self.sim.render().items():
            self._frames[camera] = Frame(ImageData("jpeg", encode_jpeg(rgb), stamp), self._counter)
        self._render_pending = False

    def tick(self) -> float:
        if self._render_pending:  # the state of this tick went out already; now its images
            self._render()
        mono = time.monotonic()
        if mono < self._next_tick:
            return self._next_tick - mono
        if self.mode == P.MODE_PASSTHROUGH:
            action = self.sim.expert_action()
            self._teleop = Target(action["q"], action["gripper"], time.time(), self._counter)
            self.sim.apply(action["q"], action["gripper"])
        elif self._target is not None:
            self.sim.apply(self._target[0], self._target[1])
        else:  # nothing commanded yet: hold the current pose
            self.sim.apply(self.sim.joint_positions(), self.sim.gripper_position())
        self._sample_state(time.time())
        # Publish the state first (return 0: the server publishes, then calls tick again to render), so
        # command -> fresh state latency does not include rendering and JPEG encoding.
        self._render_pending = True
        # Fixed-rate schedule; after a stall (e.g. a slow render) restart from now instead of bursting.
        self._next_tick = max(self._next_tick + 1.0 / self.rate_hz, time.monotonic())
        return 0.0

    def latest_state(self) -> ArmState | None:
        return self._state

    def latest_frame(self, camera: str) -> Frame | None:
        return self._frames.get(camera)

    def latest_teleop_target(self) -> Target | None:
        return self._teleop

    def send_targets(self, q: list[float], gripper: float, cmd_seq: int) -> None:
        self._target = (list(q), float(gripper), cmd_seq)

    def expert_action(self) -> dict[str, Any]:
        return self.sim.expert_action()

    def reset(self, seed: int | None) -> None:
        self.sim.reset(seed)
        self._target = None
        self._sample_state(time.time())
        self._render()
