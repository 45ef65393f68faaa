"""The simulator as a perfect world model (bench/studies/oracle.py): exact state copies, the oracle ranking and
the statistics of its diagnostics, on real envs and on constructed inputs."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from lerobot_fbwm.bench.studies.oracle import (
    STATE_COPY_TOLERANCE,
    Decision,
    SimulatorRanker,
    _copy_attributes,
    _copy_model_fields,
    _sim_handles,
    auroc,
    oracle_guidance,
    pairwise_rms,
    ranking_diagnostics,
    spearman,
    verify_state_copy,
)
from lerobot_fbwm.bench.studies.rows import ORACLE_ROWS
from lerobot_fbwm.policy.guidance import control_energy
from lerobot_fbwm.sim.envs._render import import_mujoco
from tests.fbwm_helpers import observation, tiny_policy

# The parts of a complete copy (bench/studies/oracle.py's copy_sim_state); "integration" (mj_setState with
# mjSTATE_INTEGRATION) in place of "data" copies less than the full MjData; "model_fields": the model
# arrays resets rewrite (site positions; MetaWorld's also its object bodies).
COMPLETE = ("data", "model_fields", "attributes")
# (env type, task, the parts of an incomplete copy that must fail the check on that env)
ENV_VARIANTS = [
    ("r1lite_sim", "pick_place", ("integration", "attributes")),  # the pads live in model.site_pos
    ("r1lite_sim", "two_stage", ("data", "attributes")),
    ("fetch_ood", "FetchPickAndPlace-v4", ("integration", "model_fields", "attributes")),  # mj_setState only
    ("fetch_ood", "FetchPush-v4", ("data", "model_fields")),  # the goal is a Python attribute
    ("metaworld_ood", "drawer-open-v3", ("data", "attributes")),  # the drawer is a model body
    ("metaworld_ood", "pick-place-v3", ("data", "model_fields")),  # the goal is a Python attribute
]


def _env_config(env_type: str, task: str):
    from lerobot.envs.configs import EnvConfig

    return EnvConfig.get_choice_class(env_type)(task=task, obs_type="state", joint_noise_std=0.1)


def copy_parts(parts: tuple[str, ...]):
    """A state copy of only ``parts``: the self-check must tell it from the bench's complete copy."""
    mujoco = import_mujoco()

    def copy_state(source, target) -> None:
        src, dst = _sim_handles(source), _sim_handles(target)
        if "data" in parts:
            mujoco.mj_copyData(dst.data, dst.model, src.data)
        elif "integration" in parts:
            spec = mujoco.mjtState.mjSTATE_INTEGRATION
            state = np.empty(mujoco.mj_stateSize(src.model, spec))
            mujoco.mj_getState(src.model, src.data, state, spec)
            mujoco.mj_setState(dst.model, dst.data, state, spec)
        if "model_fields" in parts:
            _copy_model_fields(src, dst)
        if "attributes" in parts:
            _copy_attributes(src, dst)

    return copy_state


@pytest.mark.parametrize(("env_type", "task", "incomplete"), ENV_VARIANTS)
def test_state_copy_is_exact_and_an_incomplete_copy_fails_the_check(env_type, task, incomplete):
    cfg = _env_config(env_type, task)
    assert verify_state_copy(cfg.make_env, seed=5, num_chunks=2) < STATE_COPY_TOLERANCE
    # The test's own copier is exact with every part, so what breaks below is the part it leaves out.
    exact = verify_state_copy(cfg.make_env, seed=5, num_chunks=2, copy_state=copy_parts(COMPLETE))
    assert exact < STATE_COPY_TOLERANCE
    assert verify_state_copy(cfg.make_env, seed=5, num_chunks=2, copy_state=copy_parts(incomplete)) > 1e-3


