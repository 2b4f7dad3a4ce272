"""The paper's experiment as a pooled study, end to end, with a verdict per claim.

    python -m experiments.reproduce [--world {door,junction}] [--quick] [--out DIR] [--work DIR]

D demonstration sets x S training seeds; every model variant (rnn, noise_rnn, srnn, fsrnn and
the foresight variants of ``fsrnn_jax.study.VARIANTS``) trained on every (set, seed) pair as
one vmapped program; every checkpoint evaluated in closed loop on random placements, the final
one also on the demonstrations' own placements; success pooled over sets and seeds with
two-level bootstrap intervals; diagnostics of the mechanism. Writes OUT/results.json,
results.csv, RESULTS.md and figures/. Phases resume from the work directory.

Worlds (``envs.worlds``): ``door`` (default), the MJX door world with its camera, and
``junction``, the camera-free control world where the premise holds by construction; the same
pipeline, study, variants and diagnostics run on either (``PRESETS[world, mode]``).

Modes of the door world: default full (one GPU: 8 sets x 3 seeds, 64 px, 1000 epochs, 50
episodes per door type and member); --quick (2-core CPU: 2 x 2, 32 px, 240 epochs, 6 episodes
per door type); --tiny (the CI smoke test). Modes of the junction world (``JUNCTION_CHANGES``):
full (the powered 8 x 3 design on 2 CPU cores, <= 15 minutes); --quick (its CI smoke test,
2 x 2, <= 2 minutes on 2 cores). OUT and WORK default to runs/study[_MODE] and
runs/study_work[_MODE] (the junction world's: runs/junction[_MODE], runs/junction_work[_MODE]).
"""
from __future__ import annotations

import dataclasses
import json
import os
import sys

import jax

from envs import expert, junction_expert, worlds
from envs.camera import CameraConfig
from envs.door import DoorConfig
from envs.junction import JunctionConfig
from fsrnn_jax import (
    ahead,
    cae,
    cli,
    foresight,
    mechanism,
    models,
    premise,
    results,
    study,
    study_report,
    train,
    workdir,
)
from fsrnn_jax.normalize import JointNormalizer

# The caster of every committed door result set, named so that a change of the camera's
# default leaves these presets (and resuming their work directories) as they are.
STUDY_CAMERA = CameraConfig(caster="mjx")
FULL = study.StudyConfig(door=DoorConfig(image_size=64, camera=STUDY_CAMERA),
                         expert=expert.ExpertConfig())
QUICK = dataclasses.replace(
    FULL, mode="quick", door=DoorConfig(image_size=32, camera=STUDY_CAMERA), demo_sets=2,
    seeds=(0, 1),
    cae_train=cae.CAETrainConfig(epochs=20), train=train.TrainConfig(epochs=240),
    ckpt_every=60, evaluation=study.EvalConfig(episodes_per_type=6, demo_repeats=2,
                                                analysis_per_type=3))
TINY = dataclasses.replace(
    FULL, mode="tiny", door=DoorConfig(image_size=16, camera=STUDY_CAMERA), demo_sets=2,
    per_type=2, seeds=(0, 1),
    cae=cae.CAEConfig(feature_dim=4, channels=(8, 8)), cae_train=cae.CAETrainConfig(epochs=2),
    model=models.ModelConfig(hidden=16, foresight=foresight.ForesightConfig(n=2, horizon=2)),
    train=train.TrainConfig(epochs=4), ckpt_every=2,
    evaluation=study.EvalConfig(episodes_per_type=2, steps=40, demo_repeats=1,
                                analysis_per_type=1))


def world_spec(w: worlds.World) -> study.WorldSpec:
    """What the library needs to know of a world (``study.WorldSpec``)."""
    return study.WorldSpec(w.types, dict(w.groups), w.motion_group)


