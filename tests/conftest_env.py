"""Shared door-world objects for the env/demo/dataset tests.

Built once per process (functools.cache) so every test module shares one DoorEnv, one expert
dataset and one compiled replay; the persistent compilation cache set up in conftest.py makes
reruns cheap. Small images (16x16) keep compile and run time down where pixels don't matter.
"""
from __future__ import annotations

import functools

import jax
import mujoco
import numpy as np

from envs import expert as expert_lib
from envs import mjc_reference
from envs.door import DoorConfig, DoorEnv, batched_rollout_actions

IMAGE_SIZE = 16
PER_TYPE = 2
SEED = 0


@functools.cache
def small_env() -> DoorEnv:
    return DoorEnv(DoorConfig(image_size=IMAGE_SIZE))


@functools.cache
def expert_demos() -> dict[str, np.ndarray]:
    """PER_TYPE expert demos per door type (same call as `make_demos --per-type 2`)."""
    return expert_lib.make_demos(small_env(), jax.random.PRNGKey(SEED), PER_TYPE)


@functools.cache
def sharp_demos() -> dict[str, np.ndarray]:
    """The same demos (same keys) with the expert's "sharp" opening profile."""
    cfg = expert_lib.ExpertConfig(opening_profile="sharp")
    return expert_lib.make_demos(small_env(), jax.random.PRNGKey(SEED), PER_TYPE, cfg)


@functools.cache
def batched_replay():
    """jit(batched_rollout_actions) over (reset_keys [B,2], door_type [B], actions [B,T,J])."""
    env = small_env()
    return jax.jit(batched_rollout_actions(env))


def c_rollout(env: DoorEnv, reset_key: np.ndarray, door_type: int, actions: np.ndarray,
              mocap_pos: np.ndarray, qpos0: np.ndarray) -> dict[str, np.ndarray]:
    """Reference: MuJoCo C (float64 mj_step; mjc_reference.step_mujoco, the grasp rule in
    numpy) stepped in a plain Python loop. Returns qpos [T, nq] observed before each action,
    grasped [T]."""
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = qpos0
    d.ctrl[:] = qpos0[env.arm_qadr]
    d.mocap_pos[:] = mocap_pos
    d.eq_active[:] = False
    for k, lock in enumerate(env.lock_ids):
        d.eq_active[lock] = k != door_type
    mujoco.mj_forward(m, d)
    grasped = False
    qpos, flags = [], []
    for a in actions:
        qpos.append(d.qpos.copy())
        flags.append(grasped)
        grasped = mjc_reference.step_mujoco(env, d, a, grasped)
    return {"qpos": np.array(qpos), "grasped": np.array(flags)}


@functools.cache
def cross_replay() -> dict[str, np.ndarray]:
    """Every expert demo's actions replayed (open loop, from its reset key) on every door type.

    Rows are (demo n, replay type k) for n in demos, k in 0..2 (row = 3 n + k). Adds 'source'
    (the demo's own type) and 'replay_type' [B], 'actions' [B,T,J] to batched_rollout_actions'
    output.
    """
    demos = expert_demos()
    n = demos["door_type"].shape[0]
    keys = np.repeat(demos["reset_keys"], 3, axis=0)
    types = np.tile(np.arange(3, dtype=np.int32), n)
    actions = np.repeat(demos["actions"], 3, axis=0)
    out = {k: np.asarray(v) for k, v in jax.device_get(
        batched_replay()(keys, types, actions)).items()}
    out.update(source=np.repeat(demos["door_type"], 3), replay_type=types, actions=actions)
    return out
