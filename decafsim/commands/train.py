"""``decafsim train defconnet|deprinet --data DIR --out DIR``: train a Decaf network on a decafsim dataset.

Writes ``OUT/checkpoint.pt`` (last epoch), ``OUT/best.pt`` (lowest validation loss), ``OUT/metrics.json``
and ``OUT/loss_curve.png``; see docs/learning.md. torch is imported only when the command runs.
"""

NAME = "train"
HELP = "train DefConNet or DePriNet (paper Sec. 3.2-3.4) on a decafsim dataset (torch, CPU)"


def add_arguments(parser):
    parser.add_argument("network", choices=("defconnet", "deprinet"), help="which network to train")
    parser.add_argument("--data", required=True, help="dataset folder (the one holding manifest.json)")
    parser.add_argument("--out", required=True, help="output folder for checkpoints, metrics.json, loss_curve.png")
    parser.add_argument("--epochs", type=int, default=10, help="passes over the training episodes (default 10)")
    parser.add_argument("--batch", type=int, default=8, help="batch size >= 2 (default 8)")
    parser.add_argument("--seed", type=int, default=0, help="seed of weights, split and shuffling (default 0)")
    parser.add_argument("--image-size", type=int, default=None,
                        help="crop side [px] fed to DefConNet (default: the stored crop size)")
    parser.add_argument("--sequence-length", type=int, default=None, metavar="T",
                        help="DefConNet: frames per prediction, the causal window t-T+1..t (default 5, the paper's; "
                             "1: single frames)")
    parser.add_argument("--lr", type=float, default=3e-4, help="Adam learning rate (default 3e-4, the paper's)")
    parser.add_argument("--lr-schedule", choices=("constant", "cosine"), default="constant",
                        help="constant (default, the paper's) or cosine: the learning rate decays to 0 over the run")
    parser.add_argument("--val-fraction", type=float, default=0.2, help="share of episodes for validation (0.2)")
    parser.add_argument("--hidden", type=int, default=None,
                        help="decoder hidden width (default: 1024 for DefConNet, 128 for DePriNet, the paper's)")
    parser.add_argument("--contact-pos-weight", type=float, default=None, metavar="W",
                        help="DefConNet: weight of the contact class in Eq. 1's BCE (default 4: the 0.5 decision at a "
                             "contact probability of 0.2; 1: both classes 1, the paper's; contacts are ~1 %% of the "
                             "head's vertices)")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch CPU threads (default: torch's choice; results are bitwise reproducible per thread count)")
    parser.add_argument("--no-plot", action="store_true", help="do not write loss_curve.png (no matplotlib needed)")
    parser.add_argument("--device", default="cpu",
                        help="torch device of the network: cpu (default) or cuda[:N]; crops are read on the host")


def run(args) -> int:
    import sys

    from ..learning import TrainConfig, train

    kw = {}
    if args.contact_pos_weight is not None:
        kw["contact_pos_weight"] = args.contact_pos_weight
    if args.hidden is not None:
        kw["decoder_hidden" if args.network == "defconnet" else "cvae_hidden"] = args.hidden
    try:
        config = TrainConfig(network=args.network, epochs=args.epochs, batch_size=args.batch, seed=args.seed,
                             image_size=args.image_size, lr=args.lr, lr_schedule=args.lr_schedule,
                             val_fraction=args.val_fraction, sequence_length=args.sequence_length, **kw)
    except ValueError as exc:
        print(f"decafsim train: error: {exc}", file=sys.stderr)
        return 2
    if args.threads is not None:
        if args.threads < 1:
            print(f"decafsim train: error: --threads {args.threads} must be >= 1", file=sys.stderr)
            return 2
        from ..learning import set_torch_threads

        set_torch_threads(args.threads)
    quiet = getattr(args, "quiet", False)
    result = train(args.data, args.out, config, progress=not quiet, plot=not args.no_plot,
                   log=None if quiet else print, device=args.device)
    if not quiet:
        last = result.history[-1]
        print(f"{args.network}: {len(result.history)} epochs, train loss {last['train_loss']:.4g}"
              + (f", validation loss {last['val_loss']:.4g}" if last["val_loss"] is not None else "")
              + f"; wrote {result.checkpoint}, {result.best}, {result.metrics_path}")
    return 0
