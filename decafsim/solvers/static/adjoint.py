"""Gradients of the quasi-static equilibrium by its adjoint (implicit differentiation), in float64 on the host.

At an equilibrium x* of :class:`~decafsim.solvers.static.SolverStatic` (or of the reference,
:func:`decafsim.solvers.reference.equilibrium`) the free vertices satisfy the KKT conditions of

    min E(x; theta)  subject to  g_c(x; theta) = phi_c(x_v) - thickness_c >= 0  (one per vertex and collider)

(E: stretch Eq. 17, bending Eq. 18, tracking Eq. 20 and gravity; g: the contact Eq. 19 with each hand's smooth
capsule union and the mesh collider):

    F(x, mu; theta) = grad E - sum_c mu_c grad g_c = 0,   g_c = 0 for the active contacts (mu_c > 0).

Differentiating both, a loss L(x*) has dL/dtheta = -(u . dF/dtheta + w . dg/dtheta), where (u, w) solves the
adjoint system

    [ K  J^T ] [u]   [dL/dx]
    [ J   0  ] [w] = [  0  ],     K = hess E - sum_c mu_c hess g_c,  J = the active contacts' gradients (rows),

over the free degrees of freedom (sparse LU, SuperLU). u has no normal component at an active contact (J u = 0):
a pressed vertex follows the collider. The partial derivatives:

* per-vertex stiffness s_i and ``stiffness_scale``: each element's k = scale exp(-(la1 + (la0 - la1) s_avg)) (the
  model's ``element_alpha``; s_avg the mean s of the edge's 2 or the hinge's 4 vertices), so
  dF/d log k_e = the element's own gradient k_e C_e grad C_e;
* tracking targets t_i: dF_i/dt_i = -k_track_i I; tracking weights w_i: dF_i/dw_i = (x_i - t_i) / c_i;
* hand capsules (end points a, b [m], radii (ra, rb) [m], the frame-end pose ``capsule_a1``, ``capsule_b1``,
  ``capsule_radius1``): phi and grad phi at the contact points by central differences in float64 (step
  ``1e-7`` m: truncation ~(h / smooth)^2 ~ 1e-8 relative, rounding ~1e-9), through
  :func:`decafsim.solvers.reference.hand_sdf`.

The active set: a contact is active where its gap |g| is at most ``gap_tol`` and its multiplier, recovered from the
stationarity of the vertex (mu = argmin_{mu >= 0} |grad_v E - sum mu_c grad g_c|, non-negative least squares over
the vertex's contacts), is positive beyond ``1e-6`` of the largest. Valid where the active set does not change
under the perturbation (strict complementarity) and the equilibrium is a strict local minimum (K positive definite
on J's null space); non-smooth points (a vertex exactly on a capsule's end cap seam) are out of scope.

Cost (host, SciPy): one assembly of the exact Hessian (the hinge blocks by differences of the exact gradient) and
one sparse LU per call: ~0.2 s for an 11 x 11 sheet and 1.2-1.9 s for the default head (4,980 vertices, 6 active
contacts) on this 2-core machine under load.
"""

from dataclasses import dataclass

import numpy as np

from ...errors import ShapeError, SolverError
from .. import reference as ref
from ..reference_solve import _Assembler, _Contacts, _elastic, _wrap, dihedral

__all__ = ["EquilibriumGradient", "equilibrium_vjp", "check_equilibrium", "GAP_TOL"]

GAP_TOL = 2.0e-5
"""Largest contact gap |g| [m] that counts a contact as active (the static solve's contacts meet their constraint
to ~1e-6 m; float32 positions of a head ~0.1 m from the origin round to ~1e-8 m)."""

FD_STEP = 1.0e-7
"""Central-difference step [m] of the hand SDF's derivatives with respect to its capsules."""


