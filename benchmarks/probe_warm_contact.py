"""How close the skin stays to a moving finger, warm-started and restarted: bench_solver's press cycle on the default head.

Not a speed benchmark. bench_solver.py's full problem (the default head, SSD stiffness, skull-backing tracking, a
two-capsule finger pressed in from 5 mm above the left cheek and then cycled between 4 and 10 mm deep) on the CPU,
stepped by SolverXPBD at each setting for ``--frames`` frames of the cycle after the press-in, its multipliers restarted
every substep (``restart``, the default) or warm-started (``warm``). Per frame: the skin's smallest signed distance to
the finger [mm] (``hand_distance``: 0 is touching, > 0 a gap, < 0 inside it) and the vertices flagged in contact.
Many substeps (``100x20:restart``) approach the dynamics the discrete energy implies, in which the skin touches.

    python benchmarks/probe_warm_contact.py
    python benchmarks/tables.py --record .venv/bin/python benchmarks/probe_warm_contact.py \\
        --json benchmarks/results/probe_warm_contact_cpu.json
"""

import argparse
import json
import os
import platform
import sys
import time

import numpy as np
import warp as wp

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import bench_solver  # noqa: E402  (its problem: default_inputs, DecafCase)

from decafsim.solvers import hand_distance  # noqa: E402

SETTINGS = ("10x10:restart", "10x10:warm", "10x10:restart:jacobi", "10x10:warm:jacobi", "40x20:restart",
            "40x20:warm", "100x20:restart")


def run(inputs, substeps, iterations, warm, schedule, frames):
    """(smallest distance to the finger [mm], vertices flagged in contact) per frame of the cycle."""
    case = bench_solver.DecafCase(inputs, scenes=1, device="cpu", substeps=substeps, iterations=iterations, fps=50.0,
                                  schedule=schedule, warm_start=warm)
    gap, flags = [], []
    for _ in range(frames):
        case._step()
        gap.append(float(hand_distance(case.model, case.ctrl, case.s0.q).min() * 1e3))
        flags.append(int(np.count_nonzero(case.s0.contact.numpy() > 0.0)))
    return gap, flags


def parse_warm_setting(item, *, schedules=True):
    """"10x10:warm:jacobi" -> (10, 10, True, "jacobi"): substeps, iterations, warm start, schedule (default
    "sequential"; ``schedules`` False refuses one). Raises SystemExit naming the format."""
    fmt = "SUBSTEPSxITERATIONS:restart|warm" + ("[:SCHEDULE]" if schedules else "")
    size, _, rest = item.partition(":")
    mode, _, schedule = rest.partition(":")
    try:
        S, I = (int(v) for v in size.lower().split("x"))
    except ValueError:
        raise SystemExit(f"--settings: {item!r} is not {fmt}") from None
    if mode not in ("restart", "warm") or (schedule and not schedules):
        raise SystemExit(f"--settings: {item!r} is not {fmt}")
    return S, I, mode == "warm", schedule or "sequential"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--settings", default=",".join(SETTINGS),
                        help="comma list of SUBSTEPSxITERATIONS:restart|warm[:SCHEDULE] (default: %(default)s)")
    parser.add_argument("--frames", type=int, default=10, help="frames of the cycle after the press-in (10)")
    parser.add_argument("--json", help="write the records here")
    args = parser.parse_args(argv)
    if args.frames < 1:
        raise SystemExit(f"--frames {args.frames} must be >= 1")
    inputs = bench_solver.default_inputs()
    records = []
    print(f"{'setting':<22} smallest distance to the finger per frame [mm] (vertices in contact)", flush=True)
    for item in filter(None, (s.strip() for s in args.settings.split(","))):
        S, I, warm, schedule = parse_warm_setting(item)
        t0 = time.perf_counter()
        gap, flags = run(inputs, S, I, warm, schedule, args.frames)
        records.append(dict(setting=item, substeps=S, iterations=I, warm_start=warm,
                            schedule=schedule, gap_mm=gap, contact_vertices=flags,
                            max_gap_mm=max(gap), min_gap_mm=min(gap), seconds=time.perf_counter() - t0))
        print(f"{item:<22} " + " ".join(f"{g:.3f} ({n})" for g, n in zip(gap, flags)), flush=True)
    if args.json:
        out = dict(benchmark="probe_warm_contact", device="cpu", device_name="CPU", host=platform.node(),
                   warp_version=wp.config.version, problem="benchmarks/bench_solver.py full problem", records=records)
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
