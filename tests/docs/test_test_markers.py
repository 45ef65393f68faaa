"""The `slow` marker follows from the code (tests/conftest.py), so the default `pytest` stays fast."""

from __future__ import annotations

import importlib
import subprocess

import pytest

from tests import conftest
from tests.fbwm_helpers import train_tiny


def _helper_that_trains(dataset, output_dir):
    return train_tiny(dataset, output_dir, 1)


def _helper_that_calls_a_helper_that_trains(dataset, output_dir):
    return _helper_that_trains(dataset, output_dir)


def _pure_helper(values):
    return sorted(values)


def _runs_lerobot_train_in_a_subprocess():
    subprocess.run(["lerobot-train", "--policy.type=fbwm"], check=False)


def _runs_an_example(name: str) -> None:
    subprocess.run(["python", name], check=False)


def _runs_the_serving_benchmark():
    _runs_an_example("benchmark_serving.py")  # it trains a tiny checkpoint first


def _runs_the_latency_benchmark():
    _runs_an_example("benchmark_latency.py")  # a random policy, no training


TRAIN_MODULE = "lerobot.scripts.lerobot_train"
# Looked up by name, so that the tests below do not name a training helper themselves (which would make
# them slow too).
HELPERS = {
    "train_tiny": train_tiny,
    "trains": _helper_that_trains,
    "calls a helper that trains": _helper_that_calls_a_helper_that_trains,
    "lerobot-train subprocess": _runs_lerobot_train_in_a_subprocess,
    "serving benchmark": _runs_the_serving_benchmark,
    "pure": _pure_helper,
    "latency benchmark": _runs_the_latency_benchmark,
}


def test_training_is_found_through_helpers_subprocesses_and_example_scripts():
    found = {name: conftest.trains(helper) for name, helper in HELPERS.items()}
    assert found == {
        "train_tiny": True,
        "trains": True,
        "calls a helper that trains": True,
        "lerobot-train subprocess": True,
        "serving benchmark": True,
        "pure": False,
        "latency benchmark": False,
    }


def test_every_collected_test_that_trains_or_uses_the_sim_checkpoints_is_slow(request):
    items = request.session.items
    assert items, "no collected items"
    for item in items:
        if "sim_checkpoints" in item.fixturenames or conftest.item_trains(item):
            assert item.get_closest_marker("slow") is not None, item.nodeid
        if item.get_closest_marker("slow") is not None:  # slow tests get the long timeout
            assert item.get_closest_marker("timeout").args == (conftest.SLOW_TIMEOUT_S,), item.nodeid
    assert request.config.getini("timeout") == "300"
    assert request.node.get_closest_marker("timeout") is None  # a fast test keeps pyproject's 300 s


def test_an_unmarked_test_that_runs_lerobot_train_fails_with_the_reason():
    # Imported by a name held in a module constant: naming it here would make this test slow as well.
    module = importlib.import_module(TRAIN_MODULE)
    # The guard refuses before LeRobot parses anything: this test is not slow.
    with pytest.raises(pytest.fail.Exception, match="runs lerobot-train but is not marked slow"):
        module.train()
