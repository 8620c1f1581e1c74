"""The volumetric solver's persistent Jacobi frame (``Schedule.PERSISTENT``): one CUDA launch per frame.

The passes of the JACOBI launches (kernels/xpbd_volumetric.py) run as phases of one kernel whose blocks are all
resident at once, separated by software grid barriers (:func:`~decafsim.kernels.grid_barrier.grid_barrier_acq_rel`)
instead of kernel boundaries. Every phase is a grid-stride loop over its items (nodes, moving tets, skin points),
so item i is always handled by the same thread: a phase that only reads and writes its own items (the substep's
end, then the next substep's prediction) needs no barrier before the next. Per substep:

1. predict the nodes (kinematic ones to their targets), reset the skin's contact multipliers and the tets'
   multipliers, write the substep's capsules with their cull spheres (:func:`capsules_now_strided`); barrier;
2. ``iterations`` times: every moving tet (a tet with a free node; the others move nothing) projects its coupled
   pair with mass splitting (Tonge et al. 2012; the split inverse masses) from the same positions and adds its node
   corrections to ``delta`` (barrier); each node moves by delta / (its tet count), a constant the model holds
   (barrier); with a hand: the skin contact (Eq. 19 on the embedded points) adds into ``delta`` / ``count``
   (barrier) and each node applies the average (barrier);
3. with a hand: friction (Jacobi, barrier), its apply (barrier), one more contact pass (barrier);
4. apply, and v = (x - x_prev) / h times the damping factor.

The corotated tets warm-start their polar rotation from the tet's previous projection
(:func:`~decafsim.kernels.xpbd_tet.polar_rotation_warm`, as the CPU frame kernel), starting each frame from the
rotation of F at the frame's start, so a frame stays a function of its input state. On CUDA the solver builds the
kernel with fast math (as the surface's persistent kernel), where the JACOBI launches use IEEE division and square
roots. On the CPU the same kernel
runs in one thread (``threads`` 1: every grid-stride loop walks all items, the barriers are no-ops): the reference
the CUDA kernel is checked against. Forward only.
"""

import warp as wp

from decafsim.kernels.capsule_sweep import inside_box
from decafsim.kernels.grid_barrier import grid_barrier_acq_rel
from decafsim.kernels.xpbd_contact import SOURCE_NONE, capsules_now_strided, contact_hands_now
from decafsim.kernels.xpbd_contact import near_hands as near_hands_now
from decafsim.kernels.xpbd_lanes import cycle_clock
from decafsim.kernels.xpbd_embedded import apply_node, apply_node_to, embed, embedded_inverse_mass, scatter, skin_friction
from decafsim.kernels.xpbd_tet import (
    MATERIAL_NEOHOOKEAN,
    polar_rotation,
    polar_rotation_warm,
    tet_corotated_from_f,
    tet_deformation_gradient,
    tet_neohookean_correction,
)


@wp.func
def lap(total: wp.int64, last: wp.int64):
    """(total + cycles since ``last``, now): a profile kernel's phase timer."""
    now = cycle_clock()
    return total + now - last, now


@wp.func
def moving_tet_correction(material: int, t: int, c: int, tets: wp.array[wp.vec4i],
                          dm_inv: wp.array[wp.mat33], rest_volume: wp.array[float], tet_mu: wp.array[float],
                          tet_lambda: wp.array[float], inv_mass: wp.array[float], inv_h2: float,
                          q: wp.array[wp.vec3], lam: wp.array[wp.vec2], rot: wp.array[wp.quat],
                          delta: wp.array[wp.vec3]):
    """Project tet ``t`` (moving tet ``c``) from ``q``: its node corrections into ``delta`` (atomics), its multipliers
    ``lam[c]`` and (corotated) its rotation ``rot[c]``, warm-started from the last one, updated."""
    e = tets[t]
    v0 = rest_volume[t]
    mu = tet_mu[t]
    la = tet_lambda[t]
    l = lam[c]
    dm = dm_inv[t]
    x0 = q[e[0]]
    x1 = q[e[1]]
    x2 = q[e[2]]
    x3 = q[e[3]]
    w0 = inv_mass[e[0]]
    w1 = inv_mass[e[1]]
    w2 = inv_mass[e[2]]
    w3 = inv_mass[e[3]]
    zero = wp.vec3(0.0, 0.0, 0.0)
    d0, d1, d2, d3, dlh, dld = zero, zero, zero, zero, float(0.0), float(0.0)
    if material == MATERIAL_NEOHOOKEAN:
        d0, d1, d2, d3, dlh, dld = tet_neohookean_correction(
            x0, x1, x2, x3, w0, w1, w2, w3, dm, 1.0 + mu / la, inv_h2 / (la * v0), inv_h2 / (mu * v0), l[0], l[1])
    else:
        f = tet_deformation_gradient(x0, x1, x2, x3, dm)
        r, rq = polar_rotation_warm(f, rot[c])
        rot[c] = rq
        d0, d1, d2, d3, dlh, dld = tet_corotated_from_f(f, r, w0, w1, w2, w3, dm, inv_h2 / (la * v0),
                                                        inv_h2 / (2.0 * mu * v0), l[0], l[1])
    wp.atomic_add(delta, e[0], d0)
    wp.atomic_add(delta, e[1], d1)
    wp.atomic_add(delta, e[2], d2)
    wp.atomic_add(delta, e[3], d3)
    lam[c] = wp.vec2(l[0] + dlh, l[1] + dld)


