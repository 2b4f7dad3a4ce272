"""Tests for fsrnn_jax.analysis (PCA, Lyapunov exponents, episode events, attractor visits)
and fsrnn_jax.plots.

References are independent of the code under test: closed-form spectra (linear maps, the
logistic and Henon maps), numpy's covariance eigendecomposition, a plain-Python QR loop in
float64, the analytic Jacobian determinant of a tanh RNN, and hand-made episodes.
"""
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tolerances

from fsrnn_jax.analysis import (
    PCA,
    attractors,
    default_frame,
    events,
    fit_pca,
    inverse_transform,
    lyapunov_along,
    lyapunov_spectrum,
    transform,
)

# ----------------------------------------------------------------------------- PCA

def _random_rotation(rng, d):
    q, r = np.linalg.qr(rng.standard_normal((d, d)))
    return q * np.sign(np.diag(r))


def test_pca_closed_form_axes():
    """Data with exactly known principal axes and variances."""
    rng = np.random.default_rng(0)
    d, n = 5, 4000
    rot = _random_rotation(rng, d)
    stds = np.array([3.0, 2.0, 1.0, 0.5, 0.1])
    z = rng.standard_normal((n, d))
    z = (z - z.mean(0)) / z.std(0, ddof=1)  # exactly unit sample variance per coordinate
    z = np.linalg.qr(z)[0] * np.sqrt(n - 1)  # exactly white (orthogonal columns)
    mean = np.array([1.0, -2.0, 0.5, 3.0, 0.0])
    x = mean + (z * stds) @ rot.T  # covariance exactly rot diag(stds^2) rot^T
    x = x - x.mean(0) + mean
    pca = fit_pca(jnp.asarray(x), n_components=3)
    assert isinstance(pca, PCA) and pca.n_components == 3
    np.testing.assert_allclose(pca.mean, mean, atol=1e-5)
    np.testing.assert_allclose(pca.explained_variance, stds[:3] ** 2, rtol=1e-4)
    np.testing.assert_allclose(pca.explained_variance_ratio, stds[:3] ** 2 / np.sum(stds**2),
                               rtol=1e-4)
    # Components equal the rotation's columns up to sign; |cosine| = 1.
    cos = np.abs(np.asarray(pca.components) @ rot[:, :3])
    np.testing.assert_allclose(np.diag(cos), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(pca.components) @ np.asarray(pca.components).T,
                               np.eye(3), atol=1e-5)


def test_pca_matches_numpy_cov_eig_and_sign_convention():
    rng = np.random.default_rng(1)
    x = rng.standard_normal((3, 50, 6)) @ rng.standard_normal((6, 6)) + 2.0  # [n, T, D]
    with tolerances.full_float32():  # against numpy's float64: full float32 on a GPU too
        pca = fit_pca(jnp.asarray(x, jnp.float32), n_components=4)
        z = transform(pca, jnp.asarray(x, jnp.float32))
        full = fit_pca(jnp.asarray(x, jnp.float32), n_components=6)
        back = inverse_transform(full, transform(full, x))
    flat = x.reshape(-1, 6)
    evals, evecs = np.linalg.eigh(np.cov(flat, rowvar=False))
    order = np.argsort(evals)[::-1][:4]
    evals, evecs = evals[order], evecs[:, order].T  # [k, D]
    # numpy reference with the documented sign convention
    lead = evecs[np.arange(4), np.argmax(np.abs(evecs), axis=1)]
    evecs = evecs * np.sign(lead)[:, None]
    np.testing.assert_allclose(pca.explained_variance, evals, rtol=1e-4)
    np.testing.assert_allclose(pca.components, evecs, atol=1e-4)
    comps = np.asarray(pca.components)
    assert np.all(comps[np.arange(4), np.argmax(np.abs(comps), axis=1)] > 0)
    # transform against the numpy projection; shapes [..., D] -> [..., k]
    assert z.shape == (3, 50, 4)
    np.testing.assert_allclose(z, (x - flat.mean(0)) @ evecs.T, atol=1e-3)
    # full-rank PCA reconstructs exactly
    np.testing.assert_allclose(back, x, atol=1e-4)


