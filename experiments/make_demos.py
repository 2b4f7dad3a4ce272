"""Scripted demonstrations of a world -> DIR/demos.npz, a GIF and a contact sheet.

examples:
    python -m experiments.make_demos --out data/demos
    python -m experiments.make_demos --out data/demos16 --per-type 2 --image-size 16 --force
    python -m experiments.make_demos --world junction --out data/junction

Writes DIR/demos.npz + DIR/meta.json (fsrnn_jax.dataset format), DIR/demos.gif (demo 0 of
each door type side by side) and DIR/contact_sheet.png (rows = door types, columns = time).
The junction world (--world junction) has no camera: its dataset holds no images (--image-size
does not apply) and the GIF and contact sheet draw the body from its recorded positions.
Everything is written to a temporary directory beside DIR first: a new DIR is that directory
renamed into place, so it is never half written. An existing dataset in DIR is kept unless
--force replaces it, and then only those four files are replaced, each by one rename (the
dataset, demos.npz, last); any other file in DIR is kept.

Exit status: 0 done, 2 bad arguments (DIR holds a dataset and no --force, or is a non-empty
directory without one), 1 the expert failed on a demonstration (nothing written).
"""
from __future__ import annotations

import os
import shutil
import sys
import tempfile
import time

import jax
import numpy as np
from tqdm import tqdm

from envs import expert as expert_lib
from envs import worlds
from envs.door import DoorConfig
from fsrnn_jax import cli, video
from fsrnn_jax import dataset as dataset_lib

MIN_IMAGE_SIZE = 8
DOOR = worlds.WORLDS["door"]


