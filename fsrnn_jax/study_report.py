"""A study's analysis and report: claims 3-4 inputs, mechanism diagnostics, figures, results dict.

Stages after evaluation (``experiments.reproduce``)::

    report = analyse(work, env, demos, feats, trained, fit, records, out, world)
    res = finalize(results_dict(cfg, rows, report, wall, command, world=world))

``analyse`` computes, from the final-epoch records and parameters of every member:
- attractor visits (claim 3; ``analysis.attractors``) and per-step Lyapunov exponents of the
  driven map ``h -> cell(h, x_t)`` along the recorded cell inputs ``H~_t`` (claim 4;
  ``analysis.lyapunov``) on each record's analysis subset, for the four base models;
- the mechanism diagnostics of ``fsrnn_jax.mechanism`` (noise scale, trigger, fit per output
  group, variance around the branch, what the foresight's candidates imagine);
- figures: PCA of hidden states (member 0), Lyapunov curves, the noise scale along the
  episodes, recovery GIFs.
"""
from __future__ import annotations

import datetime
import json
import os
import platform
from collections.abc import Mapping
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from fsrnn_jax import (
    ahead,
    compile_time,
    mechanism,
    models,
    plots,
    premise,
    results,
    study,
    verdicts,
    video,
)
from fsrnn_jax.analysis import attractors, events
from fsrnn_jax.analysis import lyapunov as lyapunov_lib
from fsrnn_jax.analysis import pca as pca_lib

BASE = ("rnn", "noise_rnn", "srnn", "fsrnn")
LYAP_BURN_IN = 3  # steps excluded from the Lyapunov peak search (frame alignment)


@partial(jax.jit, static_argnames=("cfg",))
def lyapunov_curves(params, cfg, cell_states, xs):
    """Largest per-step Lyapunov exponent of ``h -> cell(h, x_t)`` along recorded episodes:
    cell inputs ``H~_t`` flat ``[E, T, S]`` (``models.state_vector``), inputs ``[E, T, D]``
    -> ``[E, T]``."""
    _, unravel = ravel_pytree(models.init_state(cfg))

    def one(s, x):
        return lyapunov_lib.lyapunov_along(lambda h, u: models.cell(params, cfg, h, u)[0],
                                           jax.vmap(unravel)(s), x, k=1).per_step[:, 0]

    return jax.vmap(one)(cell_states, xs)


def claims_analysis(cfg, configs, feats, demos, trained, records, figdir: str, out: str,
                    door_names=study.DOOR_SPEC.types):
    """Attractor visits, Lyapunov exponents and the PCA figure of the base models."""
    set_index, _ = study.members(cfg)
    attractor, lyap, figures = {}, {}, {}
    for label in [m for m in BASE if (m, "random") in records]:
        mcfg = configs[label]
        rec = records[(label, "random")]
        final = trained[label][max(trained[label])]
        sub = rec["analysis_index"]
        visits, curves, classes = [], [], []
        for g, d in enumerate(set_index):
            p = mechanism.member(final, g)
            _, _, demo_h = mechanism.open_loop(p, mcfg, feats[d].x)
            grasp, onset = mechanism.demo_events(demos[d])
            ev = events.episode_events_batch(rec["grasped"][g][sub], rec["opening"][g][sub],
                                             rec["final_success"][g][sub])
            # the model's states and the driven map are indexed by the observation step, as
            # the demos' events are already
            seen = {k: events.observed_steps(ev[k]) for k in ("grasp", "onset")}
            visits.append(attractors.episode_visits(
                np.asarray(demo_h), feats[d].door_type, grasp, onset, rec["hidden"][g],
                seen["grasp"], rec["final_success"][g][sub], rec["door_type"][sub]))
            ls = np.asarray(lyapunov_curves(p, mcfg, jnp.asarray(rec["cell_state"][g]),
                                            jnp.asarray(rec["x"][g])))
            curves.append(ls)
            for j in range(ls.shape[0]):
                pk = LYAP_BURN_IN + int(np.argmax(ls[j, LYAP_BURN_IN:]))
                classes.append(verdicts.classify_peak(
                    pk, int(seen["grasp"][j]) if seen["grasp"][j] >= 0 else None,
                    int(seen["onset"][j]) if seen["onset"][j] >= 0 else None))
            if g == 0:
                pc = pca_lib.fit_pca(np.asarray(demo_h), 2)
                types = rec["door_type"][sub]
                dproj = {n: np.asarray(pca_lib.transform(pc, np.asarray(demo_h)[
                    feats[d].door_type == t])) for t, n in enumerate(door_names)}
                oproj = {n: np.asarray(pca_lib.transform(pc, rec["hidden"][g][types == t]))
                         for t, n in enumerate(door_names)}
                f = plots.plot_pca_trajectories(
                    dproj, oproj, os.path.join(figdir, f"pca_{label}.png"),
                    explained_variance_ratio=np.asarray(pc.explained_variance_ratio),
                    title=f"{label}: hidden states (set 0, seed {cfg.seeds[0]}); solid demos, "
                          f"dashed online")
                figures[f"PCA of hidden states: {label}"] = os.path.relpath(f, out)
        attractor[label] = attractors.summarise_visits(visits)
        c = np.concatenate(curves, 0)
        lyap[label] = {"curve": c.mean(0), "curve_peak": float(c.mean(0)[LYAP_BURN_IN:].max()),
                       "classes": verdicts.peak_classes(classes), "curves": c}
    if lyap:
        f = plots.plot_lyapunov({m: v.pop("curves") for m, v in lyap.items()}, None,
                                os.path.join(figdir, "lyapunov.png"),
                                title="largest per-step Lyapunov exponent, driven map, online "
                                      "episodes (final epoch, all members)")
        figures["Per-step Lyapunov exponents"] = os.path.relpath(f, out)
    return attractor, lyap, figures


