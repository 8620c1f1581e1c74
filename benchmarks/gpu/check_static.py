"""SolverStatic on CUDA against the CPU: run on the GPU machine (benchmarks/gpu/README.md, stage ``check-static``).

1. Coulomb's law on CUDA (tests/test_static_friction.py's case): a vertex on its tracking spring under a sphere that
   presses 1 mm and moves 0.2 mm (it must stick, within 1 %) or 2 mm (it must slide with tangential / normal force
   mu = 0.5, within 1 %).
2. bench_static's press of the staged head from rest to the cycle's deepest pose in 4 increments, frictionless and
   with the hand's friction 0.5, on CUDA and on the CPU: the largest node difference [m], each side's convergence
   and iterations; on CUDA with the solver's blocks per scene (its default, one scene over several SMs), solved
   twice (bitwise the same), with 1, 8 and 64 blocks, and at the default blocks with 1 and 32 lanes per contact
   vertex's hand evaluation (``hand_lanes``: the same equilibrium: within the solve's tolerance, rtol x the peak
   displacement, of the CPU's where the press converges).
3. SolverImplicit (backward Euler) through that cycle from rest on CUDA and on the CPU, frictionless and with the
   hand's friction 0.5: the largest node difference per frame [m] and how many steps converged on each.

Writes ``$OUT/check_static_gpu.json`` and exits 1 if a Coulomb check fails, a friction press does not converge or
lands farther than the tolerance from the CPU's, or a repeated press differs.
``CHECK_DEVICE`` (cuda:0) is the device checked; ``MESH`` the staged head (``$STAGE/head.npz``).
"""

import json
import os
import sys
import time

import numpy as np
import warp as wp

wp.config.log_level = wp.LOG_WARNING
sys.path.insert(0, "benchmarks")
sys.path.insert(0, "tests")

OUT = os.environ.get("OUT", "/tmp")
GPU = os.environ.get("CHECK_DEVICE", "cuda:0")


MU, RADIUS, DEPTH = 0.5, 0.1, 0.001
"""tests/test_static_friction.py's case: the hand's coefficient, the sphere's radius [m] and press depth [m]."""


def coulomb(device):
    """Per shift ("stick" 0.2 mm, "slide" 2 mm): the vertex's move over the sphere's, tangential / normal contact
    force and convergence on ``device``; "ok": sticking within 2 % and sliding at mu within 1 %."""
    from decafsim.sim.scene import SceneBuilder
    from decafsim.solvers import SolverStatic
    from shapes import normal_tangential, tracked_vertex_sheet

    V, F, centre, pinned, weight = tracked_vertex_sheet()
    b = SceneBuilder()
    b.add_head(V, F, pinned=pinned, stretch_compliance_range=(1.0e3,) * 2, bend_compliance_range=(1.0e6,) * 2,
               track_weight=weight)
    b.add_hand(1, smooth=1.0e-4, friction_static=MU, friction_kinetic=MU)
    model = b.finalize(device)
    out = {}
    for name, shift in (("stick", 2.0e-4), ("slide", 2.0e-3)):
        solver = SolverStatic(model, friction=True)
        control, state = model.control(), model.state()
        c = V[centre] + np.array([0.0, RADIUS - DEPTH, 0.0])
        r = np.array([[RADIUS, RADIUS]], np.float32)
        control.set_hand(c[None].astype(np.float32), c[None].astype(np.float32), r, teleport=True)
        solver.solve(state, control)
        c2 = c + np.array([shift, 0.0, 0.0])
        control.set_hand(c2[None].astype(np.float32), c2[None].astype(np.float32), r)
        stats = solver.solve(state, control)
        x = state.q.numpy().astype(np.float64)[centre]
        k = float(control.track_weight.numpy()[centre] / model.track_compliance.numpy()[centre])
        normal, tangential = normal_tangential(k * (x - V[centre]), x, c2)
        out[name] = {"moved_fraction": float((x[0] - V[centre][0]) / shift), "tangential_over_normal":
                     tangential / normal, "converged": bool(stats.all_converged)}
    out["ok"] = bool(abs(out["stick"]["moved_fraction"] - 1.0) <= 0.02
                     and abs(out["slide"]["tangential_over_normal"] - MU) <= 0.01 * MU)
    return out


def press(device, friction, inputs, scene_blocks=None, hand_lanes=None):
    """The press from rest on ``device`` (``scene_blocks``, ``hand_lanes``: SolverStatic's, None its defaults):
    positions float64 [N, 3], the StaticStats, the solver."""
    from bench_static import _set, build

    from decafsim.solvers import SolverStatic

    model, poses = build(inputs, 1, device, friction=friction)
    deepest = int(np.argmax([float(np.abs(p[0] - poses[0][0]).max()) for p in poses]))
    solver = SolverStatic(model, increments=4, friction=friction > 0.0, scene_blocks=scene_blocks,
                          hand_lanes=hand_lanes)
    control, state = model.control(), model.state()
    _set(control, poses[0])
    _set(control, poses[deepest], teleport=False)
    stats = solver.solve(state, control)
    return state.q.numpy().astype(np.float64), stats, solver


