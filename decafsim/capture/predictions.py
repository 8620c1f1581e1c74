"""The capture benchmark's files: ground truth and per-row predictions as npz, and an index.

Everything lives under the benchmark folder ``DIR`` (the ``dir`` argument of every function here):

- ``DIR/predictions/ground_truth/ep_XXXXXX.npz``, one per test episode (:data:`GROUND_TRUTH`);
- ``DIR/predictions/<row>/ep_XXXXXX.npz``, one per row and test episode (:data:`PREDICTION`);
- ``DIR/predictions/index.json``: ``{"rows", "episodes", "contact_threshold", "command", "commit",
  "preset", "device", ...}``.

Symbols in the shapes: T frames, V head vertices, Vh hand vertices, F / Fh triangles. Positions are
metres in the camera frame; ``displacement`` is metres in the canonical head frame (deformed minus
undeformed). A writer validates every array (a one-line :class:`~decafsim.errors.ShapeError` naming
the key), casts it to the dtype of the schema and writes ``*.tmp`` then renames it, so a reader never
sees half a file. A reader validates again: a scorer trusts nothing it did not check.
"""

import json
import os
import re

import numpy as np

from ..errors import DatasetError, ShapeError

__all__ = [
    "ROWS", "GROUND_TRUTH", "PREDICTION", "ground_truth_path", "prediction_path", "write_ground_truth",
    "write_prediction", "read_ground_truth", "read_prediction", "write_index", "read_index",
    "check_prediction_fits",
]

ROWS = ("ours", "ours_without_touch", "ours_without_collision", "ours_without_depth", "ours_without_refinement",
        "ours_exact_keypoints", "benchmark", "oracle", "ours_unseen_action")
"""The benchmark's rows, in table order (paper Tables 2 and 3; ``ours_unseen_action`` is Fig. 11's experiment)."""

# key -> (dtype, shape in symbols and integers, what it is)
GROUND_TRUTH = {
    "face_vertices": (np.float32, ("T", "V", 3), "deformed head vertices [m], camera frame"),
    "hand_vertices": (np.float32, ("T", "Vh", 3), "hand vertices [m], camera frame"),
    "face_contact": (np.bool_, ("T", "V"), "head vertices in contact"),
    "hand_contact": (np.bool_, ("T", "Vh"), "hand vertices in contact"),
    "displacement": (np.float32, ("T", "V", 3), "deformed - undeformed head [m], canonical head frame"),
    "face_faces": (np.int32, ("F", 3), "head triangles"),
    "hand_faces": (np.int32, ("Fh", 3), "hand triangles"),
    "frames": (np.int64, ("T",), "frame index in the episode"),
    "face_occlusion": (np.float32, ("T",), "fraction of the 68 face keypoints not visible"),
    "hand_occlusion": (np.float32, ("T",), "fraction of the 21 hand keypoints not visible"),
    "face_mask": (np.bool_, ("V",), "head vertices scored (False on the masked neck)"),
}
"""Schema of a ground-truth file: key -> (dtype, shape, meaning)."""

PREDICTION = {
    "face_vertices": (np.float32, ("T", "V", 3), "predicted deformed head vertices [m], camera frame"),
    "hand_vertices": (np.float32, ("T", "Vh", 3), "predicted hand vertices [m], camera frame"),
    "face_contact": (np.float32, ("T", "V"), "head contact probabilities in [0, 1]; all NaN: no prediction"),
    "hand_contact": (np.float32, ("T", "Vh"), "hand contact probabilities in [0, 1]; all NaN: no prediction"),
    "displacement": (np.float32, ("T", "V", 3), "predicted displacement [m], canonical head frame (zeros: none)"),
    "frames": (np.int64, ("T",), "frame index in the episode"),
    "fit_seconds": (np.float64, (), "wall time of this episode's fit [s]"),
    "network_seconds": (np.float64, (), "DefConNet + DePriNet inference time of this episode [s]"),
}
"""Schema of a prediction file: key -> (dtype, shape, meaning)."""

_ROW_RE = re.compile(r"^[a-z][a-z0-9_]*$")
_EPISODE_RE = re.compile(r"^ep_(\d{6,})$")
_INDEX_KEYS = ("rows", "episodes", "contact_threshold", "command", "commit", "preset", "device")


def _episode_name(episode_id) -> str:
    """``ep_000123`` from 123 or from ``"ep_000123"``."""
    if isinstance(episode_id, str) and _EPISODE_RE.match(episode_id):
        return episode_id
    try:
        value = int(episode_id)
    except (TypeError, ValueError):
        raise ShapeError(f"episode id {episode_id!r} must be an integer >= 0 or a name like 'ep_000123'") from None
    if value < 0 or value != episode_id:
        raise ShapeError(f"episode id {episode_id!r} must be an integer >= 0 or a name like 'ep_000123'")
    return f"ep_{value:06d}"


