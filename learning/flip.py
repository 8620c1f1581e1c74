"""Left hands through the right-hand DefConNet by mirroring (paper Sec. 5.1), in NumPy (no torch).

The paper's dataset has right hands only; for a left hand it "flip[s] the image and the corresponding 3D
ground-truth annotations and contact labels horizontally". decafsim does the same in both directions:

- training (:class:`~decafsim.learning.data.FrameDataset`): a left-hand episode's crops are flipped and its labels
  carried into the mirrored world, so one right-hand network learns from both sides;
- inference (:func:`~decafsim.learning.observe.defconnet_on_crops`, :func:`~decafsim.learning.defconnet_predictions`):
  a left-hand episode's crops are flipped, the network predicts for the mirrored (right-hand) world, and the
  predictions are mapped back with the same maps (a reflection is its own inverse).

Conventions (checked against the code that makes the data):

- Images: decafsim puts pixel centres at integer coordinates (:func:`decafsim.data.labels.crop_image`: crop pixel
  c shows image point ``(c + 0.5) / s + x1``, image pixel u is sampled at u), so the horizontal flip of a W px wide
  image moves column c to W - 1 - c, a keypoint x to W - 1 - x and a box [x1, y1, x2, y2] to
  [W - 1 - x2, y1, W - 1 - x1, y2]; a crop's flip is the crop of the flipped image at the flipped box, exactly.
  (Decaf's scripts mirror the camera frame instead, x -> 2 cx - x about the principal point: the same formula
  with W = 2 cx + 1.) Mirrored faces swap their iBUG-68 landmarks left for right (:data:`FACE_KEYPOINT_MIRROR`);
  a mirrored left hand's MediaPipe keypoints are a right hand's in the same order.
- Head: the labels' canonical head frame is FLAME's (metres, Y up, face along +Z, subject's left = +X); the
  mirror is the reflection across the sagittal plane x = x0 (x0 estimated from the template: 0.003 mm on the
  default head, whose sculpted features are unions of a primitive and its mirror image about x = 0). Vertex i of
  the mirrored head is the vertex nearest to vertex i reflected (:func:`head_mirror_map`). Per-vertex contacts are
  permuted by that map, per-vertex deformation vectors permuted and their x negated (the deformation is a
  vector, the plane's offset does not enter).
- Hand: decafsim's left hand is the right one reflected x -> -x in the hand frame with the same vertex order
  (:meth:`decafsim.assets.hand.HandModel.mirrored`; measured: 0.0 m apart), so the hand map is the identity and
  hand contacts are not permuted (:func:`hand_mirror_map` checks it).

The default head's mirror residual (distance from a vertex's reflection to the vertex it maps to) is at most
8.89 mm (6.57 mm off the neck, 5.15 mm on the face regions; mean 1.97 mm), within :data:`HEAD_MIRROR_TOLERANCE`.
Its surface is symmetric (a reflected vertex lies at most 2.18 mm, on average 0.10 mm, from the surface) but its
decimated mesh is not: the two sides are triangulated apart (mean edge 6.2 mm), so the nearest-vertex map is a
resampling, not a permutation, on that head: 81 % of the vertices map to a vertex that maps back to them, and
flipping twice moves a label at most 11.3 mm (to the vertex nearest its nearest). On a mesh with mirrored vertex order (FLAME)
the map is an involution and flipping twice is the identity.
"""

import hashlib

import numpy as np

from decafsim.errors import AssetError, ShapeError

__all__ = ["HEAD_MIRROR_TOLERANCE", "HAND_MIRROR_TOLERANCE", "FACE_KEYPOINT_MIRROR", "HAND_KEYPOINT_MIRROR",
           "MirrorMap", "head_mirror_map", "hand_mirror_map", "default_mirror", "episode_mirror", "episode_hand_side",
           "flip_image", "flip_keypoints", "flip_box", "flip_displacement", "flip_face_contact", "flip_hand_contact",
           "flip_prediction", "union_of_hands"]

