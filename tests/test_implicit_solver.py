"""Backward-Euler dynamics (decafsim.solvers.SolverImplicit) on the CPU: one step against the float64 minimiser of the
incremental potential (the inertia term m / (2 h^2) |x - x~|^2 is a tracking spring of stiffness m / h^2 towards x~,
so the reference solver's tracking carries it), the velocity it implies, a stiff sheet pressed dynamically coming to
rest at the static equilibrium where XPBD's rest state does not, bad settings, no allocation per step."""

from dataclasses import replace

import numpy as np
import pytest

from decafsim.errors import SolverError
from decafsim.sim.scene import SceneBuilder
from decafsim.solvers import SolverImplicit, SolverStatic, SolverXPBD
from decafsim.solvers import reference as ref
from shapes import grid

EPS32 = float(np.finfo(np.float32).eps)
H = 0.02  # s: one frame at 50 fps


def gravity_sheet(k_stretch, k_bend, n=11, d=0.003):
    """An n x n sheet of d [m] spacing under gravity, border pinned, uniform stiffness, one frictionless hand."""
    V, F = grid(n, n, d)
    ij = np.arange(n * n)
    r, c = ij // n, ij % n
    border = (r == 0) | (r == n - 1) | (c == 0) | (c == n - 1)
    bld = SceneBuilder(gravity=(0.0, -9.81, 0.0))
    bld.add_head(V, F, pinned=border, stretch_compliance_range=(1.0 / k_stretch,) * 2,
                 bend_compliance_range=(1.0 / k_bend,) * 2, mass=2.0e-4)
    bld.add_hand(1, smooth=1.0e-3, friction_static=0.0, friction_kinetic=0.0)
    return bld.finalize("cpu"), V


def _sphere(centre, radius, depth):
    """A capsule with equal end points whose lowest point is ``depth`` below the sheet's plane (y = 0)."""
    c = np.array([[centre, radius - depth, centre]], np.float32)
    return c, c.copy(), np.array([[radius, radius]], np.float32)


def _incremental_potential(model, control, x_tilde, h):
    """The reference Problem whose energy is E(x) + sum m / (2 h^2) |x - x~|^2 (+ a constant): each free vertex's
    tracking spring k t and the inertia's m / h^2 x~ merged into one spring of stiffness k + m / h^2."""
    prob = ref.problem(model, control)
    inv_mass = model.inv_mass.numpy().astype(np.float64)
    km = np.divide(1.0 / h ** 2, inv_mass, out=np.zeros_like(inv_mass), where=prob.free & (inv_mass > 0.0))
    k = prob.k_track + km
    target = (prob.k_track[:, None] * prob.target + km[:, None] * x_tilde) / np.maximum(k, 1e-300)[:, None]
    return replace(prob, k_track=k, target=np.where(prob.free[:, None], target, prob.target))


def test_one_step_is_the_minimiser_of_the_incremental_potential():
    """From a perturbed, moving sheet with a sphere 2 mm into it: one step's positions equal the float64 minimiser of
    the incremental potential (within 0.2 % of the step's largest move: the solve's tolerance), and its velocity is
    (x_{n+1} - x_n) / h x (1 - damping h) to float32 rounding."""
    model, V = gravity_sheet(300.0, 0.01)
    rng = np.random.default_rng(3)
    free = ~model.pinned.numpy().astype(bool)
    x0 = (V + np.where(free[:, None], rng.normal(scale=2.0e-4, size=V.shape), 0.0)).astype(np.float32)
    v0 = np.where(free[:, None], rng.normal(scale=0.02, size=V.shape), 0.0).astype(np.float32)
    x0[:, 1] = np.where(free, np.minimum(x0[:, 1], 1.0e-3), x0[:, 1])
    control = model.control()
    control.set_hand(*_sphere(0.015, 0.03, 0.002), teleport=True)
    sa, sb = model.state(), model.state()
    sa.q.assign(x0)
    sa.qd.assign(v0)
    damping = 5.0
    solver = SolverImplicit(model, damping=damping, tol=1.0e-9, rtol=1.0e-5, strict=True)
    solver.step(sa, sb, control, H)
    x1 = sb.q.numpy().astype(np.float64)
    x_tilde = x0.astype(np.float64) + H * v0.astype(np.float64)
    eq = ref.equilibrium(_incremental_potential(model, control, x_tilde, H), x0=x0.astype(np.float64), tol=1e-11)
    move = float(np.linalg.norm(eq.x - x0, axis=1).max())
    err = float(np.linalg.norm(x1 - eq.x, axis=1).max())
    assert move > 1.0e-4, f"the step should move the sheet (largest move {move * 1e3:.4f} mm)"
    assert err <= 2.0e-3 * move, (f"step vs the incremental potential's minimiser: {err * 1e6:.3f} um, "
                                  f"{100 * err / move:.4f} % of the {move * 1e3:.4f} mm move")
    assert len(eq.active_contacts) > 0, "the sphere should touch the sheet"
    want = (x1 - x0.astype(np.float64)) * ((1.0 - damping * H) / H)
    got = sb.qd.numpy().astype(np.float64)
    tol = 4.0 * EPS32 * (np.abs(x1).max() / H + np.abs(want).max())
    assert np.abs(got - want).max() <= tol, f"velocity off by {np.abs(got - want).max():.2e} m/s (tol {tol:.1e})"


