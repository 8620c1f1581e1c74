"""Per-episode rest shapes of a volumetric head: the tet nodes follow a new skin of the same topology.

Data generation gives every episode its own rest skin ``V`` [S, 3] (identity, expression, jaw:
:attr:`decafsim.data.reference.Reference.head_canonical`), while the tet mesh was built once between the
default skin ``V0`` and its skull (:func:`decafsim.geometry.tetra.packaged_tissue`). :class:`RestExtension`
carries the skin offset ``d = V - V0`` [m] into the tissue (NumPy only, no SciPy: it runs on the GPU machines):

1. skin nodes (the tet mesh's boundary nodes that are not on the skull; on the default head all lie within
   0.7 mm of the skin) take ``d`` at their closest point on the default skin (linear on its triangle);
2. every other node, the skull nodes included, takes the harmonic extension of those values (uniform graph
   Laplacian on the tet edges, the natural boundary condition on the skull): one fixed linear map ``H``
   [other nodes, skin nodes], solved once and cached on disk. The head model has no skull shape space, so the
   skull is carried by this field too: where the tissue is thin it moves with the skin above it (a fixed skull
   would cut through the 2.6-5.5 mm thinnest tissue: the identity offsets reach 37 mm);
3. untangling: where a tet keeps less than :data:`UNTANGLE_RATIO` of its rest volume (the head model folds the
   skin under the chin when the jaw opens: skin triangles flip over in every ``open_mouth`` episode), the
   skin-node values near it are smoothed (neighbour averaging along the skin nodes' tet edges) and step 2 runs
   again, at most :data:`UNTANGLE_ROUNDS` times; a tet left inverted is a one-line SceneError;
4. the skin is embedded again in the moved tets: each vertex takes, among the :data:`EMBED_CANDIDATES` tets whose
   rest centroids are nearest it, the one it lies most inside, with exact barycentric coordinates, so the
   embedded skin at rest is ``V`` (to float32 rounding) and the hand pushes the skin that is rendered; pinned
   (neck) vertices keep their tet.

Measured on the default head over 300 episodes of ``sample_episode(0, i)`` (docs/generate.md, "--volumetric"):
without untangling 113 of them had inverted tets (all 100 ``open_mouth`` ones); with it none, the smallest tet
volume ratio 0.10 (the untangling target), 178 episodes needed no smoothing round and the most needed 5.
"""

import hashlib
import os
from dataclasses import dataclass

import numpy as np

from ..errors import MeshError, SceneError, ShapeError
from ..geometry.tetra import edge_frames

__all__ = ["RestExtension", "RestShape", "set_volumetric_rest", "nearest_points", "UNTANGLE_RATIO", "UNTANGLE_ROUNDS"]

EXTENSION_VERSION = 2
"""Version of the cached operators' recipe (part of the cache key)."""
UNTANGLE_RATIO = 0.1
"""Smallest tet volume ratio (moved volume / rest volume of the default head) the untangling aims for."""
UNTANGLE_ROUNDS = 12
"""Most smoothing rounds before a tet still inverted is an error."""
SMOOTHING_STEPS = 10
"""Neighbour-averaging steps (weight 1/2) of one untangling round."""
SMOOTHING_RADIUS = (0.010, 0.005)
"""Skin nodes within ``a + b (round + 1)`` [m] of a tet below :data:`UNTANGLE_RATIO` (rest centroids) are smoothed."""
EMBED_CANDIDATES = 16
"""Tets (nearest rest centroids) each skin vertex may be embedded in again."""


def nearest_points(points, targets, k: int = 1, chunk: int = 256):
    """Indices [len(points), k] of the ``k`` nearest ``targets`` of each point (brute force, in chunks; ties: lower index).

    Elementwise NumPy only (no BLAS call, whose results change with its thread count), so every process picks the
    same neighbours.

    Args:
        points: [m] float [P, 3]; targets: [m] float [Q, 3] with Q >= k.
    """
    p = np.asarray(points, np.float64)
    q = np.asarray(targets, np.float64)
    q2 = q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2]
    out = np.empty((len(p), k), np.int64)
    for s in range(0, len(p), chunk):
        x = p[s:s + chunk]
        d2 = q2[None, :] - 2.0 * (x[:, :1] * q[None, :, 0] + x[:, 1:2] * q[None, :, 1] + x[:, 2:] * q[None, :, 2])  # - |x|^2
        if k == 1:
            out[s:s + chunk, 0] = np.argmin(d2, axis=1)
            continue
        part = np.argpartition(d2, k - 1, axis=1)[:, :k] if k < len(q) else np.tile(np.arange(len(q)), (len(x), 1))
        rows = np.arange(len(x))[:, None]
        order = np.lexsort((part, d2[rows, part]), axis=1)
        out[s:s + chunk] = part[rows, order]
    return out


