"""Where the capture fit's error comes from: face and hand PVE split into the depth offset and the rest.

Generates ``--episodes`` test episodes the way the capture benchmark's ``paper`` preset does (seed 2002, 30 frames,
224 px, XPBD 10 x 10; generation is not timed) and fits each with ``--rows`` under the paper preset's schedule
(``learning.benchmark.row_config``), once with the subject's identity known (the paper's protocol,
``Preset.known_shapes``) and once fitted (``--fitted-shapes``), from the detector model's keypoints at
``--detector-noise``. No DefConNet: ``benchmark`` needs no network; ``oracle`` takes the true contacts and deformation
and fits without a depth prior unless ``--deprinet CKPT`` gives one (a ``decafsim train deprinet`` checkpoint) or
``--train-deprinet N`` trains one first (the paper preset's settings, N episodes of its training seed): then every
row but ``benchmark`` adds the paper's L_depth. With ``--hand-world-error E`` each row is also fitted with
the identity known and the detector's 3D hand keypoints of mean error E [m] (``DetectorModel.hand_world_error_m``:
the paper's inverse-kinematics start of the hand from MediaPipe's world landmarks), variant ``known+3d``, and with
``--hand-pose-weight W`` once more with ``FitConfig.hand_pose_weight`` W, variant ``known+3d+pose``. For every
fit it records, in the camera frame: the face's and the hand's PVE [mm] (paper Sec. 5; every head vertex but the
neck), the mean offset of their centroids along the viewing axis (depth, z) and across it (x, y) [mm], and how many
of the 21 hand keypoints lie in the image.

    python benchmarks/tables.py --record python benchmarks/probe_capture_start.py --hand-world-error 0.01 \
        --hand-pose-weight 0.01 --json benchmarks/results/probe_capture_start_cpu.json
    python benchmarks/probe_capture_start.py --episodes 2 --rows benchmark     # a quick look
    python benchmarks/probe_capture_start.py --hand-world-error 0.01           # and with 3D hand keypoints
    python benchmarks/probe_capture_start.py --rows oracle --deprinet DIR/best.pt   # with a trained depth prior
    python benchmarks/probe_capture_start.py --rows oracle --train-deprinet 240 --workers 2   # trains one first
"""

import argparse
import atexit
import dataclasses
import json
import os
import shutil
import sys
import tempfile
import time

import numpy as np


VARIANTS = ("known", "fitted", "known+3d", "known+3d+pose")
"""The identity known (the paper's protocol) or fitted; known with the detector's 3D hand keypoints; and with those
and the hand pose term (``FitConfig.hand_pose_weight``)."""


def paper_episodes(episodes, seed, workers=1):
    """``episodes`` episodes of run seed ``seed`` generated with the paper preset's settings into a temporary folder."""
    from decafsim.data.episode import SimConfig
    from decafsim.data.generate import generate
    from decafsim.learning.benchmark import PRESETS

    P = PRESETS["paper"]
    tmp = tempfile.mkdtemp(prefix="probe_capture_start_")
    atexit.register(shutil.rmtree, tmp, ignore_errors=True)  # the generated episodes go when the probe ends
    root = os.path.join(tmp, "ds")
    cfg = SimConfig(frames=P.frames, resolution=P.resolution, crop_size=P.crop_size, substeps=P.sim_substeps,
                    iterations=P.sim_iterations)
    generate(root, episodes=int(episodes), seed=int(seed), config=cfg, workers=int(workers), device="cpu",
             progress=False, contact_sheet=False)
    return root


def trained_deprinet(episodes, workers):
    """A DePriNet trained with the paper preset's settings (50 epochs, batch 64, CVAE 128 / 50, Adam 3e-4, 10 %
    validation) on ``episodes`` episodes generated with its training seed: (the network, its last epoch's metrics)."""
    from decafsim.learning.benchmark import PRESETS
    from decafsim.learning.train import TrainConfig, train

    P = PRESETS["paper"]
    root = paper_episodes(episodes, P.train_seed, workers)
    cfg = TrainConfig(network="deprinet", epochs=P.deprinet_epochs, batch_size=P.deprinet_batch,
                      cvae_hidden=P.deprinet_hidden, lr=P.lr, val_fraction=P.val_fraction)
    res = train(root, None, cfg, progress=False, plot=False)
    return res.model, res.history[-1]


