"""Scripted expert for the door world, as one JAX program (a scan over time of the step vmapped
over demos).

The expert is open-loop in time and privileged: it knows the door type and the door frame's
placement and plans joint targets by analytic inverse kinematics along a Cartesian path of the
gripper. Phases (durations drawn from the plan key):

  approach  joint-space move from the start pose to a pre-grasp pose in front of the handle
  reach     straight line from the pre-grasp point to the handle
  close     gripper closes on the handle (the env's grasp rule then engages the connect)
  open      the handle follows the mechanism's path: an arc away (push), an arc towards (pull)
            or a line sideways (slide), to `target_opening` of the joint's travel, along
            `opening_profile`: "min_jerk" (every phase's profile, s = 10a^3 - 15a^4 + 6a^5 of
            the phase's elapsed fraction a; the door starts slowly) or "sharp" (s = a, constant
            speed from the first open step: the door types' motions part right after the grasp)
  hold      keep the final pose

The approach, reach and close depend only on the key, never on the door type, so the three
types' demonstrations are identical in distribution (and, for the same key, exactly identical)
until the handle is held.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs.door import DOOR_TYPES, DoorEnv

FINGER_OPEN = 0.04
OPENING_PROFILES: tuple[str, ...] = ("min_jerk", "sharp")


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    """Phase timing (control steps, ranges are [low, high) uniform ints) and path parameters."""

    approach_steps: tuple[int, int] = (10, 15)
    reach_steps: tuple[int, int] = (5, 8)
    close_steps: int = 4
    open_steps: tuple[int, int] = (20, 27)
    pregrasp_distance: float = 0.08  # metres in front of the handle, along the approach ray
    target_opening: float = 0.7  # fraction of the free joint's travel reached at the end
    opening_profile: str = "min_jerk"  # "min_jerk" | "sharp" (module docstring)

    def __post_init__(self):
        if self.opening_profile not in OPENING_PROFILES:
            raise ValueError(f"opening_profile must be one of {OPENING_PROFILES}, got "
                             f"{self.opening_profile!r}")


@dataclasses.dataclass(frozen=True)
class ArmGeometry:
    """Planar kinematic constants of the arm, read from the MJCF (metres)."""

    shoulder_height: float
    upper: float  # shoulder -> elbow
    fore: float  # elbow -> wrist
    hand: float  # wrist -> grip site


@dataclasses.dataclass(frozen=True)
class DoorGeometry:
    """Door kinematics relative to the door frame (mocap) body, read from the MJCF.

    hinge: [3] door body origin (the hinge edge) in the frame; handle: [3] handle site in the
    door body; axes: [3, 3] joint axes aligned with DOOR_TYPES; is_slide: [3] bool;
    travel: [3] joint upper limits.
    """

    hinge: np.ndarray
    handle: np.ndarray
    axes: np.ndarray
    is_slide: np.ndarray
    travel: np.ndarray


def arm_geometry(env: DoorEnv) -> ArmGeometry:
    m = env.mj_model

    def body(n):
        return m.body_pos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)]

    grip = m.site_pos[env.grip_site]
    return ArmGeometry(shoulder_height=float(body("turret")[2] + body("upper_arm")[2]),
                       upper=float(body("forearm")[0]), fore=float(body("hand")[0]),
                       hand=float(grip[0]))


def door_geometry(env: DoorEnv) -> DoorGeometry:
    m = env.mj_model
    door_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "door")
    jids = [int(np.nonzero(m.jnt_qposadr == a)[0][0]) for a in env.door_qadr]
    return DoorGeometry(
        hinge=m.body_pos[door_body].astype(np.float32),
        handle=m.site_pos[env.handle_site].astype(np.float32),
        axes=m.jnt_axis[jids].astype(np.float32),
        is_slide=np.array([m.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE for j in jids]),
        travel=m.jnt_range[jids, 1].astype(np.float32),
    )


def forward_kinematics(geom: ArmGeometry, q: jax.Array) -> jax.Array:
    """Grip site position [3] for arm joints q [4] (yaw, shoulder, elbow, wrist)."""
    a1, a12, a123 = q[1], q[1] + q[2], q[1] + q[2] + q[3]
    r = geom.upper * jnp.cos(a1) + geom.fore * jnp.cos(a12) + geom.hand * jnp.cos(a123)
    z = geom.upper * jnp.sin(a1) + geom.fore * jnp.sin(a12) + geom.hand * jnp.sin(a123)
    return jnp.stack([r * jnp.cos(q[0]), r * jnp.sin(q[0]), z + geom.shoulder_height])


def inverse_kinematics(geom: ArmGeometry, p: jax.Array) -> jax.Array:
    """Arm joints [4] putting the grip site at p [3] with the hand horizontal, elbow up.

    Yaw aims the arm's vertical plane at p; in that plane the wrist sits `hand` behind p and a
    two-link solution reaches it; the wrist pitch cancels the other two so the hand is level.
    Unreachable points are clipped to the boundary of the workspace.
    """
    yaw = jnp.arctan2(p[1], p[0])
    wr = jnp.hypot(p[0], p[1]) - geom.hand
    wz = p[2] - geom.shoulder_height
    c = (wr**2 + wz**2 - geom.upper**2 - geom.fore**2) / (2 * geom.upper * geom.fore)
    elbow = -jnp.arccos(jnp.clip(c, -1.0, 1.0))  # negative: forearm bends down, elbow up
    shoulder = jnp.arctan2(wz, wr) - jnp.arctan2(geom.fore * jnp.sin(elbow),
                                                 geom.upper + geom.fore * jnp.cos(elbow))
    return jnp.stack([yaw, shoulder, elbow, -(shoulder + elbow)])


def _rotate(axis: jax.Array, angle: jax.Array, v: jax.Array) -> jax.Array:
    """Rodrigues rotation of v [3] about unit axis [3]."""
    return (v * jnp.cos(angle) + jnp.cross(axis, v) * jnp.sin(angle)
            + axis * jnp.dot(axis, v) * (1 - jnp.cos(angle)))


def handle_position(door: DoorGeometry, frame_pos: jax.Array, door_type: jax.Array,
                    opening: jax.Array) -> jax.Array:
    """World handle position [3] when the type's joint is at `opening` (fraction of travel)."""
    axis = jnp.asarray(door.axes)[door_type]
    amount = opening * jnp.asarray(door.travel)[door_type]
    handle = jnp.asarray(door.handle)
    moved = jnp.where(jnp.asarray(door.is_slide)[door_type], handle + axis * amount,
                      _rotate(axis, amount, handle))
    return frame_pos + jnp.asarray(door.hinge) + moved


