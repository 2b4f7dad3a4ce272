"""The paper's experiment end to end, with a verdict per claim computed from the data.

    python -m experiments.reproduce [--quick] [--out results] [--work runs/reproduce]

Pipeline (each phase timed; one tqdm bar over the phases):

1. demos      scripted expert, ``per_type`` demonstrations of each door type (envs.expert)
2. cae        the CAE is pre-trained ONCE on all demo images and frozen; every model and seed
              reads the identical features (fair comparison)
3. train:M    for each model M in rnn, noise_rnn, srnn, fsrnn: all seeds as ONE vmapped
              program (fsrnn_jax.multiseed), checkpoints every ``ckpt_every`` epochs
              (WORK/ckpt/M.npz, params stacked [seed, ...] per epoch)
4. eval:M     every checkpoint (epoch 0 excluded) x every seed in closed loop with the fused
              evaluator (fsrnn_jax.closed_loop.make_evaluator, vmapped over seeds: one compile
              per model serves all its checkpoints and seeds); common random numbers: every
              checkpoint, seed and model meets the same episodes
5. analysis   PCA of hidden states (fit on the demos' open-loop hidden states, online
              trajectories projected), per-step Lyapunov exponents of the driven map on the
              online trajectories, recovery GIFs
6. diagnostics the measurements that explain the outcome (demo branch point, retry time,
              predicted variances at the branch, foresight candidate spread, eval-time sweep,
              training-time sweep: fsrnn retrained per foresight variant, final epoch only;
              WORK/ckpt/fsrnn_train_sweep<i>.npz)
7. write      results/results.json, results.csv, figures/, RESULTS.md (generated)

Modes: ``--quick`` (2-core CPU: 32 px images, CAE 20 epochs, 240 epochs, checkpoints every 60,
6 episodes per type per seed, 3 seeds),
default full (one GPU: 64 px, 1000 epochs, 50 episodes per type, eval-time foresight sweep).
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import platform
import sys
import time
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
from tqdm.auto import tqdm

from envs import expert as expert_lib
from envs.door import ARM_JOINTS, DOOR_TYPES, DoorConfig, DoorEnv
from fsrnn_jax import api
from fsrnn_jax import cae as C
from fsrnn_jax import closed_loop as CL
from fsrnn_jax import foresight as fs
from fsrnn_jax import models as M
from fsrnn_jax import multiseed as MS
from fsrnn_jax import plots
from fsrnn_jax import results as R
from fsrnn_jax import sharding as sharding_lib
from fsrnn_jax import train as T
from fsrnn_jax import video
from fsrnn_jax.analysis import lyapunov as LY
from fsrnn_jax.analysis import pca as PCA
from fsrnn_jax.normalize import JointNormalizer

ONSET = 0.02          # door-motion onset: first step with opening > 0.02
RECOVERY_DELAY = 15   # a success whose door moved > 15 steps after the grasp (demos: ~5) is a
                      # recovery (the first pushes went the wrong way), as is a re-grasp
LYAP_BURN_IN = 3      # steps excluded from the Lyapunov peak search (frame alignment)
CLAIMS = {
    "claim1": "1. fsrnn > 80% early, better than fully trained rnn / noise_rnn",
    "claim2": "2. conventional open <= 2 door types, fsrnn all 3",
    "claim3": "3. PCA: fsrnn's online hidden state moves between the motions' attractors",
    "claim4": "4. Lyapunov: rnn small; fsrnn peaks at grasp, noise_rnn at door motion",
    "ablation": "ablation: foresight helps (fsrnn > srnn)",
}


@dataclass(frozen=True)
class ReproConfig:
    """Everything that defines a reproduction run. ``sweep``: eval-time foresight variants
    (label, ForesightConfig overrides) applied to fsrnn's final params (no retraining).
    ``train_sweep``: training-time variants: fsrnn retrained with the overrides (same seeds,
    epochs and data) and evaluated with them at the final epoch on the same episodes; they
    tell whether fsrnn's gain over srnn comes from the selection or from the noise alone."""

    mode: str = "full"
    image_size: int = 64
    per_type: int = 5
    demo_steps: int | None = None   # None: DoorConfig.demo_steps (64)
    eval_steps: int | None = None   # None: DoorConfig.eval_steps (160)
    substeps: int | None = None     # None: DoorConfig.substeps (10 physics steps per control)
    feature_dim: int = 12
    cae_channels: tuple[int, ...] = (16, 32, 64)
    cae_epochs: int = 100
    hidden: int = 64
    foresight: fs.ForesightConfig = field(default_factory=fs.ForesightConfig)
    epochs: int = 1000
    ckpt_every: int = 100
    seeds: tuple[int, ...] = (0, 1, 2)
    models: tuple[str, ...] = M.MODELS
    episodes_per_type: int = 50
    analysis_episodes_per_type: int = 10   # Lyapunov / attractor episodes per type per seed
    pca_online_per_type: int = 2
    gif_scale: int = 3
    sweep: tuple = ()
    train_sweep: tuple = ()
    data_seed: int = 0
    eval_seed: int = 1000

    def door_config(self) -> DoorConfig:
        """The door world (``eval_steps`` overrides only the evaluator's episode length)."""
        kw = {"image_size": self.image_size}
        if self.demo_steps is not None:
            kw["demo_steps"] = self.demo_steps
        if self.substeps is not None:
            kw["substeps"] = self.substeps
        return DoorConfig(**kw)


TRAIN_SWEEP = (("n=1 (noise, no selection)", {"n": 1}), ("T=1", {"horizon": 1}),
               ("noise [0.15, 0.45]", {"noise_min": 0.15, "noise_max": 0.45}),
               # the statistic (noise scale and selection) over the joints' variances only
               ("joints-only variance", {"dims": (0, len(ARM_JOINTS))}))
FULL = ReproConfig(sweep=(("n=1 (no selection)", {"n": 1}), ("n=32", {"n": 32}),
                          ("T=15", {"horizon": 15}), ("T=1", {"horizon": 1}),
                          ("noise [0.15, 0.45]", {"noise_min": 0.15, "noise_max": 0.45})),
                   train_sweep=TRAIN_SWEEP)
QUICK = ReproConfig(mode="quick", image_size=32, cae_epochs=20, epochs=240, ckpt_every=60,
                    episodes_per_type=6, analysis_episodes_per_type=3,
                    sweep=(("n=1 (no selection)", {"n": 1}),), train_sweep=TRAIN_SWEEP)
