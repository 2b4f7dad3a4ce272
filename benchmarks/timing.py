"""How the benchmark times programs: AOT compile, one warm-up run, median of `reps` runs.

Every program is compiled ahead of time (`lower().compile()`), one at a time unless
`compile_threads` > 1, run once, then run `reps` times with `block_until_ready`; the median
wall time is reported. Latency rows instead time single calls from Python, each synchronised.
"""
from __future__ import annotations

import concurrent.futures
import statistics
import time
from collections.abc import Callable
from typing import Any

import jax
import numpy as np


def median_time(fn: Callable[[], Any], reps: int) -> tuple[float, float]:
    """(compile + first-run seconds, median seconds of `reps` further runs) of `fn()`."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return first, statistics.median(times)


def compile_all(jobs: list[Callable[[], Any]], threads: int = 1) -> list[tuple[Any, float]]:
    """Run compile jobs (each returns a compiled program); returns [(program, seconds)].

    Sequential by default: compiling GPU programs in parallel threads made each compile several
    times slower (BENCHMARKS.md), so `threads` > 1 is there to compare total wall times."""
    def one(job):
        t0 = time.perf_counter()
        out = job()
        return out, time.perf_counter() - t0

    threads = max(1, min(len(jobs), threads))
    if threads == 1:
        return [one(job) for job in jobs]
    with concurrent.futures.ThreadPoolExecutor(threads) as ex:
        return list(ex.map(one, jobs))


def time_compiled(program: Callable, args: tuple, reps: int) -> float:
    """Median seconds of `reps` runs of `program(*args)` (after one warm-up run)."""
    return median_time(lambda: program(*args), reps)[1]


def latency_ms(step: Callable, x: Any, key: jax.Array, n_steps: int) -> tuple[np.ndarray, float]:
    """Per-call wall times (ms) of `x = step(x, key_i)`, the output fed back as the next input,
    after 3 warm-up calls (the first compiles). Returns (ms [n_steps], warm-up seconds)."""
    t0 = time.perf_counter()
    for i in range(3):
        x = jax.block_until_ready(step(x, jax.random.fold_in(key, n_steps + i)))
    warm = time.perf_counter() - t0
    times = []
    for i in range(n_steps):
        k = jax.random.fold_in(key, i)
        t0 = time.perf_counter()
        x = jax.block_until_ready(step(x, k))
        times.append(time.perf_counter() - t0)
    return np.asarray(times) * 1e3, warm