def implicit(device, inputs, friction):
    """SolverImplicit (backward Euler, the hand's Coulomb coefficient ``friction``) through bench_static's press cycle
    from rest, one step per frame at 50 fps, on ``device``: positions float64 [frames, N, 3], each step's
    convergence, rest positions [N, 3]."""
    from bench_static import IMPLICIT_DT, _set, build

    from decafsim.solvers import SolverImplicit

    model, poses = build(inputs, 1, device, friction=friction)
    solver = SolverImplicit(model, friction=friction > 0.0)
    control, sa, sb = model.control(), model.state(), model.state()
    xs, conv = [], []
    for pose in poses:
        _set(control, pose, teleport=False)
        solver.step(sa, sb, control, IMPLICIT_DT)
        sa, sb = sb, sa
        xs.append(sa.q.numpy().astype(np.float64))
        conv.append(bool(solver.last_stats.all_converged))
    return np.array(xs), conv, model.rest_q.numpy().astype(np.float64)


def main():
    from bench_solver import default_inputs, load_inputs

    from decafsim._warp_runtime import init_warp

    init_warp(hide_cuda_driver_warning=True)
    t0 = time.time()
    mesh = os.environ.get("MESH")
    inputs = load_inputs(mesh) if mesh else default_inputs()
    record = {"check": "check_static", "device": GPU, "device_name": wp.get_device(GPU).name,
              "coulomb": coulomb(GPU), "press": []}
    ok = record["coulomb"]["ok"]
    for friction in (0.0, 0.5):
        xg, sg, solver = press(GPU, friction, inputs)
        xg2, _, _ = press(GPU, friction, inputs)
        xc, sc, cpu_solver = press("cpu", friction, inputs)
        peak = float(np.linalg.norm(xc - cpu_solver.model.rest_q.numpy(), axis=1).max())
        row = {"friction": friction, "scene_blocks": solver.scene_blocks, "hand_lanes": solver.hand_lanes,
               "max_node_difference_m": float(np.abs(xg - xc).max()),
               "repeat_bitwise": bool(np.array_equal(xg, xg2)),
               "converged": {"gpu": bool(sg.all_converged), "cpu": bool(sc.all_converged)},
               "iterations": {"gpu": int(sg.iterations[0]), "cpu": int(sc.iterations[0])},
               "cg": {"gpu": int(sg.inner[0]), "cpu": int(sc.inner[0])},
               "shortest_edge": {"gpu": float(sg.shortest_edge[0]), "cpu": float(sc.shortest_edge[0])},
               "tolerance_m": cpu_solver.rtol * peak, "by_scene_blocks": [], "by_hand_lanes": []}
        for g in (1, 8, 64):
            xb, sb, _ = press(GPU, friction, inputs, scene_blocks=g)
            row["by_scene_blocks"].append({"scene_blocks": g,
                                           "max_node_difference_m": float(np.abs(xb - xc).max()),
                                           "converged": bool(sb.all_converged), "iterations": int(sb.iterations[0]),
                                           "cg": int(sb.inner[0])})
        for lanes in (1, 32):
            xl, sl, ls = press(GPU, friction, inputs, hand_lanes=lanes)
            row["by_hand_lanes"].append({"hand_lanes": lanes, "scene_blocks": ls.scene_blocks,
                                         "max_node_difference_m": float(np.abs(xl - xc).max()),
                                         "converged": bool(sl.all_converged), "iterations": int(sl.iterations[0]),
                                         "cg": int(sl.inner[0])})
        record["press"].append(row)
        print(json.dumps(row), flush=True)
        ok = ok and row["repeat_bitwise"]
        if friction > 0.0:
            ok = ok and row["converged"]["gpu"] and row["converged"]["cpu"]
            ok = ok and row["max_node_difference_m"] <= row["tolerance_m"]
            ok = ok and all(r["converged"] and r["max_node_difference_m"] <= row["tolerance_m"]
                            for r in row["by_scene_blocks"] + row["by_hand_lanes"])
    record["implicit"] = []
    for friction in (0.0, 0.5):
        xg, cg, _ = implicit(GPU, inputs, friction)
        xc, cc, rest = implicit("cpu", inputs, friction)
        diff = np.abs(xg - xc).reshape(len(xg), -1).max(axis=1)
        row = {"friction": friction, "frames": len(xg), "max_node_difference_m": float(diff.max()),
               "node_difference_per_frame_m": diff.tolist(), "converged": {"gpu": sum(cg), "cpu": sum(cc)},
               "peak_displacement_m": float(np.linalg.norm(xc - rest, axis=2).max())}
        record["implicit"].append(row)
        print(json.dumps({k: v for k, v in row.items() if k != "node_difference_per_frame_m"}), flush=True)
        ok = ok and bool(np.isfinite(xg).all())
    record["seconds"] = time.time() - t0
    record["ok"] = bool(ok)
    print(json.dumps(record["coulomb"]), flush=True)
    with open(os.path.join(OUT, "check_static_gpu.json"), "w") as f:
        json.dump(record, f, indent=1)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
