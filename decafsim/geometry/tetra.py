"""Tetrahedral soft tissue between the skin and the skull (optional volumetric head).

:func:`tetrahedralize_tissue` passes the skin and the skull (its faces reversed) to
fTetWild (pytetwild) as one surface, which tetrahedralises just the shell between them.
fTetWild re-meshes surfaces, so the head's skin vertices are not tet nodes; instead each
skin vertex is *embedded*: it stores the tet it lies in (or the nearest one) and its
barycentric coordinates, and follows the nodes as ``x = sum_k w_k * node_k``. At rest the
embedding reproduces the skin exactly up to float round-off (the barycentric coordinates
are affine, so a vertex slightly outside its tet is extrapolated, not projected); the
measured error is reported as ``embedding_error_max`` [m]. Nodes within ``skull_tolerance``
of the skull surface are tagged ``skull_nodes``: they are attached to the skull (rigid
with the head pose) when simulated.

Tets are returned with positive signed volume (fTetWild's default ordering is negative,
see DESIGN.md); quality numbers: tet count, minimum dihedral angle [deg], minimum and
total volume [m^3].
"""

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._optional import require
from ..errors import MeshError

__all__ = ["TissueMesh", "tetrahedralize_tissue", "tet_volumes", "tet_min_dihedral_deg", "edge_frames"]


@dataclass
class TissueMesh:
    """Tetrahedral tissue of a head.

    Attributes:
        nodes: rest positions [m], float32 [node_count, 3].
        tets: node indices, int32 [tet_count, 4], positive signed volume.
        skull_nodes: bool [node_count], nodes on the skull surface (attached to the bone).
        skin_tet: int32 [skin_vertex_count], the tet each skin vertex is embedded in.
        skin_weights: float32 [skin_vertex_count, 4], barycentric coordinates in that tet.
        quality: tet_count, node_count, min_dihedral_deg, min_volume_m3, volume_m3,
            embedding_error_max (m), outside_vertex_count (skin vertices outside every tet).
    """

    nodes: np.ndarray
    tets: np.ndarray
    skull_nodes: np.ndarray
    skin_tet: np.ndarray
    skin_weights: np.ndarray
    quality: dict

    def embed(self, nodes: np.ndarray) -> np.ndarray:
        """Skin vertices [m] for node positions ``nodes`` [node_count, 3] -> float32 [skin_vertex_count, 3]."""
        corners = nodes[self.tets[self.skin_tet]]  # [n, 4, 3]
        return np.einsum("nk,nkd->nd", self.skin_weights, corners).astype(np.float32)

    def save(self, path) -> None:
        """Write an npz with nodes, tets, skull_nodes, skin_tet, skin_weights and the quality numbers."""
        import json

        np.savez_compressed(
            path,
            nodes=self.nodes,
            tets=self.tets,
            skull_nodes=self.skull_nodes,
            skin_tet=self.skin_tet,
            skin_weights=self.skin_weights,
            quality_json=np.array(json.dumps(self.quality)),
        )


def tet_volumes(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed volumes [m^3] of tets, float64 [tet_count] (positive: right-handed ordering)."""
    a, b, c, d = (np.asarray(nodes, np.float64)[tets[:, i]] for i in range(4))
    return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) / 6.0


def edge_frames(e1, e2, e3):
    """The inverses and determinants of the 3 x 3 matrices whose columns are ``e1``, ``e2``, ``e3`` (e.g. a tet's edge
    vectors from its first corner, [T, 3] each): (inverse float64 [T, 3, 3], det [T]).

    The adjugate over the determinant, rows (e2 x e3, e3 x e1, e1 x e2) / det: ~6x faster than ``np.linalg.inv``
    plus ``np.linalg.det`` for many small matrices and within ~1e-12 of them (relative) on well-shaped tets; a
    singular matrix gives inf / nan rows, as the callers check the determinants first.
    """
    e1, e2, e3 = (np.asarray(e, np.float64) for e in (e1, e2, e3))
    c23, c31, c12 = np.cross(e2, e3), np.cross(e3, e1), np.cross(e1, e2)
    det = np.einsum("ij,ij->i", e1, c23)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.stack([c23, c31, c12], axis=1) / det[:, None, None], det


def tet_min_dihedral_deg(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Smallest of the six dihedral angles of each tet [deg], float64 [tet_count]."""
    p = np.asarray(nodes, np.float64)[tets]  # [T, 4, 3]
    faces = [(1, 2, 3), (0, 3, 2), (0, 1, 3), (0, 2, 1)]  # face opposite vertex i, outward for positive tets
    normals = []
    for i, j, k in faces:
        n = np.cross(p[:, j] - p[:, i], p[:, k] - p[:, i])
        normals.append(n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300))
    angles = []
    for a in range(4):
        for b in range(a + 1, 4):
            cos = np.clip(-np.einsum("ij,ij->i", normals[a], normals[b]), -1.0, 1.0)
            angles.append(np.degrees(np.arccos(cos)))
    return np.min(np.stack(angles, axis=1), axis=1)


