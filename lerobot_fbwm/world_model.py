"""Latent world model f_theta(z_t, A_t) -> z_{t+1} (docs/method.md "Objects").

z_t is the policy encoder's per-frame latent psi(o_t) and A_t the executed action chunk (normalised
action space). The model predicts the latent after the chunk; it never reconstructs pixels. Its
velocity form v_t(A) = (f(z_t, A) - z_t) / dt is formed by the feedback observer
(``observer.FeedbackObserver.advance``).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class LatentWorldModel(nn.Module):
    """A small Transformer predictor over one latent token and one token per executed action.

    The output is read from the latent token and added to z_t (a residual), so an untrained model starts
    at the "nothing moves" prediction.
    """

    def __init__(
        self,
        latent_dim: int,
        action_dim: int,
        chunk_length: int,
        width: int = 128,
        depth: int = 2,
        heads: int = 4,
        dropout: float = 0.0,
    ):
        super().__init__()
        self.latent_dim = latent_dim
        self.action_dim = action_dim
        self.chunk_length = chunk_length
        self.latent_in = nn.Linear(latent_dim, width)
        self.action_in = nn.Linear(action_dim, width)
        # Token 0 is the latent, tokens 1..T the actions in execution order.
        self.position = nn.Parameter(torch.zeros(1, chunk_length + 1, width))
        nn.init.normal_(self.position, std=0.02)
        layer = nn.TransformerEncoderLayer(
            d_model=width,
            nhead=heads,
            dim_feedforward=4 * width,
            dropout=dropout,
            activation="gelu",
            batch_first=True,
            norm_first=True,
        )
        self.encoder = nn.TransformerEncoder(layer, num_layers=depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(width)
        self.delta_out = nn.Linear(width, latent_dim)
        nn.init.zeros_(self.delta_out.weight)
        nn.init.zeros_(self.delta_out.bias)

    def forward(self, latent: Tensor, actions: Tensor) -> Tensor:
        """Predict z_{t+1}.

        Args:
            latent: z_t, shape (..., D).
            actions: executed chunk, shape (..., T, A), with the same leading dims as ``latent``.
        Returns:
            The predicted latent, shape (..., D).
        """
        if actions.shape[-2:] != (self.chunk_length, self.action_dim):
            raise ValueError(
                f"World model expects action chunks of shape (..., {self.chunk_length}, {self.action_dim}), "
                f"got {tuple(actions.shape)}."
            )
        if latent.shape[-1] != self.latent_dim:
            raise ValueError(
                f"World model expects latents of size {self.latent_dim}, got {latent.shape[-1]}."
            )
        lead = latent.shape[:-1]
        flat_latent = latent.reshape(-1, self.latent_dim)
        flat_actions = actions.reshape(-1, self.chunk_length, self.action_dim)
        tokens = torch.cat([self.latent_in(flat_latent)[:, None], self.action_in(flat_actions)], dim=1)
        hidden = self.norm(self.encoder(tokens + self.position))
        prediction = flat_latent + self.delta_out(hidden[:, 0])
        return prediction.reshape(*lead, self.latent_dim)
