"""Labelled frames per second against worker processes, one line per group of bench_generate results files.

    python benchmarks/plot_generate.py \
        --group "time-sliced, spin-waits" benchmarks/results/bench_generate_h100_w16_mps-off_spin.json \
        --group "MPS, blocking waits (the defaults)" benchmarks/results/bench_generate_h100_w*_mps-auto_blocking.json \
        --target 1000 --out workers.png

Reads the ``generate`` records ``bench_generate.py --json`` writes (the ``stages`` records are skipped);
a record counts the workers that had a batch of episodes (``min(workers, ceil(episodes / batch))``);
several records with the same count are drawn as points and their mean joined by the line.
"""

import argparse
import json


def points(paths):
    """[(workers, frames per second)] of the generate records in ``paths``, sorted by workers."""
    out = []
    for path in paths:
        with open(path) as f:
            doc = json.load(f)
        for r in doc["records"] if isinstance(doc, dict) else doc:
            if r.get("case") == "generate":  # workers beyond the episode batches had nothing to do
                jobs = -(-int(r["episodes"]) // int(r.get("batch", 1)))
                out.append((min(int(r["workers"]), jobs), float(r["frames_per_s"])))
    return sorted(out)


def plot(groups, out, *, target=None, title=None):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.0, 4.2))
    for (label, pts), color in zip(groups, ("#8c8c8c", "#4c72b0", "#dd8452", "#55a868")):
        if not pts:
            raise SystemExit(f"group {label!r}: no generate records")
        ws = sorted({w for w, _ in pts})
        mean = [sum(v for w2, v in pts if w2 == w) / sum(1 for w2, _ in pts if w2 == w) for w in ws]
        ax.plot(ws, mean, "-", color=color, label=label)
        ax.plot([w for w, _ in pts], [v for _, v in pts], "o", color=color, ms=4)
        ax.annotate(f"{mean[-1]:.0f}", (ws[-1], mean[-1]), textcoords="offset points", xytext=(4, 4), fontsize=8, color=color)
    if target:
        ax.axhline(target, color="#c44e52", ls="--", lw=1.2, label=f"target {target:g} frames/s")
    ax.set_xlabel("worker processes sharing the GPU (each with a batch of episodes)")
    ax.set_ylabel("labelled frames per second")
    ax.set_ylim(bottom=0)
    ax.set_xlim(0, max(w for _, pts in groups for w, _ in pts) + 1.5)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title(title or "bench_generate: simulate + render + label + write, 224 px, 10 x 10", fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--group", nargs="+", action="append", required=True, metavar=("LABEL", "FILE"),
                    help="a line: its label, then its results files")
    ap.add_argument("--target", type=float, default=None)
    ap.add_argument("--title", default=None)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    groups = []
    for g in args.group:
        if len(g) < 2:
            raise SystemExit(f"--group {g}: a label and at least one file")
        groups.append((g[0], points(g[1:])))
    plot(groups, args.out, target=args.target, title=args.title)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
