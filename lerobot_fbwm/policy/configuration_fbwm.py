"""Configuration of the ``fbwm`` policy: LeRobot's diffusion policy plus a feedback world model.

Every baseline and ablation of the paper is a switch on this config, so one checkpoint serves all of
them (``--policy.guidance``, ``--policy.action_aware_beta``, ``--policy.feedback_gain``, ...).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

from lerobot.configs import FeatureType, NormalizationMode, PreTrainedConfig
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.utils.constants import OBS_ENV_STATE, OBS_STATE

from lerobot_fbwm.policy.field_names import STRENGTH_FIELD  # noqa: F401  (re-exported: the policy's name for it)

GUIDANCE_MODES = ("off", "open_loop", "feedback")
GUIDANCE_GRADIENTS = ("noisy_action", "x0")
GUIDANCE_FORMS = ("score", "step")
# The config field that holds the guidance strength of each form: lambda (score) or eta (step).
FEEDBACK_SOURCES = ("observation", "belief")
# What guidance minimises (docs/method.md): the paper's E_ctrl, the learned success value -V, or both.
ENERGIES = ("ctrl", "value", "mixed")
# The fields a trained checkpoint may switch at run time (FeedbackGuidedDiffusionPolicy.configure_guidance):
# every baseline and ablation is a setting of these on one checkpoint.
GUIDANCE_FIELDS = (
    "guidance",
    "guidance_form",
    "guidance_scale",
    "guidance_step",
    "guided_denoising_steps",
    "action_aware_beta",
    "feedback_gain",
    "feedback_dt",
    "feedback_source",
    "guidance_grad",
    "num_candidates",
    "candidate_noise",
    "guidance_gate_quantile",
    "disagreement_penalty",
    "disagreement_gate",
    "energy",
    "value_weight",
    "value_horizon_chunks",
    "value_horizon_denoising_steps",
    "value_gate_threshold",
    "expert_retrieval",
    "context_demos",
)
# Renamed fields: old name -> (new name, the warning that reading the old one gives).
DEPRECATED_FIELDS = {
    "guidance_steps": (
        "guided_denoising_steps",
        "`guidance_steps` is deprecated: it is now `guided_denoising_steps` (tau_g, the number of guided "
        "denoising steps; not `guidance_step`, eta). The old name still works for now.",
    ),
}
# How the guidance energy finds its expert latent (expert_memory.py): the paper's nearest latent over the
# whole memory, or the nearest among the frames of the demos nearest in episode context.
EXPERT_RETRIEVALS = ("latent", "context")
# `feedback_gain` value that selects the gain stored by calibration (feedback_gain.py).
CALIBRATED_GAIN = "calibrated"
POLICY_TYPE = "fbwm"
# The diffusion RGB encoder (ResNet, stride 32, then spatial softmax) needs a feature map of at least
# 1x1; below 32 px per side the backbone output is empty.
MIN_IMAGE_SIDE = 32


@PreTrainedConfig.register_subclass(POLICY_TYPE)
@dataclass
class FeedbackGuidedDiffusionConfig(DiffusionConfig):
    """Diffusion policy guided by a latent world model with a feedback observer (docs/method.md).

    Guidance:
        guidance: ``off`` (base diffusion policy), ``open_loop`` (standard world-model guidance, LPB
            style: the energy uses the raw prediction f(z, A)) or ``feedback`` (the paper's corrected
            prediction f(z, A) + dt * L * e).
        guidance_form: ``score`` (the paper: lambda * sigma * grad E added to the predicted noise) or
            ``step`` (project choice: the x0 estimate takes a line-searched step of RMS size
            ``guidance_step`` down the energy, re-noised by the sampler; see guidance.py).
        guidance_scale: lambda, the weight of the energy gradient in the guided score (``score`` form).
        guidance_step: eta, the step of the ``step`` form in normalised action units.
        guided_denoising_steps: tau_g, how many of the last (low-noise) denoising steps are guided.
        action_aware_beta: beta in [0, 1]; 0 gives uniform weights, 1 the full controllability weights.
        feedback_gain: L, a positive scalar, one value per latent dimension (diagonal gain, zeros
            allowed on single dimensions), or ``calibrated``: the per-dimension gain that calibration
            derived from the demos' residual autocorrelation and stored in the expert memory.
        feedback_dt: dt, the duration of one control step (one executed chunk). Only L * dt matters.
        feedback_source: ``observation`` (the paper's main-text equation: f(z_t, A) + dt L e_t) or
            ``belief`` (its appendix: the prediction starts from the belief z_bar_t,
            f(z_t, A) - (I - dt L) e_t).
        num_candidates: N > 1 samples N chunks per observation in one batch and executes the one with
            the lowest energy (sample-and-rank; combines with gradient guidance, whose strength may be 0).
        candidate_noise: sigma > 0 (normalised action units) makes sample-and-rank's candidates cheap and
            diverse: one chunk is denoised and N - 1 copies of it get N(0, sigma^2) noise (clipped to the
            sampler's clip range), instead of denoising N chunks; 0 ranks the policy's own N samples.
        guidance_gate_quantile: guide only observations whose latent is farther from the expert memory
            than this quantile of held-out demo distances (e.g. 0.95); None guides always.
        disagreement_penalty: lambda_U >= 0, the weight of the world-model ensemble's disagreement U(A) in
            the energy, E = E_ctrl + lambda_U U (a trust-region penalty: chunks the members disagree on are
            chunks the model was not trained on). Needs ``wm_ensemble_size`` >= 2.
        disagreement_gate: kappa > 0 (or None): a candidate of sample-and-rank, or a step of the step
            form, is allowed only if its disagreement is at most kappa times that of the unguided chunk
            (the first candidate, the x0 estimate before the step). Needs ``wm_ensemble_size`` >= 2; not
            with the score form.
        guidance_grad: ``noisy_action`` (gradient w.r.t. the noisy sample, as in the paper; costs world
            model backward passes only) or ``x0`` (gradient of the energy of the Tweedie estimate
            x0(A_tau), back-propagated through the U-Net: one extra U-Net backward per guided step).
        energy: what guidance and sample-and-rank minimise: ``ctrl`` (the paper's E_ctrl, the distance
            of the predicted latent to its nearest expert latent), ``value`` (E = -V(z_pred), the learned
            success value of the predicted latent) or ``mixed`` (E_ctrl - value_weight * V). ``value``
            and ``mixed`` need a checkpoint with a trained value (``value_head``).
        value_weight: lambda_V of ``energy=mixed``.
        value_horizon_chunks: H >= 0 imagined chunks after the candidate's: the world model rolls its
            prediction forward H chunks, the base policy acting on the predicted latents (unguided, noise
            shared by all candidates), and V is read at the end. Sample-and-rank only (H > 0 needs
            ``num_candidates`` >= 2).
        value_horizon_denoising_steps: denoising steps of each imagined chunk (None: the policy's own).
            1 takes the U-Net's first x0 estimate, a coarse chunk at a tenth of the cost with DDIM-10.
        value_gate_threshold: guide only observations whose value V(z_t) is below this (predicted
            success is low); None guides always. Needs a value.
        expert_retrieval: how E_ctrl finds its expert latent: ``latent`` (the paper's Eq. 5, the nearest
            latent of the whole memory) or ``context`` (the nearest among the frames of the
            ``context_demos`` demos whose episode context, the goal and the objects' start poses, is
            nearest to the live episode's; for scenes drawn per episode). ``context`` needs a memory
            built with contexts (this version's calibration).
        context_demos: K, the demos context retrieval searches (1: the one nearest in context).

    World model f_theta(z_t, A_t) -> z_{t+1} (a small Transformer over latent + action tokens):
        wm_dim, wm_depth, wm_heads, wm_dropout: width, number of layers, attention heads, dropout.
        wm_lr, wm_weight_decay: its own optimizer parameter group.
        wm_loss_weight: weight of ``wm_loss`` in the training loss.
        wm_start_step: training step from which the world model is trained (its loss is 0 before).
        wm_adversarial_latent_factor, wm_adversarial_action_factor: > 0 trains the world model
            adversarially (Adversarial World Modeling, Parthasarathy et al. 2025): each sample's z_t and
            executed chunk take one FGSM step of the one-step loss inside a ball whose radius is that
            factor times the batch's typical per-sample standard deviation (the anchor: 0.02 for
            proprioception and actions), and the loss is taken there against the unperturbed target.
            0 and 0 train on the data as it is.
        wm_ensemble_size: K, the number of independently initialised world models (1: one model). The
            prediction is their mean; their disagreement feeds ``disagreement_penalty`` and
            ``disagreement_gate``. Costs K world-model passes per energy evaluation.
        freeze_world_model: keep a loaded world model (``load_base_world_model``) as it is: no world-model
            loss and no parameter group. With a frozen policy only the success value then trains.
        world_model_only_from_episode: episodes of the training dataset with this index or higher train
            the world model only: the diffusion loss and the expert memory never see them. For
            perturbed-execution data (``lerobot-fbwm-collect --action_noise_std``) appended after the
            demos; None trains both on every episode.

    Success value V(z) (value.py; docs/method.md, "Beyond the paper"):
        value_head: build the value head (a small MLP on the per-frame latent) and train it on the
            dataset's per-frame ``next.success`` labels, with the discounted success-to-go as its target.
        value_dim, value_depth: its width and number of hidden layers.
        value_lr, value_weight_decay: its own optimizer parameter group.
        value_discount: gamma per control step (one executed chunk) of the success-to-go target.
        value_loss_weight: weight of ``value_loss`` in the training loss.

    Expert memory and controllability weights (computed with the final encoder when training saves a
    checkpoint, or by ``lerobot-fbwm-calibrate``):
        memory_max_frames: cap on the number of expert latents (uniformly spaced frames); None = all.
        memory_on_save: build memory + weights whenever ``lerobot-train`` saves a checkpoint, so the
            checkpoint is ready for guided inference.
        controllability_num_states: M, demo states at uniformly spaced indices (paper: 200).
        controllability_num_actions: demo action chunks per state (paper: 32).
        calibration_batch_size: batch size when encoding the dataset.

    Normalisation:
        normalization_mapping: LeRobot's diffusion mapping plus ``ENV: MIN_MAX``. LeRobot's own has no
            ``ENV`` entry, so ``observation.environment_state`` (object and goal positions) would enter
            the policy, the latent and the expert memory in raw metres, at a scale 5-10x below the
            normalised joints, and the nearest-neighbour search and the energy would all but ignore it.
        normalization_min_range_ratio: an observation dim whose demo range (std) is below this
            fraction of the median over its feature's dims is treated as constant and normalised with
            that median scale (0 keeps only exactly constant dims), so a joint the demos never move
            does not blow up when a perturbed start moves it.
        input_clip_margin: normalised MIN_MAX state / environment-state inputs are clamped to
            [-1 - m, 1 + m] (a gripper closed on nothing reads -2.5 against demos that only close on a
            cube); None disables the clamp.

    Wrapping a trained plain ``diffusion`` checkpoint:
        base_policy_path: local dir or Hub repo id of a LeRobot ``diffusion`` policy. Its architecture
            fields (read when the policy is built: ``adopt_base_policy_architecture``) and weights are
            taken over, the diffusion policy is frozen and only the world model is trained
            (``--policy.type=fbwm --policy.base_policy_path=...``). The normalisation stats
            are the wrapped checkpoint's own, whatever the training dataset: its weights expect them.
        freeze_base_policy: False fine-tunes the wrapped diffusion weights together with the world
            model instead of freezing them (e.g. on demos plus rollouts, the Mixed / Filtered BC
            baselines).
        load_base_world_model: also start the world model from the wrapped checkpoint's (which must
            then be an ``fbwm`` checkpoint) instead of from scratch.
    """

    # Offline-safe defaults: no ImageNet download at construction; group norm is then allowed.
    pretrained_backbone_weights: str | None = None
    use_group_norm: bool = True
    # LeRobot defaults this to True, which makes every local training run require a Hub repo id.
    push_to_hub: bool = False

    # ---- Guidance, core: the paper's fields, the ones a user tunes (docs/configuration.md, "Guidance";
    # equations in docs/method.md).
    # Off by default: no guided setting has yet beaten the unguided policy on the bench's tasks. On the
    # quick preset's r1lite pick_place policy (validation seeds 10000-10029, ID / OOD) off scored
    # 0.83 / 0.67 and feedback guidance at these defaults 0.47 / 0.33; a 0.95 OOD gate, eta = 0.03 or a
    # context-matched expert search got closest (0.80 / 0.63) but not above. Turn it on with
    # --policy.guidance=feedback once lerobot-fbwm-bench shows a gain on validation seeds.
    guidance: str = "off"
    # The step form on the last 3 denoising steps, because the paper's score form raised the executed
    # chunk's energy on the bench's checkpoints; eta is the step that lerobot-fbwm-bench's validation
    # picks on its tasks (docs/results/), larger steps lose there. Tune both on your own
    # checkpoint's validation starts.
    guidance_form: str = "step"
    guidance_scale: float = 1.0
    guidance_step: float = 0.01
    guided_denoising_steps: int = 3
    # Deprecated name of guided_denoising_steps (one letter from guidance_step, eta): still read from the
    # command line and from checkpoints saved before the rename, with a warning.
    guidance_steps: int | None = None
    action_aware_beta: float = 0.5
    feedback_gain: float | list[float] | str = 0.5
    feedback_dt: float = 1.0
    feedback_source: str = "observation"
    # ---- Guidance, experimental: the project's additions beyond the paper, none on by default.
    guidance_grad: str = "noisy_action"
    num_candidates: int = 1
    candidate_noise: float = 0.0
    guidance_gate_quantile: float | None = None
    disagreement_penalty: float = 0.0
    disagreement_gate: float | None = None
    # The paper's energy stays the default: the value is an addition beside it (docs/method.md).
    energy: str = "ctrl"
    value_weight: float = 1.0
    value_horizon_chunks: int = 0
    value_horizon_denoising_steps: int | None = 1
    value_gate_threshold: float | None = None
    expert_retrieval: str = "latent"
    context_demos: int = 1

    # ---- Latent world model, core.
    wm_dim: int = 128
    wm_depth: int = 2
    wm_heads: int = 4
    wm_dropout: float = 0.0
    wm_lr: float = 3e-4
    wm_weight_decay: float = 1e-5
    wm_loss_weight: float = 1.0
    wm_start_step: int = 0
    # ---- Latent world model, experimental.
    wm_adversarial_latent_factor: float = 0.0
    wm_adversarial_action_factor: float = 0.0
    wm_ensemble_size: int = 1
    freeze_world_model: bool = False
    world_model_only_from_episode: int | None = None

    # ---- Learned success value V(z), experimental.
    value_head: bool = False
    value_dim: int = 128
    value_depth: int = 2
    value_lr: float = 1e-3
    value_weight_decay: float = 1e-5
    value_discount: float = 0.95
    value_loss_weight: float = 1.0

    # ---- Expert latent memory and action-aware (controllability) weights, core.
    memory_max_frames: int | None = None
    memory_on_save: bool = True
    controllability_num_states: int = 200
    controllability_num_actions: int = 32
    calibration_batch_size: int = 256

    # ---- Normalisation and inputs, core.
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.MEAN_STD,
            "STATE": NormalizationMode.MIN_MAX,
            "ENV": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )
    # Near-constant demo dims get their feature's typical scale (processor_fbwm.widen_degenerate_stats).
    normalization_min_range_ratio: float = 0.01
    input_clip_margin: float | None = 1.0
    # The dataset's action names, which LeRobot's make_policy fills in at training time and the checkpoint
    # keeps. lerobot-rollout orders the robot's actions by them, and the bench's evaluator refuses an env
    # whose names differ: r1lite's delta and absolute modes share a shape but not a meaning.
    action_feature_names: list[str] | None = None

    # ---- Wrapping an already trained LeRobot diffusion checkpoint (frozen; only the world model trains), core.
    base_policy_path: str | None = None
    freeze_base_policy: bool = True
    load_base_world_model: bool = False

    def __post_init__(self) -> None:
        # Validation only: no file or Hub access here (the wrapped checkpoint is read by
        # adopt_base_policy_architecture, at policy construction).
        for old, (new, message) in DEPRECATED_FIELDS.items():
            if getattr(self, old) is not None:
                warnings.warn(message, FutureWarning, stacklevel=2)
                setattr(self, new, getattr(self, old))
                setattr(self, old, None)
        if self.base_policy_path is None and (self.load_base_world_model or not self.freeze_base_policy):
            raise ValueError(
                "`load_base_world_model` and `freeze_base_policy=false` act on the checkpoint named by "
                "`base_policy_path`, which is not set."
            )
        super().__post_init__()
        if self.guidance not in GUIDANCE_MODES:
            raise ValueError(f"`guidance` must be one of {GUIDANCE_MODES}, got {self.guidance!r}.")
        if self.guidance_grad not in GUIDANCE_GRADIENTS:
            raise ValueError(
                f"`guidance_grad` must be one of {GUIDANCE_GRADIENTS}, got {self.guidance_grad!r}."
            )
        if self.guidance_form not in GUIDANCE_FORMS:
            raise ValueError(f"`guidance_form` must be one of {GUIDANCE_FORMS}, got {self.guidance_form!r}.")
        if self.feedback_source not in FEEDBACK_SOURCES:
            raise ValueError(
                f"`feedback_source` must be one of {FEEDBACK_SOURCES}, got {self.feedback_source!r}."
            )
        if self.guidance_step < 0:
            raise ValueError(f"`guidance_step` (eta) must be >= 0, got {self.guidance_step}.")
        if self.num_candidates < 1:
            raise ValueError(f"`num_candidates` must be >= 1, got {self.num_candidates}.")
        if not (math.isfinite(self.candidate_noise) and self.candidate_noise >= 0):
            raise ValueError(f"`candidate_noise` must be a finite value >= 0, got {self.candidate_noise}.")
        if self.candidate_noise > 0 and self.num_candidates < 2:
            raise ValueError(
                f"`candidate_noise` ({self.candidate_noise}) makes the N - 1 noisy copies of sample-and-rank; "
                "it needs `num_candidates` >= 2."
            )
        if self.guidance_gate_quantile is not None and not 0.0 < self.guidance_gate_quantile < 1.0:
            raise ValueError(
                f"`guidance_gate_quantile` must lie in (0, 1) or be None, got {self.guidance_gate_quantile}."
            )
        if not 0.0 <= self.action_aware_beta <= 1.0:
            raise ValueError(f"`action_aware_beta` (beta) must lie in [0, 1], got {self.action_aware_beta}.")
        if self.guidance_scale < 0:
            raise ValueError(f"`guidance_scale` (lambda) must be >= 0, got {self.guidance_scale}.")
        if not 0 <= self.guided_denoising_steps <= self.resolved_num_inference_steps:
            raise ValueError(
                f"`guided_denoising_steps` ({self.guided_denoising_steps}) must lie in [0, number of denoising steps at "
                f"inference = {self.resolved_num_inference_steps}]."
            )
        if self.n_action_steps > self.horizon - self.n_obs_steps + 1:
            raise ValueError(
                f"`n_action_steps` ({self.n_action_steps}) must be <= horizon - n_obs_steps + 1 "
                f"({self.horizon - self.n_obs_steps + 1}): the executed chunk must lie inside the horizon."
            )
        for name in ("controllability_num_states", "controllability_num_actions", "calibration_batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"`{name}` must be >= 1, got {getattr(self, name)}.")
        if not 0.0 <= self.normalization_min_range_ratio < 1.0:
            raise ValueError(
                "`normalization_min_range_ratio` must lie in [0, 1), got "
                f"{self.normalization_min_range_ratio}."
            )
        if self.input_clip_margin is not None and not self.input_clip_margin >= 0:
            raise ValueError(f"`input_clip_margin` must be >= 0 or None, got {self.input_clip_margin}.")
        for name in ("wm_adversarial_latent_factor", "wm_adversarial_action_factor"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"`{name}` must be a finite value >= 0, got {value}.")
        if self.wm_ensemble_size < 1:
            raise ValueError(f"`wm_ensemble_size` must be >= 1, got {self.wm_ensemble_size}.")
        if not (math.isfinite(self.disagreement_penalty) and self.disagreement_penalty >= 0):
            raise ValueError(
                f"`disagreement_penalty` must be a finite value >= 0, got {self.disagreement_penalty}."
            )
        if self.disagreement_gate is not None and not (
            math.isfinite(self.disagreement_gate) and self.disagreement_gate > 0
        ):
            raise ValueError(
                f"`disagreement_gate` must be a finite value > 0 or None, got {self.disagreement_gate}."
            )
        uses_disagreement = self.disagreement_penalty > 0 or self.disagreement_gate is not None
        if uses_disagreement and self.wm_ensemble_size < 2:
            raise ValueError(
                "`disagreement_penalty` and `disagreement_gate` read the disagreement of a world-model "
                f"ensemble; this policy has wm_ensemble_size={self.wm_ensemble_size} (train with "
                "--policy.wm_ensemble_size=5, for example)."
            )
        if self.disagreement_gate is not None and self.guidance_form == "score":
            raise ValueError(
                "`disagreement_gate` gates sample-and-rank's candidates and the step form's steps; the score "
                "form has no step to refuse. Use --policy.guidance_form=step or disagreement_penalty."
            )
        self._check_value()
        if self.world_model_only_from_episode is not None and self.world_model_only_from_episode < 1:
            raise ValueError(
                "`world_model_only_from_episode` must be >= 1 (the demos come first), got "
                f"{self.world_model_only_from_episode}."
            )
        if self.wm_dim % self.wm_heads != 0:
            raise ValueError(f"`wm_dim` ({self.wm_dim}) must be divisible by `wm_heads` ({self.wm_heads}).")
        self._check_gain()

    def _check_value(self) -> None:
        if self.energy not in ENERGIES:
            raise ValueError(f"`energy` must be one of {ENERGIES}, got {self.energy!r}.")
        uses_value = self.energy != "ctrl" or self.value_gate_threshold is not None
        if uses_value and not self.value_head:
            raise ValueError(
                f"energy={self.energy!r} / value_gate_threshold read the learned success value, and this "
                "policy has none (value_head=false). Train one on rollouts with success labels: "
                "lerobot-train --policy.type=fbwm --policy.base_policy_path=<this checkpoint> "
                "--policy.load_base_world_model=true --policy.freeze_world_model=true "
                "--policy.value_head=true (docs/training.md), or use --policy.energy=ctrl."
            )
        if not (math.isfinite(self.value_weight) and self.value_weight >= 0):
            raise ValueError(
                f"`value_weight` (lambda_V) must be a finite value >= 0, got {self.value_weight}."
            )
        if self.value_horizon_chunks < 0:
            raise ValueError(f"`value_horizon_chunks` must be >= 0, got {self.value_horizon_chunks}.")
        if self.value_horizon_chunks > 0 and (self.energy == "ctrl" or self.num_candidates < 2):
            raise ValueError(
                "`value_horizon_chunks` > 0 imagines chunks after each candidate of sample-and-rank and reads "
                "the value at the end: it needs energy=value or mixed and num_candidates >= 2 (the gradient "
                "forms see one chunk)."
            )
        steps = self.value_horizon_denoising_steps
        if steps is not None and not 1 <= steps <= self.resolved_num_inference_steps:
            raise ValueError(
                f"`value_horizon_denoising_steps` must lie in [1, {self.resolved_num_inference_steps}] or be None, "
                f"got {steps}."
            )
        if self.expert_retrieval not in EXPERT_RETRIEVALS:
            raise ValueError(
                f"`expert_retrieval` must be one of {EXPERT_RETRIEVALS}, got {self.expert_retrieval!r}."
            )
        if self.context_demos < 1:
            raise ValueError(f"`context_demos` must be >= 1, got {self.context_demos}.")
        if self.value_gate_threshold is not None and not 0.0 < self.value_gate_threshold <= 1.0:
            raise ValueError(
                f"`value_gate_threshold` must lie in (0, 1] or be None, got {self.value_gate_threshold}."
            )
        if not 0.0 < self.value_discount <= 1.0:
            raise ValueError(f"`value_discount` (gamma) must lie in (0, 1], got {self.value_discount}.")
        for name in ("value_dim", "value_depth"):
            if getattr(self, name) < 1:
                raise ValueError(f"`{name}` must be >= 1, got {getattr(self, name)}.")
        if self.freeze_world_model and not self.load_base_world_model:
            raise ValueError(
                "`freeze_world_model` keeps a loaded world model as it is: it needs "
                "`load_base_world_model=true` (a world model trained from scratch cannot stay frozen)."
            )

    def adopt_base_policy_architecture(self) -> list[str]:
        """Copy the architecture fields of the wrapped checkpoint (``base_policy_path``) so its weights fit.

        The explicit step that reads the checkpoint (a local directory or the Hub); the policy runs it
        when it is constructed for training, never when a trained fbwm checkpoint is loaded (its config
        already holds the adopted fields). Returns the names of the fields that changed. Raises
        ValueError when the checkpoint cannot be read, and when it changes a field that sets the
        training windows (``n_obs_steps``, ``horizon``, ``n_action_steps``): ``lerobot-train`` builds
        the dataset from those before the policy exists, so they must be given on the command line.
        """
        from lerobot_fbwm.policy.base_policy import load_base_diffusion_config

        if self.base_policy_path is None:
            return []
        try:
            base = load_base_diffusion_config(self.base_policy_path, required=True)
        except FileNotFoundError as err:
            raise ValueError(f"`base_policy_path` {self.base_policy_path!r} cannot be read: {err}") from err
        changed = [
            name for name in DIFFUSION_ARCHITECTURE_FIELDS if getattr(self, name) != getattr(base, name)
        ]
        windows = [name for name in WINDOW_FIELDS if name in changed]
        if windows:
            flags = " ".join(f"--policy.{name}={getattr(base, name)}" for name in windows)
            raise ValueError(
                f"The wrapped checkpoint {self.base_policy_path} was trained with "
                + ", ".join(f"{name}={getattr(base, name)}" for name in windows)
                + f", this config has {', '.join(f'{n}={getattr(self, n)}' for n in windows)}. They set the "
                f"training windows, which are built before the policy: pass {flags}."
            )
        for name in changed:
            setattr(self, name, getattr(base, name))
        self.__post_init__()  # validate the adopted combination
        return changed

    @property
    def resolved_num_inference_steps(self) -> int:
        return self.num_inference_steps if self.num_inference_steps is not None else self.num_train_timesteps

    @property
    def observation_delta_indices(self) -> list:
        # Past/current frames for the diffusion policy, plus the frame right after the executed chunk
        # as the world model's one-step target.
        return [*range(1 - self.n_obs_steps, 1), self.n_action_steps]

    @property
    def latent_dim(self) -> int:
        """Size of the per-frame latent z = psi(o): [state, rgb features per camera, env state]."""
        dim = self.robot_state_feature.shape[0] if self.robot_state_feature else 0
        dim += len(self.image_features) * 2 * self.spatial_softmax_num_keypoints
        if self.env_state_feature:
            dim += self.env_state_feature.shape[0]
        return dim

    def validate_features(self) -> None:
        if self.robot_state_feature is None:
            raise ValueError(
                f"The fbwm policy needs a `{OBS_STATE}` input feature (proprioception); got inputs "
                f"{sorted(self.input_features)}."
            )
        if self.action_feature is None or len(self.action_feature.shape) != 1:
            # A dataset without `action` reaches here as no output feature at all: say which is missing.
            got = self.output_features or "no output feature (the dataset has no `action`)"
            raise ValueError(f"The fbwm policy needs a 1-D `action` output feature, got {got}.")
        usable = {FeatureType.STATE, FeatureType.VISUAL, FeatureType.ENV}
        for key, feature in self.input_features.items():
            if feature.type not in usable:
                raise ValueError(
                    f"Input feature `{key}` has type {feature.type}, which the policy cannot use."
                )
            if feature.type in (FeatureType.STATE, FeatureType.ENV) and len(feature.shape) != 1:
                raise ValueError(f"Input feature `{key}` must be a vector, got shape {feature.shape}.")
            if feature.type is FeatureType.VISUAL:
                if len(feature.shape) != 3 or feature.shape[0] != 3:
                    raise ValueError(f"Camera `{key}` must be (3, H, W) RGB, got shape {feature.shape}.")
                side = min(self.crop_shape or self.resize_shape or feature.shape[1:])
                if side < MIN_IMAGE_SIDE:
                    raise ValueError(
                        f"Camera `{key}` gives {side} px images to the encoder; it needs at least "
                        f"{MIN_IMAGE_SIDE} px per side."
                    )
        env_state_keys = [k for k, f in self.input_features.items() if f.type is FeatureType.ENV]
        if env_state_keys and env_state_keys != [OBS_ENV_STATE]:
            raise ValueError(f"Environment state must be called `{OBS_ENV_STATE}`, got {env_state_keys}.")
        super().validate_features()
        self._check_gain(self.latent_dim)

    def _check_gain(self, latent_dim: int | None = None) -> None:
        # Imported here: the observer module owns the stability check (docs/method.md, error dynamics).
        from lerobot_fbwm.policy.observer import check_feedback_gain

        if isinstance(self.feedback_gain, str):
            if self.feedback_gain != CALIBRATED_GAIN:
                raise ValueError(
                    f"`feedback_gain` must be a number, a list of numbers or {CALIBRATED_GAIN!r}, got "
                    f"{self.feedback_gain!r}."
                )
            if self.feedback_dt <= 0:
                raise ValueError(f"`feedback_dt` must be > 0, got {self.feedback_dt}.")
            return
        check_feedback_gain(self.feedback_gain, self.feedback_dt, latent_dim=latent_dim)


# Fields that set the dataset's sampling windows (observation_delta_indices, action_delta_indices).
WINDOW_FIELDS = ("n_obs_steps", "horizon", "n_action_steps")
# DiffusionConfig fields that define the network and the noise schedule of a diffusion checkpoint.
DIFFUSION_ARCHITECTURE_FIELDS = (
    "n_obs_steps",
    "horizon",
    "n_action_steps",
    "vision_backbone",
    "resize_shape",
    "crop_ratio",
    "crop_shape",
    "crop_is_random",
    "use_group_norm",
    "spatial_softmax_num_keypoints",
    "use_separate_rgb_encoder_per_camera",
    "down_dims",
    "kernel_size",
    "n_groups",
    "diffusion_step_embed_dim",
    "use_film_scale_modulation",
    "noise_scheduler_type",
    "num_train_timesteps",
    "beta_schedule",
    "beta_start",
    "beta_end",
    "prediction_type",
    "clip_sample",
    "clip_sample_range",
    "normalization_mapping",
)
