#!/usr/bin/env python3
"""Robot-side bridge between the R1 Lite's ROS graph and the ``r1lite_follower`` LeRobot plugin.

Why a bridge: the robot's ROS 2 Humble ``rclpy`` is built for CPython 3.10 while LeRobot needs
Python >= 3.12, so the LeRobot process cannot talk ROS itself. This file runs on the robot under its
own ROS Python with only ``pyzmq`` and ``numpy`` installed, and needs nothing else from lerobot_fbwm
than ``protocol.py`` (copy both files side by side)::

    scp lerobot_fbwm/robot/{bridge,protocol}.py robot:~/fbwm_bridge/
    ssh robot 'source /opt/ros/humble/setup.bash && python3 ~/fbwm_bridge/bridge.py --backend=ros2'

Backends (``--backend``):

* ``ros2`` (rclpy) and ``ros1`` (rospy): subscribe to ``/hdas/feedback_arm_right``,
  ``/hdas/feedback_gripper_right`` and the compressed camera topics; in ``--mode=command`` publish
  ``/motion_target/target_joint_state_arm_right`` and ``/motion_target/target_position_gripper_right``;
  in ``--mode=passthrough`` subscribe to those two topics instead (the vendor's VR/leader teleop owns
  the arm) and forward them, and refuse every command from the plugin.
* ``sim``: the project's simulated R1-Lite-style arm (needs the full lerobot_fbwm install + mujoco),
  ticking in real time, so plugin <-> ZMQ <-> bridge runs on loopback without ROS. It also answers
  ``expert`` (the scripted expert's action) and ``reset`` requests for the ``r1lite_scripted``
  teleoperator. It lives in ``sim_backend.py`` (imported only for ``--backend=sim``), so this file
  stays standard library + pyzmq.

Security (docs/real_robot.md, Security): the bridge binds 127.0.0.1 unless ``--bind`` says otherwise,
and any other interface needs CURVE keys (``--server-key``, ``--allowed-clients``; made by
``keys --out DIR``) or an explicit ``--insecure``. One client session holds the arm at a time, and every
target is refused when non-finite and clamped to the joint limits and ``--max-relative-target`` of the
measured position here too, with the numbers of ``safety.py`` (both read them from ``protocol.py``).

``--check HOST`` instead runs a small client that prints what a bridge at HOST serves;
``keys --out DIR`` writes the key files. The wire protocol is documented in ``protocol.py``.
"""

from __future__ import annotations

import abc
import argparse
import contextlib
import importlib
import ipaddress
import json
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

try:
    import zmq
except ImportError as err:  # the robot link's transport: the [robot] extra
    from lerobot_fbwm.extras import missing_extra_error

    raise missing_extra_error("robot", "The r1lite_follower robot link") from err

if __package__:  # imported as lerobot_fbwm.robot.bridge (console script, tests)
    from . import protocol as P
else:  # run as a plain script on the robot, with protocol.py beside this file
    import protocol as P  # type: ignore[no-redef]

logger = logging.getLogger("fbwm_bridge")

ARM_JOINT_NAMES = [f"right_arm_joint{i}" for i in range(1, 7)]
TOPIC_ARM_FEEDBACK = "/hdas/feedback_arm_right"
TOPIC_GRIPPER_FEEDBACK = "/hdas/feedback_gripper_right"
TOPIC_ARM_TARGET = "/motion_target/target_joint_state_arm_right"
TOPIC_GRIPPER_TARGET = "/motion_target/target_position_gripper_right"
DEFAULT_CAMERA_TOPICS = {
    "head": "/hdas/camera_head/left_raw/image_raw_color/compressed",
    # Some SDK versions publish image_rect_raw instead of image_raw: verify with `ros2 topic list`.
    "wrist": "/hdas/camera_wrist_right/color/image_raw/compressed",
}


# ---- data passed from a backend to the server ---------------------------------------------------


@dataclass
class JointStateData:
    """A ``sensor_msgs/JointState`` reduced to what the bridge uses."""

    names: list[str]
    positions: list[float]
    stamp: float


@dataclass
class ImageData:
    """A ``sensor_msgs/CompressedImage``: ``fmt`` as published (e.g. ``"jpeg"``), raw bytes."""

    fmt: str
    data: bytes
    stamp: float


@dataclass
class ArmState:
    q: list[float]
    gripper: float
    stamp: float
    counter: int  # increases with every new sample, so the server publishes each one once
    cmd_seq: int = -1  # seq of the last command applied before this sample


@dataclass
class Target:
    q: list[float]
    gripper: float
    stamp: float
    counter: int = 0


@dataclass
class Frame:
    image: ImageData
    counter: int


class UnsupportedRequest(Exception):
    """The backend cannot serve this request (e.g. ``expert`` on a real robot)."""


class Backend(abc.ABC):
    """What the bridge server drives: a real robot through ROS, or the simulated arm."""

    name = "abstract"
    rate_hz = 0.0  # nominal state rate, reported to clients

    def __init__(self, cameras: Sequence[str]) -> None:
        self.cameras = list(cameras)

    @abc.abstractmethod
    def start(self) -> None:
        """Open the ROS node / build the sim."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Release everything ``start`` created."""

    def tick(self) -> float:
        """Advance the backend if it has its own clock; return seconds until the next tick is due."""
        return 0.005

    @abc.abstractmethod
    def latest_state(self) -> ArmState | None: ...

    @abc.abstractmethod
    def latest_frame(self, camera: str) -> Frame | None: ...

    def latest_teleop_target(self) -> Target | None:
        """Passthrough mode: the targets published by the robot's own teleoperation."""
        return None

    @abc.abstractmethod
    def send_targets(self, q: list[float], gripper: float, cmd_seq: int) -> None: ...

    def hold(self) -> bool:
        """Command the last measured position; False when there is no measurement yet."""
        state = self.latest_state()
        if state is None:
            return False
        self.send_targets(list(state.q), state.gripper, state.cmd_seq)
        return True

    def expert_action(self) -> dict[str, Any]:
        raise UnsupportedRequest(f"the {self.name} backend has no scripted expert (sim backend only)")

    def reset(self, seed: int | None) -> None:
        raise UnsupportedRequest(f"the {self.name} backend cannot reset the scene (sim backend only)")


# ---- ROS adapters -------------------------------------------------------------------------------