@wp.func
def skin_contact_now(j: int, box_lo: wp.vec3, box_hi: wp.vec3, skin_scene: wp.array[wp.int32],
                     skin_nodes: wp.array[wp.vec4i], skin_weights: wp.array[wp.vec4], inv_mass: wp.array[float],
                     scene_hand_start: wp.array[wp.int32], scene_hand_count: wp.array[wp.int32],
                     hand_capsule_start: wp.array[wp.int32], hand_capsule_count: wp.array[wp.int32],
                     hand_smooth: wp.array[float], hand_thickness: wp.array[float], hand_lo: wp.array[wp.vec3],
                     hand_hi: wp.array[wp.vec3], capsule_now: wp.array[wp.vec4], q: wp.array[wp.vec3],
                     acc: wp.array[float], src: wp.array[wp.int32], delta: wp.array[wp.vec3], count: wp.array[float]):
    """The hand contact of skin point ``j`` (Eq. 19 on the embedded point) with this substep's capsules, Jacobi:
    its node corrections into ``delta`` / ``count`` (:func:`~decafsim.kernels.xpbd_embedded.scatter`). A point
    outside the union box of the hands or every capsule's cull sphere touches no hand."""
    nodes = skin_nodes[j]
    w = skin_weights[j]
    p = embed(nodes, w, q)
    if inside_box(p, box_lo, box_hi):
        b = skin_scene[j]
        if near_hands_now(p, b, scene_hand_start, scene_hand_count, hand_capsule_start, hand_capsule_count,
                          hand_lo, hand_hi, capsule_now):
            big_w = embedded_inverse_mass(nodes, w, inv_mass)
            if big_w > 0.0:
                dp, dacc, sr = contact_hands_now(p, src[j], b, scene_hand_start, scene_hand_count, hand_capsule_start,
                                                 hand_capsule_count, hand_smooth, hand_thickness, hand_lo, hand_hi,
                                                 capsule_now)
                if dacc > 0.0:
                    scatter(nodes, w, inv_mass, big_w, dp, delta, count)
                    acc[j] = acc[j] + dacc
                    src[j] = sr


PROFILE_SLOTS = 12
"""Per-block cycle sums a ``profile`` kernel writes (thread 0 of each block; ``profile[block * 12 + k]``), the work of
thread 0's own items then the wait at the barrier after it (other warps of the block, then the other blocks): prediction
(0, 1; the substep's end counts in 0), tets (2, 3; the frame's first pass also starts the rotations), their apply (4, 5), skin contact (6, 7), its apply (8, 9),
friction with its apply and the contact after it (10, work and waits together), the whole frame (11)."""
PROFILE_SLOTS_C = wp.constant(PROFILE_SLOTS)