def recovery_gifs(cfg, env, records, figdir: str, out: str, door_names=study.DOOR_SPEC.types):
    """One GIF per base model: its analysis-subset episode with the latest recovery."""
    figures, missing = {}, []
    render = jax.jit(jax.vmap(env.render_qpos, in_axes=(0, None)))
    for label in [m for m in BASE if (m, "random") in records]:
        rec = records[(label, "random")]
        sub = rec["analysis_index"]
        ev = events.episode_events_batch(rec["grasped"][:, sub], rec["opening"][:, sub],
                                         rec["final_success"][:, sub])
        score = np.where(ev["recovery"], ev["delay"] + 100 * ev["regrasp"], -1)
        if score.max() < 0:
            missing.append(f"recovery GIF for {label} (no analysed successful episode whose "
                           f"door moved > {events.RECOVERY_DELAY} steps after the grasp, nor "
                           f"a re-grasp)")
            continue
        g, j = np.unravel_index(int(score.argmax()), score.shape)
        frames = np.asarray(render(jnp.asarray(rec["qpos"][g, j]),
                                   jnp.asarray(rec["mocap_pos"][g, j])))
        path = os.path.join(figdir, f"recovery_{slug(label)}.gif")
        opening = rec["opening"][g, sub[j]]
        video.write_gif(path, frames[::2], opening[::2],
                        f"{label} {door_names[rec['door_type'][sub[j]]]} grasp@{ev['grasp'][g, j]} "
                        f"moves@{ev['onset'][g, j]}", fps=5, scale=3)
        figures[f"Recovery episode: {label}"] = os.path.relpath(path, out)
    return figures, missing


slug = study.slug


def analyse(work, env, demos, feats, trained, fit, records, out: str,
            world: study.WorldSpec = study.DOOR_SPEC) -> dict:
    """Claims 3-4, the mechanism diagnostics and the figures of a study (module docstring);
    ``world``: the world's spec (type names, output groups and motion group)."""
    cfg = work.cfg
    configs = {v.label: study.variant_config(cfg, v, feats[0], fit) for v in cfg.variants}
    figdir = os.path.join(out, "figures")
    os.makedirs(figdir, exist_ok=True)
    attractor, lyap, figures = claims_analysis(cfg, configs, feats, demos, trained, records,
                                               figdir, out, world.types)
    diag, figs = mechanism.diagnostics_list(cfg, configs, feats, demos, trained, fit, records,
                                            figdir, world)
    figures.update({k: os.path.relpath(v, out) for k, v in figs.items()})
    gifs, missing = recovery_gifs(cfg, env, records, figdir, out, world.types)
    figures.update(gifs)
    return {"analysis": {"attractor": attractor, "lyapunov": lyap}, "diagnostics": diag,
            "figures": figures, "missing": missing,
            "matched_noise": {v.label: configs[v.label].hidden_noise_std for v in cfg.variants
                              if v.noise_of is not None}}


