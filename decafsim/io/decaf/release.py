"""Episodes of the Decaf release with the interface of decafsim's own datasets (docs/dataset.md, "Real captures").

An episode is one uncut segment of one camera's stream of one subject: windows of frames (FrameDataset's causal
windows, the fit's sequences) stay inside it, so none spans a cut. Its id is ``subject * 10**7 + camera * 10**4 +
segment`` (S2, camera 084, segment 3 -> 20840003). ``episode.labels`` holds decafsim's label names and units where
the release has them, converted to decafsim's conventions:

- ``head_rest`` / ``head_vertices``: the undeformed and deformed FLAME head in the world [m]; the release's global
  pose turns about the vertex centroid, and ``deforms.npy`` is the offset to subtract in the canonical frame, so
  ``head_vertices = head_rest - R deforms`` (zero on FLAME_neck_idx);
- ``head_displacement`` = ``R^T (head_vertices - head_rest)`` (decafsim's sign: deformed minus undeformed);
- ``head_param_rotation`` / ``head_param_translation``: the same pose about FLAME's root joint J0 (of the shaped
  template), ``x = R (v - J0) + J0 + t``, decafsim's convention; the release's own translation is
  ``head_param_decaf_translation``;
- 2D keypoints [px] with the detector's confidence (``*_keypoints_confidence``); a frame whose box is all -1 (the
  detector failed) has NaN keypoints, confidence 0, not visible, and a black crop;
- ``hand_joints3d``: MANO's 21 keypoints in MediaPipe order with tip-shortened fingertips (what the 2D hand keys
  mark); contacts as bool (head contacts zero on neck_idx).

The release has no depth, renderer masks, lights or signed distances: those labels and image kinds are absent.
"""

import hashlib
import json
import os
import sys
from collections import OrderedDict

import numpy as np

from ...assets.head_model import axis_angle_to_matrix
from ...errors import DatasetError
from . import layout as lay
from .models import FlameLayer, centroid_pose, read_landmark_embedding, shorten_tips

__all__ = ["DecafRelease", "DecafEpisode", "open_release", "is_release_episode", "IMAGE_KINDS"]

IMAGE_KINDS = ("rgb", "face_crop", "hand_crop", "segmentation")
FORMAT_NAME = "decaf-release"


def open_release(path, **kwargs) -> "DecafRelease":
    """Open a Decaf release folder, or one of its ``train/`` / ``test/`` folders for that split only
    (keyword arguments: see :class:`DecafRelease`). DatasetError naming the file when it is malformed."""
    return DecafRelease(path, **kwargs)


def is_release_episode(episode) -> bool:
    """True when ``episode`` is a :class:`DecafEpisode` (an episode of a Decaf release), not a decafsim dataset's."""
    return isinstance(episode, DecafEpisode)


