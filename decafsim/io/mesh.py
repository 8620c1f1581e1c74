"""Load a triangle mesh from a file: OBJ, PLY, STL, OFF, GLB / glTF and the other formats trimesh reads.

``V, F = load_mesh("head.obj")`` gives Warp-ready arrays: positions [m] float32
[vertex_count, 3] and triangles int32 [face_count, 3], checked by
:func:`decafsim.geometry.validate.validate_mesh` (errors name the file and the element index).

How each format is read:

- OBJ is parsed here (geometry only: ``v`` and ``f`` lines, polygons fan-triangulated,
  negative indices resolved, ``vt`` / ``vn`` / groups / materials ignored). The vertex
  order of the file is kept exactly, so per-vertex data made for the file (landmark indices,
  a stiffness map for a FLAME export) stays valid. trimesh instead splits vertices on UV
  seams and splits the mesh per material, each part carrying every vertex.
- Every other format goes through ``trimesh.load(path, process=False)`` (vertex order as
  stored). A scene (GLB, glTF, multi-part files) is flattened with its node transforms
  (``Scene.to_mesh``); points and lines in it are dropped.

Welding: STL and some exporters store each triangle with its own three vertices, so the
surface has no connectivity. With ``weld="auto"`` exact duplicate positions are merged only
when that closes boundary edges; a mesh that is already connected keeps its indexing.
"""

from pathlib import Path

import numpy as np

from .._optional import require
from ..errors import AssetError, MeshError
from ..geometry.topology import edge_face_incidence
from ..geometry.validate import validate_mesh

__all__ = ["load_mesh", "weld_vertices", "read_obj"]

_WELD_CHOICES = ("auto", True, False)


def weld_vertices(V, F):
    """Merge vertices with bit-identical positions (no tolerance), keeping first-occurrence order.

    Args:
        V: positions, float [vertex_count, 3].
        F: triangles, int [face_count, 3].

    Returns:
        ``(V_welded, F_welded, index)``: welded positions [welded_count, 3] (same dtype as
        ``V``), triangles into them [face_count, 3] int64, and ``index`` int64
        [vertex_count] with ``V_welded[index[i]] == V[i]`` (carry per-vertex data with it).
    """
    V = np.asarray(V)
    F = np.asarray(F, dtype=np.int64)
    key = np.ascontiguousarray(V + 0.0)  # -0.0 and 0.0 are the same position
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    order = np.argsort(first, kind="stable")  # welded vertices in order of first occurrence
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    index = rank[inverse]
    return V[first[order]], index[F], index


def _boundary_edge_count(F) -> int:
    if len(F) == 0:
        return 0
    return int(np.count_nonzero(edge_face_incidence(F)[2] == 1))


