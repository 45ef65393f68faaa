"""Expert latent memory Z^E and its exact nearest-neighbour search (docs/method.md "Equations").

    i* = argmin_i || z_fb(A) - z^E_i ||^2                       (expert_retrieval=latent, the paper's)
    i* = argmin_{i in demos(c)} || z_fb(A) - z^E_i ||^2         (expert_retrieval=context)

With context retrieval the search runs over the frames of the demos whose episode context (the goal and
the objects' start poses: ``context_dims`` of the demo's first latent) is nearest to the live episode's
(``context_demos``), so that on a task whose goal is drawn per episode the energy pulls toward a demo of
the same task, not toward the nearest frame of another goal.

The memory holds psi(o) of every training frame (computed with the final encoder) and the raw
controllability weights w_j; both are saved next to the policy as ``expert_memory.safetensors``.
Calibration also stores there, when it can compute them, the calibrated feedback gain
(``policy/feedback_gain.py``) and the held-out nearest-expert distances of demo frames that set the OOD gate's
threshold (``gate_threshold``).
"""

from __future__ import annotations

from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file
from torch import Tensor, nn

EXPERT_MEMORY_FILE = "expert_memory.safetensors"
MEMORY_FORMAT_VERSION = "2"
# Optional tensors of the memory file (format 2): name -> what it holds.
CALIBRATION_TENSORS = {
    "feedback_gain_dt": "calibrated dt * L per latent dimension, fitted on the demo residuals or on the "
    "policy's own unguided in-distribution rollouts (lerobot-fbwm-calibrate --rollout_env)",
    "residual_autocorrelation": "lag-1 autocorrelation of the one-step residual per latent dimension",
    "gate_distances": "sorted nearest-expert distances of demo frames, their own episode left out, or of "
    "the policy's own unguided in-distribution rollouts (lerobot-fbwm-calibrate --rollout_env)",
}
CALIBRATE_HINT = (
    "Build it with `lerobot-fbwm-calibrate --policy.path=<checkpoint> --dataset.repo_id=<demos> "
    "[--dataset.root=<dir>]` (lerobot-train writes it automatically when it saves a checkpoint)."
)


# Optional tensors of the memory file for context retrieval: name -> what it holds.
CONTEXT_TENSORS = {
    "frame_demo": "the demo (0 .. E-1) each expert latent comes from",
    "demo_contexts": "each demo's episode context: its first latent at context_dims, (E, C)",
    "context_dims": "the latent dimensions of the episode context, (C,)",
}
CONTEXT_HINT = (
    "Context retrieval needs the demos' episode contexts in the expert memory (written by this version's "
    "calibration). Rebuild it with `lerobot-fbwm-calibrate --policy.path=<checkpoint> "
    "--dataset.repo_id=<demos>`, or run with --policy.expert_retrieval=latent."
)


