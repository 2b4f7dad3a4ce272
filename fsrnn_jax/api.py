"""What a training script and the closed-loop evaluator need, in one place.

Evaluator recipe (all pure functions, jit/vmap friendly)::

    run = load_run(RUN)                       # configs, normaliser, frozen CAE params
    params = restore(RUN, step)               # RNN params of one checkpoint (list_steps(RUN))
    params = member(params, i)                # member i, if run.seeds (stacked [S, ...] params)
    carry = models.init_carry(run.model_cfg, (n_envs,))
    x = make_input(run, image_uint8, joints)  # [n_envs, D] = (normalised joints, features)
    carry, mean, var, aux = models.model_step(params, run.model_cfg, carry, x, key)
    target = joint_targets(run, mean)         # [n_envs, J] robot units -> position targets

``model_step`` applies the model's noise (noise_rnn) or foresight (fsrnn) itself; pass a fresh
key each step (e.g. ``jax.random.fold_in(key, t)``).
"""
from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from fsrnn_jax import cae as cae_lib
from fsrnn_jax import checkpoint, closed_loop, jsonl, models, multiseed, pipeline
from fsrnn_jax import dataset as dataset_lib
from fsrnn_jax import train as train_lib
from fsrnn_jax.checkpoint import list_steps, restore  # noqa: F401  (re-exported)
from fsrnn_jax.normalize import JointNormalizer


@dataclass(frozen=True)
class Run:
    run_dir: str
    config: checkpoint.RunConfig
    cae_params: dict | None

    @property
    def model_cfg(self) -> models.ModelConfig:
        return self.config.model

    @property
    def cae_cfg(self) -> cae_lib.CAEConfig | None:
        return self.config.cae

    @property
    def normalizer(self) -> JointNormalizer:
        return self.config.normalizer

    @property
    def seeds(self) -> tuple[int, ...] | None:
        """Training seed of each stacked member, or None for a single run."""
        return self.config.seeds

    @property
    def members(self) -> tuple[int, ...]:
        """The training seed of every model the run holds (one for a single run)."""
        return self.seeds if self.seeds is not None else (self.config.train.seed,)

    @property
    def policy_spec(self) -> closed_loop.PolicySpec:
        """The static half of the policy, for ``closed_loop`` (arrays: cae_params + restore)."""
        return closed_loop.PolicySpec(self.model_cfg, self.cae_cfg, self.normalizer)


def load_run(run_dir: str) -> Run:
    """Configs, joint normaliser and CAE params of a run (RNN params: ``restore``); a run of a
    world without a camera has no CAE (``cae_params`` None)."""
    rc = checkpoint.read_config(run_dir)
    return Run(run_dir, rc, None if rc.cae is None else checkpoint.restore_cae(run_dir, rc.cae))


def member(params, i: int):
    """Member ``i`` of a stacked run's params (leaves ``[S, ...]`` -> ``[...]``)."""
    return multiseed.unstack(params, i)


def encode_images(run: Run, images):
    """uint8 ``[..., H, W, 3]`` -> features ``[..., F]``."""
    return cae_lib.encode(run.cae_params, run.cae_cfg, images)


def make_input(run: Run, images, joints):
    """Model input ``[..., J + F]`` from uint8 images ``[..., H, W, 3]`` and robot joints
    ``[..., J]``."""
    return closed_loop.policy_input(run.policy_spec, run.cae_params, images, joints)


def joint_targets(run: Run, mean):
    """Predicted mean ``[..., D]`` -> next joint position targets in robot units ``[..., J]``."""
    return run.normalizer.denormalize(mean[..., : run.model_cfg.joint_dim])


