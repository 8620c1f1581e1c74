"""SolverXPBD engineering: convergence of GS / Jacobi, determinism, capture, batching, NaN errors (CPU)."""

import numpy as np
import pytest
import warp as wp

from decafsim.errors import MeshError, SceneError, ShapeError, SolverError, StiffnessError
from decafsim.sim.scene import SceneBuilder
from decafsim.solvers import Schedule, SolverXPBD, hand_distance
from decafsim.kernels.xpbd_contact import capsules_now_strided
from shapes import box, colour_conflicts, grid

FPS = 50.0


def finger(depth, x=0.02, z=0.02):
    tip = np.array([x, -depth, z])
    a = np.array([tip + [0, 0.006, 0], tip + [0.004, 0.02, 0.004]])
    b = np.array([tip + [0.004, 0.02, 0.004], tip + [0.01, 0.035, 0.012]])
    r = np.array([[0.005, 0.0055], [0.0055, 0.006]])
    return a, b, r


def press_model(*, scenes=1, device="cpu", requires_grad=False, stiffness=0.4):
    V, F = grid(9, 9, 0.005)
    ij = np.arange(len(V))
    pin = (ij // 9 == 0) | (ij // 9 == 8)
    b = SceneBuilder(gravity=(0.0, -9.81, 0.0))
    b.add_head(V, F, stiffness=stiffness, pinned=pin, track_weight=0.05)
    b.add_hand(2)
    if scenes > 1:
        b.replicate(scenes)
    return b.finalize(device, requires_grad=requires_grad), V


def rollout(model, solver, frames, *, depths=None, scene_offsets=None):
    sa, sb, c = model.state(), model.state(), model.control()
    for f in range(frames):
        d = 0.004 * min(f + 1, 4) / 4
        if scene_offsets is None:
            c.set_hand(*finger(d))
        else:
            for s, dx in enumerate(scene_offsets):
                c.set_hand(*finger(d, x=0.02 + dx), scene=s)
        solver.step(sa, sb, c, 1.0 / FPS)
        sa, sb = sb, sa
    return sa, c


def perturbed_grid_model(schedule, **kw):
    V, F = grid(8, 8, 0.005)
    b = SceneBuilder()
    b.add_head(V, F, stiffness=1.0)
    m = b.finalize("cpu")
    sa, sb, c = m.state(), m.state(), m.control()
    rng = np.random.default_rng(0)
    sa.q.assign((V + rng.normal(size=V.shape) * 5e-4).astype(np.float32))
    return m, sa, sb, c, SolverXPBD(m, schedule=schedule, record_residual=True, **kw)


@pytest.mark.parametrize("schedule", ["sequential", "coloured", "block", "jacobi"])
def test_gs_and_jacobi_converge_on_stiff_material(schedule):
    """Stiff skin (s = 1) at 50 fps / 10 substeps / 10 iterations: finite, and the stretch residual drops (every
    schedule the CPU runs)."""
    m, sa, sb, c, solver = perturbed_grid_model(schedule)
    first = None
    for f in range(5):
        solver.step(sa, sb, c, 1.0 / FPS)
        sa, sb = sb, sa
        r = solver.residual
        first = r[0, 0] if first is None else first
    assert np.isfinite(sa.q.numpy()).all()
    last = solver.residual[-1, -1]
    assert first > 0.05, f"setup: initial strain {first:.3f}"
    assert last < 0.1 * first and last < 0.01, f"{schedule}: residual {first:.3e} -> {last:.3e}"


def test_gs_residual_decreases_over_iterations():
    """Within the first substep of a perturbed stiff grid, GS reduces max|C|/l0 iteration by iteration."""
    m, sa, sb, c, solver = perturbed_grid_model("sequential")
    solver.step(sa, sb, c, 1.0 / FPS)
    r = solver.residual[0]
    assert r[-1] < 0.2 * r[0], f"residual per iteration {np.round(r, 5)}"


@pytest.mark.parametrize("schedule", ["sequential", "coloured", "block", "jacobi"])
def test_determinism_bitwise(schedule):
    """Two identical runs with contact, tracking and gravity give bitwise equal positions."""
    outs = []
    for _ in range(2):
        m, _ = press_model()
        s, _ = rollout(m, SolverXPBD(m, substeps=5, iterations=5, schedule=schedule), 4)
        outs.append(s.q.numpy().tobytes() + s.qd.numpy().tobytes())
    assert outs[0] == outs[1], "two runs differ"


def test_sequential_cpu_path_equals_coloured_launches():
    """The one-thread-per-scene CPU kernel (SEQUENTIAL, the CPU's AUTO choice) and the per-colour launches
    (COLOURED, the GPU's path for a few scenes) agree."""
    m, _ = press_model()
    seq = SolverXPBD(m, substeps=5, iterations=5)
    assert seq.schedule is Schedule.SEQUENTIAL, seq.schedule
    a, _ = rollout(m, seq, 4)
    b, _ = rollout(m, SolverXPBD(m, substeps=5, iterations=5, schedule=Schedule.COLOURED), 4)
    diff = np.abs(a.q.numpy() - b.q.numpy()).max()
    assert diff < 1e-7, f"paths differ by {diff:.3e} m"
    assert a.contact.numpy().sum() > 0


@pytest.mark.parametrize("schedule", ["sequential", "coloured", "block", "jacobi"])
def test_capture_replay_equals_eager(schedule):
    """Two frames captured with wp.ScopedCapture and replayed match eager stepping."""
    m, _ = press_model()
    solver = SolverXPBD(m, substeps=4, iterations=4, schedule=schedule)
    c = m.control()
    c.set_hand(*finger(0.003))
    sa, sb = m.state(), m.state()
    solver.step(sa, sb, c, 1.0 / FPS)  # warm up (compile)
    ea, eb = m.state(), m.state()
    for _ in range(6):
        solver.step(ea, eb, c, 1.0 / FPS)
        ea, eb = eb, ea
    sa, sb = m.state(), m.state()
    with wp.ScopedCapture(device="cpu") as cap:
        solver.step(sa, sb, c, 1.0 / FPS)
        solver.step(sb, sa, c, 1.0 / FPS)
    sa.q.assign(m.rest_q)
    sa.qd.zero_()
    for _ in range(3):
        wp.capture_launch(cap.graph)
    diff = np.abs(sa.q.numpy() - ea.q.numpy()).max()
    assert diff == 0.0, f"replay differs from eager by {diff:.3e} m"


def test_batch_matches_single_scenes():
    """replicate(3) with a different hand offset and stiffness scale per scene = each solved alone."""
    offsets = [0.0, 0.004, -0.003]
    scales = [1.0, 0.3, 2.0]
    mb, V = press_model(scenes=3)
    mb.stiffness_scale.assign(np.float32(scales))
    sb_, _ = rollout(mb, SolverXPBD(mb, substeps=4, iterations=4), 4, scene_offsets=offsets)
    n = len(V)
    for s, (dx, k) in enumerate(zip(offsets, scales)):
        m1, _ = press_model()
        m1.stiffness_scale.assign(np.float32([k]))
        s1, _ = rollout(m1, SolverXPBD(m1, substeps=4, iterations=4), 4, scene_offsets=[dx])
        diff = np.abs(sb_.q.numpy()[s * n:(s + 1) * n] - s1.q.numpy()).max()
        assert diff < 1e-7, f"scene {s}: batched differs from alone by {diff:.3e} m"
    q = sb_.q.numpy()
    assert np.abs(q[:n] - q[n:2 * n]).max() > 1e-4, "scenes should differ (different hand, stiffness)"


def test_hand_distance_matches_capsule_sdf():
    """hand_distance (frame-end pose) equals the hand module's eval_hand_sdf at the same capsules."""
    from decafsim.kernels.capsule_sdf import eval_hand_sdf

    m, V = press_model()
    c = m.control()
    a, b, r = finger(0.002)
    c.set_hand(a, b, r)
    pts = (V + [0.0, 0.002, 0.0]).astype(np.float32)
    d = hand_distance(m, c, pts)
    phi = wp.zeros(len(V), dtype=float)
    grad = wp.zeros(len(V), dtype=wp.vec3)
    wp.launch(eval_hand_sdf, dim=len(V), inputs=[wp.array(a, dtype=wp.vec3), wp.array(b, dtype=wp.vec3),
              wp.array(r, dtype=wp.vec2), 0, 2, 1.0e-3, wp.array(pts, dtype=wp.vec3)], outputs=[phi, grad])
    np.testing.assert_allclose(d, phi.numpy(), atol=1e-7)


def _nan_case(what, device="cpu", **solver_kw):
    """The press with a NaN (inf for "input") injected where ``what`` says; benchmarks/gpu/check_solver.py runs it on
    CUDA for every schedule (``solver_kw``: ``schedule=...``)."""
    m, V = press_model(device=device)
    solver = SolverXPBD(m, substeps=3, iterations=3, **solver_kw)
    sa, sb, c = m.state(), m.state(), m.control()
    c.set_hand(*finger(0.003))
    if what == "stretch":  # one scene: model element k is element k of scene_elem_rest, which the block kernel reads
        edge = int(np.flatnonzero(m.elem_idx_host[:, 2] < 0)[5])
        for arr in (m.elem_rest, m.scene_elem_rest):
            rest = arr.numpy()
            rest[edge] = np.nan
            arr.assign(rest)
    elif what == "tracking":
        t = c.track_target.numpy()
        t[40] = np.nan
        c.track_target.assign(t)
    elif what == "contact":
        a = c.capsule_a1.numpy()
        a[0, 0] = np.nan
        c.capsule_a1.assign(a)
    elif what == "input":
        q = sa.q.numpy()
        q[40] = np.inf
        sa.q.assign(q)
    elif what == "bend":  # a hinge's rest angle
        hinge = int(np.flatnonzero(m.elem_idx_host[:, 2] >= 0)[5])
        for arr in (m.elem_rest, m.scene_elem_rest):
            rest = arr.numpy()
            rest[hinge, 1] = np.nan
            arr.assign(rest)
    elif what == "integration":  # a pinned vertex's frame-end target
        t = c.pin_target1.numpy()
        t[int(np.flatnonzero(m.pinned.numpy())[3])] = np.nan
        c.pin_target1.assign(t)
    elif what == "compliance":  # a vertex's stiffness, which sets its elements' compliance
        s = m.vertex_stiffness.numpy()
        s[40] = np.nan
        m.vertex_stiffness.assign(s)
    return solver, sa, sb, c


@pytest.mark.parametrize("what", ["stretch", "bend", "tracking", "contact", "integration", "compliance", "input"])
@pytest.mark.parametrize("schedule", ["sequential", "coloured", "block", "jacobi"])
def test_nan_injection_raises_solver_error(what, schedule):
    """A NaN in a rest length or angle / target / capsule / pin target / stiffness / input raises SolverError naming the frame, the substep and the constraint kind (compliance: at the
    frame's setup, before any substep)."""
    solver, sa, sb, c = _nan_case(what, schedule=schedule)
    with pytest.raises(SolverError) as err:
        solver.step(sa, sb, c, 1.0 / FPS)
    msg = str(err.value)
    assert "frame 0" in msg, msg
    if what == "input":
        assert "input state" in msg, msg
    elif what == "compliance":
        assert "compliance (vertex_stiffness or stiffness_scale)" in msg, msg
    else:
        assert "substep 0" in msg and f"'{what}" in msg, msg


def test_errors_are_raised_with_messages():
    """Every documented SceneBuilder / Control / SolverXPBD error is raised."""
    V, F = grid(3, 3, 0.01)
    with pytest.raises(ShapeError, match="V must"):
        SceneBuilder().add_head(V[:, :2], F)
    with pytest.raises(MeshError, match="non-finite"):
        SceneBuilder().add_head(np.where(np.arange(9)[:, None] == 4, np.nan, V), F)
    with pytest.raises(MeshError, match="face 0"):
        SceneBuilder().add_head(V, np.vstack([[0, 1, 99], F]))
    with pytest.raises(MeshError, match="zero rest length"):
        SceneBuilder().add_head(np.vstack([V, V[:1]]), np.vstack([F, [[0, 9, 1]]]))
    with pytest.raises(StiffnessError, match=r"\[0, 1\]"):
        SceneBuilder().add_head(V, F, stiffness=np.full(9, 1.5))
    with pytest.raises(ShapeError, match="stiffness"):
        SceneBuilder().add_head(V, F, stiffness=np.ones(4))
    with pytest.raises(ShapeError, match="pinned"):
        SceneBuilder().add_head(V, F, pinned=np.ones(3, bool))
    with pytest.raises(SceneError, match="mass"):
        SceneBuilder().add_head(V, F, mass=0.0)
    with pytest.raises(SceneError, match="alpha_stiff <= alpha_soft"):
        SceneBuilder().add_head(V, F, stretch_compliance_range=(1.0, 1e-3))
    with pytest.raises(SceneError, match="track_weight"):
        SceneBuilder().add_head(V, F, track_weight=-1.0)
    with pytest.raises(SceneError, match="capsule_count"):
        SceneBuilder().add_hand(0)
    for kw in (dict(friction_static=np.nan), dict(friction_kinetic=-0.1), dict(friction_static=np.inf), dict(thickness=np.nan)):
        with pytest.raises(SceneError, match=f"add_hand: {next(iter(kw))} must be finite and >= 0"):
            SceneBuilder().add_hand(2, **kw)
    with pytest.raises(SceneError, match="smooth must be finite"):
        SceneBuilder().add_hand(2, smooth=np.nan)
    bx, bf = box((0.0, 0.0, 0.0), (0.01, 0.01, 0.01))
    for kw in (dict(friction_kinetic=np.nan), dict(friction_static=-1.0), dict(thickness=-1e-3)):
        with pytest.raises(SceneError, match=f"add_mesh_collider: {next(iter(kw))} must be finite and >= 0"):
            SceneBuilder().add_mesh_collider(bx, bf, **kw)
    with pytest.raises(SceneError, match="max_distance"):
        SceneBuilder().add_mesh_collider(bx, bf, max_distance=0.0)
    with pytest.raises(MeshError, match="non-finite"):
        SceneBuilder().add_mesh_collider(np.where(np.arange(8)[:, None] == 3, np.nan, bx), bf)
    with pytest.raises(SceneError, match="no head"):
        SceneBuilder().finalize("cpu")
    b = SceneBuilder()
    b.add_head(V, F)
    b.replicate(2)
    with pytest.raises(SceneError, match="after replicate"):
        b.add_hand(3)
    m = b.finalize("cpu")
    c = m.control()
    with pytest.raises(SceneError, match="no hand"):
        c.set_hand(np.zeros((1, 3)), np.zeros((1, 3)))
    with pytest.raises(ShapeError, match="targets"):
        c.set_track_targets(np.zeros((5, 3)))
    with pytest.raises(SceneError, match="scene 7"):
        c.set_track_targets(V, scene=7)
    with pytest.raises(SolverError, match="schedule must be one of"):
        SolverXPBD(m, schedule="newton")
    solver = SolverXPBD(m)
    s = m.state()
    with pytest.raises(SolverError, match="distinct"):
        solver.step(s, s, c, 0.02)
    with pytest.raises(SolverError, match="dt"):
        solver.step(s, m.state(), c, 0.0)
    with pytest.raises(SolverError, match="record_residual"):
        solver.residual
    with pytest.raises(ShapeError, match=r"positions must have shape \[18, 3\]"):
        hand_distance(m, c, np.zeros((3, 3)))


def test_block_kernel_equals_sequential_on_cpu():
    """BLOCK (the CUDA one-block-per-scene kernel), run on CPU with one thread per block, equals SEQUENTIAL bitwise;
    on CPU it keeps the positions in global memory and the compiler's registers."""
    m, _ = press_model(scenes=2)
    a, _ = rollout(m, SolverXPBD(m, substeps=4, iterations=4), 3, scene_offsets=[0.0, 0.003])
    solver = SolverXPBD(m, substeps=4, iterations=4, schedule="block")
    assert solver.block_dim == 1 and (solver.block_shared, solver.block_registers) == (0, None), (
        solver.block_dim, solver.block_shared, solver.block_registers)
    b, _ = rollout(m, solver, 3, scene_offsets=[0.0, 0.003])
    assert np.array_equal(a.q.numpy(), b.q.numpy()), f"differ by {np.abs(a.q.numpy() - b.q.numpy()).max():.3e} m"


def test_register_capped_block_kernel_is_the_same_kernel():
    """The block kernel compiled with a register cap (CUDA ``__maxnreg__``; the cap the solver picks on CUDA where
    scenes share an SM, :func:`decafsim.solvers.xpbd.launch.block_register_cap`) is the same code: on CPU, where the
    cap is ignored, it equals SEQUENTIAL bitwise. The cap is set on the solver here, as CUDA's choice would."""
    m, _ = press_model(scenes=2)
    a, _ = rollout(m, SolverXPBD(m, substeps=4, iterations=4), 3, scene_offsets=[0.0, 0.003])
    solver = SolverXPBD(m, substeps=4, iterations=4, schedule="block")
    solver.block_registers = 64  # its own kernel module, as on CUDA
    b, _ = rollout(m, solver, 3, scene_offsets=[0.0, 0.003])
    assert np.array_equal(a.q.numpy(), b.q.numpy()), f"differ by {np.abs(a.q.numpy() - b.q.numpy()).max():.3e} m"


@wp.kernel(enable_backward=False)
def _capsules_strided(step: int, hand_count: int, capsule_count: int, base: int, start: wp.array[wp.int32],
                      count: wp.array[wp.int32], smooth: wp.array[float], thickness: wp.array[float], a0: wp.array[wp.vec3],
                      b0: wp.array[wp.vec3], a1: wp.array[wp.vec3], b1: wp.array[wp.vec3], r0: wp.array[wp.vec2],
                      r1: wp.array[wp.vec2], s: float, out: wp.array[wp.vec4]):
    capsules_now_strided(wp.tid(), step, base, hand_count, capsule_count, start, count, smooth, thickness,
                         a0, b0, a1, b1, r0, r1, s, out)


@pytest.mark.parametrize("threads", [1, 2, 5, 64])
def test_capsules_written_one_per_thread_equal_one_thread_per_hand(threads):
    """The persistent kernels write a substep's capsules one per thread (capsules_now_strided: each finds
    its hand); the launch paths one hand per thread (kernels/xpbd_misc.capsules_now). Three hands of 3, 1 and
    5 capsules with different smoothing and thickness: the same bits for any thread count, and the cull
    radius is |ab| / 2 + max(ra, rb) + thickness + smooth log(count) 1.001 + 1e-6 (numpy)."""
    from decafsim.kernels import xpbd_misc

    rng = np.random.default_rng(3)
    counts = np.array([3, 1, 5], np.int32)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int32)
    smooth, thick = np.array([1e-3, 2e-3, 5e-4], np.float32), np.array([0.0, 1e-3, 2e-4], np.float32)
    C, s, base = int(counts.sum()), 0.3, 2 * 3 * int(counts.sum())  # the second half of a double buffer
    ends = [rng.normal(size=(C, 3)).astype(np.float32) * 0.05 for _ in range(4)]
    radii = [rng.uniform(0.005, 0.01, (C, 2)).astype(np.float32) for _ in range(2)]
    arr = lambda x, t: wp.array(x, dtype=t, device="cpu")  # noqa: E731
    hands = [arr(starts, wp.int32), arr(counts, wp.int32), arr(smooth, float), arr(thick, float)]
    caps = [arr(e, wp.vec3) for e in ends] + [arr(r, wp.vec2) for r in radii]
    ref = wp.zeros(3 * C, dtype=wp.vec4, device="cpu")
    wp.launch(xpbd_misc.capsules_now, dim=len(counts), inputs=hands + [s] + caps, outputs=[ref], device="cpu")
    got = wp.zeros(base + 3 * C, dtype=wp.vec4, device="cpu")
    wp.launch(_capsules_strided, dim=threads, inputs=[threads, len(counts), C, base] + hands + caps + [s],
              outputs=[got], device="cpu")
    ref, got = ref.numpy(), got.numpy()
    assert np.array_equal(got[base:], ref) and not got[:base].any(), (
        f"{threads} threads: max difference {np.abs(got[base:] - ref).max():.3g}")
    hand = np.repeat(np.arange(len(counts)), counts)
    a, b = ends[0] * (1 - s) + ends[2] * s, ends[1] * (1 - s) + ends[3] * s
    r = radii[0] * (1 - s) + radii[1] * s
    cull = (np.linalg.norm(b - a, axis=1) / 2 + r.max(1) + thick[hand] + smooth[hand] * np.log(counts[hand]) * 1.001
            + 1e-6)
    np.testing.assert_allclose(ref[0::3, 3], cull, rtol=1e-5, err_msg="cull radius")
    np.testing.assert_allclose(ref[1::3, :3], a, rtol=1e-5, atol=1e-8, err_msg="end a")


