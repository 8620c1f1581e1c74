"""The result tables of benchmarks/README.md and docs/, generated from benchmarks/results/*.json.

A Markdown file marks where a table goes::

    <!-- tables:begin bench_solver -->
    (generated: do not edit)
    <!-- tables:end bench_solver -->

and this script writes the table ``TABLES["bench_solver"]`` makes from the results files between the two
markers, so the numbers in the docs cannot drift from the records. ``NAME:FILTER`` after ``begin`` / ``end``
keeps the results files whose name contains FILTER (``bench_solver:h100``, ``bench_volumetric:cpu``).

    python benchmarks/tables.py           # rewrite the marked regions of benchmarks/README.md and docs/**/*.md
    python benchmarks/tables.py --check   # exit 1 naming each region that differs and each results record
                                          # without its commit, device name or command
    python benchmarks/tables.py --record python benchmarks/bench_grad.py --json benchmarks/results/bench_grad_cpu.json
                                          # run a benchmark, then stamp the JSON files named on its command line
    python benchmarks/tables.py --stamp OUT/x.json --command "..." [--commit C] [--device-name N] [--into FILE]

Standard library only: the GPU runner (benchmarks/gpu/run.sh) stamps with it on a machine with nothing else.
"""

import argparse
import glob
import json
import os
import re
import statistics
import subprocess
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # its helpers, beside it

from table_format import (  # noqa: E402
    DEVICE_ORDER, RESULTS, commit, count, device, load, ms, nothing, num, problems, ratio, records, sci, select, table)
from tables_accuracy import (  # noqa: E402
    ACCURACY_CASES, bench_accuracy, bench_accuracy_volumetric, bench_capture, bench_static, bench_static_blocks,
    bench_static_sweep, capture_paper, probe_capture_start, static_blocks_sweep)

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
MARK = re.compile(r"<!-- tables:begin ([\w-]+)(?::([\w.-]+))? -->\n(.*?)<!-- tables:end \1(?::\2)? -->", re.DOTALL)
BEGIN = re.compile(r"<!-- tables:begin ([^ ]+) -->")


# ---------------------------------------------------------------------------------------------------------------
# the tables

VARIANTS = {"full": "full", "stretch_bend": "stretch + bend", "tracking": "tracking"}


def solver_path(r):
    """The schedule a bench_solver record ran (``decafsim.solvers.Schedule``) and its kernel, from the record's
    ``schedule`` or, for records older than that field, from the case name's kernel spec."""
    spec = re.sub(r"^(head|mesh)_(stretch_bend_|tracking_)?", "", r["case"])
    spec = re.sub(r"_?x\d+$", "", re.sub(r"^(head|mesh)$", "", spec))
    if r.get("warm_start") or spec.endswith("_warm"):  # SolverXPBD(warm_start=True) on the same kernel
        return solver_path({**r, "case": r["case"].replace("_warm", ""), "warm_start": False}) + ", warm-started"
    m = re.fullmatch(r"block(\d+)(?:r(\d+))?(s3|s)?(p)?", spec)
    if m:
        parts = [f"{m.group(1)} threads"] + ([f"<= {m.group(2)} registers"] if m.group(2) else [])
        parts.append({"s3": "positions in shared memory", "s": "positions + masses in shared memory"}.get(
            m.group(3), "global memory"))
        return f"`BLOCK`: {', '.join(parts + (['IEEE math'] if m.group(4) else []))} (`{spec}`)"
    if spec.startswith("jacobi_gather"):
        return f"`PERSISTENT`: {r.get('persistent_lanes')} lanes per vertex (`{spec}`)"
    words = {"": "`SEQUENTIAL`" if device(r) == "CPU" else "`COLOURED`", "colours": "`COLOURED`",
             "jacobi": "`JACOBI`", "jacobi_persistent": "`PERSISTENT`: two grid barriers per iteration"}
    return f"{words.get(spec, spec)}" + (f" (`{spec}`)" if spec and spec not in ("colours", "jacobi") else "")


def by_scenes(pairs):
    """(file, record) pairs by device, then scene count (stable: a file's records keep their order)."""
    return sorted(pairs, key=lambda nr: (DEVICE_ORDER.get(device(nr[1]), 9), device(nr[1]), int(nr[1].get("scenes", 1))))