def run_config(images, joints, meta: dict, model_cfg: models.ModelConfig,
               tcfg: train_lib.TrainConfig, cae_cfg: cae_lib.CAEConfig | None = None,
               cae_tcfg: cae_lib.CAETrainConfig | None = None,
               door_type=None, data_info: dict | None = None) -> checkpoint.RunConfig:
    """The RunConfig of training ``model_cfg`` on these arrays (validated; raises a one-line
    ValueError). ``model_cfg``'s input_dim/joint_dim and ``cae_cfg.image_size`` are set from
    the data; ``data['fingerprint']`` is ``dataset.fingerprint`` of images, joints and
    door_type (zeros when not given). Configs left None are the defaults. ``images`` None: a
    world without a camera, no CAE (the model reads the normalised joints alone; ``cae_cfg``
    and ``cae_tcfg`` are not used)."""
    joints = np.asarray(joints, np.float32)
    if joints.ndim != 3:
        raise ValueError(f"joints must be [N, T, J], got {joints.shape}")
    door_type = (np.zeros(len(joints), np.int32) if door_type is None
                 else np.asarray(door_type))
    if door_type.shape != joints.shape[:1]:
        raise ValueError(f"door_type {door_type.shape} and joints {joints.shape} disagree on N")
    arrays = {"joints": joints, "door_type": door_type}
    if images is None:
        cae_cfg = cae_tcfg = None
        size, n_features = None, 0
    else:
        cae_cfg = cae_cfg or cae_lib.CAEConfig()
        cae_tcfg = cae_tcfg or cae_lib.CAETrainConfig()
        images = np.asarray(images)
        if images.ndim != 5 or images.shape[-1] != 3 or images.shape[2] != images.shape[3]:
            raise ValueError(f"images must be uint8 [N, T, H, H, 3], got {images.shape}")
        if joints.shape[:2] != images.shape[:2]:
            raise ValueError(f"joints {joints.shape} and images {images.shape} disagree on "
                             f"[N, T]")
        size = images.shape[2]
        cae_cfg = dataclasses.replace(cae_cfg, image_size=size)
        n_features = cae_cfg.feature_dim
        arrays["images"] = images
    n_joints = joints.shape[-1]
    norm = JointNormalizer.from_meta(meta)
    if norm.dim != n_joints:
        raise ValueError(f"meta has bounds for {norm.dim} joints, data has {n_joints}")
    model_cfg = dataclasses.replace(model_cfg, input_dim=n_joints + n_features,
                                    joint_dim=n_joints)
    info = {"joint_dim": n_joints, "image_size": size, "feature_dim": n_features,
            "n_sequences": int(joints.shape[0]), "seq_len": int(joints.shape[1]),
            "fingerprint": dataset_lib.fingerprint(arrays),
            **{k: meta[k] for k in ("door_types", "joint_names", "control_dt", "env_config")
               if k in meta},
            **(data_info or {})}
    return checkpoint.RunConfig(model_cfg, tcfg, cae_cfg, cae_tcfg, norm, info)


