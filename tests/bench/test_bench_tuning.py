"""The per-method coordinate search of `lerobot-fbwm-bench`: the pure search with a fake scorer, and the
bench's use of it with a fake evaluator (no policy, no env)."""

from __future__ import annotations

import ast
from pathlib import Path
from types import SimpleNamespace

import pytest

from lerobot_fbwm.bench import tuning
from lerobot_fbwm.bench.methods import METHODS
from lerobot_fbwm.bench.pipeline import Benchmark
from lerobot_fbwm.bench.presets import PRESETS
from lerobot_fbwm.bench.tuning import coordinate_search, search_size

STRENGTH = "guidance_step"
ALL_FIELDS = (STRENGTH, "guided_denoising_steps", "feedback_gain", "action_aware_beta")
VALUES = {
    STRENGTH: [0.3, 0.0, 0.1],  # unsorted on purpose: the search runs from weak to strong
    "guided_denoising_steps": [10, 3],
    "feedback_gain": [0.5, 0.8],
    "action_aware_beta": [0.5, 0.25],
}


class FakeScorer:
    """Score as a known function of the candidate; records every candidate it is asked about."""

    def __init__(self, fn):
        self.fn = fn
        self.calls: list[dict] = []

    def __call__(self, candidate: dict) -> float:
        self.calls.append(dict(candidate))
        return self.fn(candidate)


def point(strength, steps, gain=0.5, beta=0.5) -> dict:
    return {
        STRENGTH: strength,
        "guided_denoising_steps": steps,
        "feedback_gain": gain,
        "action_aware_beta": beta,
    }


# ---- the pure search -------------------------------------------------------------------------------


def test_search_visits_zero_then_the_grid_then_each_field_in_turn():
    # Stronger is better, more guided steps are better, L = 0.8 helps, beta = 0.25 helps.
    scorer = FakeScorer(
        lambda c: (
            c[STRENGTH]
            + 0.01 * c["guided_denoising_steps"]
            + 0.5 * (c["feedback_gain"] == 0.8)
            + 0.2 * (c["action_aware_beta"] == 0.25)
        )
    )
    found = coordinate_search(VALUES, ALL_FIELDS, scorer, STRENGTH)
    assert scorer.calls == [
        point(0.0, 3),
        point(0.1, 3),
        point(0.1, 10),
        point(0.3, 3),
        point(0.3, 10),
        point(0.3, 10, gain=0.8),
        point(0.3, 10, gain=0.8, beta=0.25),
    ]
    assert found["best"] == point(0.3, 10, gain=0.8, beta=0.25)
    assert found["validation_success"] == pytest.approx(0.3 + 0.1 + 0.5 + 0.2)
    # Grid rows: the tuned fields and the score, in visiting order.
    assert [row["validation_success"] for row in found["grid"]] == [scorer.fn(c) for c in scorer.calls]
    assert all(set(row) == {*ALL_FIELDS, "validation_success"} for row in found["grid"])
    assert found["strength_zero_success"] == pytest.approx(0.03) and not found["no_gain"]
    assert len(scorer.calls) == search_size(VALUES, ALL_FIELDS, STRENGTH)


def test_ties_go_to_the_weaker_setting_and_a_flat_score_says_no_gain():
    scorer = FakeScorer(lambda c: 0.5)
    found = coordinate_search(VALUES, ALL_FIELDS, scorer, STRENGTH)
    # Weakest guided strength, fewest guided steps, and the first option of the other fields.
    assert found["best"] == point(0.1, 3)
    assert found["no_gain"] and found["validation_success"] == found["strength_zero_success"] == 0.5


def test_a_later_tie_does_not_replace_the_best_point():
    # L = 0.8 scores exactly as well as L = 0.5: the first option stays.
    scorer = FakeScorer(lambda c: c[STRENGTH] + (0.1 if c["action_aware_beta"] == 0.25 else 0.0))
    found = coordinate_search(VALUES, ALL_FIELDS, scorer, STRENGTH)
    assert found["best"]["feedback_gain"] == 0.5 and found["best"]["action_aware_beta"] == 0.25
    assert found["best"][STRENGTH] == 0.3 and found["best"]["guided_denoising_steps"] == 3


