"""Tests for fsrnn_jax.diagnostics on hand-made arrays whose answers are worked out by hand
(the worked values are in each test's comments)."""
import json
import math

import numpy as np
import pytest

from fsrnn_jax import diagnostics

D = 6  # 4 arm joints, gripper, 1 feature


def test_groups_split_the_dims():
    sl = {n: diagnostics.group_slice(n) for n in diagnostics.GROUPS}
    assert [list(range(D))[s] for s in sl.values()] == [[0, 1, 2, 3], [4], [5]]


def test_variance_split_hand_made():
    # TRANSIENT = 5. demo 0: grasp 14, onset 17, T 30. Observation-step windows: approach
    # 6..11, branch 12..20, after 22..29 -> var indices 5..10, 11..19, 21..28 (var[29]
    # unused). Arm var[0] = 100 (the start-up transient: observation step 1), var[t] = t
    # after: approach mean(5..10) = 7.5, branch mean(11..19) = 15, after mean(21..28) = 24.5;
    # peak after the transient at var[28] = observation step 29. Gripper 100 on var[11..19],
    # else 1: 1, 100, 1; peak at step 12. Feature 3 everywhere.
    # demo 1: grasp 8 (approach 6..5 empty: left out), onset 10, everything 7 (arm, feature)
    # and 1 (gripper); peaks at step 6 (the first maximum after the transient).
    assert diagnostics.TRANSIENT == 5
    T = 30
    var = np.zeros((2, T, D))
    var[0, :, :4] = np.arange(T)[:, None]
    var[0, 0, :4] = 100.0
    var[0, :, 4] = 1.0
    var[0, 11:20, 4] = 100.0
    var[0, :, 5] = 3.0
    var[1, :, :4] = 7.0
    var[1, :, 4] = 1.0
    var[1, :, 5] = 7.0
    r = diagnostics.variance_split(var, np.array([14, 8]), np.array([17, 10]))
    assert r["arm"] == pytest.approx({"approach": 7.5, "branch": (15 + 7) / 2,
                                      "after": (24.5 + 7) / 2,
                                      "branch_over_approach": 11 / 7.5,
                                      "branch_over_after": 11 / 15.75,
                                      "peak_step_mean": (29 + 6) / 2})
    assert r["gripper"] == pytest.approx({"approach": 1.0, "branch": 50.5, "after": 1.0,
                                          "branch_over_approach": 50.5,
                                          "branch_over_after": 50.5,
                                          "peak_step_mean": (12 + 6) / 2})
    assert r["features"]["approach"] == 3.0 and r["features"]["branch"] == 5.0
    assert (r["grasp_mean"], r["onset_mean"], r["n_demos"]) == (11.0, 13.5, 2)
    json.dumps(r)
    assert "arm variance 7.5 approach" in diagnostics.describe("variance_split", r)
    with pytest.raises(ValueError, match="grasp and an onset"):
        diagnostics.variance_split(var, np.array([8, -1]), np.array([10, 5]))


def test_the_approach_window_leaves_out_the_start_up_transient():
    # A constructed variance curve: the first prediction (observation step 1) is 20x the
    # approach's, the branch exactly 2x the approach, the after-phase equal to the approach.
    # Grasp 20, onset 24, T 40: approach 6..17 (12 steps), branch 18..27, after 29..39.
    # With step 1 in the approach, its mean would be (20 + 12 * 1) / 13 = 2.46 and the
    # branch/approach ratio 0.81 instead of 2.
    T, g, o = 40, 20, 24
    obs = np.ones(T)
    obs[1] = 20.0
    obs[g - 2:o + 4] = 2.0
    var = np.zeros((1, T, D))
    var[0, :-1] = obs[1:, None]              # var[t] is the variance of observation step t+1
    r = diagnostics.variance_split(var, np.array([g]), np.array([o]))
    assert r["arm"]["branch_over_approach"] == pytest.approx(2.0)
    assert r["arm"]["branch_over_after"] == pytest.approx(2.0)
    assert 1 + diagnostics.TRANSIENT <= r["arm"]["peak_step_mean"] == g - 2
    w = diagnostics.windows(T, np.array([g]), np.array([o]))
    assert np.flatnonzero(w["approach"][0]).tolist() == list(range(6, 18))


