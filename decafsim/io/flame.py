"""Load a FLAME head model (``generic_model.pkl`` of FLAME 2020 / 2023, or an ``.npz`` export).

FLAME (Li et al., SIGGRAPH Asia 2017) is distributed as a Python 2 pickle with chumpy
arrays and a scipy sparse ``J_regressor``; :mod:`decafsim.io._pickle` reads it without
chumpy (or scipy) installed and without running code from the file.

What is kept: ``v_template``, ``f``, the first ``shape_count`` identity and the first
``expression_count`` expression blendshapes of ``shapedirs`` (identity components come
first, ``identity_basis_count`` = 300 of them in FLAME 2020 / 2023, then 100 expression
components), the 5 joints ``J_regressor @ v_template`` (0 root / global, 1 neck, 2 jaw,
3 left eye, 4 right eye), ``kintree_table`` parents and the skinning ``weights``.
What is dropped: ``posedirs`` (the pose-corrective blendshapes), which
:class:`~decafsim.assets.head_model.HeadModel` does not use; :func:`read_flame` still
returns them. FLAME is in metres with Y up and the face looking along +Z, decafsim's frame.
"""

import operator
from pathlib import Path

import numpy as np

from ..assets.head_model import HeadModel
from ..errors import AssetError
from ..geometry.validate import validate_mesh
from ._pickle import ChumpyStub, SparseStub, load_pickle, to_numpy

__all__ = [
    "read_flame",
    "load_flame",
    "read_model_file",
    "model_array",
    "parents_from_kintree",
    "check_faces",
    "FLAME_JAW_JOINT",
    "FLAME_JOINT_NAMES",
]

#: Index of the jaw joint in FLAME's kinematic tree.
FLAME_JAW_JOINT = 2
#: FLAME's joints in order.
FLAME_JOINT_NAMES = ("root", "neck", "jaw", "left_eye", "right_eye")

_REQUIRED = ("v_template", "f", "shapedirs", "J_regressor", "weights", "kintree_table")


def read_model_file(path, *, required, kind: str) -> dict:
    """Read a model ``.pkl`` (restricted unpickler) or ``.npz`` into a dict of NumPy arrays.

    Args:
        path: file path.
        required: keys the file must contain.
        kind: the model's name for messages ("FLAME", "MANO").

    Raises:
        AssetError: missing file, unknown suffix, unreadable content or a missing key.
    """
    path = Path(path)
    if not path.is_file():
        raise AssetError(f"{path}: {kind} model file not found. Check the path (FLAME: generic_model.pkl; "
                         f"MANO: MANO_RIGHT.pkl / MANO_LEFT.pkl).")
    suffix = path.suffix.lower()
    if suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except Exception as exc:
            raise AssetError(f"{path}: not a readable .npz ({type(exc).__name__}: {exc}). Re-export it with "
                             f"np.savez (no object arrays).") from exc
    elif suffix in (".pkl", ".pickle"):
        data = load_pickle(path)
    else:
        raise AssetError(f"{path}: unknown {kind} file type '{suffix}'; expected .pkl or .npz.")
    missing = [k for k in required if k not in data]
    if missing:
        raise AssetError(f"{path}: the {kind} file lacks the key(s) {missing} (it has {sorted(data)}). "
                         f"Is it a {kind} model file?")
    for key in required:
        value = data[key]
        if isinstance(value, (ChumpyStub, SparseStub)):
            try:
                value.to_numpy()
            except AssetError as exc:
                raise AssetError(f"{path}: key '{key}': {exc}") from exc
        data[key] = np.asarray(to_numpy(value))
    return data


