"""The door world: a position-controlled arm that must open a push, pull or sliding door.

Playground-style API: `DoorEnv.reset` and `DoorEnv.step` are pure functions of explicit state,
usable under `jax.jit` and `jax.vmap`; the MuJoCo C model and the MJX model are static
attributes of the env.

Modelling choices (see also envs/assets/door.xml):

* Door types. One door body carries three joints in a chain (slide, push hinge, pull hinge),
  each limited to [0, travel]. Joint-equality locks hold the two joints that are not the
  episode's mechanism at zero; `data.eq_active` (per-world MJX state) selects them. Geometry is
  shared, so nothing observable reveals the type until the door moves; pushing the wrong way
  meets a lock or a limit and the arm is really stopped.
* Grasp. A connect equality between the gripper's `grip` site and the door's `handle` site,
  switched on per control step by a rule on measured state (no teleporting):
  grasped' = closed' and (grasped or (closing and |grip - handle| < grasp_radius)), with
  closed = finger opening < finger_closed and closing = closed' and not closed (the gripper
  closed during this control step). A grasp engages only when the gripper closes at the
  handle: a gripper that arrives closed does not grasp, so a failed try costs a re-opening,
  as on a real gripper (`grasp_on_close=False`: the older rule, closed and near).
* Door placement. The door frame is a mocap body, so its position lives in `data.mocap_pos`
  (per-world state, not model): reset draws it from the key, and MuJoCo C reproduces a world by
  copying `mocap_pos`. MJX 3.17's kinematics places a mocap body itself but computes its
  children from the model's `body_pos` (MuJoCo C moves the whole subtree), so `world_model`
  writes `mocap_pos` into the frame's `body_pos` before every MJX call: a per-world model
  derived purely from the data (under vmap only that one field becomes batched).
* Control. Actions are absolute joint position targets [J] (4 arm joints + gripper opening)
  sent to position actuators at `control_dt`; physics runs `physics.substeps` implicitfast steps
  per control step (envs/mjc_reference.py steps the same model in MuJoCo C). Observations are
  measured joint positions and a ray-cast camera image.
"""
from __future__ import annotations

import dataclasses
import os
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from envs import camera as camera_lib
from envs.physics import LINALG, SOLVER_LOOPS, PhysicsConfig, resolve_linalg, substep_fn

__all__ = ["DOOR_TYPES", "LINALG", "SOLVER_LOOPS", "DoorConfig", "DoorEnv", "PhysicsConfig",
           "State", "batched_rollout_actions", "door_type_index", "load_mj_model", "resolve_linalg",
           "rollout_actions"]

DOOR_TYPES: tuple[str, ...] = ("push", "pull", "slide")
ASSET_PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), "assets", "door.xml")

# Names in the MJCF, aligned with DOOR_TYPES where per-type.
ARM_JOINTS: tuple[str, ...] = ("yaw", "shoulder", "elbow", "wrist", "finger")
DOOR_JOINTS: tuple[str, ...] = ("door_push", "door_pull", "door_slide")
LOCKS: tuple[str, ...] = ("lock_push", "lock_pull", "lock_slide")
GRASP_EQ = "grasp"