def _trigger_record():
    # one episode, T 30: grasp at 3; door moves at 13, 14, 15 (+0.05 each), stuck 16..19,
    # moves again 20..23 (+0.1 each: 0.55 at 23, success latched from 23), held to the end.
    # Classes (states t in 1..27; the model reads state t at step t + 1, its f at t + 2 lies
    # past the end for t >= 28): stalled (grasped, >= 3 + 6 = 9, door still, before success)
    # 9..12 and 16..19; moving 13, 14, 15, 20, 21, 22; holding 23..27.
    T = 30
    grasped = np.zeros((1, 1, T), bool)
    grasped[..., 3:] = True
    opening = np.zeros((1, 1, T))
    opening[..., 13:16] = [0.05, 0.10, 0.15]
    opening[..., 16:20] = 0.15
    opening[..., 20:24] = [0.25, 0.35, 0.45, 0.55]
    opening[..., 24:] = 0.55
    success = (opening >= 0.5).astype(float)
    f = np.arange(T, dtype=float)[None, None] / 100          # f[t] = t / 100
    f[..., 11] = 0.2                                         # a rise once the stall is read
    var = np.zeros((1, 1, T, D))
    var[..., :4] = np.arange(T)[:, None] * 1e-3              # arm var[t] = t * 1e-3
    var[..., 4] = 1.0
    var[..., 5] = 2.0
    return {"grasped": grasped, "opening": opening, "success": success, "f": f, "var": var}


def test_trigger_hand_made():
    # The response to state t: f[t + 2], var[t + 1]. Stalled states 9..12, 16..19 -> f[11..14],
    # f[18..21] = 0.20, 0.12, 0.13, 0.14, 0.18..0.21: sum 1.37 / 8; moving 13..15, 20..22 ->
    # f 15..17, 22..24: 1.17 / 6; holding 23..27 -> f 25..29: 1.35 / 5. Arm var[t + 1]: stalled
    # mean(10..13, 17..20) = 15 e-3; moving mean(14..16, 21..23) = 18.5 e-3.
    # Stall onset 9: f[10] = 0.10 read the state before it; max f[11..15] = 0.2 >= 1.3 * 0.10.
    r = diagnostics.trigger(_trigger_record())
    assert (r["n_stalled"], r["n_moving"], r["n_holding"]) == (8, 6, 5)
    assert r["f"]["stalled"] == pytest.approx(1.37 / 8)
    assert r["f"]["moving"] == pytest.approx(1.17 / 6)
    assert r["f"]["holding"] == pytest.approx(1.35 / 5)
    assert r["f"]["stalled_over_moving"] == pytest.approx(1.37 / 8 / (1.17 / 6))
    assert r["var"]["arm"]["stalled"] == pytest.approx(15e-3)
    assert r["var"]["arm"]["moving"] == pytest.approx(18.5e-3)
    assert r["var"]["gripper"] == {"stalled": 1.0, "moving": 1.0, "holding": 1.0,
                                   "stalled_over_moving": 1.0}
    assert (r["stall_rise"], r["stalled_episodes"]) == (1.0, 1)
    json.dumps(r)
    assert "f rises" in diagnostics.describe("trigger", r)
    rec = _trigger_record()
    rec["f"] = np.full_like(rec["f"], 0.1)                    # a constant f never rises
    assert diagnostics.trigger(rec)["stall_rise"] == 0.0
    rec["f"] = np.zeros_like(rec["f"])                        # no foresight: f = 0
    r = diagnostics.trigger(rec)
    assert r["f"]["stalled_over_moving"] is None
    assert (r["stall_rise"], r["stalled_episodes"]) == (None, 0)   # nothing to rise
    rec["opening"] = np.zeros_like(rec["opening"])            # door never moves
    rec["success"] = np.zeros_like(rec["success"])
    r = diagnostics.trigger(rec)
    assert r["n_moving"] == 0 and r["f"]["moving"] is None and r["n_holding"] == 0
    with pytest.raises(ValueError, match="lacks"):
        diagnostics.trigger({"grasped": rec["grasped"]})


