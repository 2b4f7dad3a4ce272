"""Section `ref`: the reference a lab would write instead of the fused program.

MuJoCo C in a Python loop (`envs.mjc_reference`): per control step `mj_multiRay` over the
camera's rays on C's state, then one jitted call (shading + CAE + cell [+ foresight]) for the
action, then `substeps` x `mj_step` and the grasp rule. One episode; episodes/s = 1 / its wall
time (episodes are serial here).
"""
from __future__ import annotations

import time
from collections.abc import Callable

import jax
import numpy as np

from benchmarks import workloads
from benchmarks.config import BenchConfig
from envs import camera as camera_lib
from envs import mjc_reference
from envs.door import DoorEnv
from fsrnn_jax import closed_loop, models

MODELS = ("srnn", "fsrnn")


def label(model: str) -> str:
    return f"reference: MuJoCo C loop + jitted policy ({model})"


def bench(cfg: BenchConfig, emit: Callable[[list[dict]], None],
          model_names: tuple[str, ...] = MODELS) -> list[dict]:
    env = DoorEnv(cfg.door)
    cam = env.config.camera_config
    m = env.mj_model
    colors, planes = camera_lib.geom_colors(m), camera_lib.plane_geoms(m)
    steps = cfg.eval_steps
    key = jax.random.PRNGKey(3)
    rows = []
    for name in model_names:
        spec, params = workloads.random_policy(env, name, encoder_dtype=cfg.encoder_dtype)

        @jax.jit
        def policy(params, carry, dist, geomid, joints, key, spec=spec):
            image = camera_lib.shade(dist, geomid, colors, planes, cam)
            carry, action, _ = closed_loop.policy_step(spec, params, carry,
                                                       {"image": image, "joints": joints}, key)
            return carry, action

        d = mjc_reference.mujoco_data(env, env.reset(jax.random.PRNGKey(0), 0).data)
        carry = models.init_carry(spec.model)

        def episode(d, carry, n, params=params, policy=policy):
            grasped = False
            for t in range(n):
                dist, gid = camera_lib.cast_mujoco(m, d, cam)
                carry, action = policy(params, carry, dist.astype(np.float32), gid,
                                       d.qpos[env.arm_qadr].astype(np.float32),
                                       jax.random.fold_in(key, t))
                grasped = mjc_reference.step_mujoco(env, d, np.asarray(action), grasped)
            return carry

        t0 = time.perf_counter()
        episode(d, carry, 2)  # compile + warm-up
        tc = time.perf_counter() - t0
        t0 = time.perf_counter()
        episode(d, carry, steps)
        t = time.perf_counter() - t0
        rows.append(dict(section=label(name), batch=1, compile_s=tc, rate=steps / t,
                         unit="control steps/s",
                         extra=f"{1 / t:,.3f} episodes/s ({steps}-step episodes, serial)",
                         episodes_per_s=1 / t, ms_per_control_step=t / steps * 1e3, model=name))
    emit(rows)
    return rows
