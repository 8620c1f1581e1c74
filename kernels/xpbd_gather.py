"""Persistent Jacobi frame, vertex-gathered: one grid barrier per iteration (Sec. 4.3, Eq. 17-20).

The persistent kernel of the eighth to tenth sessions scattered: a thread per element added its
corrections to its vertices (atomics), a barrier, a thread per vertex applied them, a barrier: two
dependent phases per iteration (2.30 ms per frame for the default head on an H100, eleventh session,
where this kernel takes 1.28 and :mod:`~decafsim.kernels.xpbd_gather_shared`, which the solver runs
where it fits, 1.03). Here a *group* of ``lanes`` threads owns one vertex and gathers: each lane
evaluates some of the elements that touch the vertex (the vertex's incidences, listed in
``inc_code``), keeps only the vertex's own correction, and the group sums them with warp
shuffles (:func:`~decafsim.kernels.xpbd_lanes.group_sum3`); every lane then applies the average, tracking (Eq. 20) and
contact (Eq. 19) to the same numbers and lane 0 stores the vertex in the *other* position
buffer. An iteration reads one buffer and writes the other, so it needs one barrier, not two.

Each element is evaluated once per incidence (up to 4 times) and each copy of its XPBD
multiplier lives with its incidence (``lam_pair``): the copies see the same positions and do the
same arithmetic, so they stay equal. The hand contact is split across the group too: each lane
takes every ``lanes``-th capsule, runs the one-pass soft minimum of
:func:`~decafsim.kernels.xpbd_contact.hand_sdf_now` on them, and the group merges the partial
(minimum, weight, gradient) sums.

Phases of substep ``sub`` (``i`` over vertices, grid-strided by groups)::

    predict (i), clear the incidence multipliers, this substep's capsules  | barrier
    per iteration: gather, average, tracking, contact: buffer A -> B (i)    | barrier (not after the last)
    friction and velocity (i, the capsules split over the lanes), in place in the buffer the last iteration wrote

This substep's capsules go to slot ``sub % 2`` of ``capsule_now``, so a fast block writing the
next substep's capsules never changes those a slow block still reads. On CPU the kernel runs with
one thread and one lane (the barrier and shuffles are no-ops) and sums each vertex's corrections
in element order, as the atomics of the launch-per-pass Jacobi path do: the two are equal
bitwise (tested). Forward only.
"""

import warp as wp

from decafsim.kernels.capsule_sdf import tapered_capsule_sdf
from decafsim.kernels.xpbd_contact import (
    NOW_STRIDE, SKIP, SOURCE_MESH, SOURCE_NONE, axis_point_motion, capsule_lower_bound, capsule_now_ends, contact_mesh,
    coulomb_friction, capsules_now_strided, inside_box, mesh_friction, near_capsules, push_out,
)
from decafsim.kernels.xpbd_integrate import predict_vertex
from decafsim.kernels.xpbd_lanes import group_any, group_hand_sdf, group_min, group_sum, group_sum3
from decafsim.kernels.xpbd_planes import contact_plane, hand_plane_sums, needs_exact_contact, plane_push
from decafsim.kernels.grid_barrier import grid_barrier
from decafsim.kernels.xpbd_element import element_correction
from decafsim.kernels.xpbd_track import track_correction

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


