"""How close SolverXPBD's rest state is to the static equilibrium it should reach, per solver setting.

Each case presses a sphere (a capsule with equal end points) or the default hand into a soft mesh, frictionless,
ramps it in over ``RAMP`` frames and holds it while damping brings the mesh to rest: until the largest change of a
vertex over 100 frames is <= 2e-7 m ("rest"), that change stops shrinking ("floor": float32 jitter at many substeps
stays above 2e-7 m) or the frame cap ("cap"). The rest state is compared vertex by vertex with the float64 minimiser of the same discrete energy
with the contacts as constraints (:mod:`decafsim.solvers.reference`, independent of the solver's kernels). Per
case and setting (substeps x iterations, schedule): the max and RMS vertex error as % of the reference's peak
displacement, the energy ratio E(x_xpbd) / E(x_ref) (>= 1 for a feasible x), frames to rest, ms per frame (the
steps only, after the first: the median, and in the record also the mean, the mean over the ramp, where the hand moves,
and the largest). The setting ``static`` is the quasi-static solve (SolverStatic) along the reference's
path instead: the same errors, ms per solved pose; ``implicit`` is backward-Euler dynamics (SolverImplicit) through
the same ramp and hold as XPBD, with the same damping.

Cases (``--cases``): ``shell_soft`` / ``shell_stiff``: a 642-vertex icosphere shell (radius 40 mm, bottom cap
pinned), a 20 mm sphere pressed 6 mm into its top, k_e 50 N/m, k_b 1e-3 N m / k_e 5000, k_b 0.05;
``sheet_soft`` / ``sheet_stiff``: a 31 x 31 sheet of 3 mm edges, border pinned, a 12 mm sphere pressed 8 mm into
its centre, the same stiffnesses; ``head_ssd`` / ``head_stiff``: the default head as the main job builds it (neck
pinned, skull-backing tracking, the skull a 1 mm mesh collider) with the default hand's index finger 15 mm into the
left cheek (the demo's deepest pose), SSD stiffness (the demo's map) / s = 1 everywhere (the stiffest tissue the SSD
map produces: alpha 1e-4 m/N stretch, 10 / (N m) bending).

    python benchmarks/bench_accuracy.py --quick                        # < 2 minutes on a 2-core CPU
    python benchmarks/tables.py --record python benchmarks/bench_accuracy.py --json benchmarks/results/bench_accuracy_cpu.json
    python benchmarks/bench_accuracy.py --cases sheet_soft --settings 10x10:sequential,100x10:sequential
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

RAMP = 10
"""Frames over which the sphere or hand moves in."""

STILL = 2.0e-7
"""Rest: the largest vertex change over 100 frames [m] at most this."""

FLOOR_FRAMES = 200
"""A run also stops ("floor") when the change over 100 frames has not fallen below 0.9 of its smallest value for this
many frames: float32 rounding then moves vertices by more than STILL from frame to frame (at 100 substeps ~1e-6 m)."""

SETTINGS = ("10x10:sequential", "40x10:sequential", "100x10:sequential", "10x100:sequential",
            "10x10:jacobi", "40x10:jacobi", "100x10:jacobi", "10x100:jacobi", "10x10:warm", "static", "implicit")
QUICK_SETTINGS = ("10x10:sequential", "40x10:sequential", "10x10:jacobi", "10x10:warm", "static", "implicit")
WARM = {"warm": "sequential", "jacobi_warm": "jacobi"}
"""Settings' schedules with warm-started multipliers -> the schedule they run."""
CASES = ("shell_soft", "shell_stiff", "sheet_soft", "sheet_stiff", "head_ssd", "head_stiff")
QUICK_CASES = ("shell_soft", "shell_stiff", "sheet_soft", "sheet_stiff")
SOFT, STIFF = (50.0, 1.0e-3), (5000.0, 0.05)


# ---------------------------------------------------------------------------------------------------------------
# cases: a model, its rest positions and the hand poses of the ramp (a list of (a, b, radius), the last held)


def _sphere_poses(bottom, direction, radius, depth):
    """Poses of a sphere of ``radius`` moving along ``direction`` until its far point is ``depth`` past ``bottom``."""
    d = np.asarray(direction, np.float64) / np.linalg.norm(direction)
    poses = []
    for f in range(1, RAMP + 1):
        c = np.asarray(bottom, np.float64) - d * (radius - depth * f / RAMP)
        poses.append((c[None], c[None].copy(), np.array([[radius, radius]])))
    return poses


