"""``decafsim fit EPISODE_OR_DATASET --out DIR``: Decaf's global fitting (paper Sec. 3.3) on a dataset episode.

Observations come from the episode (2D keypoints through the detector model, the camera); contacts and the
displacement p0 are the episode's ground truth unless ``--defconnet`` gives a checkpoint whose predictions
replace them; ``--deprinet`` adds the depth prior (Eq. 13). Writes ``OUT/fit.json`` (per-term losses, 2D
reprojection error [px], 3D errors against the ground truth [mm], the fitted parameters) and ``OUT/fit.png``
(loss curves and the fitted keypoints over the image). See docs/fitting.md. torch is imported only when
the command runs.

On a Decaf release folder (docs/dataset.md, "Real captures") the fit uses the release's own FLAME and MANO files,
whose topologies its labels have; on a dataset generated with ``--head-model`` / ``--hand-model`` the files it
records (checked by sha256; ``--head-model`` / ``--hand-model`` / ``--skull`` here give them at another path);
elsewhere decafsim's head and hand (:func:`decafsim.io.decaf.episode_models`).
"""

import json
import math
import os
import time
from pathlib import Path

import numpy as np

NAME = "fit"
HELP = "fit head and hand models to an episode's 2D keypoints with contacts and deformations (paper Sec. 3.3; torch + Warp, CPU)"

__all__ = ["NAME", "HELP", "add_arguments", "add_model_arguments", "user_models_arg", "run", "resolve_episode",
           "defconnet_predictions", "plot_fit", "write_fit"]


def add_arguments(parser):
    parser.add_argument("path", help="dataset folder (holding manifest.json) or one of its episode folders")
    parser.add_argument("--out", required=True, help="output folder for fit.json and fit.png")
    parser.add_argument("--episode", type=int, default=None, help="episode id in the dataset (default: the first)")
    parser.add_argument("--frames", type=int, nargs="+", default=None, metavar="F", help="frame indices (default all)")
    parser.add_argument("--iterations", type=int, default=200, help="Adam steps (default 200)")
    parser.add_argument("--defconnet", default=None, metavar="CKPT",
                        help="DefConNet checkpoint: its displacement and contacts replace the ground truth")
    parser.add_argument("--deprinet", default=None, metavar="CKPT", help="DePriNet checkpoint for the depth prior (Eq. 13)")
    parser.add_argument("--init", choices=("perturbed", "keypoints"), default="perturbed",
                        help="start: the ground truth perturbed (rotation 0.05 rad, translation 5 mm, pose 0.05 rad, the "
                             "hand 4 cm farther along the camera ray; default) or from the keypoints alone (2D, and the "
                             "hand's wrist-relative 3D keypoints with --keypoints3d-noise for its pose by IK)")
    parser.add_argument("--keypoints3d-noise", type=float, default=0.005, metavar="M",
                        help="--init keypoints: noise [m] on the true wrist-relative 3D hand keypoints standing in for "
                             "MediaPipe's (default 0.005; negative: no 3D keypoints, the flat hand)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the perturbation, keypoint noise and DePriNet samples")
    parser.add_argument("--detector-noise", type=float, default=None, metavar="S",
                        help="scale of the detector model's noise, drops and misses (decafsim.learning.detector; "
                             "default 1: published MediaPipe / face-landmark errors, 0 on a Decaf release, whose "
                             "keypoints are detections already; 0: exact keypoints); its confidences are the ones "
                             "DePriNet trains with")
    parser.add_argument("--naive", action="store_true", help="2D-only fit: no touch, collision or depth terms (Fig. 3)")
    parser.add_argument("--deformation", choices=("refine", "static"), default="refine",
                        help="refine: p optimised under Eq. 10-11 (the paper's, default); static: p becomes each frame's "
                             "quasi-static equilibrium under the fitted hand after the optimisation (docs/fitting.md)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads of the fit (default 1: on a shared CPU a second thread mostly waits)")
    parser.add_argument("--device", default="cpu", metavar="DEVICE",
                        help="where the optimisation runs: cpu (default), cuda or cuda:K (torch and Warp alike)")
    parser.add_argument("--no-plot", action="store_true", help="write fit.json only (no matplotlib needed)")
    add_model_arguments(parser)


def add_model_arguments(parser):
    """``--head-model`` / ``--hand-model`` / ``--skull``: the files a dataset was generated with, at another path
    than the recorded one (the episodes record the paths and sha256 of ``decafsim generate``'s files and use those
    by default; :func:`decafsim.io.decaf.user_models`)."""
    parser.add_argument("--head-model", metavar="FLAME.pkl", default=None,
                        help="the FLAME file the episodes were generated with, at another path than the one they record "
                             "(its sha256 must match the recorded one), or for a dataset that records none")
    parser.add_argument("--hand-model", metavar="MANO.pkl", default=None,
                        help="the MANO file the episodes were generated with, as --head-model")
    parser.add_argument("--skull", metavar="SKULL", default=None, help="the skull mesh the episodes were generated with")