def test_vertex_incidences_and_register_cap():
    """Each vertex lists the elements at it in element order (a numpy oracle), which the Jacobi average counts; the
    persistent kernel's register cap is what the CUDA driver enforces for its block size."""
    from decafsim.solvers.xpbd.launch import register_cap, vertex_incidences

    m, _ = press_model(scenes=2)
    e = m.elem_idx_host
    start, code = vertex_incidences(e, m.vertex_count)
    for i in (0, 5, 40, m.vertex_count - 1):
        want = [c * 4 + r for c in range(len(e)) for r in range(4) if e[c, r] == i]
        got = code[start[i]:start[i + 1]].tolist()
        assert got == want, f"vertex {i}: {got} != {want}"
    assert len(code) == int((e >= 0).sum()), f"{len(code)} incidences for {(e >= 0).sum()} element slots"
    assert np.allclose(1.0 / np.maximum(np.diff(start), 1), m.inv_count.numpy()), "the Jacobi average counts the same incidences"
    # the register cap the CUDA driver enforces (measured on an H100 with cuFuncGetAttribute: a 104-register
    # kernel launches at most 512 threads per block, 96 registers 640, 64 registers 1,024)
    caps = {t: register_cap(t) for t in (512, 544, 608, 640, 1024, 320, 256)}
    assert caps[512] >= 104 > caps[544] and caps[640] >= 96 and caps[1024] == 64, caps
    assert caps == {512: 128, 544: 96, 608: 96, 640: 96, 1024: 64, 320: 168, 256: 256}, caps


