"""Fit inputs from observations only: what a monocular capture system sees of an episode (paper Sec. 3).

:func:`observe_episode` builds :class:`~decafsim.learning.fitting.FitInputs` from

- the images: the RGB frames (pictures) and the face and hand crops DefConNet reads;
- the 2D keypoints a detector reports (:class:`~decafsim.learning.detector.DetectorModel` applied to
  the stored projections and visibility: the stand-in for running MediaPipe / a face-landmark
  detector on the image);
- the calibrated camera (K and extrinsics) and the head model's landmark vertices;
- DefConNet's predicted deformation p0 and contact probabilities c_f, c_h (:func:`defconnet_on_crops`,
  windows of the network's T frames ending at each fitted frame, the neck masked). DefConNet is a right-hand
  network: a left-hand episode's crops are flipped, predicted and the predictions mapped back
  (:mod:`decafsim.learning.flip`); :func:`defconnet_on_hands` predicts once per hand and takes their union.

DePriNet's depth prior is drawn inside the fit from these keypoints (the same confidences, Theta);
the start comes from the keypoints alone (``fit_sequence(init=None)``,
:func:`~decafsim.learning.fit_init.default_init`, with the flat hand: no 3D keypoints).

Nothing else of the episode is read: :data:`OBSERVED_LABELS` and :data:`OBSERVED_IMAGES` (and, with
``known_shapes``, the subject's identity, :data:`CALIBRATION_LABELS`; with a detector that reports 3D hand
keypoints, :data:`DETECTOR_3D_LABELS` through its noise) are the only
arrays :func:`observe_episode` touches, and ``FitInputs.ground_truth`` is None. The ground truth
(vertices, parameters, displacement, contacts, 3D joints) cannot reach the fit from here; the
capture benchmark's tests corrupt all of it and check that the fit's output is bitwise unchanged.
"""

import time

import numpy as np
import torch

from decafsim.errors import DecafsimError, ShapeError

from .data import window_frames
from .fitting import FitInputs
from .flip import episode_hand_side, episode_mirror, flip_image, flip_prediction, union_of_hands

__all__ = ["OBSERVED_LABELS", "OBSERVED_IMAGES", "CALIBRATION_LABELS", "DETECTOR_3D_LABELS", "observe_episode", "defconnet_on_crops",
           "defconnet_on_hands"]

#: The label arrays a capture system has: the keypoints (the detector's input), the camera, the landmark vertices.
OBSERVED_LABELS = ("face_keypoints2d", "face_keypoints_visible", "hand_keypoints2d", "hand_keypoints_visible",
                   "camera_K", "camera_world_to_camera", "face_landmark_indices")
#: The image stacks it reads.
OBSERVED_IMAGES = ("rgb", "face_crop", "hand_crop")
#: The subject's identity, read only with ``known_shapes``: the paper assumes "the face identity and hand shape
#: parameters are known" (Sec. 3), a per-subject calibration rather than a per-frame observation.
CALIBRATION_LABELS = ("head_param_shape", "hand_param_shape")
#: What the detector model turns into 3D hand keypoints, read only when it reports them
#: (``DetectorModel.hand_world_error_m``: MediaPipe's world landmarks, the paper's optional hand start).
DETECTOR_3D_LABELS = ("hand_joints3d",)


