"""``r1lite_follower``: Galaxea R1 Lite right arm + gripper as a LeRobot ``Robot``.

Observation: ``right_arm_joint{1..6}.pos`` (rad), ``gripper.pos`` (stroke, 0 closed .. 100 open) and
the configured cameras (HxWx3 uint8). Action: the same 7 names, as absolute targets.

Safety lives here, for every transport: actions with NaN/inf or wrong keys are refused, targets are
clamped to the URDF joint limits and to ``max_relative_target`` of the measured position, and a
state watchdog stops commanding (and raises) when the state goes stale. ``send_action`` returns only once
the bridge has acknowledged the command (it executed it); a command it dropped as stale or did not confirm
within the watchdog window raises ``CommandNotExecutedError``, so LeRobot records no frame whose command
the arm never got (docs/real_robot.md, section 6). The bridge applies the same
limits again on the robot, and serves one commanding session at a time: ``connect()`` and later
commands raise ``BridgeBusyError`` while another session holds the arm, and ``BridgeAuthError`` names
the key to check when the CURVE handshake fails.
"""

from __future__ import annotations

import logging
from functools import cached_property
from typing import Any

from lerobot.robots.robot import Robot
from lerobot.utils.decorators import check_if_already_connected, check_if_not_connected

from lerobot_fbwm.robot.config_r1lite_follower import R1LiteFollowerConfig
from lerobot_fbwm.robot.links import Link, LinkError, SimLink, StateSample, ZmqLink
from lerobot_fbwm.robot.safety import (
    ACTION_KEYS,
    GRIPPER_KEY,
    JOINT_KEYS,
    action_to_arrays,
    gripper_from_raw,
    gripper_to_raw,
    make_safe_target,
    target_to_action,
)

logger = logging.getLogger(__name__)


class R1LiteFollower(Robot):
    config_class = R1LiteFollowerConfig
    name = "r1lite_follower"

    def __init__(self, config: R1LiteFollowerConfig) -> None:
        super().__init__(config)
        self.config = config
        # lerobot-record sizes its image writers with len(robot.cameras).
        self.cameras = dict(config.cameras)
        self._image_sizes = {name: (cam.height, cam.width) for name, cam in config.cameras.items()}
        self.link: Link | None = None
        self._fault: LinkError | None = None
        self.last_sent: dict[str, float] | None = None

    # ---- features ----
    @cached_property
    def observation_features(self) -> dict[str, Any]:
        return {
            **dict.fromkeys(ACTION_KEYS, float),
            **{n: (h, w, 3) for n, (h, w) in self._image_sizes.items()},
        }

    @cached_property
    def action_features(self) -> dict[str, type]:
        return dict.fromkeys(ACTION_KEYS, float)

    @property
    def is_connected(self) -> bool:
        return self.link is not None

    @property
    def is_calibrated(self) -> bool:
        return True  # HDAS owns the joint calibration

    def calibrate(self) -> None:
        """Nothing to calibrate from LeRobot."""

    def configure(self) -> None:
        """Nothing to configure: the bridge and mobiman own the controller settings."""

    # ---- connection ----
    def _make_link(self) -> Link:
        cfg = self.config
        cameras = list(cfg.cameras)
        if cfg.transport == "sim":
            first = next(iter(self._image_sizes.values()), None)
            return SimLink(cfg.sim_id, cameras, first, cfg.sim_seed, cfg.sim_joint_noise, cfg.sim_task)
        return ZmqLink(
            cfg.host,
            cfg.state_port,
            cfg.cmd_port,
            cfg.mode,
            cameras,
            cfg.connect_timeout_s,
            cfg.watchdog_timeout_s,
            server_public_key=cfg.server_public_key,
            client_key=cfg.client_key,
        )

    @check_if_already_connected
    def connect(self, calibrate: bool = True) -> None:
        link = self._make_link()
        link.connect()  # raises BridgeConnectionError with what to check
        self.link = link
        self._fault = None
        logger.info("%s connected through %s (mode %s)", self, link.describe(), self.config.mode)

    def _fresh_state(self) -> StateSample:
        if self._fault is not None:
            raise self._fault
        try:
            return self.link.fresh_state()
        except LinkError as e:
            self._fault = e  # latch: no command is sent after a watchdog trip, even if data resumes
            raise

    @check_if_not_connected
    def get_observation(self) -> dict[str, Any]:
        state = self._fresh_state()
        obs: dict[str, Any] = {k: float(v) for k, v in zip(JOINT_KEYS, state.q, strict=True)}
        obs[GRIPPER_KEY] = gripper_from_raw(
            state.gripper, self.config.gripper_raw_max, self.config.gripper_invert
        )
        if self._image_sizes:
            try:  # a stale camera trips the watchdog like stale state: the policy must not see frozen frames
                obs.update(self.link.images(self._image_sizes, self.config.image_timeout_s))
            except LinkError as e:
                self._fault = e
                raise
        return obs

    @check_if_not_connected
    def send_action(self, action: dict[str, Any]) -> dict[str, float]:
        q, gripper = action_to_arrays(action)  # raises UnsafeActionError before anything else
        if self.config.mode == "passthrough":
            # The vendor teleop owns the arm: this plugin never commands it (the bridge would refuse too).
            return target_to_action(q, gripper)
        state = self._fresh_state()
        safe = make_safe_target(q, gripper, state.q, self.config.max_relative_target)
        if safe.capped_by_max_relative_target:
            logger.debug("action capped by max_relative_target=%s", self.config.max_relative_target)
        try:
            self.link.send_targets(
                safe.q, gripper_to_raw(safe.gripper, self.config.gripper_raw_max, self.config.gripper_invert)
            )
        except LinkError as e:
            self._fault = e  # latch: a link that lost a command (or was told it was stale) sends no more
            raise
        self.last_sent = target_to_action(safe.q, safe.gripper)
        return self.last_sent

    @check_if_not_connected
    def disconnect(self) -> None:
        # Hold = "command the measured position": the arm stops where it is instead of finishing a move.
        hold = self.config.mode == "command"
        link, self.link = self.link, None
        link.close(hold=hold)
        logger.info("%s disconnected%s", self, " (arm holding its position)" if hold else "")
