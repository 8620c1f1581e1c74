"""Kinematic references of the Decaf actions (paper Table 1, Sec. 4): head and hand per frame.

:func:`build_reference` turns an :class:`~decafsim.data.actions.EpisodeParams` (drawn by
:func:`decafsim.data.actions.sample_episode`) into the kinematic reference of ``frames`` frames
(:class:`Reference`): the head from the HeadModel (identity + constant expression, rigid head
motion), the hand from the HandModel. The hand is placed in the head's canonical frame (the
contact follows the head) and its contact point goes ``depth`` metres below the undeformed skin,
so the reference interpenetrates; XPBD resolves it (:mod:`decafsim.data.episode`). The contact rig is
described in :mod:`decafsim.data.actions`. Pure NumPy.

Frame and units: FLAME's (metres, Y up, face along +Z, subject's left = +X); times in
seconds; angles in radians.
"""

from dataclasses import dataclass, field

import numpy as np

from .actions import EpisodeParams, contact_profile
from ..assets.hand import matrix_to_axis_angle
from ..assets.head_model import axis_angle_to_matrix
from ..errors import SceneError, ShapeError
from ..geometry.topology import vertex_normals

__all__ = ["Reference", "build_reference", "capsule_distance"]

PINCH_LIFT = 2.0  # the pinching hand comes from below the chin: wrist -> tips = -normal + lift * Y
# extra approach direction (canonical frame): the front nose touch comes from below, not from the camera
_APPROACH_BIAS = {"touch_nose_front": np.array([0.0, 0.6, 0.0])}
_FINGER = {"thumb": 4, "index": 8, "middle": 12, "ring": 16, "pinky": 20}  # MediaPipe tip keypoints


@dataclass
class Reference:
    """Kinematic reference of one episode (float32 unless noted; T frames).

    Attributes:
        head_canonical: identity + expression head without global pose [m] [Vh, 3]: the XPBD rest shape.
        head_vertices: reference head in the world [m] [T, Vh, 3] (HeadModel output per frame).
        head_rotation, head_translation: global head pose per frame, axis-angle [T, 3] [rad], [T, 3] [m].
        head_to_world_R [T, 3, 3], head_to_world_t [T, 3] [m]: world = R @ canonical + t (float64).
        hand_vertices [T, Vk, 3], hand_joints [T, 21, 3], capsule_a / capsule_b [T, C, 3],
        capsule_radius [T, C, 2]: the hand in the world [m].
        hand_pose [T, 45], hand_rotation [T, 3], hand_translation [T, 3]: HandModel parameters (world).
        hand_shape [hand shape_count]; target_vertex: head vertex the contact aims at.
        depth: reference contact depth below the undeformed skin per frame [m] [T] (negative: outside).
        params: the :class:`EpisodeParams`.
    """

    head_canonical: np.ndarray
    head_vertices: np.ndarray
    head_rotation: np.ndarray
    head_translation: np.ndarray
    head_to_world_R: np.ndarray
    head_to_world_t: np.ndarray
    hand_vertices: np.ndarray
    hand_joints: np.ndarray
    capsule_a: np.ndarray
    capsule_b: np.ndarray
    capsule_radius: np.ndarray
    hand_pose: np.ndarray
    hand_rotation: np.ndarray
    hand_translation: np.ndarray
    hand_shape: np.ndarray
    target_vertex: int
    depth: np.ndarray
    params: EpisodeParams = field(repr=False)

    @property
    def frame_count(self) -> int:
        return int(self.head_vertices.shape[0])


# ----------------------------------------------------------------------------- hand poses per action
def _pose(name):
    from ..assets import hand as hm

    if name == "pointing":
        return hm.pointing_pose().astype(np.float64)
    if name == "fist":
        return hm.fist_pose().astype(np.float64)
    if name == "open":
        return hm.open_pose().astype(np.float64)
    flat = hm.open_pose().astype(np.float64)
    if name == "palm":  # fingers together, straight: the flat palm of a push
        flat[: 12 * 3] = 0.0
        return flat
    fist = hm.fist_pose().astype(np.float64)
    pose = fist.copy()
    if name == "pinch_open":  # index and thumb open, other fingers curled out of the way
        pose[0:9] = flat[0:9] + np.tile([0.0, 0.0, 0.25], 3)
        pose[36:45] = flat[36:45]
        return pose
    if name == "pinch_closed":
        pose[0:9] = 0.75 * fist[0:9]
        pose[36:45] = fist[36:45] * 1.1
        return pose
    raise SceneError(f"unknown hand pose {name!r}")


