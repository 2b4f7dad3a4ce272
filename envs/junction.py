"""The junction world: a body goes along a corridor to a junction and leaves by one of three
exits, of which only the episode's type is open. A control world for the foresight's premise.

Same contract as the door world (`fsrnn_jax.closed_loop.Env`): `JunctionEnv.reset` and
`JunctionEnv.step` are pure functions of explicit state, usable under `jax.jit` and `jax.vmap`;
the hidden type (which exit is open) is an argument of `reset` only.

Why this world: in it the paper's premise holds by construction. Until the junction the three
types are identical; the three continuations part at full speed from the first step after it,
so the demonstrations' next observation is ambiguous there and nowhere else; and an exit that
is closed stops the body at its mouth, which is the junction itself, so a stalled body is
exactly in the branch state (at the junction, at rest) that the demonstrations pass through.

Geometry (metres; the junction at the origin; `L = config.arm_length`):

    the approach corridor runs from (-L, 0) to the junction (0, 0); the exits run from the
    junction to (0, L) "left", (L, 0) "straight" and (0, -L) "right" (TYPES, in that order).

The body is a disc as wide as the corridors, so its centre moves on their centre lines: the
free space is the approach plus the open exit, a union of two segments. The three exits look
the same (nothing in the observation or in `render_qpos` depends on the type).

Dynamics (a few lines of JAX, no MJX): an action is a target [J] in observation units (the
model's predicted next observation); its position part is a position target, its velocity part
is ignored (velocities are observed, not commanded). Each control step the body moves straight
towards the target by at most `max_step` (the speed limit; a target within reach, up to float
rounding, is reached exactly) and is then put at the nearest point of the free space: a closed
exit or a corridor's end stops it, a wall it meets at an angle slides it along the corridor. A
move across the junction may cut its corner by at most one step. Velocity = displacement /
control_dt. Observations: joints = (x, y, vx, vy).

Why pure JAX rather than MJX: the world is a point on a graph of segments, whose exact dynamics
are a clip and a projection; MJX would add contact solving, seconds of compile time per program
and a step cost far above the model's, on a CPU where MJX runs at tens of thousands of steps a
second. Here the step is a few dozen flops, so on two CPU cores a study's time is the model's.

Events (the door world's, read by `fsrnn_jax.analysis.events`): `info['grasped']` = the body is
at the junction or past it (the analogue of holding the handle: from arrival at the junction on,
lost only by going back into the approach); `metrics['opening']` = progress along the open exit
in [0, 1] (0 at the junction and when pushing against a closed exit); `metrics['success']`
latches once the opening reaches `success_opening`.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

__all__ = ["DOOR_TYPES", "EXIT_DIRECTIONS", "JOINT_NAMES", "TYPES", "Data", "JunctionConfig",
           "JunctionEnv", "State", "batched_rollout_actions", "rollout_actions", "type_index"]

TYPES: tuple[str, ...] = ("left", "straight", "right")
DOOR_TYPES = TYPES  # the door world's name for the hidden types, for code written against it
# unit direction of each exit from the junction [3, 2], aligned with TYPES
EXIT_DIRECTIONS = np.array([[0.0, 1.0], [1.0, 0.0], [0.0, -1.0]], np.float32)
APPROACH_DIRECTION = np.array([-1.0, 0.0], np.float32)  # the approach, seen from the junction
JOINT_NAMES: tuple[str, ...] = ("x", "y", "vx", "vy")
# a target within this relative distance beyond the speed limit counts as within it (a plan at
# full speed, e.g. 2 * step - 1 * step, is off by float rounding)
_REACH_RTOL = 1e-5


@dataclasses.dataclass(frozen=True)
class JunctionConfig:
    """Junction-world configuration (SI units).

    The exits' full-speed step is `max_step` (`max_step / control_dt` m/s); `joint_low` and
    `joint_high` of the env are the map's extent (+-arm_length) and the speed limit, so that
    the model's normalised inputs span [-0.9, 0.9] over the reachable states.
    """

    control_dt: float = 0.1  # 10 Hz control
    demo_steps: int = 32  # length of a scripted demonstration
    eval_steps: int = 80  # closed-loop evaluation horizon (2.5x demo_steps)
    arm_length: float = 1.0  # length of the approach corridor and of every exit (m)
    start_x: float = -0.9  # nominal start on the approach corridor (m)
    start_noise: float = 0.03  # start offset along the corridor, uniform +- (m)
    max_step: float = 0.4  # speed limit: displacement per control step (m)
    grasp_radius: float = 1e-3  # distance before the junction that counts as arrived (m)
    success_opening: float = 0.9  # fraction of the open exit's length that counts as left
    image_size: int = 32  # side of `render_qpos`'s top-down picture (GIFs only)

    def __post_init__(self):
        positive = ("control_dt", "arm_length", "max_step", "grasp_radius")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"JunctionConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("demo_steps", "eval_steps", "image_size"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"JunctionConfig.{name} must be an int >= 1, got {v!r}")
        if self.start_noise < 0:
            raise ValueError(f"JunctionConfig.start_noise must be >= 0, got {self.start_noise}")
        if not -self.arm_length <= self.start_x - self.start_noise < \
                self.start_x + self.start_noise < 0:
            raise ValueError(f"JunctionConfig: the start range start_x +- start_noise = "
                             f"{self.start_x} +- {self.start_noise} must lie on the approach "
                             f"corridor [-{self.arm_length}, 0)")
        if not 0 < self.success_opening <= 1:
            raise ValueError(f"JunctionConfig.success_opening must be in (0, 1], got "
                             f"{self.success_opening}")

    @property
    def max_speed(self) -> float:
        """Speed limit (m/s): max_step / control_dt."""
        return self.max_step / self.control_dt

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> JunctionConfig:
        """Inverse of `to_dict`; unknown keys are refused (ValueError)."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"JunctionConfig.from_dict: unknown keys {unknown}")
        return cls(**d)


