"""The bridge's ROS side against fake ROS 2 (rclpy) and ROS 1 (rospy) layers: topics, messages, modes."""

from __future__ import annotations

import io
import logging
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest
from PIL import Image

from lerobot_fbwm.robot import R1LiteCameraConfig, R1LiteFollowerConfig
from lerobot_fbwm.robot import protocol as P
from lerobot_fbwm.robot.bridge import (
    ARM_JOINT_NAMES,
    TOPIC_ARM_FEEDBACK,
    TOPIC_ARM_TARGET,
    TOPIC_GRIPPER_FEEDBACK,
    TOPIC_GRIPPER_TARGET,
    BridgeServer,
    Ros1Adapter,
    Ros2Adapter,
    RosBackend,
    RosTopics,
)
from lerobot_fbwm.robot.loopback import free_port
from lerobot_fbwm.robot.r1lite_follower import R1LiteFollower
from lerobot_fbwm.robot.safety import ACTION_KEYS, target_to_action

HEAD_TOPIC = "/hdas/camera_head/left_raw/image_raw_color/compressed"


# ---- a fake ROS 2 --------------------------------------------------------------------------------------
class Stamp2:
    def __init__(self, t: float = 0.0) -> None:
        self.sec, self.nanosec = int(t), int(round((t - int(t)) * 1e9))


class JointState:
    def __init__(self, positions=(), names=(), stamp=None) -> None:
        self.header = SimpleNamespace(stamp=stamp if stamp is not None else Stamp2())
        self.name, self.position, self.velocity, self.effort = list(names), list(positions), [], []


class CompressedImage:
    def __init__(self, data: bytes = b"", fmt: str = "jpeg", stamp=None) -> None:
        self.header = SimpleNamespace(stamp=stamp if stamp is not None else Stamp2())
        self.format, self.data = fmt, data


class Publisher:
    def __init__(self, topic: str) -> None:
        self.topic, self.published = topic, []

    def publish(self, msg) -> None:
        self.published.append(msg)


class Node:
    def __init__(self, name: str) -> None:
        self.name, self.subscriptions, self.publishers, self.destroyed = name, {}, {}, False

    def create_subscription(self, msg_type, topic, callback, qos):
        self.subscriptions[topic] = (msg_type, callback, qos)

    def create_publisher(self, msg_type, topic, depth):
        self.publishers[topic] = Publisher(topic)
        return self.publishers[topic]

    def get_clock(self):
        return SimpleNamespace(now=lambda: SimpleNamespace(to_msg=lambda: Stamp2(time.time())))

    def destroy_node(self) -> None:
        self.destroyed = True


class Executor:
    def __init__(self) -> None:
        self.nodes, self._stop = [], threading.Event()

    def add_node(self, node) -> None:
        self.nodes.append(node)

    def spin(self) -> None:
        self._stop.wait(5)

    def shutdown(self) -> None:
        self._stop.set()


class FakeRclpy:
    def __init__(self) -> None:
        self.node: Node | None = None
        self.calls: list[str] = []

    def init(self, args=None) -> None:
        self.calls.append("init")

    def create_node(self, name: str) -> Node:
        self.node = Node(name)
        return self.node

    def shutdown(self) -> None:
        self.calls.append("shutdown")


def ros2_adapter() -> tuple[Ros2Adapter, FakeRclpy]:
    rclpy = FakeRclpy()
    adapter = Ros2Adapter(
        rclpy=rclpy,
        qos=SimpleNamespace(qos_profile_sensor_data="SENSOR_DATA"),
        executors=SimpleNamespace(SingleThreadedExecutor=Executor),
        sensor_msgs=SimpleNamespace(JointState=JointState, CompressedImage=CompressedImage),
    )
    return adapter, rclpy


def _deliver(node: Node, topic: str, msg) -> None:
    node.subscriptions[topic][1](msg)


def _jpeg(color=(10, 200, 10)) -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", (128, 72), color).save(buf, format="JPEG")
    return buf.getvalue()