def test_statistics_on_constructed_inputs():
    assert spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    # ranks (0, 1, 2, 3) against (1, 0, 3, 2): 1 - 6 * sum(d^2) / (n (n^2 - 1)) = 1 - 6 * 4 / 60
    assert spearman([1, 2, 3, 4], [2, 1, 4, 3]) == pytest.approx(0.6)
    assert spearman([1, 1, 1], [1, 2, 3]) is None
    chunks = torch.zeros(3, 2, 2)
    chunks[1] += 1.0
    chunks[2] += 3.0
    assert pairwise_rms(chunks) == pytest.approx((1 + 3 + 2) / 3)
    assert pairwise_rms(chunks[:1]) == 0.0
    assert auroc([3, 4, 1, 2], [True, True, False, False]) == 1.0
    assert auroc([1, 2, 3, 4], [True, True, False, False]) == 0.0
    assert auroc([1, 1], [True, False]) == 0.5
    assert auroc([1, 2], [True, True]) is None


def test_ranking_diagnostics_on_constructed_decisions():
    decisions = [
        # learned ranks like the truth: top-1 hit, no regret
        Decision(np.array([1.0, 2.0, 3.0]), np.array([0.1, 0.2, 0.3]), np.array([0.5, 1.0, 1.0]), 0.2, 0.04),
        # learned picks the worst: regret 2, rho -1
        Decision(np.array([1.0, 2.0, 3.0]), np.array([0.3, 0.2, 0.1]), np.array([0.1, 3.0, 3.0]), 0.4, 0.02),
    ]
    episodes = [{"start_energy": 5.0, "energies": [4.0, 6.0]}, {"start_energy": 1.0, "energies": [1.0, 1.0]}]
    found = ranking_diagnostics(decisions, episodes, successes=[False, True], wide=True)
    assert found["decisions"] == 2
    assert found["spearman_within"] == pytest.approx(0.0)  # (1 + -1) / 2
    assert found["top1"] == pytest.approx(0.5)
    assert found["regret"] == pytest.approx(1.0)
    assert found["candidate_spread"] == pytest.approx(0.3)
    assert found["true_outcome_variance"] == pytest.approx(0.03)
    assert found["true_energy_spread"] == pytest.approx(np.std([1.0, 2.0, 3.0]))
    assert found["wm_error_policy"] == pytest.approx(0.3)  # candidate 0 of a widened set
    assert found["wm_error_wide"] == pytest.approx(2.0)
    assert found["auroc_failure_energy"] == {"mean_along_episode": 1.0, "start": 1.0}
    narrow = ranking_diagnostics(decisions, episodes, successes=[False, True], wide=False)
    assert (
        narrow["wm_error_policy"] == pytest.approx((2.5 / 3 + 6.1 / 3) / 2)
        and narrow["wm_error_wide"] is None
    )


class _Live:
    """A live sub-env as the ranker sees it: only its TimeLimit step count."""

    def __init__(self) -> None:
        self.elapsed = 0

    def get_wrapper_attr(self, name: str) -> int:
        assert name == "_elapsed_steps"
        return self.elapsed


class _ConstructedRanker(SimulatorRanker):
    """The ranker with the simulator replaced by given true outcomes (candidate n of row b -> truth[b, n])."""

    def __init__(self, policy, truth: torch.Tensor, rank_by: str, num_rows: int):
        shadow = SimpleNamespace(reset=lambda seed: None, close=lambda: None, unwrapped=SimpleNamespace())
        self.vector_env = SimpleNamespace(envs=[_Live() for _ in range(num_rows)])
        super().__init__(
            policy,
            self.vector_env,
            SimpleNamespace(make_env=lambda: shadow),
            (lambda batch: batch, lambda transition: transition),
            lambda batch: batch,
            lambda action: action,
            rank_by,
        )
        self.truth = truth

    def outcome(self, live, actions):
        return {"row": self.vector_env.envs.index(live)}

    def encode(self, observations):
        counts: dict[int, int] = {}
        rows = []
        for o in observations:
            n = counts.get(o["row"], 0)
            counts[o["row"]] = n + 1
            rows.append(self.truth[o["row"], n])
        return torch.stack(rows)


