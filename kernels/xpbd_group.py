"""Per-vertex group functions of the persistent Jacobi kernel (kernels/xpbd_gather_shared.py).

A *group* of ``lanes`` threads owns one vertex: the hand contact is split across the group (each lane takes every
``lanes``-th capsule, runs the one-pass soft minimum of :func:`~decafsim.kernels.xpbd_contact.hand_sdf_now` on them,
and the group merges the partial (minimum, weight, gradient) sums), and so are friction and the stretch residual.
With one lane (and on CPU, where the shuffles are no-ops) each function is its serial form. Forward only.
"""

import warp as wp

from decafsim.kernels.capsule_sdf import tapered_capsule_sdf
from decafsim.kernels.capsule_sweep import SKIP, axis_point_motion, capsule_lower_bound, inside_box
from decafsim.kernels.xpbd_contact import NOW_STRIDE, SOURCE_MESH, capsule_now_ends, contact_mesh, near_capsules, push_out
from decafsim.kernels.xpbd_friction import coulomb_friction, mesh_friction
from decafsim.kernels.xpbd_lanes import group_any, group_hand_sdf, group_min, group_sum, group_sum3

wp.set_module_options({"enable_backward": False})

@wp.func
def group_hand_contact(
    p: wp.vec3,
    src: int,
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
    """Eq. 19 against the hands of ``scene``, exactly at ``p``, the capsules split over the group's lanes.

    Each lane runs the cull (outside the hand's box or every capsule's cull sphere: C > 0 exactly,
    :func:`~decafsim.kernels.xpbd_contact.near_capsules`) on its own capsules, then
    :func:`~decafsim.kernels.xpbd_lanes.group_hand_sdf`.
    Call with every lane of the group (shuffles inside). Returns (dp, removed penetration, src).
    """
    dp = wp.vec3(0.0, 0.0, 0.0)
    dacc = float(0.0)
    src_new = src
    h0 = scene_hand_start[scene]
    for hk in range(scene_hand_count[scene]):
        h = h0 + hk
        if inside_box(p, hand_lo[h], hand_hi[h]):  # the same p on every lane: a uniform branch
            start = hand_capsule_start[h]
            count = hand_capsule_count[h]
            near = int(0)
            if near_capsules(p, capsule_now, base, start, lane, count, lanes, 0.0):
                near = 1
            if group_any(near, lanes) != 0:
                phi, grad = group_hand_sdf(p, lane, lanes, base, start, count, hand_smooth[h], capsule_now)
                ddp, removed = push_out(phi, grad, hand_thickness[h])
                if removed != 0.0:
                    dp += ddp
                    dacc += removed
                    src_new = h
    return dp, dacc, src_new


@wp.func
def group_friction(
    p: wp.vec3,
    x: wp.vec3,
    acc: float,
    src: int,
    lane: int,
    lanes: int,
    # Model:
    hand_capsule_start: wp.array[wp.int32],
    hand_capsule_count: wp.array[wp.int32],
    hand_smooth: wp.array[float],
    hand_mu_static: wp.array[float],
    hand_mu_kinetic: wp.array[float],
    mesh: wp.uint64,
    mesh_thickness: float,
    mesh_max_dist: float,
    mesh_mu_static: float,
    mesh_mu_kinetic: float,
    # Control:
    a0: wp.array[wp.vec3],
    b0: wp.array[wp.vec3],
    a1: wp.array[wp.vec3],
    b1: wp.array[wp.vec3],
    capsule_now: wp.array[wp.vec4],
    base: int,
    s0: float,
    s1: float,
):
    """:func:`~decafsim.kernels.xpbd_integrate.finish_vertex` (friction, then the mesh colliders once
    more), the hand's capsules split over the group's lanes: the hard minimum (exact in any order),
    then one pass for the soft-min weights, gradient and surface motion (the serial form's two
    passes add the same weights in the same order, so with one lane the result is its bits).
    The capsules at ``s1`` come from this substep's ``capsule_now[base + ...]`` (shared memory in
    kernels/xpbd_gather_shared.py), their motion from the frame's ends ``a0`` ... ``b1``.
    Call with every lane of the group (shuffles inside)."""
    if acc > 0.0:
        if src >= 0:
            start = hand_capsule_start[src]
            count = hand_capsule_count[src]
            smooth = hand_smooth[src]
            dmin = float(1.0e10)
            for k in range(lane, count, lanes):
                a, b, ra, rb = capsule_now_ends(capsule_now, base + NOW_STRIDE * (start + k))
                if not (capsule_lower_bound(p, a, b, ra, rb) >= dmin):  # NaN capsules are evaluated
                    d, g = tapered_capsule_sdf(p, a, b, ra, rb)
                    dmin = wp.min(dmin, d)
            dmin = group_min(dmin, lanes)
            wsum = float(0.0)
            gsum = wp.vec3(0.0, 0.0, 0.0)
            disp = wp.vec3(0.0, 0.0, 0.0)
            for k in range(lane, count, lanes):
                ci = start + k
                a, b, ra, rb = capsule_now_ends(capsule_now, base + NOW_STRIDE * ci)
                if not (capsule_lower_bound(p, a, b, ra, rb) - dmin >= SKIP * smooth):
                    d, g = tapered_capsule_sdf(p, a, b, ra, rb)
                    w = wp.exp(-(d - dmin) / smooth)
                    wsum += w
                    gsum += g * w
                    disp += axis_point_motion(p, a, b, ci, a0, b0, a1, b1, s0, s1) * w
            wsum = group_sum(wsum, lanes)
            gsum = group_sum3(gsum, lanes)
            disp = group_sum3(disp, lanes)
            grad = gsum / wsum
            gl = wp.length(grad)
            if gl > 1.0e-6:
                p = coulomb_friction(p, x, disp / wsum, grad / gl, acc, hand_mu_static[src], hand_mu_kinetic[src])
        elif src == SOURCE_MESH:
            p = mesh_friction(p, x, acc, mesh, mesh_max_dist, mesh_mu_static, mesh_mu_kinetic)
        if mesh != wp.uint64(0):
            p, _acc, _src = contact_mesh(p, acc, src, mesh, mesh_thickness, mesh_max_dist)
    return p


@wp.func
def strided_stretch_residual(
    tid: int,
    threads: int,
    element_count: int,
    elem_idx: wp.array[wp.vec4i],
    elem_rest: wp.array[wp.vec2],
    q: wp.array[wp.vec3],
    q_alt: wp.array[wp.vec3],
    parity: int,
):
    """max |C| / l0 (Eq. 17) of the stretch constraints this thread strides over (elements tid, tid + threads,
    ...), positions from ``q`` (parity 0) or ``q_alt`` (1)."""
    r = float(0.0)
    for c in range(tid, element_count, threads):
        e = elem_idx[c]
        l0 = elem_rest[c][0]
        if l0 > 0.0:
            y1 = q[e[0]]
            y2 = q[e[1]]
            if parity == 1:
                y1 = q_alt[e[0]]
                y2 = q_alt[e[1]]
            r = wp.max(r, wp.abs(wp.length(y1 - y2) - l0) / l0)
    return r