def train_run(run_dir: str, images, joints, meta: dict, model_cfg: models.ModelConfig,
              tcfg: train_lib.TrainConfig, cae_cfg: cae_lib.CAEConfig | None = None,
              cae_tcfg: cae_lib.CAETrainConfig | None = None,
              ckpt_every: int = 50, progress: bool = True, data_info: dict | None = None,
              door_type=None, log: Callable[[str], None] | None = None,
              resume_from: int | None = None) -> train_lib.TrainState:
    """Pre-train (or restore) the CAE, then train (or resume) the RNN, all inside ``run_dir``.

    images uint8 ``[N, T, H, W, 3]`` (None: a world without a camera, no CAE), joints
    ``[N, T, J]``, door_type ``[N]`` (optional, part of the dataset fingerprint); ``meta``
    needs joint_low/high. Checkpoints: epoch 0, every
    ``ckpt_every`` epochs, and the last epoch. Resuming an existing ``run_dir`` continues from
    its latest checkpoint, or from checkpoint ``resume_from`` (which must verify; the run's
    later checkpoints are moved to ``RUN/ckpt_set_aside/``); the result equals an uninterrupted
    run with the same configs. The run's config.json is (re)written only once the CAE and the
    RNN state are restored, so a failed resume leaves the run as it was. Raises ValueError (one
    line) for an incompatible run_dir or other data (by fingerprint), and
    ``checkpoint.DamagedCheckpoint`` for a checkpoint whose files differ from its checksums
    (naming the last verified one). ``log(line)``: what happened (CAE trained or restored,
    resumed from epoch N, a torn metrics line dropped, checkpoints set aside).
    """
    if ckpt_every < 1:
        raise ValueError(f"ckpt_every must be >= 1, got {ckpt_every}")
    log = log or (lambda line: None)
    rc = run_config(images, joints, meta, model_cfg, tcfg, cae_cfg, cae_tcfg, door_type,
                    data_info)
    model_cfg, cae_cfg = rc.model, rc.cae
    resuming = checkpoint.is_run_dir(run_dir)
    steps = checkpoint.list_steps(run_dir) if resuming else []
    if resume_from is not None:
        if resume_from not in steps:
            raise ValueError(f"run {run_dir} has no checkpoint {resume_from} to resume from; "
                             f"it has {steps}")
        checkpoint.check_step(run_dir, resume_from)
    if resuming:
        checkpoint.check_compatible(checkpoint.read_config(run_dir), rc, run_dir)
    else:
        checkpoint.write_config(run_dir, rc)

    if cae_cfg is None:  # no camera: nothing to encode
        cae_params = None
    elif os.path.isdir(os.path.join(run_dir, "cae")):
        cae_params = checkpoint.restore_cae(run_dir, cae_cfg)
        log(f"CAE restored from {os.path.join(run_dir, 'cae')}")
    else:
        cae_log = os.path.join(run_dir, checkpoint.CAE_METRICS)
        if os.path.exists(cae_log):
            os.remove(cae_log)
        images = np.asarray(images)
        cae_params, hist = cae_lib.train_cae(
            images.reshape((-1,) + images.shape[2:]), cae_cfg, cae_tcfg,
            on_epoch=lambda r: jsonl.append(cae_log, r), progress=progress)
        checkpoint.save_cae(run_dir, cae_params)
        if hist:
            log(f"CAE trained {len(hist)} epochs, reconstruction MSE {hist[-1]['recon_mse']:.5f}")

    metrics = os.path.join(run_dir, checkpoint.METRICS)
    if resume_from is not None:
        steps = [s for s in steps if s <= resume_from]
    if steps:
        state = checkpoint.restore_state(run_dir, steps[-1])
        log(f"resumed from epoch {state.epoch}")
    else:
        state = checkpoint.init_state(rc)
    later = [s for s in checkpoint.list_steps(run_dir) if s > state.epoch]
    if later:  # only with resume_from: the restore succeeded, now they may leave the run
        moved = checkpoint.set_aside(run_dir, later)
        log(f"checkpoints {later} moved to {os.path.dirname(moved[0])}")
    if resuming:  # the restores succeeded: now the new config (e.g. more epochs) may replace
        checkpoint.write_config(run_dir, rc)
    torn = jsonl.truncate_after_epoch(metrics, state.epoch)
    if torn:
        log(torn)
    if not steps:
        checkpoint.save_state(run_dir, state)
    x = pipeline.encode_sequences(cae_params, cae_cfg, rc.normalizer, images, joints)

    def on_epoch(st: train_lib.TrainState, m: dict):
        jsonl.append(metrics, m)
        if st.epoch % ckpt_every == 0 or st.epoch == tcfg.epochs:
            checkpoint.save_state(run_dir, st)

    try:
        state, _ = train_lib.train(x, model_cfg, tcfg, state, on_epoch=on_epoch,
                                   progress=progress)
    except FloatingPointError as e:
        raise FloatingPointError(f"{e}; last good checkpoint in {run_dir}: "
                                 f"step {checkpoint.list_steps(run_dir)[-1]}") from None
    return state
