"""Float64 static-equilibrium reference of the XPBD surface model: the oracle the solvers are measured against.

XPBD's rest state (the frame map's fixed point once the iterations converge) is the stationary point of the
energy its constraints define (Macklin et al. 2016; paper Sec. 4.3, Eq. 17-20)::

    E(x) = sum_s C_s^2 / (2 alpha_s) + sum_b C_b^2 / (2 alpha_b)
           + sum_i weight_i / (2 track_compliance_i) |x_i - target_i|^2 - sum_i m_i g . x_i

with stretch ``C_s = |x_i - x_j| - l0``, bending ``C_b = wrap(theta - theta0)`` (the signed dihedral angle of
kernels/xpbd_bend.py, ``theta = atan2((nA x nB) . e / |e|, nA . nB)``; a hinge with a triangle of squared doubled
area below ``MIN_AREA2`` has no bending term, as there), compliances ``alpha`` of ``element_alpha`` (SSD
stiffness, ``stiffness_scale``), pinned vertices fixed at their frame-end targets, and subject to the contacts:
every free vertex at least each hand's thickness outside its smooth union of tapered capsules (kernels/
capsule_sdf.py's definition, reimplemented here in NumPy) and the mesh collider's thickness outside it (libigl's
signed distance). No friction (the static friction cone only adds rest states; the frictionless one is unique).

:func:`equilibrium` finds the constrained minimiser in float64: an augmented Lagrangian (Powell-Hestenes-
Rockafellar) per contact constraint, its inner problems by Newton's method on a sparse Hessian (stretch and
contact blocks exact, the hinge blocks from central differences of the exact gradient), factorised by SuperLU,
with a backtracking line search and, where the exact Hessian is not positive definite, the per-element
projected one (Teran et al. 2005). It reads the Model's host arrays and Control's pose only: no solver kernel
runs. ``energy`` and ``energy_gradient`` evaluate the same energy; all take a :class:`Problem` instead of a
Model for plain arrays (:meth:`Problem.from_mesh`).
"""

from dataclasses import dataclass, field, replace

import numpy as np

__all__ = ["Equilibrium", "Hand", "MeshCollider", "Problem", "energy", "energy_gradient", "equilibrium",
           "hand_sdf", "problem"]

MIN_AREA2 = 1.0e-20
"""|n|^2 [m^4] below which a hinge has no bending term (kernels/xpbd_bend.py's guard)."""


# ---------------------------------------------------------------------------------------------------------------
# the problem: arrays in float64


@dataclass
class Hand:
    """A kinematic hand: tapered capsules (a, ra)-(b, rb) [m], their soft-minimum width ``smooth`` [m], the contact
    ``thickness`` [m]; it acts on ``vertices`` (int indices of the free vertices of its scene)."""

    a: np.ndarray
    b: np.ndarray
    radius: np.ndarray
    smooth: float
    thickness: float
    vertices: np.ndarray
    capsule_start: int = 0

    def sdf(self, P):
        """(phi [m], grad phi) of points P [n, 3], :func:`hand_sdf`."""
        return hand_sdf(P, self.a, self.b, self.radius, self.smooth)


@dataclass
class MeshCollider:
    """A static closed triangle mesh (V [m], F) kept ``thickness`` [m] away from ``vertices``."""

    V: np.ndarray
    F: np.ndarray
    thickness: float
    vertices: np.ndarray

    def sdf(self, P):
        """(signed distance [m], its gradient) of P [n, 3] (libigl, pseudonormal sign; outside positive)."""
        import igl

        P = np.ascontiguousarray(P, np.float64)
        if len(P) == 0:
            return np.zeros(0), np.zeros((0, 3))
        S, _, C, N = igl.signed_distance(P, self.V, self.F,
                                         sign_type=igl.SignedDistanceType.SIGNED_DISTANCE_TYPE_PSEUDONORMAL)
        d = P - C
        dist = np.linalg.norm(d, axis=1)
        grad = np.where(dist[:, None] > 1.0e-12, d * (np.sign(S) / np.maximum(dist, 1.0e-300))[:, None], N)
        return S, grad