#: Largest mirror residual [m] a head may have (the default head's is 8.89 mm: about one vertex spacing, see the docstring).
HEAD_MIRROR_TOLERANCE = 0.010
#: Largest distance [m] between a left hand's vertex and its right counterpart reflected (decafsim's: 0).
HAND_MIRROR_TOLERANCE = 1e-3
#: iBUG-68 landmark of the mirrored face: landmark k of a flipped image is landmark FACE_KEYPOINT_MIRROR[k] of the
#: original (jaw 0-16 reversed, brows 17-21 <-> 26-22, nose bridge kept, nostrils 31-35 reversed, eyes
#: 36-41 <-> 45-42-47-46, outer lips 48-54 and 55-59 reversed, inner lips 60-64 and 65-67 reversed).
FACE_KEYPOINT_MIRROR = np.array([16, 15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0, 26, 25, 24, 23, 22, 21, 20,
                                 19, 18, 17, 27, 28, 29, 30, 35, 34, 33, 32, 31, 45, 44, 43, 42, 47, 46, 39, 38, 37, 36,
                                 41, 40, 54, 53, 52, 51, 50, 49, 48, 59, 58, 57, 56, 55, 64, 63, 62, 61, 60, 67, 66, 65],
                                np.int64)
#: MediaPipe-21 keypoint of the mirrored hand: a flipped left hand is a right hand in the same keypoint order.
HAND_KEYPOINT_MIRROR = np.arange(21, dtype=np.int64)
_REFLECT = np.array([-1.0, 1.0, 1.0])
_MEMO = {}


class MirrorMap:
    """The vertex maps between a left-hand episode's world and its mirror image.

    Attributes:
        head: int64 [V], vertex i of the mirrored head is head vertex ``head[i]`` (nearest to i's reflection).
        head_residual: float64 [V] [m], distance from vertex i's reflection to vertex ``head[i]``.
        plane_offset: x0 [m] of the symmetry plane x = x0 in the canonical head frame.
        hand: int64 [Vh], vertex k of the mirrored (right) hand is vertex ``hand[k]`` of the left one (identity).
    """

    def __init__(self, head, head_residual, plane_offset, hand):
        self.head = np.asarray(head, np.int64)
        self.head_residual = np.asarray(head_residual, np.float64)
        self.plane_offset = float(plane_offset)
        self.hand = np.asarray(hand, np.int64)

    @property
    def max_residual_mm(self) -> float:
        """Largest head mirror residual [mm]."""
        return float(self.head_residual.max()) * 1e3

    @property
    def mutual_fraction(self) -> float:
        """Share of head vertices i with head[head[i]] == i (1 on a mesh with mirrored vertex order)."""
        return float(np.mean(self.head[self.head] == np.arange(len(self.head))))

    def __repr__(self):
        return (f"MirrorMap(V={len(self.head)}, Vh={len(self.hand)}, plane x = {self.plane_offset * 1e3:.3f} mm, "
                f"max residual {self.max_residual_mm:.2f} mm, mutual {self.mutual_fraction:.1%})")


def _nearest(queries, points, chunk: int = 1024):
    """Index int64 [N] of the nearest of ``points`` [M, 3] to each query [N, 3]: scipy's cKDTree when installed, else
    brute force (O(N M), lowest index on ties)."""
    try:
        from scipy.spatial import cKDTree
    except ImportError:
        cKDTree = None
    if cKDTree is not None:
        return np.asarray(cKDTree(points).query(queries)[1], np.int64)
    p2 = np.einsum("ij,ij->i", points, points)
    out = np.empty(len(queries), np.int64)
    for s in range(0, len(queries), chunk):
        q = queries[s : s + chunk]
        out[s : s + chunk] = np.argmin(p2[None, :] - 2.0 * q @ points.T, axis=1)
    return out


