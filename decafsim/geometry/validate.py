"""Validation of user meshes and arrays, with errors that say what, where and what to do.

Every check is vectorised NumPy (plus one libigl call for the skull-in-skin test), so it
runs on a 5k-vertex head in milliseconds. Each function raises a subclass of
:class:`decafsim.DecafsimError`:

- :func:`validate_array`: shape and dtype of any array (:class:`ShapeError` by default).
- :func:`validate_mesh`: empty, wrong shape/dtype, non-finite vertices, face indices out
  of range, degenerate faces, non-manifold edges, open boundaries, inconsistent winding
  (:class:`MeshError` / :class:`ShapeError`).
- :func:`validate_skull_inside`: every skull vertex strictly inside the skin
  (:class:`MeshError`).
- :func:`validate_stiffness`: a per-vertex stiffness map in [0, 1] (:class:`StiffnessError`).
"""

import numpy as np

from .._optional import require
from ..errors import MeshError, ShapeError, StiffnessError
from .topology import edge_face_incidence

__all__ = [
    "validate_array",
    "validate_mesh",
    "validate_skull_inside",
    "validate_stiffness",
    "DEGENERATE_AREA",
]

#: Faces with an area below this [m^2] are degenerate (a 1.4e-7 m = 0.14 um square).
DEGENERATE_AREA = 1e-14

_KIND_NAMES = {"f": "floating point", "i": "signed integer", "u": "unsigned integer", "b": "boolean"}
_LIST_MAX = 5  # how many offending indices a message lists


def _head(indices) -> str:
    """The first few indices of an offending set, as text ("3, 7, 12 and 40 more")."""
    indices = [int(i) for i in np.asarray(indices).reshape(-1)]
    text = ", ".join(str(i) for i in indices[:_LIST_MAX])
    if len(indices) > _LIST_MAX:
        text += f" and {len(indices) - _LIST_MAX} more"
    return text


def validate_array(arr, *, name: str, shape: tuple, dtype_kind: str, finite: bool = False,
                   error: type = ShapeError) -> np.ndarray:
    """Check an array's shape and dtype kind; return it as a NumPy array (not copied).

    Args:
        arr: array-like to check.
        name: what the array is, for the message (e.g. ``"head.obj: vertices"``).
        shape: expected shape; ``None`` entries match any length, e.g. ``(None, 3)``.
        dtype_kind: accepted NumPy dtype kinds, e.g. ``"f"`` (float), ``"iu"`` (integer),
            ``"fiu"`` (any real number).
        finite: also require every value to be finite (no NaN or inf).
        error: the error class to raise (a :class:`DecafsimError` subclass).

    Returns:
        ``np.asarray(arr)``.

    Raises:
        ShapeError: (or ``error``) wrong number of dimensions, wrong length, wrong dtype
            kind, or (with ``finite``) a non-finite value; the message names the first
            offending index.
    """
    a = np.asarray(arr)
    expected = "[" + ", ".join("any" if s is None else str(s) for s in shape) + "]"
    if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape)):
        raise error(
            f"{name}: shape {list(a.shape)} does not match the expected shape {expected}. "
            f"Pass an array of shape {expected}."
        )
    if a.dtype.kind not in dtype_kind:
        kinds = " or ".join(_KIND_NAMES.get(k, k) for k in dtype_kind)
        raise error(
            f"{name}: dtype {a.dtype} is not {kinds}. Convert it, e.g. with "
            f"`np.asarray(x, dtype=np.{'float32' if 'f' in dtype_kind else 'int32'})`."
        )
    if finite and a.dtype.kind == "f":
        bad = ~np.isfinite(a)
        if bad.any():
            where = np.argwhere(bad)
            raise error(
                f"{name}: {int(bad.sum())} non-finite value(s) (NaN or inf), first at index "
                f"{tuple(int(i) for i in where[0])}. Replace or remove them before use."
            )
    return a


