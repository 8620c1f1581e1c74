"""Observations of a fit (paper Sec. 3.3): the per-frame inputs of one sequence and the depth prior's candidates.

:class:`FitInputs` holds what Decaf's fitting reads for T frames (keypoints, confidences, camera, contacts, p0),
:meth:`FitInputs.from_episode` reads them from a generated episode; :class:`DepthPriorSamples` holds Eq. 13's
candidates. Re-exported by :mod:`decafsim.learning.fitting`.
"""

from dataclasses import dataclass, field

import numpy as np

from decafsim.errors import DecafsimError, ShapeError

from .fit_params import FitParams

__all__ = ["FitInputs", "DepthPriorSamples"]


@dataclass
class DepthPriorSamples:
    """Depth candidates of Eq. 13: hand joints in the canonical face frame J*_{h,i} [m], [T, u, 21, 3], and
    their weights w_i (Eq. 14) [T, u]. :func:`fit_sequence` draws them from a DePriNet, or takes these."""

    joints: np.ndarray
    weights: np.ndarray

    def __post_init__(self):
        self.joints = np.asarray(self.joints, np.float64)
        self.weights = np.asarray(self.weights, np.float64)
        if self.joints.ndim != 4 or self.joints.shape[2:] != (21, 3) or self.weights.shape != self.joints.shape[:2]:
            raise ShapeError(f"DepthPriorSamples: joints {list(self.joints.shape)} must be [T, u, 21, 3] and weights "
                             f"{list(self.weights.shape)} [T, u]")