JUNCTION_SPEC = world_spec(worlds.WORLDS["junction"])
# The junction world's study: the door study (FULL) with exactly these changes, fixed before
# any of its runs from what the world is (no camera, 4 observed dims, 32-step demos, 80-step
# episodes) and from what fits the 2-core CPU budget (<= 15 minutes for all 24 members and
# every variant: training n=8, T=5 foresight variants costs ~0.45 s an epoch for 24 members of
# 32 units there), never from an outcome. Model: 32 units for 4 inputs (the door's 64 read 17).
# Training: 200 full-batch Adam steps at lr 3e-3; at the door's 1e-3, 300 steps leave the
# srnn's predicted variance on the demos spread over the 9 steps around the departure (one-step
# position error 0.18 after it), at 3e-3 200 steps put its peak on the departure (0.09).
# Evaluation: the env's 80-step horizon; 20 episodes per type and member (the start position is
# the only placement noise), the 5 demo starts x 4 model keys (the same batch, so one compiled
# program serves both distributions).
JUNCTION_CHANGES = (
    ("world", "junction"),
    ("door", JunctionConfig()),
    ("expert", junction_expert.ExpertConfig()),
    ("cae", None), ("cae_train", None),
    ("model.hidden", 32),
    ("train.epochs", 200),
    ("train.lr", 3e-3),
    ("ckpt_every", 50),
    ("variants", study.world_variants(JUNCTION_SPEC)),
    ("evaluation.steps", JunctionConfig().eval_steps),
    ("evaluation.episodes_per_type", 20),
    ("evaluation.demo_repeats", 4),
    ("evaluation.analysis_per_type", 5),
)
JUNCTION_FULL = premise.apply(FULL, premise.Condition(
    "junction", JUNCTION_CHANGES, "the junction world (no camera)"))
# its CI smoke test (<= 2 minutes on 2 cores): 2 sets x 2 seeds, a small model and a short
# training; a test of the pipeline, not of the premise
JUNCTION_QUICK = dataclasses.replace(
    JUNCTION_FULL, mode="quick", demo_sets=2, seeds=(0, 1),
    model=dataclasses.replace(JUNCTION_FULL.model, hidden=16,
                              foresight=foresight.ForesightConfig(n=4, horizon=3)),
    train=dataclasses.replace(JUNCTION_FULL.train, epochs=40), ckpt_every=20,
    evaluation=study.EvalConfig(episodes_per_type=4, steps=40, demo_repeats=1,
                                analysis_per_type=2))
PRESETS = {("door", "full"): FULL, ("door", "quick"): QUICK, ("door", "tiny"): TINY,
           ("junction", "full"): JUNCTION_FULL, ("junction", "quick"): JUNCTION_QUICK}


def preset(world: str, mode: str) -> study.StudyConfig:
    """``PRESETS[world, mode]``; ValueError naming those there are otherwise."""
    if (world, mode) not in PRESETS:
        have = ", ".join(f"{w} {m}" for w, m in PRESETS)
        raise ValueError(f"no {mode} preset for the {world} world; there are: {have}")
    return PRESETS[world, mode]


# what changed since the previous version of the full study (RESULTS.md's first sentence)
CHANGES = ("Since the previous version no change to the method was meant to move a result: "
           "the study's programs compile ahead in background threads, the noise std of "
           "training and of the evaluator is an argument of their programs rather than a "
           "constant, and the camera's shading is written in component form (the same images "
           "on the CPU). Three instruments were mended, each moving a few episodes at most: "
           "claim 4 classes a Lyapunov peak as near the grasp as the door's motion 'other', as "
           "its rule says (before: both, one of fsrnn's 720 episodes in the previous version), "
           "and a tie for the most common class as none; claim 3's attractor visits count an "
           "episode grasped at its last step as not grasped (before: the analysis stopped); "
           "the noise-scale figure aligns closed-loop episodes at the step the grasp is "
           "observed, one later than before, as the demonstrations are. Two runs of one "
           "command on one GPU have differed in three verdicts "
           "(results/bench/study_repeat_h200_2026-12-24.json), so a number that moved need "
           "not have moved for a change.")