def test_f_distribution_hand_made():
    f = np.linspace(0.05, 0.15, 101)
    r = diagnostics.f_distribution(f, 0.05, 0.15)
    assert r["percentiles"]["5"] == pytest.approx(0.055)
    assert r["coverage"] == pytest.approx(0.9)
    assert diagnostics.f_distribution(np.full(10, 0.05), 0.05, 0.15)["coverage"] == 0.0
    assert diagnostics.f_distribution(f, 0.05, 0.15, mask=f > 1)["steps"] == 0


def test_candidate_diversity_hand_made():
    # 3 candidates, horizon 2, 2 steps. Step 0 final arm means (0,0), (6,0), (0,8) in the
    # first two arm dims: centroid (2, 8/3); distances 10/3, sqrt(208)/3, sqrt(292)/3; max
    # pairwise |(6,0) - (0,8)| = 10. Step 1: all equal -> 0. Gripper / features differ wildly
    # and must not count; horizon step 0 must not count either.
    mean = np.zeros((3, 2, 2, D))
    mean[:, 0] = np.random.default_rng(0).normal(size=(3, 2, D)) * 50
    mean[:, -1, 0, :2] = [[0, 0], [6, 0], [0, 8]]
    mean[:, -1, :, 4:] = np.arange(3)[:, None, None] * 100.0
    cen0 = (10 + math.sqrt(208) + math.sqrt(292)) / 9
    r = diagnostics.candidate_diversity({"mean": mean}, branch=np.array([True, False]))
    assert r["centroid"] == pytest.approx({"all": cen0 / 2, "branch": cen0, "other": 0.0,
                                           "branch_over_other": None})
    assert r["max_pairwise"]["branch"] == pytest.approx(10.0)
    assert (r["n_candidates"], r["horizon"]) == (3, 2)
    json.dumps(r)
    diagnostics.describe("candidate_diversity", r)
    grip = diagnostics.candidate_diversity({"mean": mean}, group="gripper")
    assert grip["max_pairwise"]["all"] == pytest.approx(200.0)
    with pytest.raises(ValueError, match="branch mask"):
        diagnostics.candidate_diversity({"mean": mean}, branch=np.array([True]))


def _share_search():
    # 2 candidates, horizon 2, 3 steps; final variances (arm x4, gripper, feature):
    # step 0: c0 (1,1,1,1, 2, 0) stat 1; c1 (1,1,1,1, 8, 6) stat 3. Range 2: arm 0, gripper
    #   (8-2)/6 = 1, feature 1 -> shares 0, 1/2, 1/2. Two candidates: Var = (range/2)^2 = 1,
    #   Cov_g = (diff_g / 2)(range / 2): 0, 1/2, 1/2.
    # step 1: c0 (0,0,0,0, 1, 1) stat 2/6; c1 (6,6,6,6, 1, 1) stat 26/6. Range 4, all arm;
    #   Var 4, Cov_arm 4.
    # step 2: both candidates equal (a tie: no spread).
    # pooled range: arm 4/6, gripper 1/6, feature 1/6; pooled variance: arm 4/5, gripper
    # 0.5/5, feature 0.5/5; per-step mean over the 2 steps with spread: (1/2, 1/4, 1/4).
    var = np.zeros((2, 2, 3, D))
    var[0, -1, 0] = [1, 1, 1, 1, 2, 0]
    var[1, -1, 0] = [1, 1, 1, 1, 8, 6]
    var[0, -1, 1] = [0, 0, 0, 0, 1, 1]
    var[1, -1, 1] = [6, 6, 6, 6, 1, 1]
    var[:, -1, 2] = [0.5, 0.5, 0.5, 0.5, 0.5, 0.5]
    var[:, 0] = 9.0  # intermediate horizon steps do not enter the statistic
    return {"var": var, "stat": var[:, -1].mean(-1)}