TINY = ReproConfig(mode="tiny", image_size=16, per_type=2, eval_steps=40,
                   feature_dim=4, cae_channels=(8, 8), cae_epochs=2, hidden=16,
                   foresight=fs.ForesightConfig(n=2, horizon=2), epochs=4, ckpt_every=2,
                   seeds=(0, 1), episodes_per_type=1, analysis_episodes_per_type=1,
                   pca_online_per_type=1, gif_scale=2, sweep=(("n=1", {"n": 1}),),
                   train_sweep=(("n=1", {"n": 1}),))


def _log(msg: str, path: str | None):
    if path:
        with open(path, "a") as f:
            f.write(f"- {datetime.datetime.now():%H:%M:%S} {msg}\n")


# ----------------------------------------------------------------------------- events

def first_true(a: np.ndarray) -> int | None:
    """First index where a [T] is true, or None."""
    idx = np.flatnonzero(a)
    return int(idx[0]) if idx.size else None


def episode_events(grasped: np.ndarray, opening: np.ndarray, success: float) -> dict:
    """Grasp step, door-motion onset, re-grasp and recovery flags of one episode ([T] each)."""
    g = first_true(grasped)
    o = first_true(opening > ONSET)
    regrasp = bool(g is not None and np.any(np.diff(grasped.astype(int)) < 0)
                   and np.any(np.diff(grasped.astype(int))[g:] > 0))
    delay = None if (g is None or o is None) else o - g
    recovery = bool(success > 0.5 and ((delay is not None and delay > RECOVERY_DELAY) or regrasp))
    return {"grasp": g, "onset": o, "delay": delay, "regrasp": regrasp, "recovery": recovery}


# ----------------------------------------------------------------------------- pieces

def cell_input_states(cfg: M.ModelConfig, params, post_states, xs, chosen, noise_std, k_model):
    """The recurrent states as fed to the cell at each step of a recorded episode.

    ``post_states`` [T, S] (state_vector after step t), ``xs`` [T, D], ``chosen`` [T] and
    ``noise_std`` [T] (the foresight's recorded choice and noise scale). Returns the pytree
    ``H~_t`` (leaves [T, H]): ``H_t`` (the state after step t-1, zeros at t=0) plus
    noise_rnn's noise / fsrnn's *recorded* chosen candidate noise, redrawn from the episode's
    own step keys (``fold_in(k_model, t)``), i.e. exactly what ``models.model_step`` fed to
    the cell. The recorded choice is used rather than re-running the argmin: the candidates'
    final variances differ by < 1%, so a recomputation in another program can flip near-ties.
    Consistency ``cell(H~_t, x_t) == post_states[t]`` is checked by the caller."""
    template = M.init_state(cfg)
    _, unravel = ravel_pytree(template)
    Tn = xs.shape[0]
    pre = jnp.concatenate([jnp.zeros_like(post_states[:1]), post_states[:-1]], 0)

    def one(h_flat, c, std, t):
        state = unravel(h_flat)
        key = jax.random.fold_in(k_model, t)
        if cfg.model == "noise_rnn":
            state = M.noise_rnn_perturb(cfg, state, key)
        elif cfg.model == "fsrnn":
            state = fs.apply_choice(state, fs.candidate_noise(key, state, cfg.foresight), c, std)
        return state

    return jax.vmap(one)(pre, chosen, noise_std, jnp.arange(Tn))


def render_frames(env: DoorEnv):
    """jit(vmap) program: qpos [T, nq], mocap_pos [nm, 3] -> images uint8 [T, H, W, 3]."""
    from mujoco import mjx

    def one(q, mocap):
        d = env._data0.replace(qpos=q, mocap_pos=mocap)
        d = mjx.kinematics(env.world_model(d), d)
        return env.observe(d)["image"]

    return jax.jit(jax.vmap(one, in_axes=(0, None)))


def union_params(p: dict, template: dict) -> dict:
    """``p`` with every leaf of ``template`` it lacks added as zeros (e.g. the variance head of
    rnn/noise_rnn, which ignore it), so all models share one parameter structure."""
    out = dict(p)
    for k, v in template.items():
        if k not in out:
            out[k] = jax.tree_util.tree_map(np.zeros_like, v)
        elif isinstance(v, dict):
            out[k] = union_params(out[k], v)
    return out


def make_multi_evaluator(env: DoorEnv, spec: CL.PolicySpec, cfgs: list, num_steps: int,
                         devices=None) -> CL.Evaluator:
    """ONE fused program for several models of one state structure (the four models, and
    eval-time foresight variants): ``fn({"which": int32 [], "p": rnn_params [S, ...] (union
    structure), "cae": cae_params}, keys [B, 2], door_types [B]) -> dict of [S, B, ...]``.

    ``closed_loop.run_episode`` (camera, CAE, model, physics in one scan) with its model step
    replaced by ``lax.switch(which, [models.model_step(., cfg_i, .) ...])``; ``which`` is not
    batched, so only the selected model runs. Vmapped over seeds (params' leading axis) and
    episodes. Why one program: on the 2-core CPU each fused evaluator took 55-155 s to compile
    (physics dominates); one switch program compiles the physics once for all models.
    devices: as ``closed_loop.make_evaluator``'s (default every visible device): the episode
    axis is split over them, so the result does not depend on the device count."""
    def step(rp, carry, x, key):
        def branch(cfg):
            def f(p, c, xx, k):
                c, mean, var, aux = M.model_step(p, cfg, c, xx, k)
                # candidate count differs between variants; the evaluator records only
                # chosen / noise_std, so cand_var is dropped to keep one output structure
                return c, mean, var, {"chosen": aux["chosen"], "noise_std": aux["noise_std"]}
            return f
        return jax.lax.switch(rp["which"], [branch(c) for c in cfgs], rp["p"], carry, x, key)

    def one_seed(which, p, cae, keys, types):
        params = {"rnn": {"which": which, "p": p}, "cae": cae}
        return jax.vmap(lambda k, d: CL.run_episode(env, spec, params, k, d, num_steps,
                                                    False, True, step))(keys, types)

    def batch(params, keys, types):
        return jax.vmap(one_seed, in_axes=(None, 0, None, None, None))(
            params["which"], params["p"], params["cae"], keys, types)

    return CL.Evaluator(batch, sharding_lib.batch_mesh(devices), out_axis=1)


def multi_params(which: int, rnn_params, cae_params) -> dict:
    """The ``params`` argument of ``make_multi_evaluator``'s program."""
    return {"which": jnp.int32(which), "p": rnn_params, "cae": cae_params}


