"""Which expert frame the energy pulls toward: the goal of the retrieved frame against the episode's own.

E_ctrl pulls the predicted latent toward its retrieved expert frame (expert_memory.py). On a task whose
goal is drawn per episode, the nearest frame over the whole memory (``expert_retrieval=latent``, the
paper's) may belong to a demo of another goal; ``context`` retrieval searches the demos nearest in
episode context instead. ``goal_mismatch`` measures it on latents a policy visited, and
``retrieval_goal_errors`` along Base's unguided rollouts, per retrieval.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lerobot_fbwm.sim.rollouts import PolicyEvaluator, episode_latents

# A Fetch goal counts as reached within 5 cm (gymnasium-robotics' distance_threshold).
GOAL_REACHED_M = 0.05
# Environment-state entries that place the episode's goal: Fetch's target, r1lite's pads.
GOAL_PREFIXES = ("goal_", "pad")


def goal_layout(env_config: Any, demos: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray] | None:
    """The latent dimensions of the episode's goal on a state task (ψ = [state, environment state]), and
    half the demos' range of each in metres (MIN_MAX units -> metres); None without a goal."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    names = env_config.vector_names()
    goals = [i for i, name in enumerate(names.get("environment_state", [])) if name.startswith(GOAL_PREFIXES)]
    if not goals or env_config.obs_type != "state":
        return None
    stats = LeRobotDatasetMetadata(demos["repo_id"], root=demos["root"]).stats[
        "observation.environment_state"
    ]
    half_range = (np.asarray(stats["max"]) - np.asarray(stats["min"]))[goals] / 2
    return len(names["agent_pos"]) + np.asarray(goals), half_range


def goal_mismatch(
    latents: torch.Tensor,
    memory: Any,
    dims: np.ndarray,
    half_range: np.ndarray,
    demos: torch.Tensor | None = None,
) -> dict[str, Any]:
    """Per visited latent: the distance in metres between its goal and the goal of the expert frame the
    energy retrieves for it (over the whole memory, or over ``demos`` (N, K) per latent: context
    retrieval), and the same for the demo frame whose goal is closest."""
    with torch.no_grad():
        _, nearest = memory.nearest(latents.to(memory.latents.device), demos)
    index = torch.as_tensor(dims)
    scale = torch.as_tensor(half_range, dtype=torch.float64)
    goal = latents[:, index].double().cpu() * scale
    nearest_goal = nearest[:, index].double().cpu() * scale
    expert_goals = memory.latents[:, index].double().cpu() * scale
    gap = (goal - nearest_goal).norm(dim=-1)
    closest = torch.cdist(goal, expert_goals).min(dim=1).values
    return {
        "latents": int(len(gap)),
        "nearest_frame_goal_distance_m": float(gap.mean()),
        "nearest_frame_goal_distance_median_m": float(gap.median()),
        "nearest_frame_other_goal_share": float((gap > GOAL_REACHED_M).double().mean()),
        "closest_demo_goal_distance_m": float(closest.mean()),
        "goal_dims": [int(d) for d in dims],
    }


def retrieval_goal_errors(
    checkpoint: Path,
    env_config: Any,
    demos: Mapping[str, Any],
    seeds: list[int],
    batch_size: int,
    retrievals: list[str],
) -> dict[str, Any] | None:
    """``goal_mismatch`` of the latents Base visits on ``seeds`` (unguided rollouts of ``checkpoint``),
    per expert retrieval in ``retrievals``; None on a task without a goal in its state."""
    goals = goal_layout(env_config, demos)
    if goals is None:
        return None
    evaluator = PolicyEvaluator(checkpoint, {"eval": env_config}, batch_size)
    policy, chunk = evaluator.policy, evaluator.policy.config.n_action_steps
    memory = policy.expert_memory
    visited, episode_demos = [], []
    try:
        if "context" in retrievals and not memory.has_context:
            raise ValueError(
                f"{checkpoint}: its expert memory holds no episode contexts for context retrieval."
            )
        policy.configure_guidance(guidance="off")
        for batch_seeds, _, last_step in evaluator.rollout_batches("eval", seeds):
            history = policy.observer.history
            for b in range(len(batch_seeds)):
                latents = episode_latents(history, b, int(last_step[b]), chunk)
                visited.append(latents)
                if "context" in retrievals:
                    # The demos of the episode's context, from its first latent (guidance.FeedbackGuide).
                    found = memory.nearest_demos(latents[:1], policy.config.context_demos)
                    episode_demos.append(found.expand(len(latents), -1))
    finally:
        evaluator.close()
    every = torch.cat(visited)
    return {
        "episodes": len(seeds),
        "context_demos": policy.config.context_demos,
        "context_source": memory.metadata.get("context_source"),
        **{
            retrieval: goal_mismatch(
                every, memory, *goals, torch.cat(episode_demos) if retrieval == "context" else None
            )
            for retrieval in retrievals
        },
    }
