"""The float64 static-equilibrium reference (decafsim.solvers.reference) against finite differences and closed
forms, and one converged XPBD rest state against it (CPU, small meshes)."""

import numpy as np
import pytest
from shapes import grid

from decafsim.sim.scene import SceneBuilder
from decafsim.solvers import SolverXPBD, hand_distance
from decafsim.solvers import reference as ref

EPS = np.finfo(np.float64).eps


def _border(nx, ny):
    ij = np.arange(nx * ny)
    r, c = ij // ny, ij % ny
    return (r == 0) | (r == nx - 1) | (c == 0) | (c == ny - 1)


def _random_problem(seed=5):
    """A 4 x 4 sheet, crumpled, with random stiffness per element, tracking, gravity and one corner pinned."""
    rng = np.random.default_rng(seed)
    V, F = grid(4, 4, 0.005)
    V = V + rng.normal(scale=1.0e-3, size=V.shape)
    pinned = np.zeros(len(V), bool)
    pinned[0] = True
    prob = ref.Problem.from_mesh(V, F, k_stretch=1.0, k_bend=1.0, pinned=pinned, gravity=(0.0, -9.81, 0.0),
                                 k_track=rng.uniform(0.5, 5.0, len(V)), target=V + rng.normal(scale=1e-3, size=V.shape))
    prob.k_stretch = rng.uniform(10.0, 1000.0, len(prob.edges))
    prob.k_bend = rng.uniform(1.0e-4, 1.0e-1, len(prob.hinges))
    x = V + rng.normal(scale=1.5e-3, size=V.shape)
    return prob, x


def test_energy_gradient_matches_central_differences():
    """dE/dx of the reference equals central differences of E in float64 on a crumpled random sheet (stretch,
    bending, tracking, gravity; a pinned vertex has a zero row). Tolerance: the FD error estimated from two step
    sizes (Richardson) plus the float64 rounding of E over the step."""
    prob, x = _random_problem()
    G = ref.energy_gradient(prob, None, x)
    E0 = ref.energy(prob, None, x)
    h = 1.0e-6
    fd = np.zeros_like(x)
    fd_half = np.zeros_like(x)
    for i in range(len(x)):
        for k in range(3):
            for step, out in ((h, fd), (h / 2, fd_half)):
                xp, xm = x.copy(), x.copy()
                xp[i, k] += step
                xm[i, k] -= step
                out[i, k] = (ref.energy(prob, None, xp) - ref.energy(prob, None, xm)) / (2.0 * step)
    fd[0] = 0.0  # pinned: E does not depend on x[0] (it sits at its target)
    fd_half[0] = 0.0
    tol = 4.0 * np.abs(fd - fd_half) + 100.0 * EPS * abs(E0) / (h / 2)
    err = np.abs(G - fd_half)
    worst = np.unravel_index(np.argmax(err - tol), err.shape)
    assert np.all(err <= tol), (f"gradient vs central differences at vertex {worst[0]} axis {worst[1]}: "
                                f"{G[worst]:.9e} vs {fd_half[worst]:.9e} N (|diff| {err[worst]:.2e}, tol "
                                f"{tol[worst]:.2e}; max |G| {np.abs(G).max():.3e})")
    assert np.all(G[0] == 0.0), f"pinned vertex has gradient {G[0]}"


def _hanging_y(k, l0, a, m, g):
    """Depth y [m] below the pins (-a, 0), (a, 0) where a mass m hangs on two springs of stiffness k [N/m] and rest
    length l0 [m]: Newton on 2 k (l - l0) y / l = m g, l = hypot(a, y)."""
    y = l0
    for _ in range(60):
        length = np.hypot(a, y)
        f = 2.0 * k * (length - l0) * y / length - m * g
        df = 2.0 * k * (y * y / length ** 2 + (length - l0) * a * a / length ** 3)
        y -= f / df
    return y