def head_mirror_map(template, *, tolerance: float = HEAD_MIRROR_TOLERANCE, source: str = "head"):
    """The mirror map of a head template in the canonical head frame: (index int64 [V], residual float64 [V] [m], x0 [m]).

    The symmetry plane is x = x0 (the canonical frame's left-right axis), x0 refined three times as the median of
    (x_i + x_j) / 2 over the vertex pairs (i, j = nearest to i's reflection), starting at 0. The map sends vertex i to
    the vertex nearest to its reflection; the residual is that distance.

    Args:
        template: the head's canonical (unposed) vertices [V, 3] [m].
        tolerance: largest residual allowed [m] (:data:`HEAD_MIRROR_TOLERANCE`).
        source: name of the head for the error message.

    Raises:
        ShapeError: template not [V, 3] with V >= 1.
        AssetError: a residual above ``tolerance`` (the head is not mirror-symmetric across x = x0).
    """
    V = np.asarray(template, np.float64)
    if V.ndim != 2 or V.shape[1] != 3 or len(V) == 0:
        raise ShapeError(f"head_mirror_map ({source}): template has shape {list(V.shape)}, expected [V, 3]")
    x0 = 0.0
    for _ in range(3):
        idx = _nearest(V * _REFLECT + [2.0 * x0, 0.0, 0.0], V)
        x0 = float(np.median(0.5 * (V[:, 0] + V[idx, 0])))
    R = V * _REFLECT + [2.0 * x0, 0.0, 0.0]
    idx = _nearest(R, V)
    res = np.linalg.norm(R - V[idx], axis=1)
    worst = int(np.argmax(res))
    if res[worst] > float(tolerance):
        raise AssetError(f"{source}: not mirror-symmetric across x = {x0 * 1e3:.2f} mm (vertex {worst} reflected lies "
                         f"{res[worst] * 1e3:.1f} mm from the nearest vertex, tolerance {float(tolerance) * 1e3:.1f} mm); "
                         "a left hand cannot be flipped into the right-hand frame on this head")
    return idx, res, x0


def hand_mirror_map(right_template, left_template, *, tolerance: float = HAND_MIRROR_TOLERANCE,
                    source: str = "hand") -> np.ndarray:
    """The left <-> right hand vertex correspondence, int64 [Vh]: the identity, checked.

    Args:
        right_template, left_template: the two hands' rest vertices [Vh, 3] [m] in the hand frame.
        tolerance: largest |left_k - reflect(right_k)| allowed [m].

    Raises:
        AssetError: vertex counts differ or a left vertex is farther than ``tolerance`` from its right counterpart
            reflected x -> -x (the hands do not share their vertex order mirrored).
    """
    Rt, Lt = np.asarray(right_template, np.float64), np.asarray(left_template, np.float64)
    if Rt.shape != Lt.shape or Rt.ndim != 2 or Rt.shape[1:] != (3,):
        raise AssetError(f"{source}: right hand {list(Rt.shape)} and left hand {list(Lt.shape)} vertices differ; "
                         "flipping needs a mirrored pair of one topology")
    gap = np.linalg.norm(Lt - Rt * _REFLECT, axis=1)
    if gap.size and gap.max() > float(tolerance):
        raise AssetError(f"{source}: left vertex {int(np.argmax(gap))} lies {gap.max() * 1e3:.2f} mm from the reflected "
                         f"right vertex (tolerance {float(tolerance) * 1e3:.2f} mm); the hands do not share their vertex "
                         "order mirrored (default_hand('left') is default_hand('right') mirrored)")
    return np.arange(len(Lt), dtype=np.int64)


def _template_key(V) -> str:
    a = np.ascontiguousarray(V, np.float64)
    return hashlib.sha256(a.tobytes() + str(a.shape).encode()).hexdigest()


def _mirror(head_template, right_hand, left_hand, source) -> MirrorMap:
    key = (_template_key(head_template), _template_key(right_hand), _template_key(left_hand))
    if key not in _MEMO:
        idx, res, x0 = head_mirror_map(head_template, source=source)
        _MEMO[key] = MirrorMap(idx, res, x0, hand_mirror_map(right_hand, left_hand, source=source))
    return _MEMO[key]


def default_mirror() -> MirrorMap:
    """The :class:`MirrorMap` of decafsim's default head and hands (memoised)."""
    from decafsim.assets import default_hand, default_head

    return _mirror(default_head().V, default_hand("right").v_template, default_hand("left").v_template,
                   "decafsim's default head")


