"""The door world's control step in MuJoCo C: an independent reference for `DoorEnv.step`.

MuJoCo C (float64 `mj_step`) steps the env's own `mj_model`; the grasp rule is written out again
in numpy on C's measured state, so the pair checks the MJX step (tests) and drives C-side loops
(the benchmarks' reference). One episode, unbatched, in place on a `mujoco.MjData`:

    d = mujoco_data(env, state.data)              # C copy of one MJX state
    grasped = step_mujoco(env, d, action, False)  # clipped targets, substeps x mj_step, grasp
"""
from __future__ import annotations

import mujoco
import numpy as np
from mujoco import mjx

from envs.door import DoorEnv


def mujoco_data(env: DoorEnv, data: mjx.Data) -> mujoco.MjData:
    """A MuJoCo C copy of one episode's ``data`` (unbatched): joints, controls, door-frame
    placement and active constraints (locks, grasp), kinematics computed."""
    d = mujoco.MjData(env.mj_model)
    d.qpos[:] = np.asarray(data.qpos)
    d.ctrl[:] = np.asarray(data.ctrl)
    d.mocap_pos[:] = np.asarray(data.mocap_pos)
    d.eq_active[:] = np.asarray(data.eq_active)
    mujoco.mj_forward(env.mj_model, d)
    return d


def step_physics(env: DoorEnv, d: mujoco.MjData, ctrl: np.ndarray) -> None:
    """``physics.substeps`` x ``mj_step`` under the controls ``ctrl`` [nu] (in place; no
    clipping, no grasp rule: the physics alone)."""
    d.ctrl[:] = ctrl
    for _ in range(env.config.physics.substeps):
        mujoco.mj_step(env.mj_model, d)


def step_mujoco(env: DoorEnv, d: mujoco.MjData, action: np.ndarray, grasped: bool) -> bool:
    """One control step (in place on ``d``): targets clipped to the control range,
    ``physics.substeps`` x ``mj_step``, then the grasp rule on measured state:
    grasped' = closed' and (grasped or (near and not closed before the step)) (with
    ``grasp_on_close``; otherwise closed' and (grasped or near)).
    Returns the new grasp flag, already applied to ``d.eq_active``."""
    cfg = env.config
    was_closed = d.qpos[env.arm_qadr[-1]] < cfg.finger_closed
    step_physics(env, d, np.clip(action, env.joint_low, env.joint_high))
    mujoco.mj_kinematics(env.mj_model, d)
    closed = d.qpos[env.arm_qadr[-1]] < cfg.finger_closed
    gap = np.linalg.norm(d.site_xpos[env.grip_site] - d.site_xpos[env.handle_site])
    near = gap < cfg.grasp_radius and not (cfg.grasp_on_close and was_closed)
    grasped = bool(closed and (grasped or near))
    d.eq_active[env.grasp_id] = grasped
    return grasped
