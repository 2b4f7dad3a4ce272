"""Benchmarks: physics, camera, the fused closed loop, latency, training, and MuJoCo C references.

    python -m experiments.bench [--quick] [--sections physics,camera,mjc,fused,latency,train,
                                 ref,breakdown] [--batches 1,64,1024,4096] [--data DIR]
                                [--out BENCHMARKS.md] [--json FILE]

Sections:
  physics    MJX physics only (no camera), batched control steps
  camera     the ray-cast camera alone
  mjc        MuJoCo C mj_step, one thread, the same scene and controls
  fused      the fused closed loop (experiments/evaluate.py's program) for rnn, srnn, fsrnn
  latency    one control step at batch 1, median and p95: the simulated step (policy + camera +
             physics; as it is, and with the state packed into one buffer per dtype at the jit
             boundary) and the policy alone (observation -> action)
  train      seconds per epoch: CAE pre-training and each of the 4 RNNs on the default
             dataset (15 demos generated in-process, or --data DIR)
  ref        the reference a lab would write instead: MuJoCo C stepping the scene in a Python
             loop, the camera by mj_multiRay + the same shading, the jitted policy called once
             per control step
  breakdown  where a control step's time goes (physics, camera, encoder, cell, foresight, full
             step) at batch 1 and the largest batch
Ratios (fused / reference, full loop / physics only, fsrnn / srnn latency) are appended as
rows when their inputs were measured.

Prints one table and writes it (with card, date, versions and the command) into the output
Markdown file under a heading for this device, replacing an earlier table for the same device
kind, so CPU and GPU tables live side by side. Every figure in one table comes from one run.

Timing: each program is compiled ahead of time (``lower().compile()``; one at a time unless
``--compile-threads N``), run once, then run
``reps`` times with ``block_until_ready``; the median wall time is used. Rows are printed (and
written to --json) as they finish, so a run cut short keeps what it measured.
"""
from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import datetime
import json
import os
import platform
import re
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs import camera as camera_lib
from envs import expert as expert_lib
from envs.door import LINALG, SOLVER_LOOPS, DoorConfig, DoorEnv, resolve_linalg
from fsrnn_jax import cae as cae_lib
from fsrnn_jax import api, closed_loop, models
from fsrnn_jax import foresight as fs
from fsrnn_jax import train as train_lib
from fsrnn_jax.normalize import JointNormalizer

SECTIONS = ("physics", "camera", "mjc", "fused", "latency", "train", "ref", "breakdown")


def _median_time(fn, reps: int) -> tuple[float, float]:
    """(compile+first-run seconds, median seconds of ``reps`` further runs)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return first, statistics.median(times)


# Row kinds of the latency section; each row is "<kind> (<model>)".
LATENCY_KINDS = ("control-step latency", "control-step latency, packed state",
                 "policy-only latency")
COMPILE_THREADS = 1  # --compile-threads
BASE_CONFIG = DoorConfig()  # --substep-unroll, --solver-loop, --linalg


def _config(**changes) -> DoorConfig:
    return dataclasses.replace(BASE_CONFIG, **changes)


def _compile_all(jitted_and_args: list) -> list:
    """AOT-compile several (jitted fn, args) pairs; returns [(compiled, seconds)].

    Sequential by default: on the H200 (2026-12-12) compiling in parallel threads made each
    GPU compile take 90-112 s instead of 14-31 s, and the section overran; ``--compile-threads
    N`` compiles N at a time (XLA compiles outside the GIL) to compare total wall times."""
    def one(pair):
        fn, args = pair
        t0 = time.perf_counter()
        c = fn.lower(*args).compile()
        return c, time.perf_counter() - t0

    threads = max(1, min(len(jitted_and_args), COMPILE_THREADS))
    if threads == 1:
        return [one(pair) for pair in jitted_and_args]
    with concurrent.futures.ThreadPoolExecutor(threads) as ex:
        return list(ex.map(one, jitted_and_args))


def _time_compiled(compiled, args, reps: int) -> float:
    """Median seconds of ``reps`` runs of an AOT-compiled program (after one warm-up run)."""
    return _median_time(lambda: compiled(*args), reps)[1]


def _hold_actions(env: DoorEnv, steps: int) -> jnp.ndarray:
    """A smooth joint-space sweep around the start pose [steps, J] (exercises the dynamics)."""
    t = np.arange(steps, dtype=np.float32)[:, None] * env.config.control_dt
    base = np.asarray(env.config.start_pose, np.float32)[None]
    amp = np.array([0.3, 0.2, 0.2, 0.2, 0.0], np.float32)[None]
    return jnp.asarray(base + amp * np.sin(2 * np.pi * 0.5 * t))


def reset_batch(env: DoorEnv, batch: int):
    """``batch`` reset worlds (door types cycling push, pull, slide; fixed keys): the bench's
    and profile_step's starting states."""
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    types = jnp.arange(batch, dtype=jnp.int32) % 3
    return jax.jit(jax.vmap(env.reset))(keys, types)


