"""Run a few frames of one head with the persistent Jacobi kernel, for a profiler to attach to.

    ncu --kernel-name regex:solve_frame --launch-skip 3 --launch-count 1 --section WarpStateStats \\
        --section SchedulerStats python3 benchmarks/gpu/profile_persistent.py --mesh head.npz

``--method`` takes bench_solver.py's specs (default ``jacobi_persistent``); ``--variant stretch_bend``
drops the hand and tracking; ``--lineinfo`` compiles with source line information, for ncu's
per-instruction stall samples (``--section SourceCounters``, ``benchmarks/gpu/device_profile.sh``).
"""

import argparse
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), os.pardir))
import warp as wp  # noqa: E402

from bench_solver import DecafCase, load_inputs  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mesh", required=True)
    ap.add_argument("--method", default="jacobi_persistent")
    ap.add_argument("--variant", default="full", choices=("full", "stretch_bend", "tracking"))
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--lineinfo", action="store_true")
    a = ap.parse_args(argv)
    if a.lineinfo:
        wp.config.lineinfo = True
    case = DecafCase(load_inputs(a.mesh), scenes=1, device="cuda:0", substeps=10, iterations=10, fps=50.0,
                     method=a.method, variant=a.variant)
    for _ in range(a.frames):
        case._step()
    wp.synchronize()
    s = case.solver
    grid, regs = (s._gather_shared[:2] if s._gather_kind == "shared" else (s._grid, s._gather_regs))
    print(f"{a.frames} frames of {a.method} ({a.variant}): {s._gather_kind} kernel, grid {grid}, register cap {regs}")


if __name__ == "__main__":
    main()