def _constructed_pick(policy, rank_by: str, batch: int, num: int):
    """One sample-and-rank decision of ``policy`` with constructed true outcomes: (ranker, truth,
    samples, the picked candidates)."""
    guide = policy.guide
    truth = torch.randn(batch, num, policy.config.latent_dim, generator=torch.Generator().manual_seed(4))
    ranker = _ConstructedRanker(policy, truth, rank_by, batch)
    obs = observation(batch_size=batch)
    with torch.inference_mode():
        cond = policy.diffusion._prepare_global_conditioning(
            {k: torch.stack([v, v], 1) for k, v in obs.items()}
        )
        guide.begin_chunk(cond)
        samples = torch.randn(
            batch * num, policy.config.horizon, 4, generator=torch.Generator().manual_seed(5)
        )
        guide.candidate_ranker = ranker
        picked = guide.pick_candidates(samples)
    return ranker, truth, samples, picked


@pytest.mark.parametrize("rank_by", ["true", "learned"])
def test_oracle_ranking_picks_the_true_energy_argmin(rank_by):
    batch, num = 3, 5
    policy = tiny_policy(seed=6, guidance="feedback", guidance_scale=0.0, num_candidates=num)
    guide = policy.guide
    ranker, truth, samples, picked = _constructed_pick(policy, rank_by, batch, num)
    true_energy = control_energy(truth.flatten(0, 1), guide.memory, guide.weights()).reshape(batch, num)
    learned = guide.last_candidate_energies
    expected = (true_energy if rank_by == "true" else learned).argmin(1)
    candidates = samples.reshape(batch, num, *samples.shape[1:])
    assert torch.equal(picked, candidates[torch.arange(batch), expected])
    assert not torch.equal(true_energy.argmin(1), learned.argmin(1))  # the two rankings disagree here
    assert len(ranker.decisions) == batch
    for row, decision in enumerate(ranker.decisions):
        assert np.allclose(decision.true_energy, true_energy[row].numpy(), atol=1e-6)
        assert np.allclose(decision.learned_energy, learned[row].numpy())
        assert decision.spread > 0
    # Row 1's episode ended and its env was reset: the next decision leaves it out.
    for row, live in enumerate(ranker.vector_env.envs):
        live.elapsed = 3 if row == 1 else policy.config.n_action_steps
    with torch.inference_mode():
        guide.pick_candidates(samples)
    assert len(ranker.decisions) == batch + 2
    ranker.reset()
    assert [len(e["energies"]) for e in ranker.batches[0]] == [2, 1, 2]


def test_the_true_ranking_of_a_value_policy_ranks_by_the_value_of_the_true_next_latent():
    batch, num = 3, 5
    policy = tiny_policy(
        seed=6, guidance="feedback", guidance_scale=0.0, num_candidates=num, value_head=True, energy="value"
    )
    torch.manual_seed(11)
    for parameter in policy.value.parameters():  # a value that varies over the latents
        torch.nn.init.normal_(parameter, std=0.1)
    guide = policy.guide
    ranker, truth, samples, picked = _constructed_pick(policy, "true", batch, num)
    with torch.inference_mode():
        value = guide.value(truth.flatten(0, 1)).reshape(batch, num)
    true_ctrl = control_energy(truth.flatten(0, 1), guide.memory, guide.weights()).reshape(batch, num)
    candidates = samples.reshape(batch, num, *samples.shape[1:])
    assert torch.equal(picked, candidates[torch.arange(batch), value.argmax(1)])
    assert not torch.equal(value.argmax(1), true_ctrl.argmin(1))  # not the paper's energy's choice
    # The diagnostics keep E_ctrl of the outcome, whatever ranks.
    assert np.allclose(ranker.decisions[0].true_energy, true_ctrl[0].numpy(), atol=1e-6)


def test_oracle_rows_cover_both_candidate_sets_and_both_rankings():
    assert {(r.rank_by, r.wide) for r in ORACLE_ROWS.values()} == {
        ("true", False),
        ("true", True),
        ("learned", False),
        ("learned", True),
    }
    settings = {
        "guidance_form": "step",
        "guidance_step": 0.03,
        "action_aware_beta": 0.5,
        "feedback_gain": 0.5,
    }
    wide = oracle_guidance(ORACLE_ROWS["rank_oracle_wide"], settings, 16, 0.1)
    assert wide == {
        **settings,
        "guidance": "feedback",
        "guidance_step": 0.0,
        "num_candidates": 16,
        "candidate_noise": 0.1,
    }
    assert oracle_guidance(ORACLE_ROWS["rank_wm"], settings, 16, 0.1)["candidate_noise"] == 0.0
