"""Float64 static-equilibrium reference of a volumetric (tet) model: the oracle SolverVolumetric is measured against.

The rest state of SolverVolumetric (XPBD on tets, :mod:`decafsim.solvers.volumetric`) with its iterations converged
is a stationary point of the energy its constraints define, ``sum_c C_c^2 / (2 alpha_c)`` per tet, minus gravity's
work, with the kinematic nodes at their targets and the embedded skin outside the hands. Per tet t with rest volume
V_t, Lame parameters (mu_t, lambda_t) and the deformation gradient ``F = Ds Dm^-1`` (columns x1 - x0, x2 - x0,
x3 - x0), the energy density of each ``material`` (kernels/xpbd_tet.py; the constant that makes psi(I) = 0 removed):

* ``"corotated"`` (SolverVolumetric's default): ``C_D = ||F - R||`` (R: the rotation of F's polar decomposition),
  ``alpha_D = 1 / (2 mu V)``; ``C_H = det F - 1``, ``alpha_H = 1 / (lambda V)``:
  ``psi = mu ||F - R||^2 + lambda / 2 (J - 1)^2``.
* ``"neohookean"`` (SolverVolumetric's stable Neo-Hookean pair): ``C_D = ||F||``, ``alpha_D = 1 / (mu V)``;
  ``C_H = J - gamma``, ``gamma = 1 + mu / lambda``: ``psi = mu / 2 (||F||^2 - 3) + lambda / 2 (J - gamma)^2 - c``.
* ``"newton_vbd"``: Newton 1.8's SolverVBD tets (its ``evaluate_volumetric_neo_hookean_force_and_hessian``): the
  same form with ``lambda + mu`` in place of lambda (Smith et al. 2018's small-strain match, no log term).
* ``"newton_xpbd"``: Newton 1.8's SolverXPBD tets (its ``solve_tetrahedra``): ``C = tr(F^T F) - 3`` with compliance
  ``1 / (mu V)`` and ``C = J - 1`` with ``1 / (lambda V)``: ``psi = mu / 2 (tr F^T F - 3)^2 + lambda / 2 (J - 1)^2``
  (no shear stiffness at first order).

The energy is ``E(x) = sum_t V_t psi(F_t) - sum_i m_i g . (x_i - rest_i)`` over the free nodes (masses from the
model's ``inv_mass``), the kinematic nodes fixed at ``Control.pin_target1``. Contacts are constraints: every skin
point ``p_s = sum_k w_sk x_k`` (the embedding) at least the hand's thickness outside its smooth union of tapered
capsules, ``g_s = phi(p_s) - thickness >= 0`` (:func:`decafsim.solvers.reference.hand_sdf`). No friction.

:func:`equilibrium_tet` minimises E in float64: an augmented Lagrangian per skin point, Newton's method on the sparse
12 x 12-per-tet Hessian (each tet's 9 x 9 Hessian in F projected onto its positive semidefinite part) with a
backtracking line search for the inner problems. It reads the model's host arrays (tets, rest positions, tet_mu,
tet_lambda, inv_mass, the embedding) and the Control's frame-end pose only: no solver kernel runs.
"""

from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import ShapeError, SolverError
from .reference import hand_sdf

__all__ = ["MATERIALS", "TetEquilibrium", "TetHand", "TetProblem", "energy_gradient_tet", "energy_tet",
           "equilibrium_tet", "material_density", "problem_tet"]

MATERIALS = ("corotated", "neohookean", "newton_vbd", "newton_xpbd")

_EPS = np.zeros((3, 3, 3))
for _a, _b, _c in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    _EPS[_a, _b, _c], _EPS[_a, _c, _b] = 1.0, -1.0


@dataclass
class TetHand:
    """A kinematic hand acting on skin points: capsules (a, b [C, 3], radius [C, 2]) [m], soft-minimum width
    ``smooth`` [m], ``thickness`` [m]; ``skin_nodes`` [S, 4] / ``skin_weights`` [S, 4]: the embedding of the skin
    points it acts on; ``capsule_start``: its first capsule in the Control's arrays."""

    a: np.ndarray
    b: np.ndarray
    radius: np.ndarray
    smooth: float
    thickness: float
    skin_nodes: np.ndarray
    skin_weights: np.ndarray
    capsule_start: int = 0


