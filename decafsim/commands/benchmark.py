"""``decafsim benchmark capture --out DIR``: the capture benchmark, paper Tables 2-4 on held-out episodes.

Examples::

    decafsim benchmark capture --out bench --preset smoke              # minutes on a CPU, every row
    decafsim benchmark capture --out bench --preset paper --resume     # the real settings; resumable
    decafsim benchmark capture --out bench --data out/ds --detector-noise 0   # an existing dataset, exact keypoints
    decafsim benchmark capture --out bench --data DecafDataset         # the Decaf release: FLAME / MANO, its split
    decafsim benchmark capture --out bench --data synth-flame          # generated with --head-model / --hand-model
    decafsim benchmark capture --out bench --head-model generic_model.pkl --hand-model MANO_RIGHT.pkl  # generates them
    decafsim benchmark capture --rescore bench                         # table.json / table.md from the npz files

Generates (or splits) the data, trains DefConNet (T = 5) and DePriNet, fits every test episode for every
row from observations only, and writes DIR/predictions/, DIR/table.json, DIR/table.md, DIR/fig12*.png and
DIR/fig13_reconstructions.png (:mod:`decafsim.learning.benchmark`; docs/capture.md).
torch is imported only when the command runs.
"""

NAME = "benchmark"
HELP = "benchmarks: `capture` runs DefConNet -> DePriNet -> global fitting on held-out episodes (paper Tables 2-4)"


def add_arguments(parser):
    """Sub-command ``capture`` (the cli adds ``--quiet`` to it)."""
    sub = parser.add_subparsers(dest="benchmark_command", metavar="{capture}", required=True)
    cap = sub.add_parser("capture", help="the capture benchmark: train, fit every row, score (table.json, table.md)")
    cap.add_argument("--out", default=None, help="benchmark folder (created); required unless --rescore")
    cap.add_argument("--preset", choices=("smoke", "paper"), default="smoke",
                     help="smoke: minutes on a CPU, tiny data; paper: the paper's settings (default smoke)")
    cap.add_argument("--data", default=None, metavar="DATASET",
                     help="split this existing dataset (by episode, no shared subject) instead of generating one; a Decaf "
                          "release folder is split by its train/ and test/ subjects and fitted with its FLAME and MANO")
    cap.add_argument("--device", choices=("cpu", "cuda"), default="cpu",
                     help="device of the data generation and the training (default cpu)")
    cap.add_argument("--fit-batch", type=int, default=1, metavar="B",
                     help="fit B test episodes of one length and the same models in one optimisation per row (what a "
                          "GPU needs: a step's launches are paid once; default 1, each alone)")
    cap.add_argument("--fit-device", default="cpu", metavar="DEVICE",
                     help="where the fits run: cpu (default; --workers processes), cuda or cuda:K (torch and Warp on the "
                          "GPU, --workers processes sharing it); the predictions agree with the CPU's to float32 rounding")
    cap.add_argument("--resume", action="store_true", help="finish a benchmark in --out: finished stages are skipped")
    cap.add_argument("--rescore", default=None, metavar="DIR",
                     help="recompute DIR/table.json and table.md from DIR/predictions/ alone, nothing else")
    cap.add_argument("--detector-noise", type=float, default=None, metavar="S",
                     help="scale of the detector model's noise and drops (1: published MediaPipe / face-landmark "
                          "errors; 0: exact keypoints, the ceiling; default 1, 0 on a Decaf release, whose keypoints "
                          "are detections already)")
    cap.add_argument("--weights", default=None, metavar="FILE",
                     help="local ResNet-18 state dict (torchvision layout) for DefConNet's encoders; nothing is downloaded")
    cap.add_argument("--unseen-action", default=None, metavar="ACTION",
                     help="train a second DefConNet without this action: row ours_unseen_action (paper Fig. 11)")
    cap.add_argument("--hand-world-error", type=float, default=None, metavar="M",
                     help="the detector also reports wrist-relative 3D hand keypoints (MediaPipe's world landmarks) "
                          "with this mean error [m], and the fit starts the hand from them by inverse kinematics, as "
                          "the paper does (default: none; no published error figure to default to)")
    cap.add_argument("--fitted-shapes", action="store_true",
                     help="fit the subject's head identity and hand shape too (default: known and held, the paper's "
                          "protocol: 'the face identity and hand shape parameters are known')")
    cap.add_argument("--hand-pose-weight", type=float, default=0.0, metavar="W",
                     help="every row's fit adds W |theta_h - theta_h^0|^2, holding the hand's joint angles near the "
                          "start's (default 0: the paper's objective; see docs/capture.md)")
    cap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    cap.add_argument("--workers", type=int, default=1, metavar="N",
                     help="fit N test episodes side by side, one process and torch thread each, and score (row, "
                          "episode) pairs in N processes, with --rescore too (default 1)")
    cap.add_argument("--head-model", metavar="FLAME.pkl", default=None,
                     help="without --data: generate the episodes in this FLAME file's topology; with --data: the FLAME "
                          "file the dataset was generated with, at another path than the one it records (same sha256)")
    cap.add_argument("--hand-model", metavar="MANO.pkl", default=None, help="the MANO file, as --head-model")
    cap.add_argument("--skull", metavar="SKULL", default=None, help="with --head-model: the skull mesh, as --head-model")


