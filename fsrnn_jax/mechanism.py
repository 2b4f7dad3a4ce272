"""The mechanism of a study's trained members, measured: does the noise scale follow the
uncertainty, and what do the foresight's candidates imagine?

``diagnostics_list(cfg, configs, feats, demos, trained, fit, records, figdir)`` returns the
list of ``{name, data, text}`` that RESULTS.md prints and the premise grid reads, and the
figure of the noise scale along the episodes. Each entry is one
function of ``fsrnn_jax.diagnostics`` or ``fsrnn_jax.analysis.prediction`` applied to every
member (set d, seed s) and averaged over members (``mean_dicts``), or pooled over them:

- closed-loop behaviour per variant and evaluation distribution (records);
- the trigger: f and the predicted variance (per output group and of the foresight's
  statistic) on stalled / moving / holding steps, closed loop on random placements, for every
  stochastic variant;
- the noise scale f: its distribution open loop on the member's own demos and in closed loop
  (past the start-up transient), and its mean per phase of the demos (approach / branch /
  after), for every fsrnn variant;
- one-step prediction per output group on held-out demos (set d's models on set d+1's demos,
  encoded by set d's CAE), against the rnn and against "it stays as it is";
- the predicted variance around the branch, per output group and of the statistic (open
  loop on the demos);
- on the foresight search at every step of the demos (``search_on_demos``; for fsrnn and for
  srnn with the same foresight switched on): candidate diversity, what decides the argmin,
  the imagination of the unperturbed state against the data's future per phase, and which
  door type's future each candidate's imagination comes nearest to at the branch.

``compile_jobs`` compiles the two large programs (``open_loop``, ``search_on_demos``) ahead,
for the shapes the study's config plans. The world's output groups, type names and motion
group come from a ``study.WorldSpec`` (the door world's by default). Shapes follow
``fsrnn_jax.diagnostics``: demos ``x [N, T, D]`` type-major, demo i of each type sharing its
placement (so ``x[k * P + i]`` is demo i's future under door type k).
"""
from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from functools import partial

import jax
import numpy as np

from fsrnn_jax import diagnostics, models, multiseed, pipeline, plots, study
from fsrnn_jax import foresight as foresight_lib
from fsrnn_jax import train as train_lib
from fsrnn_jax.analysis import events, prediction
from fsrnn_jax.normalize import JointNormalizer

SEARCHED = ("fsrnn", "srnn + foresight at evaluation")  # the search taken apart for these
NAMES = {"trigger": "trigger (stalled vs moving steps, closed loop): ",
         "f": "noise scale f (open loop on demos; closed loop, random placements): ",
         "fit": "one-step prediction per output group (held-out demos, open loop)",
         "variance": "predicted variance around the branch (open loop on demos): ",
         "diversity": "candidate diversity (open loop on demos): ",
         "argmin": "what decides the argmin (open loop on demos): ",
         "imagination": "imagined future of the unperturbed state (open loop on demos): ",
         "futures": "door types the candidates imagine at the branch (open loop on demos): ",
         "training": "training fit (final epoch, mean over members)"}


def member(tree, g: int):
    return multiseed.unstack(tree, g)


def demo_events(demo: Mapping) -> tuple[np.ndarray, np.ndarray]:
    """(grasp step [N], door-motion onset step [N]) of a demo set."""
    return events.grasp_steps(demo["grasped"]), events.onset_steps(demo["opening"])


def open_loop(params, cfg: models.ModelConfig, x):
    """(mean, var, hidden) of the demos read open loop (``train.predict``: one program per
    config, noise_rnn's std an argument)."""
    return train_lib.predict(params, cfg, x, "open")


