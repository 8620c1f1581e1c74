"""A 2D keypoint detector model: what MediaPipe Hands and a 68-point face-landmark detector report for a frame.

Decaf reads its 2D observations from detectors (paper Sec. 3.3: MediaPipe [Lugaresi et al. 2019] for the
21 hand keypoints, a 68-landmark face detector for the face). A synthetic dataset stores the exact
projections and their visibility instead; :class:`DetectorModel` turns those into detector-like
output, with one convention for every consumer: DePriNet's conditioning vector Theta in training
(:class:`decafsim.learning.data.FrameDataset`) and at fitting time, and the 2D terms and the start of the
global fit (:mod:`decafsim.learning.observe`, ``decafsim fit``).

What it models, per frame (``scale`` multiplies every noise level and rate; ``scale = 0`` reports the
exact keypoints, the ceiling of the benchmark):

- Gaussian pixel noise, isotropic, per keypoint. Its size follows published detector errors:
  - hand: MediaPipe Hands' landmark model has a mean error of 10.05 % of the palm size (full model;
    11.83 % lite; Zhang et al. 2020, "MediaPipe Hands: On-device Real-time Hand Tracking",
    arXiv:2006.10214, Table 1, as quoted on the Luxonis model card of the MediaPipe hand landmarker).
    Palm size here: the wrist - middle-finger MCP distance in the image (keypoints 0 and 9).
  - face: HRNetV2-W18, a 68-landmark detector, reports on 300-W a normalised mean error of 3.34 %
    (full set) and 3.85 % (test set) of the inter-ocular distance (outer eye corners, iBUG points
    36 and 45; Sun et al. 2019, "High-Resolution Representations for Labeling Pixels and Regions",
    arXiv:1904.04514, and its official HRNet-Facial-Landmark-Detection results); 3.5 % is taken,
    between the two.
  A mean 2D error e corresponds to a standard deviation per axis sigma = e / sqrt(pi / 2) (the mean
  of a Rayleigh distribution).
- occluded keypoints (the dataset's visibility is 0 but the point projects into the image): a
  detector still reports them (MediaPipe always returns 21 hand points; face alignment returns 68),
  with ``occluded_noise_factor`` times the noise and a lower confidence, and a share
  ``occluded_drop_rate`` of them is not reported at all.
- missed detections: with probability ``hand_miss_rate`` / ``face_miss_rate`` a frame has no hand /
  face at all (every keypoint NaN, confidence 0).
- keypoints outside the image or behind the camera: not reported (NaN, confidence 0).
- optionally, MediaPipe's 3D "world landmarks" (the paper starts the hand's pose from them by inverse
  kinematics, Sec. 5.1): with ``hand_world_error_m`` set, :meth:`detect` given the true 3D joints also
  reports wrist-relative 3D keypoints with isotropic Gaussian noise of that mean 3D error (sigma = e /
  (2 sqrt(2 / pi)), the mean of a Maxwell distribution), NaN in frames where the hand is missed. Off by
  default: no published error figure for MediaPipe's world landmarks was found to set it from; set it to
  the error measured for the detector one has in mind.

Confidences: ``visible_confidence`` (1) for visible keypoints, ``occluded_confidence`` (0.5) for
reported occluded ones, 0 for keypoints not reported. These are the numbers both DePriNet's Theta
and the fit's 2D weights w_m read.
"""

import math
from dataclasses import asdict, dataclass

import numpy as np

from decafsim.errors import ShapeError

__all__ = ["DetectorModel", "Detections", "FACE_EYE_CORNERS", "HAND_PALM_POINTS"]

FACE_EYE_CORNERS = (36, 45)  # iBUG-68 outer eye corners: the inter-ocular distance
HAND_PALM_POINTS = (0, 9)  # MediaPipe wrist and middle-finger MCP: the palm size
_RAYLEIGH_MEAN = math.sqrt(math.pi / 2.0)


@dataclass(frozen=True)
class Detections:
    """A detector's output for T frames: keypoints [T, K, 2] px (NaN where not reported) and confidences [T, K] in [0, 1];
    optionally wrist-relative 3D hand keypoints [T, 21, 3] [m] (``DetectorModel.hand_world_error_m``)."""

    face_keypoints2d: np.ndarray
    face_confidence: np.ndarray
    hand_keypoints2d: np.ndarray
    hand_confidence: np.ndarray
    hand_keypoints3d: np.ndarray | None = None


