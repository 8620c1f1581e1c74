"""The energy behind :mod:`decafsim.solvers.reference` (float64: the dihedral angle of kernels/xpbd_bend.py and its
gradient, E and dE/dx) and its minimiser: an augmented Lagrangian per contact, its inner problems by Newton's method
on a sparse Hessian (SuperLU), and steps off saddles.

The inner Newton iteration minimises E plus the contacts' AL terms for fixed multipliers. Its model: the elastic
Hessian, exact (the stretch blocks analytic, the hinge blocks by forward differences of the exact gradient) once a
step was taken in full, else positive semi-definite (the stretch's compressive part clamped, the bending's Gauss-
Newton part: far from the minimum compressed soft tissue makes the exact one indefinite); the contacts' blocks; each
contact active where it is or where the model's step would make it so (a primal-dual active set on the model). The
line search (Armijo on the AL merit) moves each contact of the model's active set back to the value the linear model
predicted for it (a second-order correction: the capsules are curved), and no vertex moves more than half the median
edge per step. Where the final stationary point is a saddle (a negative pivot of the LDL^T of the Hessian: a soft
shell pressed symmetrically buckles), a step along its most negative curvature and the solve again.
"""

import numpy as np

MIN_AREA2 = 1.0e-20
"""|n|^2 [m^4] below which a hinge has no bending term (kernels/xpbd_bend.py's guard)."""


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



def _hinge_hessians(x, hinges, k_bend, theta0, exact):
    """Per-hinge 12 x 12 Hessians of k/2 wrap(theta - theta0)^2: k (g g^T + C d2theta), d2theta by forward differences
    of the exact gradient (step 1e-7 of the hinge's edge length); ``exact`` False: the Gauss-Newton part k g g^T."""
    P = [x[hinges[:, k]] for k in range(4)]
    theta, g, ok = _dihedral(*P)
    gf = g.reshape(-1, 12)
    Hb = k_bend[:, None, None] * gf[:, :, None] * gf[:, None, :]
    if not exact:
        return Hb
    c = np.where(ok, _wrap(theta - theta0), 0.0)
    h = 1.0e-7 * np.linalg.norm(P[1] - P[0], axis=1)
    D = np.empty((len(hinges), 12, 12))
    for col in range(12):
        v, comp = divmod(col, 3)
        Pp = list(P)
        Pp[v] = P[v].copy()
        Pp[v][:, comp] += h
        D[:, :, col] = (_dihedral(*Pp)[1].reshape(-1, 12) - gf) / h[:, None]
    D = 0.5 * (D + D.transpose(0, 2, 1))
    return (Hb + (k_bend * c)[:, None, None] * D) * ok[:, None, None]


