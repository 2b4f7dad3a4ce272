"""Section `scale`: the fused closed loop (`fused.compile_job`, the evaluation's program) for
rnn, srnn and fsrnn at growing batches until one does not fit the device: control steps/s and
device memory per episode against batch.

Per model the batches of `cfg.scale_batches` run smallest first, each compiled, timed (as in
`fused`: AOT compile, a warm-up run, median of `cfg.reps` runs) and freed before the next, so
only one program holds device memory. The first batch whose compile or run fails for lack of
memory (XLA's RESOURCE_EXHAUSTED) gets 'does not fit' rows and ends that model's climb.

Memory per episode is the compiled program's argument + output + temporary bytes less aliased
ones (`memory_analysis`, per device) times the devices the batch is split over, over the
batch: it includes the parameters, so batch 1 pays them alone. Where the backend reports
allocator statistics (GPU; None on the CPU) the row also has the first device's
`peak_bytes_in_use` after the timed runs (per episode: times the devices, over the batch) when
this program raised it; the allocator keeps one peak per process (an earlier model's larger
batch, another section), so a peak not above the one read before the compile is None.

Two rows per (model, batch), throughput and memory, with the same fields; `plot` draws both
against batch.
"""
from __future__ import annotations

import time
from collections.abc import Callable

import jax

from benchmarks import fused, timing, workloads
from benchmarks.config import BenchConfig
from envs.door import DoorEnv
from fsrnn_jax import plots

PREFIX = "scale: "
KINDS = ("fused closed loop", "device memory per episode")
UNITS = ("control steps/s", "KiB/episode")
# Measured fields of both rows of a (model, batch), None where the batch did not fit.
FIELDS = ("devices", "control_steps_per_s", "program_bytes", "bytes_per_episode",
          "peak_bytes_in_use", "peak_bytes_per_episode")


def label(kind: str, model: str) -> str:
    return f"{PREFIX}{kind} ({model})"


def out_of_memory(err: BaseException) -> bool:
    """Whether `err` is XLA's out-of-memory error: a RuntimeError (jax.errors.JaxRuntimeError,
    formerly jaxlib's XlaRuntimeError) reading RESOURCE_EXHAUSTED, raised by the compile when
    buffer assignment does not fit or by a run when an allocation fails."""
    return isinstance(err, RuntimeError) and _says_out_of_memory(str(err))


def _says_out_of_memory(text: str) -> bool:
    return "RESOURCE_EXHAUSTED" in text or "out of memory" in text.lower()


def oom_reason(err: BaseException, width: int = 120) -> str:
    """The error's first line and, where that line does not say so, its first line naming the
    out-of-memory (e.g. an autotuner's NOT_FOUND whose candidates each ran out of memory)."""
    lines = [x.strip() for x in str(err).strip().splitlines() if x.strip()] or [""]
    why = [lines[0][:width]]
    if not _says_out_of_memory(lines[0]):
        why += [x[:width] for x in lines[1:] if _says_out_of_memory(x)][:1]
    return "; ".join(why)


def program_bytes(stats) -> dict[str, int]:
    """Byte counts of a `memory_analysis()` result; `total` = argument + output + temp - alias
    (an aliased output reuses its argument's buffer)."""
    out = {k: int(getattr(stats, f"{k}_size_in_bytes"))
           for k in ("argument", "output", "temp", "alias", "generated_code")}
    out["total"] = out["argument"] + out["output"] + out["temp"] - out["alias"]
    return out


def peak_bytes_in_use() -> int | None:
    """The default device allocator's peak bytes in use, or None where it keeps no statistics
    (the CPU)."""
    peak = (jax.devices()[0].memory_stats() or {}).get("peak_bytes_in_use")
    return None if peak is None else int(peak)