def user_models_arg(args):
    """The :class:`decafsim.io.UserModels` of :func:`add_model_arguments`' flags (None when none is given)."""
    from decafsim.io import UserModels

    return UserModels.from_paths(getattr(args, "head_model", None), getattr(args, "hand_model", None),
                                 getattr(args, "skull", None))


def resolve_episode(path, episode_id=None):
    """(dataset root, Episode) for a dataset folder (+ optional id) or an episode folder. Raises DatasetError."""
    import decafsim.data.dataset
    from decafsim.errors import DatasetError

    p = Path(path)
    if not (p / "manifest.json").is_file() and (p / "episode.json").is_file():
        root = p.parent.parent
        try:
            eid = int(json.loads((p / "episode.json").read_text())["id"])
        except (OSError, ValueError, KeyError) as exc:
            raise DatasetError(f"{p}/episode.json: unreadable ({exc}); give the dataset folder instead") from exc
        if episode_id is not None and int(episode_id) != eid:
            raise DatasetError(f"{p} is episode {eid}, but --episode {episode_id} was given")
        episode_id = eid
    else:
        root = p
    ds = decafsim.data.dataset.open(root)
    if len(ds) == 0:
        raise DatasetError(f"{root}: the dataset has no episodes")
    if episode_id is None:
        return root, ds.episode(0)
    try:
        return root, ds.episode_by_id(int(episode_id))
    except DatasetError:
        raise
    except (KeyError, IndexError) as exc:
        raise DatasetError(f"{root}: no episode with id {episode_id} ({exc})") from exc


def defconnet_predictions(checkpoint, root, episode, frames=None) -> dict:
    """DefConNet's displacement [T, V, 3] [m] and contact probabilities for an episode
    (:func:`decafsim.learning.defconnet_predictions`)."""
    from decafsim.learning import defconnet_predictions as predict

    return predict(checkpoint, root, _episode_index(root, episode.id), frames)


def _episode_index(root, episode_id):
    import decafsim.data.dataset

    ds = decafsim.data.dataset.open(root)
    for i in range(len(ds)):
        if ds.episode(i).id == episode_id:
            return i
    raise KeyError(episode_id)


def _along_camera_ray(inputs, distance):
    """[3] offset that moves the (ground-truth) hand ``distance`` [m] away from the camera along its viewing ray."""
    E = inputs.world_to_camera[0]
    cam = -E[:3, :3].T @ E[:3, 3]
    ray = inputs.ground_truth["hand_joints"][:, 0].astype(np.float64).mean(0) - cam
    return distance * ray / np.linalg.norm(ray)


def plot_fit(result, inputs, path, *, initial=None, dpi=110):
    """``path`` PNG: loss terms per iteration (log scale) and, at the frame with the most face contacts, the image with
    the observed keypoints (white), the fitted projections (red) and the starting ones (blue)."""
    from decafsim._optional import require

    plt = require("matplotlib.pyplot")
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(11, 4.6))
    for k, v in result.history.items():
        v = np.asarray(v, np.float64)
        if np.any(v > 0):
            a0.semilogy(np.maximum(v, 1e-16), label=k)
    a0.set_xlabel("iteration")
    a0.set_ylabel("term value (unweighted)")
    a0.legend(fontsize=7)
    a0.set_title("loss terms")
    t = int(np.argmax(np.asarray(inputs.face_contact).sum(1)))
    if inputs.rgb is not None:
        a1.imshow(inputs.rgb[t])
    K, E = (np.asarray(x, np.float64)[t] for x in (inputs.camera_K, inputs.world_to_camera))
    lmk = np.asarray(inputs.face_landmark_indices)
    for r, colour, label in ((initial, "tab:blue", "start"), (result, "tab:red", "fit")):
        if r is None:
            continue
        for pts in (r.head_vertices[t][lmk], r.hand_joints[t]):
            uvw = (np.asarray(pts, np.float64) @ E[:3, :3].T + E[:3, 3]) @ K.T  # OpenCV pinhole (docs/dataset.md)
            uv = uvw[:, :2] / uvw[:, 2:3]
            a1.plot(uv[:, 0], uv[:, 1], "o", ms=2.5, color=colour, label=label)
            label = None
    for kp in (inputs.face_keypoints2d[t], inputs.hand_keypoints2d[t]):
        a1.plot(kp[:, 0], kp[:, 1], "+", ms=5, color="white", mec="k", mew=0.6, label=None)
    W, H = inputs.image_size
    a1.set_xlim(-0.5, W - 0.5)
    a1.set_ylim(H - 0.5, -0.5)
    a1.legend(fontsize=7, loc="lower right")
    a1.set_title(f"frame {t}: observed (+), start (blue), fit (red)")
    fig.tight_layout()
    tmp = str(path) + ".partial.png"
    fig.savefig(tmp, dpi=dpi)
    plt.close(fig)
    os.replace(tmp, path)
    return str(path)


def _clean(x):
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    return x