class RosAdapter(abc.ABC):
    """The few ROS calls the bridge makes, so ROS 1 and ROS 2 (and fakes in tests) are interchangeable.

    Subclasses bind a ROS client library; message conversion is shared here.
    """

    def __init__(self, sensor_msgs: Any) -> None:
        self._msgs = sensor_msgs

    @abc.abstractmethod
    def start(self, node_name: str) -> None: ...

    @abc.abstractmethod
    def _subscribe(self, msg_type: Any, topic: str, on_message: Callable[[Any], None], image: bool) -> None:
        """Subscribe keeping only the latest message (``image``: the topic carries large messages)."""

    @abc.abstractmethod
    def _create_publisher(self, msg_type: Any, topic: str) -> Any: ...

    @abc.abstractmethod
    def _stamp(self, msg: Any) -> float:
        """Header stamp in seconds."""

    @abc.abstractmethod
    def _now(self) -> Any:
        """The library's current time, as a header stamp."""

    @abc.abstractmethod
    def spin_in_background(self) -> None: ...

    @abc.abstractmethod
    def shutdown(self) -> None: ...

    def subscribe_joint_state(self, topic: str, callback: Callable[[JointStateData], None]) -> None:
        self._subscribe(
            self._msgs.JointState,
            topic,
            lambda m: callback(_joint_state_data(m, self._stamp(m))),
            image=False,
        )

    def subscribe_compressed_image(self, topic: str, callback: Callable[[ImageData], None]) -> None:
        self._subscribe(
            self._msgs.CompressedImage, topic, lambda m: callback(_image_data(m, self._stamp(m))), image=True
        )

    def joint_state_publisher(self, topic: str) -> Callable[[list[str], list[float], list[float]], None]:
        """Return ``publish(names, positions, velocities)`` for a ``sensor_msgs/JointState`` topic."""
        pub = self._create_publisher(self._msgs.JointState, topic)

        def publish(names: list[str], positions: list[float], velocities: list[float]) -> None:
            msg = self._msgs.JointState()
            msg.header.stamp = self._now()
            msg.name = list(names)
            msg.position = [float(x) for x in positions]
            msg.velocity = [float(x) for x in velocities]
            pub.publish(msg)

        return publish


def _stamp_or_now(stamp: float) -> float:
    # Unstamped messages (stamp 0) get the receive time, so ordering and freshness stay meaningful.
    return stamp if stamp > 0 else time.time()


def _joint_state_data(msg: Any, stamp: float) -> JointStateData:
    return JointStateData(list(msg.name), [float(x) for x in msg.position], _stamp_or_now(stamp))


def _image_data(msg: Any, stamp: float) -> ImageData:
    # uint8[] is ``bytes`` in rospy and ``array('B')``/``bytes`` in rclpy: bytes() handles all.
    return ImageData(str(msg.format), bytes(msg.data), _stamp_or_now(stamp))


def _import_ros(module: str, hint: str) -> Any:
    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise ImportError(f"cannot import {module!r} ({e}). {hint}") from e


class Ros2Adapter(RosAdapter):
    """ROS 2 (Humble) through ``rclpy``. Modules can be injected for tests."""

    HINT = "Source ROS 2 first (`source /opt/ros/humble/setup.bash`) and run with the ROS Python (3.10)."

    def __init__(
        self, rclpy: Any = None, qos: Any = None, executors: Any = None, sensor_msgs: Any = None
    ) -> None:
        super().__init__(sensor_msgs or _import_ros("sensor_msgs.msg", self.HINT))
        self._rclpy = rclpy or _import_ros("rclpy", self.HINT)
        self._qos = qos or _import_ros("rclpy.qos", self.HINT)
        self._executors = executors or _import_ros("rclpy.executors", self.HINT)
        self._node: Any = None
        self._executor: Any = None
        self._thread: threading.Thread | None = None

    def start(self, node_name: str) -> None:
        self._rclpy.init(args=None)
        self._node = self._rclpy.create_node(node_name)

    def _subscribe(self, msg_type: Any, topic: str, on_message: Callable[[Any], None], image: bool) -> None:
        # Sensor-data QoS (best effort, shallow): also matches reliable publishers, and never queues
        # stale samples behind fresh ones.
        self._node.create_subscription(msg_type, topic, on_message, self._qos.qos_profile_sensor_data)

    def _create_publisher(self, msg_type: Any, topic: str) -> Any:
        return self._node.create_publisher(msg_type, topic, 1)  # reliable, depth 1: matches any subscriber

    def _stamp(self, msg: Any) -> float:
        return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9

    def _now(self) -> Any:
        return self._node.get_clock().now().to_msg()

    def spin_in_background(self) -> None:
        self._executor = self._executors.SingleThreadedExecutor()
        self._executor.add_node(self._node)
        self._thread = threading.Thread(target=self._executor.spin, name="ros2-spin", daemon=True)
        self._thread.start()

    def shutdown(self) -> None:
        # One init/shutdown per process: repeated cycles have corrupted Humble DDS participants.
        if self._executor is not None:
            self._executor.shutdown()
        if self._node is not None:
            self._node.destroy_node()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        try:
            self._rclpy.shutdown()
        except Exception as e:  # already shut down by a signal handler
            logger.debug("rclpy.shutdown: %s", e)


class Ros1Adapter(RosAdapter):
    """ROS 1 (Noetic) through ``rospy``. Modules can be injected for tests.

    Differences from ROS 2 that matter here: a ROS master must be running (``ROS_MASTER_URI``),
    callbacks already run in rospy's own threads (no executor), stamps are ``rospy.Time``
    (``to_sec()``), and there is no QoS (``queue_size=1`` plays the "latest only" role).
    """

    HINT = "Source ROS 1 first (`source /opt/ros/noetic/setup.bash`) and check ROS_MASTER_URI."

    def __init__(self, rospy: Any = None, sensor_msgs: Any = None) -> None:
        super().__init__(sensor_msgs or _import_ros("sensor_msgs.msg", self.HINT))
        self._rospy = rospy or _import_ros("rospy", self.HINT)
        self._subs: list[Any] = []

    def start(self, node_name: str) -> None:
        # disable_signals: the bridge installs its own SIGINT/SIGTERM handling and shuts down cleanly.
        self._rospy.init_node(node_name, anonymous=True, disable_signals=True)

    def _subscribe(self, msg_type: Any, topic: str, on_message: Callable[[Any], None], image: bool) -> None:
        # A whole 1280x720 JPEG must fit in buff_size, or rospy falls behind into a stale backlog.
        extra = {"buff_size": 2**24} if image else {"tcp_nodelay": True}
        self._subs.append(self._rospy.Subscriber(topic, msg_type, on_message, queue_size=1, **extra))

    def _create_publisher(self, msg_type: Any, topic: str) -> Any:
        return self._rospy.Publisher(topic, msg_type, queue_size=1)

    def _stamp(self, msg: Any) -> float:
        return msg.header.stamp.to_sec()

    def _now(self) -> Any:
        return self._rospy.Time.now()

    def spin_in_background(self) -> None:
        """Nothing to do: rospy dispatches callbacks on its own threads."""

    def shutdown(self) -> None:
        for sub in self._subs:
            sub.unregister()
        self._rospy.signal_shutdown("lerobot_fbwm bridge exiting")


