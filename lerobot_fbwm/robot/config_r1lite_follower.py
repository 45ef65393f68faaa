"""Config of the ``r1lite_follower`` robot (``--robot.type=r1lite_follower``). Cheap to import."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.robots.config import RobotConfig

from lerobot_fbwm.robot.protocol import DEFAULT_CMD_PORT, DEFAULT_MAX_RELATIVE_TARGET, DEFAULT_STATE_PORT

TRANSPORTS = ("zmq", "sim")
MODES = ("command", "passthrough")  # same strings as protocol.MODES


@dataclass
class R1LiteCameraConfig:
    """One camera forwarded by the bridge (``head``, ``wrist``), resized to ``height`` x ``width``.

    ``fps`` is informational (LeRobot requires it on robot cameras); the bridge's ``--image-rate``
    decides how many frames arrive.
    """

    width: int = 96
    height: int = 96
    fps: int = 30


def _default_cameras() -> dict[str, R1LiteCameraConfig]:
    return {"head": R1LiteCameraConfig(), "wrist": R1LiteCameraConfig()}


@RobotConfig.register_subclass("r1lite_follower")
@dataclass(kw_only=True)
class R1LiteFollowerConfig(RobotConfig):
    """Galaxea R1 Lite right arm + gripper (or its simulated stand-in).

    ``--robot.cameras='{}'`` gives a state-only robot.
    """

    # "zmq": talk to lerobot-fbwm-bridge (on the robot, or --backend=sim); "sim": in-process sim arm.
    transport: str = "zmq"
    host: str = "127.0.0.1"
    state_port: int = DEFAULT_STATE_PORT
    cmd_port: int = DEFAULT_CMD_PORT
    # "passthrough": record what the robot's own teleoperation commands; this plugin sends nothing.
    mode: str = "command"
    cameras: dict[str, R1LiteCameraConfig] = field(default_factory=_default_cameras)
    # CURVE keys (files written by `lerobot-fbwm-bridge keys --out DIR`): the bridge's public key
    # (DIR/pc/server.key) and this PC's secret key (DIR/pc/client.key_secret). Both, or neither: then
    # $LEROBOT_FBWM_BRIDGE_SERVER_KEY / $LEROBOT_FBWM_BRIDGE_CLIENT_KEY, else no encryption.
    server_public_key: str | None = None
    client_key: str | None = None
    # Safety. Per-step cap on |target - measured| per joint (rad); null disables it (the bridge still
    # caps at its --max-relative-target).
    max_relative_target: float | None = DEFAULT_MAX_RELATIVE_TARGET
    # No fresh state for this long => stop commanding and raise.
    watchdog_timeout_s: float = 0.5
    # No new frame from a camera for this long => the same (a policy must not act on frozen images).
    image_timeout_s: float = 2.0
    connect_timeout_s: float = 10.0
    # The robot's gripper units -> the plugin's stroke (0 closed .. 100 open).
    gripper_raw_max: float = 100.0
    gripper_invert: bool = False
    # transport=sim only: scene shared with --teleop.type=r1lite_scripted via the same sim_id.
    sim_id: str = "default"
    sim_seed: int = 0
    sim_joint_noise: float = 0.0
    sim_task: str = "pick_place"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.transport not in TRANSPORTS:
            raise ValueError(f"--robot.transport must be one of {TRANSPORTS}, got {self.transport!r}")
        if self.mode not in MODES:
            raise ValueError(f"--robot.mode must be one of {MODES}, got {self.mode!r}")
        if self.transport == "sim" and self.mode == "passthrough":
            raise ValueError(
                "--robot.mode=passthrough records the robot's own teleoperation through the bridge: use "
                "--robot.transport=zmq (with the bridge's --mode=passthrough, or --backend=sim for a dry run)"
            )
        if (self.server_public_key is None) != (self.client_key is None):
            raise ValueError(
                "--robot.server_public_key and --robot.client_key go together (the bridge's server.key and "
                "this PC's client.key_secret, from `lerobot-fbwm-bridge keys --out DIR`); got only one"
            )
        if self.max_relative_target is not None and self.max_relative_target <= 0:
            raise ValueError(
                f"--robot.max_relative_target must be > 0 or null, got {self.max_relative_target}"
            )
        if min(self.watchdog_timeout_s, self.image_timeout_s, self.connect_timeout_s) <= 0:
            raise ValueError("--robot.watchdog_timeout_s, image_timeout_s and connect_timeout_s must be > 0")
        if self.gripper_raw_max <= 0:
            raise ValueError(f"--robot.gripper_raw_max must be > 0, got {self.gripper_raw_max}")
        for name, cam in self.cameras.items():
            if min(cam.width, cam.height) <= 0:
                raise ValueError(f"camera {name!r} needs a positive size, got {cam.width}x{cam.height}")
