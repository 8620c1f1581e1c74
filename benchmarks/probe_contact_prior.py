"""How much of DefConNet's contact task the action alone explains: per-class mean contact maps as a predictor.

Not a speed benchmark. On a dataset's episodes (split by episode as ``decafsim train`` splits them: 10 % validation,
seed 0), the training episodes' contact labels are averaged per class (action, cheek side, hand side) over the
frames in which the hand touches; the predictor then marks the vertices whose class mean exceeds a threshold (the
best of a few on the validation episodes), in every frame (``timing unknown``) or only in the frames with
ground-truth contact (``timing known``: what a network that also saw whether the hand touches could do). Scored as
DefConNet's validation contact F1 (TP, FP and FN pooled over frames and vertices, face and hand separately), so the
numbers sit beside ``face_f1`` / ``hand_f1`` of a DefConNet trained on the same episodes.

    python benchmarks/probe_contact_prior.py --data DATASET
    python benchmarks/tables.py --record .venv/bin/python benchmarks/probe_contact_prior.py --data DATASET \\
        --json benchmarks/results/probe_contact_prior_cpu.json

DATASET: e.g. the paper preset's training episodes, ``decafsim generate --out DATASET --episodes 240 --seed 1001
--resolution 224 --crop-size 224`` (the preset's training seed and sizes).
"""

import argparse
import json
import os
import platform
import sys
from collections import defaultdict

import numpy as np

THRESHOLDS = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6)


def episode_rows(root):
    """(class, face contact [T, V] bool, hand contact [T, Vh] bool) per episode, in the dataset's order."""
    import decafsim.data.dataset

    ds = decafsim.data.dataset.open(root)
    rows = []
    for i in range(len(ds)):
        ep = ds.episode(i)
        p = ep.meta["params"]
        key = (p["action"], int(p["params"]["side"]), p["params"]["hand_side"])
        rows.append((key, np.asarray(ep.labels["head_contact"], bool), np.asarray(ep.labels["hand_contact"], bool)))
    return rows


def class_means(rows, which):
    """Per class, each vertex's contact frequency over the training frames in which the hand touches."""
    sums, counts = defaultdict(float), defaultdict(int)
    for key, face, hand in rows:
        c = face if which == "face" else hand
        touching = c.any(axis=1)
        if touching.any():
            sums[key] = sums[key] + c[touching].sum(axis=0)
            counts[key] += int(touching.sum())
    return {k: sums[k] / counts[k] for k in sums}


def f1_of(rows, which, means, threshold, known_timing):
    tp = fp = fn = 0
    for key, face, hand in rows:
        c = face if which == "face" else hand
        m = means.get(key)
        pred = np.zeros_like(c) if m is None else np.broadcast_to(m > threshold, c.shape).copy()
        if known_timing:
            pred[~c.any(axis=1)] = False
        tp += int((pred & c).sum())
        fp += int((pred & ~c).sum())
        fn += int((~pred & c).sum())
    return 2.0 * tp / max(2 * tp + fp + fn, 1)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", required=True, help="a decafsim dataset folder")
    parser.add_argument("--val-fraction", type=float, default=0.1, help="validation episodes (0.1, as the preset)")
    parser.add_argument("--json", help="write the records here")
    args = parser.parse_args(argv)
    if not os.path.isdir(args.data):
        raise SystemExit(f"--data {args.data}: no such folder")
    from decafsim.learning.data import split_episodes

    rows = episode_rows(args.data)
    if len(rows) < 2:
        raise SystemExit(f"--data {args.data}: {len(rows)} episode(s); the split needs at least 2")
    train_idx, val_idx = split_episodes(len(rows), val_fraction=args.val_fraction, seed=0)
    train, val = [rows[i] for i in train_idx], [rows[i] for i in val_idx]
    records = []
    print(f"{len(train)} training / {len(val)} validation episodes; contact rate face "
          f"{np.mean([r[1].mean() for r in rows]):.4f}, hand {np.mean([r[2].mean() for r in rows]):.4f}")
    for which in ("face", "hand"):
        means = class_means(train, which)
        for known in (False, True):
            scores = {t: f1_of(val, which, means, t, known) for t in THRESHOLDS}
            best = max(scores, key=scores.get)
            records.append(dict(part=which, timing="known" if known else "unknown", f1=scores[best], threshold=best,
                                f1_by_threshold={str(t): v for t, v in scores.items()}, classes=len(means)))
            print(f"{which}: class mean map, timing {'known' if known else 'unknown':<7}: validation F1 "
                  f"{scores[best]:.3f} (threshold {best})")
    if args.json:
        out = dict(benchmark="probe_contact_prior", device="cpu", device_name="CPU", host=platform.node(),
                   data=os.path.abspath(args.data), episodes=len(rows), train_episodes=len(train),
                   val_episodes=len(val), records=records)
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    sys.exit(main())
