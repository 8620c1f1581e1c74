"""Gradients of the quasi-static equilibrium by its adjoint (decafsim.solvers.static.adjoint) against a closed form and
against finite differences of the float64 reference equilibrium (decafsim.solvers.reference), for the stiffness (per
vertex and global), the tracking targets and weights, and the hand's capsules, on a pressed sheet."""

import numpy as np
import pytest

from decafsim.errors import ShapeError
from decafsim.sim.scene import SceneBuilder
from decafsim.solvers import SolverStatic
from decafsim.solvers import reference as ref
from decafsim.solvers.static.adjoint import check_equilibrium, equilibrium_vjp
from finite_difference import fd_slope
from shapes import grid


def test_hanging_mass_stiffness_gradient_matches_the_closed_form():
    """A 0.1 g vertex on two springs (k = scale / alpha) under gravity: d(drop)/d(scale) from the adjoint equals the
    implicit-function derivative -f_k / f_d x dk/dscale of the closed-form balance f(d, k) = 2 k (l - l0) y / l - m g
    within 1e-6 relative (float64 throughout)."""
    a, b, m, g, alpha = 0.01, 0.01, 1.0e-4, 9.81, 0.5
    V = np.array([[-a, 0.0, 0.0], [a, 0.0, 0.0], [0.0, -b, 0.0]])
    bld = SceneBuilder(gravity=(0.0, -g, 0.0))
    bld.add_head(V, np.array([[0, 2, 1]]), stiffness=1.0, pinned=np.array([True, True, False]), mass=m,
                 stretch_compliance_range=(alpha, alpha), bend_compliance_range=(1.0e6, 1.0e6))
    model = bld.finalize("cpu")
    control = model.control()
    eq = ref.equilibrium(model, control, tol=1e-13)
    dL = np.zeros((3, 3))
    dL[2, 1] = -1.0  # L = drop = -y of the free vertex
    grad = equilibrium_vjp(model, control, eq.x, dL)
    l0, k = np.hypot(a, b), 1.0 / alpha
    y = -eq.x[2, 1]
    length = np.hypot(a, y)
    f_d = 2.0 * k * (y * y / length ** 2 + (length - l0) * a * a / length ** 3)
    f_k = 2.0 * (length - l0) * y / length
    want = -f_k / f_d * k  # dk/dscale = k at scale 1
    got = float(grad.stiffness_scale[0])
    assert abs(got / want - 1.0) < 1e-6, f"d drop / d scale: adjoint {got:.9e} m, closed form {want:.9e} m"
    assert abs(float(grad.vertex_stiffness.sum())) < 1e-12, "a uniform compliance range has no stiffness slope"


def _border(n):
    r, c = np.divmod(np.arange(n * n), n)
    return (r == 0) | (r == n - 1) | (c == 0) | (c == n - 1)


@pytest.fixture(scope="module")
def pressed_sheet():
    """An 11 x 11 sheet (3 mm edges, border pinned) with SSD-like stiffness s in [0.2, 0.8] over the compliance range
    1e-4 .. 1e-2 m/N (bending 10 .. 1000 1/(N m), the SSD range), weak tracking everywhere, and a horizontal capsule (radius 8 mm)
    pressed 2.5 mm into it: the reference equilibrium, a loss L = sum c . x with random c, and its adjoint."""
    n, d = 11, 0.003
    V, F = grid(n, n, d)
    rng = np.random.default_rng(3)
    bld = SceneBuilder()
    bld.add_head(V, F, stiffness=rng.uniform(0.2, 0.8, len(V)), pinned=_border(n),
                 stretch_compliance_range=(1.0e-4, 1.0e-2), bend_compliance_range=(10.0, 1000.0),
                 track_weight=np.full(len(V), 0.02))
    bld.add_hand(1, smooth=1.0e-3, friction_static=0.0, friction_kinetic=0.0)
    model = bld.finalize("cpu")
    control = model.control()
    control.set_track_targets(V + rng.normal(scale=2e-4, size=V.shape))
    r = 0.008
    a = np.array([[0.012, r - 0.0025, 0.015]])
    b = np.array([[0.018, r - 0.0025, 0.016]])
    control.set_hand(a, b, np.array([[r, r]]))
    eq = ref.equilibrium(model, control, tol=1e-11)
    c = rng.normal(size=V.shape)
    grad = equilibrium_vjp(model, control, eq.x, c)
    return model, control, eq, c, grad


def _loss_at(model, control, eq, c):
    x = ref.equilibrium(model, control, x0=eq.x, tol=1e-12).x
    return float(np.sum(c * x))


def _check(name, got, slope, se):
    tol = 0.02 * abs(slope) + 4.0 * se
    assert abs(got - slope) <= tol, (f"{name}: adjoint {got:.6e}, finite differences {slope:.6e} +- {se:.1e} "
                                     f"(|diff| {abs(got - slope):.2e} > {tol:.2e})")
    assert 4.0 * se < 0.02 * abs(slope), f"{name}: the finite differences do not resolve 2 % ({slope:.3e} +- {se:.1e})"