class _Assembler:
    """Sparse Hessians over the free degrees of freedom (3 per free vertex): the elastic part's CSC pattern is
    computed once and refilled by one bincount per Newton iteration."""

    def __init__(self, prob):
        import scipy.sparse as sp

        self.sp = sp
        self.prob = prob
        n = prob.vertex_count
        self.dof = -np.ones(3 * n, np.int64)
        free_dof = np.repeat(prob.free, 3)
        self.dof[free_dof] = np.arange(free_dof.sum())
        self.m = m = int(free_dof.sum())
        self.free_dof = free_dof
        parts = [self._pattern(prob.edges)] + ([self._pattern(prob.hinges)] if len(prob.hinges) else [])
        self._keep = [p[2] for p in parts]
        rows = np.concatenate([p[0] for p in parts] + [np.arange(m)])
        cols = np.concatenate([p[1] for p in parts] + [np.arange(m)])
        keys, self._inverse = np.unique(cols * m + rows, return_inverse=True)
        self._indices = (keys % m).astype(np.int32)
        self._indptr = np.searchsorted(keys // m, np.arange(m + 1)).astype(np.int32)

    def _pattern(self, elems):
        k = elems.shape[1] * 3
        d = self.dof[(3 * elems[:, :, None] + np.arange(3)).reshape(-1, k)]
        rows = np.broadcast_to(d[:, :, None], (len(d), k, k))
        cols = np.broadcast_to(d[:, None, :], (len(d), k, k))
        keep = (rows >= 0) & (cols >= 0)
        return rows[keep], cols[keep], keep

    def hessian(self, x, exact):
        """The elastic Hessian (exact; or with the stretch's compressive part clamped and the bending's Gauss-Newton
        part: positive semi-definite) as CSC [m, m]."""
        prob = self.prob
        i, j = prob.edges[:, 0], prob.edges[:, 1]
        d = x[i] - x[j]
        length = np.maximum(np.linalg.norm(d, axis=1), 1.0e-12)
        n = d / length[:, None]
        nn = n[:, :, None] * n[:, None, :]
        tang = 1.0 - prob.l0 / length
        if not exact:
            tang = np.maximum(tang, 0.0)
        K = prob.k_stretch[:, None, None] * (nn + tang[:, None, None] * (np.eye(3) - nn))
        vals = [np.block([[K, -K], [-K, K]])[self._keep[0]]]
        if len(prob.hinges):
            vals.append(_hinge_hessians(x, prob.hinges, prob.k_bend, prob.theta0, exact)[self._keep[1]])
        vals.append(np.repeat(prob.k_track, 3)[self.free_dof])
        data = np.bincount(self._inverse, weights=np.concatenate(vals), minlength=len(self._indices))
        return self.sp.csc_matrix((data, self._indices, self._indptr), shape=(self.m, self.m))

    def contact_matrix(self, verts, blocks):
        """CSC [m, m] of 3 x 3 blocks [k, 3, 3] at vertices ``verts`` [k]."""
        d = self.dof[3 * np.asarray(verts, np.int64)[:, None] + np.arange(3)]
        rows = np.repeat(d, 3, axis=1).reshape(-1)
        cols = np.tile(d, (1, 3)).reshape(-1)
        return self.sp.coo_matrix((np.asarray(blocks).reshape(-1), (rows, cols)), shape=(self.m, self.m)).tocsc()


class _Contacts:
    """Every contact constraint g = phi(x_v) - thickness >= 0 of every collider, with its AL multiplier lambda and
    penalty rho; the AL term of one is (max(0, lambda - rho g)^2 - lambda^2) / (2 rho), its multiplier
    mu = max(0, lambda - rho g). A mesh collider is queried only where a vertex has moved from rest by more than its
    rest clearance less 0.1 mm (elsewhere it cannot be within the thickness: the triangle inequality; g is then
    reported as FAR)."""

    FAR = 1.0

    def __init__(self, prob, rho, lam=None):
        self.items = [(c, np.asarray(c.vertices, np.int64)) for c in list(prob.hands) + list(prob.meshes)]
        self.lam = [np.zeros(len(v)) for _, v in self.items] if lam is None else [np.array(x) for x in lam]
        self.rho = [rho[v] for _, v in self.items]
        self.rest = [prob.rest[v] for _, v in self.items]
        self.clearance = [None if hasattr(c, "smooth") else c.sdf(prob.rest[v])[0] - c.thickness - 1.0e-4
                          for c, v in self.items]

    def evaluate(self, x):
        """[(g [k], grad g [k, 3])] per collider at x."""
        out = []
        for (c, v), rest, clear in zip(self.items, self.rest, self.clearance):
            if clear is None:
                phi, grad = c.sdf(x[v])
                out.append((phi - c.thickness, grad))
                continue
            g, grad = np.full(len(v), self.FAR), np.zeros((len(v), 3))
            near = np.linalg.norm(x[v] - rest, axis=1) >= clear
            if near.any():
                phi, gn = c.sdf(x[v[near]])
                g[near], grad[near] = phi - c.thickness, gn
            out.append((g, grad))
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

    def hessian_blocks(self, x, evals, act, exact):
        """Hessian blocks of the AL terms of the constraints in ``act`` (bool per collider), taken as active:
        rho grad g grad g^T, less mu d2g where mu > 0 and ``exact``: (verts [k], blocks [k, 3, 3])."""
        verts, blocks = [], []
        for (g, grad), lam, rho, (c, v), a in zip(evals, self.lam, self.rho, self.items, act):
            if not a.any():
                continue
            va, ga = v[a], grad[a]
            m = lam[a] - rho[a] * g[a]
            B = rho[a][:, None, None] * ga[:, :, None] * ga[:, None, :]
            if exact and (m > 0.0).any():
                pos = m > 0.0
                B[pos] -= m[pos][:, None, None] * self._sdf_hessian(c, x[va[pos]])
            verts.append(va)
            blocks.append(B)
        if not verts:
            return np.zeros(0, np.int64), np.zeros((0, 3, 3))
        return np.concatenate(verts), np.concatenate(blocks)

    def active(self, evals, D=None):
        """Per collider: lambda - rho g > 0 at x (D None) or at the linearised x + D."""
        out = []
        for (g, grad), lam, rho, (_, v) in zip(evals, self.lam, self.rho, self.items):
            gl = g if D is None else g + np.einsum("ij,ij->i", grad, D[v])
            out.append(lam - rho * gl > 0.0)
        return out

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
        """lambda <- mu; returns the largest change |d lambda| / rho [m]."""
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


def _factor_solve(H, rhs):
    """Solve H d = rhs (H symmetric, sparse) by SuperLU with a symmetric ordering and one refinement step; None
    where the factorisation fails or the result is not finite."""
    from scipy.sparse.linalg import splu

    try:
        lu = splu(H, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options=dict(SymmetricMode=True))
    except RuntimeError:
        return None
    d = lu.solve(rhs)
    d = d + lu.solve(rhs - H @ d)
    return d if np.all(np.isfinite(d)) else None


def _direction(prob, asm, contacts, x, G_true, evals, exact):
    """The Newton direction D [N, 3]: the minimiser of the quadratic model of E plus the AL terms, each contact
    active where it is or where the model's step would make it so (a primal-dual active set on the model, at most
    six passes), and those active sets (bool per collider). None where it is not a descent direction."""
    H0 = asm.hessian(x, exact)
    if not exact:
        H0 = H0 + asm.sp.identity(asm.m, format="csc") * (1.0e-12 * float(H0.diagonal().max()))
    act = contacts.active(evals)
    D = None
    for _ in range(6):
        verts, blocks = contacts.hessian_blocks(x, evals, act, exact)
        # the model's gradient: the true one plus the terms of the constraints predicted to activate
        G = G_true.copy()
        pred = [a & ~t for a, t in zip(act, contacts.active(evals))]
        for (g, grad), lam, rho, (_, v), p in zip(evals, contacts.lam, contacts.rho, contacts.items, pred):
            if p.any():
                np.add.at(G, v[p], -(lam[p] - rho[p] * g[p])[:, None] * grad[p])
        H = H0 + asm.contact_matrix(verts, blocks) if len(verts) else H0
        rhs = -G.reshape(-1)[asm.free_dof]
        d = _factor_solve(H, rhs)
        if d is None:
            return None, act
        Dn = np.zeros_like(x)
        Dn.reshape(-1)[asm.free_dof] = d
        if D is None or float(-G_true.reshape(-1)[asm.free_dof] @ d) > 0.0:
            D = Dn
        new = contacts.active(evals, Dn)
        if all(np.array_equal(a, b) for a, b in zip(act, new)):
            D = Dn
            break
        act = [a | b for a, b in zip(act, new)]
    if float(G_true.reshape(-1) @ D.reshape(-1)) >= 0.0:
        return None, act
    return D, act


def _corrected(contacts, x, D, t, evals, act):
    """x + t D with a second-order correction (the Maratos effect of a curved collider): each contact of the model's
    active set moved along its normal to the value g + t grad g . D the linear model predicted for it."""
    xt = x + t * D
    for (c, v), (g, grad), a in zip(contacts.items, evals, act):
        if not a.any():
            continue
        va = v[a]
        want = g[a] + t * np.einsum("ij,ij->i", grad[a], D[va])
        phi, gn = c.sdf(xt[va])
        g2 = np.maximum(np.einsum("ij,ij->i", gn, gn), 1.0e-12)
        xt[va] += gn * ((want - (phi - c.thickness)) / g2)[:, None]
    return xt


def _newton(prob, asm, contacts, x, tol, max_iter, stats, cap, exact=False, step=np.inf):
    """Minimise E + the contacts' AL terms from x (fixed multipliers): Newton with a line search (with a second-order
    correction at the contacts) and steps of at most ``cap`` [m] per vertex. The positive semi-definite Hessian
    (:meth:`_Assembler.hessian`); after a full step the exact one, kept while its steps shrink (quadratic convergence
    at the end; far from the minimum a compressed soft tissue makes it indefinite). Returns x, the last full step's
    size [m] and whether the exact Hessian is in use."""
    for _ in range(max_iter):
        E, G = _elastic(prob, x)
        P, evals = contacts.merit(x)
        contacts.gradient(G, evals)
        G[~prob.free] = 0.0
        L = E + P
        D = None
        if exact:
            D, act = _direction(prob, asm, contacts, x, G, evals, True)
            if D is not None and float(np.linalg.norm(D, axis=1).max()) > max(10.0 * step, tol):
                D = None
        if D is None:
            exact = False
            D, act = _direction(prob, asm, contacts, x, G, evals, False)
        if D is None:  # not even the PSD model gives a descent direction (singular): steepest descent
            D = -G / max(float(asm.hessian(x, False).diagonal().max()), 1.0e-30)
            act = [np.zeros(len(v), bool) for _, v in contacts.items]
        stats["iterations"] += 1
        step = float(np.linalg.norm(D, axis=1).max())
        t = min(1.0, cap / step) if step > 0.0 else 1.0
        slope = float(G.reshape(-1) @ D.reshape(-1))
        xt = x + t * D
        if -slope > 1.0e-13 * (abs(E) + abs(P) + 1.0e-30):
            for _ in range(60):
                xt = _corrected(contacts, x, D, t, evals, act)
                Lt = _elastic(prob, xt, grad=False)[0] + contacts.merit(xt)[0]
                if Lt <= L + 1.0e-4 * t * slope:
                    break
                t *= 0.5
        x = xt
        full = t == 1.0
        if stats.get("verbose"):
            import time

            print(f"  newton {stats['iterations']}: L {L:.9e} step {step:.2e} t {t:.3g} exact {exact} contacts "
                  f"{sum(int(a.sum()) for a in contacts.active(evals))} "
                  f"{time.perf_counter() - stats.setdefault('t0', time.perf_counter()):.1f}s", flush=True)
        exact = full
        if full and step < tol:
            break
    return x, step, exact


def _stiffness_per_vertex(prob):
    k = prob.k_track.copy()
    np.add.at(k, prob.edges[:, 0], prob.k_stretch)
    np.add.at(k, prob.edges[:, 1], prob.k_stretch)
    if len(prob.hinges):
        l2 = np.sum((prob.rest[prob.hinges[:, 0]] - prob.rest[prob.hinges[:, 1]]) ** 2, axis=1)
        for c in range(4):
            np.add.at(k, prob.hinges[:, c], prob.k_bend / np.maximum(l2, 1.0e-30))
    return np.maximum(k, 1.0e-12)


def _solve(prob, x, tol, max_iter, rho_scale, max_outer, stats, lam=None, *, escapes=0):
    """AL outer loop from x; then, up to ``escapes`` times, where the stationary point is a saddle (a negative pivot of
    the Hessian's LDL^T), a step along its negative curvature and the loop again."""
    asm = _Assembler(prob)
    cap = 0.5 * float(np.median(prob.l0)) if len(prob.l0) else 1.0e-3
    contacts = _Contacts(prob, rho_scale * _stiffness_per_vertex(prob), lam)
    x = _project_out(prob, x)
    for attempt in range(escapes + 1):
        step, exact = np.inf, False
        for _ in range(max_outer):
            x, step, exact = _newton(prob, asm, contacts, x, tol, max_iter, stats, cap, exact, step)
            evals = contacts.evaluate(x)
            change = contacts.update(evals)
            stats["outer"] += 1
            if change < tol and step < tol:
                break
        evals = contacts.evaluate(x)
        if attempt == escapes:
            break
        negative, D = _negative_curvature(asm, contacts, x, evals)
        stats["negative_pivots"] = negative
        if not negative:
            break
        stats["escapes"] = stats.get("escapes", 0) + 1
        # the negative curvature may be slight beside the quartic terms: the longest step (from cap / 4 down by
        # tens) that lowers the merit
        D /= max(float(np.linalg.norm(D, axis=1).max()), 1.0e-300)
        L0 = _elastic(prob, x, grad=False)[0] + contacts.merit(x)[0]
        moved = False
        for scale in 0.25 * cap * 10.0 ** -np.arange(7):
            trial = [x + scale * D, x - scale * D]
            merits = [_elastic(prob, xt, grad=False)[0] + contacts.merit(xt)[0] for xt in trial]
            if min(merits) < L0:
                x, moved = trial[int(np.argmin(merits))], True
                break
        if not moved:
            break
    return x, step, contacts, evals


def _negative_curvature(asm, contacts, x, evals):
    """Negative pivots of the exact Hessian of E plus the AL terms at x (its inertia, Sylvester: SuperLU with a
    symmetric ordering and no pivoting is L D L^T) and a direction of the most negative one [N, 3] (zero if none;
    -1 pivots where the factorisation pivoted off the diagonal and says nothing)."""
    from scipy.sparse.linalg import splu, spsolve_triangular

    H = asm.hessian(x, True)
    verts, blocks = contacts.hessian_blocks(x, evals, contacts.active(evals), True)
    if len(verts):
        H = H + asm.contact_matrix(verts, blocks)
    D = np.zeros_like(x)
    try:
        lu = splu(H.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options=dict(SymmetricMode=True))
    except RuntimeError:
        return -1, D
    if not np.array_equal(lu.perm_r, lu.perm_c):
        return -1, D
    piv = lu.U.diagonal()
    neg = np.flatnonzero(piv < 0.0)
    if not len(neg):
        return 0, D
    k = int(neg[np.argmin(piv[neg])])
    rhs = np.zeros(asm.m)
    rhs[k] = piv[k]
    z = spsolve_triangular(lu.U.tocsr(), rhs, lower=False)
    D.reshape(-1)[asm.free_dof] = z[lu.perm_r]
    return len(neg), D
