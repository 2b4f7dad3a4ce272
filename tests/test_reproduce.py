"""The reproduction pipeline: verdict rules on synthetic numbers, the multi-seed trainer against
the single-seed one, and the whole pipeline on a tiny config (outputs exist and agree)."""
import csv
import dataclasses
import json
import os
import shutil

import jax
import numpy as np
import pytest

from fsrnn_jax import models as M
from fsrnn_jax import multiseed as MS
from fsrnn_jax import results as R
from fsrnn_jax import train as T


# ----------------------------------------------------------------------------- verdict rules

def test_claim1_cases():
    assert R.verdict_claim1(0.9, 0.5, 0.6)["verdict"] == R.HOLDS
    assert R.verdict_claim1(0.7, 0.5, 0.6)["verdict"] == R.PARTLY     # beats them, not > 0.8
    assert R.verdict_claim1(0.85, 0.9, 0.6)["verdict"] == R.PARTLY    # > 0.8, rnn better
    assert R.verdict_claim1(0.3, 0.5, 0.6)["verdict"] == R.NOT
    assert R.verdict_claim1(None, 0.5, 0.6)["verdict"] == R.NODATA


def test_claim2_cases():
    full = {"push": 0.9, "pull": 0.8, "slide": 0.7}
    two = {"push": 0.9, "pull": 0.8, "slide": 0.1}
    one = {"push": 0.9, "pull": 0.1, "slide": 0.1}
    assert R.verdict_claim2({"fsrnn": full, "rnn": two, "noise_rnn": one})["verdict"] == R.HOLDS
    assert R.verdict_claim2({"fsrnn": full, "rnn": full, "noise_rnn": one})["verdict"] == R.PARTLY
    assert R.verdict_claim2({"fsrnn": two, "rnn": one, "noise_rnn": one})["verdict"] == R.PARTLY
    assert R.verdict_claim2({"fsrnn": one, "rnn": full, "noise_rnn": full})["verdict"] == R.NOT
    zero = {"push": 0.0, "pull": 0.0, "slide": 0.0}
    assert R.verdict_claim2({"fsrnn": zero, "rnn": zero, "noise_rnn": zero})["verdict"] == R.NOT


def test_claim3_cases():
    assert R.verdict_claim3(0.7, 0.9, 10, 5)["verdict"] == R.HOLDS
    assert R.verdict_claim3(0.7, None, 10, 0)["verdict"] == R.PARTLY
    assert R.verdict_claim3(0.2, 0.1, 10, 5)["verdict"] == R.NOT
    assert R.verdict_claim3(None, None, 0, 0)["verdict"] == R.NODATA


def test_claim4_cases_and_peak_classes():
    assert R.classify_peak(20, 21, 30) == "grasp"
    assert R.classify_peak(29, 21, 30) == "motion"
    assert R.classify_peak(50, 21, 30) == "other"
    assert R.classify_peak(10, None, None) == "other"
    assert R.peak_classes(["grasp", "grasp", "motion", "other"]) == {
        "grasp": 0.5, "motion": 0.25, "other": 0.25}
    peaks = {"rnn": 0.1, "fsrnn": 0.5, "noise_rnn": 0.4}
    good = {"rnn": {"grasp": 0.2, "motion": 0.2, "other": 0.6},
            "fsrnn": {"grasp": 0.6, "motion": 0.2, "other": 0.2},
            "noise_rnn": {"grasp": 0.1, "motion": 0.7, "other": 0.2}}
    assert R.verdict_claim4(peaks, good)["verdict"] == R.HOLDS
    swapped = dict(good, fsrnn=good["noise_rnn"], noise_rnn=good["fsrnn"])
    assert R.verdict_claim4(peaks, swapped)["verdict"] == R.PARTLY   # only (a)
    big_rnn = {"rnn": 0.9, "fsrnn": 0.5, "noise_rnn": 0.4}
    assert R.verdict_claim4(big_rnn, swapped)["verdict"] == R.NOT


def test_ablation_cases():
    assert R.verdict_ablation({0: 0.8, 1: 0.9, 2: 0.85}, {0: 0.5, 1: 0.55, 2: 0.5})["verdict"] \
        == R.HOLDS
    assert R.verdict_ablation({0: 0.8, 1: 0.3}, {0: 0.5, 1: 0.5})["verdict"] == R.PARTLY
    assert R.verdict_ablation({0: 0.5, 1: 0.5}, {0: 0.5, 1: 0.6})["verdict"] == R.NOT