@struct.dataclass
class Data:
    """The world's physical state (the door world's `data`, reduced to what this world has).

    qpos:      float32 [4] = (x, y, vx, vy): position and velocity, all that determines the
               pose (and the observation).
    mocap_pos: float32 [1, 3], the junction's position (0, 0, 0), constant: the door world
               re-renders from (qpos, mocap_pos), and so does `render_qpos`.
    """

    qpos: jax.Array
    mocap_pos: jax.Array


@struct.dataclass
class State:
    """Environment state (a pytree; batch dims lead when vmapped).

    data:    Data.
    obs:     {'joints': float32 [J=4]} = (x, y, vx, vy) measured at this step (no camera).
    reward:  float32 [], the opening.
    done:    float32 [], 1 once `step >= eval_steps` (episodes are fixed-horizon).
    metrics: {'opening': float32 [] in [0, 1], 'success': float32 [] latched 0/1}.
    info:    {'door_type': int32 [] (the open exit, index into TYPES; hidden from obs),
              'grasped': bool [] (at or past the junction), 'step': int32 [],
              'key': the key `reset` was called with}.
    """

    data: Data
    obs: dict[str, jax.Array]
    reward: jax.Array
    done: jax.Array
    metrics: dict[str, jax.Array]
    info: dict[str, Any]


def type_index(exit_type: Any) -> jax.Array:
    """The hidden type (the open exit) as an int32 index into TYPES.

    Accepts a name, a Python/NumPy int or a scalar integer array (traced arrays are not
    range-checked). Raises ValueError naming the valid types otherwise.
    """
    valid = ", ".join(f"{i}={n!r}" for i, n in enumerate(TYPES))
    if isinstance(exit_type, str):
        if exit_type not in TYPES:
            raise ValueError(f"unknown exit type {exit_type!r}; valid: {valid}")
        return jnp.int32(TYPES.index(exit_type))
    if isinstance(exit_type, (bool, float)) or (
            getattr(exit_type, "shape", None) != () and not isinstance(exit_type, int)):
        raise ValueError(f"exit type must be a name or a scalar int, got {exit_type!r}; "
                         f"valid: {valid}")
    if not jnp.issubdtype(jnp.result_type(exit_type), jnp.integer):
        raise ValueError(f"exit type must be a name or a scalar int, got {exit_type!r}; "
                         f"valid: {valid}")
    if not isinstance(exit_type, jax.core.Tracer):  # concrete: check the range now
        if not 0 <= int(exit_type) < len(TYPES):
            raise ValueError(f"unknown exit type index {int(exit_type)}; valid: {valid}")
    return jnp.asarray(exit_type).astype(jnp.int32)


def _on_ray(q: jax.Array, direction: jax.Array, length: float) -> jax.Array:
    """Nearest point [2] to q [2] on the segment from the origin along the axis-aligned unit
    `direction` [2] of `length`. Exact for a point on the segment (a product with 0 or +-1)."""
    return direction * jnp.clip(jnp.dot(q, direction), 0.0, length)


