"""``FeedbackGuidedDiffusionPolicy``: LeRobot's diffusion policy guided by a feedback world model.

Training (one ``lerobot-train`` run): ``dp_loss`` (LeRobot's diffusion loss, unchanged) plus
``wm_loss``, the one-step latent MSE of the world model f(z_t, A_t) against psi(o_{t+T_a}), with a
stop-gradient into the policy encoder. Inference: the sampler is guided on its last steps by the
energy of the (feedback-corrected) predicted latent against the nearest expert latent.
"""

from __future__ import annotations

import contextvars
import dataclasses
import logging
import os
import warnings
from pathlib import Path
from typing import Any

import torch
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot.policies.utils import populate_queues
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file
from torch import Tensor

from lerobot_fbwm.policy.base_policy import base_policy_weights_file, resolve_checkpoint_file
from lerobot_fbwm.policy.calibration import calibrate_policy, open_demo_dataset
from lerobot_fbwm.policy.configuration_fbwm import (
    CALIBRATED_GAIN,
    DEPRECATED_FIELDS,
    GUIDANCE_FIELDS,
    POLICY_TYPE,
    FeedbackGuidedDiffusionConfig,
)
from lerobot_fbwm.policy.expert_memory import (
    CALIBRATE_HINT,
    CONTEXT_HINT,
    EXPERT_MEMORY_FILE,
    ExpertLatentMemory,
)
from lerobot_fbwm.policy.guidance import FeedbackGuide, GuidedDiffusionModel
from lerobot_fbwm.policy.observer import FeedbackObserver
from lerobot_fbwm.policy.processor_fbwm import check_inputs, make_fbwm_pre_post_processors
from lerobot_fbwm.policy.value import EpisodeOutcomes, SuccessValue, value_loss
from lerobot_fbwm.policy.world_model import adversarial_inputs, ensemble_loss, make_world_model, masked_mean

# Set while ``from_pretrained`` builds the instance: its weights come from the checkpoint, so the
# wrapped base diffusion checkpoint must not be (re)loaded.
_LOADING_CHECKPOINT = contextvars.ContextVar("fbwm_loading_checkpoint", default=False)