def _crops_tensor(crops, size):
    """uint8 [N, S, S, 3] -> float [N, 3, size, size] in [0, 1] (the resampling of FrameDataset)."""
    x = torch.from_numpy(np.ascontiguousarray(crops)).permute(0, 3, 1, 2).to(torch.float32) / 255.0
    if size != x.shape[-1]:
        x = torch.nn.functional.interpolate(x, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
    return x


@torch.no_grad()
def defconnet_on_crops(model, face_crops, hand_crops, frames, *, image_size: int, neck_mask=None, contact_mask=None,
                       batch: int = 8, hand_side: str = "right", mirror=None) -> dict:
    """DefConNet's outputs for the given frames of one episode, from its crops alone.

    Args:
        model: a :class:`~decafsim.learning.networks.DefConNet` (evaluation mode is set here).
        face_crops, hand_crops: uint8 [T_all, S, S, 3], every frame of the episode.
        frames: int [T] frames to predict; the window of the network's T frames ends at each (frames before
            the start repeat frame 0, as in training).
        image_size: crop side P [px] the network was trained on.
        neck_mask: optional bool [V]: vertices whose deformation is set to 0, and their contact too unless
            ``contact_mask`` is given (the neck, as Decaf zeroes FLAME's neck).
        contact_mask: optional bool [V]: vertices whose contact is set to 0 (a Decaf release zeroes its head
            contacts on ``neck_idx``, other vertices than the deformation's ``FLAME_neck_idx``).
        batch: windows per forward pass.
        hand_side: "right", or "left": the crops are flipped horizontally before the network and its predictions
            mapped back through ``mirror`` (a :class:`~decafsim.learning.flip.MirrorMap`) before the masks.

    Returns:
        dict ``displacement`` float64 [T, V, 3] [m] (canonical head frame), ``face_contact`` [T, V] and
        ``hand_contact`` [T, Vh] probabilities, ``seconds`` (wall time of the network, flips included).

    Raises:
        ShapeError: a mask of another length than the network's head, a ``hand_side`` other than right / left, or
            a left hand without ``mirror``.
    """
    model.eval()
    if hand_side not in ("right", "left") or (hand_side == "left" and mirror is None):
        raise ShapeError(f"defconnet_on_crops: hand_side {hand_side!r} with mirror {type(mirror).__name__}; pass 'right', "
                         "or 'left' with the head's MirrorMap (decafsim.learning.flip.episode_mirror)")
    T_net = int(model.sequence_length)
    frames = np.asarray(frames, np.int64).reshape(-1)
    t0 = time.perf_counter()
    windows = np.stack([window_frames(int(t), T_net) for t in frames])  # [T, T_net]
    if hand_side == "left":  # into the right-hand frame the network was trained in
        face_crops, hand_crops = flip_image(face_crops), flip_image(hand_crops)
    # every frame of the windows is encoded once (consecutive windows share T_net - 1 frames: T_net x fewer encoder
    # passes than DefConNet.forward on each window; in evaluation mode an encoder's output for a frame does not
    # depend on the rest of its batch), then the windows' features, frame-major as DefConNet.forward, are decoded
    needed = np.unique(windows)
    chunk = max(int(batch), 1) * T_net  # the frames one batch of windows encodes
    feats = []
    for s in range(0, len(needed), chunk):
        idx = needed[s : s + chunk]
        feats.append(torch.cat([model.face_encoder(_crops_tensor(face_crops[idx], image_size)),
                                model.hand_encoder(_crops_tensor(hand_crops[idx], image_size))], dim=1))
    features = torch.cat(feats)[torch.from_numpy(np.searchsorted(needed, windows))].reshape(len(frames), -1)
    outs = {"displacement": [], "face_contact": [], "hand_contact": []}
    for s in range(0, len(frames), max(int(batch), 1)):
        f = features[s : s + max(int(batch), 1)]
        disp = model.deformation_decoder(f).view(-1, model.face_vertex_count, 3) * model.displacement_unit
        outs["displacement"].append(disp.double())
        outs["face_contact"].append(torch.sigmoid(model.face_contact_decoder(f)).double())
        outs["hand_contact"].append(torch.sigmoid(model.hand_contact_decoder(f)).double())
    res = {k: torch.cat(v).numpy() for k, v in outs.items()}
    if hand_side == "left":  # the predictions of the mirrored world, back in the episode's
        res = flip_prediction(res, mirror)
    contact_mask = neck_mask if contact_mask is None else contact_mask
    for name, mask, key in (("neck_mask", neck_mask, "displacement"), ("contact_mask", contact_mask, "face_contact")):
        if mask is None:
            continue
        m = np.asarray(mask, bool)
        if m.shape != (res["face_contact"].shape[1],):
            raise ShapeError(f"defconnet_on_crops: {name} has shape {list(m.shape)}, the network predicts "
                             f"{res['face_contact'].shape[1]} head vertices")
        res[key][:, m] = 0.0
    res["seconds"] = time.perf_counter() - t0
    return res


def defconnet_on_hands(model, face_crops, hands, frames, *, image_size: int, mirror=None, neck_mask=None,
                       contact_mask=None, batch: int = 8) -> dict:
    """DefConNet once per hand on the same face crops, and their union (paper Fig. 2: "one prediction per hand").

    Args:
        model, face_crops, frames, image_size, neck_mask, contact_mask, batch: as :func:`defconnet_on_crops`.
        hands: list of (side, hand_crops uint8 [T_all, S, S, 3]), side "right" or "left".
        mirror: the head's :class:`~decafsim.learning.flip.MirrorMap` (needed when a hand is left).

    Returns:
        dict ``displacement`` [T, V, 3] [m] and ``face_contact`` [T, V]: the union of the hands'
        (:func:`~decafsim.learning.flip.union_of_hands`); ``hand_contact``: list of [T, Vh], one per hand;
        ``hands``: the per-hand dicts of :func:`defconnet_on_crops`; ``seconds``: their total.
    """
    per = [defconnet_on_crops(model, face_crops, crops, frames, image_size=image_size, neck_mask=neck_mask,
                              contact_mask=contact_mask, batch=batch, hand_side=side, mirror=mirror) for side, crops in hands]
    out = union_of_hands(per)
    out["hands"], out["seconds"] = per, float(sum(p["seconds"] for p in per))
    return out


def observe_episode(episode, *, detector, vertex_counts, defconnet=None, defconnet_image_size=None, frames=None,
                    neck_mask=None, contact_mask=None, pictures: bool = True, known_shapes: bool = False):
    """:class:`~decafsim.learning.fitting.FitInputs` of an episode from observations only (module docstring).

    Args:
        episode: a :class:`decafsim.data.dataset.Episode` (only :data:`OBSERVED_LABELS`, :data:`OBSERVED_IMAGES`,
            its id, ``meta["image_size"]`` and the side of its hand, ``hand_side``, are read; a left hand goes
            through DefConNet flipped, with the mirror map of the episode's head model).
        detector: the :class:`~decafsim.learning.detector.DetectorModel` (seeded with the episode id).
        vertex_counts: (V, Vh) of the head and hand models the fit uses.
        defconnet: a DefConNet, or None: no contacts (all 0) and no deformation (p0 = 0), the keypoint-only
            benchmark's inputs.
        defconnet_image_size: crop side the network reads [px] (None: the stored crop size).
        frames: frame indices to fit (None: all).
        neck_mask: bool [V], vertices DefConNet's deformation (and, without ``contact_mask``, contact) is zeroed on.
        contact_mask: bool [V], vertices DefConNet's head contact is zeroed on (None: ``neck_mask``).
        pictures: also keep the RGB frames (``FitInputs.rgb``, pictures only).
        known_shapes: also read :data:`CALIBRATION_LABELS`, the subject's identity, into ``FitInputs.head_shape`` /
            ``hand_shape`` (the paper's protocol; the fit then holds them fixed).

    Returns:
        (inputs, network_seconds): the FitInputs (``ground_truth`` None) and DefConNet's wall time [s] (0 without it).

    Raises:
        DecafsimError: an episode without the observed arrays; ShapeError: frames out of range.
    """
    labels = episode.labels
    missing = [k for k in OBSERVED_LABELS if k not in labels]
    if missing:
        raise DecafsimError(f"episode {episode.id}: no {missing} in its labels; the observation needs them "
                            "(regenerate with `decafsim generate`)")
    L = {k: np.asarray(labels[k]) for k in OBSERVED_LABELS}
    T_all = len(L["face_keypoints2d"])
    sel = np.arange(T_all) if frames is None else np.asarray(frames, np.int64).reshape(-1)
    if len(sel) == 0 or sel.min() < 0 or sel.max() >= T_all:
        raise ShapeError(f"observe_episode (episode {episode.id}): frames {sel.tolist()} outside 0..{T_all - 1}")
    W, H = (int(s) for s in episode.meta.get("image_size", (0, 0)))
    joints3d = None
    if getattr(detector, "hand_world_error_m", None) is not None:  # the detector reports 3D hand keypoints
        if DETECTOR_3D_LABELS[0] not in labels:
            raise DecafsimError(f"episode {episode.id}: no {DETECTOR_3D_LABELS[0]} in its labels; the detector's 3D "
                                "hand keypoints need them")
        joints3d = np.asarray(labels[DETECTOR_3D_LABELS[0]], np.float64)
    det = detector.detect(L["face_keypoints2d"], L["face_keypoints_visible"], L["hand_keypoints2d"],
                          L["hand_keypoints_visible"], (W, H), key=(episode.id,), hand_joints3d=joints3d)
    V, Vh = (int(n) for n in vertex_counts)
    seconds = 0.0
    if defconnet is not None:
        fc = episode.images("face_crop")
        size = int(defconnet_image_size or fc.shape[1])
        side = episode_hand_side(episode)
        mirror = episode_mirror(episode, V, Vh) if side == "left" else None
        pred = defconnet_on_crops(defconnet, fc, episode.images("hand_crop"), sel, image_size=size, neck_mask=neck_mask,
                                  contact_mask=contact_mask, hand_side=side, mirror=mirror)
        seconds = pred.pop("seconds")
        disp, c_f, c_h = pred["displacement"], pred["face_contact"], pred["hand_contact"]
    else:
        disp, c_f, c_h = np.zeros((len(sel), V, 3)), np.zeros((len(sel), V)), np.zeros((len(sel), Vh))
    pick = lambda a: np.asarray(a, np.float64)[sel]  # noqa: E731
    inputs = FitInputs(face_keypoints2d=pick(det.face_keypoints2d), face_confidence=pick(det.face_confidence),
                       hand_keypoints2d=pick(det.hand_keypoints2d), hand_confidence=pick(det.hand_confidence),
                       camera_K=pick(L["camera_K"]), world_to_camera=pick(L["camera_world_to_camera"]),
                       image_size=(W, H), face_landmark_indices=np.asarray(L["face_landmark_indices"], np.int64),
                       face_contact=c_f, hand_contact=c_h, displacement0=disp, ground_truth=None,
                       source=f"{getattr(episode, 'path', '')} episode {episode.id} (observations only)",
                       hand_keypoints3d=None if det.hand_keypoints3d is None else pick(det.hand_keypoints3d),
                       rgb=episode.images("rgb")[sel] if pictures else None)
    if known_shapes:
        missing = [k for k in CALIBRATION_LABELS if k not in labels]
        if missing:
            raise DecafsimError(f"episode {episode.id}: no {missing} in its labels; known shapes need them")
        shapes = [np.atleast_2d(np.asarray(labels[k], np.float64)) for k in CALIBRATION_LABELS]  # [S] or [T, S]
        if any(np.ptp(a, axis=0).max(initial=0.0) > 0 for a in shapes):
            raise DecafsimError(f"episode {episode.id}: its identity changes over the episode; known shapes need one "
                                "(fit them instead: --fitted-shapes)")
        inputs.head_shape, inputs.hand_shape = shapes[0][0].copy(), shapes[1][0].copy()
    if disp.shape[1:] != (V, 3) or c_h.shape[1] != Vh:
        raise ShapeError(f"observe_episode (episode {episode.id}): DefConNet predicts {disp.shape[1]} head / {c_h.shape[1]} "
                         f"hand vertices, the models have {V} / {Vh}; use a network trained on this topology")
    return inputs, seconds

