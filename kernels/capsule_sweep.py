"""The hand's signed distance at any fraction of a frame: tapered capsules swept linearly.

Hand: the smooth union of tapered capsules of :mod:`decafsim.kernels.capsule_sdf`, with each
capsule swept linearly from its frame-start pose (a0, b0, r0) to its frame-end pose
(a1, b1, r1); ``s`` in [0, 1] is the fraction of the frame. At ``s = 1`` :func:`hand_sdf_lerp`
equals :func:`~decafsim.kernels.capsule_sdf.hand_sdf` exactly.

Inside: :func:`capsule_at` (one capsule at ``s``), the two-pass soft minimum
:func:`hand_sdf_lerp` (hard-minimum shift, then the sums; differentiable with ``wp.Tape``), the
motion of the hand surface under a point between two fractions (:func:`hand_surface_motion`,
for friction), the swept-box test :func:`inside_box`, and the cull shared with the one-pass
form on this substep's capsule buffer (:func:`capsule_lower_bound`, ``SKIP``;
:mod:`~decafsim.kernels.xpbd_contact`). The collision (Eq. 19) and friction that call these
are :mod:`~decafsim.kernels.xpbd_contact` and :mod:`~decafsim.kernels.xpbd_friction`.
"""

import warp as wp

from decafsim.kernels.capsule_sdf import tapered_capsule_sdf


@wp.func
def capsule_at(
    i: int,
    a0: wp.array[wp.vec3],
    b0: wp.array[wp.vec3],
    a1: wp.array[wp.vec3],
    b1: wp.array[wp.vec3],
    r0: wp.array[wp.vec2],
    r1: wp.array[wp.vec2],
    s: float,
):
    """Capsule ``i`` at frame fraction ``s``: (a, b, ra, rb)."""
    u = 1.0 - s
    a = a0[i] * u + a1[i] * s
    b = b0[i] * u + b1[i] * s
    r = r0[i] * u + r1[i] * s
    return a, b, r[0], r[1]


@wp.func
def capsule_lower_bound(p: wp.vec3, a: wp.vec3, b: wp.vec3, ra: float, rb: float):
    """Cheap lower bound [m] of the tapered-capsule distance: |p - mid| - |ab| / 2 - max(ra, rb)."""
    return wp.length(p - (a + b) * 0.5) - wp.length(b - a) * 0.5 - wp.max(ra, rb)


# capsules whose weight exp(-(d - dmin) / smooth) is below exp(-SKIP) ~ 1e-13 are skipped
SKIP = wp.constant(30.0)


@wp.func
def hand_min_distance_lerp(
    p: wp.vec3,
    a0: wp.array[wp.vec3],
    b0: wp.array[wp.vec3],
    a1: wp.array[wp.vec3],
    b1: wp.array[wp.vec3],
    r0: wp.array[wp.vec2],
    r1: wp.array[wp.vec2],
    s: float,
    start: int,
    count: int,
):
    """Hard minimum [m] of the capsule distances: only the shift of a stable log-sum-exp."""
    dmin = float(1.0e10)
    for k in range(count):
        a, b, ra, rb = capsule_at(start + k, a0, b0, a1, b1, r0, r1, s)
        if not (capsule_lower_bound(p, a, b, ra, rb) >= dmin):  # NaN capsules are evaluated
            d, g = tapered_capsule_sdf(p, a, b, ra, rb)
            dmin = wp.min(dmin, d)
    return dmin


@wp.func_grad(hand_min_distance_lerp)
def adj_hand_min_distance_lerp(
    p: wp.vec3,
    a0: wp.array[wp.vec3],
    b0: wp.array[wp.vec3],
    a1: wp.array[wp.vec3],
    b1: wp.array[wp.vec3],
    r0: wp.array[wp.vec2],
    r1: wp.array[wp.vec2],
    s: float,
    start: int,
    count: int,
    adj_ret: float,
):
    # The soft minimum and its weights do not depend on the shift (d phi / d dmin = 0), so a
    # zero adjoint is exact; Warp 1.19's automatic adjoint of wp.min in a dynamic loop is NaN.
    pass


@wp.func
def hand_soft_min_sums_lerp(
    p: wp.vec3,
    a0: wp.array[wp.vec3],
    b0: wp.array[wp.vec3],
    a1: wp.array[wp.vec3],
    b1: wp.array[wp.vec3],
    r0: wp.array[wp.vec2],
    r1: wp.array[wp.vec2],
    s: float,
    start: int,
    count: int,
    smooth: float,
    dmin: float,
):
    """sum_i w_i and sum_i w_i grad d_i, w_i = exp(-(d_i - dmin) / smooth).

    Every dynamic loop of this module lives alone in a function that only accumulates and
    returns its sums: Warp 1.19's adjoint does not replay a dynamic loop before the code
    after it in the same function, so nonlinear uses of loop results must sit in the caller.
    """
    wsum = float(0.0)
    gsum = wp.vec3(0.0, 0.0, 0.0)
    for k in range(count):
        a, b, ra, rb = capsule_at(start + k, a0, b0, a1, b1, r0, r1, s)
        if not (capsule_lower_bound(p, a, b, ra, rb) - dmin >= SKIP * smooth):
            d, g = tapered_capsule_sdf(p, a, b, ra, rb)
            w = wp.exp(-(d - dmin) / smooth)
            wsum += w
            gsum += g * w
    return wsum, gsum


