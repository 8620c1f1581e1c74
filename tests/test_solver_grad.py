"""Gradients of SolverXPBD through wp.Tape against central finite differences (small mesh, CPU).

Rollout: K frames of a finger pressed into a soft sheet pinned on two sides, with tracking and
gravity; loss L = sum_i w_i . q_i(final) with fixed random w. Parameters: per-vertex
stiffness, the per-scene stiffness scale, the hand's translation (all capsule end points),
each capsule end point on its own, the tracking targets, and (on a second scene) the
embedded hand's articulated pose, global rotation and translation through HandKinematics. Friction is off except in one test (its stick/slip switch is a kink). The
tape runs the differentiable schedules (COLOURED, JACOBI); FD rollouts the non-differentiable CPU path of the same
iteration (SEQUENTIAL, JACOBI: :data:`FAST`), which gives the same forward.
"""

import numpy as np
import pytest
import warp as wp
from finite_difference import fd_slope

from decafsim.sim.scene import SceneBuilder
from decafsim.solvers import SolverXPBD
from shapes import grid

FPS = 50.0
K, S, I = 3, 4, 4
FAST = {"coloured": "sequential", "jacobi": "jacobi"}
"""The fast CPU schedule whose forward each differentiable schedule reproduces."""


V, F = grid(6, 6, 0.005)
PIN = np.arange(len(V)) // 6 == 0
PIN |= np.arange(len(V)) // 6 == 5
RNG = np.random.default_rng(3)
S0 = 0.3 + 0.4 * RNG.random(len(V))
W = RNG.normal(size=(len(V), 3)).astype(np.float32)
CA = np.array([[0.0125, 0.0042, 0.0125], [0.0125, 0.012, 0.0125]])
CB = np.array([[0.0125, 0.012, 0.0125], [0.0125, 0.022, 0.0125]])
CR = np.array([[0.005, 0.005], [0.005, 0.004]])
TARGET = V + [0.0, 0.003, 0.0]


def build(requires_grad, mu=0.0):
    b = SceneBuilder(gravity=(0.0, -9.81, 0.0))
    b.add_head(V, F, stiffness=S0, pinned=PIN, track_weight=0.1, stretch_compliance_range=(3e-3, 3e-1),
               bend_compliance_range=(1e2, 1e4))
    b.add_hand(2, friction_static=mu, friction_kinetic=mu, smooth=1e-3)
    return b.finalize("cpu", requires_grad=requires_grad)


def forward(*, stiffness=S0, scale=1.0, shift=(0.0, 0.0, 0.0), da=0.0, db=0.0, target=TARGET, contact=False,
            schedule="sequential", mu=0.0, warm_start=False):
    """Loss of a rollout on the fast (non-differentiable) path (and the contact flags); da, db
    move the capsules' a and b end points one by one [m]."""
    m = build(False, mu)
    m.vertex_stiffness.assign(np.float32(stiffness))
    m.stiffness_scale.assign(np.float32([scale]))
    c = m.control()
    c.set_hand(CA + shift + da, CB + shift + db, CR)
    c.set_track_targets(target)
    solver = SolverXPBD(m, substeps=S, iterations=I, schedule=schedule, warm_start=warm_start)
    sa, sb = m.state(), m.state()
    for _ in range(K):
        solver.step(sa, sb, c, 1.0 / FPS)
        sa, sb = sb, sa
    loss = float(np.sum(sa.q.numpy().astype(np.float64) * W))
    return (loss, sa.contact.numpy() > 0) if contact else loss


@pytest.fixture(scope="module", params=["coloured", "jacobi"])
def taped(request):
    """Gradients of the loss from one taped rollout (per differentiable schedule), and the loss itself."""
    return tape_grads(request.param)


def tape_grads(schedule="coloured", mu=0.0, warm_start=False):
    m = build(True, mu)
    c = m.control()
    c.set_hand(CA, CB, CR)
    c.set_track_targets(TARGET)
    solver = SolverXPBD(m, substeps=S, iterations=I, tape_frames=K, schedule=schedule, warm_start=warm_start)
    states = [m.state() for _ in range(K + 1)]
    tape = wp.Tape()
    with tape:
        for k in range(K):
            solver.step(states[k], states[k + 1], c, 1.0 / FPS)
    tape.backward(grads={states[K].q: wp.array(W, dtype=wp.vec3)})
    ga, gb = (c.capsule_a0.grad.numpy() + c.capsule_a1.grad.numpy(), c.capsule_b0.grad.numpy() + c.capsule_b1.grad.numpy())
    loss = float(np.sum(states[K].q.numpy().astype(np.float64) * W))
    return dict(schedule=schedule, fast=FAST[schedule], loss=loss, stiffness=m.vertex_stiffness.grad.numpy().copy(), scale=float(m.stiffness_scale.grad.numpy()[0]),
                translation=(ga + gb).sum(axis=0), capsule_a=ga, capsule_b=gb, target=c.track_target.grad.numpy().copy())