def _stack_np(tree):
    return jax.tree_util.tree_map(np.asarray, jax.device_get(tree))


def save_checkpoints(path: str, ckpts: dict[int, dict]):
    flat = {}
    for e, p in ckpts.items():
        leaves, _ = jax.tree_util.tree_flatten_with_path(p)
        for kp, leaf in leaves:
            flat[f"e{e}/" + jax.tree_util.keystr(kp)] = np.asarray(leaf)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    np.savez(path, **flat)


# ----------------------------------------------------------------------------- pipeline

def run(rc: ReproConfig, out: str, work: str, command: str = "", progress: bool = True,
        log_path: str | None = None) -> dict:
    """Run the whole reproduction; write ``out``/{results.json, results.csv, RESULTS.md,
    figures/}; return the results dict."""
    t_total = time.perf_counter()
    figdir = os.path.join(out, "figures")
    os.makedirs(figdir, exist_ok=True)
    wall: dict[str, float] = {}
    train_sweep = rc.train_sweep if "fsrnn" in rc.models else ()
    phases = ["demos", "cae"] + [f"train:{m}" for m in rc.models] + \
        [f"train:fsrnn {label}" for label, _ in train_sweep] + ["eval:compile"] + \
        [f"eval:{m}" for m in rc.models] + \
        (["eval:sweep"] if rc.sweep or train_sweep else []) + ["analysis", "diagnostics", "write"]
    bar = tqdm(total=len(phases), desc="reproduce", unit="phase", disable=not progress)

    def phase(name):
        bar.set_postfix_str(name)
        _log(f"phase {name} start", log_path)
        return time.perf_counter()

    def done(name, t0):
        wall[name] = time.perf_counter() - t0
        _log(f"phase {name} done in {wall[name]:.1f} s", log_path)
        bar.update()

    # 1. demos -------------------------------------------------------------------------
    t0 = phase("demos")
    dcfg = rc.door_config()
    env = DoorEnv(dcfg)
    demos = expert_lib.make_demos(env, jax.random.PRNGKey(rc.data_seed), rc.per_type,
                                  steps=dcfg.demo_steps)
    n_demo, demo_T = demos["joints"].shape[:2]
    J = env.num_joints
    norm = JointNormalizer.from_bounds(env.joint_low, env.joint_high)
    done("demos", t0)

    # 2. CAE ---------------------------------------------------------------------------
    t0 = phase("cae")
    ccfg = C.CAEConfig(image_size=rc.image_size, feature_dim=rc.feature_dim,
                       channels=rc.cae_channels)
    cae_params, cae_hist = C.train_cae(demos["images"].reshape((-1,) + demos["images"].shape[2:]),
                                       ccfg, C.CAETrainConfig(epochs=rc.cae_epochs),
                                       progress=False)
    x = api.sequences_to_inputs(cae_params, ccfg, norm, demos["images"], demos["joints"])
    done("cae", t0)

    # 3. training ----------------------------------------------------------------------
    cfgs = {m: M.ModelConfig(model=m, input_dim=J + rc.feature_dim, joint_dim=J,
                             hidden=rc.hidden, foresight=rc.foresight) for m in rc.models}
    tcfg = T.TrainConfig(epochs=rc.epochs)
    ckpts: dict[str, dict[int, dict]] = {}
    histories = {}
    for m in rc.models:
        t0 = phase(f"train:{m}")
        ckpts[m] = {}
        params, hist = MS.train_seeds(
            x, cfgs[m], tcfg, rc.seeds, rc.ckpt_every,
            on_checkpoint=lambda e, p, m=m: ckpts[m].__setitem__(e, _stack_np(p)))
        histories[m] = hist
        save_checkpoints(os.path.join(work, "ckpt", f"{m}.npz"), ckpts[m])
        done(f"train:{m}", t0)
    variant = lambda over: dataclasses.replace(  # noqa: E731
        cfgs["fsrnn"], foresight=dataclasses.replace(rc.foresight, **over))
    trained_variants = {}  # label -> (cfg, final params [S, ...])
    for label, over in train_sweep:
        t0 = phase(f"train:fsrnn {label}")
        vcfg = variant(over)
        params, _ = MS.train_seeds(x, vcfg, tcfg, rc.seeds, rc.ckpt_every)
        trained_variants[label] = (vcfg, _stack_np(params))
        path = os.path.join(work, "ckpt", f"fsrnn_train_sweep{len(trained_variants)}.npz")
        save_checkpoints(path, {rc.epochs: trained_variants[label][1]})
        done(f"train:fsrnn {label}", t0)

    # 4. evaluation --------------------------------------------------------------------
    keys, types = CL.episode_keys(rc.eval_seed, rc.episodes_per_type, len(DOOR_TYPES))
    types_np = np.asarray(types)
    n_steps = rc.eval_steps or dcfg.eval_steps
    t0 = phase("eval:compile")
    branches = [(m, cfgs[m]) for m in rc.models]
    rows, final_out, eval_wall, sweep_out, train_sweep_out = [], {}, {}, {}, {}
    # (branch index, params or None = fsrnn's final, where the success goes, its label)
    sweep_jobs = []
    if "fsrnn" in rc.models:
        for label, over in rc.sweep:
            sweep_jobs.append((len(branches), None, sweep_out, label))
            branches.append((f"fsrnn {label}", variant(over)))
    for label, (c, p) in trained_variants.items():
        sweep_jobs.append((len(branches), p, train_sweep_out, label))
        branches.append((f"fsrnn trained {label}", c))
    spec = CL.PolicySpec(cfgs[rc.models[-1]], ccfg, norm)
    ev = make_multi_evaluator(env, spec, [c for _, c in branches], n_steps)
    template = _stack_np(MS.init_states(cfgs[rc.models[-1]], tcfg, rc.seeds)[0])
    union = lambda p: union_params(p, template)  # noqa: E731
    ev = ev.compile(multi_params(0, union(ckpts[rc.models[0]][max(ckpts[rc.models[0]])]),
                                 cae_params), keys, types)
    done("eval:compile", t0)
    for bi, (m, _) in enumerate(branches[:len(rc.models)]):
        t0 = phase(f"eval:{m}")
        epochs = sorted(e for e in ckpts[m] if e > 0)
        per_call = []
        for e in epochs:
            tc = time.perf_counter()
            res = ev(multi_params(bi, union(ckpts[m][e]), cae_params), keys, types)
            want = None if e == epochs[-1] else ("final_success", "opening")
            res = jax.device_get(res if want is None else {k: res[k] for k in want})
            per_call.append(time.perf_counter() - tc)
            for si, seed in enumerate(rc.seeds):
                succ = np.asarray(res["final_success"][si]) > 0.5
                op = np.asarray(res["opening"][si])[:, -1]
                for d, name in enumerate(DOOR_TYPES):
                    mask = types_np == d
                    rows.append({"model": m, "seed": int(seed), "epoch": int(e),
                                 "door_type": name, "episodes": int(mask.sum()),
                                 "success": float(succ[mask].mean()),
                                 "final_opening": float(op[mask].mean())})
            if want is None:
                final_out[m] = {k: np.asarray(v) for k, v in res.items()}
        eval_wall[m] = {"calls": len(per_call), "mean_call_s": float(np.mean(per_call)),
                        "episodes_per_call": int(len(rc.seeds) * len(types_np)),
                        "control_steps_per_s": float(len(rc.seeds) * len(types_np) * n_steps
                                                     / np.mean(per_call))}
        done(f"eval:{m}", t0)
    if sweep_jobs:
        t0 = phase("eval:sweep")
        for bi, p, dest, label in sweep_jobs:
            p = ckpts["fsrnn"][max(ckpts["fsrnn"])] if p is None else p
            r = jax.device_get(ev(multi_params(bi, union(p), cae_params), keys,
                                  types)["final_success"])
            dest[label] = np.asarray(r) > 0.5
        done("eval:sweep", t0)

    # 5. analysis ----------------------------------------------------------------------
    t0 = phase("analysis")
    figures, missing = {}, []
    final_epoch = {m: max(ckpts[m]) for m in rc.models}
    k_models = jax.vmap(lambda k: CL.split_episode_key(k)[1])(keys)  # per-episode model keys
    # events of every final-checkpoint episode
    events = {m: [[episode_events(final_out[m]["grasped"][si, i], final_out[m]["opening"][si, i],
                                  final_out[m]["final_success"][si, i])
                   for i in range(len(types_np))] for si in range(len(rc.seeds))]
              for m in rc.models}
    demo_onset = (demos["opening"] > ONSET).argmax(1)
    # analysis subset of episodes: the first analysis_episodes_per_type of each type
    sub = np.concatenate([np.flatnonzero(types_np == d)[:rc.analysis_episodes_per_type]
                          for d in range(len(DOOR_TYPES))])
    pca_info, attractor, lyap = {}, {}, {}
    for m in rc.models:
        cfg = cfgs[m]
        pred = jax.jit(lambda p, xx, cfg=cfg: T.predict(p, cfg, xx, "open"))

        def lyap_fn(p, states, xs, cfg=cfg):
            return LY.lyapunov_along(lambda h, u: M.cell(p, cfg, h, u)[0], states, xs, k=1)

        lyap_batch = jax.jit(jax.vmap(lyap_fn, in_axes=(None, 0, 0)))
        cis = jax.jit(jax.vmap(lambda p, s, xx, c, sd, k, cfg=cfg: cell_input_states(
            cfg, p, s, xx, c, sd, k), in_axes=(None, 0, 0, 0, 0, 0)))
        cell_b = jax.jit(lambda p, s, xx, cfg=cfg: M.state_vector(cfg, M.cell(p, cfg, s, xx)[0]))
        multi, correct, n_succ, per_step_all, classes, cons_err = [], [], 0, [], [], 0.0
        multi_g = []
        for si, seed in enumerate(rc.seeds):
            p = MS.unstack(ckpts[m][final_epoch[m]], si)
            _, _, demo_h = pred(p, x)
            demo_h = np.asarray(demo_h)
            # attractors: per type, centroid of demo hidden states from the onset on
            cents = np.stack([np.concatenate([demo_h[n, demo_onset[n]:] for n in
                                              np.flatnonzero(demos["door_type"] == d)])
                              .mean(0) for d in range(len(DOOR_TYPES))])
            hid = final_out[m]["hidden"][si]
            for i in range(len(types_np)):
                ev_ = events[m][si][i]
                if ev_["grasp"] is None:
                    multi.append(False)
                    continue
                hs = hid[i, ev_["grasp"]:]
                lab = np.argmin(((hs[:, None, :] - cents[None]) ** 2).sum(-1), axis=1)
                multi.append(len(np.unique(lab)) >= 2)
                multi_g.append(multi[-1])
                if final_out[m]["final_success"][si, i] > 0.5:
                    n_succ += 1
                    correct.append(lab[-1] == types_np[i])
            if si == 0:
                pc = PCA.fit_pca(demo_h, 2)
                dproj = {name: np.asarray(PCA.transform(pc, demo_h[demos["door_type"] == d]))
                         for d, name in enumerate(DOOR_TYPES)}
                oproj = {name: np.asarray(PCA.transform(
                    pc, hid[np.flatnonzero(types_np == d)[:rc.pca_online_per_type]]))
                    for d, name in enumerate(DOOR_TYPES)}
                f = plots.plot_pca_trajectories(
                    dproj, oproj, os.path.join(figdir, f"pca_{m}.png"),
                    explained_variance_ratio=np.asarray(pc.explained_variance_ratio),
                    title=f"{m}: hidden states (epoch {final_epoch[m]}, seed {seed}); "
                          f"solid demos, dashed online")
                figures[f"PCA of hidden states: {m}"] = os.path.relpath(f, out)
                pca_info[m] = {"explained_variance_ratio": np.asarray(
                    pc.explained_variance_ratio).tolist()}
            # Lyapunov on the analysis subset
            st = cis(p, jnp.asarray(final_out[m]["state"][si][sub]),
                     jnp.asarray(final_out[m]["x"][si][sub]),
                     jnp.asarray(final_out[m]["chosen"][si][sub]),
                     jnp.asarray(final_out[m]["noise_std"][si][sub]), k_models[sub])
            # consistency: the cell applied to the reconstructed inputs gives the recorded states
            nxt = jax.vmap(lambda s, xx: cell_b(p, s, xx))(st, jnp.asarray(
                final_out[m]["x"][si][sub]))
            cons_err = max(cons_err, float(jnp.max(jnp.abs(nxt - final_out[m]["state"][si][sub]))))
            ls = np.asarray(lyap_batch(p, st, jnp.asarray(final_out[m]["x"][si][sub])).per_step)
            ls = ls[..., 0]  # [E, T]
            per_step_all.append(ls)
            for j, i in enumerate(sub):
                ev_ = events[m][si][i]
                pk = LYAP_BURN_IN + int(np.argmax(ls[j, LYAP_BURN_IN:]))
                classes.append(R.classify_peak(pk, ev_["grasp"], ev_["onset"]))
        attractor[m] = {"multi": float(np.mean(multi)) if multi else None,
                        "correct": float(np.mean(correct)) if correct else None,
                        "episodes": len(multi), "successes": n_succ,
                        "multi_among_grasped": float(np.mean(multi_g)) if multi_g else None,
                        "grasped_episodes": len(multi_g)}
        curves = np.concatenate(per_step_all, 0)
        lyap[m] = {"curve": curves.mean(0), "curves": curves,
                   "curve_peak": float(curves.mean(0)[LYAP_BURN_IN:].max()),
                   "classes": R.peak_classes(classes), "consistency_max_abs_err": cons_err}
    # Lyapunov figure: seed-0 analysis episodes' mean per model, events = mean grasp/onset
    ev_times = {}
    for m in rc.models:
        gs = [events[m][0][i]["grasp"] for i in sub if events[m][0][i]["grasp"] is not None]
        os_ = [events[m][0][i]["onset"] for i in sub if events[m][0][i]["onset"] is not None]
        ev_times[m] = {"grasp (mean)": float(np.mean(gs)) if gs else [],
                       "door moves (mean)": float(np.mean(os_)) if os_ else []}
    f = plots.plot_lyapunov({m: lyap[m]["curves"] for m in rc.models}, ev_times,
                            os.path.join(figdir, "lyapunov.png"),
                            title="largest per-step Lyapunov exponent, driven map, online "
                                  "episodes (final epoch, all seeds)")
    figures["Per-step Lyapunov exponents"] = os.path.relpath(f, out)
    door_names = list(DOOR_TYPES)
    figures.update(success_figures(rows, rc.models, rc.seeds, out))
    # recovery GIFs
    render = None
    for m in rc.models:
        best = None
        for si in range(len(rc.seeds)):
            for i in range(len(types_np)):
                ev_ = events[m][si][i]
                if ev_["recovery"]:
                    score = (ev_["delay"] or 0) + (100 if ev_["regrasp"] else 0)
                    if best is None or score > best[0]:
                        best = (score, si, i)
        if best is None:
            missing.append(f"recovery GIF for {m} (no successful episode whose door moved > "
                           f"{RECOVERY_DELAY} steps after the grasp, nor a re-grasp)")
            continue
        _, si, i = best
        render = render or render_frames(env)
        frames = np.asarray(render(jnp.asarray(final_out[m]["qpos"][si, i]),
                                   jnp.asarray(final_out[m]["mocap_pos"][si, i])))
        ev_ = events[m][si][i]
        path = os.path.join(figdir, f"recovery_{m}.gif")
        video.write_gif(path, frames[::2], final_out[m]["opening"][si, i][::2],
                        f"{m} {DOOR_TYPES[types_np[i]]} grasp@{ev_['grasp']} "
                        f"moves@{ev_['onset']}", fps=5, scale=rc.gif_scale)
        figures[f"Recovery episode: {m}"] = os.path.relpath(path, out)
    done("analysis", t0)

    # 6. diagnostics -------------------------------------------------------------------
    t0 = phase("diagnostics")
    diags = diagnostics(rc, env, demos, x, cfgs, ckpts, final_epoch, events, final_out,
                        types_np, sweep_out, histories, lyap, cae_hist, attractor,
                        train_sweep_out)
    done("diagnostics", t0)

    # 7. verdicts + files --------------------------------------------------------------
    t0 = phase("write")
    dev = jax.devices()[0]
    setup = (f"{rc.per_type} demos per door type ({demo_T} steps, {rc.image_size}x"
             f"{rc.image_size} px, {dcfg.substeps} physics steps of {dcfg.timestep * 1e3:g} ms "
             f"per control step), CAE ({rc.feature_dim} features, {rc.cae_epochs} epochs) "
             f"pre-trained once and shared; LSTM {rc.hidden} units; foresight n={rc.foresight.n},"
             f" T={rc.foresight.horizon}, noise [{rc.foresight.noise_min}, "
             f"{rc.foresight.noise_max}]; {rc.epochs} epochs (checkpoints every "
             f"{rc.ckpt_every}); seeds {list(rc.seeds)} (vmapped); evaluation "
             f"{rc.episodes_per_type} episodes per door type per seed and checkpoint, "
             f"{n_steps} steps, same episodes for every model/seed/checkpoint.")
    res = {"command": command or "experiments.reproduce.run", "mode": rc.mode,
           "device": f"{dev.platform} {getattr(dev, 'device_kind', '')}"
                     + (f" x{jax.device_count()} (evaluation split over them)"
                        if jax.device_count() > 1 else "")
                     + f" ({os.cpu_count()} CPU cores visible); jax {jax.__version__}, python "
                     f"{platform.python_version()}",
           "date": f"{datetime.datetime.now():%Y-%m-%d %H:%M}",
           "config": dataclasses.asdict(rc), "setup_text": setup,
           "door_types": door_names, "episodes_per_type": rc.episodes_per_type,
           "eval_steps": n_steps, "claims": CLAIMS,
           "figures": figures, "missing_figures": missing, "wall_s": wall,
           "eval_calls": eval_wall, "diagnostics": diags,
           "analysis": {"pca": pca_info, "attractor": attractor,
                        "lyapunov": {m: {k: v for k, v in lyap[m].items() if k != "curves"}
                                     for m in rc.models}},
           "train_final": {m: {k: v for k, v in histories[m][-1].items()}
                           for m in rc.models if histories[m]},
           "rows": rows}
    res = finalize(R._jsonable(res))
    R.write_csv(os.path.join(out, "results.csv"), rows)
    wall["write"] = time.perf_counter() - t0
    wall["total"] = time.perf_counter() - t_total
    res["wall_s"] = dict(wall)
    write_outputs(out, res)
    bar.update()
    bar.close()
    _log(f"finished in {wall['total']:.0f} s", log_path)
    return res