def validate_mesh(V, F, *, name: str = "mesh", require_closed: bool = True):
    """Check a triangle mesh and return it as Warp-ready float32 / int32 arrays.

    Checks, in order: shapes and dtypes, empty mesh, non-finite vertices, face indices out
    of range, degenerate faces (a repeated vertex index or area < :data:`DEGENERATE_AREA`),
    non-manifold edges (used by more than two faces), open boundary edges (used by one
    face; only with ``require_closed``) and inconsistent winding (a directed edge used
    twice, so two neighbours disagree on the orientation).

    Args:
        V: vertex positions [m], shape [vertex_count, 3], float.
        F: triangles, shape [face_count, 3], integer indices into ``V``.
        name: the mesh's name or file, used in messages.
        require_closed: also require a closed (watertight) surface.

    Returns:
        ``(V, F)``: float32 [vertex_count, 3] and int32 [face_count, 3], C-contiguous.

    Raises:
        ShapeError: ``V`` or ``F`` has the wrong shape or dtype.
        MeshError: the mesh is empty, non-finite, has out-of-range indices, degenerate faces,
            non-manifold edges, open boundaries (``require_closed``) or inconsistent winding.
            The message names the offending vertex, face or edge indices.
    """
    V = np.asarray(V)
    F = np.asarray(F)
    if V.size == 0 or F.size == 0:
        counts = f"{V.shape[0] if V.ndim else 0} vertices, {F.shape[0] if F.ndim else 0} faces"
        raise MeshError(
            f"{name}: the mesh is empty ({counts}). "
            f"Check that the file holds triangles, not only points or lines."
        )
    validate_array(V, name=f"{name}: vertices V", shape=(None, 3), dtype_kind="f")
    validate_array(F, name=f"{name}: faces F", shape=(None, 3), dtype_kind="iu")

    bad_v = ~np.isfinite(V).all(axis=1)
    if bad_v.any():
        idx = np.flatnonzero(bad_v)
        raise MeshError(
            f"{name}: {len(idx)} vertex position(s) are NaN or inf (vertex index {_head(idx)}). "
            f"Fix or remove these vertices before use."
        )
    n = len(V)
    bad_f = ((F < 0) | (F >= n)).any(axis=1)
    if bad_f.any():
        idx = np.flatnonzero(bad_f)
        f0 = int(idx[0])
        raise MeshError(
            f"{name}: {len(idx)} face(s) index a vertex that does not exist (face index "
            f"{_head(idx)}; face {f0} = {F[f0].tolist()}, valid indices 0..{n - 1}). "
            f"Re-export the mesh or fix its face list (0-based indices)."
        )
    with np.errstate(over="ignore"):
        V32 = np.ascontiguousarray(V, dtype=np.float32)
    if not np.isfinite(V32).all():
        idx = np.flatnonzero(~np.isfinite(V32).all(axis=1))
        raise MeshError(
            f"{name}: vertex index {_head(idx)} overflow float32 (|x| > 3.4e38). "
            f"Check the units: decafsim expects metres."
        )
    F64 = F.astype(np.int64)

    repeated = (F64[:, 0] == F64[:, 1]) | (F64[:, 1] == F64[:, 2]) | (F64[:, 2] == F64[:, 0])
    Vd = V.astype(np.float64)
    area = 0.5 * np.linalg.norm(
        np.cross(Vd[F64[:, 1]] - Vd[F64[:, 0]], Vd[F64[:, 2]] - Vd[F64[:, 0]]), axis=1
    )
    degenerate = repeated | (area < DEGENERATE_AREA)
    if degenerate.any():
        idx = np.flatnonzero(degenerate)
        f0 = int(idx[0])
        why = "repeats a vertex" if repeated[f0] else f"has area {area[f0]:.3g} m^2 < {DEGENERATE_AREA:g} m^2"
        raise MeshError(
            f"{name}: {len(idx)} degenerate face(s) (face index {_head(idx)}; face {f0} = "
            f"{F64[f0].tolist()} {why}). Remove them or weld/remesh the mesh "
            f"(e.g. trimesh `update_faces(nondegenerate_faces())`)."
        )

    edges, inverse, counts = edge_face_incidence(F64)
    face_of_half = np.repeat(np.arange(len(F64)), 3)
    nonmanifold = np.flatnonzero(counts > 2)
    if len(nonmanifold):
        e0 = int(nonmanifold[0])
        faces = face_of_half[inverse == e0]
        raise MeshError(
            f"{name}: {len(nonmanifold)} non-manifold edge(s) used by more than two faces; edge "
            f"({edges[e0, 0]}, {edges[e0, 1]}) is used by faces {_head(faces)}. Split the mesh "
            f"into manifold parts or remesh it."
        )
    if require_closed:
        boundary = np.flatnonzero(counts == 1)
        if len(boundary):
            e0 = int(boundary[0])
            face = int(face_of_half[inverse == e0][0])
            raise MeshError(
                f"{name}: the surface is not closed: {len(boundary)} boundary edge(s), first edge "
                f"({edges[e0, 0]}, {edges[e0, 1]}) of face {face}. Close the holes (e.g. trimesh "
                f"`fill_holes()`), weld duplicate vertices (load_mesh(..., weld=True)), or pass "
                f"require_closed=False where an open surface is allowed."
            )
    # a consistently wound manifold traverses each interior edge once in each direction
    half = np.stack([F64, np.roll(F64, -1, axis=1)], axis=2).reshape(-1, 2)
    key = half[:, 0] * n + half[:, 1]
    uniq, first, hcount = np.unique(key, return_index=True, return_counts=True)
    twice = np.flatnonzero(hcount > 1)
    if len(twice):
        k0 = uniq[twice[0]]
        faces = face_of_half[key == k0]
        a, b = divmod(int(k0), n)
        raise MeshError(
            f"{name}: inconsistent winding: {len(twice)} edge(s) are traversed twice in the same "
            f"direction; edge {a}->{b} in faces {_head(faces)}. Flip one of the faces or re-orient "
            f"the mesh (e.g. trimesh `fix_normals()` or igl.bfs_orient)."
        )
    return V32, np.ascontiguousarray(F64, dtype=np.int32)