def _uniform_model(V, F, pinned, k):
    from decafsim.sim.scene import SceneBuilder

    b = SceneBuilder()
    b.add_head(V, F, pinned=pinned, stretch_compliance_range=(1.0 / k[0],) * 2, bend_compliance_range=(1.0 / k[1],) * 2)
    b.add_hand(1, smooth=1.0e-3, friction_static=0.0, friction_kinetic=0.0)
    return b.finalize("cpu")


def shell_case(k):
    from bench_solver import icosphere

    U, F = icosphere(3)
    V = U * 0.04
    top = int(np.argmax(V[:, 1]))
    return _uniform_model(V, F, U[:, 1] < -0.6, k), V, _sphere_poses(V[top], (0.0, -1.0, 0.0), 0.02, 0.006)


def sheet_case(k):
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
    from shapes import grid

    n = 31
    V, F = grid(n, n, 0.003)
    ij = np.arange(len(V))
    border = (ij // n == 0) | (ij // n == n - 1) | (ij % n == 0) | (ij % n == n - 1)
    return _uniform_model(V, F, border, k), V, _sphere_poses(V[(n // 2) * n + n // 2], (0.0, -1.0, 0.0), 0.012, 0.008)


def head_case(stiffest, depth=0.015):
    """The main job's head, skull and hand (decafsim.sim.simulation), friction off; the index finger's path from
    20 mm in front of the left cheek to ``depth`` [m] deep over RAMP frames."""
    from decafsim.assets import default_hand, default_head
    from decafsim.sim.scenario import scenario_from_dict
    from decafsim.sim.scene import SceneBuilder
    from decafsim.sim.simulation import (
        SKULL_CLEARANCE,
        hand_trajectory,
        skull_backing_weights,
    )
    from decafsim.stiffness import ssd_stiffness

    head, hand = default_head(), default_hand()
    scen = scenario_from_dict({"frames": RAMP + 1, "hand": {"keyframes": [[0, -0.02], [RAMP, depth]]}})
    s = np.ones(len(head.V)) if stiffest else ssd_stiffness(head.V, head.F, head.skull_V, head.skull_F,
                                                              exponent=scen.stiffness["exponent"])
    poses = [(p.capsule_a, p.capsule_b, p.capsule_radius) for p in hand_trajectory(scen, head, hand)][1:]
    b = SceneBuilder()
    b.add_head(head.V, head.F, stiffness=s, pinned=head.regions["neck"],
               track_weight=skull_backing_weights(s, scale=scen.solver["track_scale"]))
    b.add_mesh_collider(head.skull_V, head.skull_F, thickness=SKULL_CLEARANCE, friction_static=0.0, friction_kinetic=0.0)
    b.add_hand(poses[0][0].shape[0], smooth=hand.sdf_smooth, friction_static=0.0, friction_kinetic=0.0)
    return b.finalize("cpu"), head.V, poses


MAKERS = {"shell_soft": lambda: shell_case(SOFT), "shell_stiff": lambda: shell_case(STIFF),
          "sheet_soft": lambda: sheet_case(SOFT), "sheet_stiff": lambda: sheet_case(STIFF),
          "head_ssd": lambda: head_case(False), "head_stiff": lambda: head_case(True)}


# ---------------------------------------------------------------------------------------------------------------
# the reference and the solver's rest state


def reference(model, poses, *, tol):
    """The float64 reference at the held pose, approached along the ramp's second half."""
    from decafsim.solvers import reference as ref

    control = model.control()
    control.set_hand(*poses[-1])
    t0 = time.perf_counter()
    eq = ref.equilibrium(model, control, hand_path=poses[RAMP // 2:-1], tol=tol)
    return eq, control, time.perf_counter() - t0


def make_solver(model, substeps, iterations, schedule, damping):
    """SolverXPBD at the setting, or SolverImplicit (``schedule`` "implicit": backward Euler, the same damping)."""
    from decafsim.solvers import SolverImplicit, SolverXPBD

    if schedule == "implicit":
        return SolverImplicit(model, damping=damping)
    if schedule in WARM:  # the multipliers warm-started (SolverXPBD(warm_start=True)): Gauss-Seidel or Jacobi
        return SolverXPBD(model, substeps=substeps, iterations=iterations, damping=damping, schedule=WARM[schedule],
                          warm_start=True)
    return SolverXPBD(model, substeps=substeps, iterations=iterations, damping=damping, schedule=schedule)


def run_to_rest(model, poses, *, substeps, iterations, schedule, damping, frame_cap, fps=50.0):
    """Step the setting's solver (:func:`make_solver`) with the ramp, then the held pose, until rest, the jitter floor
    or the cap: (positions float64 [N, 3], frames, "rest" | "floor" | "cap", last change over 100 frames [m], ms per
    step, the schedule that ran)."""
    solver = make_solver(model, substeps, iterations, schedule, damping)
    control = model.control()
    sa, sb = model.state(), model.state()
    ring, step_s = [], []
    change, status, f = np.inf, "cap", 0
    best, best_frame = np.inf, 0
    for f in range(1, frame_cap + 1):
        control.set_hand(*poses[min(f, len(poses)) - 1])
        t0 = time.perf_counter()
        solver.step(sa, sb, control, 1.0 / fps)
        wp.synchronize_device(model.device)
        if f > 1:
            step_s.append(time.perf_counter() - t0)
        sa, sb = sb, sa
        ring.append(sa.q.numpy().astype(np.float64))
        if len(ring) > 101:
            ring.pop(0)
        if f >= RAMP + 100:
            change = float(np.abs(ring[-1] - ring[0]).max())
            if change <= STILL:
                status = "rest"
                break
            if change < 0.9 * best:
                best, best_frame = change, f
            elif f - best_frame >= FLOOR_FRAMES:
                status = "floor"  # the change has stopped shrinking: float32 jitter, not motion
                break
    ran = schedule if schedule == "implicit" or schedule in WARM else solver.schedule.value
    ms = 1e3 * np.asarray(step_s)
    costs = dict(ms_per_frame_mean=float(ms.mean()), ms_per_frame_ramp=float(ms[:RAMP - 1].mean()),
                 ms_per_frame_max=float(ms.max()))
    return ring[-1], f, status, change, float(np.median(ms)), ran, costs


def run_static(model, poses):
    """SolverStatic along the reference's path (the ramp's second half, then the held pose), each pose from the last
    equilibrium (decafsim.solvers.static.solve_equilibrium, timed after a warm-up pass): (positions float64 [N, 3],
    poses solved, "converged" | "not converged", ms per solve (mean over the poses), ms of the held pose's solve)."""
    from decafsim.solvers.static import solve_equilibrium

    control = model.control()
    control.set_hand(*poses[-1])
    res = solve_equilibrium(model, control, hand_path=poses[RAMP // 2:-1])
    per = [1e3 * s for s in res.seconds_per_solve]
    return res.x, len(per), "converged" if bool(np.all(res.converged)) else "not converged", float(np.mean(per)), per[-1]


def compare(model, control, eq, x, V):
    """Errors of x against the reference as % of its peak displacement, the energy ratio, the deepest penetration of
    a hand (the solver's ``hand_distance``) and of the skull (the reference's float64 signed distance) [mm]."""
    from decafsim.solvers import hand_distance
    from decafsim.solvers import reference as ref

    peak = float(np.linalg.norm(eq.x - V, axis=1).max())
    err = np.linalg.norm(x - eq.x, axis=1)
    pen = -min(0.0, float(hand_distance(model, control, x.astype(np.float32)).min()))
    prob = ref.problem(model, control)
    skull = 0.0
    for mesh in prob.meshes:
        v = np.asarray(mesh.vertices)
        skull = max(skull, -min(0.0, float((mesh.sdf(x[v])[0] - mesh.thickness).min())))
    return {"peak_mm": 1e3 * peak, "max_error_pct": 100.0 * float(err.max()) / peak,
            "rms_error_pct": 100.0 * float(np.sqrt(np.mean(err ** 2))) / peak, "max_error_mm": 1e3 * float(err.max()),
            "worst_vertex": int(np.argmax(err)), "energy_ratio": ref.energy(model, control, x) / eq.energy,
            "penetration_mm": 1e3 * pen, "skull_penetration_mm": 1e3 * skull,
            "peak_xpbd_mm": 1e3 * float(np.linalg.norm(x - V, axis=1).max())}


# ---------------------------------------------------------------------------------------------------------------
# the volumetric head (SolverVolumetric) against its float64 tet reference (decafsim.solvers.reference_tet)

VOL_CASES = ("vol_head", "vol_block")
VOL_SETTINGS = ("10x10:sequential", "40x10:sequential")
VOL_STILL = 1.0e-6
"""Volumetric rest: the largest node change over VOL_WINDOW frames [m] at most this (frames cost ~0.4 s on 2 cores)."""
VOL_WINDOW = 10
VOL_DEPTH = 0.008
"""The index finger's depth into the left cheek in vol_head [m] (the tissue over the cheekbone is ~10-15 mm thick)."""


def vol_head_case(depth=VOL_DEPTH):
    """The default volumetric head as bench_volumetric builds it (the packaged 10 mm tissue mesh, the scenario's SSD
    stiffness, neck pinned, corotated) with the default hand's index finger from 20 mm in front of the left cheek to
    ``depth`` [m] over RAMP frames, frictionless: (VolumetricHead, hand smooth, poses)."""
    from decafsim.assets import default_hand
    from decafsim.sim.scenario import scenario_from_dict
    from decafsim.sim.simulation import (
        hand_trajectory,
        load_scene_head,
        scene_stiffness,
    )
    from decafsim.sim.volumetric import VolumetricHead

    sc = scenario_from_dict({"frames": RAMP + 1, "hand": {"keyframes": [[0, -0.02], [RAMP, depth]]}})
    head = load_scene_head(sc)
    smap = scene_stiffness(sc, head, device="cpu")
    vh = VolumetricHead.from_surface(head.V, head.F, head.skull_V, head.skull_F, stiffness=smap,
                                     pinned=head.regions["neck"], edge_length=0.010)
    hand = default_hand(sc.hand["side"])
    poses = [(p.capsule_a, p.capsule_b, p.capsule_radius) for p in hand_trajectory(sc, head, hand)][1:]
    return vh, float(hand.sdf_smooth), poses


def vol_block_case():
    """A 40 x 30 x 12 mm block of 5 mm cells (E 10 kPa, nu 0.45), bottom kinematic, a 6 mm sphere pressed 3 mm into
    the top's centre."""
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
    from shapes import tet_block

    from decafsim.sim.volumetric import VolumetricHead

    P, T, kin, top = tet_block(8, 6, 3, 0.04, 0.03, lambda x: 0.012)
    vh = VolumetricHead.from_tets(P, T, kinematic=kin, skin_V=P[top], skin_F=np.zeros((0, 3), np.int64),
                                  youngs_modulus=1.0e4, poisson_ratio=0.45)
    return vh, 1.0e-4, _sphere_poses(np.array([0.02, 0.015, 0.012]), (0.0, 0.0, -1.0), 0.006, 0.003)


VOL_MAKERS = {"vol_head": vol_head_case, "vol_block": vol_block_case}


def vol_model(vh, smooth, capsules):
    from decafsim.sim.volumetric import VolumetricBuilder

    b = VolumetricBuilder()
    b.add_head(vh)
    if capsules:
        b.add_hand(capsules, smooth=smooth, friction_static=0.0, friction_kinetic=0.0)
    return b.finalize("cpu")


def vol_run_to_rest(model, poses, targets, *, substeps, iterations, schedule, damping, frame_cap, fps=50.0):
    """Step SolverVolumetric with the hand's ramp (``poses``, None: no hand) and the kinematic nodes' ramp from rest
    to ``targets`` [N, 3] (None: rest) over RAMP frames, then hold until the largest node change over VOL_WINDOW
    frames is <= VOL_STILL ("rest") or the cap: (nodes float64, frames, status, change [m], ms per frame, schedule)."""
    from decafsim.solvers import SolverVolumetric

    solver = SolverVolumetric(model, substeps=substeps, iterations=iterations, damping=damping, schedule=schedule,
                              material="corotated")
    control = model.control()
    rest = model.rest_q.numpy().astype(np.float64)
    sa, sb = model.state(), model.state()
    ring, step_s, change, status, f = [], [], np.inf, "cap", 0
    for f in range(1, frame_cap + 1):
        if poses is not None:
            control.set_hand(*poses[min(f, len(poses)) - 1])
        if targets is not None and f <= RAMP:
            control.set_pin_targets((rest + (targets - rest) * (f / RAMP)).astype(np.float32))
        t0 = time.perf_counter()
        solver.step(sa, sb, control, 1.0 / fps)
        if f > 1:
            step_s.append(time.perf_counter() - t0)
        sa, sb = sb, sa
        ring.append(sa.q.numpy().astype(np.float64))
        if len(ring) > VOL_WINDOW + 1:
            ring.pop(0)
        if f >= RAMP + VOL_WINDOW:
            change = float(np.abs(ring[-1] - ring[0]).max())
            if change <= VOL_STILL:
                status = "rest"
                break
    return ring[-1], f, status, change, 1e3 * float(np.median(step_s)), solver.schedule.value


@wp.kernel
def _scale_velocity(qd: wp.array(dtype=wp.vec3), factor: float):
    i = wp.tid()
    qd[i] = qd[i] * factor


def newton_run_to_rest(vh, targets, *, solver, substeps, iterations, damping, frame_cap, fps=50.0):
    """Newton 1.8's SolverXPBD or SolverVBD on the same tets (add_soft_mesh, the per-tet Lame parameters, the same
    masses; kinematic nodes mass 0, their positions ramped from rest to ``targets`` over RAMP frames), velocities
    scaled by max(0, 1 - damping h) after every substep (SolverVolumetric's damping); as vol_run_to_rest."""
    import newton

    from decafsim.sim.volumetric import lame_parameters

    mu, lam = lame_parameters(vh.youngs_modulus, vh.poisson_ratio)
    nb = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    nb.add_soft_mesh(pos=wp.vec3(0.0, 0.0, 0.0), rot=wp.quat_identity(), scale=1.0, vel=wp.vec3(0.0, 0.0, 0.0),
                     vertices=[wp.vec3(*map(float, v)) for v in vh.nodes], indices=vh.tets.reshape(-1).tolist(),
                     density=vh.density, k_mu=mu, k_lambda=lam, k_damp=0.0, particle_radius=0.0)
    kin = np.flatnonzero(vh.kinematic)
    for i in kin:
        nb.particle_mass[int(i)] = 0.0
    if solver == "vbd":
        nb.color()
    nm = nb.finalize(device="cpu")
    ns = (newton.solvers.SolverVBD if solver == "vbd" else newton.solvers.SolverXPBD)(nm, iterations=iterations)
    n0, n1, nc = nm.state(), nm.state(), nm.control()
    rest = vh.nodes.astype(np.float64)
    h = 1.0 / fps / substeps
    factor = max(0.0, 1.0 - damping * h)
    ring, step_s, change, status, f = [], [], np.inf, "cap", 0
    for f in range(1, frame_cap + 1):
        if f <= RAMP:
            q = n0.particle_q.numpy()
            q[kin] = rest[kin] + (targets[kin] - rest[kin]) * (f / RAMP)
            n0.particle_q.assign(q)
        t0 = time.perf_counter()
        for _ in range(substeps):
            n0.clear_forces()
            ns.step(n0, n1, nc, None, h)
            n0, n1 = n1, n0
            wp.launch(_scale_velocity, dim=nm.particle_count, inputs=[n0.particle_qd, factor], device="cpu")
        if f > 1:
            step_s.append(time.perf_counter() - t0)
        ring.append(n0.particle_q.numpy().astype(np.float64))
        if len(ring) > VOL_WINDOW + 1:
            ring.pop(0)
        if f >= RAMP + VOL_WINDOW:
            change = float(np.abs(ring[-1] - ring[0]).max())
            if change <= VOL_STILL or not np.isfinite(change):
                status = "rest" if np.isfinite(change) else "nan"
                break
    return ring[-1], f, status, change, 1e3 * float(np.median(step_s)), f"newton {newton.__version__}"


def vol_compare(prob, eq, x, rest):
    """Node errors of x against the reference as % of its peak displacement, the energy ratio, the deepest
    penetration of a skin point into the hand [mm]."""
    from decafsim.solvers import reference_tet as rt

    peak = float(np.linalg.norm(eq.x - rest, axis=1).max())
    err = np.linalg.norm(x - eq.x, axis=1)
    pen = 0.0
    for g, _, _, _ in rt._contacts(prob, x):
        pen = max(pen, -min(0.0, float(g.min(initial=0.0))))
    return {"peak_mm": 1e3 * peak, "max_error_pct": 100.0 * float(err.max()) / peak,
            "rms_error_pct": 100.0 * float(np.sqrt(np.mean(err ** 2))) / peak, "max_error_mm": 1e3 * float(err.max()),
            "worst_node": int(np.argmax(err)), "energy_ratio": rt.energy_tet(prob, None, x) / eq.energy,
            "penetration_mm": 1e3 * pen, "peak_solver_mm": 1e3 * float(np.linalg.norm(x - rest, axis=1).max())}


def vol_case(case, settings, *, damping, frame_cap, tol, peers, records, refs):
    """One volumetric case: the contact reference and SolverVolumetric with the hand (``case``); then the same
    problem with the reference's contact region prescribed (``case_prescribed``: the 4 nodes of every tet holding a
    skin point in contact kinematic at the reference's positions, no hand) for SolverVolumetric and, with
    ``peers``, Newton's SolverVBD and SolverXPBD, each against the reference of the corotated energy and against
    that of its own energy (``own_*``)."""
    from dataclasses import replace

    from decafsim.solvers import reference_tet as rt

    vh, smooth, poses = VOL_MAKERS[case]()
    model = vol_model(vh, smooth, poses[0][0].shape[0])
    rest = model.rest_q.numpy().astype(np.float64)
    control = model.control()
    control.set_hand(*poses[-1])
    t0 = time.perf_counter()
    eq = rt.equilibrium_tet(model, control, hand_path=poses[RAMP // 2:-1], tol=tol)
    ref_s = time.perf_counter() - t0
    prob = rt.problem_tet(model, control)
    peak = float(np.linalg.norm(eq.x - rest, axis=1).max())
    refs.append(dict(case=case, nodes=model.node_count, tets=model.tet_count, kinematic_nodes=int((~prob.free).sum()),
                     material="corotated", peak_mm=1e3 * peak, energy_J=eq.energy, kkt_residual_N=eq.kkt_residual,
                     violation_m=eq.violation, error_estimate_m=eq.error_estimate,
                     active_contacts=len(eq.active_contacts), newton_iterations=eq.iterations, converged=eq.converged,
                     seconds=ref_s))
    print(f"{case:<12} reference: {model.tet_count} tets, peak {1e3 * peak:.3f} mm, E {eq.energy:.4e} J, "
          f"{len(eq.active_contacts)} contacts, error estimate {eq.error_estimate:.1e} m, KKT {eq.kkt_residual:.1e} N, "
          f"{eq.iterations} Newton iterations, {ref_s:.1f} s", flush=True)

    def emit(rec):
        records.append(rec)
        print(f"{rec['case']:<12} {rec['setting']:<24} {rec['max_error_pct']:8.3f} {rec['rms_error_pct']:8.3f} "
              f"{rec['energy_ratio']:8.4f} {rec['frames']:7d} {rec['rest']:>5} {rec['change_m']:9.1e} "
              f"{rec['ms_per_frame']:9.2f}", flush=True)

    for S, I, schedule in settings:
        x, frames, status, change, ms, ran = vol_run_to_rest(model, poses, None, substeps=S, iterations=I,
                                                             schedule=schedule, damping=damping, frame_cap=frame_cap)
        emit(dict(case=case, solver="decafsim SolverVolumetric", contact="hand capsules on the embedded skin",
                  substeps=S, iterations=I, schedule=ran, setting=f"{S}x{I}:{ran}", nodes=model.node_count,
                  frames=frames, rest=status, change_m=change, ms_per_frame=ms, damping=damping,
                  **vol_compare(prob, eq, x, rest)))

    # the contact region prescribed: the same boundary for every method (Newton has no capsule contact)
    touched = np.zeros(len(rest), bool)
    if prob.hands:
        touched[np.concatenate([h.skin_nodes for h in prob.hands])[eq.active_contacts].ravel()] = True
    touched &= prob.free
    vh_p = replace(vh, kinematic=vh.kinematic | touched)
    model_p = vol_model(vh_p, smooth, 0)
    targets = np.where(touched[:, None], eq.x, rest)
    ctl_p = model_p.control()
    ctl_p.set_pin_targets(targets.astype(np.float32))
    pcase = f"{case}_prescribed"
    own = {}
    for mat in ("corotated", "newton_vbd", "newton_xpbd") if peers else ("corotated",):
        t0 = time.perf_counter()
        own[mat] = (rt.problem_tet(model_p, ctl_p, material=mat), rt.equilibrium_tet(model_p, ctl_p, material=mat, tol=tol))
        e = own[mat][1]
        refs.append(dict(case=pcase, nodes=model_p.node_count, tets=model_p.tet_count,
                         kinematic_nodes=int(vh_p.kinematic.sum()), prescribed_nodes=int(touched.sum()), material=mat,
                         peak_mm=1e3 * float(np.linalg.norm(e.x - rest, axis=1).max()), energy_J=e.energy,
                         kkt_residual_N=e.kkt_residual, error_estimate_m=e.error_estimate,
                         newton_iterations=e.iterations, converged=e.converged, seconds=time.perf_counter() - t0,
                         max_diff_from_contact_reference_pct=100.0 * float(np.linalg.norm(e.x - eq.x, axis=1).max()) / peak))
        print(f"{pcase:<12} reference ({mat}): {int(touched.sum())} prescribed nodes, differs from the contact "
              f"reference by {refs[-1]['max_diff_from_contact_reference_pct']:.3f} % of the peak, converged "
              f"{e.converged}", flush=True)
    pprob, peq = own["corotated"]
    runs = [("decafsim SolverVolumetric", "corotated", S, I, schedule) for S, I, schedule in settings]
    if peers:
        runs += [("newton SolverVBD", "newton_vbd", S, I, "vbd") for S, I, _ in settings[:1]]
        runs += [("newton SolverXPBD", "newton_xpbd", S, I, "xpbd") for S, I, _ in settings[:1]]
    for name, mat, S, I, schedule in runs:
        if name.startswith("newton"):
            x, frames, status, change, ms, ran = newton_run_to_rest(vh_p, targets, solver=schedule, substeps=S,
                                                                    iterations=I, damping=damping, frame_cap=frame_cap)
            setting = f"{S}x{I}:newton_{schedule}"
        else:
            x, frames, status, change, ms, ran = vol_run_to_rest(model_p, None, targets, substeps=S, iterations=I,
                                                                 schedule=schedule, damping=damping,
                                                                 frame_cap=frame_cap)
            setting = f"{S}x{I}:{ran}"
        rec = dict(case=pcase, solver=name, contact="contact region prescribed (kinematic nodes)", substeps=S,
                   iterations=I, schedule=ran, setting=setting, nodes=model_p.node_count, frames=frames, rest=status,
                   change_m=change, ms_per_frame=ms, damping=damping, energy=mat, **vol_compare(pprob, peq, x, rest))
        oprob, oeq = own[mat]
        o = vol_compare(oprob, oeq, x, rest)
        rec.update(own_max_error_pct=o["max_error_pct"], own_rms_error_pct=o["rms_error_pct"],
                   own_energy_ratio=o["energy_ratio"])
        emit(rec)


def _commit():
    from bench_solver import _commit as commit

    return commit()


def parse_settings(spec):
    """"10x10:sequential,40x10,static" -> [(10, 10, "sequential"), (40, 10, "sequential"), (0, 0, "static")]
    (schedule default sequential; "warm" / "jacobi_warm": sequential / jacobi with warm-started multipliers; "static":
    the quasi-static solve, SolverStatic; "implicit": SolverImplicit)."""
    out = []
    for item in filter(None, (s.strip() for s in spec.split(","))):
        if item in ("static", "implicit"):
            out.append((0, 0, item))
            continue
        size, _, schedule = item.partition(":")
        try:
            S, I = (int(v) for v in size.lower().split("x"))
        except ValueError:
            raise SystemExit(f"--settings: {item!r} is not SUBSTEPSxITERATIONS[:SCHEDULE]") from None
        out.append((S, I, schedule or "sequential"))
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cases", help=f"comma list of {', '.join(CASES)} (default all; --quick: the small ones)")
    parser.add_argument("--settings", help="comma list of SUBSTEPSxITERATIONS:SCHEDULE (default: 10x10, 40x10, "
                                           "100x10, 10x100, each sequential and jacobi; --quick: "
                                           f"{', '.join(QUICK_SETTINGS)})")
    parser.add_argument("--quick", action="store_true", help="the small cases, three settings, frame cap 400")
    parser.add_argument("--damping", type=float, default=100.0, help="SolverXPBD damping [1/s] (default 100)")
    parser.add_argument("--frame-cap", type=int, help="frames at most per run (default 3000; --quick 400)")
    parser.add_argument("--tol", type=float, default=1.0e-10, help="the reference's tolerance [m]")
    parser.add_argument("--vol-settings", help="volumetric cases (vol_head, vol_block): comma list of "
                                               f"SUBSTEPSxITERATIONS:SCHEDULE (default {','.join(VOL_SETTINGS)})")
    parser.add_argument("--vol-frame-cap", type=int, default=150, help="frames at most per volumetric run (150)")
    parser.add_argument("--no-newton", action="store_true", help="volumetric cases: no Newton peers")
    parser.add_argument("--json", help="write the results here")
    args = parser.parse_args(argv)
    wp.config.quiet = True
    wp.init()
    cases = args.cases.split(",") if args.cases else list(QUICK_CASES if args.quick else CASES)
    for c in cases:
        if c not in MAKERS and c not in VOL_MAKERS:
            raise SystemExit(f"--cases: unknown case {c!r}; expected some of {', '.join(CASES + VOL_CASES)}")
    settings = parse_settings(args.settings or ",".join(QUICK_SETTINGS if args.quick else SETTINGS))
    frame_cap = args.frame_cap or (400 if args.quick else 3000)
    device = wp.get_device("cpu")
    records, refs = [], []
    t_start = time.perf_counter()
    print(f"{'case':<12} {'setting':<18} {'max %':>8} {'RMS %':>8} {'E ratio':>8} {'frames':>7} {'rest':>5} "
          f"{'change m':>9} {'ms/frame':>9} {'ms ramp':>9}", flush=True)
    for case in cases:
        if case in VOL_MAKERS:
            vol_case(case, parse_settings(args.vol_settings or ",".join(VOL_SETTINGS)), damping=args.damping,
                     frame_cap=args.vol_frame_cap, tol=args.tol, peers=not args.no_newton, records=records, refs=refs)
            continue
        model, V, poses = MAKERS[case]()
        V = model.rest_q.numpy().astype(np.float64)
        eq, control, ref_s = reference(model, poses, tol=args.tol)
        peak = float(np.linalg.norm(eq.x - V, axis=1).max())
        refs.append(dict(case=case, vertices=model.vertex_count, elements=model.element_count, peak_mm=1e3 * peak,
                         energy_J=eq.energy, kkt_residual_N=eq.kkt_residual, violation_m=eq.violation,
                         error_estimate_m=eq.error_estimate, error_estimate_pct=100.0 * eq.error_estimate / peak,
                         active_contacts=len(eq.active_contacts), newton_iterations=eq.iterations,
                         converged=eq.converged, seconds=ref_s))
        print(f"{case:<12} reference: peak {1e3 * peak:.3f} mm, E {eq.energy:.4e} J, {len(eq.active_contacts)} "
              f"contacts, error estimate {eq.error_estimate:.1e} m, KKT {eq.kkt_residual:.1e} N, {eq.iterations} "
              f"Newton iterations, {eq.negative_pivots} negative pivots, {ref_s:.1f} s", flush=True)
        for S, I, schedule in settings:
            if schedule == "static":
                x, frames, status, ms, ms_held = run_static(model, poses)
                rec = dict(case=case, substeps=0, iterations=0, schedule="static", setting="static",
                           vertices=model.vertex_count, frames=frames, rest=status, change_per_100_frames_m=0.0,
                           ms_per_frame=ms, ms_held_pose=ms_held, **compare(model, control, eq, x, V))
                change = 0.0
            else:
                x, frames, status, change, ms, ran, costs = run_to_rest(model, poses, substeps=S, iterations=I,
                                                                        schedule=schedule, damping=args.damping,
                                                                        frame_cap=frame_cap)
                setting = ran if ran == "implicit" else f"{S}x{I}:{ran}"
                rec = dict(case=case, substeps=S, iterations=I, schedule=ran, setting=setting,
                           vertices=model.vertex_count, frames=frames, rest=status, change_per_100_frames_m=change,
                           ms_per_frame=ms, **costs, damping=args.damping, **compare(model, control, eq, x, V))
            rec["below_reference"] = bool(rec["energy_ratio"] < 1.0 - 1.0e-4 and rec["penetration_mm"] < 1e-3
                                          and rec["skull_penetration_mm"] < 1e-3)
            if rec["below_reference"]:
                print("  warning: the solver's rest state has less energy than the reference (another minimum)")
            records.append(rec)
            ramp = f" {rec['ms_per_frame_ramp']:9.2f}" if "ms_per_frame_ramp" in rec else ""
            print(f"{case:<12} {rec['setting']:<18} {rec['max_error_pct']:8.3f} {rec['rms_error_pct']:8.3f} "
                  f"{rec['energy_ratio']:8.4f} {frames:7d} {status:>5} {change:9.1e} {ms:9.2f}{ramp}", flush=True)
    print(f"total {time.perf_counter() - t_start:.0f} s")
    if args.json:
        doc = dict(benchmark="bench_accuracy", command=" ".join(["python", "benchmarks/bench_accuracy.py"] + list(
                   sys.argv[1:] if argv is None else argv)), commit=_commit(), device=str(device),
                   device_name=device.name, host=platform.node(), warp_version=wp.__version__, still_m=STILL,
                   ramp_frames=RAMP, frame_cap=frame_cap, references=refs, records=records)
        if any(c in VOL_MAKERS for c in cases):
            doc.update(vol_still_m=VOL_STILL, vol_window_frames=VOL_WINDOW, vol_frame_cap=args.vol_frame_cap,
                       vol_depth_m=VOL_DEPTH, load_average=os.getloadavg()[0], cpu_count=os.cpu_count())
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(doc, f, indent=2)


if __name__ == "__main__":
    main()
