"""Scripted demonstrations of the door world -> DIR/demos.npz, a GIF and a contact sheet.

    python -m experiments.make_demos --out data/demos [--per-type 5] [--seed 0] [--image-size 64]

Writes DIR/demos.npz + DIR/meta.json (fsrnn_jax.dataset format), DIR/demos.gif (demo 0 of
each door type side by side) and DIR/contact_sheet.png (rows = door types, columns = time).
Fails (exit 1) unless every demonstration succeeds.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import numpy as np
from tqdm import tqdm

from envs.door import DOOR_TYPES, DoorConfig, DoorEnv
from envs import expert as expert_lib
from fsrnn_jax import dataset as dataset_lib
from fsrnn_jax import video


def write_gif(path: str, demos: dict[str, np.ndarray], control_dt: float) -> None:
    """Demo 0 of each door type, side by side, one frame per control step, with the opening
    bar under each."""
    first = [int(np.nonzero(demos["door_type"] == i)[0][0]) for i in range(len(DOOR_TYPES))]
    clips = [(f"{DOOR_TYPES[i]} demo", demos["images"][n], demos["opening"][n])
             for i, n in enumerate(first)]
    video.write_side_by_side_gif(path, clips, fps=round(1 / control_dt),
                                 scale=max(1, 192 // demos["images"].shape[3]))


def write_contact_sheet(path: str, demos: dict[str, np.ndarray], columns: int = 8) -> None:
    """Rows = door types (demo 0 of each), columns = evenly spaced time steps."""
    rows = [(name, demos["images"][int(np.nonzero(demos["door_type"] == i)[0][0])])
            for i, name in enumerate(DOOR_TYPES)]
    video.contact_sheet(path, rows, columns, scale=max(1, 96 // demos["images"].shape[3]))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--per-type", type=int, default=5, help="demonstrations per door type")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--image-size", type=int, default=64)
    args = p.parse_args(argv)

    t_start = time.time()
    bar = tqdm(total=4, desc="make_demos", unit="phase")
    config = DoorConfig(image_size=args.image_size)
    env = DoorEnv(config)
    keys, types = expert_lib.demo_inputs(jax.random.PRNGKey(args.seed), args.per_type)

    bar.set_postfix_str("compile")
    t0 = time.time()
    run = jax.jit(expert_lib.batched_rollout(env)).lower(keys, types).compile()
    t_compile = time.time() - t0
    bar.update()

    bar.set_postfix_str("rollout")
    t0 = time.time()
    demos = expert_lib.to_numpy(run(keys, types), types)
    t_rollout = time.time() - t0
    bar.update()

    stats = expert_lib.summarize(demos)
    if not demos["success"].all():
        bar.close()
        failed = np.nonzero(demos["success"] < 1)[0].tolist()
        print(f"error: expert failed on demos {failed} ({stats}); nothing written",
              file=sys.stderr)
        return 1

    bar.set_postfix_str("write dataset")
    path = dataset_lib.save_dataset(
        args.out, images=demos["images"], joints=demos["joints"], actions=demos["actions"],
        door_type=demos["door_type"], reset_keys=demos["reset_keys"],
        opening=demos["opening"], door_types=DOOR_TYPES, joint_names=env.joint_names,
        joint_low=env.joint_low, joint_high=env.joint_high, control_dt=config.control_dt,
        env_config=config.to_dict())
    bar.update()

    bar.set_postfix_str("write media")
    gif = os.path.join(args.out, "demos.gif")
    sheet = os.path.join(args.out, "contact_sheet.png")
    write_gif(gif, demos, config.control_dt)
    write_contact_sheet(sheet, demos)
    bar.update()
    bar.close()

    n, steps = demos["images"].shape[:2]
    grasp_t = demos["grasped"].argmax(axis=1)
    openings = ", ".join(f"{k.split('/')[0]} {v:.2f}" for k, v in stats.items()
                         if k.endswith("final_opening"))
    print(f"Wrote {n} demonstrations ({args.per_type} per door type, {steps} steps at "
          f"{1 / config.control_dt:.0f} Hz, {args.image_size}x{args.image_size} images, "
          f"seed {args.seed}) to {path}; all succeeded (final opening: {openings}; grasp at "
          f"step {grasp_t.min()}-{grasp_t.max()}). Compile {t_compile:.1f} s, rollout "
          f"{t_rollout:.1f} s, total {time.time() - t_start:.1f} s. Preview: {gif}, {sheet}.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