def check(name, grad, fd, tol=0.02):
    assert abs(fd) > 1e-6, f"{name}: finite difference {fd:.3e} too small to test"
    rel = abs(grad - fd) / abs(fd)
    assert rel < tol, f"{name}: tape {grad:.6e} vs central FD {fd:.6e} (rel {rel:.3%})"


def test_forward_matches_fast_path(taped):
    """The differentiable (ping-pong) forward equals the fast CPU forward of the same iteration."""
    fast = forward(schedule=taped["fast"])
    assert abs(taped["loss"] - fast) < 1e-6 * max(1.0, abs(fast)), f"{taped['loss']} vs {fast}"


def test_grad_vertex_stiffness(taped):
    """dL/ds (per-vertex stiffness) along a random direction vs central FD."""
    u = np.random.default_rng(7).normal(size=len(V)) * ~PIN
    eps = 0.05
    fd = (forward(stiffness=S0 + eps * u, schedule=taped["fast"]) - forward(stiffness=S0 - eps * u, schedule=taped["fast"])) / (2 * eps)
    check("stiffness", float(taped["stiffness"] @ u), fd)


def test_grad_stiffness_scale(taped):
    """dL/dlog(stiffness_scale) vs a least-squares slope over 9 steps of log(scale) in [-0.3, 0.3].

    The scale moves this loss little (Jacobi: ~2e-6 per unit of log scale, ~1e-7 for a central difference at
    eps 0.05, within a few float32 scatters of the rollout), so the slope comes from a cubic fit whose residuals
    measure that scatter (tests/finite_difference.py): the bound is 2 % plus four standard errors, and the fit
    must resolve 2 %."""
    slope, err = fd_slope(lambda x: forward(scale=float(np.exp(x)), schedule=taped["fast"]), eps=0.3)
    assert err < 0.02 * abs(slope), f"stiffness_scale ({taped['schedule']}): FD slope {slope:.4e} +- {err:.1e} not resolved"
    grad = taped["scale"]  # dL/dscale at scale 1 = dL/dlog(scale)
    assert abs(grad - slope) < 0.02 * abs(slope) + 4 * err, (
        f"stiffness_scale ({taped['schedule']}): tape {grad:.6e} vs FD slope {slope:.6e} +- {err:.1e}")


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_grad_hand_translation(taped, axis):
    """dL/d(hand translation) (all capsule end points moved together) vs central FD."""
    eps = 1e-4
    d = np.zeros(3)
    d[axis] = eps
    fd = (forward(shift=d, schedule=taped["fast"]) - forward(shift=-d, schedule=taped["fast"])) / (2 * eps)
    check(f"translation[{axis}]", float(taped["translation"][axis]), fd)


def test_grad_capsule_end_points(taped):
    """dL/d(every capsule end point on its own): the hand's pose in the solver's terms (any
    articulation or rotation moves the end points), along a random direction vs central FD."""
    rng = np.random.default_rng(13)
    ua, ub = rng.normal(size=CA.shape), rng.normal(size=CB.shape)
    eps = 1e-4
    fd = (forward(da=eps * ua, db=eps * ub, schedule=taped["fast"])
          - forward(da=-eps * ua, db=-eps * ub, schedule=taped["fast"])) / (2 * eps)
    check("capsule end points", float(np.sum(taped["capsule_a"] * ua) + np.sum(taped["capsule_b"] * ub)), fd)


