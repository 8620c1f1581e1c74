"""Load a user head (skin, and optionally a skull) as a :class:`~decafsim.assets.head.HeadAsset`.

``head = load_head("skin.obj", "skull.ply")`` or ``load_head("generic_model.pkl", "skull.obj")``.

The skin is any mesh file :func:`~decafsim.io.mesh.load_mesh` reads, or a FLAME model
(``.pkl`` / ``.npz``, read by :func:`~decafsim.io.flame.load_flame`), whose template mesh
becomes the skin and whose :class:`~decafsim.assets.head_model.HeadModel` the head's model.
A plain mesh gets a rigid model: one root joint at the mesh centroid and a jaw joint that
drives no vertex (no blendshapes), so posing it only moves it rigidly.

What comes from the embedded default head: the default skin is aligned onto the user's skin
by a similarity transform (landmark fit when both heads have iBUG-68 landmarks, else scaled
ICP; :func:`decafsim.stiffness.align_similarity`), and then

- ``regions`` (bool masks, e.g. ``"neck"``, the pinned part in a simulation): each user
  vertex takes the label of its nearest aligned default vertex;
- ``named_points`` (vertex indices, e.g. hand targets): the user vertex nearest to each
  aligned default point;
- ``landmarks``, when none are given: the same nearest-vertex transfer of the default's
  iBUG-68 landmarks (approximate; pass the skin's own for fitting work);
- **no skull given**: the default skull, moved by the same similarity. It must lie strictly
  inside the user's skin (:func:`decafsim.geometry.validate.validate_skull_inside`); if it does not,
  :class:`AssetError` says where it pokes out and asks for a skull file. A transferred skull
  is an approximation: for stiffness work on a specific subject, pass its skull.
"""

from pathlib import Path

import numpy as np

from .._optional import require
from ..errors import AssetError, MeshError
from ..geometry.validate import validate_array, validate_mesh, validate_skull_inside

__all__ = ["load_head", "LANDMARK_COUNT"]

#: iBUG-68 facial landmarks.
LANDMARK_COUNT = 68

_FLAME_SUFFIXES = (".pkl", ".pickle", ".npz")


def _rigid_model(V, F, source):
    from ..assets.head_model import HeadModel

    n = len(V)
    center = V.astype(np.float64).mean(axis=0)
    weights = np.zeros((n, 2), np.float32)
    weights[:, 0] = 1.0  # everything follows the root; the jaw joint drives nothing
    return HeadModel(
        v_template=V,
        faces=F,
        shapedirs=np.zeros((n, 3, 0), np.float32),
        exprdirs=np.zeros((n, 3, 0), np.float32),
        joints=np.stack([center, center]),
        parents=np.array([-1, 0], np.int32),
        weights=weights,
        jaw_joint=1,
        source=source,
    )


def _read_landmarks(landmarks, vertex_count, name):
    """Landmarks as int32 [68] vertex indices: an array, or a .npy / .txt / .csv file of them."""
    source = name
    if isinstance(landmarks, (str, Path)):
        path = Path(landmarks)
        source = str(path)
        if not path.is_file():
            raise AssetError(f"{path}: landmark file not found. Pass 68 vertex indices or a .npy / .txt file of them.")
        try:
            if path.suffix.lower() == ".npy":
                landmarks = np.load(path, allow_pickle=False)
            else:
                landmarks = np.loadtxt(path, delimiter="," if path.suffix.lower() == ".csv" else None)
        except Exception as exc:
            raise AssetError(f"{path}: cannot read the landmark file ({type(exc).__name__}: {exc}). Store 68 "
                             f"integer vertex indices, one per line or as a .npy.") from exc
    lm = np.asarray(landmarks)
    if lm.dtype.kind == "f" and np.isfinite(lm).all() and np.array_equal(lm, np.round(lm)):
        lm = lm.astype(np.int64)  # text files load as floats
    lm = validate_array(lm.reshape(-1) if lm.ndim == 2 and 1 in lm.shape else lm,
                        name=f"{source}: landmarks", shape=(LANDMARK_COUNT,), dtype_kind="iu")
    bad = np.flatnonzero((lm < 0) | (lm >= vertex_count))
    if len(bad):
        i0 = int(bad[0])
        raise AssetError(f"{source}: landmark {i0} is vertex {int(lm[i0])}, outside the skin's 0..{vertex_count - 1} "
                         f"({len(bad)} such landmark(s)). The landmarks belong to another mesh.")
    return lm.astype(np.int32)


def _align_default(default, V, landmarks):
    """Similarity (scale, R, t) taking the default skin onto ``V``, and the aligned default skin."""
    from ..stiffness import align_similarity

    kwargs = {}
    if len(landmarks) and len(default.landmarks) == LANDMARK_COUNT:
        kwargs = {"source_landmarks": default.landmarks, "target_landmarks": landmarks, "refine": True}
    (scale, R, t), _rms = align_similarity(default.V, V, **kwargs)
    moved = scale * default.V.astype(np.float64) @ R.T + t
    return scale, R, t, moved


