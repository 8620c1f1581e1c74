"""The Decaf dataset's actions as parametric hand trajectories, with seeded randomisation.

Paper Table 1: poking a cheek (open hand), poking a cheek (pointing hand), punching a cheek,
pushing a cheek with a palm, rubbing a cheek, pinching a chin, touching the nose from the
front and from the side, each with the expressions neutral, open mouth and smiling.

Two steps, both pure NumPy over :class:`~decafsim.assets.head_model.HeadModel` and
:class:`~decafsim.assets.hand.HandModel`:

1. :func:`sample_episode` draws every random choice of one episode from its own seed
   (:func:`episode_seed`: ``SeedSequence(seed, spawn_key=(index,))``, so episode ``i`` is the
   same whatever the worker count or order) into a JSON-able :class:`EpisodeParams`:
   identity, expression strength, head motion, hand shape, contact location, depth, speed,
   camera, light and skin albedo. By default action and expression cycle with the index
   (``ACTIONS[i % 8]``, ``EXPRESSIONS[(i // 8) % 3]``) so every 24 episodes cover Table 1.
2. :func:`build_reference` turns them into the kinematic reference of ``frames`` frames
   (:class:`Reference`): the head from the HeadModel (identity + constant expression, rigid
   head motion), the hand from the HandModel. The hand is placed in the head's canonical
   frame (the contact follows the head) and its contact point goes ``depth`` metres below
   the undeformed skin, so the reference interpenetrates; XPBD resolves it
   (:mod:`decafsim.episode`).

Contact rig: every action names a hand pose, a contact point on the hand (the hand vertex
farthest along the approach direction: the fingertip of a poke, the knuckles of a punch, the
palm centre of a push) and the approach direction in the hand frame. The placement rotates
that direction onto the inward skin normal at the target (tilted a little at random), turns
the hand about it so a chosen hand axis points as close to head-up (+Y) as possible (plus a
random roll), and moves the contact point along the approach by the depth profile
``delta(t) = -approach + (approach + depth) * b(t)`` with ``b`` a smoothstep ramp up, hold,
ramp down (:func:`contact_profile`). The pinch instead closes thumb and index (pose blended
from open to closed, solved per frame for the wanted tip gap) around the chin.

Frame and units: FLAME's (metres, Y up, face along +Z, subject's left = +X); times in
seconds; angles in radians.
"""

from dataclasses import asdict, dataclass, field

import numpy as np

from .assets.hand import matrix_to_axis_angle  # re-exported: part of this module's API
from .assets.head_model import axis_angle_to_matrix
from .errors import SceneError, ShapeError
from .topology import vertex_normals

__all__ = [
    "ACTIONS",
    "EXPRESSIONS",
    "EpisodeParams",
    "Reference",
    "episode_seed",
    "sample_episode",
    "contact_profile",
    "build_reference",
    "matrix_to_axis_angle",
    "capsule_distance",
]

ACTIONS = (
    "poke_cheek_open",
    "poke_cheek_pointing",
    "punch_cheek",
    "push_cheek_palm",
    "rub_cheek",
    "pinch_chin",
    "touch_nose_front",
    "touch_nose_side",
)
"""Action names (paper Table 1), in the order :func:`sample_episode` cycles through them."""

EXPRESSIONS = ("neutral", "open_mouth", "smiling")
"""Facial expressions (paper Table 1)."""

# depth [m] of the reference contact below the undeformed skin, per action (uniform range)
_DEPTH = {
    "poke_cheek_open": (0.006, 0.014),
    "poke_cheek_pointing": (0.006, 0.014),
    "punch_cheek": (0.008, 0.016),
    "push_cheek_palm": (0.006, 0.012),
    "rub_cheek": (0.002, 0.006),
    "pinch_chin": (0.003, 0.008),
    "touch_nose_front": (0.002, 0.006),
    "touch_nose_side": (0.002, 0.006),
}
PINCH_LIFT = 2.0  # the pinching hand comes from below the chin: wrist -> tips = -normal + lift * Y
# extra approach direction (canonical frame): the front nose touch comes from below, not from the camera
_APPROACH_BIAS = {"touch_nose_front": np.array([0.0, 0.6, 0.0])}
_FINGER = {"thumb": 4, "index": 8, "middle": 12, "ring": 16, "pinky": 20}  # MediaPipe tip keypoints


def episode_seed(seed: int, index: int) -> np.random.SeedSequence:
    """The seed sequence of episode ``index`` of a run seeded ``seed``.

    Equal to ``np.random.SeedSequence(seed).spawn(n)[index]`` for any ``n > index``, and
    independent of how episodes are split among workers.

    Raises:
        SceneError: negative seed or index.
    """
    if int(seed) < 0 or int(index) < 0:
        raise SceneError(f"episode_seed: seed {seed} and index {index} must be >= 0")
    return np.random.SeedSequence(int(seed), spawn_key=(int(index),))


