"""Contact planes of the hand collision (paper Eq. 19, C(p) = n^T p - h), built once per substep.

The paper's collision constraint is a plane, as in position-based dynamics (Mueller et al. 2007,
Sec. 3.4): collision constraints are generated once per (sub)step, after the prediction, and the
solver iterations project onto them. Here each head vertex gets, from its predicted position p0,

- the plane of hand h when its clearance c0 = phi_h(p0) - thickness_h is below :data:`PLANE_MARGIN`
  (and no other hand's is): the tangent plane of the SDF at p0, n = grad / |grad|,
  C(p) = n . (p - p0) + c0 / |grad| (the plane of :func:`~decafsim.kernels.xpbd_contact.push_out`'s
  step: the same first projection), stored as (n, c0 / |grad| - n . p0) with ``mode`` = h;
- no plane (``mode`` = :data:`PLANE_NONE`, p0 stored in the plane's xyz) when every hand is farther
  than the margin: an iteration then evaluates the hand exactly only if the vertex has moved more than
  half the margin from p0 (the SDF's slope is at most ~1, so closer to p0 it cannot touch);
- ``mode`` = :data:`PLANE_EXACT` when two hands are within the margin or the gradient vanishes:
  the exact per-iteration contact of :mod:`~decafsim.kernels.xpbd_contact`.

For a convex part of the hand (a capsule) the tangent plane lies outside the body, so a vertex on the
plane's positive side is outside the hand; in the soft union's creases the plane is a first-order
approximation, corrected at the next substep. The SDF is evaluated once per vertex and substep
instead of once per iteration. Every solver path uses these functions, so their results agree.
"""

import types

import warp as wp

from decafsim.kernels import local_kernel
from decafsim.kernels.capsule_sweep import hand_sdf_lerp, inside_box
from decafsim.kernels.xpbd_contact import near_capsules
from decafsim.kernels.xpbd_lanes import group_any, group_hand_sdf

PLANE_MARGIN = wp.constant(2.0e-3)
"""Clearance [m] below which a vertex gets its hand's plane for the substep."""

PLANE_NONE = wp.constant(-1)
PLANE_EXACT = wp.constant(-2)


@wp.func
def tangent_plane(p0: wp.vec3, phi: float, grad: wp.vec3, thickness: float):
    """(n, k) of the plane C(p) = n . p + k = (phi - thickness + grad . (p - p0)) / |grad|, n = grad / |grad|."""
    inv = 1.0 / wp.length(grad)
    n = grad * inv
    return wp.vec4(n[0], n[1], n[2], (phi - thickness) * inv - wp.dot(n, p0))


@wp.func
def plane_of_hand(p0: wp.vec3, phi: float, grad: wp.vec3, thickness: float, h: int):
    """(plane, hands within the margin (0 or 1), hand index or PLANE_EXACT) of one hand's SDF at p0."""
    c = phi - thickness
    if c >= PLANE_MARGIN:
        return wp.vec4(0.0, 0.0, 0.0, 0.0), 0, PLANE_NONE
    if wp.dot(grad, grad) <= 1.0e-12:  # no direction (NaN passes on and is reported)
        return wp.vec4(0.0, 0.0, 0.0, 0.0), 1, PLANE_EXACT
    return tangent_plane(p0, phi, grad, thickness), 1, h


@wp.func
def inside_box_within(p: wp.vec3, lo: wp.vec3, hi: wp.vec3, margin: float):
    """:func:`~decafsim.kernels.capsule_sweep.inside_box` of the box grown by ``margin`` [m] on every side."""
    m = wp.vec3(margin, margin, margin)
    return inside_box(p, lo - m, hi + m)


