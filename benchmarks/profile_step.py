"""Where a control step's wall time goes on the device: kernels, host round trips, gaps.

Runs one of these programs under the JAX profiler and reads the trace back with
`jax.profiler.ProfileData`:
- `--target physics` (default): the benchmark's physics rollout, `steps` control steps of the
  door scene in one jitted scan, camera off;
- `--target replay`: physics alone (camera off) stepping the actions `--model` takes in the
  fused target's episodes, from the same start states: the physics share of those steps
  (the physics rows step a fixed sweep instead, and the solver's work depends on the
  motion);
- `--target fused`: the fused closed loop (camera + encoder + cell + foresight + physics) of a
  randomly initialised `--model`, `steps` control steps in one scan;
- `--target stepper`: the same control step called `steps` times from Python through
  `closed_loop.make_stepper` (packed state), each call synchronised: the benchmark's
  "control-step latency, packed state" row. Against `fused` at batch 1 it says whether the
  per-call step's extra time is kernels or host gaps;
- `--target camera`: the env's per-step camera alone (`camera.render_split`, the camera
  section's program), `steps` frames: which kernels a frame's cast and shading take;
- `--target encoder`: the CAE encoder alone on the reset batch's images (the breakdown
  section's encoder stage), `steps` frames: which kernels its convolutions take.
`--caster` and `--shader` pick the camera's ray caster (`envs.camera.CASTERS`) and shading
(`envs.camera.SHADERS`) of the targets that render (`RENDERING`), and of the episodes whose
actions `replay` steps.
Per control step it reports the wall time, the number of device kernels and of device-to-host
copies (each data-dependent while-loop trip copies its predicate to the host), the time the
device was busy (union of kernel intervals) and so the time it sat idle between launches
(wall less busy: the wall is the median of 5 runs without the profiler, busy from the traced
runs, so an idle of a few hundredths of a millisecond below zero is the profiler's overhead). When
busy << wall the step waits on the host (launch gaps, loop predicates) and the levers are CUDA
graphs and loops without host round trips; when busy ~ wall (BENCHMARKS.md) only fewer or
cheaper kernels help.

    python -m benchmarks.profile_step [--target physics|replay|fused|stepper|camera|encoder]
        [--model fsrnn] [--batch 1] [--steps 20] [--solver-loop fixed] [--linalg unrolled]
        [--substep-unroll N] [--substeps N] [--caster CASTER] [--shader SHADER]
        [--jsonl FILE] [--trace-dir DIR]
    python -m benchmarks.profile_step --table FILE.jsonl [FILE2.jsonl ...] [--out BENCHMARKS.md]

XLA_FLAGS from the environment apply, so the same command A/Bs command-buffer flags. On a CPU
there is no device plane in the trace; the script says so and reports the wall time only.
"""
from __future__ import annotations

from fsrnn_jax import cli  # noqa: F401  first: the precision policy (fsrnn_jax/precision.py)

# isort: split
import collections
import dataclasses
import glob
import os
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import breakdown, report, workloads
from benchmarks import camera as camera_bench
from envs.camera import CASTERS, SHADERS, CameraConfig
from envs.door import DoorConfig, DoorEnv, batched_rollout_actions
from envs.physics import LINALG, SOLVER_LOOPS, PhysicsConfig
from fsrnn_jax import closed_loop, jsonl, models

TARGETS = ("physics", "replay", "fused", "stepper", "camera", "encoder")
RENDERING = ("fused", "stepper", "camera", "encoder")  # the targets that need camera images
# the targets whose program or inputs the camera decides (replay: the actions it steps)
CAMERA_TARGETS = RENDERING + ("replay",)


def _union_ns(intervals: list[tuple[float, float]]) -> float:
    """Total length of the union of [start, end) intervals."""
    total, end = 0.0, -np.inf
    for s, e in sorted(intervals):
        if e <= end:
            continue
        total += e - max(s, end)
        end = e
    return total