@dataclass
class EpisodeParams:
    """Every random choice of one episode (JSON-able through :meth:`to_dict`).

    Attributes:
        seed, index: run seed and episode index the parameters were drawn from.
        action: one of :data:`ACTIONS`; expression: one of :data:`EXPRESSIONS`.
        expression_strength: scale of the expression blendshape (0 for neutral).
        head_shape: identity coefficients [shape_count] (model units); jaw: axis-angle [3] [rad].
        head_rotation0, head_translation0: static head pose, axis-angle [3] [rad] and [3] [m].
        head_rotation_amplitude [3] [rad], head_translation_amplitude [3] [m],
        head_motion_frequency [Hz], head_motion_phase [6] [rad]: sinusoidal head motion.
        hand_side: "right" (the Decaf capture) or "left".
        hand_shape: hand shape coefficients [hand shape_count].
        side: +1 subject's left (+X) or -1 right, for cheek and nose-side targets.
        target_offset: tangent-plane offset [m] [2] of the contact from the named point.
        depth: deepest reference contact below the skin [m]; approach: start distance [m].
        timing: (ramp-in start, hold start, hold end, ramp-out end) as fractions of the episode.
        tilt: approach tilt from the inward normal [rad] [2] (about two tangent axes).
        roll: turn of the hand about the approach direction [rad].
        rub_amplitude [m], rub_cycles, rub_angle [rad]: tangential motion of ``rub_cheek``.
        camera_distance [m], camera_azimuth [rad] (about +Y, 0 = in front), camera_elevation
        [rad], camera_focal_scale (focal length in image widths), camera_target_jitter [3] [m].
        light_seed: seed of :func:`decafsim.render.random_light`.
        skin_albedo, hand_albedo: RGB in [0, 1] [3].
    """

    seed: int
    index: int
    action: str
    expression: str
    expression_strength: float
    head_shape: list
    jaw: list
    head_rotation0: list
    head_translation0: list
    head_rotation_amplitude: list
    head_translation_amplitude: list
    head_motion_frequency: float
    head_motion_phase: list
    hand_side: str
    hand_shape: list
    side: int
    target_offset: list
    depth: float
    approach: float
    timing: list
    tilt: list
    roll: float
    rub_amplitude: float
    rub_cycles: float
    rub_angle: float
    camera_distance: float
    camera_azimuth: float
    camera_elevation: float
    camera_focal_scale: float
    camera_target_jitter: list
    light_seed: int
    skin_albedo: list
    hand_albedo: list

    def to_dict(self) -> dict:
        """Plain dict (floats, ints, strings, lists) for JSON."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "EpisodeParams":
        """Inverse of :meth:`to_dict`; unknown or missing keys raise SceneError."""
        names = set(cls.__dataclass_fields__)
        if set(d) != names:
            raise SceneError(f"EpisodeParams.from_dict: missing {sorted(names - set(d))}, unknown {sorted(set(d) - names)}")
        return cls(**d)


# Skin tones (linear RGB albedo), light to dark; the sampled albedo blends two neighbours.
_SKIN_TONES = np.array([
    [0.90, 0.72, 0.62], [0.86, 0.66, 0.54], [0.78, 0.57, 0.44], [0.66, 0.46, 0.34],
    [0.52, 0.35, 0.25], [0.38, 0.25, 0.18],
])


def sample_episode(seed: int, index: int, *, action: str | None = None, expression: str | None = None,
                   shape_count: int = 12, hand_shape_count: int = 10, hand_side: str = "right") -> EpisodeParams:
    """Draw the parameters of episode ``index`` of a run seeded ``seed`` (deterministic).

    Args:
        seed, index: see :func:`episode_seed`.
        action, expression: force one; default cycles with the index (see the module docstring).
        shape_count, hand_shape_count: lengths of the identity / hand shape vectors.
        hand_side: "right" or "left".

    Raises:
        SceneError: unknown action, expression or hand side.
    """
    if action is None:
        action = ACTIONS[int(index) % len(ACTIONS)]
    if expression is None:
        expression = EXPRESSIONS[(int(index) // len(ACTIONS)) % len(EXPRESSIONS)]
    if action not in ACTIONS:
        raise SceneError(f"unknown action {action!r}; choose one of {ACTIONS}")
    if expression not in EXPRESSIONS:
        raise SceneError(f"unknown expression {expression!r}; choose one of {EXPRESSIONS}")
    if hand_side not in ("right", "left"):
        raise SceneError(f"hand_side is {hand_side!r}, expected 'right' or 'left'")
    rng = np.random.default_rng(episode_seed(seed, index))
    u = rng.uniform
    strength = 0.0 if expression == "neutral" else float(u(0.5, 1.2))
    jaw = [float(u(0.06, 0.18)) * strength if expression == "open_mouth" else 0.0, 0.0, 0.0]
    rub = action == "rub_cheek"
    hold = float(u(0.25, 0.35) if rub else u(0.1, 0.2))
    centre = float(u(0.45, 0.55))
    ramp = float(u(0.12, 0.3))  # speed: a shorter ramp is a faster press
    timing = [max(0.0, centre - hold - ramp), centre - hold, centre + hold, min(1.0, centre + hold + ramp)]
    tone = float(u(0.0, len(_SKIN_TONES) - 1))
    k = int(min(tone, len(_SKIN_TONES) - 2))
    skin = (1 - (tone - k)) * _SKIN_TONES[k] + (tone - k) * _SKIN_TONES[k + 1]
    skin = np.clip(skin * (1 + 0.04 * rng.standard_normal(3)), 0.0, 1.0)
    hand = np.clip(skin * u(0.92, 1.05) * (1 + 0.03 * rng.standard_normal(3)), 0.0, 1.0)
    f = lambda a: [float(x) for x in np.asarray(a).reshape(-1)]  # noqa: E731
    return EpisodeParams(
        seed=int(seed), index=int(index), action=action, expression=expression, expression_strength=strength,
        head_shape=f(np.clip(rng.normal(0.0, 0.6, shape_count), -1.5, 1.5)),
        jaw=jaw,
        head_rotation0=f(u(-1, 1, 3) * [0.12, 0.25, 0.05]),
        head_translation0=f(u(-1, 1, 3) * [0.01, 0.01, 0.01]),
        head_rotation_amplitude=f(u(0, 1, 3) * [0.06, 0.1, 0.03]),
        head_translation_amplitude=f(u(0, 1, 3) * 0.006),
        head_motion_frequency=float(u(0.2, 0.8)),
        head_motion_phase=f(u(0, 2 * np.pi, 6)),
        hand_side=hand_side,
        hand_shape=f(np.clip(rng.normal(0.0, 0.7, hand_shape_count), -2.0, 2.0)),
        side=int(rng.choice([-1, 1])),
        target_offset=f(rng.uniform(-1, 1, 2) * (0.010 if "cheek" in action else 0.002)),
        depth=float(u(*_DEPTH[action])),
        approach=float(u(0.015, 0.035)),
        timing=f(timing),
        tilt=f(rng.normal(0.0, 0.12, 2)),
        roll=float(rng.normal(0.0, 0.35)),
        rub_amplitude=float(u(0.006, 0.014)) if rub else 0.0,
        rub_cycles=float(u(1.0, 2.0)) if rub else 0.0,
        rub_angle=float(u(-0.6, 0.6) + np.pi / 2) if rub else 0.0,
        camera_distance=float(u(0.45, 0.7)),
        camera_azimuth=float(u(-0.6, 0.6)),
        camera_elevation=float(u(-0.25, 0.3)),
        camera_focal_scale=float(u(1.5, 2.2)),
        camera_target_jitter=f(u(-1, 1, 3) * 0.015),
        light_seed=int(rng.integers(0, 2**31 - 1)),
        skin_albedo=f(skin),
        hand_albedo=f(hand),
    )


def contact_profile(t, timing) -> np.ndarray:
    """Contact blend b(t) in [0, 1]: 0 before ``timing[0]``, smoothstep up to 1 at ``timing[1]``,
    1 until ``timing[2]``, smoothstep down to 0 at ``timing[3]`` (t and timing: episode fractions)."""
    t = np.asarray(t, np.float64)
    a, b, c, d = (float(x) for x in timing)
    if not a <= b <= c <= d:
        raise SceneError(f"contact_profile: timing {list(timing)} must be non-decreasing")

    def ramp(x, lo, hi):
        if hi <= lo:
            return (x >= hi).astype(np.float64)
        s = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
        return s * s * (3.0 - 2.0 * s)

    return np.minimum(ramp(t, a, b), 1.0 - ramp(t, c, d))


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
    from .assets import hand as hm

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
        from .assets.hand import mirror_pose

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
    tw = np.empty((T, 3))
    for f in range(T):
        tw[f] = head_V[f].astype(np.float64).mean(axis=0) - Rw[f] @ mean_c  # exact for a rigid head pose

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
        from .assets.hand import mirror_pose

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