def _embed_points(points, nodes, tets):
    """Tet index and barycentric coordinates of each point (containing tet, else the nearest centroid's)."""
    spatial = require("scipy.spatial")
    corners = nodes[tets]  # [T, 4, 3]
    centroids = corners.mean(axis=1)
    # affine map per tet: x = a + M @ (w1, w2, w3)
    M = np.stack([corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0], corners[:, 3] - corners[:, 0]], axis=2)
    Minv = np.linalg.inv(M)
    tree = spatial.cKDTree(centroids)
    k = min(16, len(tets))
    _, cand = tree.query(points, k=k)
    cand = cand.reshape(len(points), k)
    best = np.empty(len(points), np.int64)
    weights = np.empty((len(points), 4))
    outside = 0
    for start in range(0, len(points), 4096):
        sl = slice(start, start + 4096)
        c = cand[sl]  # [m, k]
        local = np.einsum("mkij,mkj->mki", Minv[c], points[sl, None, :] - corners[c, 0])  # [m, k, 3]
        w = np.concatenate([1.0 - local.sum(axis=2, keepdims=True), local], axis=2)  # [m, k, 4]
        score = w.min(axis=2)  # >= 0 inside
        pick = np.argmax(score, axis=1)
        rows = np.arange(len(c))
        best[sl] = c[rows, pick]
        weights[sl] = w[rows, pick]
        outside += int(np.sum(score[rows, pick] < -1e-6))
    return best, weights, outside


def _run_ftetwild(pytetwild, V, F, *, edge_length, epsilon, optimize):
    """fTetWild writes ``__tracked_surface.stl`` into the working directory: run it in a temporary one."""
    import os
    import tempfile

    cwd = os.getcwd()
    with tempfile.TemporaryDirectory(prefix="decafsim-ftetwild-") as tmp:
        os.chdir(tmp)
        try:
            return pytetwild.tetrahedralize(V, F, edge_length_abs=float(edge_length), epsilon=float(epsilon),
                                            optimize=optimize, quiet=True)
        finally:
            os.chdir(cwd)


def tetrahedralize_tissue(skin_V, skin_F, skull_V, skull_F, *, edge_length: float = 0.006,
                          skull_tolerance: float | None = None, epsilon: float = 5e-4, optimize: bool = True,
                          name: str = "head") -> TissueMesh:
    """Tetrahedralise the shell between ``skin`` and ``skull`` (both closed, outward) with fTetWild.

    Args:
        skin_V, skin_F: skin [m] float [n, 3], int [m, 3].
        skull_V, skull_F: skull inside the skin.
        edge_length: target tet edge length [m] (6 mm: ~20k tets for the default head).
        skull_tolerance: distance [m] under which a node counts as on the skull (default
            edge_length / 4).
        epsilon: fTetWild envelope, relative to the bounding-box diagonal.

    Raises:
        MeshError: the skull is not inside the skin (names the worst skull vertex), or
            fTetWild returns no tets.
    """
    from .validate import validate_skull_inside

    validate_skull_inside(skin_V, skin_F, skull_V, skull_F, name=name)
    pytetwild = require("pytetwild")
    require("pyvista")  # pytetwild imports it without declaring it
    skin_V = np.asarray(skin_V, np.float64)
    skull_V = np.asarray(skull_V, np.float64)
    skin_F = np.asarray(skin_F, np.int64)
    skull_F = np.asarray(skull_F, np.int64)
    V = np.vstack([skin_V, skull_V])
    F = np.vstack([skin_F, skull_F[:, ::-1] + len(skin_V)]).astype(np.int32)
    P, T = _run_ftetwild(pytetwild, V, F, edge_length=edge_length, epsilon=epsilon, optimize=optimize)
    if len(T) == 0:
        raise MeshError(f"{name}: fTetWild produced no tets between skin and skull; is the skull inside the skin?")
    P = np.asarray(P, np.float64)
    T = np.asarray(T, np.int64)
    vol = tet_volumes(P, T)
    T = np.where((vol < 0)[:, None], T[:, [0, 2, 1, 3]], T)  # fTetWild's default ordering is negative
    vol = np.abs(vol)
    used = np.unique(T)
    remap = np.full(len(P), -1, np.int64)
    remap[used] = np.arange(len(used))
    P, T = P[used], remap[T]

    igl = require("igl")
    tol = edge_length / 4 if skull_tolerance is None else float(skull_tolerance)
    d2, _, _ = igl.point_mesh_squared_distance(P, skull_V, skull_F)
    skull_nodes = np.sqrt(d2) <= tol
    tet_idx, weights, outside = _embed_points(skin_V, P, T)
    P32, w32 = P.astype(np.float32), weights.astype(np.float32)
    recon = np.einsum("nk,nkd->nd", w32.astype(np.float64), P32.astype(np.float64)[T[tet_idx]])
    err = float(np.linalg.norm(recon - skin_V, axis=1).max())  # as stored (float32)
    dihedral = tet_min_dihedral_deg(P, T)
    quality = {
        "tet_count": int(len(T)),
        "node_count": int(len(P)),
        "skull_node_count": int(skull_nodes.sum()),
        "min_dihedral_deg": float(dihedral.min()),
        "mean_min_dihedral_deg": float(dihedral.mean()),
        "min_volume_m3": float(vol.min()),
        "volume_m3": float(vol.sum()),
        "inverted_tets": int(np.sum(tet_volumes(P, T) <= 0)),
        "embedding_error_max": err,
        "outside_vertex_count": int(outside),
        "edge_length": float(edge_length),
    }
    return TissueMesh(
        nodes=P32,
        tets=T.astype(np.int32),
        skull_nodes=skull_nodes,
        skin_tet=tet_idx.astype(np.int32),
        skin_weights=w32,
        quality=quality,
    )


