"""Head-vertex collision (paper Eq. 19) with the kinematic hands and the mesh colliders.

Collision (Eq. 19 with the plane n^T p = h taken as the tangent plane of the SDF): the solver
iterations project onto each vertex's plane of the substep (:mod:`~decafsim.kernels.xpbd_planes`);
the functions here evaluate C(p) = phi(p) - thickness >= 0 exactly at p, projected only when
violated, as a hard (alpha = 0) XPBD step dp = -C grad / |grad|^2 (the hand has zero inverse
mass), for the planes and for the vertices an iteration must evaluate exactly. ``acc`` accumulates
the depth removed (-C) over the iterations of a substep: it is the position-level normal
multiplier that friction uses (:mod:`~decafsim.kernels.xpbd_friction`).

Inside: the per-vertex contact source codes; :func:`push_out` (the projection of one hand);
:func:`contact_hands` on the hand SDF swept over the frame (:mod:`~decafsim.kernels.capsule_sweep`,
the differentiable path); this substep's capsule buffer ``capsule_now`` (:func:`capsule_now_one`
and its per-hand and strided fills, its cull spheres :func:`near_capsules` / :func:`near_hands`)
and the one-pass soft minimum on it (:func:`soft_min_sums_now`, :func:`hand_sdf_now`), which the
forward-only passes use through :func:`contact_hands_now`; and :func:`contact_mesh` for closed
triangle-mesh colliders.
"""

import warp as wp

from decafsim.kernels.capsule_sdf import tapered_capsule_sdf
from decafsim.kernels.capsule_sweep import SKIP, capsule_at, hand_sdf_lerp, inside_box

# contact source codes stored per vertex (>= 0: hand index)
SOURCE_NONE = wp.constant(-1)
SOURCE_MESH = wp.constant(-2)


@wp.func
def push_out(phi: float, grad: wp.vec3, thickness: float):
    """Hard (alpha = 0) projection of Eq. 19 for one hand: (dp, removed penetration) with
    C = phi - thickness, dp = -C grad / |grad|^2 when C < 0, else (0, 0). Written so that NaN (bad
    capsules) propagates and is reported, never skipped."""
    c = phi - thickness
    g2 = wp.dot(grad, grad)
    if not (c >= 0.0) and not (g2 <= 1.0e-12):
        return grad * (-c / g2), -c
    return wp.vec3(0.0, 0.0, 0.0), 0.0


@wp.func
def contact_hands(
    p: wp.vec3,
    src: int,
    scene: int,
    # Model:
    scene_hand_start: wp.array[wp.int32],
    scene_hand_count: wp.array[wp.int32],
    hand_capsule_start: wp.array[wp.int32],
    hand_capsule_count: wp.array[wp.int32],
    hand_smooth: wp.array[float],
    hand_thickness: wp.array[float],
    # Control:
    hand_lo: wp.array[wp.vec3],
    hand_hi: wp.array[wp.vec3],
    a0: wp.array[wp.vec3],
    b0: wp.array[wp.vec3],
    a1: wp.array[wp.vec3],
    b1: wp.array[wp.vec3],
    r0: wp.array[wp.vec2],
    r1: wp.array[wp.vec2],
    s: float,
):
    """Corrections that project ``p`` out of the hands of its scene (Eq. 19): (dp, dacc, src).

    The caller adds dp to p and dacc to acc (loop results are used outside the loop).

    Hands whose swept bounding box [hand_lo, hand_hi] (inflated by radius, thickness and
    the soft-min bulge) excludes ``p`` are skipped: there C > 0 exactly.
    """
    # corrections of all hands are evaluated at the same p and summed: a pure accumulation,
    # so Warp's adjoint of this dynamic loop is exact (no loop-carried p)
    h0 = scene_hand_start[scene]
    dp = wp.vec3(0.0, 0.0, 0.0)
    dacc = float(0.0)
    src_new = src
    for k in range(scene_hand_count[scene]):
        h = h0 + k
        if inside_box(p, hand_lo[h], hand_hi[h]):
            phi, grad = hand_sdf_lerp(
                p, a0, b0, a1, b1, r0, r1, s, hand_capsule_start[h], hand_capsule_count[h], hand_smooth[h]
            )
            ddp, removed = push_out(phi, grad, hand_thickness[h])
            if removed != 0.0:
                dp += ddp
                dacc += removed
                src_new = h
    return dp, dacc, src_new