@wp.func(inline=True)
def hand_plane_sums(
    p0: wp.vec3,
    scene: int,
    lane: int,
    lanes: int,
    base: int,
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
    """The planes of the hands within the margin of ``p0`` from this substep's capsules
    (``capsule_now[base + ...]``), each hand's capsules split over the ``lanes`` of a group
    (:func:`~decafsim.kernels.xpbd_lanes.group_hand_sdf`; ``lane, lanes`` = 0, 1: one thread, the serial
    soft minimum): (sum of planes, how many, the last one's mode); :func:`contact_plane` makes the vertex's
    plane of them. Call with every lane of the group (the same bits on every lane)."""
    plane = wp.vec4(0.0, 0.0, 0.0, 0.0)
    count = int(0)
    mode = int(PLANE_NONE)
    h0 = scene_hand_start[scene]
    for hk in range(scene_hand_count[scene]):
        h = h0 + hk
        if inside_box_within(p0, hand_lo[h], hand_hi[h], PLANE_MARGIN):
            start = hand_capsule_start[h]
            n_caps = hand_capsule_count[h]
            near = int(0)
            if near_capsules(p0, capsule_now, base, start, lane, n_caps, lanes, PLANE_MARGIN):
                near = 1
            if group_any(near, lanes) != 0:
                phi, grad = group_hand_sdf(p0, lane, lanes, base, start, n_caps, hand_smooth[h], capsule_now)
                pl, n, md = plane_of_hand(p0, phi, grad, hand_thickness[h], h)
                if n > 0:
                    plane += pl
                    count += n
                    mode = md
    return plane, count, mode


@wp.func(inline=True)
def hand_plane_sums_lerp(
    p0: wp.vec3,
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
    """:func:`hand_plane_sums` from the frame's capsule ends at fraction ``s`` (the differentiable form,
    :func:`~decafsim.kernels.capsule_sweep.hand_sdf_lerp`: a pure accumulation, so Warp's adjoint is exact)."""
    plane = wp.vec4(0.0, 0.0, 0.0, 0.0)
    count = int(0)
    mode = int(PLANE_NONE)
    h0 = scene_hand_start[scene]
    for k in range(scene_hand_count[scene]):
        h = h0 + k
        if inside_box_within(p0, hand_lo[h], hand_hi[h], PLANE_MARGIN):
            phi, grad = hand_sdf_lerp(p0, a0, b0, a1, b1, r0, r1, s, hand_capsule_start[h], hand_capsule_count[h],
                                      hand_smooth[h])
            pl, n, md = plane_of_hand(p0, phi, grad, hand_thickness[h], h)
            if n > 0:
                plane += pl
                count += n
                mode = md
    return plane, count, mode


@wp.func(inline=True)
def contact_plane(p0: wp.vec3, w: float, plane_sum: wp.vec4, count: int, mode: int):
    """The vertex's (plane, mode) for the substep from :func:`hand_plane_sums` / :func:`hand_plane_sums_lerp`: one
    hand's plane, none (p0 kept in xyz) or PLANE_EXACT (two or more hands within the margin, or no gradient).
    Pinned vertices (w = 0) get none."""
    if w > 0.0 and count == 1:
        return plane_sum, mode
    if w > 0.0 and count > 1:
        return plane_sum, int(PLANE_EXACT)
    return wp.vec4(p0[0], p0[1], p0[2], 0.0), int(PLANE_NONE)


@wp.func
def plane_push(p: wp.vec3, plane: wp.vec4):
    """Hard projection onto the plane's positive side (Eq. 19): (dp, removed depth [m]); NaN propagates."""
    n = wp.vec3(plane[0], plane[1], plane[2])
    c = wp.dot(n, p) + plane[3]
    if not (c >= 0.0):
        return n * (-c), -c
    return wp.vec3(0.0, 0.0, 0.0), 0.0


@wp.func
def needs_exact_contact(p: wp.vec3, plane: wp.vec4, mode: int):
    """True where an iteration must evaluate the hand exactly: PLANE_EXACT, or no plane and ``p`` more than
    half the margin from the p0 stored in the plane."""
    if mode == PLANE_EXACT:
        return True
    if mode == PLANE_NONE:
        d = p - wp.vec3(plane[0], plane[1], plane[2])
        r = 0.5 * PLANE_MARGIN
        return not (wp.dot(d, d) <= r * r)
    return False


def planes_kernel(module: str, *, culled_planes: bool, enable_backward: bool):
    """The kernel ``contact_planes`` in Warp module ``module``; ``culled_planes`` compiles the planes from this
    substep's culled capsules (chosen at run time by its ``cull`` argument, else ignored: ``wp.static``)."""

    @local_kernel(module, enable_backward=enable_backward)
    def contact_planes(
        cull: int,
        # Model:
        inv_mass: wp.array[float],
        vertex_scene: wp.array[wp.int32],
        scene_hand_start: wp.array[wp.int32],
        scene_hand_count: wp.array[wp.int32],
        hand_capsule_start: wp.array[wp.int32],
        hand_capsule_count: wp.array[wp.int32],
        hand_smooth: wp.array[float],
        hand_thickness: wp.array[float],
        capsule_now: wp.array[wp.vec4],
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
        # State in: the predicted positions [m]
        q_in: wp.array[wp.vec3],
        # State out:
        plane_out: wp.array[wp.vec4],
        mode_out: wp.array[wp.int32],
    ):
        """Each vertex's contact plane for the substep at frame fraction ``s`` (:func:`contact_plane`), from this
        substep's ``capsule_now`` (``cull`` != 0, forward only) or the capsule ends (the taped path)."""
        i = wp.tid()
        p0 = q_in[i]
        sc = vertex_scene[i]
        culled = False
        if wp.static(culled_planes):
            culled = cull != 0
        if culled:
            ps, n, md = hand_plane_sums(p0, sc, 0, 1, 0, scene_hand_start, scene_hand_count, hand_capsule_start,
                                        hand_capsule_count, hand_smooth, hand_thickness, hand_lo, hand_hi, capsule_now)
        else:
            ps, n, md = hand_plane_sums_lerp(p0, sc, scene_hand_start, scene_hand_count, hand_capsule_start, hand_capsule_count,
                                             hand_smooth, hand_thickness, hand_lo, hand_hi, a0, b0, a1, b1, r0, r1, s)
        pl, mode = contact_plane(p0, inv_mass[i], ps, n, md)
        plane_out[i] = pl
        mode_out[i] = mode

    return contact_planes


# for models without requires_grad (kernels.forward_only: with adjoints this module compiles ~4x longer cold)
FORWARD = types.SimpleNamespace(contact_planes=planes_kernel(__name__ + "_forward", culled_planes=True, enable_backward=False))
# the differentiable path: the planes of the interpolated capsules, with adjoints
TAPED = types.SimpleNamespace(contact_planes=planes_kernel(__name__ + "_taped", culled_planes=False, enable_backward=True))
