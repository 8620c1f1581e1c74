"""``decafsim evaluate CHECKPOINT --data DIR --out DIR``: a trained DefConNet / DePriNet on a decafsim dataset.

Writes ``OUT/metrics.json`` (totals, per episode, per frame; the metrics of ``decafsim train``) and a PNG:
``OUT/deformation.png`` (DefConNet: the frame with the largest true displacement, predicted vs true
|displacement| [mm] and face contacts) or ``OUT/hand_joints.png`` (DePriNet: predicted vs true hand joints in
the canonical face frame). A DefConNet trained on frame windows (``decafsim train --sequence-length T``) is
evaluated on the same windows: T is read from the checkpoint. See docs/learning.md. torch is imported only when
the command runs.
"""

NAME = "evaluate"
HELP = "evaluate a DefConNet / DePriNet checkpoint on a decafsim dataset: metrics.json and a picture (torch, CPU)"


def add_arguments(parser):
    parser.add_argument("checkpoint", help="checkpoint .pt written by `decafsim train` (checkpoint.pt or best.pt)")
    parser.add_argument("--data", required=True, help="dataset folder (the one holding manifest.json)")
    parser.add_argument("--out", required=True, help="output folder for metrics.json and the PNG")
    parser.add_argument("--episodes", type=int, nargs="+", default=None, metavar="ID",
                        help="episode ids to evaluate (default: the checkpoint's validation episodes on its "
                             "training dataset, else all)")
    parser.add_argument("--batch", type=int, default=8, help="frames per forward pass (default 8)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--no-plot", action="store_true", help="write metrics.json only (no matplotlib needed)")


def run(args) -> int:
    import sys

    for name in ("batch", "threads"):
        v = getattr(args, name)
        if v is not None and v < 1:
            print(f"decafsim evaluate: error: --{name} {v} must be >= 1", file=sys.stderr)
            return 2
    from ..learning import evaluate_checkpoint, set_torch_threads, write_evaluation

    set_torch_threads(args.threads)
    result = evaluate_checkpoint(args.checkpoint, args.data, episodes=args.episodes, batch=args.batch)
    paths = write_evaluation(result, args.out, plot=not args.no_plot)
    if not getattr(args, "quiet", False):
        m = result["metrics"]
        shown = ("defe_mm", "defe_moved_mm", "face_f1", "hand_f1") if result["network"] == "defconnet" else (
            "mpjpe_prior_mm", "mpjpe_recon_mm", "kl")
        nums = ", ".join(f"{k} {m[k]:.4g}" if m[k] is not None else f"{k} -" for k in shown)
        seq = f", windows of {result['sequence_length']} frames" if result.get("sequence_length", 1) > 1 else ""
        print(f"{result['network']} on {result['frames']} frames of episodes {result['episode_ids']}{seq} "
              f"({result['episodes_from']}): loss {m['loss']:.4g}, {nums}; wrote {', '.join(paths.values())}")
    return 0
