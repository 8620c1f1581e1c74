"""The quasi-static solve (decafsim.solvers.static.SolverStatic) of the default head pressed by the default hand: ms per
solve on one head and per head of a batch, CPU or CUDA, JSON out.

The head with its SSD stiffness, neck pinned, live tracking (bench_solver's inputs), frictionless; the pointing hand's
press cycle into the left cheek (bench_solver's ``hand_cycle``: in to its deepest frame and back out). Two timings:

* ``step``: each frame of the cycle solved from the last frame's equilibrium (what ``SolverStatic.step`` does in a
  quasi-static simulation), the mean over the frames and the deepest frame's, and which frames converged;
* ``press``: the deepest pose solved from the rest pose in ``--increments`` load increments (one call, no history);
  ``press_sweep`` the same press to ``--fractions`` of the way from the first pose to the deepest, with the
  fingertip's depth, the peak displacement and the shortest edge (as a fraction of its rest length) of each: the
  frictionless fingertip pushes the pressed vertex sideways once it is deep enough (docs/design/solver.md, "The
  frictionless press buckles"), and the sweep shows where;
* ``implicit``: backward-Euler dynamics (decafsim.solvers.SolverImplicit) through the same cycle, one step per frame
  at 50 fps from rest: ms per step (mean, largest) and which steps converged.

``--scenes B`` replicates the head B times in one model (every scene the same press): one launch solves them all,
and the per-head cost is the batch's time / B. ``--scene-blocks`` and ``--hand-lanes`` (CUDA: a scene's blocks, the
lanes that evaluate one contact vertex's hand together) time every combination in the same run, each run's row naming
its values. The solve is timed after an untimed warm-up (kernel compilation).

    python benchmarks/bench_static.py --device cpu --json benchmarks/results/bench_static_cpu.json
    python benchmarks/bench_static.py --mesh .device/gpu/head.npz --device cuda --scenes 1,1024 --json out.json
    python benchmarks/bench_static.py --mesh .device/gpu/head.npz --device cuda --hand-lanes 1,32 --json out.json
"""

import argparse
import json
import os
import platform
import sys
import time

import numpy as np
import warp as wp

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def build(inputs, scenes, device, friction=0.0):
    """(model, poses [(a, b, r)] per cycle frame) of the inputs replicated ``scenes`` times (the hand's Coulomb
    coefficient ``friction``)."""
    from bench_solver import TRACK_WEIGHT, stiffness_map

    from decafsim.sim.scene import SceneBuilder

    b = SceneBuilder()
    b.add_head(inputs["V"], inputs["F"], stiffness=stiffness_map(inputs), pinned=inputs["pinned"],
               track_weight=np.where(inputs["pinned"], 0.0, TRACK_WEIGHT))
    b.add_hand(inputs["capsule_a"].shape[1], smooth=1.0e-3, friction_static=friction, friction_kinetic=friction)
    if scenes > 1:
        b.replicate(scenes)
    model = b.finalize(device)
    poses = [(inputs["capsule_a"][k], inputs["capsule_b"][k], inputs["capsule_radius"])
             for k in range(len(inputs["capsule_a"]))]
    return model, poses


def _set(control, pose, *, teleport=True):
    """Every scene's hand at ``pose`` (frame end; with ``teleport`` the frame start too)."""
    control.set_hand(*pose, teleport=teleport)


IMPLICIT_DT = 1.0 / 50.0
"""SolverImplicit's step [s] through the cycle: one frame of bench_solver's 50 fps."""


