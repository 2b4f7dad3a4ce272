"""Section `latency`: one control step at batch 1 called from Python, median and p95.

Three rows per model: the simulated step (policy + camera + physics, as in the fused loop)
with the episode state as it is (`State` and carry: ~100 leaves through the jit boundary), the
same step through `closed_loop.make_stepper` (the state packed into one buffer per dtype), and
the policy alone (observation -> action: what a real robot's control loop pays, where the
physics is the world's). Each call is synchronised; dispatch is included.
"""
from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import timing, workloads
from benchmarks.config import BenchConfig
from envs.door import DoorEnv
from fsrnn_jax import closed_loop, models

# Row kinds; each row is "<kind> (<model>)".
KINDS = ("control-step latency", "control-step latency, packed state", "policy-only latency")
MODELS = ("srnn", "fsrnn")


def bench(cfg: BenchConfig, emit: Callable[[list[dict]], None],
          model_names: tuple[str, ...] = MODELS) -> list[dict]:
    env = DoorEnv(cfg.door)
    n_steps = cfg.latency_steps
    rows = []
    for name in model_names:
        spec, params = workloads.random_policy(env, name, encoder_dtype=cfg.encoder_dtype)

        def sim_body(params, state, carry, key, spec=spec):
            carry, action, _ = closed_loop.policy_step(spec, params, carry, state.obs, key)
            return env.step(state, action), carry

        @jax.jit
        def policy_only(params, obs, carry, key, spec=spec):
            return closed_loop.policy_step(spec, params, carry, obs, key)[:2]

        state = env.reset(jax.random.PRNGKey(0), 0)
        carry = models.init_carry(spec.model)
        action = jnp.zeros(env.action_size)
        sim_step = jax.jit(sim_body)
        # The Stepper's model keys are fold_in(key, t) inside its program.
        stepper = closed_loop.make_stepper(env, spec)
        variants = (
            (KINDS[0], lambda x, k, p=params, f=sim_step: f(p, *x, k), (state, carry)),
            (KINDS[1], lambda x, _, p=params, s=stepper: s.step_state(p, x),
             stepper.reset(jax.random.PRNGKey(0), 0)),
            (KINDS[2], lambda x, k, p=params, o=state.obs: policy_only(p, o, x[0], k),
             (carry, action)))
        for kind, step, x in variants:
            ms, tc = timing.latency_ms(step, x, jax.random.PRNGKey(2), n_steps)
            row = dict(section=f"{kind} ({name})", batch=1, compile_s=tc,
                       rate=float(np.median(ms)), unit="ms median",
                       extra=f"p95 {np.percentile(ms, 95):.3f} ms over {n_steps} steps",
                       model=name)
            rows.append(row)
            emit([row])
    return rows
