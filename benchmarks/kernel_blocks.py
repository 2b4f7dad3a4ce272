"""The camera's Pallas kernels at each block shape: which (items per program, warps) to adopt.

With `CameraConfig(caster="primitives_kernel", shader="kernel")` the per-step camera is two
kernels: the cast (rays per program, `CameraConfig.cast_block`) and the shading (pixels per
program, `CameraConfig.shade_block`). This times that camera (`camera.render_split`, the camera
section's program: `steps` frames in one scan, every pixel in a checksum) at one batch for
every (items, warps) of one kernel, the other at its default, and XLA's fold with XLA's shading
(`caster="primitives_fold"`) beside them on the same device. Reported per row: ms per batch
frame (median of ``reps`` runs after an AOT compile and a warm-up run) and compile seconds. On
a GPU the kernels are Triton; on the CPU, Pallas's interpreter, which runs a batch's programs
one after another (those rows test the command, not the kernels).

    python -m benchmarks.kernel_blocks [--kernel cast|shade] [--items 64,128,256,512,1024]
        [--warps 1,2,4,8] [--batch 4096] [--steps 10] [--reps 5] [--jsonl FILE]
    python -m benchmarks.kernel_blocks --table FILE.jsonl [...] [--out BENCHMARKS.md] [--note L]
"""
from __future__ import annotations

from fsrnn_jax import cli  # noqa: F401  first: the precision policy (fsrnn_jax/precision.py)

# isort: split
import dataclasses
import time
from collections.abc import Iterator

from benchmarks import camera as camera_bench
from benchmarks import report, timing, workloads
from envs.camera import CameraConfig
from envs.door import DoorConfig, DoorEnv

KERNELS = {"cast": "cast_block", "shade": "shade_block"}  # --kernel: the CameraConfig field
REFERENCE = "xla fold + xla shading"


def configs(kernel: str, items: list[int], warps: list[int], pixels: int
            ) -> list[tuple[str | None, CameraConfig]]:
    """(the swept kernel, or None for the reference; camera) per row: XLA's fold with XLA's
    shading, then both kernels with ``kernel``'s block at each (items, warps) (each checked:
    `raycast.check_block`; at most ``pixels``, the frame's, which both kernels would cap at)."""
    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {tuple(KERNELS)}, got {kernel!r}")
    if max(items) > pixels:
        raise ValueError(f"items per program at most the frame's {pixels} pixels, got "
                         f"{max(items)}")
    both = CameraConfig(caster="primitives_kernel", shader="kernel")
    rows: list[tuple[str | None, CameraConfig]] = [(None, CameraConfig(caster="primitives_fold"))]
    for n in items:
        for w in warps:
            rows.append((kernel, dataclasses.replace(both, **{KERNELS[kernel]: (n, w)})))
    return rows


def measure(cams: list[tuple[str | None, CameraConfig]], batch: int, steps: int = 10,
            reps: int = 5) -> Iterator[dict]:
    """Yields one row per camera of `configs`, each as soon as it is measured: ``{'kernel',
    'items', 'warps', 'cast_block', 'shade_block', 'batch', 'steps', 'ms_per_frame',
    'compile_s'}`` (kernel `REFERENCE`, items and warps None for the reference), from the
    door env's reset batch."""
    states = workloads.reset_batch(DoorEnv(DoorConfig()), batch)
    args = (states.data, states.info["static_hits"])
    for kernel, cam in cams:
        env = DoorEnv(DoorConfig(camera=cam))
        t0 = time.perf_counter()
        program = camera_bench.program(env, True, steps, cam.caster).lower(*args).compile()
        compile_s = time.perf_counter() - t0
        sec = timing.time_compiled(program, args, reps)
        block = (None, None) if kernel is None else getattr(cam, KERNELS[kernel])
        label = REFERENCE if kernel is None else kernel
        yield {"kernel": label, "items": block[0], "warps": block[1],
               "cast_block": list(cam.cast_block), "shade_block": list(cam.shade_block),
               "batch": batch, "steps": steps, "ms_per_frame": 1e3 * sec / steps,
               "compile_s": compile_s}


def markdown_table(rows: list[dict]) -> str:
    """One line per row; device, date and commit where the rows say them (``--jsonl``'s)."""
    head = ("| device | date | commit | kernel | items per program | warps | batch | "
            "ms per batch frame | compile s |\n"
            "| --- | --- | --- | --- | ---: | ---: | ---: | ---: | ---: |")

    def cell(x):
        return "" if x is None else str(x)

    return "\n".join([head] + [
        f"| {r.get('device', '')} | {r.get('date', '')} | {r.get('commit', '')} | "
        f"{r['kernel']} | {cell(r['items'])} | {cell(r['warps'])} | {r['batch']} | "
        f"{r['ms_per_frame']:.3f} | {r['compile_s']:.1f} |" for r in rows])


def main(argv=None):
    p = cli.parser(__doc__, prog="python -m benchmarks.kernel_blocks")
    p.add_argument("--kernel", default="cast", choices=tuple(KERNELS))
    p.add_argument("--items", default="64,128,256,512,1024",
                   help="comma-separated rays (cast) or pixels (shade) per program")
    p.add_argument("--warps", default="1,2,4,8", help="comma-separated warps per program")
    p.add_argument("--batch", type=int, default=4096)
    p.add_argument("--steps", type=int, default=10, help="frames per timed program")
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--jsonl", default=None, help="append the rows here, one JSON line each")
    report.add_table_args(p, "kernel-blocks", "--jsonl")
    args = p.parse_args(argv)
    if report.saved_table(p, args, "kernel-blocks", "The camera kernels' block shapes",
                          "benchmarks.kernel_blocks", markdown_table):
        return
    if min(args.batch, args.steps, args.reps) < 1:
        p.error("--batch, --steps and --reps must be >= 1")
    try:
        items, warps = ([int(x) for x in text.split(",")] for text in (args.items, args.warps))
        frame = DoorConfig().camera_config
        cams = configs(args.kernel, items, warps, frame.height * frame.width)
    except ValueError as e:
        p.error(f"--items/--warps: {e}")
    report.emit_rows(measure(cams, args.batch, args.steps, args.reps), markdown_table, args.jsonl)


if __name__ == "__main__":
    main()