def test_hanging_mass_stretch_equilibrium():
    """A 0.1 g vertex on two springs (s = 0.5 of the log compliance ranges (2, 20) and (0.05, 0.5) m/N) from two
    pinned vertices under gravity, read from a Model: the compliances are element_alpha's, and the reference's
    depth equals the closed form on the model's numbers (float32 rest values) to 1e-9 relative."""
    a, b, m, g = 0.01, 0.01, 1.0e-4, 9.81
    V = np.array([[-a, 0.0, 0.0], [a, 0.0, 0.0], [0.0, -b, 0.0]])
    for rng in ((2.0, 20.0), (0.05, 0.5)):
        bld = SceneBuilder(gravity=(0.0, -g, 0.0))
        bld.add_head(V, np.array([[0, 2, 1]]), stiffness=0.5, pinned=np.array([True, True, False]), mass=m,
                     stretch_compliance_range=rng)
        model = bld.finalize("cpu")
        prob = ref.problem(model)
        alpha = float(np.exp(0.5 * (np.log(rng[0]) + np.log(rng[1]))))
        spring = np.flatnonzero((prob.edges == 2).any(axis=1))
        assert np.allclose(1.0 / prob.k_stretch[spring], alpha, rtol=1e-6), (
            f"compliance {1.0 / prob.k_stretch[spring]} m/N, element_alpha gives {alpha}")
        eq = ref.equilibrium(model)
        rest = model.rest_q.numpy().astype(np.float64)
        g32 = -float(model.gravity[1])  # the model's float32 gravity (and mass 1 / inv_mass, exact here)
        want = _hanging_y(float(prob.k_stretch[spring[0]]), float(prob.l0[spring[0]]), rest[1, 0], m, g32)
        got = rest[0, 1] - eq.x[2, 1]
        assert abs(got / want - 1.0) < 1e-9, (f"alpha {alpha:.4f} m/N: hangs {got * 1e3:.9f} mm below the pins, "
                                              f"closed form {want * 1e3:.9f} mm (kkt {eq.kkt_residual:.1e} N)")
        assert abs(eq.x[2, 0]) < 1e-12, f"the mass moved sideways by {eq.x[2, 0]:.2e} m"


def test_flat_pinned_sheet_at_rest_has_zero_energy_and_gradient():
    """A flat 5 x 5 sheet with its border pinned, read from a Model, at rest: E = 0 and dE/dx = 0 to the float32
    rounding of the model's rest lengths (1 ulp of 5 mm times k), and the reference stays there."""
    V, F = grid(5, 5, 0.005)
    bld = SceneBuilder()
    bld.add_head(V, F, stiffness=0.3, pinned=_border(5, 5))
    model = bld.finalize("cpu")
    prob = ref.problem(model)
    x = model.rest_q.numpy().astype(np.float64)
    k = float(prob.k_stretch.max())
    ulp = 0.005 * 2.0 ** -23
    E, G = ref.energy(model, None, x), ref.energy_gradient(model, None, x)
    assert E <= len(prob.edges) * 0.5 * k * ulp ** 2, f"energy at rest {E:.3e} J"
    assert np.abs(G).max() <= 4.0 * k * ulp, f"gradient at rest {np.abs(G).max():.3e} N (k {k:.3g} N/m)"
    eq = ref.equilibrium(model)
    assert np.abs(eq.x - x).max() < 1e-9, f"the reference moved the rest sheet by {np.abs(eq.x - x).max():.2e} m"


def test_single_hinge_folded_to_a_known_angle():
    """Two triangles folded by phi about their shared edge: the reference's dihedral angle equals the model's
    rest angle (the solver's sign convention) and +-phi, E = k_b / 2 phi^2 when flattened, and with three
    vertices pinned the fourth returns to the folded angle from the flat start."""
    L, phi, kb = 0.01, 0.6, 2.0e-3
    fold = lambda ang: np.array([[0, 0, 0], [L, 0, 0], [L / 2, 0, L],  # noqa: E731
                                 [L / 2, -L * np.sin(ang), -L * np.cos(ang)]], float)
    V, F = fold(phi), np.array([[0, 1, 2], [1, 0, 3]])
    bld = SceneBuilder()
    bld.add_head(V, F, stiffness=1.0, pinned=np.array([True, True, True, False]),
                 bend_compliance_range=(1.0 / kb, 1.0 / kb))
    model = bld.finalize("cpu")
    prob = ref.problem(model)
    theta, _, ok = ref.dihedral(V, prob.hinges)
    theta0 = float(prob.theta0[0])
    assert ok.all() and abs(theta[0] - theta0) < 1e-6, f"dihedral {theta[0]:.7f} vs the model's rest {theta0:.7f}"
    assert abs(abs(theta0) - phi) < 1e-6, f"rest dihedral {theta0:.7f} rad, folded by {phi}"
    flat = fold(0.0)
    E = ref.energy(model, None, flat)
    want = 0.5 * float(prob.k_bend[0]) * theta0 ** 2
    assert abs(E / want - 1.0) < 1e-6, f"flattened hinge: E {E:.9e} J, k_b phi^2 / 2 = {want:.9e} J"
    eq = ref.equilibrium(model, x0=flat)
    th = float(ref.dihedral(eq.x, prob.hinges)[0][0])
    assert abs(th - theta0) < 1e-8, f"from flat the hinge settled at {th:.9f} rad, rest {theta0:.9f}"


def _press_model(*, k_stretch, k_bend, n=11, d=0.003):
    V, F = grid(n, n, d)
    pin = _border(n, n)
    bld = SceneBuilder()
    bld.add_head(V, F, pinned=pin, stretch_compliance_range=(1.0 / k_stretch,) * 2,
                 bend_compliance_range=(1.0 / k_bend,) * 2)
    bld.add_hand(1, smooth=1.0e-3, friction_static=0.0, friction_kinetic=0.0)
    return bld.finalize("cpu"), V, pin


