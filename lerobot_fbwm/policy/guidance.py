"""World-model guidance of the diffusion sampler (docs/method.md "Equations" and "Guidance forms").

    E_ctrl(A) = sum_j w_j^(beta) ( z_pred_j(A) - z^E_{i*, j} )^2      energy of a candidate chunk

z_pred is the corrected prediction (``guidance=feedback``, see ``observer.FeedbackObserver.correction``)
or the open-loop f(z_t, A) (``guidance=open_loop``). With a world-model ensemble (``wm_ensemble_size``
= K >= 2) f is the members' mean and guidance minimises

    E(A) = E_ctrl(A) + lambda_U U(A),   U(A) = sum_j w_j^(beta) Var_k f_k(z_t, A)_j     (world_model.disagreement)

with lambda_U = ``disagreement_penalty``; ``disagreement_gate`` = kappa admits a candidate or a step only
where U <= kappa U(unguided chunk). Only the last ``guided_denoising_steps`` denoising steps
are guided, in one of two forms:

``guidance_form=score`` (the paper): lambda = ``guidance_scale``,

    eps~ = eps + lambda * sqrt(1 - alpha_bar_tau) * grad_A E_ctrl(A)

with the gradient w.r.t. the noisy sample A^(tau) (``guidance_grad=noisy_action``) or through the
U-Net's Tweedie estimate x0(A^(tau)) (``x0``).

``guidance_form=step`` (project choice): eta = ``guidance_step``, in normalised action units,

    x0    = Tweedie estimate of the clean chunk at level tau (the scheduler's pred_original_sample)
    d     = -grad_x0 E_ctrl(x0) / rms(grad_x0 E_ctrl(x0))     over the executed chunk
    s     = the largest of eta, eta/2, ..., eta/2^K with E_ctrl(x0 + s d) < E_ctrl(x0), else 0
    A^(tau-1)~ = A^(tau-1) + c_tau * s d                      c_tau: the scheduler's weight on x0

i.e. the x0 estimate moves by a step of RMS size s (independent of sigma_tau and of the energy's scale)
that lowers the energy, and is re-noised to the next level by the sampler's own update.

Sample-and-rank (``num_candidates`` = N > 1, project choice after Generative Predictive Control): N
chunks are denoised in one batch per observation and the one with the lowest E_ctrl of its executed
chunk is returned. With ``candidate_noise`` = sigma > 0 the candidates are one denoised chunk and N - 1
copies of it with N(0, sigma^2) noise (one U-Net pass per step instead of N). The OOD gate
(``guidance_gate_quantile``): guidance acts only on observations whose latent lies farther from the
expert memory than that quantile of held-out demo distances.

Beyond the paper (``energy``, docs/method.md): with a learned success value V (value.py) the energy is

    energy=value:  E(A) = -V(z_pred(A))            energy=mixed:  E(A) = E_ctrl(A) - lambda_V V(z_pred(A))

(lambda_V = ``value_weight``), used by every form. ``value_horizon_chunks`` = H > 0 reads V after H
imagined chunks instead (sample-and-rank only): the world model rolls z_pred forward while the base
policy, conditioned on the predicted latents (psi is its own conditioning), samples each next chunk
unguided (``value_horizon_denoising_steps`` denoising steps), with one noise shared by all candidates.
``value_gate_threshold`` guides only observations with V(z_t) below it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import torch
from diffusers import DDIMScheduler, DDPMScheduler
from lerobot.policies.diffusion.modeling_diffusion import DiffusionModel
from torch import Tensor

from lerobot_fbwm.policy.configuration_fbwm import STRENGTH_FIELD, FeedbackGuidedDiffusionConfig
from lerobot_fbwm.policy.controllability import action_aware_weights
from lerobot_fbwm.policy.expert_memory import CALIBRATE_HINT, ExpertLatentMemory
from lerobot_fbwm.policy.observer import FeedbackObserver
from lerobot_fbwm.policy.value import SuccessValue
from lerobot_fbwm.policy.world_model import LatentWorldModel, WorldModelEnsemble, disagreement

# Samples an unguided chunk: (global conditioning (R, n_obs * D), noise (R, horizon, A)) -> (R, horizon, A).
BaseSampler = Callable[[Tensor, Tensor], Tensor]


class CandidateRanker(Protocol):
    """Scores sample-and-rank's candidates instead of the learned energy (an evaluation hook)."""

    def __call__(self, guide: FeedbackGuide, candidates: Tensor, energies: Tensor) -> Tensor:
        """candidates (B, N, horizon, A), learned energies (B, N) -> scores (B, N); the lowest runs."""

    def reset(self) -> None:
        """A new batch of episodes starts."""