def test_rows_statistics():
    rows = [{"model": "m", "seed": s, "epoch": 10, "door_type": d, "episodes": 4,
             "success": v, "final_opening": 0.0}
            for s, vals in ((0, (1.0, 0.5, 0.0)), (1, (1.0, 1.0, 0.5)))
            for d, v in zip(("push", "pull", "slide"), vals)]
    assert R.per_seed(rows, "m", 10, "all") == {0: 0.5, 1: 2.5 / 3}
    assert R.early_epoch([0, 10, 20, 30], 100) == 20
    assert R.early_epoch([0, 10], 100) is None
    tab = R.success_table(rows, ["m"], ["push", "pull", "slide"], {"m": 10})
    assert tab["m"]["push"]["mean"] == 1.0 and tab["m"]["slide"]["mean"] == 0.25


# ----------------------------------------------------------------------------- multi-seed

def test_multiseed_matches_single_seed_training():
    x = jax.random.uniform(jax.random.PRNGKey(3), (4, 9, 5), minval=-0.8, maxval=0.8)
    cfg = M.ModelConfig(model="fsrnn", input_dim=5, joint_dim=2, hidden=8,
                        foresight=M.fs.ForesightConfig(n=3, horizon=2))
    tcfg = T.TrainConfig(epochs=5)
    seen = []
    params, hist = MS.train_seeds(x, cfg, tcfg, (0, 4), ckpt_every=2,
                                  on_checkpoint=lambda e, p: seen.append(e))
    assert seen == [0, 2, 4, 5] and len(hist) == 5
    for i, seed in enumerate((0, 4)):
        st, h = T.train(x, cfg, dataclasses.replace(tcfg, seed=seed), progress=False)
        for a, b in zip(jax.tree_util.tree_leaves(MS.unstack(params, i)),
                        jax.tree_util.tree_leaves(st.params)):
            np.testing.assert_allclose(a, b, rtol=2e-4, atol=2e-5)
        np.testing.assert_allclose([r["loss"][i] for r in hist], [r["loss"] for r in h],
                                   rtol=1e-4)


# ----------------------------------------------------------------------------- pipeline

@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from experiments import reproduce as RP
    out = str(tmp_path_factory.mktemp("repro_out"))
    work = str(tmp_path_factory.mktemp("repro_work"))
    res = RP.run(RP.TINY, out, work, progress=False)
    return RP.TINY, out, work, res


def test_tiny_pipeline_outputs(tiny):
    rc, out, work, res = tiny
    for f in ("results.json", "results.csv", "RESULTS.md"):
        assert os.path.exists(os.path.join(out, f)), f
    with open(os.path.join(out, "results.json")) as f:
        js = json.load(f)
    with open(os.path.join(out, "results.csv")) as f:
        rows = list(csv.DictReader(f))
    n_ckpt = len([e for e in range(0, rc.epochs + 1, rc.ckpt_every) if e > 0])
    expected = len(rc.models) * len(rc.seeds) * n_ckpt * 3
    assert len(rows) == len(js["rows"]) == expected
    assert {r["model"] for r in rows} == set(rc.models)
    for r in js["rows"]:
        assert 0.0 <= r["success"] <= 1.0 and r["episodes"] == rc.episodes_per_type
    md = open(os.path.join(out, "RESULTS.md")).read()
    for k in ("claim1", "claim2", "claim3", "claim4", "ablation"):
        assert js["verdicts"][k]["verdict"] in (R.HOLDS, R.PARTLY, R.NOT, R.NODATA)
        assert js["claims"][k] in md
    assert "## Diagnostics" in md and "## Wall times" in md
    for rel in js["figures"].values():
        assert os.path.exists(os.path.join(out, rel)), rel
    for name in ("success_vs_epoch.png", "success_bars.png", "lyapunov.png", "pca_fsrnn.png"):
        assert os.path.exists(os.path.join(out, "figures", name))
    for m in rc.models:
        assert os.path.exists(os.path.join(work, "ckpt", f"{m}.npz"))
    # the training-time sweep retrained fsrnn (its params differ from the default's)
    sweep = [d for d in js["diagnostics"] if d["name"].startswith("training-time")]
    assert len(sweep) == 1 and set(sweep[0]["data"]) >= {label for label, _ in rc.train_sweep}
    a = np.load(os.path.join(work, "ckpt", "fsrnn_train_sweep1.npz"))
    b = np.load(os.path.join(work, "ckpt", "fsrnn.npz"))
    k = sorted(a.files)[0]
    assert a[k].shape == b[k].shape and not np.allclose(a[k], b[k])


