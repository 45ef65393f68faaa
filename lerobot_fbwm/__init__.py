"""lerobot_fbwm: a LeRobot plugin that guides a diffusion policy with a feedback world model.

Importing this package registers, with LeRobot's registries:
- the policy type ``fbwm`` (``--policy.type=fbwm``),
- the simulated envs ``r1lite_sim`` and ``fetch_ood`` (``--env.type=...``),
- the robot ``r1lite_follower`` and the teleoperators ``r1lite_scripted`` / ``r1lite_passthrough``,
- the processor step ``fbwm_clamp_normalized_inputs`` that saved fbwm pipelines name.
"""

from lerobot_fbwm import envs, processor_fbwm, robots, teleoperators  # noqa: F401  (registration side effects)
from lerobot_fbwm.configuration_fbwm import FeedbackGuidedDiffusionConfig

__all__ = ["FeedbackGuidedDiffusionConfig", "FeedbackGuidedDiffusionPolicy"]
__version__ = "0.1.0"


def __getattr__(name: str):
    # The policy class pulls in torch/diffusers; load it on first use only.
    if name == "FeedbackGuidedDiffusionPolicy":
        from lerobot_fbwm.modeling_fbwm import FeedbackGuidedDiffusionPolicy

        return FeedbackGuidedDiffusionPolicy
    raise AttributeError(name)
