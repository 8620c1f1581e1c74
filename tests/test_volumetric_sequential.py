"""The CPU frame kernel of SolverVolumetric (Schedule.SEQUENTIAL, kernels/xpbd_tet_sequential.py): a column's
sag under gravity against linear elasticity, its rest state against the coloured Gauss-Seidel launches on the
check block, skipped static tets, the warm-started polar rotation, a batched finger press against the coloured
launches, and an embedded skin whose points share nodes pressed against the float64 minimiser (the kernel's
Gauss-Seidel skin contact, and the coloured launches' contact by skin colour)."""

import numpy as np
import pytest
import warp as wp
from decafsim.kernels.xpbd_tet import polar_rotation_warm
from shapes import CHECK_BLOCK_YOUNGS, check_block, finger_press
from shapes import tet_block as block

from decafsim.sim.volumetric import VolumetricBuilder, VolumetricHead
from decafsim.solvers import Schedule, SolverVolumetric

wp.config.log_level = wp.LOG_WARNING
G = 9.81


def _settle(head, *, schedule, frames, substeps=10, iterations=10, damping=10.0):
    b = VolumetricBuilder(gravity=(0.0, 0.0, -G))
    b.add_head(head)
    m = b.finalize("cpu")
    solver = SolverVolumetric(m, substeps=substeps, iterations=iterations, damping=damping, schedule=schedule)
    sa, sb, c = m.state(), m.state(), m.control()
    for _ in range(frames):
        solver.step(sa, sb, c, 0.02)
        sa, sb = sb, sa
    return solver, sa.q.numpy().astype(np.float64)


def test_column_sags_under_gravity_as_linear_elasticity():
    """A 10 x 10 x 40 mm column on a clamped base, nu = 0.05 (nearly no Poisson coupling, so the clamp hardly
    matters): at rest under gravity u_z(z) = -rho g (H z - z^2 / 2) / E (uniaxial stress). Compared per layer of
    nodes (mean): the Kuhn split of a 2 x 2 cross-section is not symmetric and leans the column, +-10 % across a
    layer; the layer means come out 2.5-5.4 % above the closed form (converged: 80 frames or 100 iterations give
    the same), the discretisation's and the clamp's share."""
    H, E, rho = 0.04, 4e4, 1000.0
    P, T, kin, _ = block(2, 2, 8, 0.01, 0.01, H)
    head = VolumetricHead.from_tets(P, T, kinematic=kin, skin_V=P[:1], skin_F=np.zeros((0, 3), np.int64),
                                    skin_tet=[0], skin_weights=[[1.0, 0.0, 0.0, 0.0]], youngs_modulus=E,
                                    poisson_ratio=0.05, density=rho)
    solver, x = _settle(head, schedule="sequential", frames=40, iterations=50)
    assert solver.schedule is Schedule.SEQUENTIAL
    z = P[:, 2]
    uz = x[:, 2] - z
    for level in np.unique(z)[1:]:
        layer = np.isclose(z, level)
        expected = -rho * G * (H * level - level * level / 2) / E
        sag = uz[layer].mean()
        assert abs(sag - expected) < 0.06 * abs(expected), (
            f"layer z = {level * 1e3:.0f} mm sags {sag * 1e6:.2f} um, linear elasticity {expected * 1e6:.2f} um")


def test_rest_state_equals_the_coloured_launches_on_the_check_block():
    """The 864-tet check block (E 4-12 kPa per tet) on its two lowest node layers under gravity: the frame kernel
    (SIMD lanes, warm-started rotations, the bottom cell layer's static tets skipped) settles where the coloured
    Gauss-Seidel launches do, within float32."""
    P, T, _, top, s = check_block()
    base = P[:, 2] < 0.0041  # 4 mm cells: the two lowest node layers
    E0, E1 = CHECK_BLOCK_YOUNGS
    head = VolumetricHead.from_tets(P, T, kinematic=base, skin_V=P[top], skin_F=np.zeros((0, 3), np.int64),
                                    youngs_modulus=E0 ** (1 - s) * E1 ** s, poisson_ratio=0.45)
    seq_solver, seq = _settle(head, schedule="sequential", frames=25)
    _, col = _settle(head, schedule="coloured", frames=25)
    sag = np.abs(col - P).max()
    assert 2e-5 < sag < 2e-4, f"setup: the block should sag ~0.04 mm, sagged {sag * 1e3:.4f} mm"
    err = np.abs(seq - col).max()
    assert err < 1e-3 * sag, f"sequential vs coloured rest state differ by {err * 1e9:.2f} nm (sag {sag * 1e6:.2f} um)"
    moving = ~base[T].all(axis=1)
    assert seq_solver.moving_tet_count == moving.sum() < len(T), (
        f"{seq_solver.moving_tet_count} tets swept, {moving.sum()} of {len(T)} have a moving node")


