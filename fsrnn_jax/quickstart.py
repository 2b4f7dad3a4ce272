"""A small end-to-end pipeline for the notebooks: demos -> CAE -> RNNs -> closed-loop evaluation.

Everything here is a thin composition of the library's own pieces, sized so that a 2-core CPU
runs the whole pipeline in minutes::

    cfg = quickstart.config_from_env()              # DEFAULT, or TINY if FSRNN_NOTEBOOK_TINY=1
    env = quickstart.make_env(cfg)                  # envs.door.DoorEnv at cfg.image_size
    demos = quickstart.make_demo_data(env, cfg)     # envs.expert.make_demos (numpy dict)
    feats = quickstart.fit_features(env, demos, cfg)   # one CAE, shared by every model
    res = quickstart.fit_model(feats, "fsrnn", cfg)    # fsrnn_jax.train.fit on CAE features
    out = quickstart.evaluate(env, feats, res, cfg)    # closed_loop.make_evaluator, all types

The CAE is trained once and frozen, and every RNN reads the same features (as in
``api.train_run``, which trains one CAE per run directory instead). Nothing is written to disk
here; the notebooks choose where figures go (``output_dir``).
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from envs import expert as expert_lib
from envs.door import DOOR_TYPES, DoorConfig, DoorEnv
from fsrnn_jax import api
from fsrnn_jax import cae as cae_lib
from fsrnn_jax import closed_loop
from fsrnn_jax import foresight as fs
from fsrnn_jax import models as M
from fsrnn_jax import train as train_lib
from fsrnn_jax.normalize import JointNormalizer

TINY_ENV = "FSRNN_NOTEBOOK_TINY"
OUTPUT_ENV = "FSRNN_NOTEBOOK_OUT"


@dataclass(frozen=True)
class QuickConfig:
    """Sizes of the notebook pipeline. ``eval_steps``: closed-loop control steps an episode
    (the env's default is 160; the demos are 64 long and the expert has opened the door by
    step ~50, so 100 leaves time for a late start)."""

    image_size: int = 32
    per_type: int = 5
    demo_steps: int | None = None  # None: the env's demo_steps (64)
    cae_epochs: int = 20
    cae_batch: int = 64
    feature_dim: int = 8
    hidden: int = 48
    rnn_epochs: int = 300
    foresight_n: int = 8
    foresight_horizon: int = 5
    episodes_per_type: int = 4
    eval_steps: int = 100
    seed: int = 0


DEFAULT = QuickConfig()
# For the test suite: smallest sizes that still exercise every code path.
TINY = QuickConfig(image_size=16, per_type=2, cae_epochs=2, cae_batch=32,
                   feature_dim=4, hidden=16, rnn_epochs=20, foresight_n=4, foresight_horizon=3,
                   episodes_per_type=1, eval_steps=40)


def config_from_env() -> QuickConfig:
    """``TINY`` when the environment variable FSRNN_NOTEBOOK_TINY is set to a true value."""
    return TINY if os.environ.get(TINY_ENV, "0").lower() not in ("", "0", "false", "no") \
        else DEFAULT


def output_dir() -> str:
    """Where notebooks write figures and GIFs (created): $FSRNN_NOTEBOOK_OUT if set, else
    ``outputs/notebooks`` of the source checkout (git-ignored) for an editable install, else
    ``./fsrnn_outputs``."""
    d = os.environ.get(OUTPUT_ENV)
    if not d:
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        checkout = os.path.exists(os.path.join(root, "pyproject.toml"))
        d = os.path.join(root, "outputs", "notebooks") if checkout else "fsrnn_outputs"
    os.makedirs(d, exist_ok=True)
    return d


def make_env(cfg: QuickConfig) -> DoorEnv:
    """The door world at ``cfg.image_size`` (all else the env's defaults: the closed-loop
    horizon is passed to the evaluator instead, so the compiled env is the same one the test
    suite and ``make_demos`` build, and a persistent compilation cache is shared with them)."""
    return DoorEnv(DoorConfig(image_size=cfg.image_size))


def make_demo_data(env: DoorEnv, cfg: QuickConfig) -> dict[str, np.ndarray]:
    """``cfg.per_type`` scripted demos of each door type (see ``envs.expert.make_demos``)."""
    return expert_lib.make_demos(env, jax.random.PRNGKey(cfg.seed), cfg.per_type,
                                 steps=cfg.demo_steps)


@dataclass(frozen=True)
class Features:
    """Demos turned into model inputs: ``x [N, T, D]`` = (normalised joints, CAE features)."""

    x: np.ndarray
    door_type: np.ndarray  # [N]
    cae_cfg: cae_lib.CAEConfig
    cae_params: dict
    normalizer: JointNormalizer
    cae_history: list


def fit_features(env: DoorEnv, demos: dict, cfg: QuickConfig, progress: bool = False
                 ) -> Features:
    """Pre-train the CAE on every demo frame, then encode the demos."""
    images = demos["images"]
    cae_cfg = cae_lib.CAEConfig(image_size=cfg.image_size, feature_dim=cfg.feature_dim,
                                channels=(16, 32) if cfg.image_size <= 16 else (16, 32, 64))
    cae_tcfg = cae_lib.CAETrainConfig(epochs=cfg.cae_epochs, batch_size=cfg.cae_batch,
                                      seed=cfg.seed)
    params, hist = cae_lib.train_cae(images.reshape((-1,) + images.shape[2:]), cae_cfg,
                                     cae_tcfg, progress=progress)
    norm = JointNormalizer.from_bounds(env.joint_low, env.joint_high)
    x = api.sequences_to_inputs(params, cae_cfg, norm, images, demos["joints"])
    return Features(np.asarray(x), np.asarray(demos["door_type"]), cae_cfg, params, norm, hist)


def fit_model(feats: Features, model: str, cfg: QuickConfig, progress: bool = False,
              **model_kwargs) -> train_lib.TrainResult:
    """``fsrnn_jax.train.fit`` of one of the four models on the demo features."""
    kw = dict(hidden=cfg.hidden,
              foresight=fs.ForesightConfig(n=cfg.foresight_n, horizon=cfg.foresight_horizon))
    kw.update(model_kwargs)
    return train_lib.fit(feats.x, model=model, epochs=cfg.rnn_epochs, seed=cfg.seed,
                         joint_dim=feats.normalizer.dim, progress=progress, **kw)


def policy(feats: Features, res: train_lib.TrainResult):
    """(PolicySpec, params) of a trained model for ``closed_loop.make_evaluator``."""
    spec = closed_loop.PolicySpec(res.cfg, feats.cae_cfg, feats.normalizer)
    return spec, {"rnn": res.params, "cae": feats.cae_params}


def evaluate(env: DoorEnv, feats: Features, res: train_lib.TrainResult, cfg: QuickConfig,
             record_frames: bool = True, seed: int = 0):
    """Closed-loop episodes on all door types in one jitted program.

    Returns ``(out, summary)``: the evaluator's numpy arrays ``[B, ...]`` (frames included if
    ``record_frames``) and ``closed_loop.summarize`` of them.
    """
    spec, params = policy(feats, res)
    keys, types = closed_loop.episode_keys(seed, cfg.episodes_per_type, len(DOOR_TYPES))
    fn = closed_loop.make_evaluator(env, spec, cfg.eval_steps, record_frames=record_frames)
    out = jax.tree_util.tree_map(np.asarray, jax.device_get(fn(params, keys, types)))
    return out, closed_loop.summarize(out, DOOR_TYPES)


def branch_step(demos: dict, n: int | None = None) -> int:
    """The branch point: the first step at which the gripper holds the handle (after it the door
    types' motions diverge). For demo ``n``, or (``n=None``) the first step at which every demo
    holds it."""
    grasped = np.asarray(demos["grasped"])
    first = grasped.argmax(axis=1)
    return int(first.max() if n is None else first[n])


def replace(cfg: QuickConfig, **kw) -> QuickConfig:
    return dataclasses.replace(cfg, **kw)


# ----------------------------------------------------------------------------- foresight, opened up

@partial(jax.jit, static_argnames=("cfg", "t"))
def carry_at(params, cfg: M.ModelConfig, x, t: int, key):
    """The model's carry *before* step ``t`` of one sequence ``x [T, D]`` read open loop (every
    input is the data; foresight/noise applied as in ``train.predict`` with the same ``key``):
    ``{'rnn': H_t, 'var': o_t^var [D]}``. Also returns the per-step foresight ``aux`` of steps
    ``0..t-1`` (leaves ``[t, ...]``)."""
    keys = jax.random.split(key, x.shape[0])[:t]

    def step(carry, inp):
        x_t, k = inp
        carry, _, _, aux = M.model_step(params, cfg, carry, x_t, k)
        return carry, aux

    return jax.lax.scan(step, M.init_carry(cfg), (x[:t], keys))


def imagine(params, cfg: M.ModelConfig, state, x, horizon: int):
    """``foresight.imagine`` for a model of ``cfg``: read ``x [..., D]`` from ``state`` (``H``),
    then feed back the own mean ``horizon - 1`` times. Returns ``mean, var [..., horizon, D]``
    and ``hidden [..., horizon, Hsum]``; index ``k`` is ``o_{t+k+1}``."""
    mean, var, states = fs.imagine(lambda p, s, i: M.cell(p, cfg, s, i), params, state, x,
                                   horizon)
    hidden = M.hidden_vector(cfg, states)
    return tuple(jnp.moveaxis(a, 0, -2) for a in (mean, var, hidden))


@partial(jax.jit, static_argnames=("cfg",))
def foresight_candidates(params, cfg: M.ModelConfig, carry, x, key):
    """The foresight of one step, every intermediate kept (unbatched ``carry``/``x [D]``).

    Follows ``foresight.refine`` line by line with the same ``key`` (so the same noise), and
    also calls ``refine`` itself so callers can check both agree. Returns a dict:
      noise_std []: f(o_t^var); candidates: pytree of ``[n, H]`` leaves (H_t + f * eps_k);
      mean, var ``[n, T, D]``: each candidate's imagined o_{t+1}..o_{t+T};
      hidden ``[n, T, Hsum]``; cand_stat ``[n]``: the statistic of o_{t+T}^var that is
      minimised; chosen []: argmin; refined: H^_t; refine_chosen / refine_state: ``refine``'s
      own answer.
    """
    fcfg = cfg.foresight
    state = carry["rnn"]
    std = fs.noise_std(carry["var"], fcfg)
    z = fs.candidate_noise(key, state, fcfg)
    cands = fs.add_noise(state, z, std)
    mean, var, hidden = jax.vmap(lambda c: imagine(params, cfg, c, x, fcfg.horizon))(cands)
    stat = fs.variance_statistic(var[:, -1], fcfg)
    chosen = jnp.argmin(stat)
    refined = jax.tree_util.tree_map(lambda a: a[chosen], cands)
    cell_fn = lambda p, s, inp: M.cell(p, cfg, s, inp)  # noqa: E731
    ref_state, ref_aux = fs.refine(cell_fn, params, state, x, carry["var"], key, fcfg)
    return {"noise_std": std, "candidates": cands, "mean": mean, "var": var, "hidden": hidden,
            "cand_stat": stat, "chosen": chosen, "refined": refined,
            "refine_chosen": ref_aux["chosen"], "refine_state": ref_state,
            "refine_cand_var": ref_aux["cand_var"]}


def step_key(key, T: int, t: int):
    """The key ``train.predict`` (and ``carry_at``) gives step ``t`` of a length-``T`` run."""
    return jax.random.split(key, T)[t]
