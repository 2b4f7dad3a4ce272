"""Scripted expert for the junction world, as one JAX program (a scan over time of the step
vmapped over demos), plus the measurement of the demonstrations' one-step ambiguity and a
figure of it.

The expert is open-loop in time and privileged (it knows the open exit). Phases, in control
steps, the same for every demonstration:

  approach  `approach_steps` steps at constant speed from the start to the junction (the
            speed varies with the start position only: the start noise is the demos' only
            timing noise, and it never changes when anything happens)
  wait      `wait_steps` steps at rest at the junction: the branch state (at the junction,
            velocity zero) is then exactly what a body stopped by a closed exit looks like
  exit      along the open exit at full speed (`exit_speed` x the env's `max_step`) to its end
  hold      at rest at the exit's end

The approach and the wait depend only on the key, never on the type, so the three types'
demonstrations of one key are identical until the departure step (`departure_step`), and at
the step after it they are `max_step` apart in three directions.

Each action is the next observation the expert plans: the target position, and the velocity
that reaching it gives (the env ignores the velocity part). So actions[t] = joints[t + 1]: a
model that predicts the demos' next observation reproduces the demos.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import os
import sys
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs.junction import EXIT_DIRECTIONS, TYPES, JunctionConfig, JunctionEnv

__all__ = ["ExpertConfig", "batched_rollout", "demo_images", "demo_inputs", "departure_step",
           "expert_action", "make_demos", "one_step_ambiguity", "plot_demos", "rollout_demo",
           "summarize"]

# the model's own floor in normalised units (fsrnn_jax.models.ModelConfig.var_floor = 1e-4,
# i.e. std 0.01; fsrnn_jax.train.TrainConfig.input_noise_std = 0.02): the junction's spread is
# measured against the larger
FLOOR_STD = 0.01
INPUT_NOISE_STD = 0.02
# joints normalised like fsrnn_jax.normalize.JointNormalizer (bounds -> [-0.9, 0.9])
_NORM_LO, _NORM_HI = -0.9, 0.9


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    """Phase lengths (control steps) and the exit speed (fraction of the env's max_step)."""

    approach_steps: int = 12
    wait_steps: int = 4
    exit_speed: float = 1.0

    def __post_init__(self):
        for name, low in (("approach_steps", 1), ("wait_steps", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ValueError(f"ExpertConfig.{name} must be an int >= {low}, got {v!r}")
        if not 0 < self.exit_speed <= 1:
            raise ValueError(f"ExpertConfig.exit_speed must be in (0, 1], got {self.exit_speed}")


def departure_step(cfg: ExpertConfig = ExpertConfig()) -> int:
    """The step t whose action leaves the junction: observation t is the branch state (at the
    junction, at rest) and observation t + 1 is on the exit. The first grasped step (arrival,
    state after step t) is `approach_steps - 1`, so the opening's onset comes
    `wait_steps + 1` steps after the grasp."""
    return cfg.approach_steps + cfg.wait_steps


def exit_steps(env: JunctionEnv, cfg: ExpertConfig = ExpertConfig()) -> int:
    """Control steps from the junction to the exit's end at the expert's speed."""
    return int(np.ceil(env.config.arm_length / (cfg.exit_speed * env.config.max_step) - 1e-6))


def _check(env: JunctionEnv, cfg: ExpertConfig) -> None:
    """ValueError unless the approach is within the speed limit from every start."""
    c = env.config
    farthest = abs(c.start_x) + c.start_noise
    if farthest / cfg.approach_steps > c.max_step:
        raise ValueError(f"ExpertConfig.approach_steps={cfg.approach_steps} is too few: the "
                         f"approach ({farthest} m) would exceed max_step={c.max_step} a step")


def _plan_tables(env: JunctionEnv, cfg: ExpertConfig) -> tuple[np.ndarray, np.ndarray]:
    """The plan's profiles as float32 constants, computed in float64 on the host: the fraction
    of the start's offset left after k approach steps [approach_steps + 1] (exactly 0 at the
    end: the body arrives exactly at the junction) and the distance along the exit after k
    exit steps [exit_steps + 1]. Tables, not arithmetic in the program: XLA may rewrite a
    division by a constant as a product with its reciprocal (1 - 12 * (1/12) != 0), and then
    the arrival and the three types' approaches would hang on the compiler's choices."""
    n, m = cfg.approach_steps, exit_steps(env, cfg)
    left = (1.0 - np.arange(n + 1) / n).astype(np.float32)
    left[-1] = 0.0
    along = np.minimum(np.arange(m + 1) * cfg.exit_speed * env.config.max_step,
                       env.config.arm_length).astype(np.float32)
    return left, along


def planned_position(env: JunctionEnv, cfg: ExpertConfig, start: jax.Array,
                     door_type: jax.Array, t: jax.Array) -> jax.Array:
    """Position [2] the expert plans to be at after control step t (t = -1: the start [2])."""
    left, along = _plan_tables(env, cfg)
    approach = start * jnp.asarray(left)[jnp.clip(t + 1, 0, cfg.approach_steps)]
    k = t + 1 - departure_step(cfg)  # exit steps done after step t
    dist = jnp.asarray(along)[jnp.clip(k, 0, len(along) - 1)]
    on_exit = jnp.asarray(EXIT_DIRECTIONS)[door_type] * dist  # a product with 0 or +-1: exact
    return jnp.where(k > 0, on_exit, approach)


def expert_action(env: JunctionEnv, cfg: ExpertConfig, start: jax.Array, door_type: jax.Array,
                  t: jax.Array) -> jax.Array:
    """Action [J=4] at control step t: the planned next observation (position after step t
    and the velocity of getting there from the position after step t - 1, computed as the
    env computes it)."""
    pos = planned_position(env, cfg, start, door_type, t)
    prev = planned_position(env, cfg, start, door_type, t - 1)
    return jnp.concatenate([pos, env.velocity(prev, pos)])


def _key_data(key: jax.Array) -> jax.Array:
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        return jax.random.key_data(key)
    return key


def demo_start(env: JunctionEnv, key: jax.Array, door_type: jax.Array
               ) -> tuple[Any, dict[str, Any]]:
    """(reset env State, episode) of one demonstration key: the key is the reset key (the
    expert draws nothing). The episode holds 'start' [2] and 'reset_key' uint32 [2]."""
    state = env.reset(key, door_type)
    return state, {"start": state.obs["joints"][:2], "reset_key": _key_data(key)}


def demo_step(env: JunctionEnv, cfg: ExpertConfig, episode: dict[str, Any], state: Any,
              t: jax.Array) -> tuple[Any, dict[str, jax.Array]]:
    """Control step t (int32 []) of one demonstration: (next State, the dataset's record of
    step t: joints, actions, opening, grasped, as `rollout_demo` returns them)."""
    action = expert_action(env, cfg, episode["start"], state.info["door_type"], t)
    out = {"joints": state.obs["joints"], "actions": action,
           "opening": state.metrics["opening"], "grasped": state.info["grasped"]}
    return env.step(state, action), out


def rollout_demo(env: JunctionEnv, key: jax.Array, door_type: jax.Array,
                 cfg: ExpertConfig = ExpertConfig(), steps: int | None = None
                 ) -> dict[str, jax.Array]:
    """One demonstration (jit-able; for a batch use `batched_rollout`). T = steps or
    env.config.demo_steps.

    Returns joints [T,J], actions [T,J], opening [T], grasped [T] (all observed/sent at step
    t), success [] (latched at the end), reset_key (raw key data).
    """
    _check(env, cfg)
    steps = env.config.demo_steps if steps is None else steps
    state, episode = demo_start(env, key, door_type)
    final, out = jax.lax.scan(lambda s, t: demo_step(env, cfg, episode, s, t), state,
                              jnp.arange(steps))
    out["success"] = final.metrics["success"]
    out["reset_key"] = episode["reset_key"]
    return out


def demo_inputs(key: jax.Array, per_type: int) -> tuple[jax.Array, jax.Array]:
    """Demo keys [N, 2] and types int32 [N], N = 3 * per_type, type-major.

    Demo i of each type uses the same key (fold_in(key, i)), so the three types share the
    start and the approach: the data are ambiguous until the junction, as in the task.
    """
    if per_type < 1:
        raise ValueError(f"per_type must be >= 1, got {per_type}")
    demo_keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(per_type))
    types = jnp.repeat(jnp.arange(len(TYPES), dtype=jnp.int32), per_type)
    keys = jnp.tile(demo_keys, (len(TYPES),) + (1,) * (demo_keys.ndim - 1))
    return keys, types


def batched_rollout(env: JunctionEnv, cfg: ExpertConfig = ExpertConfig(),
                    steps: int | None = None):
    """`rollout_demo` over a batch: f(keys [N, 2], types [N]) -> its outputs with a leading
    [N]; jit it. One scan over the vmapped step, as the door world's expert."""
    _check(env, cfg)
    steps = env.config.demo_steps if steps is None else steps

    def run(keys, types):
        state, episode = jax.vmap(lambda k, d: demo_start(env, k, d))(keys, types)
        step = jax.vmap(lambda e, s, t: demo_step(env, cfg, e, s, t), (0, 0, None))
        final, out = jax.lax.scan(lambda s, t: step(episode, s, t), state, jnp.arange(steps))
        out = jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, 0, 1), out)  # [N, T, ...]
        out["success"] = final.metrics["success"]
        out["reset_key"] = episode["reset_key"]
        return out

    return run