@dataclass
class RosTopics:
    arm_feedback: str = TOPIC_ARM_FEEDBACK
    gripper_feedback: str = TOPIC_GRIPPER_FEEDBACK
    arm_target: str = TOPIC_ARM_TARGET
    gripper_target: str = TOPIC_GRIPPER_TARGET
    cameras: dict[str, str] = field(default_factory=lambda: dict(DEFAULT_CAMERA_TOPICS))


class RosBackend(Backend):
    """The real arm: HDAS feedback in, mobiman targets out (or in, in passthrough mode)."""

    def __init__(
        self,
        adapter: RosAdapter,
        mode: str = P.MODE_COMMAND,
        topics: RosTopics | None = None,
        arm_indices: Sequence[int] = tuple(range(6)),
        command_velocity: float | None = None,
        name: str = "ros2",
    ) -> None:
        self.topics = topics or RosTopics()
        super().__init__(list(self.topics.cameras))
        self.name = name
        self.adapter = adapter
        self.mode = mode
        self.arm_indices = list(arm_indices)
        if len(self.arm_indices) != P.N_ARM_JOINTS:
            raise ValueError(f"--arm-indices needs {P.N_ARM_JOINTS} indices, got {self.arm_indices}")
        self.command_velocity = command_velocity
        self._lock = threading.Lock()
        self._arm: JointStateData | None = None
        self._gripper: float | None = None
        self._state_counter = 0
        self._state_cmd_seq = -1
        self._cmd_seq = -1
        self._frames: dict[str, Frame] = {}
        self._teleop_arm: JointStateData | None = None
        self._teleop_gripper: float | None = None
        self._teleop_counter = 0
        self._warned: set[str] = set()
        self._publish_arm: Callable[[list[str], list[float], list[float]], None] | None = None
        self._publish_gripper: Callable[[list[str], list[float], list[float]], None] | None = None

    def _warn_once(self, key: str, text: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            logger.warning(text)

    # ---- ROS callbacks (run on the ROS threads) ----
    def _on_arm_feedback(self, data: JointStateData) -> None:
        n = len(data.positions)
        if n <= max(self.arm_indices):
            self._warn_once(
                "short", f"{self.topics.arm_feedback} has {n} positions; need index {max(self.arm_indices)}"
            )
            return
        if n != P.N_ARM_JOINTS:
            self._warn_once(
                "len",
                f"{self.topics.arm_feedback} has {n} positions (names {data.names}); using indices "
                f"{self.arm_indices}. Verify on the robot which entries are the 6 arm joints (--arm-indices).",
            )
        q = [data.positions[i] for i in self.arm_indices]
        with self._lock:
            self._arm = JointStateData(data.names, q, data.stamp)
            self._state_counter += 1
            self._state_cmd_seq = self._cmd_seq

    def _on_gripper_feedback(self, data: JointStateData) -> None:
        if not data.positions:
            self._warn_once("grip", f"{self.topics.gripper_feedback} message without positions ignored")
            return
        with self._lock:
            self._gripper = data.positions[0]

    def _on_image(self, camera: str, image: ImageData) -> None:
        with self._lock:
            previous = self._frames.get(camera)
            self._frames[camera] = Frame(image, (previous.counter + 1) if previous else 1)

    def _on_teleop_arm(self, data: JointStateData) -> None:
        if len(data.positions) < P.N_ARM_JOINTS:
            self._warn_once("tarm", f"{self.topics.arm_target} has {len(data.positions)} positions; ignored")
            return
        with self._lock:
            self._teleop_arm = JointStateData(data.names, data.positions[: P.N_ARM_JOINTS], data.stamp)
            self._teleop_counter += 1

    def _on_teleop_gripper(self, data: JointStateData) -> None:
        if data.positions:
            with self._lock:
                self._teleop_gripper = data.positions[0]

    # ---- Backend API ----
    def start(self) -> None:
        a = self.adapter
        a.start("lerobot_fbwm_bridge")
        a.subscribe_joint_state(self.topics.arm_feedback, self._on_arm_feedback)
        a.subscribe_joint_state(self.topics.gripper_feedback, self._on_gripper_feedback)
        for camera, topic in self.topics.cameras.items():
            a.subscribe_compressed_image(topic, lambda img, cam=camera: self._on_image(cam, img))
        if self.mode == P.MODE_COMMAND:
            self._publish_arm = a.joint_state_publisher(self.topics.arm_target)
            self._publish_gripper = a.joint_state_publisher(self.topics.gripper_target)
        else:  # passthrough: listen to the vendor teleop's targets, never publish
            a.subscribe_joint_state(self.topics.arm_target, self._on_teleop_arm)
            a.subscribe_joint_state(self.topics.gripper_target, self._on_teleop_gripper)
        a.spin_in_background()

    def stop(self) -> None:
        self.adapter.shutdown()

    def latest_state(self) -> ArmState | None:
        with self._lock:
            if self._arm is None or self._gripper is None:
                return None
            return ArmState(
                list(self._arm.positions),
                self._gripper,
                self._arm.stamp,
                self._state_counter,
                self._state_cmd_seq,
            )

    def latest_frame(self, camera: str) -> Frame | None:
        with self._lock:
            return self._frames.get(camera)

    def latest_teleop_target(self) -> Target | None:
        with self._lock:
            if self._teleop_arm is None or self._teleop_gripper is None:
                return None
            arm = self._teleop_arm
            return Target(list(arm.positions), self._teleop_gripper, arm.stamp, self._teleop_counter)

    def send_targets(self, q: list[float], gripper: float, cmd_seq: int) -> None:
        if self._publish_arm is None or self._publish_gripper is None:
            raise RuntimeError("the ROS backend is in passthrough mode and never publishes targets")
        velocity = [] if self.command_velocity is None else [self.command_velocity] * P.N_ARM_JOINTS
        self._publish_arm(ARM_JOINT_NAMES, list(q), velocity)
        self._publish_gripper([], [gripper], [])
        with self._lock:
            self._cmd_seq = cmd_seq


# ---- the server ------------------------------------------------------------------------------------


class EventLog:
    """``--event-log PATH``: one JSON object per line for every session, command, drop and hold, with the
    bridge's wall-clock time ``t``, for finding out after a fault what the arm was told and when.

    Lines are written as they happen (line-buffered), so a killed bridge loses nothing already logged.
    """

    def __init__(self, path: str | None) -> None:
        self._file = open(path, "a", buffering=1, encoding="utf-8") if path else None  # noqa: SIM115

    def write(self, event: str, **fields: Any) -> None:
        if self._file is not None:
            self._file.write(json.dumps({"event": event, "t": time.time(), **fields}) + "\n")

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


class InsecureBindError(ValueError):
    """A non-loopback bind without CURVE keys and without ``--insecure``."""


def is_loopback(host: str) -> bool:
    """Whether binding ``host`` exposes the sockets to this machine only."""
    if host in ("localhost", "lo"):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:  # "*", an interface name or a host name: reachable from elsewhere
        return False


def check_bind_security(bind: str, have_keys: bool, insecure: bool) -> None:
    """Refuse to expose an unauthenticated command socket to the network (raises ``InsecureBindError``)."""
    if is_loopback(bind) or have_keys or insecure:
        return
    raise InsecureBindError(
        f"refusing to bind {bind!r} without CURVE keys: anyone who can reach this robot's ports could then "
        "move the arm and read its cameras. Make keys with `lerobot-fbwm-bridge keys --out DIR` and start "
        "the bridge with --server-key DIR/robot/server.key_secret --allowed-clients DIR/robot/allowed_clients "
        "(docs/real_robot.md, Security); or keep the default --bind 127.0.0.1 (e.g. behind an SSH tunnel); "
        "or pass --insecure to accept an open arm on this network."
    )


@dataclass
class Session:
    """A client session (``sid``) on the command channel, from its ``hello``."""

    client: str
    control: bool  # whether it claims the arm (a LeRobot robot in command mode)
    max_age: float  # its maximum command age = its silence limit as the arm's holder
    last_seen: float  # monotonic time of its last message
    key: str | None = None  # its CURVE public key (z85), when authenticated


# What each failed handshake on the server side means (socket monitor events).
_MECHANISM_MISMATCH = getattr(zmq, "PROTOCOL_ERROR_ZMTP_MECHANISM_MISMATCH", 0x11000002)
_CRYPTOGRAPHIC = getattr(zmq, "PROTOCOL_ERROR_ZMTP_CRYPTOGRAPHIC", 0x11000001)


def _refused_connection_reason(event: int, value: int, curve: bool) -> str:
    if event == zmq.EVENT_HANDSHAKE_FAILED_AUTH:
        return "client key not in --allowed-clients"
    if event == zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL and value == _MECHANISM_MISMATCH:
        return "client without CURVE keys" if curve else "client uses CURVE keys, this bridge does not"
    if event == zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL and value == _CRYPTOGRAPHIC:
        return "client has a wrong server public key"
    # Without detail: mostly a wrong server public key, sometimes keys on one side only.
    return "handshake failed (a wrong server public key on the client, or keys on one side only)"


class BridgeServer:
    """Serves one backend over ZMQ: publishes state/images, executes commands and requests.

    Stale commands: ``command_timeout_s`` (``--command-timeout``), lowered per client session to the
    ``max_command_age_s`` its ``hello`` announces (the plugin's watchdog window), is both the oldest a
    command may be when it arrives (older ones, e.g. a backlog delivered after a network stall, are
    dropped and the arm holds) and the oldest the tracked target may get before the bridge holds the
    measured position. Ages are measured with ``protocol.CommandClock``, so the two clocks need not agree.

    Security: ``curve`` (``--server-key`` / ``--allowed-clients``) puts both sockets behind CURVE with a
    ``zmq.auth`` authenticator; without keys only a loopback ``bind`` is allowed, unless ``insecure``.
    One session holds the arm at a time (see ``protocol``); every target is refused when non-finite and
    clamped to the joint limits and ``max_relative_target`` of the measured position, as in the plugin.
    ``counts`` counts every refusal and clamp; each is written to the event log.
    """

    def __init__(
        self,
        backend: Backend,
        mode: str = P.MODE_COMMAND,
        bind: str = "127.0.0.1",
        state_port: int = P.DEFAULT_STATE_PORT,
        cmd_port: int = P.DEFAULT_CMD_PORT,
        command_timeout_s: float = 1.0,
        image_rate_hz: float = 30.0,
        event_log: str | None = None,
        curve: P.ServerKeys | None = None,
        insecure: bool = False,
        max_relative_target: float = P.DEFAULT_MAX_RELATIVE_TARGET,
        gripper_max: float = P.GRIPPER_MAX,
    ) -> None:
        if mode not in P.MODES:
            raise ValueError(f"mode must be one of {P.MODES}, got {mode!r}")
        if not command_timeout_s > 0:
            raise ValueError(f"--command-timeout must be > 0 s, got {command_timeout_s}")
        if not max_relative_target > 0 or not gripper_max > 0:
            raise ValueError("--max-relative-target and --gripper-max must be > 0")
        check_bind_security(bind, curve is not None, insecure)
        self.backend = backend
        self.mode = mode
        self.command_timeout_s = command_timeout_s
        self.max_relative_target = max_relative_target
        self.gripper_max = gripper_max
        self.curve = curve
        self._clock = P.CommandClock()
        self._sessions: dict[str, Session] = {}  # sender session -> what its hello said
        self._holder: str | None = None  # the session that holds the arm
        self.counts: dict[str, int] = {}
        self.events = EventLog(event_log)
        self.image_period_s = 1.0 / image_rate_hz if image_rate_hz > 0 else 0.0
        self._encoder = P.Encoder()
        self._order = P.OrderChecker()
        self._ctx = zmq.Context()
        self._auth: Any = None
        self._pub = self._ctx.socket(zmq.PUB)
        self._pub.setsockopt(zmq.SNDHWM, 10)  # a slow subscriber gets dropped frames, not a backlog
        self._pub.setsockopt(zmq.LINGER, 0)
        self._router = self._ctx.socket(zmq.ROUTER)
        self._router.setsockopt(zmq.LINGER, 0)
        if curve is not None:
            from zmq.auth.thread import ThreadAuthenticator

            # The authenticator answers the ZAP requests of both sockets: a client whose public key is not
            # in the directory completes no handshake, so it never gets a state nor has a message read.
            self._auth = ThreadAuthenticator(self._ctx, log=logging.getLogger("fbwm_bridge.auth"))
            self._auth.start()
            self._auth.configure_curve(domain="*", location=str(curve.allowed_clients))
            for sock in (self._pub, self._router):
                sock.curve_secretkey = curve.secret
                sock.curve_publickey = curve.public
                sock.curve_server = True
        # Refused connections (wrong or missing keys) are only visible to a socket monitor.
        failed = (
            zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL
            | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
            | zmq.EVENT_HANDSHAKE_FAILED_AUTH
        )
        self._monitors = {
            self._pub.get_monitor_socket(failed): "state",
            self._router.get_monitor_socket(failed): "command",
        }
        self._refusal_logged: dict[tuple[str, str], tuple[float, int]] = {}
        self._pub.bind(f"tcp://{bind}:{state_port}")
        self._router.bind(f"tcp://{bind}:{cmd_port}")
        self.endpoint = f"tcp://{bind}:{state_port}/{cmd_port}"
        self._published_state = 0
        self._published_frames: dict[str, tuple[int, float]] = {}
        self._published_teleop = 0
        # The tracked target: when it was sent (monotonic, on this clock) and how old it may get.
        self._target_sent: float | None = None
        self._target_max_age = command_timeout_s
        self._held = True  # nothing to hold before the first command
        security = "curve" if curve is not None else "none"
        self.events.write(
            "start",
            pid=os.getpid(),
            backend=backend.name,
            mode=mode,
            bind=bind,
            security=security,
            allowed_clients=len(curve.allowed) if curve else 0,
            max_relative_target=max_relative_target,
        )
        if curve is None and not is_loopback(bind):
            logger.warning(
                "\n%s\nINSECURE: the bridge listens on %s without CURVE keys (--insecure): anyone who can "
                "reach ports %d/%d can move the arm and read the cameras. Use --server-key and "
                "--allowed-clients (docs/real_robot.md, Security).\n%s",
                "!" * 100,
                bind,
                state_port,
                cmd_port,
                "!" * 100,
            )
            self.events.write("insecure", bind=bind, state_port=state_port, cmd_port=cmd_port)

    def _count(self, what: str) -> None:
        self.counts[what] = self.counts.get(what, 0) + 1

    # ---- replies ----
    def _reply(self, identity: bytes, msg_type: str, body: dict[str, Any]) -> None:
        self._router.send_multipart([identity, *self._encoder.encode(msg_type, body)])

    def _error(self, identity: bytes, reply_to: int | None, code: str, message: str) -> None:
        logger.warning("rejecting request %s: %s", reply_to, message)
        self._reply(identity, P.ERROR, {"reply_to": reply_to, "code": code, "message": message})

    def _refuse(self, identity: bytes, msg: P.Message | None, code: str, reason: str, message: str) -> None:
        """An error reply for something that could have moved the arm, counted and logged."""
        self._count(f"refused_{reason}")
        fields: dict[str, Any] = {"reason": reason, "message": message}
        if msg is not None:
            fields.update(sid=msg.sid, seq=msg.seq, type=msg.type)
        self.events.write("refused", **fields)
        self._error(identity, None if msg is None else msg.seq, code, message)

    # ---- the arm's holder: one operator at a time ----
    def _holder_silent_for(self, now: float) -> float | None:
        """How long the holder has been silent beyond its window (None: the holder is live, or none)."""
        holder = self._sessions.get(self._holder) if self._holder is not None else None
        if holder is None:
            return None
        silent = now - holder.last_seen
        return silent if silent > holder.max_age else None

    def _release(self, why: str) -> None:
        if self._holder is not None:
            session = self._sessions.get(self._holder)
            self.events.write(
                "release", sid=self._holder, client=session.client if session else None, why=why
            )
            logger.info("session %s gave up the arm (%s)", self._holder, why)
            self._holder = None

    def _claim(self, sid: str, now: float) -> bool:
        """Make ``sid`` the holder if it is, or the arm is free (or its holder fell silent); else False."""
        if self._holder == sid:
            return True
        if self._holder is not None and self._holder in self._sessions:
            silent = self._holder_silent_for(now)
            if silent is None:
                return False
            self._release(f"silent for {silent:.2f} s")
        elif self._holder is not None:
            self._release("session forgotten")
        session = self._sessions[sid]
        self._holder = sid
        self.events.write("claim", sid=sid, client=session.client, key=session.key)
        logger.info("session %s (%s) holds the arm", sid, session.client)
        return True

    def _busy_message(self, now: float) -> str:
        holder = self._sessions[self._holder]
        return (
            f"the arm is held by another session (client {holder.client!r}, session {self._holder}, last "
            f"message {now - holder.last_seen:.2f} s ago): one operator at a time. Stop that LeRobot process "
            f"(it gives the arm up when it disconnects), or wait until it has been silent for "
            f"{holder.max_age:.2f} s."
        )

    def _may_move_arm(self, identity: bytes, msg: P.Message, now: float) -> bool:
        """Whether ``msg`` (command, hold, reset) may act on the arm; refuses it otherwise."""
        session = self._sessions.get(msg.sid)
        if session is None:
            self._refuse(
                identity,
                msg,
                P.ERR_BAD_REQUEST,
                "no_hello",
                f"{msg.type!r} from session {msg.sid} before its hello: say hello first",
            )
            return False
        if self._holder == msg.sid:
            return True
        if session.control:
            if self._claim(msg.sid, now):
                return True
        elif self._holder is None or self._holder_silent_for(now) is not None:
            if msg.type == P.RESET:  # the sim's scripted expert resets a scene nobody else drives
                return True
            self._refuse(
                identity,
                msg,
                P.ERR_BAD_REQUEST,
                "no_control",
                f"session {msg.sid} said hello with control=false: it may not command the arm",
            )
            return False
        self._refuse(identity, msg, P.ERR_BUSY, "busy", self._busy_message(now))
        return False

    def _remember(self, sid: str, session: Session) -> None:
        self._sessions.pop(sid, None)
        self._sessions[sid] = session  # last: the dict stays in arrival order
        while len(self._sessions) > P.CommandClock.MAX_SENDERS:
            oldest = next(sid for sid in self._sessions if sid != self._holder)
            self._sessions.pop(oldest)

    # ---- requests ----
    def _handle(self, identity: bytes, frames: list[bytes], key: str | None = None) -> None:
        received, received_mono = time.time(), time.monotonic()
        try:
            msg = P.decode(frames)
            if self._order.check(msg):
                logger.info("new client session %s (first message: %s)", msg.sid, msg.type)
        except P.NonFiniteValueError as e:
            # Only a hand-made message can carry NaN/inf (the plugin's encoder refuses them): nothing is
            # sent, the arm keeps its target.
            self._refuse(identity, None, P.ERR_UNSAFE, "non_finite", f"refusing a non-finite value: {e}")
            return
        except P.ProtocolError as e:
            self._error(identity, None, P.ERR_BAD_REQUEST, f"{type(e).__name__}: {e}")
            return
        age = self._clock.age(msg, received)
        body = msg.body
        session = self._sessions.get(msg.sid)
        if msg.type == P.HELLO:
            self._hello(identity, msg, received_mono, key)
            return
        if session is not None:
            # When it was sent, not when it arrived: a backlog delivered after a stall does not show that
            # its sender is still there.
            session.last_seen = max(session.last_seen, received_mono - age)
        if msg.type in (P.COMMAND, P.HOLD):
            if self.mode != P.MODE_COMMAND:
                self._error(
                    identity,
                    msg.seq,
                    P.ERR_MODE,
                    "this bridge runs in passthrough mode: the robot's own teleoperation owns the arm, "
                    "commands from LeRobot are refused",
                )
                return
            if not self._may_move_arm(identity, msg, received_mono):
                return
            if msg.type == P.COMMAND:
                self._command(identity, msg, age, received_mono)
            else:
                self._hold("client asked to hold")
        elif msg.type == P.BYE:
            if self._holder == msg.sid:
                self._release("bye")
        elif msg.type == P.EXPERT:
            try:
                action = self.backend.expert_action()
            except UnsupportedRequest as e:
                self._error(identity, msg.seq, P.ERR_UNSUPPORTED, str(e))
                return
            self._reply(identity, P.EXPERT_ACTION, {"reply_to": msg.seq, **action})
        elif msg.type == P.RESET:
            if self.mode == P.MODE_COMMAND and not self._may_move_arm(identity, msg, received_mono):
                return
            try:
                self.backend.reset(body["seed"])
            except UnsupportedRequest as e:
                self._error(identity, msg.seq, P.ERR_UNSUPPORTED, str(e))
                return
            self._held = True
            self._reply(identity, P.ACK, {"reply_to": msg.seq})
        else:
            self._error(
                identity, msg.seq, P.ERR_BAD_REQUEST, f"{msg.type!r} is not a request a bridge serves"
            )

    def _hello(self, identity: bytes, msg: P.Message, now: float, key: str | None) -> None:
        body = msg.body
        if body["mode"] != self.mode:
            self._error(
                identity,
                msg.seq,
                P.ERR_MODE,
                f"client wants mode {body['mode']!r} but this bridge runs in mode {self.mode!r} "
                f"(restart it with --mode={body['mode']} or change --robot.mode)",
            )
            return
        max_age = min(self.command_timeout_s, body.get("max_command_age_s", self.command_timeout_s))
        control = self.mode == P.MODE_COMMAND and body.get("control", True)
        self._remember(msg.sid, Session(body["client"], control, max_age, now, key))
        if not control and self._holder == msg.sid:
            self._release("hello without control")
        if control and not self._claim(msg.sid, now):
            self._sessions[msg.sid].control = False  # refused: it must say hello again to claim
            self._refuse(identity, msg, P.ERR_BUSY, "busy", self._busy_message(now))
            return
        state = self.backend.latest_state()
        self.events.write(
            "hello", sid=msg.sid, client=body["client"], max_command_age_s=max_age, control=control, key=key
        )
        self._reply(
            identity,
            P.WELCOME,
            {
                "reply_to": msg.seq,
                "backend": self.backend.name,
                "mode": self.mode,
                "cameras": list(self.backend.cameras),
                "joint_names": list(ARM_JOINT_NAMES),
                "rate_hz": float(self.backend.rate_hz),
                "command_acks": True,
            },
        )
        logger.info("hello from %s (%s); state available: %s", body["client"], msg.sid, state is not None)

    def _command(self, identity: bytes, msg: P.Message, age: float, received_mono: float) -> None:
        session = self._sessions.get(msg.sid)
        max_age = session.max_age if session is not None else self.command_timeout_s
        if age > max_age:
            # A backlog after a stall: the plugin computed this target from a state that is long gone.
            self.events.write("command", sid=msg.sid, seq=msg.seq, age=age, applied=False)
            self._hold(f"dropped a command {age:.2f} s old")
            self._error(
                identity,
                msg.seq,
                P.ERR_STALE,
                f"command seq {msg.seq} arrived {age:.2f} s after it was sent (more than {max_age:.2f} s): "
                "not executed, the arm holds its measured position. The network or the bridge stalled.",
            )
            return
        # The plugin's limits again, on the robot: a client that is not the plugin gets them too.
        state = self.backend.latest_state()
        safe = P.clamp_target(
            msg.body["q"],
            msg.body["gripper"],
            None if state is None else state.q,
            self.max_relative_target,
            gripper_max=self.gripper_max,
        )
        clamped = []
        if safe.clipped_to_limits:
            clamped.append("joint_limits")
        if safe.capped_by_max_relative_target:
            clamped.append("max_relative_target")
        for what in clamped:
            self._count(f"clamped_{what}")
        if clamped:
            self.events.write(
                "clamp",
                sid=msg.sid,
                seq=msg.seq,
                by=clamped,
                requested={"q": msg.body["q"], "gripper": msg.body["gripper"]},
                applied={"q": safe.q, "gripper": safe.gripper},
            )
        self.backend.send_targets(safe.q, safe.gripper, msg.seq)
        self._target_sent, self._target_max_age = received_mono - age, max_age
        self._held = False
        self.events.write("command", sid=msg.sid, seq=msg.seq, age=age, applied=True, clamped=clamped)
        # The plugin records the frame of this command only once it has this: never a frame the arm did not get.
        self._reply(identity, P.ACK, {"reply_to": msg.seq})

    def _hold(self, why: str) -> None:
        if self.backend.hold():
            logger.info("holding the measured position (%s)", why)
            self.events.write("hold", why=why)
        self._held = True

    def _on_monitor(self, monitor: Any, socket_name: str) -> None:
        from zmq.utils.monitor import recv_monitor_message

        event = recv_monitor_message(monitor)
        reason = _refused_connection_reason(int(event["event"]), int(event["value"]), self.curve is not None)
        self._count("connections_refused")
        # A refused client retries every ~0.1 s: log the first refusal at once, then at most one line a
        # second per socket and reason, with the number of refusals since.
        now = time.monotonic()
        last, pending = self._refusal_logged.get((socket_name, reason), (-1e9, 0))
        if now - last < 1.0:
            self._refusal_logged[(socket_name, reason)] = (last, pending + 1)
            return
        self._refusal_logged[(socket_name, reason)] = (now, 0)
        logger.warning("refused a connection on the %s socket: %s", socket_name, reason)
        self.events.write("connection_refused", socket=socket_name, reason=reason, count=pending + 1)

    # ---- publishing ----
    def _publish(self) -> None:
        state = self.backend.latest_state()
        if state is not None and state.counter != self._published_state:
            self._published_state = state.counter
            body: dict[str, Any] = {
                "q": state.q,
                "gripper": state.gripper,
                "stamp": state.stamp,
                "cmd_seq": state.cmd_seq,
                "mode": self.mode,
            }
            teleop = self.backend.latest_teleop_target()
            if teleop is not None:
                body["teleop"] = {"q": teleop.q, "gripper": teleop.gripper, "stamp": teleop.stamp}
            self._send(P.STATE, body)
        now = time.monotonic()
        for camera in self.backend.cameras:
            frame = self.backend.latest_frame(camera)
            if frame is None:
                continue
            last_counter, last_time = self._published_frames.get(camera, (0, -1e9))
            if frame.counter == last_counter or now - last_time < self.image_period_s:
                continue
            self._published_frames[camera] = (frame.counter, now)
            img = frame.image
            self._send(P.IMAGE, {"camera": camera, "format": img.fmt, "stamp": img.stamp}, (img.data,))

    def _send(self, msg_type: str, body: dict[str, Any], blobs: tuple = ()) -> None:
        # No room at a slow subscriber: drop, the next sample supersedes it.
        with contextlib.suppress(zmq.Again):
            self._pub.send_multipart(self._encoder.encode(msg_type, body, blobs), zmq.NOBLOCK)

    def _target_expires_in(self) -> float | None:
        """Seconds until the tracked target is too old to track (None: nothing is tracked)."""
        if self._held or self._target_sent is None:
            return None
        return self._target_sent + self._target_max_age - time.monotonic()

    def _check_command_watchdog(self) -> None:
        # The plugin stopped commanding (crashed, network cut): hold instead of tracking a stale target.
        expires_in = self._target_expires_in()
        if expires_in is not None and expires_in < 0:
            self._hold(f"no fresh command: the target is older than {self._target_max_age:.2f} s")

    def serve(self, stop: threading.Event, duration_s: float | None = None) -> None:
        """Run until ``stop`` is set (or ``duration_s`` has passed)."""
        poller = zmq.Poller()
        poller.register(self._router, zmq.POLLIN)
        for monitor in self._monitors:
            poller.register(monitor, zmq.POLLIN)
        deadline = None if duration_s is None else time.monotonic() + duration_s
        logger.info(
            "bridge (%s backend, %s mode) serving on %s, %s",
            self.backend.name,
            self.mode,
            self.endpoint,
            f"CURVE, {len(self.curve.allowed)} allowed client key(s)" if self.curve else "no encryption",
        )
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            # Before the tick: after a stall the backend must not advance once more on a stale target.
            self._check_command_watchdog()
            wait_s = self.backend.tick()
            self._publish()
            # Sleep until the backend's next tick (ROS: 5 ms, to pick up callbacks' fresh data), a request,
            # or the moment the tracked target gets too old.
            expires_in = self._target_expires_in()
            if expires_in is not None:
                wait_s = min(wait_s, expires_in + 0.001)
            events = dict(poller.poll(timeout=max(0.0, wait_s) * 1000.0))
            while events:
                if self._router in events:
                    self._handle(*self._split(self._router.recv_multipart(copy=False)))
                for monitor, name in self._monitors.items():
                    if monitor in events:
                        self._on_monitor(monitor, name)
                events = dict(poller.poll(timeout=0))

    def _split(self, frames: list[zmq.Frame]) -> tuple[bytes, list[bytes], str | None]:
        """(routing identity, message frames, the sender's CURVE public key in z85 or None)."""
        key = None
        if self.curve is not None and len(frames) > 1:
            with contextlib.suppress(zmq.ZMQError, KeyError):
                key = frames[1].get("User-Id") or None  # set by the authenticator: the client's key
        return frames[0].bytes, [f.bytes for f in frames[1:]], key

    def close(self) -> None:
        if self.mode == P.MODE_COMMAND and not self._held:
            self._hold("bridge shutting down")
        self.events.write("stop", counts=dict(self.counts))
        self.events.close()
        for sock in (self._pub, self._router):
            with contextlib.suppress(zmq.ZMQError):
                sock.disable_monitor()
        for monitor in self._monitors:
            monitor.close(linger=0)
        self._pub.close()
        self._router.close()
        if self._auth is not None:
            self._auth.stop()
        self._ctx.term()


# ---- connection check client -----------------------------------------------------------------------


def check_bridge(
    host: str,
    state_port: int,
    cmd_port: int,
    mode: str,
    seconds: float = 2.0,
    keys: P.ClientKeys | None = None,
) -> dict[str, Any]:
    """Say hello to a bridge, listen for ``seconds`` and report rates; raises TimeoutError if silent.

    The hello says ``control: false``: a check never takes the arm from the operator.
    """
    ctx = zmq.Context()
    enc = P.Encoder()
    dealer = ctx.socket(zmq.DEALER)
    sub = ctx.socket(zmq.SUB)
    for s in (dealer, sub):
        s.setsockopt(zmq.LINGER, 0)
        if keys is not None:
            keys.apply(s)
    watch = P.HandshakeWatch(dealer)
    endpoint = f"tcp://{host}:{cmd_port}"
    try:
        dealer.connect(endpoint)
        sub.setsockopt(zmq.SUBSCRIBE, b"")
        sub.connect(f"tcp://{host}:{state_port}")
        try:
            # Without a connected peer a DEALER blocks on send: a refused handshake can drop the pipe first.
            dealer.send_multipart(
                enc.encode(P.HELLO, {"client": "check", "mode": mode, "control": False}), zmq.NOBLOCK
            )
            sent = True
        except zmq.Again:
            sent = False
        if not sent or not dealer.poll(timeout=int(seconds * 1000)):
            problem = watch.problem(endpoint, keys, gave_up=True)
            if problem:
                raise ConnectionRefusedError(problem)
            raise TimeoutError(
                f"no reply from {endpoint} within {seconds} s: is the bridge running, "
                "are host/ports right (it binds 127.0.0.1 unless started with --bind and keys), "
                "does a firewall block them?"
            )
        reply = P.decode(dealer.recv_multipart())
        if reply.type == P.ERROR:
            raise RuntimeError(f"bridge refused hello: {reply.body['message']}")
        counts: dict[str, int] = {}
        sizes: dict[str, int] = {}
        last_state: dict[str, Any] = {}
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if not sub.poll(timeout=100):
                continue
            msg = P.decode(sub.recv_multipart())
            key = msg.type if msg.type != P.IMAGE else f"image/{msg.body['camera']}"
            counts[key] = counts.get(key, 0) + 1
            if msg.type == P.IMAGE:
                sizes[msg.body["camera"]] = len(msg.blobs[0])
            elif msg.type == P.STATE:
                last_state = msg.body
        return {
            "welcome": reply.body,
            "rates_hz": {k: v / seconds for k, v in counts.items()},
            "image_bytes": sizes,
            "last_state": last_state,
        }
    finally:
        watch.close()
        dealer.close()
        sub.close()
        ctx.term()


# ---- CLI ---------------------------------------------------------------------------------------------


def _camera_topics(specs: list[str] | None) -> dict[str, str]:
    if not specs:
        return dict(DEFAULT_CAMERA_TOPICS)
    topics: dict[str, str] = {}
    for spec in specs:
        name, sep, topic = spec.partition("=")
        if not sep or not name or not topic:
            raise SystemExit(f"--camera expects NAME=TOPIC, got {spec!r}")
        topics[name] = topic
    return topics


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter
    )
    p.add_argument("--backend", choices=["ros2", "ros1", "sim"], default="ros2")
    p.add_argument("--mode", choices=list(P.MODES), default=P.MODE_COMMAND)
    p.add_argument(
        "--bind",
        default="127.0.0.1",
        help="interface to bind (default loopback only); any other needs --server-key/--allowed-clients\n"
        "or --insecure",
    )
    p.add_argument(
        "--server-key",
        metavar="FILE",
        help="CURVE: this bridge's secret key (DIR/robot/server.key_secret from `keys --out DIR`)",
    )
    p.add_argument(
        "--allowed-clients",
        metavar="DIR",
        help="CURVE: directory of the client public keys (*.key) allowed to connect",
    )
    p.add_argument(
        "--insecure",
        action="store_true",
        help="allow a non-loopback --bind without keys: anyone on the network can move the arm",
    )
    p.add_argument(
        "--max-relative-target",
        type=float,
        default=P.DEFAULT_MAX_RELATIVE_TARGET,
        help="cap |target - measured| per joint and command (rad), as the plugin's\n"
        "--robot.max_relative_target; targets are also clamped to the URDF joint limits",
    )
    p.add_argument(
        "--gripper-max",
        type=float,
        default=P.GRIPPER_MAX,
        help="clamp gripper targets to 0..this (the robot's units; = --robot.gripper_raw_max)",
    )
    p.add_argument("--state-port", type=int, default=P.DEFAULT_STATE_PORT)
    p.add_argument("--cmd-port", type=int, default=P.DEFAULT_CMD_PORT)
    p.add_argument(
        "--command-timeout",
        type=float,
        default=1.0,
        help="hold once the target is this old (s), and drop commands that arrive older; the plugin's\n"
        "--robot.watchdog_timeout_s lowers it for its session",
    )
    p.add_argument(
        "--event-log", metavar="PATH", help="append every session, command and hold to PATH (JSON lines)"
    )
    p.add_argument(
        "--image-rate", type=float, default=30.0, help="max images/s forwarded per camera (0: all)"
    )
    p.add_argument("--camera", action="append", metavar="NAME=TOPIC", help="camera topics (repeatable)")
    p.add_argument("--no-cameras", action="store_true", help="forward no images (state-only)")
    p.add_argument("--arm-indices", default="0,1,2,3,4,5", help="which feedback positions are joints 1-6")
    p.add_argument("--command-velocity", type=float, default=None, help="fill JointState.velocity (rad/s)")
    p.add_argument("--sim-image-size", default="96x96", help="sim backend: HxW of rendered images")
    p.add_argument("--sim-seed", type=int, default=0)
    p.add_argument(
        "--sim-joint-noise", type=float, default=0.0, help="sim backend: initial joint noise (rad)"
    )
    p.add_argument(
        "--sim-rate", type=float, default=None, help="sim backend: ticks/s (default: its control rate)"
    )
    p.add_argument("--duration", type=float, default=None, help="exit after this many seconds")
    p.add_argument("--check", metavar="HOST", help="do not serve: check the bridge running at HOST")
    p.add_argument(
        "--server-public-key",
        metavar="FILE",
        help=f"--check: the bridge's public key (DIR/pc/server.key; default ${P.ENV_SERVER_PUBLIC_KEY})",
    )
    p.add_argument(
        "--client-key",
        metavar="FILE",
        help=f"--check: this PC's secret key (DIR/pc/client.key_secret; default ${P.ENV_CLIENT_KEY})",
    )
    p.add_argument("--log-level", default="INFO")
    return p