def device_events(xplane_path: str) -> list[tuple[str, float, float]]:
    """(name, start_ns, duration_ns) of every event on the GPU planes' stream lines."""
    from jax.profiler import ProfileData
    out = []
    for plane in ProfileData.from_file(xplane_path).planes:
        if not plane.name.startswith("/device:GPU"):
            continue
        for line in plane.lines:
            if not line.name.startswith("Stream"):
                continue
            out.extend((e.name, e.start_ns, e.duration_ns) for e in line.events)
    return out


def _is_d2h(name: str) -> bool:
    low = name.lower()  # CUPTI spells it "MemcpyDtoH", "Memcpy D2H" or "Device -> Pinned"
    return "dtoh" in low or "d2h" in low or "device -> p" in low


def summarize(events: list[tuple[str, float, float]], calls: int, steps: int,
              top: int = 8) -> dict:
    """Per-control-step counts and times from `calls` profiled rollouts of `steps` steps."""
    n = calls * steps
    copies, kernels = [], []
    for e in events:
        low = e[0].lower()
        (copies if "memcpy" in low or "memset" in low else kernels).append(e)
    d2h = [e for e in copies if _is_d2h(e[0])]
    by_name = collections.Counter()
    count = collections.Counter()
    for name, _, dur in kernels:
        by_name[name] += dur
        count[name] += 1
    busy = _union_ns([(s, s + d) for _, s, d in events])
    return dict(
        kernels_per_step=len(kernels) / n, d2h_copies_per_step=len(d2h) / n,
        copies_per_step=len(copies) / n, busy_ms_per_step=busy / n / 1e6,
        top_kernels=[dict(name=k[:80], ms_per_step=v / n / 1e6, per_step=count[k] / n)
                     for k, v in by_name.most_common(top)])


def policy_actions(env: DoorEnv, spec, params, keys, types, steps: int) -> jax.Array:
    """The actions [B, steps, J] of the fused closed loop's episodes (``keys`` [B, 2],
    ``types`` [B]) on a rendering copy of ``env``: what ``--target replay`` steps."""
    seeing = DoorEnv(dataclasses.replace(env.config, render=True))
    return closed_loop.make_evaluator(seeing, spec, steps, devices=1)(params, keys,
                                                                       types)["action"]


def replay_rollout(env: DoorEnv):
    """jitted ``rollout(keys [B, 2], types [B], actions [B, T, J]) -> qpos [B, nq]``: each
    episode's start state (``episode_start``'s env half) stepped through its actions by
    ``batched_rollout_actions`` (its unused per-step records are dead code under jit)."""
    replay = batched_rollout_actions(env)
    return jax.jit(lambda keys, d, a: replay(
        jax.vmap(lambda k: closed_loop.split_episode_key(k)[0])(keys), d, a)["final_qpos"])