@dataclass
class FitInputs:
    """Per-frame observations of one sequence of T frames (what Decaf's fitting reads).

    Attributes:
        face_keypoints2d: [T, 68, 2] px (iBUG-68; NaN where missing); face_confidence: [T, 68] in [0, 1].
        hand_keypoints2d: [T, 21, 2] px (MediaPipe order); hand_confidence: [T, 21].
        camera_K: [T, 3, 3] px; world_to_camera: [T, 4, 4] (camera point = R X + t, m).
        image_size: (W, H) px.
        face_landmark_indices: int [68], head vertex of each landmark.
        face_contact: c_f [T, V] probabilities; hand_contact: c_h [T, Vh].
        displacement0: p0 [T, V, 3] [m], canonical head frame (DefConNet's estimate).
        ground_truth: optional dict (from a dataset): ``params`` (:class:`FitParams`), ``head_vertices``
            (deformed, world [T, V, 3]), ``head_rest`` [T, V, 3], ``hand_vertices`` [T, Vh, 3],
            ``hand_joints`` [T, 21, 3], ``displacement`` [T, V, 3] [m].
        source: where the observations came from (text).
        hand_keypoints3d: optional wrist-relative 3D hand keypoints [T, 21, 3] [m] (world axes), for the
            inverse-kinematics start of :func:`~decafsim.learning.fit_init.default_init`.
        rgb: optional images [T, H, W, 3] uint8 (pictures only).
        head_shape [S], hand_shape [Sh]: the subject's identity coefficients when known (the paper assumes "the
            face identity and hand shape parameters are known", Sec. 3: a per-subject calibration, not a
            per-frame observation); the fit then starts from them and holds them fixed. None: fitted.
    """

    face_keypoints2d: np.ndarray
    face_confidence: np.ndarray
    hand_keypoints2d: np.ndarray
    hand_confidence: np.ndarray
    camera_K: np.ndarray
    world_to_camera: np.ndarray
    image_size: tuple
    face_landmark_indices: np.ndarray
    face_contact: np.ndarray
    hand_contact: np.ndarray
    displacement0: np.ndarray
    ground_truth: dict | None = None
    source: str = ""
    hand_keypoints3d: np.ndarray | None = None
    rgb: np.ndarray | None = field(default=None, repr=False)
    head_shape: np.ndarray | None = None
    hand_shape: np.ndarray | None = None

    @property
    def frame_count(self) -> int:
        return int(np.shape(self.face_keypoints2d)[0])

    def validate(self, *, head_vertex_count: int, hand_vertex_count: int):
        """Raise :class:`~decafsim.errors.ShapeError` naming the first array of the wrong shape (or no frames)."""
        T, V, Vh = self.frame_count, int(head_vertex_count), int(hand_vertex_count)
        if T < 1:
            raise ShapeError(f"FitInputs ({self.source}): no frames; give at least one frame of keypoints")
        want = {"face_keypoints2d": (T, 68, 2), "face_confidence": (T, 68), "hand_keypoints2d": (T, 21, 2),
                "hand_confidence": (T, 21), "camera_K": (T, 3, 3), "world_to_camera": (T, 4, 4),
                "face_landmark_indices": (68,), "face_contact": (T, V), "hand_contact": (T, Vh),
                "displacement0": (T, V, 3)}
        for name, shape in want.items():
            got = tuple(np.shape(getattr(self, name)))
            if got != shape:
                raise ShapeError(f"FitInputs ({self.source}): {name} has shape {list(got)}, expected {list(shape)} "
                                 f"(T = {T} frames, head V = {V}, hand Vh = {Vh} vertices)")
        size = tuple(np.shape(self.image_size))
        if size != (2,) or not all(float(s) > 0 for s in self.image_size):
            raise ShapeError(f"FitInputs ({self.source}): image_size {self.image_size} must be (W, H) > 0 px")
        lm = np.asarray(self.face_landmark_indices)
        if lm.min() < 0 or lm.max() >= V:
            raise ShapeError(f"FitInputs ({self.source}): face_landmark_indices reach vertex {int(lm.max())}, the head "
                             f"has {V}")
        for name in ("camera_K", "world_to_camera", "displacement0", "face_confidence", "hand_confidence"):
            if not np.isfinite(np.asarray(getattr(self, name), np.float64)).all():
                raise ShapeError(f"FitInputs ({self.source}): {name} holds non-finite values")

    @classmethod
    def from_episode(cls, episode, *, frames=None, keypoint_noise_px: float = 0.0, displacement_scale: float = 1.0,
                     predictions: dict | None = None, occluded_confidence: float = 0.0,
                     keypoints3d_noise_m: float | None = None, seed: int = 0, detector=None) -> "FitInputs":
        """Observations from a :class:`decafsim.data.dataset.Episode`: its 2D keypoints with the visibility as the
        confidence, camera K and extrinsics, and its contacts and displacement standing in for DefConNet's.

        Args:
            frames: optional frame indices (default all).
            keypoint_noise_px: standard deviation of Gaussian noise added to the 2D keypoints [px].
            displacement_scale: p0 = scale * ground-truth displacement (1: the truth).
            predictions: optional DefConNet outputs replacing the truth: ``displacement`` [T, V, 3] [m],
                ``face_contact`` [T, V], ``hand_contact`` [T, Vh] probabilities (for the chosen frames).
            occluded_confidence: confidence of keypoints that project but are occluded (the dataset's
                visibility is 0 there; a detector such as MediaPipe still reports all 21 hand keypoints).
            keypoints3d_noise_m: when given, ``hand_keypoints3d`` = the true wrist-relative hand keypoints plus
                Gaussian noise of this standard deviation [m] (a stand-in for MediaPipe's 3D keypoints).
            seed: seed of the keypoint noise.
            detector: a :class:`~decafsim.learning.detector.DetectorModel`: keypoints and confidences are its
                output (seeded with the episode id; replaces ``keypoint_noise_px`` and ``occluded_confidence``),
                the convention DePriNet trains with. For a fit that reads no ground truth at all see
                :func:`decafsim.learning.observe.observe_episode`.
        """
        L = episode.labels
        T_all = int(episode.frames)
        sel = np.arange(T_all) if frames is None else np.asarray(frames, int).reshape(-1)
        if len(sel) == 0:
            raise ShapeError(f"FitInputs.from_episode (episode {episode.id}): no frames selected")
        if sel.min() < 0 or sel.max() >= T_all:
            raise ShapeError(f"FitInputs.from_episode (episode {episode.id}): frames {sel.tolist()} outside 0..{T_all - 1}")
        if "face_landmark_indices" not in L:
            raise DecafsimError(f"episode {episode.id}: no face_landmark_indices; the fit needs the landmark vertices")
        need = ["head_param_shape", "head_param_expression", "head_param_jaw", "head_param_rotation",
                "head_param_translation", "hand_param_pose", "hand_param_shape", "hand_param_rotation",
                "hand_param_translation"]
        rng = np.random.default_rng(seed)
        g = lambda k: np.asarray(L[k])[sel]  # noqa: E731
        fk = g("face_keypoints2d").astype(np.float64)
        hk = g("hand_keypoints2d").astype(np.float64)
        if keypoint_noise_px > 0:
            fk = fk + rng.normal(0.0, keypoint_noise_px, fk.shape)
            hk = hk + rng.normal(0.0, keypoint_noise_px, hk.shape)
        gt = {"head_vertices": g("head_vertices"), "head_rest": g("head_rest"), "hand_vertices": g("hand_vertices"),
              "hand_joints": g("hand_joints3d"), "displacement": g("head_displacement")}
        if all(k in L for k in need):
            gt["params"] = FitParams(
                head_shape=g("head_param_shape")[0], head_expression=g("head_param_expression"),
                head_jaw=g("head_param_jaw"), head_rotation=g("head_param_rotation"),
                head_translation=g("head_param_translation"), hand_pose=g("hand_param_pose"),
                hand_shape=g("hand_param_shape")[0], hand_rotation=g("hand_param_rotation"),
                hand_translation=g("hand_param_translation"), displacement=g("head_displacement"))
        pred = predictions or {}
        k3 = None
        if keypoints3d_noise_m is not None:
            J = g("hand_joints3d").astype(np.float64)
            k3 = J - J[:, :1] + rng.normal(0.0, float(keypoints3d_noise_m), J.shape)
        try:
            rgb = episode.images("rgb")[sel]
        except Exception:  # noqa: BLE001  images are optional for the fit (only the picture uses them)
            rgb = None
        conf = lambda vis, kp: np.where(g(vis), 1.0, np.where(np.isfinite(kp).all(-1), float(occluded_confidence), 0.0))  # noqa: E731
        fc, hc = conf("face_keypoints_visible", fk), conf("hand_keypoints_visible", hk)
        if detector is not None:
            det = detector.detect(L["face_keypoints2d"], L["face_keypoints_visible"], L["hand_keypoints2d"],
                                  L["hand_keypoints_visible"], episode.meta.get("image_size", (0, 0)), key=(episode.id,))
            fk, fc, hk, hc = (np.asarray(a, np.float64)[sel] for a in (det.face_keypoints2d, det.face_confidence,
                                                                       det.hand_keypoints2d, det.hand_confidence))
        return cls(face_keypoints2d=fk, face_confidence=fc, hand_keypoints2d=hk, hand_confidence=hc,
                   camera_K=g("camera_K").astype(np.float64), world_to_camera=g("camera_world_to_camera").astype(np.float64),
                   image_size=tuple(int(s) for s in episode.meta.get("image_size", (0, 0))),
                   face_landmark_indices=np.asarray(L["face_landmark_indices"], np.int64),
                   face_contact=np.asarray(pred.get("face_contact", g("head_contact")), np.float64),
                   hand_contact=np.asarray(pred.get("hand_contact", g("hand_contact")), np.float64),
                   displacement0=np.asarray(pred.get("displacement", displacement_scale * g("head_displacement").astype(np.float64))),
                   ground_truth=gt, source=f"{getattr(episode, 'path', '')} episode {episode.id}",
                   hand_keypoints3d=k3, rgb=rgb)