@wp.func
def axis_point_motion(
    p: wp.vec3,
    a: wp.vec3,
    b: wp.vec3,
    i: int,
    a0: wp.array[wp.vec3],
    b0: wp.array[wp.vec3],
    a1: wp.array[wp.vec3],
    b1: wp.array[wp.vec3],
    s0: float,
    s1: float,
):
    """Displacement [m] from fraction s0 to s1 of capsule ``i``'s axis point nearest ``p`` (axis a-b at s1):
    (a(s1) - a(s0)) (1 - t) + (b(s1) - b(s0)) t."""
    ab = b - a
    t = wp.clamp(wp.dot(p - a, ab) / wp.max(wp.dot(ab, ab), 1.0e-20), 0.0, 1.0)
    da = (a1[i] - a0[i]) * (s1 - s0)
    db = (b1[i] - b0[i]) * (s1 - s0)
    return da * (1.0 - t) + db * t


@wp.func
def surface_motion_sums(
    p: wp.vec3,
    a0: wp.array[wp.vec3],
    b0: wp.array[wp.vec3],
    a1: wp.array[wp.vec3],
    b1: wp.array[wp.vec3],
    r0: wp.array[wp.vec2],
    r1: wp.array[wp.vec2],
    s0: float,
    s1: float,
    start: int,
    count: int,
    smooth: float,
    dmin: float,
):
    """sum_i w_i and sum_i w_i (displacement of capsule i's axis point nearest p) from s0 to s1."""
    wsum = float(0.0)
    disp = wp.vec3(0.0, 0.0, 0.0)
    for k in range(count):
        i = start + k
        a, b, ra, rb = capsule_at(i, a0, b0, a1, b1, r0, r1, s1)
        if not (capsule_lower_bound(p, a, b, ra, rb) - dmin >= SKIP * smooth):
            d, g = tapered_capsule_sdf(p, a, b, ra, rb)
            w = wp.exp(-(d - dmin) / smooth)
            wsum += w
            disp += axis_point_motion(p, a, b, i, a0, b0, a1, b1, s0, s1) * w
    return wsum, disp


@wp.func
def hand_sdf_lerp(
    p: wp.vec3,
    a0: wp.array[wp.vec3],
    b0: wp.array[wp.vec3],
    a1: wp.array[wp.vec3],
    b1: wp.array[wp.vec3],
    r0: wp.array[wp.vec2],
    r1: wp.array[wp.vec2],
    s: float,
    start: int,
    count: int,
    smooth: float,
):
    """Signed distance [m] and gradient of the hand's capsules [start, start+count) at fraction s."""
    dmin = hand_min_distance_lerp(p, a0, b0, a1, b1, r0, r1, s, start, count)
    wsum, gsum = hand_soft_min_sums_lerp(p, a0, b0, a1, b1, r0, r1, s, start, count, smooth, dmin)
    phi = dmin - smooth * wp.log(wsum)
    return phi, gsum / wsum


@wp.func
def hand_surface_motion(
    p: wp.vec3,
    a0: wp.array[wp.vec3],
    b0: wp.array[wp.vec3],
    a1: wp.array[wp.vec3],
    b1: wp.array[wp.vec3],
    r0: wp.array[wp.vec2],
    r1: wp.array[wp.vec2],
    s0: float,
    s1: float,
    start: int,
    count: int,
    smooth: float,
):
    """Displacement [m] of the hand surface near ``p`` from fraction s0 to s1.

    Each capsule moves its axis point c(t) nearest ``p`` by (a(s1)-a(s0))(1-t) + (b(s1)-b(s0)) t;
    capsules are blended with the SDF's soft-min weights at s1.
    """
    dmin = hand_min_distance_lerp(p, a0, b0, a1, b1, r0, r1, s1, start, count)
    wsum, disp = surface_motion_sums(p, a0, b0, a1, b1, r0, r1, s0, s1, start, count, smooth, dmin)
    return disp / wsum


@wp.func
def inside_box(p: wp.vec3, lo: wp.vec3, hi: wp.vec3):
    """True when ``p`` lies in the axis-aligned box [lo, hi] (also for NaN bounds, so bad capsules are reported)."""
    out = p[0] < lo[0] or p[1] < lo[1] or p[2] < lo[2] or p[0] > hi[0] or p[1] > hi[1] or p[2] > hi[2]
    return not out
