"""The per-method coordinate search of `lerobot-fbwm-bench` (fake evaluator: no policy, no env)."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from lerobot_fbwm.bench.pipeline import TUNED_FIELDS, Benchmark
from lerobot_fbwm.bench.presets import PRESETS


class ScoringEvaluator:
    """Validation success as a known function of the guidance settings; records every call."""

    def __init__(self):
        self.calls: list[dict] = []

    def evaluate(self, setting: str, seeds: list[int], guidance: dict) -> SimpleNamespace:
        self.calls.append(dict(guidance))
        strength = guidance["guidance_step"]
        rate = 0.3 * strength - 0.01 * guidance["guidance_steps"] if strength else 0.05
        if guidance["guidance"] == "feedback":
            rate += 0.3 if guidance["feedback_gain"] == 0.8 else 0.0
            rate += 0.2 * guidance["action_aware_beta"]
        successes = [i < round(rate * len(seeds)) for i in range(len(seeds))]
        return SimpleNamespace(successes=successes)


@pytest.fixture
def bench(tmp_path) -> Benchmark:
    preset = PRESETS["full"].with_overrides(validation_episodes=100)
    return Benchmark("r1lite_pick_place", "full", preset, tmp_path, "cmd")


def test_search_finds_the_best_setting_per_method(bench):
    evaluator = ScoringEvaluator()
    ours = bench._search(evaluator, "ours", TUNED_FIELDS["ours"])
    # Strength 0 once, the (eta, tau_g) grid of 5 x 2, then the other L, then the other beta.
    assert len(ours["grid"]) == 1 + 10 + 1 + 1 == len(evaluator.calls)
    assert ours["grid"][0]["guidance_step"] == 0.0
    assert ours["chosen"] == {
        "guidance_form": "step",
        "guidance_step": 1.0,
        "guidance_steps": 3,
        "feedback_gain": 0.8,
        "action_aware_beta": 0.75,
    }
    assert all(call["guidance_form"] == "step" for call in evaluator.calls)
    assert ours["validation_success"] == pytest.approx(0.3 - 0.03 + 0.3 + 0.15)
    assert max(row["validation_success"] for row in ours["grid"]) == ours["validation_success"]
    assert ours["strength_zero_success"] == pytest.approx(0.05 + 0.2 * 0.25) and not ours["no_gain"]


class FlatEvaluator(ScoringEvaluator):
    """Every setting scores the same: guidance changes nothing."""

    def evaluate(self, setting: str, seeds: list[int], guidance: dict) -> SimpleNamespace:
        self.calls.append(dict(guidance))
        return SimpleNamespace(successes=[i < len(seeds) // 2 for i in range(len(seeds))])


def test_ties_go_to_the_weaker_setting_and_flat_results_say_no_gain(bench):
    std = bench._search(FlatEvaluator(), "std_guidance", TUNED_FIELDS["std_guidance"])
    assert std["chosen"]["guidance_step"] == 0.01 and std["chosen"]["guidance_steps"] == 3
    assert std["no_gain"] and std["validation_success"] == std["strength_zero_success"] == 0.5


def test_search_only_varies_the_fields_a_method_uses(bench):
    evaluator = ScoringEvaluator()
    std = bench._search(evaluator, "std_guidance", TUNED_FIELDS["std_guidance"])
    assert len(std["grid"]) == 11
    assert all(set(row) == {"guidance_step", "guidance_steps", "validation_success"} for row in std["grid"])
    assert all(
        call["guidance"] == "open_loop" and call["action_aware_beta"] == 0.0 for call in evaluator.calls
    )
    assert std["chosen"]["action_aware_beta"] == 0.0 and std["chosen"]["guidance_step"] == 1.0

    evaluator = ScoringEvaluator()
    feedback_wm = bench._search(evaluator, "feedback_wm", TUNED_FIELDS["feedback_wm"])
    assert len(feedback_wm["grid"]) == 12
    assert feedback_wm["chosen"]["feedback_gain"] == 0.8 and feedback_wm["chosen"]["action_aware_beta"] == 0.0
    assert {call["action_aware_beta"] for call in evaluator.calls} == {0.0}