@functools.lru_cache(maxsize=8)
def _jitted_rollout(env: JunctionEnv, cfg: ExpertConfig, steps: int):
    # one jitted program per (env instance, cfg, steps), kept for the process's further calls
    return jax.jit(batched_rollout(env, cfg, steps))


def make_demos(env: JunctionEnv, key: jax.Array, per_type: int,
               cfg: ExpertConfig = ExpertConfig(), steps: int | None = None
               ) -> dict[str, np.ndarray]:
    """`per_type` demonstrations of every type, all in one jit (see `demo_inputs`).

    Returns numpy arrays, N = 3 * per_type ordered type-major (all left, all straight, all
    right); the door world's layout without images (this world has no camera; `demo_images`
    draws pictures for GIFs):
      joints float32 [N,T,J], actions float32 [N,T,J], opening float32 [N,T],
      grasped bool [N,T], success float32 [N], door_type int32 [N], reset_keys uint32 [N,2].
    """
    keys, types = demo_inputs(key, per_type)
    steps = env.config.demo_steps if steps is None else steps
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    out = jax.device_get(_jitted_rollout(env, cfg, steps)(keys, types))
    out = {k: np.asarray(v) for k, v in out.items()}
    out["reset_keys"] = out.pop("reset_key").astype(np.uint32)
    out["door_type"] = np.asarray(types, np.int32)
    return out