def test_grad_tracking_targets(taped):
    """dL/d(tracking targets) along a random direction vs central FD.

    The direction leaves out the targets of vertices in contact: there the loss has kinks
    (contacts switching on and off) at the scale of any usable float32 FD step. C = |p - t|
    curves on the scale of |p - t| (~1 mm here), so the step is 1e-5 m: at 1e-4 the central
    difference itself is off by ~1 %.
    """
    _, touching = forward(contact=True, schedule=taped["fast"])
    assert touching.sum() >= 2, "setup: the finger should touch the sheet"
    u = np.random.default_rng(11).normal(size=V.shape) * ~touching[:, None]
    eps = 1e-5
    fd = (forward(target=TARGET + eps * u, schedule=taped["fast"]) - forward(target=TARGET - eps * u, schedule=taped["fast"])) / (2 * eps)
    check("track_target", float(np.sum(taped["target"] * u)), fd)



def test_grad_hand_translation_with_friction():
    """With Coulomb friction on (mu = 0.5), dL/d(hand translation) still matches central FD.

    The stick/slip switch is a kink; here the contacts stay in one regime under the small
    step (3e-5 m), so the derivative exists and the tape reproduces it.
    """
    g = tape_grads("coloured", mu=0.5)
    eps = 3e-5
    for axis in (0, 1):
        d = np.zeros(3)
        d[axis] = eps
        fd = (forward(shift=d, mu=0.5) - forward(shift=-d, mu=0.5)) / (2 * eps)
        check(f"translation[{axis}] with friction", float(g["translation"][axis]), fd)



