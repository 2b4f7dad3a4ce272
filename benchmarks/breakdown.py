"""Section `breakdown`: where a control step's time goes, at batch 1 and the largest batch.

`bench` times the policy's stages alone (encoder, cell, foresight), each a scan of `steps`
dependent iterations; physics, camera and the full step come from the `physics`, `camera` and
`fused` rows. `derived_rows` lines them up as ms per control step and a share of the fused
fsrnn step at the same batch.
"""
from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from benchmarks import fused, physics, timing, workloads
from benchmarks.config import BenchConfig
from envs.door import DoorEnv
from fsrnn_jax import cae, foresight, models


def encoded_frames(encode: Callable, images: jax.Array, steps: int) -> jax.Array:
    """``steps`` distinct frames (uint8 ``images`` [B, H, W, 3] plus the step index) through
    ``encode(images) -> [B, F]`` in one scan, every feature summed: [B]."""
    def body(acc, t):
        img = (images.astype(jnp.int32) + t).astype(jnp.uint8)
        # every feature in the sum: XLA would drop the work of unread outputs
        return acc + jnp.sum(encode(img), axis=-1), ()
    return jax.lax.scan(body, jnp.zeros(images.shape[0]), jnp.arange(steps))[0]


def stages(spec, steps: int) -> dict[str, Callable]:
    """The policy's stages alone, by row name: each ``fn(params, image, x, carry, key)`` runs
    ``steps`` iterations of its stage (the encoder's on distinct frames, the others'
    dependent; ``params``: ``{'rnn', 'cae'}``, image uint8 ``[B, H, W, 3]``, x ``[B, D]``,
    carry ``models.init_carry``) and returns what they computed, so that none of it is dead
    code."""
    mcfg = spec.model

    def cell_fn(p, s, inp):
        return models.cell(p, mcfg, s, inp)

    def encoder(params, image, x, carry, key):
        return encoded_frames(lambda img: cae.encode(params["cae"], spec.cae, img), image,
                              steps)

    def cell(params, image, x, carry, key):
        def body(c, t):
            s, _ = models.cell(params["rnn"], mcfg, c, x + 1e-3 * t)
            return s, ()
        return jax.lax.scan(body, carry["rnn"], jnp.arange(steps))[0]

    def search(params, image, x, carry, key):
        def body(c, t):
            s, _ = foresight.refine(cell_fn, params["rnn"], c, x, carry["var"],
                                    jax.random.fold_in(key, t), mcfg.foresight,
                                    params["rnn"].get("fmap"))
            return s, ()
        return jax.lax.scan(body, carry["rnn"], jnp.arange(steps))[0]

    fcfg = mcfg.foresight
    return {"encoder (CAE)": encoder, "cell (LSTM + heads)": cell,
            f"foresight (n={fcfg.n}, T={fcfg.horizon})": search}


def bench(cfg: BenchConfig, emit: Callable[[list[dict]], None], steps: int = 10) -> list[dict]:
    """The stage rows at batch 1 and the largest batch."""
    env = DoorEnv(cfg.door)
    spec, params = workloads.random_policy(env, "fsrnn", encoder_dtype=cfg.encoder_dtype)
    mcfg = spec.model
    programs = stages(spec, steps)
    jobs, meta = [], []
    for b in sorted({min(cfg.batches), max(cfg.batches)}):
        state = workloads.reset_batch(env, b)
        args = (params, state.obs["image"], jnp.zeros((b, mcfg.input_dim)),
                models.init_carry(mcfg, (b,)), jax.random.PRNGKey(0))
        for name, fn in programs.items():
            jobs.append(lambda fn=fn, a=args: jax.jit(fn).lower(*a).compile())
            meta.append((name, b, args))
    compiled = timing.compile_all(jobs, cfg.compile_threads)
    rows = []
    for (name, b, args), (program, tc) in zip(meta, compiled, strict=True):
        t = timing.time_compiled(program, args, cfg.reps) / steps
        rows.append(dict(section=f"stage: {name}", batch=b, compile_s=tc, rate=t * 1e3,
                         unit="ms/control step", extra="", ms_per_control_step=t * 1e3))
    emit(rows)
    return rows


def derived_rows(rows: list[dict], batches) -> list[dict]:
    """The stage-by-stage lines at batch 1 and the largest batch, from measured rows."""
    out = []
    by = {(r["section"], r["batch"]): r["ms_per_control_step"]
          for r in rows if "ms_per_control_step" in r}
    cameras = dict.fromkeys(r["section"] for r in rows if r["section"].startswith("camera "))
    for b in sorted({min(batches), max(batches)}):
        full = by.get((fused.label("fsrnn"), b))
        picks = [("physics only (MJX)", physics.LABEL)]
        picks += [(f"camera only ({sec[7:]})", sec) for sec in cameras]
        picks += [(r["section"][7:], r["section"]) for r in rows
                  if r["section"].startswith("stage: ") and r["batch"] == b]
        picks += [("full step (fused fsrnn)", fused.label("fsrnn")),
                  ("full step (fused srnn)", fused.label("srnn"))]
        for name, sec in picks:
            ms = by.get((sec, b))
            if ms is None:
                continue
            share = f"{100 * ms / full:.0f}% of the fused fsrnn step" if full else ""
            out.append(dict(section=f"breakdown: {name}", batch=b, compile_s=0.0, rate=ms,
                            unit="ms/control step", extra=share))
    return out