def test_simd_sequential_path_equals_coloured_launches_on_degenerate_elements():
    """The CPU fast path (8 elements per SIMD call) is bitwise equal to the per-colour launches
    on a mesh with a zero-length edge's neighbours, zero-area triangles, pinned vertices and
    colours holding more than 8 elements (full and partial lanes)."""
    V, F = grid(12, 12, 0.004)
    V = V.astype(np.float64)
    V[13] = V[14] + [1e-7, 0.0, 0.0]  # a near-zero-length edge (add_head refuses exactly zero)
    for j in range(11):  # row 5 onto row 4's line: the triangles between them have zero area
        V[5 * 12 + j] = 0.5 * (V[4 * 12 + j] + V[4 * 12 + j + 1])
    V[5 * 12 + 11] = V[4 * 12 + 11] + [0.0, 0.0, 0.002]
    pin = np.zeros(len(V), bool)
    pin[:12] = True
    rng = np.random.default_rng(4)
    start = (V + rng.normal(size=V.shape) * 3e-4).astype(np.float32)
    out = []
    for schedule in ("sequential", "coloured"):
        b = SceneBuilder(gravity=(0.0, -9.81, 0.0))
        b.add_head(V, F, stiffness=np.linspace(0.0, 1.0, len(V)), pinned=pin, track_weight=0.05)
        b.add_hand(2)
        m = b.finalize("cpu")
        counts = np.diff(np.asarray(m.colour_offsets)) if hasattr(m, "colour_offsets") else None
        sa, sb, c = m.state(), m.state(), m.control()
        sa.q.assign(start)
        solver = SolverXPBD(m, substeps=4, iterations=4, schedule=schedule)
        for f in range(3):
            c.set_hand(*finger(0.003 * (f + 1), x=0.022, z=0.022))
            solver.step(sa, sb, c, 1.0 / FPS)
            sa, sb = sb, sa
        out.append(sa.q.numpy())
    if counts is not None:
        assert counts.max() > 8, f"colour sizes {counts.tolist()}: no colour fills a SIMD lane group"
    assert np.all(np.isfinite(out[0])), "non-finite positions on the fast path"
    assert np.array_equal(out[0], out[1]), f"fast path differs from per-colour launches by {np.abs(out[0] - out[1]).max():.3e} m"


