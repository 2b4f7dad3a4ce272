"""Section `physics`: MJX physics alone (camera off), batched control steps.

One jitted scan of `cfg.steps` control steps of `DoorEnv.step` vmapped over the batch, under
a fixed joint-space sweep (`workloads.hold_actions`). Rows: physics steps/s (control steps x
substeps), control steps/s and ms per batch control step.
"""
from __future__ import annotations

from collections.abc import Callable

from benchmarks import timing, workloads
from benchmarks.config import BenchConfig, door_config
from envs.door import DoorEnv
from envs.physics import PhysicsConfig

LABEL = "physics (MJX)"


def bench(cfg: BenchConfig, emit: Callable[[list[dict]], None], batches=None,
          physics: PhysicsConfig | None = None, label: str = LABEL) -> list[dict]:
    """Rows for `batches` (default `cfg.batches`); `physics` replaces the door's physics."""
    batches = cfg.batches if batches is None else batches
    env = DoorEnv(door_config(cfg, render=False, physics=physics or cfg.door.physics))
    rollout = workloads.physics_rollout(env, cfg.steps)
    states = [workloads.reset_batch(env, b) for b in batches]
    compiled = timing.compile_all(
        [lambda st=st: rollout.lower(st).compile() for st in states], cfg.compile_threads)
    rows = []
    for b, st, (program, tc) in zip(batches, states, compiled, strict=True):
        t = timing.time_compiled(program, (st,), cfg.reps)
        n_phys = b * cfg.steps * env.config.physics.substeps
        rows.append(dict(section=label, batch=b, compile_s=tc, rate=n_phys / t,
                         unit="physics steps/s",
                         extra=f"{b * cfg.steps / t:,.0f} control steps/s",
                         ms_per_control_step=t / cfg.steps * 1e3))
    emit(rows)
    return rows
