"""Train one model on a demonstration dataset, everything in one run directory.

examples:
    python -m experiments.train --data data/demos --model fsrnn --out runs/fsrnn_s0
    python -m experiments.train --data data/demos --model rnn --epochs 300 --out runs/rnn_s1 \\
        --seed 1 --ckpt-every 25

The CAE is pre-trained on the dataset's frames first, then the RNN; --out receives
config.json, cae/, ckpt/<epoch>/ and metrics.jsonl (see fsrnn_jax/checkpoint.py). A dataset of
a world without a camera (make_demos --world junction) has no frames: no CAE, the model reads
the normalised joints alone (--feature-dim and --cae-epochs do not apply). Re-running
the same command on an existing --out resumes from its latest checkpoint (and can extend
--epochs); a different model config or another dataset (by content fingerprint) is refused.
Every checkpoint carries the SHA-256 of its files: a damaged one is refused, naming the last
verified checkpoint, and --resume-from STEP continues from that one instead (the later
checkpoints are moved to OUT/ckpt_set_aside/, nothing is deleted). A metrics line cut short by
a kill is dropped on resume, with a line saying so. Evaluate the result with
`python -m experiments.evaluate --run OUT`.

Exit status: 0 done, 2 bad arguments, 1 the dataset or the run cannot be used (damaged or
mismatched files) or training diverged. Nothing is written unless every argument and the
dataset are valid.
"""
from __future__ import annotations

import os
import sys

from envs import worlds
from fsrnn_jax import api, checkpoint, cli, jsonl, models
from fsrnn_jax import cae as cae_lib
from fsrnn_jax import dataset as dataset_lib
from fsrnn_jax import train as train_lib


def build_parser():
    p = cli.parser(__doc__, prog="python -m experiments.train")
    p.add_argument("--data", required=True, metavar="DIR",
                   help="dataset directory holding demos.npz (from experiments.make_demos)")
    p.add_argument("--model", required=True, choices=models.MODELS, help="which model")
    p.add_argument("--out", required=True, metavar="RUN",
                   help="run directory: created, or resumed if it holds a run")
    p.add_argument("--epochs", type=int, default=train_lib.TrainConfig.epochs,
                   help="total RNN epochs of the run")
    p.add_argument("--seed", type=int, default=0, help="training seed (RNN and CAE)")
    p.add_argument("--ckpt-every", type=int, default=50, metavar="E",
                   help="checkpoint every E epochs (epoch 0 and the last are always kept)")
    p.add_argument("--cell", choices=models.CELLS, default="lstm", help="recurrent cell")
    p.add_argument("--hidden", type=int, default=models.ModelConfig.hidden,
                   help="hidden units of the cell")
    p.add_argument("--lr", type=float, default=train_lib.TrainConfig.lr,
                   help="Adam learning rate of the RNN")
    p.add_argument("--batch-size", type=int, default=0,
                   help="sequences per RNN step; 0 = all sequences in one batch")
    p.add_argument("--feature-dim", type=int, default=cae_lib.CAEConfig.feature_dim,
                   help="image features the CAE encodes each frame to")
    p.add_argument("--cae-epochs", type=int, default=cae_lib.CAETrainConfig.epochs,
                   help="CAE pre-training epochs")
    p.add_argument("--resume-from", type=int, default=None, metavar="STEP",
                   help="resume from checkpoint STEP of --out (e.g. the last verified one "
                        "when a later one is damaged) instead of the latest; later checkpoints "
                        "are moved to OUT/ckpt_set_aside/")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def validate(a) -> None:
    """Every argument checked (cli.UsageError) before anything is read or written."""
    for name, value, low in (("--epochs", a.epochs, 1), ("--ckpt-every", a.ckpt_every, 1),
                             ("--hidden", a.hidden, 1), ("--batch-size", a.batch_size, 0),
                             ("--feature-dim", a.feature_dim, 1),
                             ("--cae-epochs", a.cae_epochs, 1)):
        cli.check(value >= low, f"{name} must be >= {low}, got {value}")
    cli.check(a.lr > 0, f"--lr must be positive, got {a.lr}")
    cli.check(os.path.exists(a.data), f"--data {a.data} does not exist")
    npz = os.path.join(a.data, dataset_lib.FILENAME) if os.path.isdir(a.data) else a.data
    cli.check(os.path.isfile(npz), f"--data {a.data} holds no {dataset_lib.FILENAME} (make "
              f"one with `python -m experiments.make_demos --out {a.data}`)")
    if os.path.exists(a.out):
        cli.check(os.path.isdir(a.out), f"--out {a.out} is a file, not a run directory")
        cli.check(checkpoint.is_run_dir(a.out) or not os.listdir(a.out),
                  f"--out {a.out} is neither a run directory nor empty; choose another")
    cli.check_outputs({"--out": checkpoint.run_files(a.out)},
                      [npz, os.path.join(os.path.dirname(npz), dataset_lib.META_FILENAME)])
    if a.resume_from is not None:
        cli.check(checkpoint.is_run_dir(a.out),
                  f"--resume-from needs a run in --out; {a.out} holds none")
        steps = checkpoint.list_steps(a.out)
        cli.check(a.resume_from in steps,
                  f"--resume-from {a.resume_from}: run {a.out} has no such checkpoint; it has "
                  f"{steps}")