def _closest_on_triangles(p, a, b, c):
    """Barycentric coordinates [m, 3] of the point of each triangle (a, b, c) closest to p (all [m, 3]; Ericson 5.1.5)."""
    ab, ac = b - a, c - a
    dot = lambda u, v: np.einsum("ij,ij->i", u, v)  # noqa: E731
    d1, d2 = dot(ab, p - a), dot(ac, p - a)
    d3, d4 = dot(ab, p - b), dot(ac, p - b)
    d5, d6 = dot(ab, p - c), dot(ac, p - c)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v, w = vb / denom, vc / denom
        t_ab, t_ac, t_bc = d1 / (d1 - d3), d2 / (d2 - d6), (d4 - d3) / ((d4 - d3) + (d5 - d6))
    out = np.stack([1.0 - v - w, v, w], axis=1)
    one, zero = np.ones_like(d1), np.zeros_like(d1)
    regions = [  # Voronoi regions of the edges, then of the vertices (disjoint but for their borders)
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), (1 - t_ab, t_ab, zero)),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), (1 - t_ac, zero, t_ac)),
        ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), (zero, 1 - t_bc, t_bc)),
        ((d1 <= 0) & (d2 <= 0), (one, zero, zero)),
        ((d3 >= 0) & (d4 <= d3), (zero, one, zero)),
        ((d6 >= 0) & (d5 <= d6), (zero, zero, one)),
    ]
    for mask, value in regions:
        out[mask] = np.stack(value, axis=1)[mask]
    return out


def _tet_volumes(nodes, tets):
    a, b, c, d = (nodes[tets[:, i]] for i in range(4))
    return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) / 6.0


@dataclass
class RestShape:
    """One episode's volumetric rest shape (from :meth:`RestExtension.rest`).

    Attributes:
        nodes: rest node positions [m], float64 [node_count, 3].
        skin_tet: int32 [skin_vertex_count]; skin_weights: barycentric coordinates in that tet, float64 [S, 4].
        min_volume_ratio: smallest tet volume over its volume on the default head.
        rounds: untangling rounds used (0: none).
    """

    nodes: np.ndarray
    skin_tet: np.ndarray
    skin_weights: np.ndarray
    min_volume_ratio: float
    rounds: int

    def summary(self) -> dict:
        """JSON-able: the smallest tet volume ratio and the untangling rounds (an episode's meta)."""
        return {"min_volume_ratio": round(float(self.min_volume_ratio), 4), "untangle_rounds": int(self.rounds)}