def measure(name: str, batch: int, steps: int, reps: int, job: Callable, args: tuple) -> list[dict]:
    """The two rows of one (model, batch): compile with `job`, time, read the memory; 'does
    not fit' rows (rate and the measured fields None, fits False) if the compile or a run runs
    out of device memory."""
    peak0, tc, t0 = peak_bytes_in_use(), None, time.perf_counter()
    try:
        ((program, tc),) = timing.compile_all([job])
        seconds = timing.time_compiled(program, args, reps)
    except RuntimeError as e:
        if not out_of_memory(e):
            raise
        # compile_s: the compile's seconds, or those of the compile that failed
        common = dict(batch=batch, compile_s=time.perf_counter() - t0 if tc is None else tc,
                      model=name, fits=False,
                      **dict.fromkeys(FIELDS), rate=None,
                      extra=f"does not fit: {oom_reason(e)}")
        return [dict(section=label(k, name), unit=u, **common)
                for k, u in zip(KINDS, UNITS, strict=True)]
    mem = program_bytes(program.memory_analysis())  # per device
    n, peak = program.num_devices, peak_bytes_in_use()
    if peak is not None and peak0 is not None and peak <= peak0:
        peak = None  # an earlier program's peak, not this one's
    speed = fused.rate_fields(batch, steps, seconds)
    common = dict(batch=batch, compile_s=tc, model=name, fits=True, devices=n,
                  control_steps_per_s=speed["rate"], program_bytes=mem,
                  bytes_per_episode=mem["total"] * n / batch, peak_bytes_in_use=peak,
                  peak_bytes_per_episode=None if peak is None else peak * n / batch)
    on = f" x {n} devices" if n > 1 else ""
    peak_note = "" if peak is None else \
        f"; allocator peak {common['peak_bytes_per_episode'] / 1024:,.0f} KiB/episode"
    return [dict(section=label(KINDS[0], name), **common, **speed),
            dict(section=label(KINDS[1], name), **common,
                 rate=common["bytes_per_episode"] / 1024, unit=UNITS[1],
                 extra=f"program {mem['total'] / 2**20:,.1f} MiB{on}{peak_note}")]


def bench(cfg: BenchConfig, emit: Callable[[list[dict]], None],
          models: tuple[str, ...] = fused.MODELS) -> list[dict]:
    env = DoorEnv(cfg.door)
    steps = cfg.eval_steps
    rows = []
    for name in models:
        spec, params = workloads.random_policy(env, name, encoder_dtype=cfg.encoder_dtype)
        for b in sorted(set(cfg.scale_batches)):
            new = measure(name, b, steps, cfg.reps,
                          *fused.compile_job(env, spec, params, b, steps))
            rows += new
            emit(new)
            if not new[0]["fits"]:
                break
    return rows


def is_scale_row(row: dict) -> bool:
    return row["section"].startswith(PREFIX)


def plot(rows: list[dict], path: str) -> str | None:
    """Control steps/s and KiB per episode against batch (log-log), one line per model, and
    one per model for the allocator's peak where measured; a model's first batch that did not
    fit is named in its legend. Returns the PNG's path, or None without scale rows."""
    rows = [r for r in rows if is_scale_row(r)]
    if not rows:
        return None
    panels: dict[str, dict] = {"control steps/s": {}, "device memory per episode [KiB]": {}}
    for model in dict.fromkeys(r["model"] for r in rows):
        for kind, lines in zip(KINDS, panels.values(), strict=True):
            rs = sorted((r for r in rows if r["section"] == label(kind, model)),
                        key=lambda r: r["batch"])
            fit = [r for r in rs if r["fits"]]
            missing = [r["batch"] for r in rs if not r["fits"]]
            name = model + (f" (batch {missing[0]} does not fit)" if missing else "")
            lines[name] = ([r["batch"] for r in fit], [r["rate"] for r in fit])
            peaks = [r for r in fit if r.get("peak_bytes_per_episode") is not None]
            if kind == KINDS[1] and peaks:
                lines[f"{model}, allocator peak"] = ([r["batch"] for r in peaks], [
                    r["peak_bytes_per_episode"] / 1024 for r in peaks])
    return plots.plot_loglog(panels, path, "fused closed loop against batch")