# ----------------------------------------------------------------------------- verdicts

def finalize(res: dict) -> dict:
    """Tables and verdicts of a results dict (as stored in results.json), recomputed from its
    rows and analysis numbers by the rules in fsrnn_jax.results."""
    rows, models = res["rows"], list(res["config"]["models"])
    doors = list(res["door_types"])
    final_epoch = {m: max(R.epochs_of(rows, m)) for m in models}
    early = {m: R.early_epoch(R.epochs_of(rows, m), res["config"]["epochs"]) for m in models}
    t_final = R.success_table(rows, models, doors, final_epoch)
    t_early = R.success_table(rows, models, doors, early)
    fin = lambda m: t_final[m]["all"]["mean"] if m in t_final else None  # noqa: E731
    att = res["analysis"]["attractor"].get("fsrnn", {})
    ly = res["analysis"]["lyapunov"]
    res["tables"] = {"final": t_final, "early": t_early, "final_epoch": final_epoch,
                     "early_epoch": early}
    res["verdicts"] = R._jsonable({
        "claim1": R.verdict_claim1(t_early.get("fsrnn", {}).get("all", {}).get("mean"),
                                   fin("rnn"), fin("noise_rnn"), early.get("fsrnn")),
        "claim2": R.verdict_claim2({m: {d: t_final[m][d]["mean"] for d in doors}
                                    for m in t_final}),
        "claim3": R.verdict_claim3(att.get("multi"), att.get("correct"), att.get("episodes", 0),
                                   att.get("successes", 0),
                                   {m: v.get("multi") for m, v in
                                    res["analysis"]["attractor"].items() if m != "fsrnn"}),
        "claim4": R.verdict_claim4({m: ly[m]["curve_peak"] for m in ly},
                                   {m: ly[m]["classes"] for m in ly}),
        "ablation": R.verdict_ablation(
            R.per_seed(rows, "fsrnn", final_epoch["fsrnn"], "all") if "fsrnn" in models else {},
            R.per_seed(rows, "srnn", final_epoch["srnn"], "all") if "srnn" in models else {}),
    })
    return res


