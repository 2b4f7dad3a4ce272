"""What the benchmark runs: start states, the physics rollout's actions, random policies.

The same workloads serve the sections and `benchmarks.profile_step`, so a profile and a table
row time the same program.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs.door import DoorEnv
from fsrnn_jax import cae, closed_loop, models
from fsrnn_jax.normalize import JointNormalizer


def hold_actions(env: DoorEnv, steps: int) -> jax.Array:
    """A smooth joint-space sweep around the start pose [steps, J] (exercises the dynamics)."""
    t = np.arange(steps, dtype=np.float32)[:, None] * env.config.control_dt
    base = np.asarray(env.config.start_pose, np.float32)[None]
    amp = np.array([0.3, 0.2, 0.2, 0.2, 0.0], np.float32)[None]
    return jnp.asarray(base + amp * np.sin(2 * np.pi * 0.5 * t))


def reset_batch(env: DoorEnv, batch: int):
    """`batch` reset worlds (door types cycling push, pull, slide; fixed keys)."""
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    types = jnp.arange(batch, dtype=jnp.int32) % 3
    return jax.jit(jax.vmap(env.reset))(keys, types)


def episode_inputs(batch: int) -> tuple[jax.Array, jax.Array]:
    """Episode keys [batch, 2] and door types [batch] of the closed-loop workloads."""
    keys = jax.random.split(jax.random.PRNGKey(1), batch)
    return keys, jnp.arange(batch, dtype=jnp.int32) % 3


def physics_rollout(env: DoorEnv, steps: int):
    """jitted `rollout(states) -> qpos [B, nq]`: `steps` control steps of a batch of worlds
    under the `hold_actions` sweep, in one scan."""
    acts = hold_actions(env, steps)

    @jax.jit
    def rollout(states):
        def body(s, a):
            return jax.vmap(env.step, in_axes=(0, None))(s, a), ()
        return jax.lax.scan(body, states, acts)[0].data.qpos

    return rollout


def random_policy(env: DoorEnv, model: str, seed: int = 0,
                  encoder_dtype: str = cae.CAEConfig.dtype):
    """(PolicySpec, params) of a randomly initialised policy of the default sizes: it costs the
    same as a trained one. ``encoder_dtype``: the CAE's compute dtype."""
    key = jax.random.PRNGKey(seed)
    cae_cfg = cae.CAEConfig(image_size=env.config.image_size, dtype=encoder_dtype)
    norm = JointNormalizer.from_bounds(env.joint_low, env.joint_high)
    mcfg = models.ModelConfig(model=model, input_dim=norm.dim + cae_cfg.feature_dim,
                              joint_dim=norm.dim)
    k1, k2 = jax.random.split(key)
    spec = closed_loop.PolicySpec(mcfg, cae_cfg, norm)
    return spec, {"rnn": models.init_params(k1, mcfg), "cae": cae.init_params(k2, cae_cfg)}
