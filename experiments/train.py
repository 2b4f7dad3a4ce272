"""Train one model on a demonstration dataset, everything in one run directory.

    python -m experiments.train --data DIR --model fsrnn --epochs 1000 --out runs/fsrnn_s0 \
        [--seed 0] [--ckpt-every 50] [--cell lstm] [--cae-epochs 100]

Re-running the same command on an existing --out resumes from its latest checkpoint (and can
extend --epochs). See fsrnn_jax/api.py for how to restore a run.
"""
from __future__ import annotations

import argparse
import sys

from fsrnn_jax import api
from fsrnn_jax import cae as C
from fsrnn_jax import models as M
from fsrnn_jax import train as T


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--data", required=True)
    p.add_argument("--model", required=True, choices=M.MODELS)
    p.add_argument("--epochs", type=int, default=T.TrainConfig.epochs)
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ckpt-every", type=int, default=50)
    p.add_argument("--cell", choices=M.CELLS, default="lstm")
    p.add_argument("--hidden", type=int, default=M.ModelConfig.hidden)
    p.add_argument("--lr", type=float, default=T.TrainConfig.lr)
    p.add_argument("--batch-size", type=int, default=0)
    p.add_argument("--feature-dim", type=int, default=C.CAEConfig.feature_dim)
    p.add_argument("--cae-epochs", type=int, default=C.CAETrainConfig.epochs)
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)

    from fsrnn_jax.dataset import load_dataset  # written alongside; imported late on purpose
    ds = load_dataset(a.data)
    try:
        api.train_run(
            a.out, ds.images, ds.joints, ds.meta,
            M.ModelConfig(model=a.model, cell=a.cell, hidden=a.hidden),
            T.TrainConfig(epochs=a.epochs, lr=a.lr, batch_size=a.batch_size, seed=a.seed),
            C.CAEConfig(feature_dim=a.feature_dim),
            C.CAETrainConfig(epochs=a.cae_epochs, seed=a.seed),
            ckpt_every=a.ckpt_every, progress=not a.no_progress,
            data_info={"path": str(a.data)})
    except (ValueError, FloatingPointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