@dataclass(frozen=True)
class DetectorModel:
    """Detector noise, drops and confidences (module docstring); ``scale`` multiplies noise and rates.

    Attributes:
        scale: 1 = the published error levels, 0 = exact keypoints (``--detector-noise``).
        face_error_iod: mean face landmark error / inter-ocular distance (0.035).
        hand_error_palm: mean hand keypoint error / palm size (0.1005, MediaPipe Hands full).
        occluded_noise_factor: noise multiplier for occluded keypoints (2).
        occluded_drop_rate: share of occluded keypoints not reported (0.2 at scale 1).
        face_miss_rate, hand_miss_rate: per-frame probability that the face / hand is not detected (0.01, 0.02).
        visible_confidence, occluded_confidence: confidences reported (1, 0.5).
        seed: base seed; :meth:`detect` mixes it with the caller's key (e.g. the episode id).
        hand_world_error_m: mean error [m] of reported wrist-relative 3D hand keypoints (module docstring);
            None (default): none are reported.
    """

    scale: float = 1.0
    face_error_iod: float = 0.035
    hand_error_palm: float = 0.1005
    occluded_noise_factor: float = 2.0
    occluded_drop_rate: float = 0.2
    face_miss_rate: float = 0.01
    hand_miss_rate: float = 0.02
    visible_confidence: float = 1.0
    occluded_confidence: float = 0.5
    seed: int = 0
    hand_world_error_m: float | None = None

    def __post_init__(self):
        for name, v in asdict(self).items():
            if name == "hand_world_error_m" and v is None:
                continue
            if name != "seed" and not (math.isfinite(float(v)) and float(v) >= 0.0):
                raise ValueError(f"DetectorModel: {name} = {v} must be finite and >= 0")
        for name in ("occluded_drop_rate", "face_miss_rate", "hand_miss_rate", "visible_confidence",
                     "occluded_confidence"):
            if getattr(self, name) > 1.0:
                raise ValueError(f"DetectorModel: {name} = {getattr(self, name)} must be in [0, 1]")

    def to_dict(self) -> dict:
        return asdict(self)

    def detect(self, face_keypoints2d, face_visible, hand_keypoints2d, hand_visible, image_size, *,
               key=(), hand_joints3d=None) -> Detections:
        """Detector output for T frames from the exact projections and their visibility.

        Args:
            face_keypoints2d: [T, 68, 2] px (NaN behind the camera); face_visible: bool [T, 68].
            hand_keypoints2d: [T, 21, 2] px; hand_visible: bool [T, 21].
            image_size: (W, H) px.
            key: ints mixed into the seed (e.g. (episode id,)): the same key gives the same detections.
            hand_joints3d: the true 3D hand joints [T, 21, 3] [m], read only with ``hand_world_error_m`` set.
        Returns:
            :class:`Detections`; its ``hand_keypoints3d`` [T, 21, 3] [m] (wrist-relative, world axes) is None
            unless ``hand_world_error_m`` is set and ``hand_joints3d`` given. The 2D detections do not depend
            on either (their random numbers are drawn first).
        """
        W, H = (float(s) for s in image_size)
        rng = np.random.default_rng([int(self.seed), *(int(k) for k in np.atleast_1d(key))])
        out, missed = [], []
        for kp, vis, rel, ref, miss in (
                (face_keypoints2d, face_visible, self.face_error_iod, FACE_EYE_CORNERS, self.face_miss_rate),
                (hand_keypoints2d, hand_visible, self.hand_error_palm, HAND_PALM_POINTS, self.hand_miss_rate)):
            kp = np.asarray(kp, np.float64)
            vis = np.asarray(vis, bool)
            if kp.ndim != 3 or kp.shape[2] != 2 or vis.shape != kp.shape[:2]:
                raise ShapeError(f"DetectorModel.detect: keypoints {list(kp.shape)} must be [T, K, 2] and visibility "
                                 f"{list(vis.shape)} [T, K]")
            T, K = vis.shape
            # draw every random number whatever the scale, so scales share one noise pattern
            gauss = rng.standard_normal((T, K, 2))
            drop_u = rng.uniform(size=(T, K))
            miss_u = rng.uniform(size=T)
            size = np.linalg.norm(kp[:, ref[0]] - kp[:, ref[1]], axis=-1)  # [T] px
            size = np.where(np.isfinite(size), size, np.nanmedian(size) if np.isfinite(size).any() else 0.0)
            sigma = self.scale * rel * size / _RAYLEIGH_MEAN  # [T] px per axis
            inside = np.isfinite(kp).all(-1) & (kp[..., 0] >= 0) & (kp[..., 0] <= W) & (kp[..., 1] >= 0) & (kp[..., 1] <= H)
            occluded = inside & ~vis
            factor = np.where(occluded, self.occluded_noise_factor, 1.0)
            noisy = kp + gauss * (sigma[:, None] * factor)[..., None]
            reported = inside & ~(occluded & (drop_u < self.scale * self.occluded_drop_rate))
            missed.append(miss_u < min(1.0, self.scale * miss))  # [T] frames without this detection
            reported &= ~missed[-1][:, None]
            conf = np.where(reported, np.where(occluded, self.occluded_confidence, self.visible_confidence), 0.0)
            out += [np.where(reported[..., None], noisy, np.nan), conf]
        k3, hand_missed = None, missed[1]
        if self.hand_world_error_m is not None and hand_joints3d is not None:
            J = np.asarray(hand_joints3d, np.float64)
            if J.shape != (len(hand_missed), 21, 3):
                raise ShapeError(f"DetectorModel.detect: hand_joints3d {list(J.shape)} must be [T, 21, 3] "
                                 f"(T = {len(hand_missed)})")
            sigma3 = self.scale * float(self.hand_world_error_m) / (2.0 * math.sqrt(2.0 / math.pi))
            k3 = J - J[:, :1] + rng.standard_normal(J.shape) * sigma3
            k3[hand_missed] = np.nan
        return Detections(*out, hand_keypoints3d=k3)
