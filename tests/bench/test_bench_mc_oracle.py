"""The Monte-Carlo lookahead oracle (bench/studies/oracle.py): its ranking on a constructed case, its self-check on
every env variant, and the live rollout's random numbers left as they were."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from lerobot_fbwm.bench.studies.oracle import (
    Lookahead,
    MonteCarloRanker,
    mc_diagnostics,
    verify_lookahead,
)
from lerobot_fbwm.bench.studies.rows import MC_ROWS, oracle_row_label
from tests.conftest import SIM_TASKS
from tests.fbwm_helpers import observation, tiny_policy


class _Live:
    def __init__(self) -> None:
        self.elapsed = 0

    def get_wrapper_attr(self, name: str) -> int:
        return {"_elapsed_steps": self.elapsed, "_max_episode_steps": 50}[name]


class _ScriptedContinuation:
    """Stands in for the base policy's playout: row outcomes from the candidate's chunk (its first action's
    first entry codes the outcome: > 0.5 succeeds after that many steps, else fails)."""

    def __init__(self) -> None:
        self.calls = []

    def play(self, sources, chunks, generators, draw_of_row, horizon_chunks=None):
        self.calls.append(len(sources))
        torch.randn(3)  # consumes random numbers inside, as a real sampler may
        code = chunks[:, 0, 0]
        success = code > 0.5
        return Lookahead(success, np.where(success, np.round(code * 10), 50).astype(np.int64), [])


class _ConstructedMC(MonteCarloRanker):
    def __init__(self, policy, num_rows: int, max_rows: int = 4):
        self.vector_env = SimpleNamespace(envs=[_Live() for _ in range(num_rows)])
        shadow = SimpleNamespace(reset=lambda seed: None, close=lambda: None, unwrapped=SimpleNamespace())
        super().__init__(
            policy,
            _ScriptedContinuation(),
            self.vector_env,
            SimpleNamespace(make_env=lambda: shadow),
            (lambda batch: batch, lambda transition: transition),
            lambda batch: batch,
            lambda action: action,
            max_rows=max_rows,
        )

    def env_actions(self, chunks):
        return chunks.cpu().numpy()

    def outcome(self, live, actions):
        return {"energy": float(actions[0, 1])}

    def encode(self, observations):
        dim = self.policy.config.latent_dim
        return torch.stack([torch.full((dim,), o["energy"]) for o in observations])


def test_the_mc_oracle_picks_the_succeeding_candidate_then_the_earlier_then_the_lower_energy():
    batch, num = 3, 4
    policy = tiny_policy(seed=2, guidance="feedback", guidance_scale=0.0, num_candidates=num)
    dim = policy.config.latent_dim
    policy.expert_memory.set(torch.zeros(1, dim), torch.ones(dim))  # E_ctrl = D e^2 for a latent full of e
    guide = policy.guide
    ranker = _ConstructedMC(policy, batch)
    obs = observation(batch_size=batch)
    samples = torch.zeros(batch, num, policy.config.horizon, 4)
    start = guide.chunk_start
    # Row 0: only candidate 2 succeeds. Row 1: candidates 1 (after 9 steps) and 3 (after 6) succeed.
    # Row 2: none succeeds; candidate 1 has the lowest true energy.
    codes = [[0.0, 0.0, 0.9, 0.0], [0.0, 0.9, 0.0, 0.6], [0.0, 0.0, 0.0, 0.0]]
    energies = [[1.0, 1.0, 1.0, 1.0], [0.0, 1.0, 0.0, 2.0], [3.0, 0.5, 2.0, 1.0]]
    for b in range(batch):
        for n in range(num):
            samples[b, n, start, 0] = codes[b][n]
            samples[b, n, start, 1] = energies[b][n]
    with torch.inference_mode():
        cond = policy.diffusion._prepare_global_conditioning(
            {k: torch.stack([v, v], 1) for k, v in obs.items()}
        )
        guide.begin_chunk(cond)
        guide.candidate_ranker = ranker
        state = torch.random.get_rng_state()
        with pytest.raises(RuntimeError, match="consumed the live rollout's random numbers"):
            guide.pick_candidates(samples.flatten(0, 1))
        # A continuation must leave the live stream alone (the real one forks it per plan).
        torch.random.set_rng_state(state)
        ranker.continuation.play = _forked(ranker.continuation.play)
        for live in ranker.vector_env.envs:  # the next decision, one chunk later
            live.elapsed += policy.config.n_action_steps
        picked = guide.pick_candidates(samples.flatten(0, 1))
    assert [int(c) for c in guide.last_choice] == [2, 3, 1]
    assert torch.equal(picked, samples[torch.arange(batch), torch.tensor([2, 3, 1])])
    # 12 continuations in slices of at most 4 shadow envs.
    assert ranker.continuation.calls[-3:] == [4, 4, 4]
    found = mc_diagnostics(ranker.mc_decisions, episodes=batch, seconds=3.0)
    assert found["decisions"] == batch
    assert found["some_succeed"] == pytest.approx(2 / 3) and found["all_succeed"] == 0.0
    assert found["not_candidate_0"] == 1.0 and found["seconds_per_episode"] == 1.0


def _forked(play):
    def forked(*args, **kwargs):
        with torch.random.fork_rng(devices=[]):
            return play(*args, **kwargs)

    return forked


def test_mc_rows_are_oracles_with_labels():
    assert set(MC_ROWS) == {"rank_mc_oracle", "rank_mc_oracle_wide"}
    assert all(r.rank_by == "outcome" for r in MC_ROWS.values())
    assert MC_ROWS["rank_mc_oracle_wide"].wide and not MC_ROWS["rank_mc_oracle"].wide
    assert "Monte-Carlo" in oracle_row_label("rank_mc_oracle")


@pytest.mark.parametrize(("env_type", "task"), SIM_TASKS)
def test_the_lookahead_reproduces_the_live_rollout_on_every_env_variant(sim_checkpoints, env_type, task):
    from lerobot.envs.configs import EnvConfig

    from lerobot_fbwm.sim.rollouts import PolicyEvaluator

    cfg = EnvConfig.get_choice_class(env_type)(task=task, obs_type="state", joint_noise_std=0.1)
    evaluator = PolicyEvaluator(Path(sim_checkpoints[(env_type, task)]["checkpoint"]), {"ood": cfg}, 2)
    try:
        check = verify_lookahead(evaluator, "ood", [3, 4], copies=2)
    finally:
        evaluator.close()
    assert check["exact"], check
    assert check["live_shape"]["max_action_deviation"] == 0.0
    assert check["episodes"] == 2


def test_the_lookahead_leaves_the_live_rollout_unchanged(sim_checkpoints):
    """Sample-and-rank by the learned energy with and without a Monte-Carlo lookahead that is computed at
    every decision and then ignored: the executed actions are identical."""
    from lerobot.envs.configs import EnvConfig

    from lerobot_fbwm.bench.studies.oracle import PolicyContinuation
    from lerobot_fbwm.sim.rollouts import PolicyEvaluator

    env_type, task = "fetch_ood", "FetchPickAndPlace-v4"
    cfg = EnvConfig.get_choice_class(env_type)(task=task, obs_type="state", joint_noise_std=0.1)
    checkpoint = Path(sim_checkpoints[(env_type, task)]["checkpoint"])
    evaluator = PolicyEvaluator(checkpoint, {"ood": cfg}, 2)
    guidance = {"guidance": "feedback", "guidance_step": 0.0, "num_candidates": 3}

    class Ignored(MonteCarloRanker):
        def __call__(self, guide, candidates, energies):
            super().__call__(guide, candidates, energies)
            return energies

    def actions(ranker) -> torch.Tensor:
        evaluator.policy.configure_guidance(**guidance)
        evaluator.policy.guide.candidate_ranker = ranker
        try:
            return torch.cat([data["action"] for _, data, _ in evaluator.rollout_batches("ood", [5, 6])])
        finally:
            evaluator.policy.guide.candidate_ranker = None

    continuation = PolicyContinuation(
        type(evaluator.policy).from_pretrained(checkpoint),
        cfg,
        evaluator.env_processors["ood"],
        evaluator.preprocessor,
        evaluator.postprocessor,
    )
    try:
        plain = actions(None)
        ranker = Ignored(
            evaluator.policy,
            continuation,
            evaluator.envs["ood"],
            cfg,
            evaluator.env_processors["ood"],
            evaluator.preprocessor,
            evaluator.postprocessor,
        )
        looked_ahead = actions(ranker)
    finally:
        continuation.close()
        evaluator.close()
    assert len(ranker.mc_decisions) > 0
    assert torch.equal(plain, looked_ahead)


class _RowlessPolicy:
    """Just what ``evaluate_mc_rows`` touches outside the ranker and the continuation it builds."""

    def __init__(self) -> None:
        self.guide = SimpleNamespace(candidate_ranker=None)

    @classmethod
    def from_pretrained(cls, checkpoint, config=None):
        return cls()


def test_mc_rows_kept_in_row_dir_are_not_run_again(tmp_path, monkeypatch):
    """A run cut off between the two MC rows resumes from the second: the first, kept in ``row_dir``, is
    read back and only the missing row is evaluated (and then kept too)."""
    import json

    from lerobot_fbwm.bench.studies import oracle

    class _Ranker:
        def __init__(self, *args, **kwargs):
            self.mc_decisions = []

        def close(self):
            pass

    monkeypatch.setattr(oracle, "PolicyContinuation", lambda *args: SimpleNamespace(close=lambda: None))
    monkeypatch.setattr(oracle, "MonteCarloRanker", _Ranker)
    evaluated = []

    def evaluate(setting, seeds, guidance):
        evaluated.append(guidance["candidate_noise"])
        return SimpleNamespace(successes=[True, False])

    evaluator = SimpleNamespace(
        policy=_RowlessPolicy(),
        checkpoint="ckpt",
        config=None,
        env_configs={"ood": None},
        env_processors={"ood": None},
        envs={"ood": None},
        preprocessor=None,
        postprocessor=None,
        evaluate=evaluate,
    )
    row_dir = tmp_path / "oracle_mc_ood.rows"
    kept = {"successes": [False, False], "diagnostics": {"decisions": 7, "seconds_per_episode": 40.0}}
    row_dir.mkdir()
    (row_dir / "rank_mc_oracle.json").write_text(json.dumps(kept))
    rows = oracle.evaluate_mc_rows(evaluator, "ood", [1, 2], {}, 4, 0.2, row_dir=row_dir)
    assert rows["rank_mc_oracle"] == kept  # read back, not re-run
    assert evaluated == [0.2]  # only the wide row ran
    assert rows["rank_mc_oracle_wide"]["successes"] == [True, False]
    assert json.loads((row_dir / "rank_mc_oracle_wide.json").read_text()) == rows["rank_mc_oracle_wide"]
    assert sorted(p.name for p in row_dir.iterdir()) == ["rank_mc_oracle.json", "rank_mc_oracle_wide.json"]
    with pytest.raises(ValueError, match="row_dir as JSON"):
        oracle.evaluate_mc_rows(evaluator, "ood", [1, 2], {}, 4, 0.2, keep_candidates=True, row_dir=row_dir)


def test_a_json_write_cut_off_leaves_no_file_that_reads_as_finished(tmp_path, monkeypatch):
    from lerobot_fbwm.bench.schema import write_json_atomically

    path = tmp_path / "stages" / "oracle_mc_id.json"
    write_json_atomically(path, {"result": [1, 2]})
    assert path.read_text() == '{"result": [1, 2]}' and list(path.parent.iterdir()) == [path]
    write_text = Path.write_text

    def killed_half_way(self, text):
        write_text(self, text[: len(text) // 2])
        raise KeyboardInterrupt

    monkeypatch.setattr(Path, "write_text", killed_half_way)
    with pytest.raises(KeyboardInterrupt):
        write_json_atomically(path, {"result": [3, 4]})
    monkeypatch.undo()
    assert path.read_text() == '{"result": [1, 2]}'  # the finished record is untouched
