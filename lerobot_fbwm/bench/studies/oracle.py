"""The simulator as a perfect world model: exact state copies, oracle ranking and its diagnostics.

Where can guidance win? Sample-and-rank (``num_candidates`` = N) executes the candidate chunk with the
lowest energy E_ctrl of its predicted outcome. Ranking the same candidates by the energy of what really
happens separates the three parts guidance needs: the energy itself, the learned world model, and the
candidates it chooses among. For every candidate, the live env's state is copied into a second env of
the same task, the candidate's executed chunk runs there, the observation that follows is encoded with
the policy's own psi, and its true energy (same memory, same weights; with ``energy=value`` the learned
value of that true latent) replaces the learned one. That is a world model without error, with the
policy's energy: it bounds what any learned model can give with that energy, and it needs the
simulator, so its rows are oracles that cannot be deployed.

* ``copy_sim_state`` copies an env's whole simulator state: the full ``MjData`` (``mj_copyData``:
  Fetch's action step reads body positions left by the previous step, so the integration state of
  ``mj_setState`` is not enough), the model's arrays that resets rewrite (r1lite's pads and Fetch's goal
  marker: site positions; MetaWorld's goal sites and object bodies) and the Python attributes that step()
  reads (r1lite's placement stage and order flag, Fetch's goal, MetaWorld's whole env state but the
  arrays that view MuJoCo's memory, its RNG included). ``verify_state_copy`` is its self-check.
* ``SimulatorRanker`` is the policy's ``guide.candidate_ranker`` during an oracle row: it scores every
  candidate by its true energy (``rank_by="true"``) or leaves the learned energy in charge
  (``"learned"``) and, either way, records both energies, the candidates' spread and the world model's
  one-step error on them, per decision.
* ``ORACLE_ROWS`` are the bench's rows; ``evaluate_oracle_rows`` runs them and
  ``ranking_diagnostics`` reads their records.

The Monte-Carlo lookahead oracle ranks the same candidates by their *outcome* instead of an energy:
``MonteCarloRanker`` runs every candidate's chunk in a copy of its live env and then lets the unguided
base policy (``PolicyContinuation``, a second policy instance) play the episode out there, all the
continuations of a decision in one batch with the same prior noise from their own generator (the live
rollout's RNG stream is untouched). Candidates are ranked by success, then earlier success, then the
true one-chunk energy. ``verify_lookahead`` is its self-check: the lookahead of the chunk that the
live env then executes, in the live batch shape, reproduces the live episode's actions and outcome.
``MC_ROWS`` are its rows (``rank_mc_oracle``, ``rank_mc_oracle_wide``), run by ``evaluate_mc_rows``.
"""

from __future__ import annotations

import copy
import itertools
import json
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from lerobot_fbwm.bench.schema import write_json_atomically
from lerobot_fbwm.bench.studies.rows import MC_ROWS, ORACLE_ROWS, OracleRow
from lerobot_fbwm.policy.configuration_fbwm import STRENGTH_FIELD
from lerobot_fbwm.policy.guidance import FeedbackGuide
from lerobot_fbwm.policy.world_model import per_sample_loss
from lerobot_fbwm.sim.envs._render import import_mujoco

mujoco = import_mujoco()

# Largest |difference| of any observation value between the live env and its copy that counts as exact.
STATE_COPY_TOLERANCE = 1e-6
RANK_BY = ("true", "learned")


@dataclass(frozen=True)
class _SimHandles:
    model: Any
    data: Any
    # (object, attribute) pairs of the Python state that step() reads.
    attributes: tuple[tuple[Any, str], ...]
    # The model's arrays that resets rewrite.
    model_fields: tuple[str, ...] = ("site_pos",)


def _sim_handles(env: gym.Env) -> _SimHandles:
    from lerobot_fbwm.sim.envs.fetch import FetchOODEnv
    from lerobot_fbwm.sim.envs.r1lite import R1LiteEnv

    sim = env.unwrapped
    if isinstance(sim, R1LiteEnv):
        return _SimHandles(sim.model, sim.data, ((sim, "_stage"), (sim, "_out_of_order")))
    if isinstance(sim, FetchOODEnv):
        fetch = sim.fetch
        return _SimHandles(fetch.model, fetch.data, ((fetch, "goal"), (sim, "_raw")))
    if type(sim).__name__ == "MetaWorldOODEnv":  # without importing MetaWorld for the other envs
        from lerobot_fbwm.sim.envs.metaworld_ood import RESET_MODEL_FIELDS

        sawyer = sim.sawyer
        return _SimHandles(sawyer.model, sawyer.data, tuple(sim.copied_attributes()), RESET_MODEL_FIELDS)
    raise TypeError(
        f"No simulator-state copy for {type(sim).__name__}: r1lite_sim, fetch_ood and metaworld_ood envs only."
    )


def copy_sim_state(source: gym.Env, target: gym.Env) -> None:
    """Make ``target`` (an env of the same task) continue exactly as ``source`` would: its full
    ``MjData``, the model arrays resets rewrite and the Python attributes step() reads (module docstring)."""
    src, dst = _sim_handles(source), _sim_handles(target)
    mujoco.mj_copyData(dst.data, dst.model, src.data)
    _copy_model_fields(src, dst)
    _copy_attributes(src, dst)


