"""Meshing of the default head's fields: marching cubes, decimation, refinement, the closed-manifold check.

Steps 1-3 of the construction in :mod:`.head_build` (millimetres throughout):
:func:`mesh_field` extracts the zero level of a sampled field with Warp's marching cubes
(``warp.geometry.IsoSurfaceMarchingCubes``) and welds it; :func:`decimate` reduces it with
fast-simplification's quadric decimation; :func:`refine` then remeshes the decimated surface
against the marching-cubes one (edge splits, collapses and flips on a :class:`_Surface`, tangential
relaxation), so that every edge lies within [:data:`EDGE_MIN_MM`, :data:`EDGE_MAX_MM`] and no needle
or cap triangles remain (the decimation alone leaves edges of 1 um and angles of 0.01 deg, which
ruin the XPBD conditioning); :func:`check_closed_manifold` raises unless the result is one closed,
manifold, outward-wound surface.
"""

import numpy as np

from .._optional import require
from ..errors import MeshError
from . import head_features as hf

__all__ = ["EDGE_MAX_MM", "EDGE_MIN_MM", "check_closed_manifold", "decimate", "mesh_field", "refine"]

#: Edge length bounds [mm] after decimation (see :func:`refine`).
EDGE_MIN_MM = 1.5
EDGE_MAX_MM = 24.0


def mesh_field(field, axes):
    """Marching cubes of a 3D field (zero level, negative inside) -> (V [mm] float64, F int64).

    Uses ``warp.geometry.IsoSurfaceMarchingCubes`` on the CPU; its output is already
    welded (shared edge vertices) and wound outward for a negative-inside field.
    """
    import warp as wp
    import warp.geometry  # noqa: F401  (registers warp.geometry)

    wp.init()
    shape = tuple(len(a) for a in axes)
    fa = wp.array(np.ascontiguousarray(field.reshape(shape), dtype=np.float32), device="cpu")
    lower = tuple(float(a[0]) for a in axes)
    upper = tuple(float(a[-1]) for a in axes)
    verts, indices = wp.geometry.IsoSurfaceMarchingCubes.extract(fa, threshold=0.0, lower=lower, upper=upper)
    V = verts.numpy().astype(np.float64)
    F = indices.numpy().reshape(-1, 3).astype(np.int64)
    return _clean(V, F)


def _clean(V, F):
    """Weld coincident vertices, drop degenerate faces and unused vertices, keep the largest piece."""
    trimesh = require("trimesh")
    m = trimesh.Trimesh(V, F, process=False)
    m.merge_vertices(digits_vertex=6)
    m.update_faces(m.nondegenerate_faces(height=1e-9))
    m.update_faces(m.unique_faces())
    m.remove_unreferenced_vertices()
    parts = m.split(only_watertight=False)
    if len(parts) > 1:
        m = max(parts, key=lambda c: len(c.faces))
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


# ----------------------------------------------------------------------------- mesh cleanup


def _closest_on(ref, P):
    """Closest points [mm] on the reference mesh ``ref = (V, F)`` to the points ``P`` [N, 3]."""
    igl = require("igl")
    return igl.point_mesh_squared_distance(np.ascontiguousarray(P, np.float64), ref[0], ref[1])[2]


def _angles(P0, P1, P2):
    """Interior angles [rad] at the three corners of triangles, float64 [n, 3]."""
    out = []
    for a, b, c in ((P0, P1, P2), (P1, P2, P0), (P2, P0, P1)):
        u, v = b - a, c - a
        cos = np.einsum("...j,...j->...", u, v) / np.maximum(np.linalg.norm(u, axis=-1) * np.linalg.norm(v, axis=-1), 1e-300)
        out.append(np.arccos(np.clip(cos, -1.0, 1.0)))
    return np.stack(out, axis=-1)


def _unit_normal(a, b, c):
    n = np.cross(b - a, c - a)
    return n / max(np.linalg.norm(n), 1e-300)


