"""Solve bench_static's press of one head a few times with SolverStatic on CUDA, for a profiler to attach to.

    ncu --kernel-name regex:solve_newton --launch-skip 2 --launch-count 1 --section WarpStateStats \\
        --section SourceCounters python3 benchmarks/gpu/profile_static.py --mesh head.npz --lineinfo

The press from rest to the cycle's deepest pose in 4 increments with the hand's friction 0.5 (bench_static's
``press_ms`` case); ``--scene-blocks`` as SolverStatic's (default its own choice). ``benchmarks/gpu/run.sh STAGE
OUT profile-static`` runs it under ncu and brings back the per-instruction source page (benchmarks/gpu/ncu_regions.py
sums it per stretch between barriers).
"""

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), os.pardir))
import numpy as np  # noqa: E402
import warp as wp  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mesh", required=True)
    ap.add_argument("--solves", type=int, default=4)
    ap.add_argument("--scene-blocks", type=int, default=None)
    ap.add_argument("--lineinfo", action="store_true")
    a = ap.parse_args(argv)
    if a.lineinfo:
        wp.config.lineinfo = True
    from bench_solver import load_inputs
    from bench_static import _set, build

    from decafsim.solvers import SolverStatic

    model, poses = build(load_inputs(a.mesh), 1, "cuda:0", friction=0.5)
    deepest = int(np.argmax([float(np.abs(p[0] - poses[0][0]).max()) for p in poses]))
    solver = SolverStatic(model, increments=4, friction=True, scene_blocks=a.scene_blocks)
    control, state = model.control(), model.state()
    for _ in range(a.solves):
        wp.copy(state.q, model.rest_q)
        solver.reset()
        _set(control, poses[0])
        _set(control, poses[deepest], teleport=False)
        wp.synchronize()
        t0 = time.perf_counter()
        stats = solver.solve(state, control)
        ms = 1e3 * (time.perf_counter() - t0)
    print(f"{a.solves} presses ({solver.schedule_reason}): the last {ms:.1f} ms, {int(stats.iterations[0])} Newton / "
          f"{int(stats.inner[0])} CG iterations, converged {stats.all_converged}")


if __name__ == "__main__":
    main()