class JunctionEnv:
    """The junction world. `reset` and `step` are pure and jit/vmap-able.

    Attributes:
      config: JunctionConfig.
    """

    def __init__(self, config: JunctionConfig = JunctionConfig()):
        if not isinstance(config, JunctionConfig):
            raise ValueError(f"JunctionEnv needs a JunctionConfig, got {type(config).__name__}")
        self.config = config
        L, v = config.arm_length, config.max_speed
        self._low = np.array([-L, -L, -v, -v], np.float32)
        self._high = np.array([L, L, v, v], np.float32)

    # ----------------------------------------------------------------------------- properties
    @property
    def num_joints(self) -> int:
        """J: observed dims (x, y, vx, vy); an action is a target of the same layout."""
        return len(JOINT_NAMES)

    @property
    def action_size(self) -> int:
        return self.num_joints

    @property
    def joint_names(self) -> tuple[str, ...]:
        return JOINT_NAMES

    @property
    def joint_low(self) -> np.ndarray:
        """Per-dim lower bound [J]: the map's extent and the speed limit, for normalisation."""
        return self._low.copy()

    @property
    def joint_high(self) -> np.ndarray:
        """Per-dim upper bound [J]: the map's extent and the speed limit, for normalisation."""
        return self._high.copy()

    # ----------------------------------------------------------------------------- pure pieces
    def exit_position(self, exit_type: jax.Array, progress: jax.Array) -> jax.Array:
        """Position [2] at `progress` (fraction of the exit's length) along exit `exit_type`."""
        return jnp.asarray(EXIT_DIRECTIONS)[exit_type] * (progress * self.config.arm_length)

    def project(self, q: jax.Array, exit_type: jax.Array) -> jax.Array:
        """Nearest point [2] of the free space (the approach and the open exit) to q [2]; ties
        go to the approach. A point of the free space maps to itself exactly."""
        L = self.config.arm_length
        on_approach = _on_ray(q, jnp.asarray(APPROACH_DIRECTION), L)
        on_exit = _on_ray(q, jnp.asarray(EXIT_DIRECTIONS)[exit_type], L)
        nearer_exit = jnp.sum((q - on_exit) ** 2) < jnp.sum((q - on_approach) ** 2)
        return jnp.where(nearer_exit, on_exit, on_approach)

    def move(self, pos: jax.Array, target: jax.Array, exit_type: jax.Array) -> jax.Array:
        """Position [2] after one control step from pos [2] towards target [2]: at most
        `max_step` straight towards it (the target itself when within reach), then projected
        onto the free space."""
        lim = self.config.max_step
        d = target - pos
        dist = jnp.sqrt(jnp.sum(d ** 2))
        within = dist <= lim * (1 + _REACH_RTOL)
        limited = pos + d * (lim / jnp.maximum(dist, lim))  # dist > lim on the branch it is used
        return self.project(jnp.where(within, target, limited), exit_type)

    def velocity(self, pos: jax.Array, new: jax.Array) -> jax.Array:
        """Velocity [2] of a step from pos [2] to new [2]: displacement x (1 / control_dt), a
        product with a host constant, so that the expert computes the same bits."""
        return (new - pos) * jnp.float32(1.0 / self.config.control_dt)

    def opening(self, pos: jax.Array, exit_type: jax.Array) -> jax.Array:
        """Progress [] along the open exit, in [0, 1] (0 anywhere before or at the junction)."""
        along = jnp.dot(pos, jnp.asarray(EXIT_DIRECTIONS)[exit_type])
        return jnp.clip(along * jnp.float32(1.0 / self.config.arm_length), 0.0, 1.0)

    def grasped(self, pos: jax.Array) -> jax.Array:
        """bool []: the body is at the junction or past it (on every exit x >= 0)."""
        return pos[0] >= -self.config.grasp_radius

    def start_position(self, key: jax.Array) -> jax.Array:
        """Start position [2] on the approach corridor, from the key alone (never the type)."""
        cfg = self.config
        u = jax.random.uniform(key, (), minval=-cfg.start_noise, maxval=cfg.start_noise)
        return jnp.stack([jnp.float32(cfg.start_x) + u, jnp.float32(0.0)])

    def observe(self, data: Data) -> dict[str, jax.Array]:
        """Observations {'joints': float32 [4]} = (x, y, vx, vy)."""
        return {"joints": data.qpos.astype(jnp.float32)}

    def render_qpos(self, qpos: jax.Array, mocap_pos: jax.Array) -> jax.Array:
        """Top-down picture uint8 [S, S, 3] (S = config.image_size) of the map and the body at
        qpos [4] (velocities play no part); mocap_pos [1, 3] is the junction. All exits drawn
        alike (the type is not in the picture: a closed exit looks open). For GIFs only;
        jit/vmap-able."""
        qpos, mocap_pos = jnp.asarray(qpos, jnp.float32), jnp.asarray(mocap_pos, jnp.float32)
        if qpos.shape != (self.num_joints,) or mocap_pos.shape != (1, 3):
            raise ValueError(f"render_qpos needs qpos [{self.num_joints}] and mocap_pos [1, 3], "
                             f"got {qpos.shape} and {mocap_pos.shape}")
        cfg = self.config
        S, L = cfg.image_size, cfg.arm_length
        half = 1.15 * L  # the map plus a margin
        c = (jnp.arange(S, dtype=jnp.float32) + 0.5) / S * 2 * half - half
        px, py = jnp.meshgrid(c, -c)  # row 0 at the top (+y), column 0 at the left (-x)
        px, py = px - mocap_pos[0, 0], py - mocap_pos[0, 1]
        width = max(0.06 * L, 1.5 * half / S)  # corridor half-width: at least 1.5 pixels
        corridor = (((jnp.abs(py) <= width) & (px >= -L - width) & (px <= L + width))
                    | ((jnp.abs(px) <= width) & (jnp.abs(py) <= L + width)))
        body = (px - qpos[0]) ** 2 + (py - qpos[1]) ** 2 <= (1.6 * width) ** 2
        image = jnp.full((S, S, 3), 40, jnp.uint8)
        image = jnp.where(corridor[..., None], jnp.uint8(190), image)
        return jnp.where(body[..., None], jnp.asarray([235, 120, 30], jnp.uint8), image)

    # ----------------------------------------------------------------------------- API
    def reset(self, key: jax.Array, door_type: Any) -> State:
        """Starts an episode at rest on the approach corridor.

        Args:
          key: PRNG key uint32 [2]; fixes the start position (identical across types).
          door_type: the open exit, an index into TYPES (int or int32 array []) or its name.
        """
        idx = type_index(door_type)
        pos = self.start_position(key)
        data = Data(qpos=jnp.concatenate([pos, jnp.zeros(2, jnp.float32)]),
                    mocap_pos=jnp.zeros((1, 3), jnp.float32))
        opening = self.opening(pos, idx)
        zero = jnp.float32(0.0)
        return State(
            data=data,
            obs=self.observe(data),
            reward=opening,
            done=zero,
            metrics={"opening": opening, "success": zero},
            info={"door_type": idx, "grasped": self.grasped(pos), "step": jnp.int32(0),
                  "key": key},
        )

    def step(self, state: State, action: jax.Array) -> State:
        """Advances one control step.

        Args:
          state: current State.
          action: float [J] = target (x, y, vx, vy); the position is clipped to the map's
            extent and followed under the speed limit and the walls, the velocity is ignored.
        """
        action = jnp.asarray(action)
        if action.shape != (self.action_size,):
            raise ValueError(f"action must have shape ({self.action_size},) "
                             f"[{', '.join(JOINT_NAMES)}], got {action.shape}")
        L = self.config.arm_length
        idx = state.info["door_type"]
        pos = state.data.qpos[:2]
        target = jnp.clip(action[:2].astype(jnp.float32), -L, L)
        new = self.move(pos, target, idx)
        data = state.data.replace(qpos=jnp.concatenate([new, self.velocity(pos, new)]))
        opening = self.opening(new, idx)
        success = jnp.maximum(state.metrics["success"],
                              (opening >= self.config.success_opening).astype(jnp.float32))
        t = state.info["step"] + 1
        return State(
            data=data,
            obs=self.observe(data),
            reward=opening,
            done=(t >= self.config.eval_steps).astype(jnp.float32),
            metrics={"opening": opening, "success": success},
            info={**state.info, "grasped": self.grasped(new), "step": t},
        )