@dataclass
class Problem:
    """The static problem in float64 (N vertices).

    Attributes:
        rest: rest positions [m] [N, 3]; free: bool [N] (False: pinned at ``fixed``); fixed: pin targets [m] [N, 3].
        edges: int [E, 2]; l0 [m] [E]; k_stretch: 1 / alpha [N/m] [E].
        hinges: int [H, 4] (p1, p2, p3, p4 of Eq. 18); theta0 [rad] [H]; k_bend: 1 / alpha [N m] [H].
        k_track: weight / track_compliance [N/m] [N] (0: off); target: tracking targets [m] [N, 3].
        force: external force [N] [N, 3] (m g).
        hands, meshes: the colliders.
    """

    rest: np.ndarray
    free: np.ndarray
    fixed: np.ndarray
    edges: np.ndarray
    l0: np.ndarray
    k_stretch: np.ndarray
    hinges: np.ndarray
    theta0: np.ndarray
    k_bend: np.ndarray
    k_track: np.ndarray
    target: np.ndarray
    force: np.ndarray
    hands: list = field(default_factory=list)
    meshes: list = field(default_factory=list)

    @property
    def vertex_count(self):
        return len(self.rest)

    @classmethod
    def from_mesh(cls, V, F, *, k_stretch, k_bend, pinned=None, mass=1.0e-4, gravity=(0.0, 0.0, 0.0),
                  k_track=0.0, target=None, hands=(), meshes=()):
        """A problem from a triangle mesh (V [m] [n, 3], F [f, 3]) with uniform or per-element stiffness: the edges
        and hinges as ``SceneBuilder.add_head`` makes them (decafsim.geometry.topology), rest values from V."""
        from ..geometry.topology import bend_quads, unique_edges

        V = np.asarray(V, np.float64)
        n = len(V)
        edges = unique_edges(F).astype(np.int64)
        hinges = bend_quads(F).astype(np.int64)
        free = np.ones(n, bool) if pinned is None else ~np.asarray(pinned, bool)
        m = np.broadcast_to(np.asarray(mass, np.float64), (n,))
        force = np.where(free[:, None], m[:, None] * np.asarray(gravity, np.float64)[None], 0.0)
        return cls(rest=V.copy(), free=free, fixed=V.copy(), edges=edges,
                   l0=np.linalg.norm(V[edges[:, 0]] - V[edges[:, 1]], axis=1),
                   k_stretch=np.broadcast_to(np.asarray(k_stretch, np.float64), (len(edges),)).copy(),
                   hinges=hinges, theta0=dihedral(V, hinges)[0] if len(hinges) else np.zeros(0),
                   k_bend=np.broadcast_to(np.asarray(k_bend, np.float64), (len(hinges),)).copy(),
                   k_track=np.where(free, np.broadcast_to(np.asarray(k_track, np.float64), (n,)), 0.0),
                   target=V.copy() if target is None else np.asarray(target, np.float64),
                   force=force, hands=list(hands), meshes=list(meshes))