def load_head(skin, skull=None, *, landmarks=None, scale: float = 1.0, shape_count: int = 10,
              expression_count: int = 10):
    """Load a user's head: skin mesh or FLAME model, skull mesh, landmarks.

    Args:
        skin: skin mesh file (OBJ, PLY, STL, OFF, GLB, ...) or a FLAME model
            (``generic_model.pkl`` / ``.npz``). Metres, FLAME frame (Y up, face along +Z).
        skull: skull mesh file, strictly inside the skin; ``None`` transfers the default
            skull (see the module docstring).
        landmarks: iBUG-68 landmarks of the skin as vertex indices: int [68], or a ``.npy`` /
            ``.txt`` / ``.csv`` file of them; ``None`` transfers the default head's (approximate).
            Given landmarks also drive the alignment of the default head (regions, skull).
        scale: factor applied to mesh files' positions (``0.001`` for millimetres); a FLAME
            model is already in metres and is not scaled.
        shape_count, expression_count: identity / expression components kept of a FLAME model
            (:func:`~decafsim.io.flame.load_flame`); ignored for a mesh file.

    Returns:
        HeadAsset with ``V`` [m] float32 [n, 3], ``F`` int32 [f, 3], ``skull_V`` [m] float32
        [k, 3], ``skull_F`` int32 [g, 3], ``landmarks`` int32 [68],
        ``named_points`` {name: vertex index}, ``regions`` {name: bool [n]}, ``model``
        (HeadModel) and ``source`` (the file names).

    Raises:
        AssetError: a file is missing or unreadable, the landmarks are malformed, or no skull
            was given and the default skull does not fit inside the skin.
        MeshError: a mesh is broken (empty, NaN, bad faces, ...) or the skull is not strictly
            inside the skin (the message names the worst skull vertex and its depth).
    """
    from ..assets.head import HeadAsset, default_head
    from .mesh import load_mesh

    skin_path = Path(skin)
    if skin_path.suffix.lower() in _FLAME_SUFFIXES:
        from .flame import load_flame

        model = load_flame(skin_path, shape_count=shape_count, expression_count=expression_count)
        V, F = validate_mesh(model.v_template, model.faces, name=str(skin_path), require_closed=False)
    else:
        V, F = load_mesh(skin_path, scale=scale)
        model = _rigid_model(V, F, str(skin_path))
    lm = (np.zeros(0, np.int32) if landmarks is None
          else _read_landmarks(landmarks, len(V), f"{skin_path}"))

    if skull is not None:  # read and check the user's files before the (slower) default alignment
        skull_path = Path(skull)
        skull_V, skull_F = load_mesh(skull_path, scale=scale)
        validate_skull_inside(V, F, skull_V, skull_F, name=f"{skin_path} / {skull_path}")
        source = f"{skin_path} + {skull_path}"

    default = default_head()
    s, R, t, moved = _align_default(default, V, lm)
    cKDTree = require("scipy.spatial").cKDTree
    _, nearest_default = cKDTree(moved).query(V.astype(np.float64))
    regions = {name: np.ascontiguousarray(np.asarray(mask, bool)[nearest_default])
               for name, mask in default.regions.items()}
    user_tree = cKDTree(V.astype(np.float64))
    named_points = {}
    if default.named_points:
        _, nearest_user = user_tree.query(moved[[int(i) for i in default.named_points.values()]])
        named_points = {name: int(i) for name, i in zip(default.named_points, nearest_user)}
    if not len(lm):
        lm = user_tree.query(moved[default.landmarks])[1].astype(np.int32)

    if skull is None:
        skull_V = (s * default.skull_V.astype(np.float64) @ R.T + t).astype(np.float32)
        skull_F = np.ascontiguousarray(default.skull_F, np.int32)
        skull_name = f"default skull fitted to {skin_path.name} (scale {s:.3f})"
        try:
            validate_skull_inside(V, F, skull_V, skull_F, name=f"{skin_path}: {skull_name}")
        except MeshError as exc:
            raise AssetError(
                f"{exc} No skull was given and the embedded default skull, fitted to the skin by a similarity "
                f"transform, does not fit inside it. Pass the subject's skull: load_head(skin, skull=...) "
                f"(scene files: head.skull)."
            ) from exc
        source = f"{skin_path} + {skull_name}"

    return HeadAsset(
        V=V,
        F=F,
        skull_V=skull_V,
        skull_F=skull_F,
        landmarks=lm,
        named_points=named_points,
        regions=regions,
        model=model,
        source=source,
    )