@dataclass
class TetProblem:
    """The static tet problem in float64 (N nodes, T tets).

    Attributes:
        rest: rest node positions [m] [N, 3]; free: bool [N] (False: kinematic, at ``fixed``); fixed [m] [N, 3].
        tets: int [T, 4]; dm_inv [T, 3, 3] (1/m); volume [m^3] [T]; mu, lam: Lame parameters [Pa] [T].
        material: one of :data:`MATERIALS`. force: m g [N] [N, 3] (0 at kinematic nodes). hands: [TetHand].
    """

    rest: np.ndarray
    free: np.ndarray
    fixed: np.ndarray
    tets: np.ndarray
    dm_inv: np.ndarray
    volume: np.ndarray
    mu: np.ndarray
    lam: np.ndarray
    material: str = "corotated"
    force: np.ndarray = None
    hands: list = field(default_factory=list)

    @classmethod
    def from_tets(cls, nodes, tets, *, mu, lam, fixed_mask=None, fixed=None, material="corotated", force=None, hands=()):
        """A problem from plain arrays: rest nodes [m] [N, 3], tets [T, 4] (positive volume), per-tet or scalar
        Lame parameters, kinematic mask and targets (default: none / rest)."""
        nodes = np.asarray(nodes, np.float64)
        tets = np.asarray(tets, np.int64)
        Dm = np.stack([nodes[tets[:, i]] - nodes[tets[:, 0]] for i in (1, 2, 3)], axis=2)
        n, T = len(nodes), len(tets)
        free = np.ones(n, bool) if fixed_mask is None else ~np.asarray(fixed_mask, bool)
        return cls(rest=nodes.copy(), free=free, fixed=nodes.copy() if fixed is None else np.asarray(fixed, np.float64),
                   tets=tets, dm_inv=np.linalg.inv(Dm), volume=np.linalg.det(Dm) / 6.0,
                   mu=np.broadcast_to(np.asarray(mu, np.float64), (T,)).copy(),
                   lam=np.broadcast_to(np.asarray(lam, np.float64), (T,)).copy(), material=material,
                   force=np.zeros((n, 3)) if force is None else np.asarray(force, np.float64), hands=list(hands))


def problem_tet(model, control=None, *, material=None) -> TetProblem:
    """The :class:`TetProblem` of a :class:`decafsim.sim.volumetric.ModelVolumetric` and its Control, in float64.

    From the host copies: tets (``tets_host``), the rest geometry from ``rest_q`` (Dm^-1 and V recomputed in
    float64), ``tet_mu`` / ``tet_lambda``, masses from ``inv_mass``, gravity, kinematic nodes at ``pin_target1``, the
    hands at their frame-end pose (``capsule_a1``, ``capsule_b1``, ``capsule_radius1``) acting on their scene's skin.
    """
    if isinstance(model, TetProblem):
        return model if material is None or material == model.material else replace(model, material=material)
    material = "corotated" if material is None else material
    if material not in MATERIALS:
        raise SolverError(f"material must be one of {MATERIALS}, got {material!r}")
    if control is None:
        control = model.control()
    def f64(a):
        return np.asarray(a.numpy(), np.float64)

    rest = f64(model.rest_q)
    inv_mass = f64(model.inv_mass)
    free = (model.kinematic.numpy() == 0) & (inv_mass > 0.0)
    g = np.array([model.gravity[0], model.gravity[1], model.gravity[2]], np.float64)
    mass = np.where(free, 1.0 / np.where(inv_mass > 0.0, inv_mass, 1.0), 0.0)
    hands = []
    if model.hand_count:
        a1, b1, r1 = f64(control.capsule_a1), f64(control.capsule_b1), f64(control.capsule_radius1)
        starts, counts = model.hand_capsule_start.numpy(), model.hand_capsule_count.numpy()
        smooth, thick = f64(model.hand_smooth), f64(model.hand_thickness)
        hs, hc = model.scene_hand_start.numpy(), model.scene_hand_count.numpy()
        sn, sw, ss = model.skin_nodes.numpy().astype(np.int64), f64(model.skin_weights), model.skin_scene.numpy()
        for b in range(model.scene_count):
            pts = np.flatnonzero((ss == b) & free[sn].any(axis=1))
            for h in range(hs[b], hs[b] + hc[b]):
                c = slice(starts[h], starts[h] + counts[h])
                hands.append(TetHand(a1[c], b1[c], r1[c].reshape(-1, 2), float(smooth[h]), float(thick[h]), sn[pts],
                                     sw[pts], capsule_start=int(starts[h])))
    prob = TetProblem.from_tets(rest, model.tets_host, mu=f64(model.tet_mu), lam=f64(model.tet_lambda),
                                fixed_mask=~free, material=material, force=mass[:, None] * g[None], hands=hands)
    prob.fixed = np.where(free[:, None], rest, f64(control.pin_target1))
    return prob