def problem(model, control=None) -> Problem:
    """The :class:`Problem` a surface Model (decafsim.sim.scene) and its Control define, in float64.

    Everything from the model's and control's host copies (``.numpy()``): element topology, rest values and
    compliances (``element_alpha``'s mapping from ``vertex_stiffness``, ``stiffness_scale``, ``elem_log_alpha``),
    masses from ``inv_mass``, pins at ``pin_target1``, tracking (``track_weight / track_compliance``), the hands
    at their frame-end pose (``capsule_a1``, ``capsule_b1``, ``capsule_radius1``), the merged mesh collider.
    ``control`` None: a fresh ``model.control()`` (hands parked, pins at rest, default tracking).
    """
    if isinstance(model, Problem):
        return model
    if control is None:
        control = model.control()
    f64 = lambda a: np.asarray(a.numpy(), np.float64)  # noqa: E731
    rest = f64(model.rest_q)
    n = len(rest)
    inv_mass = f64(model.inv_mass)
    free = (model.pinned.numpy() == 0) & (inv_mass > 0.0)
    idx = np.asarray(model.elem_idx.numpy(), np.int64).reshape(-1, 4)
    er = f64(model.elem_rest).reshape(-1, 2)
    la = f64(model.elem_log_alpha).reshape(-1, 4)
    s = f64(model.vertex_stiffness)
    inv_scale = 1.0 / f64(model.stiffness_scale)[model.elem_scene.numpy()]
    s2 = 0.5 * (s[idx[:, 0]] + s[idx[:, 1]])
    alpha_s = np.exp(la[:, 1] + (la[:, 0] - la[:, 1]) * s2) * inv_scale
    hinge = idx[:, 2] >= 0
    ih = idx[hinge]
    s4 = 0.25 * s[ih].sum(axis=1)
    alpha_b = np.exp(la[hinge, 3] + (la[hinge, 2] - la[hinge, 3]) * s4) * inv_scale[hinge]
    g = np.array([model.gravity[0], model.gravity[1], model.gravity[2]], np.float64)
    mass = np.where(free, 1.0 / np.where(inv_mass > 0.0, inv_mass, 1.0), 0.0)
    weight = f64(control.track_weight)
    k_track = np.where(free & (weight > 0.0), weight / f64(model.track_compliance), 0.0)
    vertex_scene = model.vertex_scene.numpy()
    hands = []
    if model.hand_count:
        a1, b1, r1 = f64(control.capsule_a1), f64(control.capsule_b1), f64(control.capsule_radius1)
        starts, counts = model.hand_capsule_start.numpy(), model.hand_capsule_count.numpy()
        smooth, thick = f64(model.hand_smooth), f64(model.hand_thickness)
        hand_start, hand_count = model.scene_hand_start.numpy(), model.scene_hand_count.numpy()
        for b in range(model.scene_count):
            verts = np.flatnonzero(free & (vertex_scene == b))
            for h in range(hand_start[b], hand_start[b] + hand_count[b]):
                c = slice(starts[h], starts[h] + counts[h])
                hands.append(Hand(a1[c], b1[c], r1[c].reshape(-1, 2), float(smooth[h]), float(thick[h]), verts,
                                  capsule_start=int(starts[h])))
    meshes = []
    if model.mesh is not None:
        meshes.append(MeshCollider(f64(model.mesh.points), np.asarray(model.mesh.indices.numpy(), np.int64).reshape(-1, 3),
                                   float(model.mesh_thickness), np.flatnonzero(free)))
    fixed = np.where(free[:, None], rest, f64(control.pin_target1))
    return Problem(rest=rest, free=free, fixed=fixed, edges=idx[:, :2].copy(), l0=er[:, 0], k_stretch=1.0 / alpha_s,
                   hinges=ih, theta0=er[hinge, 1], k_bend=1.0 / alpha_b, k_track=k_track, target=f64(control.track_target),
                   force=mass[:, None] * g[None], hands=hands, meshes=meshes)


# ---------------------------------------------------------------------------------------------------------------
# geometry: the hand's SDF and the dihedral angle, float64


def hand_sdf(P, a, b, radius, smooth):
    """Signed distance [m] (negative inside) of points P [n, 3] to a smooth union of tapered capsules, and its
    gradient [n, 3]; capsules a, b [C, 3], radius (ra, rb) [C, 2], soft-minimum width ``smooth`` [m].

    The definition of kernels/capsule_sdf.py: d_i = |p - c(t)| - r(t), t the projection of p on the segment
    clamped to [0, 1], r linear in t; phi = -k log sum_i exp(-d_i / k)."""
    P = np.asarray(P, np.float64)
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    radius = np.asarray(radius, np.float64).reshape(-1, 2)
    ab = b - a                                                   # [C, 3]
    len2 = np.maximum(np.einsum("cj,cj->c", ab, ab), 1.0e-20)
    t_raw = np.einsum("ncj,cj->nc", P[:, None] - a[None], ab) / len2
    t = np.clip(t_raw, 0.0, 1.0)
    diff = P[:, None] - (a[None] + ab[None] * t[..., None])      # [n, C, 3]
    dist = np.linalg.norm(diff, axis=2)
    nrm = np.where(dist[..., None] > 1.0e-12, diff / np.maximum(dist, 1.0e-300)[..., None], np.array([0.0, 1.0, 0.0]))
    ra, rb = radius[:, 0], radius[:, 1]
    d = dist - (ra + (rb - ra) * t)
    inner = (t_raw > 0.0) & (t_raw < 1.0)
    grad = nrm - np.where(inner[..., None], (ab * ((rb - ra) / len2)[:, None])[None], 0.0)
    dmin = d.min(axis=1)
    w = np.exp(-(d - dmin[:, None]) / smooth)
    wsum = w.sum(axis=1)
    return dmin - smooth * np.log(wsum), np.einsum("nc,ncj->nj", w, grad) / wsum[:, None]


