"""Section `train`: seconds per epoch of the training pipeline (`fsrnn_jax.pipeline`).

CAE pre-training (`pipeline.make_features`: the CAE trained on every frame, then the
sequences encoded) and each of the 4 RNNs (`pipeline.train_models`, one member) on the
default dataset: 15 demos generated in-process as `make_demos` does at the benchmark's door
config, or a saved dataset (`cfg.data_dir`). Each runs 1 + `train_reps` epochs; the first
compiles, the median of the others is the row's s/epoch (compile s = first - median).
"""
from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import jax

from benchmarks.config import BenchConfig
from envs import expert
from envs.door import DoorEnv
from fsrnn_jax import cae, dataset, models, pipeline
from fsrnn_jax import train as train_lib
from fsrnn_jax.normalize import JointNormalizer


def default_dataset(cfg: BenchConfig):
    """(images uint8 [N,T,H,W,3], joints [N,T,J], door_type [N], normalizer, source)."""
    if cfg.data_dir:
        ds = dataset.load_dataset(cfg.data_dir)
        return (ds.images, ds.joints, ds.door_type, JointNormalizer.from_meta(ds.meta),
                f"--data {cfg.data_dir}")
    env = DoorEnv(cfg.door)
    t0 = time.perf_counter()
    demos = expert.make_demos(env, jax.random.PRNGKey(0), 5)
    norm = JointNormalizer.from_bounds(env.joint_low, env.joint_high)
    return (demos["images"], demos["joints"], demos["door_type"], norm,
            f"15 demos generated in-process ({time.perf_counter() - t0:.1f} s incl. compile)")


def _per_epoch(history: list[dict]) -> tuple[float, float]:
    """(compile s, median s/epoch) from a history whose first epoch compiled."""
    t = statistics.median(h["time"] for h in history[1:])
    return history[0]["time"] - t, t


def bench(cfg: BenchConfig, emit: Callable[[list[dict]], None]) -> list[dict]:
    images, joints, door_type, norm, source = default_dataset(cfg)
    N, T = joints.shape[:2]
    H = images.shape[2]
    epochs = 1 + cfg.train_reps
    cae_tcfg = cae.CAETrainConfig(epochs=epochs)
    feats = pipeline.make_features(images, joints, door_type, norm, cae.CAEConfig(), cae_tcfg)
    tc, t = _per_epoch(feats.cae_history)
    rows = [dict(section="train: CAE pre-training", batch=cae_tcfg.batch_size, compile_s=tc,
                 rate=t, unit="s/epoch", extra=f"{N * T} images {H}x{H}; {source}")]
    emit(rows[-1:])
    tcfg = train_lib.TrainConfig(epochs=epochs)
    for name in models.MODELS:
        mcfg = pipeline.model_config(feats, models.ModelConfig(model=name))
        _, _, history = pipeline.train_models(feats.x, mcfg, tcfg, seeds=(0,), ckpt_every=1)
        tc, t = _per_epoch(history)
        rows.append(dict(section=f"train: {name} epoch", batch=N, compile_s=tc, rate=t,
                         unit="s/epoch", extra=f"{N} sequences x {T} steps, full-batch BPTT"))
        emit(rows[-1:])
    return rows
