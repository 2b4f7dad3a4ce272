"""fixed_trip_loops against plain Python loops, and the door physics with the solver's loop fixed."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest_env import expert_demos
from envs.door import DoorConfig, DoorEnv, rollout_actions
from envs.step_rewrites import count_while_loops, fixed_trip_loops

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
    with pytest.raises(ValueError, match="trips must be an int >= 1"):
        fixed_trip_loops(newton_sqrt, 0)
    with pytest.raises(ValueError, match="trips must be an int >= 1"):
        fixed_trip_loops(newton_sqrt, 2.0)

    def loop_in_cond(a):
        return jax.lax.cond(a > 0, lambda v: newton_sqrt(v)[0], lambda v: v, a)

    with pytest.raises(NotImplementedError, match="inside a 'cond'"):
        fixed_trip_loops(loop_in_cond, 5)(jnp.float32(2.0))


def test_door_physics_with_the_fixed_solver_loop_matches_the_while_loop():
    """A push demo replayed on its own door and on the (blocked) pull door, where the solver works
    hardest: the same program with solver_loop 'fixed' and 'while' gives the same states."""
    demos = expert_demos()
    keys = jnp.asarray(demos["reset_keys"][[0, 0]])
    types = jnp.asarray([0, 1], jnp.int32)
    actions = jnp.asarray(demos["actions"][[0, 0]])
    out = {}
    for loop in ("while", "fixed"):
        env = DoorEnv(DoorConfig(image_size=16, render=False, solver_loop=loop))
        n_while = count_while_loops(env.step, env.reset(jax.random.PRNGKey(0), 0),
                                    jnp.zeros(env.action_size))
        assert n_while == (1 if loop == "while" else 0)
        replay = jax.jit(jax.vmap(lambda k, d, a: rollout_actions(env, k, d, a)))
        out[loop] = jax.device_get(replay(keys, types, actions))
    np.testing.assert_allclose(out["fixed"]["qpos"], out["while"]["qpos"], atol=1e-6)
    np.testing.assert_array_equal(out["fixed"]["grasped"], out["while"]["grasped"])
    assert out["while"]["success"].tolist() == [1.0, 0.0]  # it opened one door, not the other
    with pytest.raises(ValueError, match="solver_loop must be one of"):
        DoorEnv(dataclasses.replace(env.config, solver_loop="scan"))