class _Surface:
    """A closed triangle mesh under local edits: vertex -> face sets, faces with a dead flag."""

    def __init__(self, V, F):
        self.V = [np.array(v, np.float64) for v in V]
        self.F = [list(map(int, f)) for f in F]
        self.alive_f = [True] * len(self.F)
        self.alive_v = [True] * len(self.V)
        self.vf = [set() for _ in self.V]
        for i, f in enumerate(self.F):
            for v in f:
                self.vf[v].add(i)

    def arrays(self):
        keep = np.flatnonzero(self.alive_v)
        remap = -np.ones(len(self.V), np.int64)
        remap[keep] = np.arange(len(keep))
        V = np.array([self.V[i] for i in keep])
        F = remap[np.array([f for f, a in zip(self.F, self.alive_f) if a], np.int64)]
        return V, F

    def ring(self, v):
        return {u for f in self.vf[v] for u in self.F[f] if u != v}

    def edge_faces(self, a, b):
        """(f1, f2, c, d): f1 = (a, b, c) and f2 = (b, a, d) up to rotation, or None."""
        shared = self.vf[a] & self.vf[b]
        if len(shared) != 2:
            return None
        f1 = f2 = c = d = None
        for f in shared:
            t = self.F[f]
            i = t.index(a)
            if t[(i + 1) % 3] == b:
                f1, c = f, t[(i + 2) % 3]
            else:
                f2, d = f, t[(i + 1) % 3]
        if f1 is None or f2 is None:
            return None
        return f1, f2, c, d

    def edges(self):
        E = set()
        for f, a in zip(self.F, self.alive_f):
            if a:
                for k in range(3):
                    u, v = f[k], f[(k + 1) % 3]
                    E.add((min(u, v), max(u, v)))
        return sorted(E)

    def length(self, a, b):
        return float(np.linalg.norm(self.V[a] - self.V[b]))

    # --- operations -----------------------------------------------------------------------

    def split(self, a, b, p):
        ef = self.edge_faces(a, b)
        if ef is None:
            return False
        f1, f2, c, d = ef
        m = len(self.V)
        self.V.append(np.asarray(p, np.float64))
        self.alive_v.append(True)
        self.vf.append(set())
        g1, g2 = len(self.F), len(self.F) + 1
        self.F[f1] = [a, m, c]
        self.F[f2] = [m, a, d]
        self.F += [[m, b, c], [b, m, d]]
        self.alive_f += [True, True]
        self.vf[b] -= {f1, f2}
        self.vf[b] |= {g1, g2}
        self.vf[c].add(g1)
        self.vf[d].add(g2)
        self.vf[m] = {f1, f2, g1, g2}
        return True

    def collapse(self, a, b, p, *, edge_max, min_cos=0.5):
        """Merge b into a at p if the link condition holds, no face turns and no edge grows past edge_max."""
        ef = self.edge_faces(a, b)
        if ef is None:
            return False
        f1, f2, c, d = ef
        if self.ring(a) & self.ring(b) != {c, d}:
            return False
        if len(self.ring(a)) + len(self.ring(b)) - 4 < 3 or len(self.ring(c)) <= 3 or len(self.ring(d)) <= 3:
            return False
        moved = (self.vf[a] | self.vf[b]) - {f1, f2}
        p = np.asarray(p, np.float64)
        for f in moved:
            t = self.F[f]
            old = [self.V[v] for v in t]
            new = [p if v in (a, b) else self.V[v] for v in t]
            n0, n1 = _unit_normal(*old), _unit_normal(*new)
            if np.dot(n0, n1) < min_cos:
                return False
            for k in range(3):
                if np.linalg.norm(new[k] - new[(k + 1) % 3]) > edge_max:
                    return False
        for f in moved:
            self.F[f] = [a if v == b else v for v in self.F[f]]
        for f in (f1, f2):
            self.alive_f[f] = False
        self.vf[a] = moved
        self.vf[c].discard(f1)
        self.vf[c].discard(f2)
        self.vf[d].discard(f1)
        self.vf[d].discard(f2)
        self.vf[b] = set()
        self.alive_v[b] = False
        self.V[a] = p
        return True

    def flip(self, a, b, *, min_gain, crease_cos):
        """Flip edge (a, b) to (c, d) if that raises the pair's smallest angle by min_gain [rad]."""
        ef = self.edge_faces(a, b)
        if ef is None:
            return False
        f1, f2, c, d = ef
        if c == d or d in self.ring(c) or len(self.vf[a]) <= 3 or len(self.vf[b]) <= 3:
            return False
        A, B, C, D = (self.V[v] for v in (a, b, c, d))
        n1, n2 = _unit_normal(A, B, C), _unit_normal(B, A, D)
        if np.dot(n1, n2) < crease_cos:
            return False
        old = min(_angles(A, B, C).min(), _angles(B, A, D).min())
        m1, m2 = _unit_normal(A, D, C), _unit_normal(D, B, C)
        navg = n1 + n2
        if np.dot(m1, navg) <= 0 or np.dot(m2, navg) <= 0 or np.dot(m1, m2) < crease_cos:
            return False
        new = min(_angles(A, D, C).min(), _angles(D, B, C).min())
        if new < old + min_gain:
            return False
        self.F[f1] = [a, d, c]
        self.F[f2] = [d, b, c]
        self.vf[a].discard(f2)
        self.vf[b].discard(f1)
        self.vf[c].add(f2)
        self.vf[d].add(f1)
        return True


