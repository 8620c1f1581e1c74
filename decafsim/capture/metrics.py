"""The paper's capture metrics (Sec. 5.3, Tables 2, 3 and 4), numpy only.

Each function takes one episode's arrays (T frames, V head vertices, Vh hand vertices; metres) and
returns per-frame values (reduced over vertices first) or counts, so that a benchmark pools many
episodes frame-weighted: :func:`pooled_mean` of the per-frame values of every frame of every episode,
and sums of counts for the ratios (:func:`non_collision_pct`, :func:`touchness_pct`,
:func:`contact_scores`). Lengths come back in millimetres, ratios in per cent, contact scores as
fractions in [0, 1] (as the paper's Table 4). Undefined values (no frame with ground-truth contact,
zero denominators) are None, never a number chosen to look good.

Inside/outside of the hand against the face uses decafsim's winding-number signed distance
(:func:`decafsim.data.labels.mesh_signed_distance`, robust on FLAME's open neck), with a search radius
that covers the whole frame, so no depth is cut off.
"""

import numpy as np

from ..errors import ShapeError

__all__ = [
    "TOUCH_DISTANCE", "DEFORMATION_THRESHOLD", "CONTACT_THRESHOLD",
    "pve_frames", "pve_rel_frames", "defe_frames", "defe_plus_sums", "hand_face_signed_distance",
    "col_dist_frames", "collision_frames", "touching_frames", "ground_truth_contact_frames",
    "non_collision_pct", "touchness_pct", "f_score_pct", "contact_counts", "contact_scores", "pooled_mean",
]

TOUCH_DISTANCE = 5e-3
"""[m] a hand vertex nearer than this to the face surface (or inside it) touches it (paper Sec. 5.3, Touchness)."""
DEFORMATION_THRESHOLD = 5e-3
"""[m] +DefE scores the vertices whose true deformation is longer than this (paper Table 3)."""
CONTACT_THRESHOLD = 0.5
"""A contact probability above this is a predicted contact (Table 4)."""


def _points(a, name, lead=None):
    a = np.asarray(a, np.float64)
    if a.ndim != 3 or a.shape[-1] != 3 or (lead is not None and a.shape[:2] != lead):
        want = "[T, N, 3]" if lead is None else f"[{lead[0]}, {lead[1]}, 3]"
        raise ShapeError(f"'{name}' must have shape {want} [m], got {a.shape}")
    return a


def _mask(face_mask, count):
    if face_mask is None:
        return np.ones(count, bool)
    m = np.asarray(face_mask, bool)
    if m.shape != (count,) or not m.any():
        raise ShapeError(f"'face_mask' must be a boolean [{count}] with at least one True, got shape {m.shape}")
    return m


def pve_frames(pred_face, true_face, pred_hand, true_hand, face_mask=None) -> dict:
    """Per-vertex error (PVE) per frame [mm], camera frame (Table 2, PVE).

    ``pve`` is the mean Euclidean distance over the scored face vertices and all hand vertices together
    (one pool of V' + Vh vertices, V' = face_mask.sum()), ``face`` over the scored face vertices only,
    ``hand`` over the hand vertices only.

    Args:
        pred_face, true_face: head vertices [m], [T, V, 3].
        pred_hand, true_hand: hand vertices [m], [T, Vh, 3].
        face_mask: bool [V], the face vertices scored (the neck masked); None scores all.

    Returns:
        {"pve", "face", "hand"}: float64 [T] each [mm]; pool frames with :func:`pooled_mean`.
    """
    tf = _points(true_face, "true_face")
    pf = _points(pred_face, "pred_face", tf.shape[:2])
    th = _points(true_hand, "true_hand")
    ph = _points(pred_hand, "pred_hand", th.shape[:2])
    if th.shape[0] != tf.shape[0]:
        raise ShapeError(f"face and hand must have the same frame count, got {tf.shape[0]} and {th.shape[0]}")
    m = _mask(face_mask, tf.shape[1])
    df = np.linalg.norm(pf[:, m] - tf[:, m], axis=-1) * 1e3
    dh = np.linalg.norm(ph - th, axis=-1) * 1e3
    return {"pve": (df.sum(1) + dh.sum(1)) / (df.shape[1] + dh.shape[1]), "face": df.mean(1), "hand": dh.mean(1)}


def pve_rel_frames(pred_face, true_face, pred_hand, true_hand, face_mask=None) -> dict:
    """PVE† per frame [mm] (Table 2): :func:`pve_frames` after translating face and hand of the prediction
    by minus the prediction's face centre, and those of the truth by minus the truth's face centre.

    The face centre is the mean of the scored face vertices (``face_mask``) of that frame, so PVE† sees
    the face's shape and the hand's position relative to the face, not where the head is.
    """
    tf = _points(true_face, "true_face")
    pf = _points(pred_face, "pred_face", tf.shape[:2])
    m = _mask(face_mask, tf.shape[1])
    c_pred = pf[:, m].mean(1, keepdims=True)
    c_true = tf[:, m].mean(1, keepdims=True)
    return pve_frames(pf - c_pred, tf - c_true, _points(pred_hand, "pred_hand") - c_pred,
                      _points(true_hand, "true_hand") - c_true, m)