def dihedral(x, hinges):
    """Signed dihedral angles [rad] of hinges [H, 4] at positions x [N, 3], their gradients [H, 4, 3] and the mask of
    hinges with both |n|^2 >= MIN_AREA2 (kernels/xpbd_bend.py; gradient of Bridson et al. 2003)."""
    p1, p2, p3, p4 = (x[hinges[:, k]] for k in range(4))
    return _dihedral(p1, p2, p3, p4)


def _dihedral(p1, p2, p3, p4):
    e = p2 - p1
    na = np.cross(e, p3 - p1)
    nb = np.cross(p1 - p2, p4 - p2)
    e2 = np.einsum("ij,ij->i", e, e)
    na2 = np.einsum("ij,ij->i", na, na)
    nb2 = np.einsum("ij,ij->i", nb, nb)
    ok = (na2 >= MIN_AREA2) & (nb2 >= MIN_AREA2) & (e2 >= 1.0e-24)
    el = np.sqrt(np.maximum(e2, 1.0e-30))
    theta = np.arctan2(np.einsum("ij,ij->i", np.cross(na, nb), e) / el, np.einsum("ij,ij->i", na, nb))
    safe = lambda v: np.where(ok, v, 1.0)  # noqa: E731
    g3 = na * (-el / safe(na2))[:, None]
    g4 = nb * (-el / safe(nb2))[:, None]
    t3 = np.einsum("ij,ij->i", p3 - p1, e) / safe(e2)
    t4 = np.einsum("ij,ij->i", p4 - p1, e) / safe(e2)
    g1 = g3 * (t3 - 1.0)[:, None] + g4 * (t4 - 1.0)[:, None]
    g2 = g3 * (-t3)[:, None] + g4 * (-t4)[:, None]
    grad = np.stack([g1, g2, g3, g4], axis=1) * ok[:, None, None]
    return theta, grad, ok


def _wrap(a):
    """Wrap angles [rad] to (-pi, pi] as kernels/xpbd_bend.py's wrap_angle."""
    pi = 3.14159265358979
    a = np.where(a > pi, a - 2.0 * pi, a)
    return np.where(a <= -pi, a + 2.0 * pi, a)


# ---------------------------------------------------------------------------------------------------------------
# energy, gradient, Hessian


def _full(prob, x):
    x = np.asarray(x, np.float64).reshape(-1, 3)
    if x.shape != prob.rest.shape:
        from ..errors import ShapeError

        raise ShapeError(f"x must have shape {prob.rest.shape}, got {x.shape}")
    return np.where(prob.free[:, None], x, prob.fixed)


def _elastic(prob, x, *, grad=True):
    """(E [J], gradient [N, 3] or None) of the elastic, tracking and gravity terms at x (pins imposed)."""
    i, j = prob.edges[:, 0], prob.edges[:, 1]
    d = x[i] - x[j]
    length = np.linalg.norm(d, axis=1)
    ok_s = length >= 1.0e-12
    cs = np.where(ok_s, length - prob.l0, 0.0)
    E = 0.5 * np.sum(prob.k_stretch * cs * cs)
    dt = x - prob.target
    E += 0.5 * np.sum(prob.k_track * np.einsum("ij,ij->i", dt, dt)) - np.sum(prob.force * x)
    G = None
    if grad:
        G = -prob.force + prob.k_track[:, None] * dt
        fs = (prob.k_stretch * cs / np.where(ok_s, length, 1.0))[:, None] * d
        np.add.at(G, i, fs)
        np.add.at(G, j, -fs)
    if len(prob.hinges):
        theta, gth, ok = dihedral(x, prob.hinges)
        cb = np.where(ok, _wrap(theta - prob.theta0), 0.0)
        E += 0.5 * np.sum(prob.k_bend * cb * cb)
        if grad:
            gb = (prob.k_bend * cb)[:, None, None] * gth
            for k in range(4):
                np.add.at(G, prob.hinges[:, k], gb[:, k])
    if grad:
        G[~prob.free] = 0.0
    return E, G