def test_ros2_command_mode_topics_and_messages(caplog):
    adapter, rclpy = ros2_adapter()
    backend = RosBackend(adapter, P.MODE_COMMAND, RosTopics(cameras={"head": HEAD_TOPIC}))
    backend.start()
    node = rclpy.node
    assert set(node.subscriptions) == {TOPIC_ARM_FEEDBACK, TOPIC_GRIPPER_FEEDBACK, HEAD_TOPIC}
    assert {q for _, _, q in node.subscriptions.values()} == {"SENSOR_DATA"}
    assert set(node.publishers) == {TOPIC_ARM_TARGET, TOPIC_GRIPPER_TARGET}
    assert backend.latest_state() is None  # needs both arm and gripper feedback

    with caplog.at_level(logging.WARNING, logger="fbwm_bridge"):
        _deliver(
            node, TOPIC_ARM_FEEDBACK, JointState([0.1, 0.2, -0.3, 0.4, 0.5, 0.6, 0.07], stamp=Stamp2(100.25))
        )
    assert "has 7 positions" in caplog.text and "--arm-indices" in caplog.text
    _deliver(node, TOPIC_GRIPPER_FEEDBACK, JointState([55.0]))
    _deliver(node, HEAD_TOPIC, CompressedImage(bytearray(b"\xff\xd8jpegbytes"), stamp=Stamp2(100.3)))
    state = backend.latest_state()
    assert state.q == [0.1, 0.2, -0.3, 0.4, 0.5, 0.6] and state.gripper == 55.0
    assert state.stamp == pytest.approx(100.25) and state.counter == 1
    frame = backend.latest_frame("head")
    assert frame.image.data == b"\xff\xd8jpegbytes" and frame.image.fmt == "jpeg"

    backend.send_targets([0.0, 1.0, -1.0, 0.0, 0.5, -0.5], 30.0, cmd_seq=7)
    arm = node.publishers[TOPIC_ARM_TARGET].published[-1]
    grip = node.publishers[TOPIC_GRIPPER_TARGET].published[-1]
    assert (
        arm.name == ARM_JOINT_NAMES
        and arm.position == [0.0, 1.0, -1.0, 0.0, 0.5, -0.5]
        and arm.velocity == []
    )
    assert arm.header.stamp.sec > 0 and grip.position == [30.0]
    _deliver(node, TOPIC_ARM_FEEDBACK, JointState([0.0] * 6))
    assert backend.latest_state().cmd_seq == 7  # feedback after the command carries its seq
    assert backend.latest_state().stamp > 1e9  # unstamped feedback gets the receive time
    assert backend.hold() and node.publishers[TOPIC_ARM_TARGET].published[-1].position == [0.0] * 6

    backend.stop()
    assert node.destroyed and rclpy.calls == ["init", "shutdown"]


def test_ros2_passthrough_mode_listens_and_never_publishes():
    adapter, rclpy = ros2_adapter()
    backend = RosBackend(adapter, P.MODE_PASSTHROUGH, RosTopics(cameras={}))
    backend.start()
    node = rclpy.node
    assert node.publishers == {}
    assert {TOPIC_ARM_TARGET, TOPIC_GRIPPER_TARGET} <= set(node.subscriptions)
    _deliver(node, TOPIC_ARM_TARGET, JointState([0.3] * 6, ARM_JOINT_NAMES, Stamp2(5.0)))
    assert backend.latest_teleop_target() is None  # gripper target still missing
    _deliver(node, TOPIC_GRIPPER_TARGET, JointState([80.0]))
    target = backend.latest_teleop_target()
    assert target.q == [0.3] * 6 and target.gripper == 80.0 and target.stamp == 5.0
    with pytest.raises(RuntimeError, match="passthrough mode"):
        backend.send_targets([0.0] * 6, 0.0, 1)
    backend.stop()


