"""Offscreen-rendering helpers shared by the simulated envs (no mujoco import at module load).

MuJoCo picks its OpenGL backend from ``MUJOCO_GL`` once, when ``mujoco`` is first imported, so the
backend has to be chosen before that import. Our envs only render offscreen (``rgb_array``), for which
EGL is the right headless default (measured: Mesa llvmpipe on a CPU-only Debian 12 machine).
"""

from __future__ import annotations

import os
import platform
import sys
from types import ModuleType

# Below 32 px per side the diffusion policy's ResNet-18 (overall stride 32) has less than one
# feature-map cell per image, so its spatial-softmax keypoints carry no information.
MIN_IMAGE_SIZE = 32

_BACKEND_HELP = (
    "Offscreen rendering needs an OpenGL backend. On a headless Linux machine use "
    "MUJOCO_GL=egl (Debian/Ubuntu packages: libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0) or "
    "MUJOCO_GL=osmesa (package: libosmesa6), e.g. `apt-get install -y libegl1 libegl-mesa0 "
    "libgl1-mesa-dri libopengl0` and `export MUJOCO_GL=egl`. Also set LP_NUM_THREADS=1 so the software "
    "rasteriser does not compete with training for CPU cores."
)


class RenderingBackendError(RuntimeError):
    """MuJoCo could not create an OpenGL context for offscreen rendering."""


def rendering_backend_error(cause: BaseException) -> RenderingBackendError:
    """Wrap a low-level GL failure in an error that says what to install and which MUJOCO_GL to set."""
    current = os.environ.get("MUJOCO_GL")
    return RenderingBackendError(
        f"MuJoCo offscreen rendering failed with MUJOCO_GL={current!r} "
        f"({type(cause).__name__}: {cause}). {_BACKEND_HELP}"
    )


def default_gl_backend() -> None:
    """Set ``MUJOCO_GL=egl`` when it is unset on Linux and mujoco has not been imported yet.

    Without it mujoco falls back to GLFW, which needs a display and fails on servers and in CI. With
    EGL on Mesa's llvmpipe also default ``LP_NUM_THREADS=1``: one render thread per env process costs
    only ~10 % fps and leaves the other cores to training.
    """
    if "MUJOCO_GL" in os.environ or platform.system() != "Linux" or "mujoco" in sys.modules:
        return
    os.environ["MUJOCO_GL"] = "egl"
    os.environ.setdefault("LP_NUM_THREADS", "1")


def import_mujoco() -> ModuleType:
    """Import mujoco after choosing a GL backend, turning a broken backend into a clear error.

    With ``MUJOCO_GL=osmesa`` but no libOSMesa, for example, ``import mujoco`` itself raises an
    ``AttributeError`` from deep inside PyOpenGL.
    """
    default_gl_backend()
    try:
        import mujoco
    except ModuleNotFoundError as err:
        if err.name != "mujoco":
            raise
        from lerobot_fbwm.extras import missing_extra_error

        raise missing_extra_error("sim", "The simulated envs") from err
    except Exception as exc:  # PyOpenGL raises AttributeError/ImportError/OSError for a missing library
        raise rendering_backend_error(exc) from exc
    return mujoco


def validate_image_size(height: int, width: int) -> None:
    """Reject camera sizes the diffusion image encoder cannot use."""
    if min(height, width) < MIN_IMAGE_SIZE:
        raise ValueError(
            f"image size {height}x{width} is too small: the diffusion policy's ResNet encoder (stride 32) "
            f"needs at least {MIN_IMAGE_SIZE}x{MIN_IMAGE_SIZE} px."
        )
