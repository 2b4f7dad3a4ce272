"""A study's analysis and report: claims 3-4 inputs, mechanism diagnostics, figures, results dict.

Stages after evaluation (``experiments.reproduce``)::

    report = analyse(work, env, demos, feats, trained, fit, records, out)
    res = results.finalize(results_dict(cfg, rows, report, wall, command))

``analyse`` computes, from the final-epoch records and parameters of every member:
- attractor visits (claim 3; ``analysis.attractors``) and per-step Lyapunov exponents of the
  driven map ``h -> cell(h, x_t)`` along the recorded cell inputs ``H~_t`` (claim 4;
  ``analysis.lyapunov``) on each record's analysis subset, for the four base models;
- the diagnostics of ``fsrnn_jax.diagnostics``: predicted variance split into arm / gripper /
  features around each demo's branch (open loop on the member's own demos), the trigger
  (blocked vs moving steps in closed loop), candidate diversity and the argmin's share per
  output group (``foresight.search`` on the demos, for fsrnn and for srnn with the same
  foresight), closed-loop behaviour per distribution, training fit;
- figures: PCA of hidden states (member 0), Lyapunov curves, recovery GIFs.
"""
from __future__ import annotations

import datetime
import json
import os
import platform
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from fsrnn_jax import diagnostics, models, multiseed, plots, results, study, verdicts, video
from fsrnn_jax import foresight as foresight_lib
from fsrnn_jax import train as train_lib
from fsrnn_jax.analysis import attractors, events
from fsrnn_jax.analysis import lyapunov as lyapunov_lib
from fsrnn_jax.analysis import pca as pca_lib

DOORS = ("push", "pull", "slide")
BASE = ("rnn", "noise_rnn", "srnn", "fsrnn")
LYAP_BURN_IN = 3  # steps excluded from the Lyapunov peak search (frame alignment)
DIST_TEXT = {"random": "random door placements and start poses",
             "demo": "the demonstrations' own placements and start poses"}


def _member(tree, g):
    return multiseed.unstack(tree, g)


def demo_events(demo: dict) -> tuple[np.ndarray, np.ndarray]:
    """(grasp step [N], door-motion onset step [N]) of a demo set."""
    return events.grasp_steps(demo["grasped"]), events.onset_steps(demo["opening"])


def _open_loop(params, cfg, x):
    """(mean, var, hidden) of the demos read open loop (``train.predict``, jitted per cfg)."""
    return train_lib.predict(params, cfg, x, "open")


@partial(jax.jit, static_argnames=("cfg",))
def search_on_demos(params, cfg: models.ModelConfig, x, key):
    """The foresight search at every step of the demos read open loop (``x [N, T, D]``,
    params of one member): ``foresight.search``'s noise_std, mean, var, stat and chosen with
    leading ``[N, T]`` (mean/var ``[N, T, n, horizon, D]``). The carry follows the model's
    own step (``models.model_step``, same key, so the same candidates)."""
    fcfg = cfg.foresight

    def one(xs, k):
        def step(carry, inp):
            x_t, kt = inp
            cell_fn = lambda p, s, i: models.cell(p, cfg, s, i)  # noqa: E731
            s = foresight_lib.search(cell_fn, params, carry["rnn"], x_t, carry["var"], kt,
                                     fcfg)
            carry, _, _, _ = models.model_step(params, cfg, carry, x_t, kt)
            return carry, {k_: s[k_] for k_ in ("noise_std", "mean", "var", "stat", "chosen")}
        return jax.lax.scan(step, models.init_carry(cfg), (xs, jax.random.split(k, len(xs))))[1]

    keys = jax.random.split(key, x.shape[0])
    return jax.vmap(one)(x, keys)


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


def claims_analysis(cfg, feats, demos, trained, records, figdir: str, out: str):
    """Attractor visits, Lyapunov exponents and the PCA figure of the base models."""
    set_index, _ = study.members(cfg)
    attractor, lyap, figures = {}, {}, {}
    for label in [m for m in BASE if (m, "random") in records]:
        v = next(x for x in cfg.variants if x.label == label)
        mcfg = study.calibrated_config(cfg, v, feats, trained)
        rec = records[(label, "random")]
        final = trained[label][max(trained[label])]
        sub = rec["analysis_index"]
        visits, curves, classes = [], [], []
        for g, d in enumerate(set_index):
            p = _member(final, g)
            _, _, demo_h = _open_loop(p, mcfg, feats[d].x)
            _, onset = demo_events(demos[d])
            ev = events.episode_events_batch(rec["grasped"][g][sub], rec["opening"][g][sub],
                                             rec["final_success"][g][sub])
            visits.append(attractors.episode_visits(
                np.asarray(demo_h), feats[d].door_type, onset, rec["hidden"][g],
                ev["grasp"], rec["final_success"][g][sub], rec["door_type"][sub]))
            ls = np.asarray(lyapunov_curves(p, mcfg, jnp.asarray(rec["cell_state"][g]),
                                            jnp.asarray(rec["x"][g])))
            curves.append(ls)
            for j in range(ls.shape[0]):
                pk = LYAP_BURN_IN + int(np.argmax(ls[j, LYAP_BURN_IN:]))
                classes.append(verdicts.classify_peak(
                    pk, int(ev["grasp"][j]) if ev["grasp"][j] >= 0 else None,
                    int(ev["onset"][j]) if ev["onset"][j] >= 0 else None))
            if g == 0:
                pc = pca_lib.fit_pca(np.asarray(demo_h), 2)
                types = rec["door_type"][sub]
                dproj = {n: np.asarray(pca_lib.transform(pc, np.asarray(demo_h)[
                    feats[d].door_type == t])) for t, n in enumerate(DOORS)}
                oproj = {n: np.asarray(pca_lib.transform(pc, rec["hidden"][g][types == t]))
                         for t, n in enumerate(DOORS)}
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


