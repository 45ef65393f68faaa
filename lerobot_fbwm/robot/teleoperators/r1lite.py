"""R1 Lite teleoperators: the sim's scripted expert, and passthrough of the robot's own teleoperation."""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
from lerobot.teleoperators.teleoperator import Teleoperator
from lerobot.utils.decorators import check_if_already_connected, check_if_not_connected

from lerobot_fbwm.robot import protocol as P
from lerobot_fbwm.robot.links import BridgeAuthError, BridgeClient, BridgeConnectionError, ZmqLink
from lerobot_fbwm.robot.safety import ACTION_KEYS, gripper_from_raw, target_to_action
from lerobot_fbwm.robot.teleoperators.config_r1lite import R1LitePassthroughConfig, R1LiteScriptedConfig

logger = logging.getLogger(__name__)


class _R1LiteTeleop(Teleoperator):
    """Shared no-op parts: these teleoperators have no hardware of their own to calibrate."""

    @property
    def action_features(self) -> dict[str, type]:
        return dict.fromkeys(ACTION_KEYS, float)

    @property
    def feedback_features(self) -> dict[str, type]:
        return {}

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        """Nothing to calibrate."""

    def configure(self) -> None:
        """Nothing to configure."""

    def send_feedback(self, feedback: dict[str, Any]) -> None:
        """No feedback channel."""


class R1LiteScripted(_R1LiteTeleop):
    """Scripted expert of the simulated arm (privileged sim state), for demos in sim or via the bridge."""

    config_class = R1LiteScriptedConfig
    name = "r1lite_scripted"

    def __init__(self, config: R1LiteScriptedConfig) -> None:
        super().__init__(config)
        self.config = config
        self._client: BridgeClient | None = None
        self._connected = False
        self._pending_reset = False
        self.episode = -1

    @property
    def is_connected(self) -> bool:
        return self._connected

    @check_if_already_connected
    def connect(self, calibrate: bool = True) -> None:
        cfg = self.config
        if cfg.transport == "zmq":
            try:
                keys = P.client_keys_from(
                    cfg.server_public_key,
                    cfg.client_key,
                    ("--teleop.server_public_key", "--teleop.client_key"),
                )
            except P.KeyFileError as e:
                raise BridgeAuthError(str(e)) from e
            self._client = BridgeClient(None, cfg.host, cfg.cmd_port, "r1lite_scripted", P.MODE_COMMAND, keys)
            try:
                welcome = self._client.hello(cfg.request_timeout_s)
                if welcome["backend"] != "sim":
                    raise BridgeConnectionError(
                        f"the bridge at {self._client.endpoint} runs the {welcome['backend']!r} backend; "
                        "the scripted expert needs --backend=sim (on a real robot use --teleop.type=r1lite_passthrough)"
                    )
                if cfg.reset_on_connect:
                    self._client.request(P.RESET, {"seed": None}, cfg.request_timeout_s)
            except TimeoutError as e:
                self._close_zmq()
                raise BridgeConnectionError(
                    f"r1lite_scripted: {e}. Is `lerobot-fbwm-bridge --backend=sim` running?"
                ) from e
            except Exception:
                self._close_zmq()
                raise
        else:
            # lerobot-record connects the teleop before the robot, so the scene may not exist yet:
            # look it up (and reset it) on the first get_action.
            self._pending_reset = cfg.reset_on_connect
        self._connected = True

    def _sim(self) -> Any:
        from lerobot_fbwm.robot.sim_arm import lookup_sim

        sim = lookup_sim(self.config.sim_id)
        if sim is None:
            raise BridgeConnectionError(
                f"no simulated arm with sim_id={self.config.sim_id!r} in this process: use "
                f"--robot.transport=sim --robot.sim_id={self.config.sim_id} (or --teleop.transport=zmq with the bridge)"
            )
        return sim

    @check_if_not_connected
    def get_action(self) -> dict[str, float]:
        if self._client is not None:
            reply = self._client.request(P.EXPERT, None, self.config.request_timeout_s).body
        else:
            sim = self._sim()
            if self._pending_reset:
                sim.reset()
                self._pending_reset = False
            reply = sim.expert_action()
        self.episode = reply["episode"]
        return target_to_action(np.asarray(reply["q"]), reply["gripper"])

    def _close_zmq(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None

    @check_if_not_connected
    def disconnect(self) -> None:
        self._close_zmq()
        self._connected = False


class R1LitePassthrough(_R1LiteTeleop):
    """The targets commanded by the robot's own teleoperation, read through the bridge's passthrough mode."""

    config_class = R1LitePassthroughConfig
    name = "r1lite_passthrough"

    def __init__(self, config: R1LitePassthroughConfig) -> None:
        super().__init__(config)
        self.config = config
        self._link: ZmqLink | None = None
        self._warned_no_target = False

    @property
    def is_connected(self) -> bool:
        return self._link is not None

    @check_if_already_connected
    def connect(self, calibrate: bool = True) -> None:
        cfg = self.config
        # mode=passthrough in the hello: a bridge that accepts commands is refused here, up front.
        link = ZmqLink(
            cfg.host,
            cfg.state_port,
            cfg.cmd_port,
            P.MODE_PASSTHROUGH,
            [],
            cfg.connect_timeout_s,
            cfg.watchdog_timeout_s,
            client="r1lite_passthrough",
            server_public_key=cfg.server_public_key,
            client_key=cfg.client_key,
        )
        link.connect()
        self._link = link

    @check_if_not_connected
    def get_action(self) -> dict[str, float]:
        state = self._link.fresh_state()
        raw_max, invert = self.config.gripper_raw_max, self.config.gripper_invert
        if state.teleop is None:
            # The operator has not commanded anything yet: the arm holds where it is, so that is the target.
            if not self._warned_no_target:
                logger.warning(
                    "no /motion_target/* message seen yet; recording the measured position as the action"
                )
                self._warned_no_target = True
            return target_to_action(state.q, gripper_from_raw(state.gripper, raw_max, invert))
        return target_to_action(state.teleop.q, gripper_from_raw(state.teleop.gripper, raw_max, invert))

    @check_if_not_connected
    def disconnect(self) -> None:
        link, self._link = self._link, None
        link.close(hold=False)  # never command in passthrough mode