def demo_images(env: JunctionEnv, joints: np.ndarray) -> np.ndarray:
    """Top-down pictures uint8 [..., S, S, 3] of observations joints [..., 4] (e.g. a demo set's
    [N, T, 4]), by `env.render_qpos`; for GIFs and contact sheets, not a model input."""
    joints = np.asarray(joints, np.float32)
    flat = joints.reshape(-1, joints.shape[-1])
    render = jax.jit(jax.vmap(env.render_qpos, in_axes=(0, None)))
    frames = np.asarray(render(jnp.asarray(flat), jnp.zeros((1, 3), jnp.float32)))
    return frames.reshape(joints.shape[:-1] + frames.shape[1:])


def summarize(demos: dict[str, Any]) -> dict[str, float]:
    """Per-type success rate and final opening (mean)."""
    res = {}
    for i, name in enumerate(TYPES):
        sel = demos["door_type"] == i
        res[f"{name}/success"] = float(np.mean(demos["success"][sel]))
        res[f"{name}/final_opening"] = float(np.mean(demos["opening"][sel, -1]))
    return res


# ----------------------------------------------------------------------------- ambiguity

GROUPS = {"position": slice(0, 2), "velocity": slice(2, 4)}


def _normalise(env: JunctionEnv, joints: np.ndarray) -> np.ndarray:
    low, high = env.joint_low, env.joint_high
    return _NORM_LO + (_NORM_HI - _NORM_LO) * (np.asarray(joints, np.float64) - low) / (high - low)


