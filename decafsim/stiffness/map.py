"""The stiffness map of one head mesh (paper Sec. 4.2): :class:`StiffnessMap`, its element means and its ``.npz`` file.

A map holds the per-vertex stiffness s of Eq. 15 and its means over the edges and bending quads
(the edge / bending stiffness of Eq. 11 and 17-18), computed by the Warp kernel ``element_mean``
of ``decafsim.kernels.ssd``. It is built by :func:`decafsim.stiffness.ssd_stiffness`,
:func:`decafsim.stiffness.uniform_stiffness` or, for a map carried over from another head
(:func:`decafsim.stiffness.transfer_stiffness`), :meth:`StiffnessMap.from_vertex_stiffness`;
:meth:`StiffnessMap.save` / :meth:`StiffnessMap.load` write and read it. Import it from
``decafsim.stiffness``.

Element order: ``StiffnessMap.edges`` is ``decafsim.geometry.topology.unique_edges(F)`` (rows i < j,
sorted lexicographically) and ``StiffnessMap.bends`` is ``decafsim.geometry.topology.bend_quads(F)``
(rows p1, p2, p3, p4 with p1-p2 the shared edge); ``edge_stiffness[k]`` and
``bend_stiffness[k]`` belong to row k. A solver that reorders its constraints (e.g. by graph
colouring, ``decafsim.geometry.coloring.color_order``) must gather these values with the same
permutation; :meth:`StiffnessMap.validate` with ``F`` checks a map against a head.

Also the input checks that the stiffness modules share (``_as_points``, ``_as_faces``,
``_as_scalar``: the asset boundary, float32 / int32 out, errors naming the bad indices).
"""

import math
import os
import tempfile
from dataclasses import dataclass

import numpy as np
import warp as wp

from ..errors import MeshError, ShapeError, StiffnessError
from ..geometry.topology import bend_quads, unique_edges

__all__ = ["StiffnessMap"]

_NPZ_KEYS = ("stiffness", "edge_stiffness", "bend_stiffness", "distance", "edges", "bends", "exponent")


# ---------------------------------------------------------------------------------------------
# input validation (the asset boundary: float32 / int32 out)


def _first(indices, limit=5):
    idx = np.asarray(indices).ravel()[:limit].tolist()
    more = "" if np.asarray(indices).size <= limit else f" (and {np.asarray(indices).size - limit} more)"
    return f"{idx}{more}"


def _as_points(V, name: str, *, min_count: int = 1) -> np.ndarray:
    V = np.asarray(V)
    if V.ndim != 2 or V.shape[1] != 3 or not np.issubdtype(V.dtype, np.number):
        raise ShapeError(f"{name} must be a numeric array of shape [n, 3], got shape {V.shape} dtype {V.dtype}")
    if len(V) < min_count:
        raise MeshError(f"{name} has {len(V)} points, at least {min_count} are needed")
    bad = np.flatnonzero(~np.isfinite(V).all(axis=1))
    if bad.size:
        raise MeshError(f"{name} has non-finite coordinates at vertex indices {_first(bad)}; fix or drop them")
    return V.astype(np.float32)


def _as_faces(F, vertex_count: int, name: str) -> np.ndarray:
    F = np.asarray(F)
    if F.ndim != 2 or F.shape[1] != 3 or not np.issubdtype(F.dtype, np.integer):
        raise ShapeError(f"{name} must be an integer array of shape [face_count, 3], got shape {F.shape} dtype {F.dtype}")
    if len(F) == 0:
        raise MeshError(f"{name} has no faces")
    bad = np.flatnonzero(((F < 0) | (F >= vertex_count)).any(axis=1))
    if bad.size:
        raise MeshError(
            f"{name} refers to vertices outside [0, {vertex_count}) at face indices {_first(bad)} "
            f"(first bad face: {F[bad[0]].tolist()}); faces must index the matching vertex array"
        )
    return F.astype(np.int32)


def _as_scalar(values, count: int, name: str) -> np.ndarray:
    values = np.asarray(values)
    if values.ndim != 1 or not np.issubdtype(values.dtype, np.number):
        raise ShapeError(f"{name} must be a numeric array of shape [n], got shape {values.shape} dtype {values.dtype}")
    if len(values) != count:
        raise StiffnessError(f"{name} has {len(values)} values but its mesh has {count} vertices; use the map of this mesh")
    bad = np.flatnonzero(~np.isfinite(values))
    if bad.size:
        raise StiffnessError(f"{name} is not finite at vertex indices {_first(bad)}")
    return values.astype(np.float32)