def test_shared_memory_block_kernel_equals_sequential_on_cpu():
    """The BLOCK kernel CUDA runs when a scene fits a shared-memory tile keeps each scene's positions in the block's
    shared tile: the same operations in the same order as SEQUENTIAL, so the same result bitwise (CPU, one thread
    per block; the tile's capacity is set on the solver here as CUDA's choice would)."""
    from decafsim.kernels import xpbd_block as kb

    m, _ = press_model(scenes=2)
    a, _ = rollout(m, SolverXPBD(m, substeps=4, iterations=4), 3, scene_offsets=[0.0, 0.003])
    moved = np.abs(a.q.numpy() - m.state().q.numpy()).max()
    assert moved > 1e-4, f"the press moved the head by {moved:.2e} m only: the comparison is empty"
    per_scene = m.vertex_count // m.scene_count
    solver = SolverXPBD(m, substeps=4, iterations=4, schedule="block")
    solver.block_shared = kb.shared_capacity_for(per_scene)
    assert solver.block_shared >= per_scene and solver.block_shared % kb.SHARED_GRANULE == 0, (solver.block_shared, per_scene)
    b, _ = rollout(m, solver, 3, scene_offsets=[0.0, 0.003])
    assert np.array_equal(a.q.numpy(), b.q.numpy()), f"differ by {np.abs(a.q.numpy() - b.q.numpy()).max():.3e} m"


