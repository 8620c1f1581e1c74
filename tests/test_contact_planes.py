"""The substep contact planes of the hand collision (kernels/xpbd_planes.py, paper Eq. 19), on CPU.

Closed forms for a straight capsule (its SDF is |p - c(t)| - r, the gradient the unit normal), the
fallback to the exact contact for a vertex without a plane that moves into the hand within a substep,
and the plane modes for two hands.
"""

import numpy as np
import warp as wp

from decafsim.kernels import xpbd_planes as kp
from decafsim.sim.scene import SceneBuilder
from decafsim.solvers import SolverXPBD, hand_distance
from shapes import grid

MARGIN = float(kp.PLANE_MARGIN)
R = 0.008
A, B = np.array([0.0, 0.0, 0.0]), np.array([0.03, 0.0, 0.0])


def _capsule_distance(p):
    t = np.clip((p - A) @ (B - A) / np.dot(B - A, B - A), 0.0, 1.0)
    c = A + np.outer(t, B - A)
    d = np.linalg.norm(p - c, axis=1)
    return d - R, (p - c) / d[:, None]


def _planes(points, capsules, thickness=0.0, hands=1):
    """Each point's (plane [N, 4], mode [N]) from the solver's plane kernel, hands of one capsule each."""
    V = np.asarray(points, np.float64)
    b = SceneBuilder()
    b.add_head(V, np.array([[0, 1, 2]]), stiffness=1.0)
    for _ in range(hands):
        b.add_hand(1, smooth=1e-3, thickness=thickness)
    m = b.finalize("cpu")
    c = m.control()
    a = np.array([cap[0] for cap in capsules])
    bb = np.array([cap[1] for cap in capsules])
    r = np.array([[cap[2], cap[2]] for cap in capsules])
    c.set_hand(a, bb, r, teleport=True)
    s = SolverXPBD(m)
    s._frame_setup(c, s._compliance, s._lo, s._hi)
    s._capsules_now(c, 1.0)
    plane, mode = wp.zeros(len(V), dtype=wp.vec4), wp.zeros(len(V), dtype=wp.int32)
    for cull in (True, False):  # the forward form and the differentiable one agree
        s._planes(c, s._lo, s._hi, 1.0, m.rest_q, plane, mode, cull=cull)
        if cull:
            first = plane.numpy().copy(), mode.numpy().copy()
    np.testing.assert_allclose(plane.numpy(), first[0], rtol=0, atol=1e-6, err_msg="forward vs taped planes")
    np.testing.assert_array_equal(mode.numpy(), first[1], err_msg="forward vs taped plane modes")
    return first


def test_plane_is_the_capsule_tangent_plane_within_the_margin():
    rng = np.random.default_rng(3)
    dirs = rng.normal(size=(40, 3))
    dirs[:, 0] = 0.0
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    clear = np.linspace(-0.003, 0.0035, len(dirs)) + 0.0001  # inside, touching, within and beyond the 2 mm margin
    P = np.c_[rng.uniform(0.005, 0.025, len(dirs)), np.zeros((len(dirs), 2))] + dirs * (R + clear)[:, None]
    plane, mode = _planes(P, [(A, B, R)], thickness=0.0005)
    d, n = _capsule_distance(P)
    c = d - 0.0005
    near = c < MARGIN
    assert (mode[near] == 0).all() and (mode[~near] == int(kp.PLANE_NONE)).all(), (
        f"modes {mode} for clearances {np.round(c * 1e3, 3)} mm (margin {MARGIN * 1e3} mm)")
    err_n = np.abs(plane[near, :3] - n[near]).max()
    assert err_n < 2e-5, f"plane normal vs the capsule's unit normal: {err_n:.2e}"
    # C(p0) = n . p0 + k is the clearance (|grad| = 1 for a straight capsule)
    c_plane = np.einsum("ij,ij->i", plane[near, :3], P[near]) + plane[near, 3]
    err_c = np.abs(c_plane - c[near]).max()
    assert err_c < 1e-7, f"plane value at p0 vs clearance: {err_c * 1e3:.2e} mm"
    # no plane: p0 is kept for the fallback test
    assert np.abs(plane[~near, :3] - P[~near]).max() < 1e-7, "p0 stored for vertices without a plane"