def write_fit(doc: dict, out) -> str:
    """``out/fit.json`` written atomically (non-finite numbers as null)."""
    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, "fit.json")
    with open(path + ".partial", "w") as f:
        json.dump(_clean(doc), f, indent=1)
        f.write("\n")
    os.replace(path + ".partial", path)
    return path


def run(args) -> int:
    import dataclasses
    import sys

    for name in ("iterations", "threads", "detector_noise"):
        v = getattr(args, name)
        if v is not None and not v >= (1 if name == "threads" else 0):
            flag = name.replace("_", "-")
            print(f"decafsim fit: error: --{flag} {v} must be >= {1 if name == 'threads' else 0}", file=sys.stderr)
            return 2
    from decafsim.learning import set_torch_threads
    from decafsim.learning.detector import DetectorModel
    from decafsim.learning.fitting import FitConfig, FitInputs, fit_devices, fit_metrics, fit_sequence

    device = getattr(args, "device", "cpu")
    fit_devices(device)  # an unknown or unreachable device is refused before any work
    set_torch_threads(args.threads)
    quiet = getattr(args, "quiet", False)
    root, episode = resolve_episode(args.path, args.episode)
    pred = defconnet_predictions(args.defconnet, root, episode, args.frames) if args.defconnet else None
    k3 = args.keypoints3d_noise if args.init == "keypoints" and args.keypoints3d_noise >= 0 else None
    if args.detector_noise is None:  # as benchmark capture: no simulated detector on top of a release's detections
        from decafsim.io.decaf.release import is_release_episode

        args.detector_noise = 0.0 if is_release_episode(episode) else 1.0
    detector = DetectorModel(scale=args.detector_noise, seed=args.seed)
    inputs = FitInputs.from_episode(episode, frames=args.frames, predictions=pred, keypoints3d_noise_m=k3, seed=args.seed,
                                    detector=detector)
    prior = None
    if args.deprinet:
        from decafsim.errors import CheckpointError
        from decafsim.learning import load_checkpoint

        ck = load_checkpoint(args.deprinet)
        if ck.network != "deprinet":
            raise CheckpointError(f"{args.deprinet}: a {ck.network} checkpoint, --deprinet needs a DePriNet")
        prior = ck.model
    from decafsim.io.decaf import episode_models

    chosen = episode_models(episode, models=user_models_arg(args))
    head, hand = chosen.head, chosen.hand
    gt = (inputs.ground_truth or {}).get("params")
    if args.init == "perturbed":
        if gt is None:
            from decafsim.errors import DatasetError

            raise DatasetError(f"{inputs.source}: no ground-truth parameters to perturb; use --init keypoints")
        init = gt.perturbed(seed=args.seed, rotation=0.05, translation=0.005, pose=0.05,
                            hand_translation=_along_camera_ray(inputs, 0.04))
        init.displacement = np.asarray(inputs.displacement0, np.float64).copy()
    else:
        init = None
    config = FitConfig(iterations=args.iterations, seed=args.seed, threads=args.threads or 1,
                       deformation=getattr(args, "deformation", "refine"))
    if args.naive:
        config = config.naive()
    t0 = time.perf_counter()
    start = fit_sequence(inputs, dataclasses.replace(config, iterations=0, deformation="refine"), head_model=head,
                         hand_model=hand, init=init, depth_prior=prior, progress=False, device=device)
    result = fit_sequence(inputs, config, head_model=head, hand_model=hand, init=start.initial, depth_prior=prior,
                          progress=not quiet, device=device)
    seconds = time.perf_counter() - t0
    metrics, metrics0 = fit_metrics(result, inputs), fit_metrics(start, inputs)
    paths = {"json": os.path.join(args.out, "fit.json")}
    os.makedirs(args.out, exist_ok=True)
    if not args.no_plot:
        paths["png"] = plot_fit(result, inputs, os.path.join(args.out, "fit.png"), initial=start)
    doc = {"format": "decafsim-fit", "version": 1, "dataset": str(root), "episode": int(episode.id),
           "frames": list(range(inputs.frame_count)) if args.frames is None else list(args.frames),
           "source": inputs.source, "init": args.init, "defconnet": args.defconnet, "deprinet": args.deprinet,
           "detector": detector.to_dict(), "device": str(device),
           "config": dataclasses.asdict(config), "seconds": seconds, "metrics": metrics, "metrics_start": metrics0,
           "final_terms": result.final, "start_terms": start.final, "history": result.history,
           "collision_count": result.collision_count.tolist(), "params": result.params.to_dict(), "outputs": paths}
    write_fit(doc, args.out)
    if not quiet:
        show = ("face_reprojection_px", "hand_reprojection_px", "hand_relative_error_mm", "penetration_max_mm",
                "contact_distance_mm")
        fmt = lambda m: ", ".join(f"{k} {m[k]:.3g}" for k in show if m.get(k) is not None)  # noqa: E731
        print(f"fit: episode {episode.id}, {inputs.frame_count} frames, {config.iterations} iterations in {seconds:.1f} s")
        print(f"  start: {fmt(metrics0)}")
        print(f"  fit:   {fmt(metrics)}")
        print(f"  wrote {', '.join(paths.values())}")
    return 0
