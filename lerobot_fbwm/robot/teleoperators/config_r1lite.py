"""Configs of the R1 Lite teleoperators (``--teleop.type=r1lite_scripted`` / ``r1lite_passthrough``)."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.teleoperators.config import TeleoperatorConfig

from lerobot_fbwm.robot.protocol import DEFAULT_CMD_PORT, DEFAULT_STATE_PORT

SCRIPTED_TRANSPORTS = ("zmq", "sim")


@TeleoperatorConfig.register_subclass("r1lite_scripted")
@dataclass(kw_only=True)
class R1LiteScriptedConfig(TeleoperatorConfig):
    """The simulated arm's scripted expert, as a teleoperator for collecting demos.

    ``transport=zmq`` asks the bridge (``--backend=sim``) for the expert's action; ``transport=sim``
    reads the in-process scene of ``--robot.transport=sim`` with the same ``sim_id``. The scene is
    reset when the expert has finished (and after ``hold`` steps), so consecutive recorded episodes
    show fresh scenes; set ``--dataset.episode_time_s`` to about one expert episode (5-6 s at 10 Hz).
    """

    transport: str = "zmq"
    host: str = "127.0.0.1"
    cmd_port: int = DEFAULT_CMD_PORT
    sim_id: str = "default"
    request_timeout_s: float = 2.0
    # Start recording on a fresh scene (seed: the bridge's / robot's sim_seed sequence).
    reset_on_connect: bool = True
    # CURVE key files of a keyed bridge, as for --robot (neither: those the environment names, if any).
    server_public_key: str | None = None
    client_key: str | None = None

    def __post_init__(self) -> None:
        if self.transport not in SCRIPTED_TRANSPORTS:
            raise ValueError(
                f"--teleop.transport must be one of {SCRIPTED_TRANSPORTS}, got {self.transport!r}"
            )


@TeleoperatorConfig.register_subclass("r1lite_passthrough")
@dataclass(kw_only=True)
class R1LitePassthroughConfig(TeleoperatorConfig):
    """Records the targets the robot's own teleoperation (Galaxea VR / leader arm) publishes.

    Needs the bridge in ``--mode=passthrough`` and ``--robot.mode=passthrough``: the bridge forwards
    ``/motion_target/target_joint_state_arm_right`` and ``/motion_target/target_position_gripper_right``
    and refuses commands, and the robot plugin sends none. Gripper mapping must match the robot's.
    """

    host: str = "127.0.0.1"
    state_port: int = DEFAULT_STATE_PORT
    cmd_port: int = DEFAULT_CMD_PORT
    connect_timeout_s: float = 10.0
    watchdog_timeout_s: float = 0.5
    gripper_raw_max: float = 100.0
    gripper_invert: bool = False
    # CURVE key files of a keyed bridge, as for --robot (neither: those the environment names, if any).
    server_public_key: str | None = None
    client_key: str | None = None
