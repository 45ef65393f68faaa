"""Simulated envs with the paper's OOD start protocol, their LeRobot configs and scripted experts.

Importing this package registers, without importing mujoco or gymnasium-robotics (they load when an
env is built):

* gymnasium ids ``lerobot_fbwm/R1LitePickPlace-v0``, ``lerobot_fbwm/R1LiteTwoStage-v0``,
  ``lerobot_fbwm/FetchPickAndPlace-v4``, ``lerobot_fbwm/FetchPush-v4`` and
  ``lerobot_fbwm/MetaWorld-v3`` (any MetaWorld v3 task, ``task=`` its name);
* LeRobot env configs ``--env.type=r1lite_sim``, ``--env.type=fetch_ood`` and
  ``--env.type=metaworld_ood`` (MetaWorld itself is the optional ``[metaworld]`` extra).
"""

from lerobot_fbwm.sim.envs.configs import FetchOODEnvConfig, MetaWorldOODEnvConfig, R1LiteSimEnvConfig
from lerobot_fbwm.sim.envs.spec import register_gym_envs

register_gym_envs()

__all__ = ["FetchOODEnvConfig", "MetaWorldOODEnvConfig", "R1LiteSimEnvConfig"]
