"""World-model guidance of the diffusion sampler (docs/method.md "Equations").

    E_ctrl(A) = sum_j w_j^(beta) ( z_pred_j(A) - z^E_{i*, j} )^2      energy of a candidate chunk
    eps~      = eps + lambda * sqrt(1 - alpha_bar_tau) * grad_A E_ctrl(A)   (epsilon prediction)

z_pred is the corrected prediction z_fb(A) = f(z_t, A) + dt L e_t for ``guidance=feedback`` and the
open-loop f(z_t, A) for ``guidance=open_loop``. Only the last ``guidance_steps`` denoising steps are
guided. The gradient goes through the world model only, w.r.t. the noisy sample A^(tau)
(``guidance_grad=noisy_action``), or through the U-Net's Tweedie estimate x0(A^(tau)) (``x0``).
"""

from __future__ import annotations

import torch
from lerobot.policies.diffusion.modeling_diffusion import DiffusionModel
from torch import Tensor

from lerobot_fbwm.configuration_fbwm import FeedbackGuidedDiffusionConfig
from lerobot_fbwm.controllability import action_aware_weights
from lerobot_fbwm.expert_memory import CALIBRATE_HINT, ExpertLatentMemory
from lerobot_fbwm.observer import FeedbackObserver
from lerobot_fbwm.world_model import LatentWorldModel


def control_energy(prediction: Tensor, memory: ExpertLatentMemory, weights: Tensor) -> Tensor:
    """E_ctrl: weighted squared distance of the predicted latent to its nearest expert latent."""
    _, nearest = memory.nearest(prediction)
    return (weights * (prediction - nearest) ** 2).sum(-1)


class FeedbackGuide:
    """Per-chunk glue between the sampler, the world model, the observer and the expert memory.

    The sampler calls ``begin_chunk`` with the observation conditioning (one control step t: the
    observer takes z_t and forms e_t), ``energy_gradient`` on the guided steps, and ``end_chunk`` with
    the clean chunk (the observer's belief update with the executed actions).
    """

    def __init__(
        self,
        config: FeedbackGuidedDiffusionConfig,
        world_model: LatentWorldModel,
        memory: ExpertLatentMemory,
        observer: FeedbackObserver,
    ):
        self.config = config
        self.world_model = world_model
        self.memory = memory
        self.observer = observer
        self.chunk_start = config.n_obs_steps - 1
        self.chunk_end = self.chunk_start + config.n_action_steps
        self.latent: Tensor | None = None
        self.last_chunk_energy: Tensor | None = None

    @property
    def active(self) -> bool:
        cfg = self.config
        return cfg.guidance != "off" and cfg.guidance_scale > 0 and cfg.guidance_steps > 0

    def weights(self) -> Tensor:
        return action_aware_weights(self.memory.controllability, self.config.action_aware_beta)

    def executed_chunk(self, actions: Tensor) -> Tensor:
        return actions[:, self.chunk_start : self.chunk_end]

    def current_latent(self, global_cond: Tensor) -> Tensor:
        """z_t: the last frame's slice of the diffusion conditioning (B, n_obs * D) -> (B, D)."""
        return global_cond.reshape(global_cond.shape[0], self.config.n_obs_steps, -1)[:, -1]

    def begin_chunk(self, global_cond: Tensor) -> None:
        if self.active and self.memory.is_empty:
            raise RuntimeError(
                f"guidance={self.config.guidance!r} needs the expert latent memory, but this policy has none. "
                f"{CALIBRATE_HINT} Or run with --policy.guidance=off."
            )
        self.latent = self.current_latent(global_cond)
        self.observer.observe(self.latent)

    def predict(self, latent: Tensor, correction: Tensor, actions: Tensor) -> Tensor:
        """z_pred(A) for full sampled sequences ``actions`` (B, horizon, A)."""
        return self.world_model(latent, self.executed_chunk(actions)) + correction

    def guidance_correction(self) -> Tensor:
        if self.config.guidance == "feedback":
            return self.observer.correction()
        return torch.zeros_like(self.latent)

    def energy_gradient(self, sample: Tensor, x0_fn=None) -> tuple[Tensor, Tensor | None]:
        """grad of E_ctrl w.r.t. the noisy sample; also returns the U-Net output in ``x0`` mode.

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
            energy = control_energy(self.predict(latent, correction, actions), self.memory, weights.clone())
            (gradient,) = torch.autograd.grad(energy.sum(), noisy)
        return gradient.detach(), None if model_output is None else model_output.detach()

    @torch.no_grad()
    def end_chunk(self, actions: Tensor) -> None:
        executed = self.executed_chunk(actions)
        open_loop = self.world_model(self.latent, executed)
        if not self.memory.is_empty:
            corrected = self.observer.corrected_prediction(open_loop)
            self.last_chunk_energy = control_energy(corrected, self.memory, self.weights())
        self.observer.advance(self.latent, open_loop)


class GuidedDiffusionModel(DiffusionModel):
    """LeRobot's DiffusionModel with world-model guidance on the last ``guidance_steps`` steps.

    Only ``conditional_sample`` is overridden. With guidance inactive it defers to LeRobot's own loop,
    so ``guidance=off`` reproduces DiffusionPolicy exactly. ``guide`` is set by the policy.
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
        if guide.active:
            sample = self._guided_sample(batch_size, global_cond, generator, noise)
        else:
            sample = super().conditional_sample(batch_size, global_cond, generator, noise)
        guide.end_chunk(sample)
        return sample

    def _guided_sample(
        self, batch_size: int, global_cond: Tensor, generator: torch.Generator | None, noise: Tensor | None
    ) -> Tensor:
        cfg, scheduler = self.config, self.noise_scheduler
        if noise is None:
            param = next(self.parameters())
            shape = (batch_size, cfg.horizon, cfg.action_feature.shape[0])
            noise = torch.randn(shape, dtype=param.dtype, device=param.device, generator=generator)
        sample = noise
        scheduler.set_timesteps(self.num_inference_steps)
        timesteps = scheduler.timesteps
        first_guided = len(timesteps) - cfg.guidance_steps
        alphas_cumprod = scheduler.alphas_cumprod.to(sample.device)
        for step_index, t in enumerate(timesteps):
            t_batch = torch.full(sample.shape[:1], t, dtype=torch.long, device=sample.device)
            if step_index < first_guided:
                model_output = self.unet(sample, t_batch, global_cond=global_cond)
            else:
                alpha_bar = alphas_cumprod[t]
                model_output = self._guided_model_output(sample, t_batch, global_cond, alpha_bar)
            sample = scheduler.step(model_output, t, sample, generator=generator).prev_sample
        return sample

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

            gradient, model_output = guide.energy_gradient(sample, x0_fn)
        else:
            model_output = self.unet(sample, t_batch, global_cond=global_cond)
            gradient, _ = guide.energy_gradient(sample)
        scale = cfg.guidance_scale
        if cfg.prediction_type == "epsilon":
            # s~ = s - lambda grad E with s = -eps / sigma  =>  eps~ = eps + lambda sigma grad E.
            return model_output + scale * sigma * gradient
        # Same shift expressed on the x0 prediction: x0~ = x0 - lambda (1 - alpha_bar) / sqrt(alpha_bar) grad E.
        return model_output - scale * (1 - alpha_bar) / alpha_bar.sqrt() * gradient
