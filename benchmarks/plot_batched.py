"""Bar chart of batched bench_solver results files: ms per frame per method, Newton's time and 3x Newton.

    python benchmarks/plot_batched.py benchmarks/results/bench_solver_h100_x1024_s6.json \
        benchmarks/results/bench_solver_h100_x1024_s7.json --out benchmarks/results/bench_solver_h100_x1024_s7.png

Reads the records ``bench_solver.py --json`` writes (one list, or several concatenated as in the
sixth session's file, each record possibly tagged with a ``machine``); every record with a Newton
number draws that number as a reference line.
"""

import argparse
import json
import math


def bars(records):
    """[(label, ms per frame, machine)] in file order, and the Newton ms per frame seen (in order)."""
    rows, newton = [], []
    for r in records:
        label = r["case"].replace("head_", "").replace(f"_x{r['scenes']}", "")
        rows.append((label, float(r["ms_per_frame"]), r.get("machine", "")))
        n = r.get("newton_ms_per_frame")
        if n is not None and math.isfinite(float(n)):
            newton.append(float(n))
    return rows, newton


def plot(records, out, *, title=None):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, newton = bars(records)
    if not rows:
        raise SystemExit("no records to plot")
    fig, ax = plt.subplots(figsize=(8.0, 0.45 * len(rows) + 1.6))
    y = list(range(len(rows)))[::-1]
    ax.barh(y, [ms for _, ms, _ in rows], color="#4c72b0")
    for yi, (label, ms, machine) in zip(y, rows):
        ax.text(ms, yi, f" {ms:.1f} ms" + (f"  ({machine.split(' ')[1]})" if machine else ""), va="center", fontsize=8)
    ax.set_yticks(y, [label for label, _, _ in rows], fontsize=8)
    if newton:
        n = sum(newton) / len(newton)
        ax.axvline(n, color="#c44e52", lw=1.5, label=f"Newton {n:.1f} ms (mean of {len(newton)} runs)")
        ax.axvline(n / 3, color="#55a868", lw=1.5, ls="--", label=f"3x Newton: {n / 3:.1f} ms")
        ax.legend(loc="lower right", fontsize=8)
    scenes = records[0]["scenes"]
    ax.set_xlabel(f"ms per frame, {scenes} scenes, {records[0]['substeps']} x {records[0]['iterations']} (lower is faster)")
    ax.set_title(title or f"{records[0]['device_name']}: {records[0]['variant']} variant", fontsize=10)
    ax.set_xlim(0, max(max(ms for _, ms, _ in rows), max(newton, default=0)) * 1.25)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("json", nargs="+", help="results files, their records drawn in order")
    ap.add_argument("--out", required=True)
    ap.add_argument("--title")
    a = ap.parse_args(argv)
    records = []
    for path in a.json:
        with open(path) as f:
            records += json.load(f)
    plot(records, a.out, title=a.title)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
