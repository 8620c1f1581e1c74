"""The folder layout of the Decaf dataset release and the checks that a folder follows it.

Layout (``<mode>`` is ``train`` or ``test``; ``<S>`` a subject such as ``S2``, ``<cam>`` a camera such
as ``084``)::

    assets/generic_model.pkl                      FLAME 2020 (the user's copy, from flame.is.tue.mpg.de)
    assets/mano_v1_2/models/MANO_RIGHT.pkl        MANO (the user's copy, from mano.is.tue.mpg.de)
    assets/landmark_embedding.npy                 DECA's 68-landmark embedding (optional)
    assets/FLAME_neck_idx.npy                     head vertices whose deformation is zero
    assets/neck_idx.npy                           head vertices whose contact label is zero
    <mode>/videos/<S>/<cam>.mp4                   RGB video, one frame per tracked frame
    <mode>/segmentations/<S>/<cam>.mp4            foreground matte video (optional)
    <mode>/head_keys/<S>/<cam>.npy                [F, 68, 3] (u, v, confidence) px, iBUG-68
    <mode>/right_hand_keys/<S>/<cam>.npy          [F, 21, 3] (u, v, confidence) px, MediaPipe order
    <mode>/head_bbs/<S>/<cam>.npy                 [F, 4] [x1, y1, x2, y2] px; all -1 = detection failed
    <mode>/right_hand_bbs/<S>/<cam>.npy           [F, 4]
    <mode>/cameras/<S>/cameras.pkl                {cam: {"intrinsic": K 3x3, "extrinsic": 4x4 world -> camera}}
    <mode>/params/<S>/params_smoothed.pkl         {frame: {"head": {...}, "right_hand": {...}}}
    <mode>/deformations/<S>/deforms.npy           [F, V, 3] [m], canonical FLAME frame, the offset to subtract
    <mode>/contacts/<S>/contacts_head.npy         [F, V] 0 / 1
    <mode>/contacts/<S>/contacts_rh.npy           [F, 778] 0 / 1
    <mode>/cutIDs/<S>.pkl                         [(a, b), ...]: the stream is cut between frames a and b

A problem is a :class:`decafsim.data.dataset.format.Problem` (file relative to the release folder, what,
fix); :func:`scan` collects them, :func:`raise_first` turns the first into a one-line DatasetError.
"""

import io
import os
import re
from dataclasses import dataclass, field

import numpy as np

from ...data.dataset.format import Problem
from ...errors import AssetError, DatasetError
from .._pickle import RestrictedUnpickler

__all__ = ["MODES", "OFFICIAL_SPLIT", "CAMERAS", "Subject", "Layout", "find_release", "is_decaf_release", "scan",
           "raise_first", "read_pickle", "read_npy", "segments_from_cuts", "HEAD_KEYPOINTS", "HAND_KEYPOINTS"]

MODES = ("train", "test")
#: The subjects of each split in the release (and DICE's loaders).
OFFICIAL_SPLIT = {"train": ("S2", "S4", "S5", "S7", "S8"), "test": ("S1", "S3", "S6")}
#: The cameras the loaders use (S5 has no 111).
CAMERAS = ("084", "100", "102", "108", "110", "111", "121", "122")
HEAD_KEYPOINTS, HAND_KEYPOINTS = 68, 21

FLAME_FILE = "assets/generic_model.pkl"
MANO_FILE = "assets/mano_v1_2/models/MANO_RIGHT.pkl"
LANDMARK_FILE = "assets/landmark_embedding.npy"
NECK_DEFORM_FILE = "assets/FLAME_neck_idx.npy"
NECK_CONTACT_FILE = "assets/neck_idx.npy"
_GET_MODELS = ("FLAME from https://flame.is.tue.mpg.de (FLAME 2020 generic_model.pkl) and MANO from "
               "https://mano.is.tue.mpg.de (mano_v1_2)")
_REDOWNLOAD = "download the release again (DecafDataset.zip from the Decaf project page) or restore the file"


def subject_files(mode, subject) -> dict:
    """Per-subject files of the release (relative paths), by role."""
    return {"params": f"{mode}/params/{subject}/params_smoothed.pkl", "cameras": f"{mode}/cameras/{subject}/cameras.pkl",
            "cuts": f"{mode}/cutIDs/{subject}.pkl", "deforms": f"{mode}/deformations/{subject}/deforms.npy",
            "contacts_head": f"{mode}/contacts/{subject}/contacts_head.npy",
            "contacts_hand": f"{mode}/contacts/{subject}/contacts_rh.npy"}