# ---------------------------------------------------------------------------------------------------------------
# energy densities: psi [T], P = dpsi/dF [T, 3, 3], and (optionally) d2psi/dF2 [T, 3, 3, 3, 3] indexed
# [t, a, j, b, m] for F[a, j], F[b, m]


def _cofactor(F):
    return 0.5 * np.einsum("abc,jmn,tbm,tcn->taj", _EPS, _EPS, F, F)


def _det_hessian(F):
    return np.einsum("abc,jmn,tcn->tajbm", _EPS, _EPS, F)


def _rotation_svd(F):
    """(U, sigma, V) with U, V proper rotations and sigma signed (the smallest negative for an inverted F)."""
    U, s, Vt = np.linalg.svd(F)
    V = np.transpose(Vt, (0, 2, 1)).copy()
    fu, fv = np.linalg.det(U) < 0.0, np.linalg.det(V) < 0.0
    U[fu, :, 2] *= -1.0
    s[fu, 2] *= -1.0
    V[fv, :, 2] *= -1.0
    s[fv, 2] *= -1.0
    return U, s, V


def material_density(material, F, mu, lam, *, hessian=False):
    """(psi [T] [Pa], P [T, 3, 3] [Pa], d2psi/dF2 [T, 3, 3, 3, 3] or None) of ``material`` (module docstring)."""
    F = np.asarray(F, np.float64)
    J = np.linalg.det(F)
    cof = _cofactor(F)
    I9 = np.einsum("ab,jm->ajbm", np.eye(3), np.eye(3))[None]
    H = None
    if material == "corotated":
        U, s, V = _rotation_svd(F)
        R = U @ np.transpose(V, (0, 2, 1))
        D = F - R
        psi = mu * np.einsum("tij,tij->t", D, D) + 0.5 * lam * (J - 1.0) ** 2
        P = 2.0 * mu[:, None, None] * D + (lam * (J - 1.0))[:, None, None] * cof
        if hessian:
            # ||F - R||^2 = ||F||^2 - 2 sum(sigma) + 3; d2 sum(sigma) / dF2 = sum_i 2 / (s_j + s_k) q_i q_i^T with the
            # twist modes q_i = U (e_j e_k^T - e_k e_j^T) V^T / sqrt(2)
            H = 2.0 * I9 * mu[:, None, None, None, None]
            for j, k in ((0, 1), (0, 2), (1, 2)):
                q = (np.einsum("ta,tb->tab", U[:, :, j], V[:, :, k]) - np.einsum("ta,tb->tab", U[:, :, k], V[:, :, j]))
                q /= np.sqrt(2.0)
                lam_i = 2.0 / np.maximum(s[:, j] + s[:, k], 1.0e-12)
                H -= (2.0 * mu * lam_i)[:, None, None, None, None] * np.einsum("taj,tbm->tajbm", q, q)
            H += lam[:, None, None, None, None] * (np.einsum("taj,tbm->tajbm", cof, cof)
                                                    + (J - 1.0)[:, None, None, None, None] * _det_hessian(F))
        return psi, P, H
    if material in ("neohookean", "newton_vbd"):
        la = lam + mu if material == "newton_vbd" else lam
        gamma = 1.0 + mu / la
        ic = np.einsum("tij,tij->t", F, F)
        psi = 0.5 * mu * (ic - 3.0) + 0.5 * la * ((J - gamma) ** 2 - (1.0 - gamma) ** 2)
        P = mu[:, None, None] * F + (la * (J - gamma))[:, None, None] * cof
        if hessian:
            H = (mu[:, None, None, None, None] * I9 + la[:, None, None, None, None] * (
                np.einsum("taj,tbm->tajbm", cof, cof) + (J - gamma)[:, None, None, None, None] * _det_hessian(F)))
        return psi, P, H
    if material == "newton_xpbd":
        c = np.einsum("tij,tij->t", F, F) - 3.0
        psi = 0.5 * mu * c ** 2 + 0.5 * lam * (J - 1.0) ** 2
        P = (2.0 * mu * c)[:, None, None] * F + (lam * (J - 1.0))[:, None, None] * cof
        if hessian:
            H = (mu[:, None, None, None, None] * (4.0 * np.einsum("taj,tbm->tajbm", F, F) + 2.0 * c[:, None, None, None, None] * I9)
                 + lam[:, None, None, None, None] * (np.einsum("taj,tbm->tajbm", cof, cof)
                                                     + (J - 1.0)[:, None, None, None, None] * _det_hessian(F)))
        return psi, P, H
    raise SolverError(f"material must be one of {MATERIALS}, got {material!r}")