def episode_hand_side(episode) -> str:
    """"right" or "left": the side of an episode's hand (episode.json ``hand_side``, its generator parameters',
    else "right", as a Decaf release)."""
    meta = getattr(episode, "meta", None) or {}
    side = (meta.get("hand_side") or meta.get("params", {}).get("params", {}).get("hand_side")
            or meta.get("generator", {}).get("hand_side") or "right")
    if side not in ("right", "left"):
        raise ShapeError(f"episode {getattr(episode, 'id', '?')}: hand_side {side!r} is not 'right' or 'left'")
    return side


def episode_mirror(episode, head_vertex_count: int, hand_vertex_count: int) -> MirrorMap:
    """The :class:`MirrorMap` of an episode's head and hand models (:func:`decafsim.io.decaf.episode_models`); the
    right hand it maps to is decafsim's right hand for decafsim's left one, else the episode's hand mirrored.

    Raises:
        AssetError: the models have other vertex counts than ``head_vertex_count`` / ``hand_vertex_count`` (the
            episode's labels), or are not mirror images (:func:`head_mirror_map`, :func:`hand_mirror_map`).
    """
    from decafsim.assets import default_hand
    from decafsim.io.decaf import episode_models

    models = episode_models(episode)
    head, hand = getattr(models.head, "model", models.head), models.hand
    counts = (int(head.vertex_count), int(hand.vertex_count))
    if counts != (int(head_vertex_count), int(hand_vertex_count)):
        raise AssetError(f"episode {getattr(episode, 'id', '?')}: its labels have {head_vertex_count} head / "
                         f"{hand_vertex_count} hand vertices, its models {counts[0]} / {counts[1]}; no mirror map for "
                         "this topology, so its left hand cannot be flipped (train on right-hand episodes)")
    other = "right" if hand.side == "left" else "left"
    twin = default_hand(other) if hand is default_hand(hand.side) else hand.mirrored()
    right, left = (twin, hand) if hand.side == "left" else (hand, twin)
    return _mirror(head.v_template, right.v_template, left.v_template, f"episode {getattr(episode, 'id', '?')}'s head")


# ---------------------------------------------------------------------------------------------- flips
def flip_image(images, *, axis: int = -2) -> np.ndarray:
    """Horizontal flip (column c -> W - 1 - c), a contiguous copy of the same dtype and shape.

    Args:
        images: [..., H, W, C] (decafsim's channel-last stacks and crops; ``axis=-2``) or [..., H, W] (``axis=-1``).
    """
    return np.ascontiguousarray(np.flip(np.asarray(images), axis=axis))


def flip_keypoints(keypoints, width, *, order=None) -> np.ndarray:
    """Keypoints of the horizontally flipped image, float64 [..., K, 2] px: x -> width - 1 - x, y kept, NaN kept.

    Args:
        keypoints: [..., K, 2] px (pixel centres at integers, as decafsim's images and crops).
        width: image (or crop) width W [px]; pass 2 cx + 1 to mirror about a principal point cx.
        order: optional int [K]: keypoint k of the result is keypoint ``order[k]`` reflected
            (:data:`FACE_KEYPOINT_MIRROR` for iBUG-68 faces; None or :data:`HAND_KEYPOINT_MIRROR` for hands).
    """
    k = np.array(keypoints, np.float64)
    if k.ndim < 2 or k.shape[-1] != 2:
        raise ShapeError(f"flip_keypoints: keypoints have shape {list(k.shape)}, expected [..., K, 2]")
    if order is not None:
        order = np.asarray(order, np.int64)
        if order.shape != (k.shape[-2],):
            raise ShapeError(f"flip_keypoints: order has shape {list(order.shape)}, expected [{k.shape[-2]}]")
        k = k[..., order, :]
    k[..., 0] = float(width) - 1.0 - k[..., 0]
    return k


def flip_box(box, width) -> np.ndarray:
    """Boxes [..., 4] = [x1, y1, x2, y2] px of the flipped image, float64: [W - 1 - x2, y1, W - 1 - x1, y2]; a
    missing box (all -1) stays missing."""
    b = np.array(box, np.float64)
    if b.shape[-1:] != (4,):
        raise ShapeError(f"flip_box: box has shape {list(b.shape)}, expected [..., 4]")
    out = b.copy()
    out[..., 0], out[..., 2] = float(width) - 1.0 - b[..., 2], float(width) - 1.0 - b[..., 0]
    missing = np.all(b == -1, axis=-1)
    out[missing] = -1.0
    return out