# Halvings tried by the step form's backtracking line search before the step is dropped.
STEP_BACKTRACKS = 6


def control_energy(
    prediction: Tensor, memory: ExpertLatentMemory, weights: Tensor, demos: Tensor | None = None
) -> Tensor:
    """E_ctrl: weighted squared distance of the predicted latent (R, D) to its nearest expert latent,
    searched over the whole memory or, with ``demos`` (R, K), over those demos' frames only."""
    _, nearest = memory.nearest(prediction, demos)
    return (weights * (prediction - nearest) ** 2).sum(-1)


class GuidanceDiagnostics:
    """Running sums of what guidance did, over every guided chunk since the last ``pop()``.

    Constant memory, so a long deployment does not grow it. ``pop()`` returns the means.
    """

    KEYS = (
        "guidance_to_eps_ratio",
        "clip_fraction",
        "gate_active",
        "nearest_distance",
        "step_size",
        "disagreement",  # U of the executed chunk (an ensemble only)
        "disagreement_refused",  # share of candidates / steps the disagreement gate refused
        "value",  # V(z_t) of the observations (a value energy or gate only)
    )

    def __init__(self) -> None:
        self.clear()

    def clear(self) -> None:
        self.sums = dict.fromkeys(self.KEYS, 0.0)
        self.counts = dict.fromkeys(self.KEYS, 0)

    def add(self, key: str, values: Tensor) -> None:
        values = values.detach().float().reshape(-1)
        self.sums[key] += float(values.sum())
        self.counts[key] += values.numel()

    def pop(self) -> dict[str, float | None]:
        means = {k: (self.sums[k] / self.counts[k] if self.counts[k] else None) for k in self.KEYS}
        self.clear()
        return means


