"""Cost of SolverXPBD's gradients: a taped K-frame rollout's backward against its forward.

The issue's bound: the backward pass costs at most 3x the forward. Two problems, each with the two
differentiable schedules (``--schedules``: coloured Gauss-Seidel and Jacobi): the 6 x 6 sheet of tests/test_solver_grad.py (a finger pressed into
it, tracking, gravity) and the default head (~5k vertices, SSD stiffness, the bench hand on
the cheek, tracking on every vertex). Per case: the taped forward (the differentiable path,
which writes every pass into a fresh buffer), ``tape.backward`` of a loss on the final
positions, their ratio, and the fast (non-differentiable) forward of the same frames and iteration
(:func:`fast_schedule`: Gauss-Seidel sequential on the CPU, coloured on CUDA; Jacobi's launches).
Medians over rounds; the first (compiling) round is not timed.

    python benchmarks/bench_grad.py --json benchmarks/results/bench_grad_cpu.json
    python benchmarks/bench_grad.py --cases sheet --rounds 3          # seconds, no assets
"""

import argparse
import json
import os
import platform
import statistics
import sys
import time

import numpy as np
import warp as wp

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def sheet_problem():
    """The gradient tests' sheet: 36 vertices, pinned on two sides, a two-capsule finger."""
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
    from shapes import grid

    V, F = grid(6, 6, 0.005)
    rows = np.arange(len(V)) // 6
    pin = (rows == 0) | (rows == 5)
    a = np.array([[0.0125, 0.0042, 0.0125], [0.0125, 0.012, 0.0125]])
    b = np.array([[0.0125, 0.012, 0.0125], [0.0125, 0.022, 0.0125]])
    r = np.array([[0.005, 0.005], [0.005, 0.004]])
    s = 0.3 + 0.4 * np.random.default_rng(3).random(len(V))
    return dict(name="sheet 6x6", V=V, F=F, pinned=pin, stiffness=s, hand=(a, b, r), gravity=(0.0, -9.81, 0.0),
                target=V + [0.0, 0.003, 0.0], track_weight=0.1)


def head_problem(mesh=None):
    """The default head as bench_solver.py runs it (``--mesh``: its exported npz)."""
    from bench_solver import TRACK_WEIGHT, default_inputs, load_inputs, stiffness_map

    inputs = load_inputs(mesh) if mesh else default_inputs(cycle=2)
    hand = tuple(np.asarray(inputs[k][0] if k != "capsule_radius" else inputs[k]) for k in
                 ("capsule_a", "capsule_b", "capsule_radius"))
    return dict(name=inputs["name"], V=inputs["V"], F=inputs["F"], pinned=inputs["pinned"],
                stiffness=stiffness_map(inputs), hand=hand, gravity=(0.0, 0.0, 0.0), target=inputs["V"],
                track_weight=TRACK_WEIGHT)


def _model(problem, device, requires_grad):
    from decafsim.sim.scene import SceneBuilder

    b = SceneBuilder(gravity=problem["gravity"])
    b.add_head(problem["V"], problem["F"], stiffness=problem["stiffness"], pinned=problem["pinned"],
               track_weight=problem["track_weight"])
    b.add_hand(len(problem["hand"][0]))
    model = b.finalize(device, requires_grad=requires_grad)
    control = model.control()
    control.set_hand(*problem["hand"])
    control.set_track_targets(problem["target"])
    return model, control


def fast_schedule(schedule, device):
    """The non-differentiable schedule of the same iteration as the taped ``schedule``: JACOBI for Jacobi; for
    Gauss-Seidel the CPU's SEQUENTIAL, CUDA's COLOURED (a launch per colour, as one scene ran before AUTO)."""
    if schedule == "jacobi":
        return "jacobi"
    return "coloured" if wp.get_device(device).is_cuda else "sequential"


