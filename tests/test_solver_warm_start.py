"""SolverXPBD(warm_start=True) on the CPU: multipliers kept from substep to substep (kernels/xpbd_sequential.py), so
the rest state is the energy's equilibrium and not the substep's bias: against the float64 static minimiser and a
closed form, the frame a function of its input State, bad settings refused."""

import numpy as np
import pytest

from decafsim.errors import SolverError
from decafsim.sim.scene import SceneBuilder
from decafsim.solvers import Schedule, SolverXPBD
from decafsim.solvers import reference as ref
from shapes import grid
from test_implicit_solver import gravity_sheet
from test_solver_physics import rotated_track_sheet

FPS = 50.0


def _sphere(depth):
    """A 30 mm sphere (a capsule with equal end points) whose lowest point is ``depth`` [m] below the sheet's plane."""
    c = np.array([[0.015, 0.03 - depth, 0.015]], np.float32)
    return c, c.copy(), np.array([[0.03, 0.03]], np.float32)


def _press(solver, model, depth, frames, ramp=5):
    """The sphere lowered from 1 mm above the sheet to ``depth`` over ``ramp`` frames, then held: positions [N, 3]."""
    control = model.control()
    sa, sb = model.state(), model.state()
    for f in range(frames):
        control.set_hand(*_sphere(-1.0e-3 + (depth + 1.0e-3) * min(1.0, (f + 1) / ramp)))
        solver.step(sa, sb, control, 1.0 / FPS)
        sa, sb = sb, sa
    return sa.q.numpy().astype(np.float64)


@pytest.mark.parametrize("k", [(300.0, 3.0e-3), (3000.0, 3.0e-2)])
def test_warm_start_rests_at_the_static_equilibrium(k):
    """A 30 mm sphere 3 mm into the sheet under gravity, held with damping 100 1/s: at 10 x 10 the warm-started state
    after 240 frames is the float64 minimiser of the same energy within 0.1 % of the peak displacement (measured 0.008
    and 0.055 %; the stiffer sheet still converging), while the multipliers restarted every substep (the default) rest
    more than 1 % away (measured 5.1 and 6.3 %)."""
    model, V = gravity_sheet(*k)
    control = model.control()
    control.set_hand(*_sphere(0.003))
    eq = ref.equilibrium(model, control, tol=1e-10)
    peak = float(np.linalg.norm(eq.x - V, axis=1).max())
    x = _press(SolverXPBD(model, damping=100.0, warm_start=True), model, 0.003, 240)
    err = float(np.linalg.norm(x - eq.x, axis=1).max())
    assert err <= 1.0e-3 * peak, (f"k {k}: warm-started rest vs the static minimiser {err * 1e6:.3f} um = "
                                  f"{100 * err / peak:.4f} % of the {peak * 1e3:.3f} mm peak")
    cold = _press(SolverXPBD(model, damping=100.0), model, 0.003, 60)
    err_cold = float(np.linalg.norm(cold - eq.x, axis=1).max())
    assert err_cold > 0.01 * peak, (f"k {k}: the cold start rests {100 * err_cold / peak:.3f} % from the minimiser: "
                                    f"this case no longer shows the bias the warm start removes")


