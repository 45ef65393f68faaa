"""Latent world model f_theta(z_t, A_t) -> z_{t+1} (docs/method.md "Objects").

z_t is the policy encoder's per-frame latent psi(o_t) and A_t the executed action chunk (normalised
action space). The model predicts the latent after the chunk; it never reconstructs pixels. Its
velocity form v_t(A) = (f(z_t, A) - z_t) / dt is formed by the feedback observer
(``observer.FeedbackObserver.advance``).

``WorldModelEnsemble`` holds K independently initialised members (``wm_ensemble_size``); its prediction
is the members' mean and ``disagreement`` their weighted variance, the uncertainty that guidance's
energy may penalise and gate on (guidance.py).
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

    def member_predictions(self, latent: Tensor, actions: Tensor) -> Tensor:
        """The prediction as the only member of an ensemble: shape (1, ..., D)."""
        return self(latent, actions)[None]


class WorldModelEnsemble(nn.Module):
    """K ``LatentWorldModel`` members with their own initialisation, trained on the same batches (a deep
    ensemble, as in PETS / MOPO). ``forward`` is the members' mean prediction, so the ensemble drops in
    wherever a single world model is used."""

    def __init__(self, size: int, **member_kwargs: int | float):
        super().__init__()
        if size < 2:
            raise ValueError(f"A world-model ensemble needs >= 2 members, got {size}.")
        self.members = nn.ModuleList(LatentWorldModel(**member_kwargs) for _ in range(size))
        first = self.members[0]
        self.latent_dim, self.action_dim, self.chunk_length = (
            first.latent_dim,
            first.action_dim,
            first.chunk_length,
        )

    def member_predictions(self, latent: Tensor, actions: Tensor) -> Tensor:
        """Every member's prediction, shape (K, ..., D)."""
        return torch.stack([member(latent, actions) for member in self.members])

    def forward(self, latent: Tensor, actions: Tensor) -> Tensor:
        return self.member_predictions(latent, actions).mean(0)


def make_world_model(
    ensemble_size: int, **member_kwargs: int | float
) -> LatentWorldModel | WorldModelEnsemble:
    """One world model, or an ensemble of ``ensemble_size`` >= 2 (a single model keeps the checkpoint's
    ``world_model.*`` keys of the one-model policies)."""
    if ensemble_size == 1:
        return LatentWorldModel(**member_kwargs)
    return WorldModelEnsemble(ensemble_size, **member_kwargs)


def disagreement(members: Tensor, weights: Tensor) -> Tensor:
    """U = sum_j w_j Var_k f_k,j: the weighted variance over the members' predictions (K, ..., D) -> (...).

    With the energy's weights w, E_ctrl(mean) + U is the members' mean squared weighted distance to
    the same expert latent (bias plus variance), so U is in the energy's units. 0 for one member.
    """
    return (weights * members.var(dim=0, unbiased=False)).sum(-1)


# FGSM step of Adversarial World Modeling (Parthasarathy et al. 2025, ``fgsm_step`` of
# qw3rtman/robust-world-model-planning): a step of 1.25 epsilon from a uniform start, clamped to the ball.
ADVERSARIAL_STEP = 1.25


def per_sample_loss(prediction: Tensor, target: Tensor) -> Tensor:
    """(1/D) ||prediction - target||^2 per sample: the one-step latent MSE of ``wm_loss`` (an
    ensemble's loss is its members' mean of it, ``ensemble_loss``)."""
    return ((prediction - target) ** 2).mean(-1)


def ensemble_loss(
    world_model: LatentWorldModel | WorldModelEnsemble, latent: Tensor, actions: Tensor, target: Tensor
) -> Tensor:
    """Per-sample one-step loss, averaged over the members: each member fits the target on its own
    (the loss of the mean prediction would let members err in opposite directions)."""
    return per_sample_loss(world_model.member_predictions(latent, actions), target).mean(0)


def masked_mean(per_sample: Tensor, valid: Tensor | None) -> Tensor:
    if valid is None:
        return per_sample.mean()
    return (per_sample * valid).sum() / valid.sum().clamp(min=1.0)


def adversarial_radii(
    latent: Tensor, actions: Tensor, latent_factor: float, action_factor: float
) -> tuple[Tensor, Tensor]:
    """The anchor's adaptive radii: the batch mean of each sample's standard deviation over its latent
    (resp. executed-chunk) entries, times the factor."""
    latent_eps = latent.detach().reshape(latent.shape[0], -1).std(dim=-1).mean() * latent_factor
    action_eps = actions.detach().reshape(actions.shape[0], -1).std(dim=-1).mean() * action_factor
    return latent_eps, action_eps


def adversarial_inputs(
    world_model: LatentWorldModel | WorldModelEnsemble,
    latent: Tensor,
    actions: Tensor,
    target: Tensor,
    latent_factor: float,
    action_factor: float,
    valid: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Adversarial World Modeling's worst case in a small ball around (z_t, A_t): one FGSM ascent step on
    the one-step loss, from a uniform start, clamped to the radii of ``adversarial_radii``.

        delta ~ U(-eps, eps);  delta <- clip(delta + 1.25 eps sign(grad_delta L(z + delta_z, A + delta_A)), -eps, eps)

    Returns the perturbed (z_t, A_t), detached; the world model then trains on them against the
    unperturbed target z_{t+T_a}.
    """
    radii = adversarial_radii(latent, actions, latent_factor, action_factor)
    with torch.enable_grad():
        deltas = [
            (torch.rand_like(x) * 2 - 1).mul_(eps).requires_grad_(True)
            for x, eps in zip((latent, actions), radii, strict=True)
        ]
        loss = masked_mean(
            ensemble_loss(
                world_model, latent.detach() + deltas[0], actions.detach() + deltas[1], target.detach()
            ),
            valid,
        )
        gradients = torch.autograd.grad(loss, deltas)
    perturbed = []
    for x, delta, gradient, eps in zip((latent, actions), deltas, gradients, radii, strict=True):
        step = (delta.detach() + ADVERSARIAL_STEP * eps * gradient.sign()).clamp(-eps, eps)
        perturbed.append((x.detach() + step).detach())
    return perturbed[0], perturbed[1]