def camera_files(mode, subject, cam) -> dict:
    """Per-camera files of the release (relative paths), by role."""
    return {"video": f"{mode}/videos/{subject}/{cam}.mp4", "head_keys": f"{mode}/head_keys/{subject}/{cam}.npy",
            "hand_keys": f"{mode}/right_hand_keys/{subject}/{cam}.npy", "head_boxes": f"{mode}/head_bbs/{subject}/{cam}.npy",
            "hand_boxes": f"{mode}/right_hand_bbs/{subject}/{cam}.npy",
            "segmentation": f"{mode}/segmentations/{subject}/{cam}.mp4"}


def find_release(path):
    """(release root, modes) when ``path`` is a Decaf release folder (holding ``assets/`` and ``train/`` and / or
    ``test/``) or one of its split folders (``.../train``: that split only); None otherwise."""
    p = os.path.abspath(os.fspath(path))
    if os.path.isfile(os.path.join(p, "manifest.json")):  # a decafsim dataset
        return None
    modes = [m for m in MODES if os.path.isdir(os.path.join(p, m, "videos"))]
    if os.path.isdir(os.path.join(p, "assets")) and modes:
        return p, modes
    parent, name = os.path.split(p)
    if name in MODES and os.path.isdir(os.path.join(p, "videos")) and os.path.isdir(os.path.join(parent, "assets")):
        return parent, [name]
    return None


def is_decaf_release(path) -> bool:
    """True when ``path`` is a Decaf release folder or one of its split folders (see :func:`find_release`)."""
    return find_release(path) is not None


def _natural(name):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def read_pickle(path, what: str):
    """The object in the release pickle ``path`` (restricted unpickler: NumPy arrays, dicts, lists, numbers);
    DatasetError naming the file if it is missing, truncated or not a plain-data pickle."""
    try:
        with open(path, "rb") as fh:
            raw = fh.read()
    except OSError as exc:
        raise DatasetError(f"{path}: {what} is missing or unreadable ({exc.strerror or exc}); {_REDOWNLOAD}") from None
    try:
        return RestrictedUnpickler(io.BytesIO(raw), source=str(path)).load()
    except AssetError as exc:
        raise DatasetError(f"{path}: {what} holds objects other than plain data ({exc}); {_REDOWNLOAD}") from None
    except Exception as exc:  # noqa: BLE001  a truncated or foreign file fails anywhere inside pickle
        raise DatasetError(f"{path}: {what} is not a readable pickle ({type(exc).__name__}: {exc}); {_REDOWNLOAD}") from None


def read_npy(path, what: str, shape=None) -> np.ndarray:
    """The .npy array at ``path``, memory-mapped (read-only); DatasetError naming the file if it is missing, corrupt,
    or its shape does not match ``shape`` (a tuple of ints / None = any)."""
    try:
        a = np.load(path, mmap_mode="r", allow_pickle=False)
    except FileNotFoundError:
        raise DatasetError(f"{path}: {what} is missing; {_REDOWNLOAD}") from None
    except (OSError, ValueError, EOFError) as exc:
        raise DatasetError(f"{path}: {what} is not a readable .npy ({type(exc).__name__}: {exc}); {_REDOWNLOAD}") from None
    if shape is not None and (a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape))):
        want = "[" + ", ".join("any" if s is None else str(s) for s in shape) + "]"
        raise DatasetError(f"{path}: {what} has shape {list(a.shape)}, expected {want}; {_REDOWNLOAD}")
    return a


def segments_from_cuts(cuts, frame_count: int) -> list:
    """The uncut segments of a stream of ``frame_count`` frames as (first, stop) pairs, stop exclusive.

    ``cuts`` is the release's cut list [(a0, b0), (a1, b1), ...]: the stream is cut between frames a and b, so the
    segments are frames 0..a0, b0..a1, ..., bk..F-1 (DecafDatasetScript's ``get_consecutive_ids``); an empty list is
    one segment. Raises ValueError for cuts that are not increasing pairs inside the stream.
    """
    F = int(frame_count)
    pairs = [(int(a), int(b)) for a, b in (np.asarray(c).reshape(2) for c in cuts)]
    starts = [0] + [b for _, b in pairs]
    stops = [a + 1 for a, _ in pairs] + [F]
    out = list(zip(starts, stops))
    for (first, stop), prev in zip(out, [None] + out[:-1]):
        if not 0 <= first < stop <= F or (prev is not None and first < prev[1]):
            raise ValueError(f"cut list {pairs} does not split frames 0..{F - 1} into increasing segments")
    return out


@dataclass
class Subject:
    """One subject of one split: its cameras, frame count F, uncut segments and the files' arrays (memory-mapped)."""

    mode: str
    name: str
    cameras: list
    frame_count: int
    segments: list  # (first, stop) frame ranges, stop exclusive
    image_sizes: dict = field(default_factory=dict)  # cam -> (W, H) px
    camera_params: dict = field(default_factory=dict)  # cam -> {"K": 3x3, "E": 4x4}
    vertex_count: int | None = None  # head vertices of the deformation file
    params: dict = field(default_factory=dict)  # "head.transl", ... -> float64 [F, n], frames in sorted key order

    @property
    def number(self) -> int:
        digits = re.sub(r"\D", "", self.name)
        return int(digits) if digits else 0