def physics_rollout(env: DoorEnv, steps: int):
    """jitted ``rollout(states) -> qpos [B, nq]``: ``steps`` control steps of a batch of worlds
    under the ``_hold_actions`` sweep, in one scan (the physics rows' program; also profiled by
    experiments/profile_step.py)."""
    acts = _hold_actions(env, steps)

    @jax.jit
    def rollout(states):
        def body(s, a):
            return jax.vmap(env.step, in_axes=(0, None))(s, a), ()
        return jax.lax.scan(body, states, acts)[0].data.qpos

    return rollout


def bench_physics(batches, steps, reps, config=None, label="physics (MJX)"):
    env = DoorEnv(dataclasses.replace(config or _config(), render=False))
    rollout = physics_rollout(env, steps)
    states = [reset_batch(env, b) for b in batches]
    compiled = _compile_all([(rollout, (st,)) for st in states])
    rows = []
    for b, st, (c, tc) in zip(batches, states, compiled):
        t = _time_compiled(c, (st,), reps)
        n_phys = b * steps * env.config.substeps
        rows.append(dict(section=label, batch=b, compile_s=tc, rate=n_phys / t,
                         unit="physics steps/s", extra=f"{b * steps / t:,.0f} control steps/s",
                         ms_per_control_step=t / steps * 1e3))
    return rows


def bench_camera(batches, reps, image_size, steps=10):
    """Frames/s of the camera alone; ``steps`` frames per call in a scan (the geometry moves
    a little each frame so nothing is hoisted), amortising dispatch like the fused loop.
    Two rows per batch: one cast against every geom (``camera.render``), and the env's
    per-step path (``camera.render_split``: the episode-static geoms' hits come from reset)."""
    env = DoorEnv(_config(image_size=image_size))
    cam = env.config.camera_config

    def program(split: bool):
        @jax.jit
        def render(data, hits):
            def body(acc, t):
                d = data.replace(geom_xpos=data.geom_xpos + 1e-4 * t)
                if split:
                    img = jax.vmap(lambda dd, h: camera_lib.render_split(
                        env.mjx_model, dd, h, cam))(d, hits)
                else:
                    img = jax.vmap(lambda dd: camera_lib.render(env.mjx_model, dd, cam))(d)
                return acc + img[:, 0, 0, 0].astype(jnp.int32), ()
            return jax.lax.scan(body, jnp.zeros(data.qpos.shape[0], jnp.int32),
                                jnp.arange(steps, dtype=jnp.float32))[0]
        return render

    states = [reset_batch(env, b) for b in batches]
    variants = [(f"camera {image_size}x{image_size}", program(False)),
                (f"camera {image_size}x{image_size}, moving geoms (static cast at reset)",
                 program(True))]
    jobs = [(fn, (st.data, st.info["static_hits"])) for _, fn in variants for st in states]
    compiled = iter(_compile_all(jobs))
    rows = []
    for label, _ in variants:
        for b, st in zip(batches, states):
            c, tc = next(compiled)
            t = _time_compiled(c, (st.data, st.info["static_hits"]), reps) / steps
            rows.append(dict(section=label, batch=b, compile_s=tc, rate=b / t, unit="frames/s",
                             extra=f"{t * 1e3:.3f} ms per batch frame",
                             ms_per_control_step=t * 1e3))
    return rows


def bench_mjc(steps):
    """MuJoCo C, single thread, the same scene and controls (serial: batch B costs B times)."""
    env = DoorEnv(_config(render=False))
    m = env.mj_model
    d = env.mujoco_data(jax.tree_util.tree_map(lambda x: x[0], reset_batch(env, 1)).data)
    acts = np.asarray(_hold_actions(env, steps))
    t0 = time.perf_counter()
    for a in acts:
        d.ctrl[:] = a
        for _ in range(env.config.substeps):
            mujoco.mj_step(m, d)
    t = time.perf_counter() - t0
    n = steps * env.config.substeps
    return [dict(section="physics (MuJoCo C mj_step, 1 thread)", batch=1, compile_s=0.0,
                 rate=n / t, unit="physics steps/s", extra=f"{steps / t:,.0f} control steps/s")]


