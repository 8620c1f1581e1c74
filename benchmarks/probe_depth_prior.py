"""DePriNet's prior samples against simple predictors, for the length unit of its loss (Eq. 12).

Not a speed benchmark. On a dataset (split by episode as ``decafsim train`` splits it: 10 % validation, seed 0),
DePriNet is trained with the capture benchmark's paper-preset settings (50 epochs, batch 64, CVAE 128 / 50, Adam
3e-4) once per ``--units`` value: the unit [m] its joints are read and written in, which is also the length unit of
Eq. 12's squared reconstruction error and so sets how much the KL term weighs against it (the paper does not state
its units). On the validation frames it reports the MPJPE [mm] of one prior sample (Z ~ N(0, I)), of the mean of 100
and of the best of 100 (the candidates Eq. 13 draws), their spread, and the reconstruction MPJPE. The baselines: the
training frames' mean joints, and a ridge regression from Theta to the joints. ``--by-side`` also trains one
DePriNet per hand side on that side's training episodes (the paper's two networks, Sec. 3.3) beside one on all of
them, at the first ``--units`` value, and scores both on each side's validation episodes.

    python benchmarks/probe_depth_prior.py --data DATASET
    python benchmarks/probe_depth_prior.py --data MIXED_DATASET --units 0.1 --by-side
    python benchmarks/tables.py --record .venv/bin/python benchmarks/probe_depth_prior.py --data DATASET \\
        --json benchmarks/results/probe_depth_prior_cpu.json

DATASET: e.g. 240 episodes of the paper preset's training seed (``decafsim generate --out DATASET --episodes 240
--seed 1001 --resolution 224 --crop-size 224``; DePriNet reads only labels and keypoints).
"""

import argparse
import json
import os
import platform
import sys
import time

import numpy as np

UNITS = (0.01, 0.05, 0.1, 0.2, 1.0)
RIDGE = (1e-4, 1e-2, 1.0)


def frames(root, episodes):
    """(Theta [N, 273], canonical hand joints [N, 21, 3] [m]) of the episodes' frames, the detector model seeded 0."""
    from decafsim.learning.data import FrameDataset
    from decafsim.learning.detector import DetectorModel

    d = FrameDataset(root, network="deprinet", episodes=episodes, detector=DetectorModel(seed=0))
    items = [d[i] for i in range(len(d))]
    return (np.stack([np.asarray(it["condition"]) for it in items]),
            np.stack([np.asarray(it["hand_joints"]) for it in items]))


def mpjpe_mm(pred, truth):
    return float(np.linalg.norm(pred - truth, axis=-1).mean() * 1e3)


def ridge_mpjpe(Xt, Jt, Xv, Jv, lam):
    A = np.concatenate([Xt, np.ones((len(Xt), 1))], 1).astype(np.float64)
    W = np.linalg.solve(A.T @ A + lam * np.eye(A.shape[1]), A.T @ Jt.reshape(len(Jt), -1))
    return mpjpe_mm((np.concatenate([Xv, np.ones((len(Xv), 1))], 1) @ W).reshape(Jv.shape), Jv)


def deprinet_config(unit):
    """DePriNet's TrainConfig with the paper preset's settings and joint unit ``unit`` [m]."""
    from decafsim.learning.benchmark import PRESETS
    from decafsim.learning.train import TrainConfig

    P = PRESETS["paper"]
    return TrainConfig(network="deprinet", epochs=P.deprinet_epochs, batch_size=P.deprinet_batch,
                       cvae_hidden=P.deprinet_hidden, lr=P.lr, val_fraction=P.val_fraction, joint_unit=unit)


def prior_scores(model, root, episodes):
    """MPJPE [mm] of one prior sample and of the mean of 100 on the episodes' frames."""
    import torch

    X, J = frames(root, episodes)
    S = model.sample(torch.as_tensor(X), 100, generator=torch.Generator().manual_seed(0))[0].numpy()
    return {"one_sample_mm": mpjpe_mm(S[:, 0], J), "mean_of_100_mm": mpjpe_mm(S.mean(1), J), "frames": len(X)}


