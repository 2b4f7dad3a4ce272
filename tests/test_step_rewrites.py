"""step_rewrites against plain Python loops and numpy, and the door physics rewritten."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest_env import expert_demos

from envs.door import DoorConfig, DoorEnv, batched_rollout_actions
from envs.physics import PhysicsConfig, resolve_linalg
from envs.step_rewrites import count_primitives, count_while_loops, fixed_trip_loops, rewrite

TOL = 1e-6


def newton_sqrt(a):
    """sqrt(a) by Newton's method to a tolerance: a while loop with a data-dependent trip count."""
    def cond(c):
        x, it = c
        return (jnp.abs(x * x - a) > TOL * a) & (it < 50)

    def body(c):
        x, it = c
        return 0.5 * (x + a / x), it + 1

    return jax.lax.while_loop(cond, body, (a, jnp.int32(0)))


def newton_sqrt_python(a: float, max_trips: int):
    """Reference: the same iteration as a plain Python loop, stopped at max_trips trips."""
    x, it = np.float32(a), 0
    while abs(x * x - a) > TOL * a and it < 50 and it < max_trips:
        x, it = np.float32(0.5 * (x + a / x)), it + 1
    return x, it


@pytest.mark.parametrize("trips", [3, 50])
def test_fixed_trips_match_a_python_loop_per_element_under_vmap(trips):
    a = jnp.asarray([0.5, 2.0, 9.0, 1e4], jnp.float32)  # need 3 .. 11 trips
    x, it = jax.jit(jax.vmap(fixed_trip_loops(newton_sqrt, trips)))(a)
    ref = [newton_sqrt_python(float(v), trips) for v in a]
    np.testing.assert_allclose(x, [r[0] for r in ref], rtol=1e-6)
    np.testing.assert_array_equal(it, [r[1] for r in ref])
    if trips == 50:  # enough trips: the same as the while loop itself
        x_w, it_w = jax.jit(jax.vmap(newton_sqrt))(a)
        np.testing.assert_array_equal(x, x_w)
        np.testing.assert_array_equal(it, it_w)
    else:
        assert (np.asarray(it) == trips).sum() >= 2  # some elements were cut short


def test_the_rewritten_function_has_no_while_loop_and_keeps_pytrees():
    def fn(d):
        x, it = newton_sqrt(d["a"])
        return {"x": x + d["b"], "trips": it}

    d = {"a": jnp.float32(2.0), "b": jnp.float32(1.0)}
    assert count_while_loops(fn, d) == 1
    fixed = fixed_trip_loops(fn, 10)
    assert count_while_loops(fixed, d) == 0
    out = fixed(d)
    assert set(out) == {"x", "trips"}
    np.testing.assert_allclose(out["x"], np.sqrt(2.0) + 1.0, rtol=1e-6)


def test_bad_trips_and_hidden_loops_raise():
    with pytest.raises(ValueError, match="while_trips must be None or an int >= 1"):
        fixed_trip_loops(newton_sqrt, 0)
    with pytest.raises(ValueError, match="while_trips must be None or an int >= 1"):
        fixed_trip_loops(newton_sqrt, 2.0)
    with pytest.raises(ValueError, match="unroll_linalg must be an int >= 0"):
        rewrite(newton_sqrt, unroll_linalg=-1)

    def loop_in_cond(a):
        return jax.lax.cond(a > 0, lambda v: newton_sqrt(v)[0], lambda v: v, a)

    with pytest.raises(NotImplementedError, match="inside a 'cond'"):
        fixed_trip_loops(loop_in_cond, 5)(jnp.float32(2.0))