def bench_solver(res, filt=None):
    rows = []
    for name, r in by_scenes(select(res, "bench_solver_", filt)):
        rows.append([device(r), count(r["scenes"]), solver_path(r), VARIANTS.get(r.get("variant"), r.get("variant")),
                     ms(r["ms_per_frame"]), count(r.get("scene_frames_per_s")), ms(r.get("newton_ms_per_frame")),
                     ratio(r.get("ratio")), sci(r.get("stretch_residual_p99_end")), count(r.get("contact_vertices")),
                     f"`{commit(r)}`", f"`{name[len('bench_solver_'):-5]}`"])
    header = ["device", ">scenes", "path", "constraints", ">ms/frame", ">scene-frames/s", ">Newton ms/frame",
              ">Newton / decafsim", ">residual p99", ">contacts", "commit", "file"]
    return table(header, rows) if rows else nothing("bench_solver")


def solver_paths(res, filt=None):
    """The fastest path per device, scene count and constraint set; a record timed beside Newton before any without."""
    best, rank = {}, lambda r: (num(r.get("newton_ms_per_frame")) is None, r["ms_per_frame"])
    for _, r in select(res, "bench_solver_", filt):  # warm-started: another setting, not another path to the frame
        key = (DEVICE_ORDER.get(device(r), 9), device(r), int(r["scenes"]), r.get("variant"))
        ok = num(r["ms_per_frame"]) is not None and not (r.get("warm_start") or "_warm" in r["case"])
        if ok and (key not in best or rank(r) < rank(best[key])):
            best[key] = r
    order = sorted(best.items(), key=lambda kv: (kv[0][0], kv[0][1], kv[0][2], kv[0][3] != "full"))
    rows = [[k[1], count(k[2]), VARIANTS.get(k[3], k[3]), solver_path(r), ms(r["ms_per_frame"]),
             count(r.get("scene_frames_per_s")), ms(r.get("newton_ms_per_frame")), ratio(r.get("ratio")),
             f"`{commit(r)}`"] for k, r in order]
    header = ["device", ">scenes", "constraints", "fastest path measured", ">ms/frame", ">scene-frames/s",
              ">Newton ms/frame", ">Newton / decafsim", "commit"]
    return table(header, rows) if rows else nothing("bench_solver")


def roofline(res, filt="h100"):
    """Memory bounds of one frame (the bytes an iteration must move, ``roofline.py``) beside the measured
    full-variant frame, for one head and 1,024 heads."""
    rows, seen = [], set()
    for _, r in by_scenes(select(res, "bench_solver_", filt)):
        rl, key = r.get("roofline"), (device(r), r["scenes"])
        if not rl or r.get("variant") != "full" or num(r.get("ratio")) is None:
            continue
        if key in seen or r["scenes"] not in (1, 1024):
            continue
        seen.add(key)
        bw = rl["bandwidth_bytes_per_s"] / 1e12
        for bound in ("streamed", "vertex_once", "state_only"):
            rows.append([device(r), count(r["scenes"]), f"`{bound}` at {bw:.2f} TB/s",
                         f"{rl['bytes_per_iteration'][bound] / r['scenes'] / 1e6:.2f}", ms(rl[bound]["ms_per_frame"]),
                         count(rl[bound]["scene_frames_per_s"])])
        rows.append([device(r), count(r["scenes"]), f"measured: {solver_path(r)}, `{commit(r)}`", "",
                     ms(r["ms_per_frame"]), count(r.get("scene_frames_per_s"))])
        rows.append([device(r), count(r["scenes"]), "measured: Newton SolverXPBD (stretch + bending only)", "",
                     ms(r["newton_ms_per_frame"]), count(r.get("newton_scene_frames_per_s"))])
    header = ["device", ">scenes", "bound", ">MB / iteration / head", ">ms/frame", ">scene-frames/s"]
    return table(header, rows) if rows else nothing("bench_solver roofline")


def _fastest_block(r):
    """'ms (threads)' of the fastest BLOCK block size a bench_volumetric record timed with the hand, or '-'."""
    got = [(v, k[len("volumetric_block_t"):-len("_ms_per_frame")] if "_t" in k[len("volumetric_block"):] else "default")
           for k, v in r.items() if k.startswith("volumetric_block") and k.endswith("_ms_per_frame") and "nohand" not in k]
    return f"{ms(min(got)[0])} ({min(got)[1]})" if got else "-"


