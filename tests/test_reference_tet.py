"""The float64 tet reference (decafsim.solvers.reference_tet): its energy gradient against central differences,
closed forms (a rest mesh, a uniformly scaled tet, uniaxial stretch), and SolverVolumetric's rest state against it."""

import numpy as np
import pytest
import warp as wp
from shapes import tet_block as block

from decafsim.sim.volumetric import VolumetricBuilder, VolumetricHead
from decafsim.solvers import SolverVolumetric
from decafsim.solvers import reference_tet as rt

wp.config.log_level = wp.LOG_WARNING
EPS64 = np.finfo(np.float64).eps
ONE_TET = (np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 0.01]]), np.array([[0, 1, 2, 3]]))


def _block_problem(material, **kw):
    P, T, _, _ = block(3, 2, 2, 0.015, 0.01, lambda x: 0.01)
    return rt.TetProblem.from_tets(P, T, mu=3.0e3, lam=1.2e4, fixed_mask=P[:, 0] < 1e-9, material=material, **kw), P


@pytest.mark.parametrize("material", rt.MATERIALS)
def test_energy_gradient_matches_central_differences(material):
    """Along a random direction at a random 1 mm perturbation: central differences at step h carry truncation
    ~h^2 |E'''| and rounding ~eps |E| / h; the bound is both with a factor 100 (numbers in the message)."""
    prob, P = _block_problem(material)
    rng = np.random.default_rng(1)
    x = P + 1.0e-3 * rng.standard_normal(P.shape)
    d = rng.standard_normal(P.shape)
    d[~prob.free] = 0.0
    d /= np.abs(d).max()
    G = rt.energy_gradient_tet(prob, x=x)
    exact = float(np.sum(G * d))
    for h in (1.0e-6, 1.0e-7):
        fd = (rt.energy_tet(prob, x=x + h * d) - rt.energy_tet(prob, x=x - h * d)) / (2.0 * h)
        E = abs(rt.energy_tet(prob, x=x))
        # |E'''| along d ~ |E| / (1 mm)^3 (the perturbation's scale): truncation bound h^2 |E| / (6 mm^3)
        bound = 100.0 * (EPS64 * E / h + h * h * E / 6.0 / 1.0e-9)
        assert abs(fd - exact) <= bound, (f"{material}: dE/dx . d = {exact:.12e}, central difference (h = {h:g} m) "
                                          f"{fd:.12e}, difference {abs(fd - exact):.2e} > bound {bound:.2e}")


@pytest.mark.parametrize("material", rt.MATERIALS)
def test_rest_mesh_has_zero_energy_and_gradient(material):
    """At rest F = I for every tet: psi(I) = 0 and P(I) = 0 to float64 rounding (|P| ~ eps (mu + lambda))."""
    prob, P = _block_problem(material)
    E = rt.energy_tet(prob, x=P)
    G = rt.energy_gradient_tet(prob, x=P)
    scale = (3.0e3 + 1.2e4) * prob.volume.max() / 0.005  # force per node [N] at strain 1
    assert abs(E) <= 1.0e3 * EPS64 * (3.0e3 + 1.2e4) * prob.volume.sum(), f"{material}: rest energy {E:.3e} J"
    assert np.abs(G).max() <= 1.0e3 * EPS64 * scale, f"{material}: rest gradient {np.abs(G).max():.3e} N"


@pytest.mark.parametrize("material, closed_form", [
    ("corotated", lambda s, mu, la: 3.0 * mu * (s - 1.0) ** 2 + 0.5 * la * (s ** 3 - 1.0) ** 2),
    ("neohookean", lambda s, mu, la: 1.5 * mu * (s * s - 1.0) + 0.5 * la * ((s ** 3 - 1.0 - mu / la) ** 2 - (mu / la) ** 2)),
    ("newton_vbd", lambda s, mu, la: 1.5 * mu * (s * s - 1.0)
     + 0.5 * (la + mu) * ((s ** 3 - 1.0 - mu / (la + mu)) ** 2 - (mu / (la + mu)) ** 2)),
    ("newton_xpbd", lambda s, mu, la: 0.5 * mu * (3.0 * s * s - 3.0) ** 2 + 0.5 * la * (s ** 3 - 1.0) ** 2),
])
def test_uniformly_scaled_tet_energy_is_the_closed_form(material, closed_form):
    """One tet scaled by s (F = s I, rotated by 30 degrees: R drops out of every density): V psi(s I)."""
    P, T = ONE_TET
    mu, la = 3.0e3, 1.2e4
    prob = rt.TetProblem.from_tets(P, T, mu=mu, lam=la, material=material)
    c, s_ = np.cos(np.pi / 6), np.sin(np.pi / 6)
    R = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
    V = 1.0e-6 / 6.0
    for s in (0.9, 1.0, 1.05, 1.2):
        E = rt.energy_tet(prob, x=(s * P) @ R.T)
        want = V * closed_form(s, mu, la)
        assert abs(E - want) <= 1.0e3 * EPS64 * V * (mu + la), f"{material}, s = {s}: {E:.15e} J, closed form {want:.15e}"