def run(args) -> int:
    import math
    import shlex
    import sys

    quiet = getattr(args, "quiet", False)
    err = lambda m: print(f"decafsim benchmark capture: error: {m}", file=sys.stderr) or 2  # noqa: E731
    if args.rescore is None and args.out is None:
        return err("give --out DIR (or --rescore DIR)")
    if args.detector_noise is not None and not args.detector_noise >= 0:
        return err(f"--detector-noise {args.detector_noise} must be >= 0")
    if args.hand_world_error is not None and not args.hand_world_error >= 0:
        return err(f"--hand-world-error {args.hand_world_error} must be >= 0 [m]")
    if not (math.isfinite(args.hand_pose_weight) and args.hand_pose_weight >= 0):
        return err(f"--hand-pose-weight {args.hand_pose_weight} must be finite and >= 0")
    if args.threads is not None and args.threads < 1:
        return err(f"--threads {args.threads} must be >= 1")
    if args.workers < 1:
        return err(f"--workers {args.workers} must be >= 1")
    if args.fit_batch < 1:
        return err(f"--fit-batch {args.fit_batch} must be >= 1")
    if args.rescore is not None:
        from ..capture.table import rescore

        res = rescore(args.rescore, progress=not quiet, workers=args.workers)
        if not quiet:
            print(f"benchmark: rescored {len(res['rows'])} rows; wrote {res['json']}, {res['md']}")
        return 0
    from ..cli import start_warp

    if not start_warp("decafsim benchmark capture", args.device):
        return 2
    from ..learning.fitting import fit_devices

    fit_devices(args.fit_device)  # an unknown or unreachable device is refused before any work
    from ..data.actions import ACTIONS

    if args.unseen_action is not None and args.unseen_action not in ACTIONS:
        return err(f"--unseen-action {args.unseen_action!r} is not one of {', '.join(ACTIONS)}")
    from ..learning import set_torch_threads
    from ..learning.benchmark import run_capture_benchmark
    from .fit import user_models_arg

    set_torch_threads(args.threads)
    command = "decafsim " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:] else None
    preset = args.preset
    if args.fitted_shapes or args.hand_pose_weight:
        import dataclasses

        from ..learning.benchmark import PRESETS
        preset = dataclasses.replace(PRESETS[args.preset], known_shapes=not args.fitted_shapes,
                                     hand_pose_weight=float(args.hand_pose_weight))
    res = run_capture_benchmark(args.out, preset=preset, data=args.data, device=args.device, resume=args.resume,
                                detector_noise=args.detector_noise, weights=args.weights, unseen_action=args.unseen_action,
                                models=user_models_arg(args), workers=args.workers, fit_device=args.fit_device,
                                fit_batch=args.fit_batch, hand_world_error_m=args.hand_world_error,
                                progress=not quiet, command=command,
                                log=None if quiet else print)
    if not quiet:
        for r in res["rows"]:
            f = lambda k: "-" if r.get(k) is None else f"{r[k]:.3g}"  # noqa: E731
            print(f"  {r['row']:<26} PVE {f('pve_mm')} mm, PVE† {f('pve_rel_mm')} mm, F-Score {f('f_score_pct')} %, "
                  f"+DefE {f('defe_plus_mm')} mm, fit {f('fit_s_per_frame')} s/frame")
        print(f"benchmark: wrote {res['json']}, {res['md']}, {res['fig13']}")
    return 0