def random_policy(env: DoorEnv, model: str, key=jax.random.PRNGKey(0)):
    """A randomly initialised policy of the default sizes: costs the same as a trained one."""
    cae_cfg = cae_lib.CAEConfig(image_size=env.config.image_size)
    norm = JointNormalizer.from_bounds(env.joint_low, env.joint_high)
    mcfg = models.ModelConfig(model=model, input_dim=norm.dim + cae_cfg.feature_dim,
                              joint_dim=norm.dim)
    k1, k2 = jax.random.split(key)
    spec = closed_loop.PolicySpec(mcfg, cae_cfg, norm)
    return spec, {"rnn": models.init_params(k1, mcfg), "cae": cae_lib.init_params(k2, cae_cfg)}


def bench_fused(batches, steps, reps, image_size, model_names, emit, only_largest=()):
    """All (model, batch) programs are compiled first, then timed one by one.
    Models in ``only_largest`` run at the largest batch only (--quick: fewer compiles)."""
    env = DoorEnv(_config(image_size=image_size))
    jobs, meta = [], []
    for name in model_names:
        spec, params = random_policy(env, name)
        fn = closed_loop.make_evaluator(env, spec, steps)
        for b in (batches[-1:] if name in only_largest else batches):
            keys = jax.random.split(jax.random.PRNGKey(1), b)
            types = jnp.arange(b, dtype=jnp.int32) % 3
            jobs.append((fn, (params, keys, types)))
            meta.append((name, b, fn._place(params, keys, types)[0]))
    compiled = _compile_all(jobs)
    rows = []
    for (name, b, args), (c, tc) in zip(meta, compiled):
        t = _time_compiled(c, args, reps)
        row = dict(section=f"fused closed loop ({name})", batch=b, compile_s=tc,
                   rate=b * steps / t, unit="control steps/s",
                   extra=f"{b / t:,.2f} episodes/s ({steps}-step episodes)",
                   episodes_per_s=b / t, ms_per_control_step=t / steps * 1e3, model=name)
        rows.append(row)
        emit([row])
    return rows


def _latency_ms(step, x, key, n_steps):
    """Per-call wall times (ms) of ``x = step(x, key_i)``, the output fed back as the next
    input, after 3 warm-up calls (the first compiles). Returns (ms [n_steps], warm-up s)."""
    t0 = time.perf_counter()
    for i in range(3):
        x = jax.block_until_ready(step(x, jax.random.fold_in(key, n_steps + i)))
    tc = time.perf_counter() - t0
    times = []
    for i in range(n_steps):
        k = jax.random.fold_in(key, i)
        t0 = time.perf_counter()
        x = jax.block_until_ready(step(x, k))
        times.append(time.perf_counter() - t0)
    return np.asarray(times) * 1e3, tc


def bench_latency(n_steps, image_size, model_names):
    """Batch-1 wall time of one control step called from Python (dispatch + device sync
    included), two ways: the simulated step (policy + camera + physics, as in the fused loop)
    and the policy alone (observation -> action: what a real robot's control loop pays)."""
    env = DoorEnv(_config(image_size=image_size))
    rows = []
    for name in model_names:
        spec, params = random_policy(env, name)

        def sim_body(params, state, carry, key):
            carry, action, _ = closed_loop.policy_step(spec, params, carry, state.obs, key)
            return env.step(state, action), carry

        @jax.jit
        def policy_only(params, obs, carry, key):
            return closed_loop.policy_step(spec, params, carry, obs, key)[:2]

        state = env.reset(jax.random.PRNGKey(0), 0)
        carry = models.init_carry(spec.model)
        action = jnp.zeros(env.action_size)
        sim_step = jax.jit(sim_body)
        # The same step through the public Stepper: the episode (State, carry, model key, t;
        # ~100 leaves) packed into one buffer per dtype; its model keys are fold_in(key, t).
        stepper = closed_loop.make_stepper(env, spec)
        for label, step, x in (
                ("control-step latency", lambda x, k: sim_step(params, *x, k), (state, carry)),
                ("control-step latency, packed state", lambda x, _: stepper.step_state(params, x),
                 stepper.reset(jax.random.PRNGKey(0), 0)),
                ("policy-only latency", lambda x, k: policy_only(params, state.obs, x[0], k),
                 (carry, action))):
            ms, tc = _latency_ms(step, x, jax.random.PRNGKey(2), n_steps)
            rows.append(dict(section=f"{label} ({name})", batch=1, compile_s=tc,
                             rate=float(np.median(ms)), unit="ms median",
                             extra=f"p95 {np.percentile(ms, 95):.3f} ms over {n_steps} steps",
                             model=name))
    return rows


# ----------------------------------------------------------------------------- training