def energy(model, control=None, x=None) -> float:
    """E(x) [J] of the problem (a Model + Control, or a :class:`Problem`) at positions x [m] [N, 3] (default: rest);
    pinned vertices are taken at their targets. Contacts are constraints, not energy: see :func:`equilibrium`."""
    prob = problem(model, control)
    return float(_elastic(prob, _full(prob, prob.rest if x is None else x), grad=False)[0])


def energy_gradient(model, control=None, x=None) -> np.ndarray:
    """dE/dx [N] [N, 3] of :func:`energy` (zero rows at pinned vertices)."""
    prob = problem(model, control)
    return _elastic(prob, _full(prob, prob.rest if x is None else x))[1]


def _hinge_hessians(x, hinges, k_bend, theta0):
    """Per-hinge 12 x 12 Hessians of k/2 wrap(theta - theta0)^2: k (g g^T + C d2theta), d2theta by central
    differences of the exact gradient (step 1e-6 of the hinge's edge length)."""
    P = [x[hinges[:, k]] for k in range(4)]
    theta, g, ok = _dihedral(*P)
    c = np.where(ok, _wrap(theta - theta0), 0.0)
    gf = g.reshape(-1, 12)
    h = 1.0e-6 * np.linalg.norm(P[1] - P[0], axis=1)
    D = np.empty((len(hinges), 12, 12))
    for col in range(12):
        v, comp = divmod(col, 3)
        Pp = [p.copy() for p in P]
        Pm = [p.copy() for p in P]
        Pp[v][:, comp] += h
        Pm[v][:, comp] -= h
        D[:, :, col] = (_dihedral(*Pp)[1].reshape(-1, 12) - _dihedral(*Pm)[1].reshape(-1, 12)) / (2.0 * h)[:, None]
    D = 0.5 * (D + D.transpose(0, 2, 1))
    Hb = k_bend[:, None, None] * (gf[:, :, None] * gf[:, None, :] + c[:, None, None] * D)
    return Hb * ok[:, None, None]


def _psd(blocks):
    """Blocks [m, k, k] with their negative eigenvalues clamped to zero."""
    w, Q = np.linalg.eigh(blocks)
    return np.einsum("mij,mj,mkj->mik", Q, np.maximum(w, 0.0), Q)


class _Assembler:
    """Sparse Hessians over the free degrees of freedom (3 per free vertex), indices computed once."""

    def __init__(self, prob):
        import scipy.sparse as sp

        self.sp = sp
        self.prob = prob
        n = prob.vertex_count
        self.dof = -np.ones(3 * n, np.int64)
        free_dof = np.repeat(prob.free, 3)
        self.dof[free_dof] = np.arange(free_dof.sum())
        self.m = int(free_dof.sum())
        self.free_dof = free_dof
        self._s = self._pattern(prob.edges)
        self._b = self._pattern(prob.hinges) if len(prob.hinges) else None

    def _pattern(self, elems):
        k = elems.shape[1] * 3
        d = self.dof[(3 * elems[:, :, None] + np.arange(3)).reshape(-1, k)]
        rows = np.broadcast_to(d[:, :, None], (len(d), k, k))
        cols = np.broadcast_to(d[:, None, :], (len(d), k, k))
        keep = (rows >= 0) & (cols >= 0)
        return rows[keep], cols[keep], keep

    def hessian(self, x, project, extra_rows=(), extra_cols=(), extra_vals=()):
        prob = self.prob
        i, j = prob.edges[:, 0], prob.edges[:, 1]
        d = x[i] - x[j]
        length = np.maximum(np.linalg.norm(d, axis=1), 1.0e-12)
        n = d / length[:, None]
        nn = n[:, :, None] * n[:, None, :]
        tang = 1.0 - prob.l0 / length
        if project:
            tang = np.maximum(tang, 0.0)
        K = prob.k_stretch[:, None, None] * (nn + tang[:, None, None] * (np.eye(3) - nn))
        Hs = np.block([[K, -K], [-K, K]])
        vals, rows, cols = [Hs[self._s[2]]], [self._s[0]], [self._s[1]]
        if self._b is not None:
            Hb = _hinge_hessians(x, prob.hinges, prob.k_bend, prob.theta0)
            if project:
                Hb = _psd(Hb)
            vals.append(Hb[self._b[2]])
            rows.append(self._b[0])
            cols.append(self._b[1])
        tr = np.repeat(prob.k_track, 3)[self.free_dof]
        vals.append(tr)
        rows.append(np.arange(self.m))
        cols.append(np.arange(self.m))
        for r, c, v in zip(extra_rows, extra_cols, extra_vals):
            rows.append(r)
            cols.append(c)
            vals.append(v)
        H = self.sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                               shape=(self.m, self.m)).tocsc()
        return H