def read_obj(path):
    """Read the geometry of a Wavefront OBJ file, keeping its vertex order.

    Args:
        path: ``.obj`` file path.

    Returns:
        ``(V, F)``: positions as stored, float64 [vertex_count, 3], and triangles int64
        [face_count, 3] (0-based; polygons fan-triangulated from their first corner).

    Raises:
        AssetError: the file cannot be read, is binary, or has a malformed ``v`` / ``f`` line
            (the message names the file and line).
        MeshError: a face has fewer than 3 corners or references a vertex that does not exist
            (the message names the file, line and face index).
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise AssetError(f"{path}: cannot read the mesh file ({exc}). Check the path and permissions.") from exc
    if b"\x00" in raw:
        raise AssetError(f"{path}: not a text OBJ file (it contains binary data). Re-export it as OBJ, "
                         f"or give the file its real suffix (.ply, .stl, .glb, ...).")
    text = raw.decode("utf-8", errors="replace").replace("\\\r\n", " ").replace("\\\n", " ")
    vertices = []
    corners = []  # per face: list of 0-based (possibly unresolved) indices
    face_lines = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.startswith(("v ", "v\t", "f ", "f\t")):
            continue
        tokens = line.split()
        try:
            if tokens[0] == "v":
                if len(tokens) < 4:
                    raise ValueError(f"{len(tokens) - 1} coordinate(s), expected 3")
                vertices.append((float(tokens[1]), float(tokens[2]), float(tokens[3])))
            else:
                face = []
                for tok in tokens[1:]:
                    i = int(tok.split("/", 1)[0])
                    # 1-based; negative = relative to the vertices read so far; 0 is invalid (-> -1)
                    face.append(len(vertices) + i if i < 0 else i - 1)
                corners.append(face)
                face_lines.append(lineno)
        except ValueError as exc:
            raise AssetError(f"{path}: line {lineno} ({line.strip()[:60]!r}) cannot be parsed: {exc}. "
                             f"The OBJ file is corrupt; re-export it.") from exc
    V = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    triangles, tri_lines = [], []
    for face, lineno in zip(corners, face_lines):
        if len(face) < 3:
            raise MeshError(f"{path}: line {lineno}: face {len(triangles)} has {len(face)} corner(s); a face needs "
                            f"at least 3. Remove the line or re-export the mesh.")
        for k in range(1, len(face) - 1):
            triangles.append((face[0], face[k], face[k + 1]))
            tri_lines.append(lineno)
    F = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    bad = np.flatnonzero(((F < 0) | (F >= len(V))).any(axis=1))
    if len(bad):
        f0 = int(bad[0])
        raise MeshError(
            f"{path}: line {tri_lines[f0]}: face {f0} references vertex {(F[f0] + 1).tolist()} (1-based), but the "
            f"file has {len(V)} vertices ({len(bad)} such face(s)). The OBJ file is truncated or corrupt; "
            f"re-export it."
        )
    return V, F


def _read_with_trimesh(path: Path):
    trimesh = require("trimesh")
    suffix = path.suffix.lower().lstrip(".")
    formats = trimesh.available_formats()
    if suffix not in formats:
        raise AssetError(f"{path}: unknown mesh file type '.{suffix}'. Use OBJ, PLY, STL, OFF or GLB "
                         f"(trimesh reads: {', '.join(sorted(formats))}).")
    try:
        loaded = trimesh.load(str(path), process=False)
    except Exception as exc:  # trimesh raises anything from KeyError to struct.error on a bad file
        raise AssetError(f"{path}: cannot read the mesh ({type(exc).__name__}: {exc}). The file is corrupt "
                         f"or not a {suffix.upper()} file; re-export it.") from exc
    if isinstance(loaded, trimesh.Scene):
        meshes = [g for g in loaded.geometry.values() if isinstance(g, trimesh.Trimesh) and len(g.faces)]
        if not meshes:
            raise MeshError(f"{path}: the file holds no triangles ({len(loaded.geometry)} geometry item(s), none "
                            f"a triangle mesh). Export the surface as a mesh, not points or curves.")
        try:
            loaded = loaded.to_mesh()  # applies each node's transform, drops points and paths
        except Exception as exc:
            raise AssetError(f"{path}: cannot flatten the scene into one mesh ({type(exc).__name__}: {exc}). "
                             f"Export the head as a single mesh.") from exc
    if not isinstance(loaded, trimesh.Trimesh):
        raise MeshError(f"{path}: the file holds a {type(loaded).__name__} with no triangles. Export the surface "
                        f"as a mesh, not points or curves.")
    return np.asarray(loaded.vertices, dtype=np.float64), np.asarray(loaded.faces, dtype=np.int64)


def load_mesh(path, *, weld="auto", scale: float = 1.0, require_closed: bool = False):
    """Load a triangle mesh file as validated float32 / int32 arrays.

    Args:
        path: mesh file (``.obj``, ``.ply``, ``.stl``, ``.off``, ``.glb``, ``.gltf`` or any
            other format trimesh reads). Positions are expected in metres in decafsim's frame
            (Y up, face along +Z); use ``scale`` for other units.
        weld: ``"auto"`` merges bit-identical vertex positions only when that closes boundary
            edges (STL, triangle soups); ``True`` always merges them; ``False`` never does, so
            vertex ``i`` is always vertex ``i`` of the file.
        scale: factor applied to the positions, e.g. ``0.001`` for a file in millimetres.
        require_closed: also require a closed surface (no boundary edges).

    Returns:
        ``(V, F)``: positions [m] float32 [vertex_count, 3] and triangles int32
        [face_count, 3], C-contiguous.

    Raises:
        AssetError: the file is missing, of an unknown type, or cannot be parsed.
        MeshError: the mesh is empty, has non-finite positions, out-of-range or degenerate
            faces, non-manifold edges, inconsistent winding, or (``require_closed``) holes;
            or ``weld`` / ``scale`` is invalid. Messages name the file and the element index.
    """
    if not any(weld is c for c in _WELD_CHOICES):
        raise MeshError(f"load_mesh: weld={weld!r}; use 'auto', True or False.")
    if not (isinstance(scale, (int, float, np.floating, np.integer)) and np.isfinite(scale) and scale > 0):
        raise MeshError(f"load_mesh: scale={scale!r} must be a positive finite number (0.001 for millimetres).")
    path = Path(path)
    if not path.is_file():
        raise AssetError(f"{path}: mesh file not found. Check the path"
                         f"{' (it is a directory)' if path.is_dir() else ''}.")
    if path.suffix.lower() == ".obj":
        V, F = read_obj(path)
    else:
        V, F = _read_with_trimesh(path)
    if scale != 1.0:
        V = V * float(scale)
    in_range = F.size > 0 and F.min() >= 0 and F.max() < len(V)
    if weld is not False and in_range:
        Vw, Fw, _ = weld_vertices(V, F)
        if len(Vw) < len(V) and (weld is True or _boundary_edge_count(Fw) < _boundary_edge_count(F)):
            V, F = Vw, Fw
    return validate_mesh(V, F, name=str(path), require_closed=require_closed)