def default_dataset(image_size: int, data_dir: str | None):
    """(images uint8 [N,T,H,W,3], joints [N,T,J], meta) of the default dataset: --data DIR, or
    15 demos generated in-process exactly as `make_demos` does at the default config."""
    if data_dir:
        from fsrnn_jax.dataset import load_dataset
        ds = load_dataset(data_dir)
        return ds.images, ds.joints, ds.meta, f"--data {data_dir}"
    env = DoorEnv(_config(image_size=image_size))
    t0 = time.perf_counter()
    demos = expert_lib.make_demos(env, jax.random.PRNGKey(0), 5)
    meta = {"joint_low": env.joint_low.tolist(), "joint_high": env.joint_high.tolist()}
    return demos["images"], demos["joints"], meta, \
        f"15 demos generated in-process ({time.perf_counter() - t0:.1f} s incl. compile)"


def bench_train(image_size, data_dir, reps, emit):
    images, joints, meta, source = default_dataset(image_size, data_dir)
    N, T_ = joints.shape[:2]
    H = images.shape[2]
    norm = JointNormalizer.from_meta(meta)
    cae_cfg = cae_lib.CAEConfig(image_size=H)
    cae_tcfg = cae_lib.CAETrainConfig()
    flat = jnp.asarray(images.reshape((-1,) + images.shape[2:]))
    params = cae_lib.init_params(jax.random.PRNGKey(0), cae_cfg)
    import optax
    opt = optax.adam(cae_tcfg.lr).init(params)
    t0 = time.perf_counter()
    p, o, loss = cae_lib.train_epoch(params, opt, flat, jax.random.PRNGKey(1), cae_cfg, cae_tcfg)
    jax.block_until_ready(loss)
    tc = time.perf_counter() - t0
    times = []
    for e in range(reps):
        t0 = time.perf_counter()
        p, o, loss = cae_lib.train_epoch(p, o, flat, jax.random.PRNGKey(2 + e), cae_cfg, cae_tcfg)
        jax.block_until_ready(loss)
        times.append(time.perf_counter() - t0)
    t = statistics.median(times)
    rows = [dict(section="train: CAE pre-training", batch=cae_tcfg.batch_size, compile_s=tc - t,
                 rate=t, unit="s/epoch", extra=f"{flat.shape[0]} images {H}x{H}; {source}")]
    emit(rows[-1:])
    x = api.sequences_to_inputs(p, cae_cfg, norm, images, joints)
    tcfg = train_lib.TrainConfig()
    for name in models.MODELS:
        cfg = models.ModelConfig(model=name, input_dim=norm.dim + cae_cfg.feature_dim,
                                 joint_dim=norm.dim)
        st = train_lib.init_train_state(cfg, tcfg)
        mesh = None  # the plain one-device program (sharded training: fsrnn_jax.sharding)
        fn = lambda e: train_lib.train_epoch(st.params, st.opt_state, x,  # noqa: E731
                                             train_lib.epoch_key(tcfg, e), cfg, tcfg, mesh)
        first, t = _median_time(lambda: fn(0)[2]["loss"], reps)
        rows.append(dict(section=f"train: {name} epoch", batch=N, compile_s=first - t, rate=t,
                         unit="s/epoch", extra=f"{N} sequences x {T_} steps, full-batch BPTT"))
        emit(rows[-1:])
    return rows


# ----------------------------------------------------------------------------- reference

def bench_reference(model_names, steps, image_size):
    """MuJoCo C in a Python loop: what one would write without the fused program.

    Per control step: `mj_multiRay` over the camera's rays on C's state, then one jitted call
    (shading + CAE + cell [+ foresight]) for the action, then `substeps` x `mj_step` and the
    grasp rule. One episode; episodes/s = 1 / its wall time (episodes are serial here)."""
    env = DoorEnv(_config(image_size=image_size))
    cfg = env.config
    cam = cfg.camera_config
    m = env.mj_model
    colors, planes = camera_lib.geom_colors(m), camera_lib.plane_geoms(m)
    rows = []
    for name in model_names:
        spec, params = random_policy(env, name)

        @jax.jit
        def policy(params, carry, dist, geomid, joints, key):
            image = camera_lib.shade(dist, geomid, colors, planes, cam)
            carry, action, _ = closed_loop.policy_step(spec, params, carry,
                                                       {"image": image, "joints": joints}, key)
            return carry, action

        d = env.mujoco_data(env.reset(jax.random.PRNGKey(0), 0).data)
        carry = models.init_carry(spec.model)
        key = jax.random.PRNGKey(3)

        def episode(d, carry, n):
            grasped = False
            for t in range(n):
                dist, gid = camera_lib.cast_mujoco(m, d, cam)
                carry, action = policy(params, carry, dist.astype(np.float32), gid,
                                       d.qpos[env.arm_qadr].astype(np.float32),
                                       jax.random.fold_in(key, t))
                grasped = env.step_mujoco(d, np.asarray(action), grasped)
            return carry

        t0 = time.perf_counter()
        episode(d, carry, 2)  # compile + warm-up
        tc = time.perf_counter() - t0
        t0 = time.perf_counter()
        episode(d, carry, steps)
        t = time.perf_counter() - t0
        rows.append(dict(section=f"reference: MuJoCo C loop + jitted policy ({name})", batch=1,
                         compile_s=tc, rate=steps / t, unit="control steps/s",
                         extra=f"{1 / t:,.3f} episodes/s ({steps}-step episodes, serial)",
                         episodes_per_s=1 / t, ms_per_control_step=t / steps * 1e3, model=name))
    return rows


