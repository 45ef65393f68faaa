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
        rate = 0.1 * guidance["guidance_scale"] - 0.01 * guidance["guidance_steps"]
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
    # (lambda, tau_g) grid of 4 x 2, then the other L, then the other beta: each point scored once.
    assert len(ours["grid"]) == 8 + 1 + 1 == len(evaluator.calls)
    assert ours["chosen"] == {
        "guidance_scale": 4.0,
        "guidance_steps": 3,
        "feedback_gain": 0.8,
        "action_aware_beta": 0.75,
    }
    assert ours["validation_success"] == pytest.approx(0.4 - 0.03 + 0.3 + 0.15)
    assert max(row["validation_success"] for row in ours["grid"]) == ours["validation_success"]


def test_search_only_varies_the_fields_a_method_uses(bench):
    evaluator = ScoringEvaluator()
    std = bench._search(evaluator, "std_guidance", TUNED_FIELDS["std_guidance"])
    assert len(std["grid"]) == 8
    assert all(set(row) == {"guidance_scale", "guidance_steps", "validation_success"} for row in std["grid"])
    assert all(
        call["guidance"] == "open_loop" and call["action_aware_beta"] == 0.0 for call in evaluator.calls
    )
    assert std["chosen"]["action_aware_beta"] == 0.0 and std["chosen"]["guidance_scale"] == 4.0

    evaluator = ScoringEvaluator()
    feedback_wm = bench._search(evaluator, "feedback_wm", TUNED_FIELDS["feedback_wm"])
    assert len(feedback_wm["grid"]) == 9
    assert feedback_wm["chosen"]["feedback_gain"] == 0.8 and feedback_wm["chosen"]["action_aware_beta"] == 0.0
    assert {call["action_aware_beta"] for call in evaluator.calls} == {0.0}