def _press_to_rest(solver, model, depth, *, ramp=5, cap=400, window=20, still=1.0e-8):
    """The sphere lowered from 1 mm above the sheet to ``depth`` over ``ramp`` frames, then held until no vertex
    moves more than ``still`` [m] over ``window`` frames: (positions float64 [N, 3], frames, rested)."""
    control = model.control()
    sa, sb = model.state(), model.state()
    ring = []
    for f in range(cap):
        d = -1.0e-3 + (depth + 1.0e-3) * min(1.0, (f + 1) / ramp)
        control.set_hand(*_sphere(0.015, 0.03, d))
        solver.step(sa, sb, control, H)
        sa, sb = sb, sa
        ring = (ring + [sa.q.numpy().astype(np.float64)])[-(window + 1):]
        if f >= ramp + window and np.abs(ring[-1] - ring[0]).max() <= still:
            return ring[-1], f + 1, True
    return ring[-1], cap, False


def test_stiffest_tissue_comes_to_rest_at_the_static_equilibrium():
    """The stiffest tissue the SSD map gives (k 1e4 N/m, 0.1 N m), a 30 mm sphere lowered 4 mm into the sheet and held:
    SolverImplicit's rest state is the float64 static minimiser within 0.1 % of the peak displacement (the issue's
    bar is 1 %), while SolverXPBD at its default 10 x 10 (same frames, damping 100 1/s) rests more than 1 % away."""
    model, V = gravity_sheet(1.0e4, 0.1)
    x, frames, rested = _press_to_rest(SolverImplicit(model), model, 0.004)
    assert rested, f"SolverImplicit did not come to rest in {frames} frames"
    control = model.control()
    control.set_hand(*_sphere(0.015, 0.03, 0.004))
    eq = ref.equilibrium(model, control, tol=1e-10)
    peak = float(np.linalg.norm(eq.x - V, axis=1).max())
    err = float(np.linalg.norm(x - eq.x, axis=1).max())
    assert err <= 1.0e-3 * peak, (f"implicit rest vs the static minimiser: {err * 1e6:.3f} um = "
                                  f"{100 * err / peak:.4f} % of the {peak * 1e3:.3f} mm peak after {frames} frames")
    xp, _, _ = _press_to_rest(SolverXPBD(model, damping=100.0, schedule="sequential"), model, 0.004, cap=frames)
    err_xpbd = float(np.linalg.norm(xp - eq.x, axis=1).max())
    assert err_xpbd > 0.01 * peak, (f"XPBD 10 x 10 rests {100 * err_xpbd / peak:.3f} % from the minimiser: this "
                                    f"case no longer shows the bias SolverImplicit removes")