# action -> (pose, approach axis in the hand frame or a rule, hand axis that points head-up)
_RIGS = {
    "poke_cheek_open": ("open", "fingers", (0.0, 1.0, 0.0)),
    "poke_cheek_pointing": ("pointing", "index", (0.0, 1.0, 0.0)),
    "punch_cheek": ("fist", "knuckles", (0.0, 1.0, 0.0)),
    "push_cheek_palm": ("palm", (0.0, -1.0, 0.0), (-1.0, 0.0, 0.0)),
    "rub_cheek": ("palm", "finger_pads", (-1.0, 0.0, 0.0)),
    "touch_nose_front": ("pointing", "index", (0.0, 1.0, 0.0)),
    "touch_nose_side": ("pointing", "index", (0.0, 1.0, 0.0)),
}


def _unit(v):
    v = np.asarray(v, np.float64)
    n = np.linalg.norm(v)
    if n < 1e-12:
        raise ShapeError("zero-length direction")
    return v / n


def _frame(a, up):
    """Orthonormal columns (a, up made perpendicular to a, a x up)."""
    e1 = _unit(a)
    u = np.asarray(up, np.float64) - np.dot(up, e1) * e1
    if np.linalg.norm(u) < 1e-6:  # up parallel to a: any perpendicular
        u = np.cross(e1, [1.0, 0.0, 0.0] if abs(e1[0]) < 0.9 else [0.0, 0.0, 1.0])
    e2 = _unit(u)
    return np.stack([e1, e2, np.cross(e1, e2)], axis=1)


def _rest_rig(hand_model, action, shape, hand_side):
    """(pose [45], contact point [3], approach [3], up [3]) in the hand frame (rotation 0, translation 0)."""
    pose_name, rule, up = _RIGS[action]
    pose = _pose(pose_name)
    mirror = np.array([-1.0, 1.0, 1.0]) if hand_side == "left" else np.ones(3)
    if hand_side == "left":
        from ..assets.hand import mirror_pose

        pose = mirror_pose(pose).astype(np.float64)
    rest = hand_model.forward64(pose, shape)
    V, J = rest[0], rest[1]
    if isinstance(rule, tuple):
        a = _unit(np.asarray(rule) * mirror)
    elif rule == "fingers":
        a = _unit(J[12] - J[0])
    elif rule == "index":
        a = _unit(J[8] - J[7])
    elif rule == "finger_pads":  # palm side of the straight index and middle fingers
        a = _unit(np.array([0.0, -1.0, 0.0]) * mirror)
    elif rule == "knuckles":
        a = _unit(J[9] - J[0])
    else:  # pragma: no cover - table above is closed
        raise SceneError(f"unknown contact rule {rule!r}")
    if pose_name == "palm":  # palm centre (or finger pads) pushed out to the skin along the palm normal
        centre = J[[7, 11]].mean(axis=0) if rule == "finger_pads" else J[[0, 5, 9, 13, 17]].mean(axis=0)
        off = V - centre
        lateral = np.linalg.norm(off - np.outer(off @ a, a), axis=1)
        near = lateral < 0.015
        c = V[near][np.argmax(V[near] @ a)]
    else:
        c = V[np.argmax(V @ a)]
    return pose, c, a, np.asarray(up, np.float64) * mirror


def _nearest_in(V, mask, point):
    idx = np.flatnonzero(mask)
    return int(idx[np.argmin(np.linalg.norm(V[idx] - point, axis=1))])


def _target(head, Vc, N, params):
    """Target vertex on the canonical head for the action."""
    a, s = params.action, params.side
    reg, named = head.regions, head.named_points
    if "cheek" in a:
        name = "left_cheek" if s > 0 else "right_cheek"
        base = Vc[named[name]]
        n = N[named[name]]
        T = _frame(n, [0.0, 1.0, 0.0])
        return _nearest_in(Vc, reg[name], base + T[:, 1] * params.target_offset[0] + T[:, 2] * params.target_offset[1])
    if a == "touch_nose_front":
        base = Vc[named["nose_tip"]] + np.array([params.target_offset[0], params.target_offset[1], 0.0])
        return _nearest_in(Vc, reg["nose"], base)
    if a == "touch_nose_side":
        p = Vc[named["nose_tip"]] + np.array([s * 0.013, 0.010 + params.target_offset[1], -0.016])
        return _nearest_in(Vc, reg["nose"], p)
    return int(named["pogonion"])