def test_pca_mask_and_jit():
    rng = np.random.default_rng(2)
    x = rng.standard_normal((4, 30, 3)).astype(np.float32)
    mask = np.ones((4, 30), bool)
    mask[1, 20:] = False
    mask[3, 5:] = False
    padded = np.where(mask[..., None], x, 1e3)  # garbage in padded slots
    got = jax.jit(functools.partial(fit_pca, n_components=2))(padded, mask=mask)
    ref = fit_pca(x[mask], n_components=2)
    np.testing.assert_allclose(got.mean, ref.mean, atol=1e-5)
    np.testing.assert_allclose(got.components, ref.components, atol=1e-5)
    np.testing.assert_allclose(got.explained_variance, ref.explained_variance, rtol=1e-5)


# ----------------------------------------------------------------------------- Lyapunov

def _qr_reference(jacobians, q0):
    """Slow float64 reference: plain Python loop of QR re-orthonormalisation."""
    q = np.asarray(q0, np.float64)
    out = []
    for j in jacobians:
        q, r = np.linalg.qr(np.asarray(j, np.float64) @ q)
        out.append(np.log(np.abs(np.diag(r))))
    return np.asarray(out)


def test_linear_map_exponents_are_log_eigenvalues():
    rng = np.random.default_rng(3)
    p = rng.standard_normal((3, 3))
    a = p @ np.diag([2.0, 0.5, 0.9]) @ np.linalg.inv(p)
    a = jnp.asarray(a, jnp.float32)
    def step(h, u):
        return a @ h

    res = jax.jit(lambda h0: lyapunov_spectrum(step, h0, None, T=200, burn_in=50))(
        jnp.zeros(3))
    expected = np.log([2.0, 0.9, 0.5])
    assert res.per_step.shape == (200, 3) and res.cumulative.shape == (3,)
    # per-step values converge to the log-eigenvalues (float32)
    np.testing.assert_allclose(res.per_step[-50:], np.broadcast_to(expected, (50, 3)),
                               atol=1e-4)
    np.testing.assert_allclose(res.cumulative, expected, atol=1e-4)
    # k < D: leading exponents only; dt scales
    res2 = lyapunov_spectrum(step, jnp.zeros(3), None, T=200, k=1, dt=0.1, burn_in=50)
    np.testing.assert_allclose(res2.cumulative, expected[:1] / 0.1, rtol=1e-4)


def test_logistic_map_ln2():
    with jax.enable_x64(True):
        res = lyapunov_spectrum(lambda x, u: 4.0 * x * (1.0 - x), jnp.asarray(0.3, jnp.float64),
                                None, T=10_000)
        assert res.per_step.dtype == jnp.float64 and res.per_step.shape == (10_000, 1)
        assert abs(float(res.cumulative[0]) - math.log(2.0)) < 0.02
        # per-step values are exactly log|f'(x_t)| in 1-D
        xs = [0.3]
        for _ in range(9):
            xs.append(4 * xs[-1] * (1 - xs[-1]))
        np.testing.assert_allclose(res.per_step[:10, 0], np.log(np.abs(4 - 8 * np.array(xs))),
                                   rtol=1e-10)


def test_henon_map():
    def henon(h, u):
        x, y = h[0], h[1]
        return jnp.stack([1.0 - 1.4 * x**2 + y, 0.3 * x])

    with jax.enable_x64(True):
        res = lyapunov_spectrum(henon, jnp.asarray([0.1, 0.1]), None, T=20_000, burn_in=100)
        lam = np.asarray(res.cumulative)
    assert abs(lam[0] - 0.419) < 0.01
    # |det J| = b exactly, so the exponents sum to ln 0.3
    assert abs(lam.sum() - math.log(0.3)) < 1e-6


