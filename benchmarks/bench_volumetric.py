"""Volumetric head vs surface head vs Newton's tet XPBD: ms per frame, JSON out.

The default head's tissue tetrahedralised (decafsim.sim.volumetric, fTetWild, cached), a pointing
finger pressing the left cheek in a cycle of frames; 50 fps, 10 substeps x 10 iterations.
Each of ``--schedules`` of the volumetric solver (Gauss-Seidel: sequential on the CPU, coloured; Jacobi: the
launches, and on CUDA the persistent kernel; ``--nohand`` also without the hand) and, in the same process, same
machine, interleaved, the peers: decafsim's surface SolverXPBD on the skin mesh, and Newton 1.8's SolverXPBD and
SolverVBD (vertex block descent, Newton's soft-body solver; the particles coloured) on the *same tet mesh*
(add_soft_mesh, same Lame parameters per tet, same masses, kinematic nodes with mass 0, no hand: Newton has no
capsule SDF) captured as one graph per frame as Newton's examples do; ``--scenes N`` puts N heads in one model beside
Newton's N replicated worlds. On CUDA decafsim's two solvers replay captured graphs too: with the hand one graph of
the whole cycle, the hand's poses read from the device (Control.advance_hand, as bench_solver.py), so no frame waits
on a host copy; without it one graph per state parity.

    python benchmarks/bench_volumetric.py --export .device/bench/vol_head.npz     # needs pytetwild etc.
    python benchmarks/bench_volumetric.py --mesh .device/bench/vol_head.npz --device cuda \\
        --json out.json                                                           # warp + numpy (+ newton)

``--mesh`` reads nodes, tets, kinematic mask, embedding, material, skin and the capsule
cycle from the npz, so that path needs only warp, numpy and (for the peer) newton.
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

CYCLE = 16


def export(path, *, edge_length):
    """Build the default head's tissue + the finger cycle and write everything the benchmark needs."""
    from decafsim.assets import default_hand
    from decafsim.sim.scenario import scenario_from_dict
    from decafsim.sim.simulation import hand_trajectory, load_scene_head, scene_stiffness
    from decafsim.sim.volumetric import VolumetricHead

    sc = scenario_from_dict({"frames": CYCLE, "hand": {"keyframes": [[0, 0.004], [CYCLE // 2, 0.012], [CYCLE - 1, 0.004]]}})
    head = load_scene_head(sc)
    smap = scene_stiffness(sc, head, device="cpu")
    vh = VolumetricHead.from_surface(head.V, head.F, head.skull_V, head.skull_F, stiffness=smap,
                                     pinned=head.regions["neck"], edge_length=edge_length)
    hand = default_hand(sc.hand["side"])
    poses = hand_trajectory(sc, head, hand)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    np.savez_compressed(
        path, nodes=vh.nodes, tets=vh.tets, kinematic=vh.kinematic, skin_V=vh.skin_V, skin_F=vh.skin_F,
        skin_tet=vh.skin_tet, skin_weights=vh.skin_weights, youngs=vh.youngs_modulus, poisson=vh.poisson_ratio,
        density=vh.density, neck=head.regions["neck"], stiffness=np.asarray(smap.stiffness, np.float32),
        capsule_a=np.stack([p.capsule_a for p in poses]), capsule_b=np.stack([p.capsule_b for p in poses]),
        capsule_radius=np.stack([p.capsule_radius for p in poses]), smooth=hand.sdf_smooth,
        quality_json=json.dumps(vh.quality),
    )
    print(f"wrote {path}: {vh.tet_count} tets, {vh.node_count} nodes")


def _time_frames(step, frames, device, per_call=1):
    """ms per frame of ``step(call)``, called ceil(frames / per_call) times, each advancing ``per_call`` frames."""
    calls = -(-int(frames) // int(per_call))
    wp.synchronize_device(device)
    t0 = time.perf_counter()
    for f in range(calls):
        step(f)
    wp.synchronize_device(device)
    return (time.perf_counter() - t0) * 1e3 / (calls * per_call)


def _graphed(step, states, control_update, device, advance=None):
    """(frame function, frames per call): ``control_update(f)`` then the solver's frame ``states[f % 2] ->
    states[(f + 1) % 2]``, one frame per call. On CUDA the solver's launches replay from captured graphs: with
    ``advance`` (``advance(k)`` moves the hand to frame k of the cycle on the device, Control.advance_hand) one graph
    of the whole cycle, CYCLE frames per call, as bench_solver.py replays its cycle (no host copy per frame);
    otherwise one graph per parity."""
    if not wp.get_device(device).is_cuda:
        return (lambda f: (control_update(f), step(states[f % 2], states[(f + 1) % 2]))), 1
    if advance is not None:
        with wp.ScopedCapture(device=device) as cap:
            for k in range(CYCLE):
                advance(k)
                step(states[k % 2], states[(k + 1) % 2])
        return (lambda f: wp.capture_launch(cap.graph)), CYCLE
    graphs = []
    for parity in (0, 1):
        with wp.ScopedCapture(device=device) as cap:
            step(states[parity], states[1 - parity])
        graphs.append(cap.graph)
    return (lambda f: (control_update(f), wp.capture_launch(graphs[f % 2]))), 1


def _hand_cycle(ca, cb, scenes, device):
    """The hand's capsule ends over the cycle on the device, for Control.advance_hand: ``advance(control)`` ->
    ``k -> None`` (frame k of the cycle; scene s's hand ``s`` frames ahead), or None on the CPU."""
    if not wp.get_device(device).is_cuda:
        return None
    k = (np.arange(CYCLE)[:, None] + np.arange(scenes)[None, :]) % CYCLE  # [CYCLE, scenes]
    n = scenes * ca.shape[1]
    a = wp.array(ca[k].reshape(-1, 3), dtype=wp.vec3, device=device)
    b = wp.array(cb[k].reshape(-1, 3), dtype=wp.vec3, device=device)
    return lambda control: (lambda f: control.advance_hand(a[f * n:(f + 1) * n], b[f * n:(f + 1) * n]))


def default_schedules(device):
    """The Gauss-Seidel path of the device (SEQUENTIAL on the CPU, COLOURED on CUDA), JACOBI, and on CUDA PERSISTENT."""
    if wp.get_device(device).is_cuda:
        return ("coloured", "jacobi", "persistent")
    return ("sequential", "jacobi")


def _schedule_spec(spec):
    """'persistent:128' -> ('persistent', {'persistent_threads': 128}, '_t128'); 'persistent:192:4' also sets
    persistent_lanes (suffix '_t192_l4'), 'persistent::4' only the lanes ('_l4'); 'jacobi' -> ('jacobi', {}, '')."""
    name, _, rest = spec.partition(":")
    threads, _, lanes = rest.partition(":")
    kwargs, suffix = {}, ""
    if threads:
        kwargs["persistent_threads"], suffix = int(threads), f"_t{int(threads)}"
    if lanes:
        kwargs["persistent_lanes"], suffix = int(lanes), f"{suffix}_l{int(lanes)}"
    return name, kwargs, suffix


def _kernel_times(step, states, device):
    """GPU ms per kernel name of one eager frame (Warp's CUDA activity timing), largest first."""
    wp.synchronize_device(device)
    wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
    step(states[0], states[1])
    results = wp.timing_end()
    sums = {}
    for r in results:
        name = r.name.split("kernel ")[-1]
        sums[name] = sums.get(name, 0.0) + r.elapsed
    return {k: round(v, 4) for k, v in sorted(sums.items(), key=lambda kv: -kv[1])}


PHASES = ("predict+finish", "predict wait", "tets", "tets wait", "tets apply", "apply wait", "contact", "contact wait",
          "contact apply", "contact apply wait", "friction+post contact", "frame")


def _phase_cycles(cycles):
    """{phase: [mean, max] over blocks} of a persistent frame's per-block cycle counters (profile_frame)."""
    return {name: [round(float(cycles[:, k].mean())), int(cycles[:, k].max())] for k, name in enumerate(PHASES)}


def run(mesh, *, device, frames, substeps, iterations, material, schedules=None, newton_peer=True, nohand=(),
        kernel_times=False, scenes=1):
    """``schedules``: SolverVolumetric's to time (default :func:`default_schedules`; 'persistent:T' for T threads per
    block). The record's ``volumetric_ms_per_frame`` is the device's Gauss-Seidel path (SEQUENTIAL on the CPU,
    COLOURED on CUDA), as in earlier results; every other schedule S gives ``volumetric_S_ms_per_frame``, and each of
    ``nohand`` ``volumetric_S_nohand_ms_per_frame`` on the same head without the hand (Newton's problem).
    ``kernel_times`` (CUDA): ``kernel_ms_S``, each kernel's GPU ms in one eager frame, and for PERSISTENT
    ``phase_cycles_S``, each phase's cycles per frame (mean and max over blocks; thread 0's own work, then its
    wait). ``scenes`` > 1: that many heads in one model (scene k's hand ``k`` frames ahead in the cycle) and Newton's
    replicated worlds, no surface head; the times are per frame of all heads."""
    from decafsim.sim.scene import SceneBuilder
    from decafsim.solvers import SolverVolumetric, SolverXPBD
    from decafsim.sim.volumetric import VolumetricBuilder, VolumetricHead

    z = np.load(mesh)
    dev = wp.get_device(device)
    dt = 1.0 / 50.0
    vh = VolumetricHead.from_tets(z["nodes"], z["tets"], kinematic=z["kinematic"], skin_V=z["skin_V"], skin_F=z["skin_F"],
                                  skin_tet=z["skin_tet"], skin_weights=z["skin_weights"], youngs_modulus=z["youngs"],
                                  poisson_ratio=float(z["poisson"]), density=float(z["density"]))
    ca, cb, cr = z["capsule_a"], z["capsule_b"], z["capsule_radius"]
    C = ca.shape[1]
    rec = dict(device=str(dev), device_name=dev.name, platform=platform.processor() or platform.machine(),
               tets=vh.tet_count, nodes=vh.node_count, skin_vertices=vh.skin_vertex_count,
               kinematic_nodes=int(vh.kinematic.sum()), substeps=substeps, iterations=iterations, material=material,
               frames=frames, scenes=int(scenes), warp=wp.config.version)

    gauss_seidel = default_schedules(dev)[0]
    rec["volumetric_schedules"] = {}
    runs = [(spec, True) for spec in schedules or default_schedules(dev)] + [(spec, False) for spec in nohand]
    for spec, with_hand in runs:
        b = VolumetricBuilder()
        b.add_head(vh)
        if with_hand:
            b.add_hand(C, smooth=float(z["smooth"]))
        if scenes > 1:
            b.replicate(int(scenes))
        m = b.finalize(dev)
        st = [m.state(), m.state()]
        ctl = m.control()

        def vhand(f):
            if with_hand:
                k = (f + np.arange(scenes)) % CYCLE
                ctl.set_hand(ca[k].reshape(-1, 3), cb[k].reshape(-1, 3), cr[k].reshape(-1, 2))

        schedule, options, suffix = _schedule_spec(spec)
        solver = SolverVolumetric(m, substeps=substeps, iterations=iterations, schedule=schedule, material=material,
                                  check_finite=False, **options)
        vhand(0)
        solver.step(st[0], st[1], ctl, dt)  # compile
        if kernel_times and dev.is_cuda:
            rec[f"kernel_ms_{schedule}{suffix}{'' if with_hand else '_nohand'}"] = _kernel_times(
                lambda a, b: solver.step(a, b, ctl, dt), st, dev)
        cycle = _hand_cycle(ca, cb, scenes, dev) if with_hand else None
        vstep, per_call = _graphed(lambda a, b: solver.step(a, b, ctl, dt), st, vhand, dev,
                                   cycle(ctl) if cycle else None)
        ran = solver.schedule.value
        key = ("volumetric_ms_per_frame" if ran == gauss_seidel and with_hand and not suffix
               else f"volumetric_{ran}{suffix}{'' if with_hand else '_nohand'}_ms_per_frame")
        rec[key] = _time_frames(vstep, frames, dev, per_call)
        # non-finite nodes, or a persistent grid barrier that timed out, in the state the last frame wrote
        solver.check(st[(-(-frames // per_call) * per_call) % 2])
        if kernel_times and dev.is_cuda and ran == "persistent":
            rec[f"phase_cycles_{schedule}{suffix}{'' if with_hand else '_nohand'}"] = _phase_cycles(
                solver.profile_frame(st[0], st[1], ctl, dt))
        rec["volumetric_schedules"][spec + ("" if with_hand else " (no hand)")] = f"{ran}: {solver.schedule_reason}"
    rec["graph_replay"] = bool(dev.is_cuda)
    rec["volumetric_colours"] = m.colour_count

    if scenes > 1:
        _newton(rec, vh, dev, dt, substeps, iterations, frames, scenes, newton_peer)
        return rec
    sb = SceneBuilder()
    sb.add_head(z["skin_V"], z["skin_F"], stiffness=z["stiffness"], pinned=z["neck"],
                track_weight=0.01 * np.maximum(z["stiffness"], 0.05))
    sb.add_hand(C, smooth=float(z["smooth"]))
    sm = sb.finalize(dev)
    ss = [sm.state(), sm.state()]
    sc = sm.control()
    ssolver = SolverXPBD(sm, substeps=substeps, iterations=iterations, check_finite=False)

    def shand(f):
        k = f % CYCLE
        sc.set_hand(ca[k], cb[k], cr[k])

    shand(0)
    ssolver.step(ss[0], ss[1], sc, dt)  # compile
    cycle = _hand_cycle(ca, cb, 1, dev)
    sstep, per_call = _graphed(lambda a, b: ssolver.step(a, b, sc, dt), ss, shand, dev, cycle(sc) if cycle else None)
    rec["surface_ms_per_frame"] = _time_frames(sstep, frames, dev, per_call)
    rec["surface_vertices"] = int(len(z["skin_V"]))

    _newton(rec, vh, dev, dt, substeps, iterations, frames, scenes, newton_peer)
    return rec


def _newton(rec, vh, dev, dt, substeps, iterations, frames, scenes, newton_peer):
    """Newton's SolverXPBD and SolverVBD on the same tets (``scenes`` replicated worlds) into ``rec``: captured as one
    graph per frame, as Newton's examples run."""
    if not newton_peer:
        return
    try:
        import newton
    except ImportError:
        return
    from decafsim.sim.volumetric import lame_parameters

    mu, lam = lame_parameters(vh.youngs_modulus, vh.poisson_ratio)
    with wp.ScopedDevice(dev):
        head = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
        head.add_soft_mesh(pos=wp.vec3(0.0, 0.0, 0.0), rot=wp.quat_identity(), scale=1.0, vel=wp.vec3(0.0, 0.0, 0.0),
                           vertices=[wp.vec3(*map(float, v)) for v in vh.nodes], indices=vh.tets.reshape(-1).tolist(),
                           density=vh.density, k_mu=mu, k_lambda=lam, k_damp=0.0, particle_radius=0.0)
        for i in np.flatnonzero(vh.kinematic):
            head.particle_mass[int(i)] = 0.0
        head.color()  # SolverVBD solves the particles colour by colour; replicate merges the heads' colour groups
        nb = head     # (colouring the replicated model instead took 29 s for 64 heads on the 2-core CPU, ~n^1.6)
        if scenes > 1:
            nb = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
            nb.replicate(head, int(scenes))
        nm_xpbd = nb.finalize()
        nm_vbd = nb.finalize()
        h = dt / substeps
        for name, nm, make in (("newton", nm_xpbd, lambda m: newton.solvers.SolverXPBD(m, iterations=iterations)),
                               ("newton_vbd", nm_vbd, lambda m: newton.solvers.SolverVBD(m, iterations=iterations))):
            ns = make(nm)
            n0, n1 = nm.state(), nm.state()
            nc = nm.control()

            def nframe():
                nonlocal n0, n1
                for _ in range(substeps):
                    n0.clear_forces()
                    ns.step(n0, n1, nc, None, h)
                    n0, n1 = n1, n0

            nframe()  # compile
            graph = None
            if dev.is_cuda:
                with wp.ScopedCapture() as cap:
                    nframe()
                graph = cap.graph
            rec[f"{name}_ms_per_frame"] = _time_frames(lambda f: wp.capture_launch(graph) if graph else nframe(),
                                                      frames, dev)
            rec[f"{name}_finite"] = bool(np.isfinite(n0.particle_q.numpy()).all())
        rec["newton_version"] = newton.__version__
        rec["newton_note"] = ("SolverXPBD and SolverVBD tets (k_mu, k_lambda per tet), same masses/kinematic nodes, "
                              "no hand contact" + (f", {scenes} replicated worlds" if scenes > 1 else ""))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--export", help="write the benchmark inputs (npz) and exit")
    ap.add_argument("--mesh", help="benchmark inputs written by --export")
    ap.add_argument("--edge-length", type=float, default=0.010)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--substeps", type=int, default=10)
    ap.add_argument("--iterations", type=int, default=10)
    ap.add_argument("--material", default="corotated", choices=["corotated", "neohookean"])
    ap.add_argument("--schedules", default=None,
                    help="comma list of SolverVolumetric's schedules to time (default: sequential on the CPU / coloured "
                         "on CUDA, jacobi, and persistent on CUDA; 'persistent:T' for T threads per block, "
                         "'persistent:T:L' or 'persistent::L' for L lanes per skin point)")
    ap.add_argument("--nohand", default="",
                    help="comma list of schedules also timed on the head without the hand (Newton's problem)")
    ap.add_argument("--kernel-times", action="store_true",
                    help="CUDA: each kernel's GPU ms in one eager frame, and the persistent kernel's phase cycles")
    ap.add_argument("--scenes", type=int, default=1, help="heads in one model (and Newton's replicated worlds)")
    ap.add_argument("--no-newton", action="store_true")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    if args.export:
        export(args.export, edge_length=args.edge_length)
        return
    mesh = args.mesh
    if mesh is None:
        mesh = os.path.join(os.environ.get("TMPDIR", "/tmp"), "decafsim-bench-vol-head.npz")
        export(mesh, edge_length=args.edge_length)
    rec = run(mesh, device=args.device, frames=args.frames, substeps=args.substeps, iterations=args.iterations,
              material=args.material, schedules=tuple(args.schedules.split(",")) if args.schedules else None,
              newton_peer=not args.no_newton, nohand=tuple(x for x in args.nohand.split(",") if x),
              kernel_times=args.kernel_times, scenes=args.scenes)
    for k, v in rec.items():
        print(f"{k:>26}: {v}")
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump([rec], f, indent=1)


if __name__ == "__main__":
    main()