def _place(R_hand, c_rest, wrist, point):
    """Rotation (axis-angle) and translation that map the rest contact point c_rest to ``point``."""
    rot = matrix_to_axis_angle(R_hand)
    R = axis_angle_to_matrix(rot)
    return rot, point - (R @ (c_rest - wrist) + wrist)


def build_reference(params: EpisodeParams, head, hand_model, *, frames: int, fps: float) -> Reference:
    """The kinematic reference of an episode (see the module docstring).

    Args:
        params: from :func:`sample_episode`.
        head: :class:`decafsim.assets.head.HeadAsset` (model, regions, named points).
        hand_model: :class:`decafsim.assets.hand.HandModel` of ``params.hand_side``.
        frames: frame count T >= 1; fps: frame rate [1/s] > 0.

    Raises:
        SceneError: bad frame count / fps, or a hand model of the other side.
    """
    if int(frames) < 1 or not fps > 0:
        raise SceneError(f"build_reference: frames {frames} must be >= 1 and fps {fps} > 0")
    if hand_model.side != params.hand_side:
        raise SceneError(f"build_reference: episode wants the {params.hand_side} hand, got a {hand_model.side} hand model")
    T = int(frames)
    model = head.model
    expr = np.zeros(model.expression_count)
    if params.expression != "neutral":
        name = {"open_mouth": "open_mouth", "smiling": "smile"}[params.expression]
        if name in model.expression_names:
            expr[model.expression_names.index(name)] = params.expression_strength
    shape = np.asarray(params.head_shape, np.float64)[: model.shape_count]
    jaw = np.asarray(params.jaw, np.float64)
    Vc = model(shape, expr, jaw).astype(np.float64)
    N = vertex_normals(Vc, head.F)
    mean_c = Vc.mean(axis=0)

    # head pose per frame: static pose + sinusoids
    time = np.arange(T) / float(fps)
    ph = np.asarray(params.head_motion_phase)
    w = 2.0 * np.pi * params.head_motion_frequency
    rot = np.asarray(params.head_rotation0) + np.asarray(params.head_rotation_amplitude) * np.sin(w * time[:, None] + ph[:3])
    trans = np.asarray(params.head_translation0) + np.asarray(params.head_translation_amplitude) * np.sin(w * time[:, None] + ph[3:])
    head_V = model.pose_frames(shape, expr, jaw, rot, trans)
    Rw = axis_angle_to_matrix(rot)
    # each frame's mean vertex, per coordinate (a mean over the long axis of [V, 3] is several times slower)
    mean_t = np.stack([head_V[..., k].astype(np.float64).mean(axis=1) for k in range(3)], axis=1)
    tw = np.empty((T, 3))
    for f in range(T):
        tw[f] = mean_t[f] - Rw[f] @ mean_c  # exact for a rigid head pose

    # hand trajectory in the canonical head frame
    hshape = np.asarray(params.hand_shape, np.float64)[: hand_model.shape_count]
    frac = np.linspace(0.0, 1.0, T) if T > 1 else np.array([0.5])
    b = contact_profile(frac, params.timing)
    delta = -params.approach + (params.approach + params.depth) * b  # > 0: below the skin
    vid = _target(head, Vc, N, params)
    n = N[vid]
    frame_n = _frame(-n, [0.0, 1.0, 0.0])
    approach = _unit(-n + params.tilt[0] * frame_n[:, 1] + params.tilt[1] * frame_n[:, 2] + _APPROACH_BIAS.get(params.action, 0.0))
    poses = np.empty((T, 45))
    rots = np.empty((T, 3))
    transl = np.empty((T, 3))
    if params.action == "pinch_chin":
        _pinch(params, hand_model, hshape, Vc, N, head, b, poses, rots, transl)
    else:
        pose, c, a_loc, up_loc = _rest_rig(hand_model, params.action, hshape, params.hand_side)
        Rl = _frame(a_loc, up_loc)
        # the hand axis ``up_loc`` points head-up, except a rub, whose fingers point to the nose
        hint = [-params.side, 0.3, 0.4] if params.action == "rub_cheek" else [0.0, 1.0, 0.0]
        Rw0 = _frame(approach, hint)
        roll = axis_angle_to_matrix(approach * params.roll)
        R_hand = roll @ Rw0 @ Rl.T
        wrist = hand_model.forward64(pose, hshape)[1][0]
        offset = _calibrate_depth(hand_model, pose, hshape, R_hand, c, wrist, Vc, vid, approach, params.depth)
        delta = -params.approach + (params.approach + offset) * b
        tangent = None
        if params.action == "rub_cheek":
            tangent = np.cos(params.rub_angle) * frame_n[:, 2] + np.sin(params.rub_angle) * frame_n[:, 1]
            span = max(params.timing[2] - params.timing[1], 1e-6)
            phase = 2 * np.pi * params.rub_cycles * np.clip((frac - params.timing[1]) / span, 0.0, 1.0)
        for f in range(T):
            p = Vc[vid] + delta[f] * approach
            if tangent is not None:  # slide along the skin: follow its height under the moved point
                q = Vc[vid] + params.rub_amplitude * np.sin(phase[f]) * b[f] * tangent
                p = q + (_surface_height(Vc, q, approach) + delta[f]) * approach
            poses[f] = pose
            rots[f], transl[f] = _place(R_hand, c, wrist, p)

    # to the world: world = Rw canonical + tw; the hand turns about its wrist, so compose
    wrist = hand_model.forward64(None, hshape)[1][0]  # the wrist joint does not depend on the pose
    rot_world = np.empty((T, 3))
    trans_world = np.empty((T, 3))
    for f in range(T):
        rot_world[f] = matrix_to_axis_angle(Rw[f] @ axis_angle_to_matrix(rots[f]))
        # canonical wrist position after posing: Rh (wrist - wrist) + wrist + transl = wrist + transl
        trans_world[f] = Rw[f] @ (wrist + transl[f]) + tw[f] - wrist
    hv, hj, ca, cb, cr = hand_model.forward64_batch(poses, hshape, rot_world, trans_world)
    f32 = lambda x: np.ascontiguousarray(np.asarray(x), np.float32)  # noqa: E731
    return Reference(
        head_canonical=f32(Vc), head_vertices=head_V, head_rotation=f32(rot), head_translation=f32(trans),
        head_to_world_R=Rw, head_to_world_t=tw,
        hand_vertices=f32(hv), hand_joints=f32(hj), capsule_a=f32(ca), capsule_b=f32(cb), capsule_radius=f32(cr),
        hand_pose=f32(poses), hand_rotation=f32(rot_world), hand_translation=f32(trans_world), hand_shape=f32(hshape),
        target_vertex=int(vid), depth=delta.astype(np.float32), params=params,
    )