def run(cfg: study.StudyConfig, out: str, work_dir: str, command: str = "",
        progress: bool = True, previous: dict | None = None,
        compile_workers: int | None = None) -> dict:
    """The study's stages in order; returns the results dict written to ``out``.
    ``previous``: the results dict of the previous version, compared in RESULTS.md;
    ``compile_workers``: threads compiling programs ahead (``fsrnn_jax.ahead``; None: by the
    host's cores, 0: none)."""
    w = worlds.world(cfg.world)
    spec = world_spec(w)  # what the library needs to know of the world
    trained_variants = [v for v in cfg.variants if v.params_of is None]
    work = workdir.Work(work_dir, cfg, ["compile ahead", "demos", "cae"]
                        + [f"train:{v.label}" for v in trained_variants]
                        + ["eval", "analysis", "write"], progress)
    # the phase bar closed on every exit: an error's line starts on a line of its own
    try:
        env = w.env(cfg.door)
        norm = JointNormalizer.from_bounds(env.joint_low, env.joint_high)
        trained, fit = {}, {}
        # programs compile in background threads while the main thread works: the CAE's, the
        # evaluator and the models' initialisation from the start, each variant's training
        # programs once the CAE is trained, the analysis's during the evaluation
        with ahead.Pool(compile_workers, report=work.note) as pool:
            with work.phase("compile ahead"):
                ev = study.evaluator(cfg, env, norm)
                pool.submit_all({"cae": study.cae_job(work, norm, spec),
                                 "eval": study.evaluation_job(work, ev, norm, spec),
                                 "init": study.init_job(work, norm)})
            with work.phase("demos"):
                demos = [work.cached_arrays(f"demos/set{d}", lambda d=d: w.make_demos(
                    env, study.demo_key(cfg, d), cfg.per_type, cfg.expert))
                    for d in range(cfg.demo_sets)]
                study.check_demos(demos)
            with work.phase("cae"):
                pool.wait("cae", missing_ok=True)
                feats = study.features(work, demos, norm)
                pool.submit_all(study.training_jobs(work, feats))
            for v in trained_variants:
                with work.phase(f"train:{v.label}"):
                    pool.wait("init", missing_ok=True)
                    pool.wait(v.label, missing_ok=True)
                    trained[v.label], fit[v.label] = study.train(work, v, feats, demos, fit)
            with work.phase("eval"):
                pool.wait("eval", missing_ok=True)
                analysis_jobs = mechanism.compile_jobs(cfg, norm, spec)
                pool.submit_all(analysis_jobs)
                rows, records = study.evaluate(work, env, feats, trained, demos, fit, spec, ev)
            with work.phase("analysis"):
                for name in analysis_jobs:
                    pool.wait(name, missing_ok=True)
                report = study_report.analyse(work, env, demos, feats, trained, fit, records,
                                              out, spec)
                if w.demo_figure is not None:  # the world's own picture of its demonstrations
                    path = w.demo_figure(env, demos[0], os.path.join(out, "figures",
                                                                     "demos.png"), cfg.expert)
                    report["figures"]["The demonstrations (set 0)"] = os.path.relpath(path, out)
        with work.phase("write"):
            res = study_report.results_dict(cfg, rows, report, work.wall, command, work.compile,
                                            spec, work.earlier_runs(), pool.stats)
            if previous is not None:
                res["previous"] = results.previous_summary(previous, CHANGES)
            res = study_report.finalize(res)
            res["figures"].update(study_report.success_figures(res, out))
            results.write_outputs(out, res)
    finally:
        work.close()
    return res