def defe_frames(pred_displacement, true_displacement, face_mask=None) -> np.ndarray:
    """Deformation error (DefE) per frame [mm] (Table 3): mean over the scored face vertices of
    |p - p_hat|, the Euclidean distance of the predicted and the true per-vertex displacement
    (canonical head frame). A row that predicts no deformation passes zeros (the paper's "*").

    Args: pred_displacement, true_displacement: [T, V, 3] [m]; face_mask: bool [V] or None.
    Returns: float64 [T] [mm].
    """
    t = _points(true_displacement, "true_displacement")
    p = _points(pred_displacement, "pred_displacement", t.shape[:2])
    m = _mask(face_mask, t.shape[1])
    return np.linalg.norm(p[:, m] - t[:, m], axis=-1).mean(1) * 1e3


def defe_plus_sums(pred_displacement, true_displacement, face_mask=None, *,
                   threshold: float = DEFORMATION_THRESHOLD) -> tuple:
    """+DefE's sums (Table 3): (sum of |p - p_hat| [mm], count) over the (frame, scored vertex) pairs whose
    true displacement is longer than ``threshold`` [m] (strictly, 5 mm).

    +DefE = sum / count, pooled over every such pair of every frame and episode (a frame counts as many
    times as it has deformed vertices); None when the count is 0 (nothing deformed that far).
    """
    t = _points(true_displacement, "true_displacement")
    p = _points(pred_displacement, "pred_displacement", t.shape[:2])
    m = _mask(face_mask, t.shape[1])
    moved = np.linalg.norm(t[:, m], axis=-1) > threshold
    err = np.linalg.norm(p[:, m] - t[:, m], axis=-1)[moved] * 1e3
    return float(err.sum()), int(moved.sum())


def hand_face_signed_distance(face_vertices, face_faces, hand_vertices, *, device=None) -> np.ndarray:
    """Signed distance [m] of every hand vertex to the face mesh, per frame, negative inside, float64 [T, Vh].

    Inside/outside from the generalised winding number of the triangles ``face_faces`` [F, 3] on
    ``face_vertices`` [T, V, 3] (the predicted, deformed head; robust on the open neck). The search radius
    of each frame is the diagonal of the box around that frame's face and hand vertices (plus 1 mm), which
    no nearest-surface distance can exceed: every depth is found, none is cut off.

    Args:
        face_vertices: [T, V, 3] [m]; face_faces: int [F, 3]; hand_vertices: [T, Vh, 3] [m].
        device: Warp device of the query (None: Warp's default).
    """
    from ..data.labels import mesh_signed_distance

    fv = _points(face_vertices, "face_vertices")
    hv = _points(hand_vertices, "hand_vertices")
    faces = np.asarray(face_faces)
    if faces.ndim != 2 or faces.shape[1] != 3 or not len(faces) or ((faces < 0) | (faces >= fv.shape[1])).any():
        raise ShapeError(f"'face_faces' must be int [F, 3] with indices in [0, {fv.shape[1]}), got shape {faces.shape}")
    if hv.shape[0] != fv.shape[0]:
        raise ShapeError(f"face and hand must have the same frame count, got {fv.shape[0]} and {hv.shape[0]}")
    out = np.empty(hv.shape[:2])
    for t in range(fv.shape[0]):
        both = np.concatenate([fv[t], hv[t]])
        radius = float(np.linalg.norm(both.max(0) - both.min(0))) + 1e-3
        out[t] = mesh_signed_distance(hv[t], fv[t], faces, search_radius=radius, device=device)
    if not np.isfinite(out).all():  # cannot happen with the radius above; a broken mesh query would
        raise ShapeError("hand-face signed distance is not finite; check the face mesh for degenerate triangles")
    return out


def _distances(signed_distance):
    sd = np.asarray(signed_distance, np.float64)
    if sd.ndim != 2:
        raise ShapeError(f"signed distances must have shape [T, Vh] [m], got {sd.shape}")
    return sd


def col_dist_frames(signed_distance) -> np.ndarray:
    """Collision distance (Col. Dist.) per frame [mm] (Table 2): the penetration depth max(0, -d) of every hand
    vertex inside the face, averaged over all Vh hand vertices (those outside count 0). No depth cut-off.

    Args: signed_distance: [T, Vh] [m] from :func:`hand_face_signed_distance`. Returns: float64 [T] [mm].
    """
    return np.maximum(-_distances(signed_distance), 0.0).mean(1) * 1e3


def collision_frames(signed_distance) -> np.ndarray:
    """bool [T]: the frame has a hand-face collision, i.e. at least one hand vertex strictly inside the face
    (signed distance < 0). No tolerance: a vertex 0.1 mm inside is a collision."""
    return (_distances(signed_distance) < 0.0).any(1)