def write_outputs(out: str, res: dict):
    R.write_json(os.path.join(out, "results.json"), res)
    R.write_results_md(os.path.join(out, "RESULTS.md"), res)


def success_figures(rows: list[dict], models, seeds, out: str) -> dict[str, str]:
    """Success vs epoch and final success per door type, drawn from the result rows alone
    (so `rewrite` can redraw them); {title: path relative to ``out``}."""
    figdir = os.path.join(out, "figures")
    os.makedirs(figdir, exist_ok=True)
    common_epochs = sorted(set.intersection(*[set(R.epochs_of(rows, m)) for m in models]))
    curves = {m: np.array([[R.per_seed(rows, m, e, "all")[s] for e in common_epochs]
                           for s in seeds]) for m in models}
    f1 = plots.plot_success_vs_epoch(common_epochs, curves,
                                     os.path.join(figdir, "success_vs_epoch.png"),
                                     title="success (all door types), mean over seeds, 95% CI")
    bars = {m: {d: np.array(list(R.per_seed(rows, m, max(R.epochs_of(rows, m)), d).values()))
                for d in list(DOOR_TYPES) + ["all"]} for m in models}
    f2 = plots.plot_success_bars(bars, os.path.join(figdir, "success_bars.png"),
                                 title="final epoch success per door type (95% CI over seeds)")
    return {"Success vs epoch": os.path.relpath(f1, out),
            "Final success per door type": os.path.relpath(f2, out)}


