"""A learned success value V(z) on the policy's latent psi (docs/method.md, "Beyond the paper").

V(z_t) estimates the discounted success-to-go of the state z_t under the base policy:

    target(t) = gamma^ceil((T_s - t) / T_a)   for a frame t of an episode whose first success is at
                                              frame T_s (1 from T_s on), 0 for a failed episode

with gamma = ``value_discount`` per control step (one executed chunk of T_a actions). So V ranks a
state that leads to success above one that does not, and an earlier success above a later one: the
order the Monte-Carlo oracle ranks candidates by (bench/studies/oracle.py).

Labels follow LeRobot's convention: a per-frame ``next.success`` (the task is done after this frame's
action), as ``lerobot-fbwm-collect``, the bench's rollout recorder and ``lerobot-record`` with a success
key write it. A value is trained by ``lerobot-train`` with the policy (and, usually, the world model)
frozen, on demos plus the policy's own rollouts, failures included.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F

# LeRobot's per-frame success label (its reward classifier and HIL-SERL datasets use the ``next.*`` keys).
SUCCESS_KEY = "next.success"
SUCCESS_FEATURE = {SUCCESS_KEY: {"dtype": "bool", "shape": (1,), "names": None}}
RELIABILITY_BINS = 10


class SuccessValue(nn.Module):
    """V(z) in (0, 1): a small MLP on the per-frame latent, read through a sigmoid."""

    def __init__(self, latent_dim: int, width: int = 128, depth: int = 2):
        super().__init__()
        layers: list[nn.Module] = [nn.LayerNorm(latent_dim)]
        size = latent_dim
        for _ in range(depth):
            layers += [nn.Linear(size, width), nn.SiLU()]
            size = width
        layers.append(nn.Linear(size, 1))
        self.net = nn.Sequential(*layers)

    def logits(self, latent: Tensor) -> Tensor:
        """(..., D) -> (...) logits."""
        return self.net(latent).squeeze(-1)

    def forward(self, latent: Tensor) -> Tensor:
        return torch.sigmoid(self.logits(latent))


def success_labels(success: Any) -> np.ndarray:
    """A per-frame label column (bools, or (1,) arrays) as a flat bool array."""
    return np.asarray([bool(np.asarray(s).reshape(-1)[0]) for s in success], dtype=bool)


class EpisodeOutcomes:
    """Per episode of a dataset: the dataset-wide ``index`` of its first successful frame (-1: it never
    succeeds). lerobot-train's batches keep each sample's ``index`` and ``episode_index``."""

    def __init__(self, first_success: Tensor):
        self.first_success = first_success.long()

    @classmethod
    def from_columns(
        cls, episode_index: Sequence[int], index: Sequence[int], success: Sequence[Any]
    ) -> EpisodeOutcomes:
        episodes = np.asarray(episode_index, dtype=np.int64)
        frames = np.asarray(index, dtype=np.int64)
        labels = success_labels(success)
        first = np.full(int(episodes.max()) + 1 if len(episodes) else 0, -1, dtype=np.int64)
        for episode in np.unique(episodes[labels]):
            first[episode] = frames[(episodes == episode) & labels].min()
        return cls(torch.from_numpy(first))

    @classmethod
    def from_dataset(cls, repo_id: str, root: str | Path | None) -> EpisodeOutcomes:
        """Read the label column of a LeRobot dataset (a clear error where it has none)."""
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        dataset = LeRobotDataset(repo_id, root=root)
        if SUCCESS_KEY not in dataset.meta.features:
            raise ValueError(
                f"Training a success value needs a per-frame `{SUCCESS_KEY}` label in the dataset; "
                f"{repo_id} has the features {sorted(dataset.meta.features)}. Record rollouts with "
                "`lerobot-fbwm-collect`, the bench's recorder, or `lerobot-record` with a success key, or "
                "turn the value off (--policy.value_head=false)."
            )
        columns = dataset.hf_dataset.select_columns(["episode_index", "index", SUCCESS_KEY])
        return cls.from_columns(columns["episode_index"], columns["index"], columns[SUCCESS_KEY])

    @property
    def succeeded(self) -> Tensor:
        return self.first_success >= 0

    def targets(self, episode_index: Tensor, index: Tensor, discount: float, chunk: int) -> Tensor:
        """The success-to-go target of each (episode, frame ``index``) sample (the module docstring)."""
        first = self.first_success.to(episode_index.device)[episode_index.long()]
        to_go = (first - index.long()).clamp(min=0)
        chunks_to_go = torch.div(to_go + chunk - 1, chunk, rounding_mode="floor")
        target = torch.full_like(chunks_to_go, discount, dtype=torch.float32) ** chunks_to_go.float()
        return torch.where(first >= 0, target, torch.zeros_like(target))


def value_loss(value: SuccessValue, latent: Tensor, target: Tensor) -> Tensor:
    """Binary cross-entropy with soft targets, per sample."""
    return F.binary_cross_entropy_with_logits(value.logits(latent), target.to(latent.dtype), reduction="none")


def calibration(predicted: Sequence[float], outcome: Sequence[float], bins: int = RELIABILITY_BINS) -> dict:
    """Brier score and the reliability table of predictions in [0, 1] against outcomes in [0, 1].

    Each bin of equal width reports its count, mean prediction and mean outcome; a calibrated value
    has the two equal in every bin. ``ece``: the count-weighted mean |difference|.
    """
    p = np.asarray(predicted, dtype=np.float64)
    y = np.asarray(outcome, dtype=np.float64)
    if not len(p):
        return {"count": 0, "brier": None, "ece": None, "reliability": []}
    index = np.minimum((p * bins).astype(int), bins - 1)
    table, ece = [], 0.0
    for b in range(bins):
        inside = index == b
        if not inside.any():
            continue
        mean_p, mean_y = float(p[inside].mean()), float(y[inside].mean())
        table.append(
            {
                "bin": [b / bins, (b + 1) / bins],
                "count": int(inside.sum()),
                "predicted": mean_p,
                "observed": mean_y,
            }
        )
        ece += inside.sum() / len(p) * abs(mean_p - mean_y)
    return {
        "count": int(len(p)),
        "brier": float(((p - y) ** 2).mean()),
        "ece": float(ece),
        "reliability": table,
    }