def _shape_matrix(dm_inv):
    """B [T, 4, 3]: dF[:, j] / dx_k = B[k, j] I (node 0: minus the column sums of Dm^-1)."""
    return np.concatenate([-dm_inv.sum(axis=1, keepdims=True), dm_inv], axis=1)


def _elastic(prob, x, *, grad=True, hessian=False, project=True):
    """(E [J], dE/dx [N, 3] or None, (rows, cols, values) of the Hessian (each tet's PSD-projected with ``project``)
    or None)."""
    t = prob.tets
    Ds = np.stack([x[t[:, i]] - x[t[:, 0]] for i in (1, 2, 3)], axis=2)
    F = Ds @ prob.dm_inv
    psi, P, H = material_density(prob.material, F, prob.mu, prob.lam, hessian=hessian)
    E = float(np.dot(prob.volume, psi) - np.sum(prob.force * (x - prob.rest)))
    G = None
    B = _shape_matrix(prob.dm_inv)
    if grad:
        gk = np.einsum("t,taj,tkj->tka", prob.volume, P, B)  # [T, 4, 3]
        G = -prob.force.copy()
        np.add.at(G, t, gk)
    trip = None
    if hessian:
        H9 = H.reshape(-1, 9, 9)
        H9 = 0.5 * (H9 + np.transpose(H9, (0, 2, 1)))
        if project:
            w, Q = np.linalg.eigh(H9)
            H9 = np.einsum("tij,tj,tkj->tik", Q, np.maximum(w, 0.0), Q)
        H9 = H9.reshape(-1, 3, 3, 3, 3)
        H12 = np.einsum("t,tkj,tajbm,tlm->tkalb", prob.volume, B, H9, B).reshape(-1, 12, 12)
        dof = (3 * t[:, :, None] + np.arange(3)[None, None]).reshape(-1, 12)
        trip = (np.repeat(dof, 12, axis=1).ravel(), np.tile(dof, (1, 12)).ravel(), H12.ravel())
    return E, G, trip


def _full(prob, x):
    x = np.asarray(x, np.float64).reshape(-1, 3)
    if x.shape != prob.rest.shape:
        raise ShapeError(f"x must have shape {prob.rest.shape}, got {x.shape}")
    return np.where(prob.free[:, None], x, prob.fixed)


def energy_tet(model, control=None, x=None, *, material=None) -> float:
    """E(x) [J] of the tet problem (a ModelVolumetric + Control, or a :class:`TetProblem`) at node positions x [m]
    [N, 3] (default: rest); kinematic nodes are taken at their targets. Contacts are constraints, not energy.
    ``material``: as :func:`problem_tet`."""
    prob = problem_tet(model, control, material=material)
    return _elastic(prob, _full(prob, prob.rest if x is None else x), grad=False)[0]


def energy_gradient_tet(model, control=None, x=None, *, material=None) -> np.ndarray:
    """dE/dx [N] [N, 3] of :func:`energy_tet` (zero rows at kinematic nodes)."""
    prob = problem_tet(model, control, material=material)
    G = _elastic(prob, _full(prob, prob.rest if x is None else x))[1]
    G[~prob.free] = 0.0
    return G