def test_argmin_share_hand_made():
    s = _share_search()
    r = diagnostics.argmin_share(s)
    assert r["range"] == pytest.approx({"arm": 4 / 6, "gripper": 1 / 6, "features": 1 / 6})
    assert r["variance"] == pytest.approx({"arm": 0.8, "gripper": 0.1, "features": 0.1})
    assert r["variance_step_mean"] == pytest.approx({"arm": 0.5, "gripper": 0.25,
                                                     "features": 0.25})
    assert (r["steps"], r["steps_with_spread"]) == (3, 2)
    json.dumps(r)
    assert "arm 80%" in diagnostics.describe("argmin_share", r)
    only0 = diagnostics.argmin_share(s, mask=np.array([True, False, True]))
    assert only0["range"] == pytest.approx({"arm": 0.0, "gripper": 0.5, "features": 0.5})
    # an arm-only statistic: the arm is the whole spread wherever there is one
    arm = {"var": s["var"], "stat": s["var"][:, -1, :, :4].mean(-1)}
    ra = diagnostics.argmin_share(arm, dims=(0, 4))
    assert ra["variance"] == {"arm": 1.0, "gripper": 0.0, "features": 0.0}
    assert ra["steps_with_spread"] == 1
    with pytest.raises(ValueError, match="not the mean"):
        diagnostics.argmin_share(arm)  # the recorded stat is not the all-dims mean
    tie = {"var": np.ones((1, 2, 3, D))}
    assert diagnostics.argmin_share(tie)["variance"]["arm"] is None


def test_closed_loop_behaviour_hand_made():
    # 2 members x 3 episodes (push, pull, slide), 30 steps.
    # member 0: push success (grasp 5, door moves 8); pull failure, never grasped; slide
    #   failure, grasped at 6, door never moves.
    # member 1: push success (grasp 4, moves 24: delay 20 -> recovery); pull success (grasp 3,
    #   moves 6); slide failure, never grasped.
    # success 3/6; grasped 4/6; moved 3/6; given a grasp 3/4; failures (3): never grasped 2,
    # grasped not opened 1; median grasp of (5, 6, 4, 3) = 4.5.
    T = 30
    grasped = np.zeros((2, 3, T), bool)
    opening = np.zeros((2, 3, T))
    for (m, e), (g, o) in {(0, 0): (5, 8), (0, 2): (6, None), (1, 0): (4, 24),
                           (1, 1): (3, 6)}.items():
        grasped[m, e, g:] = True
        if o is not None:
            opening[m, e, o:] = 0.6
    rec = {"final_success": np.array([[1, 0, 0], [1, 1, 0]], float), "grasped": grasped,
           "opening": opening, "door_type": np.array([0, 1, 2])}
    r = diagnostics.closed_loop_behaviour(rec, ["push", "pull", "slide"])
    assert (r["success"], r["grasped"], r["door_moved"]) == (0.5, 4 / 6, 0.5)
    assert r["success_given_grasp"] == 0.75 and r["episodes"] == 6
    assert r["failures_never_grasped"] == pytest.approx(2 / 3)
    assert r["failures_grasped_not_opened"] == pytest.approx(1 / 3)
    assert (r["recoveries"], r["regrasps"], r["median_grasp_step"]) == (1, 0, 4.5)
    assert r["success_per_member"] == pytest.approx([1 / 3, 2 / 3])
    assert r["per_type"]["push"] == {"episodes": 2, "success": 1.0, "grasped": 1.0,
                                     "door_moved": 1.0, "success_given_grasp": 1.0}
    assert r["per_type"]["pull"] == {"episodes": 2, "success": 0.5, "grasped": 0.5,
                                     "door_moved": 0.5, "success_given_grasp": 1.0}
    assert r["per_type"]["slide"] == {"episodes": 2, "success": 0.0, "grasped": 0.5,
                                      "door_moved": 0.0, "success_given_grasp": 0.0}
    json.dumps(r)
    assert diagnostics.describe("closed_loop_behaviour", r).startswith("success 50%, grasped 67%")
    with pytest.raises(ValueError, match="no name"):
        diagnostics.closed_loop_behaviour(rec, ["push", "pull"])
    with pytest.raises(ValueError, match="no text"):
        diagnostics.describe("nope", r)