def bench_volumetric(res, filt=None):
    rows = [[device(r), count(r.get("scenes", 1)), count(r.get("tets")), r.get("material", ""),
             ms(r.get("volumetric_ms_per_frame")), ms(r.get("volumetric_jacobi_ms_per_frame")),
             ms(r.get("volumetric_persistent_ms_per_frame")), ms(r.get("volumetric_persistent_nohand_ms_per_frame")),
             _fastest_block(r), ms(r.get("surface_ms_per_frame")), ms(r.get("newton_ms_per_frame")),
             ms(r.get("newton_vbd_ms_per_frame")), f"`{commit(r)}`"]
            for _, r in by_scenes(select(res, "bench_volumetric_", filt))]
    header = ["device", ">heads", ">tets", "material", ">volumetric GS ms/frame", ">Jacobi launches", ">persistent",
              ">persistent, no hand", ">block (threads)", ">surface SolverXPBD", ">Newton tet XPBD (no hand)",
              ">Newton VBD (no hand)", "commit"]
    return table(header, rows) if rows else nothing("bench_volumetric")


def _mps(r):
    v = r.get("cuda_mps")
    return "-" if v is None else "yes" if v else "no"


def bench_generate(res, filt=None):
    rows = [[device(r), count(r["workers"]), count(r.get("batch")), count(r.get("episodes")), r.get("cuda_sync") or "-",
             _mps(r), r.get("tmpdir", "-"), count(r.get("frames")), f"{r['frames_per_s']:,.1f}", f"`{commit(r)}`",
             f"`{name[len('bench_generate_'):-5]}`"]
            for name, r in select(res, "bench_generate_", filt) if r.get("case") == "generate"]
    header = ["device", ">workers", ">batch", ">episodes", "CUDA wait", "MPS", "TMPDIR", ">frames",
              ">labelled frames/s", "commit", "file"]
    return table(header, rows) if rows else nothing("bench_generate")


def bench_generate_stages(res, filt=None):
    rows = []
    for _, r in select(res, "bench_generate_", filt):
        if r.get("case") != "stages":
            continue
        per = 1e3 / r["frames"]
        gpu = r.get("gpu_ms_per_frame") or {}
        stages = (ms(r.get(k, float("nan")) * per) for k in ("reference_s", "simulate_s", "label_render_s", "write_s"))
        host = r.get("host_ms_per_frame")  # the host work a GPU worker pays too (bench_generate.py's docstring)
        rows.append([device(r), r.get("head", "surface"), count(r.get("batch")), f"{r['frames_per_s']:,.1f}", *stages,
                     ms(sum(host.values())) if host else "-", ms(gpu.get("solve")), ms(gpu.get("label")),
                     f"`{commit(r)}`"])
    header = ["device", "head", ">batch", ">frames/s, stages in sequence", ">reference ms/frame", ">solve ms/frame",
              ">label + render ms/frame", ">write ms/frame", ">host work ms/frame", ">GPU busy: solve ms/frame",
              ">GPU busy: labels ms/frame", "commit"]
    return table(header, rows) if rows else nothing("bench_generate --stages")


def bench_grad(res, filt=None):
    rows = [[device(r), r["case"], r["method"], count(r.get("vertices")), ms(r["taped_forward_ms"]),
             ms(r["backward_ms"]), ratio(r["backward_over_forward"]), f"`{commit(r)}`"]
            for _, r in select(res, "bench_grad_", filt)]
    header = ["device", "case", "method", ">vertices", ">taped forward ms", ">backward ms", ">backward / forward",
              "commit"]
    return table(header, rows) if rows else nothing("bench_grad")


def bench_cold_start(res, filt=None):
    rows = [[device(r), r["path"].replace("_", " "), f"{r['cold_cache_cost_s']:.1f}", f"{r['to_first_frame_s']:.1f}",
             ", ".join(f"{x:.1f}" for x in r.get("cold_cache_costs_s", [])), f"`{commit(r)}`"]
            for _, r in select(res, "bench_cold_start_", filt)]
    header = ["device", "path", ">cold cache cost s (median)", ">to the first frame, cold s", "each repeat s", "commit"]
    return table(header, rows) if rows else nothing("bench_cold_start")


def _check_solver(r):
    diffs = {k: v for k, v in r.items() if k.startswith("cpu_vs_cuda_") and num(v) is not None}
    nondet = sorted(k[len("cuda_deterministic_"):].replace("jacobi_None", "the Jacobi launches (float atomics)")
                    for k, v in r.items() if k.startswith("cuda_deterministic_") and not v)
    nan = [v for k, v in r.items() if k.startswith("nan_")]
    grads = [max(v) for k, v in r.items() if k.startswith("grad_cpu_vs_cuda_rel") and isinstance(v, list) and v]
    text = f"{len(diffs)} CUDA-vs-CPU comparisons within {max(diffs.values()):.1e} m" if diffs else "no comparisons"
    text += "; bitwise repeatable on CUDA" + (f" but {', '.join(nondet)}" if nondet else "")
    cap = [r[k] for k in ("cuda_capture_vs_eager_max_m", "cuda_capture_vs_eager_persistent_max_m") if k in r]
    if cap:
        text += f"; capture vs eager {sci(max(cap))} m"
    if nan:
        text += f"; NaN injection raises SolverError {sum(v == 'ok' for v in nan)}/{len(nan)}"
    if grads:
        text += f"; Tape gradients within {max(grads):.1e} (relative)"
    return text