def resume_offer(e: checkpoint.DamagedCheckpoint, out: str) -> str:
    """The error line of a damaged checkpoint, with how to go on from the last verified one."""
    if e.step is None or e.last_verified is None:
        return str(e)
    return (f"{e}; resume from it with --resume-from {e.last_verified} (checkpoints after it "
            f"move to {os.path.join(out, checkpoint.SET_ASIDE)})")


def train(a) -> None:
    """The training run of validated arguments ``a``, printing what it does."""
    ds = dataset_lib.load_dataset(a.data)
    world = worlds.of_types(ds.door_types)  # recorded for the evaluator; None: no world here
    seen = (f"{ds.images.shape[2]}px images" if ds.images is not None
            else "no camera, joints only")
    print(f"training {a.model} ({a.cell}, hidden {a.hidden}, seed {a.seed}) to epoch "
          f"{a.epochs} on {a.data} ({ds.num_demos} demos x {ds.num_steps} steps, {seen}) "
          f"-> {a.out}", flush=True)
    state = api.train_run(
        a.out, ds.images, ds.joints, ds.meta,
        models.ModelConfig(model=a.model, cell=a.cell, hidden=a.hidden),
        train_lib.TrainConfig(epochs=a.epochs, lr=a.lr, batch_size=a.batch_size, seed=a.seed),
        cae_lib.CAEConfig(feature_dim=a.feature_dim),
        cae_lib.CAETrainConfig(epochs=a.cae_epochs, seed=a.seed),
        ckpt_every=a.ckpt_every, progress=not a.no_progress,
        data_info={"path": str(a.data), **({"world": world.name} if world else {})},
        door_type=ds.door_type, log=lambda line: print(line, flush=True),
        resume_from=a.resume_from)
    last = (jsonl.read(os.path.join(a.out, checkpoint.METRICS)) or [{}])[-1]
    loss = f"{last['loss']:.4f}" if "loss" in last else "n/a"
    print(f"done: {a.model} trained to epoch {state.epoch}, final loss {loss}; "
          f"checkpoints {checkpoint.list_steps(a.out)} in {os.path.join(a.out, 'ckpt')}")
    print(f"evaluate it: python -m experiments.evaluate --run {a.out}")


def main(argv=None) -> int:
    a = build_parser().parse_args(argv)

    def body():
        validate(a)
        try:
            train(a)
        except checkpoint.DamagedCheckpoint as e:
            raise ValueError(resume_offer(e, a.out)) from None

    return cli.run(body)


if __name__ == "__main__":
    sys.exit(main())
