"""The optional extras of the distribution, and the error that names the one to install.

The core install is the policy (lerobot, torch, safetensors, huggingface-hub): what a user needs to train,
load and run ``--policy.type=fbwm``. The simulated envs, the robot link and the benchmark each need more,
imported only when asked for, so plugin registration never needs an extra.
"""

from __future__ import annotations

import importlib.util

DISTRIBUTION = "lerobot_policy_fbwm"
# extra -> the modules it brings (pyproject.toml [project.optional-dependencies]).
EXTRAS: dict[str, tuple[str, ...]] = {
    "sim": ("mujoco", "gymnasium_robotics"),
    "robot": ("zmq",),
    "bench": ("mujoco", "gymnasium_robotics", "matplotlib"),
}


def _importable(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # ValueError: a module blocked as sys.modules[name] = None
        return False


def missing_extra_error(extra: str, what: str, missing: list[str] | None = None) -> ImportError:
    """An ImportError that says ``what`` needs ``extra`` and how to install it."""
    missing = missing if missing is not None else [m for m in EXTRAS[extra] if not _importable(m)]
    return ImportError(
        f"{what} needs the [{extra}] extra ({', '.join(missing) or 'its modules'} cannot be imported): "
        f"pip install '{DISTRIBUTION}[{extra}]'"
    )


def require_extra(extra: str, what: str) -> None:
    """Raise ``missing_extra_error`` unless every module of ``extra`` can be imported (nothing is imported)."""
    missing = [m for m in EXTRAS[extra] if not _importable(m)]
    if missing:
        raise missing_extra_error(extra, what, missing)