# --- the default head's tissue, shipped as package data -------------------------------------------------------------
# fTetWild is not deterministic (the tet count of the default head varies by ~0.5 % between runs and machines), so the
# default head's tet mesh is built once and shipped: every machine simulates the same volumetric head. A user's own
# head still goes through :func:`tetrahedralize_tissue`.

DEFAULT_TISSUE_VERSION = 1
DEFAULT_TISSUE_PATH = Path(__file__).parents[1] / "assets" / "data" / f"default_head_tissue_v{DEFAULT_TISSUE_VERSION}.npz"
DEFAULT_TISSUE_SHA256 = "7f260cc3c319b16b512a42ee88f61bf335179f81d28750a9de44ef5fd05ca81a"
DEFAULT_TISSUE_OPTIONS = {"edge_length": 0.010, "epsilon": 3.0e-3, "optimize": True}
"""The options of ``VolumetricHead.from_surface`` that the shipped mesh was built with (its defaults)."""
_MATCH_TOLERANCE = 1e-6  # [m]: a default head rebuilt on another machine may differ by float round-off


def _file_sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def packaged_tissue(skin_V, skin_F, skull_V, skull_F, *, edge_length, epsilon, optimize) -> "TissueMesh | None":
    """The shipped tet mesh when the inputs are the default head's and the options its build's, else None.

    Matching: the same skin and skull faces, vertices within 1e-6 m, and ``DEFAULT_TISSUE_OPTIONS``.

    Raises:
        MeshError: the shipped file is missing or its sha256 is not ``DEFAULT_TISSUE_SHA256`` (a broken install).
    """
    options = {"edge_length": float(edge_length), "epsilon": float(epsilon), "optimize": bool(optimize)}
    if any(not np.isclose(options[k], DEFAULT_TISSUE_OPTIONS[k], rtol=1e-9, atol=0.0) for k in options):
        return None
    if not DEFAULT_TISSUE_PATH.exists():
        raise MeshError(f"the default head's tet mesh {DEFAULT_TISSUE_PATH} is missing: reinstall decafsim")
    digest = _file_sha256(DEFAULT_TISSUE_PATH)
    if digest != DEFAULT_TISSUE_SHA256:
        raise MeshError(f"{DEFAULT_TISSUE_PATH} has sha256 {digest[:12]}..., expected {DEFAULT_TISSUE_SHA256[:12]}...: "
                        "the package data is damaged, reinstall decafsim")
    with np.load(DEFAULT_TISSUE_PATH) as z:
        for name, given in (("skin_F", skin_F), ("skull_F", skull_F)):
            if np.shape(given) != z[name].shape or not np.array_equal(np.asarray(given), z[name]):
                return None
        for name, given in (("skin_V", skin_V), ("skull_V", skull_V)):
            given = np.asarray(given, np.float64)
            if given.shape != z[name].shape or np.abs(given - z[name]).max() > _MATCH_TOLERANCE:
                return None
        return TissueMesh(nodes=z["nodes"], tets=z["tets"], skull_nodes=z["skull_nodes"], skin_tet=z["skin_tet"],
                          skin_weights=z["skin_weights"], quality=json.loads(str(z["quality_json"])))


def write_default_tissue(path=DEFAULT_TISSUE_PATH) -> str:
    """Rebuild the shipped tet mesh from the default head with fTetWild and write it; returns its sha256.

    Run it only when the default head or the tet options change, then set ``DEFAULT_TISSUE_SHA256`` and raise
    ``DEFAULT_TISSUE_VERSION``: ``python -c "from decafsim.geometry.tetra import write_default_tissue as w; print(w())"``.
    """
    from ..assets import default_head

    head = default_head()
    tissue = tetrahedralize_tissue(head.V, head.F, head.skull_V, head.skull_F, **DEFAULT_TISSUE_OPTIONS)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez_compressed(
        tmp, nodes=tissue.nodes, tets=tissue.tets, skull_nodes=tissue.skull_nodes, skin_tet=tissue.skin_tet,
        skin_weights=tissue.skin_weights, quality_json=np.array(json.dumps(tissue.quality)),
        skin_V=np.asarray(head.V, np.float32), skin_F=np.asarray(head.F), skull_V=np.asarray(head.skull_V, np.float32),
        skull_F=np.asarray(head.skull_F), options_json=np.array(json.dumps(DEFAULT_TISSUE_OPTIONS)))
    os.replace(tmp, path)
    return _file_sha256(path)