def _check_volumetric(r):
    paths = "; ".join(f"{k} {v['max_abs_diff_m']:.1e} m" for k, v in r.get("paths", {}).items())
    g = r.get("grad", {})
    persistent = ""
    if "batch_vs_alone_persistent_m" in r:
        persistent = (f" (persistent: {sci(r['batch_vs_alone_persistent_m'])} m, "
                      f"{sci(r.get('capture_vs_eager_persistent_m'))} m)")
    return (f"CUDA vs CPU: {paths}; batch vs alone {sci(r.get('batch_vs_alone_m'))} m, capture vs eager "
            f"{sci(r.get('capture_vs_eager_m'))} m{persistent}; Tape gradients d loss / d E {sci(g.get('dE_rel_diff'))}, "
            f"d loss / d translation {sci(g.get('dtranslation_rel_diff'))} (relative)")


def _check_labels(r):
    one = {k[len("cuda_1_vs_cuda_all_"):]: v["differing"] for k, v in r.items() if k.startswith("cuda_1_vs_cuda_all_")}
    cpu = {k[len("cpu_vs_cuda_all_"):]: v for k, v in r.items() if k.startswith("cpu_vs_cuda_all_")}
    differ = ", ".join(f"{k} {n:,}" for k, n in one.items() if n) or "none"
    equal = ", ".join(k for k, v in cpu.items() if not v["differing"])
    sd = max((v["max"] for k, v in cpu.items() if "signed_distance" in k), default=float("nan"))
    return (f"{r.get('frames')} frames, 1 frame slot vs all: values differing {differ}; CPU vs CUDA equal: {equal}; "
            f"signed distances within {sd:.1e} m")


def _consistency(r):
    return (f"{r['frames']} frames of one head, coloured GS on CUDA vs the CPU sequential kernel: "
            f"{r['max_abs_diff_m']:.1e} m for a largest displacement of {r['max_displacement_m'] * 1e3:.1f} mm")


def _demo(r):
    return (f"`decafsim demo --device {str(r.get('device', 'cuda')).split(':')[0]}`: {r['frames']} frames, largest displacement "
            f"{r['max_displacement_mm']:.2f} mm, penetration {r['max_penetration_before_mm']:.2f} -> "
            f"{r['max_penetration_after_mm']:.3f} mm, "
            f"{r['ms_per_frame']:.3g} ms/frame (eager, with host work: not a speed number)")


def _check_static(r):
    c = r["coulomb"]
    press = "; ".join(f"press from rest, friction {p['friction']:g}: {sci(p['max_node_difference_m'])} m, converged "
                      f"{'/'.join('yes' if p['converged'][k] else 'no' for k in ('gpu', 'cpu'))} (CUDA/CPU)"
                      for p in r["press"])
    text = (f"SolverStatic on CUDA: stick {c['stick']['moved_fraction']:.3f} of the sphere's move, slide T/N "
            f"{c['slide']['tangential_over_normal']:.4f} (mu 0.5); {press}")
    rows = r.get("implicit", [])
    for im in [rows] if isinstance(rows, dict) else rows:  # a dict: the frictionless row alone
        text += (f"; SolverImplicit through the cycle ({im['frames']} frames, friction {im.get('friction', 0.0):g}): "
                 f"{sci(im['max_node_difference_m'])} m, steps converged {im['converged']['gpu']}/{im['frames']} "
                 f"CUDA, {im['converged']['cpu']}/{im['frames']} CPU")
    return text


CHECKS = (("check_solver_", _check_solver), ("check_volumetric_", _check_volumetric), ("check_labels_", _check_labels),
          ("consistency_cpu_cuda_", _consistency), ("demo_", _demo), ("check_static_", _check_static))


def checks(res, filt=None):
    rows = []
    for prefix, fn in CHECKS:
        rows += [[f"`{name}`", device(r), fn(r), f"`{commit(r)}`"] for name, r in select(res, prefix, filt)]
    return table(["file", "device", "result", "commit"], rows) if rows else nothing("check")