def capsule_distance(points, capsule_a, capsule_b, capsule_radius) -> np.ndarray:
    """Distance [m] of points [N, 3] to the union of tapered capsules (hard minimum), float64 [N].

    A tapered capsule is approximated by the segment distance minus the radius interpolated at
    the closest segment point; negative inside. NumPy reference for depth calibration.
    """
    P = np.asarray(points, np.float64)[:, None, :]
    a = np.asarray(capsule_a, np.float64)[None]
    ab = np.asarray(capsule_b, np.float64)[None] - a
    t = np.clip(np.einsum("ncd,ncd->nc", P - a, ab) / np.maximum(np.einsum("ncd,ncd->nc", ab, ab), 1e-18), 0.0, 1.0)
    r = np.asarray(capsule_radius, np.float64)
    rad = (1 - t) * r[None, :, 0] + t * r[None, :, 1]
    d = np.linalg.norm(P - (a + t[..., None] * ab), axis=2) - rad
    return d.min(axis=1)


def _surface_height(V, q, direction, *, radius=0.004):
    """Signed position along ``direction`` of the outermost skin vertex within ``radius`` [m] of the
    line through ``q``: the skin height under a point sliding over it."""
    rel = V - q
    h = rel @ direction
    lateral = np.linalg.norm(rel - np.outer(h, direction), axis=1)
    near = (lateral < radius) & (np.abs(h) < 0.03)
    return float(h[near].min()) if near.any() else 0.0


