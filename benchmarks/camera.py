"""Section `camera`: the ray-cast camera alone, frames/s.

`steps` frames per call in a scan (the geometry moves a little each frame so nothing is
hoisted), amortising dispatch like the fused loop. Rows per batch: one cast against every
geom (`camera.render`, the configured caster), and the env's per-step path
(`camera.render_split`: the episode-static geoms' hits come from reset) once per caster in
`camera.CASTERS` (labelled by the caster unless it is mjx.ray), all by the configured shading
(labelled unless it is XLA's).
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp

from benchmarks import timing, workloads
from benchmarks.config import BenchConfig
from envs import camera as camera_lib
from envs.door import DoorEnv


def program(env: DoorEnv, split: bool, steps: int, caster: str):
    """jitted ``render(data [B], hits [B]) -> int32 [B]``: `steps` frames of every episode by
    `caster`, the per-step path (`render_split`, `hits` the static geoms' from reset) if
    `split`, else one cast against every geom; returns a checksum so nothing is dead code."""
    cam = dataclasses.replace(env.config.camera_config, caster=caster)

    @jax.jit
    def render(data, hits):
        def body(acc, t):
            d = data.replace(geom_xpos=data.geom_xpos + 1e-4 * t)
            if split:
                img = jax.vmap(lambda dd, h: camera_lib.render_split(
                    env.mjx_model, dd, h, cam))(d, hits)
            else:
                img = jax.vmap(lambda dd: camera_lib.render(env.mjx_model, dd, cam))(d)
            # every pixel in the checksum: XLA would drop the shading of unread pixels
            return acc + jnp.sum(img, axis=(1, 2, 3), dtype=jnp.int32), ()
        return jax.lax.scan(body, jnp.zeros(data.qpos.shape[0], jnp.int32),
                            jnp.arange(steps, dtype=jnp.float32))[0]

    return render


def bench(cfg: BenchConfig, emit: Callable[[list[dict]], None], steps: int = 10) -> list[dict]:
    env = DoorEnv(cfg.door)
    size = cfg.door.image_size
    states = [workloads.reset_batch(env, b) for b in cfg.batches]

    shader = "" if cfg.door.camera.shader == "xla" else f", {cfg.door.camera.shader} shader"

    def named(caster):
        return ("" if caster == "mjx" else f", {caster} caster") + shader

    own = cfg.door.camera.caster
    variants = [(f"camera {size}x{size}{named(own)}", program(env, False, steps, own))]
    variants += [(f"camera {size}x{size}, moving geoms (static cast at reset){named(c)}",
                  program(env, True, steps, c)) for c in camera_lib.CASTERS]
    args = [(st.data, st.info["static_hits"]) for st in states]
    jobs = [lambda fn=fn, a=a: fn.lower(*a).compile() for _, fn in variants for a in args]
    compiled = iter(timing.compile_all(jobs, cfg.compile_threads))
    rows = []
    for label, _ in variants:
        for b, a in zip(cfg.batches, args, strict=True):
            fn, tc = next(compiled)
            t = timing.time_compiled(fn, a, cfg.reps) / steps
            rows.append(dict(section=label, batch=b, compile_s=tc, rate=b / t, unit="frames/s",
                             extra=f"{t * 1e3:.3f} ms per batch frame",
                             ms_per_control_step=t * 1e3))
    emit(rows)
    return rows