def test_plane_lies_outside_the_convex_capsule():
    """Points on the tangent plane of a capsule (a convex body) are outside it: projecting onto the plane
    and sliding along it never enters the hand."""
    p0 = np.array([[0.015, R - 0.002, 0.0]])  # 2 mm inside
    plane, mode = _planes(np.r_[p0, p0 + [0.001, 0, 0], p0 + [0, 0, 0.001]], [(A, B, R)])
    n, k = plane[0, :3], plane[0, 3]
    slide = p0[0] - (n @ p0[0] + k) * n + np.array([[s, 0.0, t] for s in (-0.01, 0.0, 0.01) for t in (-0.01, 0.0, 0.01)])
    d, _ = _capsule_distance(slide)
    assert mode[0] == 0 and d.min() >= -1e-7, f"plane points inside the capsule by {-d.min() * 1e3:.4f} mm"


def test_two_hands_within_the_margin_use_the_exact_contact():
    P = np.array([[0.015, 0.0, R + 0.001], [0.015, 0.0, R + 0.0015], [0.015, 0.0, 0.05]])
    other = (A + [0, 0, 2 * R + 0.0025], B + [0, 0, 2 * R + 0.0025], R)  # 2.5 mm above the first capsule's top
    plane, mode = _planes(P, [(A, B, R), other], hands=2)
    exact = int(kp.PLANE_EXACT)
    assert mode[0] == exact and mode[1] == exact, f"modes {mode}: both hands lie within 2 mm of vertices 0, 1"


def test_vertex_without_a_plane_pulled_into_the_hand_is_pushed_out():
    """A sheet 3 mm above a finger (beyond the 2 mm margin: no planes) whose tracking targets lie inside the
    finger: within one substep tracking pulls the vertices in, and the exact fallback (moved more than half
    the margin) must stop them at the surface. Without the fallback they would end ~3 mm inside."""
    V, F = grid(5, 5, 0.004)
    V = V + np.array([0.0, R + 0.003, 0.0])  # the sheet lies in y = R + 3 mm over the capsule along x
    b = SceneBuilder(gravity=(0.0, 0.0, 0.0))
    b.add_head(V, F, stiffness=1e-3, track_weight=1.0)
    b.add_hand(1, smooth=1e-3)
    m = b.finalize("cpu")
    c = m.control()
    a, bb = np.array([[-0.01, 0.0, 0.008]]), np.array([[0.03, 0.0, 0.008]])
    c.set_hand(a, bb, np.array([[R, R]]), teleport=True)
    target = V - np.array([0.0, 0.006, 0.0])  # 3 mm inside the finger's top
    c.track_target.assign(target.astype(np.float32))
    for schedule in ("sequential", "coloured", "block", "jacobi"):  # every schedule the CPU runs
        s = SolverXPBD(m, schedule=schedule, substeps=1, iterations=20)
        sa, sb = m.state(), m.state()
        s.step(sa, sb, c, 1.0 / 50.0)
        d = hand_distance(m, c, sb.q)
        over = (np.abs(V[:, 2] - 0.008) < 0.008) & (V[:, 0] > -0.005) & (V[:, 0] < 0.025)  # above the finger
        assert over.sum() >= 4, "setup: vertices above the finger"
        assert d[over].min() >= -1e-4, (f"{schedule}: penetration {-d[over].min() * 1e3:.4f} mm > 0.1 mm "
                                        f"(moved {np.linalg.norm(sb.q.numpy() - V, axis=1).max() * 1e3:.2f} mm)")
        moved = np.linalg.norm(sb.q.numpy()[over] - V[over], axis=1).max()
        assert moved > 0.5 * MARGIN, f"{schedule}: the vertices should move past half the margin, moved {moved * 1e3:.3f} mm"
