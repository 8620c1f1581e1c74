"""The on-disk format of a decafsim dataset: names, version and the schema of every array.

Layout (docs/dataset.md has the full description)::

    DIR/manifest.json                  format name + version, generator parameters, episode list
                                       (id, folder, frame count, sha256 of every file)
    DIR/episodes/ep_000123/labels.npz  label arrays [T, ...] and static arrays (faces, ...)
    DIR/episodes/ep_000123/images.npz  rgb, depth, mask, face_crop, hand_crop [T, ...]
    DIR/episodes/ep_000123/episode.json  frame count, image and crop size, episode parameters
    DIR/episodes/ep_000123/contact_sheet.png  optional preview for people

Shapes use symbols bound per episode: ``T`` frames, ``Vh`` head vertices, ``Fh`` head faces,
``Vk`` hand vertices, ``Fk`` hand faces, ``Kf`` face keypoints (68), ``Kh`` hand keypoints (21),
``H``/``W`` image size, ``S`` crop size; ``None`` is any length.
"""

import re
from typing import NamedTuple

import numpy as np

__all__ = [
    "Problem",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "MANIFEST_FILE",
    "EPISODES_DIR",
    "LABELS_FILE",
    "IMAGES_FILE",
    "META_FILE",
    "LOCK_FILE",
    "MPS_RECORD_FILE",
    "SHEET_FILE",
    "FRAME_LABELS",
    "STATIC_LABELS",
    "OPTIONAL_STATIC_LABELS",
    "PARAM_PATTERN",
    "IMAGES",
    "NAN_ALLOWED",
    "episode_folder",
    "parse_episode_folder",
    "schema_problems",
]

FORMAT_NAME = "decafsim-dataset"
FORMAT_VERSION = 1

MANIFEST_FILE = "manifest.json"
EPISODES_DIR = "episodes"
LABELS_FILE = "labels.npz"
IMAGES_FILE = "images.npz"
META_FILE = "episode.json"
SHEET_FILE = "contact_sheet.png"
PARTIAL_SUFFIX = ".partial"
LOCK_FILE = ".writer.lock"  # advisory lock of the one writer
MPS_RECORD_FILE = ".cuda-mps"  # pipe folder of a running generate's private CUDA MPS daemon (decafsim.data._cuda_mps)

# name -> (dtype, shape); every per-frame array starts with T
FRAME_LABELS = {
    "head_vertices": ("float32", ("T", "Vh", 3)),  # deformed head, world frame [m]
    "head_rest": ("float32", ("T", "Vh", 3)),  # undeformed head, world frame [m]
    "head_displacement": ("float32", ("T", "Vh", 3)),  # R^T (deformed - rest), canonical head frame [m]
    "hand_vertices": ("float32", ("T", "Vk", 3)),  # world frame [m]
    "head_signed_distance": ("float32", ("T", "Vh")),  # to the hand surface [m], <0 inside, inf far
    "hand_signed_distance": ("float32", ("T", "Vk")),  # to the deformed head surface [m]
    "head_contact": ("bool", ("T", "Vh")),
    "hand_contact": ("bool", ("T", "Vk")),
    "face_joints3d": ("float32", ("T", "Kf", 3)),  # 68 landmarks, world [m]
    "hand_joints3d": ("float32", ("T", "Kh", 3)),  # 21 joints, world [m]
    "face_keypoints2d": ("float32", ("T", "Kf", 2)),  # px, NaN behind the camera
    "hand_keypoints2d": ("float32", ("T", "Kh", 2)),
    "face_keypoints_visible": ("bool", ("T", "Kf")),
    "hand_keypoints_visible": ("bool", ("T", "Kh")),
    "face_bbox": ("float32", ("T", 4)),  # [x1, y1, x2, y2] px, -1s when not in the image
    "hand_bbox": ("float32", ("T", 4)),
    "face_crop_box": ("float32", ("T", 4)),  # square box the face crop shows
    "hand_crop_box": ("float32", ("T", 4)),
    "camera_K": ("float64", ("T", 3, 3)),  # OpenCV intrinsics [px]
    "camera_world_to_camera": ("float64", ("T", 4, 4)),  # extrinsics [m]
    "light_direction": ("float32", ("T", 3)),  # world, towards the light
    "light_color": ("float32", ("T", 3)),
    "light_ambient": ("float32", ("T", 3)),
}
STATIC_LABELS = {
    "head_faces": ("int32", ("Fh", 3)),
    "hand_faces": ("int32", ("Fk", 3)),
}
OPTIONAL_STATIC_LABELS = {
    "face_landmark_indices": ("int32", ("Kf",)),
}
# head and hand parameters (FLAME/MANO-like): head_param_shape, hand_param_pose, ... float32 [T, any]
PARAM_PATTERN = re.compile(r"^(head|hand)_param_[a-z0-9_]+$")
PARAM_SPEC = ("float32", ("T", None))
IMAGES = {
    "rgb": ("uint8", ("T", "H", "W", 3)),
    "depth": ("float32", ("T", "H", "W")),  # camera z [m], 0 = background
    "mask": ("uint8", ("T", "H", "W")),  # 0 background, 1 face, 2 hand
    "face_crop": ("uint8", ("T", "S", "S", 3)),
    "hand_crop": ("uint8", ("T", "S", "S", 3)),
}
# arrays where NaN is legal (a point behind the camera has no pixel); +inf is legal in the distances
NAN_ALLOWED = {"face_keypoints2d", "hand_keypoints2d"}
INF_ALLOWED = {"head_signed_distance", "hand_signed_distance"}



