"""The simulator as a perfect world model: exact state copies, oracle ranking and its diagnostics.

Where can guidance win? Sample-and-rank (``num_candidates`` = N) executes the candidate chunk with the
lowest energy E_ctrl of its predicted outcome. Ranking the same candidates by the energy of what really
happens separates the three parts guidance needs: the energy itself, the learned world model, and the
candidates it chooses among. For every candidate, the live env's state is copied into a second env of
the same task, the candidate's executed chunk runs there, the observation that follows is encoded with
the policy's own psi, and its true energy (same memory, same weights) replaces the learned one. That is
a world model without error, with the paper's energy: it bounds what any learned model can give, and
it needs the simulator, so its rows are oracles that cannot be deployed.

* ``copy_sim_state`` copies an env's whole simulator state: the full ``MjData`` (``mj_copyData``:
  Fetch's action step reads body positions left by the previous step, so the integration state of
  ``mj_setState`` is not enough), the model's site positions (r1lite's pads, rewritten at every reset;
  Fetch's goal marker) and the Python attributes that step() reads (r1lite's placement stage and order
  flag, Fetch's goal). ``verify_state_copy`` is its self-check.
* ``SimulatorRanker`` is the policy's ``guide.candidate_ranker`` during an oracle row: it scores every
  candidate by its true energy (``rank_by="true"``) or leaves the learned energy in charge
  (``"learned"``) and, either way, records both energies, the candidates' spread and the world model's
  one-step error on them, per decision.
* ``ORACLE_ROWS`` are the bench's rows; ``evaluate_oracle_rows`` runs them and
  ``ranking_diagnostics`` reads their records.
"""

from __future__ import annotations

import copy
import itertools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from lerobot_fbwm.configuration_fbwm import STRENGTH_FIELD
from lerobot_fbwm.envs._render import import_mujoco
from lerobot_fbwm.guidance import FeedbackGuide, control_energy
from lerobot_fbwm.world_model import per_sample_loss

mujoco = import_mujoco()

# What ``copy_sim_state`` copies. "integration" (mj_setState with mjSTATE_INTEGRATION) instead of
# "data" is the incomplete copy the self-check exists to catch.
SIM_STATE_PARTS = ("data", "site_pos", "attributes")
# Largest |difference| of any observation value between the live env and its copy that counts as exact.
STATE_COPY_TOLERANCE = 1e-6
RANK_BY = ("true", "learned")


@dataclass(frozen=True)
class _SimHandles:
    model: Any
    data: Any
    # (object, attribute) pairs of the Python state that step() reads.
    attributes: tuple[tuple[Any, str], ...]


def _sim_handles(env: gym.Env) -> _SimHandles:
    from lerobot_fbwm.envs.fetch import FetchOODEnv
    from lerobot_fbwm.envs.r1lite import R1LiteEnv

    sim = env.unwrapped
    if isinstance(sim, R1LiteEnv):
        return _SimHandles(sim.model, sim.data, ((sim, "_stage"), (sim, "_out_of_order")))
    if isinstance(sim, FetchOODEnv):
        fetch = sim.fetch
        return _SimHandles(fetch.model, fetch.data, ((fetch, "goal"), (sim, "_raw")))
    raise TypeError(f"No simulator-state copy for {type(sim).__name__}: r1lite_sim and fetch_ood envs only.")


def copy_sim_state(source: gym.Env, target: gym.Env, parts: Sequence[str] = SIM_STATE_PARTS) -> None:
    """Make ``target`` (an env of the same task) continue exactly as ``source`` would."""
    src, dst = _sim_handles(source), _sim_handles(target)
    if "data" in parts:
        mujoco.mj_copyData(dst.data, dst.model, src.data)
    elif "integration" in parts:
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.empty(mujoco.mj_stateSize(src.model, spec))
        mujoco.mj_getState(src.model, src.data, state, spec)
        mujoco.mj_setState(dst.model, dst.data, state, spec)
    if "site_pos" in parts:
        dst.model.site_pos[:] = src.model.site_pos
    if "attributes" in parts:
        for (src_obj, name), (dst_obj, _) in zip(src.attributes, dst.attributes, strict=True):
            setattr(dst_obj, name, copy.deepcopy(getattr(src_obj, name)))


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
    parts: Sequence[str] = SIM_STATE_PARTS,
    action_seed: int = 0,
) -> float:
    """The copy's self-check: the largest |difference| between the observations of a live env and of its
    copy, re-copied at every chunk boundary, when both run the same random actions (exact: 0)."""
    live, shadow = make_env(), make_env()
    try:
        live.reset(seed=seed)
        shadow.reset(seed=seed + 1)  # a different scene, so whatever the copy misses shows
        live.action_space.seed(action_seed)
        worst = 0.0
        for _ in range(num_chunks):
            copy_sim_state(live, shadow, parts)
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

    def __call__(self, guide: FeedbackGuide, candidates: Tensor, energies: Tensor) -> Tensor:
        num = energies.shape[1]
        scores = energies.clone()
        active = self._active_rows(guide.config.n_action_steps)
        if not active:
            return scores
        rows = torch.tensor(active, device=energies.device)
        flat = candidates[rows].flatten(0, 1)  # (a * N, horizon, A), candidate-major per row
        executed = guide.executed_chunk(flat)
        actions = self.env_actions(executed)
        observations = [
            self.outcome(self.vector_env.envs[row], actions[i * num + n])
            for i, row in enumerate(active)
            for n in range(num)
        ]
        truth = self.encode(observations).to(energies)  # (a * N, D)
        weights = guide.weights()
        true_energy = control_energy(truth, guide.memory, weights).reshape(len(active), num)
        predicted = guide.predict(guide.latent[rows], guide.guidance_correction()[rows], flat)
        wm_error = per_sample_loss(predicted, truth).reshape(len(active), num)
        if self.rank_by == "true":
            scores[rows] = true_energy
        chosen = scores[rows].argmin(1)
        start_energy = control_energy(guide.latent[rows], guide.memory, weights)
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
@dataclass(frozen=True)
class OracleRow:
    """One decomposition row: which candidates (the policy's N samples, or one and N - 1 noisy copies)
    and what ranks them (the true energy from the simulator, or the learned one)."""

    name: str
    label: str
    rank_by: str
    wide: bool


ORACLE_ROWS: dict[str, OracleRow] = {
    r.name: r
    for r in (
        OracleRow("rank_oracle", "policy's N samples, true energy (oracle)", "true", False),
        OracleRow("rank_oracle_wide", "1 sample + N-1 noisy copies, true energy (oracle)", "true", True),
        OracleRow("rank_wm", "policy's N samples, learned energy", "learned", False),
        OracleRow("rank_wm_wide", "1 sample + N-1 noisy copies, learned energy", "learned", True),
    )
}


# The world-model variants whose learned rows the bench adds as ``<row>@<variant>`` (bench/pipeline.py).
WM_VARIANT_LABELS = {
    "online": "online-WM rounds",
    "ensemble": "WM ensemble, disagreement penalty / gate",
}


def oracle_row_label(name: str) -> str:
    """``rank_wm_wide`` or ``rank_wm_wide@online`` -> the table's label."""
    row, _, variant = name.partition("@")
    label = ORACLE_ROWS[row].label
    return f"{label} [{WM_VARIANT_LABELS[variant]}]" if variant else label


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
        }
    return results