def _inputs_text(cfg, world: study.WorldSpec) -> str:
    """The design text's words on what the models read."""
    if cfg.cae is None:
        return ("no camera: the models read the normalised joints alone (" + ", ".join(
            f"{g} dims {lo}..{hi - 1 if hi is not None else 'end'}"
            for g, (lo, hi) in world.groups.items()) + "), no CAE")
    return (f"{cfg.door.image_size}x{cfg.door.image_size} px), one CAE per set "
            f"({cfg.cae.feature_dim} features, {cfg.cae_train.epochs} epochs), frozen")


def design_text(cfg, world: study.WorldSpec, matched_noise: dict) -> str:
    """The study's design in one paragraph (RESULTS.md, premise report): sets, seeds, demos,
    cell, foresight, training, variants (``matched_noise``: {label: state noise std} of the
    noise-matched variants) and evaluation."""
    G = cfg.demo_sets * len(cfg.seeds)
    e, fc = cfg.evaluation, cfg.model.foresight
    return (
        f"The {cfg.world} world (hidden types {'/'.join(world.types)}). "
        f"{cfg.demo_sets} demonstration sets (expert keys {cfg.data_seed}.."
        f"{cfg.data_seed + cfg.demo_sets - 1}) x {len(cfg.seeds)} training seeds "
        f"{list(cfg.seeds)} = {G} members; {cfg.per_type} demos per type per set "
        f"({_inputs_text(cfg, world)}; "
        + (f"hier cell, {'/'.join(map(str, cfg.model.hier_sizes))} units (joint/image/union)"
           if cfg.model.cell == "hier" else f"{cfg.model.cell} cell, {cfg.model.hidden} units")
        + f"; foresight n={fc.n}, "
        f"T={fc.horizon}, noise scale f in [{fc.noise_min:g}, {fc.noise_max:g}] from the "
        + (f"model's own {fc.lo_pct:g}th-{fc.hi_pct:g}th percentile range of the statistic "
           f"(running, per member)" if fc.f_map == "running" else
           f"fixed map {fc.var_lo:g} .. {fc.var_hi:g}")
        + f", read as the noise {'std' if fc.as_std else 'variance'}; NLL beta "
        f"{cfg.train.nll_beta:g}; {cfg.train.epochs} epochs (Adam lr {cfg.train.lr:g}), "
        f"checkpoints every "
        f"{cfg.ckpt_every}. Variants: " + "; ".join(
            v.label + (f" (parameters of {v.params_of})" if v.params_of else "")
            + (f" (state noise std {matched_noise[v.label]:.3f}, the mean noise std "
               f"of {v.noise_of} in training)" if v.label in matched_noise
               else "")
            for v in cfg.variants) + f". Evaluation: {e.steps}-step episodes; random: "
        f"{e.episodes_per_type} episodes per type per member (set d's seed {e.seed}+d), "
        f"every checkpoint of the base models; demo: each set's {cfg.per_type} demo placements "
        f"x {len(world.types)} types x {e.demo_repeats} model keys, final epoch. Common random "
        f"numbers within a set.")


def results_dict(cfg, rows, report, wall, command, compiles=None,
                 world: study.WorldSpec = study.DOOR_SPEC, earlier: list | None = None,
                 ahead_jobs: Mapping | None = None) -> dict:
    """The results dict before ``finalize``. wall: {phase: seconds}; compiles:
    {phase: compile_time.CompileStats} of the same phases (absent: no compile columns);
    ``world``: the world's spec (its type names, output groups and motion group are stored,
    for the instruments that read the results back); ``earlier``: the earlier runs of a
    resumed work directory (``workdir.Work.earlier_runs``), stored as ``earlier_runs``;
    ``ahead_jobs``: {job: ``fsrnn_jax.ahead.Job``}, the programs compiled in background threads
    while the phases ran (stored as ``compile_ahead``, ``ahead.summary``; not in the phases'
    compile, nor in the wall total)."""
    dev = jax.devices()[0]
    design = design_text(cfg, world, report.get("matched_noise", {}))
    res = {"command": command or "experiments.reproduce.run", "mode": cfg.mode,
           "device": f"{dev.platform} {getattr(dev, 'device_kind', '')} x{jax.device_count()} "
                     f"({os.cpu_count()} CPU cores visible); jax {jax.__version__}, python "
                     f"{platform.python_version()}",
           "date": f"{datetime.datetime.now():%Y-%m-%d %H:%M}", "config": cfg.to_json(),
           "design_text": design, "world": cfg.world, "door_types": list(world.types),
           "groups": {g: list(v) for g, v in world.groups.items()},
           "motion_group": world.motion_group, "dists": list(study.DISTRIBUTIONS),
           "dist_text": study.DIST_TEXT, "claims": verdicts.CLAIMS, "figures": report["figures"],
           "missing_figures": report["missing"], "wall_s": dict(wall),
           "diagnostics": report["diagnostics"], "analysis": report["analysis"], "rows": rows}
    res["wall_s"]["total"] = float(sum(wall.values()))
    if earlier:
        res["earlier_runs"] = list(earlier)
    if compiles is not None:
        res["compile"] = {k: compiles[k].to_dict() for k in wall if k in compiles}
        res["compile"]["total"] = compile_time.totals(res["compile"].values())
    if ahead_jobs:
        res["compile_ahead"] = ahead.summary(ahead_jobs)
    return results.jsonable(res)