# ---------------------------------------------------------------------------------------------
# the map


@dataclass
class StiffnessMap:
    """Per-vertex, per-edge and per-bend stiffness of one head mesh (paper Sec. 4.2).

    Attributes:
        stiffness: per-vertex stiffness s (Eq. 15), float32 [vertex_count], in [0, 1].
        edge_stiffness: mean of s over the two vertices of each edge, float32 [edge_count].
        bend_stiffness: mean of s over the four vertices of each bending quad, float32 [bend_count].
        edges: int32 [edge_count, 2], ``decafsim.geometry.topology.unique_edges(F)``.
        bends: int32 [bend_count, 4], ``decafsim.geometry.topology.bend_quads(F)``.
        distance: raw (unclamped) skin-skull distance [m], float32 [vertex_count]; empty
            ([0]) for maps not computed from a skull (uniform, transferred).
        exponent: b of Eq. 15; 0.0 for a uniform map (b = 0 gives s = 1).
        max_distance: the clamp [m] applied to the distance before Eq. 16 (``inf``: none).
    """

    stiffness: np.ndarray
    edge_stiffness: np.ndarray
    bend_stiffness: np.ndarray
    edges: np.ndarray
    bends: np.ndarray
    distance: np.ndarray
    exponent: float
    max_distance: float = math.inf

    @property
    def vertex_count(self) -> int:
        """Number of head vertices the map belongs to."""
        return int(len(self.stiffness))

    @classmethod
    def from_vertex_stiffness(cls, stiffness, F, *, exponent: float = 0.0, distance=None, max_distance: float = math.inf, device=None):
        """Build a map from per-vertex stiffness [vertex_count] in [0, 1] and the head's faces F [face_count, 3].

        Edge and bend stiffness are the means over their vertices (Warp kernel
        ``element_mean``). Use it for a transferred map: ``from_vertex_stiffness(s, F,
        exponent=source.exponent)``.
        """
        s = np.asarray(stiffness)
        if s.ndim != 1:
            raise ShapeError(f"stiffness must have shape [vertex_count], got {s.shape}")
        F = _as_faces(F, len(s), "F")
        s = _as_scalar(s, len(s), "stiffness")
        bad = np.flatnonzero((s < 0.0) | (s > 1.0))
        if bad.size:
            raise StiffnessError(f"stiffness must lie in [0, 1]; vertex indices {_first(bad)} have {s[bad[:5]].tolist()}")
        edges = unique_edges(F)
        bends = bend_quads(F)
        device = wp.get_device(device)
        s_wp = wp.array(s, dtype=float, device=device)
        edge_s = _element_mean(edges, s_wp, device)
        bend_s = _element_mean(bends, s_wp, device)
        if distance is None:
            dist = np.zeros(0, np.float32)
        else:
            dist = _as_scalar(distance, len(s), "distance")
            bad = np.flatnonzero(dist < 0.0)
            if bad.size:
                raise StiffnessError(f"distance [m] must be >= 0; vertex indices {_first(bad)} have {dist[bad[:5]].tolist()}")
        return cls(s, edge_s, bend_s, edges, bends, dist, float(exponent), float(max_distance))

    def validate(self, *, vertex_count: int, F=None) -> None:
        """Raise :class:`StiffnessError` unless the map fits a head of ``vertex_count`` vertices (and faces ``F``)."""
        if self.vertex_count != vertex_count:
            raise StiffnessError(
                f"stiffness map has {self.vertex_count} vertices but the head has {vertex_count}; "
                "compute it for this head (decafsim stiffness) or carry it over with transfer_stiffness"
            )
        s = self.stiffness
        bad = np.flatnonzero(~np.isfinite(s) | (s < 0.0) | (s > 1.0))
        if bad.size:
            raise StiffnessError(f"stiffness map values must be finite and in [0, 1]; bad at vertex indices {_first(bad)}")
        if len(self.edge_stiffness) != len(self.edges) or len(self.bend_stiffness) != len(self.bends):
            raise StiffnessError(
                f"stiffness map is inconsistent: {len(self.edge_stiffness)} edge values for {len(self.edges)} edges, "
                f"{len(self.bend_stiffness)} bend values for {len(self.bends)} bends"
            )
        for name, el, k in (("edges", self.edges, 2), ("bends", self.bends, 4)):
            el = np.asarray(el)
            if el.ndim != 2 or el.shape[1] != k:
                raise StiffnessError(f"stiffness map {name} must have shape [count, {k}], got {el.shape}")
            bad = np.flatnonzero(((el < 0) | (el >= vertex_count)).any(axis=1)) if el.size else np.zeros(0, int)
            if bad.size:
                raise StiffnessError(f"stiffness map {name} refer to vertices outside [0, {vertex_count}) at rows {_first(bad)}")
        if len(self.distance) not in (0, vertex_count):
            raise StiffnessError(f"stiffness map has {len(self.distance)} distances for {vertex_count} vertices (0 or one per vertex)")
        if F is not None:
            F = _as_faces(F, vertex_count, "F")
            edges = unique_edges(F)
            if edges.shape != self.edges.shape or not np.array_equal(edges, self.edges):
                raise StiffnessError(
                    f"stiffness map edges ({len(self.edges)}) do not match the head's faces ({len(edges)} edges); "
                    "the map was computed for another topology"
                )
            bends = bend_quads(F)
            if bends.shape != self.bends.shape or not np.array_equal(bends, self.bends):
                raise StiffnessError(
                    f"stiffness map bends ({len(self.bends)}) do not match the head's faces ({len(bends)} bending quads); "
                    "the map was computed for another topology"
                )

    def save(self, path) -> None:
        """Write the map to an ``.npz`` file atomically (keys: stiffness, edge_stiffness, bend_stiffness,
        distance, edges, bends, exponent, max_distance)."""
        path = os.fspath(path)
        folder = os.path.dirname(os.path.abspath(path))
        os.makedirs(folder, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".stiffness-", suffix=".npz.tmp", dir=folder)
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(
                    f,
                    stiffness=self.stiffness.astype(np.float32),
                    edge_stiffness=self.edge_stiffness.astype(np.float32),
                    bend_stiffness=self.bend_stiffness.astype(np.float32),
                    distance=np.asarray(self.distance, np.float32),
                    edges=self.edges.astype(np.int32),
                    bends=self.bends.astype(np.int32),
                    exponent=np.float64(self.exponent),
                    max_distance=np.float64(self.max_distance),
                )
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise

    @classmethod
    def load(cls, path) -> "StiffnessMap":
        """Read a map written by :meth:`save`; raises :class:`StiffnessError` on a missing key or bad shape."""
        import zipfile

        path = os.fspath(path)
        unreadable = (OSError, ValueError, EOFError, zipfile.BadZipFile)
        try:
            data = np.load(path, allow_pickle=False)
        except unreadable as exc:
            raise StiffnessError(f"cannot read stiffness map '{path}': {exc}") from exc
        if not hasattr(data, "files"):
            raise StiffnessError(f"stiffness map '{path}' is a single .npy array, not an .npz; write it with StiffnessMap.save")
        try:
            with data:
                missing = [k for k in _NPZ_KEYS if k not in data.files]
                if missing:
                    raise StiffnessError(f"stiffness map '{path}' lacks keys {missing}; write it with StiffnessMap.save")
                arrays = {k: data[k] for k in data.files}
            m = cls(
                stiffness=arrays["stiffness"].astype(np.float32),
                edge_stiffness=arrays["edge_stiffness"].astype(np.float32),
                bend_stiffness=arrays["bend_stiffness"].astype(np.float32),
                edges=arrays["edges"].astype(np.int32).reshape(-1, 2),
                bends=arrays["bends"].astype(np.int32).reshape(-1, 4),
                distance=arrays["distance"].astype(np.float32),
                exponent=float(arrays["exponent"]),
                max_distance=float(arrays.get("max_distance", math.inf)),
            )
        except unreadable + (TypeError,) as exc:
            raise StiffnessError(f"stiffness map '{path}' is corrupt: {exc}") from exc
        try:
            m.validate(vertex_count=m.vertex_count)
        except StiffnessError as exc:
            raise StiffnessError(f"stiffness map '{path}': {exc}") from exc
        return m


def _element_mean(elements: np.ndarray, s_wp, device) -> np.ndarray:
    from ..kernels.ssd import element_mean

    if len(elements) == 0:
        return np.zeros(0, np.float32)
    el = wp.array(elements, dtype=wp.int32, device=device)
    out = wp.empty(len(elements), dtype=float, device=device)
    wp.launch(element_mean, dim=len(elements), inputs=[el, s_wp], outputs=[out], device=device)
    return out.numpy()
