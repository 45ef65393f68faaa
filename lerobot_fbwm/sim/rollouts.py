"""Seeded closed-loop evaluation of an fbwm checkpoint under one method, with latent-MSE tracking.

Episodes run through LeRobot's own ``lerobot_eval.rollout`` (same preprocessing, inference mode and
``policy.reset()`` per batch as ``lerobot-eval``); after each batch the feedback observer's history
gives the open-loop and feedback-corrected one-step latent errors along the executed chunks. An
evaluation also returns the sampler's guidance diagnostics over its rollouts and, on request, the
first-chunk probe (``PolicyEvaluator.first_chunk_probe``). ``RolloutRecorder`` records rollouts as
dataset frames (unguided for the rollout-data baselines, guided for online world modelling), and
``calibrate_checkpoint_on_rollouts`` refits a checkpoint's gate and gain on its own unguided rollouts.
The bench, the command-line tools and the online rounds run their rollouts through this module.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lerobot_fbwm.policy.configuration_fbwm import STRENGTH_FIELD
from lerobot_fbwm.policy.modeling_fbwm import FeedbackGuidedDiffusionPolicy
from lerobot_fbwm.policy.value import SUCCESS_KEY
from lerobot_fbwm.sim.envs.phases import PhaseClassifier, replayed_environment_states

# Trajectory entry -> observer history key of the predictions of z_{t+1}, one per executed chunk.
TRAJECTORY_PREDICTIONS = {
    "open_loop": "open_loop_prediction",  # one-step f(z_t, A_exec)
    "feedback": "feedback_prediction",  # one-step z_fb(A_exec)
    "open_loop_rollout": "open_loop_belief",  # z_ol_{t+1}, L = 0
    "feedback_rollout": "feedback_belief",  # z_bar_{t+1}
}


def episode_latents(history: dict[str, list], row: int, last_step: int, chunk: int) -> torch.Tensor:
    """(k, D) latents of batch row ``row`` observed at the chunk starts 0, T_a, .. up to ``last_step``."""
    return torch.stack([z[row] for z in history["latent"][: last_step // chunk + 1]])


def episode_residuals(history: dict[str, list], row: int, last_step: int, chunk: int) -> torch.Tensor:
    """(k, D) one-step residuals d_i = z_{i+1} - f(z_i, A_i) of batch row ``row`` along its executed chunks,
    for every chunk i whose next observation, at env step (i + 1) * T_a, is still inside the episode."""
    count = min(len(history["open_loop_prediction"]), len(history["latent"]) - 1, last_step // chunk)
    if count == 0:
        return torch.empty(0, history["latent"][0].shape[-1])
    return torch.stack(
        [history["latent"][i + 1][row] - history["open_loop_prediction"][i][row] for i in range(count)]
    )


@dataclass
class EpisodeBatchResult:
    successes: list[bool] = field(default_factory=list)
    # Per episode, per chunk, valid steps only: the observer's latent MSEs (FeedbackObserver.
    # prediction_errors keys: one-step open_loop_mse / feedback_mse, accumulated *_rollout_mse).
    latent_mse: dict[str, list[np.ndarray]] = field(default_factory=dict)
    # First episode of the run: latents / predictions / residual norms per chunk (for the plots).
    trajectory: dict[str, list] | None = None
    # Running means of the sampler's guidance diagnostics over every chunk of the run
    # (``GuidanceDiagnostics.pop()``: None for a quantity that was never recorded).
    sampler: dict[str, float | None] = field(default_factory=dict)
    # Nearest-expert distance of every latent observed at a chunk start inside its episode (any method,
    # unguided included; empty without an expert memory): how far the visited states are from the demos.
    visited_distances: list[float] = field(default_factory=list)
    # Per episode: the one-step residuals d_i along its executed chunks (``episode_residuals``), from which
    # the one-step error of any feedback gain follows offline (exact for an unguided method).
    residual_chains: list[torch.Tensor] = field(default_factory=list)
    # Per episode, the task phase it reached (``sim/envs/phases.py``); empty without a phase classifier.
    phases: list[str] = field(default_factory=list)


class PolicyEvaluator:
    """Holds one checkpoint, its processors and the ID / OOD vector envs; evaluates methods on seeds."""

    def __init__(
        self, checkpoint: Path, env_configs: dict[str, Any], batch_size: int, config: Any | None = None
    ):
        from lerobot.envs import make_env_pre_post_processors
        from lerobot.policies import make_pre_post_processors

        # config: the checkpoint's config with overrides (device, ...); None loads it as saved.
        self.checkpoint, self.config = checkpoint, config
        self.policy = FeedbackGuidedDiffusionPolicy.from_pretrained(checkpoint, config=config)
        for env_config in env_configs.values():
            env_config.check_policy_action_names(self.policy.config.action_feature_names)
        self.policy.eval()
        self.policy.record_evaluation()
        self.preprocessor, self.postprocessor = make_pre_post_processors(
            policy_cfg=self.policy.config,
            pretrained_path=str(checkpoint),
            preprocessor_overrides={"device_processor": {"device": str(self.policy.config.device)}},
        )
        self.batch_size = batch_size
        self.env_configs = env_configs
        self.envs = {
            # Sync vector envs: faster than async on these cheap sims (presets.py, eval_batch_size).
            name: cfg.create_envs(n_envs=batch_size, use_async_envs=False)[cfg.type][0]
            for name, cfg in env_configs.items()
        }
        self.env_processors = {
            name: make_env_pre_post_processors(env_cfg=cfg, policy_cfg=self.policy.config)
            for name, cfg in env_configs.items()
        }

    def close(self) -> None:
        for env in self.envs.values():
            env.close()

    def rollout_batches(self, setting: str, seeds: list[int], return_observations: bool = False):
        """Run ``seeds`` through LeRobot's ``rollout`` in env batches.

        Yields (batch seeds, rollout data, last step per episode); the final partial batch is padded
        with its last seed and the padding is not reported.
        """
        from lerobot.scripts.lerobot_eval import rollout

        env = self.envs[setting]
        env_pre, env_post = self.env_processors[setting]
        for start in range(0, len(seeds), self.batch_size):
            batch_seeds = seeds[start : start + self.batch_size]
            padded = batch_seeds + [batch_seeds[-1]] * (self.batch_size - len(batch_seeds))
            # Common random numbers: every method draws the same diffusion noise on the same starts, so
            # differences between methods come from the method, not from the sampler's RNG state.
            torch.manual_seed(batch_seeds[0])
            with torch.no_grad():
                data = rollout(
                    env,
                    self.policy,
                    env_pre,
                    env_post,
                    self.preprocessor,
                    self.postprocessor,
                    seeds=padded,
                    return_observations=return_observations,
                )
            done = data["done"].numpy()
            # Step whose action ended the episode (the last step if it never ended).
            last_step = np.where(done.any(axis=1), done.argmax(axis=1), done.shape[1] - 1)
            yield batch_seeds, data, last_step

    def evaluate(
        self,
        setting: str,
        seeds: list[int],
        guidance: dict[str, Any],
        keep_trajectory: bool = False,
        phase_classifier: PhaseClassifier | None = None,
    ) -> EpisodeBatchResult:
        self.policy.configure_guidance(**guidance)
        self.policy.guide.diagnostics.clear()
        result = EpisodeBatchResult()
        chunk = self.policy.config.n_action_steps
        memory = self.policy.expert_memory
        # One replay env for the phases, reused across the episodes of this call (closed below).
        replay_env = self.env_configs[setting].make_env() if phase_classifier is not None else None
        for batch_seeds, data, last_step in self.rollout_batches(setting, seeds):
            history = self.policy.observer.history
            errors = self.policy.observer.prediction_errors()
            for b in range(len(batch_seeds)):
                result.successes.append(bool(data["success"][b, : last_step[b] + 1].any()))
                if phase_classifier is not None:
                    # States 0 .. last + 1, replayed rather than observed: the vector env resets on the
                    # step that ends an episode (SAME_STEP autoreset), so the observation after its final
                    # action shows the next scene, and image tasks observe no object state at all.
                    actions = data["action"][b, : last_step[b] + 1].numpy()
                    states = replayed_environment_states(replay_env, batch_seeds[b], actions)
                    result.phases.append(phase_classifier(states, result.successes[-1]))
                result.residual_chains.append(episode_residuals(history, b, int(last_step[b]), chunk))
                if not memory.is_empty:
                    visited = episode_latents(history, b, int(last_step[b]), chunk)
                    result.visited_distances += memory.nearest_distance(
                        visited.to(memory.latents.device)
                    ).tolist()
                # Error k compares the prediction of chunk k with the latent observed at env step
                # (k + 1) * T_a; it is valid while that observation belongs to the same episode.
                valid = [(k + 1) * chunk <= last_step[b] for k in range(errors["open_loop_mse"].shape[0])]
                for key, per_step in errors.items():
                    result.latent_mse.setdefault(key, []).append(
                        per_step[:, b].numpy()[valid] if any(valid) else np.empty(0)
                    )
                if keep_trajectory and result.trajectory is None:
                    steps = 1 + sum(valid)
                    result.trajectory = {
                        "ground_truth": [z[b].tolist() for z in history["latent"][:steps]],
                        **{
                            name: [z[b].tolist() for z in history[key][: steps - 1]]
                            for name, key in TRAJECTORY_PREDICTIONS.items()
                        },
                        "residual_norms": [float(e[b]) for e in history["residual_norm"][:steps]],
                    }
        if replay_env is not None:
            replay_env.close()
        # Padded episodes of a partial last batch are in these means too; they repeat a real seed.
        result.sampler = self.policy.guide.diagnostics.pop()
        # A batch samples chunks until its last episode ends, so the sampler's running means also count
        # chunks after an episode ended. The gate's decision and the distance depend on z_t alone: take
        # both over the chunks inside the episodes instead.
        cfg = self.policy.config
        if result.visited_distances and cfg.guidance != "off":
            distances = np.asarray(result.visited_distances)
            result.sampler["nearest_distance"] = float(distances.mean())
            if cfg.guidance_gate_quantile is not None:
                threshold = memory.gate_threshold(cfg.guidance_gate_quantile)
                result.sampler["gate_active"] = float((distances > threshold).mean())
        return result

    def observed_rollouts(self, setting: str, seeds: list[int]) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """What the unguided policy observed in its own rollouts, each episode up to its end.

        Returns the latents z_t at its chunk starts (N, D) (the OOD gate's in-distribution reference
        when ``setting`` is unperturbed) and, per episode, its one-step residuals d_i (k, D) (the
        calibrated feedback gain's data).
        """
        self.policy.configure_guidance(guidance="off")
        chunk = self.policy.config.n_action_steps
        latents, chains = [], []
        for batch_seeds, _, last_step in self.rollout_batches(setting, seeds):
            history = self.policy.observer.history
            for b in range(len(batch_seeds)):
                latents.append(episode_latents(history, b, int(last_step[b]), chunk))
                chains.append(episode_residuals(history, b, int(last_step[b]), chunk))
        return torch.cat(latents), chains

    # ------------------------------------------------------------------ first-chunk probe
    def first_observations(self, setting: str, seeds: list[int]) -> dict[str, Any]:
        """The processed first observation of each seeded episode, exactly as ``rollout`` builds it."""
        from lerobot.envs import preprocess_observation
        from lerobot.envs.utils import NEW_ROLLOUT_OPTION

        env = self.envs[setting]
        env_pre, _ = self.env_processors[setting]
        observation, _ = env.reset(seed=seeds, options={NEW_ROLLOUT_OPTION: True})
        observation = preprocess_observation(observation)
        try:
            observation["task"] = list(env.call("task_description"))
        except (AttributeError, NotImplementedError):
            observation["task"] = [""] * env.num_envs
        return self.preprocessor(env_pre(observation))

    def _first_chunk(
        self, observation: dict[str, Any], noise: torch.Tensor, guidance: dict[str, Any]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(executed chunk (B, T_a, A) in normalised units, its energy E_ctrl (B,)) of a fresh episode."""
        from lerobot.utils.constants import ACTION

        policy = self.policy
        policy.configure_guidance(**guidance)  # also resets the episode: e_0 = 0
        with torch.inference_mode():
            first = policy.select_action(dict(observation), noise=noise.clone())
        # select_action returns the chunk's first action and queues the rest (DiffusionPolicy).
        chunk = torch.stack([first, *policy._queues[ACTION]], dim=1)
        energy = policy.guide.last_chunk_energy
        if energy is None:
            raise RuntimeError(
                "No chunk energy was recorded: the probe needs record_evaluation() and a memory."
            )
        return chunk.clone(), energy.detach().clone()

    def first_chunk_probe(self, setting: str, seeds: list[int], guidance: dict[str, Any]) -> dict[str, Any]:
        """What guidance does to the first executed chunk of each seeded episode.

        For every seed: the first chunk of the episode (its first observation, e_0 = 0) sampled twice
        from the same noise, with ``guidance`` and with the same settings at strength 0 (the unguided
        sampler, bit for bit). Returns the mean |guided - unguided| over the executed chunk in
        normalised action units and in physical ones (through the policy's postprocessor), and the
        mean energy E_ctrl of the executed chunk in both cases (the method's own prediction and
        weights). Costs two chunk samples per episode.
        """
        self.policy.configure_guidance(**guidance)  # the candidate count below is the method's
        unguided = {**guidance, STRENGTH_FIELD[self.policy.config.guidance_form]: 0.0}
        change, change_physical, energy, energy_off = [], [], [], []
        for start in range(0, len(seeds), self.batch_size):
            batch_seeds = seeds[start : start + self.batch_size]
            padded = batch_seeds + [batch_seeds[-1]] * (self.batch_size - len(batch_seeds))
            observation = self.first_observations(setting, padded)
            cfg = self.policy.config
            rows = len(padded) * self.policy.guide.denoised_per_observation
            noise = torch.randn(
                (rows, cfg.horizon, cfg.action_feature.shape[0]),
                generator=torch.Generator().manual_seed(batch_seeds[0]),
            ).to(cfg.device)
            guided, guided_energy = self._first_chunk(observation, noise, guidance)
            off, off_energy = self._first_chunk(observation, noise, unguided)
            real = slice(0, len(batch_seeds))
            change.append((guided - off).abs()[real].flatten(1).mean(1))
            physical = [
                self.postprocessor(c.reshape(-1, c.shape[-1])).reshape(c.shape) for c in (guided, off)
            ]
            change_physical.append((physical[0] - physical[1]).abs()[real].flatten(1).mean(1).cpu())
            energy.append(guided_energy[real].cpu())
            energy_off.append(off_energy[real].cpu())
        self.policy.configure_guidance(**guidance)

        def mean(parts: list[torch.Tensor]) -> float:
            return float(torch.cat(parts).float().mean())

        energy_guided, energy_unguided = mean(energy), mean(energy_off)
        return {
            "episodes": len(seeds),
            "action_change": mean(change),
            "action_change_physical": mean(change_physical),
            "energy_guided": energy_guided,
            "energy_unguided": energy_unguided,
            "energy_ratio": energy_guided / energy_unguided if energy_unguided > 0 else None,
        }

    def residual_autocorrelation(self) -> dict[str, Any] | None:
        """Summary of the per-dimension lag-1 residual autocorrelation rho stored with the memory.

        None for a memory without it (older checkpoints, demos too short for two control steps).
        ``persistent_fraction``: the share of dimensions with rho > 1/3, the only ones the calibrated
        gain feeds back (docs/method.md, "The calibrated gain").
        """
        rho = getattr(self.policy.expert_memory, "residual_autocorrelation", None)
        if rho is None or rho.numel() == 0:
            return None
        rho = rho.detach().double().cpu()
        return {
            "dims": int(rho.numel()),
            "mean": float(rho.mean()),
            "min": float(rho.min()),
            "max": float(rho.max()),
            "persistent_fraction": float((rho > 1 / 3).double().mean()),
            "values": rho.tolist(),
        }


class RolloutRecorder(PolicyEvaluator):
    """Policy rollouts in one env returned as dataset frames: unguided for the rollout-data baselines,
    guided for online world modelling (``scripts/online_wm.py``)."""

    def __init__(self, checkpoint: Path, env_cfg: Any, batch_size: int):
        super().__init__(checkpoint, {"record": env_cfg}, batch_size)
        self.env_cfg = env_cfg

    def record(
        self, seeds: list[int], guidance: dict[str, Any] | None = None
    ) -> Iterator[tuple[list[dict[str, Any]], bool]]:
        """Yield (frames, success) per episode of ``seeds``, frames as ``LeRobotDataset.add_frame`` takes
        them (the env's ``dataset_features`` plus ``value.SUCCESS_FEATURE``), with the executed actions and the per-frame ``next.success``
        label. ``guidance``: the method's fields (None: off)."""
        self.policy.configure_guidance(**(guidance or {"guidance": "off"}))
        features = self.env_cfg.dataset_features(False)
        for batch, data, last in self.rollout_batches("record", seeds, return_observations=True):
            for b in range(len(batch)):
                frames = []
                # LeRobot's per-frame label (sticky): the task is done after this frame's action.
                done = data["success"][b, : last[b] + 1].bool().cumsum(0) > 0
                for t in range(last[b] + 1):
                    frame = {
                        "action": data["action"][b, t].numpy().astype(np.float32),
                        SUCCESS_KEY: np.array([bool(done[t])]),
                    }
                    for key, spec in features.items():
                        if key == "action":
                            continue
                        value = data["observation"][key][b, t]
                        if spec["dtype"] in ("image", "video"):
                            value = (value.permute(1, 2, 0).clamp(0, 1) * 255).round().to(dtype=torch.uint8)
                        frame[key] = value.numpy()
                    frames.append(frame)
                yield frames, bool(data["success"][b, : last[b] + 1].any())


def calibrate_checkpoint_on_rollouts(
    checkpoint: Path,
    env_cfg: Any,
    seeds: list[int],
    batch_size: int,
    config: Any | None = None,
) -> dict[str, Any]:
    """Roll ``checkpoint`` out unguided in ``env_cfg`` on ``seeds``, refit its OOD gate and feedback gain
    on those rollouts (``calibration.calibrate_on_rollouts``) and save its expert memory in place."""
    from lerobot_fbwm.policy.calibration import calibrate_on_rollouts

    evaluator = PolicyEvaluator(checkpoint, {"id": env_cfg}, batch_size, config=config)
    try:
        latents, chains = evaluator.observed_rollouts("id", seeds)
    finally:
        evaluator.close()
    task = getattr(env_cfg, "task", None)
    source = (
        f"{len(seeds)} unguided rollouts in {env_cfg.type}{f'/{task}' if task else ''} from seed {seeds[0]}"
    )
    summary = calibrate_on_rollouts(evaluator.policy, latents, chains, source)
    summary["source"] = source
    summary["path"] = str(evaluator.policy.expert_memory.save(checkpoint))
    return summary