def barrier_probe(res, filt=None):
    rows = []
    for _, r in select(res, "barrier_probe_", filt):
        cell = {(x["blocks"], x["threads"], x["variant"], x["work"]): x["us_per_barrier"] for x in r["rows"]}
        for b, t, v in sorted({k[:3] for k in cell}):
            rows.append([device(r), count(b), count(t), v, f"{cell.get((b, t, v, 0), float('nan')):.2f}",
                         f"{cell.get((b, t, v, 1), float('nan')):.2f}", f"`{commit(r)}`"])
    header = ["device", ">blocks", ">threads", "barrier", ">us per barrier", ">with a dependent load per thread",
              "commit"]
    return table(header, rows) if rows else nothing("barrier_probe")


def kernel_attributes(res, filt=None):
    rows = [[device(r), "none" if x["cap"] is None else count(x["cap"]), count(x["registers"]),
             count(x["max_threads_per_block"]), count(x["local_bytes"]), f"`{commit(r)}`"]
            for _, r in select(res, "kernel_attributes_", filt) for x in r["rows"]]
    header = ["device", ">register cap", ">registers", ">largest block it launches", ">local bytes", "commit"]
    return table(header, rows) if rows else nothing("kernel_attributes")


def phase_profile(res, filt=None):
    rows = []
    for _, r in select(res, "phase_profile_", filt):
        phases, cyc, it = r["phases"], r["block_max_cycles"], r["iterations"]
        mean = [statistics.fmean(b[k] for b in cyc) for k in range(len(phases))]
        frame = statistics.median(b[phases.index("frame")] for b in cyc)
        shown = ("element", "gather", "tracking", "contact", "barrier")
        per_iteration = (count(mean[phases.index(p)] / it) for p in shown)
        rows.append([device(r), r.get("schedule") or r.get("method", ""), VARIANTS.get(r["variant"], r["variant"]),
                     ms(r["ms_per_frame"]),
                     *per_iteration, count(frame), f"{r['effective_ghz']:.2f}", f"`{commit(r)}`"])
    header = ["device", "schedule / method", "constraints", ">ms/frame", ">element", ">gather", ">tracking", ">contact",
              ">store + barrier", ">frame cycles (median block)", ">GHz", "commit"]
    return table(header, rows) if rows else nothing("phase_profile")


def probe_volumetric_rest(res, filt=None):
    cells, subs = {}, set()
    for _, r in select(res, "probe_volumetric_rest_", filt):
        key = (r["material"], r["method"])
        lo, hi = f"{r['min_mm']:.3f}", f"{r['max_mm']:.3f}"
        cells.setdefault(key, {})[r["substeps"]] = lo if lo == hi else f"{lo}-{hi}"
        subs.add(r["substeps"])
    subs = sorted(subs)
    rows = [[f"{m}, {meth.replace('_', '-')}", *(c.get(s, "-") for s in subs)] for (m, meth), c in cells.items()]
    header = ["material, method", *(f">{s} substeps" for s in subs)]
    return table(header, rows) if rows else nothing("probe_volumetric_rest")


def _first(res, prefix, key, pick=max, where=lambda r: True):
    vals = [(num(r.get(key)), name) for name, r in select(res, prefix) if where(r) and num(r.get(key)) is not None]
    return pick(vals) if vals else (None, None)