class FeedbackGuide:
    """Per-chunk glue between the sampler, the world model, the observer and the expert memory.

    The sampler calls ``begin_chunk`` with the observation conditioning (one control step t: the
    observer takes z_t and forms e_t), the gradient / step functions on the guided steps, and
    ``end_chunk`` with the clean chunk (the observer's belief update with the executed actions).
    """

    def __init__(
        self,
        config: FeedbackGuidedDiffusionConfig,
        world_model: LatentWorldModel | WorldModelEnsemble,
        memory: ExpertLatentMemory,
        observer: FeedbackObserver,
        value: SuccessValue | None = None,
    ):
        self.config = config
        self.world_model = world_model
        self.memory = memory
        self.observer = observer
        self.value = value
        # Set by the sampler for each chunk: the imagined horizon's unguided chunks.
        self.base_sampler: BaseSampler | None = None
        self.generator: torch.Generator | None = None
        self.chunk_start = config.n_obs_steps - 1
        self.chunk_end = self.chunk_start + config.n_action_steps
        self.latent: Tensor | None = None
        self.gate: Tensor | None = None  # (B,) 1.0 where guidance acts, None = everywhere
        # expert_retrieval=context: per env row, the demos nearest in episode context to the live
        # episode's, chosen at its first chunk (the first latent carries the goal and the objects' start
        # poses) and kept until reset.
        self.episode_demos: Tensor | None = None
        # Evaluation-only work (one more nearest-neighbour search per chunk): the executed chunk's
        # energy and the nearest-expert distance of ungated chunks. Off at deployment.
        self.record = False
        self.last_chunk_energy: Tensor | None = None
        self.last_candidate_energies: Tensor | None = None  # (B, N) with sample-and-rank
        self.last_choice: Tensor | None = None  # (B,) the candidate sample-and-rank ran
        # Evaluation hook (the bench's simulator oracle, bench/studies/oracle.py): its scores replace the learned
        # energy as sample-and-rank's criterion.
        self.candidate_ranker: CandidateRanker | None = None
        self.diagnostics = GuidanceDiagnostics()
        # Served (async inference): the robot runs a merge of overlapping chunks, so the belief update
        # waits for the next observation and the actions the robot really executed (``report_executed``).
        self.deferred = False
        self._pending: tuple[Tensor, Tensor] | None = None  # (z_t, sampled sequence) not yet advanced
        self._executed: tuple[Tensor, Tensor] | None = None  # (executed, upcoming) reported by the server

    @property
    def strength(self) -> float:
        cfg = self.config
        return getattr(cfg, STRENGTH_FIELD[cfg.guidance_form])

    @property
    def active(self) -> bool:
        """Gradient guidance runs (sample-and-rank alone does not need it)."""
        return self.config.guidance != "off" and self.strength > 0 and self.config.guided_denoising_steps > 0

    @property
    def num_candidates(self) -> int:
        return self.config.num_candidates if self.config.guidance != "off" else 1

    @property
    def noisy_copies(self) -> bool:
        """Sample-and-rank's candidates are noisy copies of one denoised chunk (``candidate_noise`` > 0)."""
        return self.num_candidates > 1 and self.config.candidate_noise > 0

    @property
    def denoised_per_observation(self) -> int:
        """Chunks the U-Net denoises per observation: N, or 1 with noisy copies."""
        return 1 if self.noisy_copies else self.num_candidates

    def noisy_candidates(self, samples: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """(B, horizon, A) denoised chunks -> (B * N, horizon, A): each chunk, then N - 1 copies of it
        with N(0, sigma^2) noise, clipped like the sampler's x0 (candidate-major per row)."""
        cfg, num = self.config, self.num_candidates
        noise = torch.randn(
            (samples.shape[0], num - 1, *samples.shape[1:]),
            generator=generator,
            device=samples.device,
            dtype=samples.dtype,
        )
        copies = samples[:, None] + cfg.candidate_noise * noise
        if cfg.clip_sample:
            copies = copies.clamp(-cfg.clip_sample_range, cfg.clip_sample_range)
        return torch.cat([samples[:, None], copies], dim=1).reshape(-1, *samples.shape[1:])

    def weights(self) -> Tensor:
        return action_aware_weights(self.memory.controllability, self.config.action_aware_beta)

    def executed_chunk(self, actions: Tensor) -> Tensor:
        return actions[:, self.chunk_start : self.chunk_end]

    def current_latent(self, global_cond: Tensor) -> Tensor:
        """z_t: the last frame's slice of the diffusion conditioning (B, n_obs * D) -> (B, D)."""
        return global_cond.reshape(global_cond.shape[0], self.config.n_obs_steps, -1)[:, -1]

    @property
    def uses_value(self) -> bool:
        cfg = self.config
        return cfg.guidance != "off" and (cfg.energy != "ctrl" or cfg.value_gate_threshold is not None)

    def begin_chunk(self, global_cond: Tensor) -> None:
        cfg = self.config
        ranks = self.active or self.num_candidates > 1
        needs_memory = (ranks and cfg.energy != "value") or cfg.guidance_gate_quantile is not None
        if self.uses_value and self.value is None:
            raise RuntimeError(
                f"energy={cfg.energy!r} / value_gate_threshold need the learned success value, but this "
                "policy has none. Train one (docs/training.md) or run with --policy.energy=ctrl."
            )
        if cfg.guidance != "off" and needs_memory and self.memory.is_empty:
            raise RuntimeError(
                f"guidance={cfg.guidance!r} needs the expert latent memory, but this policy has none. "
                f"{CALIBRATE_HINT} Or run with --policy.guidance=off."
            )
        if self._pending is not None:
            self._advance_pending()
        self._executed = None  # a report before the first chunk has nothing to update
        self.latent = self.current_latent(global_cond)
        self.observer.observe(self.latent)
        # Context retrieval picks the episode's demos at its first chunk; an unguided policy without
        # contexts in its memory has nothing to retrieve for.
        new_episode = self.episode_demos is None or self.episode_demos.shape[0] != self.latent.shape[0]
        wants_context = cfg.expert_retrieval == "context" and not self.memory.is_empty
        if wants_context and new_episode and (self.memory.has_context or cfg.guidance != "off"):
            self.episode_demos = self.memory.nearest_demos(self.latent, cfg.context_demos)
        self.gate = None
        gated = cfg.guidance_gate_quantile is not None
        if cfg.guidance != "off" and not self.memory.is_empty and (gated or self.record):
            distance = self.memory.nearest_distance(self.latent)
            self.diagnostics.add("nearest_distance", distance)
            if gated:
                threshold = self.memory.gate_threshold(cfg.guidance_gate_quantile)
                self.gate = (distance > threshold).to(self.latent.dtype)
        if self.uses_value:
            value = self.value(self.latent)
            self.diagnostics.add("value", value)
            if cfg.value_gate_threshold is not None:
                low = (value < cfg.value_gate_threshold).to(self.latent.dtype)
                self.gate = low if self.gate is None else self.gate * low
        if self.gate is not None:
            self.diagnostics.add("gate_active", self.gate)

    def rows(self, tensor: Tensor, num_rows: int) -> Tensor:
        """Per-observation tensor (B, ...) repeated for B * N candidate rows (candidate-major per row)."""
        if tensor.shape[0] == num_rows:
            return tensor
        return tensor.repeat_interleave(num_rows // tensor.shape[0], dim=0)

    def gate_rows(self, num_rows: int) -> Tensor | None:
        return None if self.gate is None else self.rows(self.gate, num_rows)

    def expert_energy(self, prediction: Tensor, weights: Tensor, env_rows: Tensor | None = None) -> Tensor:
        """E_ctrl of next latents ``prediction`` (R, D) with the configured expert retrieval. Rows belong to
        the env rows ``env_rows`` (None: all of them), each repeated R / len(env_rows) times."""
        demos = None
        if self.config.expert_retrieval == "context":
            if self.episode_demos is None:
                raise RuntimeError("Context retrieval has no live episode yet: begin_chunk picks its demos.")
            demos = self.episode_demos if env_rows is None else self.episode_demos[env_rows]
            demos = self.rows(demos, prediction.shape[0])
        return control_energy(prediction, self.memory, weights, demos)

    def guidance_correction(self) -> Tensor:
        if self.config.guidance == "feedback":
            return self.observer.correction(self.config.feedback_source)
        return torch.zeros_like(self.latent)

    def member_predictions(self, latent: Tensor, correction: Tensor, actions: Tensor) -> Tensor:
        """Each world model's z_pred(A), (K, R, D), for full sampled sequences ``actions`` (R, horizon, A),
        R = B or B * N (K = 1 without an ensemble)."""
        rows = actions.shape[0]
        members = self.world_model.member_predictions(self.rows(latent, rows), self.executed_chunk(actions))
        return members + self.rows(correction, rows)

    def predict(self, latent: Tensor, correction: Tensor, actions: Tensor) -> Tensor:
        """z_pred(A): the (members' mean) prediction, (R, D)."""
        return self.member_predictions(latent, correction, actions).mean(0)

    def scored(
        self, latent: Tensor, correction: Tensor, actions: Tensor, weights: Tensor, horizon: int = 0
    ) -> tuple[Tensor, Tensor | None]:
        """E(A) + lambda_U U(A) per row, and U(A) (None for a single world model). E is ``energy``'s:
        E_ctrl, -V or E_ctrl - lambda_V V, V read after ``horizon`` imagined chunks."""
        cfg = self.config
        members = self.member_predictions(latent, correction, actions)
        energy = self.prediction_energy(latent, members.mean(0), weights, horizon)
        if members.shape[0] == 1:
            return energy, None
        spread = disagreement(members, weights)
        return energy + cfg.disagreement_penalty * spread, spread

    def prediction_energy(
        self,
        latent: Tensor,
        prediction: Tensor,
        weights: Tensor,
        horizon: int = 0,
        env_rows: Tensor | None = None,
    ) -> Tensor:
        """``energy``'s E of next latents ``prediction`` (R, D) reached from ``latent`` (B or R rows) of
        the env rows ``env_rows`` (None: all)."""
        cfg = self.config
        energy = torch.zeros(prediction.shape[:1], device=prediction.device, dtype=prediction.dtype)
        if cfg.energy != "value":
            energy = self.expert_energy(prediction, weights, env_rows)
        if cfg.energy != "ctrl":
            final = self.imagine(self.rows(latent, prediction.shape[0]), prediction, horizon)
            energy = energy - (1.0 if cfg.energy == "value" else cfg.value_weight) * self.value(final)
        return energy

    @torch.no_grad()
    def imagine(self, latent: Tensor, prediction: Tensor, horizon: int) -> Tensor:
        """The latent after ``horizon`` more chunks (R, D): the base policy, conditioned on the last
        ``n_obs_steps`` (predicted) latents, samples each chunk and the world model predicts its outcome.
        One noise per imagined chunk, shared by every row, so candidates differ by their own chunk only."""
        if horizon == 0:
            return prediction
        if self.base_sampler is None:
            raise RuntimeError("The imagined horizon needs the sampler's base_sampler (set per chunk).")
        cfg = self.config
        frames = [latent] * (cfg.n_obs_steps - 1) + [prediction]
        for _ in range(horizon):
            cond = torch.cat(frames[-cfg.n_obs_steps :], dim=-1)
            shape = (1, cfg.horizon, cfg.action_feature.shape[0])
            noise = torch.randn(shape, generator=self.generator, device=latent.device, dtype=latent.dtype)
            chunk = self.base_sampler(cond, noise.expand(cond.shape[0], -1, -1).contiguous())
            frames.append(self.world_model(frames[-1], self.executed_chunk(chunk)))
        return frames[-1]

    def energy(self, actions: Tensor) -> Tensor:
        """E of every row's executed chunk, with this step's prediction."""
        return self.scored(self.latent, self.guidance_correction(), actions, self.weights())[0]

    def disagreement(self, actions: Tensor) -> Tensor:
        """U(A) of every row's executed chunk (zeros for a single world model); no expert search."""
        members = self.member_predictions(self.latent, self.guidance_correction(), actions)
        return disagreement(members, self.weights())

    def trusted(self, spread: Tensor, reference: Tensor) -> Tensor:
        """The disagreement gate: True where U <= kappa * U(reference) (everywhere without a gate)."""
        kappa = self.config.disagreement_gate
        if kappa is None:
            return torch.ones_like(spread, dtype=torch.bool)
        return spread <= kappa * reference

    def energy_gradient(
        self, sample: Tensor, x0_fn: Callable[[Tensor], tuple[Tensor, Tensor]] | None = None
    ) -> tuple[Tensor, Tensor | None, Tensor]:
        """grad of E_ctrl w.r.t. ``sample``, the U-Net output when ``x0_fn`` is given, and E_ctrl per row.

        Runs with autograd re-enabled even under ``torch.inference_mode()`` (how lerobot-eval and
        lerobot-rollout call the policy); inference tensors are cloned into normal ones first.
        """
        weights = self.weights()
        with torch.inference_mode(False), torch.enable_grad():
            noisy = sample.detach().clone().requires_grad_(True)
            latent = self.latent.detach().clone()
            correction = self.guidance_correction().detach().clone()
            model_output = None
            if x0_fn is None:
                actions = noisy
            else:
                model_output, actions = x0_fn(noisy)
            energy, _ = self.scored(latent, correction, actions, weights.clone())
            (gradient,) = torch.autograd.grad(energy.sum(), noisy)
        gate = self.gate_rows(sample.shape[0])
        if gate is not None:
            gradient = gradient * gate[:, None, None]
        return gradient.detach(), None if model_output is None else model_output.detach(), energy.detach()

    @torch.no_grad()
    def descent_step(self, x0: Tensor) -> Tensor:
        """The step form's shift of the x0 estimate: an RMS-``guidance_step`` move that lowers E_ctrl."""
        cfg = self.config
        # The gradient pass already evaluated E_ctrl(x0): the line search's reference, not recomputed.
        gradient, _, base_energy = self.energy_gradient(x0)
        executed = self.executed_chunk(gradient)
        rms = executed.pow(2).mean(dim=(1, 2)).sqrt()
        direction = -gradient / rms.clamp(min=1e-12)[:, None, None]
        direction = torch.where((rms > 0)[:, None, None], direction, torch.zeros_like(direction))
        shift = torch.zeros_like(x0)
        pending = rms > 0
        size = torch.full_like(rms, float(cfg.guidance_step))
        accepted_size = torch.zeros_like(rms)
        gated = cfg.disagreement_gate is not None
        reference = self.disagreement(x0) if gated else None
        refused = torch.zeros_like(rms, dtype=torch.bool)
        for _ in range(STEP_BACKTRACKS + 1):
            if not pending.any():
                break
            trial = x0 + size[:, None, None] * direction
            if cfg.clip_sample:
                trial = trial.clamp(-cfg.clip_sample_range, cfg.clip_sample_range)
            energy, spread = self.scored(self.latent, self.guidance_correction(), trial, self.weights())
            better = pending & (energy < base_energy)
            if gated:
                trusted = self.trusted(spread, reference)
                refused |= better & ~trusted
                better = better & trusted
            shift[better] = (trial - x0)[better]
            accepted_size[better] = size[better]
            pending = pending & ~better
            size = size / 2
        self.diagnostics.add("step_size", accepted_size)
        if gated:  # rows whose lower-energy trials were all untrusted: no step
            self.diagnostics.add("disagreement_refused", refused & (accepted_size == 0))
        return shift

    @torch.no_grad()
    def pick_candidates(self, samples: Tensor) -> Tensor:
        """Sample-and-rank: (B * N, horizon, A) candidates -> (B, horizon, A), the lowest E_ctrl each."""
        num = self.num_candidates
        energies, spread = self.scored(
            self.latent, self.guidance_correction(), samples, self.weights(), self.config.value_horizon_chunks
        )
        energies = energies.reshape(-1, num)
        self.last_candidate_energies = energies
        candidates = samples.reshape(-1, num, *samples.shape[1:])
        scores = (
            energies if self.candidate_ranker is None else self.candidate_ranker(self, candidates, energies)
        )
        if self.config.disagreement_gate is not None:
            # The first candidate (the denoised chunk, or the first sample) is the unguided reference.
            spread = spread.reshape(-1, num)
            trusted = self.trusted(spread, spread[:, :1])
            trusted[:, 0] = True  # the reference itself always runs
            self.diagnostics.add("disagreement_refused", ~trusted[:, 1:])
            scores = torch.where(trusted, scores, torch.full_like(scores, float("inf")))
        best = scores.argmin(dim=1)
        if self.gate is not None:  # gated-off rows run the first (unguided) candidate
            best = torch.where(self.gate > 0, best, torch.zeros_like(best))
        self.last_choice = best
        return candidates[torch.arange(len(best)), best]

    @torch.no_grad()
    def end_chunk(self, actions: Tensor) -> None:
        executed = self.executed_chunk(actions)
        members = self.world_model.member_predictions(self.latent, executed)
        open_loop = members.mean(0)
        if members.shape[0] > 1 and not self.memory.is_empty:
            self.diagnostics.add("disagreement", disagreement(members, self.weights()))
        retrievable = self.config.expert_retrieval == "latent" or self.episode_demos is not None
        if self.record and not self.memory.is_empty and retrievable:
            prediction = open_loop + self.guidance_correction()
            self.last_chunk_energy = self.expert_energy(prediction, self.weights())
        if self.deferred:
            self._pending = (self.latent, actions)
        else:
            self.observer.advance(self.latent, open_loop)

    def reset(self) -> None:
        self._pending = None
        self._executed = None
        self.episode_demos = None
        if self.candidate_ranker is not None:
            self.candidate_ranker.reset()

    def report_executed(self, executed: Tensor, upcoming: Tensor) -> None:
        """The actions (B, k, A) the robot ran since the last chunk and the ones it holds next (B, m, A)."""
        self._executed = (executed, upcoming)

    @torch.no_grad()
    def _advance_pending(self) -> None:
        """The deferred belief update, over the executed actions in pieces of T_a (the last one partial).

        Without a report the chunk ran as sampled (the synchronous case). A partial piece is padded with
        the actions the robot holds next (then its last action) and advances by its share of dt.
        """
        latent, actions = self._pending
        self._pending = None
        if self._executed is None:
            self.observer.advance(latent, self.world_model(latent, self.executed_chunk(actions)))
            return
        executed, upcoming = self._executed
        self._executed = None
        length = self.config.n_action_steps
        for start in range(0, executed.shape[1], length):
            piece = executed[:, start : start + length]
            taken = piece.shape[1]
            if taken < length:
                filler = torch.cat([upcoming.to(piece), piece[:, -1:].expand(-1, length, -1)], dim=1)
                piece = torch.cat([piece, filler[:, : length - taken]], dim=1)
            prediction = self.world_model(latent, piece.to(latent))
            fraction = taken / length
            self.observer.advance(latent, prediction, fraction)
            latent = latent + fraction * (prediction - latent)


def x0_weight(scheduler: DDIMScheduler | DDPMScheduler, timestep: int) -> float:
    """c_tau: d A^(tau-1) / d x0 in the scheduler's update (deterministic DDIM or the DDPM posterior mean)."""
    alphas_cumprod = scheduler.alphas_cumprod
    if isinstance(scheduler, DDIMScheduler):
        previous = timestep - scheduler.config.num_train_timesteps // scheduler.num_inference_steps
        alpha_bar_prev = alphas_cumprod[previous] if previous >= 0 else scheduler.final_alpha_cumprod
        return float(alpha_bar_prev.sqrt())
    if isinstance(scheduler, DDPMScheduler):
        previous = scheduler.previous_timestep(timestep)
        alpha_bar = alphas_cumprod[timestep]
        alpha_bar_prev = alphas_cumprod[previous] if previous >= 0 else scheduler.one
        beta = 1 - alpha_bar / alpha_bar_prev
        return float(alpha_bar_prev.sqrt() * beta / (1 - alpha_bar))
    raise TypeError(f"guidance_form=step supports DDIM and DDPM schedulers, got {type(scheduler).__name__}.")


class GuidedDiffusionModel(DiffusionModel):
    """LeRobot's DiffusionModel with world-model guidance on the last ``guided_denoising_steps`` steps.

    Only ``conditional_sample`` is overridden. With guidance inactive and one candidate it defers to
    LeRobot's own loop, so ``guidance=off`` (or strength 0) reproduces DiffusionPolicy exactly.
    ``guide`` is set by the policy.
    """

    guide: FeedbackGuide | None = None

    def conditional_sample(
        self,
        batch_size: int,
        global_cond: Tensor | None = None,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
    ) -> Tensor:
        guide = self.guide
        if guide is None:
            return super().conditional_sample(batch_size, global_cond, generator, noise)
        guide.begin_chunk(global_cond)
        guide.base_sampler = self._imagined_chunk
        guide.generator = generator
        num, denoised = guide.num_candidates, guide.denoised_per_observation
        rows = batch_size * denoised
        if noise is not None and noise.shape[0] != rows:
            raise ValueError(
                f"With num_candidates={num} and candidate_noise={guide.config.candidate_noise} the sampler "
                f"denoises {denoised} chunk(s) per observation: the noise must hold batch_size * {denoised} "
                f"= {rows} rows, got {noise.shape[0]}."
            )
        if denoised > 1:
            global_cond = global_cond.repeat_interleave(denoised, dim=0)
        if guide.active:
            sample = self._guided_sample(rows, global_cond, generator, noise)
        else:
            sample = super().conditional_sample(rows, global_cond, generator, noise)
        if guide.noisy_copies:
            sample = guide.noisy_candidates(sample, generator)
        if num > 1:
            sample = guide.pick_candidates(sample)
        guide.end_chunk(sample)
        return sample

    def _imagined_chunk(self, global_cond: Tensor, noise: Tensor) -> Tensor:
        """The base policy's unguided chunk for the imagined horizon, with ``value_horizon_denoising_steps``
        denoising steps (fewer than the policy's own: a coarse chunk, cheap enough for every candidate)."""
        steps = self.config.value_horizon_denoising_steps or self.num_inference_steps
        own, self.num_inference_steps = self.num_inference_steps, steps
        try:
            return super().conditional_sample(global_cond.shape[0], global_cond, None, noise)
        finally:
            self.num_inference_steps = own

    def _guided_sample(
        self, batch_size: int, global_cond: Tensor, generator: torch.Generator | None, noise: Tensor | None
    ) -> Tensor:
        cfg, scheduler, guide = self.config, self.noise_scheduler, self.guide
        if noise is None:
            param = next(self.parameters())
            shape = (batch_size, cfg.horizon, cfg.action_feature.shape[0])
            noise = torch.randn(shape, dtype=param.dtype, device=param.device, generator=generator)
        sample = noise
        scheduler.set_timesteps(self.num_inference_steps)
        timesteps = scheduler.timesteps
        first_guided = len(timesteps) - cfg.guided_denoising_steps
        alphas_cumprod = scheduler.alphas_cumprod.to(sample.device)
        for step_index, t in enumerate(timesteps):
            t_batch = torch.full(sample.shape[:1], t, dtype=torch.long, device=sample.device)
            alpha_bar = alphas_cumprod[t]
            if step_index < first_guided:
                model_output = self.unet(sample, t_batch, global_cond=global_cond)
            elif cfg.guidance_form == "score":
                model_output = self._guided_model_output(sample, t_batch, global_cond, alpha_bar)
            else:
                model_output = self.unet(sample, t_batch, global_cond=global_cond)
                self._record_clipping(sample, model_output, alpha_bar)
                out = scheduler.step(model_output, t, sample, generator=generator)
                # Gated-off rows get a zero gradient in energy_gradient, hence no step.
                shift = guide.descent_step(out.pred_original_sample)
                sample = out.prev_sample + x0_weight(scheduler, int(t)) * shift
                continue
            sample = scheduler.step(model_output, t, sample, generator=generator).prev_sample
        return sample

    def _record_clipping(self, sample: Tensor, model_output: Tensor, alpha_bar: Tensor) -> None:
        cfg = self.config
        if not cfg.clip_sample:
            return
        if cfg.prediction_type == "epsilon":
            x0 = (sample - (1 - alpha_bar).sqrt() * model_output) / alpha_bar.sqrt()
        else:
            x0 = model_output
        self.guide.diagnostics.add("clip_fraction", (x0.abs() > cfg.clip_sample_range).float().mean())

    def _guided_model_output(
        self, sample: Tensor, t_batch: Tensor, global_cond: Tensor, alpha_bar: Tensor
    ) -> Tensor:
        cfg, guide = self.config, self.guide
        sigma = (1 - alpha_bar).sqrt()
        if cfg.guidance_grad == "x0":

            def x0_fn(noisy: Tensor) -> tuple[Tensor, Tensor]:
                # Runs inside the autograd block: clone inference tensors into normal ones.
                cond, steps, abar = global_cond.clone(), t_batch.clone(), alpha_bar.clone()
                output = self.unet(noisy, steps, global_cond=cond)
                if cfg.prediction_type == "sample":
                    return output, output
                return output, (noisy - (1 - abar).sqrt() * output) / abar.sqrt()

            gradient, model_output, _ = guide.energy_gradient(sample, x0_fn)
        else:
            model_output = self.unet(sample, t_batch, global_cond=global_cond)
            gradient, _, _ = guide.energy_gradient(sample)
        scale = cfg.guidance_scale
        if cfg.prediction_type == "epsilon":
            # s~ = s - lambda grad E with s = -eps / sigma  =>  eps~ = eps + lambda sigma grad E.
            guided = model_output + scale * sigma * gradient
        else:
            # Same shift on the x0 prediction: x0~ = x0 - lambda (1 - alpha_bar) / sqrt(alpha_bar) grad E.
            guided = model_output - scale * (1 - alpha_bar) / alpha_bar.sqrt() * gradient
        ratio = (guided - model_output).flatten(1).norm(dim=1) / model_output.flatten(1).norm(dim=1).clamp(
            min=1e-12
        )
        guide.diagnostics.add("guidance_to_eps_ratio", ratio)
        self._record_clipping(sample, guided, alpha_bar)
        return guided