def test_uniaxial_stretch_of_a_column_reaches_the_corotated_closed_form():
    """A column of tets clamped at x = 0 (x fixed there, y / z free at one node: a roller), the far end pulled to
    stretch s, free laterally: the minimiser is F = diag(s, t, t) with t minimising mu ((s-1)^2 + 2 (t-1)^2) +
    lambda / 2 (s t^2 - 1)^2; its lateral contraction against that 1-D minimisation (float64, Newton tol 1e-12 m)."""
    from scipy.optimize import minimize_scalar

    P, T, _, _ = block(4, 1, 1, 0.04, 0.01, lambda x: 0.01)
    mu, la, s = 3.0e3, 1.2e4, 1.1
    # x of both ends prescribed through kinematic nodes needs all 3 coordinates: prescribe the affine solution on
    # the end faces and compare the interior, which only the energy determines
    t = minimize_scalar(lambda t: mu * ((s - 1.0) ** 2 + 2.0 * (t - 1.0) ** 2) + 0.5 * la * (s * t * t - 1.0) ** 2,
                        bounds=(0.5, 1.5), method="bounded", options={"xatol": 1e-14}).x
    exact = P * np.array([s, t, t])
    ends = (P[:, 0] < 1e-9) | (P[:, 0] > 0.04 - 1e-9)
    prob = rt.TetProblem.from_tets(P, T, mu=mu, lam=la, fixed_mask=ends, fixed=exact, material="corotated")
    eq = rt.equilibrium_tet(prob, tol=1.0e-12)
    err = np.abs(eq.x - exact).max()
    assert eq.converged and err < 1.0e-9, (f"uniaxial stretch {s}: lateral ratio {t:.9f}, max node error {err:.2e} m, "
                                          f"converged {eq.converged}, KKT {eq.kkt_residual:.2e} N")


def test_solver_volumetric_rests_at_the_reference_under_a_press():
    """A 20 x 20 x 8 mm block (E 10 kPa, nu 0.45, bottom kinematic), a 4 mm sphere pressed 2 mm into its top, no
    friction (one skin node in contact, peak 2.40 mm); SolverVolumetric (corotated, sequential GS, damping 100)
    comes to rest within 1.5 % of the reference's peak displacement at 100 substeps x 10 iterations (measured
    0.62 %), at 10 x 10 within 50 % (measured 32.9 %; 40 x 10: 4.3 %): its multipliers restart every substep, so
    its rest state nears the minimiser as the substeps grow."""
    P, T, kin, top = block(4, 4, 2, 0.02, 0.02, lambda x: 0.008)
    head = VolumetricHead.from_tets(P, T, kinematic=kin, skin_V=P[top], skin_F=np.zeros((0, 3), np.int64),
                                    youngs_modulus=1.0e4, poisson_ratio=0.45)
    b = VolumetricBuilder()
    b.add_head(head)
    b.add_hand(1, smooth=1.0e-4, friction_static=0.0, friction_kinetic=0.0)
    m = b.finalize("cpu")
    r = 0.004
    centre = lambda d: np.array([[0.01, 0.01, 0.008 + r - d]], np.float32)
    control = m.control()
    control.set_hand(centre(0.002), centre(0.002), np.array([[r, r]], np.float32))
    path = [(centre(d), centre(d), np.array([[r, r]])) for d in (0.0005, 0.001, 0.0015)]
    eq = rt.equilibrium_tet(m, control, hand_path=path, tol=1.0e-10)
    assert eq.converged and len(eq.active_contacts) > 0, f"reference: converged {eq.converged}, {len(eq.active_contacts)} contacts"
    rest = m.rest_q.numpy().astype(np.float64)
    peak = np.linalg.norm(eq.x - rest, axis=1).max()
    for (S, I), bound in (((100, 10), 0.015), ((10, 10), 0.5)):
        solver = SolverVolumetric(m, substeps=S, iterations=I, damping=100.0, schedule="sequential")
        sa, sb, c = m.state(), m.state(), m.control()
        for f in range(30):
            d = 0.002 * min(1.0, (f + 1) / 10)
            c.set_hand(centre(d), centre(d), np.array([[r, r]], np.float32))
            solver.step(sa, sb, c, 0.02)
            sa, sb = sb, sa
        x = sa.q.numpy().astype(np.float64)
        err = np.linalg.norm(x - eq.x, axis=1).max() / peak
        assert err < bound, (f"{S}x{I}: max node error {100 * err:.2f} % of the reference's peak {1e3 * peak:.3f} mm "
                             f"(bound {100 * bound:.0f} %)")