def model_array(data, key, shape, *, path, kind, dtype_kind="fiu"):
    """``data[key]`` checked against ``shape`` (``None`` = any) and dtype kind; AssetError if not."""
    a = np.asarray(data[key])
    if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape)):
        want = "[" + ", ".join("n" if s is None else str(s) for s in shape) + "]"
        raise AssetError(f"{path}: {kind} key '{key}' has shape {list(a.shape)}, expected {want}. "
                         f"The file is not a {kind} model or is corrupt.")
    if a.dtype.kind not in dtype_kind:
        raise AssetError(f"{path}: {kind} key '{key}' has dtype {a.dtype}, expected numbers.")
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        first = tuple(int(i) for i in np.argwhere(~np.isfinite(a))[0])
        raise AssetError(f"{path}: {kind} key '{key}' has non-finite values (first at index {first}). "
                         f"Download the model again.")
    return a


def parents_from_kintree(kintree, *, path, kind) -> np.ndarray:
    """Parent index per joint from a ``kintree_table`` [2, joint_count]; the root's parent -> -1."""
    kt = np.asarray(kintree).astype(np.int64)
    parents = kt[0].copy()
    order = kt[1]
    if not np.array_equal(order, np.arange(kt.shape[1])):
        raise AssetError(f"{path}: {kind} kintree_table row 1 is {order.tolist()}, expected joints 0..{kt.shape[1] - 1} "
                         f"in order.")
    root = (parents < 0) | (parents >= kt.shape[1])  # FLAME stores the root's parent as 2**32 - 1
    parents[root] = -1
    if root.sum() != 1 or not root[0] or np.any(parents[1:] >= np.arange(1, len(parents))):
        raise AssetError(f"{path}: {kind} kintree_table parents {kt[0].tolist()} are not a tree rooted at joint 0 "
                         f"with parents before children.")
    return parents.astype(np.int32)


def check_faces(F, vertex_count, *, path, kind) -> np.ndarray:
    """Faces as int32, with every index in range (AssetError naming the face if not)."""
    F = np.asarray(F).astype(np.int64)
    bad = np.flatnonzero(((F < 0) | (F >= vertex_count)).any(axis=1))
    if len(bad):
        raise AssetError(f"{path}: {kind} face {int(bad[0])} = {F[bad[0]].tolist()} indexes beyond the "
                         f"{vertex_count} vertices ({len(bad)} such faces). The file is corrupt.")
    return F.astype(np.int32)


def read_flame(path) -> dict:
    """Read a FLAME model file into a dict of NumPy arrays, without chumpy.

    Args:
        path: ``generic_model.pkl`` (FLAME 2020 / 2023, Python 2 pickle) or an ``.npz``
            export with the same keys.

    Returns:
        The file's keys; ``v_template`` [n, 3], ``f`` [m, 3], ``shapedirs`` [n, 3, k],
        ``posedirs``, ``J_regressor`` (dense) [5, n], ``weights`` [n, 5],
        ``kintree_table`` [2, 5] as NumPy arrays.

    Raises:
        AssetError: missing, unreadable or malformed file, or a refused pickle global.
    """
    return read_model_file(path, required=_REQUIRED, kind="FLAME")


def _count(value, name) -> int:
    try:
        n = operator.index(value)
    except TypeError:
        raise AssetError(f"load_flame: {name}={value!r} must be an integer >= 0.") from None
    if n < 0:
        raise AssetError(f"load_flame: {name}={n} must be >= 0.")
    return n