def sample_plan(key: jax.Array, cfg: ExpertConfig) -> dict[str, jax.Array]:
    """Phase end times (int32 [] each, exclusive, in control steps) from the key."""
    ka, kr, ko = jax.random.split(key, 3)

    def rand(k, lohi):
        return jax.random.randint(k, (), lohi[0], lohi[1])

    t_approach = rand(ka, cfg.approach_steps)
    t_reach = t_approach + rand(kr, cfg.reach_steps)
    t_close = t_reach + cfg.close_steps
    t_open = t_close + rand(ko, cfg.open_steps)
    return {"approach": t_approach, "reach": t_reach, "close": t_close, "open": t_open}


def _min_jerk(a: jax.Array) -> jax.Array:
    a = jnp.clip(a, 0.0, 1.0)
    return a**3 * (10 - 15 * a + 6 * a**2)


def expert_action(arm: ArmGeometry, door: DoorGeometry, cfg: ExpertConfig,
                  plan: dict[str, jax.Array], start: jax.Array, frame_pos: jax.Array,
                  door_type: jax.Array, t: jax.Array) -> jax.Array:
    """Joint targets [J=5] at control step t (reached by the end of the step).

    start: measured joints [5] at reset; frame_pos: door frame position [3].
    """
    def elapsed(t0, t1):
        return (t + 1 - t0) / jnp.maximum(t1 - t0, 1)

    def progress(t0, t1):
        return _min_jerk(elapsed(t0, t1))

    handle0 = handle_position(door, frame_pos, door_type, 0.0)  # same for every type
    radial = handle0[:2] / jnp.linalg.norm(handle0[:2])
    pregrasp = handle0 - cfg.pregrasp_distance * jnp.concatenate([radial, jnp.zeros(1)])

    q_pre = inverse_kinematics(arm, pregrasp)
    q_approach = start[:4] + progress(0, plan["approach"]) * (q_pre - start[:4])
    p_reach = pregrasp + progress(plan["approach"], plan["reach"]) * (handle0 - pregrasp)
    if cfg.opening_profile == "sharp":
        s_open = cfg.target_opening * jnp.clip(elapsed(plan["close"], plan["open"]), 0.0, 1.0)
    else:
        s_open = cfg.target_opening * progress(plan["close"], plan["open"])
    p_open = handle_position(door, frame_pos, door_type, s_open)

    in_approach = t < plan["approach"]
    in_reach = t < plan["reach"]
    in_close = t < plan["close"]
    q_arm = jnp.where(in_approach, q_approach,
                      inverse_kinematics(arm, jnp.where(in_reach, p_reach, p_open)))
    finger = jnp.where(in_reach, FINGER_OPEN,
                       jnp.where(in_close, FINGER_OPEN * (1 - progress(plan["reach"],
                                                                      plan["close"])), 0.0))
    return jnp.concatenate([q_arm, finger[None]])


