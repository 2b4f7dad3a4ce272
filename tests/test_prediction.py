"""fsrnn_jax.analysis.prediction on hand-made arrays with answers worked out by hand."""
import numpy as np
import pytest

from fsrnn_jax.analysis import prediction

GROUPS = {"a": (0, 2), "b": (2, None)}


def test_one_step_errors_hand_made():
    # x[t] = t in every dim (N 1, T 5, D 3). Group a predicts x[t+1] exactly; group b
    # predicts x[t] + 3 (error 2 everywhere). Baseline "stays as it is": error 1.
    T = 5
    x = np.repeat(np.arange(T, dtype=float)[None, :, None], 3, -1)
    mean = x + 1.0
    mean[..., 2] += 2.0
    var = np.full_like(x, 0.25)
    r = prediction.one_step_errors(mean, x, GROUPS, var)
    assert r["a"] == pytest.approx({"error": 0.0, "baseline": 1.0, "std": 0.5})
    assert r["b"] == pytest.approx({"error": 2.0, "baseline": 1.0, "std": 0.5})
    # skip leaves out the first steps: a wrong first prediction does not count
    mean[:, 0] = 100.0
    assert prediction.one_step_errors(mean, x, GROUPS, skip=1)["a"]["error"] == 0.0
    assert prediction.one_step_errors(mean, x, GROUPS)["a"]["std"] is None
    with pytest.raises(ValueError, match="one shape"):
        prediction.one_step_errors(mean[:, :3], x, GROUPS)


def test_imagination_errors_hand_made():
    # x[t] = t (N 1, T 6, D 3), horizon 2. Imagined o_{t+2} = t + 2 in group a (exact) and
    # t in group b (nothing moves: error 2, like the baseline). Phases over the start step:
    # early t in {0, 1}, late t in {2, 3, 4, 5}; only t + 2 <= 5 counts -> late {2, 3}.
    T, H = 6, 2
    x = np.repeat(np.arange(T, dtype=float)[None, :, None], 3, -1)
    im = x + H
    im[..., 2] = x[..., 2]
    t = np.arange(T)[None]
    r = prediction.imagination_errors(im, x, H, GROUPS, {"early": t <= 1, "late": t >= 2})
    assert r["early"]["a"] == {"error": 0.0, "baseline": 2.0, "steps": 2}
    assert r["late"]["b"] == {"error": 2.0, "baseline": 2.0, "steps": 2}
    with pytest.raises(ValueError, match="horizon"):
        prediction.imagination_errors(im, x, T, GROUPS, {"all": t >= 0})


def test_candidate_futures_hand_made():
    # 1 episode, 2 steps, 3 candidates, D 2; futures k at (10k, 0) for k = 0, 1, 2.
    # Step 0: candidates at (1, 0), (9, 0), (21, 5) -> nearest 0, 1, 2: 3 distinct.
    # Step 1: all at (0, 0) -> 0, 0, 0: 1 distinct (not counted when masked out).
    final = np.zeros((1, 2, 3, 2))
    final[0, 0] = [[1, 0], [9, 0], [21, 5]]
    futures = np.zeros((3, 1, 2, 2))
    futures[:, :, :, 0] = (10 * np.arange(3))[:, None, None]
    both = np.ones((1, 2), bool)
    r = prediction.candidate_futures(final, futures, both, (0, None), true_index=[1])
    assert r["share"] == pytest.approx([4 / 6, 1 / 6, 1 / 6])
    assert r["distinct_mean"] == 2.0
    assert r["distinct_share"] == {"1": 0.5, "2": 0.0, "3": 0.5}
    assert r["own_share"] == pytest.approx(1 / 6) and r["steps"] == 2
    first = np.array([[True, False]])
    assert prediction.candidate_futures(final, futures, first, (0, 1))["distinct_mean"] == 3.0
    assert prediction.candidate_futures(final, futures, ~both, (0, 1))["steps"] == 0


def test_choose_by_fit_rule():
    ref = {"arm": 0.01, "gripper": 0.04}
    cands = {0.0: {"arm": 0.008, "gripper": 0.26}, 0.5: {"arm": 0.009, "gripper": 0.04},
             1.0: {"arm": 0.02, "gripper": 0.03}}
    r = prediction.choose_by_fit(cands, ref)
    assert r["choice"] == 0.5 and r["meets_reference"]      # the first that meets rnn's fit
    assert r["worst_ratio"][0.0] == pytest.approx(6.5)
    r = prediction.choose_by_fit({0.0: cands[0.0], 1.0: cands[1.0]}, ref)
    assert r["choice"] == 1.0 and not r["meets_reference"]  # none meets it: the nearest
    with pytest.raises(ValueError, match="lacks"):
        prediction.choose_by_fit({0.0: {"arm": 1.0}}, ref)
