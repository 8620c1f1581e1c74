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
   (``ACTIONS[i % 8]``, ``EXPRESSIONS[(i // 8) % 3]``) so every 24 episodes cover Table 1; the cheek side is
   drawn, or with ``SimConfig(cheek_sides="alternate")`` alternates per 24 (:func:`alternate_side`), so 48
   episodes cover every action x expression x side.
2. :func:`decafsim.data.reference.build_reference` (module :mod:`decafsim.data.reference`) turns them
   into the kinematic reference of ``frames`` frames: the head from the HeadModel, the hand from
   the HandModel, placed so that the reference interpenetrates; XPBD resolves it
   (:mod:`decafsim.data.episode`).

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

from dataclasses import asdict, dataclass

import numpy as np

from ..assets.hand import matrix_to_axis_angle  # noqa: F401  (re-exported: part of this module's API)
from ..errors import SceneError

__all__ = [
    "ACTIONS",
    "EXPRESSIONS",
    "EpisodeParams",
    "episode_seed",
    "sample_episode",
    "alternate_side",
    "contact_profile",
    "matrix_to_axis_angle",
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


def _drawn_or(drawn, forced):
    """``forced`` if given, else ``drawn`` (the draw is made either way, so later draws do not shift)."""
    return drawn if forced is None else int(forced)


def alternate_side(index: int) -> int:
    """The cheek side of episode ``index`` under ``SimConfig(cheek_sides="alternate")``: +1 (subject's left) for the
    first cycle of the 8 actions x 3 expressions (:func:`sample_episode`'s order), -1 for the next, and so on, so any
    48 consecutive episodes from a multiple of 24 hold every action x expression x side once."""
    return 1 if (int(index) // (len(ACTIONS) * len(EXPRESSIONS))) % 2 == 0 else -1


def sample_episode(seed: int, index: int, *, action: str | None = None, expression: str | None = None,
                   shape_count: int = 12, hand_shape_count: int = 10, hand_side: str = "right",
                   side: int | None = None) -> EpisodeParams:
    """Draw the parameters of episode ``index`` of a run seeded ``seed`` (deterministic).

    Args:
        seed, index: see :func:`episode_seed`.
        action, expression: force one; default cycles with the index (see the module docstring).
        shape_count, hand_shape_count: lengths of the identity / hand shape vectors.
        hand_side: "right" or "left".
        side: force the cheek side (+1 subject's left, -1 right); default drawn. The draw is made either way, so
            every other parameter is the same.

    Raises:
        SceneError: unknown action, expression, hand side or cheek side.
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
    if side is not None and side not in (-1, 1):
        raise SceneError(f"side is {side!r}, expected +1 (subject's left) or -1 (right)")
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
        side=_drawn_or(int(rng.choice([-1, 1])), side),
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
