"""Feedback observer: the belief z_bar, the residual e and the corrected prediction (docs/method.md).

Equations (one control step t = one generated chunk):

    v_t(A)      = (f(z_t, A) - z_t) / dt                     velocity form of the world model
    v_hat_t(A)  = v_t(A) + L e_t                              corrected velocity
    z_fb(A)     = z_t + dt * v_hat_t(A) = f(z_t, A) + dt L e_t   corrected prediction (guidance)
    z_fb,b(A)   = z_bar_t + dt * v_hat_t(A) = f(z_t, A) - (I - dt L) e_t   belief variant
    z_bar_{t+1} = z_bar_t + dt * v_hat_t(A_exec)              belief update with the executed chunk
    e_{t+1}     = z_{t+1} - z_bar_{t+1}                       residual when the next latent arrives
    z_bar_0     = z_0  (so e_0 = 0)                           at every episode start

A served policy's robot may run only k of the chunk's T_a actions before the next observation (the
async client merges overlapping chunks): the belief then takes the step k / T_a of dt (``fraction``).

Error dynamics: e_{t+1} = (I - dt L) e_t + d_t with d_t = z_{t+1} - f(z_t, A_t); stable iff the
spectral radius of I - dt L is < 1, which ``check_feedback_gain`` enforces. A diagonal gain may be 0 on
some dimensions (the calibrated gain, ``policy/feedback_gain.py``, gives no feedback where the residual does
not persist); an all-zero gain is refused (that is ``guidance=open_loop``).

For evaluation the observer also carries the open-loop belief (the same update with L = 0,
z_ol_{t+1} = z_ol_t + dt * v_t(A_exec)). Its error z - z_ol is the sum of past d_t, which is what
"prediction errors accumulate" means in the paper; compared with the feedback belief's error e_t it
gives the rollout latent MSE. The one-step errors of f(z_t, A) and z_fb(A) against z_{t+1} are kept
too.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from lerobot_fbwm.policy.expert_memory import CALIBRATE_HINT


def gain_vector(feedback_gain: float | Sequence[float], latent_dim: int | None = None) -> Tensor:
    """The diagonal of L as a float32 tensor (a scalar gain is broadcast over ``latent_dim``)."""
    if isinstance(feedback_gain, Tensor):
        feedback_gain = feedback_gain.tolist()
    if isinstance(feedback_gain, int | float):
        values = torch.tensor([float(feedback_gain)])
        return values if latent_dim is None else values.expand(latent_dim).clone()
    values = torch.tensor([float(v) for v in feedback_gain])
    if values.numel() == 1 and latent_dim is not None:
        return values.expand(latent_dim).clone()
    if latent_dim is not None and values.numel() != latent_dim:
        raise ValueError(
            f"`feedback_gain` has {values.numel()} values but the latent has {latent_dim} dimensions; "
            "give one value or one per latent dimension."
        )
    return values


def check_feedback_gain(
    feedback_gain: float | Sequence[float] | Tensor,
    feedback_dt: float,
    latent_dim: int | None = None,
    allow_all_zero: bool = False,
) -> Tensor:
    """Refuse gains whose error dynamics I - dt L are unstable (spectral radius >= 1).

    ``allow_all_zero``: a calibrated gain may be 0 everywhere (no dimension's residual persists).
    """
    if feedback_dt <= 0:
        raise ValueError(f"`feedback_dt` must be > 0, got {feedback_dt}.")
    gains = gain_vector(feedback_gain, latent_dim)
    if not torch.isfinite(gains).all():
        raise ValueError(f"`feedback_gain` must be finite, got {gains.tolist()}.")
    # L is diagonal, so the eigenvalues of I - dt L are 1 - dt * l_j. Per-dimension zeros switch the
    # feedback off on those dimensions only (radius exactly 1 there, nothing is corrected).
    scaled = feedback_dt * gains
    radius = (1.0 - scaled).abs().max().item()
    all_zero = not (scaled > 0).any() and not allow_all_zero
    if (scaled < 0).any() or (scaled >= 2).any() or all_zero:
        worst = gains[(1.0 - feedback_dt * gains).abs().argmax()].item()
        raise ValueError(
            f"Unstable feedback gain: the spectral radius of I - dt*L is {radius:.3f} >= 1 "
            f"(dt={feedback_dt}, gain {worst}). The residual e_t would not converge; every gain must "
            f"satisfy 0 < dt*l < 2 (e.g. l in (0, {2.0 / feedback_dt:g})); single dimensions may be 0, "
            "an all-zero gain is open-loop guidance (--policy.guidance=open_loop)."
        )
    return gains


class FeedbackObserver:
    """Batched feedback state: one belief z_bar and residual e per environment of the batch.

    Lazily initialised from the first latent after ``reset()`` (the batch size is unknown before).
    ``feedback_gain=None`` is a gain not known yet (``calibrated`` before a calibrated memory is loaded):
    such an observer refuses to run.
    With ``record=True`` (off by default, so a policy deployed for hours keeps constant memory) it keeps,
    per control step, the open-loop and corrected one-step prediction errors and the latents, for
    evaluation (see ``history``). ``num_observed`` counts the observations since ``reset()`` either way.
    """

    def __init__(
        self,
        feedback_gain: float | Sequence[float] | Tensor | None,
        feedback_dt: float,
        latent_dim: int,
        allow_all_zero: bool = False,
        record: bool = False,
    ):
        self.gain = (
            None
            if feedback_gain is None
            else check_feedback_gain(feedback_gain, feedback_dt, latent_dim, allow_all_zero)
        )
        self.dt = float(feedback_dt)
        self.latent_dim = latent_dim
        self.record = record
        self.reset()

    def reset(self) -> None:
        self.belief: Tensor | None = None  # z_bar_t, (B, D)
        self.residual: Tensor | None = None  # e_t, (B, D)
        self.open_loop_belief: Tensor | None = None  # z_ol_t: the belief with L = 0 (evaluation only)
        self._pending_open_loop: Tensor | None = None  # f(z_t, A_exec), compared with z_{t+1}
        self._pending_feedback: Tensor | None = None  # z_fb(A_exec)
        self.num_observed = 0
        self.history: dict[str, list[Tensor]] = {
            "latent": [],
            "open_loop_prediction": [],
            "feedback_prediction": [],
            "open_loop_mse": [],
            "feedback_mse": [],
            "open_loop_belief": [],
            "feedback_belief": [],
            "open_loop_rollout_mse": [],
            "feedback_rollout_mse": [],
            "residual_norm": [],
        }

    @property
    def initialized(self) -> bool:
        return self.belief is not None

    def correction(self, source: str = "observation") -> Tensor:
        """The shift of f(z_t, A) in the guided prediction; constant over the denoising loop of step t.

        ``observation`` (the paper's main-text equation, from the observed z_t): dt L e_t.
        ``belief`` (the appendix's reading, from the belief z_bar_t = z_t - e_t): dt L e_t - e_t.
        """
        if self.residual is None:
            raise RuntimeError("FeedbackObserver.correction() called before the first observe().")
        shift = self.dt * self.gain.to(self.residual) * self.residual
        if source == "belief":
            return shift - self.residual
        if source != "observation":
            raise ValueError(f"Unknown feedback source {source!r}; expected 'observation' or 'belief'.")
        return shift

    def observe(self, latent: Tensor) -> Tensor:
        """Take z_t = psi(o_t); set e_t = z_t - z_bar_t (e_0 = 0 at episode start). Returns e_t."""
        if self.gain is None:
            raise ValueError(
                "feedback_gain=calibrated, but this policy's expert memory holds no calibrated gain. "
                f"{CALIBRATE_HINT}"
            )
        latent = latent.detach()
        self.num_observed += 1
        if self.belief is None or self.belief.shape != latent.shape:
            self.belief = latent.clone()
            self.open_loop_belief = latent.clone()
            self.residual = torch.zeros_like(latent)
        else:
            self.residual = latent - self.belief
            if self.record and self._pending_open_loop is not None:
                self.history["open_loop_mse"].append(((self._pending_open_loop - latent) ** 2).mean(-1).cpu())
                self.history["feedback_mse"].append(((self._pending_feedback - latent) ** 2).mean(-1).cpu())
                self.history["open_loop_rollout_mse"].append(
                    ((self.open_loop_belief - latent) ** 2).mean(-1).cpu()
                )
                self.history["feedback_rollout_mse"].append((self.residual**2).mean(-1).cpu())
        if self.record:
            self.history["latent"].append(latent.cpu())
            self.history["residual_norm"].append(self.residual.norm(dim=-1).cpu())
        return self.residual

    def corrected_prediction(self, open_loop_prediction: Tensor) -> Tensor:
        """z_fb = f(z_t, A) + dt L e_t (``open_loop_prediction`` may carry extra leading dims)."""
        return open_loop_prediction + self.correction()

    def advance(self, latent: Tensor, open_loop_prediction: Tensor, fraction: float = 1.0) -> None:
        """Belief update with the executed chunk: z_bar_{t+1} = z_bar_t + dt * v_hat_t(A_exec).

        ``latent`` is z_t and ``open_loop_prediction`` is f(z_t, A_exec). ``fraction`` < 1: only that
        share of the chunk ran before the next observation (a served policy, whose robot merges
        overlapping chunks); the velocity form makes that a shorter step, z_bar += fraction * dt * v_hat.
        """
        if not 0.0 < fraction <= 1.0:
            raise ValueError(f"`fraction` must be in (0, 1], got {fraction}.")
        step = self.dt * fraction
        velocity = (open_loop_prediction.detach() - latent.detach()) / self.dt
        corrected_velocity = velocity + self.gain.to(latent) * self.residual
        self.belief = self.belief + step * corrected_velocity
        self.open_loop_belief = self.open_loop_belief + step * velocity
        if fraction == 1.0:
            self._pending_open_loop = open_loop_prediction.detach()
            self._pending_feedback = self.corrected_prediction(self._pending_open_loop)
        else:
            self._pending_open_loop = latent.detach() + step * velocity
            self._pending_feedback = self._pending_open_loop + step * self.gain.to(latent) * self.residual
        if self.record:
            self.history["open_loop_prediction"].append(self._pending_open_loop.cpu())
            self.history["feedback_prediction"].append(self._pending_feedback.cpu())
            self.history["open_loop_belief"].append(self.open_loop_belief.cpu())
            self.history["feedback_belief"].append(self.belief.cpu())

    def prediction_errors(self) -> dict[str, Tensor]:
        """Per-step latent MSEs, each of shape (T, B).

        ``open_loop_mse`` / ``feedback_mse``: one-step, f(z_t, A_exec) and z_fb(A_exec) against z_{t+1}.
        ``open_loop_rollout_mse`` / ``feedback_rollout_mse``: the beliefs z_ol_{t+1} (L = 0) and
        z_bar_{t+1} against z_{t+1}, i.e. the errors accumulated since the episode start.
        """
        return {
            key: torch.stack(self.history[key]) if self.history[key] else torch.empty(0)
            for key in ("open_loop_mse", "feedback_mse", "open_loop_rollout_mse", "feedback_rollout_mse")
        }