class RestExtension:
    """The fixed operators that map a skin shape of the head's topology to tet rest positions (module docstring).

    Args:
        head: :class:`decafsim.sim.volumetric.VolumetricHead` on the default skin (its nodes, tets, skin and embedding).
        skull: bool [node_count], the nodes on the skull (``TissueMesh.skull_nodes``).
        pinned_skin: bool [skin_vertex_count] or None: skin vertices that keep their tet (the pinned neck).
        cache: keep the operators under ``$DECAFSIM_CACHE/tetra/rest-extension-<hash>.npz`` (the harmonic map's
            solve takes ~5 s on 2 cores; the file is ~45 MB for the default head).

    Raises:
        ShapeError: masks of the wrong shape. MeshError: a tet mesh without skin nodes or with tissue no skin node reaches.
    """

    def __init__(self, head, skull, *, pinned_skin=None, cache: bool = True):
        self.nodes0 = np.asarray(head.nodes, np.float64)
        self.tets = np.asarray(head.tets, np.int64)
        self.skin0 = np.asarray(head.skin_V, np.float64)
        self.skin_F = np.asarray(head.skin_F, np.int64)
        n, S = len(self.nodes0), len(self.skin0)
        self.skull = np.asarray(skull).astype(bool)
        if self.skull.shape != (n,):
            raise ShapeError(f"skull must be a bool mask of shape [{n}], got {self.skull.shape}")
        pin = np.zeros(S, bool) if pinned_skin is None else np.asarray(pinned_skin).astype(bool)
        if pin.shape != (S,):
            raise ShapeError(f"pinned_skin must be a bool mask of shape [{S}], got {pin.shape}")
        self.vol0 = _tet_volumes(self.nodes0, self.tets)
        self.centroids0 = self.nodes0[self.tets].mean(axis=1)
        data = self._load_or_build(head, pin, cache)
        self.skin_nodes, self.interior = data["skin_nodes"], data["interior"]
        self.skin_node_face, self.skin_node_bary = data["skin_node_face"], data["skin_node_bary"]
        self.harmonic = data["harmonic"]
        self.skin_node_edges = data["skin_node_edges"]
        self.candidates = data["candidates"]
        self._degree = np.bincount(self.skin_node_edges.ravel(), minlength=len(self.skin_nodes)).astype(np.float64)

    # ------------------------------------------------------------------ operators
    def _key(self, head, pin) -> str:
        h = hashlib.sha1(f"rest-extension/{EXTENSION_VERSION}/{EMBED_CANDIDATES}".encode())
        for a in (np.asarray(head.nodes, np.float32), np.asarray(head.tets, np.int32), self.skull, np.asarray(head.skin_V, np.float32),
                  np.asarray(head.skin_F, np.int32), np.asarray(head.skin_tet, np.int32), pin):
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()[:16]

    def _load_or_build(self, head, pin, cache):
        from .volumetric import _cache_root

        path = _cache_root() / f"rest-extension-{self._key(head, pin)}.npz"
        if cache and path.exists():
            with np.load(path) as z:
                return {k: z[k] for k in z.files}
        data = self._build(np.asarray(head.skin_tet, np.int64), pin)
        if cache:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(path.stem + f".{os.getpid()}.tmp.npz")
            np.savez(tmp, **data)
            os.replace(tmp, path)  # atomic: no half-written cache file
        return data

    def _build(self, skin_tet, pin) -> dict:
        X0, tets, n = self.nodes0, self.tets, len(self.nodes0)
        faces = np.concatenate([tets[:, [1, 2, 3]], tets[:, [0, 3, 2]], tets[:, [0, 1, 3]], tets[:, [0, 2, 1]]])
        _, inverse, counts = np.unique(np.sort(faces, axis=1), axis=0, return_inverse=True, return_counts=True)
        boundary = np.unique(faces[counts[inverse.ravel()] == 1].ravel())
        skin_nodes = boundary[~self.skull[boundary]]
        if len(skin_nodes) == 0:
            raise MeshError("the tet mesh has no boundary node off the skull: no skin to follow")
        face, bary = self._closest_skin_points(X0[skin_nodes])
        is_skin = np.zeros(n, bool)
        is_skin[skin_nodes] = True
        interior = np.flatnonzero(~is_skin)
        edges = np.unique(np.sort(np.concatenate([tets[:, [a, b]] for a in range(4) for b in range(a + 1, 4)]), axis=1), axis=0)
        pos = np.full(n, -1, np.int64)
        pos[interior] = np.arange(len(interior))
        pos[skin_nodes] = np.arange(len(skin_nodes))
        both_skin = is_skin[edges[:, 0]] & is_skin[edges[:, 1]]
        harmonic = self._harmonic(edges, is_skin, pos, len(interior), len(skin_nodes))
        candidates = nearest_points(self.skin0, self.centroids0, k=min(EMBED_CANDIDATES, len(tets)))
        candidates[pin] = skin_tet[pin, None]
        return {"skin_nodes": skin_nodes, "interior": interior, "skin_node_face": face, "skin_node_bary": bary,
                "harmonic": harmonic, "skin_node_edges": pos[edges[both_skin]], "candidates": candidates}

    def _closest_skin_points(self, points):
        """(skin triangle [P], barycentric [P, 3]) of each point's closest point on the default skin, among the
        triangles around its 6 nearest skin vertices."""
        F, V = self.skin_F, self.skin0
        order = np.argsort(F.ravel(), kind="stable")
        counts = np.bincount(F.ravel(), minlength=len(V))
        start = np.concatenate([[0], np.cumsum(counts)])
        ring = np.full((len(V), int(counts.max())), -1, np.int64)  # triangles around each vertex, -1 padded
        for j in range(ring.shape[1]):
            has = counts > j
            ring[has, j] = order[start[:-1][has] + j] // 3
        cand = ring[nearest_points(points, V, k=min(6, len(V)))].reshape(len(points), -1)
        best_d = np.full(len(points), np.inf)
        best_f = np.zeros(len(points), np.int64)
        best_b = np.zeros((len(points), 3))
        for j in range(cand.shape[1]):
            f = np.maximum(cand[:, j], 0)
            a, b, c = V[F[f, 0]], V[F[f, 1]], V[F[f, 2]]
            w = _closest_on_triangles(points, a, b, c)
            d = np.linalg.norm(w[:, :1] * a + w[:, 1:2] * b + w[:, 2:] * c - points, axis=1)
            better = (cand[:, j] >= 0) & (d < best_d)
            best_d[better], best_f[better], best_b[better] = d[better], f[better], w[better]
        return best_f, best_b

    @staticmethod
    def _harmonic(edges, is_skin, pos, n_interior, n_skin):
        """H [n_interior, n_skin] float32: the interior values of the uniform-Laplacian harmonic extension of skin-node values."""
        L = np.zeros((n_interior, n_interior))
        rhs = np.zeros((n_interior, n_skin))
        for a, b in ((0, 1), (1, 0)):
            i, j = edges[:, a], edges[:, b]
            inner = ~is_skin[i]
            np.add.at(L, (pos[i[inner]], pos[i[inner]]), 1.0)
            both = inner & ~is_skin[j]
            np.add.at(L, (pos[i[both]], pos[j[both]]), -1.0)
            cross = inner & is_skin[j]
            np.add.at(rhs, (pos[i[cross]], pos[j[cross]]), 1.0)
        try:
            return np.linalg.solve(L, rhs).astype(np.float32)
        except np.linalg.LinAlgError:
            raise MeshError("the tet mesh has tissue that no skin node reaches (a part without skin): "
                            "its rest shape cannot follow the skin") from None

    # ------------------------------------------------------------------ per episode
    def _smooth(self, values, mask):
        e0, e1 = self.skin_node_edges[:, 0], self.skin_node_edges[:, 1]
        for _ in range(SMOOTHING_STEPS):
            mean = np.stack([np.bincount(e0, values[e1, c], len(values)) + np.bincount(e1, values[e0, c], len(values))
                             for c in range(3)], axis=1) / np.maximum(self._degree, 1.0)[:, None]
            values[mask] = 0.5 * values[mask] + 0.5 * mean[mask]
        return values

    def _extend(self, values):
        """``harmonic @ values`` [interior, 3]: per column with einsum, whose sums do not depend on BLAS threads
        (an sgemm with one thread and with two differed by 1e-9 m, enough to flip a skin vertex between two tets)."""
        v = np.ascontiguousarray(values.T, np.float32)
        return np.stack([np.einsum("ij,j->i", self.harmonic, v[c]) for c in range(3)], axis=1)

    def rest(self, skin_V, *, name: str = "the skin") -> RestShape:
        """The rest shape of the tissue under the skin ``skin_V`` [m] [skin_vertex_count, 3] (same topology).

        Raises:
            ShapeError: wrong shape or non-finite. SceneError: a tet still inverted after the untangling
                (``name`` says whose skin in the message).
        """
        V = np.asarray(skin_V, np.float64)
        if V.shape != self.skin0.shape or not np.isfinite(V).all():
            raise ShapeError(f"{name}: skin vertices must be finite with shape {list(self.skin0.shape)}, got {list(V.shape)}")
        d = V - self.skin0
        F = self.skin_F[self.skin_node_face]
        values = np.einsum("pk,pkd->pd", self.skin_node_bary, d[F])
        mask = np.zeros(len(values), bool)
        rounds = 0
        while True:
            u = np.zeros_like(self.nodes0)
            u[self.skin_nodes] = values
            u[self.interior] = self._extend(values)
            X = self.nodes0 + u
            ratio = _tet_volumes(X, self.tets) / self.vol0
            low = np.flatnonzero(ratio < UNTANGLE_RATIO)
            if low.size == 0 or rounds == UNTANGLE_ROUNDS:
                break
            rounds += 1
            radius = SMOOTHING_RADIUS[0] + SMOOTHING_RADIUS[1] * rounds
            near = nearest_points(self.nodes0[self.skin_nodes], self.centroids0[low], k=1)[:, 0]
            mask |= np.linalg.norm(self.nodes0[self.skin_nodes] - self.centroids0[low][near], axis=1) < radius
            values = self._smooth(values, mask)
        worst = int(np.argmin(ratio))
        if ratio[worst] <= 0.0:
            raise SceneError(f"{name}: the volumetric rest shape inverts tet {worst} (volume ratio {ratio[worst]:.3f}) after "
                             f"{rounds} untangling rounds; this skin folds too far for the tet mesh of the default head")
        skin_tet, weights = self._embed(X, V)
        return RestShape(nodes=X, skin_tet=skin_tet, skin_weights=weights, min_volume_ratio=float(ratio[worst]), rounds=rounds)

    def _embed(self, X, V):
        """Each skin vertex in the candidate tet it lies most inside: (tet [S] int32, barycentric [S, 4] float64)."""
        t = self.tets
        origin = X[t[:, 0]]
        inverse, _ = edge_frames(*(X[t[:, k]] - origin for k in (1, 2, 3)))  # [T, 3, 3], volumes > 0
        c = self.candidates
        local = np.einsum("skij,skj->ski", inverse[c], V[:, None, :] - origin[c])  # [S, K, 3]
        w = np.concatenate([1.0 - local.sum(axis=-1, keepdims=True), local], axis=-1)
        pick = np.argmax(w.min(axis=-1), axis=1)
        rows = np.arange(len(V))
        return self.candidates[rows, pick].astype(np.int32), w[rows, pick]