class Problem(NamedTuple):
    """One finding of :func:`decafsim.data.dataset.check_dataset`: the file (relative to the dataset
    folder), what is wrong, and what to do."""

    file: str
    what: str
    fix: str

    def __str__(self):
        return f"{self.file}: {self.what} (fix: {self.fix})"


_EPISODE_RE = re.compile(r"^ep_(\d{6,})$")


def episode_folder(episode_id: int) -> str:
    """Folder name of an episode, e.g. ``ep_000123``."""
    if int(episode_id) < 0:
        raise ValueError(f"episode id {episode_id} must be >= 0")
    return f"ep_{int(episode_id):06d}"


def parse_episode_folder(name: str) -> int | None:
    """Episode id of a complete episode folder name, None for anything else (``.partial``, strays)."""
    m = _EPISODE_RE.match(name)
    return int(m.group(1)) if m else None


def _check(name, arr, spec, bound, where, problems):
    dtype, shape = spec
    if str(arr.dtype) != dtype:
        problems.append((where, f"'{name}' has dtype {arr.dtype}, expected {dtype}",
                         "regenerate the episode (the writer casts to the schema dtype)"))
        return
    if arr.ndim != len(shape):
        problems.append((where, f"'{name}' has shape {arr.shape}, expected {len(shape)} axes {shape}",
                         "regenerate the episode"))
        return
    for axis, (size, sym) in enumerate(zip(arr.shape, shape)):
        if sym is None:
            continue
        if isinstance(sym, int):
            ok = size == sym
            expected = sym
        else:
            expected = bound.setdefault(sym, size)
            ok = size == expected
        if not ok:
            problems.append((where, f"'{name}' has shape {arr.shape}: axis {axis} is {size}, expected {sym} = {expected}",
                             "regenerate the episode; all arrays of an episode share T, vertex counts and image size"))
            return
    if arr.dtype.kind == "f":
        bad = np.isnan(arr) if name in INF_ALLOWED else ~np.isfinite(arr)
        if name in NAN_ALLOWED:
            bad = np.isinf(arr)
        if bad.any():
            first = np.argwhere(bad)[0].tolist()
            problems.append((where, f"'{name}' has {int(bad.sum())} non-finite values (first at index {first})",
                             "the simulation or labelling diverged; regenerate the episode"))


def schema_problems(labels: dict, images: dict, *, frame_count: int | None = None, labels_where: str = LABELS_FILE,
                    images_where: str = IMAGES_FILE) -> list:
    """Problems of one episode's arrays as :class:`Problem` (file, what, fix); empty when they match the schema.

    Args:
        labels, images: name -> numpy array (or lazy npz members).
        frame_count: expected T (e.g. from the manifest), or None to take it from the arrays.
    """
    problems, bound = [], {}
    if frame_count is not None:
        bound["T"] = int(frame_count)
    for name, spec in {**FRAME_LABELS, **STATIC_LABELS}.items():
        if name not in labels:
            problems.append((labels_where, f"required array '{name}' is missing", "regenerate the episode"))
        else:
            _check(name, np.asarray(labels[name]), spec, bound, labels_where, problems)
    for name in labels:
        if name in FRAME_LABELS or name in STATIC_LABELS:
            continue
        if name in OPTIONAL_STATIC_LABELS:
            _check(name, np.asarray(labels[name]), OPTIONAL_STATIC_LABELS[name], bound, labels_where, problems)
        elif PARAM_PATTERN.match(name):
            _check(name, np.asarray(labels[name]), PARAM_SPEC, bound, labels_where, problems)
        else:
            problems.append((labels_where, f"unknown array '{name}' (format version {FORMAT_VERSION})",
                             "parameters must be named head_param_* / hand_param_*; see docs/dataset.md"))
    for name, spec in IMAGES.items():
        if name not in images:
            problems.append((images_where, f"required image stack '{name}' is missing", "regenerate the episode"))
        else:
            _check(name, np.asarray(images[name]), spec, bound, images_where, problems)
    for name in images:
        if name not in IMAGES:
            problems.append((images_where, f"unknown image stack '{name}'", "see docs/dataset.md for the image kinds"))
    for name in ("head_faces", "hand_faces"):
        count = bound.get("Vh" if name == "head_faces" else "Vk")
        if name in labels and count is not None:
            F = np.asarray(labels[name])
            if F.size and (F.min() < 0 or F.max() >= count):
                problems.append((labels_where, f"'{name}' indexes vertices outside 0..{count - 1}", "regenerate the episode"))
    return [Problem(*p) for p in problems]
