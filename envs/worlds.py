"""The worlds a study can run in, named in one place: ``WORLDS[name]`` is a ``World``.

A ``World`` says how to build the env and its demonstrations and what its observations are:
the env class and its default config, the scripted expert's ``make_demos`` and config, the
hidden types' names, the output groups (named ranges of the observation dims, which every
variance diagnostic keeps apart), the group that moves the robot (where the foresight's
candidates are compared, and what the restricted-statistic variant reads) and whether it has a
camera. The experiments pick one by ``--world``; the library (``fsrnn_jax``, which never
imports ``envs``) gets what it needs as arguments (``fsrnn_jax.study.WorldSpec`` built from
``World.types``, ``groups`` and ``motion_group``).

- ``door``: the MJX door world (push / pull / slide), a 32-64 px camera and 5 joints (4 arm
  joints and the gripper); the models read the joints and a CAE's image features.
- ``junction``: a body on a corridor to a junction with three exits (left / straight / right),
  one open; no camera, observations (x, y, vx, vy); the premise of the foresight holds there
  by construction (``envs.junction``).
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from envs import expert as door_expert
from envs import junction_expert
from envs.door import DOOR_TYPES, DoorConfig, DoorEnv
from envs.junction import TYPES as JUNCTION_TYPES
from envs.junction import JunctionConfig, JunctionEnv

__all__ = ["World", "WORLDS", "world", "of_types"]


@dataclasses.dataclass(frozen=True)
class World:
    """One world (module docstring).

    make_demos(env, key, per_type, expert_config) -> the demos' arrays (type-major; ``images``
    only with a camera). pictures(env, demos) -> uint8 ``[N, T, S, S, 3]`` frames of the
    demos (the camera's images, or drawn from the joints without one). demo_figure(env,
    demos, path, expert_config) -> path: a figure of one demo set that the study's report
    shows (None: none).
    """

    name: str
    env_class: type
    config_class: type
    expert_config_class: type
    make_demos: Callable[..., dict[str, np.ndarray]]
    types: tuple[str, ...]
    groups: Mapping[str, tuple[int, int | None]]
    motion_group: str
    camera: bool
    demo_figure: Callable[..., str] | None = None

    def env(self, config: Any = None):
        """The env of ``config`` (None: the default config)."""
        return self.env_class(self.config_class() if config is None else config)

    def config_from_dict(self, d: Mapping[str, Any]):
        """The env config saved as ``d`` (``to_dict``)."""
        return self.config_class.from_dict(dict(d))

    def pictures(self, env, demos: Mapping[str, np.ndarray]) -> np.ndarray:
        """uint8 ``[N, T, S, S, 3]``: the demos' camera images, or without a camera their
        joints drawn top-down (``env.render_qpos``), for GIFs and contact sheets."""
        if self.camera:
            return np.asarray(demos["images"])
        return junction_expert.demo_images(env, demos["joints"])


WORLDS: dict[str, World] = {
    "door": World("door", DoorEnv, DoorConfig, door_expert.ExpertConfig, door_expert.make_demos,
                  tuple(DOOR_TYPES), {"arm": (0, 4), "gripper": (4, 5), "features": (5, None)},
                  "arm", True),
    "junction": World("junction", JunctionEnv, JunctionConfig, junction_expert.ExpertConfig,
                      junction_expert.make_demos, tuple(JUNCTION_TYPES),
                      {"position": (0, 2), "velocity": (2, 4)}, "position", False,
                      junction_expert.plot_demos),
}


def world(name: str) -> World:
    """``WORLDS[name]``; ValueError naming the worlds otherwise."""
    if name not in WORLDS:
        raise ValueError(f"unknown world {name!r}; the worlds are {sorted(WORLDS)}")
    return WORLDS[name]


def of_types(types) -> World | None:
    """The world whose hidden types are ``types`` (a dataset's ``door_types``: the dataset
    format does not depend on ``envs``), or None (data of no world here, e.g. a robot's)."""
    for w in WORLDS.values():
        if tuple(types) == w.types:
            return w
    return None
