"""The whole study on the tiny config (D = 2 demo sets x S = 2 seeds): outputs, pooling,
resume from the work directory, rewrite, and the trained models readable as run directories."""
import csv
import dataclasses
import json
import os
import shutil
import warnings

import jax
import numpy as np
import pytest

from fsrnn_jax import checkpoint, results, verdicts, workdir


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from experiments import reproduce
    out = str(tmp_path_factory.mktemp("study_out"))
    work = str(tmp_path_factory.mktemp("study_work"))
    # the compile records below assume a process that has run none of the study's programs;
    # another test file on this worker may have (e.g. the tiny CAE config's init_params)
    jax.clear_caches()
    # one compile thread, whatever the host (on two cores the default is none)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = reproduce.run(reproduce.TINY, out, work, progress=False, compile_workers=1)
    # the evaluation's calls are those compiled ahead (study.evaluation_specs)
    assert not [w for w in caught if "evaluation_specs" in str(w.message)]
    return reproduce.TINY, out, work, res


def test_tiny_study_outputs(tiny):
    cfg, out, work, res = tiny
    for f in ("results.json", "results.csv", "RESULTS.md"):
        assert os.path.exists(os.path.join(out, f)), f
    with open(os.path.join(out, "results.csv")) as f:
        rows = list(csv.DictReader(f))
    G = cfg.demo_sets * len(cfg.seeds)
    curve = [v for v in cfg.variants if v.curve]
    n_ckpt = cfg.train.epochs // cfg.ckpt_every
    # curve variants: every checkpoint on random + final on demo; others: final on both
    expected = 3 * G * (len(curve) * (n_ckpt + 1) + (len(cfg.variants) - len(curve)) * 2)
    assert len(rows) == len(res["rows"]) == expected
    assert {r["model"] for r in rows} == {v.label for v in cfg.variants}
    for r in res["rows"]:
        assert 0.0 <= r["success"] <= 1.0 and 0.0 <= r["grasped"] <= 1.0
    md = open(os.path.join(out, "RESULTS.md")).read()
    assert "## Design" in md and md.index("two-level bootstrap") < md.index("## Verdicts")
    # compile time per phase (XLA seconds, programs, persistent-cache hits), total included
    assert set(res["compile"]) == set(res["wall_s"])
    assert res["compile"]["demos"]["programs"] >= 1
    assert 0 < res["compile"]["total"]["seconds"] <= res["wall_s"]["total"]
    assert res["compile"]["total"]["programs"] == sum(
        c["programs"] for k, c in res["compile"].items() if k != "total")
    assert "| phase | seconds | of which compiling | programs compiled (cache hits) |" in md
    # programs compiled ahead, in a row of their own: one job for the CAE, one for the
    # evaluator, one for the models' initialisation, one per distinct training program (the
    # matched noise_rnn runs noise_rnn's), one per analysis program
    jobs = [v.label for v in cfg.variants if v.params_of is None and v.noise_of is None]
    analysis = [f"analysis: predict {k}" for k in jobs] + [
        f"analysis: search {v.label}" for v in cfg.variants
        if v.model == "fsrnn" and v.params_of is None]
    ahead = res["compile_ahead"]
    assert [k for k in ahead if k != "total" and k not in analysis] == ["cae", "eval",
                                                                        "init"] + jobs
    assert sorted(k for k in ahead if k in analysis) == sorted(analysis)
    assert all(ahead[k]["programs"] >= 1 for k in jobs + analysis + ["cae", "eval"])
    assert "| compiled ahead, in background threads during the phases |" in md
    # ... and the phases run them without compiling them (programs named by their function)
    # (the tiny config's two distributions have one shape: one evaluation program)
    assert ahead["eval"]["names"]["jit(batch)"] == 1
    assert "jit(batch)" not in res["compile"]["eval"]["names"]
    assert {"jit(init_params)", "jit(train_step)", "jit(encode)"} <= set(ahead["cae"]["names"])
    assert res["compile"]["cae"]["programs"] == 0, res["compile"]["cae"]["names"]
    for k in analysis:
        assert ahead[k]["names"] == {"jit(_predict)" if "predict" in k
                                     else "jit(search_on_demos)": 1}, k
    assert not {"jit(_predict)", "jit(search_on_demos)"} & set(
        res["compile"]["analysis"]["names"])
    for k in jobs:
        assert ahead[k]["names"] == {"jit(train_chunk)": 1}, k
        assert "jit(train_chunk)" not in res["compile"][f"train:{k}"]["names"], k
    for v in cfg.variants:  # the initialisation's eager draws ran in the "init" job
        if v.params_of is None:
            assert "jit(_uniform)" not in res["compile"][f"train:{v.label}"]["names"], v.label
    for k in ("claim1", "claim2", "claim3", "claim4", "ablation", "selection",
              "ablation (demo)", "selection (demo)"):
        assert res["verdicts"][k]["verdict"] in (verdicts.HOLDS, verdicts.PARTLY, verdicts.NOT,
                                                 verdicts.NODATA), k
    for rel in res["figures"].values():
        assert os.path.exists(os.path.join(out, rel)), rel
    for name in ("success_vs_epoch.png", "success_bars_random.png", "effects_demo.png",
                 "lyapunov.png", "pca_fsrnn.png"):
        assert os.path.exists(os.path.join(out, "figures", name)), name
    names = [d["name"] for d in res["diagnostics"]]
    for prefix in ("closed-loop behaviour: fsrnn", "trigger (stalled", "predicted variance around",
                   "candidate diversity (open loop on demos): srnn + foresight",
                   "what decides the argmin", "noise scale f", "one-step prediction per output",
                   "imagined future of the unperturbed state", "door types the candidates"):
        assert any(n.startswith(prefix) for n in names), prefix
    diag = {d["name"]: d["data"] for d in res["diagnostics"]}
    fit = diag["one-step prediction per output group (held-out demos, open loop)"]
    assert set(fit) == {v.label for v in cfg.variants if v.params_of is None}
    assert set(fit["rnn"]) == {"arm", "gripper", "features"} and fit["rnn"]["arm"]["std"] is None
    var = diag["predicted variance around the branch (open loop on demos): fsrnn"]
    assert {"arm", "gripper", "features", "statistic", "n_demos"} <= set(var)
    assert isinstance(var["n_demos"], int)                  # a count stays a count
    f = diag["noise scale f (open loop on demos; closed loop, random placements): fsrnn"]
    assert f["demos"]["steps"] > 0 and {"approach", "branch", "after"} <= set(f["windows"])
    assert os.path.exists(os.path.join(out, "figures", "noise_scale_fsrnn.png"))
    # the noise-matched variant runs with fsrnn n=1's training noise std
    fit_metrics = diag["training fit (final epoch, mean over members)"]
    assert "noise_rnn matched" in res["design_text"]
    assert f"{fit_metrics['fsrnn n=1']['noise_std']:.3f}" in res["design_text"]
    fin = res["tables"]["final"]["random"]["fsrnn"]["all"]["success"]
    assert len(fin["per_set"]) == cfg.demo_sets and fin["n_seeds"] == len(cfg.seeds)