def test_no_gain_when_guidance_scores_below_strength_zero():
    scorer = FakeScorer(lambda c: 0.6 if c[STRENGTH] == 0 else 0.6 - c[STRENGTH])
    found = coordinate_search(VALUES, ALL_FIELDS, scorer, STRENGTH)
    # The chosen point is still the best *guided* one.
    assert found["best"][STRENGTH] == 0.1 and found["validation_success"] == pytest.approx(0.5)
    assert found["strength_zero_success"] == 0.6 and found["no_gain"]


def test_strength_zero_is_scored_once_and_only_when_in_the_grid():
    scorer = FakeScorer(lambda c: 0.2)
    values = {**VALUES, STRENGTH: [0.0, 0.0, 0.1], "guided_denoising_steps": [3, 3, 10]}
    coordinate_search(values, ALL_FIELDS, scorer, STRENGTH)
    assert sum(c[STRENGTH] == 0 for c in scorer.calls) == 1
    assert len({tuple(sorted(c.items())) for c in scorer.calls}) == len(scorer.calls)  # no repeats
    assert len(scorer.calls) == search_size(values, ALL_FIELDS, STRENGTH) == 1 + 2 + 1 + 1

    scorer = FakeScorer(lambda c: 0.2)
    found = coordinate_search({**VALUES, STRENGTH: [0.1, 0.3]}, ALL_FIELDS, scorer, STRENGTH)
    assert all(c[STRENGTH] > 0 for c in scorer.calls)
    assert found["strength_zero_success"] is None and found["no_gain"] is False


def test_untuned_fields_stay_at_their_first_option():
    scorer = FakeScorer(lambda c: c[STRENGTH])
    fields = (STRENGTH, "guided_denoising_steps")
    found = coordinate_search(VALUES, fields, scorer, STRENGTH)
    assert {(c["feedback_gain"], c["action_aware_beta"]) for c in scorer.calls} == {(0.5, 0.5)}
    assert all(set(row) == {*fields, "validation_success"} for row in found["grid"])
    assert len(scorer.calls) == search_size(VALUES, fields, STRENGTH) == 1 + 2 * 2


def test_search_refuses_a_grid_without_guidance_or_a_wrong_field_order():
    never = FakeScorer(lambda c: 0.0)
    with pytest.raises(ValueError, match="strength > 0"):
        coordinate_search({**VALUES, STRENGTH: [0.0]}, ALL_FIELDS, never, STRENGTH)
    with pytest.raises(ValueError, match="must start with"):
        coordinate_search(VALUES, ("guided_denoising_steps", STRENGTH), never, STRENGTH)
    with pytest.raises(ValueError, match="No options"):
        coordinate_search({**VALUES, "action_aware_beta": []}, ALL_FIELDS, never, STRENGTH)
    assert never.calls == []


def test_tuning_module_is_pure():
    """Only the standard library: the search can be reasoned about and tested without envs or policies."""
    tree = ast.parse(Path(tuning.__file__).read_text())
    imported = {
        (node.module if isinstance(node, ast.ImportFrom) else alias.name).split(".")[0]
        for node in ast.walk(tree)
        if isinstance(node, ast.Import | ast.ImportFrom)
        for alias in node.names
    }
    assert imported <= {"__future__", "math", "collections", "typing"}


# ---- the bench's tuning (fake evaluator) -----------------------------------------------------------


class ScoringEvaluator:
    """Validation success as a known function of the guidance settings; records every call."""

    def __init__(self):
        self.calls: list[dict] = []

    def evaluate(self, setting: str, seeds: list[int], guidance: dict) -> SimpleNamespace:
        self.calls.append(dict(guidance))
        strength = guidance["guidance_step"]
        rate = 0.3 * strength - 0.01 * guidance["guided_denoising_steps"] if strength else 0.05
        if guidance["guidance"] == "feedback":
            rate += 0.3 if guidance["feedback_gain"] == 0.8 else 0.0
            rate += 0.2 * guidance["action_aware_beta"]
        successes = [i < round(rate * len(seeds)) for i in range(len(seeds))]
        return SimpleNamespace(successes=successes)


