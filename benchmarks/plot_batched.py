"""Bar chart of bench_solver results files: ms per frame per method, Newton's time and 3x Newton
(the batched target) or, with ``--target-ms``, another target line (one head: 0.333 ms = 3,000 frames/s).

    python benchmarks/plot_batched.py benchmarks/results/bench_solver_h200_x1024.json --out x1024.png
    python benchmarks/plot_batched.py benchmarks/results/bench_solver_h200_x1.json --target-ms 0.3333 --out x1.png

Reads the records ``bench_solver.py --json`` writes (one list, or several concatenated, each
record possibly tagged with a ``machine``); every record with a Newton
number draws that number as a reference line.
"""

import argparse
import json
import math


def _label(r):
    """The bar's label: the case name, or for the shared persistent kernel what it ran (layout, where the
    contact read its tables, barrier, lanes), which the case names of different sessions spell differently."""
    if r.get("gather_kind") == "shared" and r.get("shared_layout"):
        what = (f"{r['shared_layout']}, contact {'shared' if r.get('shared_capsules') else 'global'}, "
                f"{'acq/rel' if r.get('acq_rel_barrier') else 'fence'}"
                f"{', per-hand capsules' if r.get('serial_capsules') else ''}, {r['persistent_lanes']} lanes")
        return f"{r['variant']}: {what}"
    return r["case"].replace("head_", "").replace(f"_x{r['scenes']}", "")


def bars(records):
    """[(label, ms per frame, machine)] in file order, and the Newton ms per frame seen (in order)."""
    rows, newton = [], []
    for r in records:
        label = _label(r)
        rows.append((label, float(r["ms_per_frame"]), r.get("machine", "")))
        n = r.get("newton_ms_per_frame")
        if n is not None and math.isfinite(float(n)):
            newton.append(float(n))
    return rows, newton


def plot(records, out, *, title=None, target_ms=None):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, newton = bars(records)
    if not rows:
        raise SystemExit("no records to plot")
    longest = max(len(label) for label, _, _ in rows)
    fig, ax = plt.subplots(figsize=(max(8.0, 5.0 + 0.065 * longest), 0.45 * len(rows) + 1.6))
    y = list(range(len(rows)))[::-1]
    ax.barh(y, [ms for _, ms, _ in rows], color="#4c72b0")
    for yi, (label, ms, machine) in zip(y, rows):
        ax.text(ms, yi, f" {ms:.3g} ms" + (f"  ({machine.split(' ')[1]})" if machine else ""), va="center", fontsize=8)
    ax.set_yticks(y, [label for label, _, _ in rows], fontsize=8)
    if newton:
        n = sum(newton) / len(newton)
        ax.axvline(n, color="#c44e52", lw=1.5, label=f"Newton {n:.3g} ms (mean of {len(newton)} runs)")
        if target_ms is None:
            ax.axvline(n / 3, color="#55a868", lw=1.5, ls="--", label=f"3x Newton: {n / 3:.3g} ms")
    if target_ms is not None:
        ax.axvline(target_ms, color="#55a868", lw=1.5, ls="--",
                   label=f"target {target_ms:.3g} ms ({1e3 / target_ms:,.0f} frames/s)")
    if newton or target_ms is not None:
        ax.legend(loc="lower right", fontsize=8)
    scenes = records[0]["scenes"]
    ax.set_xlabel(f"ms per frame, {scenes} scenes, {records[0]['substeps']} x {records[0]['iterations']} (lower is faster)")
    variants = sorted({r["variant"] for r in records})
    ax.set_title(title or f"{records[0]['device_name']}: {', '.join(variants)}", fontsize=10)
    ax.set_xlim(0, max(max(ms for _, ms, _ in rows), max(newton, default=0)) * 1.25)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("json", nargs="+", help="results files, their records drawn in order")
    ap.add_argument("--out", required=True)
    ap.add_argument("--title")
    ap.add_argument("--target-ms", type=float, help="draw this target [ms per frame] instead of 3x Newton")
    a = ap.parse_args(argv)
    records = []
    for path in a.json:
        with open(path) as f:
            records += json.load(f)
    plot(records, a.out, title=a.title, target_ms=a.target_ms)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
