"""The MJX door world: scene, pure reset/step, in-jit camera and scripted expert.

Importing the package imports ``mujoco.mjx`` first with the two lines its optional Warp
backend prints to stdout when the ``warp`` package is absent ("Failed to import warp: ...",
"Failed to import mujoco_warp: ...") held back: the backend is CUDA-only and never used here.
Any other output of the import passes unchanged.
"""
import contextlib as _contextlib
import io as _io
import sys as _sys

WARP_LINES = ("Failed to import warp:", "Failed to import mujoco_warp:")


def without_warp_lines(text: str) -> str:
    """``text`` without the lines that start with one of ``WARP_LINES``."""
    return "".join(line for line in text.splitlines(keepends=True)
                   if not line.startswith(WARP_LINES))


def _import_mjx_quietly() -> None:
    buf = _io.StringIO()
    with _contextlib.redirect_stdout(buf):
        import mujoco.mjx  # noqa: F401
    _sys.stdout.write(without_warp_lines(buf.getvalue()))


_import_mjx_quietly()

# isort: split
from envs.camera import CameraConfig, render  # noqa: E402
from envs.door import (  # noqa: E402
    DOOR_TYPES,
    DoorConfig,
    DoorEnv,
    State,
    batched_rollout_actions,
    door_type_index,
    rollout_actions,
)
from envs.physics import PhysicsConfig  # noqa: E402

__all__ = ["CameraConfig", "render", "DOOR_TYPES", "DoorConfig", "DoorEnv", "PhysicsConfig",
           "State", "batched_rollout_actions", "door_type_index", "rollout_actions",
           "WARP_LINES", "without_warp_lines"]