def time_solves(model, poses, *, increments, rounds, fractions=(), friction=False, scene_blocks=None,
                hand_lanes=None):
    """{"step_ms": per frame [frames], "press_ms": [rounds], iterations...} on ``model`` (``scene_blocks``: the
    solvers' CUDA blocks per scene, ``hand_lanes``: their lanes per contact vertex's hand evaluation; None their
    defaults)."""
    from decafsim.solvers import SolverImplicit, SolverStatic

    dev = model.device
    blocks = {"scene_blocks": scene_blocks, "hand_lanes": hand_lanes}
    step_solver = SolverStatic(model, friction=friction, **blocks)
    press_solver = SolverStatic(model, increments=increments, friction=friction, **blocks)
    control, state = model.control(), model.state()
    rest = wp.clone(model.rest_q)
    deepest = int(np.argmax([float(np.abs(p[0] - poses[0][0]).max()) for p in poses]))

    def cycle():
        wp.copy(state.q, rest)
        step_solver.reset()
        out, its, conv = [], [], []
        for pose in poses:
            _set(control, pose)
            wp.synchronize_device(dev)
            t0 = time.perf_counter()
            stats = step_solver.solve(state, control)
            wp.synchronize_device(dev)
            out.append(1e3 * (time.perf_counter() - t0))
            its.append(int(stats.iterations.max()))
            conv.append(bool(stats.all_converged))
        return out, its, conv

    def press(target=poses[deepest]):
        wp.copy(state.q, rest)
        press_solver.reset()
        _set(control, poses[0])
        _set(control, target, teleport=False)  # swept from the first pose to the target in the increments
        wp.synchronize_device(dev)
        t0 = time.perf_counter()
        stats = press_solver.solve(state, control)
        wp.synchronize_device(dev)
        return 1e3 * (time.perf_counter() - t0), stats

    implicit_solver = SolverImplicit(model, friction=friction, **blocks)
    sa, sb = model.state(), model.state()

    def implicit_cycle():  # backward Euler through the same poses, one frame each at bench_solver's 50 fps
        nonlocal sa, sb
        wp.copy(sa.q, rest)
        sa.qd.zero_()
        implicit_solver.reset()
        out, its, conv = [], [], []
        for pose in poses:
            _set(control, pose, teleport=False)
            wp.synchronize_device(dev)
            t0 = time.perf_counter()
            implicit_solver.step(sa, sb, control, IMPLICIT_DT)
            wp.synchronize_device(dev)
            out.append(1e3 * (time.perf_counter() - t0))
            stats = implicit_solver.last_stats
            its.append(int(stats.iterations.max()))
            conv.append(bool(stats.all_converged))
            sa, sb = sb, sa
        return out, its, conv

    cycle()
    press()
    implicit_cycle()
    steps, step_its, step_conv = [], None, None
    for _ in range(rounds):
        ms, step_its, step_conv = cycle()
        steps.append(ms)
    steps = np.min(np.array(steps), axis=0)  # best of rounds per frame
    implicit, implicit_its, implicit_conv = [], None, None
    for _ in range(rounds):
        ms, implicit_its, implicit_conv = implicit_cycle()
        implicit.append(ms)
    implicit = np.min(np.array(implicit), axis=0)
    presses, stats = [], None
    for _ in range(rounds):
        ms, stats = press()
        presses.append(ms)
    depth = float(np.abs(state.q.numpy() - model.rest_q.numpy()).max())
    sweep = []
    for f in fractions:
        target = _between(poses[0], poses[deepest], f)
        best, stats = min((press(target) for _ in range(rounds)), key=lambda p: p[0])
        x = state.q.numpy()[:model.scene_vertex_count]  # scene 0 (every scene solves the same press)
        sweep.append({"fraction": f, "fingertip_depth_mm": 1e3 * _fingertip_depth(poses, deepest, f),
                      "ms": best, "iterations": int(stats.iterations.max()), "cg": int(stats.inner.max()),
                      "converged": bool(stats.all_converged),
                      "peak_displacement_mm": 1e3 * float(np.linalg.norm(
                          x - model.rest_q.numpy()[:model.scene_vertex_count], axis=1).max()),
                      "shortest_edge_ratio": float(stats.shortest_edge[0])})
    return {"frames": len(poses), "deepest_frame": deepest, "scene_blocks": press_solver.scene_blocks,
            "hand_lanes": press_solver.hand_lanes,
            "step_ms": steps.tolist(), "step_iterations": step_its,
            "step_converged": step_conv,
            "step_ms_deepest": float(steps[deepest]), "step_ms_mean": float(np.mean(steps)),
            "press_ms": presses, "press_ms_best": float(min(presses)), "press_iterations": int(stats.iterations.max()),
            "press_cg": int(stats.inner.max()), "press_converged": bool(stats.all_converged),
            "press_peak_displacement_mm": 1e3 * depth, "press_sweep": sweep,
            "implicit_dt_s": IMPLICIT_DT, "implicit_ms": implicit.tolist(), "implicit_ms_mean": float(np.mean(implicit)),
            "implicit_ms_max": float(np.max(implicit)), "implicit_iterations": implicit_its,
            "implicit_converged": implicit_conv}


def _between(first, last, f):
    """The hand's pose a fraction ``f`` of the way from ``first`` to ``last`` (capsule end points; the radii of
    ``first``): the pose the press's increments sweep through."""
    return first[0] + (last[0] - first[0]) * f, first[1] + (last[1] - first[1]) * f, first[2]