# slack [m] of the capsule-sphere cull: far above float32 rounding at head scale (~1e-8 m)
CULL_SLACK = wp.constant(1.0e-6)

# vec4 per capsule in a capsules-now buffer: (centre, bound radius), (a, ra), (b, rb)
NOW_STRIDE = wp.constant(3)


@wp.func
def capsule_now_one(
    hh: int,
    ci: int,
    base: int,
    hand_capsule_count: wp.array[wp.int32],
    hand_smooth: wp.array[float],
    hand_thickness: wp.array[float],
    a0: wp.array[wp.vec3],
    b0: wp.array[wp.vec3],
    a1: wp.array[wp.vec3],
    b1: wp.array[wp.vec3],
    r0: wp.array[wp.vec2],
    r1: wp.array[wp.vec2],
    s: float,
    capsule_now: wp.array[wp.vec4],
):
    """Write capsule ``ci`` (of hand ``hh``) at frame fraction ``s`` into ``capsule_now[base + NOW_STRIDE ci ...]``:
    the cull sphere (centre m, radius |ab| / 2 + max(ra, rb) + reach), then (a, ra) and (b, rb), the values
    :func:`~decafsim.kernels.capsule_sweep.capsule_at` gives. The capsule's distance is at least |p - m| minus
    that radius plus reach (as :func:`~decafsim.kernels.capsule_sweep.capsule_lower_bound`); reach = thickness
    + smooth * log(count) (with slack) bounds how far below the hard minimum the soft one lies, so outside
    every sphere the hand's constraint C = phi - thickness is > 0. The per-vertex passes then read 2 vec4 per
    capsule instead of 6 arrays."""
    reach = hand_thickness[hh] + hand_smooth[hh] * wp.log(float(hand_capsule_count[hh])) * 1.001 + CULL_SLACK
    ca, cb, ra, rb = capsule_at(ci, a0, b0, a1, b1, r0, r1, s)
    m = (ca + cb) * 0.5
    j = base + NOW_STRIDE * ci
    capsule_now[j] = wp.vec4(m[0], m[1], m[2], wp.length(cb - ca) * 0.5 + wp.max(ra, rb) + reach)
    capsule_now[j + 1] = wp.vec4(ca[0], ca[1], ca[2], ra)
    capsule_now[j + 2] = wp.vec4(cb[0], cb[1], cb[2], rb)


@wp.func
def hand_capsules_now(
    hh: int,
    base: int,
    hand_capsule_start: wp.array[wp.int32],
    hand_capsule_count: wp.array[wp.int32],
    hand_smooth: wp.array[float],
    hand_thickness: wp.array[float],
    a0: wp.array[wp.vec3],
    b0: wp.array[wp.vec3],
    a1: wp.array[wp.vec3],
    b1: wp.array[wp.vec3],
    r0: wp.array[wp.vec2],
    r1: wp.array[wp.vec2],
    s: float,
    capsule_now: wp.array[wp.vec4],
):
    """:func:`capsule_now_one` for every capsule of hand ``hh``, one after the other."""
    for k in range(hand_capsule_count[hh]):
        capsule_now_one(hh, hand_capsule_start[hh] + k, base, hand_capsule_count, hand_smooth, hand_thickness,
                        a0, b0, a1, b1, r0, r1, s, capsule_now)