@dataclasses.dataclass(frozen=True)
class DoorConfig:
    """Door-world configuration (SI units; angles in radians)."""

    image_size: int = 64
    control_dt: float = 0.1  # 10 Hz control
    demo_steps: int = 64  # length of a scripted demonstration
    eval_steps: int = 160  # closed-loop evaluation horizon (2.5x demo_steps)
    placement_noise: float = 0.03  # door frame offset in x and y, uniform +-
    start_noise: float = 0.05  # arm start joint noise (rad), uniform +-
    start_pose: tuple[float, ...] = (0.0, 0.9, -1.9, 1.0, 0.04)  # yaw, sh, el, wr, finger
    grasp_radius: float = 0.03  # grip-to-handle distance that allows a grasp
    finger_closed: float = 0.01  # finger opening below which the gripper counts as closed
    # the grasp engages only as the gripper closes (module docstring); configs saved before
    # the field existed grasped with any closed gripper near the handle
    grasp_on_close: bool = dataclasses.field(default=True, metadata={"absent": False})
    success_opening: float = 0.5  # fraction of the free joint's travel
    render: bool = True  # False skips the camera (obs image is zeros)
    physics: PhysicsConfig = PhysicsConfig()
    camera: camera_lib.CameraConfig = camera_lib.CameraConfig()

    @property
    def timestep(self) -> float:
        """Physics timestep (s): control_dt / physics.substeps."""
        return self.control_dt / self.physics.substeps

    @property
    def substeps(self) -> int:
        """physics.substeps (read-only shortcut)."""
        return self.physics.substeps

    @property
    def camera_config(self) -> camera_lib.CameraConfig:
        """The camera at this config's image size."""
        return dataclasses.replace(self.camera, height=self.image_size, width=self.image_size)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict (nested physics and camera configs included)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DoorConfig:
        """Inverse of `to_dict` (accepts lists where tuples are expected, as after JSON). The
        flat layout of files written before the physics knobs were nested is read too."""
        def tup(kv):
            return {k: tuple(v) if isinstance(v, list) else v for k, v in kv.items()}
        d = dict(d)
        for f in dataclasses.fields(cls):  # fields added since: their behaviour from before
            if "absent" in f.metadata and f.name not in d:
                d[f.name] = f.metadata["absent"]
        physics = dict(d.pop("physics", {}))
        for name in (f.name for f in dataclasses.fields(PhysicsConfig)):
            if name in d:
                physics[name] = d.pop(name)
        cam = camera_lib.CameraConfig(**tup(d.pop("camera", {})))
        return cls(**tup(d), physics=PhysicsConfig(**physics), camera=cam)


@struct.dataclass
class State:
    """Environment state (a pytree; batch dims lead when vmapped).

    data:    mjx.Data, the full physics state.
    obs:     {'image': uint8 [H, W, 3], 'joints': float32 [J]} measured at this step.
    reward:  float32 [], the opening fraction.
    done:    float32 [], 1 once `step >= eval_steps` (episodes are fixed-horizon).
    metrics: {'opening': float32 [] in [0, 1], 'success': float32 [] latched 0/1}.
    info:    {'door_type': int32 [] (hidden from obs), 'grasped': bool [],
              'step': int32 [], 'key': the key `reset` was called with,
              'static_hits': the camera's hits on the episode-static geoms (frame, floor),
              (dist float32 [H, W], geomid int32 [H, W]), cast once at reset}.
    """

    data: mjx.Data
    obs: dict[str, jax.Array]
    reward: jax.Array
    done: jax.Array
    metrics: dict[str, jax.Array]
    info: dict[str, Any]


def load_mj_model(config: DoorConfig = DoorConfig()) -> mujoco.MjModel:
    """The MuJoCo C model with the config's physics timestep and solver budget."""
    model = mujoco.MjModel.from_xml_path(ASSET_PATH)
    model.opt.timestep = config.timestep
    model.opt.iterations = config.physics.solver_iterations
    model.opt.ls_iterations = config.physics.ls_iterations
    return model


def door_type_index(door_type: Any) -> jax.Array:
    """Door type as an int32 index into DOOR_TYPES.

    Accepts a name, a Python/NumPy int or a scalar integer array (traced arrays are not
    range-checked). Raises ValueError naming the valid types otherwise.
    """
    valid = ", ".join(f"{i}={n!r}" for i, n in enumerate(DOOR_TYPES))
    if isinstance(door_type, str):
        if door_type not in DOOR_TYPES:
            raise ValueError(f"unknown door type {door_type!r}; valid: {valid}")
        return jnp.int32(DOOR_TYPES.index(door_type))
    if isinstance(door_type, (bool, float)) or (
            getattr(door_type, "shape", None) != () and not isinstance(door_type, int)):
        raise ValueError(f"door type must be a name or a scalar int, got {door_type!r}; "
                         f"valid: {valid}")
    if not jnp.issubdtype(jnp.result_type(door_type), jnp.integer):
        raise ValueError(f"door type must be a name or a scalar int, got {door_type!r}; "
                         f"valid: {valid}")
    if not isinstance(door_type, jax.core.Tracer):  # concrete: check the range now
        if not 0 <= int(door_type) < len(DOOR_TYPES):
            raise ValueError(f"unknown door type index {int(door_type)}; valid: {valid}")
    arr = jnp.asarray(door_type)
    return arr.astype(jnp.int32)