def _sphere(centre_xz, radius, depth):
    """A capsule with equal end points: a sphere whose lowest point is ``depth`` below the sheet (y = 0)."""
    c = np.array([[centre_xz[0], radius - depth, centre_xz[1]]])
    return c, c.copy(), np.array([[radius, radius]])


def test_sphere_pressed_into_sheet_contacts_lie_on_the_sphere():
    """A 30 mm sphere pressed 4 mm into a pinned 11 x 11 sheet (stiff bending): several vertices touch, each
    active contact lies on the sphere (|d - r| < 1e-9 m), none inside; the KKT residual is small beside the
    contact forces; the reference's float64 SDF equals the solver's hand_distance (float32)."""
    model, _, pin = _press_model(k_stretch=200.0, k_bend=0.05)
    control = model.control()
    a, b, r = _sphere((0.015, 0.015), 0.03, 0.004)
    control.set_hand(a, b, r)
    a, b, r = (x.numpy().astype(np.float64) for x in (control.capsule_a1, control.capsule_b1, control.capsule_radius1))
    eq = ref.equilibrium(model, control)
    d = np.linalg.norm(eq.x - a[0], axis=1) - r[0, 0]
    assert len(eq.active_contacts) >= 5, f"only {len(eq.active_contacts)} active contacts"
    on = np.abs(d[eq.active_contacts]).max()
    assert on < 1e-9, f"active contacts lie up to {on:.2e} m off the sphere"
    assert d[~pin].min() > -1e-9, f"a vertex is {-d[~pin].min():.2e} m inside the sphere"
    fmax = float(eq.contact_force.max())
    assert eq.kkt_residual < 1e-9 * fmax, f"KKT residual {eq.kkt_residual:.2e} N against contact forces {fmax:.3e} N"
    assert eq.converged and eq.violation < 1e-9, f"not converged: violation {eq.violation:.2e} m"
    phi_solver = hand_distance(model, control, eq.x.astype(np.float32))
    phi_ref = ref.hand_sdf(eq.x.astype(np.float32).astype(np.float64), a, b, r, 1.0e-3)[0]
    gap = np.abs(phi_solver - phi_ref).max()
    assert gap < 1e-6, f"the reference's SDF differs from hand_distance by {gap:.2e} m"


def test_converged_xpbd_rest_state_matches_the_reference():
    """XPBD at 100 substeps x 10 iterations (Gauss-Seidel) on a soft pinned 11 x 11 sheet (k_e 50 N/m, k_b 1e-3
    N m) with a 10 mm sphere pressed 3 mm in over 10 frames, then held with damping for 90 frames (still: it moves
    <= 1e-6 m over the last 50, float32 jitter at this substep count is ~3e-7): at rest within 1 % of the peak
    displacement of the reference (max over vertices; measured 0.55 %). The rest state's bias is set by the
    substep, not the iterations: 6.4 % at 10 x 10, 3.7 % at 10 x 100, 1.6 % at 40 x 10 and at 40 x 40."""
    model, V, _ = _press_model(k_stretch=50.0, k_bend=1.0e-3)
    control = model.control()
    depth, ramp, frames = 0.003, 10, 100
    solver = SolverXPBD(model, substeps=100, iterations=10, damping=100.0, schedule="sequential")
    sa, sb = model.state(), model.state()
    history = []
    for f in range(frames):
        control.set_hand(*_sphere((0.015, 0.015), 0.01, depth * min(1.0, (f + 1) / ramp)))
        solver.step(sa, sb, control, 1.0 / 50.0)
        sa, sb = sb, sa
        if f >= frames - 51:
            history.append(sa.q.numpy().astype(np.float64))
    q = history[-1]
    moved = np.abs(history[-1] - history[0]).max()
    assert moved <= 1e-6, f"not at rest after {frames} frames: moved {moved:.2e} m over the last 50"
    eq = ref.equilibrium(model, control)
    peak = float(np.linalg.norm(eq.x - V, axis=1).max())
    err = np.linalg.norm(q - eq.x, axis=1)
    assert eq.error_estimate < 1e-6 * peak, f"reference error estimate {eq.error_estimate:.2e} m"
    assert err.max() < 0.01 * peak, (f"XPBD rest state differs from the reference by {err.max() * 1e3:.4f} mm "
                                     f"({100 * err.max() / peak:.2f} % of the {peak * 1e3:.3f} mm peak; RMS "
                                     f"{100 * np.sqrt(np.mean(err ** 2)) / peak:.2f} %)")


if __name__ == "__main__":
    pytest.main([__file__, "-q"])
