"""Test-wide setup: offline Hub, private LeRobot home, CPU rendering, tiny datasets, and the `slow`
marker on every test that trains (the developer's `pytest` deselects them, `-m ""` runs them)."""

from __future__ import annotations

import functools
import inspect
import os
import tempfile
import types
from collections.abc import Callable
from pathlib import Path

# Must happen before huggingface_hub / lerobot are imported (both read these at import time).
_HOME = tempfile.mkdtemp(prefix="fbwm_tests_home_")
os.environ["HF_HUB_OFFLINE"] = "1"
os.environ.setdefault("HF_LEROBOT_HOME", os.path.join(_HOME, "lerobot"))
os.environ.setdefault("HF_HOME", os.path.join(_HOME, "hf"))
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")
os.environ.setdefault("WANDB_MODE", "disabled")
if os.environ.get("PYTEST_XDIST_WORKER"):
    # One worker per core (pyproject's addopts): a worker, and every subprocess it starts, computes on one
    # thread, so the workers do not oversubscribe the cores they share.
    for _variable in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_variable, "1")

import pytest  # noqa: E402

from tests.fbwm_helpers import make_synthetic_dataset  # noqa: E402

# ---------------------------------------------------------------------------------------------------
# Tests that train are `slow`, found from the code rather than by hand, so a new test cannot forget it.
# A test is slow when its function, a fixture it uses (transitively) or a helper either of them calls
# (a function of the tests package, followed recursively) names a training entry point, or holds a
# string that launches one in a subprocess.
SLOW_FIXTURES = frozenset({"sim_checkpoints"})
TRAINING_NAMES = frozenset(
    {
        "train_tiny",  # tests/fbwm_helpers.py
        "run_lerobot_train",  # tests/fbwm_helpers.py and lerobot_fbwm/bench/training.py
        "lerobot_train",  # `from lerobot.scripts import lerobot_train`
        "build_checkpoint",  # the soak's tiny checkpoint (records demos, then lerobot-train)
        "train_world_model",  # the online world-model rounds
        "run_online_rounds",
        "online_round",
    }
)
# A subprocess's command: the console script (possibly a path to it) or `python -m` its module.
TRAINING_COMMANDS = ("lerobot-train", "lerobot.scripts.lerobot_train")


def launches_training(text: str) -> bool:
    return text in TRAINING_COMMANDS or text.endswith("/lerobot-train")


# Scripts a test may run by file name (``"benchmark_serving.py"``): one that trains makes the test slow.
SCRIPT_DIRS = [Path(__file__).resolve().parents[1] / folder for folder in ("examples", "tools")]


@functools.cache
def script_trains(name: str) -> bool:
    for folder in SCRIPT_DIRS:
        script = folder / Path(name).name
        if script.is_file():
            text = script.read_text()
            return any(marker in text for marker in (*TRAINING_NAMES, *TRAINING_COMMANDS))
    return False


def _code_objects(code: types.CodeType):
    yield code
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            yield from _code_objects(const)


def trains(function: Callable, seen: set[int] | None = None) -> bool:
    """Whether ``function`` (or a tests-package function it names) names a training entry point."""
    seen = set() if seen is None else seen
    function = inspect.unwrap(function)
    code = getattr(function, "__code__", None)
    if code is None or id(code) in seen:
        return False
    seen.add(id(code))
    module_globals = getattr(function, "__globals__", {})
    for block in _code_objects(code):
        if TRAINING_NAMES.intersection(block.co_names):
            return True
        strings = [c for c in block.co_consts if isinstance(c, str)]
        if any(launches_training(text) for text in strings):
            return True
        if any(script_trains(text) for text in strings if text.endswith(".py") and "\n" not in text):
            return True
        for name in block.co_names:
            helper = module_globals.get(name)
            module = getattr(helper, "__module__", "") or ""
            if inspect.isfunction(helper) and module.split(".")[0] == "tests" and trains(helper, seen):
                return True
    return False


def item_trains(item: pytest.Item) -> bool:
    if SLOW_FIXTURES.intersection(getattr(item, "fixturenames", ())):
        return True
    test_function = getattr(item, "function", None)
    if test_function is not None and trains(test_function):
        return True
    definitions = getattr(getattr(item, "_fixtureinfo", None), "name2fixturedefs", {})
    return any(trains(defs[-1].func) for defs in definitions.values() if defs)


# pytest-timeout's limit for a slow test (the fast ones get pyproject's `timeout`): a bench run in a module
# fixture took up to 15 min on 2 cores shared with other jobs; a hang still ends inside .ci/run's budget.
SLOW_TIMEOUT_S = 1800