def test_rederive_a_stored_trigger_without_foresight():
    """A trigger stored before stalls without a noise scale were left out: all-zero f (srnn)
    means no stall can rise; one with a foresight is kept as stored."""
    from fsrnn_jax import mechanism
    rec = _trigger_record()
    with_f = diagnostics.trigger(rec)
    stored = {**with_f, "f": {**{k: 0.0 for k in diagnostics.CLASSES},
                              "stalled_over_moving": None}, "stall_rise": 1.0,
              "stalled_episodes": 1}
    name = mechanism.NAMES["trigger"]
    out = mechanism.rederive([{"name": name + "srnn", "data": stored, "text": "old"},
                              {"name": name + "fsrnn", "data": with_f, "text": "kept"},
                              {"name": "other", "data": {}, "text": "x"}])
    assert (out[0]["data"]["stall_rise"], out[0]["data"]["stalled_episodes"]) == (None, 0)
    assert "n/a of 0 stalled episodes" in out[0]["text"]
    assert out[1] == {"name": name + "fsrnn", "data": with_f, "text": "kept"}


def test_mean_dicts_over_members():
    """Members' diagnostics averaged: None (undefined) left out wherever it stands, a part a
    member lacks likewise, shared counts kept as ints."""
    from fsrnn_jax import mechanism
    m = mechanism.mean_dicts
    assert m([{"a": None}, {"a": 2.0}]) == m([{"a": 2.0}, {"a": None}]) == {"a": 2.0}
    assert m([{"a": {"x": 1.0}}, {"a": None}, {"a": {"x": 3.0}}]) == {"a": {"x": 2.0}}
    assert m([None, {"n": 3, "r": 1.0}, {"n": 3, "r": 2.0}]) == {"n": 3, "r": 1.5}
    assert m([{"n": 2}, {"n": 4}]) == {"n": 3.0} and m([{"v": None}, {"v": None}]) == {"v": None}
    assert m([{"s": [1.0, None]}, {"s": [3.0, 2.0]}]) == {"s": [2.0, 2.0]}


def test_noise_scale_figure_aligns_both_panels_at_the_observed_grasp(monkeypatch, tmp_path):
    """f at step t is read from observation t. A demo grasps at observation 3; a closed-loop
    episode's state after step 2 is grasped, so the model sees the grasp at step 3: both
    panels align at 3, where one f sequence then lines up step for step."""
    from fsrnn_jax import foresight, mechanism, plots
    seen = {}
    monkeypatch.setattr(plots, "plot_noise_scale", lambda panels, *a, **k: seen.update(panels))
    fc = foresight.ForesightConfig()
    f = np.linspace(0.1, 0.9, 8)
    demos = {0: {"door_type": np.array([0]), "grasped": np.arange(8)[None] >= 3,
                 "opening": np.zeros((1, 8))}}
    std = f if fc.as_std else np.sqrt(f)                      # the std that f implies
    rec = {"noise_std": std[None, None],                                   # [G=1, B=1, T]
           "grasped": (np.arange(8) >= 2)[None, None], "final_success": np.ones((1, 1))}
    mechanism.noise_scale_figure(fc, [f[None]], demos, rec, [0], ["push"], tmp_path / "f.png")
    (demo_f, demo_g), = seen["demos (open loop), aligned at the grasp"].values()
    closed_f, closed_g = seen["closed loop, random placements, aligned at the first grasp"][
        "success"]
    assert list(demo_g) == [3] and list(closed_g) == [3]
    np.testing.assert_allclose(closed_f[0, 1:], demo_f[0, 1:], rtol=1e-6)
