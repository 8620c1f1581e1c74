"""Seconds from a fresh interpreter to the first simulated frame with an empty Warp kernel cache.

The issue's bound: a cold kernel cache costs at most 10 s before the first frame on the 2-core
CPU. Each path runs in its own interpreter with its own empty ``WARP_CACHE_PATH`` (decafsim's
asset cache stays warm: building the head and the hand is not kernel compilation), on the
default head with SSD stiffness, the bench hand on the cheek and tracking: imports, inputs
(head, stiffness, hand), ``finalize`` + solver, the first ``step`` (its kernels compile),
then a second step from the warm in-process modules. Each child runs again on the cache it filled:
the difference in time to the first frame is what the cold kernel cache costs (the median of ``--repeat``
such pairs: the machine is shared and a pair's cost scatters by ~1 s).

    python benchmarks/bench_cold_start.py --json benchmarks/results/bench_cold_start_cpu.json
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile

CHILD = r"""
import time
t0 = time.perf_counter()
import sys, json
import numpy as np
import warp as wp
wp.config.quiet = True
import decafsim
from decafsim.sim.scene import SceneBuilder
from decafsim.solvers import SolverXPBD
sys.path.insert(0, {bench!r})
from bench_solver import TRACK_WEIGHT, default_inputs, stiffness_map
t1 = time.perf_counter()
inputs = default_inputs(cycle=2)
t2 = time.perf_counter()
b = SceneBuilder()
b.add_head(inputs["V"], inputs["F"], stiffness=stiffness_map(inputs), pinned=inputs["pinned"], track_weight=TRACK_WEIGHT)
b.add_hand(len(inputs["capsule_a"][0]))
model = b.finalize("cpu", requires_grad={grad})
control = model.control()
control.set_hand(inputs["capsule_a"][0], inputs["capsule_b"][0], inputs["capsule_radius"])
solver = SolverXPBD(model, schedule={schedule!r}, **({{"tape_frames": 2}} if {grad} else {{}}))
states = [model.state() for _ in range(3)]
t3 = time.perf_counter()
solver.step(states[0], states[1], control, 0.02)
wp.synchronize()
t4 = time.perf_counter()
solver.step(states[1], states[2], control, 0.02)
wp.synchronize()
t5 = time.perf_counter()
assert np.isfinite(states[2].q.numpy()).all()
print(json.dumps(dict(imports_s=t1 - t0, inputs_s=t2 - t1, build_s=t3 - t2, first_step_s=t4 - t3, second_step_s=t5 - t4,
                      to_first_frame_s=t4 - t0)))
"""

PATHS = {"gauss_seidel": ("auto", False), "jacobi": ("jacobi", False),
         "differentiable_gauss_seidel": ("auto", True), "differentiable_jacobi": ("jacobi", True)}
"""Path name -> (schedule, requires_grad). AUTO on the CPU is SEQUENTIAL, for a differentiable model COLOURED."""


def run(path):
    """The child once with an empty kernel cache, then again with the cache it filled: the difference in
    time to the first frame is what the cold cache cost."""
    schedule, grad = PATHS[path]
    bench = os.path.dirname(os.path.abspath(__file__))
    code = CHILD.format(bench=bench, schedule=schedule, grad=grad)
    runs = []
    with tempfile.TemporaryDirectory(prefix="decafsim-coldwarp-") as cache:
        env = dict(os.environ, WARP_CACHE_PATH=cache)
        for _ in range(2):
            out = subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True, text=True).stdout
            runs.append(json.loads(out.strip().splitlines()[-1]))
    cold, warm = runs
    rec = dict(cold, case="cold_kernel_cache_to_first_frame", path=path, warm=warm,
               cold_cache_cost_s=cold["to_first_frame_s"] - warm["to_first_frame_s"])
    return rec


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--paths", default=",".join(PATHS), help=f"comma-separated: {', '.join(PATHS)}")
    parser.add_argument("--repeat", type=int, default=3, help="cold / warm pairs per path (the median is reported)")
    parser.add_argument("--json", help="write the records here")
    args = parser.parse_args(argv)
    records = []
    for path in args.paths.split(","):
        if path not in PATHS:
            raise SystemExit(f"--paths: unknown path {path!r}; expected one of {', '.join(PATHS)}")
        runs = sorted((run(path) for _ in range(max(1, args.repeat))), key=lambda r: r["cold_cache_cost_s"])
        rec = dict(runs[len(runs) // 2], repeats=len(runs), cold_cache_costs_s=[r["cold_cache_cost_s"] for r in runs])
        records.append(rec)
        print(f"{path:<28} cold cache costs {rec['cold_cache_cost_s']:5.1f} s (median of "
              f"{', '.join(f'{c:.1f}' for c in rec['cold_cache_costs_s'])}; warm: first frame after "
              f"{rec['warm']['to_first_frame_s']:.1f} s); cold: first frame after {rec['to_first_frame_s']:5.1f} s (imports {rec['imports_s']:.1f}, inputs "
              f"{rec['inputs_s']:.1f}, build {rec['build_s']:.1f}, first step {rec['first_step_s']:.1f}, warm step "
              f"{rec['second_step_s']:.2f} s)", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(records, f, indent=2)


if __name__ == "__main__":
    main()
