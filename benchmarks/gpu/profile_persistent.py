"""Run a few frames of one head with the persistent Jacobi kernel, for a profiler to attach to.

    ncu --kernel-name regex:solve_frame --launch-skip 3 --launch-count 1 --section WarpStateStats \\
        --section SchedulerStats python3 benchmarks/gpu/profile_persistent.py --mesh head.npz

``--schedule`` takes a ``decafsim.solvers.Schedule`` name (default ``persistent``); ``--variant stretch_bend``
drops the hand and tracking; ``--lineinfo`` compiles with source line information, for ncu's
per-instruction stall samples (``--section SourceCounters``, ``benchmarks/gpu/run.sh STAGE OUT profile``).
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
    ap.add_argument("--schedule", default="persistent")
    ap.add_argument("--variant", default="full", choices=("full", "stretch_bend", "tracking"))
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--lineinfo", action="store_true")
    a = ap.parse_args(argv)
    if a.lineinfo:
        wp.config.lineinfo = True
    case = DecafCase(load_inputs(a.mesh), scenes=1, device="cuda:0", substeps=10, iterations=10, fps=50.0,
                     schedule=a.schedule, variant=a.variant)
    for _ in range(a.frames):
        case._step()
    wp.synchronize()
    s = case.solver
    if s.persistent:
        what = f"grid {s._gather_shared[0]}, register cap {s._gather_shared[1]}, tile {s._gather_shared[2]}"
    else:
        what = f"block_dim {s.block_dim}, register cap {s.block_registers}, shared tile {s.block_shared}"
    print(f"{a.frames} frames of {s.schedule.value} ({a.variant}; {s.schedule_reason}): {what}")


if __name__ == "__main__":
    main()
