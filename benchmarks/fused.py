"""Section `fused`: the fused closed loop (camera + encoder + cell [+ foresight] + physics in
one program, `closed_loop.make_evaluator`) for rnn, srnn and fsrnn, episodes/s.

All (model, batch) programs are compiled first, then timed one by one; each row is emitted as
it finishes. With `cfg.quick` rnn and srnn run at the largest batch only (fewer compiles).
"""
from __future__ import annotations

from collections.abc import Callable

from benchmarks import timing, workloads
from benchmarks.config import BenchConfig
from envs.door import DoorEnv
from fsrnn_jax import closed_loop

MODELS = ("rnn", "srnn", "fsrnn")


def label(model: str) -> str:
    return f"fused closed loop ({model})"


def bench(cfg: BenchConfig, emit: Callable[[list[dict]], None],
          models: tuple[str, ...] = MODELS) -> list[dict]:
    env = DoorEnv(cfg.door)
    steps = cfg.eval_steps
    only_largest = ("rnn", "srnn") if cfg.quick else ()
    jobs, meta = [], []
    for name in models:
        spec, params = workloads.random_policy(env, name)
        for b in (cfg.batches[-1:] if name in only_largest else cfg.batches):
            keys, types = workloads.episode_inputs(b)
            fn = closed_loop.make_evaluator(env, spec, steps)  # one per shape: compiled below
            jobs.append(lambda fn=fn, a=(params, keys, types): fn.compile(*a))
            meta.append((name, b, (params, keys, types)))
    compiled = timing.compile_all(jobs, cfg.compile_threads)
    rows = []
    for (name, b, args), (evaluator, tc) in zip(meta, compiled, strict=True):
        t = timing.time_compiled(evaluator, args, cfg.reps)
        row = dict(section=label(name), batch=b, compile_s=tc, rate=b * steps / t,
                   unit="control steps/s", extra=f"{b / t:,.2f} episodes/s ({steps}-step "
                   "episodes)", episodes_per_s=b / t, ms_per_control_step=t / steps * 1e3,
                   model=name)
        rows.append(row)
        emit([row])
    return rows