def _check_row(row):
    if not isinstance(row, str) or not _ROW_RE.match(row) or row == "ground_truth":
        raise ShapeError(f"row {row!r} must be a lower-case identifier other than 'ground_truth' (e.g. one of {ROWS})")
    return row


def ground_truth_path(dir, episode_id) -> str:
    """``DIR/predictions/ground_truth/ep_XXXXXX.npz``."""
    return os.path.join(os.fspath(dir), "predictions", "ground_truth", _episode_name(episode_id) + ".npz")


def prediction_path(dir, row, episode_id) -> str:
    """``DIR/predictions/<row>/ep_XXXXXX.npz``."""
    return os.path.join(os.fspath(dir), "predictions", _check_row(row), _episode_name(episode_id) + ".npz")


def _shape_text(shape, sizes):
    return "[" + ", ".join(f"{s}={sizes[s]}" if isinstance(s, str) and s in sizes else str(s) for s in shape) + "]"


def _validate(arrays, schema, where, sizes=None) -> dict:
    """Arrays of ``schema`` cast to its dtypes, shapes checked; ``sizes`` (symbol -> int) is filled in."""
    sizes = {} if sizes is None else sizes
    missing = [k for k in schema if k not in arrays]
    if missing:
        raise ShapeError(f"{where}: missing array '{missing[0]}' ({schema[missing[0]][2]}); every key of the schema is required: {sorted(schema)}")
    unknown = sorted(set(arrays) - set(schema))
    if unknown:
        raise ShapeError(f"{where}: unknown array '{unknown[0]}'; the schema's keys are {sorted(schema)}")
    out = {}
    for key, (dtype, shape, meaning) in schema.items():
        a = np.asarray(arrays[key])
        ok = a.ndim == len(shape)
        if ok:
            for dim, s in zip(a.shape, shape):
                if isinstance(s, int):
                    ok &= dim == s
                elif s in sizes:
                    ok &= dim == sizes[s]
                else:
                    sizes[s] = dim
        if not ok:
            raise ShapeError(f"{where}: '{key}' ({meaning}) must have shape {_shape_text(shape, sizes)}, got {a.shape}")
        if dtype is np.bool_ and a.dtype != np.bool_:
            if a.size and not np.isin(a, (0, 1)).all():
                raise ShapeError(f"{where}: '{key}' must be boolean (or 0/1), got values other than 0 and 1 ({a.dtype})")
        elif np.issubdtype(dtype, np.integer) and a.size and not np.issubdtype(a.dtype, np.integer):
            raise ShapeError(f"{where}: '{key}' must be an integer array, got {a.dtype}")
        elif np.issubdtype(dtype, np.floating) and a.size and not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
            raise ShapeError(f"{where}: '{key}' must be a float array, got {a.dtype}")
        out[key] = a.astype(dtype, copy=False)
    for key in ("face_vertices", "hand_vertices", "displacement", "fit_seconds", "network_seconds",
                "face_occlusion", "hand_occlusion"):
        if key in out and not np.isfinite(out[key]).all():
            raise ShapeError(f"{where}: '{key}' has non-finite values; write finite numbers")
    for key in ("face_occlusion", "hand_occlusion"):
        if key in out and ((out[key] < 0) | (out[key] > 1)).any():
            raise ShapeError(f"{where}: '{key}' must be a fraction in [0, 1]")
    for key, count in (("face_faces", "V"), ("hand_faces", "Vh")):
        if key in out and ((out[key] < 0) | (out[key] >= sizes[count])).any():
            raise ShapeError(f"{where}: '{key}' refers to vertices outside [0, {sizes[count]})")
    if "face_mask" in out and not out["face_mask"].any():
        raise ShapeError(f"{where}: 'face_mask' scores no vertex; set True on the face vertices to score")
    for key in ("face_contact", "hand_contact"):
        if key in out and out[key].dtype == np.float32:
            p = out[key]
            nan = np.isnan(p)
            if nan.any() and not nan.all():
                raise ShapeError(f"{where}: '{key}' is NaN only in part; write all NaN (no prediction) or probabilities in [0, 1]")
            if not nan.any() and ((p < 0) | (p > 1)).any():
                raise ShapeError(f"{where}: '{key}' must hold probabilities in [0, 1] (or all NaN for no prediction)")
    return out


def _write_npz(path, arrays):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def _read_npz(path, what):
    if not os.path.isfile(path):
        raise DatasetError(f"{what}: no file {path}; run `decafsim benchmark capture` to write it")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{what}: {path} is not a readable npz ({exc}); delete it and write it again") from exc


def write_ground_truth(dir, episode_id, **arrays) -> str:
    """Write one test episode's ground truth (:data:`GROUND_TRUTH`) to ``DIR/predictions/ground_truth/``.

    Returns the path. Raises :class:`~decafsim.errors.ShapeError` naming the first bad key.
    """
    where = f"ground truth {_episode_name(episode_id)}"
    return _write_npz(ground_truth_path(dir, episode_id), _validate(arrays, GROUND_TRUTH, where))