def demo_start(env: DoorEnv, key: jax.Array, door_type: jax.Array,
               cfg: ExpertConfig = ExpertConfig()) -> tuple[Any, dict[str, Any]]:
    """(reset env State, episode) of one demonstration key. The episode dict holds what
    `demo_step` reads: 'plan' (`sample_plan`'s phase ends), 'start' joints [J] and 'frame',
    the door frame's position [3]; plus 'reset_key' (the reset key's raw data, uint32 [2]),
    which the dataset stores."""
    k_reset, k_plan = jax.random.split(key)
    state = env.reset(k_reset, door_type)
    episode = {"plan": sample_plan(k_plan, cfg), "start": state.obs["joints"],
               "frame": state.data.mocap_pos[0], "reset_key": _key_data(k_reset)}
    return state, episode


def demo_step(env: DoorEnv, cfg: ExpertConfig, episode: dict[str, Any], state: Any,
              t: jax.Array) -> tuple[Any, dict[str, jax.Array]]:
    """Control step t (int32 []) of one demonstration: (next State, the dataset's record of
    step t: images, joints, actions, opening, grasped, as `rollout_demo` returns them)."""
    # the geometry is the model's, static numpy: constants in the program, never batched
    action = expert_action(arm_geometry(env), door_geometry(env), cfg, episode["plan"],
                           episode["start"], episode["frame"], state.info["door_type"], t)
    out = {"images": state.obs["image"], "joints": state.obs["joints"], "actions": action,
           "opening": state.metrics["opening"], "grasped": state.info["grasped"]}
    return env.step(state, action), out


def rollout_demo(env: DoorEnv, key: jax.Array, door_type: jax.Array,
                 cfg: ExpertConfig = ExpertConfig(), steps: int | None = None
                 ) -> dict[str, jax.Array]:
    """One demonstration (jit-able; for a batch use `batched_rollout`). T = steps or
    env.config.demo_steps.

    Returns images uint8 [T,H,W,3], joints [T,J], actions [T,J], opening [T], grasped [T]
    (all observed/sent at step t), success [] (latched at the end), reset_key (raw key data).
    """
    steps = env.config.demo_steps if steps is None else steps
    state, episode = demo_start(env, key, door_type, cfg)
    final, out = jax.lax.scan(lambda s, t: demo_step(env, cfg, episode, s, t), state,
                              jnp.arange(steps))
    out["success"] = final.metrics["success"]
    out["reset_key"] = episode["reset_key"]
    return out


