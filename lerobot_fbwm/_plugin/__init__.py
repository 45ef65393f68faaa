"""Discovery shim: LeRobot imports the module named like the distribution (`lerobot_policy_fbwm`)."""

import lerobot_fbwm  # noqa: F401  (registers the policy, envs, robots and teleoperators)
from lerobot_fbwm import *  # noqa: F403