def validate_skull_inside(skin_V, skin_F, skull_V, skull_F, *, name: str = "head",
                          clearance: float = 0.0) -> np.ndarray:
    """Check that every skull vertex lies strictly inside the closed skin surface.

    The sign comes from libigl's generalized winding number (robust to small holes), the
    distance from the closest point on the skin.

    Args:
        skin_V: skin vertex positions [m], shape [skin_vertex_count, 3].
        skin_F: skin triangles, int [skin_face_count, 3].
        skull_V: skull vertex positions [m], shape [skull_vertex_count, 3].
        skull_F: skull triangles, int [skull_face_count, 3] (shape-checked only).
        name: the head's name, used in messages.
        clearance: minimum skin-skull distance [m] every skull vertex must keep.

    Returns:
        Skin-skull distance per skull vertex [m], float64 [skull_vertex_count], positive
        inside the skin.

    Raises:
        ShapeError: an array has the wrong shape or dtype.
        MeshError: a surface is empty, has NaN / inf positions or out-of-range skin faces, or a
            skull vertex is outside, on, or closer than ``clearance`` to the skin; the message
            names the worst vertex and its signed distance in millimetres.
    """
    igl = require("igl")
    sV = validate_array(skin_V, name=f"{name}: skin vertices", shape=(None, 3), dtype_kind="f")
    sF = validate_array(skin_F, name=f"{name}: skin faces", shape=(None, 3), dtype_kind="iu")
    kV = validate_array(skull_V, name=f"{name}: skull vertices", shape=(None, 3), dtype_kind="f")
    validate_array(skull_F, name=f"{name}: skull faces", shape=(None, 3), dtype_kind="iu")
    if len(sV) == 0 or len(sF) == 0 or len(kV) == 0:
        raise MeshError(f"{name}: the skin or the skull is empty; pass both surfaces.")
    for part, P in (("skin", sV), ("skull", kV)):
        bad = np.flatnonzero(~np.isfinite(P).all(axis=1))
        if len(bad):
            raise MeshError(f"{name}: {len(bad)} {part} vertex position(s) are NaN or inf ({part} vertex index "
                            f"{_head(bad)}). Fix or remove these vertices before use.")
    if sF.min() < 0 or sF.max() >= len(sV):
        f0 = int(np.flatnonzero(((sF < 0) | (sF >= len(sV))).any(axis=1))[0])
        raise MeshError(f"{name}: skin face {f0} = {np.asarray(sF[f0]).tolist()} indexes a vertex that does not "
                        f"exist (valid 0..{len(sV) - 1}). Validate the skin with validate_mesh first.")
    S, _, _, _ = igl.signed_distance(
        np.ascontiguousarray(kV, np.float64),
        np.ascontiguousarray(sV, np.float64),
        np.ascontiguousarray(sF, np.int64),
        sign_type=igl.SIGNED_DISTANCE_TYPE_WINDING_NUMBER,
    )
    depth = -np.asarray(S)  # igl: negative inside
    bad = depth <= clearance
    if bad.any():
        worst = int(np.argmin(depth))
        where = "outside" if depth[worst] < 0 else "inside but too close to"
        raise MeshError(
            f"{name}: {int(bad.sum())} skull vertex/vertices are not strictly inside the skin "
            f"(clearance {clearance * 1e3:.3g} mm); the worst, skull vertex {worst}, is {where} the "
            f"skin at signed depth {depth[worst] * 1e3:.3f} mm (positive = inside). Shrink or move "
            f"the skull, or check that both meshes use the same units (metres) and frame."
        )
    return depth


def validate_stiffness(stiffness, vertex_count: int, *, name: str = "stiffness") -> np.ndarray:
    """Check a per-vertex stiffness map (paper Sec. 4.2) and return it as float32.

    Args:
        stiffness: normalised stiffness per vertex, shape [vertex_count], values in [0, 1].
        vertex_count: the number of vertices of the mesh it belongs to.
        name: the map's name or file, used in messages.

    Returns:
        float32 [vertex_count], C-contiguous.

    Raises:
        StiffnessError: wrong shape or dtype, a non-finite value, or a value outside [0, 1];
            the message names the first offending vertex index and value.
    """
    s = validate_array(stiffness, name=name, shape=(vertex_count,), dtype_kind="fiu",
                       finite=True, error=StiffnessError)
    out = (s < 0) | (s > 1)
    if out.any():
        idx = np.flatnonzero(out)
        i0 = int(idx[0])
        raise StiffnessError(
            f"{name}: {len(idx)} value(s) outside [0, 1] (vertex index {_head(idx)}; vertex {i0} "
            f"= {float(s[i0]):.6g}, range of the map [{float(s.min()):.6g}, {float(s.max()):.6g}]). "
            f"Normalise the map to [0, 1], e.g. (s - s.min()) / (s.max() - s.min())."
        )
    return np.ascontiguousarray(s, dtype=np.float32)