def _check(values, n, what, trailing=()):
    a = np.asarray(values)
    if a.ndim < 1 + len(trailing) or a.shape[a.ndim - 1 - len(trailing):] != (n, *trailing):
        want = ", ".join(["...", str(n), *map(str, trailing)])
        raise ShapeError(f"{what}: shape {list(a.shape)}, the mirror map has [{want}]")
    return a


def flip_displacement(displacement, mirror: MirrorMap) -> np.ndarray:
    """Per-vertex deformation vectors [..., V, 3] [m] (canonical head frame) in the mirrored world, same dtype:
    d'_i = reflect(d_{head[i]}), reflect(x, y, z) = (-x, y, z). The same call maps a mirrored prediction back."""
    d = _check(displacement, len(mirror.head), "flip_displacement: displacement", (3,))
    out = d[..., mirror.head, :].copy()
    out[..., 0] *= -1
    return out


def flip_face_contact(contact, mirror: MirrorMap) -> np.ndarray:
    """Per-head-vertex contacts [..., V] (0 / 1 or probabilities) in the mirrored world: c'_i = c_{head[i]}."""
    return _check(contact, len(mirror.head), "flip_face_contact: contact")[..., mirror.head].copy()


def flip_hand_contact(contact, mirror: MirrorMap) -> np.ndarray:
    """Per-hand-vertex contacts [..., Vh] in the mirrored world: c'_k = c_{hand[k]} (the identity for decafsim)."""
    return _check(contact, len(mirror.hand), "flip_hand_contact: contact")[..., mirror.hand].copy()


def flip_prediction(prediction: dict, mirror: MirrorMap) -> dict:
    """A dict with ``displacement`` [..., V, 3], ``face_contact`` [..., V], ``hand_contact`` [..., Vh] (labels or a
    DefConNet prediction) carried through the mirror; other keys are kept."""
    out = dict(prediction)
    out["displacement"] = flip_displacement(prediction["displacement"], mirror)
    out["face_contact"] = flip_face_contact(prediction["face_contact"], mirror)
    out["hand_contact"] = flip_hand_contact(prediction["hand_contact"], mirror)
    return out


def union_of_hands(predictions) -> dict:
    """One prediction per hand -> the face's: "one prediction per hand and their union" (the paper's Fig. 2, 10).

    Args:
        predictions: list of dicts, one per hand, each in the episode's own (unflipped) frame: ``displacement``
            [T, V, 3] [m], ``face_contact`` [T, V], ``hand_contact`` [T, Vh_k].

    Returns:
        dict ``face_contact`` [T, V]: the union, max over the hands (for 0 / 1 labels the logical or; thresholding
        probabilities at 0.5 commutes with it); ``displacement`` [T, V, 3]: per vertex the longest of the hands'
        vectors (each hand deforms its own contact region; the first hand on ties); ``hand_contact``: list of the
        hands' [T, Vh_k], in order.

    Raises:
        ShapeError: no hand, or hands whose face arrays differ in shape.
    """
    preds = list(predictions)
    if not preds:
        raise ShapeError("union_of_hands: no hand prediction; pass one dict per hand")
    disp = [np.asarray(p["displacement"]) for p in preds]
    face = [np.asarray(p["face_contact"]) for p in preds]
    if any(d.shape != disp[0].shape for d in disp) or any(f.shape != face[0].shape for f in face) \
            or disp[0].shape[:-1] != face[0].shape:
        raise ShapeError(f"union_of_hands: the hands' face predictions differ in shape "
                         f"({[list(d.shape) for d in disp]}, {[list(f.shape) for f in face]})")
    stack = np.stack(disp)  # [n, T, V, 3]
    pick = np.argmax(np.linalg.norm(stack, axis=-1), axis=0)  # [T, V]
    longest = np.take_along_axis(stack, pick[None, ..., None], axis=0)[0]
    return {"displacement": longest, "face_contact": np.max(np.stack(face), axis=0),
            "hand_contact": [np.asarray(p["hand_contact"]) for p in preds]}