def _key_data(key: jax.Array) -> jax.Array:
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        return jax.random.key_data(key)
    return key


def demo_inputs(key: jax.Array, per_type: int) -> tuple[jax.Array, jax.Array]:
    """Demo keys [N, ...] and door types int32 [N], N = 3 * per_type, type-major.

    Demo i of each type uses the same key (fold_in(key, i)), so the three types share start
    pose, placement and approach: the data are ambiguous until the door moves, as in the task.
    """
    demo_keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(per_type))
    types = jnp.repeat(jnp.arange(len(DOOR_TYPES), dtype=jnp.int32), per_type)
    keys = jnp.tile(demo_keys, (len(DOOR_TYPES),) + (1,) * (demo_keys.ndim - 1))
    return keys, types


def batched_rollout(env: DoorEnv, cfg: ExpertConfig = ExpertConfig(), steps: int | None = None):
    """`rollout_demo` over a batch: f(keys [N, ...], door types [N]) -> its outputs with a
    leading [N]; jit it.

    One scan over the vmapped step, not a vmap of `rollout_demo`'s scan: the same outputs (up
    to float32 rounding, from XLA fusing the two programs differently), traced in about 60% of
    the time, since vmap of a scan batches its body once more to find which of the carry's
    leaves are batched (docs/performance_log.md, entry 19).
    """
    steps = env.config.demo_steps if steps is None else steps

    def run(keys, types):
        state, episode = jax.vmap(lambda k, d: demo_start(env, k, d, cfg))(keys, types)
        step = jax.vmap(lambda e, s, t: demo_step(env, cfg, e, s, t), (0, 0, None))
        final, out = jax.lax.scan(lambda s, t: step(episode, s, t), state, jnp.arange(steps))
        out = jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, 0, 1), out)  # [N, T, ...]
        out["success"] = final.metrics["success"]
        out["reset_key"] = episode["reset_key"]
        return out

    return run


def to_numpy(out: dict[str, jax.Array], types: jax.Array) -> dict[str, np.ndarray]:
    """Host copies of a batched rollout, with dataset dtypes and key names."""
    out = {k: np.asarray(v) for k, v in jax.device_get(out).items()}
    out["reset_keys"] = out.pop("reset_key").astype(np.uint32)
    out["door_type"] = np.asarray(types, np.int32)
    return out


def make_demos(env: DoorEnv, key: jax.Array, per_type: int, cfg: ExpertConfig = ExpertConfig(),
               steps: int | None = None) -> dict[str, np.ndarray]:
    """`per_type` demonstrations of every door type, all in one jit (see `demo_inputs`), kept
    compiled per env instance, expert config and length for the process's further calls.

    Returns numpy arrays, N = 3 * per_type ordered type-major (all push, all pull, all slide):
      images uint8 [N,T,H,W,3], joints float32 [N,T,J], actions float32 [N,T,J],
      opening float32 [N,T], grasped bool [N,T], success float32 [N], door_type int32 [N],
      reset_keys uint32 [N,2].
    """
    keys, types = demo_inputs(key, per_type)
    steps = env.config.demo_steps if steps is None else steps
    return to_numpy(_jitted_rollout(env, cfg, steps)(keys, types), types)


@functools.lru_cache(maxsize=8)
def _jitted_rollout(env: DoorEnv, cfg: ExpertConfig, steps: int):
    # one jitted program per (env instance, cfg, steps), kept with its env for the process:
    # further demo sets of the same env (other keys, same shapes) neither retrace nor recompile
    return jax.jit(batched_rollout(env, cfg, steps))


def summarize(demos: dict[str, Any]) -> dict[str, float]:
    """Per-type success rate and final opening (mean)."""
    res = {}
    for i, name in enumerate(DOOR_TYPES):
        sel = demos["door_type"] == i
        res[f"{name}/success"] = float(np.mean(demos["success"][sel]))
        res[f"{name}/final_opening"] = float(np.mean(demos["opening"][sel, -1]))
    return res