def write_prediction(dir, row, episode_id, **arrays) -> str:
    """Write one row's prediction for one test episode (:data:`PREDICTION`) to ``DIR/predictions/<row>/``.

    When the episode's ground truth is already written, the prediction must fit it (same T, V, Vh and
    frames, :func:`check_prediction_fits`). Returns the path.
    """
    where = f"prediction '{_check_row(row)}' {_episode_name(episode_id)}"
    if os.path.isfile(ground_truth_path(dir, episode_id)):  # sizes from the ground truth: the error names the bad key
        gt = read_ground_truth(dir, episode_id)
        sizes = {"T": len(gt["frames"]), "V": gt["face_vertices"].shape[1], "Vh": gt["hand_vertices"].shape[1]}
        out = _validate(arrays, PREDICTION, where + " (against its ground truth)", sizes)
        check_prediction_fits(gt, out, where)
    else:
        out = _validate(arrays, PREDICTION, where)
    return _write_npz(prediction_path(dir, row, episode_id), out)


def check_prediction_fits(ground_truth: dict, prediction: dict, where: str = "prediction"):
    """Raise :class:`~decafsim.errors.ShapeError` unless the prediction has the ground truth's frames and vertex counts."""
    for key in ("face_vertices", "hand_vertices", "face_contact", "hand_contact", "displacement", "frames"):
        if prediction[key].shape != ground_truth[key].shape:
            raise ShapeError(f"{where}: '{key}' has shape {prediction[key].shape} but the ground truth has {ground_truth[key].shape}")
    if not np.array_equal(prediction["frames"], ground_truth["frames"]):
        raise ShapeError(f"{where}: 'frames' {prediction['frames'][:5].tolist()}... differ from the ground truth's "
                         f"{ground_truth['frames'][:5].tolist()}...; predict the same frames")


def read_ground_truth(dir, episode_id) -> dict:
    """The validated ground truth of one test episode: {key: array} (:data:`GROUND_TRUTH`)."""
    where = f"ground truth {_episode_name(episode_id)}"
    return _validate(_read_npz(ground_truth_path(dir, episode_id), where), GROUND_TRUTH, where)


def read_prediction(dir, row, episode_id) -> dict:
    """The validated prediction of one row for one test episode: {key: array} (:data:`PREDICTION`)."""
    where = f"prediction '{_check_row(row)}' {_episode_name(episode_id)}"
    return _validate(_read_npz(prediction_path(dir, row, episode_id), where), PREDICTION, where)


def write_index(dir, **meta) -> str:
    """Write ``DIR/predictions/index.json`` atomically; returns its path.

    Required: ``rows`` (list of row names), ``episodes`` (list of episode ids, int). Defaults:
    ``contact_threshold`` 0.5, ``command`` / ``commit`` / ``preset`` / ``device`` None. Further keys
    (e.g. ``wall_time_s``) are kept as given (JSON-serialisable).
    """
    for key in ("rows", "episodes"):
        if key not in meta:
            raise ShapeError(f"index: missing '{key}'; pass write_index(dir, rows=[...], episodes=[...], ...)")
    rows = [_check_row(r) for r in meta["rows"]]
    episodes = [int(_episode_name(e)[3:]) for e in meta["episodes"]]
    threshold = float(meta.get("contact_threshold", 0.5))
    if not 0.0 < threshold < 1.0:
        raise ShapeError(f"index: 'contact_threshold' {threshold} must lie in (0, 1)")
    index = {k: meta.get(k) for k in _INDEX_KEYS}
    index.update({k: v for k, v in meta.items() if k not in _INDEX_KEYS})
    index.update(rows=rows, episodes=episodes, contact_threshold=threshold)
    path = os.path.join(os.fspath(dir), "predictions", "index.json")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = path + ".tmp"
    try:
        text = json.dumps(index, indent=1, sort_keys=True)
    except (TypeError, ValueError) as exc:
        raise ShapeError(f"index: the metadata must be JSON-serialisable ({exc})") from exc
    with open(tmp, "w") as f:
        f.write(text + "\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def read_index(dir) -> dict:
    """``DIR/predictions/index.json`` as a dict (rows, episodes, contact_threshold, command, commit, preset, device, ...)."""
    path = os.path.join(os.fspath(dir), "predictions", "index.json")
    if not os.path.isfile(path):
        raise DatasetError(f"{path} is missing; the benchmark writes it after its predictions (write_index)")
    try:
        with open(path) as f:
            index = json.load(f)
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path} is not readable JSON ({exc}); write it again with write_index") from exc
    for key in ("rows", "episodes"):
        if not isinstance(index.get(key), list):
            raise DatasetError(f"{path}: '{key}' must be a list; write it again with write_index")
    index.setdefault("contact_threshold", 0.5)
    return index