@partial(jax.jit, static_argnames=("cfg",))
def search_on_demos(params, cfg: models.ModelConfig, x, key):
    """The foresight search at every step of the demos read open loop (``x [N, T, D]``,
    params of one member): ``foresight.search``'s noise_std, mean, var, stat and chosen with
    leading ``[N, T]`` (mean/var ``[N, T, n, horizon, D]``), and ``plain [N, T, D]``: the
    ``o_{t+T}`` imagined from the unperturbed state ``H_t``. The carry follows the model's own
    step (``models.model_step``, same key, so the same candidates)."""
    fcfg = cfg.foresight
    cell_fn = lambda p, s, i: models.cell(p, cfg, s, i)  # noqa: E731

    def one(xs, k):
        def step(carry, inp):
            x_t, kt = inp
            s = foresight_lib.search(cell_fn, params, carry["rnn"], x_t, carry["var"], kt,
                                     fcfg, params.get("fmap"))
            plain = foresight_lib.imagine(cell_fn, params, carry["rnn"], x_t, fcfg.horizon)[0]
            carry, _, _, _ = models.model_step(params, cfg, carry, x_t, kt)
            out = {k_: s[k_] for k_ in ("noise_std", "mean", "var", "stat", "chosen")}
            return carry, {**out, "plain": plain[-1]}
        init = models.init_carry(cfg)
        return jax.lax.scan(step, init, (xs, jax.random.split(k, len(xs))))[1]

    keys = jax.random.split(key, x.shape[0])
    return jax.vmap(one)(x, keys)


def compile_jobs(cfg: study.StudyConfig, normalizer: JointNormalizer,
                 world: study.WorldSpec = study.DOOR_SPEC) -> dict[str, Callable[[], object]]:
    """Jobs for ``fsrnn_jax.ahead.Pool``, one per program: compile the analysis's large
    programs for the shapes the config plans (``study.demo_shape``, ``study.planned_features``),
    so that ``diagnostics_list`` and the claims' analysis compile none of them. They are
    ``open_loop`` (``"analysis: predict <label>"``, one per trained variant; noise_rnn's std is
    an argument, so a noise-matched variant runs its noise_rnn's) and ``search_on_demos``
    (``"analysis: search <label>"``, one per distinct fsrnn config), on one member's
    parameters and one demo set ``[N, T, D]``. The rest of the analysis compiles small
    programs at their first call."""
    planned = study.planned_features(cfg, normalizer)
    x = jax.ShapeDtypeStruct(study.demo_shape(cfg, world) + (planned.x.shape[-1],), np.float32)
    key = jax.eval_shape(lambda: jax.random.PRNGKey(0))
    configs = dict(zip([v.label for v in cfg.variants], study.program_configs(cfg, [planned]),
                       strict=True))

    def params(label):
        return jax.eval_shape(lambda: models.init_params(jax.random.PRNGKey(0), configs[label]))

    jobs, seen = {}, set()
    for v in cfg.variants:
        c = configs[v.label]
        predict = ("predict", models.split_noise_std(c)[0])  # noise_rnn's std an argument
        if v.params_of is None and predict not in seen:
            seen.add(predict)
            jobs[f"analysis: predict {v.label}"] = lambda v=v, c=c: train_lib.lower_predict(
                params(v.label), c, x, "open", key).compile()
        if v.model == "fsrnn" and ("search", c) not in seen:
            seen.add(("search", c))
            jobs[f"analysis: search {v.label}"] = lambda v=v, c=c: search_on_demos.lower(
                params(v.params_of or v.label), c, x, key).compile()
    return jobs


def mean_dicts(ds: Sequence):
    """Element-wise mean over members of identically structured dicts of numbers. A None
    (an undefined number, or a member without that part) is kept out of the mean, whatever
    the member's place; a key None for every member stays None. A count (an int) that every
    member shares stays that int."""
    vals = [d for d in ds if d is not None]
    if not vals:
        return None
    d0 = vals[0]
    if isinstance(d0, dict):
        return {k: mean_dicts([d.get(k) for d in vals]) for k in d0}
    if isinstance(d0, (list, tuple)):
        return [mean_dicts([d[i] for d in vals]) for i in range(len(d0))]
    if not isinstance(d0, (int, float, np.number, np.bool_)):
        return d0
    counts = [isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in vals]
    if all(counts) and len(set(vals)) == 1:
        return int(vals[0])
    return float(np.mean(vals))


def heldout_inputs(feats: Sequence[pipeline.Features], demos: Sequence[Mapping]) -> list:
    """Per demo set d, the next set's demos ``(d + 1) % D`` encoded by set d's CAE (without a
    camera: normalised) ``[N, T, D]``: demonstrations set d's models never saw (set d's own
    with one set)."""
    D = len(feats)
    return [np.asarray(f.encode(demos[(d + 1) % D].get("images"), demos[(d + 1) % D]["joints"]))
            for d, f in enumerate(feats)]