def rewrite(out: str) -> dict:
    """Recompute tables/verdicts from ``out``/results.json and regenerate RESULTS.md and the
    success figures. Figures the run made from its models (PCA, Lyapunov, GIFs) cannot be
    redrawn from results.json: those whose files are gone (e.g. not copied back from the
    machine that ran it) move to the 'Not produced' line instead of leaving broken links."""
    with open(os.path.join(out, "results.json")) as f:
        res = finalize(json.load(f))
    cfg = res["config"]
    res["figures"].update(success_figures(res["rows"], cfg["models"], cfg["seeds"], out))
    for title, rel in list(res["figures"].items()):
        if not os.path.exists(os.path.join(out, rel)):
            del res["figures"][title]
            res.setdefault("missing_figures", []).append(
                f"{title} ({rel}: file absent when RESULTS.md was rewritten)")
    write_outputs(out, res)
    return res


# ----------------------------------------------------------------------------- diagnostics

def diagnostics(rc, env, demos, x, cfgs, ckpts, final_epoch, events, final_out, types_np,
                sweep_out, histories, lyap, cae_hist, attractor,
                train_sweep_out=None) -> list[dict]:
    """Measurements explaining the outcome; each {'name', 'text', 'data'}."""
    out = []
    J = env.num_joints
    g = demos["grasped"].argmax(1)
    o = (demos["opening"] > ONSET).argmax(1)
    jn = np.asarray(x)[..., :J]
    means = np.stack([jn[demos["door_type"] == d].mean(0) for d in range(len(DOOR_TYPES))])
    pair = np.max([np.linalg.norm(means[a] - means[b], axis=-1)
                   for a in range(3) for b in range(a + 1, 3)], axis=0)  # [T]
    branch = first_true(pair > 0.05)
    pre = int(g.min())
    pre_diff = float(np.abs(jn[demos["door_type"] == 0][:, :pre]
                            - jn[demos["door_type"] == 1][:, :pre]).max()) if pre > 0 else 0.0
    out.append({"name": "demo branch point", "data": {
        "grasp_steps": [int(g.min()), int(g.max())], "onset_steps": [int(o.min()), int(o.max())],
        "joint_branch_step": branch, "max_joint_diff_before_grasp": pre_diff,
        "final_opening": [float(v) for v in demos["opening"][:, -1]]},
        "text": f"grasp at steps {g.min()}-{g.max()}, door moves at {o.min()}-{o.max()}; the "
                f"per-type mean joint trajectories first differ by > 0.05 (normalised units) at "
                f"step {branch}; before the earliest grasp the types' joints differ by at most "
                f"{pre_diff:.2g} (same keys across types: identical approach). So the demos "
                f"contain the branch point and three different motions after it."})
    steps = final_out[rc.models[0]]["opening"].shape[-1]
    sg = (demos["opening"] >= env.config.success_opening).argmax(1)
    out.append({"name": "time to retry", "data": {"eval_steps": steps,
                                                  "demo_steps": int(demos['joints'].shape[1])},
                "text": f"evaluation episodes are {steps} steps vs {demos['joints'].shape[1]}-step "
                        f"demos; a demo reaches the success opening {env.config.success_opening} "
                        f"{int(np.min(sg - g))}-{int(np.max(sg - g))} steps after its grasp "
                        f"(at step {int(sg.min())}-{int(sg.max())}), so after a first attempt "
                        f"of that length from the demos' latest grasp {steps - int(g.max()) - int(np.max(sg - g))} "
                        f"steps remain for further attempts."})
    # closed-loop behaviour per model at the final checkpoint
    txt, data = [], {}
    for m in rc.models:
        evs = [e for s in events[m] for e in s]
        succ = np.asarray(final_out[m]["final_success"]).reshape(-1) > 0.5
        grasped = np.array([e["grasp"] is not None for e in evs])
        moved = np.array([e["onset"] is not None for e in evs])
        rec = np.array([e["recovery"] for e in evs])
        d = {"success": float(succ.mean()), "grasped": float(grasped.mean()),
             "door_moved": float(moved.mean()),
             "failures_never_grasped": float((~grasped & ~succ).sum() / max((~succ).sum(), 1)),
             "failures_grasped_not_opened": float((grasped & ~succ).sum() / max((~succ).sum(), 1)),
             "recoveries": int(rec.sum()),
             "median_grasp_step": float(np.median([e["grasp"] for e in evs if e["grasp"]
                                                   is not None])) if grasped.any() else None}
        per_type = {DOOR_TYPES[t]: float(succ.reshape(len(rc.seeds), -1)[:, types_np == t].mean())
                    for t in range(3)}
        d["success_per_type"] = per_type
        data[m] = d
        txt.append(f"{m}: grasped {d['grasped']:.0%}, door moved {d['door_moved']:.0%}, "
                   f"success {d['success']:.0%} ({', '.join(f'{k} {v:.0%}' for k, v in per_type.items())}); "
                   f"of the failures {d['failures_never_grasped']:.0%} never grasped; "
                   f"{d['recoveries']} recoveries")
    out.append({"name": "closed-loop behaviour (final epoch, all seeds)", "data": data,
                "text": "; ".join(txt) + "."})
    # training fit
    tf = {m: {k: float(np.mean(v)) for k, v in histories[m][-1].items()
              if isinstance(v, list)} for m in rc.models}
    out.append({"name": "training fit (last epoch, mean over seeds)", "data": tf,
                "text": "; ".join(f"{m}: joint MSE {v.get('mse_joints', float('nan')):.2g}, "
                                  f"feature MSE {v.get('mse_features', float('nan')):.2g}"
                                  + (f", NLL {v['nll']:.3g}" if 'nll' in v else "")
                                  for m, v in tf.items())
                        + f"; CAE reconstruction MSE {cae_hist[-1]['recon_mse']:.3g}."})
    # predicted variance at the branch (srnn, fsrnn; seed 0, open loop on the demos)
    vtxt, vdata = [], {}
    for m in [m for m in ("srnn", "fsrnn") if m in rc.models]:
        p = MS.unstack(ckpts[m][final_epoch[m]], 0)
        _, var, _ = T.predict(p, cfgs[m], x, "open")
        vj = np.asarray(var)[..., :J].mean(-1)  # [N, T]
        ap, br, af = [], [], []
        for n in range(vj.shape[0]):
            ap.append(vj[n, :max(g[n] - 3, 1)].mean())
            br.append(vj[n, max(g[n] - 2, 0):o[n] + 4].mean())
            af.append(vj[n, o[n] + 5:].mean() if o[n] + 5 < vj.shape[1] else np.nan)
        vd = {"approach": float(np.mean(ap)), "branch": float(np.mean(br)),
              "after_onset": float(np.nanmean(af)),
              "peak_step_mean": float(np.mean(vj.argmax(1))),
              "grasp_mean": float(g.mean())}
        vdata[m] = vd
        vtxt.append(f"{m}: mean joint variance {vd['approach']:.2g} during the approach, "
                    f"{vd['branch']:.2g} around the branch (grasp-2 .. onset+3), "
                    f"{vd['after_onset']:.2g} after; variance peaks at step "
                    f"{vd['peak_step_mean']:.1f} on average (grasp at {vd['grasp_mean']:.1f})")
    if vdata:
        out.append({"name": "predicted variance at the branch (open loop on demos, seed 0)",
                    "data": vdata, "text": "; ".join(vtxt) + "."})
    # foresight candidate spread (fsrnn, open loop on demos)
    if "fsrnn" in rc.models:
        cfg = cfgs["fsrnn"]
        p = MS.unstack(ckpts["fsrnn"][final_epoch["fsrnn"]], 0)
        unroll = jax.jit(lambda p, xx, k: T.unroll(p, cfg, xx, k)[3])
        aux = unroll(p, x, jax.random.PRNGKey(7))
        cv = np.asarray(aux["cand_var"])  # [N, T, n]
        rel = (cv.max(-1) - cv.min(-1)) / cv.min(-1)
        brm = np.zeros_like(rel, bool)
        for n in range(rel.shape[0]):
            brm[n, max(g[n] - 2, 0):o[n] + 4] = True
        ns = np.asarray(aux["noise_std"])
        cd = {"rel_spread_median": float(np.median(rel)),
              "rel_spread_branch_median": float(np.median(rel[brm])),
              "rel_spread_other_median": float(np.median(rel[~brm])),
              "noise_std_mean": float(ns.mean()), "noise_std_branch": float(ns[brm].mean()),
              "noise_std_range": [float(ns.min()), float(ns.max())]}
        out.append({"name": "foresight candidates (fsrnn, open loop on demos, seed 0)",
                    "data": cd,
                    "text": f"relative spread (max-min)/min of the {cfg.foresight.n} candidates' "
                            f"final predicted variance: median {cd['rel_spread_median']:.1%} "
                            f"overall, {cd['rel_spread_branch_median']:.1%} at the branch, "
                            f"{cd['rel_spread_other_median']:.1%} elsewhere; noise std "
                            f"f(var) mean {cd['noise_std_mean']:.3f} (at the branch "
                            f"{cd['noise_std_branch']:.3f}, range {cd['noise_std_range'][0]:.3f}"
                            f"-{cd['noise_std_range'][1]:.3f} of [{cfg.foresight.noise_min}, "
                            f"{cfg.foresight.noise_max}])."})
        # eval-time sweep of the foresight on fsrnn's final params (no retraining)
        if sweep_out:
            base = np.asarray(final_out["fsrnn"]["final_success"]).reshape(len(rc.seeds), -1)
            sw = variant_table({f"default (n={cfg.foresight.n}, T={cfg.foresight.horizon})":
                                base > 0.5, **sweep_out}, types_np)
            out.append({"name": "eval-time foresight sweep (fsrnn final params, all seeds, "
                                "same episodes)", "data": sw,
                        "text": "; ".join(f"{k}: {_success_text(v)}" for k, v in sw.items())
                                + ". n=1 keeps the noise but removes the selection."})
        if train_sweep_out:
            out.append(train_sweep_diagnostic(rc, final_out, types_np, train_sweep_out))
    out.append({"name": "attractor visits (claim 3 inputs)", "data": attractor,
                "text": "; ".join(
                    f"{m}: {v['multi'] if v['multi'] is not None else float('nan'):.0%} of "
                    f"{v['episodes']} episodes visit >= 2 door-type attractors after the grasp "
                    f"({v['multi_among_grasped'] if v['multi_among_grasped'] is not None else float('nan'):.0%}"
                    f" of the {v['grasped_episodes']} that grasped); last label = true type in "
                    f"{v['correct'] if v['correct'] is not None else float('nan'):.0%} of "
                    f"{v['successes']} successes" for m, v in attractor.items()) + "."})
    # Lyapunov reconstruction check
    out.append({"name": "Lyapunov input states", "data": {
        m: lyap[m]["consistency_max_abs_err"] for m in rc.models},
        "text": "states fed to the cell were reconstructed (noise / foresight re-applied with "
                "each step's key); max |cell(H~_t, x_t) - recorded H_{t+1}| = "
                + ", ".join(f"{m} {lyap[m]['consistency_max_abs_err']:.1e}" for m in rc.models)
                + "; peak classes " + "; ".join(
                    f"{m} " + ", ".join(f"{k} {v:.0%}" for k, v in lyap[m]["classes"].items())
                    for m in rc.models) + "."})
    return out