def make_backend(args: argparse.Namespace) -> Backend:
    cameras = {} if args.no_cameras else _camera_topics(args.camera)
    if args.backend == "sim":
        try:  # full lerobot_fbwm install only; never needed on the robot
            from lerobot_fbwm.robot.sim_backend import SimBackend
        except ImportError as e:
            raise ImportError(
                f"--backend=sim needs the lerobot_fbwm package with mujoco installed ({e})"
            ) from e
        h, _, w = args.sim_image_size.partition("x")
        size = None if args.no_cameras else (int(h), int(w or h))
        return SimBackend(args.mode, size, list(cameras), args.sim_seed, args.sim_joint_noise, args.sim_rate)
    adapter: RosAdapter = Ros2Adapter() if args.backend == "ros2" else Ros1Adapter()
    indices = [int(i) for i in args.arm_indices.split(",")]
    topics = RosTopics(cameras=cameras)
    return RosBackend(adapter, args.mode, topics, indices, args.command_velocity, name=args.backend)


def build_keys_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="lerobot-fbwm-bridge keys",
        description="Write a CURVE server keypair and a client keypair (zmq.auth certificate files): "
        "DIR/robot/ goes to the robot (--server-key, --allowed-clients), DIR/pc/ stays on the LeRobot PC "
        "(--robot.server_public_key, --robot.client_key).",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="where to write the keys")
    p.add_argument(
        "--client", default="client", metavar="NAME", help="client key name (run again to add a PC)"
    )
    return p


