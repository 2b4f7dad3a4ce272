"""Section `fused`: the fused closed loop (camera + encoder + cell [+ foresight] + physics in
one program, `closed_loop.make_evaluator`) for rnn, srnn and fsrnn, episodes/s.

All (model, batch) programs are compiled first, then timed one by one; each row is emitted as
it finishes. With `cfg.quick` rnn and srnn run at the largest batch only (fewer compiles).
`compile_job` and `rate_fields` are the program and the row fields the `scale` section shares.
"""
from __future__ import annotations

from collections.abc import Callable

from benchmarks import config, timing, workloads
from benchmarks.config import BenchConfig
from envs.door import DoorEnv
from fsrnn_jax import closed_loop

MODELS = config.FUSED_MODELS


def label(model: str) -> str:
    return f"fused closed loop ({model})"


def compile_job(env: DoorEnv, spec, params, batch: int, steps: int) -> tuple[Callable, tuple]:
    """(job, args): `job()` AOT-compiles the evaluation's program for `batch` episodes of
    `steps` control steps and returns it; args = (params, keys [batch, 2], door types [batch])."""
    keys, types = workloads.episode_inputs(batch)
    fn = closed_loop.make_evaluator(env, spec, steps)  # one per shape: compiled by the job
    args = (params, keys, types)
    return (lambda: fn.compile(*args)), args


def rate_fields(batch: int, steps: int, seconds: float) -> dict:
    """The throughput fields of a row: `batch` episodes of `steps` steps in `seconds`."""
    return dict(rate=batch * steps / seconds, unit="control steps/s",
                extra=f"{batch / seconds:,.2f} episodes/s ({steps}-step episodes)",
                episodes_per_s=batch / seconds, ms_per_control_step=seconds / steps * 1e3)


def bench(cfg: BenchConfig, emit: Callable[[list[dict]], None],
          models: tuple[str, ...] = MODELS) -> list[dict]:
    env = DoorEnv(cfg.door)
    steps = cfg.eval_steps
    only_largest = ("rnn", "srnn") if cfg.quick else ()
    jobs, meta = [], []
    for name in models:
        spec, params = workloads.random_policy(env, name, encoder_dtype=cfg.encoder_dtype)
        for b in (cfg.batches[-1:] if name in only_largest else cfg.batches):
            job, args = compile_job(env, spec, params, b, steps)
            jobs.append(job)
            meta.append((name, b, args))
    compiled = timing.compile_all(jobs, cfg.compile_threads)
    rows = []
    for (name, b, args), (evaluator, tc) in zip(meta, compiled, strict=True):
        t = timing.time_compiled(evaluator, args, cfg.reps)
        row = dict(section=label(name), batch=b, compile_s=tc, **rate_fields(b, steps, t),
                   model=name)
        rows.append(row)
        emit([row])
    return rows