def targets(res, filt=None):
    rows = []

    def row(target, value, name, text, ok):
        if value is not None:
            rows.append([target, text, f"`{name}`", "**yes**" if ok else "no"])

    v, n = _first(res, "bench_solver_cpu", "ratio", min)
    row("CPU: >= 3x Newton's frame rate, same problem and settings", v, n, f"{ratio(v)} (worst variant)",
        v is not None and v >= 3)
    cpu = res.get("demo_cpu.json")
    for name, r in select(res, "demo_cuda_"):
        if cpu is not None and device(r) == "H100":
            x, gap = cpu["ms_per_frame"] / r["ms_per_frame"], abs(cpu["max_displacement_mm"] - r["max_displacement_mm"])
            row("H100: `decafsim demo --device cuda` >= 10x the 2-core CPU's demo per frame, peak within 0.1 mm", x, name,
                f"{ratio(x)} ({r['ms_per_frame']:.3g} vs {cpu['ms_per_frame']:.3g} ms/frame), peaks {gap:.3f} mm apart "
                f"(`demo_cpu.json`)", x >= 10 and gap <= 0.1)
    v, n = _first(res, "bench_solver_h100_x1.", "frames_per_s", where=lambda r: r.get("variant") == "full")
    row("H100: one head >= 3,000 frames/s with collision + tracking", v, n, f"{count(v)} frames/s",
        v is not None and v >= 3000)
    v, n = _first(res, "bench_solver_h100_x1024", "ratio")
    row("H100: 1,024 heads >= 4x Newton's throughput", v, n, ratio(v), v is not None and v >= 4)
    v, n = _first(res, "bench_grad_cpu", "backward_over_forward")
    row("CPU: backward <= 3x the taped forward", v, n, f"{ratio(v)} (worst case)", v is not None and v <= 3)
    v, n = _first(res, "bench_cold_start_cpu", "cold_cache_cost_s")
    row("CPU: a cold kernel cache costs <= 10 s before the first frame", v, n, f"{v:.1f} s (worst path)" if v else "",
        v is not None and v <= 10)
    surface = lambda r: r.get("head", "surface") == "surface"
    v, n = _first(res, "bench_generate_cpu", "frames_per_s", where=lambda r: r.get("workers") == 2 and surface(r))
    row("CPU: >= 10 labelled frames/s with 2 workers", v, n, f"{v:,.1f} frames/s" if v else "",
        v is not None and v >= 10)
    v, n = _first(res, "bench_generate_h100_w16_mps-auto", "frames_per_s", min, where=surface)
    row("H100: >= 1,000 labelled frames/s (generate's defaults, 16 workers; slowest run)", v, n,
        f"{v:,.1f} frames/s" if v else "", v is not None and v >= 1000)
    for setting, record in (("implicit", "bench_accuracy_cpu"), ("static", "bench_accuracy_cpu"),
                            ("10x10:warm", "bench_accuracy_warm_cpu"),
                            ("10x10:jacobi_warm", "bench_accuracy_jacobi_warm_cpu")):
        recs = [(name, r) for name, r in select(res, record) if r.get("setting") == setting
                and r.get("case") in ACCURACY_CASES]
        if recs:
            name, worst = max(recs, key=lambda nr: nr[1]["max_error_pct"])
            row(f"CPU: `{setting}` at rest within 1 % of the float64 minimiser on every case (stiffest head too)",
                worst["max_error_pct"], name, f"{worst['max_error_pct']:.3g} % (worst: {worst['case']})",
                worst["max_error_pct"] <= 1.0)
    fits = {}
    for name, r in select(res, "bench_capture_"):
        if r.get("case") == "fit":
            fits.setdefault(name, []).append(r)
    for name, recs in fits.items():
        worst = max(recs, key=lambda x: x["fit_s_per_frame"])
        if device(worst) == "CPU":
            row("CPU: the paper preset's fit <= 1 s per frame (slowest row)", worst["fit_s_per_frame"], name,
                f"{worst['fit_s_per_frame']:.3g} s/frame (`{worst['row']}`)", worst["fit_s_per_frame"] <= 1.0)
        else:
            fps = 1.0 / worst["fit_s_per_frame"]
            row(f"{device(worst)}: the paper preset's fit >= 20 frames/s with `--device cuda` (slowest row)", fps, name,
                f"{fps:.3g} frames/s (`{worst['row']}`)", fps >= 20)
    for name, r in select(res, "capture_paper_"):
        rows_by = {x["row"]: x for x in r.get("rows", [])}
        ours, dev = rows_by.get("ours"), device(r)
        if ours is None:
            continue
        for key, label, bound, below in (("pve_mm", "PVE", 11.9, True), ("pve_rel_mm", "PVE†", 9.65, True),
                                         ("f_score_pct", "F-Score", 89.6, False),
                                         ("defe_plus_mm", "+DefE", 2.28, True)):
            v = ours.get(key)
            unit = "%" if key.endswith("pct") else "mm"
            ok = v is not None and (v <= bound if below else v >= bound)
            row(f"paper preset ({dev}): `ours` {label} {'<=' if below else '>='} {bound:g} {unit} (paper Tables 2, 3)",
                v, name, f"{v:.3g} {unit}" if v is not None else "", ok)
        slow = max((x for x in r["rows"] if x.get("fit_s_per_frame")), key=lambda x: x["fit_s_per_frame"])
        fps = 1.0 / slow["fit_s_per_frame"]
        row(f"{dev}: the paper preset's fits >= 20 frames/s (table.json, slowest row)", fps, name,
            f"{fps:.3g} frames/s (`{slow['row']}`)", fps >= 20)
    for name, r in select(res, "bench_static_"):
        if static_blocks_sweep(name) or name.endswith("_sweep.json"):  # sweeps; older records kept for their fractions
            continue
        one = next((run for run in r.get("runs", []) if run["scenes"] == 1), None)
        if one is None:
            continue
        limit = 200.0 if device(r) == "CPU" else 2.0
        fric = f", hand friction {r.get('friction', 0.0):g}"
        row(f"{device(r)}: one default-head press from rest <= {limit:g} ms, converged{fric}", one["press_ms_best"],
            name, f"{one['press_ms_best']:.1f} ms, {'converged' if one.get('press_converged') else 'not converged'}",
            one["press_ms_best"] <= limit and bool(one.get("press_converged")))
        batch = next((run for run in r.get("runs", []) if run["scenes"] == 1024), None)
        if batch is not None and device(r) != "CPU":
            gain = batch["per_head_speedup_press"]
            row(f"{device(r)}: 1,024 heads' press >= 10x faster per head than one head's{fric}", gain, name,
                f"{gain:.3g}x ({batch['press_ms_per_head']:.3g} against {one['press_ms_best']:.3g} ms)", gain >= 10)
    return table(["target", "measured", "file", "met"], rows) if rows else nothing("target")