def main(argv=None) -> int:
    p = cli.parser(__doc__, prog="python -m experiments.reproduce")
    p.add_argument("--world", default="door", choices=sorted(worlds.WORLDS),
                   help="the world the study runs in")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="the 2-core CPU config (door: < 20 "
                      "min; junction: its CI smoke test, < 2 min)")
    mode.add_argument("--tiny", action="store_true", help="smallest config (a smoke test)")
    p.add_argument("--out", default=None, help="results directory (default runs/study[_MODE]; "
                   "junction: runs/junction[_MODE])")
    p.add_argument("--work", default=None, help="work directory: demos, models (orbax run "
                   "directories, readable by experiments.evaluate), evaluation records "
                   "(default runs/study_work[_MODE]; junction: runs/junction_work[_MODE]); a "
                   "rerun resumes from it")
    p.add_argument("--cache", default=".jax_cache", help="persistent compilation cache "
                   "directory ('' disables)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--compile-workers", type=int, default=None, metavar="N",
                   help="threads compiling the study's programs (the CAE's, the "
                   "evaluator, the models' initialisation, the training programs, the "
                   "analysis's) ahead, while the study goes on (default: half the cores less "
                   "one, at most 8; 0: each program compiles at its first call)")
    p.add_argument("--rewrite", action="store_true", help="only regenerate OUT/RESULTS.md, the "
                   "verdicts and the success figures from OUT/results.json")
    p.add_argument("--previous", default=None, help="results.json of the previous version of "
                   "the study, whose headline effects RESULTS.md compares (read before the run; "
                   "with --rewrite, replaces the stored comparison)")
    p.add_argument("--warm", default=None, metavar="RESULTS_JSON", help="with --rewrite: "
                   "results.json of the same study run again with the compilation cache this "
                   "run filled; RESULTS.md's wall times show its phases beside")
    a = p.parse_args(argv)
    name = "quick" if a.quick else "tiny" if a.tiny else "full"
    suffix = "" if name == "full" else f"_{name}"
    stem = "study" if a.world == "door" else a.world
    out = a.out or f"runs/{stem}{suffix}"

    def read_json(path):
        if not path:
            return None
        with open(path) as f:
            return json.load(f)

    def body():
        cli.check(a.compile_workers is None or a.compile_workers >= 0,
                  f"--compile-workers must be >= 0, got {a.compile_workers}")
        cli.check(a.rewrite or not a.warm, "--warm needs --rewrite (it reads a finished run)")
        for flag, path in (("--previous", a.previous), ("--warm", a.warm)):
            cli.check(not path or os.path.isfile(path), f"{flag}: no file {path}")
        cli.check(not a.warm or not os.path.exists(os.path.join(out, "results.json")) or
                  not os.path.samefile(a.warm, os.path.join(out, "results.json")),
                  f"--warm {a.warm} is this run's own results.json")
        if a.rewrite:
            prev = read_json(a.previous)
            res = study_report.rewrite(out, None if prev is None else
                                       results.previous_summary(prev, CHANGES),
                                       read_json(a.warm))
        else:
            try:
                cfg = preset(a.world, name)
            except ValueError as e:
                raise cli.UsageError(str(e)) from None
            work = a.work or f"runs/{stem}_work{suffix}"
            # the results may not land in the work directory the study reads back (nor it
            # inside their figures)
            cli.check_outputs({"--out": [os.path.join(out, f) for f in (
                "results.json", "results.csv", "RESULTS.md", "figures")]}, [work])
            if a.cache:
                jax.config.update("jax_compilation_cache_dir", a.cache)
                # Every program, small ones too: the study has ~170 programs under 1 s
                # (CAE, analysis) that would otherwise be recompiled on every run.
                jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
            cmd = cli.command_line("experiments.reproduce", argv)
            res = run(cfg, out, work, cmd, not a.no_progress, read_json(a.previous),
                      a.compile_workers)
        for k, v in res["verdicts"].items():
            print(f"{k}: {v['verdict']}")
        print(f"wrote {out}/RESULTS.md")

    return cli.run(body)


if __name__ == "__main__":
    sys.exit(main())