def test_block_kernel_reads_one_scenes_elements_for_every_scene():
    """The block kernel reads the elements of one scene (scene-local vertex indices, shared by all
    replicas) and each scene's own compliance and multipliers at the documented model index: with
    three scenes of different stiffness it equals the sequential path bitwise, positions in global memory and in
    the shared tile."""
    from decafsim.kernels import xpbd_block as kb

    m, _ = press_model(scenes=3)
    m.stiffness_scale.assign(np.array([1.0, 0.2, 5.0], np.float32))
    B, n = m.scene_count, m.scene_vertex_count
    full, local, start = m.elem_idx.numpy(), m.scene_elem_idx.numpy(), m.colour_start.numpy()
    rest, local_rest = m.elem_rest.numpy(), m.scene_elem_rest.numpy()
    assert start[-1] * B == len(full), (start[-1], B, len(full))
    for k in range(m.colour_count):
        nk = start[k + 1] - start[k]
        for b in range(B):
            c0 = start[k] * B + b * nk
            want = np.where(local[start[k]:start[k + 1]] >= 0, local[start[k]:start[k + 1]] + b * n, -1)
            assert np.array_equal(full[c0:c0 + nk], want), f"colour {k} scene {b}: model elements != scene elements + {b * n}"
            assert np.array_equal(rest[c0:c0 + nk], local_rest[start[k]:start[k + 1]]), f"colour {k} scene {b}: rest values"
    offsets = [0.0, 0.003, -0.002]
    a, _ = rollout(m, SolverXPBD(m, substeps=4, iterations=4), 3, scene_offsets=offsets)
    q = a.q.numpy().reshape(B, n, 3)
    spread = np.abs(q[1] - q[2]).max()
    assert spread > 1e-4, f"scenes 1 and 2 differ by {spread:.2e} m only: the comparison cannot see a mix-up"
    for tile in (0, kb.shared_capacity_for(n)):
        solver = SolverXPBD(m, substeps=4, iterations=4, schedule="block")
        solver.block_shared = tile
        b, _ = rollout(m, solver, 3, scene_offsets=offsets)
        assert np.array_equal(a.q.numpy(), b.q.numpy()), \
            f"tile {tile}: differ by {np.abs(a.q.numpy() - b.q.numpy()).max():.3e} m"