def test_warm_start_hangs_at_the_closed_form():
    """A 0.1 g vertex hanging from two pinned vertices (alpha 2 m/N per edge) settles where 2 (l - l0) / alpha cos(theta)
    = m g: within 1e-5 relative warm-started (float32 positions; the cold start's error here is ~1e-3)."""
    a, b, m, g, alpha = 0.01, 0.01, 1.0e-4, 9.81, 2.0
    V = np.array([[-a, 0.0, 0.0], [a, 0.0, 0.0], [0.0, -b, 0.0]])
    bld = SceneBuilder(gravity=(0.0, -g, 0.0))
    bld.add_head(V, np.array([[0, 2, 1]]), stiffness=1.0, pinned=np.array([True, True, False]), mass=m,
                 stretch_compliance_range=(alpha, alpha))
    model = bld.finalize("cpu")
    l0 = np.hypot(a, b)
    d = 0.0  # the drop: 2 (sqrt(a^2 + (b + d)^2) - l0) / alpha * (b + d) / sqrt(...) = m g, by Newton's method
    for _ in range(60):
        L = np.hypot(a, b + d)
        f = 2.0 * (L - l0) / alpha * (b + d) / L - m * g
        df = 2.0 / alpha * ((b + d) ** 2 / L ** 2 + (L - l0) / L * (1.0 - (b + d) ** 2 / L ** 2))
        d -= f / df
    solver = SolverXPBD(model, damping=20.0, warm_start=True)
    sa, sb, control = model.state(), model.state(), model.control()
    for _ in range(150):
        solver.step(sa, sb, control, 1.0 / FPS)
        sa, sb = sb, sa
    drop = -(float(sa.q.numpy()[2, 1]) - V[2, 1])
    assert abs(drop / d - 1.0) < 1.0e-5, f"drop {drop * 1e3:.6f} mm, closed form {d * 1e3:.6f} mm"


def test_stiff_tracking_stays_stable_when_warm_started():
    """A free sheet pulled by stiff tracking (weight 1: h^2 k / m = 40 per vertex) to rigidly moved targets: the tracking
    part of each vertex's scale is taken at gain 1, so the warm start stays finite and approaches the targets (the
    tracking counted at the elements' gain 64 diverged by frame 7, at 16 by frame 29). It is slow there: 0.38 mm away
    after 30 frames, where the restart is on the targets (1e-9 m)."""
    model, control, target = rotated_track_sheet()
    solver = SolverXPBD(model, damping=10.0, warm_start=True)
    sa, sb = model.state(), model.state()
    errors = []
    for _ in range(30):
        solver.step(sa, sb, control, 1.0 / FPS)
        sa, sb = sb, sa
        errors.append(float(np.linalg.norm(sa.q.numpy() - target, axis=1).max()))
    assert errors[-1] < 1.0e-3 and errors[-1] < errors[0], (
        f"distance to the targets [mm] at frames 1, 10, 30: {1e3 * errors[0]:.4f}, {1e3 * errors[9]:.4f}, "
        f"{1e3 * errors[-1]:.4f}")


