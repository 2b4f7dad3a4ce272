"""The benchmark's configuration: one frozen object passed to every section.

`BenchConfig.door` is the door world every section builds on (physics knobs, image size); a
section changes what it must (e.g. `render=False`) with `door_config(cfg, ...)`. Sizes:
`batches` are the batch sizes of the batched sections, `scale_batches` those the `scale`
section climbs until one does not fit the device, `steps` the control steps of a physics
rollout, `eval_steps` the fused closed loop's episode length, `reps` the timed runs per
program (their median is reported), `latency_steps` the calls per latency row, `train_reps`
the timed epochs per training row, `encoder_dtype` the compute dtype of the random policies'
CAE encoder (`cae.CAEConfig.dtype`), `models` the policies of the fused and scale sections (a
subset of `FUSED_MODELS`, e.g. to split the scale climb over runs).
"""
from __future__ import annotations

import dataclasses

from envs.door import DoorConfig
from fsrnn_jax import cae

SECTIONS = ("physics", "camera", "mjc", "fused", "scale", "latency", "train", "ref", "breakdown")
# `scale` climbs until the device runs out of memory: asked for by name only.
DEFAULT_SECTIONS = tuple(s for s in SECTIONS if s != "scale")
GPU_SCALE_BATCHES = (1, 16, 256, 1024, 4096, 8192, 16384, 32768, 65536)
FUSED_MODELS = ("rnn", "srnn", "fsrnn")  # the policies of the fused and scale sections


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    door: DoorConfig = DoorConfig()
    batches: tuple[int, ...] = (1, 64, 1024)
    scale_batches: tuple[int, ...] = GPU_SCALE_BATCHES
    steps: int = 100
    reps: int = 3
    eval_steps: int = 160
    latency_steps: int = 100
    train_reps: int = 2
    compile_threads: int = 1  # programs compiled at a time (XLA compiles outside the GIL)
    data_dir: str | None = None  # dataset of the train section (None: demos made in-process)
    quick: bool = False  # fewer fused programs (rnn and srnn at the largest batch only)
    encoder_dtype: str = cae.CAEConfig.dtype
    models: tuple[str, ...] = FUSED_MODELS  # those the fused and scale sections run

    def __post_init__(self):
        sizes = dict(steps=self.steps, reps=self.reps, eval_steps=self.eval_steps,
                     latency_steps=self.latency_steps, train_reps=self.train_reps,
                     compile_threads=self.compile_threads)
        for name, v in sizes.items():
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"BenchConfig.{name} must be an int >= 1, got {v!r}")
        for name in ("batches", "scale_batches"):
            bs = getattr(self, name)
            if not bs or any(not isinstance(b, int) or b < 1 for b in bs):
                raise ValueError(f"BenchConfig.{name} must be ints >= 1, got {bs!r}")
        if not self.models or not set(self.models) <= set(FUSED_MODELS):
            raise ValueError(f"BenchConfig.models must be some of {FUSED_MODELS}, got "
                             f"{self.models!r}")
        if self.encoder_dtype not in cae.DTYPES:
            raise ValueError(f"BenchConfig.encoder_dtype must be one of {cae.DTYPES}, got "
                             f"{self.encoder_dtype!r}")


def preset(quick: bool, gpu: bool, door: DoorConfig | None = None, **changes) -> BenchConfig:
    """The default sizes: `quick` for a 2-core CPU (batches 1, 16, scale 1, 4; 20-step rollouts
    and episodes), else the full run (batches up to 4096 on a GPU, 1024 on a CPU; scale up to
    65536 on a GPU, 1024 on a CPU)."""
    door = DoorConfig() if door is None else door
    if quick:
        base = BenchConfig(door=door, batches=(1, 16), scale_batches=(1, 4), steps=20, reps=2,
                           eval_steps=20, latency_steps=30, train_reps=1, quick=True)
    else:
        base = BenchConfig(door=door, batches=(1, 64, 1024, 4096) if gpu else (1, 64, 1024),
                           scale_batches=GPU_SCALE_BATCHES if gpu else (1, 16, 256, 1024),
                           eval_steps=door.eval_steps)
    return dataclasses.replace(base, **changes)


def door_config(cfg: BenchConfig, **changes) -> DoorConfig:
    """`cfg.door` with `changes` (DoorConfig fields) applied."""
    return dataclasses.replace(cfg.door, **changes)
