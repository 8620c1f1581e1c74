"""Does DefConNet generalise better from more episodes for the same number of training steps?

Not a speed benchmark. The validation episodes are fixed: the split `decafsim train` draws from the dataset's first
``--base`` episodes (``--val-fraction``, seed 0). DefConNet trains on ``--train-episodes`` M episodes: that split's
training episodes first, then the dataset's episodes from ``--base`` on, in id order; for ``--epochs``. So a run on
the base split's own training episodes for E epochs and a run on M x more episodes for E / M epochs take the same
steps, and both are scored on the same validation frames (contact F1 at 0.5, DefE; ``train``'s metrics).

    decafsim generate --out DIR --episodes 1800 --seed 2002 --resolution 128 --crop-size 64 --substeps 4 --iterations 4
    python benchmarks/probe_defconnet_data.py --data DIR --train-episodes 1435 --epochs 1 --json OUT.json

(the first 256 episodes of that run are ``--episodes 256``'s: episode i is seeded by (seed, i) alone).
"""

import argparse
import json
import os
import platform
import subprocess
import sys
import time

import numpy as np


def episode_pool(base: int, val_fraction: float, total: int, train_count: int):
    """(pool, validation episodes, training episodes): ``pool`` orders the chosen episodes so that ``train()``'s own
    split of it (``split_episodes(len(pool), val_fraction=k / len(pool), seed=0)``) gives exactly these validation
    episodes (the base split's) and training episodes (the base split's training episodes, then ``base`` on)."""
    from decafsim.learning.data import split_episodes

    base_train, val = split_episodes(base, val_fraction=val_fraction, seed=0)
    extra = list(range(base, total))
    if train_count > len(base_train) + len(extra):
        raise SystemExit(f"--train-episodes {train_count}: the dataset has {len(base_train) + len(extra)} outside the "
                         "validation split")
    chosen = (base_train + extra)[:train_count]
    n, k = len(chosen) + len(val), len(val)
    fraction = k / n
    tr, va = split_episodes(n, val_fraction=fraction, seed=0)
    if len(va) != k:
        raise SystemExit(f"cannot place {k} validation episodes among {n}")
    pool = np.empty(n, np.int64)
    pool[va], pool[tr] = val, chosen
    return pool.tolist(), fraction, sorted(val), sorted(chosen)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--base", type=int, default=256, help="episodes whose split gives the validation set (256)")
    ap.add_argument("--val-fraction", type=float, default=0.2)
    ap.add_argument("--train-episodes", type=int, required=True)
    ap.add_argument("--epochs", type=int, default=1)
    ap.add_argument("--image-size", type=int, default=32)
    ap.add_argument("--hidden", type=int, default=256)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--out", default=None, help="checkpoint folder (none: not written)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    import torch

    import decafsim.data.dataset
    from decafsim.learning.train import TrainConfig, train

    torch.set_num_threads(1)
    ds = decafsim.data.dataset.open(args.data)
    pool, fraction, val, chosen = episode_pool(args.base, args.val_fraction, len(ds), args.train_episodes)
    cfg = TrainConfig(network="defconnet", epochs=args.epochs, batch_size=args.batch, image_size=args.image_size,
                      decoder_hidden=args.hidden, sequence_length=1, val_fraction=fraction)
    t0 = time.perf_counter()
    r = train(args.data, args.out, cfg, episodes=pool, progress=True, plot=args.out is not None)
    seconds = time.perf_counter() - t0
    frames = sum(ds.episode(i).frames for i in chosen)
    steps = args.epochs * -(-frames // args.batch)
    keys = ("epoch", "train_loss", "val_loss", "face_f1", "hand_f1", "defe_mm", "defe_moved_mm")
    history = [{k: h.get(k) for k in keys} for h in r.history]
    for h in history:
        print("epoch {epoch}: validation face F1 {face_f1:.3f}, hand F1 {hand_f1:.3f}, loss {val_loss:.3f}".format(**h))
    if args.json:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=os.path.dirname(os.path.abspath(__file__))).stdout.strip()
        doc = {"benchmark": "probe_defconnet_data", "command": " ".join([os.path.basename(sys.executable)] + sys.argv),
               "commit": commit, "machine": platform.machine(), "data": os.path.abspath(args.data),
               "validation_episodes": val, "train_episodes": len(chosen), "epochs": args.epochs, "steps": steps,
               "image_size": args.image_size, "decoder_hidden": args.hidden, "batch": args.batch,
               "seconds": seconds, "history": history}
        with open(args.json, "w") as f:
            json.dump(doc, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