def test_model_colours_fill_the_block_kernels_rounds():
    """The model's element colours are balanced for decafsim.sim.scene.COLOUR_LANES threads: on a 50 x 50 grid
    the rounds of 256 elements per iteration are within 10 % of ceil(elements / 256), with as many
    colours as the greedy colouring, and the colouring is valid (no vertex twice in a colour)."""
    from decafsim.geometry.coloring import color_constraints
    from decafsim.sim.scene import COLOUR_LANES

    V, F = grid(50, 50, 0.005)
    b = SceneBuilder()
    b.add_head(V, F, stiffness=0.5)
    m = b.finalize("cpu")
    sizes = np.diff(m.colour_start.numpy())
    idx = m.scene_elem_idx.numpy()
    padded = np.where(idx < 0, idx[:, :1], idx)
    rounds, bound = int(np.ceil(sizes / COLOUR_LANES).sum()), int(np.ceil(len(idx) / COLOUR_LANES))
    greedy = np.bincount(color_constraints(padded, len(V)))
    assert rounds <= np.ceil(1.1 * bound), f"{rounds} rounds of {COLOUR_LANES}, bound {bound}; colour sizes {sizes.tolist()}"
    assert len(sizes) == len(greedy), f"{len(sizes)} colours, greedy {len(greedy)}"
    colours = np.repeat(np.arange(len(sizes)), sizes)
    assert colour_conflicts(padded, colours) == 0, f"{colour_conflicts(padded, colours)} vertex repeats inside colours"


def test_block_kernel_defaults():
    """The BLOCK kernel's register caps fit the blocks per SM they are chosen for: 80 registers let 3 blocks of 256
    threads share an SM, 128 two. The CUDA default (positions only in shared memory, the cap above one scene per SM)
    runs only on a GPU: its kernel is benchmarks/gpu/check_solver.py's block case."""
    from decafsim.solvers.xpbd import launch

    assert launch.CUDA_SHARED_BLOCK_REGISTERS * 256 * 3 <= 65536, "the cap must fit 3 blocks of 256 threads per SM"
    assert launch.CUDA_SHARED_BLOCK_REGISTERS_TWO * 256 * 2 <= 65536, "the cap must fit 2 blocks of 256 threads per SM"
    assert launch.CUDA_BLOCK_DIM == 256
    caps = [launch.block_register_cap(n, 132) for n in (1, 132, 133, 264, 265, 1024)]
    assert caps == [None, None, 128, 128, 80, 80], caps


def test_cuda_default_block_tile_logic():
    """The BLOCK kernel's tile on CUDA, on a stand-in for a CUDA model (no GPU here): positions in shared memory when
    the largest scene fits, a register cap above one scene per SM (2 blocks) and two (3 blocks), global memory and the
    compiler's registers when the scene does not fit; nothing of this for the other schedules or the CPU."""
    from types import SimpleNamespace

    from decafsim.solvers.xpbd import launch

    def tile(vertices, scenes, smem=227 * 1024, cuda=True, block_dim=256):
        device = SimpleNamespace(is_cuda=cuda, sm_count=132, max_shared_memory_per_block=smem)
        start = SimpleNamespace(numpy=lambda: np.arange(scenes + 1) * vertices)
        fake = SimpleNamespace(model=SimpleNamespace(device=device, scene_vertex_start=start, scene_count=scenes),
                               block_dim=block_dim)
        return SolverXPBD._block_tile(fake)

    cap = launch.CUDA_SHARED_BLOCK_REGISTERS
    assert tile(4980, 1024) == (5120, cap), tile(4980, 1024)
    assert tile(4980, 264) == (5120, launch.CUDA_SHARED_BLOCK_REGISTERS_TWO), "two scenes per SM: 2 blocks"
    assert tile(4980, 133) == (5120, launch.CUDA_SHARED_BLOCK_REGISTERS_TWO), "above one per SM: 2 blocks"
    assert tile(4980, 132) == (5120, None), "one scene per SM or fewer: no cap"
    assert tile(20000, 1024) == (0, None), "a scene that does not fit stays in global memory"
    assert tile(4980, 1024, smem=48 * 1024) == (0, None), "nor where the device's shared memory is smaller"
    assert tile(4980, 1024, block_dim=0) == (0, None), "not the block kernel"
    assert tile(4980, 1024, cuda=False, block_dim=1) == (0, None), "the CPU's block kernel"


