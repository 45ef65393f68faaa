"""Seeded closed-loop evaluation of an fbwm checkpoint under one method, with latent-MSE tracking.

Episodes run through LeRobot's own ``lerobot_eval.rollout`` (same preprocessing, inference mode and
``policy.reset()`` per batch as ``lerobot-eval``); after each batch the feedback observer's history
gives the open-loop and feedback-corrected one-step latent errors along the executed chunks.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lerobot_fbwm.modeling_fbwm import FeedbackGuidedDiffusionPolicy

# Method -> guidance overrides (docs/method.md, "Baselines and ablations"); the tuned lambda / tau_g / L / beta
# are merged in by the pipeline.
METHOD_GUIDANCE = {
    "base": {"guidance": "off"},
    "std_guidance": {"guidance": "open_loop", "action_aware_beta": 0.0},
    "feedback_wm": {"guidance": "feedback", "action_aware_beta": 0.0},
    "ours": {"guidance": "feedback"},
    # Rollout-data baselines (paper appendix): standard guidance with the rollout-enhanced world model,
    # and the retrained policies without guidance.
    "rollout_guidance": {"guidance": "open_loop", "action_aware_beta": 0.0},
    "mixed_bc": {"guidance": "off"},
    "filtered_bc": {"guidance": "off"},
}

# Trajectory entry -> observer history key of the predictions of z_{t+1}, one per executed chunk.
TRAJECTORY_PREDICTIONS = {
    "open_loop": "open_loop_prediction",  # one-step f(z_t, A_exec)
    "feedback": "feedback_prediction",  # one-step z_fb(A_exec)
    "open_loop_rollout": "open_loop_belief",  # z_ol_{t+1}, L = 0
    "feedback_rollout": "feedback_belief",  # z_bar_{t+1}
}


@dataclass
class EpisodeBatchResult:
    successes: list[bool] = field(default_factory=list)
    # Per episode, per chunk, valid steps only: the observer's latent MSEs (FeedbackObserver.
    # prediction_errors keys: one-step open_loop_mse / feedback_mse, accumulated *_rollout_mse).
    latent_mse: dict[str, list[np.ndarray]] = field(default_factory=dict)
    # First episode of the run: latents / predictions / residual norms per chunk (for the plots).
    trajectory: dict[str, list] | None = None


class PolicyEvaluator:
    """Holds one checkpoint, its processors and the ID / OOD vector envs; evaluates methods on seeds."""

    def __init__(self, checkpoint: Path, env_configs: dict[str, Any], batch_size: int):
        from lerobot.envs import make_env_pre_post_processors
        from lerobot.policies import make_pre_post_processors

        self.policy = FeedbackGuidedDiffusionPolicy.from_pretrained(checkpoint)
        self.policy.eval()
        self.preprocessor, self.postprocessor = make_pre_post_processors(
            policy_cfg=self.policy.config,
            pretrained_path=str(checkpoint),
            preprocessor_overrides={"device_processor": {"device": str(self.policy.config.device)}},
        )
        self.batch_size = batch_size
        self.env_configs = env_configs
        self.envs = {
            name: cfg.create_envs(n_envs=batch_size)[cfg.type][0] for name, cfg in env_configs.items()
        }
        self.env_processors = {
            name: make_env_pre_post_processors(env_cfg=cfg, policy_cfg=self.policy.config)
            for name, cfg in env_configs.items()
        }

    def close(self) -> None:
        for env in self.envs.values():
            env.close()

    def rollout_batches(self, setting: str, seeds: list[int], return_observations: bool = False):
        """Run ``seeds`` through LeRobot's ``rollout`` in env batches.

        Yields (batch seeds, rollout data, last step per episode); the final partial batch is padded
        with its last seed and the padding is not reported.
        """
        from lerobot.scripts.lerobot_eval import rollout

        env = self.envs[setting]
        env_pre, env_post = self.env_processors[setting]
        for start in range(0, len(seeds), self.batch_size):
            batch_seeds = seeds[start : start + self.batch_size]
            padded = batch_seeds + [batch_seeds[-1]] * (self.batch_size - len(batch_seeds))
            # Common random numbers: every method draws the same diffusion noise on the same starts, so
            # differences between methods come from the method, not from the sampler's RNG state.
            torch.manual_seed(batch_seeds[0])
            with torch.no_grad():
                data = rollout(
                    env,
                    self.policy,
                    env_pre,
                    env_post,
                    self.preprocessor,
                    self.postprocessor,
                    seeds=padded,
                    return_observations=return_observations,
                )
            done = data["done"].numpy()
            # Step whose action ended the episode (the last step if it never ended).
            last_step = np.where(done.any(axis=1), done.argmax(axis=1), done.shape[1] - 1)
            yield batch_seeds, data, last_step

    def evaluate(
        self, setting: str, seeds: list[int], guidance: dict[str, Any], keep_trajectory: bool = False
    ) -> EpisodeBatchResult:
        self.policy.configure_guidance(**guidance)
        result = EpisodeBatchResult()
        chunk = self.policy.config.n_action_steps
        for batch_seeds, data, last_step in self.rollout_batches(setting, seeds):
            history = self.policy.observer.history
            errors = self.policy.observer.prediction_errors()
            for b in range(len(batch_seeds)):
                result.successes.append(bool(data["success"][b, : last_step[b] + 1].any()))
                # Error k compares the prediction of chunk k with the latent observed at env step
                # (k + 1) * T_a; it is valid while that observation belongs to the same episode.
                valid = [(k + 1) * chunk <= last_step[b] for k in range(errors["open_loop_mse"].shape[0])]
                for key, per_step in errors.items():
                    result.latent_mse.setdefault(key, []).append(
                        per_step[:, b].numpy()[valid] if any(valid) else np.empty(0)
                    )
                if keep_trajectory and result.trajectory is None:
                    steps = 1 + sum(valid)
                    result.trajectory = {
                        "ground_truth": [z[b].tolist() for z in history["latent"][:steps]],
                        **{
                            name: [z[b].tolist() for z in history[key][: steps - 1]]
                            for name, key in TRAJECTORY_PREDICTIONS.items()
                        },
                        "residual_norms": [float(e[b]) for e in history["residual_norm"][:steps]],
                    }
        return result