def _flip_candidates(V, F, *, min_gain, crease_cos):
    """Edges (a, b) [k, 2] whose flip would pass :meth:`_Surface.flip`'s geometric tests (vectorised prefilter)."""
    n = len(V)
    a, b, c = F.ravel(), np.roll(F, -1, axis=1).ravel(), np.roll(F, -2, axis=1).ravel()
    key, twin = a * n + b, b * n + a
    order = np.argsort(key)
    j = order[np.searchsorted(key, twin, sorter=order)]
    sel = a < b
    a, b, c, d = a[sel], b[sel], c[sel], c[j[sel]]
    A, B, C, D = V[a], V[b], V[c], V[d]

    def nrm(p, q, r):
        m = np.cross(q - p, r - p)
        return m / np.maximum(np.linalg.norm(m, axis=1, keepdims=True), 1e-300)

    n1, n2, m1, m2 = nrm(A, B, C), nrm(B, A, D), nrm(A, D, C), nrm(D, B, C)
    dot = lambda x, y: np.einsum("ij,ij->i", x, y)
    old = np.minimum(_angles(A, B, C).min(1), _angles(B, A, D).min(1))
    new = np.minimum(_angles(A, D, C).min(1), _angles(D, B, C).min(1))
    ok = ((dot(n1, n2) >= crease_cos) & (dot(m1, n1 + n2) > 0) & (dot(m2, n1 + n2) > 0)
          & (dot(m1, m2) >= crease_cos) & (new >= old + min_gain))
    return np.stack([a[ok], b[ok]], axis=1)


def _relax(V, F, ref, *, weight, iterations, below_deg):
    """Tangential umbrella relaxation of the vertices of triangles with an angle < below_deg.

    Each step is projected back onto the reference surface; vertices of good triangles stay
    where the decimation put them (it placed them on features: lips, eyelids, nostrils).
    """
    from ..geometry.topology import unique_edges

    E = unique_edges(F)
    n = len(V)
    deg = np.bincount(E.ravel(), minlength=n).astype(np.float64)
    for _ in range(iterations):
        bad = _angles(V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]).min(1) < np.radians(below_deg)
        move = np.zeros(n, bool)
        move[F[bad].ravel()] = True
        if not move.any():
            break
        s = np.zeros_like(V)
        np.add.at(s, E[:, 0], V[E[:, 1]])
        np.add.at(s, E[:, 1], V[E[:, 0]])
        d = s / deg[:, None] - V
        N = hf.vertex_normals(V, F)
        d -= np.einsum("ij,ij->i", d, N)[:, None] * N
        V = V.copy()
        V[move] = _closest_on(ref, V[move] + weight * d[move])
    return V