# ----------------------------------------------------------------------------- breakdown

def bench_stages(batches, reps, image_size, steps=10):
    """Per-control-step time of the policy's stages alone (encoder, cell, foresight), each as a
    scan of ``steps`` dependent iterations at batch b; physics, camera and full step come from
    the physics, camera and fused sections."""
    env = DoorEnv(_config(image_size=image_size))
    spec, params = random_policy(env, "fsrnn")
    mcfg = spec.model
    cell_fn = lambda p, s, inp: models.cell(p, mcfg, s, inp)  # noqa: E731

    def stage_encoder(params, image, x, carry, key):
        def body(acc, t):
            img = (image.astype(jnp.int32) + t).astype(jnp.uint8)
            return acc + cae_lib.encode(params["cae"], spec.cae, img)[:, 0], ()
        return jax.lax.scan(body, jnp.zeros(image.shape[0]), jnp.arange(steps))[0]

    def stage_cell(params, image, x, carry, key):
        def body(c, t):
            s, (mean, var) = models.cell(params["rnn"], mcfg, c, x + 1e-3 * t)
            return s, ()
        return jax.lax.scan(body, carry["rnn"], jnp.arange(steps))[0]

    def stage_foresight(params, image, x, carry, key):
        def body(c, t):
            s, _ = fs.refine(cell_fn, params["rnn"], c, x, carry["var"],
                             jax.random.fold_in(key, t), mcfg.foresight)
            return s, ()
        return jax.lax.scan(body, carry["rnn"], jnp.arange(steps))[0]

    stages = {"encoder (CAE)": stage_encoder, "cell (LSTM + heads)": stage_cell,
              f"foresight (n={mcfg.foresight.n}, T={mcfg.foresight.horizon})": stage_foresight}
    jobs, meta = [], []
    for b in batches:
        state = reset_batch(env, b)
        image = state.obs["image"]
        x = jnp.zeros((b, mcfg.input_dim))
        carry = models.init_carry(mcfg, (b,))
        args = (params, image, x, carry, jax.random.PRNGKey(0))
        for label, fn in stages.items():
            jobs.append((jax.jit(fn), args))
            meta.append((label, b, args))
    compiled = _compile_all(jobs)
    rows = []
    for (label, b, args), (c, tc) in zip(meta, compiled):
        t = _time_compiled(c, args, reps) / steps
        rows.append(dict(section=f"stage: {label}", batch=b, compile_s=tc, rate=t * 1e3,
                         unit="ms/control step", extra="", ms_per_control_step=t * 1e3))
    return rows


def breakdown_rows(rows, batches):
    """The stage-by-stage table at batch 1 and the largest batch, from measured rows."""
    out = []
    by = {}
    for r in rows:
        if "ms_per_control_step" in r:
            by[(r["section"], r["batch"])] = r["ms_per_control_step"]
    for b in sorted({min(batches), max(batches)}):
        full = by.get(("fused closed loop (fsrnn)", b))
        picks = [("physics only (MJX)", "physics (MJX)")]
        picks += [(f"camera only ({sec[7:]})", sec) for sec in
                  dict.fromkeys(r["section"] for r in rows if r["section"].startswith("camera "))]
        picks += [(r["section"][7:], r["section"]) for r in rows
                  if r["section"].startswith("stage: ") and r["batch"] == b]
        picks += [("full step (fused fsrnn)", "fused closed loop (fsrnn)"),
                  ("full step (fused srnn)", "fused closed loop (srnn)")]
        for label, sec in picks:
            ms = by.get((sec, b))
            if ms is None:
                continue
            share = f"{100 * ms / full:.0f}% of the fused fsrnn step" if full else ""
            out.append(dict(section=f"breakdown: {label}", batch=b, compile_s=0.0, rate=ms,
                            unit="ms/control step", extra=share))
    return out