def test_hand_boxes_and_element_compliance_match_numpy():
    """kernels/xpbd_frame.py hand_bounds and element_compliance (their funcs also run inside the persistent CUDA
    kernel, which starts the frame itself) against numpy: the hull of each capsule's four ends grown by its
    largest radius, the thickness, smooth * log(count) and 1e-4 m; alpha = exp(lerp of log alpha by the mean
    vertex stiffness) / scale."""
    from decafsim.kernels import xpbd_frame as km

    rng = np.random.default_rng(3)
    C, starts, counts = 9, np.array([0, 4], np.int32), np.array([4, 5], np.int32)
    ends = [rng.normal(size=(C, 3)).astype(np.float32) * 0.05 for _ in range(4)]
    radii = [rng.uniform(0.003, 0.012, size=(C, 2)).astype(np.float32) for _ in range(2)]
    smooth, thick = np.array([1e-3, 2e-3], np.float32), np.array([0.0, 5e-4], np.float32)
    arr = lambda x, t=wp.vec3: wp.array(x, dtype=t, device="cpu")  # noqa: E731
    lo, hi = wp.zeros(2, dtype=wp.vec3, device="cpu"), wp.zeros(2, dtype=wp.vec3, device="cpu")
    wp.launch(km.hand_bounds, dim=2, device="cpu", inputs=[arr(starts, wp.int32), arr(counts, wp.int32),
              arr(smooth, float), arr(thick, float)] + [arr(e) for e in ends] + [arr(r, wp.vec2) for r in radii],
              outputs=[lo, hi])
    for h in range(2):
        sl = slice(starts[h], starts[h] + counts[h])
        pts = np.concatenate([e[sl] for e in ends])
        pad = max(r[sl].max() for r in radii) + max(thick[h], 0) + smooth[h] * np.log(counts[h]) + 1e-4
        for got, want in ((lo.numpy()[h], pts.min(0) - pad), (hi.numpy()[h], pts.max(0) + pad)):
            assert np.allclose(got, want, atol=1e-7), f"hand {h}: box {got} vs numpy {want}"

    V, F = grid(5, 5, 0.01)
    b = SceneBuilder()
    b.add_head(V, F, stiffness=np.linspace(0.0, 1.0, len(V)))
    b.replicate(2)
    m = b.finalize("cpu")
    m.stiffness_scale.assign(np.array([1.0, 4.0], np.float32))
    out = wp.zeros(m.element_count, dtype=wp.vec2, device="cpu")
    wp.launch(km.element_compliance, dim=m.element_count, device="cpu", inputs=[m.elem_idx, m.elem_scene,
              m.vertex_stiffness, m.stiffness_scale, m.elem_log_alpha], outputs=[out])
    e, la, k = m.elem_idx.numpy(), m.elem_log_alpha.numpy().astype(np.float64), m.vertex_stiffness.numpy()
    scale = m.stiffness_scale.numpy()[m.elem_scene.numpy()]
    s2 = k[e[:, :2]].mean(1)
    want_s = np.exp(la[:, 1] + (la[:, 0] - la[:, 1]) * s2) / scale
    hinge = e[:, 2] >= 0
    s4 = k[np.where(e >= 0, e, 0)].mean(1)
    want_b = np.where(hinge, np.exp(la[:, 3] + (la[:, 2] - la[:, 3]) * s4) / scale, 0.0)
    got = out.numpy()
    assert np.allclose(got[:, 0], want_s, rtol=1e-5) and np.allclose(got[:, 1], want_b, rtol=1e-5), (
        f"compliance: max rel err stretch {np.abs(got[:, 0] / want_s - 1).max():.2e}, bend "
        f"{np.abs(got[hinge, 1] / want_b[hinge] - 1).max():.2e}")
    assert hinge.any() and not hinge.all() and np.ptp(got[:, 0]) > 0, "the grid has edges and hinges of varied stiffness"


def test_advance_hand_equals_set_hand_and_replays_in_a_graph():
    """Control.advance_hand (device arrays, one launch) moves the hand as set_hand does (frame end -> start, the new
    end) and captures: replaying a graph of advance_hand + step equals the eager frames bitwise; it refuses
    misuse with clear errors."""
    from decafsim.errors import ShapeError

    m, V = press_model()
    poses = [finger(0.001 * k) for k in range(1, 5)]
    ca, cb = m.control(), m.control()
    s1, s2 = SolverXPBD(m, substeps=3, iterations=3), SolverXPBD(m, substeps=3, iterations=3)
    with pytest.raises(SceneError, match="set_hand once"):
        cb.advance_hand(wp.array(poses[0][0], dtype=wp.vec3), wp.array(poses[0][1], dtype=wp.vec3))
    ca.set_hand(*poses[0])
    cb.set_hand(*poses[0])
    xa, ya, xb, yb = m.state(), m.state(), m.state(), m.state()
    dev = [(wp.array(a, dtype=wp.vec3), wp.array(b, dtype=wp.vec3)) for a, b, _ in poses]
    for k in range(1, 3):  # eager: set_hand vs advance_hand
        ca.set_hand(poses[k][0], poses[k][1])
        cb.advance_hand(*dev[k])
        for x, y in ((ca.capsule_a0, cb.capsule_a0), (ca.capsule_a1, cb.capsule_a1), (ca.capsule_b1, cb.capsule_b1)):
            assert np.array_equal(x.numpy(), y.numpy()), f"frame {k}: {x.numpy()} vs {y.numpy()}"
        s1.step(xa, ya, ca, 1.0 / FPS)
        s2.step(xb, yb, cb, 1.0 / FPS)
        xa, ya, xb, yb = ya, xa, yb, xb
    assert np.array_equal(xa.q.numpy(), xb.q.numpy())
    a1, b1 = cb.capsule_a1.numpy().copy(), cb.capsule_b1.numpy().copy()
    with wp.ScopedCapture(device="cpu") as cap:
        cb.advance_hand(*dev[3])
        s2.step(xb, yb, cb, 1.0 / FPS)
    ca.set_hand(poses[3][0], poses[3][1])
    s1.step(xa, ya, ca, 1.0 / FPS)
    cb.capsule_a1.assign(a1)  # the hand's inputs again, whether or not capturing ran the frame (step leaves xb)
    cb.capsule_b1.assign(b1)
    wp.capture_launch(cap.graph)
    assert np.array_equal(ya.q.numpy(), yb.q.numpy()), f"graph vs eager: {np.abs(ya.q.numpy() - yb.q.numpy()).max():.3e} m"
    with pytest.raises(ShapeError, match="vec3"):
        cb.advance_hand(wp.array(poses[0][0][:1], dtype=wp.vec3), dev[0][1])