@dataclass
class EquilibriumGradient:
    """dL/dtheta at an equilibrium (float64; zeros where a parameter does not act).

    Attributes:
        vertex_stiffness: dL/ds [N] (the model's ``vertex_stiffness``). stiffness_scale: dL/dscale per scene [B].
        track_target: dL/dt [N, 3] (``Control.track_target``). track_weight: dL/dw [N] (``Control.track_weight``).
        capsule_a, capsule_b: dL/d(capsule end points) [C, 3]; capsule_radius: dL/d(ra, rb) [C, 2] (the frame-end
            pose: ``Control.capsule_a1``, ``capsule_b1``, ``capsule_radius1``).
        position: u, the adjoint of the free positions [N, 3] (dL/dx projected through the equilibrium).
        active_contacts: vertex of each active contact, int [k]; multipliers: their mu [N] [k].
    """

    vertex_stiffness: np.ndarray
    stiffness_scale: np.ndarray
    track_target: np.ndarray
    track_weight: np.ndarray
    capsule_a: np.ndarray
    capsule_b: np.ndarray
    capsule_radius: np.ndarray
    position: np.ndarray
    active_contacts: np.ndarray
    multipliers: np.ndarray

    @property
    def hand_translation(self) -> np.ndarray:
        """dL/d(a rigid translation of every capsule) [3]: the sum over both end points."""
        return self.capsule_a.sum(axis=0) + self.capsule_b.sum(axis=0)


def _element_log_k_slopes(model):
    """Per element: d log k_stretch / d s_avg and d log k_bend / d s_avg (float64 [M] each), its scene [M] and its
    vertex quadruple [M, 4] (-1: no hinge)."""
    idx = np.asarray(model.elem_idx.numpy(), np.int64).reshape(-1, 4)
    la = np.asarray(model.elem_log_alpha.numpy(), np.float64).reshape(-1, 4)
    return -(la[:, 0] - la[:, 1]), -(la[:, 2] - la[:, 3]), model.elem_scene.numpy().astype(np.int64), idx


def _active_contacts(prob, x, G, gap_tol):
    """[(collider, vertex [k], grad g [k, 3], mu [k])] of the active contacts, mu by non-negative least squares per
    vertex over the contacts it has (stationarity: grad_v E = sum_c mu_c grad g_c)."""
    from scipy.optimize import nnls

    cand = []
    for c in list(prob.hands) + list(prob.meshes):
        v = np.asarray(c.vertices, np.int64)
        if len(v) == 0:
            continue
        phi, grad = c.sdf(x[v])
        near = np.abs(phi - c.thickness) <= gap_tol
        cand += [(c, int(vv), gg) for vv, gg in zip(v[near], grad[near])]
    by_vertex = {}
    for k, (_, vv, _) in enumerate(cand):
        by_vertex.setdefault(vv, []).append(k)
    mu = np.zeros(len(cand))
    for vv, ks in by_vertex.items():
        A = np.stack([cand[k][2] for k in ks], axis=1)  # [3, n]
        mu[ks] = nnls(A, G[vv])[0] if len(ks) > 1 else max(float(A[:, 0] @ G[vv]) / max(float(A[:, 0] @ A[:, 0]), 1e-30), 0.0)
    keep = mu > 1.0e-6 * float(mu.max(initial=0.0))
    return [(cand[k][0], cand[k][1], cand[k][2], float(mu[k])) for k in np.flatnonzero(keep)]


def _sdf_and_gradient_partials(hand, P, k_cap):
    """d phi / d theta [n, 8] and d grad phi / d theta [n, 3, 8] of one hand at points P [n, 3], theta the capsule
    ``k_cap`` (local index)'s (a [3], b [3], ra, rb), by central differences."""
    dphi = np.zeros((len(P), 8))
    dgrad = np.zeros((len(P), 3, 8))
    for p in range(8):
        out = []
        for sign in (1.0, -1.0):
            a, b, r = hand.a.copy(), hand.b.copy(), hand.radius.copy()
            target, comp = (a, p) if p < 3 else (b, p - 3) if p < 6 else (r, p - 6)
            target[k_cap, comp] += sign * FD_STEP
            out.append(ref.hand_sdf(P, a, b, r, hand.smooth))
        dphi[:, p] = (out[0][0] - out[1][0]) / (2.0 * FD_STEP)
        dgrad[:, :, p] = (out[0][1] - out[1][1]) / (2.0 * FD_STEP)
    return dphi, dgrad