class DecafRelease:
    """The episodes of a Decaf release: ``len``, ``episode_ids``, ``episode(i)``, ``episode_by_id(id)``, iteration,
    as :class:`decafsim.data.dataset.Dataset`.

    Args:
        path: the release folder (holding ``assets/``, ``train/``, ``test/``) or one split folder.
        flame, mano: FLAME / MANO model files (default ``assets/generic_model.pkl``,
            ``assets/mano_v1_2/models/MANO_RIGHT.pkl``).
        crop_size: face and hand crop side S [px] (224); crop_margin: see :func:`decafsim.data.labels.square_crop_box`.
        cache_dir: folder of the crop cache (default ``$DECAFSIM_CACHE/decaf-crops``).
        progress: a bar while a video is cropped (None: when stderr is a terminal).
        check_videos: read every video's header at open (frame counts); False opens faster.

    Attributes:
        root: ``path`` as given; release_root: the release folder; splits: the splits read;
        subjects: :class:`decafsim.io.decaf.layout.Subject` list; episode_ids; manifest: a manifest-like summary.
    """

    def __init__(self, path, *, flame=None, mano=None, crop_size: int = 224, crop_margin: float = 0.2, cache_dir=None,
                 progress=None, check_videos: bool = True):
        layout = lay.scan(path, flame=flame, mano=mano, videos=check_videos)
        lay.raise_first(layout)
        self.root, self.layout = os.fspath(path), layout
        self.release_root, self.splits, self.subjects = layout.root, list(layout.modes), list(layout.subjects)
        self.crop_size, self.crop_margin, self.cache_dir = int(crop_size), float(crop_margin), cache_dir
        self.progress = sys.stderr.isatty() if progress is None else bool(progress)
        entries = []
        for s in self.subjects:
            for c, cam in enumerate(s.cameras):
                cam_number = int(cam) if cam.isdigit() and int(cam) < 1000 else c
                for k, (first, stop) in enumerate(s.segments):
                    entries.append((s.number * 10**7 + cam_number * 10**4 + k, s, cam, k, first, stop))
        if len({e[0] for e in entries}) != len(entries):  # subject or camera names outside the release's scheme
            entries = [(i,) + e[1:] for i, e in enumerate(entries)]
        self._entries = sorted(entries, key=lambda e: e[0])
        self.episode_ids = [e[0] for e in self._entries]
        self.generator = {"source": FORMAT_NAME, "splits": self.splits, "crop_size": self.crop_size,
                          "crop_margin": self.crop_margin}
        self.manifest = {"format": FORMAT_NAME, "version": 1, "generator": self.generator,
                         "episodes": [{"id": e[0], "subject": e[1].name, "split": e[1].mode, "camera": e[2], "segment": e[3],
                                       "first_frame": e[4], "frames": e[5] - e[4]} for e in self._entries]}
        self._flame = self._head_model = self._mano = self._landmarks = None
        self._neck = None
        self._geometry = OrderedDict()

    def __len__(self) -> int:
        return len(self._entries)

    @property
    def frame_count(self) -> int:
        """Frames over all episodes (each camera's frames count once per camera)."""
        return sum(e[5] - e[4] for e in self._entries)

    def episode(self, index: int) -> "DecafEpisode":
        """The ``index``-th episode in id order."""
        if not -len(self) <= index < len(self):
            raise IndexError(f"episode index {index} out of range for {len(self)} episodes in {self.root}")
        return DecafEpisode(self, *self._entries[index])

    def episode_by_id(self, episode_id: int) -> "DecafEpisode":
        try:
            return self.episode(self.episode_ids.index(int(episode_id)))
        except ValueError:
            raise DatasetError(f"{self.root}: no episode with id {episode_id} (ids {self.episode_ids[:10]}...)") from None

    def __iter__(self):
        for i in range(len(self)):
            yield self.episode(i)

    def segments(self, subject: str) -> list:
        """The uncut (first, stop) frame ranges of ``subject``'s stream, stop exclusive."""
        for s in self.subjects:
            if s.name == subject:
                return list(s.segments)
        raise DatasetError(f"{self.root}: no subject {subject!r} (subjects {[s.name for s in self.subjects]})")

    def digest(self) -> str:
        """sha256 (hex) of the episode list and the size of every file of the release read."""
        h = hashlib.sha256(json.dumps(self.manifest, sort_keys=True).encode())
        for s in self.subjects:
            rels = list(lay.subject_files(s.mode, s.name).values())
            rels += [r for cam in s.cameras for k, r in lay.camera_files(s.mode, s.name, cam).items() if k != "segmentation"]
            for rel in rels:
                h.update(f"{rel}:{os.path.getsize(self.layout.path(rel))};".encode())
        return h.hexdigest()

    # ---------------------------------------------------------------- models and shared geometry
    @property
    def flame(self) -> FlameLayer:
        if self._flame is None:
            self._flame = FlameLayer(self.layout.flame_path)
        return self._flame

    @property
    def head_model(self):
        """The release's FLAME as a :class:`~decafsim.assets.head_model.HeadModel` (:meth:`FlameLayer.head_model`)."""
        if self._head_model is None:
            self._head_model = self.flame.head_model()
        return self._head_model

    @property
    def mano(self):
        if self._mano is None:
            from ..mano import load_mano

            self._mano = load_mano(self.layout.mano_path, side="right")
        return self._mano

    @property
    def neck(self):
        """(vertices without deformation, vertices without head contact): int64 index arrays."""
        if self._neck is None:
            self._neck = tuple(np.asarray(lay.read_npy(self.layout.path(f), "the neck vertex list"), np.int64).reshape(-1)
                               for f in (lay.NECK_DEFORM_FILE, lay.NECK_CONTACT_FILE))
        return self._neck

    @property
    def landmarks(self):
        """(face index [68], barycentric [68, 3]) of DECA's embedding, or None without assets/landmark_embedding.npy."""
        path = self.layout.path(lay.LANDMARK_FILE)
        if self._landmarks is None and os.path.isfile(path):
            self._landmarks = read_landmark_embedding(path, len(self.flame.faces))
        return self._landmarks

    def geometry(self, subject, first: int, stop: int) -> dict:
        """The camera-independent labels of frames first..stop-1 of ``subject`` (see the module docstring)."""
        key = (subject.mode, subject.name, int(first), int(stop))
        if key in self._geometry:
            self._geometry.move_to_end(key)
            return self._geometry[key]
        out = _geometry(self, subject, slice(int(first), int(stop)))
        self._geometry[key] = out
        while len(self._geometry) > 4:
            self._geometry.popitem(last=False)
        return out

    def __repr__(self):
        return f"DecafRelease({self.root!r}, splits={self.splits}, episodes={len(self)}, frames={self.frame_count})"