@wp.func
def capsules_now_strided(
    first: int,
    step: int,
    base: int,
    hand_count: int,
    capsule_count: int,
    hand_capsule_start: wp.array[wp.int32],
    hand_capsule_count: wp.array[wp.int32],
    hand_smooth: wp.array[float],
    hand_thickness: wp.array[float],
    a0: wp.array[wp.vec3],
    b0: wp.array[wp.vec3],
    a1: wp.array[wp.vec3],
    b1: wp.array[wp.vec3],
    r0: wp.array[wp.vec2],
    r1: wp.array[wp.vec2],
    s: float,
    capsule_now: wp.array[wp.vec4],
):
    """:func:`capsule_now_one` for capsules first, first + step, ... < ``capsule_count``: the threads of a
    persistent kernel write one capsule each (the hands' capsule ranges are consecutive and ascending,
    so a capsule's hand is the last whose start is <= it; a walk over the ``hand_count`` starts)."""
    hh = int(0)
    for ci in range(first, capsule_count, step):
        while hh + 1 < hand_count and hand_capsule_start[hh + 1] <= ci:
            hh += 1
        capsule_now_one(hh, ci, base, hand_capsule_count, hand_smooth, hand_thickness,
                        a0, b0, a1, b1, r0, r1, s, capsule_now)


@wp.func
def capsule_now_ends(capsule_now: wp.array[wp.vec4], j: int):
    """(a, b, ra, rb) of the capsule at ``capsule_now[j]`` (its cull sphere; :func:`capsule_now_one`):
    the values :func:`~decafsim.kernels.capsule_sweep.capsule_at` gave for it."""
    ca = capsule_now[j + 1]
    cb = capsule_now[j + 2]
    return wp.vec3(ca[0], ca[1], ca[2]), wp.vec3(cb[0], cb[1], cb[2]), ca[3], cb[3]


@wp.func
def near_capsules(p: wp.vec3, capsule_now: wp.array[wp.vec4], base: int, start: int, first: int, count: int, step: int,
                  margin: float):
    """False only when ``p`` lies farther than ``margin`` [m] outside the cull spheres of capsules first,
    first + step, ... < count of [start, start + count) in ``capsule_now[base + ...]`` (there C > margin;
    NaN: True). ``first, step`` = 0, 1: all; a lane of a group takes its own (kernels/xpbd_group.py).
    Margin 0 for the contact itself, the planes' margin for kernels/xpbd_planes.py."""
    near = bool(False)
    for k in range(first, count, step):
        c = capsule_now[base + NOW_STRIDE * (start + k)]
        d = p - wp.vec3(c[0], c[1], c[2])
        r = c[3] + margin
        if not (wp.dot(d, d) >= r * r):
            near = True
    return near


@wp.func
def near_hands(
    p: wp.vec3,
    scene: int,
    scene_hand_start: wp.array[wp.int32],
    scene_hand_count: wp.array[wp.int32],
    hand_capsule_start: wp.array[wp.int32],
    hand_capsule_count: wp.array[wp.int32],
    hand_lo: wp.array[wp.vec3],
    hand_hi: wp.array[wp.vec3],
    capsule_now: wp.array[wp.vec4],
):
    """False only when ``p`` is outside every hand of its scene: outside the hand's box or all its
    capsules' cull spheres (:func:`hand_capsules_now`); there C > 0 exactly."""
    near = bool(False)
    for hk in range(scene_hand_count[scene]):
        hh = scene_hand_start[scene] + hk
        if inside_box(p, hand_lo[hh], hand_hi[hh]):
            if near_capsules(p, capsule_now, 0, hand_capsule_start[hh], 0, hand_capsule_count[hh], 1, 0.0):
                near = True
    return near