def side_records(root, train_eps, val_eps, unit):
    """Per hand side: DePriNet (the paper preset's settings, joint unit ``unit`` [m]) trained on both sides'
    training episodes against one trained on that side's alone, each scored on that side's validation episodes."""
    import decafsim.data.dataset
    from decafsim.learning.flip import episode_hand_side
    from decafsim.learning.train import train

    cfg = deprinet_config(unit)

    ds = decafsim.data.dataset.open(root)
    side = {i: episode_hand_side(ds.episode(i)) for i in list(train_eps) + list(val_eps)}
    fit = lambda eps: train(root, None, cfg, progress=False, plot=False, episodes=eps).model.eval()  # noqa: E731
    both = fit(list(train_eps))
    out = []
    for s in ("left", "right"):
        tr, va = [i for i in train_eps if side[i] == s], [i for i in val_eps if side[i] == s]
        if not tr or not va:
            print(f"{s} hands: {len(tr)} training / {len(va)} validation episodes, skipped", flush=True)
            continue
        rec = {"side": s, "train_episodes": len(tr), "val_episodes": len(va),
               "both_sides": prior_scores(both, root, va), "own_side": prior_scores(fit(tr), root, va)}
        out.append(rec)
        b, o = rec["both_sides"], rec["own_side"]
        print(f"{s} hands ({len(tr)} / {len(va)} episodes): one network on both sides {b['one_sample_mm']:.1f} mm "
              f"one sample, {b['mean_of_100_mm']:.1f} the mean of 100; its own side's {o['one_sample_mm']:.1f} / "
              f"{o['mean_of_100_mm']:.1f} mm", flush=True)
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", required=True, help="a decafsim dataset folder")
    parser.add_argument("--units", default=",".join(map(str, UNITS)), help="joint units [m] (default: %(default)s)")
    parser.add_argument("--by-side", action="store_true",
                        help="one DePriNet per hand side against one on both sides (needs left and right episodes)")
    parser.add_argument("--split-seed", type=int, default=0, help="the episode split's seed (default 0, as train's)")
    parser.add_argument("--json", help="write the records here")
    args = parser.parse_args(argv)
    if not os.path.isdir(args.data):
        raise SystemExit(f"--data {args.data}: no such folder")
    try:
        units = [float(u) for u in args.units.split(",")]
    except ValueError:
        raise SystemExit(f"--units {args.units!r}: a comma list of lengths [m]") from None
    if not units or not all(u > 0 for u in units):
        raise SystemExit(f"--units {args.units!r}: every unit must be > 0 [m]")
    import torch

    import decafsim.data.dataset
    from decafsim.learning.benchmark import PRESETS
    from decafsim.learning.data import split_episodes
    from decafsim.learning.train import train

    P = PRESETS["paper"]
    n = len(decafsim.data.dataset.open(args.data))
    train_eps, val_eps = split_episodes(n, val_fraction=P.val_fraction, seed=args.split_seed)
    Xt, Jt = frames(args.data, train_eps)
    Xv, Jv = frames(args.data, val_eps)
    baselines = {"training_mean_mm": mpjpe_mm(np.broadcast_to(Jt.mean(0), Jv.shape), Jv),
                 **{f"ridge_{lam:g}_mm": ridge_mpjpe(Xt, Jt, Xv, Jv, lam) for lam in RIDGE}}
    print(f"{len(train_eps)} training / {len(val_eps)} validation episodes ({len(Xt)} / {len(Xv)} frames); "
          + ", ".join(f"{k} {v:.1f}" for k, v in baselines.items()), flush=True)
    records = []
    for unit in units:
        cfg = deprinet_config(unit)
        t0 = time.perf_counter()
        # split seed 0: train()'s own split holds out the same validation episodes; another: train on the rest
        res = train(args.data, None, cfg, progress=False, plot=False,
                    episodes=None if args.split_seed == 0 else train_eps)
        S = res.model.eval().sample(torch.as_tensor(Xv), 100, generator=torch.Generator().manual_seed(0))[0].numpy()
        rec = dict(joint_unit_m=unit, one_sample_mm=mpjpe_mm(S[:, 0], Jv), mean_of_100_mm=mpjpe_mm(S.mean(1), Jv),
                   best_of_100_mm=float(np.linalg.norm(S - Jv[:, None], axis=-1).mean(-1).min(1).mean() * 1e3),
                   spread_mm=float(np.linalg.norm(S - S.mean(1, keepdims=True), axis=-1).mean() * 1e3),
                   reconstruction_mm=float(res.history[-1]["mpjpe_recon_mm"]), seconds=time.perf_counter() - t0)
        records.append(rec)
        print(f"unit {unit:g} m: one sample {rec['one_sample_mm']:.1f} mm, mean of 100 {rec['mean_of_100_mm']:.1f}, "
              f"best of 100 {rec['best_of_100_mm']:.1f}, spread {rec['spread_mm']:.1f}, reconstruction "
              f"{rec['reconstruction_mm']:.1f} ({rec['seconds']:.0f} s)", flush=True)
    by_side = side_records(args.data, train_eps, val_eps, units[0]) if args.by_side else None
    if args.json:
        out = dict(benchmark="probe_depth_prior", device="cpu", device_name="CPU", host=platform.node(),
                   data=os.path.abspath(args.data), episodes=n, baselines=baselines, records=records)
        if by_side is not None:
            out["by_side"] = by_side
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    sys.exit(main())