def _solve_frame_gather(
    # Model:
    threads: int,
    blocks: int,
    lanes: int,
    slots: int,
    substeps: int,
    iterations: int,
    h: float,
    damping_factor: float,
    gravity: wp.vec3,
    pinned: wp.array[wp.int32],
    hand_mu_static: wp.array[float],
    hand_mu_kinetic: wp.array[float],
    mesh_mu_static: float,
    mesh_mu_kinetic: float,
    element_count: int,
    vertex_count: int,
    elem_idx: wp.array[wp.vec4i],
    elem_rest: wp.array[wp.vec2],
    elem_compliance: wp.array[wp.vec2],
    inc_start: wp.array[wp.int32],
    inc_code: wp.array[wp.int32],
    inc_elem: wp.array[wp.vec4i],
    inv_count: wp.array[float],
    elem_inv_mass: wp.array[float],
    inv_mass: wp.array[float],
    vertex_scene: wp.array[wp.int32],
    track_compliance: wp.array[float],
    scene_hand_start: wp.array[wp.int32],
    scene_hand_count: wp.array[wp.int32],
    hand_capsule_start: wp.array[wp.int32],
    hand_capsule_count: wp.array[wp.int32],
    hand_smooth: wp.array[float],
    hand_thickness: wp.array[float],
    mesh: wp.uint64,
    mesh_thickness: float,
    mesh_max_dist: float,
    mesh_rest: wp.array[wp.vec3],
    mesh_clearance: wp.array[float],
    inv_h2: float,
    record: int,
    hand_count: int,
    capsule_count: int,
    # Control:
    pin_target0: wp.array[wp.vec3],
    pin_target1: wp.array[wp.vec3],
    track_weight: wp.array[wp.float32],
    track_target: wp.array[wp.vec3],
    hand_lo: wp.array[wp.vec3],
    hand_hi: wp.array[wp.vec3],
    a0: wp.array[wp.vec3],
    b0: wp.array[wp.vec3],
    a1: wp.array[wp.vec3],
    b1: wp.array[wp.vec3],
    r0: wp.array[wp.vec2],
    r1: wp.array[wp.vec2],
    # State out (in place) and scratch:
    q: wp.array[wp.vec3],
    qd: wp.array[wp.vec3],
    contact: wp.array[float],
    q_alt: wp.array[wp.vec3],
    x_prev: wp.array[wp.vec3],
    lam_pair: wp.array[wp.vec2],
    acc: wp.array[float],
    src: wp.array[wp.int32],
    lam_track: wp.array[float],
    residual_out: wp.array[float],
    capsule_now: wp.array[wp.vec4],
    sync: wp.array[wp.int32],
    plane: wp.array[wp.vec4],
    plane_mode: wp.array[wp.int32],
):
    """One whole frame of every scene, Jacobi with averaging (Eq. 17-20), one barrier per iteration.

    ``inc_start`` [N + 1] / ``inc_code`` [incidences]: vertex i's incidences, element index * 4 +
    the vertex's slot in the element (0..3), in element order, and ``inc_elem`` that element's vertices
    (``elem_idx`` per incidence); ``slots`` = ceil(largest count /
    ``lanes``). ``capsule_now`` holds two substeps' capsules (2 x NOW_STRIDE x ``capsule_count``).
    ``q_alt`` is the second position buffer; the frame ends in ``q``.
    """
    tid = wp.tid()
    lane = tid % lanes
    group = tid // lanes
    groups = threads // lanes
    arrivals = int(0)
    parity = int(0)  # 0: the latest positions are in q, 1: in q_alt
    # a group that owns one vertex for the whole frame keeps its incidence range in registers
    # (the barrier makes every load after it go to L2 again)
    own_k0 = int(0)
    own_k1 = int(0)
    if group < vertex_count:
        own_k0 = inc_start[group]
        own_k1 = inc_start[group + 1]
    for sub in range(substeps):
        s0 = float(sub) / float(substeps)
        s = float(sub + 1) / float(substeps)
        base = (sub % 2) * NOW_STRIDE * capsule_count
        for i in range(group, vertex_count, groups):
            if lane == 0:
                x = q[i]
                if parity == 1:
                    x = q_alt[i]
                x_prev[i] = x
                p = predict_vertex(i, x, qd[i], inv_mass, pinned, gravity, h, s, pin_target0, pin_target1)
                if parity == 1:
                    q_alt[i] = p
                else:
                    q[i] = p
                acc[i] = 0.0
                src[i] = SOURCE_NONE
                lam_track[i] = 0.0
            for k in range(inc_start[i] + lane, inc_start[i + 1], lanes):
                lam_pair[k] = wp.vec2(0.0, 0.0)
        capsules_now_strided(tid, threads, base, hand_count, capsule_count, hand_capsule_start, hand_capsule_count,
                             hand_smooth, hand_thickness, a0, b0, a1, b1, r0, r1, s, capsule_now)
        arrivals += blocks
        grid_barrier(sync, arrivals)
        for i in range(group, vertex_count, groups):  # the substep's contact planes (kernels/xpbd_planes.py)
            p0 = q[i]
            if parity == 1:
                p0 = q_alt[i]
            ps, n, md = hand_plane_sums(
                p0, vertex_scene[i], lane, lanes, base, scene_hand_start, scene_hand_count, hand_capsule_start,
                hand_capsule_count, hand_smooth, hand_thickness, hand_lo, hand_hi, capsule_now,
            )
            pl, mode = contact_plane(p0, inv_mass[i], ps, n, md)
            plane[i] = pl  # every lane stores the same bits and reads them back below
            plane_mode[i] = mode
        for it in range(iterations):
            for i in range(group, vertex_count, groups):
                k0 = own_k0
                k1 = own_k1
                if groups < vertex_count:  # groups stride over the vertices
                    k0 = inc_start[i]
                    k1 = inc_start[i + 1]
                dsum = wp.vec3(0.0, 0.0, 0.0)
                for slot in range(slots):
                    k = k0 + slot * lanes + lane
                    if k < k1:
                        code = inc_code[k]
                        e = inc_elem[k]  # elem_idx[c], read beside the code: one dependent load less
                        c = code >> 2
                        role = code & 3
                        i1 = e[0]
                        i2 = e[1]
                        i3 = wp.max(e[2], 0)
                        i4 = wp.max(e[3], 0)
                        x1 = q[i1]
                        x2 = q[i2]
                        x3 = q[i3]
                        x4 = q[i4]
                        if parity == 1:
                            x1 = q_alt[i1]
                            x2 = q_alt[i2]
                            x3 = q_alt[i3]
                            x4 = q_alt[i4]
                        lam = lam_pair[k]
                        d1, d2, d3, d4, dl = element_correction(
                            e, x1, x2, x3, x4, elem_inv_mass[i1], elem_inv_mass[i2], elem_inv_mass[i3], elem_inv_mass[i4],
                            elem_rest[c], elem_compliance[c] * inv_h2, lam,
                        )
                        dv = d1
                        if role == 1:
                            dv = d2
                        elif role == 2:
                            dv = d3
                        elif role == 3:
                            dv = d4
                        dsum = dsum + dv
                        lam_pair[k] = lam + dl
                # every lane reads the vertex's state before the shuffle, which no lane passes until all
                # arrive: lane 0 stores it afterwards, so no lane can read a value already updated
                # (the lanes must agree on p: the contact's shuffles depend on it)
                x = q[i]
                if parity == 1:
                    x = q_alt[i]
                ac = acc[i]
                sr = src[i]
                lt = lam_track[i]
                dsum = group_sum3(dsum, lanes)
                p = x + dsum * inv_count[i]
                w = inv_mass[i]
                if w > 0.0:  # as vertex_correction: tracking (Eq. 20), hand, mesh (Eq. 19)
                    p, lt = track_correction(p, w, track_target[i], track_weight[i], track_compliance[i], inv_h2, lt)
                    mode = plane_mode[i]
                    pl = plane[i]
                    if mode >= 0:
                        dp, removed = plane_push(p, pl)
                        if removed != 0.0:
                            p = p + dp
                            ac = ac + removed
                            sr = mode
                    elif needs_exact_contact(p, pl, mode):  # the same on every lane of the group
                        dp, dacc, sr = group_hand_contact(
                            p, sr, vertex_scene[i], lane, lanes, base, scene_hand_start, scene_hand_count,
                            hand_capsule_start, hand_capsule_count, hand_smooth, hand_thickness, hand_lo, hand_hi,
                            capsule_now,
                        )
                        p = p + dp
                        ac = ac + dacc
                    if mesh != wp.uint64(0) and wp.length(p - mesh_rest[i]) > mesh_clearance[i]:
                        p, ac, sr = contact_mesh(p, ac, sr, mesh, mesh_thickness, mesh_max_dist)
                if lane == 0:
                    if parity == 1:
                        q[i] = p
                    else:
                        q_alt[i] = p
                    acc[i] = ac
                    src[i] = sr
                    lam_track[i] = lt
            parity = 1 - parity
            if it < iterations - 1 or record != 0:
                arrivals += blocks
                grid_barrier(sync, arrivals)
            if record != 0:
                r = strided_stretch_residual(tid, threads, element_count, elem_idx, elem_rest, q, q_alt, parity)
                wp.atomic_max(residual_out, sub * iterations + it, r)
                if it == iterations - 1:
                    arrivals += blocks
                    grid_barrier(sync, arrivals)
        for i in range(group, vertex_count, groups):
            x = x_prev[i]
            ac = acc[i]
            y = q[i]
            if parity == 1:
                y = q_alt[i]
            p = group_friction(
                y, x, ac, src[i], lane, lanes, hand_capsule_start, hand_capsule_count, hand_smooth, hand_mu_static,
                hand_mu_kinetic, mesh, mesh_thickness, mesh_max_dist, mesh_mu_static, mesh_mu_kinetic,
                a0, b0, a1, b1, capsule_now, base, s0, s,
            )
            if lane == 0:
                if parity == 1:
                    q_alt[i] = p
                else:
                    q[i] = p
                qd[i] = (p - x) * (damping_factor / h)
                if ac > 0.0:
                    contact[i] = 1.0
    if parity == 1:
        for i in range(group, vertex_count, groups):
            if lane == 0:
                q[i] = q_alt[i]


solve_frame_gather = wp.kernel(_solve_frame_gather, name="solve_frame_gather", enable_backward=False)
_KERNELS = {None: solve_frame_gather}


def gather_kernel(max_registers=None):
    """:data:`solve_frame_gather`, or the same code compiled with at most ``max_registers`` registers
    per thread (CUDA ``__maxnreg__``; its own small module, compiled when first used): the grid
    barrier needs every block resident at once, and a cap lets more than one block share an SM."""
    key = None if max_registers is None else int(max_registers)
    if key not in _KERNELS:
        _KERNELS[key] = wp.kernel(_solve_frame_gather, name=f"solve_frame_gather_r{key}", module="unique",
                                  enable_backward=False, cuda_max_registers=key)
    return _KERNELS[key]