def test_tiny_models_are_run_directories(tiny):
    cfg, _, work, res = tiny
    run_dir = os.path.join(work, "models", "set1", "fsrnn_n_1")
    rc = checkpoint.read_config(run_dir)
    assert rc.seeds == cfg.seeds and rc.model.foresight.n == 1 and rc.data["demo_set"] == 1
    matched = checkpoint.read_config(os.path.join(work, "models", "set0", "noise_rnn_matched"))
    want = float(np.mean(np.load(os.path.join(work, "train", "fsrnn_n_1.npz"))["noise_std"]))
    assert matched.model.model == "noise_rnn"
    assert matched.model.hidden_noise_std == pytest.approx(want)
    assert checkpoint.list_steps(run_dir) == list(range(0, cfg.train.epochs + 1,
                                                        cfg.ckpt_every))
    p = checkpoint.restore(run_dir)
    assert {a.shape[0] for a in __import__("jax").tree_util.tree_leaves(p)} == {len(cfg.seeds)}


def test_resume_reuses_every_stage_and_refuses_another_config(tiny, tmp_path):
    from experiments import reproduce
    cfg, out, work, res = tiny
    out2 = str(tmp_path / "again")
    saved = {os.path.join(r, f): os.stat(os.path.join(r, f)).st_mtime_ns
             for sub in ("train", "models", "eval") for r, _, fs in os.walk(os.path.join(work, sub))
             for f in fs}
    again = reproduce.run(cfg, out2, work, progress=False, compile_workers=1)
    assert again["rows"] == res["rows"]
    # every variant restored and every record read back: nothing trained, evaluated or
    # written again, and nothing to compile ahead but the analysis, which runs again
    assert {p: os.stat(p).st_mtime_ns for p in saved} == saved
    assert all(k.startswith("analysis: ") for k in again["compile_ahead"] if k != "total")
    # the resumed run names what the earlier one spent, phase by phase
    first = again["earlier_runs"][0]  # the fixture's run, the first on this work directory
    assert first["wall_s"]["train:fsrnn"] == pytest.approx(res["wall_s"]["train:fsrnn"],
                                                           abs=1e-3)
    assert "(resumed; earlier runs finished phases of" in results.wall_text(again)
    other = dataclasses.replace(cfg, seeds=(0, 2))
    with pytest.raises(ValueError, match="another config"):
        workdir.Work(work, other, [], progress=False)