def _tanh_rnn(d=6, m=2, seed=4):
    rng = np.random.default_rng(seed)
    w = jnp.asarray(1.5 * rng.standard_normal((d, d)) / np.sqrt(d), jnp.float32)
    u = jnp.asarray(rng.standard_normal((d, m)), jnp.float32)
    b = jnp.asarray(0.1 * rng.standard_normal(d), jnp.float32)
    xs = jnp.asarray(np.sin(np.arange(120)[:, None] * np.array([0.1, 0.23])), jnp.float32)
    def step(h, x):
        return jnp.tanh(w @ h + u @ x + b)

    return step, w, xs


def test_tanh_rnn_sum_equals_logdet_and_matches_reference():
    step, w, xs = _tanh_rnn()
    d = w.shape[0]
    h0 = jnp.full((d,), 0.1)
    res = lyapunov_spectrum(step, h0, xs)
    # reference trajectory and analytic Jacobians J_t = diag(1 - h_{t+1}^2) W
    h, hs = np.asarray(h0, np.float64), []
    wn = np.asarray(w, np.float64)
    step_jit, jac_fn = jax.jit(step), jax.jit(jax.jacfwd(step))
    jacs, logdets = [], []
    for t in range(xs.shape[0]):
        hn = np.asarray(step_jit(jnp.asarray(h, jnp.float32), xs[t]), np.float64)
        jac = np.diag(1.0 - hn**2) @ wn
        if t % 40 == 0:  # the analytic Jacobian is the AD one
            np.testing.assert_allclose(jac_fn(jnp.asarray(h, jnp.float32), xs[t]), jac,
                                       atol=1e-5)
        jacs.append(jac)
        logdets.append(np.sum(np.log(1.0 - hn**2)) + np.linalg.slogdet(wn)[1])
        hs.append(h)
        h = hn
    # sum of exponents = log|det J| at every step, hence on average
    np.testing.assert_allclose(res.per_step.sum(1), logdets, atol=2e-4)
    np.testing.assert_allclose(res.cumulative.sum(), np.mean(logdets), atol=1e-4)
    # whole per-step spectrum against a float64 plain-loop QR
    ref = _qr_reference(jacs, default_frame(d, d))
    np.testing.assert_allclose(res.per_step, ref, atol=2e-3)
    # lyapunov_along on the recorded states = lyapunov_spectrum on the same orbit
    states = jnp.asarray(np.stack(hs), jnp.float32)
    along = jax.jit(lambda s, x: lyapunov_along(step, s, x, k=3))(states, xs)
    np.testing.assert_allclose(along.per_step, ref[:, :3], atol=2e-3)
    # vmap over episodes
    batch = jax.vmap(lambda s, x: lyapunov_along(step, s, x, k=2).per_step)(
        jnp.stack([states, states]), jnp.stack([xs, xs]))
    np.testing.assert_allclose(batch[1], ref[:, :2], atol=2e-3)


def test_pytree_state_and_closed_loop_along():
    """A pytree carry (c, h) and an autonomous (inputs=None) map along given states."""
    step, w, _ = _tanh_rnn(d=4, m=2, seed=5)
    d = 4
    v = jnp.asarray(np.random.default_rng(6).standard_normal((2, d)), jnp.float32)

    def closed(carry, _):  # input = model's own prediction from the carry
        c, h = carry
        h2 = step(h, v @ h)
        return (0.5 * c + h2, h2)

    def closed_flat(z, _):
        c, h = z[:d], z[d:]
        c2, h2 = closed((c, h), None)
        return jnp.concatenate([c2, h2])

    c0, h0 = jnp.zeros(d), jnp.full((d,), 0.2)
    a = lyapunov_spectrum(closed, (c0, h0), None, T=60)
    b = lyapunov_spectrum(closed_flat, jnp.concatenate([c0, h0]), None, T=60)
    np.testing.assert_allclose(a.per_step, b.per_step, atol=1e-5)
    # record the orbit and recompute along it
    zs, f = [jnp.concatenate([c0, h0])], jax.jit(lambda z: closed_flat(z, None))
    for _ in range(59):
        zs.append(f(zs[-1]))
    zs = jnp.stack(zs)
    along = lyapunov_along(closed, (zs[:, :d], zs[:, d:]), None)
    np.testing.assert_allclose(along.per_step, a.per_step, atol=1e-4)


