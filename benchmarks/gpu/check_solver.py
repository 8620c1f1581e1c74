"""SolverXPBD on CUDA vs CPU: every CUDA schedule against the CPU's, capture, determinism, NaN errors, gradients.

Run on the GPU machine from the repository root (benchmarks/gpu/README.md); writes
``$OUT/check_solver_gpu.json``: per CUDA schedule (auto, coloured, block, jacobi, persistent; on a 9 x 9
sheet and on a 72 x 72 one, 5,184 vertices as many as a head, "_head") the largest |q_cuda - q_cpu| [m]
after a 6-frame press against the CPU schedule of the same iteration (SEQUENTIAL for Gauss-Seidel, JACOBI
for Jacobi), whether two CUDA runs are bitwise equal, the closest hand distance [m] and the schedule AUTO
took; BLOCK and AUTO on 3 and 64 scenes of different stiffness; the warm start (``warm_start=True``: AUTO's
PERSISTENT, COLOURED or BLOCK, and the colour and Jacobi launches, against the CPU schedule of the same iteration,
tags "warm", "warm_head", "warm_x3", "warm_x64", "warm_coloured_head", "warm_jacobi_head"); capture vs eager;
"ok" where a NaN injected into a tracking target, a capsule end or a rest length raises SolverError naming the frame and kind (every
CUDA schedule); relative CPU-vs-CUDA differences of the Tape gradients (COLOURED and JACOBI). CHECK_ONLY (a
substring) or CHECK_TAGS (a comma list) narrows the per-schedule checks to those tags. Timings belong to
bench_solver.py.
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

from decafsim.sim.scene import SceneBuilder  # noqa: E402
from decafsim.solvers import SolverXPBD, hand_distance  # noqa: E402
from shapes import grid  # noqa: E402  (tests/shapes.py)

OUT = os.environ.get("OUT", "/tmp")
GPU = os.environ.get("CHECK_DEVICE", "cuda:0")  # "cpu" runs the script logic here (persistent: recorded as an error)
SCHEDULES = ("auto", "coloured", "block", "jacobi", "persistent")
"""The schedules CUDA runs (SEQUENTIAL is the CPU's)."""
R = {"device": None}


def finger(depth, x=0.02, z=0.02):
    tip = np.array([x, -depth, z])
    a = np.array([tip + [0, 0.006, 0], tip + [0.004, 0.02, 0.004]])
    b = np.array([tip + [0.004, 0.02, 0.004], tip + [0.01, 0.035, 0.012]])
    return a, b, np.array([[0.005, 0.0055], [0.0055, 0.006]])


def press(device, schedule="sequential", frames=6, requires_grad=False, scenes=1, n=9, warm_start=False):
    """``scenes`` > 1: replicas with stiffness scales 1, 0.2, 5, ... and the finger 3 mm further along x per scene.
    ``n``: an n x n sheet, 5 mm spacing (72: 5,184 vertices, as many as a head). Returns the final positions, the
    closest hand distance [m] and the solver."""
    V, F = grid(n, n, 0.005)
    ij = np.arange(len(V))
    b = SceneBuilder(gravity=(0, -9.81, 0))
    b.add_head(V, F, stiffness=0.4, pinned=(ij // n == 0) | (ij // n == n - 1), track_weight=0.05)
    b.add_hand(2)
    if scenes > 1:
        b.replicate(scenes)
    m = b.finalize(device, requires_grad=requires_grad)
    if scenes > 1:
        m.stiffness_scale.assign(np.resize(np.array([1.0, 0.2, 5.0], np.float32), scenes))
    s = SolverXPBD(m, substeps=5, iterations=5, schedule=schedule, warm_start=warm_start)
    sa, sb, c = m.state(), m.state(), m.control()
    for f in range(frames):
        for k in range(scenes):
            c.set_hand(*finger(0.004 * min(f + 1, 4) / 4, x=0.02 + 0.003 * k), scene=k if scenes > 1 else None)
        s.step(sa, sb, c, 0.02)
        sa, sb = sb, sa
    return sa.q.numpy(), hand_distance(m, c, sa.q).min(), s


def cpu_reference(solver):
    """The CPU schedule of the same iteration as ``solver``'s: SEQUENTIAL (Gauss-Seidel, the same colour order as
    COLOURED and BLOCK) or JACOBI (mass splitting, as PERSISTENT)."""
    return "jacobi" if solver.method == "jacobi" else "sequential"


def _selected(tag):
    if os.environ.get("CHECK_ONLY", "") not in tag:  # e.g. CHECK_ONLY=persistent: those paths only
        return False
    return not os.environ.get("CHECK_TAGS") or tag in os.environ["CHECK_TAGS"].split(",")  # exactly these paths


def checks():
    for schedule in SCHEDULES:
        for n in (9, 72):  # 72: the persistent kernel's blocks as for a head
            tag = f"{schedule}{'_head' if n != 9 else ''}"
            if not _selected(tag):
                continue
            try:
                qg, pen, s = press(GPU, schedule, n=n)
                qg2, _, _ = press(GPU, schedule, n=n)
                ref = cpu_reference(s)
                qc, _, _ = press("cpu", ref, n=n)
            except Exception as e:  # noqa: BLE001  (report it, check the other paths)
                R[f"{tag}_error"] = repr(e)[:300]
                continue
            R[f"schedule_{tag}"] = f"{s.schedule.value}: {s.schedule_reason}"
            R[f"cpu_vs_cuda_{tag}_max_m"] = float(np.abs(qc - qg).max())
            R[f"cpu_reference_{tag}"] = ref
            R[f"cuda_deterministic_{tag}"] = bool(np.array_equal(qg, qg2))
            R[f"cuda_min_hand_distance_{tag}_m"] = float(pen)
    # several scenes of different stiffness: every block reads the one scene's element list (64: AUTO's BLOCK)
    for schedule, scenes in (("block", 3), ("auto", 64)):
        tag = f"{schedule}_x{scenes}"
        if not _selected(tag):
            continue
        try:
            qg, _, s = press(GPU, schedule, scenes=scenes)
            qc, _, _ = press("cpu", cpu_reference(s), scenes=scenes)
        except Exception as e:  # noqa: BLE001
            R[f"{tag}_error"] = repr(e)[:300]
            continue
        R[f"schedule_{tag}"] = f"{s.schedule.value}: {s.schedule_reason}"
        R[f"cpu_vs_cuda_{tag}_max_m"] = float(np.abs(qc - qg).max())
        R[f"scene_spread_{tag}_m"] = float(np.abs(qc.reshape(scenes, -1, 3)[1] - qc.reshape(scenes, -1, 3)[2]).max())
    # warm-started multipliers: AUTO (PERSISTENT for one scene, COLOURED for 3, BLOCK for 64) and the colour and Jacobi
    # launches on CUDA against the CPU schedule of the same iteration
    for schedule, n, scenes in (("auto", 9, 1), ("auto", 72, 1), ("auto", 9, 3), ("auto", 9, 64), ("coloured", 72, 1),
                                ("jacobi", 72, 1)):
        tag = ("warm" + ("" if schedule == "auto" else f"_{schedule}") + ("_head" if n != 9 else "")
               + (f"_x{scenes}" if scenes > 1 else ""))
        if not _selected(tag):
            continue
        try:
            qg, pen, s = press(GPU, schedule, n=n, scenes=scenes, warm_start=True)
            qg2, _, _ = press(GPU, schedule, n=n, scenes=scenes, warm_start=True)
            qc, _, _ = press("cpu", cpu_reference(s), n=n, scenes=scenes, warm_start=True)
        except Exception as e:  # noqa: BLE001
            R[f"{tag}_error"] = repr(e)[:300]
            continue
        R[f"schedule_{tag}"] = f"{s.schedule.value}: {s.schedule_reason}"
        R[f"cpu_vs_cuda_{tag}_max_m"] = float(np.abs(qc - qg).max())
        R[f"cuda_deterministic_{tag}"] = bool(np.array_equal(qg, qg2))
        R[f"cuda_min_hand_distance_{tag}_m"] = float(pen)
    # capture == eager on CUDA
    V, F = grid(9, 9, 0.005)
    b = SceneBuilder(gravity=(0, -9.81, 0))
    b.add_head(V, F, stiffness=0.4, pinned=np.arange(81) < 9)
    b.add_hand(2)
    m = b.finalize(GPU)
    # AUTO and the one-launch schedules (the persistent kernel's blocks' versions go on across the graph's replays)
    for schedule, warm in (("auto", False), ("block", False), ("persistent", False), ("persistent", True)):
        name = schedule + ("_warm" if warm else "")
        try:
            s = SolverXPBD(m, substeps=4, iterations=4, schedule=schedule, warm_start=warm)
        except Exception as e:  # noqa: BLE001
            R[f"cuda_capture_vs_eager_{name}_error"] = repr(e)[:300]
            continue
        c = m.control()
        c.set_hand(*finger(0.003))
        ea, eb = m.state(), m.state()
        s.step(ea, eb, c, 0.02)
        ea, eb = m.state(), m.state()
        for _ in range(6):
            s.step(ea, eb, c, 0.02)
            ea, eb = eb, ea
        sa, sb = m.state(), m.state()
        with wp.ScopedCapture(device=GPU) as cap:
            s.step(sa, sb, c, 0.02)
            s.step(sb, sa, c, 0.02)
        sa.q.assign(m.rest_q)
        sa.qd.zero_()
        sa.multipliers.zero_()
        sa.track_multipliers.zero_()
        for _ in range(3):
            wp.capture_launch(cap.graph)
        R[f"cuda_capture_vs_eager_{name}_max_m"] = float(np.abs(sa.q.numpy() - ea.q.numpy()).max())
        R[f"schedule_capture_{name}"] = s.schedule.value


def nan_checks():
    """A NaN in a tracking target, a capsule end or a rest length raises SolverError naming frame 0 and the
    kind on every CUDA schedule too (the one-launch kernels built with fast math, whose approximate operations
    keep NaN)."""
    from decafsim.errors import SolverError
    from test_solver_engine import _nan_case

    for schedule in SCHEDULES[1:]:
        for what in ("tracking", "contact", "stretch"):
            try:
                s, sa, sb, c = _nan_case(what, GPU, schedule=schedule)
            except SolverError as e:  # e.g. persistent with CHECK_DEVICE=cpu
                R[f"nan_{schedule}_{what}"] = f"construction: {str(e)[:200]}"
                continue
            try:
                s.step(sa, sb, c, 0.02)
                R[f"nan_{schedule}_{what}"] = "no error raised"
            except SolverError as e:
                msg = str(e)
                R[f"nan_{schedule}_{what}"] = "ok" if "frame 0" in msg and f"'{what}" in msg else f"message: {msg[:200]}"


def grad_checks():
    # gradients on CUDA vs CPU (tape), both differentiable schedules: Jacobi's atomic sums make its CUDA result
    # order-dependent
    import test_solver_grad as G

    def grads(device, schedule):
        bb = SceneBuilder(gravity=(0.0, -9.81, 0.0))
        bb.add_head(G.V, G.F, stiffness=G.S0, pinned=G.PIN, track_weight=0.1, stretch_compliance_range=(3e-3, 3e-1),
                    bend_compliance_range=(1e2, 1e4))
        bb.add_hand(2, friction_static=0.0, friction_kinetic=0.0, smooth=1e-3)
        m = bb.finalize(device, requires_grad=True)
        c = m.control()
        c.set_hand(G.CA, G.CB, G.CR)
        c.set_track_targets(G.TARGET)
        solver = SolverXPBD(m, substeps=G.S, iterations=G.I, tape_frames=G.K, schedule=schedule)
        states = [m.state() for _ in range(G.K + 1)]
        tape = wp.Tape()
        with tape:
            for k in range(G.K):
                solver.step(states[k], states[k + 1], c, 0.02)
        tape.backward(grads={states[G.K].q: wp.array(G.W, dtype=wp.vec3, device=device)})
        return m.vertex_stiffness.grad.numpy(), c.track_target.grad.numpy(), c.capsule_a1.grad.numpy()

    for schedule, key in (("jacobi", "grad_cpu_vs_cuda_rel_jacobi"), ("coloured", "grad_cpu_vs_cuda_rel")):
        gc, gg = grads("cpu", schedule), grads(GPU, schedule)
        R[key] = [float(np.abs(a - b).max() / max(np.abs(a).max(), 1e-12)) for a, b in zip(gc, gg)]


def main():
    wp.init()
    R["device"] = wp.get_device(GPU).name
    t = time.time()
    for name, fn in (("checks", checks), ("nan", nan_checks), ("grad", grad_checks)):
        if name == "grad" and os.environ.get("SKIP_GRAD"):
            continue
        try:
            fn()
        except Exception as e:  # noqa: BLE001  (report every failure, run the rest)
            R[f"{name}_error"] = repr(e)[:300]
    R["seconds"] = time.time() - t
    print(json.dumps(R, indent=1), flush=True)
    with open(os.path.join(OUT, "check_solver_gpu.json"), "w") as f:
        json.dump(R, f, indent=1)


if __name__ == "__main__":
    main()