@wp.func
def soft_min_sums_now(p: wp.vec3, capsule_now: wp.array[wp.vec4], base: int, start: int, first: int, count: int,
                      step: int, smooth: float):
    """One-pass soft-minimum sums over capsules first, first + step, ... of [start, start + count) in
    ``capsule_now[base + ...]``: (m, sum_i w_i, sum_i w_i grad d_i), w_i = exp(-(d_i - m) / smooth).

    An online log-sum-exp: the shift m is the running minimum, and the sums are rescaled by
    exp(-(m_old - m_new) / smooth) when it drops, so every capsule's distance is evaluated once.
    Capsules whose lower bound |p - m| - (cull radius) (loose by the hand's reach, still a bound)
    exceeds the running minimum by SKIP * smooth (weight < e^-30) are skipped.
    """
    m = float(1.0e10)
    wsum = float(0.0)
    gsum = wp.vec3(0.0, 0.0, 0.0)
    for k in range(first, count, step):
        j = base + NOW_STRIDE * (start + k)
        c = capsule_now[j]
        lower = wp.length(p - wp.vec3(c[0], c[1], c[2])) - c[3]
        if not (lower - m >= SKIP * smooth):  # NaN capsules are evaluated (and reported)
            ca = capsule_now[j + 1]
            cb = capsule_now[j + 2]
            d, g = tapered_capsule_sdf(p, wp.vec3(ca[0], ca[1], ca[2]), wp.vec3(cb[0], cb[1], cb[2]), ca[3], cb[3])
            if d < m:
                scale = wp.exp((d - m) / smooth)
                wsum = wsum * scale + 1.0
                gsum = gsum * scale + g
                m = d
            else:
                w = wp.exp(-(d - m) / smooth)
                wsum += w
                gsum += g * w
    return m, wsum, gsum


@wp.func
def hand_sdf_now(p: wp.vec3, capsule_now: wp.array[wp.vec4], start: int, count: int, smooth: float):
    """:func:`~decafsim.kernels.capsule_sweep.hand_sdf_lerp` at this substep's fraction from the ``capsule_now``
    buffer, in one pass (:func:`soft_min_sums_now`; the two-pass form evaluates most capsules twice and reads 6
    arrays per capsule). Equal to the two-pass form to float rounding; forward only (its adjoint would have to
    replay the rescaling).
    """
    m, wsum, gsum = soft_min_sums_now(p, capsule_now, 0, start, 0, count, 1, smooth)
    return m - smooth * wp.log(wsum), gsum / wsum


@wp.func
def contact_hands_now(
    p: wp.vec3,
    src: int,
    scene: int,
    # Model:
    scene_hand_start: wp.array[wp.int32],
    scene_hand_count: wp.array[wp.int32],
    hand_capsule_start: wp.array[wp.int32],
    hand_capsule_count: wp.array[wp.int32],
    hand_smooth: wp.array[float],
    hand_thickness: wp.array[float],
    # Control:
    hand_lo: wp.array[wp.vec3],
    hand_hi: wp.array[wp.vec3],
    capsule_now: wp.array[wp.vec4],
):
    """:func:`contact_hands` (Eq. 19) with the hands of this substep's ``capsule_now`` buffer and
    :func:`hand_sdf_now`: the forward-only passes (block, persistent, sequential, untaped launches)."""
    h0 = scene_hand_start[scene]
    dp = wp.vec3(0.0, 0.0, 0.0)
    dacc = float(0.0)
    src_new = src
    for k in range(scene_hand_count[scene]):
        h = h0 + k
        if inside_box(p, hand_lo[h], hand_hi[h]):
            phi, grad = hand_sdf_now(p, capsule_now, hand_capsule_start[h], hand_capsule_count[h], hand_smooth[h])
            ddp, removed = push_out(phi, grad, hand_thickness[h])
            if removed != 0.0:
                dp += ddp
                dacc += removed
                src_new = h
    return dp, dacc, src_new


@wp.func
def contact_mesh(p: wp.vec3, acc: float, src: int, mesh: wp.uint64, thickness: float, max_dist: float):
    """Project ``p`` out of a closed triangle mesh collider (Eq. 19 against its surface).

    Points inside the mesh or closer than ``thickness`` [m] to it are moved to the closest
    surface point plus ``thickness`` along the outward direction; points farther than
    ``max_dist`` [m] from the surface are not found (document: keep steps small).
    """
    q = wp.mesh_query_point_sign_normal(mesh, p, max_dist)
    if q.result:
        cp = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
        d = p - cp
        dist = wp.length(d)
        phi = q.sign * dist
        if phi < thickness:
            n = wp.mesh_eval_face_normal(mesh, q.face)
            if dist > 1.0e-9:
                n = d * (q.sign / dist)
            p = cp + n * thickness
            acc = acc + (thickness - phi)
            src = SOURCE_MESH
    return p, acc, src
