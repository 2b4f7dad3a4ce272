"""Evaluate a training run's checkpoints in closed loop on all three door types.

    python -m experiments.evaluate --run RUN [--step S | --all-steps] --episodes-per-type K \
        [--seed 0] [--steps N] --out FILE.json [--video DIR] [--videos-per-type 2]

One compiled program (vmapped episodes, scanned control steps, camera and physics inside)
evaluates every requested checkpoint: parameters are arguments, not constants. Every checkpoint
meets the same episodes (door placements, start poses, model noise keys) for a given seed.
Prints a table of success per door type with 95% Wilson intervals and writes JSON records
``{model, step, seed, episodes, success: {push, pull, slide, all}, ci95, final_opening, ...}``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import numpy as np
from tqdm.auto import tqdm

from envs.door import DOOR_TYPES, DoorConfig, DoorEnv
from fsrnn_jax import api, closed_loop


def env_for_run(run: api.Run) -> DoorEnv:
    """The door world the run's demonstrations came from (same config, hence same camera)."""
    env_cfg = run.config.data.get("env_config")
    cfg = DoorConfig.from_dict(env_cfg) if env_cfg else DoorConfig(
        image_size=run.cae_cfg.image_size)
    if cfg.image_size != run.cae_cfg.image_size:
        raise ValueError(f"run's CAE expects {run.cae_cfg.image_size}px images, env renders "
                         f"{cfg.image_size}px")
    return DoorEnv(cfg)


def resolve_steps(run_dir: str, step: int | None, all_steps: bool) -> list[int]:
    steps = api.list_steps(run_dir)
    if not steps:
        raise ValueError(f"run {run_dir} has no checkpoints")
    if all_steps:
        return steps
    if step is None:
        return steps[-1:]
    if step not in steps:
        raise ValueError(f"run {run_dir} has no checkpoint {step}; it has {steps}")
    return [step]


def evaluate_run(run_dir: str, steps: list[int] | None = None, episodes_per_type: int = 50,
                 seed: int = 0, num_steps: int | None = None, progress: bool = True,
                 keep: tuple[str, ...] = ()):
    """Evaluate checkpoints ``steps`` (default: all) of a run.

    Returns (records, raw): one summary dict per checkpoint, and per checkpoint the evaluator
    arrays named in ``keep`` (e.g. ('hidden', 'opening')) as numpy, for analysis.
    """
    if not os.path.isdir(run_dir):
        raise ValueError(f"run directory {run_dir} does not exist")
    run = api.load_run(run_dir)
    steps = resolve_steps(run_dir, None, True) if steps is None else steps
    env = env_for_run(run)
    spec = run.policy_spec
    num_steps = num_steps or env.config.eval_steps
    keys, types = closed_loop.episode_keys(seed, episodes_per_type, len(DOOR_TYPES))
    fn = closed_loop.make_evaluator(env, spec, num_steps)
    records, raw = [], {}
    for s in tqdm(steps, desc=f"evaluate {run.model_cfg.model}", disable=not progress):
        params = {"rnn": api.restore(run_dir, s), "cae": run.cae_params}
        t0 = time.perf_counter()
        out = jax.device_get(fn(params, keys, types))
        rec = {"model": run.model_cfg.model, "run": run_dir, "step": int(s), "seed": seed,
               "episodes_per_type": episodes_per_type, "control_steps": num_steps,
               **closed_loop.summarize(out, DOOR_TYPES),
               "wall_s": time.perf_counter() - t0}
        records.append(rec)
        if keep:
            raw[int(s)] = {k: np.asarray(out[k]) for k in keep + ("door_type",)}
    return records, raw


def format_table(records) -> str:
    cols = list(DOOR_TYPES) + ["all"]
    lines = [f"{'model':<10} {'step':>6} " + " ".join(f"{c:>19}" for c in cols)]
    for r in records:
        cells = []
        for c in cols:
            lo, hi = r["ci95"][c]
            cells.append(f"{r['success'][c]:>5.2f} [{lo:.2f},{hi:.2f}]".rjust(19))
        lines.append(f"{r['model']:<10} {r['step']:>6} " + " ".join(cells))
    return "\n".join(lines)


def write_videos(run_dir: str, step: int, out_dir: str, per_type: int, seed: int,
                 num_steps: int | None = None) -> list[str]:
    """GIFs of the first ``per_type`` evaluation episodes of each door type (the same episodes
    the table counts), captioned with door type, step and outcome."""
    from fsrnn_jax import video

    run = api.load_run(run_dir)
    env = env_for_run(run)
    spec = run.policy_spec
    num_steps = num_steps or env.config.eval_steps
    keys, types = closed_loop.episode_keys(seed, per_type, len(DOOR_TYPES))
    fn = closed_loop.make_evaluator(env, spec, num_steps, record_frames=True)
    out = jax.device_get(fn({"rnn": api.restore(run_dir, step), "cae": run.cae_params},
                            keys, types))
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    for i in range(len(types)):
        name = DOOR_TYPES[int(types[i])]
        ok = bool(out["final_success"][i] > 0.5)
        path = os.path.join(out_dir, f"{run.model_cfg.model}_step{step}_{name}_{i % per_type}.gif")
        video.write_gif(path, out["frames"][i], out["opening"][i],
                        f"{run.model_cfg.model} | {name} door | "
                        f"{'opened' if ok else 'failed'}",
                        fps=round(1 / env.config.control_dt))
        paths.append(path)
    return paths


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--run", required=True)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--step", type=int, default=None, help="checkpoint (default: latest)")
    g.add_argument("--all-steps", action="store_true")
    p.add_argument("--episodes-per-type", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=None, help="control steps per episode "
                   "(default: the env's eval_steps)")
    p.add_argument("--out", default=None, help="JSON file for the records")
    p.add_argument("--video", default=None, help="directory for GIFs (of the last checkpoint)")
    p.add_argument("--videos-per-type", type=int, default=2)
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    try:
        if a.episodes_per_type <= 0:
            raise ValueError(f"--episodes-per-type must be positive, got {a.episodes_per_type}")
        if a.steps is not None and a.steps <= 0:
            raise ValueError(f"--steps must be positive, got {a.steps}")
        if not os.path.isdir(a.run):
            raise ValueError(f"run directory {a.run} does not exist")
        steps = resolve_steps(a.run, a.step, a.all_steps)
        t0 = time.perf_counter()
        records, _ = evaluate_run(a.run, steps, a.episodes_per_type, a.seed, a.steps,
                                  progress=not a.no_progress)
        print(format_table(records))
        print(f"{len(steps)} checkpoint(s) x {3 * a.episodes_per_type} episodes in "
              f"{time.perf_counter() - t0:.1f} s (compile included)")
        if a.out:
            os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
            with open(a.out + ".tmp", "w") as f:
                json.dump(records, f, indent=1)
            os.replace(a.out + ".tmp", a.out)
        if a.video:
            paths = write_videos(a.run, steps[-1], a.video, a.videos_per_type, a.seed, a.steps)
            print(f"wrote {len(paths)} GIFs to {a.video}")
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