def _geometry(release, subject, sl) -> dict:
    from ...assets.hand import matrix_to_axis_angle
    from ...data.labels import canonical_displacement

    P = {k: v[sl] for k, v in subject.params.items()}
    files = {k: release.layout.path(v) for k, v in lay.subject_files(subject.mode, subject.name).items()}
    flame = release.flame
    if subject.vertex_count != flame.vertex_count:
        raise DatasetError(f"{files['deforms']}: {subject.vertex_count} head vertices, the FLAME model "
                           f"{release.layout.flame_path} has {flame.vertex_count}; use FLAME 2020's generic_model.pkl")
    shape, expression, pose = P["head.shape_params"], P["head.expression_params"], P["head.pose_params"]
    rotation, translation = P["head.global_orient"], P["head.transl"]
    canonical = flame.canonical(shape, expression, pose)
    rest = centroid_pose(canonical, rotation, translation)
    no_deform, no_contact = release.neck
    d = np.array(lay.read_npy(files["deforms"], "the deformations")[sl], np.float64)
    d[:, no_deform] = 0.0
    R = axis_angle_to_matrix(rotation)
    deformed = rest - np.einsum("tab,tvb->tva", R, d)
    R_total = R @ axis_angle_to_matrix(pose[:, :3])
    c, J0 = canonical.mean(axis=1), flame.root_joint(shape, expression)
    out = {
        "head_rest": rest.astype(np.float32),
        "head_vertices": deformed.astype(np.float32),
        "head_displacement": canonical_displacement(deformed, rest, R_total),
        "head_param_shape": shape, "head_param_expression": expression, "head_param_jaw": pose[:, 3:6],
        "head_param_root": pose[:, :3], "head_param_rotation": np.stack([matrix_to_axis_angle(r) for r in R_total]),
        "head_param_translation": translation + c - J0 + np.einsum("tab,tb->ta", R, J0 - c),
        "head_param_decaf_translation": translation,
    }
    contact = np.asarray(lay.read_npy(files["contacts_head"], "the head contacts")[sl]) > 0.5
    contact[:, no_contact] = False
    out["head_contact"] = contact
    mano = release.mano
    hand_contact = np.asarray(lay.read_npy(files["contacts_hand"], "the hand contacts")[sl]) > 0.5
    if hand_contact.shape[1] != mano.vertex_count:
        raise DatasetError(f"{files['contacts_hand']}: {hand_contact.shape[1]} hand vertices, the MANO model "
                           f"{release.layout.mano_path} has {mano.vertex_count}; use mano_v1_2's MANO_RIGHT.pkl")
    out["hand_contact"] = hand_contact
    hp, betas = P["right_hand.hand_pose"], P["right_hand.betas"]
    hrot, htr = P["right_hand.global_orient"], P["right_hand.transl"]
    T = len(hp)
    hv, hk = np.zeros((T, mano.vertex_count, 3)), np.zeros((T, 21, 3))
    for b in np.unique(betas, axis=0):
        idx = np.flatnonzero((betas == b).all(axis=1))
        hv[idx], hk[idx] = mano.forward64_batch(hp[idx], b, hrot[idx], htr[idx])[:2]
    out.update({"hand_vertices": hv.astype(np.float32), "hand_joints3d": shorten_tips(hk).astype(np.float32),
                "hand_param_pose": hp, "hand_param_shape": betas, "hand_param_rotation": hrot, "hand_param_translation": htr,
                "head_faces": flame.faces.astype(np.int32), "hand_faces": np.asarray(mano.faces, np.int32)})
    if release.landmarks is not None:
        faces, bary = release.landmarks
        tri = flame.faces[faces]  # [68, 3] vertex ids
        out["face_landmark_indices"] = tri[np.arange(68), bary.argmax(axis=1)].astype(np.int32)
        out["face_joints3d"] = np.einsum("lk,tlkc->tlc", bary, deformed[:, tri]).astype(np.float32)
    for k, v in out.items():
        if k.startswith(("head_param_", "hand_param_")):
            out[k] = np.asarray(v, np.float32)
    return out