def equilibrium_vjp(model, control, x, dL_dx, *, gap_tol: float = GAP_TOL) -> EquilibriumGradient:
    """dL/dtheta of a loss L(x) at the equilibrium ``x`` of ``model`` under ``control`` (module docstring).

    Args:
        model: the surface Model (decafsim.sim.scene) that was solved; control: its Control (the frame-end pose).
        x: the equilibrium positions [m] [N, 3] (SolverStatic's ``state.q`` or the reference's ``x``).
        dL_dx: dL/dx [N, 3] (rows of pinned vertices are ignored: they do not move).
        gap_tol: largest |gap| [m] of an active contact (:data:`GAP_TOL`).

    Raises:
        ShapeError: x or dL_dx of the wrong shape or not finite.
        SolverError: the adjoint system is singular (x is no strict local minimum) or its solution not finite.
    """
    from scipy.sparse import bmat, coo_matrix
    from scipy.sparse.linalg import splu

    prob = ref.problem(model, control)
    N = prob.vertex_count
    arrays = {}
    for name, a in (("x", x), ("dL_dx", dL_dx)):
        a = np.asarray(a, np.float64)
        if a.shape != (N, 3) or not np.isfinite(a).all():
            raise ShapeError(f"equilibrium_vjp: {name} must be finite with shape [{N}, 3], got {list(a.shape)}"
                             f"{'' if a.shape != (N, 3) else ' with non-finite values'}")
        arrays[name] = a
    x = np.where(prob.free[:, None], arrays["x"], prob.fixed)
    asm = _Assembler(prob)
    _, G = _elastic(prob, x)
    contacts = _active_contacts(prob, x, G, gap_tol)
    K = asm.hessian(x, True)
    if contacts:
        verts = np.array([v for _, v, _, _ in contacts], np.int64)
        blocks = np.stack([-mu * _Contacts._sdf_hessian(c, x[v][None])[0] for c, v, _, mu in contacts])
        K = K + asm.contact_matrix(verts, blocks)
        dof = asm.dof[3 * verts[:, None] + np.arange(3)]
        rows = np.repeat(np.arange(len(contacts)), 3)
        grads = np.stack([g for _, _, g, _ in contacts])
        J = coo_matrix((grads.reshape(-1), (rows, dof.reshape(-1))), shape=(len(contacts), asm.m)).tocsc()
        A = bmat([[K, J.T], [J, None]], format="csc")
    else:
        verts, A = np.zeros(0, np.int64), K.tocsc()
    rhs = np.zeros(A.shape[0])
    rhs[:asm.m] = arrays["dL_dx"].reshape(-1)[asm.free_dof]
    try:
        lu = splu(A)
    except RuntimeError as exc:
        raise SolverError(f"equilibrium_vjp: the adjoint system is singular ({exc}); x is not a strict local minimum "
                          f"of the energy (solve to convergence first)") from exc
    sol = lu.solve(rhs)
    sol = sol + lu.solve(rhs - A @ sol)  # one refinement step
    if not np.all(np.isfinite(sol)):
        raise SolverError("equilibrium_vjp: the adjoint solution is not finite; x is not a strict local minimum")
    u = np.zeros((N, 3))
    u.reshape(-1)[asm.free_dof] = sol[:asm.m]
    w = sol[asm.m:]
    return _partials(model, control, prob, x, u, w, contacts, verts)


