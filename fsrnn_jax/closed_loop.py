"""Closed-loop evaluation fused with the simulation: one jitted program, vmapped over episodes.

Each control step of an episode, inside a single ``lax.scan``:

    obs = state.obs                               image uint8 [H,W,3] (ray-cast in jit), joints [J]
    x_t = (normalise(joints), encode(image))      [D] = [J + F]
    carry, mean, var, aux = model_step(...)       cell + noise (noise_rnn) / foresight (fsrnn)
    action = denormalise(mean[:J])                the predicted next joints are position targets
    state = env.step(state, action)               MJX physics substeps, grasp rule, metrics

The door type is an argument of ``env.reset`` only; the model never sees it. Parameters are an
argument of the compiled program (not a constant), so every checkpoint of a run is evaluated by
the same executable.

Randomness: episode ``key`` is split into an env key (door placement, start pose) and a model
key; the model's key for step ``t`` is ``fold_in(model_key, t)``. Results of one episode
therefore depend only on its own key, door type and the parameters, never on the batch it
shares (tested).

This module is duck-typed on the environment: anything with ``reset(key, door_type)`` and
``step(state, action)`` returning states with ``obs['image']``, ``obs['joints']``,
``metrics['opening']``, ``metrics['success']`` and ``info['grasped']`` works.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from fsrnn_jax import cae as cae_lib
from fsrnn_jax import models
from fsrnn_jax.normalize import JointNormalizer


@dataclass(frozen=True)
class PolicySpec:
    """The static half of a trained policy (hashable). Its arrays live in ``params``:
    ``{'rnn': model params, 'cae': CAE params}``."""

    model: models.ModelConfig
    cae: cae_lib.CAEConfig
    normalizer: JointNormalizer

    def __post_init__(self):
        J, F = self.normalizer.dim, self.cae.feature_dim
        if self.model.joint_dim != J or self.model.input_dim != J + F:
            raise ValueError(f"model expects joint_dim={self.model.joint_dim}, input_dim="
                             f"{self.model.input_dim}; normaliser/CAE give J={J}, J+F={J + F}")


def policy_input(spec: PolicySpec, cae_params, image, joints):
    """Model input ``x_t [..., D]`` from raw observations (uint8 image ``[..., H, W, 3]``,
    joints ``[..., J]`` in robot units)."""
    feats = cae_lib.encode(cae_params, spec.cae, image)
    return jnp.concatenate([spec.normalizer.normalize(joints), feats], axis=-1)


def policy_step(spec: PolicySpec, params, carry, obs, key):
    """One decision: observations -> (carry, action [J], record of this step)."""
    x = policy_input(spec, params["cae"], obs["image"], obs["joints"])
    carry, mean, var, aux = models.model_step(params["rnn"], spec.model, carry, x, key)
    action = spec.normalizer.denormalize(mean[..., :spec.normalizer.dim])
    rec = {"x": x, "mean": mean, "var": var,
           "hidden": models.hidden_vector(spec.model, carry["rnn"]),
           "chosen": aux["chosen"], "noise_std": aux["noise_std"]}
    return carry, action, rec


def run_episode(env, spec: PolicySpec, params, key, door_type, num_steps: int,
                record_frames: bool = False):
    """One closed-loop episode (pure; vmap it over episodes).

    Args:
      key: the episode's PRNG key. door_type: int32 [] index (hidden from the model).
    Returns:
      dict of per-step arrays ``[num_steps, ...]``: opening, success, grasped, joints
      (observed at step t, before acting), action, x, mean, var (the prediction of ``x_{t+1}``),
      hidden (the model's ``h`` after step t), chosen / noise_std (foresight diagnostics), and
      ``frames`` uint8 [num_steps + 1, H, W, 3] if ``record_frames``; plus scalars
      ``door_type`` and ``final_success``.
    """
    k_env, k_model = jax.random.split(key)
    state = env.reset(k_env, door_type)
    carry = models.init_carry(spec.model)

    def body(c, t):
        state, carry = c
        carry, action, rec = policy_step(spec, params, carry, state.obs,
                                         jax.random.fold_in(k_model, t))
        nxt = env.step(state, action)
        rec.update(joints=state.obs["joints"], action=action,
                   opening=nxt.metrics["opening"], success=nxt.metrics["success"],
                   grasped=nxt.info["grasped"])
        if record_frames:
            rec["frame"] = nxt.obs["image"]
        return (nxt, carry), rec

    _, recs = jax.lax.scan(body, (state, carry), jnp.arange(num_steps))
    if record_frames:
        recs["frames"] = jnp.concatenate([state.obs["image"][None], recs.pop("frame")], 0)
    recs["door_type"] = jnp.asarray(door_type, jnp.int32)
    recs["final_success"] = recs["success"][-1]
    return recs


def make_evaluator(env, spec: PolicySpec, num_steps: int,
                   record_frames: bool = False) -> Callable:
    """The fused batch program: ``fn(params, keys [B, 2] uint32, door_types [B] int32) -> dict``
    of ``[B, ...]`` arrays (see ``run_episode``). Compiled once per batch shape; parameters
    are traced arguments, so any checkpoint with the same structure reuses the executable."""
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")

    def batch(params, keys, door_types):
        ep = lambda k, d: run_episode(env, spec, params, k, d, num_steps, record_frames)  # noqa: E731
        return jax.vmap(ep)(keys, door_types)

    return jax.jit(batch)


def episode_keys(seed: int, episodes_per_type: int, num_types: int = 3):
    """Common random numbers for evaluation: episode ``e`` of door type ``d`` gets
    ``fold_in(fold_in(PRNGKey(seed), d), e)``, so every checkpoint and every model meets the
    same door placements and start poses. Returns (keys [N, 2] uint32, door_types [N] int32),
    type-major, N = num_types * episodes_per_type."""
    if episodes_per_type < 1:
        raise ValueError(f"episodes per type must be >= 1, got {episodes_per_type}")
    base = jax.random.PRNGKey(seed)
    keys = [jax.random.fold_in(jax.random.fold_in(base, d), e)
            for d in range(num_types) for e in range(episodes_per_type)]
    types = np.repeat(np.arange(num_types, dtype=np.int32), episodes_per_type)
    return jnp.stack(keys), jnp.asarray(types)


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval for a binomial proportion (well-behaved at 0 and n)."""
    if n <= 0:
        raise ValueError("n must be positive")
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def summarize(result: dict[str, Any], door_types: tuple[str, ...]) -> dict[str, Any]:
    """Success per door type and overall, with Wilson 95% intervals, from an evaluator result."""
    succ = np.asarray(result["final_success"]) > 0.5
    types = np.asarray(result["door_type"])
    out: dict[str, Any] = {"success": {}, "ci95": {}, "episodes": {}, "final_opening": {}}
    opening = np.asarray(result["opening"])[:, -1]
    groups = [(name, types == i) for i, name in enumerate(door_types)] + [("all", types >= 0)]
    for name, mask in groups:
        n = int(mask.sum())
        if n == 0:
            continue
        k = int(succ[mask].sum())
        out["success"][name] = k / n
        out["ci95"][name] = list(wilson_interval(k, n))
        out["episodes"][name] = n
        out["final_opening"][name] = float(opening[mask].mean())
    return out