def _id(model: mujoco.MjModel, obj: mujoco.mjtObj, name: str) -> int:
    i = mujoco.mj_name2id(model, obj, name)
    if i < 0:
        raise ValueError(f"{name!r} not found in {ASSET_PATH}")
    return i


class DoorEnv:
    """The door world. `reset` and `step` are pure and jit/vmap-able.

    Attributes:
      config: DoorConfig.
      mj_model: mujoco.MjModel (C), for reference simulation (envs/mjc_reference.py) and
        viewers.
      mjx_model: mjx.Model, the same model on the JAX side.
      linalg: config.physics.linalg with "auto" resolved ("library" or "unrolled").
    """

    def __init__(self, config: DoorConfig = DoorConfig()):
        phys = config.physics
        self.config = config
        self.mj_model = load_mj_model(config)
        self.mjx_model = mjx.put_model(self.mj_model)
        self.linalg = resolve_linalg(phys.linalg)
        self._substep = substep_fn(phys, self.mj_model.nv)
        m = self.mj_model
        J = mujoco.mjtObj
        self.arm_joint_ids = np.array([_id(m, J.mjOBJ_JOINT, n) for n in ARM_JOINTS])
        self.arm_qadr = m.jnt_qposadr[self.arm_joint_ids]
        door_ids = np.array([_id(m, J.mjOBJ_JOINT, n) for n in DOOR_JOINTS])
        self.door_qadr = m.jnt_qposadr[door_ids]  # [3], aligned with DOOR_TYPES
        self.door_travel = m.jnt_range[door_ids, 1].astype(np.float32)  # [3]
        self.lock_ids = np.array([_id(m, J.mjOBJ_EQUALITY, n) for n in LOCKS])
        self.grasp_id = _id(m, J.mjOBJ_EQUALITY, GRASP_EQ)
        self.grip_site = _id(m, J.mjOBJ_SITE, "grip")
        self.handle_site = _id(m, J.mjOBJ_SITE, "handle")
        self.frame_body = _id(m, J.mjOBJ_BODY, "door_frame")
        self.frame_pos0 = m.body_pos[self.frame_body].astype(np.float32)
        act_ids = np.array([_id(m, J.mjOBJ_ACTUATOR, n) for n in ARM_JOINTS])
        if not np.array_equal(act_ids, np.arange(m.nu)):
            raise ValueError("actuators must be ordered like ARM_JOINTS")
        self._low = m.actuator_ctrlrange[:, 0].astype(np.float32)
        self._high = m.actuator_ctrlrange[:, 1].astype(np.float32)
        self._data0 = mjx.make_data(self.mjx_model)

    # ----------------------------------------------------------------------------- properties
    @property
    def num_joints(self) -> int:
        """J: observed and commanded joints (4 arm joints + gripper)."""
        return len(ARM_JOINTS)

    @property
    def action_size(self) -> int:
        return self.num_joints

    @property
    def joint_names(self) -> tuple[str, ...]:
        return ARM_JOINTS

    @property
    def joint_low(self) -> np.ndarray:
        """Per-joint lower bound [J] (the actuator control range), for normalisation."""
        return self._low.copy()

    @property
    def joint_high(self) -> np.ndarray:
        """Per-joint upper bound [J] (the actuator control range), for normalisation."""
        return self._high.copy()

    # ----------------------------------------------------------------------------- pure pieces
    def world_model(self, data: mjx.Data) -> mjx.Model:
        """The mjx.Model for this world: the frame's body_pos set to data.mocap_pos (see the
        module docstring; makes MJX move the mocap subtree like MuJoCo C does)."""
        m = self.mjx_model
        return m.replace(body_pos=m.body_pos.at[self.frame_body].set(data.mocap_pos[0]))

    def eq_active(self, door_type: jax.Array, grasped: jax.Array) -> jax.Array:
        """Equality activation [neq] bool: lock every door joint but the type's, grasp flag."""
        active = jnp.zeros(self.mj_model.neq, bool)
        active = active.at[self.lock_ids].set(jnp.arange(len(DOOR_TYPES)) != door_type)
        return active.at[self.grasp_id].set(grasped)

    def opening(self, data: mjx.Data, door_type: jax.Array) -> jax.Array:
        """Fraction [] of the free door joint's travel, clipped to [0, 1]."""
        q = data.qpos[jnp.asarray(self.door_qadr)[door_type]]
        return jnp.clip(q / jnp.asarray(self.door_travel)[door_type], 0.0, 1.0)

    def grasp_rule(self, data: mjx.Data, grasped: jax.Array, was_closed: jax.Array
                   ) -> jax.Array:
        """Next grasp flag [] from measured state (data needs current site positions);
        ``was_closed`` []: the gripper was closed before this control step."""
        cfg = self.config
        closed = data.qpos[self.arm_qadr[-1]] < cfg.finger_closed
        near = jnp.linalg.norm(data.site_xpos[self.grip_site]
                               - data.site_xpos[self.handle_site]) < cfg.grasp_radius
        if cfg.grasp_on_close:
            near = near & ~was_closed
        return closed & (grasped | near)

    def static_hits(self, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
        """Camera hits on the geoms that stay put within an episode (world and door frame),
        for `observe`; (dist [H, W], geomid [H, W]); empty [0, 0] arrays when not rendering."""
        if not self.config.render:
            return jnp.zeros((0, 0), jnp.float32), jnp.zeros((0, 0), jnp.int32)
        return camera_lib.cast(self.mjx_model, data, self.config.camera_config,
                               camera_lib.static_bodies(self.mjx_model))

    def observe(self, data: mjx.Data, static_hits: tuple | None = None
                ) -> dict[str, jax.Array]:
        """Observations from data with current kinematics: image uint8 [H,W,3], joints [J].
        With this episode's `static_hits` only the moving geoms are ray cast (same image)."""
        size = self.config.image_size
        cam = self.config.camera_config
        if not self.config.render:
            image = jnp.zeros((size, size, 3), jnp.uint8)
        elif static_hits is None:
            image = camera_lib.render(self.mjx_model, data, cam)
        else:
            image = camera_lib.render_split(self.mjx_model, data, static_hits, cam)
        return {"image": image, "joints": data.qpos[self.arm_qadr].astype(jnp.float32)}

    def initial_data(self, key: jax.Array, door_type: jax.Array) -> mjx.Data:
        """Physics state at reset (kinematics computed). Placement and start pose depend only on
        the key, never on the door type."""
        cfg = self.config
        k_place, k_pose = jax.random.split(key)
        offset = jax.random.uniform(k_place, (2,), minval=-cfg.placement_noise,
                                    maxval=cfg.placement_noise)
        mocap_pos = jnp.asarray(self.frame_pos0).at[:2].add(offset)[None]
        noise = jax.random.uniform(k_pose, (self.num_joints,), minval=-cfg.start_noise,
                                   maxval=cfg.start_noise)
        noise = noise.at[-1].set(0.0)  # the gripper starts fully open
        q_arm = jnp.asarray(cfg.start_pose, jnp.float32) + noise
        data = self._data0.replace(
            qpos=self._data0.qpos.at[self.arm_qadr].set(q_arm),
            ctrl=q_arm,
            mocap_pos=mocap_pos,
            eq_active=self.eq_active(door_type, jnp.bool_(False)),
        )
        return mjx.kinematics(self.world_model(data), data)

    def render_qpos(self, qpos: jax.Array, mocap_pos: jax.Array) -> jax.Array:
        """Camera image uint8 [H, W, 3] of the world posed at qpos [nq] with the door frame at
        mocap_pos [nmocap, 3] (kinematics from these positions; velocities and constraints
        play no part). jit/vmap-able; zeros when not rendering."""
        m = self.mj_model
        if qpos.shape[-1:] != (m.nq,) or mocap_pos.shape[-2:] != (m.nmocap, 3):
            raise ValueError(f"render_qpos needs qpos [{m.nq}] and mocap_pos [{m.nmocap}, 3], "
                             f"got {qpos.shape} and {mocap_pos.shape}")
        data = self._data0.replace(qpos=jnp.asarray(qpos, jnp.float32),
                                   mocap_pos=jnp.asarray(mocap_pos, jnp.float32))
        data = mjx.kinematics(self.world_model(data), data)
        return self.observe(data)["image"]

    # ----------------------------------------------------------------------------- API
    def reset(self, key: jax.Array, door_type: Any) -> State:
        """Starts an episode.

        Args:
          key: PRNG key; fixes door placement and arm start pose (identical across types).
          door_type: index into DOOR_TYPES (int or int32 array []) or its name.
        """
        idx = door_type_index(door_type)
        data = self.initial_data(key, idx)
        opening = self.opening(data, idx)
        zero = jnp.float32(0.0)
        hits = self.static_hits(data)
        return State(
            data=data,
            obs=self.observe(data, hits),
            reward=opening,
            done=zero,
            metrics={"opening": opening, "success": zero},
            info={"door_type": idx, "grasped": jnp.bool_(False), "step": jnp.int32(0),
                  "key": key, "static_hits": hits},
        )

    def step(self, state: State, action: jax.Array) -> State:
        """Advances one control step.

        Args:
          state: current State.
          action: float [J] absolute joint position targets (clipped to the control range).
        """
        action = jnp.asarray(action)
        if action.shape != (self.action_size,):
            raise ValueError(f"action must have shape ({self.action_size},) "
                             f"[{', '.join(ARM_JOINTS)}], got {action.shape}")
        m = self.world_model(state.data)
        was_closed = state.data.qpos[self.arm_qadr[-1]] < self.config.finger_closed
        ctrl = jnp.clip(action.astype(jnp.float32), self._low, self._high)
        data = state.data.replace(ctrl=ctrl)
        phys = self.config.physics
        data = jax.lax.fori_loop(0, phys.substeps, lambda _, d: self._substep(m, d), data,
                                 unroll=phys.substep_unroll)
        # mjx.step leaves kinematics at the pre-integration state; refresh for obs and grasp.
        data = mjx.kinematics(m, data)
        grasped = self.grasp_rule(data, state.info["grasped"], was_closed)
        data = data.replace(eq_active=data.eq_active.at[self.grasp_id].set(grasped))

        idx = state.info["door_type"]
        opening = self.opening(data, idx)
        success = jnp.maximum(state.metrics["success"],
                              (opening >= self.config.success_opening).astype(jnp.float32))
        t = state.info["step"] + 1
        return State(
            data=data,
            obs=self.observe(data, state.info["static_hits"]),
            reward=opening,
            done=(t >= self.config.eval_steps).astype(jnp.float32),
            metrics={"opening": opening, "success": success},
            info={**state.info, "grasped": grasped, "step": t},
        )


def _replay_record(state: State) -> dict[str, jax.Array]:
    """The replay's record of a step, observed before its action is sent."""
    return {"images": state.obs["image"], "joints": state.obs["joints"],
            "qpos": state.data.qpos, "opening": state.metrics["opening"],
            "grasped": state.info["grasped"]}


def rollout_actions(env: DoorEnv, key: jax.Array, door_type: Any, actions: jax.Array
                    ) -> dict[str, jax.Array]:
    """Open-loop replay (jit-able; for a batch use `batched_rollout_actions`):
    `env.reset(key, door_type)`, then step `actions` [T, J].

    Returns, for each step t (observed before actions[t] is sent, as in the dataset):
      images uint8 [T,H,W,3], joints [T,J], qpos [T,nq], opening [T], grasped bool [T];
    plus 'final_qpos' [nq] and 'success' [] after the last action.
    """
    state = env.reset(key, door_type)

    def body(state, action):
        return env.step(state, action), _replay_record(state)

    final, out = jax.lax.scan(body, state, actions)
    out["final_qpos"] = final.data.qpos
    out["success"] = final.metrics["success"]
    return out


def batched_rollout_actions(env: DoorEnv):
    """`rollout_actions` over a batch: f(keys [B, ...], door types [B], actions [B,T,J]) -> its
    outputs with a leading [B]; jit it.

    One scan over the vmapped step, not a vmap of `rollout_actions`' scan: the same outputs
    (bitwise on the CPU), traced in about two thirds of the time, since vmap of a scan batches
    its body once more to find which of the carry's leaves are batched
    (docs/performance_log.md, entry 19).
    """
    def run(keys, door_types, actions):
        state = jax.vmap(env.reset)(keys, door_types)

        def body(state, action):
            return jax.vmap(env.step)(state, action), _replay_record(state)

        final, out = jax.lax.scan(body, state, jnp.moveaxis(actions, 1, 0))
        out = jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, 0, 1), out)  # [B, T, ...]
        out["final_qpos"] = final.data.qpos
        out["success"] = final.metrics["success"]
        return out

    return run
