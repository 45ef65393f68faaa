"""The ``r1lite_follower`` robot (Galaxea R1 Lite right arm + gripper) and its robot-side bridge.

Importing this package only registers the config (no zmq, mujoco or ROS import). LeRobot's
``make_robot_from_config`` then finds the device class ``R1LiteFollower`` in
``lerobot_fbwm.robot.r1lite_follower`` (the config module name without ``config_``).
"""

from lerobot_fbwm.robot.config_r1lite_follower import R1LiteCameraConfig, R1LiteFollowerConfig

__all__ = ["R1LiteCameraConfig", "R1LiteFollowerConfig"]