def test_work_logs_phases_and_reads_earlier_runs_past_a_torn_line(tmp_path, capsys):
    """Each finished phase is logged as it ends (a run cut off later keeps it); a later run
    reads the earlier runs' phases, not its own, and skips a half-written last line."""
    from experiments import reproduce
    cfg = reproduce.QUICK
    first = workdir.Work(str(tmp_path), cfg, ["a", "b"], progress=False)
    with first.phase("a"):
        pass
    assert "study: a done in" in capsys.readouterr().err
    with open(tmp_path / "phases.jsonl", "a") as f:
        f.write('{"run": "2026-01-01T00:00:00.000000", "phase": "b", "wa')  # killed mid-write
    again = workdir.Work(str(tmp_path), cfg, ["a", "b"], progress=False)
    with again.phase("b"):
        pass
    (earlier,) = again.earlier_runs()
    assert earlier["started"] == first.started and list(earlier["wall_s"]) == ["a"]
    assert earlier["total"] == pytest.approx(first.wall["a"], abs=1e-3)
    # the run after the torn line logged its phase on a line of its own: a third run sees both
    third = workdir.Work(str(tmp_path), cfg, ["a", "b"], progress=False)
    assert [list(r["wall_s"]) for r in third.earlier_runs()] == [["a"], ["b"]]
    res = {"wall_s": {"total": 12.4}, "earlier_runs": [
        {"started": "2026-12-23T14:05:01.5", "wall_s": {"demos": 1.0, "eval": 539.6},
         "total": 540.6}]}
    assert results.wall_text(res) == ("12 s (resumed; earlier runs finished phases of 541 s: "
                                      "2026-12-23 14:05 demos..eval)")
    assert results.wall_text({"wall_s": {"total": 12.4}}) == "12 s"


def test_rewrite_redraws_success_figures_and_drops_absent_ones(tiny, tmp_path):
    from experiments import reproduce
    _, out, _, res = tiny
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    for name in ("success_vs_epoch.png", "pca_srnn.png"):
        os.remove(copy / "figures" / name)
    assert reproduce.main(["--rewrite", "--out", str(copy)]) == 0
    js = json.loads((copy / "results.json").read_text())
    assert (copy / "figures" / "success_vs_epoch.png").exists()
    assert "PCA of hidden states: srnn" not in js["figures"]
    assert any(m.startswith("PCA of hidden states: srnn") for m in js["missing_figures"])
    assert js["verdicts"] == res["verdicts"]
    np.testing.assert_equal(js["tables"]["final_epoch"], res["tables"]["final_epoch"])