class FlatEvaluator(ScoringEvaluator):
    """Every setting scores the same: guidance changes nothing."""

    def evaluate(self, setting: str, seeds: list[int], guidance: dict) -> SimpleNamespace:
        self.calls.append(dict(guidance))
        return SimpleNamespace(successes=[i < len(seeds) // 2 for i in range(len(seeds))])


class CountingBar:
    def __init__(self):
        self.count = 0

    def update(self, n: int = 1) -> None:
        self.count += n

    def set_postfix(self, **_: object) -> None:
        pass


@pytest.fixture
def bench(tmp_path) -> Benchmark:
    preset = PRESETS["full"].with_overrides(validation_episodes=100)
    return Benchmark("r1lite_pick_place", "full", preset, tmp_path, "cmd", progress=False)


def test_bench_tuning_finds_the_best_setting_per_method(bench):
    evaluator, bar = ScoringEvaluator(), CountingBar()
    ours = bench.tune_method(evaluator, METHODS["ours"], bar)
    # Strength 0 once, the (eta, tau_g) grid of 5 x 2, then the other L, then the other beta.
    assert len(ours["grid"]) == 1 + 10 + 1 + 1 == len(evaluator.calls) == bar.count
    assert bar.count == search_size(bench.search_values(), bench.tuned_fields(METHODS["ours"]), STRENGTH)
    assert ours["grid"][0]["guidance_step"] == 0.0
    assert ours["chosen"] == {
        "guidance_form": "step",
        "guidance_step": 1.0,
        "guided_denoising_steps": 3,
        "feedback_gain": 0.8,
        "action_aware_beta": 0.75,
    }
    assert all(call["guidance_form"] == "step" for call in evaluator.calls)
    assert ours["validation_success"] == pytest.approx(0.3 - 0.03 + 0.3 + 0.15)
    assert max(row["validation_success"] for row in ours["grid"]) == ours["validation_success"]
    assert ours["strength_zero_success"] == pytest.approx(0.05 + 0.2 * 0.25) and not ours["no_gain"]
    assert ours["validation_episodes"] == 100


def test_bench_tuning_ties_go_to_the_weaker_setting_and_flat_results_say_no_gain(bench):
    std = bench.tune_method(FlatEvaluator(), METHODS["std_guidance"])
    assert std["chosen"]["guidance_step"] == 0.01 and std["chosen"]["guided_denoising_steps"] == 3
    assert std["no_gain"] and std["validation_success"] == std["strength_zero_success"] == 0.5


def test_bench_tuning_only_varies_the_fields_a_method_uses(bench):
    evaluator = ScoringEvaluator()
    std = bench.tune_method(evaluator, METHODS["std_guidance"])
    assert len(std["grid"]) == 11
    assert all(
        set(row) == {"guidance_step", "guided_denoising_steps", "validation_success"} for row in std["grid"]
    )
    # The method's own switches win over the candidate's values.
    assert all(
        call["guidance"] == "open_loop" and call["action_aware_beta"] == 0.0 for call in evaluator.calls
    )
    assert std["chosen"]["action_aware_beta"] == 0.0 and std["chosen"]["guidance_step"] == 1.0

    evaluator = ScoringEvaluator()
    feedback_wm = bench.tune_method(evaluator, METHODS["feedback_wm"])
    assert len(feedback_wm["grid"]) == 12
    assert feedback_wm["chosen"]["feedback_gain"] == 0.8 and feedback_wm["chosen"]["action_aware_beta"] == 0.0
    assert {call["action_aware_beta"] for call in evaluator.calls} == {0.0}


def test_score_form_tunes_lambda(tmp_path):
    preset = PRESETS["quick"].with_overrides(guidance_form="score", guidance_strengths=[0.0, 4.0, 50.0])
    bench = Benchmark("r1lite_pick_place", "quick", preset, tmp_path, "cmd", progress=False)
    seen = []

    class Evaluator:
        def evaluate(self, setting, seeds, guidance):
            seen.append(dict(guidance))
            return SimpleNamespace(successes=[guidance["guidance_scale"] == 4.0] * len(seeds))

    std = bench.tune_method(Evaluator(), METHODS["std_guidance"])
    assert [c["guidance_scale"] for c in seen] == [0.0, 4.0, 50.0]
    assert all(c["guidance_form"] == "score" and "guidance_step" not in c for c in seen)
    assert std["chosen"]["guidance_scale"] == 4.0 and std["chosen"]["guidance_form"] == "score"