# The embedded hand, its index finger pressed 2 mm into a pinned 4 x 4 cm sheet: pose -> capsules
# (HandKinematics, taped) -> SolverXPBD (taped). FD rollouts pose the hand with the float64 NumPy model.
HAND_SHEET_V, HAND_SHEET_F = grid(9, 9, 0.005)
_ij = np.arange(len(HAND_SHEET_V))
HAND_SHEET_PIN = (_ij // 9 == 0) | (_ij // 9 == 8) | (_ij % 9 == 0) | (_ij % 9 == 8)
HAND_W = np.random.default_rng(17).normal(size=HAND_SHEET_V.shape).astype(np.float32)


@pytest.fixture(scope="module")
def posed_hand():
    from decafsim.assets.hand import align_fingertip, default_hand, pointing_pose

    hand = default_hand()
    pose = pointing_pose()
    rot, trans = align_fingertip(hand, pose, target=HAND_SHEET_V.mean(axis=0) - [0.0, 0.002, 0.0], direction=[0.0, -1.0, 0.0])
    return hand, pose, rot, trans


def _hand_sheet(hand, requires_grad):
    b = SceneBuilder()
    b.add_head(HAND_SHEET_V, HAND_SHEET_F, stiffness=0.5, pinned=HAND_SHEET_PIN)
    b.add_hand(hand.capsule_count, smooth=hand.sdf_smooth)
    return b.finalize("cpu", requires_grad=requires_grad)


def _hand_sheet_loss(hand, pose, rot, trans):
    m = _hand_sheet(hand, False)
    c = m.control()
    _, _, a, bb, r = hand.forward64(pose, None, rot, trans)
    c.set_hand(a, bb, r)
    solver = SolverXPBD(m, substeps=S, iterations=I)
    sa, sb = m.state(), m.state()
    for _ in range(K):
        solver.step(sa, sb, c, 1.0 / FPS)
        sa, sb = sb, sa
    return float(np.sum(sa.q.numpy().astype(np.float64) * HAND_W)), int(sa.contact.numpy().sum())


def test_grad_hand_pose_through_kinematics(posed_hand):
    """dL/d(MANO-style pose, global rotation, translation) of the embedded hand, taped through
    HandKinematics.update and wp.copy into the control's capsule arrays, vs central FD."""
    from decafsim.assets.hand_kinematics import HandKinematics

    hand, pose, rot, trans = posed_hand
    m = _hand_sheet(hand, True)
    c = m.control()
    kin = HandKinematics(hand, device="cpu", requires_grad=True)
    kin.set_parameters(pose, None, rot, trans)
    solver = SolverXPBD(m, substeps=S, iterations=I, tape_frames=K)
    states = [m.state() for _ in range(K + 1)]
    tape = wp.Tape()
    with tape:
        kin.update()
        for dst, src in ((c.capsule_a0, kin.capsule_a), (c.capsule_a1, kin.capsule_a), (c.capsule_b0, kin.capsule_b),
                         (c.capsule_b1, kin.capsule_b), (c.capsule_radius0, kin.capsule_radius),
                         (c.capsule_radius1, kin.capsule_radius)):
            wp.copy(dst, src)
        for k in range(K):
            solver.step(states[k], states[k + 1], c, 1.0 / FPS)
    tape.backward(grads={states[K].q: wp.array(HAND_W, dtype=wp.vec3)})
    loss, touching = _hand_sheet_loss(hand, pose, rot, trans)
    assert touching >= 1, "setup: the fingertip should touch the sheet"
    taped_loss = float(np.sum(states[K].q.numpy().astype(np.float64) * HAND_W))
    assert abs(taped_loss - loss) < 1e-5 * abs(loss), f"taped forward {taped_loss:.9f} vs fast path {loss:.9f}"

    u = np.random.default_rng(19).normal(size=45)
    eps = 1e-3
    fd = (_hand_sheet_loss(hand, pose + eps * u, rot, trans)[0] - _hand_sheet_loss(hand, pose - eps * u, rot, trans)[0]) / (2 * eps)
    check("hand pose (random direction)", float(kin.pose.grad.numpy()[0] @ u), fd)
    for axis in range(3):
        e = np.eye(3)[axis]
        fd = (_hand_sheet_loss(hand, pose, rot + eps * e, trans)[0] - _hand_sheet_loss(hand, pose, rot - eps * e, trans)[0]) / (2 * eps)
        check(f"hand rotation[{axis}]", float(kin.rotation.grad.numpy()[0][axis]), fd)
        fd = (_hand_sheet_loss(hand, pose, rot, trans + 1e-4 * e)[0] - _hand_sheet_loss(hand, pose, rot, trans - 1e-4 * e)[0]) / 2e-4
        check(f"hand translation[{axis}] via kinematics", float(kin.translation.grad.numpy()[0][axis]), fd)


def test_tape_records_only_differentiable_kernels():
    # zeroing, culling boxes and the finite check stay off the tape (backward has nothing to warn about)
    m = build(True)
    c = m.control()
    c.set_hand(CA, CB, CR)
    solver = SolverXPBD(m, substeps=2, iterations=2, tape_frames=1)
    sa, sb = m.state(), m.state()
    tape = wp.Tape()
    with tape:
        solver.step(sa, sb, c, 1.0 / FPS)
    off = sorted({k.key for k, *_ in (x for x in tape.launches if not callable(x))
                  if k.options.get("enable_backward", k.module.options.get("enable_backward")) is False})
    assert not off, f"kernels without an adjoint recorded on the tape: {off}"


@pytest.mark.parametrize("schedule", ["coloured", "jacobi"])
def test_taped_path_with_a_mesh_collider_matches_the_fast_path(schedule):
    """A taped model with a mesh collider gets the passes built with mesh contact (kernels.xpbd_solve.taped): a
    sheet thrown onto a box lands on its top as on the fast path, and the stiffness gradient is finite."""
    from shapes import sheet_over_box

    Vs, Fs, bx, bf = sheet_over_box(0.003)
    runs = []
    for rg in (False, True):
        b = SceneBuilder()
        b.add_head(Vs, Fs, stiffness=1.0)
        b.add_mesh_collider(bx, bf, thickness=2e-4)
        m = b.finalize("cpu", requires_grad=rg)
        states = [m.state() for _ in range(K + 1)]
        states[0].qd.assign(np.tile(np.float32([0.05, -0.4, 0.0]), (len(Vs), 1)))  # sliding: the mesh friction acts
        solver = SolverXPBD(m, substeps=S, iterations=I, schedule=schedule, tape_frames=K)
        tape = wp.Tape()
        with tape:
            for k in range(K):
                solver.step(states[k], states[k + 1], m.control(), 1.0 / FPS)
        q = states[K].q.numpy()
        touched = sum(float(st.contact.numpy().sum()) for st in states[1:])
        assert touched > 0, f"requires_grad={rg}: the sheet should touch the box"
        assert q[:, 1].min() > 0.0, f"requires_grad={rg}: lowest vertex at y = {q[:, 1].min() * 1e3:.4f} mm, inside the box"
        if rg:
            tape.backward(grads={states[K].q: wp.array(np.ones((len(Vs), 3), np.float32), dtype=wp.vec3)})
            g = m.vertex_stiffness.grad.numpy()
            assert np.isfinite(g).all() and np.abs(g).max() > 0, f"stiffness gradient {g[:4]}"
        runs.append(q)
    err = np.abs(runs[0] - runs[1]).max()
    assert err < 1e-7, f"taped and fast paths differ by {err:.3e} m on the box"