def test_solve_without_inertia_is_the_static_solve():
    """SolverImplicit.solve is SolverStatic's (no inertia), bit for bit, after a step has run (and ``reset`` has
    cleared the contact multipliers the step kept)."""
    model, V = gravity_sheet(300.0, 0.01, n=7)
    control = model.control()
    control.set_hand(*_sphere(0.009, 0.02, 0.002), teleport=True)
    implicit = SolverImplicit(model)
    sa, sb = model.state(), model.state()
    implicit.step(sa, sb, control, H)
    s1, s2 = model.state(), model.state()
    implicit.reset()
    implicit.solve(s1, control)
    SolverStatic(model).solve(s2, control)
    assert np.array_equal(s1.q.numpy(), s2.q.numpy()), np.abs(s1.q.numpy() - s2.q.numpy()).max()


def test_bad_settings_are_refused():
    model, _ = gravity_sheet(300.0, 0.01, n=5)
    with pytest.raises(SolverError, match="newton method only"):
        SolverImplicit(model, method="vbd")
    with pytest.raises(SolverError, match="damping must be finite and >= 0"):
        SolverImplicit(model, damping=-1.0)
    solver = SolverImplicit(model)
    with pytest.raises(SolverError, match="dt must be > 0"):
        solver.step(model.state(), model.state(), model.control(), 0.0)


def test_step_allocates_no_warp_array(warp_arrays_made):
    """After construction and a first step (which compiles), a step constructs no wp.array."""
    model, _ = gravity_sheet(300.0, 0.01, n=6)
    control = model.control()
    control.set_hand(*_sphere(0.0075, 0.02, 0.001))
    solver = SolverImplicit(model)
    sa, sb = model.state(), model.state()
    solver.step(sa, sb, control, H)
    made = warp_arrays_made()
    solver.step(sb, sa, control, H)
    assert warp_arrays_made() == made, f"{warp_arrays_made() - made} wp.array(s) constructed during a step"


def test_backward_euler_never_gains_energy_on_an_oscillator():
    """A free vertex on its tracking spring (k 0.25 N/m, m 1e-4 kg: omega h = 1 at h = 0.02 s; the edges 1e-5 N/m),
    released 1 mm from its target without damping: backward Euler's energy (m v^2 / 2 + k x^2 / 2) never grows from
    step to step (unconditional stability), decays by the closed-form ratio of the first step within 1 %, and the
    vertex comes to rest at the target."""
    from shapes import tracked_vertex_sheet

    V, F, c, pinned, weight = tracked_vertex_sheet()
    bld = SceneBuilder()
    bld.add_head(V, F, pinned=pinned, stretch_compliance_range=(1.0e5,) * 2, bend_compliance_range=(1.0e8,) * 2,
                 track_weight=weight * 2.5e-4, mass=1.0e-4)
    model = bld.finalize("cpu")
    k = 2.5e-4 / float(model.track_compliance.numpy()[c])
    m = 1.0 / float(model.inv_mass.numpy()[c])
    solver = SolverImplicit(model, tol=1.0e-12, rtol=0.0)
    control, sa, sb = model.control(), model.state(), model.state()
    q = sa.q.numpy()
    q[c, 1] += 1.0e-3
    sa.q.assign(q)
    energies = []
    for _ in range(60):
        solver.step(sa, sb, control, H)
        sa, sb = sb, sa
        x = float(sa.q.numpy()[c, 1] - V[c, 1])
        v = float(sa.qd.numpy()[c, 1])
        energies.append(0.5 * m * v * v + 0.5 * k * x * x)
    e0 = 0.5 * k * 1.0e-6
    grow = max(b - a for a, b in zip(energies, energies[1:]))
    assert grow <= 1e-6 * e0, f"energy grew by {grow:.3e} J in a step (initial {e0:.3e} J)"
    # first step of backward Euler from rest at x0: x1 = x0 / (1 + w^2 h^2), v1 = (x1 - x0) / h
    w2h2 = k * H * H / m
    x1 = 1.0e-3 / (1.0 + w2h2)
    want = 0.5 * m * ((x1 - 1.0e-3) / H) ** 2 + 0.5 * k * x1 ** 2
    assert abs(energies[0] / want - 1.0) < 0.01, f"first-step energy {energies[0]:.4e} J, closed form {want:.4e} J"
    assert energies[-1] < 1e-6 * e0, f"not at rest after 60 steps: {energies[-1]:.3e} J of {e0:.3e}"
