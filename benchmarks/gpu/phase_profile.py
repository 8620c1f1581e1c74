"""Where a frame of the shared persistent kernel spends its cycles, block by block (CUDA).

Runs one head (bench_solver.py's case) with the shared kernel compiled with ``profile=True``
(kernels/xpbd_gather_shared.py): every warp sums the SM cycle counter's differences over one frame for
each phase of an iteration (element phase, gather, tracking, hand contact, store + grid barrier),
each substep's start and friction. A block is as slow as its slowest warp; the grid barrier makes
every block wait for the slowest block, so the table names the blocks that set the pace and what they
hold (vertices in the hand's box, near a capsule's cull sphere).

    python3 benchmarks/gpu/phase_profile.py --mesh head.npz --variants full,tracking,stretch_bend --json out.json
"""

import argparse
import json
import os
import sys
import traceback

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), os.pardir))
import numpy as np  # noqa: E402
import warp as wp  # noqa: E402

from bench_solver import DecafCase, load_inputs  # noqa: E402

PHASES = ("element", "gather", "tracking", "contact", "barrier", "substep_start", "friction", "frame")


def profiled_frame(case):
    """One frame of ``case`` with the profiling kernel: per-warp cycles [blocks, warps, PHASES]."""
    from decafsim.kernels import xpbd_gather_shared as kgs

    s = case.solver
    if not s.persistent:
        raise SystemExit(f"the solver runs the {s.schedule.value!r} schedule, not the persistent kernel "
                         f"({s.schedule_reason})")
    (blocks, bd), _regs, _tile, _extra = s._gather_shared
    warps = (bd + 31) // 32
    keep_shared, keep_residual = kgs.shared_kernel, s._residual
    s._residual = wp.zeros(blocks * warps * kgs.PROFILE_SLOTS, dtype=float, device=case.device)
    kgs.shared_kernel = lambda *a, **k: keep_shared(*a, profile=True, **k)
    try:
        case._step()
        wp.synchronize_device(case.device)
        cycles = s._residual.numpy().reshape(blocks, warps, kgs.PROFILE_SLOTS)
    finally:
        kgs.shared_kernel, s._residual = keep_shared, keep_residual
    return cycles


def block_contents(case):
    """Per block: vertices, those inside the hand's box, and those also inside a capsule's cull sphere
    (the latest positions and the last substep's capsules: what the next frame starts from)."""
    s, m = case.solver, case.model
    vs = s._gather_shared[3][3].numpy()
    vert = s._gather_shared[3][4].numpy()
    q = case.positions()
    owner = np.repeat(np.arange(len(vs) - 1), np.diff(vs))
    inside = np.zeros(m.vertex_count, bool)
    near = np.zeros(m.vertex_count, bool)
    if m.hand_count:
        lo, hi = s._lo.numpy(), s._hi.numpy()
        for h in range(m.hand_count):
            inside |= np.all((q >= lo[h]) & (q <= hi[h]), axis=1)
        sph = s._capsule_now2.numpy()[0::3][:m.capsule_count]
        d2 = ((q[:, None, :] - sph[None, :, :3]) ** 2).sum(-1)
        near = inside & (d2 < sph[None, :, 3] ** 2).any(1)
    count = lambda mask: np.bincount(owner, weights=mask[vert], minlength=len(vs) - 1).astype(int)  # noqa: E731
    return np.diff(vs), count(inside), count(near)


def report(case, frames, ms_per_frame):
    """Text table and JSON record of one profiled frame (after ``frames`` ordinary ones)."""
    cycles = profiled_frame(case)
    iters = case.solver.substeps * case.solver.iterations
    slowest = cycles.max(axis=1)  # [blocks, phases]: each block as its slowest warp
    n, inside, near = block_contents(case)
    busy = slowest[:, :4].sum(1)  # element + gather + tracking + contact
    order = np.argsort(-busy)
    frame_cycles = float(np.median(slowest[:, 7]))
    ghz = frame_cycles / (ms_per_frame * 1e6) if ms_per_frame else float("nan")
    lines = [f"{case.variant}: {len(n)} blocks, frame {frame_cycles:.0f} cycles (median block), "
             f"{ms_per_frame:.3f} ms per frame timed -> {ghz:.2f} GHz effective; per iteration (cycles, block max over warps):"]
    head = f"  {'':>12}" + "".join(f"{p:>10}" for p in PHASES[:5])
    lines.append(head)
    for label, row in (("mean block", slowest.mean(0)), ("slowest", slowest[order[0]]),
                       ("fastest", slowest[order[-1]])):
        lines.append(f"  {label:>12}" + "".join(f"{row[k] / iters:10.0f}" for k in range(5)))
    lines.append(f"  per substep: start {slowest[:, 5].mean() / case.solver.substeps:.0f}, "
                 f"friction {slowest[:, 6].mean() / case.solver.substeps:.0f} cycles (mean block)")
    lines.append("  slowest blocks (busy = element + gather + tracking + contact per iteration):")
    lines.append(f"  {'block':>6}{'busy':>8}{'contact':>9}{'vertices':>10}{'in box':>8}{'near':>6}")
    for b in order[:8]:
        lines.append(f"  {b:6d}{busy[b] / iters:8.0f}{slowest[b, 3] / iters:9.0f}{n[b]:10d}{inside[b]:8d}{near[b]:6d}")
    text = "\n".join(lines)
    record = {
        "variant": case.variant, "frames_before": frames, "ms_per_frame": ms_per_frame, "iterations": iters,
        "phases": list(PHASES), "effective_ghz": ghz,
        "block_max_cycles": slowest.tolist(), "vertices": n.tolist(), "in_box": inside.tolist(), "near": near.tolist(),
        "device_name": wp.get_device(case.device).name,
    }
    return text, record


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mesh", required=True)
    ap.add_argument("--schedule", default="persistent", help="a decafsim.solvers.Schedule name (auto: the solver's choice)")
    ap.add_argument("--variants", default="full,tracking,stretch_bend")
    ap.add_argument("--frames", type=int, default=20, help="timed frames (graph replays) before the profiled one")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    records = []
    for variant in a.variants.split(","):
        try:
            case = DecafCase(load_inputs(a.mesh), scenes=1, device="cuda:0", substeps=10, iterations=10, fps=50.0,
                             schedule=a.schedule, variant=variant)
            ms = case.run(a.frames)
            text, rec = report(case, a.frames, ms)
        except Exception:  # one variant's failure leaves the others' numbers (a GPU call is costly)
            traceback.print_exc()
            continue
        rec["schedule"] = case.solver.schedule.value
        print(text, flush=True)
        records.append(rec)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(records, f)


if __name__ == "__main__":
    main()