# ---------------------------------------------------------------------------------------------------------------
# contacts and the constrained minimiser


def _contacts(prob, x):
    """Per hand: (g [S], dg/dp [S, 3], nodes [S, 4], weights [S, 4])."""
    out = []
    for h in prob.hands:
        p = np.einsum("sk,ska->sa", h.skin_weights, x[h.skin_nodes])
        phi, n = hand_sdf(p, h.a, h.b, h.radius, h.smooth)
        out.append((phi - h.thickness, n, h.skin_nodes, h.skin_weights))
    return out


@dataclass
class TetEquilibrium:
    """The reference rest state of a tet problem.

    Attributes:
        x: node positions [m] float64 [N, 3] (kinematic nodes at their targets). energy: E(x) [J].
        kkt_residual: max over free nodes of |dE/dx_i - sum_s mu_s dg_s/dx_i| [N]; violation: max penetration [m];
        error_estimate: max(last Newton step, violation) [m]; active_contacts: int [k] (indices into the
        concatenated skin points of the hands) with a positive multiplier; iterations, outer; converged.
    """

    x: np.ndarray
    energy: float
    kkt_residual: float
    violation: float
    error_estimate: float
    active_contacts: np.ndarray
    contact_force: np.ndarray
    iterations: int
    outer: int
    converged: bool


def _merit(prob, x, lam, rho):
    E = _elastic(prob, x, grad=False)[0]
    for (g, _, _, _), l in zip(_contacts(prob, x), lam):
        E += float(np.sum(np.maximum(0.0, l - rho * g) ** 2 - l ** 2)) / (2.0 * rho)
    return E


def _newton(prob, x, lam, rho, tol, max_iter, stats):
    """Minimise the augmented Lagrangian at fixed multipliers: (x, last step [m])."""
    free = np.flatnonzero(prob.free)
    fdof = (3 * free[:, None] + np.arange(3)).ravel()
    n3 = 3 * len(prob.rest)
    step = np.inf
    exact = False
    for _ in range(max_iter):
        d, gf = _direction(prob, x, lam, rho, fdof, n3, project=not exact)
        if exact and float(gf @ d) >= 0.0:  # the exact Hessian is indefinite here: the projected one
            d, gf = _direction(prob, x, lam, rho, fdof, n3, project=True)
        stats["iterations"] += 1
        m0, slope = _merit(prob, x, lam, rho), float(gf @ d)
        t = 1.0
        while True:
            xn = x.copy()
            xn[free] += t * d.reshape(-1, 3)
            m1 = _merit(prob, xn, lam, rho)
            if m1 <= m0 + 1.0e-4 * t * slope or t < 1.0e-6:
                break
            t *= 0.5
        if m1 > m0 and t < 1.0e-6:
            break
        x = xn
        step = float(t * np.abs(d).max())
        exact = step < 1.0e-5  # near the minimiser: the exact Hessian (quadratic convergence)
        if stats.get("verbose"):
            print(f"  newton {stats['iterations']}: merit {m1:.12e}, step {step:.2e} m, t {t:g}")
        if step < tol:
            break
    return x, step