def test_argument_errors():
    with pytest.raises(ValueError):
        lyapunov_spectrum(lambda h, u: h, jnp.zeros(2), None)  # T missing
    with pytest.raises(ValueError):
        lyapunov_spectrum(lambda h, u: h, jnp.zeros(2), None, T=5, k=3)
    with pytest.raises(ValueError):
        lyapunov_along(lambda h, u: h, jnp.zeros((5, 2)), jnp.zeros((4, 1)))


# ----------------------------------------------------------------------------- events

def _hand_episodes():
    """Three 30-step episodes with their events worked out by hand.

    0: grasps at 5, lets go at 10, grasps again at 13; door > 0.02 from 25: delay 20 > 15,
       re-grasp, success -> recovery.
    1: grasps at 8 and holds; door > 0.02 from 12 (0.02 itself at 11 does not count): delay 4,
       success, no recovery.
    2: never grasps, door never moves, failure.
    """
    T = 30
    grasped = np.zeros((3, T), bool)
    grasped[0, 5:10] = True
    grasped[0, 13:] = True
    grasped[1, 8:] = True
    opening = np.zeros((3, T))
    opening[0, 25:] = np.linspace(0.03, 0.6, 5)
    opening[1, 11] = 0.02
    opening[1, 12:] = np.linspace(0.05, 0.7, 18)
    success = np.array([1.0, 1.0, 0.0])
    want = [{"grasp": 5, "onset": 25, "delay": 20, "regrasp": True, "recovery": True},
            {"grasp": 8, "onset": 12, "delay": 4, "regrasp": False, "recovery": False},
            {"grasp": None, "onset": None, "delay": None, "regrasp": False, "recovery": False}]
    return grasped, opening, success, want


def test_episode_events_hand_made():
    grasped, opening, success, want = _hand_episodes()
    for i in range(3):
        assert events.episode_events(grasped[i], opening[i], success[i]) == want[i]
    assert events.first_true(np.array([0, 0, 1, 1])) == 2
    assert events.first_true(np.zeros(4)) is None
    # a late success without re-grasp: delay exactly 15 is not a recovery, 16 is
    g = np.zeros(40, bool)
    g[10:] = True
    for onset, rec in ((25, False), (26, True)):
        op = np.where(np.arange(40) >= onset, 0.5, 0.0)
        assert events.episode_events(g, op, 1.0)["recovery"] is rec


def test_episode_events_batch_matches_scalar():
    grasped, opening, success, want = _hand_episodes()
    b = events.episode_events_batch(grasped[None], opening[None], success[None])  # [1, 3]
    np.testing.assert_array_equal(b["grasp"][0], [5, 8, -1])
    np.testing.assert_array_equal(b["onset"][0], [25, 12, -1])
    np.testing.assert_array_equal(b["delay"][0], [20, 4, -1])
    np.testing.assert_array_equal(b["regrasp"][0], [True, False, False])
    np.testing.assert_array_equal(b["recovery"][0], [True, False, False])
    rng = np.random.default_rng(0)  # random flickering grasps against the scalar function
    g = rng.uniform(size=(4, 6, 25)) < 0.3
    op = np.cumsum(rng.uniform(size=(4, 6, 25)) * 0.004, -1)
    s = rng.uniform(size=(4, 6)) < 0.5
    b = events.episode_events_batch(g, op, s)
    for i in range(4):
        for j in range(6):
            e = events.episode_events(g[i, j], op[i, j], float(s[i, j]))
            assert b["grasp"][i, j] == (-1 if e["grasp"] is None else e["grasp"])
            assert b["onset"][i, j] == (-1 if e["onset"] is None else e["onset"])
            assert b["regrasp"][i, j] == e["regrasp"]
            assert b["recovery"][i, j] == e["recovery"]