def set_volumetric_rest(model, shapes) -> None:
    """Give every scene of a replicated :class:`decafsim.sim.volumetric.ModelVolumetric` its own rest shape.

    Rewrites (no reallocation) ``rest_q``, ``dm_inv``, ``rest_volume``, the lumped masses (``inv_mass``,
    ``split_inv_mass``: density x volume / 4 per node) and the skin embedding (``skin_nodes``, ``skin_weights``);
    the kinematic mask and the material stay. States and controls made afterwards start from these shapes
    (the kinematic nodes' pin targets included).

    Args:
        model: the ModelVolumetric, ``scene_count`` scenes of one head each.
        shapes: ``scene_count`` :class:`RestShape` of that head.

    Raises:
        SceneError: wrong count or node count, or a tet of non-positive volume.
    """
    import warp as wp

    B, n, head = model.scene_count, model.scene_node_count, model.head
    if len(shapes) != B or any(s.nodes.shape != (n, 3) for s in shapes):
        raise SceneError(f"set_volumetric_rest: {len(shapes)} rest shapes for {B} scenes of {n} nodes each")
    tets1 = head.tets.astype(np.int64)
    tets_at = np.maximum(np.bincount(tets1.ravel(), minlength=n), 1).astype(np.float64)
    src, scene = model.tet_source, model.tet_scene
    T = len(src)
    dm_inv = np.empty((T, 3, 3), np.float32)  # host staging of the global (colour-sorted) arrays, scene by scene
    volume = np.empty(T, np.float32)
    inv_mass = np.empty((B, n), np.float32)
    split = np.empty((B, n), np.float32)
    by_scene = np.argsort(scene, kind="stable")
    starts = np.searchsorted(scene[by_scene], np.arange(B + 1))
    for b, shape in enumerate(shapes):
        X = shape.nodes.astype(np.float32).astype(np.float64)  # what rest_q holds: Dm from the same numbers
        Dm_inv, det = edge_frames(*(X[tets1[:, i]] - X[tets1[:, 0]] for i in (1, 2, 3)))  # Dm: these columns
        vol = det / 6.0
        if not np.all(vol > 0.0):
            t = int(np.argmin(vol))
            raise SceneError(f"set_volumetric_rest: scene {b} tet {t} has volume {vol[t]:.3e} m^3 <= 0")
        mass = np.bincount(tets1.ravel(), np.repeat(head.density * vol / 4.0, 4), n)
        w = np.where(head.kinematic, 0.0, 1.0 / np.maximum(mass, 1e-30))
        inv_mass[b], split[b] = w, w * tets_at
        rows = by_scene[starts[b]:starts[b + 1]]
        dm_inv[rows] = Dm_inv[src[rows]]
        volume[rows] = vol[src[rows]]
    model.rest_q.assign(np.concatenate([s.nodes for s in shapes]).astype(np.float32))
    model.inv_mass.assign(inv_mass.reshape(-1))
    model.split_inv_mass.assign(split.reshape(-1))
    model.dm_inv.assign(dm_inv)
    model.rest_volume.assign(volume)
    model.skin_nodes.assign(np.concatenate([tets1[s.skin_tet] + b * n for b, s in enumerate(shapes)]).astype(np.int32))
    model.skin_weights.assign(np.concatenate([s.skin_weights for s in shapes]).astype(np.float32))
    wp.synchronize_device(model.device)