def test_ros1_adapter():
    subscribers, publishers = {}, {}

    class Time:
        def __init__(self, t: float) -> None:
            self.t = t

        def to_sec(self) -> float:
            return self.t

        @staticmethod
        def now():
            return Time(time.time())

    def subscriber(topic, msg_type, callback, queue_size, **kwargs):
        subscribers[topic] = (msg_type, callback, queue_size)
        return SimpleNamespace(unregister=lambda: subscribers.pop(topic))

    def publisher(topic, msg_type, queue_size):
        publishers[topic] = Publisher(topic)
        return publishers[topic]

    calls = []
    rospy = SimpleNamespace(
        init_node=lambda name, **kw: calls.append(("init_node", name, kw["disable_signals"])),
        Subscriber=subscriber,
        Publisher=publisher,
        Time=Time,
        signal_shutdown=lambda why: calls.append(("shutdown", why)),
    )
    adapter = Ros1Adapter(
        rospy=rospy, sensor_msgs=SimpleNamespace(JointState=JointState, CompressedImage=CompressedImage)
    )
    backend = RosBackend(adapter, P.MODE_COMMAND, RosTopics(cameras={"head": HEAD_TOPIC}), name="ros1")
    backend.start()
    assert set(subscribers) == {TOPIC_ARM_FEEDBACK, TOPIC_GRIPPER_FEEDBACK, HEAD_TOPIC}
    assert all(q == 1 for _, _, q in subscribers.values())
    subscribers[TOPIC_ARM_FEEDBACK][1](JointState([0.5] * 6, stamp=Time(42.0)))
    subscribers[TOPIC_GRIPPER_FEEDBACK][1](JointState([10.0], stamp=Time(42.0)))
    subscribers[HEAD_TOPIC][1](CompressedImage(b"jpg", stamp=Time(42.1)))
    state = backend.latest_state()
    assert state.q == [0.5] * 6 and state.gripper == 10.0 and state.stamp == 42.0
    assert backend.latest_frame("head").image.stamp == 42.1
    backend.send_targets([0.1] * 6, 90.0, 3)
    assert publishers[TOPIC_ARM_TARGET].published[-1].position == [0.1] * 6
    assert publishers[TOPIC_GRIPPER_TARGET].published[-1].position == [90.0]
    backend.stop()
    assert (
        subscribers == {}
        and calls[0] == ("init_node", "lerobot_fbwm_bridge", True)
        and calls[-1][0] == "shutdown"
    )


def test_plugin_through_bridge_over_fake_ros2():
    """Plugin <-> ZMQ <-> BridgeServer <-> RosBackend <-> fake rclpy, with a feeder playing HDAS at 100 Hz."""
    adapter, rclpy = ros2_adapter()
    backend = RosBackend(
        adapter, P.MODE_COMMAND, RosTopics(cameras={"head": HEAD_TOPIC}), command_velocity=0.5
    )
    backend.start()
    node = rclpy.node
    state_port, cmd_port = free_port(), free_port()
    server = BridgeServer(backend, P.MODE_COMMAND, "127.0.0.1", state_port, cmd_port)
    stop = threading.Event()
    q = {"now": [0.0, 1.5, -1.5, 0.0, 0.0, 0.0]}
    jpeg = _jpeg()

    def hdas() -> None:
        while not stop.is_set():
            arm_targets = node.publishers[TOPIC_ARM_TARGET].published
            if arm_targets:
                q["now"] = list(arm_targets[-1].position)  # the arm tracks the last target instantly
            _deliver(node, TOPIC_ARM_FEEDBACK, JointState(q["now"], stamp=Stamp2(time.time())))
            _deliver(node, TOPIC_GRIPPER_FEEDBACK, JointState([70.0], stamp=Stamp2(time.time())))
            _deliver(node, HEAD_TOPIC, CompressedImage(jpeg, stamp=Stamp2(time.time())))
            time.sleep(0.01)

    threads = [
        threading.Thread(target=hdas, daemon=True),
        threading.Thread(target=server.serve, args=(stop, 30)),
    ]
    for t in threads:
        t.start()
    robot = R1LiteFollower(
        R1LiteFollowerConfig(
            state_port=state_port,
            cmd_port=cmd_port,
            cameras={"head": R1LiteCameraConfig(64, 36)},
            connect_timeout_s=5,
        )
    )
    try:
        robot.connect()
        obs = robot.get_observation()
        assert obs["head"].shape == (36, 64, 3) and obs["gripper.pos"] == 70.0
        assert np.abs(obs["head"].astype(int) - (10, 200, 10)).max() < 20
        target = np.array([0.1, 1.4, -1.4, 0.1, 0.1, 0.1])
        robot.send_action(target_to_action(target, 20.0))
        deadline = time.monotonic() + 3
        while time.monotonic() < deadline:
            obs = robot.get_observation()
            if np.allclose([obs[k] for k in ACTION_KEYS[:6]], target):
                break
            time.sleep(0.01)
        np.testing.assert_allclose([obs[k] for k in ACTION_KEYS[:6]], target)
        sent = node.publishers[TOPIC_ARM_TARGET].published[0]
        assert sent.velocity == [0.5] * 6 and node.publishers[TOPIC_GRIPPER_TARGET].published[0].position == [
            20.0
        ]
        robot.disconnect()
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=5)
        server.close()
        backend.stop()