class DecafEpisode:
    """One uncut segment of one camera's stream (interface of :class:`decafsim.data.dataset.Episode`).

    Attributes:
        id; path: the camera's video; frames: T; subject, camera, split, segment; first: the stream frame of
        frame 0; meta: id, frames, image_size [W, H], crop_size and the attributes above.
    """

    def __init__(self, release, episode_id, subject, camera, segment, first, stop):
        self.release, self._subject = release, subject
        self.id, self.camera, self.segment, self.first, self.stop = int(episode_id), camera, int(segment), int(first), int(stop)
        self.subject, self.split, self.frames = subject.name, subject.mode, int(stop) - int(first)
        self._files = {k: release.layout.path(v) for k, v in lay.camera_files(subject.mode, subject.name, camera).items()}
        self.path = self._files["video"]
        size = subject.image_sizes.get(camera)
        if size is None:
            from .video import video_info

            size = video_info(self.path)[1]
        self.meta = {"id": self.id, "frames": self.frames, "image_size": [int(size[0]), int(size[1])],
                     "crop_size": release.crop_size, "source": FORMAT_NAME, "split": self.split, "subject": self.subject,
                     "camera": camera, "segment": self.segment, "first_frame": self.first, "hand_side": "right"}
        self._labels = None
        self._crop_boxes = {}

    def _boxes(self, part):
        role = "head_boxes" if part == "face" else "hand_boxes"
        return np.asarray(lay.read_npy(self._files[role], f"the {part} boxes"), np.float64)

    def crop_boxes(self, part: str) -> np.ndarray:
        """Square crop boxes [x1, y1, x2, y2] px of every stream frame, float32 [F, 4] ([-1]*4 where detection failed)."""
        from ...data.labels import square_crop_box

        if part not in self._crop_boxes:
            boxes = self._boxes(part)
            self._crop_boxes[part] = np.stack([square_crop_box(b, margin=self.release.crop_margin) for b in boxes]) \
                if len(boxes) else np.zeros((0, 4), np.float32)
        return self._crop_boxes[part]

    @property
    def labels(self) -> dict:
        """Label arrays of the T frames (see the module docstring) and the static ones (faces, landmark vertices)."""
        if self._labels is None:
            sl = slice(self.first, self.stop)
            L = dict(self.release.geometry(self._subject, self.first, self.stop))
            for part, role, count in (("face", "head_keys", lay.HEAD_KEYPOINTS), ("hand", "hand_keys", lay.HAND_KEYPOINTS)):
                keys = np.array(lay.read_npy(self._files[role], f"the {part} keypoints")[sl], np.float64)
                box = self._boxes(part)[sl]
                failed = np.all(box == -1, axis=1)
                uv, conf = keys[..., :2], np.nan_to_num(keys[..., 2], nan=0.0)
                uv[failed] = np.nan
                conf[failed] = 0.0
                box[failed] = -1.0
                L[f"{part}_keypoints2d"] = uv.astype(np.float32)
                L[f"{part}_keypoints_confidence"] = conf.astype(np.float32)
                L[f"{part}_keypoints_visible"] = (conf > 0) & np.isfinite(uv).all(axis=-1)
                L[f"{part}_bbox"] = box.astype(np.float32)
                L[f"{part}_crop_box"] = self.crop_boxes(part)[sl]
            cam = self._subject.camera_params[self.camera]
            L["camera_K"] = np.repeat(cam["K"][None], self.frames, axis=0)
            L["camera_world_to_camera"] = np.repeat(cam["E"][None], self.frames, axis=0)
            self._labels = L
        return self._labels

    def images(self, kind: str):
        """Image stack ``kind``: ``rgb`` (lazy :class:`~decafsim.io.decaf.video.VideoFrames` uint8 [T, H, W, 3]),
        ``face_crop`` / ``hand_crop`` (uint8 [T, S, S, 3], from the crop cache), ``segmentation`` (lazy uint8
        [T, H, W], the release's matte video)."""
        from .video import VideoFrames, cached_crops

        size = self.meta["image_size"]
        if kind == "rgb":
            return VideoFrames(self.path, self.first, self.stop, size)
        if kind == "segmentation" and os.path.isfile(self._files["segmentation"]):
            return VideoFrames(self._files["segmentation"], self.first, self.stop, size, gray=True)
        if kind in ("face_crop", "hand_crop"):
            boxes = {"face": self.crop_boxes("face"), "hand": self.crop_boxes("hand")}
            crops = cached_crops(self.path, boxes, size=self.release.crop_size, frame_count=self._subject.frame_count,
                                 cache_dir=self.release.cache_dir, progress=self.release.progress)
            return crops[kind.split("_")[0]][self.first:self.stop]
        raise DatasetError(f"{self.path}: the Decaf release has no {kind!r} images; kinds: {list(IMAGE_KINDS)}"
                           + (" (segmentation: no segmentations/ video for this camera)" if kind == "segmentation" else ""))

    def forget(self):
        """Drop the labels this episode keeps once read (as :meth:`decafsim.data.dataset.Episode.forget`; its crops
        are read from the crop cache each time, never kept); the next access builds them again."""
        self._labels = None

    def frame(self, t: int, *, images=("face_crop", "hand_crop")) -> dict:
        """Frame ``t``: every per-frame label at t, the static labels, and the image kinds asked for."""
        if not -self.frames <= t < self.frames:
            raise IndexError(f"frame {t} out of range for episode {self.id} with {self.frames} frames")
        static = {"head_faces", "hand_faces", "face_landmark_indices"}
        out = {k: (v if k in static else v[t]) for k, v in self.labels.items()}
        for kind in images:
            out[kind] = self.images(kind)[t]
        return out

    def __repr__(self):
        return (f"DecafEpisode(id={self.id}, {self.split}/{self.subject} camera {self.camera} segment {self.segment}, "
                f"frames {self.first}..{self.stop - 1})")
