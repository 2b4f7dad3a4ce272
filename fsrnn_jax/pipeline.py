"""The experiment pipeline as library functions: demos -> features -> trained members -> evaluated.

Every program that trains or evaluates models on the door world (``experiments.train``, the
notebooks' quickstart, ``experiments.reproduce``, the training benchmark) goes through these
functions; the environment and the demonstrations are arguments (this library never imports
``envs``)::

    feats = make_features(images, joints, door_type, normalizer, cae_cfg, cae_tcfg)  # per demo set
    feats = joint_features(joints, door_type, normalizer)   # a world without a camera: no CAE
    xs = member_inputs([feats_a, feats_b], set_index)            # [G, N, T, D]
    params, opt_state, history = train_models(xs, model_cfg, tcfg, seeds, ckpt_every)
    ev = make_evaluator(env, spec, [cfg_rnn, cfg_fsrnn, ...], num_steps)
    keys, types = random_episode_keys(eval_seeds, per_type, set_index)    # [B, G, 2, 2], [B]
    out = ev(eval_params(which, params, cae_params), keys, types)         # {name: [G, B, ...]}

Members: a study trains every model on G = (demo set, training seed) pairs as one vmapped
program (``fsrnn_jax.multiseed``); member ``g`` reads the features of demo set
``set_index[g]`` (one CAE per set, pre-trained once and frozen, shared by every model) and
trains with seed ``seeds[g]``.

Evaluation episodes: a key ``[2, 2]`` = (env reset key, model key) per episode and member
(``closed_loop.split_episode_key``). Members of one demo set meet the same episodes (common
random numbers across models, variants and seeds within a set); each set has its own
evaluation seed. Two distributions: random door placements and start poses
(``random_episode_keys``), and the demonstrations' own placements and start poses
(``demo_episode_keys``: the demos' reset keys, every door type), where reaching is in
distribution and what is measured is the choice at the branch.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from fsrnn_jax import cae as cae_lib
from fsrnn_jax import closed_loop, models, multiseed
from fsrnn_jax import sharding as sharding_lib
from fsrnn_jax import train as train_lib
from fsrnn_jax.normalize import JointNormalizer

# ----------------------------------------------------------------------------- features


# one program per CAE config and chunk shape, whatever the parameters (each demo set's own)
_encode = jax.jit(cae_lib.encode, static_argnames="cfg")


def encode_sequences(cae_params, cae_cfg: cae_lib.CAEConfig | None, normalizer: JointNormalizer,
                     images, joints, chunk: int = 256):
    """Dataset arrays (uint8 ``[N, T, H, W, 3]``, robot joints ``[N, T, J]``) -> model inputs
    ``x [N, T, J + F]`` = (normalised joints, CAE features), encoded in chunks of frames.
    Without a CAE (``cae_cfg`` None: a world without a camera) ``x [N, T, J]`` = the
    normalised joints, and ``images`` is not read (None)."""
    joints = normalizer.normalize(jnp.asarray(joints, jnp.float32))
    if cae_cfg is None:
        return joints
    images = np.asarray(images)
    N, T = images.shape[:2]
    flat = images.reshape((-1,) + images.shape[2:])
    feats = np.concatenate([np.asarray(_encode(cae_params, cae_cfg, flat[i:i + chunk]))
                            for i in range(0, len(flat), chunk)])
    feats = feats.reshape(N, T, cae_cfg.feature_dim)
    return jnp.concatenate([joints, feats], -1)


@dataclass(frozen=True)
class Features:
    """One demonstration set turned into model inputs: ``x [N, T, D]`` = (normalised joints,
    CAE features), with the CAE that made them (pre-trained on the set's frames, frozen).
    A world without a camera has no CAE (``cae_cfg``, ``cae_params`` None) and ``x [N, T, J]``
    is the normalised joints alone."""

    x: np.ndarray
    door_type: np.ndarray  # [N] int32
    cae_cfg: cae_lib.CAEConfig | None
    cae_params: dict | None
    normalizer: JointNormalizer
    cae_history: list

    @property
    def joint_dim(self) -> int:
        return self.normalizer.dim

    @property
    def feature_dim(self) -> int:
        """F: image features per step (0 without a CAE)."""
        return 0 if self.cae_cfg is None else self.cae_cfg.feature_dim

    def encode(self, images, joints):
        """Other demonstrations (``images`` uint8 ``[N, T, H, W, 3]`` or None without a CAE,
        ``joints [N, T, J]``) as inputs ``[N, T, D]`` under this set's normaliser and CAE."""
        return encode_sequences(self.cae_params, self.cae_cfg, self.normalizer, images, joints)


def joint_features(joints, door_type, normalizer: JointNormalizer) -> Features:
    """The features of a world without a camera: ``x [N, T, J]`` = the normalised joints
    ``joints [N, T, J]`` (robot units), no CAE."""
    joints = np.asarray(joints, np.float32)
    if joints.ndim != 3 or joints.shape[-1] != normalizer.dim:
        raise ValueError(f"joints must be [N, T, J={normalizer.dim}], got {joints.shape}")
    x = np.asarray(encode_sequences(None, None, normalizer, None, joints))
    return Features(x, np.asarray(door_type, np.int32), None, None, normalizer, [])


def make_features(images, joints, door_type, normalizer: JointNormalizer,
                  cae_cfg: cae_lib.CAEConfig, cae_tcfg: cae_lib.CAETrainConfig,
                  progress: bool = False, cae_params=None) -> Features:
    """Pre-train the CAE on every frame of ``images`` uint8 ``[N, T, H, W, 3]`` (unless
    ``cae_params`` are given, e.g. restored), then encode the sequences. ``cae_cfg``'s image
    size is taken from the images."""
    images = np.asarray(images)
    if images.ndim != 5 or images.shape[-1] != 3 or images.shape[2] != images.shape[3]:
        raise ValueError(f"images must be uint8 [N, T, H, H, 3], got {images.shape}")
    if np.shape(joints)[:2] != images.shape[:2]:
        raise ValueError(f"joints {np.shape(joints)} and images {images.shape} disagree on "
                         f"[N, T]")
    cae_cfg = dataclasses.replace(cae_cfg, image_size=images.shape[2])
    history = []
    if cae_params is None:
        cae_params, history = cae_lib.train_cae(images.reshape((-1,) + images.shape[2:]),
                                                cae_cfg, cae_tcfg, progress=progress)
    x = encode_sequences(cae_params, cae_cfg, normalizer, images, joints)
    return Features(np.asarray(x), np.asarray(door_type, np.int32), cae_cfg, cae_params,
                    normalizer, history)


def model_config(feats: Features, model_cfg: models.ModelConfig) -> models.ModelConfig:
    """``model_cfg`` with its input and joint sizes set from the features."""
    return dataclasses.replace(model_cfg, input_dim=int(feats.x.shape[-1]),
                               joint_dim=feats.joint_dim)


# ----------------------------------------------------------------------------- training

def member_inputs(features: Sequence[Features], set_index: Sequence[int]) -> np.ndarray:
    """Each member's training data: ``[G, N, T, D]``, member g = ``features[set_index[g]].x``.
    All sets must have the same shape (same demo count, length and feature size)."""
    shapes = {f.x.shape for f in features}
    if len(shapes) != 1:
        raise ValueError(f"demo sets differ in shape {sorted(shapes)}: they cannot be trained "
                         f"as one vmapped program")
    return np.stack([features[int(i)].x for i in set_index])


def train_models(xs, model_cfg: models.ModelConfig, tcfg: train_lib.TrainConfig,
                 seeds: Sequence[int], ckpt_every: int,
                 on_checkpoint: Callable[[int, dict, tuple], None] | None = None,
                 progress: Callable[[int], None] | None = None):
    """Train G members of one model as ONE vmapped program (``multiseed.train_seeds``):
    member g trains on ``xs[g]`` (``xs [G, N, T, D]``, or ``[N, T, D]`` shared) with training
    seed ``seeds[g]``. Returns ``(params [G, ...], opt_state [G, ...], history)``."""
    return multiseed.train_seeds(xs, model_cfg, tcfg, seeds, ckpt_every, on_checkpoint,
                                 progress)


# ----------------------------------------------------------------------------- evaluation

def union_params(p: dict, template: dict) -> dict:
    """``p`` with every leaf of ``template`` it lacks added as zeros (e.g. the variance head of
    rnn/noise_rnn, which ignore it), so all models share one parameter structure."""
    out = dict(p)
    for k, v in template.items():
        if k not in out:
            out[k] = jax.tree_util.tree_map(np.zeros_like, v)
        elif isinstance(v, dict):
            out[k] = union_params(out[k], v)
    return out


def eval_params(which: int, rnn_params, cae_params, noise_stds=None) -> dict:
    """The ``params`` argument of ``make_evaluator``'s program: model ``which`` of its list,
    rnn params ``[G, ...]`` (union structure: ``union_params``), CAE params ``[G, ...]`` (None
    for a world without a camera); ``noise_stds [len(cfgs)]``: every model's noise std, in
    place of its config's (None: the configs')."""
    if which < 0:
        raise ValueError(f"which must be a model's index (>= 0), got {which}")
    out = {"which": jnp.int32(which), "rnn": rnn_params, "cae": cae_params}
    if noise_stds is not None:
        out["noise"] = np.asarray(noise_stds, np.float32)
    return out


def make_evaluator(env, spec: closed_loop.PolicySpec, cfgs: Sequence[models.ModelConfig],
                   num_steps: int, record_state: bool = False,
                   devices=None) -> closed_loop.Evaluator:
    """ONE fused program for several models of one state structure (the four models and their
    foresight variants), vmapped over members and episodes::

        fn(eval_params(which, rnn [G, ...], cae [G, ...]), keys [B, G, 2, 2], door_types [B])
            -> dict of [G, B, ...]   (closed_loop.run_episodes' record)

    ``closed_loop.run_episodes`` (camera, CAE, model, physics in one scan) with its model step
    replaced by ``lax.switch(branch_of[which], [models.model_step(., cfg, .) for each distinct
    cfg])``: configs equal up to their noise std share one branch. ``which`` is not batched,
    so only the selected model runs, and the physics is compiled once for all models.
    The configs' ``hidden_noise_std`` reach the program as an argument, not as constants
    (``params['noise'] [len(cfgs)]`` float32, added by the Evaluator itself unless the call
    passes it, ``eval_params(..., noise_stds)``): a
    noise-matched variant's std is measured in training (and differs between runs on a GPU,
    whose training is not bitwise repeatable), and the compiled program, the same for any
    value, is then read from the persistent compilation cache.
    The episode axis is split over ``devices`` (default every visible device; see
    ``closed_loop.make_evaluator``). The candidate variances of the foresight are not
    recorded (their size differs between variants)."""
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")

    split = [models.split_noise_std(c) for c in cfgs]
    static, noise = [c for c, _ in split], np.asarray([n for _, n in split], np.float32)
    # configs equal once their std is an argument (noise_rnn and its noise-matched variant; a
    # model and an evaluation-only variant of its config) share one branch: each branch is
    # compiled, whether or not it runs
    unique = list(dict.fromkeys(static))
    branch_of = np.asarray([unique.index(c) for c in static], np.int32)

    def model_step(rp, carry, x, key):
        std = rp["noise"][rp["which"]]

        def branch(cfg):
            def f(p, c, xx, k):
                c, mean, var, aux = models.model_step(p, cfg, c, xx, k, std)
                return c, mean, var, {k_: v for k_, v in aux.items() if k_ != "cand_var"}
            return f
        return jax.lax.switch(jnp.asarray(branch_of)[rp["which"]],
                              [branch(c) for c in unique], rp["rnn"], carry, x, key)

    def one_episode(which, noise_stds, p, cae, state, carry, k_model, t):
        params = {"rnn": {"which": which, "noise": noise_stds, "rnn": p}, "cae": cae}
        return closed_loop.episode_step(env, spec, params, state, carry, k_model, t, False,
                                        record_state, model_step)

    def batch(params, keys, types):
        keys = jnp.swapaxes(keys, 0, 1)  # [G, B, 2, 2]
        start = jax.vmap(jax.vmap(lambda k, d: closed_loop.episode_start(env, spec, k, d)),
                         in_axes=(0, None))(keys, types)
        over_episodes = jax.vmap(one_episode, in_axes=(None, None, None, None, 0, 0, 0, None))
        over_members = jax.vmap(over_episodes, in_axes=(None, None, 0, 0, 0, 0, 0, None))
        return closed_loop.run_episodes(
            start, lambda *c: over_members(params["which"], params["noise"], params["rnn"],
                                           params["cae"], *c), types, num_steps)

    def prepare(params):
        given = params.get("noise")
        if given is None and np.isnan(noise).any():
            raise ValueError("this evaluator's configs leave a noise std undefined (NaN): "
                             "pass every model's std, eval_params(..., noise_stds)")
        if given is not None and np.shape(given) != noise.shape:
            raise ValueError(f"noise_stds must have one std per model ({noise.shape[0]}), got "
                             f"shape {np.shape(given)}")
        return {"noise": noise, **params}

    return closed_loop.Evaluator(batch, sharding_lib.batch_mesh(devices), out_axis=1,
                                 prepare=prepare)


def _by_member(per_set: np.ndarray, set_index: Sequence[int]) -> np.ndarray:
    """Per-set episode keys ``[n_sets, B, 2, 2]`` -> ``[B, G, 2, 2]`` for the members."""
    return np.ascontiguousarray(np.moveaxis(per_set[np.asarray(set_index)], 0, 1))


def random_episode_keys(eval_seeds: Sequence[int], per_type: int, set_index: Sequence[int],
                        num_types: int = 3):
    """Random door placements and start poses: set s uses ``closed_loop.episode_keys(
    eval_seeds[s], per_type)`` (split into env and model keys). Returns keys ``[B, G, 2, 2]``
    and door types ``[B]`` (type-major, B = num_types * per_type)."""
    per_set = []
    for seed in eval_seeds:
        keys, types = closed_loop.episode_keys(int(seed), per_type, num_types)
        per_set.append(np.asarray(jax.vmap(lambda k: jnp.stack(
            closed_loop.split_episode_key(k)))(keys)))
    return _by_member(np.stack(per_set), set_index), np.asarray(types)


def demo_episode_keys(reset_keys: Sequence[np.ndarray], repeats: int, seed: int,
                      set_index: Sequence[int], num_types: int = 3):
    """The demonstrations' own placements and start poses: for set s, every distinct reset key
    of its demos (``reset_keys[s]`` uint32 ``[N, 2]``; the door types of one demo index share
    a key), each door type, ``repeats`` model keys (``fold_in(fold_in(PRNGKey(seed), p), r)``;
    only noise_rnn and fsrnn draw from them). Returns keys ``[B, G, 2, 2]``, door types
    ``[B]`` (type-major, B = num_types * placements * repeats) and the placement index of each
    episode ``[B]``."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    per_set, counts = [], set()
    for rk in reset_keys:
        _, first = np.unique(np.asarray(rk, np.uint32), axis=0, return_index=True)
        places = np.asarray(rk, np.uint32)[np.sort(first)]  # distinct, in demo order
        counts.add(len(places))
        base = jax.random.PRNGKey(seed)
        eps = [np.stack([places[p], np.asarray(jax.random.fold_in(jax.random.fold_in(
            base, p), r))]) for _ in range(num_types) for p in range(len(places))
            for r in range(repeats)]
        per_set.append(np.stack(eps))
    if len(counts) != 1:
        raise ValueError(f"demo sets have different numbers of placements {sorted(counts)}")
    P = counts.pop()
    types = np.repeat(np.arange(num_types, dtype=np.int32), P * repeats)
    placement = np.tile(np.repeat(np.arange(P), repeats), num_types)
    return _by_member(np.stack(per_set).astype(np.uint32), set_index), types, placement


def evaluate(env, spec: closed_loop.PolicySpec, params: dict, keys, door_types,
             num_steps: int, record_frames: bool = False, devices=None) -> dict:
    """One policy (``params = {'rnn': ..., 'cae': ...}``) on episodes ``keys [B, 2]`` (or
    ``[B, 2, 2]``), ``door_types [B]``: ``closed_loop.make_evaluator``'s record as numpy."""
    fn = closed_loop.make_evaluator(env, spec, num_steps, record_frames=record_frames,
                                    devices=devices)
    return jax.tree_util.tree_map(np.asarray, jax.device_get(fn(params, keys, door_types)))