class FeedbackGuidedDiffusionPolicy(DiffusionPolicy):
    """LeRobot's diffusion policy with a latent world model, an expert latent memory, action-aware
    weights and a feedback observer (``--policy.type=fbwm``; docs/method.md).

    Trained by ``lerobot-train`` like DiffusionPolicy: ``forward`` adds the world model's one-step latent
    loss to the diffusion loss. At inference ``select_action`` samples a chunk whose last denoising steps
    are guided by the energy of the (feedback-corrected) predicted latent against the nearest expert
    latent; ``configure_guidance`` switches guidance, feedback and weighting on one checkpoint, so every
    baseline and ablation of the paper runs from it. ``reset`` starts a new episode (the observer's state
    is per episode). ``from_pretrained`` also loads the expert memory, and ``calibrate`` rebuilds it.
    """

    config_class = FeedbackGuidedDiffusionConfig
    name = POLICY_TYPE

    def __init__(self, config: FeedbackGuidedDiffusionConfig, **kwargs: Any):
        # kwargs: `dataset_stats` / `dataset_meta` from lerobot-train's make_policy.
        wrapping = config.base_policy_path is not None and not _LOADING_CHECKPOINT.get()
        if wrapping:  # before the U-Net is built: it must have the wrapped checkpoint's shape
            adopted = config.adopt_base_policy_architecture()
            if adopted:
                logging.info("fbwm: took %s from the wrapped checkpoint.", ", ".join(adopted))
        rng_before_build = torch.random.get_rng_state()
        super().__init__(config, **kwargs)
        # DiffusionPolicy builds a plain DiffusionModel; the guided subclass is rebuilt from the same RNG
        # state, so its initial weights, its state-dict keys and what the RNG draws next are exactly those
        # of LeRobot's own build (a training seed gives the same policy as before).
        rng_after_build = torch.random.get_rng_state()
        torch.random.set_rng_state(rng_before_build)
        self.diffusion = GuidedDiffusionModel(config)
        torch.random.set_rng_state(rng_after_build)
        latent_dim = config.latent_dim
        self.world_model = make_world_model(
            config.wm_ensemble_size,
            latent_dim=latent_dim,
            action_dim=config.action_feature.shape[0],
            chunk_length=config.n_action_steps,
            width=config.wm_dim,
            depth=config.wm_depth,
            heads=config.wm_heads,
            dropout=config.wm_dropout,
        )
        # The learned success value V(z) (value.py): absent unless asked for, so older checkpoints load.
        self.value = (
            SuccessValue(latent_dim, width=config.value_dim, depth=config.value_depth)
            if config.value_head
            else None
        )
        self._episode_outcomes: EpisodeOutcomes | None = None
        self.expert_memory = ExpertLatentMemory(latent_dim)
        # Saved with the weights: gates `wm_start_step` and survives resume.
        self.register_buffer("train_step", torch.zeros((), dtype=torch.long))
        self.guide = FeedbackGuide(config, self.world_model, self.expert_memory, None, self.value)
        self._recording = False
        self._selecting = False
        self._repeat_served_frame = False
        self._rebuild_observer()
        self.diffusion.guide = self.guide
        self._dataset_meta = kwargs.get("dataset_meta")
        self._dataset_stats = kwargs.get("dataset_stats")
        self._memory_train_step: int | None = None
        if wrapping:
            self._load_base_policy(config.base_policy_path)

    # ------------------------------------------------------------------ wrapping a diffusion checkpoint
    @property
    def policy_frozen(self) -> bool:
        """Whether this policy wraps a diffusion checkpoint and keeps it frozen (only the world model,
        and the value if asked for, train)."""
        return self.config.base_policy_path is not None and self.config.freeze_base_policy

    def _load_base_policy(self, path: str) -> None:
        # The diffusion policy is taken over; the world model too only when asked (else from scratch).
        prefixes = ("diffusion.", "world_model.") if self.config.load_base_world_model else ("diffusion.",)
        state = {
            k: v for k, v in load_file(str(base_policy_weights_file(path))).items() if k.startswith(prefixes)
        }
        missing, unexpected = self.load_state_dict(state, strict=False)
        missing_loaded = [k for k in missing if k.startswith(prefixes)]
        if missing_loaded or unexpected:
            hint = (
                " `load_base_world_model` needs an fbwm checkpoint, with a world model of the same size."
                if any(k.startswith("world_model.") for k in missing_loaded)
                else ""
            )
            raise ValueError(
                f"The checkpoint {path} does not fit this fbwm config: missing {missing_loaded[:5]}, "
                f"unexpected {unexpected[:5]}.{hint}"
            )
        if self.policy_frozen:
            self.diffusion.requires_grad_(False)
        logging.info(
            "fbwm: %s the diffusion policy of %s; world model %s.",
            "wrapped (frozen)" if self.policy_frozen else "fine-tuning",
            path,
            "fine-tuned from it" if self.config.load_base_world_model else "trained from scratch",
        )

    def get_optim_params(self) -> list[dict]:
        """LeRobot's optimizer parameter groups: the diffusion model (unless frozen), the world model with
        its own learning rate and weight decay (unless frozen), and the success value when it trains."""
        cfg = self.config
        groups = [] if self.policy_frozen else [{"params": list(self.diffusion.parameters())}]
        if not cfg.freeze_world_model:
            groups.append(
                {
                    "params": list(self.world_model.parameters()),
                    "lr": cfg.wm_lr,
                    "weight_decay": cfg.wm_weight_decay,
                }
            )
        else:
            self.world_model.requires_grad_(False)
        if self.value is not None:
            groups.append(
                {
                    "params": list(self.value.parameters()),
                    "lr": cfg.value_lr,
                    "weight_decay": cfg.value_weight_decay,
                }
            )
        if not groups:
            raise ValueError(
                "Nothing to train: the policy and the world model are frozen and there is no value head "
                "(--policy.value_head=true trains one)."
            )
        return groups

    # ------------------------------------------------------------------ the latent psi(o)
    def encode_frames(self, frames: dict[str, Tensor]) -> Tensor:
        """psi(o) per frame: (B, S, ...) observation tensors -> (B, S, D) latents.

        Uses the diffusion policy's own conditioning encoder in eval mode (deterministic crop, as at
        deployment), without gradients: the world model never trains the policy encoder.
        """
        batch = {OBS_STATE: frames[OBS_STATE]}
        if self.config.image_features:
            batch[OBS_IMAGES] = torch.stack([frames[key] for key in self.config.image_features], dim=-4)
        if self.config.env_state_feature:
            batch[OBS_ENV_STATE] = frames[OBS_ENV_STATE]
        batch_size, num_frames = batch[OBS_STATE].shape[:2]
        was_training = self.diffusion.training
        self.diffusion.eval()
        try:
            with torch.no_grad():
                cond = self.diffusion._prepare_global_conditioning(batch)
        finally:
            self.diffusion.train(was_training)
        return cond.reshape(batch_size, num_frames, -1)

    # ------------------------------------------------------------------ training
    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        """The training loss: LeRobot's diffusion loss plus ``wm_loss_weight`` times the world model's
        one-step latent MSE (and the value loss when the value trains), with the logged parts.

        Each observation key holds ``n_obs_steps + 1`` frames: the policy's window plus the frame one
        chunk later, the world model's target (``observation_delta_indices``).
        """
        n_obs = self.config.n_obs_steps
        state = batch[OBS_STATE]
        if state.ndim != 3 or state.shape[1] != n_obs + 1:
            raise ValueError(
                f"fbwm training batches need {n_obs + 1} frames per observation key (n_obs_steps plus the "
                f"world model's look-ahead frame, see `observation_delta_indices`); got {tuple(state.shape)}."
            )
        observation_keys = [k for k in batch if k.startswith("observation.")]
        policy_batch = dict(batch)
        policy_batch.update({k: batch[k][:, :n_obs] for k in observation_keys})

        cfg = self.config
        loss = torch.zeros((), device=state.device)
        logged: dict[str, float] = {}
        # A frozen policy gets no gradient: running its U-Net only to log dp_loss cost a quarter of every
        # world-model-only step.
        if not self.policy_frozen:
            rows = self.policy_rows(batch)
            if rows is not None:
                policy_batch = {
                    k: v[rows.to(v.device)]
                    if isinstance(v, Tensor) and v.ndim and v.shape[0] == len(rows)
                    else v
                    for k, v in policy_batch.items()
                }
            if rows is None or rows.any():
                dp_loss, _ = super().forward(policy_batch)
            else:  # a batch of world-model-only frames: nothing for the diffusion loss
                dp_loss = torch.zeros((), device=state.device)
            loss = loss + dp_loss
            logged["dp_loss"] = float(dp_loss.detach())
        # After the diffusion loss, so that the adversarial option's random start leaves its noise as it is.
        if not cfg.freeze_world_model:
            wm_loss = self._world_model_loss(batch)
            loss = loss + cfg.wm_loss_weight * wm_loss
            logged["wm_loss"] = float(wm_loss.detach())
        if self.value is not None:
            value_loss = self._value_loss(batch)
            loss = loss + cfg.value_loss_weight * value_loss
            logged["value_loss"] = float(value_loss.detach())
        return loss, logged

    def policy_rows(self, batch: dict[str, Tensor]) -> Tensor | None:
        """(B,) True for the samples the diffusion loss may see: not from the world-model-only episodes
        (``world_model_only_from_episode``); None when every sample trains both."""
        start = self.config.world_model_only_from_episode
        if start is None:
            return None
        if "episode_index" not in batch:
            raise ValueError(
                "`world_model_only_from_episode` needs each sample's `episode_index` in the training batch "
                "(LeRobot datasets provide it)."
            )
        return torch.as_tensor(batch["episode_index"]).reshape(-1) < start

    def _world_model_loss(self, batch: dict[str, Tensor]) -> Tensor:
        n_obs = self.config.n_obs_steps
        if int(self.train_step) < self.config.wm_start_step:
            return torch.zeros((), device=batch[OBS_STATE].device)
        frames = {k: batch[k][:, n_obs - 1 : n_obs + 1] for k in self.config.input_features}
        latents = self.encode_frames(frames)  # (B, 2, D): z_t and z_{t+T_a}, both stop-gradient
        latent, target = latents[:, 0], latents[:, 1]
        executed = batch[ACTION][:, n_obs - 1 : n_obs - 1 + self.config.n_action_steps]
        pad = batch.get(f"{OBS_STATE}_is_pad")
        # The look-ahead frame may lie past the episode end.
        valid = None if pad is None else (~pad[:, n_obs]).to(latent.dtype)
        cfg = self.config
        if cfg.wm_adversarial_latent_factor > 0 or cfg.wm_adversarial_action_factor > 0:
            latent, executed = adversarial_inputs(
                self.world_model,
                latent,
                executed,
                target,
                cfg.wm_adversarial_latent_factor,
                cfg.wm_adversarial_action_factor,
                valid,
            )
        return masked_mean(ensemble_loss(self.world_model, latent, executed, target), valid)

    def _value_loss(self, batch: dict[str, Tensor]) -> Tensor:
        """BCE of V(z_t) against the success-to-go of the sample's frame (value.py), every sample."""
        if self._episode_outcomes is None:
            if self._dataset_meta is None:
                raise ValueError(
                    "Training the success value needs lerobot-train's dataset (its success labels)."
                )
            self._episode_outcomes = EpisodeOutcomes.from_dataset(
                self._dataset_meta.repo_id, self._dataset_meta.root
            )
        for key in ("episode_index", "index"):
            if key not in batch:
                raise ValueError(
                    f"Training the success value needs each sample's `{key}` (LeRobot datasets provide it)."
                )
        n_obs = self.config.n_obs_steps
        frames = {k: batch[k][:, n_obs - 1 : n_obs] for k in self.config.input_features}
        latent = self.encode_frames(frames)[:, 0]
        target = self._episode_outcomes.targets(
            torch.as_tensor(batch["episode_index"]).reshape(-1).to(latent.device),
            torch.as_tensor(batch["index"]).reshape(-1).to(latent.device),
            self.config.value_discount,
            self.config.n_action_steps,
        )
        return value_loss(self.value, latent, target).mean()

    def update(self) -> None:
        """Called by lerobot-train after every optimizer step."""
        self.train_step += 1

    # ------------------------------------------------------------------ inference
    def configure_guidance(self, **fields: Any) -> None:
        """Switch method at run time: any of ``GUIDANCE_FIELDS`` (``guidance``, ``guidance_step``,
        ``feedback_gain``, ...). Validates like the config does, rebuilds the observer and resets it.
        A deprecated field name (``guidance_steps``) is taken as its new one, with a warning.
        """
        for old in set(fields) & set(DEPRECATED_FIELDS):
            new, message = DEPRECATED_FIELDS[old]
            warnings.warn(message, FutureWarning, stacklevel=2)
            fields[new] = fields.pop(old)
        other = sorted(set(fields) - set(GUIDANCE_FIELDS))
        if other:
            raise ValueError(
                f"configure_guidance only switches the guidance fields {list(GUIDANCE_FIELDS)}; got {other}."
            )
        candidate = dataclasses.replace(self.config, **fields)  # runs __post_init__ validation
        candidate.validate_features()
        self._check_retrieval(candidate)
        for name, value in fields.items():
            setattr(self.config, name, value)
        self._rebuild_observer()
        self.reset()

    def _check_retrieval(self, config: FeedbackGuidedDiffusionConfig) -> None:
        """Context retrieval on a memory without the demos' contexts: refuse now, not at the first chunk."""
        memory = self.expert_memory
        guided = config.expert_retrieval == "context" and config.guidance != "off"
        if guided and not memory.is_empty and not memory.has_context:
            raise ValueError(
                "expert_retrieval=context, but this policy's expert memory holds no episode contexts "
                f"(memory written before context retrieval). {CONTEXT_HINT}"
            )

    def _rebuild_observer(self) -> None:
        """A fresh observer with the configured gain (``calibrated``: the one the expert memory holds)."""
        cfg = self.config
        gain, calibrated = cfg.feedback_gain, cfg.feedback_gain == CALIBRATED_GAIN
        if calibrated:
            stored = self.expert_memory.feedback_gain_dt.numel() > 0
            gain = self.expert_memory.calibrated_gain(cfg.feedback_dt) if stored else None
        self.observer = FeedbackObserver(
            gain, cfg.feedback_dt, cfg.latent_dim, allow_all_zero=calibrated, record=self._recording
        )
        self.guide.observer = self.observer

    def record_evaluation(self, enabled: bool = True) -> None:
        """Keep the evaluation-only records: the observer's per-step history and the executed chunk's
        energy (``guide.last_chunk_energy``). Off by default, so a deployed policy keeps constant memory
        and skips the extra nearest-neighbour search; the bench and the tests switch it on.
        """
        self._recording = enabled
        self.observer.record = enabled
        self.guide.record = enabled

    def reset(self) -> None:
        """Clear the observation/action queues and the feedback state (call at every episode start)."""
        super().reset()
        # DiffusionPolicy.__init__ calls reset() before the observer exists.
        if hasattr(self, "observer"):
            self.observer.reset()
            self.guide.reset()

    # ------------------------------------------------------------------ served (async inference)
    def serve_async(self, enabled: bool = True, repeat_current_frame: bool = True) -> None:
        """Served by a policy server (``lerobot_fbwm.robot.serving``): the robot runs a merge of overlapping
        chunks, so the observer's belief update waits for ``report_executed_actions`` at the next
        observation instead of assuming the sampled chunk ran. Without a report it still assumes so.

        A server sees one frame per chunk, so with ``n_obs_steps > 1`` the stacked frames would be a
        chunk apart instead of one control step (a history the policy never trained on).
        ``repeat_current_frame`` conditions on the current frame repeated instead, as at an episode start.
        """
        self.guide.deferred = enabled
        self._repeat_served_frame = enabled and repeat_current_frame
        self.reset()

    def report_executed_actions(self, executed: Tensor, upcoming: Tensor | None = None) -> None:
        """Normalised actions (k, A) the robot executed since the last chunk, and (m, A) it holds next
        (pads a partial chunk for the world model). Call before ``predict_action_chunk``."""
        if not self.guide.deferred:
            raise RuntimeError("report_executed_actions() needs serve_async() first.")
        action_dim = self.config.action_feature.shape[0]
        if upcoming is None:
            upcoming = executed[:0]
        for name, actions in (("executed", executed), ("upcoming", upcoming)):
            if actions.ndim != 2 or actions.shape[-1] != action_dim:
                raise ValueError(f"{name} actions must be (k, {action_dim}), got {tuple(actions.shape)}.")
        self.guide.report_executed(executed[None], upcoming[None])

    def _check_observation(self, batch: dict[str, Tensor]) -> None:
        # The same checks as the preprocessor's fbwm_check_inputs step, for callers that skip it.
        check_inputs(batch, {key: feature.shape for key, feature in self.config.input_features.items()})

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """A chunk for a batch of stacked frames (B, n_obs_steps, ...) or, as a policy server sends it,
        the current frame alone (B, ...): that one joins the observation queues, as in ``select_action``."""
        self._check_observation(batch)
        if not self._selecting and self._is_single_frame(batch):
            # A server's batch is a whole processed transition (``action: None`` included).
            batch = self._stack_cameras({k: v for k, v in batch.items() if k.startswith("observation.")})
            if self._repeat_served_frame:
                for key in batch:
                    if key in self._queues:
                        self._queues[key].clear()  # populate_queues then fills it with this frame
            self._queues = populate_queues(self._queues, batch)
        actions = super().predict_action_chunk(batch, noise=noise)
        if not torch.isfinite(actions).all():
            raise RuntimeError("The policy produced non-finite actions; none were returned.")
        return actions

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """The next action, as DiffusionPolicy's, from a guided chunk when guidance is on. The observation
        is checked first (feature shapes, NaN): bad input raises instead of producing an action."""
        self._check_observation(batch)
        self._selecting = True  # select_action queues the frame itself before predict_action_chunk
        try:
            return super().select_action(batch, noise=noise)
        finally:
            self._selecting = False

    def _is_single_frame(self, batch: dict[str, Tensor]) -> bool:
        state = batch[OBS_STATE]
        return state.ndim == 1 + len(self.config.robot_state_feature.shape)

    def _stack_cameras(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        if not self.config.image_features:
            return batch
        batch = dict(batch)
        batch[OBS_IMAGES] = torch.stack([batch[key] for key in self.config.image_features], dim=-4)
        return batch

    # ------------------------------------------------------------------ expert memory
    def calibrate(self, dataset: Any, preprocessor: Any) -> dict[str, float]:
        """(Re)build the expert memory and controllability weights from demonstrations."""
        summary = calibrate_policy(self, dataset, preprocessor)
        self._memory_train_step = int(self.train_step)
        self._rebuild_observer()
        return summary

    def _calibrate_from_training_dataset(self) -> None:
        meta = self._dataset_meta
        dataset = open_demo_dataset(meta.repo_id, meta.root, self.config.n_action_steps)
        # The same normalisation as training (its device step moves batches to config.device).
        preprocessor, _ = make_fbwm_pre_post_processors(self.config, self._dataset_stats)
        self.calibrate(dataset, preprocessor)

    # ------------------------------------------------------------------ save / load
    def _save_pretrained(self, save_directory: Path, state_dict: dict | None = None) -> None:
        super()._save_pretrained(save_directory, state_dict=state_dict)
        stale = self._memory_train_step != int(self.train_step)
        if (
            self.config.memory_on_save
            and self._dataset_meta is not None
            and (self.expert_memory.is_empty or stale)
        ):
            self._calibrate_from_training_dataset()
        if not self.expert_memory.is_empty:
            self.expert_memory.save(save_directory)

    @classmethod
    def from_pretrained(
        cls, pretrained_name_or_path: str | Path, **kwargs: Any
    ) -> FeedbackGuidedDiffusionPolicy:
        """LeRobot's ``from_pretrained`` (a local folder or a Hub repo), plus the checkpoint's expert memory
        and calibration. A checkpoint without them loads with a warning: guidance has no expert latents to
        guide toward until ``calibrate`` (``lerobot-fbwm-calibrate``) builds them."""
        token = _LOADING_CHECKPOINT.set(True)
        try:
            policy = super().from_pretrained(pretrained_name_or_path, **kwargs)
        finally:
            _LOADING_CHECKPOINT.reset(token)
        memory_file = resolve_checkpoint_file(
            str(pretrained_name_or_path), EXPERT_MEMORY_FILE, required=False, revision=kwargs.get("revision")
        )
        if memory_file is not None:
            policy.expert_memory.load(memory_file)
            policy._memory_train_step = int(policy.train_step)
            policy._check_retrieval(policy.config)
            policy._rebuild_observer()
        elif policy.config.guidance != "off":
            logging.warning(
                "fbwm checkpoint %s has no %s. %s",
                pretrained_name_or_path,
                EXPERT_MEMORY_FILE,
                CALIBRATE_HINT,
            )
        return policy

    @classmethod
    def _load_as_safetensor(cls, model, model_file: str, map_location: str, strict: bool):
        check_checkpoint_tensors(model, model_file)
        return super()._load_as_safetensor(model, model_file, map_location, strict)


def check_checkpoint_tensors(model: torch.nn.Module, model_file: str | os.PathLike) -> None:
    """Refuse a checkpoint whose tensors are missing, mis-shaped or non-finite (LeRobot only warns)."""
    try:
        with safe_open(str(model_file), framework="pt") as handle:
            stored = {key: handle.get_slice(key).get_shape() for key in handle.keys()}  # noqa: SIM118
            expected = model.state_dict()
            missing = [k for k in expected if k not in stored]
            if missing:
                world_model_missing = [k for k in missing if k.startswith("world_model.")]
                value_missing = [k for k in missing if k.startswith("value.")]
                hint = ""
                if world_model_missing:
                    hint = (
                        " It holds no world model: to use a plain diffusion checkpoint, wrap it with "
                        "`--policy.type=fbwm --policy.base_policy_path=<it>` and train the world model."
                    )
                elif value_missing:
                    hint = (
                        " Its config asks for a success value (value_head=true) that its weights lack: "
                        "train one (docs/training.md) or load it with --policy.value_head=false."
                    )
                raise ValueError(
                    f"Checkpoint {model_file} lacks {len(missing)} tensors, e.g. {missing[:4]}.{hint}"
                )
            for key, tensor in expected.items():
                if list(stored[key]) != list(tensor.shape):
                    raise ValueError(
                        f"Checkpoint tensor `{key}` has shape {stored[key]}, expected {list(tensor.shape)} "
                        "(config and weights disagree)."
                    )
            for key in (k for k in stored if k.startswith("world_model.")):
                if not torch.isfinite(handle.get_tensor(key)).all():
                    raise ValueError(
                        f"Checkpoint tensor `{key}` contains NaN or inf values (corrupt world model)."
                    )
    except SafetensorError as err:
        raise ValueError(f"Checkpoint {model_file} is corrupt or unreadable: {err}") from err
