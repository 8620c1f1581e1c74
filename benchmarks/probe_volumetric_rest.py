"""Rest stability of SolverVolumetric's materials: a tissue block left under gravity alone.

Not a speed benchmark: it measures where each material and tet schedule holds still. The
block of benchmarks/gpu/check_volumetric.py (40 x 30 x 12 mm, 864 tets of 5 mm cells,
E 4-12 kPa, nu 0.45, on a rigid base) starts at rest under gravity, no hand, and runs
``--frames`` frames at 50 fps. Per material x schedule (coloured: Gauss-Seidel colour launches; jacobi) x
substeps: the largest node
displacement [mm] over the last ``--tail`` frames, min and max. A step that holds still
settles at the static sag (~0.1 mm, rho g H^2 / (2 E)) with min = max; one past the stable
Neo-Hookean's step limit (docs/volumetric.md) jitters by up to millimetres.

    python benchmarks/probe_volumetric_rest.py --json benchmarks/results/probe_volumetric_rest_cpu.json
    python benchmarks/probe_volumetric_rest.py --substeps 5,20 --materials neohookean
"""

import argparse
import json
import os
import platform
import sys

import numpy as np
import warp as wp

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
from shapes import CHECK_BLOCK_YOUNGS, check_block  # noqa: E402  (tests/shapes.py)

from decafsim.solvers import SolverVolumetric  # noqa: E402
from decafsim.sim.volumetric import VolumetricBuilder, VolumetricHead  # noqa: E402

DT = 0.02  # 50 fps [s]


def block_head():
    """tests/shapes.check_block as a VolumetricHead: nodes [N, 3] m, and the head."""
    P, T, base, top, stiffness = check_block()
    head = VolumetricHead.from_tets(P, T, kinematic=base, skin_V=P[top], skin_F=np.zeros((0, 3), np.int64),
                                    youngs_modulus=CHECK_BLOCK_YOUNGS, tet_stiffness=stiffness)
    return P, head


def rest_run(P, head, *, material, schedule, substeps, iterations, frames, damping, tail):
    """Largest node displacement [m] of each of the last ``tail`` frames, and the schedule's method."""
    b = VolumetricBuilder(gravity=(0.0, 0.0, -9.81))
    b.add_head(head)
    m = b.finalize("cpu")
    sa, sb, c = m.state(), m.state(), m.control()
    solver = SolverVolumetric(m, substeps=substeps, iterations=iterations, schedule=schedule, material=material,
                              damping=damping)
    out = []
    for _ in range(frames):
        solver.step(sa, sb, c, DT)
        sa, sb = sb, sa
        out.append(float(np.linalg.norm(sa.q.numpy() - P, axis=1).max()))
    return out[-tail:], solver.method


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--materials", default="corotated,neohookean")
    ap.add_argument("--schedules", default="coloured,jacobi", help="comma list of SolverVolumetric's schedules")
    ap.add_argument("--substeps", default="5,10,20")
    ap.add_argument("--iterations", type=int, default=10)
    ap.add_argument("--frames", type=int, default=25)
    ap.add_argument("--tail", type=int, default=10)
    ap.add_argument("--damping", type=float, default=0.0)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    P, head = block_head()
    records = []
    for material in a.materials.split(","):
        for schedule in a.schedules.split(","):
            for n in (int(s) for s in a.substeps.split(",")):
                d, method = rest_run(P, head, material=material, schedule=schedule, substeps=n, iterations=a.iterations,
                             frames=a.frames, damping=a.damping, tail=a.tail)
                r = {"material": material, "schedule": schedule, "method": method, "substeps": n, "iterations": a.iterations,
                     "frames": a.frames, "damping": a.damping, "min_mm": 1e3 * min(d), "max_mm": 1e3 * max(d)}
                records.append(r)
                print(f"{material:>10} {schedule:>12} {n:>3} substeps x {a.iterations}: largest node displacement "
                      f"{r['min_mm']:.3f}-{r['max_mm']:.3f} mm over the last {a.tail} of {a.frames} frames", flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"host": platform.processor() or platform.machine(), "warp": wp.config.version,
                       "records": records}, f, indent=1)


if __name__ == "__main__":
    main()