def _copy_model_fields(src: _SimHandles, dst: _SimHandles) -> None:
    for field in src.model_fields:
        getattr(dst.model, field)[:] = getattr(src.model, field)


def _copy_attributes(src: _SimHandles, dst: _SimHandles) -> None:
    # Onto the target's object of the same type: MetaWorld's list is each env's own attributes, and the
    # target may not have computed all of them yet (a cached property, say).
    owners = {type(obj): obj for obj, _ in dst.attributes}
    for src_obj, name in src.attributes:
        if type(src_obj) not in owners:
            raise ValueError(f"the target env has no {type(src_obj).__name__}: copy between envs of one task")
        setattr(owners[type(src_obj)], name, copy.deepcopy(getattr(src_obj, name)))


def flatten_observation(observation: Mapping[str, Any]) -> np.ndarray:
    """Every value of a (nested) observation dict, keys sorted, as one float vector."""
    parts = []
    for key in sorted(observation):
        value = observation[key]
        parts.append(
            flatten_observation(value)
            if isinstance(value, Mapping)
            else np.asarray(value, np.float64).ravel()
        )
    return np.concatenate(parts)


def verify_state_copy(
    make_env: Callable[[], gym.Env],
    seed: int,
    num_chunks: int = 3,
    chunk: int = 8,
    action_seed: int = 0,
    copy_state: Callable[[gym.Env, gym.Env], None] = copy_sim_state,
) -> float:
    """The copy's self-check: the largest |difference| between the observations of a live env and of its
    copy, re-copied at every chunk boundary, when both run the same random actions (exact: 0).
    ``copy_state``: the copy under test (the tests show that an incomplete one fails the check)."""
    live, shadow = make_env(), make_env()
    try:
        live.reset(seed=seed)
        shadow.reset(seed=seed + 1)  # a different scene, so whatever the copy misses shows
        live.action_space.seed(action_seed)
        worst = 0.0
        for _ in range(num_chunks):
            copy_state(live, shadow)
            for _ in range(chunk):
                action = live.action_space.sample()
                expected = live.unwrapped.step(action)[0]
                got = shadow.unwrapped.step(action)[0]
                worst = max(
                    worst, float(np.abs(flatten_observation(expected) - flatten_observation(got)).max())
                )
        return worst
    finally:
        live.close()
        shadow.close()