def keys_main(argv: list[str]) -> int:
    """``lerobot-fbwm-bridge keys --out DIR``: make the keys and say which file goes where."""
    args = build_keys_parser().parse_args(argv)
    try:
        files = P.write_keys(args.out, args.client)
    except FileExistsError as e:
        raise SystemExit(f"lerobot-fbwm-bridge keys: {e}") from e
    print(
        f"on the robot (copy {files.server_secret.parent}/ there, keep it private):\n"
        f"  bridge.py ... --server-key {files.server_secret} --allowed-clients {files.allowed_clients}\n"
        f"on the LeRobot PC (keep {files.client_secret.name} private):\n"
        f"  --robot.server_public_key={files.server_public} --robot.client_key={files.client_secret}"
    )
    return 0


def server_keys(args: argparse.Namespace) -> P.ServerKeys | None:
    """``--server-key`` + ``--allowed-clients`` (both or neither), checked before anything is bound."""
    if (args.server_key is None) != (args.allowed_clients is None):
        raise SystemExit("--server-key and --allowed-clients go together (CURVE needs both)")
    if args.server_key is None:
        return None
    if not zmq.has("curve"):
        raise SystemExit(
            "this pyzmq/libzmq has no CURVE support: `python3 -m pip install --user 'pyzmq>=25'`"
        )
    try:
        return P.load_server_keys(args.server_key, args.allowed_clients)
    except P.KeyFileError as e:
        raise SystemExit(f"bridge: {e}") from e


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["keys"]:
        return keys_main(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if args.check:
        options = ("--server-public-key", "--client-key")
        try:
            keys = P.client_keys_from(args.server_public_key, args.client_key, options)
        except P.KeyFileError as e:
            parser.error(str(e))
        report = check_bridge(args.check, args.state_port, args.cmd_port, args.mode, keys=keys)
        for key, value in report.items():
            print(f"{key}: {value}")
        return 0
    # Before the backend starts and anything is bound: a bridge that would expose the arm does not start.
    curve = server_keys(args)
    try:
        check_bind_security(args.bind, curve is not None, args.insecure)
    except InsecureBindError as e:
        parser.error(str(e))
    backend = make_backend(args)
    stop = threading.Event()
    # SIGTERM (systemd, kill) and SIGINT both stop the loop so the arm is held before exiting.
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    backend.start()
    server = None
    try:
        server = BridgeServer(
            backend,
            args.mode,
            args.bind,
            args.state_port,
            args.cmd_port,
            args.command_timeout,
            args.image_rate,
            args.event_log,
            curve=curve,
            insecure=args.insecure,
            max_relative_target=args.max_relative_target,
            gripper_max=args.gripper_max,
        )
        server.serve(stop, args.duration)
    finally:
        if server is not None:
            server.close()
        backend.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
