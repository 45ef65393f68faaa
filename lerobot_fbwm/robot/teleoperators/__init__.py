"""Teleoperators for the R1 Lite: ``r1lite_scripted`` (sim expert) and ``r1lite_passthrough``.

Importing this package only registers the configs; LeRobot's ``make_teleoperator_from_config`` finds
the device classes in ``lerobot_fbwm.robot.teleoperators.r1lite`` (the config module name without ``config_``).
"""

from lerobot_fbwm.robot.teleoperators.config_r1lite import R1LitePassthroughConfig, R1LiteScriptedConfig

__all__ = ["R1LitePassthroughConfig", "R1LiteScriptedConfig"]