def finalize(res: dict) -> dict:
    """``results.finalize`` (tables, effects, claim verdicts) plus the premise and helps rules
    of ``fsrnn_jax.premise`` on the result (``res['premise']``, ``premise.assess``)."""
    res = results.finalize(res)
    res["premise"] = premise.assess(res)
    return res


def success_figures(res: dict, out: str) -> dict:
    """Success vs epoch (pooled band, per-set lines), final success per door type, and the
    effects forest plots, drawn from the result rows alone (``rewrite`` redraws them)."""
    figdir = os.path.join(out, "figures")
    os.makedirs(figdir, exist_ok=True)
    rows, cfg = res["rows"], res["config"]
    sets, seeds = list(range(cfg["demo_sets"])), list(cfg["seeds"])
    curve = [v["label"] for v in cfg["variants"] if v["curve"]]
    epochs, c = results.curves(rows, curve, "random", sets, seeds)
    figs = {}
    if len(epochs) > 1:
        figs["Success vs epoch"] = plots.plot_success_vs_epoch_pooled(
            epochs, c, os.path.join(figdir, "success_vs_epoch.png"),
            title="success (all door types), random placements: pooled mean, 95% band; thin: "
                  "per demo set")
    labels = [v["label"] for v in cfg["variants"]]
    final = res["tables"]["final_epoch"]
    for dist in res["dists"]:
        bars = {m: {d: results.member_values(rows, m, dist, final[m], d, sets, seeds).reshape(-1)
                    for d in list(res["door_types"]) + ["all"]} for m in labels}
        figs[f"Final success per door type ({dist})"] = plots.plot_success_bars(
            bars, os.path.join(figdir, f"success_bars_{dist}.png"),
            title=f"final-epoch success per door type, {study.DIST_TEXT[dist]} (members)")
        figs[f"Paired effects ({dist})"] = plots.plot_effects(
            res["effects"][dist], os.path.join(figdir, f"effects_{dist}.png"),
            title=f"paired differences, final epoch, {study.DIST_TEXT[dist]}")
    return {k: os.path.relpath(v, out) for k, v in figs.items()}


def rewrite(out: str, previous: dict | None = None, warm: dict | None = None) -> dict:
    """Recompute tables/verdicts from ``out``/results.json; regenerate RESULTS.md and the
    success figures. Figures made from the models that are absent move to 'Not produced'.
    ``previous``: a new comparison with the previous version (``results.previous_summary``)
    in place of the stored one; ``warm``: the results dict of the same study run again with
    the compilation cache this run filled, whose phase times RESULTS.md shows beside
    (``results.warm_summary``; ValueError where its design differs)."""
    path = os.path.join(out, "results.json")
    if not os.path.exists(path):
        raise ValueError(f"{path} not found: nothing to rewrite")
    with open(path) as f:
        res = json.load(f)
    res["diagnostics"] = mechanism.rederive(res.get("diagnostics", []))
    if previous is not None:
        res["previous"] = previous
    if warm is not None:
        res["warm_run"] = results.warm_summary(warm, res)
    res = finalize(res)
    res["figures"].update(success_figures(res, out))
    for title, rel in list(res["figures"].items()):
        if not os.path.exists(os.path.join(out, rel)):
            del res["figures"][title]
            res.setdefault("missing_figures", []).append(f"{title} ({rel}: file absent)")
    results.write_outputs(out, res)
    return res