def results_index(res, filt=None):
    rows = []
    for name, doc in res.items():
        if filt and filt not in name:
            continue
        recs = records(doc)
        cmds = list(dict.fromkeys(str(r.get("command", "")) for r in recs))
        devs = ", ".join(dict.fromkeys(str(r.get("device_name", "")) for r in recs))
        rec = " (reconstructed)" if any(r.get("reconstructed") for r in recs) else ""
        rows.append([f"`{name}`", devs, ", ".join(dict.fromkeys(f"`{commit(r)}`" for r in recs)), count(len(recs)),
                     "<br>".join(f"`{c}`" for c in cmds) + rec])
    return table(["file", "device", "commit", ">records", "command"], rows) if rows else nothing("")


TABLES = {
    "bench_capture": bench_capture, "capture_paper": capture_paper, "probe_capture_start": probe_capture_start,
    "bench_accuracy": bench_accuracy, "bench_static": bench_static,
    "bench_static_sweep": bench_static_sweep, "bench_static_blocks": bench_static_blocks,
    "bench_accuracy_volumetric": bench_accuracy_volumetric,
    "results": results_index, "bench_solver": bench_solver, "solver_paths": solver_paths, "roofline": roofline,
    "bench_volumetric": bench_volumetric, "bench_generate": bench_generate,
    "bench_generate_stages": bench_generate_stages, "bench_grad": bench_grad, "bench_cold_start": bench_cold_start,
    "checks": checks, "barrier_probe": barrier_probe, "kernel_attributes": kernel_attributes,
    "phase_profile": phase_profile, "probe_volumetric_rest": probe_volumetric_rest, "targets": targets,
}
"""Region name -> generator(results, filt=None) -> Markdown lines."""


# ---------------------------------------------------------------------------------------------------------------
# marked regions

def render(text, res, path="<text>"):
    """``text`` with every marked region regenerated, and [(region, differs)] in file order."""
    regions = []
    for m in BEGIN.finditer(text):
        name = m.group(1).split(":")[0]
        if name not in TABLES:
            raise SystemExit(f"{path}: unknown table region {m.group(1)!r} (known: {', '.join(sorted(TABLES))})")
    if len(BEGIN.findall(text)) != len(MARK.findall(text)):
        raise SystemExit(f"{path}: a '<!-- tables:begin NAME -->' without its '<!-- tables:end NAME -->'")

    def one(m):
        name, filt, old = m.group(1), m.group(2), m.group(3)
        kwargs = {"filt": filt} if filt else {}
        new = "\n".join(TABLES[name](res, **kwargs)) + "\n"
        regions.append((f"{name}:{filt}" if filt else name, new != old))
        tag = f"{name}:{filt}" if filt else name
        return f"<!-- tables:begin {tag} -->\n{new}<!-- tables:end {tag} -->"

    return MARK.sub(one, text), regions


def markdown_files(root=ROOT):
    """benchmarks/README.md and every Markdown file under docs/ that has a marked region."""
    paths = [os.path.join(root, "benchmarks", "README.md")]
    paths += sorted(glob.glob(os.path.join(root, "docs", "**", "*.md"), recursive=True))
    out = []
    for p in paths:
        if os.path.isfile(p):
            with open(p) as f:
                if "<!-- tables:begin " in f.read():
                    out.append(p)
    return out


def update(paths, res, check=False, out=sys.stdout):
    """Rewrite (or with ``check`` only compare) the marked regions of ``paths``; returns the differing regions."""
    stale = []
    for path in paths:
        with open(path) as f:
            text = f.read()
        new, regions = render(text, res, path)
        rel = os.path.relpath(path, ROOT) if path.startswith(ROOT) else path
        stale += [f"{rel}: region {name}" for name, differs in regions if differs]
        if not check and new != text:
            with open(path, "w") as f:
                f.write(new)
            print(f"wrote {rel} ({sum(d for _, d in regions)} of {len(regions)} regions changed)", file=out)
    return stale