def type_futures(x, types, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """``x [N, T, D]`` type-major demos (P per type, demo i of each type at one placement) ->
    the K door types' futures of each demo's placement ``[K, N, T, D]`` (``x^k[t + horizon]``,
    zero past the end) and the true type ``[N]``."""
    x, types = np.asarray(x), np.asarray(types)
    K = int(types.max()) + 1
    P = x.shape[0] // K
    if P * K != x.shape[0] or not np.array_equal(types, np.repeat(np.arange(K), P)):
        raise ValueError("type futures need type-major demos with the same count per type")
    shifted = np.concatenate([x[:, horizon:], np.zeros_like(x[:, :horizon])], 1)
    idx = np.arange(x.shape[0]) % P
    return np.stack([shifted[k * P + idx] for k in range(K)]), types


def stat_groups(mcfg: models.ModelConfig, groups: Mapping = diagnostics.GROUPS) -> dict:
    """``groups`` plus ``statistic``: the dims the foresight's statistic reads (its mean over
    them is the statistic for ``statistic='mean'``)."""
    return {**groups, "statistic": mcfg.foresight.dims or (0, None)}


def _fit_text(d: Mapping) -> str:
    base = d.get("rnn", {})
    parts = []
    for label, groups in d.items():
        cells = []
        for g, v in groups.items():
            ratio = (None if v["error"] is None or not base.get(g, {}).get("error")
                     else v["error"] / base[g]["error"])
            cells.append(f"{g} {diagnostics.fmt(v['error'], '.3g')}"
                         + ("" if label == "rnn" or ratio is None else f" (x{ratio:.2f} rnn)")
                         + ("" if v["std"] is None or label.startswith(("rnn", "noise_rnn"))
                            else f" std {v['std']:.3g}"))
        parts.append(f"{label}: " + ", ".join(cells))
    stay = ", ".join(f"{g} {diagnostics.fmt(v['baseline'], '.3g')}"
                     for g, v in next(iter(d.values())).items())
    return "RMS one-step error; " + "; ".join(parts) + f"; it stays as it is: {stay}"


def _imagination_text(d: Mapping) -> str:
    return "; ".join(f"{phase}: " + ", ".join(
        f"{g} {diagnostics.fmt(v['error'], '.3g')} (nothing moves "
        f"{diagnostics.fmt(v['baseline'], '.3g')})" for g, v in groups.items())
        for phase, groups in d.items()) + " (RMS error of o_{t+T} against the data)"


def _futures_text(d: Mapping, door_names: Sequence[str], group: str) -> str:
    if not d.get("steps"):
        return "no branch steps"
    share = ", ".join(f"{n} {v:.0%}" for n, v in zip(door_names, d["share"], strict=False))
    return (f"candidates nearest each type's future ({group}): {share}; own type "
            f"{diagnostics.fmt(d['own_share'], '.0%')}; distinct types per step "
            f"{d['distinct_mean']:.2f} (1: {d['distinct_share']['1']:.0%}, all "
            f"{len(d['share'])}: {d['distinct_share'][str(len(d['share']))]:.0%}) over "
            f"{d['steps']:.0f} branch steps")


def diagnostics_list(cfg: study.StudyConfig, configs: Mapping[str, models.ModelConfig],
                     feats: Sequence[pipeline.Features], demos: Sequence[Mapping],
                     trained: Mapping, fit: Mapping, records: Mapping, figdir: str | None = None,
                     world: study.WorldSpec = study.DOOR_SPEC) -> tuple[list[dict], dict]:
    """The diagnostics list ``[{name, data, text}]`` (see the module docstring) and the
    figures ``{title: path}`` written to ``figdir`` (none if None); ``configs``: each
    variant's model config (``study.variant_config``); ``world``: the world's type names,
    output groups and motion group (on which the candidates' diversity and futures are
    measured)."""
    set_index, _ = study.members(cfg)
    groups, door_names, motion = world.groups, world.types, world.motion_group
    out, figures = [], {}

    def add(name, data, text):
        out.append({"name": name, "data": data, "text": text})

    def final(label):
        return trained[label][max(trained[label])]

    for dist in study.DISTRIBUTIONS:
        for v in cfg.variants:
            if (v.label, dist) in records:
                d = diagnostics.closed_loop_behaviour(records[(v.label, dist)], door_names)
                add(f"closed-loop behaviour: {v.label}, {study.DIST_TEXT[dist]}", d,
                    diagnostics.describe("closed_loop_behaviour", d))
    for v in cfg.variants:
        rec = records.get((v.label, "random"))
        if rec is None or v.model not in ("srnn", "fsrnn"):
            continue
        fc = configs[v.label].foresight
        d = diagnostics.trigger({**rec, "f": foresight_lib.scale_of_std(rec["noise_std"], fc)},
                                stat_groups(configs[v.label], groups))
        add(NAMES["trigger"] + v.label, d, diagnostics.describe("trigger", d))
    add(NAMES["training"],
        {k: {m: float(np.mean(x)) for m, x in f.items()} for k, f in fit.items()},
        "; ".join(f"{k}: " + ", ".join(f"{m} {np.mean(x):.3g}" for m, x in sorted(f.items()))
                  for k, f in fit.items()))

    held = heldout_inputs(feats, demos)
    one_step = {}
    for v in cfg.variants:
        if v.params_of is not None:
            continue
        mcfg = configs[v.label]
        per = []
        for g, d in enumerate(set_index):
            mean, var, _ = open_loop(member(final(v.label), g), mcfg, held[d])
            per.append(prediction.one_step_errors(
                np.asarray(mean), held[d], groups, np.asarray(var) if mcfg.stochastic
                else None, skip=diagnostics.TRANSIENT))
        one_step[v.label] = mean_dicts(per)
    add(NAMES["fit"], one_step, _fit_text(one_step))

    for v in cfg.variants:
        if v.model not in ("srnn", "fsrnn") or v.params_of is not None:
            continue
        mcfg = configs[v.label]
        splits = [diagnostics.variance_split(np.asarray(open_loop(
            member(final(v.label), g), mcfg, feats[d].x)[1]), *demo_events(demos[d]),
            stat_groups(mcfg, groups)) for g, d in enumerate(set_index)]
        d = mean_dicts(splits)
        add(NAMES["variance"] + v.label, d, diagnostics.describe("variance_split", d))

    searched = {v.label: [{k: np.asarray(a) for k, a in search_on_demos(
        member(final(v.params_of or v.label), g), configs[v.label], feats[d].x,
        jax.random.PRNGKey(g)).items()} for g, d in enumerate(set_index)]
        for v in cfg.variants if v.model == "fsrnn" and (v.params_of or v.label) in trained}
    for label, per in searched.items():
        fc = configs[label].foresight
        rec = records.get((label, "random"))
        f_demo = [foresight_lib.scale_of_std(s["noise_std"], fc) for s in per]
        # f's distribution past the start-up transient (f at step t reads o_t^var; steps
        # 1..TRANSIENT read the transient, step 0 runs without the foresight)
        past = 1 + diagnostics.TRANSIENT
        d = {"demos": diagnostics.f_distribution(np.concatenate(
                 [f[:, past:].ravel() for f in f_demo]), fc.noise_min, fc.noise_max),
             "windows": mean_dicts([diagnostics.window_means(f, *demo_events(demos[d]))
                                    for f, d in zip(f_demo, set_index, strict=True)])}
        if rec is not None:
            d["closed_loop"] = diagnostics.f_distribution(
                foresight_lib.scale_of_std(np.asarray(rec["noise_std"])[..., past:], fc),
                fc.noise_min, fc.noise_max)
        add(NAMES["f"] + label, d, diagnostics.describe("f_distribution", d))
        if figdir is not None and label == "fsrnn" and rec is not None:
            figures["Noise scale f along the episodes: fsrnn"] = noise_scale_figure(
                fc, f_demo, demos, rec, set_index, door_names,
                os.path.join(figdir, "noise_scale_fsrnn.png"))

    for label in SEARCHED:
        if label not in searched:
            continue
        fc = configs[label].foresight
        div, share, imag, fut = [], [], [], []
        for g, d in enumerate(set_index):
            s = searched[label][g]
            grasp, onset = demo_events(demos[d])
            win = diagnostics.windows(feats[d].x.shape[1], grasp, onset)
            # search arrays [N, T, n, horizon, D] -> the documented [n, horizon, N, T, D]
            sd = {"mean": np.moveaxis(s["mean"], (2, 3), (0, 1)),
                  "var": np.moveaxis(s["var"], (2, 3), (0, 1)),
                  "stat": np.moveaxis(s["stat"], 2, 0)}
            div.append(diagnostics.candidate_diversity(sd, win["branch"], motion, groups))
            share.append(diagnostics.argmin_share(sd, fc.dims, groups=groups))
            imag.append(prediction.imagination_errors(s["plain"], feats[d].x, fc.horizon,
                                                      groups, win))
            futures, true = type_futures(feats[d].x, feats[d].door_type, fc.horizon)
            fut.append(prediction.candidate_futures(s["mean"][:, :, :, -1], futures,
                                                    win["branch"], groups[motion], true))
        for key, kind, data in (("diversity", "candidate_diversity", mean_dicts(div)),
                                ("argmin", "argmin_share", mean_dicts(share))):
            add(NAMES[key] + label, data, diagnostics.describe(kind, data))
        data = mean_dicts(imag)
        add(NAMES["imagination"] + label, data, _imagination_text(data))
        data = mean_dicts(fut)
        add(NAMES["futures"] + label, data, _futures_text(data, door_names, motion))
    return out, figures


def rederive(diags: Sequence[Mapping]) -> list[dict]:
    """Stored diagnostics brought up to the current rules where the stored summary fixes the
    answer exactly (``study_report.rewrite``): a trigger whose f was 0 on every class (a model
    without foresight) has no stall whose f rises (``diagnostics.trigger`` counts only stalls
    with a noise scale before them)."""
    out = []
    for d in diags:
        d = dict(d)
        f = (d.get("data") or {}).get("f") if d["name"].startswith(NAMES["trigger"]) else None
        if f and all(not f.get(k) for k in diagnostics.CLASSES) and d["data"].get("stall_rise"):
            d["data"] = {**d["data"], "stall_rise": None, "stalled_episodes": 0}
            d["text"] = diagnostics.describe("trigger", d["data"])
        out.append(d)
    return out


def noise_scale_figure(fc: foresight_lib.ForesightConfig, f_demo: Sequence[np.ndarray],
                       demos: Sequence[Mapping], rec: Mapping, set_index,
                       door_names: Sequence[str], path: str) -> str:
    """``plots.plot_noise_scale`` of one variant: f on the demos (open loop, every member,
    aligned at the grasp, per door type) and in closed loop (random placements, aligned at
    the first grasp, successes and failures)."""
    demo_panel = {}
    for t, name in enumerate(door_names):
        f = np.concatenate([fd[demos[d]["door_type"] == t] for fd, d in
                            zip(f_demo, set_index, strict=True)])
        g = np.concatenate([demo_events(demos[d])[0][demos[d]["door_type"] == t]
                            for d in set_index])
        demo_panel[name] = (f, g)
    f = foresight_lib.scale_of_std(np.array(rec["noise_std"], float), fc)  # [G, B, T], a copy
    f = f.reshape(-1, f.shape[-1])
    f[:, 0] = np.nan  # an episode's first step runs without the foresight: no f, not f = 0
    # f at step t is read from observation t: align at the step the grasp is observed, as on
    # the demos
    g = events.observed_steps(events.grasp_steps(np.asarray(rec["grasped"]))).reshape(-1)
    ok = np.asarray(rec["final_success"]).reshape(-1) > 0.5
    closed = {"success": (f[ok], g[ok]), "failure": (f[~ok], g[~ok])}
    return plots.plot_noise_scale(
        {"demos (open loop), aligned at the grasp": demo_panel,
         "closed loop, random placements, aligned at the first grasp": closed},
        (fc.noise_min, fc.noise_max), path,
        title="fsrnn's noise scale f: mean and 5th-95th percentile band over all members")
