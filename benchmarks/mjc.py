"""Section `mjc`: MuJoCo C `mj_step`, one thread, the same scene and controls as `physics`.

Serial: batch B costs B times batch 1, so there is one row (batch 1).
"""
from __future__ import annotations

import time
from collections.abc import Callable

import jax
import numpy as np

from benchmarks import workloads
from benchmarks.config import BenchConfig, door_config
from envs import mjc_reference
from envs.door import DoorEnv

LABEL = "physics (MuJoCo C mj_step, 1 thread)"


def bench(cfg: BenchConfig, emit: Callable[[list[dict]], None]) -> list[dict]:
    env = DoorEnv(door_config(cfg, render=False))
    start = jax.tree_util.tree_map(lambda x: x[0], workloads.reset_batch(env, 1))
    d = mjc_reference.mujoco_data(env, start.data)
    acts = np.asarray(workloads.hold_actions(env, cfg.steps))
    t0 = time.perf_counter()
    for a in acts:
        mjc_reference.step_physics(env, d, a)
    t = time.perf_counter() - t0
    n = cfg.steps * env.config.physics.substeps
    rows = [dict(section=LABEL, batch=1, compile_s=0.0, rate=n / t, unit="physics steps/s",
                 extra=f"{cfg.steps / t:,.0f} control steps/s")]
    emit(rows)
    return rows