def write_gif(path: str, demos: dict[str, np.ndarray], control_dt: float,
              frames: np.ndarray | None = None, types: tuple[str, ...] = DOOR.types) -> None:
    """Demo 0 of each type, side by side, one frame per control step, with the opening bar
    under each. ``frames`` uint8 ``[N, T, S, S, 3]``: the pictures (default: the images)."""
    frames = demos["images"] if frames is None else frames
    first = [int(np.nonzero(demos["door_type"] == i)[0][0]) for i in range(len(types))]
    clips = [(f"{types[i]} demo", frames[n], demos["opening"][n]) for i, n in enumerate(first)]
    video.write_side_by_side_gif(path, clips, fps=round(1 / control_dt),
                                 scale=max(1, 192 // frames.shape[3]))


def write_contact_sheet(path: str, demos: dict[str, np.ndarray], columns: int = 8,
                        frames: np.ndarray | None = None,
                        types: tuple[str, ...] = DOOR.types) -> None:
    """Rows = types (demo 0 of each), columns = evenly spaced time steps; ``frames`` as for
    ``write_gif``."""
    frames = demos["images"] if frames is None else frames
    rows = [(name, frames[int(np.nonzero(demos["door_type"] == i)[0][0])])
            for i, name in enumerate(types)]
    video.contact_sheet(path, rows, columns, scale=max(1, 96 // frames.shape[3]))


def check_out(out: str, force: bool) -> None:
    """Refuse (cli.UsageError) an --out that would lose data: a dataset without ``force``,
    or a non-empty directory that holds no dataset, or a file."""
    if not os.path.exists(out):
        return
    cli.check(os.path.isdir(out), f"--out {out} is a file, not a directory")
    if os.path.exists(os.path.join(out, dataset_lib.FILENAME)):
        cli.check(force, f"--out {out} already holds a dataset "
                  f"({os.path.join(out, dataset_lib.FILENAME)}); pass --force to replace it")
    else:
        cli.check(not os.listdir(out), f"--out {out} is a non-empty directory without a "
                  f"dataset; choose another")


DATASET_FILES = (dataset_lib.FILENAME, dataset_lib.META_FILENAME, "demos.gif",
                 "contact_sheet.png")


def write_dataset(out: str, demos: dict[str, np.ndarray], env,
                  world: worlds.World = DOOR) -> str:
    """Dataset and media of ``demos`` (``DATASET_FILES``) of ``env`` in ``world`` written to a
    temporary sibling of ``out``, then moved into place: a new ``out`` is the temporary
    directory renamed; in an existing one each of the four files is replaced by a rename,
    demos.npz last, and nothing else there is touched. Returns the npz path."""
    parent = os.path.dirname(os.path.abspath(out))
    os.makedirs(parent, exist_ok=True)
    name = os.path.basename(os.path.abspath(out))
    tmp = tempfile.mkdtemp(dir=parent, prefix=f".{name}.tmp-")
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes 0700 directories
        config = env.config
        dataset_lib.save_dataset(
            tmp, images=demos["images"] if world.camera else None, joints=demos["joints"],
            actions=demos["actions"], door_type=demos["door_type"],
            reset_keys=demos["reset_keys"], opening=demos["opening"], door_types=world.types,
            joint_names=env.joint_names, joint_low=env.joint_low, joint_high=env.joint_high,
            control_dt=config.control_dt, env_config=config.to_dict())
        frames = world.pictures(env, demos)
        write_gif(os.path.join(tmp, "demos.gif"), demos, config.control_dt, frames,
                  world.types)
        write_contact_sheet(os.path.join(tmp, "contact_sheet.png"), demos, frames=frames,
                            types=world.types)
        if os.path.isdir(out):
            # the previews and the human-readable metadata first: until the last rename the
            # dataset itself is the old one, complete
            for f in DATASET_FILES[1:] + DATASET_FILES[:1]:
                os.replace(os.path.join(tmp, f), os.path.join(out, f))
        else:
            os.rename(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return os.path.join(out, dataset_lib.FILENAME)


def build_parser():
    p = cli.parser(__doc__, prog="python -m experiments.make_demos")
    p.add_argument("--out", required=True, metavar="DIR", help="output dataset directory")
    p.add_argument("--world", default="door", choices=sorted(worlds.WORLDS),
                   help="the world whose expert makes the demonstrations")
    p.add_argument("--per-type", type=int, default=5, help="demonstrations per door type")
    p.add_argument("--seed", type=int, default=0,
                   help="expert seed (door placements, start poses, timing)")
    p.add_argument("--image-size", type=int, default=None,
                   help=f"camera image side in pixels (the door world's; default "
                        f"{DoorConfig.image_size})")
    p.add_argument("--force", action="store_true",
                   help="replace a dataset already in --out (its four files; other files in "
                        "--out are kept)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return cli.run(lambda: _run(args))


def _run(args) -> int:
    cli.check(args.per_type >= 1, f"--per-type must be >= 1, got {args.per_type}")
    world = worlds.world(args.world)
    cli.check(world.camera or args.image_size is None,
              f"--image-size: the {world.name} world has no camera")
    if world.name != "door":
        return _run_world(args, world)
    args.image_size = DoorConfig.image_size if args.image_size is None else args.image_size
    cli.check(args.image_size >= MIN_IMAGE_SIZE,
              f"--image-size must be >= {MIN_IMAGE_SIZE}, got {args.image_size}")
    check_out(args.out, args.force)

    t_start = time.time()
    config = DoorConfig(image_size=args.image_size)
    # a context manager: an error closes the bar first, so its line ends before the error's
    with tqdm(total=4, desc="make_demos", unit="phase") as bar:
        env = DOOR.env(config)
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
            failed = np.nonzero(demos["success"] < 1)[0].tolist()
            raise ValueError(f"expert failed on demos {failed} ({stats}); nothing written")

        bar.set_postfix_str("write")
        path = write_dataset(args.out, demos, env)
        bar.update(2)
    gif = os.path.join(args.out, "demos.gif")
    sheet = os.path.join(args.out, "contact_sheet.png")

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


def _run_world(args, world: worlds.World) -> int:
    """make_demos for a world other than the door: its expert's ``make_demos`` (one jit,
    compile included in its time), the same checks and files."""
    check_out(args.out, args.force)
    t_start = time.time()
    env = world.env()
    demos = world.make_demos(env, jax.random.PRNGKey(args.seed), args.per_type,
                             world.expert_config_class())
    t_demos = time.time() - t_start
    if not demos["success"].all():
        failed = np.nonzero(demos["success"] < 1)[0].tolist()
        raise ValueError(f"expert failed on demos {failed}; nothing written")
    path = write_dataset(args.out, demos, env, world)
    n, steps = demos["joints"].shape[:2]
    print(f"Wrote {n} demonstrations of the {world.name} world ({args.per_type} per type, "
          f"{steps} steps at {1 / env.config.control_dt:.0f} Hz, no camera, seed {args.seed}) "
          f"to {path}; all succeeded. Demos {t_demos:.1f} s (compile included), total "
          f"{time.time() - t_start:.1f} s. Preview: {os.path.join(args.out, 'demos.gif')}, "
          f"{os.path.join(args.out, 'contact_sheet.png')}.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