def test_rewrite_with_previous_restates_the_comparison(tiny, tmp_path):
    """--rewrite --previous OLD replaces the stored comparison with one against OLD, with the
    current sentence of what changed; the numbers of the run itself stay as they were."""
    from experiments import reproduce
    _, out, _, res = tiny
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    old = json.loads((copy / "results.json").read_text())
    eff = old["effects"]["random"]["selection: fsrnn - fsrnn n=1"]
    eff.update(mean=0.5, lo=0.25, hi=0.75)
    old["date"] = "1999-01-01 00:00"
    (tmp_path / "old.json").write_text(json.dumps(old))
    assert reproduce.main(["--rewrite", "--out", str(copy),
                           "--previous", str(tmp_path / "old.json")]) == 0
    js = json.loads((copy / "results.json").read_text())
    assert js["previous"]["date"] == "1999-01-01 00:00"
    assert js["previous"]["changes"] == reproduce.CHANGES
    assert js["previous"]["effects"]["selection: fsrnn - fsrnn n=1"]["mean"] == 0.5
    assert js["effects"] == res["effects"]
    md = (copy / "RESULTS.md").read_text()
    assert "1999-01-01 00:00" in md and "+0.50 [+0.25, +0.75] ->" in md


def test_rewrite_with_warm_run_shows_its_phases_beside(tiny, tmp_path, capsys):
    """--rewrite --warm W: RESULTS.md's phase table gains W's columns. A run of another
    design, a missing file and the run's own results.json are refused in one line, leaving
    OUT as it was; --warm without --rewrite is a usage error."""
    from experiments import reproduce
    _, out, _, res = tiny
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    warm = json.loads((copy / "results.json").read_text())
    warm["compile"]["total"]["seconds"] = 0.3
    warm["command"], warm["date"] = "python -m experiments.reproduce --tiny", "2000-01-01 00:00"
    (tmp_path / "warm.json").write_text(json.dumps(warm))
    assert reproduce.main(["--rewrite", "--out", str(copy),
                           "--warm", str(tmp_path / "warm.json")]) == 0
    md = (copy / "RESULTS.md").read_text()
    head = next(line for line in md.splitlines() if line.startswith("| phase |"))
    assert head.count("cache warm: ") == 3
    total = next(line for line in md.splitlines() if line.startswith("| total |"))
    assert total.split(" | ")[5] == "0.3"     # the warm run's compile seconds
    assert "(2000-01-01 00:00" in md and "`python -m experiments.reproduce --tiny`" in md
    assert json.loads((copy / "results.json").read_text())["effects"] == res["effects"]
    before = {f: (copy / f).read_bytes() for f in ("results.json", "RESULTS.md")}
    warm.update(date="1999-09-09 09:09")      # would show, were it taken
    warm["config"]["seeds"] = [7]
    (tmp_path / "other.json").write_text(json.dumps(warm))
    for bad, code, words in ((tmp_path / "other.json", 1, "config differs"),
                             (tmp_path / "nope.json", 2, "no file"),
                             (copy / "results.json", 2, "own results.json")):
        assert reproduce.main(["--rewrite", "--out", str(copy), "--warm", str(bad)]) == code
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and words in err and "\n" not in err
        assert {f: (copy / f).read_bytes() for f in before} == before
    assert reproduce.main(["--tiny", "--warm", str(tmp_path / "warm.json"),
                           "--out", str(tmp_path / "o"), "--work", str(tmp_path / "w")]) == 2
    assert "--warm needs --rewrite" in capsys.readouterr().err
    assert not (tmp_path / "o").exists() and not (tmp_path / "w").exists()


def test_evaluate_reads_the_study_models(tiny, capsys):
    """experiments.evaluate on a variant the study trained: one row per seed and a pooled one."""
    from experiments import evaluate
    cfg, _, work, _ = tiny
    run_dir = os.path.join(work, "models", "set0", "fsrnn")
    assert evaluate.main(["--run", run_dir, "--episodes-per-type", "1", "--steps", "10",
                          "--no-progress"]) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if " fsrnn " in line]
    assert len(rows) == len(cfg.seeds) + 1 and "pooled" in rows[-1], out
