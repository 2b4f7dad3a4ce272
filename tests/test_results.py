"""Verdict rules on synthetic numbers and the pooling of member rows (hand-computed cases)."""
import numpy as np
import pytest

from fsrnn_jax import results, stats, verdicts

H, P, N, NO = verdicts.HOLDS, verdicts.PARTLY, verdicts.NOT, verdicts.NODATA


def test_claim1_cases():
    assert verdicts.verdict_claim1(0.9, 0.5, 0.6)["verdict"] == H
    assert verdicts.verdict_claim1(0.7, 0.5, 0.6)["verdict"] == P     # beats them, not > 0.8
    assert verdicts.verdict_claim1(0.85, 0.9, 0.6)["verdict"] == P    # > 0.8, rnn better
    assert verdicts.verdict_claim1(0.3, 0.5, 0.6)["verdict"] == N
    assert verdicts.verdict_claim1(None, 0.5, 0.6)["verdict"] == NO


def test_claim2_cases():
    full = {"push": 0.9, "pull": 0.8, "slide": 0.7}
    two = {"push": 0.9, "pull": 0.8, "slide": 0.1}
    one = {"push": 0.9, "pull": 0.1, "slide": 0.1}
    v = verdicts.verdict_claim2
    assert v({"fsrnn": full, "rnn": two, "noise_rnn": one})["verdict"] == H
    assert v({"fsrnn": full, "rnn": full, "noise_rnn": one})["verdict"] == P
    assert v({"fsrnn": two, "rnn": one, "noise_rnn": one})["verdict"] == P
    assert v({"fsrnn": one, "rnn": full, "noise_rnn": full})["verdict"] == N
    zero = {"push": 0.0, "pull": 0.0, "slide": 0.0}
    assert v({"fsrnn": zero, "rnn": zero, "noise_rnn": zero})["verdict"] == N


def _visits(switch, correct, grasped=10):
    return {"switch_given_wrong": switch, "correct": correct, "grasped_episodes": grasped,
            "first_wrong_episodes": 0 if switch is None else 6}


def test_claim3_and_claim4_cases():
    v3 = verdicts.verdict_claim3
    base = {"rnn": _visits(0.2, 0.9), "noise_rnn": _visits(0.4, 0.9), "srnn": _visits(None, 1)}
    assert v3(_visits(0.7, 0.9), base)["verdict"] == H
    assert v3(_visits(0.7, None), base)["verdict"] == P            # (a) and (c)
    assert v3(_visits(0.3, 0.9), base)["verdict"] == P             # (b) only
    assert v3(_visits(0.2, 0.1), base)["verdict"] == N
    # a model that never switches: its wrong first visits never turn right, or it has none
    assert v3(_visits(0.0, 0.1), base)["verdict"] == N
    assert v3(_visits(None, 0.1), base)["verdict"] == N
    # (c) needs a baseline to beat: none with a wrong first label -> (c) fails
    none = {m: _visits(None, 1.0) for m in ("rnn", "noise_rnn", "srnn")}
    assert v3(_visits(0.7, 0.9), none)["numbers"]["c"] is False
    assert v3(None)["verdict"] == NO and v3(_visits(0.5, 1.0, grasped=0))["verdict"] == NO
    assert verdicts.classify_peak(20, 21, 30) == "grasp"
    assert verdicts.classify_peak(29, 21, 30) == "motion"
    assert verdicts.classify_peak(50, 21, 30) == "other"
    # the rule's "closer": a peak as near the grasp as the onset is neither, also when both
    # events fall on one step
    assert verdicts.classify_peak(12, 10, 14) == "other"
    assert verdicts.classify_peak(10, 10, 10) == "other"
    assert verdicts.classify_peak(12, None, 14) == "motion"
    assert verdicts.peak_classes(["grasp", "grasp", "motion", "other"]) == {
        "grasp": 0.5, "motion": 0.25, "other": 0.25}
    peaks = {"rnn": 0.1, "fsrnn": 0.5, "noise_rnn": 0.4}
    good = {"rnn": {"grasp": 0.2, "motion": 0.2, "other": 0.6},
            "fsrnn": {"grasp": 0.6, "motion": 0.2, "other": 0.2},
            "noise_rnn": {"grasp": 0.1, "motion": 0.7, "other": 0.2}}
    assert verdicts.verdict_claim4(peaks, good)["verdict"] == H
    swapped = dict(good, fsrnn=good["noise_rnn"], noise_rnn=good["fsrnn"])
    assert verdicts.verdict_claim4(peaks, swapped)["verdict"] == P   # only (a)
    assert verdicts.verdict_claim4({"rnn": 0.9, "fsrnn": 0.5, "noise_rnn": 0.4},
                                   swapped)["verdict"] == N
    # a tie for the most common class is none (not the first class in the dict's order)
    tied = dict(good, fsrnn={"grasp": 0.4, "motion": 0.4, "other": 0.2},
                noise_rnn={"grasp": 0.1, "motion": 0.45, "other": 0.45})
    r = verdicts.verdict_claim4(peaks, tied)
    assert r["verdict"] == P and not r["numbers"]["b_fsrnn_peaks_at_grasp"]
    assert not r["numbers"]["c_noise_rnn_peaks_at_motion"]
    # no finite curve peak (a non-finite curve, or None as results.json stores NaN): no data
    for bad in (float("nan"), None, float("inf")):
        assert verdicts.verdict_claim4(dict(peaks, fsrnn=bad), good)["verdict"] == NO