@wp.kernel
def _polar_warm(f: wp.array[wp.mat33], start: wp.array[wp.quat], r_out: wp.array[wp.mat33], q_out: wp.array[wp.quat]):
    i = wp.tid()
    r, q = polar_rotation_warm(f[i], start[i])
    r_out[i] = r
    q_out[i] = q


def test_warm_polar_rotation_matches_the_polar_rotation_from_near_and_far_starts():
    """From a start 0.05 rad off (Newton steps) or 2.5 rad off (the cold fallback), and for inverted F, the
    rotation equals the float64 closest rotation U diag(1, 1, det U V^T) V^T, and the quaternion is R's."""
    rng = np.random.default_rng(11)
    n = 1000
    qb = rng.normal(size=(n, 4))
    qb /= np.linalg.norm(qb, axis=1, keepdims=True)
    f = _quat_matrix(qb) @ (np.eye(3) + rng.normal(scale=0.05, size=(n, 3, 3)))
    f[-50:, :, 2] *= -1.0  # inverted
    u, _, vt = np.linalg.svd(f)
    d = np.ones((n, 3))
    d[:, 2] = np.sign(np.linalg.det(u @ vt))
    ref = (u * d[:, None, :]) @ vt
    for angle in (0.05, 2.5):
        axis = rng.normal(size=(n, 3))
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        q_off = np.concatenate([axis * np.sin(angle / 2), np.full((n, 1), np.cos(angle / 2))], axis=1)
        start = np.array([_qmul(qb[i], q_off[i]) for i in range(n)])
        fa = wp.array(f.astype(np.float32), dtype=wp.mat33, device="cpu")
        qa = wp.array(start.astype(np.float32), dtype=wp.quat, device="cpu")
        r_out = wp.zeros(n, dtype=wp.mat33, device="cpu")
        q_out = wp.zeros(n, dtype=wp.quat, device="cpu")
        wp.launch(_polar_warm, dim=n, inputs=[fa, qa], outputs=[r_out, q_out], device="cpu")
        r = r_out.numpy().astype(np.float64)
        err = np.abs(r - ref).max(axis=(1, 2))
        assert err[:-50].max() < 5e-6, f"start {angle} rad off: max |R - R_ref| {err[:-50].max():.2e} (F #{err.argmax()})"
        # inverted F: the closest rotation from wp.svd3 (3e-5 near rest, tests/test_xpbd_tet.py)
        assert err[-50:].max() < 1e-4, f"inverted F, start {angle} rad off: max |R - R_ref| {err[-50:].max():.2e}"
        rq = _quat_matrix(q_out.numpy().astype(np.float64))
        assert np.abs(rq - r).max() < 1e-5, f"start {angle} rad off: quaternion and R differ by {np.abs(rq - r).max():.2e}"


def _qmul(a, b):
    x1, y1, z1, w1 = a
    x2, y2, z2, w2 = b
    return np.array([w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2, w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                     w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2, w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2])


def _quat_matrix(q):
    x, y, z, w = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=1)], axis=1)


def test_finger_press_equals_the_coloured_launches_in_a_batch():
    """The frame kernel's contact (the substep's capsules with their cull spheres, corrections applied to the
    nodes of the touched skin points) and its SIMD groups give the coloured launches' positions within float32, in
    a batch of two different presses (measured: 15 nm apart after 3 mm of press)."""
    P, T, base, top, s = check_block()
    E0, E1 = CHECK_BLOCK_YOUNGS
    head = VolumetricHead.from_tets(P, T, kinematic=base, skin_V=P[top], skin_F=np.zeros((0, 3), np.int64),
                                    youngs_modulus=E0 ** (1 - s) * E1 ** s, poisson_ratio=0.45)
    seq_solver, seq, contact = finger_press(head, "sequential")
    assert seq_solver.schedule is Schedule.SEQUENTIAL
    _, col, _ = finger_press(head, "coloured")
    rest = np.tile(P, (2, 1))
    moved = np.abs(col - rest).max(axis=1).reshape(2, -1).max(axis=1)
    assert (moved > 1.5e-3).all() and (contact.sum(axis=1) >= 3).all(), (
        f"setup: each press should move the block ~2 mm with several skin points in contact, moved "
        f"{moved * 1e3} mm, {contact.sum(axis=1)} in contact")
    err = np.abs(seq - col).max()
    assert err < 1e-6, f"sequential vs coloured finger press differ by {err * 1e9:.1f} nm (moved {moved * 1e3} mm)"