def _classes(grasped, opening, success):
    return {k: np.flatnonzero(v).tolist()
            for k, v in events.step_classes(grasped, opening, success).items()}


def test_step_classes_hand_made():
    T = 22
    grasped = np.zeros(T, bool)
    grasped[3:] = True
    opening = np.zeros(T)
    opening[13:16] = [0.05, 0.10, 0.15]   # moving at 13, 14, 15 (increments 0.05)
    opening[16:] = 0.15                   # held again from 16
    opening[17:] += 5e-4                  # increment 5e-4 at 17: below MOVING_EPS, still stalled
    opening[20:] -= 0.01                  # closing at 20 (-0.01): in no class
    never = np.zeros(T)
    # stalled: grasped, >= 3 + 6 = 9, |increment| < 1e-3, before success: 9..12, 16..19, 21
    c = _classes(grasped, opening, never)
    assert c == {"stalled": [9, 10, 11, 12, 16, 17, 18, 19, 21], "moving": [13, 14, 15],
                 "holding": []}
    assert _classes(np.zeros(T, bool), np.zeros(T), never)["stalled"] == []  # never grasped
    np.testing.assert_array_equal(events.stall_onsets(np.stack([grasped, np.zeros(T, bool)]),
                                                      np.stack([opening, opening]),
                                                      np.stack([never, never])), [9, -1])
    np.testing.assert_array_equal(events.onset_steps(opening[None]), [13])
    np.testing.assert_array_equal(events.grasp_steps(np.stack([grasped, ~grasped | True])),
                                  [3, 0])
    # closed-loop steps as the model reads them (the state after step t is read at t + 1)
    np.testing.assert_array_equal(events.observed_steps(np.array([[3, -1], [0, 29]])),
                                  [[4, -1], [1, 30]])


def test_step_classes_on_a_synthetic_success_and_a_stuck_door():
    """A clean success: grasp at 10, the door moves 12..21 (0.1 a step), success latched at 16
    (opening 0.5), held open to the end: no stalled step, moving 12..15, holding 16..29. The
    old "blocked" class (grasped, door still, >= 6 after the grasp) took every held step."""
    T = 30
    grasped = np.arange(T) >= 10
    opening = np.clip((np.arange(T) - 11) * 0.1, 0.0, 1.0)
    success = (opening >= 0.5).astype(float)
    c = _classes(grasped, opening, success)
    assert c == {"stalled": [], "moving": [12, 13, 14, 15], "holding": list(range(16, T))}
    # a stuck door: grasped at 10, never moves, never succeeds: stalled from 16 on
    c = _classes(grasped, np.zeros(T), np.zeros(T))
    assert c == {"stalled": list(range(16, T)), "moving": [], "holding": []}


# ----------------------------------------------------------------------------- attractors