def one_step_ambiguity(env: JunctionEnv, demos: dict[str, Any],
                       cfg: ExpertConfig = ExpertConfig()) -> dict[str, Any]:
    """How ambiguous the demos' next observation is, in the model's normalised units, per group
    of dims (GROUPS: position, velocity).

    At the junction: for each key, the three types' observations at `departure_step` are the
    same and their next observations are not; their spread is the RMS distance of the three
    next observations from their mean (the std of the next position as a point of the group's
    space). Elsewhere: for each type and step, the largest distance between two same-type demos'
    one-step increments x[t+1] - x[t] (what the next observation adds to the current one; demos
    of one type differ only in their start). Junction spread small, elsewhere large: both
    measured conservatively.

    demos: `make_demos`' output (type-major, the same keys in every type).
    Returns {'departure_step': int, 'junction_spread': {group: float [P]} (per key),
    'type_spread': {group: float [P, T-1]} (the spread of the three types' next observations
    where their current ones agree, NaN where they do not), 'same_type_disagreement':
    {group: float [3, T-1]} (per type and step), 'junction_min', 'elsewhere_max' and
    'ratio' {group: float} (min over keys at the junction / max over types and steps
    elsewhere), 'floor_ratio' {group: float} (junction_min / max(FLOOR_STD, INPUT_NOISE_STD))}.
    """
    x = _normalise(env, demos["joints"])  # [N, T, J]
    N, T, _ = x.shape
    K = len(TYPES)
    if N % K or not np.array_equal(demos["door_type"], np.repeat(np.arange(K), N // K)):
        raise ValueError("one_step_ambiguity needs type-major demos (make_demos' layout)")
    P = N // K
    td = departure_step(cfg)
    if not 0 <= td < T - 1:
        raise ValueError(f"departure step {td} is not inside the demos' {T} steps")
    by_type = x.reshape(K, P, T, -1)  # [K, P, T, J]
    inc = np.diff(by_type, axis=2)  # [K, P, T-1, J]
    agree = np.all(np.abs(by_type[:, :, :-1] - by_type[:1, :, :-1]) < 1e-6, axis=(0, 3))  # [P,T-1]
    out: dict[str, Any] = {"departure_step": td, "junction_spread": {}, "type_spread": {},
                           "same_type_disagreement": {}, "junction_min": {},
                           "elsewhere_max": {}, "ratio": {}, "floor_ratio": {}}
    floor = max(FLOOR_STD, INPUT_NOISE_STD)
    for g, sl in GROUPS.items():
        nxt = by_type[:, :, 1:, sl]  # [K, P, T-1, G]
        rms = np.sqrt(np.mean(np.sum((nxt - nxt.mean(0)) ** 2, axis=-1), axis=0))  # [P, T-1]
        out["type_spread"][g] = np.where(agree, rms, np.nan)
        out["junction_spread"][g] = rms[:, td]
        d = inc[:, :, None, :, sl] - inc[:, None, :, :, sl]  # [K, P, P, T-1, G]
        dis = np.sqrt(np.sum(d ** 2, axis=-1)).max(axis=(1, 2))  # [K, T-1]
        out["same_type_disagreement"][g] = dis
        out["junction_min"][g] = float(rms[:, td].min())
        out["elsewhere_max"][g] = float(dis.max())
        out["ratio"][g] = out["junction_min"][g] / max(out["elsewhere_max"][g], 1e-12)
        out["floor_ratio"][g] = out["junction_min"][g] / floor
    return out


def plot_demos(env: JunctionEnv, demos: dict[str, Any], path: str,
               cfg: ExpertConfig = ExpertConfig()) -> str:
    """Figure of a demo set, written to `path` (PNG): the x-y paths per type on the map, and the
    one-step ambiguity over time (`one_step_ambiguity`) against the model's floor. Returns
    path."""
    # a Figure on the Agg canvas, as fsrnn_jax.plots does: pyplot's global state untouched
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    amb = one_step_ambiguity(env, demos, cfg)
    L = env.config.arm_length
    colors = ("tab:blue", "tab:green", "tab:red")
    fig = Figure(figsize=(10, 4.2))
    FigureCanvasAgg(fig)
    ax0, ax1 = fig.subplots(1, 2)
    ax0.plot([-L, 0], [0, 0], color="0.8", lw=8, solid_capstyle="butt", zorder=0)
    for d in EXIT_DIRECTIONS:
        ax0.plot([0, L * d[0]], [0, L * d[1]], color="0.8", lw=8, solid_capstyle="butt",
                 zorder=0)
    P = len(demos["door_type"]) // len(TYPES)
    td = amb["departure_step"]
    for k, name in enumerate(TYPES):
        for i in range(P):
            j = demos["joints"][k * P + i]
            ax0.plot(j[td:, 0], j[td:, 1], "o-", ms=3, lw=1.2, color=colors[k], alpha=0.8,
                     label=name if i == 0 else None)
    for i in range(P):  # shared by the three types of a key until the departure
        j = demos["joints"][i]
        ax0.plot(j[:td + 1, 0], j[:td + 1, 1], "o-", ms=2.5, lw=1, color="k", alpha=0.6,
                 label="approach, shared" if i == 0 else None)
    ax0.plot(demos["joints"][:, 0, 0], demos["joints"][:, 0, 1], "|", color="tab:orange",
             ms=10, label="starts")
    ax0.set_aspect("equal")
    ax0.set(xlabel="x (m)", ylabel="y (m)",
            title=f"{len(demos['door_type'])} demos: paths per open exit")
    ax0.legend(fontsize=7, loc="lower left")

    T1 = demos["joints"].shape[1] - 1
    t = np.arange(T1)
    tiny = 1e-5  # zeros drawn at this floor of the log axis
    for g, ls in (("position", "-"), ("velocity", "--")):
        ts = amb["type_spread"][g]  # NaN after the departure: the current obs differ there
        spread = np.where(np.isnan(ts).all(0), np.nan, np.nanmin(np.nan_to_num(ts, nan=np.inf),
                                                                 axis=0))  # least over keys
        ax1.plot(t, np.maximum(spread, tiny), ls, color="k",
                 marker="o", ms=3, label=f"three types' next-obs spread ({g})")
        ax1.plot(t, np.maximum(amb["same_type_disagreement"][g].max(0), tiny), ls,
                 color="tab:orange", marker=".", ms=3,
                 label=f"same-type one-step disagreement ({g})")
    floor = max(FLOOR_STD, INPUT_NOISE_STD)
    ax1.axhline(floor, color="tab:purple", lw=1, label="input noise std (0.02)")
    ax1.axhline(FLOOR_STD, color="tab:purple", lw=1, ls=":", label="variance floor std (0.01)")
    ax1.axhline(10 * floor, color="tab:purple", lw=1, ls="--", label="10x")
    ax1.axvline(td, color="0.6", lw=1)
    ax1.text(td + 0.3, 2 * tiny, "departure step", fontsize=7, color="0.4")
    ax1.set_yscale("log")
    ax1.set_ylim(tiny / 2, 300)
    r = amb["ratio"]
    ax1.set(xlabel="step t (observation t -> t+1)", ylabel="normalised units",
            title=f"one-step ambiguity (junction / elsewhere: position {r['position']:.0f}x, "
                  f"velocity {r['velocity']:.0f}x)")
    ax1.title.set_fontsize(9)
    ax1.legend(fontsize=6, loc="upper left", ncol=2)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=110)
    return path


def main(argv: list[str] | None = None) -> int:
    """`python -m envs.junction_expert --out FIG.png [--per-type 5] [--seed 0]`: a demo set's
    figure (`plot_demos`) and its ambiguity numbers on stdout."""
    p = argparse.ArgumentParser(prog="python -m envs.junction_expert", description=main.__doc__)
    p.add_argument("--out", required=True, help="PNG path of the figure")
    p.add_argument("--per-type", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    if a.per_type < 1:
        print("error: --per-type must be >= 1", file=sys.stderr)
        return 2
    env = JunctionEnv(JunctionConfig())
    demos = make_demos(env, jax.random.PRNGKey(a.seed), a.per_type)
    amb = one_step_ambiguity(env, demos)
    plot_demos(env, demos, a.out)
    print(f"success {summarize(demos)}")
    for g in GROUPS:
        print(f"{g}: junction spread (min over keys) {amb['junction_min'][g]:.4f}, elsewhere "
              f"max {amb['elsewhere_max'][g]:.5f}, ratio {amb['ratio'][g]:.1f}x, vs floor "
              f"{amb['floor_ratio'][g]:.1f}x")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