def test_the_press_has_active_contacts(pressed_sheet):
    model, control, eq, c, grad = pressed_sheet
    assert len(grad.active_contacts) >= 3 and np.all(grad.multipliers > 0.0), (
        f"{len(grad.active_contacts)} active contacts, multipliers {grad.multipliers}")
    assert set(grad.active_contacts.tolist()) == set(eq.active_contacts.tolist()), (
        f"active set {sorted(grad.active_contacts.tolist())} vs the reference's {sorted(eq.active_contacts.tolist())}")
    assert check_equilibrium(model, control, eq.x) < 1e-6


def test_stiffness_gradients_match_finite_differences(pressed_sheet):
    model, control, eq, c, grad = pressed_sheet
    s0 = model.vertex_stiffness.numpy().copy()
    direction = np.random.default_rng(5).normal(size=s0.shape)
    try:
        def along(eps):
            model.vertex_stiffness.assign((s0 + eps * direction).astype(np.float32))
            return _loss_at(model, control, eq, c)
        slope, se = fd_slope(along, eps=2e-3, points=5)
        _check("dL/ds . direction", float(grad.vertex_stiffness @ direction), slope, se)
    finally:
        model.vertex_stiffness.assign(s0)
    try:
        def scaled(eps):
            model.stiffness_scale.assign(np.array([1.0 + eps], np.float32))
            return _loss_at(model, control, eq, c)
        slope, se = fd_slope(scaled, eps=2e-3, points=5)
        _check("dL/dscale", float(grad.stiffness_scale[0]), slope, se)
    finally:
        model.stiffness_scale.assign(np.array([1.0], np.float32))


def test_tracking_gradients_match_finite_differences(pressed_sheet):
    model, control, eq, c, grad = pressed_sheet
    rng = np.random.default_rng(6)
    t0, w0 = control.track_target.numpy().copy(), control.track_weight.numpy().copy()
    dt, dw = rng.normal(size=t0.shape), rng.normal(size=w0.shape)
    try:
        def moved(eps):
            control.track_target.assign((t0 + eps * 1e-3 * dt).astype(np.float32))
            return _loss_at(model, control, eq, c)
        slope, se = fd_slope(moved, eps=0.5, points=5)
        _check("dL/dt . direction", float(np.sum(grad.track_target * dt)) * 1e-3, slope, se)
    finally:
        control.track_target.assign(t0)
    try:
        def weighted(eps):
            control.track_weight.assign((w0 + eps * dw).astype(np.float32))
            return _loss_at(model, control, eq, c)
        slope, se = fd_slope(weighted, eps=2e-3, points=5)
        _check("dL/dw . direction", float(grad.track_weight @ dw), slope, se)
    finally:
        control.track_weight.assign(w0)


@pytest.mark.parametrize("what", ["press", "slide", "end_a", "radius"])
def test_hand_gradients_match_finite_differences(pressed_sheet, what):
    """The capsule moved rigidly into the sheet (press) and along it (slide), one end point alone, and the radius."""
    model, control, eq, c, grad = pressed_sheet
    a0, b0, r0 = (arr.numpy().copy() for arr in (control.capsule_a1, control.capsule_b1, control.capsule_radius1))
    da, db, dr = np.zeros_like(a0), np.zeros_like(b0), np.zeros_like(r0)
    if what == "press":
        da[0, 1] = db[0, 1] = -1e-3
    elif what == "slide":
        da[0] = db[0] = [1e-3, 0.0, 0.5e-3]
    elif what == "end_a":
        da[0] = [0.3e-3, -1e-3, 0.2e-3]
    else:
        dr[0] = [1e-3, 1e-3]
    try:
        def posed(eps):
            control.set_hand(a0 + eps * da, b0 + eps * db, r0 + eps * dr, teleport=True)
            return _loss_at(model, control, eq, c)
        slope, se = fd_slope(posed, eps=0.03, points=5)
    finally:
        control.set_hand(a0, b0, r0, teleport=True)
    got = float(np.sum(grad.capsule_a * da) + np.sum(grad.capsule_b * db) + np.sum(grad.capsule_radius * dr))
    _check(f"dL/dhand ({what})", got, slope, se)


def test_the_static_solvers_float32_equilibrium_gives_the_same_gradient(pressed_sheet):
    """The adjoint at SolverStatic's float32 equilibrium agrees with the one at the float64 reference within 2 % (the
    solve's positions differ by ~1e-3 of the peak: the gradients by about as much)."""
    model, control, eq, c, grad = pressed_sheet
    state = model.state()
    SolverStatic(model, strict=True, rtol=1e-5, tol=1e-8).solve(state, control)
    g32 = equilibrium_vjp(model, control, state.q.numpy(), c)
    for name in ("vertex_stiffness", "stiffness_scale", "track_target", "capsule_a", "capsule_b", "capsule_radius"):
        want, got = getattr(grad, name), getattr(g32, name)
        err = float(np.linalg.norm(got - want)) / max(float(np.linalg.norm(want)), 1e-300)
        assert err < 0.02, f"{name}: |float32 - float64| / |float64| = {err:.3e}"


def test_bad_input_is_a_shape_error(pressed_sheet):
    model, control, eq, c, _ = pressed_sheet
    with pytest.raises(ShapeError, match=r"dL_dx must be finite with shape \[121, 3\]"):
        equilibrium_vjp(model, control, eq.x, c[:5])
    bad = eq.x.copy()
    bad[7, 0] = np.nan
    with pytest.raises(ShapeError, match="x must be finite"):
        equilibrium_vjp(model, control, bad, c)