def _attractor_case():
    """Centroids by hand. Demos (T 6): one per type, grasp 1, onset 3; approach states (100,
    100) at t = 0 (in no centroid), the shared span t = 1, 2 at (0, 0), then type 0 at (10, 0),
    type 1 at (0, 10), type 2 at (-10, 0) (a type's centroid from the onset on)."""
    demo_h = np.zeros((3, 6, 2))
    demo_h[:, 0] = 100.0
    demo_h[0, 3:], demo_h[1, 3:], demo_h[2, 3:] = [10, 0], [0, 10], [-10, 0]
    demo_type, demo_grasp, demo_onset = np.array([0, 1, 2]), np.array([1, 1, 1]), \
        np.array([3, 3, 3])
    # online, 6 steps:
    # ep0 (push, grasp 1, success): (1,0) (0,9) (0,8) (9,0) (10,0) -> S 1 1 0 0: first wrong,
    #   then the right one: a switch; last = true.
    # ep1 (pull, grasp 2, success): (0,1) (0,2) (0,9) (0,10) -> S S 1 1: straight to the right
    #   attractor: no wrong visit, no switch (the old rule, labels from the grasp without the
    #   shared class, counted it as visiting two attractors).
    # ep2 (slide, grasp 0, failure): (9,0) x6 -> 0 ...: first wrong, never switches.
    # ep3 (push, never grasps, failure).
    on = np.zeros((4, 6, 2))
    on[0, 1:] = [[1, 0], [0, 9], [0, 8], [9, 0], [10, 0]]
    on[1, 2:] = [[0, 1], [0, 2], [0, 9], [0, 10]]
    on[1, :2] = [10, 0]                         # pre-grasp states on type 0: never counted
    on[2] = [9, 0]
    door = np.array([0, 1, 2, 0])
    success = np.array([1, 1, 0, 0])
    return demo_h, demo_type, demo_grasp, demo_onset, on, door, success


def test_attractor_visits_hand_made():
    demo_h, demo_type, demo_grasp, demo_onset, on, door, success = _attractor_case()
    np.testing.assert_allclose(attractors.centroids(demo_h, demo_type, demo_onset, 3),
                               [[10, 0], [0, 10], [-10, 0]])
    np.testing.assert_allclose(attractors.shared_centroid(demo_h, demo_grasp, demo_onset),
                               [0, 0])
    want = {"switch_given_wrong": 0.5, "switch": 1 / 3, "first_wrong": 2 / 3, "correct": 1.0,
            "multi": 1 / 3, "episodes": 4, "grasped_episodes": 3, "first_wrong_episodes": 2,
            "successes": 2}
    args = (demo_h, demo_type, demo_grasp, demo_onset, on)
    for grasp in ([1, 2, 0, None], np.array([1, 2, 0, -1])):
        r = attractors.attractor_visits(*args, grasp, success, door)
        assert r == pytest.approx(want)
    per = attractors.episode_visits(*args, [1, 2, 0, -1], success, door)
    np.testing.assert_array_equal(per["n_visited"], [2, 1, 1, 0])
    np.testing.assert_array_equal(per["first"], [1, 1, 0, attractors.SHARED])
    np.testing.assert_array_equal(per["switch"], [True, False, False, False])
    # a grasp at the last step leaves no state to label: as never grasped; past it, refused
    last = attractors.episode_visits(*args, [1, 2, 0, 6], success, door)
    for k in per:
        np.testing.assert_array_equal(last[k], per[k])
    with pytest.raises(ValueError, match="at most T'=6"):
        attractors.episode_visits(*args, [1, 2, 0, 7], success, door)
    pooled = attractors.summarise_visits([per, per])
    assert pooled["episodes"] == 8 and pooled["successes"] == 4
    assert pooled["switch_given_wrong"] == 0.5 and pooled["correct"] == 1.0
    none = attractors.attractor_visits(*args, [-1] * 4, success, door)
    assert none["correct"] is None and none["switch_given_wrong"] is None
    # a model that never switches: every episode straight to its own attractor
    straight = np.zeros((3, 6, 2))
    straight[0, 3:], straight[1, 3:], straight[2, 3:] = [10, 0], [0, 10], [-10, 0]
    r = attractors.attractor_visits(demo_h, demo_type, demo_grasp, demo_onset, straight,
                                    [1, 1, 1], [1, 1, 1], [0, 1, 2])
    assert r["switch_given_wrong"] is None and r["switch"] == 0.0 and r["correct"] == 1.0
    with pytest.raises(ValueError, match="door type 2"):
        attractors.centroids(demo_h[:2], demo_type[:2], demo_onset[:2], 3)
    with pytest.raises(ValueError, match="shared region"):
        attractors.shared_centroid(demo_h, demo_onset, demo_onset)