def test_unrolled_cholesky_and_triangular_solves_match_numpy_under_vmap():
    """cho_factor / cho_solve / solve_triangular (all four triangle x transpose cases) written out
    agree with float64 numpy on random SPD matrices; larger matrices keep the library call."""
    rng = np.random.default_rng(0)
    g = rng.normal(size=(5, 8, 8))
    spd = (g @ np.swapaxes(g, -1, -2) + 8 * np.eye(8)).astype(np.float32)
    rhs = rng.normal(size=(5, 8, 3)).astype(np.float32)

    def fn(a, b):
        c = jax.scipy.linalg.cho_factor(a)
        tri = jnp.tril(a)
        outs = [jax.scipy.linalg.cho_solve(c, b)]
        for lower in (True, False):
            for trans in (0, 1):
                m = tri if lower else tri.T
                outs.append(jax.scipy.linalg.solve_triangular(m, b, lower=lower, trans=trans))
        return jnp.linalg.cholesky(a), outs

    fused = rewrite(fn, unroll_linalg=8)
    assert count_primitives(fn, spd[0], rhs[0])["cholesky"] == 2
    assert count_primitives(fused, spd[0], rhs[0]) == {"while": 0, "cholesky": 0,
                                                       "triangular_solve": 0}
    assert count_primitives(rewrite(fn, unroll_linalg=7), spd[0], rhs[0])["cholesky"] == 2
    chol, outs = jax.jit(jax.vmap(fused))(spd, rhs)
    a64, b64 = spd.astype(np.float64), rhs.astype(np.float64)
    np.testing.assert_allclose(chol, np.linalg.cholesky(a64), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(outs[0], np.linalg.solve(a64, b64), rtol=1e-4, atol=1e-5)
    k = 1
    for lower in (True, False):
        for trans in (0, 1):
            m = np.tril(a64) if lower else np.swapaxes(np.tril(a64), -1, -2)
            m = np.swapaxes(m, -1, -2) if trans else m
            np.testing.assert_allclose(outs[k], np.linalg.solve(m, b64), rtol=1e-4, atol=1e-5)
            k += 1


def test_door_physics_with_both_rewrites_matches_mjx_as_it_is():
    """A push demo replayed on its own door and on the (blocked) pull door, where the solver works
    hardest: solver_loop 'fixed' + linalg 'unrolled' against MJX unchanged, same program
    otherwise. (The fixed loop alone is bitwise equal here; the written-out factorisations round
    differently. Two programs only, to keep the suite's compile time down.)"""
    demos = expert_demos()
    keys = jnp.asarray(demos["reset_keys"][[0, 0]])
    types = jnp.asarray([0, 1], jnp.int32)
    actions = jnp.asarray(demos["actions"][[0, 0]])
    out = {}
    for loop, linalg in (("while", "library"), ("fixed", "unrolled")):
        phys = PhysicsConfig(solver_loop=loop, linalg=linalg)
        env = DoorEnv(DoorConfig(image_size=16, render=False, physics=phys))
        replay = jax.jit(batched_rollout_actions(env))
        out[loop] = jax.device_get(replay(keys, types, actions))
    counts = count_primitives(env.step, env.reset(jax.random.PRNGKey(0), 0),
                              jnp.zeros(env.action_size))
    assert counts == {"while": 0, "cholesky": 0, "triangular_solve": 0}
    base = out["while"]
    assert base["success"].tolist() == [1.0, 0.0]  # it opened one door, not the other
    # contacts amplify float32 rounding over 64 steps: 6e-5 here, the same size as between two
    # XLA fusions of the unchanged code (render on/off)
    np.testing.assert_allclose(out["fixed"]["qpos"], base["qpos"], atol=5e-4)
    np.testing.assert_array_equal(out["fixed"]["grasped"], base["grasped"])
    np.testing.assert_array_equal(out["fixed"]["success"], base["success"])
    with pytest.raises(ValueError, match="solver_loop must be one of"):
        dataclasses.replace(env.config.physics, solver_loop="scan")
    with pytest.raises(ValueError, match="linalg must be one of"):
        dataclasses.replace(env.config.physics, linalg="cusolver")


def test_auto_linalg_is_the_library_on_the_cpu_and_unrolled_elsewhere():
    assert resolve_linalg("auto", "cpu") == "library"
    assert resolve_linalg("auto", "gpu") == "unrolled"
    assert resolve_linalg("library", "gpu") == "library"
    assert resolve_linalg("unrolled", "cpu") == "unrolled"
    assert DoorConfig().physics.linalg == "auto"
    assert resolve_linalg("auto") == ("library" if jax.default_backend() == "cpu" else "unrolled")
    with pytest.raises(ValueError, match="linalg must be one of"):
        resolve_linalg("fused", "cpu")