def touching_frames(signed_distance, *, distance: float = TOUCH_DISTANCE) -> np.ndarray:
    """bool [T]: the prediction touches, i.e. at least one hand vertex has signed distance < ``distance``
    (5 mm): nearer than 5 mm to the face surface, or inside it (a colliding hand touches the face; the paper
    notes that constant collisions give a perfect Touchness)."""
    return (_distances(signed_distance) < distance).any(1)


def ground_truth_contact_frames(face_contact, hand_contact) -> np.ndarray:
    """bool [T]: the ground truth has a hand-face contact in the frame (any face or any hand vertex in contact).

    Args: face_contact: bool [T, V]; hand_contact: bool [T, Vh].
    """
    f, h = np.asarray(face_contact, bool), np.asarray(hand_contact, bool)
    if f.ndim != 2 or h.ndim != 2 or f.shape[0] != h.shape[0]:
        raise ShapeError(f"contacts must be [T, V] and [T, Vh] with one T, got {f.shape} and {h.shape}")
    return f.any(1) | h.any(1)


def non_collision_pct(collision_free_frames: int, frames: int):
    """Non-collision ratio (Non. Col.) [%] (Table 2): 100 * frames without collision / all frames; None for 0 frames.

    Count ``collision_free_frames`` as ``(~collision_frames(d)).sum()`` summed over the episodes.
    """
    return None if frames == 0 else 100.0 * collision_free_frames / frames


def touchness_pct(touching_contact_frames: int, contact_frames: int):
    """Touchness ratio [%] (Table 2): of the frames with ground-truth contact (``contact_frames``), the per cent where
    the prediction touches (``touching_contact_frames`` = (touching & ground-truth contact).sum()); None when
    the ground truth has no contact frame."""
    return None if contact_frames == 0 else 100.0 * touching_contact_frames / contact_frames


def f_score_pct(non_col, touchness):
    """F-Score [%] (Table 2): harmonic mean 2ab / (a + b) of Non. Col. and Touchness [%]; None when either is
    None; 0 when both are 0 (the harmonic mean's limit, which never exceeds twice the smaller value)."""
    if non_col is None or touchness is None:
        return None
    if non_col + touchness == 0.0:
        return 0.0
    return 2.0 * non_col * touchness / (non_col + touchness)


def contact_counts(probability, truth, mask=None, *, threshold: float = CONTACT_THRESHOLD):
    """Contact confusion counts (Table 4) over every (frame, vertex) pair: {"tp", "fp", "fn", "tn"} (ints).

    A vertex is predicted in contact where ``probability > threshold``. None when the row predicts no contact
    (``probability`` all NaN).

    Args:
        probability: float [T, N] in [0, 1] (or all NaN); truth: bool [T, N]; mask: bool [N], the vertices scored
        (None: all).
    """
    p = np.asarray(probability, np.float64)
    t = np.asarray(truth, bool)
    if p.shape != t.shape or p.ndim != 2:
        raise ShapeError(f"contact probabilities {p.shape} and labels {t.shape} must both have shape [T, N]")
    if p.size and np.isnan(p).all():
        return None
    if np.isnan(p).any():
        raise ShapeError("contact probabilities are NaN only in part; a row predicts all (in [0, 1]) or none (all NaN)")
    if mask is not None:
        m = np.asarray(mask, bool)
        if m.shape != (p.shape[1],):
            raise ShapeError(f"contact mask must have shape [{p.shape[1]}], got {m.shape}")
        p, t = p[:, m], t[:, m]
    pred = p > threshold
    return {"tp": int((pred & t).sum()), "fp": int((pred & ~t).sum()), "fn": int((~pred & t).sum()),
            "tn": int((~pred & ~t).sum())}


def contact_scores(counts):
    """Table 4 from summed :func:`contact_counts`: {"f1", "precision", "recall", "accuracy"} as fractions.

    precision = TP / (TP + FP), recall = TP / (TP + FN), F1 = 2TP / (2TP + FP + FN), accuracy = (TP + TN) / all;
    each None where its denominator is 0 (e.g. F1 when neither prediction nor truth has a contact: undefined,
    not 1). All None when ``counts`` is None (no prediction).
    """
    if counts is None:
        return {"f1": None, "precision": None, "recall": None, "accuracy": None}
    tp, fp, fn, tn = (int(counts[k]) for k in ("tp", "fp", "fn", "tn"))

    def ratio(a, b):
        return None if b == 0 else a / b

    return {"f1": ratio(2 * tp, 2 * tp + fp + fn), "precision": ratio(tp, tp + fp), "recall": ratio(tp, tp + fn),
            "accuracy": ratio(tp + tn, tp + fp + fn + tn)}


def pooled_mean(per_frame_values):
    """Frame-weighted mean over episodes: the mean of the concatenated per-frame values of every episode
    (each frame weighs the same, whatever its episode's length); None when there are no frames.

    Args: per_frame_values: iterable of float [T_e] arrays, one per episode.
    """
    parts = [np.asarray(v, np.float64).ravel() for v in per_frame_values]
    values = np.concatenate(parts) if parts else np.zeros(0)
    return None if values.size == 0 else float(values.mean())