@dataclass
class Layout:
    """What :func:`scan` found: the release root, the modes read, subjects, the asset paths and the problems."""

    root: str
    modes: list
    subjects: list
    flame_path: str
    mano_path: str
    problems: list

    def path(self, rel) -> str:
        return os.path.join(self.root, rel)


def _problem(problems, rel, what, fix=_REDOWNLOAD):
    problems.append(Problem(rel, what, fix))


def _guard(problems, rel, fn, full, *args):
    """fn(full, *args), or None with its DatasetError recorded as a problem of ``rel`` (the file ``full``)."""
    try:
        return fn(full, *args)
    except DatasetError as exc:
        _problem(problems, rel, str(exc).removeprefix(f"{full}: ").removesuffix(f"; {_REDOWNLOAD}"))
        return None


def _camera_matrices(cams, rel, problems):
    out = {}
    if not isinstance(cams, dict):
        _problem(problems, rel, f"holds a {type(cams).__name__}, expected a dict camera id -> parameters")
        return out
    for key, value in cams.items():
        try:
            K = np.asarray(value["intrinsic"], np.float64).reshape(3, 3)
            E = np.asarray(value["extrinsic"], np.float64).reshape(4, 4)
        except (KeyError, TypeError, ValueError) as exc:
            _problem(problems, rel, f"camera {key!r} has no 3x3 'intrinsic' and 4x4 'extrinsic' ({type(exc).__name__}: {exc})")
            continue
        out[f"{key:03d}" if isinstance(key, (int, np.integer)) else str(key)] = {"K": K, "E": E}  # ids are "084", ...
    return out


def _video_frames(path, rel, problems):
    """(frame count, (W, H)) of a video from its container header, or None (problem recorded)."""
    from .video import video_info

    return _guard(problems, rel, video_info, path)


def scan(path, *, flame=None, mano=None, videos: bool = True) -> Layout:
    """Check the release at ``path`` (a release folder or one of its split folders) without decoding any image.

    Reads the pickles, the .npy headers and the video headers (``videos=False`` skips the video headers); every
    per-frame file must have the subject's frame count F (the number of frames in params_smoothed.pkl) and its
    documented shape. ``flame`` / ``mano``: model files instead of the ones in ``assets/``.

    Returns:
        :class:`Layout`; its ``problems`` are empty for a sound release. Raises DatasetError only when ``path`` is
        not a release at all.
    """
    found = find_release(path)
    if found is None:
        raise DatasetError(f"{path}: not a Decaf release folder (expected assets/ and train/ or test/ with videos/, "
                           "or one of those split folders)")
    root, modes = found
    problems = []
    flame_path = os.fspath(flame) if flame is not None else os.path.join(root, FLAME_FILE)
    mano_path = os.fspath(mano) if mano is not None else os.path.join(root, MANO_FILE)
    for rel_or_abs, what in ((flame_path, "the FLAME model"), (mano_path, "the MANO model")):
        if not os.path.isfile(rel_or_abs):
            _problem(problems, os.path.relpath(rel_or_abs, root), f"{what} is missing (nothing of FLAME or MANO ships "
                     "with decafsim or the release)", f"get {_GET_MODELS} and put them there, or pass flame= / mano=")
    vertex_count = None
    neck = _guard(problems, NECK_DEFORM_FILE, read_npy, os.path.join(root, NECK_DEFORM_FILE), "the neck vertex list", (None,))
    _guard(problems, NECK_CONTACT_FILE, read_npy, os.path.join(root, NECK_CONTACT_FILE), "the neck vertex list", (None,))
    subjects = []
    for mode in modes:
        names = sorted((d for d in os.listdir(os.path.join(root, mode, "videos"))
                        if os.path.isdir(os.path.join(root, mode, "videos", d))), key=_natural)
        for name in names:
            s = _scan_subject(root, mode, name, problems, videos)
            if s is not None:
                subjects.append(s)
                vertex_count = vertex_count or s.vertex_count
    if neck is not None and vertex_count and len(neck) and (neck.min() < 0 or neck.max() >= vertex_count):
        _problem(problems, NECK_DEFORM_FILE, f"indexes vertices outside 0..{vertex_count - 1}")
    return Layout(root=root, modes=modes, subjects=subjects, flame_path=flame_path, mano_path=mano_path, problems=problems)