def test_the_scaled_move_is_stable_where_the_full_move_diverges():
    """A 15 x 15 sheet (3 mm, border pinned, k 5000 N/m and 0.05 N m, no gravity) with a 12 mm sphere pressed 4 mm over
    10 frames: at the default gain the warm start stays finite; with the move almost unscaled (gain 1e9: backward
    Euler's own start) it diverges by frame 9, and the error names the warm start and its gain instead of the input."""
    n = 15
    V, F = grid(n, n, 0.003)
    ij = np.arange(n * n)
    border = (ij // n == 0) | (ij // n == n - 1) | (ij % n == 0) | (ij % n == n - 1)
    bld = SceneBuilder()
    bld.add_head(V, F, pinned=border, stretch_compliance_range=(1.0 / 5000.0,) * 2, bend_compliance_range=(20.0, 20.0))
    bld.add_hand(1, smooth=1.0e-3, friction_static=0.0, friction_kinetic=0.0)
    model = bld.finalize("cpu")
    centre = V[(n // 2) * n + n // 2]

    def press(solver, frames=30):
        control = model.control()
        sa, sb = model.state(), model.state()
        for f in range(frames):
            c = (centre - [0.0, 0.012 - 0.004 * min(1.0, (f + 1) / 10), 0.0])[None]
            control.set_hand(c, c.copy(), np.array([[0.012, 0.012]]))
            solver.step(sa, sb, control, 1.0 / FPS)
            sa, sb = sb, sa
        return sa.q.numpy()

    q = press(SolverXPBD(model, damping=100.0, warm_start=True))
    assert np.isfinite(q).all() and np.abs(q - V).max() < 0.01, f"largest displacement {np.abs(q - V).max():.3e} m"
    with pytest.raises(SolverError, match="warm-started multipliers .* lower warm_start_gain"):
        press(SolverXPBD(model, damping=100.0, warm_start=True, warm_start_gain=1.0e9))


def test_a_warm_frame_is_a_function_of_its_input_state():
    """The multipliers travel in the State: stepping a copy of a loaded state gives bitwise the same frame, multipliers
    included, and a fresh solver continues a run exactly where the first left it."""
    model, _ = gravity_sheet(3000.0, 3.0e-2)
    control = model.control()
    control.set_hand(*_sphere(0.002))
    solver = SolverXPBD(model, damping=100.0, warm_start=True)
    sa, sb = model.state(), model.state()
    for _ in range(4):
        solver.step(sa, sb, control, 1.0 / FPS)
        sa, sb = sb, sa
    assert np.abs(sa.multipliers.numpy()).max() > 0.0, "a loaded sheet should carry non-zero multipliers"
    copy, out1, out2 = model.state(), model.state(), model.state()
    copy.assign(sa)
    solver.step(sa, out1, control, 1.0 / FPS)
    SolverXPBD(model, damping=100.0, warm_start=True).step(copy, out2, control, 1.0 / FPS)
    for name in ("q", "qd", "multipliers", "track_multipliers"):
        x1, x2 = getattr(out1, name).numpy(), getattr(out2, name).numpy()
        assert np.array_equal(x1, x2), f"{name}: the two frames differ by {np.abs(x1 - x2).max():.3e}"


def test_warm_start_settings_are_checked():
    model, _ = gravity_sheet(300.0, 3.0e-3)
    with pytest.raises(SolverError, match="'persistent' is a CUDA kernel"):
        SolverXPBD(model, schedule="persistent", warm_start=True)
    assert SolverXPBD(model, warm_start=True).schedule is Schedule.SEQUENTIAL
    for schedule in ("block", "coloured", "jacobi"):
        assert SolverXPBD(model, schedule=schedule, warm_start=True).schedule.value == schedule
    taped = SceneBuilder()
    taped.add_head(*grid(4, 4, 0.01))
    taped = taped.finalize("cpu", requires_grad=True)
    assert SolverXPBD(taped, warm_start=True).schedule is Schedule.COLOURED
    with pytest.raises(SolverError, match="'block' is not differentiable"):
        SolverXPBD(taped, schedule="block", warm_start=True)
    for gain in (0.0, -1.0, float("inf"), float("nan")):
        with pytest.raises(SolverError, match="warm_start_gain must be finite and > 0"):
            SolverXPBD(model, warm_start=True, warm_start_gain=gain)


def _slide(model, solver, frames, offsets=(0.0, 0.003)):
    """Each scene's two-capsule finger pressed 4 mm into the grid over 4 frames, then slid 0.6 mm a frame along x
    (friction at the cone's edge): the last State."""
    from test_solver_engine import finger

    sa, sb, c = model.state(), model.state(), model.control()
    for f in range(frames):
        for s, dx in enumerate(offsets):
            c.set_hand(*finger(0.004 * min(f + 1, 4) / 4, x=0.02 + dx + 6.0e-4 * max(0, f - 3)), scene=s)
        solver.step(sa, sb, c, 1.0 / FPS)
        sa, sb = sb, sa
    return sa


@pytest.mark.parametrize("schedule, shared", [("block", False), ("block", True), ("coloured", False)],
                         ids=["block-global", "block-shared-tile", "coloured"])
def test_warm_started_schedules_equal_sequential(schedule, shared):
    """The Gauss-Seidel schedules CUDA runs, warm-started, equal the CPU sequential kernel bitwise on the CPU: BLOCK
    (kernels/xpbd_block.py, one thread per block; positions in global memory and in the shared tile) and the COLOURED
    launches (solvers/xpbd/warm.py). Two scenes pressed at different places and slid, with pinned rows, tracking,
    gravity and friction; positions, velocities, contacts and both kinds of multipliers. The restarted schedule ends
    elsewhere, so the comparison sees the warm start."""
    from decafsim.kernels import xpbd_block as kb
    from test_solver_engine import press_model

    m, V = press_model(scenes=2, stiffness=1.0)
    seq = SolverXPBD(m, substeps=4, iterations=4, warm_start=True)
    a = _slide(m, seq, 10)
    solver = SolverXPBD(m, substeps=4, iterations=4, schedule=schedule, warm_start=True)
    if shared:
        solver.block_shared = kb.shared_capacity_for(m.vertex_count // m.scene_count)
    b = _slide(m, solver, 10)
    assert a.contact.numpy().sum() >= 2, "the press touched no vertex: the comparison misses the contact pass"
    assert np.abs(a.track_multipliers.numpy()).max() > 0.0, "no tracking multiplier: the comparison misses tracking"
    assert seq._warm_held.numpy().max() > 0.0, "no held push: the comparison misses the friction cone's share"
    for name in ("q", "qd", "contact", "multipliers", "track_multipliers"):
        x1, x2 = getattr(a, name).numpy(), getattr(b, name).numpy()
        assert np.array_equal(x1, x2), f"{name}: BLOCK and SEQUENTIAL differ by {np.abs(x1 - x2).max():.3e}"
    cold = _slide(m, SolverXPBD(m, substeps=4, iterations=4, schedule=schedule), 10)
    gap = float(np.abs(cold.q.numpy() - a.q.numpy()).max())
    assert gap > 1.0e-6, f"the restarted {schedule} ends {gap:.2e} m from the warm start: the warm start did nothing"


def test_warm_started_jacobi_rests_at_the_static_equilibrium():
    """JACOBI (mass splitting, the iteration of the persistent kernel) warm-started: the sphere 3 mm into the soft
    sheet under gravity at 10 x 10, 240 frames with damping 100 1/s, rests at the float64 minimiser within 0.1 % of
    the peak displacement (measured 0.008 %, as SEQUENTIAL); restarted it rests 36 % away (120 frames)."""
    model, V = gravity_sheet(300.0, 3.0e-3)
    control = model.control()
    control.set_hand(*_sphere(0.003))
    eq = ref.equilibrium(model, control, tol=1e-10)
    peak = float(np.linalg.norm(eq.x - V, axis=1).max())
    x = _press(SolverXPBD(model, damping=100.0, warm_start=True, schedule="jacobi"), model, 0.003, 240)
    err = float(np.linalg.norm(x - eq.x, axis=1).max())
    assert err <= 1.0e-3 * peak, (f"warm-started JACOBI rests {err * 1e6:.3f} um = {100 * err / peak:.4f} % of the "
                                  f"{peak * 1e3:.3f} mm peak from the static minimiser")


def test_warm_started_jacobi_is_stable_on_the_stiff_shell():
    """bench_accuracy's stiff shell (icosphere 642 vertices, k_e 5,000 N/m, k_b 0.05 N m, a 20 mm sphere 6 mm in),
    JACOBI warm-started at 10 x 10 and the default gain: within 0.1 % of the float64 minimiser after 300 frames
    (measured 0.007 %). Its scale counts each vertex's split mass w_i n_i, as the Jacobi elements do; with w_i
    alone the same gain oscillated 190 % away from it."""
    import os
    import sys

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
    import bench_accuracy as ba

    model, V, poses = ba.shell_case(ba.STIFF)
    eq, _, _ = ba.reference(model, poses, tol=1e-10)
    peak = float(np.linalg.norm(eq.x - V, axis=1).max())
    solver = SolverXPBD(model, substeps=10, iterations=10, damping=100.0, schedule="jacobi", warm_start=True)
    sa, sb, c = model.state(), model.state(), model.control()
    for f in range(300):
        c.set_hand(*poses[min(f, len(poses) - 1)])
        solver.step(sa, sb, c, 1.0 / 50.0)
        sa, sb = sb, sa
    err = float(np.linalg.norm(sa.q.numpy() - eq.x, axis=1).max())
    assert err <= 1.0e-3 * peak, (f"warm-started JACOBI on the stiff shell rests {100 * err / peak:.4f} % of the "
                                  f"{peak * 1e3:.3f} mm peak from the static minimiser")


def test_warm_block_kernel_builds_for_cuda_within_the_register_caps():
    """The warm-started block kernel as CUDA runs it (positions in the head's shared tile, fast math) compiles for
    sm_90 with NVRTC on this driverless machine, and under the caps the solver sets where scenes share an SM (128,
    80) it keeps the restart kernel's blocks per SM at 256 threads (2, 3): the warm start costs no occupancy there."""
    import os
    import sys

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), os.pardir, "benchmarks", "gpu"))
    from kernel_registers import blocks_per_sm, cubin_registers

    from decafsim.kernels import xpbd_block as kb
    from decafsim.solvers.xpbd.launch import CUDA_BLOCK_DIM

    for cap, blocks in ((128, 2), (80, 3)):
        kernel = kb.block_kernel(kb.shared_capacity_for(4980), cap, fast_math=True, warm_start=True)
        counts = {k: v for k, v in cubin_registers(kernel.module).items() if k.endswith("_cuda_kernel_forward")}
        assert len(counts) == 1 and "_warm" in next(iter(counts)), sorted(counts)
        regs = next(iter(counts.values()))
        assert regs <= cap and blocks_per_sm(regs, CUDA_BLOCK_DIM) == blocks, (
            f"cap {cap}: {regs} registers give {blocks_per_sm(regs, CUDA_BLOCK_DIM)} blocks per SM, want {blocks}")


@pytest.mark.parametrize("schedule", ["block", "coloured"])
def test_warm_started_schedules_equal_sequential_on_a_mesh_collider(schedule):
    """A sheet thrown sliding onto a box mesh collider (the skull's kind of collider), warm-started: BLOCK and the
    COLOURED launches equal SEQUENTIAL bitwise on the CPU, positions and multipliers, with the box touched."""
    from shapes import sheet_over_box

    Vs, Fs, bx, bf = sheet_over_box(0.003)
    b = SceneBuilder(gravity=(0.0, -9.81, 0.0))
    b.add_head(Vs, Fs, stiffness=1.0)
    b.add_mesh_collider(bx, bf, thickness=2.0e-4)
    m = b.finalize("cpu")
    runs = []
    for sch in ("sequential", schedule):
        solver = SolverXPBD(m, substeps=4, iterations=4, schedule=sch, warm_start=True)
        sa, sb, c = m.state(), m.state(), m.control()
        sa.qd.assign(np.tile(np.float32([0.05, -0.4, 0.0]), (m.vertex_count, 1)))
        touched = 0.0
        for _ in range(20):
            solver.step(sa, sb, c, 1.0 / FPS)
            sa, sb = sb, sa
            touched += float(sa.contact.numpy().sum())
        runs.append((sa.q.numpy(), sa.multipliers.numpy(), touched))
    (q0, l0, t0), (q1, l1, t1) = runs
    assert t0 > 0 and t0 == t1, f"contacts {t0} (sequential) and {t1} ({schedule}): the box must be touched alike"
    assert np.array_equal(q0, q1) and np.array_equal(l0, l1), (
        f"{schedule}: positions differ by {np.abs(q0 - q1).max():.3e} m, multipliers by {np.abs(l0 - l1).max():.3e}")