def _make_kernel(fast_math: bool, profile: bool):
    PROFILE = bool(profile)

    def solve_volumetric_persistent(
        material: int,
        substeps: int,
        iterations: int,
        h: float,
        inv_h2: float,
        damping_factor: float,
        gravity: wp.vec3,
        threads: int,
        blocks: int,
        sync: wp.array[wp.int32],
        # Model:
        moving: wp.array[wp.int32],
        tets: wp.array[wp.vec4i],
        dm_inv: wp.array[wp.mat33],
        rest_volume: wp.array[float],
        tet_mu: wp.array[float],
        tet_lambda: wp.array[float],
        split_inv_mass: wp.array[float],
        tets_at: wp.array[float],
        inv_mass: wp.array[float],
        kinematic: wp.array[wp.int32],
        skin_scene: wp.array[wp.int32],
        skin_nodes: wp.array[wp.vec4i],
        skin_weights: wp.array[wp.vec4],
        hand_count: int,
        capsule_count: int,
        scene_hand_start: wp.array[wp.int32],
        scene_hand_count: wp.array[wp.int32],
        hand_capsule_start: wp.array[wp.int32],
        hand_capsule_count: wp.array[wp.int32],
        hand_smooth: wp.array[float],
        hand_thickness: wp.array[float],
        hand_mu_static: wp.array[float],
        hand_mu_kinetic: wp.array[float],
        # Control:
        pin_target0: wp.array[wp.vec3],
        pin_target1: wp.array[wp.vec3],
        hand_lo: wp.array[wp.vec3],
        hand_hi: wp.array[wp.vec3],
        a0: wp.array[wp.vec3],
        b0: wp.array[wp.vec3],
        a1: wp.array[wp.vec3],
        b1: wp.array[wp.vec3],
        r0: wp.array[wp.vec2],
        r1: wp.array[wp.vec2],
        # State (in place: q, qd hold the input state; contact zeroed):
        q: wp.array[wp.vec3],
        qd: wp.array[wp.vec3],
        contact: wp.array[float],
        # Scratch:
        x_prev: wp.array[wp.vec3],
        lam: wp.array[wp.vec2],
        rot: wp.array[wp.quat],
        delta: wp.array[wp.vec3],
        count: wp.array[float],
        acc: wp.array[float],
        src: wp.array[wp.int32],
        capsule_now: wp.array[wp.vec4],
        profile_out: wp.array[wp.int64],
    ):
        """One frame of every scene in place (the module docstring's phases). Launch ``blocks`` x (``threads`` /
        ``blocks``) threads, all resident, with ``sync[0:2]`` zeroed (arrivals, this launch's timed-out flag; each block
        then sets ``sync[2]``, which persists until the solver's check, if a barrier timed out); on the CPU one thread
        (``threads`` = ``blocks`` = 1). ``moving`` [M]: the tets with a free node; ``lam`` [M], ``rot`` [M] are indexed
        like it. ``tets_at`` [N]: the moving tets at each node (the tet pass's averaging count)."""
        tid = wp.tid()
        N = q.shape[0]
        M = moving.shape[0]
        SK = skin_nodes.shape[0]
        arrived = int(0)
        hands = hand_count > 0
        last = cycle_clock()
        start = last
        t0, t1, t2, t3, t4, t5 = wp.int64(0), wp.int64(0), wp.int64(0), wp.int64(0), wp.int64(0), wp.int64(0)
        t6, t7, t8, t9, t10 = wp.int64(0), wp.int64(0), wp.int64(0), wp.int64(0), wp.int64(0)
        box_lo = wp.vec3(1.0e30, 1.0e30, 1.0e30)  # the union of the hands' boxes: outside it no point touches a hand
        box_hi = wp.vec3(-1.0e30, -1.0e30, -1.0e30)
        for hh in range(hand_count):
            box_lo = wp.min(box_lo, hand_lo[hh])
            box_hi = wp.max(box_hi, hand_hi[hh])
        for sub in range(substeps):
            s0 = float(sub) / float(substeps)
            s1 = float(sub + 1) / float(substeps)
            for i in range(tid, N, threads):  # predict (the same thread finished node i's last substep)
                x = q[i]
                x_prev[i] = x
                p = x
                if kinematic[i] != 0:
                    p = pin_target0[i] * (1.0 - s1) + pin_target1[i] * s1
                elif inv_mass[i] > 0.0:
                    p = x + (qd[i] + gravity * h) * h
                q[i] = p
            for j in range(tid, SK, threads):
                acc[j] = 0.0
                src[j] = SOURCE_NONE
            for c in range(tid, M, threads):
                lam[c] = wp.vec2(0.0, 0.0)
            if hands:
                capsules_now_strided(tid, threads, 0, hand_count, capsule_count, hand_capsule_start, hand_capsule_count,
                                     hand_smooth, hand_thickness, a0, b0, a1, b1, r0, r1, s1, capsule_now)
            if wp.static(PROFILE):
                t0, last = lap(t0, last)
            arrived += blocks
            grid_barrier_acq_rel(sync, arrived)
            if wp.static(PROFILE):
                t1, last = lap(t1, last)
            for it in range(iterations):
                for c in range(tid, M, threads):
                    if sub == 0 and it == 0 and material != MATERIAL_NEOHOOKEAN:
                        # each rotation starts the frame as the polar rotation of F at the input state, read from
                        # x_prev (the frame's start, every node's since the barrier; q is the prediction by now)
                        e = tets[moving[c]]
                        rot[c] = wp.quat_from_matrix(polar_rotation(tet_deformation_gradient(
                            x_prev[e[0]], x_prev[e[1]], x_prev[e[2]], x_prev[e[3]], dm_inv[moving[c]])))
                    moving_tet_correction(material, moving[c], c, tets, dm_inv, rest_volume, tet_mu,
                                          tet_lambda, split_inv_mass, inv_h2, q, lam, rot, delta)
                if wp.static(PROFILE):
                    t2, last = lap(t2, last)
                arrived += blocks
                grid_barrier_acq_rel(sync, arrived)
                if wp.static(PROFILE):
                    t3, last = lap(t3, last)
                for i in range(tid, N, threads):
                    n_tets = tets_at[i]
                    if n_tets > 0.0:
                        q[i] = q[i] + delta[i] / n_tets
                        delta[i] = wp.vec3(0.0, 0.0, 0.0)
                if wp.static(PROFILE):
                    t4, last = lap(t4, last)
                arrived += blocks
                grid_barrier_acq_rel(sync, arrived)
                if wp.static(PROFILE):
                    t5, last = lap(t5, last)
                if hands:
                    for j in range(tid, SK, threads):
                        skin_contact_now(j, box_lo, box_hi, skin_scene, skin_nodes, skin_weights, inv_mass,
                                         scene_hand_start, scene_hand_count, hand_capsule_start, hand_capsule_count,
                                         hand_smooth, hand_thickness, hand_lo, hand_hi, capsule_now, q, acc, src, delta,
                                         count)
                    if wp.static(PROFILE):
                        t6, last = lap(t6, last)
                    arrived += blocks
                    grid_barrier_acq_rel(sync, arrived)
                    if wp.static(PROFILE):
                        t7, last = lap(t7, last)
                    for i in range(tid, N, threads):
                        apply_node(i, q, delta, count)
                    if wp.static(PROFILE):
                        t8, last = lap(t8, last)
                    arrived += blocks
                    grid_barrier_acq_rel(sync, arrived)
                    if wp.static(PROFILE):
                        t9, last = lap(t9, last)
            if hands:  # friction (Jacobi), its apply, then the contact pass after it (friction_skin's comment)
                for j in range(tid, SK, threads):
                    skin_friction(j, skin_nodes, skin_weights, inv_mass, hand_capsule_start, hand_capsule_count,
                                  hand_smooth, hand_mu_static, hand_mu_kinetic, a0, b0, a1, b1, r0, r1, s0, s1, x_prev, q,
                                  acc, src, delta, count, contact)
                arrived += blocks
                grid_barrier_acq_rel(sync, arrived)
                for i in range(tid, N, threads):
                    apply_node(i, q, delta, count)
                arrived += blocks
                grid_barrier_acq_rel(sync, arrived)
                for j in range(tid, SK, threads):
                    skin_contact_now(j, box_lo, box_hi, skin_scene, skin_nodes, skin_weights, inv_mass, scene_hand_start,
                                     scene_hand_count, hand_capsule_start, hand_capsule_count, hand_smooth, hand_thickness,
                                     hand_lo, hand_hi, capsule_now, q, acc, src, delta, count)
                arrived += blocks
                grid_barrier_acq_rel(sync, arrived)
                if wp.static(PROFILE):
                    t10, last = lap(t10, last)
            for i in range(tid, N, threads):  # finish; the next substep's prediction of node i runs in this thread
                p = apply_node_to(i, q, delta, count, 1, q)
                qd[i] = (p - x_prev[i]) * (damping_factor / h)
        per_block = threads // blocks
        if tid % per_block == 0 and sync[1] != 0:  # a barrier of this launch timed out: the flag check() reads
            sync[2] = 1
        if wp.static(PROFILE):
            t0, last = lap(t0, last)
            if tid % per_block == 0:
                o = (tid // per_block) * PROFILE_SLOTS_C
                profile_out[o + 0] = t0
                profile_out[o + 1] = t1
                profile_out[o + 2] = t2
                profile_out[o + 3] = t3
                profile_out[o + 4] = t4
                profile_out[o + 5] = t5
                profile_out[o + 6] = t6
                profile_out[o + 7] = t7
                profile_out[o + 8] = t8
                profile_out[o + 9] = t9
                profile_out[o + 10] = t10
                profile_out[o + 11] = last - start

    suffix = ("_fastmath" if fast_math else "") + ("_profile" if PROFILE else "")
    options = {"name": "solve_volumetric_persistent" + suffix, "enable_backward": False}
    if fast_math or PROFILE:  # module options and variants: the kernel's own module
        options["module"] = "unique"
    if fast_math:
        options["module_options"] = {"fast_math": True}
    return wp.kernel(solve_volumetric_persistent, **options)


solve_volumetric_persistent = _make_kernel(False, False)
_KERNELS = {(False, False): solve_volumetric_persistent}


def persistent_kernel(fast_math: bool = False, profile: bool = False):
    """The persistent frame kernel, with CUDA's fast math (approximate division, square root and exponential,
    denormals flushed to zero; Warp's CPU builds ignore it) or without; ``profile``: each block's thread 0 writes its
    cycles per phase (:data:`PROFILE_SLOTS`) to ``profile_out`` (``[blocks * PROFILE_SLOTS]``; else ``[1]``, unused).
    Each variant but the plain one is its own small module, compiled when first used."""
    key = (bool(fast_math), bool(profile))
    if key not in _KERNELS:
        _KERNELS[key] = _make_kernel(*key)
    return _KERNELS[key]
