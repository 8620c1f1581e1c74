"""SolverXPBD on CUDA vs CPU: the block kernel and the colour launches, capture, determinism, gradients.

Run on the GPU machine from the repository root (benchmarks/gpu/README.md); writes
``$OUT/check_solver_gpu.json``: per path the largest |q_cuda - q_cpu| [m] after a 6-frame
press of a 9 x 9 sheet, whether two CUDA runs are bitwise equal, the closest hand distance
[m]; capture vs eager; "ok" where a NaN injected into a tracking target, a capsule end or a rest length
raises SolverError naming the frame and kind (persistent, block and colour paths); relative CPU-vs-CUDA
differences of the Tape gradients. Timings belong
to bench_solver.py.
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

from decafsim.scene import SceneBuilder  # noqa: E402
from decafsim.solver import SolverXPBD, hand_distance  # noqa: E402
from shapes import grid  # noqa: E402  (tests/shapes.py)

OUT = os.environ.get("OUT", "/tmp")
GPU = os.environ.get("CHECK_DEVICE", "cuda:0")  # "cpu" runs the script logic here (block_dim -> 1)
R = {"device": None}


def finger(depth, x=0.02, z=0.02):
    tip = np.array([x, -depth, z])
    a = np.array([tip + [0, 0.006, 0], tip + [0.004, 0.02, 0.004]])
    b = np.array([tip + [0.004, 0.02, 0.004], tip + [0.01, 0.035, 0.012]])
    return a, b, np.array([[0.005, 0.0055], [0.0055, 0.006]])


def press(device, method="gauss_seidel", frames=6, requires_grad=False, block_dim=None, persistent=False, registers=None,
          shared=False, scenes=1, lanes=0, kind=None, n=9):
    """``scenes`` > 1: replicas with stiffness scales 1, 0.2, 5, ... and the finger 3 mm further along x per scene.
    ``n``: an n x n sheet, 5 mm spacing (72: 5,184 vertices, as many as a head)."""
    V, F = grid(n, n, 0.005)
    ij = np.arange(len(V))
    b = SceneBuilder(gravity=(0, -9.81, 0))
    b.add_head(V, F, stiffness=0.4, pinned=(ij // n == 0) | (ij // n == n - 1), track_weight=0.05)
    b.add_hand(2)
    if scenes > 1:
        b.replicate(scenes)
    m = b.finalize(device)
    if scenes > 1:
        m.stiffness_scale.assign(np.resize(np.array([1.0, 0.2, 5.0], np.float32), scenes))
    # on CPU (the reference) block_dim None: the sequential kernel, same order as the block kernel
    s = SolverXPBD(m, substeps=5, iterations=5, method=method, block_dim=block_dim if device != "cpu" else None,
                   persistent=persistent and device != "cpu", block_registers=registers if device != "cpu" else None,
                   block_shared=shared if device != "cpu" else False,
                   persistent_lanes=lanes if device != "cpu" and persistent else None)
    if lanes and device != "cpu":
        assert s._gather_kind == "shared", s._gather_kind  # the incidences fit one block per SM
        kind = kind or ""  # bench_solver.py's letters: "m" kernels/xpbd_gather.py; "i", "g", "f" the shared kernel's
        s._gather_kind = "memory" if "m" in kind else s._gather_kind
        s._shared_capsules, s._acq_rel_barrier, s._dataflow = "g" not in kind, "f" not in kind, "b" not in kind
        s._fast_math = "p" not in kind
        if "i" in kind:
            assert s._use_incidence_layout(), "the incidence layout fits"
    sa, sb, c = m.state(), m.state(), m.control()
    for f in range(frames):
        for k in range(scenes):
            c.set_hand(*finger(0.004 * min(f + 1, 4) / 4, x=0.02 + 0.003 * k), scene=k if scenes > 1 else None)
        s.step(sa, sb, c, 0.02)
        sa, sb = sb, sa
    return sa.q.numpy(), hand_distance(m, c, sa.q).min()


def checks():
    # block_dim 1024 does not launch on an H200 ("too many resources requested": the kernel's registers)
    paths = [("gauss_seidel", 256, False, None, True), ("gauss_seidel", 256, False, 80, "xyz"),
             ("gauss_seidel", 256, False, None, False), ("gauss_seidel", 512, False, None, False),
             ("gauss_seidel", 128, False, 64, False), ("gauss_seidel", 0, False, None, False),
             ("jacobi", None, False, None, False)]
    # (..., lanes): the vertex-gathered persistent kernel with that many lanes per vertex
    # (the solver's choice, kernels/xpbd_gather_shared.py; "m": kernels/xpbd_gather.py, the state in memory;
    # the shared kernel with "i": its incidence layout, "g": the contact tables in global memory, "f": the
    # fence barrier, "b": grid barriers instead of tagged positions; bench_solver.parse_method's letters)
    # (..., n): the sheet's side; 72 (5,184 vertices) gives the shared kernel head-sized blocks (~480 threads)
    paths = [p + (0, None, 9) for p in paths] + [("jacobi", None, True, None, False, lanes, kind, 9)
                                                 for lanes in (2, 4, 8, 16, 32) for kind in (None, "m", "i")]
    paths += [("jacobi", None, True, None, False, 8, kind, 9) for kind in ("g", "f", "igf")]
    paths += [("jacobi", None, True, None, False, 8, kind, 72) for kind in (None, "i", "igf")]
    paths += [("jacobi", None, True, None, False, 4, kind, 72) for kind in (None, "b")]  # the default lanes, head-sized blocks
    paths += [("jacobi", None, True, None, False, lanes, "b", 9) for lanes in (4, 8)]
    paths += [("jacobi", None, True, None, False, 4, "p", n) for n in (9, 72)]  # IEEE div, sqrt, exp (no fast math)
    for method, bd, pers, regs, sh, lanes, kind, n in paths:
        tag = (f"{method}_{'persistent' if pers else bd}{f'r{regs}' if regs else ''}{('s3' if sh == 'xyz' else 's') if sh else ''}"
               f"{f'_gather{lanes}' if lanes else ''}{kind or ''}{'_head' if n != 9 else ''}")
        if os.environ.get("CHECK_ONLY", "") not in tag:  # e.g. CHECK_ONLY=jacobi: those paths only
            continue
        if os.environ.get("CHECK_TAGS") and tag not in os.environ["CHECK_TAGS"].split(","):  # exactly these paths
            continue
        try:
            qc, _ = press("cpu", method, n=n)
            qg, pen = press(GPU, method, block_dim=bd, persistent=pers, registers=regs, shared=sh, lanes=lanes, kind=kind, n=n)
            qg2, _ = press(GPU, method, block_dim=bd, persistent=pers, registers=regs, shared=sh, lanes=lanes, kind=kind, n=n)
        except Exception as e:  # noqa: BLE001  (report it, check the other paths)
            R[f"{tag}_error"] = repr(e)[:300]
            continue
        R[f"cpu_vs_cuda_{tag}_max_m"] = float(np.abs(qc - qg).max())
        R[f"cuda_deterministic_{tag}"] = bool(np.array_equal(qg, qg2))
        R[f"cuda_min_hand_distance_{tag}_m"] = float(pen)
    # three scenes of different stiffness: every block reads the one scene's element list
    for bd, regs, sh in ((256, 80, "xyz"), (256, None, False)) if not os.environ.get("CHECK_ONLY") else ():
        tag = f"gauss_seidel_{bd}{f'r{regs}' if regs else ''}{'s3' if sh else ''}_x3"
        try:
            qc, _ = press("cpu", scenes=3)
            qg, _ = press(GPU, block_dim=bd, registers=regs, shared=sh, scenes=3)
        except Exception as e:  # noqa: BLE001
            R[f"{tag}_error"] = repr(e)[:300]
            continue
        R[f"cpu_vs_cuda_{tag}_max_m"] = float(np.abs(qc - qg).max())
        R[f"scene_spread_{tag}_m"] = float(np.abs(qc.reshape(3, -1, 3)[1] - qc.reshape(3, -1, 3)[2]).max())
    # capture == eager on CUDA
    V, F = grid(9, 9, 0.005)
    b = SceneBuilder(gravity=(0, -9.81, 0))
    b.add_head(V, F, stiffness=0.4, pinned=np.arange(81) < 9)
    b.add_hand(2)
    m = b.finalize(GPU)
    # the default Gauss-Seidel and the persistent Jacobi kernel (its blocks' versions go on across the graph's replays)
    for key, kw in (("", {}), ("_persistent", dict(method="jacobi", persistent=True))):
        s = SolverXPBD(m, substeps=4, iterations=4, **kw)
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
        for _ in range(3):
            wp.capture_launch(cap.graph)
        R[f"cuda_capture_vs_eager{key}_max_m"] = float(np.abs(sa.q.numpy() - ea.q.numpy()).max())


def nan_checks():
    """A NaN in a tracking target, a capsule end or a rest length raises SolverError naming frame 0 and the
    kind on the CUDA frame kernels too (built with fast math, whose approximate operations keep NaN)."""
    from decafsim.errors import SolverError
    from test_solver_engine import _nan_case

    paths = (("persistent", dict(method="jacobi", persistent=True)),
             ("block", dict(block_dim=1 if GPU == "cpu" else 256)), ("colours", dict(block_dim=0)))
    for label, kw in paths:
        for what in ("tracking", "contact", "stretch"):
            s, sa, sb, c = _nan_case(what, GPU, **kw)
            try:
                s.step(sa, sb, c, 0.02)
                R[f"nan_{label}_{what}"] = "no error raised"
            except SolverError as e:
                msg = str(e)
                R[f"nan_{label}_{what}"] = "ok" if "frame 0" in msg and f"'{what}" in msg else f"message: {msg[:200]}"


def grad_checks():
    # gradients on CUDA vs CPU (tape), both methods: Jacobi's atomic sums make its CUDA result order-dependent
    import test_solver_grad as G

    def grads(device, method):
        bb = SceneBuilder(gravity=(0.0, -9.81, 0.0))
        bb.add_head(G.V, G.F, stiffness=G.S0, pinned=G.PIN, track_weight=0.1, stretch_compliance_range=(3e-3, 3e-1),
                    bend_compliance_range=(1e2, 1e4))
        bb.add_hand(2, friction_static=0.0, friction_kinetic=0.0, smooth=1e-3)
        m = bb.finalize(device, requires_grad=True)
        c = m.control()
        c.set_hand(G.CA, G.CB, G.CR)
        c.set_track_targets(G.TARGET)
        solver = SolverXPBD(m, substeps=G.S, iterations=G.I, tape_frames=G.K, method=method)
        states = [m.state() for _ in range(G.K + 1)]
        tape = wp.Tape()
        with tape:
            for k in range(G.K):
                solver.step(states[k], states[k + 1], c, 0.02)
        tape.backward(grads={states[G.K].q: wp.array(G.W, dtype=wp.vec3, device=device)})
        return m.vertex_stiffness.grad.numpy(), c.track_target.grad.numpy(), c.capsule_a1.grad.numpy()

    for method, key in (("jacobi", "grad_cpu_vs_cuda_rel_jacobi"), ("gauss_seidel", "grad_cpu_vs_cuda_rel")):
        gc, gg = grads("cpu", method), grads(GPU, method)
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
