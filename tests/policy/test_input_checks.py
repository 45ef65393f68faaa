"""Bad observations are refused before normalisation, through LeRobot's processor factory."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lerobot_fbwm.policy.processor_fbwm import make_fbwm_pre_post_processors
from tests.fbwm_helpers import GOAL_DIM, STATE_DIM, tiny_config

STATS = {
    "observation.state": {"min": np.full(STATE_DIM, -1.0), "max": np.full(STATE_DIM, 1.0)},
    "observation.environment_state": {"min": np.full(GOAL_DIM, -1.0), "max": np.full(GOAL_DIM, 1.0)},
    "action": {"min": np.full(STATE_DIM, -1.0), "max": np.full(STATE_DIM, 1.0)},
}


@pytest.fixture(scope="module")
def preprocessor(tmp_path_factory):
    """The preprocessor as lerobot-eval / lerobot-rollout build it: from a saved checkpoint folder."""
    from lerobot.policies import make_pre_post_processors

    config = tiny_config()
    folder = tmp_path_factory.mktemp("processor")
    pre, post = make_fbwm_pre_post_processors(config, STATS)
    pre.save_pretrained(folder)
    post.save_pretrained(folder)
    loaded, _ = make_pre_post_processors(policy_cfg=config, pretrained_path=str(folder))
    return loaded


def _batch(**overrides) -> dict[str, torch.Tensor]:
    batch = {
        "observation.state": torch.zeros(2, STATE_DIM),
        "observation.environment_state": torch.zeros(2, GOAL_DIM),
    }
    batch.update(overrides)
    return {k: v for k, v in batch.items() if v is not None}


def test_good_observation_passes(preprocessor):
    out = preprocessor(_batch())
    assert out["observation.state"].shape == (2, STATE_DIM)


def test_wrong_state_size_names_feature_and_both_shapes(preprocessor):
    with pytest.raises(ValueError) as err:
        preprocessor(_batch(**{"observation.state": torch.zeros(2, STATE_DIM + 1)}))
    message = str(err.value)
    assert (
        "`observation.state`" in message
        and f"(2, {STATE_DIM + 1})" in message
        and f"({STATE_DIM},)" in message
    )


def test_missing_key_is_named(preprocessor):
    with pytest.raises(KeyError, match="observation.environment_state"):
        preprocessor(_batch(**{"observation.environment_state": None}))


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_values_are_refused(preprocessor, bad):
    state = torch.zeros(2, STATE_DIM)
    state[1, 2] = bad
    with pytest.raises(ValueError, match="NaN or inf"):
        preprocessor(_batch(**{"observation.state": state}))


def test_integer_state_is_refused(preprocessor):
    with pytest.raises(TypeError, match="dtype torch.int64"):
        preprocessor(_batch(**{"observation.state": torch.zeros(2, STATE_DIM, dtype=torch.long)}))