# ---------------------------------------------------------------------------------------------------------------
# the constrained minimiser


@dataclass
class Equilibrium:
    """The reference rest state.

    Attributes:
        x: positions [m] float64 [N, 3] (pinned vertices at their targets).
        energy: E(x) [J].
        kkt_residual: max over free vertices of |dE/dx_i - sum_c mu_c grad g_c(x_i)| [N] (stationarity).
        violation: max contact penetration max(0, -g) [m] (feasibility; g = phi - thickness).
        complementarity: max mu_c |g_c| [J].
        error_estimate: max(last Newton step, violation) [m]: how far x may lie from the exact minimiser.
        active_contacts: indices of the vertices with a positive contact multiplier, int [k].
        contact_force: each vertex's summed contact multipliers mu [N] [N] (0 where free of contact).
        iterations: Newton iterations (all stages); outer: multiplier updates; converged: tolerances met.
    """

    x: np.ndarray
    energy: float
    kkt_residual: float
    violation: float
    complementarity: float
    error_estimate: float
    active_contacts: np.ndarray
    contact_force: np.ndarray
    iterations: int
    outer: int
    converged: bool


class _Contacts:
    """Every contact constraint g = phi(x_v) - thickness >= 0 of every collider, with its AL multiplier and penalty."""

    def __init__(self, prob, rho):
        self.prob = prob
        self.items = [(c, np.asarray(c.vertices, np.int64)) for c in list(prob.hands) + list(prob.meshes)]
        self.lam = [np.zeros(len(v)) for _, v in self.items]
        self.rho = [rho[v] for _, v in self.items]

    def evaluate(self, x):
        """[(g, grad g)] per collider at x."""
        out = []
        for c, v in self.items:
            phi, grad = c.sdf(x[v])
            out.append((phi - c.thickness, grad))
        return out

    def merit(self, x, evals=None):
        evals = evals or self.evaluate(x)
        total = 0.0
        for (g, _), lam, rho in zip(evals, self.lam, self.rho):
            mu = np.maximum(0.0, lam - rho * g)
            total += np.sum((mu * mu - lam * lam) / (2.0 * rho))
        return total, evals

    def gradient(self, G, evals):
        for (g, grad), lam, rho, (_, v) in zip(evals, self.lam, self.rho, self.items):
            mu = np.maximum(0.0, lam - rho * g)
            np.add.at(G, v, -mu[:, None] * grad)

    def hessian_terms(self, x, evals, dof, project):
        rows, cols, vals = [], [], []
        for (g, grad), lam, rho, (c, v) in zip(evals, self.lam, self.rho, self.items):
            mu = np.maximum(0.0, lam - rho * g)
            act = mu > 0.0
            if not act.any():
                continue
            va, ga, ma, ra = v[act], grad[act], mu[act], rho[act]
            B = ra[:, None, None] * ga[:, :, None] * ga[:, None, :]
            if not project:
                B = B - ma[:, None, None] * self._sdf_hessian(c, x[va])
            d = dof[(3 * va[:, None] + np.arange(3))]
            rows.append(np.repeat(d, 3, axis=1).reshape(-1))
            cols.append(np.tile(d, (1, 3)).reshape(-1))
            vals.append(B.reshape(-1))
        return rows, cols, vals

    @staticmethod
    def _sdf_hessian(c, P):
        h = 1.0e-7
        D = np.empty((len(P), 3, 3))
        for k in range(3):
            dp = np.zeros(3)
            dp[k] = h
            D[:, :, k] = (c.sdf(P + dp)[1] - c.sdf(P - dp)[1]) / (2.0 * h)
        return 0.5 * (D + D.transpose(0, 2, 1))

    def update(self, evals):
        change = 0.0
        for k, ((g, _), rho) in enumerate(zip(evals, self.rho)):
            mu = np.maximum(0.0, self.lam[k] - rho * g)
            if len(mu):
                change = max(change, float(np.max(np.abs(mu - self.lam[k]) / rho)))
            self.lam[k] = mu
        return change