def stack_observations(observations: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Single-env observations -> one batched observation, as a vector env returns it."""
    first = observations[0]
    return {
        key: stack_observations([o[key] for o in observations])
        if isinstance(value, Mapping)
        else np.stack([o[key] for o in observations])
        for key, value in first.items()
    }


# ---------------------------------------------------------------------------------- the ranker
@dataclass
class Decision:
    """One sample-and-rank decision of one episode: its N candidates, measured both ways."""

    true_energy: np.ndarray  # (N,) E_ctrl of the outcome the simulator produced
    learned_energy: np.ndarray  # (N,) E_ctrl of the learned (corrected) prediction
    wm_error: np.ndarray  # (N,) (1/D) ||z_pred(A) - z_true(A)||^2
    spread: float  # mean pairwise RMS difference of the executed chunks, normalised action units
    outcome_variance: float  # mean over latent dims of the variance of z_true over the candidates


class SimulatorRanker:
    """``guide.candidate_ranker`` of an oracle row: runs every candidate in a copy of its live env.

    ``vector_env``: the SyncVectorEnv the rollout steps (its sub-envs are the live states). A sub-env
    that finished is reset by the vector env (SAME_STEP autoreset); its elapsed-step count then no longer
    advances by one chunk, and the row is skipped until the next batch.
    """

    def __init__(
        self,
        policy: Any,
        vector_env: gym.vector.SyncVectorEnv,
        env_config: Any,
        env_processors: tuple[Any, Any],
        preprocessor: Any,
        postprocessor: Any,
        rank_by: str,
    ):
        if rank_by not in RANK_BY:
            raise ValueError(f"rank_by must be one of {RANK_BY}, got {rank_by!r}.")
        self.policy, self.vector_env, self.rank_by = policy, vector_env, rank_by
        self.env_pre, self.env_post = env_processors
        self.preprocessor, self.postprocessor = preprocessor, postprocessor
        self.shadow = env_config.make_env()
        self.shadow.reset(seed=0)
        self.task = getattr(self.shadow.unwrapped, "task_description", "")
        self.decisions: list[Decision] = []
        # Per batch of episodes (one rollout), per row: the true energy of each executed choice, and the
        # energy of the episode's first observed latent.
        self.batches: list[list[dict[str, Any]]] = []
        self._rows: dict[int, dict[str, Any]] = {}
        self._elapsed: dict[int, int] = {}
        self._finished: set[int] = set()

    def close(self) -> None:
        self.shadow.close()

    def reset(self) -> None:
        if self._rows:
            self.batches.append([self._rows[b] for b in sorted(self._rows)])
        self._rows, self._elapsed, self._finished = {}, {}, set()

    def _active_rows(self, chunk: int) -> list[int]:
        active = []
        for row, env in enumerate(self.vector_env.envs):
            elapsed = int(env.get_wrapper_attr("_elapsed_steps"))
            last = self._elapsed.get(row)
            if last is not None and elapsed != last + chunk:
                self._finished.add(row)
            self._elapsed[row] = elapsed
            if row not in self._finished:
                active.append(row)
        return active

    def env_actions(self, chunks: Tensor) -> np.ndarray:
        """Normalised executed chunks (R, T_a, A) -> the env's actions, as the rollout sends them."""
        from lerobot.utils.constants import ACTION

        flat = self.postprocessor(chunks.reshape(-1, chunks.shape[-1]))
        flat = self.env_post({ACTION: flat})[ACTION]
        return flat.reshape(*chunks.shape[:2], -1).cpu().numpy()

    def outcome(self, live: gym.Env, actions: np.ndarray) -> dict[str, Any]:
        """The observation after ``actions`` (T_a, A) run from ``live``'s state (earlier if it ends)."""
        copy_sim_state(live, self.shadow)
        sim = self.shadow.unwrapped
        for action in actions:
            observation, _, terminated, _, _ = sim.step(action)
            if terminated:
                break
        return observation

    def encode(self, observations: Sequence[Mapping[str, Any]]) -> Tensor:
        """psi of raw env observations, through the rollout's own processing: (R, D)."""
        from lerobot.envs import preprocess_observation

        batch = preprocess_observation(stack_observations(observations))
        batch["task"] = [self.task] * len(observations)
        batch = self.preprocessor(self.env_pre(batch))
        frames = {key: batch[key][:, None] for key in self.policy.config.input_features}
        return self.policy.encode_frames(frames)[:, 0]

    def _decision(
        self, guide: FeedbackGuide, candidates: Tensor, energies: Tensor
    ) -> tuple[list[int], Tensor, Tensor, Tensor] | None:
        """The rows still inside their episode (None: none) and their candidates: (rows, as a tensor, the
        full sequences (a * N, horizon, A), candidate-major per row, their executed chunks)."""
        active = self._active_rows(guide.config.n_action_steps)
        if not active:
            return None
        rows = torch.tensor(active, device=energies.device)
        flat = candidates[rows].flatten(0, 1)
        return active, rows, flat, guide.executed_chunk(flat)

    def __call__(self, guide: FeedbackGuide, candidates: Tensor, energies: Tensor) -> Tensor:
        num = energies.shape[1]
        scores = energies.clone()
        if (decision := self._decision(guide, candidates, energies)) is None:
            return scores
        active, rows, flat, executed = decision
        actions = self.env_actions(executed)
        observations = [
            self.outcome(self.vector_env.envs[row], actions[i * num + n])
            for i, row in enumerate(active)
            for n in range(num)
        ]
        truth = self.encode(observations).to(energies)  # (a * N, D)
        weights = guide.weights()
        true_energy = guide.expert_energy(truth, weights, rows).reshape(len(active), num)
        predicted = guide.predict(guide.latent[rows], guide.guidance_correction()[rows], flat)
        wm_error = per_sample_loss(predicted, truth).reshape(len(active), num)
        if self.rank_by == "true":
            # The policy's own energy (E_ctrl, -V or both) of the outcome: a perfect one-chunk world model.
            scores[rows] = guide.prediction_energy(
                guide.latent[rows], truth, weights, guide.config.value_horizon_chunks, rows
            ).reshape(len(active), num)
        chosen = scores[rows].argmin(1)
        start_energy = guide.expert_energy(guide.latent[rows], weights, rows)
        truth = truth.reshape(len(active), num, -1)
        executed = executed.reshape(len(active), num, -1)
        for i, row in enumerate(active):
            self.decisions.append(
                Decision(
                    true_energy=true_energy[i].cpu().numpy(),
                    learned_energy=energies[row].cpu().numpy(),
                    wm_error=wm_error[i].cpu().numpy(),
                    spread=pairwise_rms(executed[i]),
                    outcome_variance=float(truth[i].var(0, unbiased=False).mean()),
                )
            )
            record = self._rows.setdefault(row, {"start_energy": float(start_energy[i]), "energies": []})
            record["energies"].append(float(true_energy[i, chosen[i]]))
        return scores


# ---------------------------------------------------------------------------------- statistics
def pairwise_rms(chunks: Tensor) -> float:
    """Mean over candidate pairs of the RMS difference of their (flattened) executed chunks."""
    flat = chunks.reshape(chunks.shape[0], -1).double()
    if flat.shape[0] < 2:
        return 0.0
    pairs = [
        float((flat[i] - flat[j]).pow(2).mean().sqrt())
        for i, j in itertools.combinations(range(flat.shape[0]), 2)
    ]
    return float(np.mean(pairs))


def _ranks(values: np.ndarray) -> np.ndarray:
    """Ranks 0..n-1, ties sharing their mean rank."""
    order = np.argsort(values, kind="stable")
    ranks = np.empty(len(values))
    ranks[order] = np.arange(len(values), dtype=np.float64)
    for value in np.unique(values):
        tied = values == value
        ranks[tied] = ranks[tied].mean()
    return ranks


def spearman(a: Sequence[float], b: Sequence[float]) -> float | None:
    """Spearman's rank correlation; None where either side is constant (no ranking to compare)."""
    ra, rb = _ranks(np.asarray(a, np.float64)), _ranks(np.asarray(b, np.float64))
    if ra.std() == 0 or rb.std() == 0:
        return None
    return float(np.corrcoef(ra, rb)[0, 1])


def auroc(scores: Sequence[float], positives: Sequence[bool]) -> float | None:
    """P(score of a positive > score of a negative), ties counting 1/2; None without both classes."""
    scores, positives = np.asarray(scores, np.float64), np.asarray(positives, bool)
    pos, neg = scores[positives], scores[~positives]
    if not len(pos) or not len(neg):
        return None
    greater = (pos[:, None] > neg[None, :]).mean()
    ties = (pos[:, None] == neg[None, :]).mean()
    return float(greater + 0.5 * ties)


def _mean(values: Sequence[float]) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def ranking_diagnostics(
    decisions: Sequence[Decision],
    episodes: Sequence[Mapping[str, Any]],
    successes: Sequence[bool],
    wide: bool,
) -> dict[str, Any]:
    """What one oracle row measured, over its decisions and episodes.

    Within each decision: the candidates' pairwise spread, the standard deviation of their true energy,
    the variance of their true outcomes, the Spearman rho between learned and true energy, whether the
    learned argmin is the true one (top-1) and the true energy it gives away (regret). The world model's
    one-step error on the policy's own candidates (all N, or candidate 0 of a widened set) and on the
    noisy copies (``wide``). Per episode: the AUROC with which the mean true energy of its executed
    chunks, and the energy of its first observed latent, predict failure.
    """
    learned_choice = [d.learned_energy.argmin() for d in decisions]
    failures = [not s for s in successes]
    mean_energy = [float(np.mean(e["energies"])) for e in episodes]
    start_energy = [e["start_energy"] for e in episodes]
    policy_errors = [d.wm_error[0] if wide else d.wm_error.mean() for d in decisions]
    return {
        "decisions": len(decisions),
        "candidate_spread": _mean([d.spread for d in decisions]),
        "true_energy_spread": _mean([float(d.true_energy.std()) for d in decisions]),
        "true_outcome_variance": _mean([d.outcome_variance for d in decisions]),
        "spearman_within": _mean([spearman(d.learned_energy, d.true_energy) for d in decisions]),
        "top1": _mean(
            [float(c == d.true_energy.argmin()) for c, d in zip(learned_choice, decisions, strict=True)]
        ),
        "regret": _mean(
            [
                float(d.true_energy[c] - d.true_energy.min())
                for c, d in zip(learned_choice, decisions, strict=True)
            ]
        ),
        "wm_error_policy": _mean([float(e) for e in policy_errors]),
        "wm_error_wide": _mean([float(d.wm_error[1:].mean()) for d in decisions]) if wide else None,
        "auroc_failure_energy": {
            "mean_along_episode": auroc(mean_energy, failures),
            "start": auroc(start_energy, failures),
        },
    }


# ---------------------------------------------------------------------------------- the rows
def oracle_guidance(
    row: OracleRow, settings: Mapping[str, Any], num_candidates: int, candidate_noise: float
) -> dict[str, Any]:
    """Sample-and-rank without gradient guidance, on top of a tuned method's ``settings`` (its beta and
    gain shape the learned energy)."""
    form = settings.get("guidance_form", "step")
    return {
        **settings,
        "guidance": "feedback",
        STRENGTH_FIELD[form]: 0.0,
        "num_candidates": num_candidates,
        "candidate_noise": candidate_noise if row.wide else 0.0,
    }


def evaluate_oracle_rows(
    evaluator: Any,
    setting: str,
    seeds: list[int],
    settings: Mapping[str, Any],
    num_candidates: int,
    candidate_noise: float,
    rows: Sequence[OracleRow] = tuple(ORACLE_ROWS.values()),
) -> dict[str, dict[str, Any]]:
    """Every row on ``seeds`` of ``setting`` (a ``PolicyEvaluator`` holding that env): per row, the
    per-episode outcomes and ``ranking_diagnostics``."""
    results = {}
    policy = evaluator.policy
    for row in rows:
        ranker = SimulatorRanker(
            policy,
            evaluator.envs[setting],
            evaluator.env_configs[setting],
            evaluator.env_processors[setting],
            evaluator.preprocessor,
            evaluator.postprocessor,
            rank_by=row.rank_by,
        )
        policy.guide.candidate_ranker = ranker
        try:
            guidance = oracle_guidance(row, settings, num_candidates, candidate_noise)
            outcome = evaluator.evaluate(setting, seeds, guidance)
            ranker.reset()  # the last batch's episodes
        finally:
            policy.guide.candidate_ranker = None
            ranker.close()
        # Each batch holds the vector env's rows; a final partial batch is padded (evaluator.rollout_batches).
        episodes = []
        for index, batch in enumerate(ranker.batches):
            episodes += batch[: len(seeds[index * evaluator.batch_size : (index + 1) * evaluator.batch_size])]
        results[row.name] = {
            "successes": outcome.successes,
            "diagnostics": ranking_diagnostics(ranker.decisions, episodes, outcome.successes, row.wide),
            "guidance": guidance,
        }
    return results


# ---------------------------------------------------------------------------------- Monte-Carlo lookahead
def _env_limits(env: gym.Env) -> tuple[int, int]:
    """(elapsed steps, step limit) of a live env wrapped in gymnasium's TimeLimit."""
    return int(env.get_wrapper_attr("_elapsed_steps")), int(env.get_wrapper_attr("_max_episode_steps"))


@dataclass
class Lookahead:
    """What the continuations of one batch found, per row."""

    success: np.ndarray  # (R,) bool
    steps: np.ndarray  # (R,) env steps from the copied state to the success (or to the end)
    actions: list[list[np.ndarray]]  # per row, the env actions it ran (the candidate's first)


class PolicyContinuation:
    """The unguided base policy playing episodes out from copies of live env states, batched.

    ``policy``: a second instance of the checkpoint's policy (its observer and queues are its own);
    processing is the live rollout's: LeRobot's ``preprocess_observation``, the env and policy
    processors, and back. Shadow envs are created as needed and reused.
    """

    def __init__(
        self,
        policy: Any,
        env_config: Any,
        env_processors: tuple[Any, Any],
        preprocessor: Any,
        postprocessor: Any,
    ):
        self.policy = policy
        self.policy.configure_guidance(guidance="off")
        self.env_config = env_config
        self.env_pre, self.env_post = env_processors
        self.preprocessor, self.postprocessor = preprocessor, postprocessor
        self.shadows: list[gym.Env] = []
        self.task = ""

    def close(self) -> None:
        for env in self.shadows:
            env.close()
        self.shadows = []

    def _shadows(self, count: int) -> list[gym.Env]:
        while len(self.shadows) < count:
            env = self.env_config.make_env()
            env.reset(seed=0)
            self.task = getattr(env.unwrapped, "task_description", "")
            self.shadows.append(env)
        return self.shadows[:count]

    def policy_batch(self, observations: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
        from lerobot.envs import preprocess_observation

        batch = preprocess_observation(stack_observations(observations))
        batch["task"] = [self.task] * len(observations)
        return self.preprocessor(self.env_pre(batch))

    def env_actions(self, action: Tensor) -> np.ndarray:
        from lerobot.utils.constants import ACTION

        return self.env_post({ACTION: self.postprocessor(action)})[ACTION].cpu().numpy()

    def play(
        self,
        sources: Sequence[gym.Env],
        chunks: np.ndarray,
        generators: Sequence[torch.Generator],
        draw_of_row: Sequence[int],
        horizon_chunks: int | None = None,
    ) -> Lookahead:
        """Row r: copy ``sources[r]``'s state, run ``chunks[r]`` (T_a env actions), then the base policy
        until success, the live env's time limit or ``horizon_chunks`` more chunks. Every plan draws one
        prior noise (1, horizon, A) from each generator; row r uses ``generators[draw_of_row[r]]``'s."""
        from lerobot.policies.utils import populate_queues

        rows, cfg = len(sources), self.policy.config
        shadows = self._shadows(rows)
        limit = np.empty(rows, dtype=np.int64)
        elapsed = np.empty(rows, dtype=np.int64)
        for r, (source, shadow) in enumerate(zip(sources, shadows, strict=True)):
            copy_sim_state(source, shadow)
            elapsed[r], limit[r] = _env_limits(source)
        success = np.zeros(rows, dtype=bool)
        done = elapsed >= limit
        steps = np.zeros(rows, dtype=np.int64)
        actions: list[list[np.ndarray]] = [[] for _ in range(rows)]
        history: list[deque] = [deque(maxlen=cfg.n_obs_steps) for _ in range(rows)]
        last: list[Any] = [None] * rows

        def step(r: int, action: np.ndarray) -> None:
            observation, _, terminated, _, info = shadows[r].unwrapped.step(action)
            actions[r].append(action)
            steps[r] += 1
            elapsed[r] += 1
            history[r].append(observation)
            last[r] = observation
            if bool(info.get("is_success", False)):
                success[r] = True
            if terminated or success[r] or elapsed[r] >= limit[r]:
                done[r] = True

        for t in range(chunks.shape[1]):
            for r in range(rows):
                if not done[r]:
                    step(r, chunks[r, t])
        if done.all() or horizon_chunks == 0:
            return Lookahead(success, steps, actions)
        # The policy's observation queue as the live one holds it at the chunk boundary.
        policy = self.policy
        policy.reset()
        for k in range(cfg.n_obs_steps - 1):
            older = [h[max(0, len(h) - cfg.n_obs_steps + k)] if h else last[r] for r, h in enumerate(history)]
            frame = {k: v for k, v in self.policy_batch(older).items() if k.startswith("observation.")}
            policy._queues = populate_queues(policy._queues, policy._stack_cameras(frame))
        plans, call = 0, 0
        draws = torch.as_tensor(list(draw_of_row))
        shape = (1, cfg.horizon, cfg.action_feature.shape[0])
        while not done.all():
            noise, sampler_seed = None, None
            if call % cfg.n_action_steps == 0:
                if horizon_chunks is not None and plans >= horizon_chunks:
                    break
                drawn = [draw_plan(g, shape) for g in generators]
                noise = torch.cat([prior for prior, _ in drawn])[draws].to(cfg.device)
                sampler_seed = drawn[0][1]
                plans += 1
            with torch.random.fork_rng(devices=[]), torch.inference_mode():
                if sampler_seed is not None:
                    torch.manual_seed(sampler_seed)
                # last[r]: each row's newest observation (a finished row keeps its final one).
                action = policy.select_action(self.policy_batch(last), noise=noise)
            env_action = self.env_actions(action)
            call += 1
            for r in range(rows):
                if not done[r]:
                    step(r, env_action[r])
        return Lookahead(success, steps, actions)


def draw_plan(generator: torch.Generator, shape: tuple[int, ...]) -> tuple[Tensor, int]:
    """One plan's randomness from ``generator``: the prior noise (shared by the batch's rows) and a seed
    for the sampler's own draws (a DDPM step's variance noise; a DDIM sampler draws none)."""
    prior = torch.randn(shape, generator=generator)
    return prior, int(torch.randint(0, 2**31 - 1, (1,), generator=generator))


class SeededNoise:
    """The live side of ``verify_lookahead``: the policy's ``select_action`` takes each plan's randomness
    from ``generator`` (``draw_plan``), as a continuation does."""

    def __init__(self, policy: Any, generator: torch.Generator):
        from lerobot.utils.constants import ACTION

        self.policy, self.generator, self.original = policy, generator, policy.select_action
        cfg = policy.config
        self.shape = (1, cfg.horizon, cfg.action_feature.shape[0])

        def select_action(batch: dict[str, Any]) -> Tensor:
            if len(policy._queues[ACTION]) != 0:
                return self.original(batch)
            prior, seed = draw_plan(self.generator, self.shape)
            rows = batch["observation.state"].shape[0]
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(seed)
                return self.original(batch, noise=prior.expand(rows, -1, -1).contiguous())

        policy.select_action = select_action

    def close(self) -> None:
        del self.policy.select_action  # the class's method again


def verify_lookahead(evaluator: Any, setting: str, seeds: list[int], seed: int = 0, copies: int = 4) -> dict:
    """The Monte-Carlo oracle's self-check on ``seeds`` (one live batch of ``setting``).

    The live rollout (LeRobot's ``rollout`` on the evaluator's vector env, unguided, noise from a seeded
    generator) is looked ahead from its first observation: each row's first executed chunk runs in a copy
    of its env and the continuation policy plays on with the same noise stream. In the live batch shape
    the lookahead must reproduce every executed action bit for bit and every outcome; with each row
    repeated ``copies`` times (the oracle's batch shape) it reports the largest action deviation and
    whether the outcomes agree.
    """
    from lerobot.envs.utils import NEW_ROLLOUT_OPTION
    from lerobot.scripts.lerobot_eval import rollout

    policy = evaluator.policy
    env = evaluator.envs[setting]
    env_pre, env_post = evaluator.env_processors[setting]
    batch = env.num_envs
    padded = (seeds + [seeds[-1]] * batch)[:batch]
    policy.configure_guidance(guidance="off")
    live = SeededNoise(policy, torch.Generator().manual_seed(seed))
    try:
        with torch.no_grad():
            data = rollout(
                env, policy, env_pre, env_post, evaluator.preprocessor, evaluator.postprocessor, padded
            )
    finally:
        live.close()
    done = data["done"].numpy()
    last = np.where(done.any(axis=1), done.argmax(axis=1), done.shape[1] - 1)
    live_actions = data["action"].numpy()
    live_success = np.array([bool(data["success"][b, : last[b] + 1].any()) for b in range(batch)])
    chunk = policy.config.n_action_steps
    continuation = PolicyContinuation(
        type(policy).from_pretrained(evaluator.checkpoint, config=evaluator.config),
        evaluator.env_configs[setting],
        (env_pre, env_post),
        evaluator.preprocessor,
        evaluator.postprocessor,
    )
    try:
        found = {}
        for name, repeat in (("live_shape", 1), ("copies_shape", copies)):
            # Each row restarts from its seed's first state; the first chunk is the live one.
            sources = []
            for b in range(batch):
                source = evaluator.env_configs[setting].make_env()
                source.reset(seed=padded[b], options={NEW_ROLLOUT_OPTION: True})
                sources.append(source)
            generator = torch.Generator().manual_seed(seed)
            draw_plan(generator, live.shape)  # the live chunk's own draw
            rows = [b for b in range(batch) for _ in range(repeat)]
            first = np.stack([live_actions[b, :chunk] for b in rows])
            result = continuation.play([sources[b] for b in rows], first, [generator], [0] * len(rows))
            for source in sources:
                source.close()
            deviation, agree = 0.0, True
            for i, b in enumerate(rows):
                ran = np.asarray(result.actions[i])
                expected = live_actions[b, : last[b] + 1]
                length_ok = len(ran) == len(expected)
                if length_ok:
                    deviation = max(deviation, float(np.abs(ran - expected).max()))
                agree &= length_ok and bool(result.success[i]) == bool(live_success[b])
            found[name] = {"max_action_deviation": deviation, "outcomes_agree": bool(agree)}
    finally:
        continuation.close()
    found["episodes"] = batch
    found["exact"] = (
        found["live_shape"]["max_action_deviation"] == 0.0 and found["live_shape"]["outcomes_agree"]
    )
    return found


# Shadow envs (and continuation rows) of one batch: bounds memory, not the result.
MC_MAX_ROWS = 256


@dataclass
class MonteCarloDecision:
    """One decision of an MC row: the candidates' mean outcome over the draws and what else ranks them."""

    success: np.ndarray  # (N,) mean success over the K draws
    steps: np.ndarray  # (N,) mean steps to success over the succeeding draws (inf where none)
    learned_energy: np.ndarray  # (N,) the learned energy (E_ctrl, or the method's)
    value: np.ndarray | None  # (N,) V(z_pred(A)) where the policy has a value
    chosen: int
    # With ``keep_candidates``: what a candidate-level scorer would see (training data for one, and the
    # probe examples/candidate_scorer_probe.py): z_t, z_pred(A) (N, D) and the executed chunks (N, T_a, A),
    # normalised; and every draw's outcome (N, K), so that a probe can rank by some draws and read others.
    latent: np.ndarray | None = None
    predicted: np.ndarray | None = None
    chunks: np.ndarray | None = None
    draw_success: np.ndarray | None = None


class MonteCarloRanker(SimulatorRanker):
    """``guide.candidate_ranker`` of a Monte-Carlo oracle row (see the module docstring)."""

    def __init__(
        self,
        policy: Any,
        continuation: PolicyContinuation,
        vector_env: gym.vector.SyncVectorEnv,
        env_config: Any,
        env_processors: tuple[Any, Any],
        preprocessor: Any,
        postprocessor: Any,
        draws: int = 1,
        horizon_chunks: int | None = None,
        noise_seed: int = 0,
        max_rows: int = MC_MAX_ROWS,
        keep_candidates: bool = False,
    ):
        super().__init__(policy, vector_env, env_config, env_processors, preprocessor, postprocessor, "true")
        if draws < 1:
            raise ValueError(f"mc_draws must be >= 1, got {draws}.")
        self.continuation, self.draws, self.horizon_chunks = continuation, draws, horizon_chunks
        self.noise_seed, self.max_rows, self.keep_candidates = noise_seed, max_rows, keep_candidates
        self.mc_decisions: list[MonteCarloDecision] = []

    def __call__(self, guide: FeedbackGuide, candidates: Tensor, energies: Tensor) -> Tensor:
        num = energies.shape[1]
        scores = energies.clone()
        if (decision := self._decision(guide, candidates, energies)) is None:
            return scores
        active, rows, flat, executed = decision
        actions = self.env_actions(executed)  # (a * N, T_a, A), candidate-major per row
        # The true one-chunk energy, the last tie-break.
        observations = [
            self.outcome(self.vector_env.envs[row], actions[i * num + n])
            for i, row in enumerate(active)
            for n in range(num)
        ]
        truth = self.encode(observations).to(energies)
        true_energy = guide.expert_energy(truth, guide.weights(), rows).reshape(len(active), num)
        value = predicted = None
        if guide.value is not None or self.keep_candidates:
            predicted = guide.predict(guide.latent[rows], guide.guidance_correction()[rows], flat)
        if guide.value is not None:
            value = guide.value(predicted).reshape(len(active), num).cpu().numpy()
        kept: dict[str, np.ndarray] = {}
        if self.keep_candidates:
            kept = {
                "latent": guide.latent[rows].detach().cpu().numpy(),
                "predicted": predicted.detach().reshape(len(active), num, -1).cpu().numpy(),
                "chunks": executed.detach().reshape(len(active), num, *executed.shape[1:]).cpu().numpy(),
            }
        # Continuations: row-major (live row, candidate, draw), in slices of at most ``max_rows`` shadow
        # envs; every slice re-creates this decision's generators, so all rows see the same noise.
        decision = len(self.mc_decisions)
        seeds = [self.noise_seed * 1_000_003 + decision * 97 + k for k in range(self.draws)]
        jobs = [
            (self.vector_env.envs[row], actions[i * num + n], k)
            for i, row in enumerate(active)
            for n in range(num)
            for k in range(self.draws)
        ]
        state = torch.random.get_rng_state()
        found_success, found_steps = [], []
        for start in range(0, len(jobs), self.max_rows):
            part = jobs[start : start + self.max_rows]
            generators = [torch.Generator().manual_seed(seed) for seed in seeds]
            result = self.continuation.play(
                [j[0] for j in part],
                np.stack([j[1] for j in part]),
                generators,
                [j[2] for j in part],
                self.horizon_chunks,
            )
            found_success.append(result.success)
            found_steps.append(result.steps)
        if not torch.equal(state, torch.random.get_rng_state()):
            raise RuntimeError("The lookahead consumed the live rollout's random numbers.")
        result = Lookahead(np.concatenate(found_success), np.concatenate(found_steps), [])
        success = result.success.reshape(len(active), num, self.draws).astype(np.float64)
        steps = np.where(result.success, result.steps, 0).reshape(len(active), num, self.draws)
        if self.keep_candidates:
            kept["draw_success"] = success
        mean_success = success.mean(-1)
        wins = success.sum(-1)
        mean_steps = np.divide(steps.sum(-1), wins, out=np.full(wins.shape, np.inf), where=wins > 0)
        energy = true_energy.cpu().numpy()
        for i, row in enumerate(active):
            order = np.lexsort((energy[i], mean_steps[i], -mean_success[i]))
            ranks = np.empty(num)
            ranks[order] = np.arange(num)
            scores[row] = torch.as_tensor(ranks, dtype=scores.dtype, device=scores.device)
            self.mc_decisions.append(
                MonteCarloDecision(
                    success=mean_success[i],
                    steps=mean_steps[i],
                    learned_energy=energies[row].cpu().numpy(),
                    value=None if value is None else value[i],
                    chosen=int(order[0]),
                    **{key: found[i] for key, found in kept.items()},
                )
            )
        return scores


def mc_diagnostics(decisions: Sequence[MonteCarloDecision], episodes: int, seconds: float) -> dict[str, Any]:
    """What an MC row measured over its decisions: how often some / all candidates succeed, how often the
    executed one is not candidate 0, the within-decision Spearman rho of the learned energy (negated)
    and of V with the MC success, and the seconds per episode."""

    def share(flags: list[bool]) -> float | None:
        return float(np.mean(flags)) if flags else None

    def rho(scores: Callable[[MonteCarloDecision], np.ndarray | None]) -> float | None:
        return _mean([spearman(scores(d), d.success) for d in decisions if scores(d) is not None])

    return {
        "decisions": len(decisions),
        "some_succeed": share([bool((d.success > 0).any()) for d in decisions]),
        "all_succeed": share([bool((d.success > 0).all()) for d in decisions]),
        "not_candidate_0": share([d.chosen != 0 for d in decisions]),
        "spearman_energy_success": rho(lambda d: -d.learned_energy),
        "spearman_value_success": rho(lambda d: d.value),
        "seconds_per_episode": seconds / max(episodes, 1),
    }


def evaluate_mc_rows(
    evaluator: Any,
    setting: str,
    seeds: list[int],
    settings: Mapping[str, Any],
    num_candidates: int,
    candidate_noise: float,
    draws: int = 1,
    horizon_chunks: int | None = None,
    rows: Sequence[OracleRow] = tuple(MC_ROWS.values()),
    keep_candidates: bool = False,
    row_dir: Path | None = None,
) -> dict[str, dict[str, Any]]:
    """The Monte-Carlo rows on ``seeds`` of ``setting``: per row, the per-episode outcomes and
    ``mc_diagnostics``; with ``keep_candidates`` also its ``MonteCarloDecision`` list (``decisions``),
    each with the candidates' latents and chunks.

    With ``row_dir`` each finished row is kept there (``<row>.json``) and a row found there is not run
    again: one row of a long task takes most of an hour on 2 cores, and a run cut off between its rows
    resumes from the next one. The caller owns ``row_dir``'s match with this run's settings, as the
    bench's stage cache does."""
    if row_dir is not None and keep_candidates:
        raise ValueError(
            "evaluate_mc_rows keeps rows in row_dir as JSON, which the candidates' tensors are not."
        )
    policy = evaluator.policy
    continuation = PolicyContinuation(
        type(policy).from_pretrained(evaluator.checkpoint, config=evaluator.config),
        evaluator.env_configs[setting],
        evaluator.env_processors[setting],
        evaluator.preprocessor,
        evaluator.postprocessor,
    )
    results = {}
    try:
        for row in rows:
            kept = None if row_dir is None else Path(row_dir) / f"{row.name}.json"
            if kept is not None and kept.exists():
                results[row.name] = json.loads(kept.read_text())
                continue
            ranker = MonteCarloRanker(
                policy,
                continuation,
                evaluator.envs[setting],
                evaluator.env_configs[setting],
                evaluator.env_processors[setting],
                evaluator.preprocessor,
                evaluator.postprocessor,
                draws=draws,
                horizon_chunks=horizon_chunks,
                keep_candidates=keep_candidates,
            )
            policy.guide.candidate_ranker = ranker
            start = time.perf_counter()
            try:
                outcome = evaluator.evaluate(
                    setting, seeds, oracle_guidance(row, settings, num_candidates, candidate_noise)
                )
            finally:
                policy.guide.candidate_ranker = None
                ranker.close()
            results[row.name] = {
                "successes": outcome.successes,
                "diagnostics": mc_diagnostics(ranker.mc_decisions, len(seeds), time.perf_counter() - start),
            }
            if keep_candidates:
                results[row.name]["decisions"] = ranker.mc_decisions
            if kept is not None:
                write_json_atomically(kept, results[row.name])
    finally:
        continuation.close()
    return results