def test_effect_verdicts():
    d = lambda m, lo, hi: {"mean": m, "lo": lo, "hi": hi, "n_sets": 4, "n_seeds": 5}  # noqa
    assert verdicts.verdict_effect(d(0.1, 0.02, 0.2))["verdict"] == H
    assert verdicts.verdict_effect(d(0.1, -0.02, 0.2), "selection")["verdict"] == P
    assert verdicts.verdict_effect(d(-0.01, -0.1, 0.05))["verdict"] == N
    assert verdicts.verdict_effect(None)["verdict"] == NO
    one = {"mean": 0.3, "lo": None, "hi": None, "n_sets": 1, "n_seeds": 3}
    assert verdicts.verdict_effect(one)["verdict"] == P   # no interval from one set
    d1 = stats.paired_difference([[0.6, 0.5, 0.7]], [[0.5, 0.55, 0.5]])
    assert verdicts.verdict_effect(d1)["verdict"] == P and d1["lo"] is None


def _rows(model, values, grasped=1.0):
    """values[set][seed] = (push, pull, slide) success, 4 episodes each."""
    return [{"model": model, "dist": "random", "set": d, "seed": s, "epoch": 10,
             "door_type": door, "episodes": 4, "success": v, "grasped": grasped,
             "success_given_grasp": v / grasped if grasped else None, "final_opening": 0.0}
            for d, per_set in enumerate(values) for s, vals in enumerate(per_set)
            for door, v in zip(("push", "pull", "slide"), vals, strict=True)]


def test_member_values_pool_door_types_by_episodes():
    rows = _rows("m", [[(1.0, 0.5, 0.0), (1.0, 1.0, 0.5)], [(0.0, 0.0, 0.0), (0.25, 0.5, 0.75)]])
    v = results.member_values(rows, "m", "random", 10, "all", [0, 1], [0, 1])
    np.testing.assert_allclose(v, [[0.5, 2.5 / 3], [0.0, 0.5]])
    np.testing.assert_allclose(results.member_values(rows, "m", "random", 10, "push",
                                                     [0, 1], [0, 1]), [[1.0, 1.0], [0.0, 0.25]])
    assert results.member_values(rows, "m", "random", 10, "all", [0, 1, 2], [0, 1]) is None
    assert results.member_values(rows, "m", "demo", 10, "all", [0, 1], [0, 1]) is None