def _replay_record(state: State) -> dict[str, jax.Array]:
    """The replay's record of a step, observed before its action is sent."""
    return {"joints": state.obs["joints"], "qpos": state.data.qpos,
            "opening": state.metrics["opening"], "grasped": state.info["grasped"]}


def rollout_actions(env: JunctionEnv, key: jax.Array, door_type: Any, actions: jax.Array
                    ) -> dict[str, jax.Array]:
    """Open-loop replay (jit-able; for a batch use `batched_rollout_actions`):
    `env.reset(key, door_type)`, then step `actions` [T, J].

    Returns, for each step t (observed before actions[t] is sent, as in the dataset):
      joints [T,J], qpos [T,4], opening [T], grasped bool [T];
    plus 'final_qpos' [4] and 'success' [] after the last action.
    """
    state = env.reset(key, door_type)

    def body(state, action):
        return env.step(state, action), _replay_record(state)

    final, out = jax.lax.scan(body, state, actions)
    out["final_qpos"] = final.data.qpos
    out["success"] = final.metrics["success"]
    return out


def batched_rollout_actions(env: JunctionEnv):
    """`rollout_actions` over a batch: f(keys [B, 2], types [B], actions [B,T,J]) -> its outputs
    with a leading [B]; jit it. One scan over the vmapped step, as the door world's."""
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
