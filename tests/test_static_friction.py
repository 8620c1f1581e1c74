"""The quasi-static solve's hand friction (SolverStatic(friction=True)): Coulomb's law at the equilibrium of one
vertex held by its tracking spring under a sphere that presses it and then moves sideways (it sticks while the
tangential force is below mu N, slides with a tangential force of mu N beyond), a frictionless hand unchanged bit for
bit, bad settings refused, and no allocation per solve."""

import numpy as np
import pytest

from decafsim.errors import SolverError
from decafsim.sim.scene import SceneBuilder
from decafsim.solvers import SolverStatic
from shapes import normal_tangential, tracked_vertex_sheet

MU = 0.5
RADIUS = 0.1
DEPTH = 0.001


def _one_vertex(mu):
    """A 5 x 5 sheet (4 mm edges) pinned but for its centre vertex, which only its tracking spring holds (1,000 N/m;
    the edges' 1e-3 N/m and hinges' 1e-6 N m are ~1e-6 of the contact force), and one hand of Coulomb
    coefficient ``mu``: (model, centre index, rest positions)."""
    V, F, centre, pinned, weight = tracked_vertex_sheet()
    b = SceneBuilder()
    b.add_head(V, F, pinned=pinned, stretch_compliance_range=(1.0e3,) * 2, bend_compliance_range=(1.0e6,) * 2,
               track_weight=weight)
    b.add_hand(1, smooth=1.0e-4, friction_static=mu, friction_kinetic=mu)
    return b.finalize("cpu"), centre, V


def _press_then_shift(model, centre, V, shift, **options):
    """The sphere pressed DEPTH into the vertex, then moved ``shift`` [m] along x (a second solve from the first's
    equilibrium): (the vertex's position [m], the contact force on it [N] (the tracking spring's pull, which
    balances it), the sphere's final centre, the two solves' statistics)."""
    solver = SolverStatic(model, **options)
    control, state = model.control(), model.state()
    c = V[centre] + np.array([0.0, RADIUS - DEPTH, 0.0])
    r = np.array([[RADIUS, RADIUS]], np.float32)
    control.set_hand(c[None].astype(np.float32), c[None].astype(np.float32), r, teleport=True)
    first = solver.solve(state, control)
    c2 = c + np.array([shift, 0.0, 0.0])
    control.set_hand(c2[None].astype(np.float32), c2[None].astype(np.float32), r)
    second = solver.solve(state, control)
    x = state.q.numpy().astype(np.float64)[centre]
    k = float(control.track_weight.numpy()[centre] / model.track_compliance.numpy()[centre])
    return x, k * (x - V[centre]), c2, (first, second)


def test_a_small_shift_sticks_the_vertex_to_the_sphere():
    """Shifted 0.2 mm (the spring's 0.2 N against mu N = 0.5 N): the vertex moves with the sphere, within the 1 % the
    slip regularisation allows (stiffness 2 mu N / eps = 1e5 N/m against the spring's 1e3), and stays on it."""
    model, centre, V = _one_vertex(MU)
    shift = 2.0e-4
    x, force, c, stats = _press_then_shift(model, centre, V, shift, friction=True)
    assert all(s.all_converged for s in stats), stats
    moved = x[0] - V[centre][0]
    assert abs(moved - shift) <= 0.02 * shift, f"the sticking vertex moved {moved * 1e3:.4f} mm of the {shift * 1e3} mm"
    normal, tangential = normal_tangential(force, x, c)
    assert tangential < MU * normal, (tangential, normal)
    assert abs(np.linalg.norm(x - c) - RADIUS) < 1e-6, "the vertex left the sphere's surface"


def test_a_large_shift_slides_with_the_tangential_force_mu_n():
    """Shifted 2 mm (the spring would need 2 N, more than mu N = 0.5 N): the vertex slides, the contact's tangential
    force equals mu x its normal force within 1 %, and it lags the sphere."""
    model, centre, V = _one_vertex(MU)
    shift = 2.0e-3
    x, force, c, stats = _press_then_shift(model, centre, V, shift, friction=True)
    assert all(s.all_converged for s in stats), stats
    normal, tangential = normal_tangential(force, x, c)
    assert normal > 0.9, f"normal force {normal:.4f} N, expected ~1 N (1,000 N/m x 1 mm)"
    assert abs(tangential / normal - MU) <= 0.01 * MU, f"tangential / normal force {tangential / normal:.5f}, mu {MU}"
    assert 0.0 < x[0] - V[centre][0] < 0.5 * shift, f"the sliding vertex moved {(x[0] - V[centre][0]) * 1e3:.4f} mm"


def test_without_friction_the_contact_force_is_normal():
    """friction=False on the same hand (mu 0.5 in the model): the contact force has no tangential part (below 1e-3 of
    the normal force) however far the sphere moves."""
    model, centre, V = _one_vertex(MU)
    x, force, c, stats = _press_then_shift(model, centre, V, 2.0e-3, friction=False)
    normal, tangential = normal_tangential(force, x, c)
    assert tangential <= 1e-3 * normal, (tangential, normal)


def test_friction_on_a_frictionless_hand_changes_nothing():
    """friction=True with the hand's coefficient 0: the same equilibria as friction=False, bit for bit."""
    model, centre, V = _one_vertex(0.0)
    a = _press_then_shift(model, centre, V, 2.0e-3, friction=True)
    b = _press_then_shift(model, centre, V, 2.0e-3, friction=False)
    np.testing.assert_array_equal(a[0], b[0])
    assert [s.iterations.tolist() for s in a[3]] == [s.iterations.tolist() for s in b[3]]


def test_bad_friction_settings_are_refused():
    model, _, _ = _one_vertex(MU)
    with pytest.raises(SolverError, match="friction is solved by the newton method only"):
        SolverStatic(model, friction=True, method="vbd")
    with pytest.raises(SolverError, match="friction_slip must be finite and > 0"):
        SolverStatic(model, friction=True, friction_slip=0.0)


def test_a_frictional_solve_allocates_no_warp_array(warp_arrays_made):
    model, centre, V = _one_vertex(MU)
    solver = SolverStatic(model, friction=True)
    control, state = model.control(), model.state()
    c = (V[centre] + np.array([0.0, RADIUS - DEPTH, 0.0]))[None].astype(np.float32)
    control.set_hand(c, c.copy(), np.array([[RADIUS, RADIUS]], np.float32), teleport=True)
    solver.solve(state, control)
    made = warp_arrays_made()
    solver.solve(state, control)
    assert warp_arrays_made() == made, f"{warp_arrays_made() - made} wp.array(s) constructed during a solve"