def ratio_rows(rows):
    """fused / reference episodes/s per batch, full loop / physics only at the largest batch
    <= 1024, fsrnn / srnn latency."""
    out = []
    ref = {r["model"]: r["episodes_per_s"] for r in rows if r["section"].startswith("reference")}
    for r in rows:
        if r["section"].startswith("fused closed loop") and r.get("model") in ref:
            x = r["episodes_per_s"] / ref[r["model"]]
            out.append(dict(section=f"ratio: fused / reference episodes/s ({r['model']})",
                            batch=r["batch"], compile_s=0.0, rate=x, unit="x",
                            extra="target >= 100x (GPU)"))
    phys = {r["batch"]: r["ms_per_control_step"] for r in rows if r["section"] == "physics (MJX)"}
    for model in ("fsrnn", "srnn", "rnn"):
        full = {r["batch"]: r["ms_per_control_step"] for r in rows
                if r["section"] == f"fused closed loop ({model})"}
        common = sorted(b for b in set(phys) & set(full) if b <= 1024)
        if common:
            b = common[-1]
            out.append(dict(section=f"ratio: full loop ({model}) / physics-only steps/s",
                            batch=b, compile_s=0.0, rate=100 * phys[b] / full[b], unit="%",
                            extra="target >= 25% at batch 1024 (GPU)"))
    for kind in LATENCY_KINDS:
        lat = {r["model"]: r["rate"] for r in rows
               if "model" in r and r["section"] == f"{kind} ({r['model']})"}
        if "fsrnn" in lat and "srnn" in lat:
            out.append(dict(section=f"ratio: fsrnn / srnn {kind} (batch 1)", batch=1,
                            compile_s=0.0, rate=lat["fsrnn"] / lat["srnn"], unit="x",
                            extra=f"target <= 1.5x and fsrnn <= 2 ms (GPU); fsrnn "
                                  f"{lat['fsrnn']:.3f} ms"))
    return out


def with_derived_rows(rows):
    """``rows`` plus the breakdown and ratio rows a run cut short did not reach (they only
    combine measured rows)."""
    have = {r["section"].split(":")[0] for r in rows}
    batches = sorted({r["batch"] for r in rows if r["section"].startswith("fused closed loop")})
    out = list(rows)
    if "breakdown" not in have and batches:
        out += breakdown_rows(out, batches)
    if "ratio" not in have:
        out += ratio_rows(out)
    return out


def merge_runs(saved: list[dict]) -> tuple[list[dict], dict]:
    """One table from several runs' JSONs ({"meta", "rows"}, oldest first): a later run's row
    replaces an earlier one of the same (section, batch); breakdown and ratio rows are derived
    again from the merged rows; the notes say which run gave which sections."""
    devices = {run["meta"]["device"] for run in saved}
    if len(devices) > 1:  # absolute times are only comparable on one kind of card
        raise ValueError(f"merge_runs: runs from different devices {sorted(devices)}; render "
                         "them one by one (each device kind has its own table)")
    merged: dict[tuple[str, int], dict] = {}
    notes = []
    for i, run in enumerate(saved, 1):
        measured = [r for r in run["rows"]
                    if not r["section"].startswith(("breakdown:", "ratio:"))]
        for r in measured:
            merged[(r["section"], r["batch"])] = dict(r, run=i)
        m = run["meta"]
        notes.append(f"run {i}: {m['device']}, {m['date']}, `{m['command']}` ({m['versions']})")
        notes += [f"(run {i}) {n}" for n in m["notes"]]
    for i in range(1, len(saved) + 1):
        secs = sorted({re.sub(r" \(.*", "", r["section"]) for r in merged.values()
                       if r["run"] == i})
        notes.append(f"rows of run {i}: {', '.join(secs) if secs else 'none (all replaced)'}")
    rows = [{k: v for k, v in r.items() if k != "run"} for r in merged.values()]
    meta = dict(saved[-1]["meta"])
    meta["command"] = " + ".join(f"run {i}" for i in range(1, len(saved) + 1))
    meta["notes"] = [f"merged from {len(saved)} runs (`--from-json`, later rows replace "
                     "earlier ones of the same section and batch; breakdown and ratio rows "
                     "derived from the merged rows, so they may combine runs)"] + notes
    return with_derived_rows(rows), meta