def test_effects_are_paired_per_member():
    a = _rows("fsrnn", [[(1, 1, 1), (1, 0, 0)], [(0, 0, 0), (1, 1, 0)]])
    b = _rows("srnn", [[(1, 1, 0), (0, 0, 0)], [(0, 0, 0), (1, 0, 0)]])
    eff = results.effects(a + b, "random", {"fsrnn": 10, "srnn": 10}, [0, 1], [0, 1])
    e = eff["foresight: fsrnn - srnn"]
    diff = np.array([[1 / 3, 1 / 3], [0.0, 1 / 3]])
    assert e["mean"] == pytest.approx(diff.mean())
    ref = stats.paired_difference(diff + 0.5, np.full((2, 2), 0.5), results.N_BOOT,
                                  results.BOOT_SEED)
    assert (e["lo"], e["hi"]) == pytest.approx((ref["lo"], ref["hi"]))
    # primary: t over the 2 set means 1/3, 1/6 (sd 0.11785, t 12.7062): half 1.0589
    assert (e["lo"], e["hi"]) == pytest.approx((0.25 - 1.0589, 0.25 + 1.0589), abs=1e-3)
    assert e["boot_lo"] <= e["mean"] <= e["boot_hi"]
    assert e["per_set"] == pytest.approx([1 / 3, 1 / 6])
    assert set(eff) == {"foresight: fsrnn - srnn"}   # only effects whose variants ran


def test_early_epoch():
    assert results.early_epoch([0, 10, 20, 30], 100) == 20
    assert results.early_epoch([0, 10], 100) is None


def test_wall_table_has_compile_columns_and_reads_results_without_them():
    c = {"seconds": 12.34, "programs": 3, "cache_hits": 1, "cache_writes": 2,
         "lowering_seconds": 1.0}
    res = {"wall_s": {"demos": 20.0, "eval": 5.0, "total": 25.0},
           "compile": {"demos": c, "total": c}}
    lines = results.wall_md(res).splitlines()
    assert lines[0] == ("| phase | seconds | of which compiling | programs compiled "
                        "(cache hits) |")
    assert lines[2] == "| demos | 20.0 | 12.3 | 3 (1) |"
    assert lines[3] == "| eval | 5.0 |  |  |"     # a phase without a record
    old = results.wall_md({"wall_s": {"total": 25.0}})   # results.json from before
    assert old.splitlines()[0] == "| phase | seconds |"
    assert old.splitlines()[-1] == "| total | 25.0 |"


def _timed_run(phases: dict, ahead: float | None = None, **extra) -> dict:
    """A results dict's timing part: phases {name: (wall, compile seconds, programs, hits)}."""
    def rec(c, n, h):
        return {"seconds": c, "programs": n, "cache_hits": h}
    total = [sum(x) for x in zip(*phases.values(), strict=True)]
    run = {"wall_s": {**{k: v[0] for k, v in phases.items()}, "total": total[0]},
           "compile": {**{k: rec(*v[1:]) for k, v in phases.items()},
                       "total": rec(*total[1:])},
           "config": {"a": 1}, "device": "gpu NVIDIA X x1; jax", **extra}
    if ahead is not None:
        run["compile_ahead"] = {"total": {**rec(ahead, 2, 0), "wall_s": 2 * ahead}}
    return run


def test_wall_table_with_a_warm_run_puts_its_columns_beside():
    res = _timed_run({"demos": (20.0, 12.0, 3, 0)}, ahead=30.0)
    warm = _timed_run({"demos": (9.0, 0.5, 3, 3), "cae": (4.0, 0.3, 1, 1)}, ahead=1.5,
                      command="python -m experiments.reproduce", date="2026-01-02 03:04")
    res["warm_run"] = results.warm_summary(warm, res)
    lines = results.wall_md(res).splitlines()
    assert lines[0].count("| cache warm: ") == 3
    assert lines[2] == "| demos | 20.0 | 12.0 | 3 (0) | 9.0 | 0.5 | 3 (3) |"
    assert lines[3] == "| cae |  |  |  | 4.0 | 0.3 | 1 (1) |"     # the warm run's only
    assert lines[4] == "| total | 20.0 | 12.0 | 3 (0) | 13.0 | 0.8 | 4 (4) |"
    assert lines[-1] == ("| compiled ahead, in background threads during the phases | (60.0) | "
                         "30.0 | 2 (0) | (3.0) | 1.5 | 2 (0) |")
    # 0.8 + 1.5 warm against 12 + 30 cold
    assert "2.3 s compiling in the phases and ahead against this run's 42.0 s" in \
        results.warm_text(res)
    assert "(2026-01-02 03:04, gpu NVIDIA X x1; `python -m experiments.reproduce`)" in \
        results.warm_text(res)
    # a warm run without compiling ahead: blanks in its half of the ahead row
    res["warm_run"] = results.warm_summary({k: v for k, v in warm.items()
                                            if k != "compile_ahead"}, res)
    assert results.wall_md(res).splitlines()[-1].endswith("| 30.0 | 2 (0) |  |  |  |")
    assert results.warm_text({}) == ""