def _project_out(prob, x):
    """Move free vertices inside a collider onto its surface (+ thickness): the start is feasible."""
    for c in list(prob.hands) + list(prob.meshes):
        v = np.asarray(c.vertices, np.int64)
        for _ in range(8):
            phi, grad = c.sdf(x[v])
            g = phi - c.thickness
            bad = g < 0.0
            if not bad.any():
                break
            g2 = np.maximum(np.einsum("ij,ij->i", grad[bad], grad[bad]), 1.0e-12)
            x[v[bad]] -= grad[bad] * (g[bad] / g2)[:, None] * 1.000001
    return x


def _newton(prob, asm, contacts, x, tol, max_iter, stats, cap):
    """Minimise E + the contacts' AL terms from x (fixed multipliers): Newton with a line search and steps of at most
    ``cap`` [m] per vertex. The per-element projected Hessian while the exact one gives no full step, then the exact
    one (quadratic convergence at the end). Returns x and the last full step's size [m]."""
    from scipy.sparse.linalg import splu

    free = prob.free
    step = np.inf
    exact = False
    for _ in range(max_iter):
        E, G = _elastic(prob, x)
        P, evals = contacts.merit(x)
        contacts.gradient(G, evals)
        G[~free] = 0.0
        L = E + P
        rhs = -G.reshape(-1)[asm.free_dof]
        d = None
        for project in ((False, True) if exact else (True,)):
            rows, cols, vals = contacts.hessian_terms(x, evals, asm.dof, project)
            H = asm.hessian(x, project, rows, cols, vals)
            if project:
                H = H + asm.sp.identity(asm.m, format="csc") * (1.0e-12 * float(H.diagonal().max()))
            try:
                cand = splu(H).solve(rhs)
            except RuntimeError:
                continue
            if np.all(np.isfinite(cand)) and float(cand @ rhs) > 0.0:
                d = cand
                exact = exact and not project
                break
        if d is None:
            d = rhs / max(float(asm.hessian(x, True).diagonal().max()), 1.0e-30)
            exact = False
        stats["iterations"] += 1
        D = np.zeros_like(x)
        D.reshape(-1)[asm.free_dof] = d
        step = float(np.linalg.norm(D, axis=1).max())
        t = min(1.0, cap / step) if step > 0.0 else 1.0
        slope = -float(d @ rhs)
        if -slope > 1.0e-13 * (abs(E) + abs(P) + 1.0e-30):
            for _ in range(60):
                xt = x + t * D
                Lt = _elastic(prob, xt, grad=False)[0] + contacts.merit(xt)[0]
                if Lt <= L + 1.0e-4 * t * slope:
                    break
                t *= 0.5
        x = x + t * D
        full = t == 1.0
        if full and step < tol:
            return x, step
        exact = full  # a full projected step: near the minimum, where the exact Hessian converges quadratically
    return x, step