def test_rewrite_redraws_success_figures_and_drops_absent_ones(tiny, tmp_path):
    """`--rewrite` on a copy of a run whose figures only partly came back: the success
    figures are redrawn from results.json, an absent PCA figure is listed as not produced
    (no broken link), and the tables and verdicts are the run's own."""
    from experiments import reproduce as RP
    _, out, _, res = tiny
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    for name in ("success_vs_epoch.png", "success_bars.png", "pca_srnn.png"):
        os.remove(copy / "figures" / name)
    assert RP.main(["--rewrite", "--out", str(copy)]) == 0
    js = json.loads((copy / "results.json").read_text())
    md = (copy / "RESULTS.md").read_text()
    for name in ("success_vs_epoch.png", "success_bars.png"):
        assert (copy / "figures" / name).exists() and f"figures/{name}" in md
    assert "figures/pca_srnn.png)" not in md and "PCA of hidden states: srnn" not in js["figures"]
    assert any(m.startswith("PCA of hidden states: srnn") for m in js["missing_figures"])
    assert js["verdicts"] == res["verdicts"] and js["tables"] == json.loads(
        open(os.path.join(out, "results.json")).read())["tables"]


def test_cli_rejects_bad_seeds(capsys):
    from experiments import reproduce as RP
    for bad in ("1", "0,0", "a,b"):
        with pytest.raises(SystemExit):
            RP.main(["--quick", "--seeds", bad, "--cache", ""])
        assert "--seeds" in capsys.readouterr().err
    for flag in ("--epochs", "--episodes-per-type", "--substeps"):
        with pytest.raises(SystemExit):
            RP.main(["--quick", flag, "0", "--cache", ""])
        assert ">= 1" in capsys.readouterr().err


def test_substeps_reach_the_door_world():
    from experiments import reproduce as RP
    assert RP.QUICK.door_config().substeps == RP.DoorConfig().substeps
    dcfg = dataclasses.replace(RP.QUICK, substeps=5).door_config()
    assert dcfg.substeps == 5 and dcfg.timestep == pytest.approx(2 * RP.DoorConfig().timestep)


def test_train_sweep_diagnostic_pairs_by_seed():
    from experiments import reproduce as RP
    rc = dataclasses.replace(RP.TINY, seeds=(0, 1, 2))
    types = np.array([0, 1, 2, 0, 1, 2])
    base = np.array([[1, 1, 0, 0, 0, 0], [1, 1, 1, 0, 0, 0], [1, 0, 0, 0, 0, 0]], float)
    srnn = np.zeros_like(base)
    var = np.array([[1, 1, 1, 1, 0, 0], [1, 1, 1, 1, 1, 0], [1, 1, 1, 0, 0, 0]], bool)
    d = RP.train_sweep_diagnostic(rc, {"fsrnn": {"final_success": base},
                                       "srnn": {"final_success": srnn}}, types, {"v": var})
    data = d["data"]
    default = [k for k in data if k.startswith("default")][0]
    assert data[default]["diff_vs_default"] is None
    assert data["v"]["per_seed"] == pytest.approx([4 / 6, 5 / 6, 3 / 6])
    diffs = np.array([2, 2, 2]) / 6     # per seed: variant - default
    assert data["v"]["diff_vs_default"]["mean"] == pytest.approx(diffs.mean())
    assert data["v"]["diff_vs_default"]["lo"] == pytest.approx(diffs.mean())  # zero spread
    assert data["srnn (no foresight)"]["diff_vs_default"]["mean"] == pytest.approx(-2 / 6)
    assert data["v"]["per_type"] == pytest.approx({"push": 5 / 6, "pull": 4 / 6, "slide": 3 / 6})


def test_tiny_lyapunov_states_reconstructed(tiny):
    _, _, _, res = tiny
    for m, v in res["analysis"]["lyapunov"].items():
        assert v["consistency_max_abs_err"] < 1e-4, m