def _partials(model, control, prob, x, u, w, contacts, verts):
    """dL/dtheta = -(u . dF/dtheta + w . dg/dtheta) for every parameter."""
    N = prob.vertex_count
    slope_s, slope_b, scene, idx = _element_log_k_slopes(model)
    scale = np.asarray(model.stiffness_scale.numpy(), np.float64)
    # each element's stretch and bending gradients dotted with u: dL/dlog k_e = -u . (k C grad C)
    i, j = prob.edges[:, 0], prob.edges[:, 1]
    d = x[i] - x[j]
    length = np.linalg.norm(d, axis=1)
    ok = length >= 1.0e-12
    cs = np.where(ok, length - prob.l0, 0.0)
    q_s = -prob.k_stretch * cs * np.einsum("ij,ij->i", d / np.where(ok, length, 1.0)[:, None], u[i] - u[j])
    q_b = np.zeros(len(idx))
    hinge = idx[:, 2] >= 0
    if len(prob.hinges):
        theta, gth, okb = dihedral(x, prob.hinges)
        cb = np.where(okb, _wrap(theta - prob.theta0), 0.0)
        q_b[hinge] = -prob.k_bend * cb * np.einsum("hkj,hkj->h", gth, u[prob.hinges])
    g_s = np.zeros(N)
    for k in range(2):
        np.add.at(g_s, idx[:, k], 0.5 * slope_s * q_s)
    for k in range(4):
        np.add.at(g_s, idx[hinge, k], 0.25 * slope_b[hinge] * q_b[hinge])
    g_scale = np.bincount(scene, weights=q_s + q_b, minlength=model.scene_count) / scale
    # tracking: F_i = k_i (x_i - t_i) + ..., k_i = w_i / c_i
    c = np.asarray(model.track_compliance.numpy(), np.float64)
    weight = np.asarray(control.track_weight.numpy(), np.float64)
    tracked = prob.free & (weight > 0.0)
    g_t = np.where(tracked[:, None], prob.k_track[:, None] * u, 0.0)
    g_w = np.where(prob.free, -np.einsum("ij,ij->i", u, x - prob.target) / np.where(c > 0.0, c, 1.0), 0.0)
    # the hand: F_v = ... - mu grad phi, g = phi - thickness
    C = model.capsule_count
    g_a, g_b, g_r = np.zeros((C, 3)), np.zeros((C, 3)), np.zeros((C, 2))
    for hand in prob.hands:
        ks = [k for k, (coll, _, _, _) in enumerate(contacts) if coll is hand]
        if not ks:
            continue
        P = x[verts[ks]]
        mu = np.array([contacts[k][3] for k in ks])
        for cap in range(len(hand.a)):
            dphi, dgrad = _sdf_and_gradient_partials(hand, P, cap)
            grad = np.einsum("n,nj,njp->p", mu, u[verts[ks]], dgrad) - np.einsum("n,np->p", w[ks], dphi)
            row = hand.capsule_start + cap
            g_a[row] += grad[:3]
            g_b[row] += grad[3:6]
            g_r[row] += grad[6:]
    return EquilibriumGradient(vertex_stiffness=g_s, stiffness_scale=g_scale, track_target=g_t, track_weight=g_w,
                               capsule_a=g_a, capsule_b=g_b, capsule_radius=g_r, position=u,
                               active_contacts=verts.copy(),
                               multipliers=np.array([mu for _, _, _, mu in contacts], np.float64))


def check_equilibrium(model, control, x, *, tolerance: float = 1.0e-3) -> float:
    """The largest stationarity residual |grad E - sum mu grad g| over free vertices relative to the largest elastic
    force [1]; raises :class:`SolverError` above ``tolerance`` (x is then no equilibrium to differentiate)."""
    prob = ref.problem(model, control)
    x = np.where(prob.free[:, None], np.asarray(x, np.float64), prob.fixed)
    _, G = _elastic(prob, x)
    R = G.copy()
    for _, v, g, mu in _active_contacts(prob, x, G, GAP_TOL):
        R[v] -= mu * g
    scale = max(float(np.linalg.norm(G, axis=1).max()), 1.0e-30)
    rel = float(np.linalg.norm(R[prob.free], axis=1).max(initial=0.0)) / scale
    if rel > tolerance:
        raise SolverError(f"check_equilibrium: residual {rel:.2e} of the largest force (> {tolerance:.0e}); solve "
                          f"to convergence before differentiating")
    return rel