def device_description() -> str:
    dev = jax.devices()[0]
    kind = getattr(dev, "device_kind", dev.platform)
    if dev.platform == "cpu":
        return f"CPU ({os.cpu_count()} cores, {platform.processor() or platform.machine()})"
    return f"{kind} x{jax.device_count()}"


def format_table(rows) -> str:
    lines = ["| section | batch | rate | unit | detail | compile s |",
             "| --- | ---: | ---: | --- | --- | ---: |"]
    for r in rows:
        u = r["unit"]
        if u.startswith("ms") or u == "s/epoch":
            rate = f"{r['rate']:,.3f}"
        elif u in ("x", "%"):
            rate = f"{r['rate']:,.1f}" if r["rate"] >= 10 else f"{r['rate']:,.2f}"
        else:
            rate = f"{r['rate']:,.0f}"
        lines.append(f"| {r['section']} | {r['batch']} | {rate} | {r['unit']} | {r['extra']} "
                     f"| {r['compile_s']:.1f} |")
    return "\n".join(lines)


def run_meta(command: str, notes: list[str]) -> dict:
    """Where and how a table was measured (stored beside the rows)."""
    return {"device": device_description(), "platform": jax.devices()[0].platform,
            "date": datetime.date.today().isoformat(), "command": command,
            "versions": f"jax {jax.__version__}, mujoco {mujoco.__version__}, "
                        f"python {platform.python_version()}",
            "notes": notes}