def _direction(prob, x, lam, rho, fdof, n3, *, project):
    """The Newton direction on the free DOFs and the gradient there."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import splu

    _, G, (r, c, v) = _elastic(prob, x, hessian=True, project=project)
    rows, cols, vals = [r], [c], [v]
    G = G.ravel()
    for (g, n, nodes, w), l in zip(_contacts(prob, x), lam):
        f = np.maximum(0.0, l - rho * g)  # contact force (multiplier estimate)
        np.add.at(G, (3 * nodes[:, :, None] + np.arange(3)).reshape(-1),
                  (-(f[:, None, None] * w[:, :, None]) * n[:, None, :]).reshape(-1))
        act = f > 0.0
        if act.any():
            gw = (w[act][:, :, None] * n[act][:, None, :]).reshape(-1, 12)  # dg/dx of the 4 nodes
            dof = (3 * nodes[act][:, :, None] + np.arange(3)).reshape(-1, 12)
            rows.append(np.repeat(dof, 12, axis=1).ravel())
            cols.append(np.tile(dof, (1, 12)).ravel())
            vals.append((rho * np.einsum("si,sj->sij", gw, gw)).ravel())
    H = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n3, n3))
    H = H[fdof][:, fdof].tocsc()
    gf = G[fdof]
    diag = H.diagonal()
    H = H + sp.diags(1.0e-12 * max(float(diag.max(initial=0.0)), 1.0) + np.where(diag > 0.0, 0.0, 1.0))
    d = -splu(H, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}).solve(gf)
    return d, gf


def equilibrium_tet(model, control=None, *, material=None, hand_path=None, tol=1.0e-10, x0=None, max_iter=60,
                    rho_scale=1.0e3, max_outer=30, verbose=False) -> TetEquilibrium:
    """The constrained minimiser of E (module docstring) in float64.

    Args:
        model: a ModelVolumetric or a :class:`TetProblem`; control: its Control (None: the model's default).
        material: the energy density (:data:`MATERIALS`; a TetProblem keeps its own when None).
        hand_path: intermediate hand poses [(a [C, 3], b [C, 3], radius [C, 2]), ...] (all capsules, as
            ``Control.capsule_a1``) solved first, in order, each from the previous rest state (a deep press
            approaches as the simulation does).
        tol: tolerance [m] on the last Newton step, the penetration and the multipliers' last change / rho.
        x0: start positions [m] [N, 3] (default: rest, kinematic nodes at their targets).
        rho_scale: the AL penalty in units of the mean diagonal of the elastic Hessian at the free nodes [N/m].
    """
    prob = problem_tet(model, control, material=material)
    x = _full(prob, prob.rest if x0 is None else x0).copy()
    stats = {"iterations": 0, "outer": 0, "verbose": verbose}
    _, _, (r, c, v) = _elastic(prob, x, grad=False, hessian=True)
    diag = np.bincount(r[r == c], v[r == c], minlength=3 * len(x)).reshape(-1, 3)[prob.free]
    rho = rho_scale * max(float(diag.mean()) if len(diag) else 1.0, 1.0e-12)
    lam = [np.zeros(len(h.skin_nodes)) for h in prob.hands]
    stages = []
    for pose in list(hand_path or []):
        a, b, rr = (np.asarray(p, np.float64) for p in pose)
        rr = rr.reshape(-1, 2)
        stages.append(replace(prob, hands=[replace(h, a=a[h.capsule_start:h.capsule_start + len(h.a)],
                                                   b=b[h.capsule_start:h.capsule_start + len(h.a)],
                                                   radius=rr[h.capsule_start:h.capsule_start + len(h.a)])
                                           for h in prob.hands]))
    stages.append(prob)
    step, viol = np.inf, 0.0
    for k, pr in enumerate(stages):
        last = k == len(stages) - 1
        stol = tol if last else max(tol, 1.0e-8)
        for _ in range(max_outer if pr.hands else 1):
            x, step = _newton(pr, x, lam, rho, stol, max_iter, stats)
            stats["outer"] += 1
            change, viol = 0.0, 0.0
            for i, (g, _, _, _) in enumerate(_contacts(pr, x)):
                new = np.maximum(0.0, lam[i] - rho * g)
                change = max(change, float(np.abs(new - lam[i]).max(initial=0.0)) / rho)
                viol = max(viol, float(np.max(-g, initial=0.0)))
                lam[i] = new
            if viol <= stol and change <= stol and step <= stol:
                break
    E, G, _ = _elastic(prob, x)
    force = np.zeros(len(x))
    for (g, n, nodes, w), l in zip(_contacts(prob, x), lam):
        np.add.at(G, nodes, -(l[:, None, None] * w[:, :, None]) * n[:, None, :])
        np.add.at(force, nodes, l[:, None] * w)
    G[~prob.free] = 0.0
    active = np.flatnonzero(np.concatenate(lam) > 0.0) if lam else np.zeros(0, np.int64)
    err = max(step, viol)
    return TetEquilibrium(x=x, energy=float(E), kkt_residual=float(np.linalg.norm(G, axis=1).max(initial=0.0)),
                          violation=viol, error_estimate=err, active_contacts=active, contact_force=force,
                          iterations=stats["iterations"], outer=stats["outer"], converged=bool(err <= 10.0 * tol))