# Files whose tests take minutes (a bench run or a trained checkpoint in a module fixture, soak runs, DDP
# launches), longest first: pytest-xdist hands out whole files in collection order (``--dist loadfile``),
# so starting these first lets the other workers take the short files meanwhile instead of waiting at the
# end for the one worker that drew the longest file. Only the order depends on this list.
LONG_FILES = (
    "test_bench_pipeline.py",
    "test_bench_regime.py",
    "test_soak.py",
    "test_bench_seeds.py",
    "test_record_rollout_e2e.py",
    "test_examples.py",
    "test_train_cli.py",
    "test_distributed_train.py",
    "test_online_wm.py",
    "test_world_model_ensemble.py",
    "test_eval_e2e.py",
    "test_own_dataset.py",
)


def _file_rank(item: pytest.Item) -> int:
    name = item.path.name
    return LONG_FILES.index(name) if name in LONG_FILES else len(LONG_FILES)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    items.sort(key=_file_rank)  # stable: the tests of a file keep their order
    for item in items:
        if item.get_closest_marker("slow") is None and item_trains(item):
            item.add_marker(pytest.mark.slow)
        if item.get_closest_marker("slow") is not None and item.get_closest_marker("timeout") is None:
            item.add_marker(pytest.mark.timeout(SLOW_TIMEOUT_S))


# A runtime guard for what the code scan cannot see (a training call reached through a library): an
# in-process lerobot-train run inside a test that is not `slow` fails and says so.
_CURRENT_ITEM: list[pytest.Item] = []


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item: pytest.Item) -> None:
    _CURRENT_ITEM[:] = [item]


def _guard_training() -> None:
    from lerobot.scripts import lerobot_train

    original = lerobot_train.train
    if getattr(original, "_fbwm_guarded", False):
        return

    def guarded_train(*args, **kwargs):
        item = _CURRENT_ITEM[0] if _CURRENT_ITEM else None
        if item is not None and item.get_closest_marker("slow") is None:
            pytest.fail(
                f"{item.nodeid} runs lerobot-train but is not marked slow: add the entry point it trains "
                "through to TRAINING_NAMES in tests/conftest.py (or mark the test slow).",
                pytrace=False,
            )
        return original(*args, **kwargs)

    guarded_train._fbwm_guarded = True
    lerobot_train.train = guarded_train


_guard_training()


@pytest.fixture(scope="session")
def state_dataset(tmp_path_factory) -> tuple[str, str]:
    """A tiny state-only reaching dataset (observation.state + environment_state)."""
    root = tmp_path_factory.mktemp("datasets") / "state"
    make_synthetic_dataset("local/fbwm_state", root, num_episodes=4, episode_length=30, image_size=None)
    return "local/fbwm_state", str(root)


@pytest.fixture(scope="session")
def camera_dataset(tmp_path_factory) -> tuple[str, str]:
    """The same task with one 32x32 camera (stored as images, no video codec needed)."""
    root = tmp_path_factory.mktemp("datasets") / "camera"
    make_synthetic_dataset("local/fbwm_camera", root, num_episodes=3, episode_length=20, image_size=32)
    return "local/fbwm_camera", str(root)


# Every simulated env type and task the package ships (lerobot-eval's --env.type / --env.task).
SIM_TASKS = [
    ("r1lite_sim", "pick_place"),
    ("r1lite_sim", "two_stage"),
    ("fetch_ood", "FetchPickAndPlace-v4"),
    ("fetch_ood", "FetchPush-v4"),
    ("metaworld_ood", "pick-place-v3"),  # one of the 50 (tests/sim/test_envs_metaworld.py covers any)
]


@pytest.fixture(scope="session")
def sim_checkpoints(tmp_path_factory) -> dict[tuple[str, str], dict[str, str]]:
    """Per simulated task: two expert demos (``repo_id``, ``root``) and a tiny fbwm ``checkpoint``
    trained two steps on them."""
    from lerobot.envs.configs import EnvConfig

    from lerobot_fbwm.sim.collection import collect
    from tests.fbwm_helpers import train_tiny

    checkpoints = {}
    for env_type, task in SIM_TASKS:
        base = tmp_path_factory.mktemp(f"{env_type}_{task}")
        env_cfg = EnvConfig.get_choice_class(env_type)(task=task)
        repo_id = f"local/{env_type}_{task}".replace("-", "_")
        collect(env_cfg, 2, repo_id, base / "demos", progress=False)
        checkpoint = train_tiny((repo_id, str(base / "demos")), base / "train", 2)
        checkpoints[(env_type, task)] = {
            "checkpoint": str(checkpoint),
            "repo_id": repo_id,
            "root": str(base / "demos"),
        }
    return checkpoints