def _scan_subject(root, mode, name, problems, videos):
    files = subject_files(mode, name)
    j = lambda rel: os.path.join(root, rel)  # noqa: E731
    params = _guard(problems, files["params"], read_pickle, j(files["params"]), "the parameter file")
    if params is None:
        return None
    if not isinstance(params, dict) or not params:
        _problem(problems, files["params"], f"holds a {type(params).__name__} of {len(params) if hasattr(params, '__len__') else '?'} "
                 "entries, expected a dict frame -> {'head': ..., 'right_hand': ...}")
        return None
    F = len(params)
    arrays = _parse_params(params, files["params"], problems)
    if arrays is None:
        return None
    cuts = _guard(problems, files["cuts"], read_pickle, j(files["cuts"]), "the cut list")
    segments = [(0, F)]
    if cuts is not None:
        try:
            segments = segments_from_cuts(list(cuts), F)
        except (TypeError, ValueError) as exc:
            _problem(problems, files["cuts"], str(exc))
    cams = _guard(problems, files["cameras"], read_pickle, j(files["cameras"]), "the camera file")
    cam_params = _camera_matrices(cams, files["cameras"], problems) if cams is not None else {}
    deforms = _guard(problems, files["deforms"], read_npy, j(files["deforms"]), "the deformations", (F, None, 3))
    V = None if deforms is None else deforms.shape[1]
    _guard(problems, files["contacts_head"], read_npy, j(files["contacts_head"]), "the head contacts", (F, V))
    _guard(problems, files["contacts_hand"], read_npy, j(files["contacts_hand"]), "the hand contacts", (F, None))
    video_dir = j(f"{mode}/videos/{name}")
    cam_ids = sorted((os.path.splitext(f)[0] for f in os.listdir(video_dir) if f.endswith(".mp4")), key=_natural)
    if not cam_ids:
        _problem(problems, f"{mode}/videos/{name}", "holds no <camera>.mp4 video")
    sizes = {}
    for cam in cam_ids:
        cf = camera_files(mode, name, cam)
        for role, shape in (("head_keys", (F, HEAD_KEYPOINTS, 3)), ("hand_keys", (F, HAND_KEYPOINTS, 3)),
                            ("head_boxes", (F, 4)), ("hand_boxes", (F, 4))):
            _guard(problems, cf[role], read_npy, j(cf[role]), f"the {role.replace('_', ' ')}", shape)
        if cam not in cam_params and cams is not None:
            _problem(problems, files["cameras"], f"has no camera {cam!r} (the video {cf['video']} has no calibration)")
        if videos:
            info = _video_frames(j(cf["video"]), cf["video"], problems)
            if info is not None:
                sizes[cam] = info[1]
                if info[0] != F:
                    _problem(problems, cf["video"], f"has {info[0]} frames, its keypoints and {files['params']} have {F}",
                             "the video and its labels must be the release's pair; " + _REDOWNLOAD)
            if os.path.isfile(j(cf["segmentation"])):
                seg = _video_frames(j(cf["segmentation"]), cf["segmentation"], problems)
                if seg is not None and seg[0] != F:
                    _problem(problems, cf["segmentation"], f"has {seg[0]} frames, the video has {F}")
    return Subject(mode=mode, name=name, cameras=cam_ids, frame_count=F, segments=segments, image_sizes=sizes,
                   camera_params=cam_params, vertex_count=V, params=arrays)


#: The parameters of params_smoothed.pkl and their lengths per frame.
PARAMS = {"head": {"transl": 3, "global_orient": 3, "shape_params": 100, "pose_params": 6, "expression_params": 50},
          "right_hand": {"betas": 10, "global_orient": 3, "hand_pose": 45, "transl": 3}}


def _parse_params(params, rel, problems):
    """{"head.transl": float64 [F, 3], ...} from the per-frame dicts (frames in sorted key order), or None."""
    try:
        keys = sorted(params)
    except TypeError:
        _problem(problems, rel, "frame keys are not all of one sortable type")
        return None
    out = {}
    for part, names in PARAMS.items():
        for name, n in names.items():
            try:
                a = np.stack([np.asarray(params[k][part][name], np.float64).reshape(-1) for k in keys])
            except (KeyError, TypeError, ValueError) as exc:
                _problem(problems, rel, f"frame entries lack a {n}-vector {part}/{name} ({type(exc).__name__}: {exc})")
                return None
            if a.shape[1] != n or not np.isfinite(a).all():
                _problem(problems, rel, f"{part}/{name} has {a.shape[1]} values per frame (expected {n}) or non-finite ones")
                return None
            out[f"{part}.{name}"] = a
    return out


def raise_first(layout: Layout):
    """Raise the first problem of ``layout`` as a one-line DatasetError naming the file (nothing if none)."""
    if layout.problems:
        p = layout.problems[0]
        more = f" ({len(layout.problems) - 1} more: run `decafsim dataset-check {layout.root}`)" if len(layout.problems) > 1 else ""
        raise DatasetError(f"{os.path.join(layout.root, p.file)}: {p.what}; {p.fix}{more}")