def write_markdown(path: str, rows, meta: dict):
    """Insert or replace this device's section in BENCHMARKS.md (other sections kept)."""
    body = "\n".join([
        f"## {meta['platform'].upper()}: {meta['device']}", "",
        f"- date: {meta['date']}",
        f"- command: `{meta['command']}`",
        f"- {meta['versions']}",
        *[f"- {n}" for n in meta["notes"]], "",
        format_table(rows), ""])
    text = open(path).read() if os.path.exists(path) else "# Benchmarks\n"
    # One section per device kind, so tables of different cards live side by side.
    slug = re.sub(r"[^a-z0-9]+", "-", meta["device"].lower()).strip("-")
    marker = f"<!-- bench:{meta['platform']}:{slug} -->"
    block = f"{marker}\n{body}{marker}\n"
    pattern = re.compile(re.escape(marker) + ".*?" + re.escape(marker) + "\n", re.S)
    text = pattern.sub(lambda _: block, text) if pattern.search(text) else text + "\n" + block
    with open(path + ".tmp", "w") as f:
        f.write(text)
    os.replace(path + ".tmp", path)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--quick", action="store_true", help="small batches and short rollouts (CPU)")
    p.add_argument("--sections", default=",".join(SECTIONS))
    p.add_argument("--batches", default=None, help="comma-separated batch sizes")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--data", default=None, help="dataset dir for the train section (default: "
                   "15 demos generated in-process)")
    p.add_argument("--out", default="BENCHMARKS.md")
    p.add_argument("--cache", default=".jax_cache", help="persistent compilation cache dir "
                   "('' disables); reruns on the same machine skip most compiles")
    p.add_argument("--note", action="append", default=[], help="extra line for the table's notes "
                   "(also with --from-json: what the saved runs' own notes cannot say)")
    p.add_argument("--from-json", action="append", default=[], help="only render a JSON written "
                   "by an earlier run (e.g. on the GPU machine) into --out, measuring nothing; "
                   "repeat to merge runs (later rows replace earlier ones)")
    p.add_argument("--json", default=None, help="also write the rows as JSON here (updated "
                   "after every row, so a run cut short keeps what it measured)")
    p.add_argument("--compile-threads", type=int, default=1, help="programs compiled at a "
                   "time (default 1: sequential)")
    p.add_argument("--substeps", type=int, default=DoorConfig.substeps, help="DoorConfig."
                   "substeps for every section (fewer: a coarser timestep, other dynamics)")
    p.add_argument("--substep-unroll", type=int, default=1, help="DoorConfig.substep_unroll "
                   "for every section (same physics, fewer loop trips)")
    p.add_argument("--solver-loop", default="while", choices=SOLVER_LOOPS,
                   help="DoorConfig.solver_loop for every section ('fixed': the solver's "
                   "convergence loop as a fixed-trip loop, same results)")
    p.add_argument("--linalg", default="auto", choices=LINALG,
                   help="DoorConfig.linalg for every section ('unrolled': the physics' small "
                   "factorisations written out for XLA to fuse)")
    args = p.parse_args(argv)
    if args.substep_unroll < 1 or args.substeps < 1:
        p.error("--substeps and --substep-unroll must be >= 1")
    global COMPILE_THREADS, BASE_CONFIG
    COMPILE_THREADS = args.compile_threads
    BASE_CONFIG = DoorConfig(substeps=args.substeps, substep_unroll=args.substep_unroll,
                             solver_loop=args.solver_loop, linalg=args.linalg)
    if args.from_json:
        saved = []
        for path in args.from_json:
            with open(path) as f:
                saved.append(json.load(f))
        if len(saved) > 1:
            derived, meta = merge_runs(saved)
        else:
            rows, meta = saved[0]["rows"], saved[0]["meta"]
            derived = with_derived_rows(rows)
            if len(derived) > len(rows):
                meta["notes"].append("breakdown and ratio rows derived (--from-json) from the "
                                     "rows this run measured before it was cut short")
        meta["notes"] += args.note
        write_markdown(args.out, derived, meta)
        print(format_table(derived))
        return
    if args.cache:
        jax.config.update("jax_compilation_cache_dir", os.path.abspath(args.cache))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    sections = args.sections.split(",")
    unknown = set(sections) - set(SECTIONS)
    if unknown:
        p.error(f"unknown sections {sorted(unknown)}; choose from {SECTIONS}")
    gpu = jax.devices()[0].platform != "cpu"
    if args.batches:
        batches = [int(b) for b in args.batches.split(",")]
    elif args.quick:
        batches = [1, 16]
    else:
        batches = [1, 64, 1024, 4096] if gpu else [1, 64, 1024]
    steps = 20 if args.quick else 100
    reps = 2 if args.quick else 3
    cfg = BASE_CONFIG
    eval_steps = 20 if args.quick else cfg.eval_steps
    rows = []
    t_start = time.perf_counter()
    command = "python -m experiments.bench " + " ".join(argv if argv is not None else sys.argv[1:])
    notes = [f"physics rollouts: {steps} control steps x {cfg.substeps} substeps (solver "
             f"iterations {cfg.solver_iterations}, ls_iterations {cfg.ls_iterations}, substep "
             f"unroll {cfg.substep_unroll}, solver loop {cfg.solver_loop}, linalg "
             f"{resolve_linalg(cfg.linalg)}); "
             f"median of {reps} runs after an AOT compile and a warm-up run",
             f"fused closed loop: randomly initialised default-size policies (cost does not "
             f"depend on the weights), {eval_steps}-step episodes",
             "ms/control step rows are per batch step (the whole batch advances one control "
             "step); breakdown shares are relative to the fused fsrnn step at the same batch",
             "MuJoCo C rows: this host's CPU, single thread; the reference loop calls the "
             "policy on the default JAX device"]
    if not gpu:
        notes.append("CPU figures on a shared machine: noisy; compare rows of one run only")
    notes += args.note
    meta = run_meta(command.strip(), notes)

    def emit(new_rows):
        rows.extend(new_rows)
        for r in new_rows:
            print(format_table([r]).splitlines()[-1], flush=True)
        if args.json:
            meta["wall_s"] = round(time.perf_counter() - t_start, 1)
            with open(args.json, "w") as f:
                json.dump({"meta": meta, "rows": rows}, f, indent=1)

    print(format_table([]), flush=True)
    if "physics" in sections:
        emit(bench_physics(batches, steps, reps))
        if "breakdown" in sections:  # the pre-change solver budget, for the notes
            emit(bench_physics(batches[:1] + batches[-1:], steps, reps,
                              dataclasses.replace(cfg, solver_iterations=100, ls_iterations=50),
                              label="physics (MJX, MuJoCo default solver 100/50)"))
    if "camera" in sections:
        emit(bench_camera(batches, reps, args.image_size))
    if "mjc" in sections:
        emit(bench_mjc(steps))
    if "fused" in sections:
        bench_fused(batches, eval_steps, reps, args.image_size, ("rnn", "srnn", "fsrnn"), emit,
                    only_largest=("rnn", "srnn") if args.quick else ())
    if "latency" in sections:
        emit(bench_latency(30 if args.quick else 100, args.image_size, ("srnn", "fsrnn")))
    if "ref" in sections:
        emit(bench_reference(("srnn", "fsrnn"), eval_steps, args.image_size))
    if "breakdown" in sections:
        emit(bench_stages(sorted({min(batches), max(batches)}), reps, args.image_size))
        emit(breakdown_rows(rows, batches))
    if "train" in sections:
        bench_train(args.image_size, args.data, 1 if args.quick else 2, emit)
    emit(ratio_rows(rows))
    meta["wall_s"] = round(time.perf_counter() - t_start, 1)
    meta["notes"].append(f"whole run: {meta['wall_s']:.0f} s")
    print(format_table(rows))
    write_markdown(args.out, rows, meta)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"meta": meta, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