def program(target: str, env: DoorEnv, batch: int, steps: int, model: str):
    """(run, compile_s): ``run()`` executes ``steps`` control steps of ``target`` (module
    docstring) and blocks until the device is done; compile_s is the AOT compile (physics,
    camera, encoder, fused, replay: the latter after running the fused loop once for its
    actions) or the first call (stepper)."""
    t0 = time.perf_counter()
    if target == "physics":
        states = workloads.reset_batch(env, batch)
        compiled = workloads.physics_rollout(env, steps).lower(states).compile()
        return (lambda: jax.block_until_ready(compiled(states))), time.perf_counter() - t0
    if target == "camera":
        states = workloads.reset_batch(env, batch)
        args = (states.data, states.info["static_hits"])
        t0 = time.perf_counter()
        compiled = camera_bench.program(env, True, steps, env.config.camera_config.caster
                                        ).lower(*args).compile()
        return (lambda: jax.block_until_ready(compiled(*args))), time.perf_counter() - t0
    spec, params = workloads.random_policy(env, model)
    if target == "encoder":
        images = workloads.reset_batch(env, batch).obs["image"]
        args = (params, images, jnp.zeros((batch, spec.model.input_dim)),
                models.init_carry(spec.model, (batch,)), jax.random.PRNGKey(0))
        t0 = time.perf_counter()
        compiled = jax.jit(breakdown.stages(spec, steps)["encoder (CAE)"]).lower(*args).compile()
        return (lambda: jax.block_until_ready(compiled(*args))), time.perf_counter() - t0
    keys, types = workloads.episode_inputs(batch)
    if target == "replay":
        args = (keys, types, policy_actions(env, spec, params, keys, types, steps))
        t0 = time.perf_counter()
        compiled = replay_rollout(env).lower(*args).compile()
        return (lambda: jax.block_until_ready(compiled(*args))), time.perf_counter() - t0
    if target == "fused":
        fn = closed_loop.make_evaluator(env, spec, steps, devices=1).compile(params, keys, types)
        return (lambda: jax.block_until_ready(fn(params, keys, types))), time.perf_counter() - t0
    if batch != 1:
        raise ValueError(f"--target stepper runs one episode: --batch must be 1, got {batch}")
    stepper = closed_loop.make_stepper(env, spec)
    x0 = stepper.reset(keys[0], types[0])  # the fused target's first episode
    jax.block_until_ready(stepper.step_state(params, x0))

    def run():  # the latency row's loop, one synchronised call per control step; every run
        x = x0  # replays the same first `steps` steps, as the fused target does (the cost of
        for _ in range(steps):  # a step changes along an episode)
            x = jax.block_until_ready(stepper.step_state(params, x))
    return run, time.perf_counter() - t0


def markdown_table(results: list[dict]) -> str:
    """One row per profiled variant (as written by --jsonl)."""
    head = ("| device | target | batch | substeps | solver loop | linalg | substep unroll | "
            "XLA_FLAGS | compile s | wall ms/ctrl step | kernels/step | D2H copies/step | "
            "busy ms | idle ms |")
    lines = [head, "| " + " | ".join(["---"] * (head.count("|") - 1)) + " |"]
    def num(r, k, f):
        return f.format(r[k]) if k in r else "n/a"

    for r in results:
        target = " ".join(filter(None, (r.get("target", "physics"), r.get("model"))))
        if r.get("caster") not in (None, "mjx"):
            target += f" ({r['caster']} caster)"
        if r.get("shader") not in (None, "xla"):
            target += f" ({r['shader']} shader)"
        lines.append(
            f"| {r['device']} | {target} | {r['batch']} | {r.get('substeps', 10)} "
            f"| {r['solver_loop']} | {r.get('linalg', 'library')} | {r['substep_unroll']} "
            f"| {r['xla_flags'].replace('--xla_gpu_', '') or '-'} "
            f"| {r['compile_s']:.0f} | {r['wall_ms_per_step']:.3f} "
            f"| {num(r, 'kernels_per_step', '{:.0f}')} | {num(r, 'd2h_copies_per_step', '{:.1f}')} "
            f"| {num(r, 'busy_ms_per_step', '{:.3f}')} | {num(r, 'idle_ms_per_step', '{:.3f}')} |")
    return "\n".join(lines)


