"""What a training script and the closed-loop evaluator need, in one place.

Evaluator recipe (all pure functions, jit/vmap friendly)::

    run = load_run(RUN)                       # configs, normaliser, frozen CAE params
    params = restore(RUN, step)               # RNN params of one checkpoint (list_steps(RUN))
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
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from fsrnn_jax import cae as C
from fsrnn_jax import checkpoint as ck
from fsrnn_jax import closed_loop
from fsrnn_jax import models as M
from fsrnn_jax import train as T
from fsrnn_jax.checkpoint import list_steps, restore  # noqa: F401  (re-exported)
from fsrnn_jax.normalize import JointNormalizer


@dataclass(frozen=True)
class Run:
    run_dir: str
    config: ck.RunConfig
    cae_params: dict

    @property
    def model_cfg(self) -> M.ModelConfig:
        return self.config.model

    @property
    def cae_cfg(self) -> C.CAEConfig:
        return self.config.cae

    @property
    def normalizer(self) -> JointNormalizer:
        return self.config.normalizer

    @property
    def policy_spec(self) -> closed_loop.PolicySpec:
        """The static half of the policy, for ``closed_loop`` (arrays: cae_params + restore)."""
        return closed_loop.PolicySpec(self.model_cfg, self.cae_cfg, self.normalizer)


def load_run(run_dir: str) -> Run:
    """Configs, joint normaliser and CAE params of a run (RNN params: ``restore``)."""
    rc = ck.read_config(run_dir)
    return Run(run_dir, rc, ck.restore_cae(run_dir, rc.cae))


def encode_images(run: Run, images):
    """uint8 ``[..., H, W, 3]`` -> features ``[..., F]``."""
    return C.encode(run.cae_params, run.cae_cfg, images)


def make_input(run: Run, images, joints):
    """Model input ``[..., J + F]`` from uint8 images ``[..., H, W, 3]`` and robot joints
    ``[..., J]``."""
    return closed_loop.policy_input(run.policy_spec, run.cae_params, images, joints)


def joint_targets(run: Run, mean):
    """Predicted mean ``[..., D]`` -> next joint position targets in robot units ``[..., J]``."""
    return run.normalizer.denormalize(mean[..., : run.model_cfg.joint_dim])


def sequences_to_inputs(cae_params, cae_cfg: C.CAEConfig, normalizer: JointNormalizer,
                        images, joints, chunk: int = 256):
    """Dataset arrays (uint8 ``[N, T, H, W, 3]``, ``[N, T, J]``) -> model inputs ``[N, T, D]``."""
    N, T_ = joints.shape[:2]
    flat = np.asarray(images).reshape((-1,) + images.shape[2:])
    enc = jax.jit(lambda p, im: C.encode(p, cae_cfg, im))
    feats = np.concatenate([np.asarray(enc(cae_params, flat[i:i + chunk]))
                            for i in range(0, len(flat), chunk)])
    feats = feats.reshape(N, T_, cae_cfg.feature_dim)
    return jnp.concatenate([normalizer.normalize(jnp.asarray(joints, jnp.float32)), feats], -1)


def train_run(run_dir: str, images, joints, meta: dict, model_cfg: M.ModelConfig,
              tcfg: T.TrainConfig, cae_cfg: C.CAEConfig = C.CAEConfig(),
              cae_tcfg: C.CAETrainConfig = C.CAETrainConfig(), ckpt_every: int = 50,
              progress: bool = True, data_info: dict | None = None) -> T.TrainState:
    """Pre-train (or restore) the CAE, then train (or resume) the RNN, all inside ``run_dir``.

    images uint8 ``[N, T, H, W, 3]``, joints ``[N, T, J]``; ``meta`` needs joint_low/high.
    ``model_cfg``'s input_dim/joint_dim and ``cae_cfg.image_size`` are set from the data.
    Checkpoints: epoch 0, every ``ckpt_every`` epochs, and the last epoch. Resuming an
    existing ``run_dir`` continues from its latest checkpoint; the result equals an
    uninterrupted run with the same configs. Raises ValueError for an incompatible run_dir.
    """
    images = np.asarray(images)
    joints = np.asarray(joints, np.float32)
    if images.ndim != 5 or images.shape[-1] != 3 or images.shape[2] != images.shape[3]:
        raise ValueError(f"images must be uint8 [N, T, H, H, 3], got {images.shape}")
    if joints.shape[:2] != images.shape[:2]:
        raise ValueError(f"joints {joints.shape} and images {images.shape} disagree on [N, T]")
    J, H = joints.shape[-1], images.shape[2]
    norm = JointNormalizer.from_meta(meta)
    if norm.dim != J:
        raise ValueError(f"meta has bounds for {norm.dim} joints, data has {J}")
    cae_cfg = dataclasses.replace(cae_cfg, image_size=H)
    model_cfg = dataclasses.replace(model_cfg, input_dim=J + cae_cfg.feature_dim, joint_dim=J)
    info = {"joint_dim": J, "image_size": H, "feature_dim": cae_cfg.feature_dim,
            "n_sequences": int(joints.shape[0]), "seq_len": int(joints.shape[1]),
            **{k: meta[k] for k in ("door_types", "joint_names", "control_dt", "env_config")
               if k in meta},
            **(data_info or {})}
    rc = ck.RunConfig(model_cfg, tcfg, cae_cfg, cae_tcfg, norm, info)
    if os.path.exists(os.path.join(run_dir, ck.CONFIG)):
        ck.check_compatible(ck.read_config(run_dir), rc, run_dir)
    ck.write_config(run_dir, rc)

    if os.path.isdir(os.path.join(run_dir, "cae")):
        cae_params = ck.restore_cae(run_dir, cae_cfg)
    else:
        cae_log = os.path.join(run_dir, "cae_metrics.jsonl")
        if os.path.exists(cae_log):
            os.remove(cae_log)
        cae_params, _ = C.train_cae(images.reshape((-1,) + images.shape[2:]), cae_cfg, cae_tcfg,
                                    on_epoch=lambda r: ck.append_jsonl(cae_log, r),
                                    progress=progress)
        ck.save_cae(run_dir, cae_params)
    x = sequences_to_inputs(cae_params, cae_cfg, norm, images, joints)

    metrics = os.path.join(run_dir, "metrics.jsonl")
    steps = ck.list_steps(run_dir)
    if steps:
        state = ck.restore_state(run_dir, steps[-1])
        ck.truncate_metrics(metrics, state.epoch)
    else:
        state = T.init_train_state(model_cfg, tcfg)
        ck.truncate_metrics(metrics, 0)
        ck.save_state(run_dir, state)

    def on_epoch(st: T.TrainState, m: dict):
        ck.append_jsonl(metrics, m)
        if st.epoch % ckpt_every == 0 or st.epoch == tcfg.epochs:
            ck.save_state(run_dir, st)

    try:
        state, _ = T.train(x, model_cfg, tcfg, state, on_epoch=on_epoch, progress=progress)
    except FloatingPointError as e:
        raise FloatingPointError(f"{e}; last good checkpoint in {run_dir}: "
                                 f"step {ck.list_steps(run_dir)[-1]}") from None
    return state