def _fingertip_depth(poses, deepest, f):
    """The fingertip's depth below the rest skin [m] at fraction ``f`` of the press (bench_solver.poke_depths)."""
    from bench_solver import poke_depths

    d = poke_depths(len(poses))
    return float(d[0] + (d[deepest] - d[0]) * f)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--mesh", help="bench_solver.py --export's npz (warp + numpy only); default: build the head")
    parser.add_argument("--scenes", default="1", help="comma list of batch sizes (default 1)")
    parser.add_argument("--increments", type=int, default=4, help="load increments of the press from rest (4)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--friction", type=float, default=0.0,
                        help="the hand's Coulomb coefficient, solved by SolverStatic(friction=True) (default 0: "
                             "frictionless; the default hand of a scene has 0.5)")
    parser.add_argument("--fractions", default="0.25,0.5,0.75,1",
                        help="the press from rest also to these fractions of the way from the first pose to the "
                             "deepest (comma list; default 0.25,0.5,0.75,1; '' for none)")
    parser.add_argument("--scene-blocks", default="",
                        help="comma list of SolverStatic's CUDA blocks per scene, each timed at every batch size "
                             "(default '': the solver's choice, decafsim.solvers.static.solver.blocks_per_scene)")
    parser.add_argument("--hand-lanes", default="",
                        help="comma list of SolverStatic's lanes per contact vertex's hand evaluation (CUDA: 1 ... "
                             "32), each timed with every scene-blocks value (default '': the solver's choice, "
                             "decafsim.solvers.static.solver.hand_lanes_per_vertex)")
    parser.add_argument("--json", help="write the record here")
    args = parser.parse_args(argv)
    from bench_solver import default_inputs, load_inputs

    from decafsim._warp_runtime import init_warp

    init_warp(hide_cuda_driver_warning=True)
    inputs = load_inputs(args.mesh) if args.mesh else default_inputs()
    device = wp.get_device(args.device)
    record = {"benchmark": "bench_static", "device": str(device), "device_name": device.name,
              "platform": platform.platform(), "warp": wp.config.version, "head": inputs["name"],
              "vertices": int(len(inputs["V"])), "increments": args.increments, "friction": args.friction, "runs": []}
    groups = [int(g) for g in args.scene_blocks.split(",") if g.strip()] or [None]
    lanes = [int(g) for g in args.hand_lanes.split(",") if g.strip()] or [None]
    for scenes, group, lane in ((int(s), g, k) for s in args.scenes.split(",") for g in groups for k in lanes):
        model, poses = build(inputs, scenes, device, friction=args.friction)
        fractions = [float(f) for f in args.fractions.split(",") if f.strip()]
        r = time_solves(model, poses, increments=args.increments, rounds=args.rounds, fractions=fractions,
                        friction=args.friction > 0.0, scene_blocks=group, hand_lanes=lane)
        r["scenes"] = scenes
        r["step_ms_per_head_deepest"] = r["step_ms_deepest"] / scenes
        r["press_ms_per_head"] = r["press_ms_best"] / scenes
        record["runs"].append(r)
        print(f"{device} B={scenes:5d} x{r['scene_blocks']} blocks x{r['hand_lanes']} hand lanes: step "
              f"{r['step_ms_mean']:.2f} ms mean, "
              f"{r['step_ms_deepest']:.2f} ms at the deepest frame ({r['step_ms_per_head_deepest']:.3f} ms/head); "
              f"press from rest {r['press_ms_best']:.1f} ms "
              f"({r['press_ms_per_head']:.3f} ms/head, {r['press_iterations']} its, {r['press_cg']} CG, peak "
              f"{r['press_peak_displacement_mm']:.2f} mm, converged {r['press_converged']}); implicit step "
              f"{r['implicit_ms_mean']:.2f} ms mean, {r['implicit_ms_max']:.2f} max, "
              f"{sum(r['implicit_converged'])} / {r['frames']} converged", flush=True)
        for w in r["press_sweep"]:
            print(f"  press to {w['fraction']:.2f} of the way (fingertip {w['fingertip_depth_mm']:.1f} mm deep): "
                  f"{w['ms']:.1f} ms, {w['iterations']} its, {w['cg']} CG, peak {w['peak_displacement_mm']:.2f} mm, "
                  f"shortest edge {w['shortest_edge_ratio']:.3f} of its rest, converged {w['converged']}", flush=True)
    if len(record["runs"]) > 1:
        one = record["runs"][0]
        for r in record["runs"][1:]:
            r["per_head_speedup_step"] = one["step_ms_per_head_deepest"] / r["step_ms_per_head_deepest"]
            r["per_head_speedup_press"] = one["press_ms_per_head"] / r["press_ms_per_head"]
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(record, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