@pytest.fixture(scope="module")
def embedded_press():
    """176 skin points embedded 0.2 mm under the check block's top (sharing 82 nodes), a frictionless 6 mm sphere
    pressed 3 mm into the top's centre over 10 frames: (model, sphere pose of frame f, float64 minimiser, peak [m])."""
    from decafsim.solvers import reference_tet as rt

    P, T, kin, top = block(8, 6, 3, 0.04, 0.03, lambda x: 0.012)
    gx, gy = np.meshgrid(np.linspace(0.005, 0.035, 16), np.linspace(0.005, 0.025, 11), indexing="ij")
    skin = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, 0.012 - 2e-4)], 1)
    head = VolumetricHead.from_tets(P, T, kinematic=kin, skin_V=skin, skin_F=np.zeros((0, 3), np.int64),
                                    youngs_modulus=1.0e4, poisson_ratio=0.45)
    b = VolumetricBuilder()
    b.add_head(head)
    b.add_hand(1, smooth=1.0e-4, friction_static=0.0, friction_kinetic=0.0)
    model = b.finalize("cpu")
    assert len(np.unique(model.skin_nodes.numpy())) < model.skin_count, "setup: skin points should share nodes"
    radius, ramp = 0.006, 10

    def sphere(f):  # the sphere's lowest point 3 mm below the top's centre at frame `ramp`
        c = np.array([[0.02, 0.015, 0.012 + radius - 0.003 * min(f, ramp) / ramp]], np.float32)
        return c, c.copy(), np.array([[radius, radius]], np.float32)

    control = model.control()
    control.set_hand(*sphere(ramp))
    eq = rt.equilibrium_tet(model, control, hand_path=[sphere(f) for f in range(ramp // 2, ramp)], tol=1e-10)
    peak = float(np.linalg.norm(eq.x - model.rest_q.numpy(), axis=1).max())
    return model, sphere, eq.x, peak


def _press_error(embedded_press, schedule, substeps, frames):
    """Max node distance from the minimiser after ``frames`` frames, in % of the peak."""
    model, sphere, x_ref, peak = embedded_press
    solver = SolverVolumetric(model, substeps=substeps, iterations=10, damping=100.0, schedule=schedule)
    sa, sb, c = model.state(), model.state(), model.control()
    for f in range(1, frames + 1):
        c.set_hand(*sphere(f))
        solver.step(sa, sb, c, 0.02)
        sa, sb = sb, sa
    return 100.0 * float(np.linalg.norm(sa.q.numpy() - x_ref, axis=1).max()) / peak


def test_embedded_skin_press_converges_to_the_float64_minimiser_with_substeps(embedded_press):
    """The frame kernel's Gauss-Seidel skin contact comes to rest within 5 % of the float64 minimiser
    (decafsim.solvers.reference_tet) at 100 x 10 and closer at every finer substep (measured 30.6, 13.4, 2.5 % at 10,
    40, 100 substeps). A pass that averages the corrections of points that share a node (JACOBI's) rests 25, 19, 24 %
    away: a fixed point that is no equilibrium (docs/volumetric.md)."""
    errors = [_press_error(embedded_press, "sequential", substeps, 40) for substeps in (10, 40, 100)]
    assert errors[2] < 5.0 and errors[0] > errors[1] > errors[2], (
        f"rest state vs the float64 minimiser at 10 / 40 / 100 substeps: {[round(e, 2) for e in errors]} % of the "
        f"{embedded_press[3] * 1e3:.3f} mm peak")


def test_coloured_launches_resolve_the_embedded_skin_by_colour(embedded_press):
    """COLOURED runs the skin contact colour by colour (no two points of a colour share a node): at 40 x 10 it rests
    within 12 % of the minimiser (measured 9.0 %; the averaged pass 19.2 %), and its skin colours really share no
    node of nonzero weight."""
    model = embedded_press[0]
    solver = SolverVolumetric(model, substeps=40, iterations=10, schedule="coloured")
    nodes, w, order = model.skin_nodes.numpy(), model.skin_weights.numpy(), solver._skin_order.numpy()
    for off, cnt in solver._skin_colours:
        sel = order[off:off + cnt]
        used = nodes[sel][w[sel] != 0.0]
        assert len(np.unique(used)) == len(used), f"skin colour at {off} shares a node"
    err = _press_error(embedded_press, "coloured", 40, 25)
    assert err < 12.0, f"COLOURED rest state {err:.2f} % of the peak from the minimiser at 40 x 10"