def equilibrium(model, control=None, *, x0=None, tol=1.0e-10, max_iter=200, hand_path=None, rho_scale=1.0e2,
                max_outer=30) -> Equilibrium:
    """The constrained minimiser of E (module docstring) in float64: XPBD's converged rest state.

    Args:
        model: a surface Model (decafsim.sim.scene) or a :class:`Problem`.
        control: its Control (hand pose, pin targets, tracking); None: the model's default control.
        x0: start positions [m] [N, 3] (default: rest, pins at their targets); vertices inside a collider are
            first moved onto its surface.
        tol: tolerance [m] on the last Newton step and the penetration.
        max_iter: Newton iterations per multiplier update.
        hand_path: intermediate hand poses [(a [C, 3], b [C, 3], radius [C, 2]), ...] (all capsules of the model,
            as ``Control.capsule_a1``) solved first, in order, each from the previous rest state: a deep press
            must approach as the simulation does, or vertices start on the wrong side of the finger.
        rho_scale: the AL penalty per contact, in units of the largest stiffness at its vertex.
        max_outer: multiplier updates per stage.
    """
    prob = problem(model, control)
    x = _full(prob, prob.rest if x0 is None else x0).copy()
    stats = {"iterations": 0, "outer": 0}
    for pose in list(hand_path or []):
        a, b, r = (np.asarray(p, np.float64) for p in pose)
        hands = [replace(h, a=a[h.capsule_start:h.capsule_start + len(h.a)], b=b[h.capsule_start:h.capsule_start + len(h.a)],
                         radius=r.reshape(-1, 2)[h.capsule_start:h.capsule_start + len(h.a)]) for h in prob.hands]
        x = _solve(replace(prob, hands=hands), x, max(tol, 1.0e-7), max_iter, rho_scale, max_outer, stats)[0]
    x, step, contacts, evals = _solve(prob, x, tol, max_iter, rho_scale, max_outer, stats)
    return _report(prob, x, step, contacts, evals, stats, tol)


def _stiffness_per_vertex(prob):
    k = prob.k_track.copy()
    np.add.at(k, prob.edges[:, 0], prob.k_stretch)
    np.add.at(k, prob.edges[:, 1], prob.k_stretch)
    if len(prob.hinges):
        l2 = np.sum((prob.rest[prob.hinges[:, 0]] - prob.rest[prob.hinges[:, 1]]) ** 2, axis=1)
        for c in range(4):
            np.add.at(k, prob.hinges[:, c], prob.k_bend / np.maximum(l2, 1.0e-30))
    return np.maximum(k, 1.0e-12)


def _solve(prob, x, tol, max_iter, rho_scale, max_outer, stats):
    asm = _Assembler(prob)
    cap = 0.5 * float(np.median(prob.l0)) if len(prob.l0) else 1.0e-3
    contacts = _Contacts(prob, rho_scale * _stiffness_per_vertex(prob))
    x = _project_out(prob, x)
    step = np.inf
    for _ in range(max_outer):
        x, step = _newton(prob, asm, contacts, x, tol, max_iter, stats, cap)
        evals = contacts.evaluate(x)
        change = contacts.update(evals)
        stats["outer"] += 1
        if change < tol and step < tol:
            break
    evals = contacts.evaluate(x)
    return x, step, contacts, evals


def _report(prob, x, step, contacts, evals, stats, tol):
    E, G = _elastic(prob, x)
    force = np.zeros(prob.vertex_count)
    violation, comp = 0.0, 0.0
    for (g, grad), lam, (_, v) in zip(evals, contacts.lam, contacts.items):
        np.add.at(G, v, -lam[:, None] * grad)
        np.add.at(force, v, lam)
        if len(g):
            violation = max(violation, float(np.max(-g, initial=0.0)))
            comp = max(comp, float(np.max(lam * np.abs(g))))
    G[~prob.free] = 0.0
    kkt = float(np.linalg.norm(G, axis=1).max()) if len(G) else 0.0
    err = max(step, violation)
    return Equilibrium(x=x, energy=float(E), kkt_residual=kkt, violation=violation, complementarity=comp,
                       error_estimate=err, active_contacts=np.flatnonzero(force > 0.0), contact_force=force,
                       iterations=stats["iterations"], outer=stats["outer"], converged=bool(err <= 10.0 * tol))