def main(argv=None):
    p = cli.parser(__doc__, prog="python -m benchmarks.profile_step")
    p.add_argument("--target", default="physics", choices=TARGETS)
    p.add_argument("--model", default="fsrnn", choices=("rnn", "noise_rnn", "srnn", "fsrnn"),
                   help="policy of the fused, stepper and replay targets (random weights)")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--steps", type=int, default=20, help="control steps per rollout")
    p.add_argument("--calls", type=int, default=3, help="profiled rollouts")
    phys = PhysicsConfig()
    p.add_argument("--solver-loop", default=phys.solver_loop, choices=SOLVER_LOOPS)
    p.add_argument("--linalg", default=phys.linalg, choices=LINALG)
    p.add_argument("--substep-unroll", type=int, default=phys.substep_unroll)
    p.add_argument("--substeps", type=int, default=phys.substeps)
    p.add_argument("--caster", default=CameraConfig.caster, choices=CASTERS,
                   help="the camera's ray caster (fused, stepper, camera and encoder "
                   "targets, and the episodes whose actions replay steps)")
    p.add_argument("--shader", default=CameraConfig.shader, choices=SHADERS,
                   help="the camera's shading (the same targets)")
    p.add_argument("--jsonl", default=None, help="append the result as one JSON line here")
    p.add_argument("--trace-dir", default=None, help="keep the trace here (default: a temp dir)")
    report.add_table_args(p, "profile", "--jsonl")
    args = p.parse_args(argv)
    if report.saved_table(p, args, "profile", "Profile of one control step",
                          "benchmarks.profile_step", markdown_table):
        return
    if min(args.batch, args.steps, args.calls) < 1:
        p.error("--batch, --steps and --calls must be >= 1")
    try:
        cfg = DoorConfig(render=args.target in RENDERING,
                         physics=PhysicsConfig(
                             substeps=args.substeps, substep_unroll=args.substep_unroll,
                             solver_loop=args.solver_loop, linalg=args.linalg),
                         camera=CameraConfig(caster=args.caster, shader=args.shader))
    except ValueError as e:
        p.error(str(e))
    env = DoorEnv(cfg)
    try:
        run, compile_s = program(args.target, env, args.batch, args.steps, args.model)
    except ValueError as e:
        p.error(str(e))
    run()
    walls = []
    for _ in range(5):
        t0 = time.perf_counter()
        run()
        walls.append(time.perf_counter() - t0)
    wall_ms = float(np.median(walls)) / args.steps * 1e3

    trace_dir = args.trace_dir or tempfile.mkdtemp(prefix="profile_step_")
    with jax.profiler.trace(trace_dir):
        for _ in range(args.calls):
            run()
    paths = glob.glob(f"{trace_dir}/**/*.xplane.pb", recursive=True)
    events = device_events(sorted(paths)[-1]) if paths else []
    res = dict(device=str(jax.devices()[0].device_kind), **report.provenance(),
               target=args.target,
               model=args.model if args.target not in ("physics", "camera") else None,
               caster=args.caster if args.target in CAMERA_TARGETS else None,
               shader=args.shader if args.target in CAMERA_TARGETS else None,
               batch=args.batch, steps=args.steps,
               solver_loop=args.solver_loop, linalg=env.linalg,
               substep_unroll=args.substep_unroll,
               xla_flags=os.environ.get("XLA_FLAGS", ""),
               compile_s=round(compile_s, 1), wall_ms_per_step=wall_ms,
               substeps=cfg.physics.substeps)
    if events:
        res.update(summarize(events, args.calls, args.steps))
        res["idle_ms_per_step"] = wall_ms - res["busy_ms_per_step"]
    else:
        res["note"] = "no device stream events in the trace (CPU backend, or no CUPTI)"
    print(f"{res['device']} {args.target} batch {args.batch}, solver loop {args.solver_loop}, "
          f"linalg {env.linalg}, unroll {args.substep_unroll}: {wall_ms:.3f} ms/control step wall "
          f"(compile {compile_s:.0f} s)")
    if events:
        print(f"  per control step: {res['kernels_per_step']:.0f} kernels, "
              f"{res['d2h_copies_per_step']:.1f} device-to-host copies, device busy "
              f"{res['busy_ms_per_step']:.3f} ms, idle {res['idle_ms_per_step']:.3f} ms")
        for k in res["top_kernels"]:
            print(f"    {k['ms_per_step']:.4f} ms  x{k['per_step']:.0f}  {k['name']}")
    else:
        print("  " + res["note"])
    if args.jsonl:
        jsonl.append(args.jsonl, res)


if __name__ == "__main__":
    main()