def bench(problem, *, schedule, frames, substeps, iterations, rounds, device):
    """Medians [s] of the taped forward, its backward and the fast forward over ``rounds``."""
    from decafsim.solvers import SolverXPBD

    dt = 1.0 / 50.0
    model, control = _model(problem, device, True)
    solver = SolverXPBD(model, substeps=substeps, iterations=iterations, schedule=schedule, tape_frames=frames)
    states = [model.state() for _ in range(frames + 1)]
    weights = wp.array(np.random.default_rng(0).normal(size=(model.vertex_count, 3)).astype(np.float32),
                       dtype=wp.vec3, device=device)
    fast_model, fast_control = _model(problem, device, False)
    fast = SolverXPBD(fast_model, substeps=substeps, iterations=iterations, schedule=fast_schedule(schedule, device))
    fa, fb = fast_model.state(), fast_model.state()
    fwd, bwd, fst = [], [], []
    for r in range(rounds + 1):
        tape = wp.Tape()
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        with tape:
            for k in range(frames):
                solver.step(states[k], states[k + 1], control, dt)
        wp.synchronize_device(device)
        t1 = time.perf_counter()
        tape.backward(grads={states[frames].q: weights})
        wp.synchronize_device(device)
        t2 = time.perf_counter()
        grad = model.vertex_stiffness.grad.numpy()
        if not np.isfinite(grad).all() or not np.abs(grad).max() > 0.0:
            raise SystemExit(f"{problem['name']} {schedule}: stiffness gradient is {'non-finite' if not np.isfinite(grad).all() else 'zero'}")
        tape.zero()
        fa.assign(fast_model.state())
        t3 = time.perf_counter()
        for _ in range(frames):
            fast.step(fa, fb, fast_control, dt)
            fa, fb = fb, fa
        wp.synchronize_device(device)
        t4 = time.perf_counter()
        if r:
            fwd.append(t1 - t0)
            bwd.append(t2 - t1)
            fst.append(t4 - t3)
    f, b, s = (statistics.median(x) for x in (fwd, bwd, fst))
    return {"case": problem["name"], "schedule": solver.schedule.value, "method": solver.method,
            "fast_schedule": fast.schedule.value, "device": str(device), "vertices": model.vertex_count,
            "frames": frames, "substeps": substeps, "iterations": iterations, "rounds": rounds,
            "taped_forward_ms": 1e3 * f, "backward_ms": 1e3 * b, "backward_over_forward": b / f,
            "fast_forward_ms": 1e3 * s, "taped_over_fast": f / s, "machine": platform.processor() or platform.machine()}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cases", default="sheet,head", help="comma-separated: sheet, head")
    parser.add_argument("--schedules", default="coloured,jacobi", help="comma list of the differentiable schedules")
    parser.add_argument("--frames", type=int, default=3)
    parser.add_argument("--substeps", type=int, default=10)
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--mesh", help="the head from bench_solver.py --export (warp + numpy only)")
    parser.add_argument("--json", help="write the records here")
    args = parser.parse_args(argv)
    wp.config.quiet = True
    wp.init()
    device = wp.get_device(args.device)
    makers = {"sheet": sheet_problem, "head": lambda: head_problem(args.mesh)}
    records = []
    for case in args.cases.split(","):
        if case not in makers:
            raise SystemExit(f"--cases: unknown case {case!r}; expected sheet or head")
        problem = makers[case]()
        for schedule in args.schedules.split(","):
            rec = bench(problem, schedule=schedule, frames=args.frames, substeps=args.substeps, iterations=args.iterations,
                        rounds=args.rounds, device=device)
            records.append(rec)
            print(f"{rec['case']:<24} {schedule:<13} {rec['vertices']:>6} vertices  taped forward {rec['taped_forward_ms']:9.1f} ms"
                  f"  backward {rec['backward_ms']:9.1f} ms  ({rec['backward_over_forward']:.2f}x)  fast forward "
                  f"{rec['fast_forward_ms']:8.1f} ms", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(records, f, indent=2)


if __name__ == "__main__":
    main()