def split_error(pred, gt, mask=None):
    """(PVE [mm], |centroid offset| across the view, x and y [mm], centroid offset along it, z [mm]), frame means."""
    if mask is not None:
        pred, gt = pred[:, mask], gt[:, mask]
    off = (pred.mean(1) - gt.mean(1)) * 1e3
    return (float(np.linalg.norm(pred - gt, axis=-1).mean() * 1e3), float(np.linalg.norm(off[:, :2], axis=-1).mean()),
            float(off[:, 2].mean()))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--seed", type=int, default=2002, help="the generator's run seed (the paper preset's test seed)")
    ap.add_argument("--rows", default="benchmark,oracle")
    ap.add_argument("--detector-noise", type=float, default=1.0)
    ap.add_argument("--hand-world-error", type=float, default=None, metavar="M",
                    help="also fit with the detector's 3D hand keypoints of this mean error [m] (variant known+3d)")
    ap.add_argument("--hand-pose-weight", type=float, default=None, metavar="W",
                    help="with --hand-world-error, also fit with FitConfig.hand_pose_weight W (variant known+3d+pose)")
    ap.add_argument("--deprinet", default=None, metavar="CKPT",
                    help="a DePriNet checkpoint (decafsim train deprinet): the rows other than benchmark add L_depth")
    ap.add_argument("--train-deprinet", type=int, default=None, metavar="N",
                    help="instead of --deprinet: train one with the paper preset's settings on N episodes of its "
                         "training seed (240 in the preset)")
    ap.add_argument("--workers", type=int, default=1, help="generator worker processes")
    ap.add_argument("--data", default=None, help="an existing dataset instead of generating")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    import torch
    import warp as wp

    wp.config.quiet = True
    torch.set_num_threads(1)
    import decafsim.data.dataset
    from decafsim.io.decaf import episode_models
    from decafsim.learning.benchmark import PRESETS
    from decafsim.learning.benchmark_data import ground_truth_arrays
    from decafsim.learning.benchmark_fit import fit_row
    from decafsim.learning.detector import DetectorModel

    models, deprinet_metrics = {}, None
    if args.deprinet and args.train_deprinet:
        ap.error("give --deprinet or --train-deprinet, not both")
    if args.deprinet:
        from decafsim.learning.train import load_checkpoint

        models["deprinet"] = load_checkpoint(args.deprinet).model
    elif args.train_deprinet:
        models["deprinet"], deprinet_metrics = trained_deprinet(args.train_deprinet, args.workers)
    if args.hand_pose_weight is not None and (args.hand_world_error is None or not args.hand_pose_weight >= 0):
        ap.error("--hand-pose-weight needs --hand-world-error and a value >= 0")
    variants = VARIANTS[:2 + (args.hand_world_error is not None) + (args.hand_pose_weight is not None)]
    root = args.data or paper_episodes(args.episodes, args.seed, args.workers)
    ds = decafsim.data.dataset.open(root)
    records = []
    for i in range(len(ds)):
        ep = ds.episode(i)
        m = episode_models(ep)
        face_mask = ~np.asarray(m.no_deformation, bool)
        gt = ground_truth_arrays(ep, np.arange(ep.frames), face_mask)
        kp = np.asarray(ep.labels["hand_keypoints2d"])
        W, H = ep.meta["image_size"]
        inside = (kp[..., 0] >= 0) & (kp[..., 0] <= W - 1) & (kp[..., 1] >= 0) & (kp[..., 1] <= H - 1)
        in_image = float(inside.sum(1).mean())
        for row in args.rows.split(","):
            for variant in variants:
                P = dataclasses.replace(PRESETS["paper"], known_shapes=variant != "fitted",
                                        hand_pose_weight=args.hand_pose_weight if variant.endswith("+pose") else 0.0)
                world = args.hand_world_error if "+3d" in variant else None
                detector = DetectorModel(scale=args.detector_noise, hand_world_error_m=world)
                t0 = time.perf_counter()
                pred = fit_row(ep, row, preset=P, detector=detector, models=models, head=m.head, hand=m.hand,
                               neck_mask=m.no_deformation, contact_mask=m.no_contact)
                face = split_error(pred["face_vertices"], gt["face_vertices"], face_mask)
                hand = split_error(pred["hand_vertices"], gt["hand_vertices"])
                records.append({"episode": i, "row": row, "shapes": variant, "hand_world_error_m": world,
                                "detector_noise": args.detector_noise, "hand_keypoints_in_image": in_image,
                                "face_pve_mm": face[0], "face_offset_xy_mm": face[1], "face_offset_z_mm": face[2],
                                "hand_pve_mm": hand[0], "hand_offset_xy_mm": hand[1], "hand_offset_z_mm": hand[2],
                                "seconds": time.perf_counter() - t0})
                r = records[-1]
                print(f"episode {i} {row:<9} {r['shapes']:<13}: face {r['face_pve_mm']:6.1f} mm "
                      f"(z {r['face_offset_z_mm']:+6.1f}), hand {r['hand_pve_mm']:6.1f} mm (z {r['hand_offset_z_mm']:+6.1f}); "
                      f"{in_image:.1f} of 21 hand keypoints in the image", flush=True)
    summary = {}
    for row in args.rows.split(","):
        for shapes in VARIANTS:
            rs = [r for r in records if r["row"] == row and r["shapes"] == shapes]
            if not rs:
                continue
            s = {k: float(np.mean([r[k] for r in rs])) for k in
                 ("face_pve_mm", "hand_pve_mm", "face_offset_z_mm", "hand_offset_z_mm")}
            s["abs_hand_offset_z_mm"] = float(np.mean([abs(r["hand_offset_z_mm"]) for r in rs]))
            summary[f"{row}/{shapes}"] = s
            print(f"{row}/{shapes}: mean face PVE {s['face_pve_mm']:.1f} mm, hand {s['hand_pve_mm']:.1f} mm")
    doc = {"benchmark": "probe_capture_start", "device": "cpu", "episodes": len(ds), "seed": args.seed,
           "hand_world_error_m": args.hand_world_error, "hand_pose_weight": args.hand_pose_weight,
           "deprinet": args.deprinet or (f"trained on {args.train_deprinet} episodes" if args.train_deprinet else None),
           "deprinet_metrics": deprinet_metrics,
           "data": None if args.data is None else os.path.abspath(args.data), "summary": summary, "records": records}
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(doc, f, indent=1)
            f.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