@pytest.mark.parametrize("change, message", [
    (lambda res, warm: warm.update(config={"a": 2}), "config differs"),
    (lambda res, warm: warm.update(compile={}), "the warm run has no complete compile"),
    (lambda res, warm: res.pop("compile"), "this run has no complete compile"),
    (lambda res, warm: warm["compile"].pop("total"), "the warm run has no complete compile"),
    (lambda res, warm: warm["compile"]["demos"].pop("cache_hits"), "no complete compile"),
    (lambda res, warm: warm["compile_ahead"]["total"].pop("wall_s"), "incomplete compile-ahead"),
    (lambda res, warm: warm.update(earlier_runs=[{"total": 1.0}]), "the warm run resumed"),
    (lambda res, warm: res.update(earlier_runs=[{"total": 1.0}]), "this run resumed"),
    (lambda res, warm: warm.pop("date"), "lacks date"),
])
def test_warm_summary_refuses_what_the_table_could_not_show(change, message):
    res = _timed_run({"demos": (20.0, 12.0, 3, 0)})
    warm = _timed_run({"demos": (9.0, 0.5, 3, 3)}, ahead=1.5, command="c", date="d")
    change(res, warm)
    with pytest.raises(ValueError, match=message):
        results.warm_summary(warm, res)


def test_changes_md_names_the_cards_only_where_they_differ():
    eff = {"mean": 0.1, "lo": -0.05, "hi": 0.25, "n_sets": 8, "n_seeds": 3}
    old = {"date": "2026-01-01 00:00", "device": "gpu NVIDIA H100 80GB HBM3 x1 (16 CPU cores "
           "visible); jax 0.11.2", "config": {"demo_sets": 8, "seeds": [0, 1, 2]},
           "effects": {"random": {k: eff for k in results.HEADLINE_EFFECTS}}}
    now = {"previous": results.previous_summary(old, "Changed."),
           "effects": {"random": {k: {**eff, "mean": 0.2} for k in results.HEADLINE_EFFECTS}},
           "device": "gpu NVIDIA H200 x1 (16 CPU cores visible); jax 0.11.2"}
    text = results.changes_md(now)[2]
    assert text.startswith("Changed. Headline effects")
    assert ("then (8 sets x 3 seeds on gpu NVIDIA H100 80GB HBM3 x1, 2026-01-01 00:00, "
            "two-level bootstrap) -> now on gpu NVIDIA H200 x1 (t interval") in text
    assert "+0.10 [-0.05, +0.25] -> +0.20 [-0.05, +0.25]" in text
    now["device"] = old["device"].replace("jax 0.11.2", "jax 0.12.0")
    text = results.changes_md(now)[2]
    assert " on gpu" not in text and "then (8 sets x 3 seeds, 2026-01-01" in text


def test_md_table_alignment():
    assert results.md_table(["a", "b"], [["x", "1"]]) == "| a | b |\n| --- | ---: |\n| x | 1 |"
    assert results.md_table(["a", "b", "c"], [], "lrl").splitlines()[1] == "| --- | ---: | --- |"
    for bad in ("lr", "lrc", ""):
        with pytest.raises(ValueError, match="one of 'l'/'r' per column"):
            results.md_table(["a", "b", "c"], [], bad)