def mechanism(cfg, feats, demos, trained, fit, records) -> list[dict]:
    """The diagnostics list ``[{name, data, text}]`` (see the module docstring)."""
    set_index, _ = study.members(cfg)
    out = []

    def add(name, kind, data):
        out.append({"name": name, "data": data, "text": diagnostics.describe(kind, data)})

    for dist in study.DISTRIBUTIONS:
        for v in cfg.variants:
            if (v.label, dist) in records:
                add(f"closed-loop behaviour: {v.label}, {DIST_TEXT[dist]}", "closed_loop_behaviour",
                    diagnostics.closed_loop_behaviour(records[(v.label, dist)], DOORS))
    for v in cfg.variants:
        if (v.label, "random") in records and v.model in ("srnn", "fsrnn"):
            add(f"trigger (blocked vs moving steps, closed loop): {v.label}", "trigger",
                diagnostics.trigger(records[(v.label, "random")]))
    out.append({"name": "training fit (final epoch, mean over members)",
                "data": {k: {m: float(np.mean(x)) for m, x in f.items()} for k, f in fit.items()},
                "text": "; ".join(f"{k}: " + ", ".join(f"{m} {np.mean(x):.3g}" for m, x in
                                                       sorted(f.items())) for k, f in fit.items())})
    searched = [("fsrnn", "fsrnn"), ("srnn + foresight at evaluation", "srnn")]
    for v in cfg.variants:
        if v.model not in ("srnn", "fsrnn") or v.params_of is not None:
            continue
        mcfg = study.calibrated_config(cfg, v, feats, trained)
        final = trained[v.label][max(trained[v.label])]
        splits = [diagnostics.variance_split(np.asarray(_open_loop(_member(final, g), mcfg,
                                                                   feats[d].x)[1]),
                                             *demo_events(demos[d]))
                  for g, d in enumerate(set_index)]
        add(f"predicted variance around the branch (open loop on demos): {v.label}",
            "variance_split", _mean_dicts(splits))
    for label, params_of in searched:
        v = next((x for x in cfg.variants if x.label == label), None)
        if v is None or params_of not in trained:
            continue
        mcfg = study.calibrated_config(cfg, v, feats, trained)
        final = trained[params_of][max(trained[params_of])]
        div, share = [], []
        for g, d in enumerate(set_index):
            s = search_on_demos(_member(final, g), mcfg, feats[d].x,
                                      jax.random.PRNGKey(g))
            s = {k: np.moveaxis(np.asarray(a), (2, 3), (0, 1)) if a.ndim >= 5
                 else np.moveaxis(np.asarray(a), 2, 0) if k == "stat" else np.asarray(a)
                 for k, a in s.items()}
            grasp, onset = demo_events(demos[d])
            t = np.arange(feats[d].x.shape[1])
            branch = (t >= grasp[:, None] - 2) & (t <= onset[:, None] + 3)
            div.append(diagnostics.candidate_diversity(s, branch))
            share.append(diagnostics.argmin_share(s, mcfg.foresight.dims))
        add(f"candidate diversity (open loop on demos): {label}", "candidate_diversity",
            _mean_dicts(div))
        add(f"what decides the argmin (open loop on demos): {label}", "argmin_share",
            _mean_dicts(share))
    return out


def _mean_dicts(ds: list):
    """Element-wise mean over members of identically structured dicts of numbers (None kept
    out of the mean; a key None for every member stays None)."""
    d0 = ds[0]
    if isinstance(d0, dict):
        return {k: _mean_dicts([d[k] for d in ds]) for k in d0}
    vals = [d for d in ds if d is not None]
    if not vals:
        return None
    if isinstance(d0, (list, tuple)):
        return [_mean_dicts([d[i] for d in vals]) for i in range(len(d0))]
    return float(np.mean(vals)) if isinstance(d0, (int, float, np.number)) else d0