def refine(V, F, ref_V, ref_F, *, edge_min=EDGE_MIN_MM, edge_max=EDGE_MAX_MM, rounds=3, relax=0.5,
           relax_iterations=2, relax_below_deg=25.0, crease_deg=30.0, log=None):
    """Clean a decimated mesh [mm] against its fine reference: no edge outside [edge_min, edge_max].

    Quadric decimation leaves needles (edges down to 1 um) and caps (angles near 180 deg, and
    100 mm slivers on flat parts). Each round: split edges longer than ``edge_max`` and
    collapse edges shorter than ``edge_min`` at their midpoints (a collapse is refused if it
    breaks the link condition, turns a face by more than 60 deg or makes an edge longer than
    ``edge_max``), project the touched vertices onto the reference surface, flip edges whose
    flip raises the smallest angle of the pair by 1 deg (not across creases sharper than
    ``crease_deg``), then, except after the last round, relax the vertices tangentially
    (``relax_iterations`` damped umbrella steps, each projected back onto the reference).
    A short edge next to a crease may survive a round's collapse checks; the caller checks
    the result (:func:`check_closed_manifold`, the tests measure lengths and angles).

    Args:
        V, F: decimated mesh, float64 [n, 3] mm, int [m, 3].
        ref_V, ref_F: the fine surface it approximates (marching cubes output).

    Returns:
        (V float64 [n', 3] mm, F int64 [m', 3]), same topology class (closed, manifold).
    """
    ref = (np.ascontiguousarray(ref_V, np.float64), np.ascontiguousarray(ref_F, np.int64))
    crease_cos = np.cos(np.radians(crease_deg))
    for r in range(rounds):
        S = _Surface(V, F)
        ns = nc = nf = 0
        # split long edges (longest first) and collapse short ones (shortest first) at their
        # midpoints; the touched vertices are projected onto the reference surface afterwards
        touched = set()
        for _ in range(8):
            long_e = sorted((L, a, b) for a, b in S.edges() if (L := S.length(a, b)) > edge_max)
            if not long_e:
                break
            for L, a, b in long_e[::-1]:
                if S.length(a, b) > edge_max and S.split(a, b, 0.5 * (S.V[a] + S.V[b])):
                    ns += 1
                    touched.add(len(S.V) - 1)
        for _ in range(8):
            short = sorted((L, a, b) for a, b in S.edges() if (L := S.length(a, b)) < edge_min)
            done = 0
            for L, a, b in short:
                if (S.alive_v[a] and S.alive_v[b] and b in S.ring(a) and S.length(a, b) < edge_min
                        and S.collapse(a, b, 0.5 * (S.V[a] + S.V[b]), edge_max=edge_max)):
                    done += 1
                    touched.add(a)
            nc += done
            if not done:
                break
        idx = [v for v in sorted(touched) if S.alive_v[v]]
        if idx:
            for v, p in zip(idx, _closest_on(ref, np.array([S.V[v] for v in idx]))):
                S.V[v] = p
        V, F = S.arrays()
        for _ in range(8):
            cand = _flip_candidates(V, F, min_gain=np.radians(1.0), crease_cos=crease_cos)
            if not len(cand):
                break
            S = _Surface(V, F)
            done = sum(S.flip(int(a), int(b), min_gain=np.radians(1.0), crease_cos=crease_cos) for a, b in cand)
            nf += done
            V, F = S.arrays()
            if not done:
                break
        S = _Surface(V, F)
        V, F = S.arrays()
        if relax > 0 and r < rounds - 1:
            V = _relax(V, F, ref, weight=relax, iterations=relax_iterations, below_deg=relax_below_deg)
        if log:
            log(f"round {r}: {ns} splits, {nc} collapses, {nf} flips -> {len(V)} vertices")
    return V, F


def decimate(V, F, target_vertices):
    """Quadric decimation (fast-simplification) to about ``target_vertices``, then clean."""
    fs = require("fast_simplification")
    if len(V) <= target_vertices:
        return V, F
    reduction = 1.0 - target_vertices / len(V)
    V2, F2 = fs.simplify(V.astype(np.float64), F.astype(np.int64), target_reduction=reduction, agg=5)
    return _clean(np.asarray(V2, np.float64), np.asarray(F2, np.int64))


def check_closed_manifold(V, F, name):
    """Raise :class:`MeshError` unless (V, F) is one closed, manifold, outward-wound surface."""
    from ..geometry.topology import edge_face_incidence

    F = np.asarray(F, np.int64)
    edges, inverse, counts = edge_face_incidence(F)
    bad = np.flatnonzero(counts != 2)
    if len(bad):
        e = edges[bad[0]]
        raise MeshError(f"{name}: edge ({e[0]}, {e[1]}) is used by {counts[bad[0]]} faces (need exactly 2); "
                        f"{len(bad)} such edges. Rebuild the head (DECAFSIM_CACHE) or report a bug.")
    half = np.stack([F, np.roll(F, -1, axis=1)], axis=2).reshape(-1, 2)
    uniq = np.unique(half, axis=0)
    if len(uniq) != len(half):
        raise MeshError(f"{name}: inconsistent winding ({len(half) - len(uniq)} half-edges used twice in the "
                        f"same direction).")
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    area2 = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    if area2.min() <= 1e-12 * max(1.0, np.abs(V).max() ** 2):
        f = int(np.argmin(area2))
        raise MeshError(f"{name}: face {f} is degenerate (twice its area = {area2[f]:.3g}).")
    vol = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0
    if vol <= 0:
        raise MeshError(f"{name}: signed volume {vol:.4g} is not positive (faces wound inward).")
    euler = len(V) - len(edges) + len(F)
    if euler != 2:
        raise MeshError(f"{name}: Euler characteristic {euler} (need 2: one closed genus-0 surface).")
    return vol
