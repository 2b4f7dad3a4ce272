"""The paper's experiment as a pooled study, end to end, with a verdict per claim.

    python -m experiments.reproduce [--quick] [--out runs/study] [--work DIR]

D demonstration sets x S training seeds; every model variant (rnn, noise_rnn, srnn, fsrnn and
the foresight variants of ``fsrnn_jax.study.VARIANTS``) trained on every (set, seed) pair as
one vmapped program; every checkpoint evaluated in closed loop on random placements, the final
one also on the demonstrations' own placements; success pooled over sets and seeds with
two-level bootstrap intervals; diagnostics of the mechanism. Writes OUT/results.json,
results.csv, RESULTS.md and figures/. Phases resume from the work directory.

Modes: default full (one GPU: 8 sets x 3 seeds, 64 px, 1000 epochs, 50 episodes per door type
and member); --quick (2-core CPU: 2 x 2, 32 px, 240 epochs, 6 episodes per door type).
"""
from __future__ import annotations

import dataclasses
import json
import os
import sys

import jax

from envs import expert
from envs.door import DoorConfig, DoorEnv
from fsrnn_jax import cae, cli, foresight, models, results, study, study_report, train
from fsrnn_jax.normalize import JointNormalizer

FULL = study.StudyConfig(door=DoorConfig(image_size=64), expert=expert.ExpertConfig())
QUICK = dataclasses.replace(
    FULL, mode="quick", door=DoorConfig(image_size=32), demo_sets=2, seeds=(0, 1),
    cae_train=cae.CAETrainConfig(epochs=20), train=train.TrainConfig(epochs=240),
    ckpt_every=60, evaluation=study.EvalConfig(episodes_per_type=6, demo_repeats=2,
                                                analysis_per_type=3))
TINY = dataclasses.replace(
    FULL, mode="tiny", door=DoorConfig(image_size=16), demo_sets=2, per_type=2, seeds=(0, 1),
    cae=cae.CAEConfig(feature_dim=4, channels=(8, 8)), cae_train=cae.CAETrainConfig(epochs=2),
    model=models.ModelConfig(hidden=16, foresight=foresight.ForesightConfig(n=2, horizon=2)),
    train=train.TrainConfig(epochs=4), ckpt_every=2,
    evaluation=study.EvalConfig(episodes_per_type=2, steps=40, demo_repeats=1,
                                analysis_per_type=1))
PRESETS = {"full": FULL, "quick": QUICK, "tiny": TINY}


# what changed since the previous version of the full study (RESULTS.md's first sentence)
CHANGES = ("Since the previous version the noise scale f follows each model's own range of "
           "the statistic (running 5th-95th percentiles, per member) and is read as the noise "
           "variance, the first step reads the model's prior variance, a grasp engages only as "
           "the gripper closes, the stochastic models train with the beta-NLL, the design has "
           "8 demonstration sets x 3 seeds with t intervals over the sets, and the instruments "
           "split stalled / moving / holding steps, leave out the start-up transient and label "
           "claim 3 against a shared region.")


def run(cfg: study.StudyConfig, out: str, work_dir: str, command: str = "",
        progress: bool = True, previous: dict | None = None) -> dict:
    """The study's stages in order; returns the results dict written to ``out``.
    ``previous``: the results dict of the previous version, compared in RESULTS.md."""
    trained_variants = [v for v in cfg.variants if v.params_of is None]
    work = study.Work(work_dir, cfg, ["demos", "cae"] + [f"train:{v.label}" for v in
                                                         trained_variants]
                      + ["eval", "analysis", "write"], progress)
    # the phase bar closed on every exit: an error's line starts on a line of its own
    try:
        env = DoorEnv(cfg.door)
        with work.phase("demos"):
            demos = [work.cached_arrays(f"demos/set{d}", lambda d=d: expert.make_demos(
                env, study.demo_key(cfg, d), cfg.per_type, cfg.expert))
                for d in range(cfg.demo_sets)]
            study.check_demos(demos)
        with work.phase("cae"):
            norm = JointNormalizer.from_bounds(env.joint_low, env.joint_high)
            feats = study.features(work, demos, norm)
        trained, fit = {}, {}
        for v in trained_variants:
            with work.phase(f"train:{v.label}"):
                trained[v.label], fit[v.label] = study.train(work, v, feats, demos, fit)
        with work.phase("eval"):
            rows, records = study.evaluate(work, env, feats, trained, demos, fit)
        with work.phase("analysis"):
            report = study_report.analyse(work, env, demos, feats, trained, fit, records, out)
        with work.phase("write"):
            res = study_report.results_dict(cfg, rows, report, work.wall, command, work.compile)
            if previous is not None:
                res["previous"] = results.previous_summary(previous, CHANGES)
            res = results.finalize(res)
            res["figures"].update(study_report.success_figures(res, out))
            results.write_outputs(out, res)
    finally:
        work.close()
    return res


def main(argv=None) -> int:
    p = cli.parser(__doc__, prog="python -m experiments.reproduce")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="the 2-core CPU config (< 20 min)")
    mode.add_argument("--tiny", action="store_true", help="smallest config (a smoke test)")
    p.add_argument("--out", default=None, help="results directory (default runs/study[_MODE])")
    p.add_argument("--work", default=None, help="work directory: demos, models (orbax run "
                   "directories, readable by experiments.evaluate), evaluation records "
                   "(default runs/study_work[_MODE]); a rerun resumes from it")
    p.add_argument("--cache", default=".jax_cache", help="persistent compilation cache "
                   "directory ('' disables)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--rewrite", action="store_true", help="only regenerate OUT/RESULTS.md, the "
                   "verdicts and the success figures from OUT/results.json")
    p.add_argument("--previous", default=None, help="results.json of the previous version of "
                   "the study, whose headline effects RESULTS.md compares (read before the run)")
    a = p.parse_args(argv)
    name = "quick" if a.quick else "tiny" if a.tiny else "full"
    suffix = "" if name == "full" else f"_{name}"
    out = a.out or f"runs/study{suffix}"

    def body():
        if a.rewrite:
            res = study_report.rewrite(out)
        else:
            work = a.work or f"runs/study_work{suffix}"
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
            previous = None
            if a.previous:
                with open(a.previous) as f:
                    previous = json.load(f)
            res = run(PRESETS[name], out, work, cmd, not a.no_progress, previous)
        for k, v in res["verdicts"].items():
            print(f"{k}: {v['verdict']}")
        print(f"wrote {out}/RESULTS.md")

    return cli.run(body)


if __name__ == "__main__":
    sys.exit(main())