def recovery_gifs(cfg, env, records, figdir: str, out: str):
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
                        f"{label} {DOORS[rec['door_type'][sub[j]]]} grasp@{ev['grasp'][g, j]} "
                        f"moves@{ev['onset'][g, j]}", fps=5, scale=3)
        figures[f"Recovery episode: {label}"] = os.path.relpath(path, out)
    return figures, missing


slug = study.slug


def analyse(work, env, demos, feats, trained, fit, records, out: str) -> dict:
    cfg = work.cfg
    figdir = os.path.join(out, "figures")
    os.makedirs(figdir, exist_ok=True)
    attractor, lyap, figures = claims_analysis(cfg, feats, demos, trained, records, figdir, out)
    gifs, missing = recovery_gifs(cfg, env, records, figdir, out)
    figures.update(gifs)
    return {"analysis": {"attractor": attractor, "lyapunov": lyap},
            "diagnostics": mechanism(cfg, feats, demos, trained, fit, records),
            "figures": figures, "missing": missing}


def results_dict(cfg, rows, report, wall, command, compiles=None) -> dict:
    """The results dict before ``results.finalize``. wall: {phase: seconds}; compiles:
    {phase: compile_time.CompileStats} of the same phases (absent: no compile columns)."""
    dev = jax.devices()[0]
    G = cfg.demo_sets * len(cfg.seeds)
    e = cfg.evaluation
    design = (
        f"{cfg.demo_sets} demonstration sets (expert keys {cfg.data_seed}.."
        f"{cfg.data_seed + cfg.demo_sets - 1}) x {len(cfg.seeds)} training seeds "
        f"{list(cfg.seeds)} = {G} members; {cfg.per_type} demos per door type per set "
        f"({cfg.door.image_size}x{cfg.door.image_size} px), one CAE per set "
        f"({cfg.cae.feature_dim} features, {cfg.cae_train.epochs} epochs), frozen; "
        f"{cfg.model.cell} cell, {cfg.model.hidden} units; foresight n={cfg.model.foresight.n}, "
        f"T={cfg.model.foresight.horizon}; {cfg.train.epochs} epochs, checkpoints every "
        f"{cfg.ckpt_every}. Variants: " + "; ".join(
            v.label + (f" (parameters of {v.params_of})" if v.params_of else "")
            for v in cfg.variants) + f". Evaluation: {e.steps}-step episodes; random: "
        f"{e.episodes_per_type} episodes per door type per member (set d's seed {e.seed}+d), "
        f"every checkpoint of the base models; demo: each set's {cfg.per_type} demo placements "
        f"x 3 door types x {e.demo_repeats} model keys, final epoch. Common random numbers "
        f"within a set.")
    res = {"command": command or "experiments.reproduce.run", "mode": cfg.mode,
           "device": f"{dev.platform} {getattr(dev, 'device_kind', '')} x{jax.device_count()} "
                     f"({os.cpu_count()} CPU cores visible); jax {jax.__version__}, python "
                     f"{platform.python_version()}",
           "date": f"{datetime.datetime.now():%Y-%m-%d %H:%M}", "config": cfg.to_json(),
           "design_text": design, "door_types": list(DOORS), "dists": list(study.DISTRIBUTIONS),
           "dist_text": DIST_TEXT, "claims": verdicts.CLAIMS, "figures": report["figures"],
           "missing_figures": report["missing"], "wall_s": dict(wall),
           "diagnostics": report["diagnostics"], "analysis": report["analysis"], "rows": rows}
    res["wall_s"]["total"] = float(sum(wall.values()))
    if compiles is not None:
        res["compile"] = {k: compiles[k].to_dict() for k in wall if k in compiles}
        fields = next(iter(res["compile"].values()), {})
        res["compile"]["total"] = {f: sum(c[f] for c in res["compile"].values()) for f in fields}
    return results.jsonable(res)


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
            title=f"final-epoch success per door type, {DIST_TEXT[dist]} (members)")
        figs[f"Paired effects ({dist})"] = plots.plot_effects(
            res["effects"][dist], os.path.join(figdir, f"effects_{dist}.png"),
            title=f"paired differences, final epoch, {DIST_TEXT[dist]}")
    return {k: os.path.relpath(v, out) for k, v in figs.items()}


def rewrite(out: str) -> dict:
    """Recompute tables/verdicts from ``out``/results.json; regenerate RESULTS.md and the
    success figures. Figures made from the models that are absent move to 'Not produced'."""
    path = os.path.join(out, "results.json")
    if not os.path.exists(path):
        raise ValueError(f"{path} not found: nothing to rewrite")
    with open(path) as f:
        res = results.finalize(json.load(f))
    res["figures"].update(success_figures(res, out))
    for title, rel in list(res["figures"].items()):
        if not os.path.exists(os.path.join(out, rel)):
            del res["figures"][title]
            res.setdefault("missing_figures", []).append(f"{title} ({rel}: file absent)")
    results.write_outputs(out, res)
    return res