def load_flame(path, *, shape_count: int = 10, expression_count: int = 10,
               identity_basis_count: int = 300) -> HeadModel:
    """Load a FLAME model file as a :class:`~decafsim.assets.head_model.HeadModel`.

    The result is the same kind of object as the embedded default head's model, so fitting
    and simulation code treat both alike. The mesh is checked with
    :func:`decafsim.geometry.validate.validate_mesh` (FLAME is open at the neck and eyes, so
    boundaries are allowed).

    Args:
        path: ``generic_model.pkl`` or an ``.npz`` export (keys v_template, f, shapedirs,
            J_regressor, weights, kintree_table, usually posedirs; optionally ``exprdirs``,
            in which case ``shapedirs`` holds identity components only).
        shape_count: identity components kept (at most ``identity_basis_count``).
        expression_count: expression components kept (0 for none).
        identity_basis_count: where the expression components start in ``shapedirs``
            (300 in FLAME 2020 / 2023).

    Returns:
        HeadModel with ``v_template`` [m] float32 [n, 3], ``faces`` int32 [m, 3],
        ``shapedirs`` [m] [n, 3, shape_count], ``exprdirs`` [m] [n, 3, expression_count],
        5 ``joints`` [m] (``J_regressor @ v_template``), ``parents`` from ``kintree_table``,
        ``weights`` [n, 5], ``jaw_joint`` = 2 and ``source`` = the path.

    Raises:
        AssetError: the file is missing, unreadable or malformed (wrong keys, shapes, dtypes,
            non-finite values, skinning weights that do not sum to 1, a kinematic tree that
            is not FLAME's), or holds fewer components than asked for; or a count is negative.
        MeshError: the FLAME mesh has out-of-range, degenerate or non-manifold faces or
            inconsistent winding (the message names the file and the face).
    """
    shape_count = _count(shape_count, "shape_count")
    expression_count = _count(expression_count, "expression_count")
    identity_basis_count = _count(identity_basis_count, "identity_basis_count")
    data = read_flame(path)
    kind = "FLAME"
    V = model_array(data, "v_template", (None, 3), path=path, kind=kind).astype(np.float64)
    n = len(V)
    F = model_array(data, "f", (None, 3), path=path, kind=kind, dtype_kind="iu")
    _, F = validate_mesh(V, F, name=f"{path} (FLAME f)", require_closed=False)
    dirs = model_array(data, "shapedirs", (n, 3, None), path=path, kind=kind)
    J_reg = model_array(data, "J_regressor", (None, n), path=path, kind=kind).astype(np.float64)
    joint_count = len(J_reg)
    if joint_count <= FLAME_JAW_JOINT:
        raise AssetError(f"{path}: FLAME J_regressor has {joint_count} joint(s); FLAME has 5 (jaw = joint 2).")
    W = model_array(data, "weights", (n, joint_count), path=path, kind=kind).astype(np.float64)
    row = W.sum(axis=1)
    bad = np.flatnonzero((np.abs(row - 1.0) > 1e-3) | (W < -1e-6).any(axis=1))
    if len(bad):
        v0 = int(bad[0])
        raise AssetError(f"{path}: FLAME skinning weights of vertex {v0} sum to {row[v0]:.6g} (min "
                         f"{W[v0].min():.3g}); each row must be >= 0 and sum to 1 ({len(bad)} such vertices). "
                         f"The file is corrupt; download the model again.")
    parents = parents_from_kintree(model_array(data, "kintree_table", (2, joint_count), path=path, kind=kind,
                                               dtype_kind="iu"), path=path, kind=kind)
    if "exprdirs" in data:
        identity = dirs
        expression = model_array(data, "exprdirs", (n, 3, None), path=path, kind=kind)
    else:
        identity = dirs[:, :, :identity_basis_count]
        expression = dirs[:, :, identity_basis_count:]
    if shape_count > identity.shape[2] or expression_count > expression.shape[2]:
        raise AssetError(
            f"{path}: asked for {shape_count} identity and {expression_count} expression components, the file has "
            f"{identity.shape[2]} and {expression.shape[2]} (shapedirs {list(dirs.shape)}, identity components "
            f"first, {identity_basis_count} of them). Ask for fewer, or set identity_basis_count."
        )
    return HeadModel(
        v_template=V,
        faces=F,
        shapedirs=identity[:, :, :shape_count],
        exprdirs=expression[:, :, :expression_count],
        joints=J_reg @ V,
        parents=parents,
        weights=W,
        jaw_joint=FLAME_JAW_JOINT,
        source=str(path),
    )
