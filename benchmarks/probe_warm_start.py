"""The warm start's transient against the restart's and the converged dynamics: the tuning sweep's sphere poke.

Not a speed benchmark. The icosphere head of tests/test_tuning.py (``sphere_problem``: a sphere poked 12 mm into its
front over 6 frames, SSD-free uniform s = 0.5, skull-backing tracking) with the front region's stiffness at 0.25, 1
and 4 times the base (three scenes of one model), stepped by SolverXPBD at each setting, its multipliers restarted
every substep (``restart``, the default) or warm-started (``warm``). Per setting: the front region's mean displacement
[mm] at the deepest frame (``front_mean_mm`` of :func:`decafsim.tuning.sweep.run_metrics`) for each stiffness. Many
substeps (``200x20:restart``) approach the dynamics the discrete energy implies.

    python benchmarks/probe_warm_start.py
    python benchmarks/tables.py --record .venv/bin/python benchmarks/probe_warm_start.py \\
        --json benchmarks/results/probe_warm_start_cpu.json
"""

import argparse
import json
import math
import os
import platform
import sys
import time

import numpy as np
import warp as wp

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from probe_warm_contact import parse_warm_setting  # noqa: E402
from test_tuning import sphere_problem  # noqa: E402  (tests/test_tuning.py: the sweep's test problem)

from decafsim.solvers import SolverXPBD, hand_distance  # noqa: E402
from decafsim.tuning import params as tp  # noqa: E402
from decafsim.tuning.sweep import build_model, run_metrics, set_frame, track_weights  # noqa: E402

SETTINGS = ("4x4:restart", "4x4:warm", "40x20:restart", "40x20:warm", "200x20:restart")
FRONT = (0.25, 1.0, 4.0)
"""Factors on the front region's stiffness (tp.LOG_RATIO per unit of s)."""


def run(problem, substeps, iterations, warm):
    """front_mean_mm for each factor of FRONT, the three as scenes of one model."""
    S = np.stack([problem.base_stiffness + problem.regions["front"] * math.log(f) / tp.LOG_RATIO for f in FRONT])
    B, n = S.shape
    model = build_model(problem, B, device="cpu")
    model.vertex_stiffness.assign(S.reshape(-1).astype(np.float32))
    control = model.control()
    control.track_weight.assign(np.concatenate([track_weights(s, problem.track_scale) for s in S]).astype(np.float32))
    solver = SolverXPBD(model, schedule=problem.schedule, substeps=substeps, iterations=iterations,
                        damping=problem.damping, warm_start=warm)
    sa, sb = model.state(), model.state()
    q = np.empty((B, problem.frames, n, 3), np.float32)
    phi_min = np.empty((B, problem.frames))
    pokes = np.zeros(B, int)
    for f in range(problem.frames):
        set_frame(control, problem, f, pokes)
        solver.step(sa, sb, control, problem.dt)
        sa, sb = sb, sa
        qf = sa.q.numpy()
        q[:, f] = qf.reshape(B, n, 3)
        phi_min[:, f] = hand_distance(model, control, qf).reshape(B, n).min(axis=1)
    return [run_metrics(problem, q[b], phi_min[b])["front_mean_mm"] for b in range(B)]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--settings", default=",".join(SETTINGS),
                        help="comma list of SUBSTEPSxITERATIONS:restart|warm (default: %(default)s)")
    parser.add_argument("--json", help="write the records here")
    args = parser.parse_args(argv)
    problem = sphere_problem()
    records = []
    print(f"{'setting':<16} " + " ".join(f"front x{f:<5g}" for f in FRONT) + "   s", flush=True)
    for item in filter(None, (s.strip() for s in args.settings.split(","))):
        S, I, warm, _ = parse_warm_setting(item, schedules=False)
        t0 = time.perf_counter()
        means = run(problem, S, I, warm)
        seconds = time.perf_counter() - t0
        records.append(dict(setting=item, substeps=S, iterations=I, warm_start=warm, front_factors=list(FRONT),
                            front_mean_mm=means, seconds=seconds))
        print(f"{item:<16} " + " ".join(f"{m:>11.3f}" for m in means) + f"   {seconds:.1f}", flush=True)
    if args.json:
        out = dict(benchmark="probe_warm_start", device="cpu", device_name="CPU", host=platform.node(),
                   warp_version=wp.config.version, problem="tests/test_tuning.py sphere_problem", records=records)
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