# ---------------------------------------------------------------------------------------------------------------
# stamping records with what made them

def stamp(doc, *, command, commit=None, device_name=None):
    """Add ``command``, ``commit`` and ``device_name`` to every record of ``doc`` that lacks them (a wrapper with
    ``records`` gets them once, at the top); a CPU record without a device name gets "CPU"."""
    targets = [doc] if isinstance(doc, dict) and isinstance(doc.get("records"), list) else records(doc)
    for r in targets:
        r.setdefault("command", command)
        if commit and not (r.get("commit") or r.get("decafsim_commit")):
            r["commit"] = commit
        inner = records(r) if r is doc else [r]
        if not all(x.get("device_name") for x in inner):
            devices = {str(x.get("device", "")) for x in inner}
            name = device_name or next((d for d in devices if "NVIDIA" in d), None)  # check_*.py name it "device"
            if not name and all(d.startswith("cpu") for d in devices):
                name = "CPU"
            if name:
                r["device_name"] = name
    return doc


def _git_commit():
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip() or None
    except (OSError, subprocess.CalledProcessError):
        return None


def stamp_files(paths, *, command, commit=None, device_name=None, into=None):
    """Stamp each JSON file in place, or with ``into`` append its records to that file (list or wrapper)."""
    for path in paths:
        with open(path) as f:
            doc = stamp(json.load(f), command=command, commit=commit, device_name=device_name)
        target, write = path, doc
        if into and os.path.abspath(into) != os.path.abspath(path) and os.path.isfile(into):
            with open(into) as f:
                write = json.load(f)
            if isinstance(write, list):
                write.extend(records(doc) if not isinstance(doc, list) else doc)
            elif isinstance(write, dict) and isinstance(write.get("records"), list):
                write["records"].extend(doc.get("records", []) if isinstance(doc, dict) else doc)
            else:
                raise SystemExit(f"{into}: cannot append records to a single-record file")
            target = into
        elif into:
            target = into
        with open(target, "w") as f:
            json.dump(write, f, indent=1)
            f.write("\n")
        if target != path:
            os.remove(path)


def record(argv, *, commit=None, device_name=None):
    """Run ``argv``, then stamp the JSON files named on it that the run wrote; returns its exit status."""
    before = {a: os.path.getmtime(a) for a in argv if a.endswith(".json") and os.path.isfile(a)}
    rc = subprocess.call(argv)
    wrote = [a for a in dict.fromkeys(argv) if a.endswith(".json") and os.path.isfile(a)
             and os.path.getmtime(a) != before.get(a)]
    if wrote:
        if device_name is None and not any("cuda" in a for a in argv):
            device_name = "CPU"  # only where a record has no device name of its own
        stamp_files(wrote, command=" ".join(argv), commit=commit or _git_commit(), device_name=device_name)
        print(f"stamped {', '.join(wrote)}")
    return rc


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="*", help="Markdown files (default: benchmarks/README.md and docs/**/*.md)")
    ap.add_argument("--results", default=RESULTS, help="the results folder (default: benchmarks/results)")
    ap.add_argument("--check", action="store_true", help="compare only; exit 1 naming what differs")
    ap.add_argument("--stamp", nargs="+", metavar="JSON", help="add command / commit / device name to these files")
    ap.add_argument("--record", nargs=argparse.REMAINDER, metavar="COMMAND",
                    help="run COMMAND, then stamp the JSON files named on it")
    ap.add_argument("--command", help="with --stamp: the command that wrote the files")
    ap.add_argument("--commit", help="with --stamp / --record: the decafsim commit measured (default: git HEAD)")
    ap.add_argument("--device-name", help="with --stamp / --record: the device's name (e.g. NVIDIA H100 80GB HBM3)")
    ap.add_argument("--into", help="with --stamp: append the records to this results file instead")
    args = ap.parse_args(argv)
    if args.record:
        return record(args.record, commit=args.commit, device_name=args.device_name)
    if args.stamp:
        if not args.command:
            ap.error("--stamp needs --command")
        stamp_files(args.stamp, command=args.command, commit=args.commit, device_name=args.device_name, into=args.into)
        return 0
    res = load(args.results)
    paths = args.files or markdown_files()
    stale = update(paths, res, check=args.check)
    if not args.check:
        return 0
    bad = stale + problems(res)
    for line in bad:
        print(f"{line} differs from the results: run python benchmarks/tables.py" if " region " in line else line)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