@pytest.mark.parametrize("kw", [dict(), dict(schedule="coloured"), dict(schedule="block"), dict(schedule="jacobi"),
                                dict(record_residual=True), dict(requires_grad=True),
                                dict(requires_grad=True, schedule="jacobi")],
                         ids=["sequential", "coloured", "block", "jacobi", "residual", "taped", "taped_jacobi"])
def test_steps_allocate_no_warp_array(warp_arrays_made, kw):
    """Every buffer exists before step(): no wp.array is constructed during two steps (eager; the taped path
    under a wp.Tape), from the first step on, with the hand, tracking and the finite check."""
    kw = dict(kw)
    grad = kw.pop("requires_grad", False)
    m, _ = press_model(requires_grad=grad)
    solver = SolverXPBD(m, substeps=2, iterations=2, tape_frames=2 if grad else 1, **kw)
    states = [m.state() for _ in range(3)]
    c = m.control()
    c.set_hand(*finger(0.003))
    before = warp_arrays_made()
    tape = wp.Tape() if grad else None
    if tape:
        tape.__enter__()
    try:
        solver.step(states[0], states[1], c, 1.0 / FPS)
        solver.step(states[1], states[2], c, 1.0 / FPS)
    finally:
        if tape:
            tape.__exit__(None, None, None)
    made = warp_arrays_made() - before
    assert made == 0, f"{made} wp.arrays constructed during two steps ({kw}, requires_grad={grad})"
    assert np.isfinite(states[2].q.numpy()).all()


def test_damping_scales_the_velocity_per_substep():
    """damping d [1/s]: v *= 1 - d h each substep (h = dt / S). A free triangle translating rigidly at v0 (no
    gravity, so no constraint acts) ends a frame at v0 (1 - d h)^S, having moved h v0 sum_k (1 - d h)^k."""
    V = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.01, 0.0]])
    b = SceneBuilder()
    b.add_head(V, np.array([[0, 1, 2]]))
    m = b.finalize("cpu")
    S, d, dt = 10, 5.0, 1.0 / FPS
    v0 = np.array([0.1, -0.05, 0.02])
    sa, sb = m.state(), m.state()
    sa.qd.assign(np.tile(v0, (3, 1)).astype(np.float32))
    SolverXPBD(m, substeps=S, iterations=2, damping=d).step(sa, sb, m.control(), dt)
    h = dt / S
    f = 1.0 - d * h
    v_want, x_want = v0 * f ** S, h * v0 * sum(f ** k for k in range(S))
    v_err = np.abs(sb.qd.numpy() - v_want).max()
    x_err = np.abs(sb.q.numpy() - V - x_want).max()
    assert v_err < 1e-6 and x_err < 1e-8, f"velocity off by {v_err:.2e} m/s, position by {x_err:.2e} m (want v {v_want}, dx {x_want})"


def test_add_head_and_add_hand_take_the_asset_objects():
    """add_head(head) and add_hand(hand) read the asset's mesh and the hand model's capsule count and soft-minimum
    width: the same model as add_head(head.V, head.F) and add_hand(hand.capsule_count, smooth=hand.sdf_smooth)."""
    from decafsim.assets import default_hand, default_head

    head, hand = default_head(), default_hand()
    models = []
    for objects in (True, False):
        b = SceneBuilder()
        if objects:
            b.add_head(head, pinned=head.regions["neck"])
            b.add_hand(hand)
        else:
            b.add_head(head.V, head.F, pinned=head.regions["neck"])
            b.add_hand(hand.capsule_count, smooth=hand.sdf_smooth)
        models.append(b.finalize("cpu"))
    a, b = models
    for name in ("rest_q", "elem_idx", "elem_rest", "inv_mass", "pinned", "hand_capsule_count", "hand_smooth"):
        assert np.array_equal(getattr(a, name).numpy(), getattr(b, name).numpy()), f"{name} differs"
    assert a.capsule_count == hand.capsule_count and abs(float(a.hand_smooth.numpy()[0]) - hand.sdf_smooth) < 1e-9
    with pytest.raises(ShapeError, match="F is missing"):
        SceneBuilder().add_head(head.V)
    with pytest.raises(ShapeError, match="capsule_count must be an int"):
        SceneBuilder().add_hand(2.5)