def variant_table(success: dict, types_np) -> dict:
    """{label: bool [S, B] successes} -> {label: {success, per_seed, per_type}}."""
    return {k: {"success": float(v.mean()), "per_seed": v.mean(1).tolist(),
                "per_type": {name: float(v[:, types_np == t].mean())
                             for t, name in enumerate(DOOR_TYPES)}} for k, v in success.items()}


def _success_text(v: dict) -> str:
    return f"{v['success']:.0%} (" + ", ".join(
        f"{t} {x:.0%}" for t, x in v["per_type"].items()) + ")"


def train_sweep_diagnostic(rc, final_out, types_np, train_sweep_out) -> dict:
    """Retrained fsrnn variants vs the default fsrnn and srnn: success, and the per-seed
    paired difference to the default with its 95% t-interval (same seeds, same episodes)."""
    S = len(rc.seeds)
    f = rc.foresight
    base = np.asarray(final_out["fsrnn"]["final_success"]).reshape(S, -1) > 0.5
    table = {f"default (n={f.n}, T={f.horizon}, noise [{f.noise_min}, {f.noise_max}])": base}
    if "srnn" in final_out:
        table["srnn (no foresight)"] = np.asarray(
            final_out["srnn"]["final_success"]).reshape(S, -1) > 0.5
    table.update(train_sweep_out)
    data = variant_table(table, types_np)
    for k, v in table.items():
        data[k]["diff_vs_default"] = None if v is base else R.ci(
            (v.mean(1) - base.mean(1)).tolist())
    text = "; ".join(
        f"{k}: {_success_text(v)}" + ("" if v["diff_vs_default"] is None else
                 f", minus default {v['diff_vs_default']['mean']:+.2f} "
                 f"[{v['diff_vs_default']['lo']:+.2f}, {v['diff_vs_default']['hi']:+.2f}]")
        for k, v in data.items())
    return {"name": f"training-time foresight sweep (fsrnn retrained per variant, {rc.epochs} "
                    f"epochs, final epoch, {S} seeds, same episodes)", "data": data,
            "text": text + ". Differences are per-seed paired, 95% t-intervals over seeds; "
                           "n=1 trains with the variance-scaled noise but no selection."}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--quick", action="store_true", help="reduced CPU-scale config (< 20 min)")
    p.add_argument("--out", default="results")
    p.add_argument("--work", default=None, help="checkpoints (default runs/reproduce[_quick])")
    p.add_argument("--epochs", type=int, default=None, help="override the mode's epochs")
    p.add_argument("--episodes-per-type", type=int, default=None)
    p.add_argument("--seeds", default=None, help="comma-separated training seeds (default 0,1,2)")
    p.add_argument("--substeps", type=int, default=None, help="physics steps per control step "
                   "(default DoorConfig's 10); new demos and training follow the changed dynamics")
    p.add_argument("--cache", default=".jax_cache", help="persistent compilation cache dir "
                   "('' disables)")
    p.add_argument("--log", default=None, help="append phase timings to this file")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--rewrite", action="store_true", help="only regenerate OUT/RESULTS.md (and "
                   "the verdicts) from OUT/results.json")
    a = p.parse_args(argv)
    if a.rewrite:
        res = rewrite(a.out)
        for k, v in res["verdicts"].items():
            print(f"{CLAIMS[k]}: {v['verdict']}")
        return 0
    rc = QUICK if a.quick else FULL
    if a.epochs is not None:
        rc = dataclasses.replace(rc, epochs=a.epochs)
    if a.episodes_per_type is not None:
        rc = dataclasses.replace(rc, episodes_per_type=a.episodes_per_type)
    if a.seeds is not None:
        try:
            seeds = tuple(int(x) for x in a.seeds.split(","))
        except ValueError:
            p.error(f"--seeds must be comma-separated integers, got {a.seeds!r}")
        if len(set(seeds)) != len(seeds) or len(seeds) < 2:
            p.error(f"--seeds needs at least 2 distinct seeds (confidence intervals), "
                    f"got {a.seeds!r}")
        rc = dataclasses.replace(rc, seeds=seeds)
    if a.substeps is not None:
        if a.substeps < 1:
            p.error(f"--substeps must be >= 1, got {a.substeps}")
        rc = dataclasses.replace(rc, substeps=a.substeps)
    if rc.epochs < 1 or rc.episodes_per_type < 1:
        p.error(f"--epochs and --episodes-per-type must be >= 1, got {rc.epochs}, "
                f"{rc.episodes_per_type}")
    if a.cache:
        jax.config.update("jax_compilation_cache_dir", a.cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    work = a.work or os.path.join("runs", "reproduce" + ("_quick" if a.quick else ""))
    cmd = "python -m experiments.reproduce " + " ".join(argv if argv is not None else sys.argv[1:])
    res = run(rc, a.out, work, command=cmd.strip(), progress=not a.no_progress, log_path=a.log)
    for k, v in res["verdicts"].items():
        print(f"{CLAIMS[k]}: {v['verdict']}")
    print(f"total {res['wall_s']['total']:.0f} s; wrote {a.out}/RESULTS.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