class ExpertLatentMemory(nn.Module):
    """Expert latents on the policy's device, with exact batched nearest-neighbour search.

    Buffers are non-persistent: they travel with ``policy.to(device)`` but live in their own file, so a
    memory can be rebuilt (``lerobot-fbwm-calibrate``) without touching the network weights.
    """

    def __init__(self, latent_dim: int):
        super().__init__()
        self.latent_dim = latent_dim
        self.metadata: dict[str, str] = {}
        self.register_buffer("latents", torch.empty(0, latent_dim), persistent=False)
        self.register_buffer("squared_norms", torch.empty(0), persistent=False)
        self.register_buffer("controllability", torch.ones(latent_dim), persistent=False)
        for name in CALIBRATION_TENSORS:
            self.register_buffer(name, torch.empty(0), persistent=False)
        self._clear_context()

    def _clear_context(self) -> None:
        device = self.latents.device
        self.register_buffer("frame_demo", torch.empty(0, dtype=torch.long, device=device), persistent=False)
        self.register_buffer("demo_contexts", torch.empty(0, 0, device=device), persistent=False)
        self.register_buffer(
            "context_dims", torch.empty(0, dtype=torch.long, device=device), persistent=False
        )

    @property
    def is_empty(self) -> bool:
        return self.latents.shape[0] == 0

    @property
    def has_context(self) -> bool:
        """The memory holds the demos' episode contexts (context retrieval can run)."""
        return self.frame_demo.numel() > 0

    @property
    def num_demos(self) -> int:
        return self.demo_contexts.shape[0]

    def __len__(self) -> int:
        return self.latents.shape[0]

    def set(self, latents: Tensor, controllability: Tensor, metadata: dict[str, str] | None = None) -> None:
        """Replace the memory (latents (N, D), raw controllability weights w_j (D,))."""
        if latents.ndim != 2 or latents.shape[1] != self.latent_dim:
            raise ValueError(f"Expert latents must be (N, {self.latent_dim}), got {tuple(latents.shape)}.")
        if controllability.shape != (self.latent_dim,):
            raise ValueError(
                f"Controllability weights must be ({self.latent_dim},), got {tuple(controllability.shape)}."
            )
        if latents.shape[0] == 0:
            raise ValueError("Expert memory must hold at least one latent.")
        if not (torch.isfinite(latents).all() and torch.isfinite(controllability).all()):
            raise ValueError("Expert memory contains NaN or inf values.")
        device = self.latents.device
        self.latents = latents.detach().to(device=device, dtype=torch.float32).contiguous()
        self.squared_norms = (self.latents**2).sum(-1)
        self.controllability = controllability.detach().to(device=device, dtype=torch.float32)
        self.metadata = dict(metadata or {})
        for name in CALIBRATION_TENSORS:
            setattr(self, name, torch.empty(0, device=device))
        self._clear_context()

    def set_context(self, frame_demo: Tensor, demo_contexts: Tensor, context_dims: Tensor) -> None:
        """Store each latent's demo (N,), each demo's context (E, C) and the context's latent dims (C,)."""
        frame_demo, context_dims = frame_demo.long().reshape(-1), context_dims.long().reshape(-1)
        if frame_demo.numel() != len(self):
            raise ValueError(
                f"frame_demo must give one demo per expert latent ({len(self)}), got {frame_demo.numel()}."
            )
        if (
            demo_contexts.ndim != 2
            or demo_contexts.shape[1] != context_dims.numel()
            or not context_dims.numel()
        ):
            raise ValueError(
                f"demo_contexts must be (demos, {context_dims.numel()}) for {context_dims.numel()} context dims "
                f"(at least one), got {tuple(demo_contexts.shape)}."
            )
        if frame_demo.min() < 0 or frame_demo.max() >= demo_contexts.shape[0]:
            raise ValueError(f"frame_demo must index the {demo_contexts.shape[0]} demos, got values outside.")
        if context_dims.min() < 0 or context_dims.max() >= self.latent_dim:
            raise ValueError(f"context_dims must be latent dimensions in [0, {self.latent_dim}).")
        if not torch.isfinite(demo_contexts).all():
            raise ValueError("demo_contexts contains NaN or inf values.")
        device = self.latents.device
        self.frame_demo = frame_demo.to(device)
        self.demo_contexts = demo_contexts.detach().to(device=device, dtype=torch.float32)
        self.context_dims = context_dims.to(device)

    def nearest_demos(self, start_latents: Tensor, count: int) -> Tensor:
        """The ``count`` demos whose episode context is nearest to each live episode's, from the
        episode's first latents (B, D): (B, min(count, E)) demo indices, nearest first."""
        if not self.has_context:
            raise RuntimeError(f"This policy's expert memory holds no episode contexts. {CONTEXT_HINT}")
        context = start_latents.detach()[:, self.context_dims].to(self.demo_contexts.dtype)
        distances = torch.cdist(context, self.demo_contexts)
        return distances.topk(min(count, self.num_demos), dim=-1, largest=False).indices

    def set_calibration(self, **tensors: Tensor) -> None:
        """Store calibrated gain / residual autocorrelation / gate distances (see CALIBRATION_TENSORS)."""
        unknown = set(tensors) - set(CALIBRATION_TENSORS)
        if unknown:
            raise ValueError(f"Unknown expert-memory calibration tensors {sorted(unknown)}.")
        for name, value in tensors.items():
            value = value.detach().to(device=self.latents.device, dtype=torch.float32).reshape(-1)
            if not torch.isfinite(value).all():
                raise ValueError(f"Expert-memory calibration tensor `{name}` contains NaN or inf values.")
            if name != "gate_distances" and value.numel() != self.latent_dim:
                raise ValueError(f"`{name}` must have {self.latent_dim} values, got {value.numel()}.")
            setattr(self, name, value.sort().values if name == "gate_distances" else value)

    def calibrated_gain(self, feedback_dt: float) -> Tensor:
        """The calibrated diagonal L (= stored dt * L / dt)."""
        if self.feedback_gain_dt.numel() == 0:
            raise ValueError(
                "feedback_gain=calibrated, but this policy's expert memory holds no calibrated gain "
                f"(memory written before format 2, or demos too short). {CALIBRATE_HINT}"
            )
        return self.feedback_gain_dt / feedback_dt

    def gate_threshold(self, quantile: float) -> float:
        """The OOD gate's distance threshold: this quantile of the stored in-distribution distances."""
        if self.gate_distances.numel() == 0:
            raise ValueError(
                "guidance_gate_quantile is set, but this policy's expert memory holds no held-out demo "
                f"distances (memory written before format 2, or a single demo episode). {CALIBRATE_HINT}"
            )
        return float(torch.quantile(self.gate_distances, quantile))

    def nearest_distance(self, query: Tensor) -> Tensor:
        """Euclidean distance of each query row (..., D) to its nearest expert latent."""
        _, nearest = self.nearest(query)
        return (query.to(nearest.dtype) - nearest).norm(dim=-1)

    def nearest(self, query: Tensor, demos: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Exact nearest expert latent for each query row.

        Args:
            query: (..., D).
            demos: None (search every latent), or (Q, K) demo indices per flattened query row: search
                only the frames of those demos (context retrieval, ``nearest_demos``).
        Returns:
            (indices (...,), nearest latents (..., D)); the search itself is not differentiated.
        """
        if self.is_empty:
            raise RuntimeError(f"The expert latent memory is empty. {CALIBRATE_HINT}")
        flat = query.detach().reshape(-1, self.latent_dim).to(self.latents.dtype)
        # ||q - z||^2 = ||q||^2 - 2 q.z + ||z||^2; ||q||^2 is constant per row and dropped for argmin.
        scores = torch.addmm(self.squared_norms[None, :], flat, self.latents.T, alpha=-2.0)
        if demos is not None:
            if demos.shape[0] != flat.shape[0]:
                raise ValueError(f"demos gives {demos.shape[0]} rows for {flat.shape[0]} query rows.")
            allowed = (self.frame_demo[None, None, :] == demos.to(self.frame_demo.device)[:, :, None]).any(1)
            scores = scores.masked_fill(~allowed, float("inf"))
        indices = scores.argmin(dim=-1)
        return indices.reshape(query.shape[:-1]), self.latents[indices].reshape(query.shape)

    def save(self, directory: Path | str) -> Path:
        if self.is_empty:
            raise RuntimeError(f"Cannot save an empty expert memory. {CALIBRATE_HINT}")
        path = Path(directory) / EXPERT_MEMORY_FILE
        metadata = {
            **self.metadata,
            "format_version": MEMORY_FORMAT_VERSION,
            "latent_dim": str(self.latent_dim),
        }
        extras = {
            name: getattr(self, name).cpu()
            for name in (*CALIBRATION_TENSORS, *CONTEXT_TENSORS)
            if getattr(self, name).numel()
        }
        save_file(
            {"latents": self.latents.cpu(), "controllability": self.controllability.cpu(), **extras},
            str(path),
            metadata={k: str(v) for k, v in metadata.items()},
        )
        return path

    def load(self, path: Path | str) -> None:
        path = Path(path)
        try:
            tensors = load_file(str(path))
            with safe_open(str(path), framework="pt") as handle:
                metadata = handle.metadata() or {}
        except (SafetensorError, OSError) as err:
            raise ValueError(
                f"Expert memory file {path} is corrupt or unreadable: {err}. {CALIBRATE_HINT}"
            ) from err
        missing = {"latents", "controllability"} - tensors.keys()
        if missing:
            raise ValueError(f"Expert memory file {path} lacks tensors {sorted(missing)}. {CALIBRATE_HINT}")
        if tensors["latents"].ndim != 2 or tensors["latents"].shape[1] != self.latent_dim:
            raise ValueError(
                f"Expert memory file {path} holds latents of shape {tuple(tensors['latents'].shape)}, but this "
                f"policy's latent has {self.latent_dim} dimensions (different features or encoder?). "
                f"{CALIBRATE_HINT}"
            )
        self.set(tensors["latents"], tensors["controllability"], metadata)
        extras = {name: tensors[name] for name in CALIBRATION_TENSORS if name in tensors}
        context = [tensors.get(name) for name in CONTEXT_TENSORS]
        try:
            self.set_calibration(**extras)
            if all(t is not None for t in context):
                self.set_context(*context)
            elif any(t is not None for t in context):
                raise ValueError(f"holds only part of the context tensors {sorted(CONTEXT_TENSORS)}.")
        except ValueError as err:
            raise ValueError(f"Expert memory file {path}: {err} {CALIBRATE_HINT}") from err