def _calibrate_depth(hand_model, pose, shape, R_hand, c, wrist, Vc, vid, approach, depth):
    """Offset s of the contact point along ``approach`` at which the deepest head vertex lies
    ``depth`` inside the hand's capsules (so a flat palm on a curved cheek is not buried).

    Bisection on pen(s) = -min_n d_n(s). Each step evaluates only the vertices that can still be
    the minimum on the remaining interval [lo, hi]: d_n is ``lip``-Lipschitz in s, so a vertex
    more than 2 lip (hi - lo) above the minimum at one s of the interval is never the minimum
    there; pen is bitwise the value over all vertices (each vertex's distance is computed alone).
    """
    rot, tr = _place(R_hand, c, wrist, Vc[vid])
    _, _, A, B, Rad = hand_model.forward64(pose, shape, rot, tr)
    near = np.linalg.norm(Vc - Vc[vid], axis=1) < 0.12
    P = Vc[near]
    lip = 1.0 + float(np.max(np.abs(Rad[:, 1] - Rad[:, 0]) / np.maximum(np.linalg.norm(B - A, axis=1), 1e-12)))

    def candidates(P, s, width):  # (pen(s), the vertices that may be the minimum within `width` of s)
        d = capsule_distance(P - s * approach, A, B, Rad)
        m = d.min()
        return -m, P[d <= m + 2.0 * lip * width + 1e-9]

    lo, hi = -0.05, depth
    pen, P = candidates(P, hi, hi - lo)
    if pen <= depth:
        return hi
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        pen, P = candidates(P, mid, 0.5 * (hi - lo))
        if pen > depth:
            hi = mid
        else:
            lo = mid
    return 0.5 * (lo + hi)


def _pinch(params, hand_model, hshape, Vc, N, head, b, poses, rots, transl):
    """Thumb and index close around the chin: per frame the pose blend whose tip gap is wanted."""
    chin = Vc[head.named_points["pogonion"]]
    mask = head.regions["chin"] | head.regions["jaw"]
    A = Vc[_nearest_in(Vc, mask, chin + np.array([-0.018, -0.004, -0.010]))]
    B = Vc[_nearest_in(Vc, mask, chin + np.array([0.018, -0.004, -0.010]))]
    mid = 0.5 * (A + B)
    out = _unit(N[head.named_points["pogonion"]])
    width = float(np.linalg.norm(B - A))
    p0, p1 = _pose("pinch_open"), _pose("pinch_closed")
    if params.hand_side == "left":
        from ..assets.hand import mirror_pose

        p0, p1 = mirror_pose(p0).astype(np.float64), mirror_pose(p1).astype(np.float64)
    blend = np.linspace(0.0, 1.0, 21)
    J = hand_model.forward64_batch([(1 - c) * p0 + c * p1 for c in blend], hshape)[1]
    gaps = np.array([np.linalg.norm(j[_FINGER["index"]] - j[_FINGER["thumb"]]) for j in J])  # 1-D norms, as per call
    order = np.argsort(gaps)
    wanted = width + 2.0 * (params.approach * (1.0 - b) - params.depth * b)
    axis = _unit(B - A)
    palm = np.array([0.0, -1.0, 0.0])  # palm normal of the hand frame (either side)
    blends = [float(np.interp(wanted[f], gaps[order], blend[order])) for f in range(len(b))]
    frame_J = hand_model.forward64_batch([(1 - c) * p0 + c * p1 for c in blends], hshape)[1]
    for f, c in enumerate(blends):
        pose = (1 - c) * p0 + c * p1
        J = frame_J[f]
        tip_mid = 0.5 * (J[_FINGER["index"]] + J[_FINGER["thumb"]])
        local_axis = J[_FINGER["index"]] - J[_FINGER["thumb"]]
        local_in = tip_mid - J[0]  # wrist -> tips: points into the face
        Rl = _frame(local_axis, local_in)
        world_in = -out + np.array([0.0, PINCH_LIFT, 0.0])
        world_in = world_in - np.dot(world_in, axis) * axis
        Rw = _frame(axis, world_in)
        if (Rw @ Rl.T @ palm)[1] > 0.0:  # palm up: curled fingers would hit the lips; thumb to the other side
            axis = -axis
            Rw = _frame(axis, world_in)
        Rw = axis_angle_to_matrix(axis * params.roll * 0.5) @ Rw
        poses[f] = pose
        rots[f], transl[f] = _place(Rw @ Rl.T, tip_mid, J[0], mid)
