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
signed distance). No friction: with friction any state inside the friction cone is at rest.

:func:`equilibrium` finds the constrained minimiser in float64 (decafsim/solvers/reference_solve.py): an augmented
Lagrangian per contact constraint, Newton's method on a sparse Hessian for its inner problems, and a step off any
saddle it ends on. It reads the Model's host arrays and the Control's pose only: no solver kernel runs. ``energy``
and ``energy_gradient`` evaluate the same energy; all take a :class:`Problem` instead of a Model for plain arrays
(:meth:`Problem.from_mesh`). Where the energy has several minima (a buckling shell) the reference is the one its
path reaches (``hand_path``), checked to be a minimum (``Equilibrium.negative_pivots``).
"""

from dataclasses import dataclass, field, replace

import numpy as np

from .reference_solve import MIN_AREA2, _elastic, dihedral

__all__ = [
    "MIN_AREA2",
    "Equilibrium",
    "Hand",
    "MeshCollider",
    "Problem",
    "dihedral",
    "energy",
    "energy_gradient",
    "equilibrium",
    "hand_sdf",
    "problem",
]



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


# ---------------------------------------------------------------------------------------------------------------
# energy and gradient


def _full(prob, x):
    x = np.asarray(x, np.float64).reshape(-1, 3)
    if x.shape != prob.rest.shape:
        from ..errors import ShapeError

        raise ShapeError(f"x must have shape {prob.rest.shape}, got {x.shape}")
    return np.where(prob.free[:, None], x, prob.fixed)


def energy(model, control=None, x=None) -> float:
    """E(x) [J] of the problem (a Model + Control, or a :class:`Problem`) at positions x [m] [N, 3] (default: rest);
    pinned vertices are taken at their targets. Contacts are constraints, not energy: see :func:`equilibrium`."""
    prob = problem(model, control)
    return float(_elastic(prob, _full(prob, prob.rest if x is None else x), grad=False)[0])


def energy_gradient(model, control=None, x=None) -> np.ndarray:
    """dE/dx [N] [N, 3] of :func:`energy` (zero rows at pinned vertices)."""
    prob = problem(model, control)
    return _elastic(prob, _full(prob, prob.rest if x is None else x))[1]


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
        negative_pivots: negative eigenvalues of the Hessian (E plus the AL terms) at x, 0 for a strict local
            minimum (-1: not determined); escapes: steps taken off saddles.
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
    negative_pivots: int = -1
    escapes: int = 0


def equilibrium(model, control=None, *, x0=None, tol=1.0e-10, max_iter=200, hand_path=None, rho_scale=1.0e3,
                max_outer=30, escapes=5, verbose=False) -> Equilibrium:
    """The constrained minimiser of E (module docstring) in float64: XPBD's converged rest state.

    Args:
        model: a surface Model (decafsim.sim.scene) or a :class:`Problem`.
        control: its Control (hand pose, pin targets, tracking); None: the model's default control.
        x0: start positions [m] [N, 3] (default: rest, pins at their targets); vertices inside a collider are
            first moved onto its surface.
        tol: tolerance [m] on the last Newton step, the penetration and the multipliers' last change / rho.
        max_iter: Newton iterations per multiplier update.
        hand_path: intermediate hand poses [(a [C, 3], b [C, 3], radius [C, 2]), ...] (all capsules of the model,
            as ``Control.capsule_a1``) solved first, in order, each from the previous rest state: a deep press
            must approach as the simulation does, or vertices start on the wrong side of the finger.
        rho_scale: the AL penalty per contact, in units of the summed stiffness at its vertex [N/m].
        max_outer: multiplier updates per stage.
        escapes: at most this many steps off a saddle: where the final stationary point has negative curvature (a
            symmetric press of a soft shell buckles), a step along it and the solve again; ``negative_pivots`` of
            the result says whether it is a minimum.
        verbose: print each Newton iteration.
    """
    from .reference_solve import _solve

    prob = problem(model, control)
    x = _full(prob, prob.rest if x0 is None else x0).copy()
    stats = {"iterations": 0, "outer": 0, "verbose": verbose}
    lam = None
    for pose in list(hand_path or []):
        a, b, r = (np.asarray(p, np.float64) for p in pose)
        r = r.reshape(-1, 2)
        hands = [replace(h, a=a[h.capsule_start:h.capsule_start + len(h.a)], b=b[h.capsule_start:h.capsule_start + len(h.a)],
                         radius=r[h.capsule_start:h.capsule_start + len(h.a)]) for h in prob.hands]
        x, _, contacts, _ = _solve(replace(prob, hands=hands), x, max(tol, 1.0e-8), max_iter, rho_scale, max_outer,
                                   stats, lam)
        lam = contacts.lam
    x, step, contacts, evals = _solve(prob, x, tol, max_iter, rho_scale, max_outer, stats, lam, escapes=escapes)
    return _report(prob, x, step, contacts, evals, stats, tol)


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
                       iterations=stats["iterations"], outer=stats["outer"], converged=bool(err <= 10.0 * tol),
                       negative_pivots=int(stats.get("negative_pivots", -1)), escapes=int(stats.get("escapes", 0)))
