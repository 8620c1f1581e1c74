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
   corrections to ``delta_tets`` (barrier); each node applies the last skin contact pass's average, then moves by
   delta_tets / (its tet count), a constant the model holds (barrier); with a hand: the skin contact (Eq. 19 on the
   embedded points) adds into ``delta`` / ``count`` (barrier). Those corrections stay pending: the next tet pass
   reads each node with them applied (:func:`pending`, the bits :func:`apply_node` stores) and its apply stores
   them, so a contact pass costs one barrier, not two; after the last iteration an apply of its own (barrier);
3. with a hand: friction (Jacobi, barrier), its apply (barrier), one more contact pass (barrier);
4. apply, and v = (x - x_prev) / h times the damping factor.

The skin phases give each skin point a group of ``lanes`` threads of a warp that split the hand's capsules
(:func:`~decafsim.kernels.xpbd_group.group_hand_contact`, :func:`~decafsim.kernels.xpbd_group.group_friction`), so
the points under the finger, which all sit in a few blocks, cost a few capsules' latency each instead of every
capsule's in one thread while the other blocks wait at the next barrier.

The corotated tets warm-start their polar rotation from the tet's previous projection
(:func:`~decafsim.kernels.xpbd_tet.polar_rotation_warm`, as the CPU frame kernel), starting each frame from the
rotation of F at the frame's start, so a frame stays a function of its input state. Where the grid has a thread per
moving tet (``one_tet``), each thread keeps its tet's nodes, constants, multipliers and rotation in registers over
the frame instead of reading them every pass. On CUDA the solver builds the kernel with fast math (as the surface's
persistent kernel), where the JACOBI launches use IEEE division and square roots. On the CPU the same kernel runs in
one thread (``threads`` and ``lanes`` 1: every grid-stride loop walks all items, the barriers and the lanes'
shuffles are no-ops): the reference the CUDA kernel is checked against. Forward only.
"""

import warp as wp

from decafsim.kernels.capsule_sweep import inside_box
from decafsim.kernels.grid_barrier import grid_barrier_acq_rel
from decafsim.kernels.xpbd_block import block_sync
from decafsim.kernels.xpbd_contact import SOURCE_NONE, capsule_now_one, capsules_now_strided
from decafsim.kernels.xpbd_group import group_friction, group_hand_contact
from decafsim.kernels.xpbd_lanes import cycle_clock
from decafsim.kernels.xpbd_embedded import apply_node, apply_node_to, embed, embedded_inverse_mass, scatter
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
def pending(q: wp.array[wp.vec3], delta: wp.array[wp.vec3], count: wp.array[float], i: int):
    """Node ``i`` with the skin's pending Jacobi corrections applied: what
    :func:`~decafsim.kernels.xpbd_embedded.apply_node` would store, to the bit."""
    x = q[i]
    c = count[i]
    if c > 0.0:
        x = x + delta[i] / wp.max(c, 1.0)
    return x


@wp.func
def tet_pair_step(material: int, e: wp.vec4i, dm: wp.mat33, v0: float, mu: float, la: float, w0: float, w1: float,
                  w2: float, w3: float, inv_h2: float, q: wp.array[wp.vec3], skin_delta: wp.array[wp.vec3],
                  skin_count: wp.array[float], l: wp.vec2, rq: wp.quat, delta: wp.array[wp.vec3]):
    """Project the tet of nodes ``e`` (Dm^-1 ``dm``, rest volume ``v0`` [m^3], Lame ``mu``, ``la`` [Pa], the split
    inverse masses ``w0..w3`` [1/kg], multipliers ``l``, corotated: last rotation ``rq``) from ``q`` with the skin
    contact's pending corrections (:func:`pending`): its node corrections into ``delta`` (atomics); returns the
    updated (multipliers, rotation), the rotation warm-started from ``rq``."""
    x0 = pending(q, skin_delta, skin_count, e[0])
    x1 = pending(q, skin_delta, skin_count, e[1])
    x2 = pending(q, skin_delta, skin_count, e[2])
    x3 = pending(q, skin_delta, skin_count, e[3])
    zero = wp.vec3(0.0, 0.0, 0.0)
    d0, d1, d2, d3, dlh, dld = zero, zero, zero, zero, float(0.0), float(0.0)
    rq_new = rq
    if material == MATERIAL_NEOHOOKEAN:
        d0, d1, d2, d3, dlh, dld = tet_neohookean_correction(
            x0, x1, x2, x3, w0, w1, w2, w3, dm, 1.0 + mu / la, inv_h2 / (la * v0), inv_h2 / (mu * v0), l[0], l[1])
    else:
        f = tet_deformation_gradient(x0, x1, x2, x3, dm)
        r, rq_new = polar_rotation_warm(f, rq)
        d0, d1, d2, d3, dlh, dld = tet_corotated_from_f(f, r, w0, w1, w2, w3, dm, inv_h2 / (la * v0),
                                                        inv_h2 / (2.0 * mu * v0), l[0], l[1])
    wp.atomic_add(delta, e[0], d0)
    wp.atomic_add(delta, e[1], d1)
    wp.atomic_add(delta, e[2], d2)
    wp.atomic_add(delta, e[3], d3)
    return wp.vec2(l[0] + dlh, l[1] + dld), rq_new


@wp.func
def moving_tet_correction(material: int, t: int, c: int, tets: wp.array[wp.vec4i],
                          dm_inv: wp.array[wp.mat33], rest_volume: wp.array[float], tet_mu: wp.array[float],
                          tet_lambda: wp.array[float], inv_mass: wp.array[float], inv_h2: float,
                          q: wp.array[wp.vec3], skin_delta: wp.array[wp.vec3], skin_count: wp.array[float],
                          lam: wp.array[wp.vec2], rot: wp.array[wp.quat], delta: wp.array[wp.vec3]):
    """:func:`tet_pair_step` of tet ``t`` (moving tet ``c``), its data read from the model's arrays and its multipliers
    and rotation from and back to ``lam[c]``, ``rot[c]`` (the grid-stride kernel)."""
    e = tets[t]
    l, rq = tet_pair_step(material, e, dm_inv[t], rest_volume[t], tet_mu[t], tet_lambda[t], inv_mass[e[0]],
                          inv_mass[e[1]], inv_mass[e[2]], inv_mass[e[3]], inv_h2, q, skin_delta, skin_count, lam[c],
                          rot[c], delta)
    lam[c] = l
    if material != MATERIAL_NEOHOOKEAN:
        rot[c] = rq


@wp.func
def skin_contact_group(j: int, lane: int, lanes: int, box_lo: wp.vec3, box_hi: wp.vec3, skin_scene: wp.array[wp.int32],
                       skin_nodes: wp.array[wp.vec4i], skin_weights: wp.array[wp.vec4], inv_mass: wp.array[float],
                       scene_hand_start: wp.array[wp.int32], scene_hand_count: wp.array[wp.int32],
                       hand_capsule_start: wp.array[wp.int32], hand_capsule_count: wp.array[wp.int32],
                       hand_smooth: wp.array[float], hand_thickness: wp.array[float], hand_lo: wp.array[wp.vec3],
                       hand_hi: wp.array[wp.vec3], capsule_now: wp.array[wp.vec4], q: wp.array[wp.vec3],
                       acc: wp.array[float], src: wp.array[wp.int32], delta: wp.array[wp.vec3], count: wp.array[float]):
    """The hand contact of skin point ``j`` (Eq. 19 on the embedded point) with this substep's capsules, Jacobi, the
    capsules split over the ``lanes`` of a group (:func:`~decafsim.kernels.xpbd_group.group_hand_contact`; every lane
    computes the same point, so every branch is uniform over the group): lane 0 adds the node corrections to
    ``delta`` / ``count`` (:func:`~decafsim.kernels.xpbd_embedded.scatter`). A point outside the union box of the
    hands or every capsule's cull sphere touches no hand. Call with every lane of the group."""
    nodes = skin_nodes[j]
    w = skin_weights[j]
    p = embed(nodes, w, q)
    if inside_box(p, box_lo, box_hi):
        big_w = embedded_inverse_mass(nodes, w, inv_mass)
        if big_w > 0.0:
            dp, dacc, sr = group_hand_contact(p, src[j], skin_scene[j], lane, lanes, 0, scene_hand_start,
                                              scene_hand_count, hand_capsule_start, hand_capsule_count, hand_smooth,
                                              hand_thickness, hand_lo, hand_hi, capsule_now)
            if dacc > 0.0 and lane == 0:
                scatter(nodes, w, inv_mass, big_w, dp, delta, count)
                acc[j] = acc[j] + dacc
                src[j] = sr


@wp.func
def skin_friction_group(j: int, lane: int, lanes: int, skin_nodes: wp.array[wp.vec4i], skin_weights: wp.array[wp.vec4],
                        inv_mass: wp.array[float], hand_capsule_start: wp.array[wp.int32],
                        hand_capsule_count: wp.array[wp.int32], hand_smooth: wp.array[float],
                        hand_mu_static: wp.array[float], hand_mu_kinetic: wp.array[float], a0: wp.array[wp.vec3],
                        b0: wp.array[wp.vec3], a1: wp.array[wp.vec3], b1: wp.array[wp.vec3],
                        capsule_now: wp.array[wp.vec4], s0: float, s1: float, x_prev: wp.array[wp.vec3],
                        q: wp.array[wp.vec3], acc: wp.array[float], src: wp.array[wp.int32], delta: wp.array[wp.vec3],
                        count: wp.array[float], contact: wp.array[float]):
    """Coulomb friction of skin point ``j`` against the hand it touched in this substep
    (:func:`~decafsim.kernels.xpbd_embedded.skin_friction`), the hand's capsules at ``s1`` from this substep's
    ``capsule_now`` split over the group's lanes (:func:`~decafsim.kernels.xpbd_group.group_friction`); lane 0 adds
    the node corrections. Call with every lane of the group."""
    ac = acc[j]
    if ac > 0.0:
        nodes = skin_nodes[j]
        w = skin_weights[j]
        big_w = embedded_inverse_mass(nodes, w, inv_mass)
        if lane == 0:
            contact[j] = 1.0
        if big_w > 0.0:
            p = embed(nodes, w, q)
            x = embed(nodes, w, x_prev)
            p_new = group_friction(p, x, ac, src[j], lane, lanes, hand_capsule_start, hand_capsule_count, hand_smooth,
                                   hand_mu_static, hand_mu_kinetic, wp.uint64(0), 0.0, 0.0, 0.0, 0.0, a0, b0, a1, b1,
                                   capsule_now, 0, s0, s1)
            if lane == 0:
                scatter(nodes, w, inv_mass, big_w, p_new - p, delta, count)


@wp.func
def grid_phase_end(sync: wp.array[wp.int32], arrived: int, blocks: int):
    """End a phase of the whole grid (one scene or all): every block arrives at the grid barrier; returns the count."""
    arrived += blocks
    grid_barrier_acq_rel(sync, arrived)
    return arrived


@wp.func
def block_phase_end(sync: wp.array[wp.int32], arrived: int, blocks: int):
    """End a phase of one block's scene (``block``): the block barrier; no other block is waited for."""
    block_sync()
    return arrived


BLOCK_MAX_REGISTERS = 128
"""The BLOCK variant's register cap: a block of up to 512 threads per SM (65,536 registers; uncapped it takes ~150 per
thread, which launches at most 416). More threads per head hide more of its latency; two heads per SM were slower
(H100: decafsim/solvers/volumetric/persistent.py's BLOCK_THREADS)."""

PROFILE_SLOTS = 12
"""Per-block cycle sums a ``profile`` kernel writes (thread 0 of each block; ``profile[block * 12 + k]``), the work of
thread 0's own items then the wait at the barrier after it (other warps of the block, then the other blocks):
prediction (0, 1; the substep's end counts in 0), tets (2, 3; the frame's first pass also starts the rotations),
their apply with the pending contact (4, 5), skin contact (6, 7), the last iteration's contact apply (8, 9), friction
with its apply and the contact after it (10, work and waits together), the whole frame (11)."""
PROFILE_SLOTS_C = wp.constant(PROFILE_SLOTS)


def _make_kernel(fast_math: bool, profile: bool, one_tet: bool, block: bool):
    PROFILE = bool(profile)
    ONE_TET = bool(one_tet) and not block  # each thread at most one moving tet, its data in registers over the frame
    BLOCK = bool(block)  # one block per scene, block barriers (Schedule.BLOCK)
    phase_end = block_phase_end if BLOCK else grid_phase_end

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
        lanes: int,
        sync: wp.array[wp.int32],
        # Model:
        moving: wp.array[wp.int32],
        scene_moving_start: wp.array[wp.int32],
        scene_node_start: wp.array[wp.int32],
        scene_skin_start: wp.array[wp.int32],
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
        delta_tets: wp.array[wp.vec3],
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
        (``threads`` = ``blocks`` = 1). BLOCK: ``blocks`` = scene count blocks of ``threads`` threads (on the CPU 1).
        ``moving`` [M]: the tets with a free node (BLOCK: grouped by scene, scene b's from ``scene_moving_start[b]``);
        ``lam`` [M], ``rot`` [M] are indexed like it. ``tets_at`` [N]: the moving tets at each node (the tet pass's
        averaging count). ``lanes``: threads per skin point, a power of two dividing the block."""
        tid = wp.tid()
        N = q.shape[0]
        M = moving.shape[0]
        SK = skin_nodes.shape[0]
        arrived = int(0)
        hands = hand_count > 0
        # this thread's place among the threads that share the phases' items: the grid (all scenes), or (BLOCK)
        # block b of ``threads`` threads, whose items are scene b's
        t, n0, n1, c0, c1, j0, j1 = tid, 0, N, 0, M, 0, SK
        h0, hn = 0, hand_count
        if wp.static(BLOCK):
            b = tid // threads
            t = tid - b * threads
            n0, n1 = int(scene_node_start[b]), int(scene_node_start[b + 1])
            c0, c1 = int(scene_moving_start[b]), int(scene_moving_start[b + 1])
            j0, j1 = int(scene_skin_start[b]), int(scene_skin_start[b + 1])
            if hand_count > 0:
                h0, hn = int(scene_hand_start[b]), int(scene_hand_count[b])
        group = t // lanes  # the skin phases: a group of lanes threads per skin point (aligned in a warp)
        lane = t - group * lanes
        groups = threads // lanes
        last = cycle_clock()
        start = last
        t0, t1, t2, t3, t4, t5 = wp.int64(0), wp.int64(0), wp.int64(0), wp.int64(0), wp.int64(0), wp.int64(0)
        t6, t7, t8, t9, t10 = wp.int64(0), wp.int64(0), wp.int64(0), wp.int64(0), wp.int64(0)
        box_lo = wp.vec3(1.0e30, 1.0e30, 1.0e30)  # the union of the hands' boxes: outside it no point touches a hand
        box_hi = wp.vec3(-1.0e30, -1.0e30, -1.0e30)
        for hh in range(h0, h0 + hn):
            box_lo = wp.min(box_lo, hand_lo[hh])
            box_hi = wp.max(box_hi, hand_hi[hh])
        # ONE_TET: moving tet tid's nodes, constants, multipliers and rotation, held in registers over the frame
        mine = tid < M
        e1 = wp.vec4i(0, 0, 0, 0)
        dm1 = wp.mat33(0.0)
        v01, mu1, la1 = float(1.0), float(1.0), float(1.0)
        w01, w11, w21, w31 = float(0.0), float(0.0), float(0.0), float(0.0)
        lam1 = wp.vec2(0.0, 0.0)
        rot1 = wp.quat_identity()
        if wp.static(ONE_TET):
            if mine:
                tet1 = moving[tid]
                e1 = tets[tet1]
                dm1 = dm_inv[tet1]
                v01 = rest_volume[tet1]
                mu1 = tet_mu[tet1]
                la1 = tet_lambda[tet1]
                w01 = split_inv_mass[e1[0]]
                w11 = split_inv_mass[e1[1]]
                w21 = split_inv_mass[e1[2]]
                w31 = split_inv_mass[e1[3]]
        for sub in range(substeps):
            s0 = float(sub) / float(substeps)
            s1 = float(sub + 1) / float(substeps)
            for i in range(n0 + t, n1, threads):  # predict (the same thread finished node i's last substep)
                x = q[i]
                x_prev[i] = x
                p = x
                if kinematic[i] != 0:
                    p = pin_target0[i] * (1.0 - s1) + pin_target1[i] * s1
                elif inv_mass[i] > 0.0:
                    p = x + (qd[i] + gravity * h) * h
                q[i] = p
            for j in range(j0 + t, j1, threads):
                acc[j] = 0.0
                src[j] = SOURCE_NONE
            if wp.static(ONE_TET):
                lam1 = wp.vec2(0.0, 0.0)
            else:
                for c in range(c0 + t, c1, threads):
                    lam[c] = wp.vec2(0.0, 0.0)
            if hands:
                if wp.static(BLOCK):  # this scene's capsules
                    for hh in range(h0, h0 + hn):
                        for k in range(t, hand_capsule_count[hh], threads):
                            capsule_now_one(hh, hand_capsule_start[hh] + k, 0, hand_capsule_count, hand_smooth,
                                            hand_thickness, a0, b0, a1, b1, r0, r1, s1, capsule_now)
                else:
                    capsules_now_strided(tid, threads, 0, hand_count, capsule_count, hand_capsule_start,
                                         hand_capsule_count, hand_smooth, hand_thickness, a0, b0, a1, b1, r0, r1, s1,
                                         capsule_now)
            if wp.static(PROFILE):
                t0, last = lap(t0, last)
            arrived = phase_end(sync, arrived, blocks)
            if wp.static(PROFILE):
                t1, last = lap(t1, last)
            for it in range(iterations):
                # each rotation starts the frame as the polar rotation of F at the input state, read from x_prev (the
                # frame's start, every node's since the barrier; q is the prediction by now)
                first = sub == 0 and it == 0 and material != MATERIAL_NEOHOOKEAN
                if wp.static(ONE_TET):
                    if mine:
                        if first:
                            rot1 = wp.quat_from_matrix(polar_rotation(tet_deformation_gradient(
                                x_prev[e1[0]], x_prev[e1[1]], x_prev[e1[2]], x_prev[e1[3]], dm1)))
                        lam1, rot1 = tet_pair_step(material, e1, dm1, v01, mu1, la1, w01, w11, w21, w31, inv_h2, q,
                                                   delta, count, lam1, rot1, delta_tets)
                else:
                    for c in range(c0 + t, c1, threads):
                        if first:
                            e = tets[moving[c]]
                            rot[c] = wp.quat_from_matrix(polar_rotation(tet_deformation_gradient(
                                x_prev[e[0]], x_prev[e[1]], x_prev[e[2]], x_prev[e[3]], dm_inv[moving[c]])))
                        moving_tet_correction(material, moving[c], c, tets, dm_inv, rest_volume, tet_mu,
                                              tet_lambda, split_inv_mass, inv_h2, q, delta, count, lam, rot, delta_tets)
                if wp.static(PROFILE):
                    t2, last = lap(t2, last)
                arrived = phase_end(sync, arrived, blocks)
                if wp.static(PROFILE):
                    t3, last = lap(t3, last)
                for i in range(n0 + t, n1, threads):  # the last contact pass's corrections, then the tets'
                    x = pending(q, delta, count, i)
                    if count[i] > 0.0:
                        delta[i] = wp.vec3(0.0, 0.0, 0.0)
                        count[i] = 0.0
                    n_tets = tets_at[i]
                    if n_tets > 0.0:
                        x = x + delta_tets[i] / n_tets
                        delta_tets[i] = wp.vec3(0.0, 0.0, 0.0)
                    q[i] = x
                if wp.static(PROFILE):
                    t4, last = lap(t4, last)
                arrived = phase_end(sync, arrived, blocks)
                if wp.static(PROFILE):
                    t5, last = lap(t5, last)
                if hands:
                    for j in range(j0 + group, j1, groups):
                        skin_contact_group(j, lane, lanes, box_lo, box_hi, skin_scene, skin_nodes, skin_weights,
                                           inv_mass, scene_hand_start, scene_hand_count, hand_capsule_start,
                                           hand_capsule_count, hand_smooth, hand_thickness, hand_lo, hand_hi,
                                           capsule_now, q, acc, src, delta, count)
                    if wp.static(PROFILE):
                        t6, last = lap(t6, last)
                    arrived = phase_end(sync, arrived, blocks)
                    if wp.static(PROFILE):
                        t7, last = lap(t7, last)
                    if it == iterations - 1:  # else the next tet pass reads them pending and its apply applies them
                        for i in range(n0 + t, n1, threads):
                            apply_node(i, q, delta, count)
                        if wp.static(PROFILE):
                            t8, last = lap(t8, last)
                        arrived = phase_end(sync, arrived, blocks)
                        if wp.static(PROFILE):
                            t9, last = lap(t9, last)
            if hands:  # friction (Jacobi), its apply, then the contact pass after it (friction_skin's comment)
                for j in range(j0 + group, j1, groups):
                    skin_friction_group(j, lane, lanes, skin_nodes, skin_weights, inv_mass, hand_capsule_start,
                                        hand_capsule_count, hand_smooth, hand_mu_static, hand_mu_kinetic, a0, b0, a1,
                                        b1, capsule_now, s0, s1, x_prev, q, acc, src, delta, count, contact)
                arrived = phase_end(sync, arrived, blocks)
                for i in range(n0 + t, n1, threads):
                    apply_node(i, q, delta, count)
                arrived = phase_end(sync, arrived, blocks)
                for j in range(j0 + group, j1, groups):
                    skin_contact_group(j, lane, lanes, box_lo, box_hi, skin_scene, skin_nodes, skin_weights, inv_mass,
                                       scene_hand_start, scene_hand_count, hand_capsule_start, hand_capsule_count,
                                       hand_smooth, hand_thickness, hand_lo, hand_hi, capsule_now, q, acc, src, delta,
                                       count)
                arrived = phase_end(sync, arrived, blocks)
                if wp.static(PROFILE):
                    t10, last = lap(t10, last)
            for i in range(n0 + t, n1, threads):  # finish; the next substep's prediction of node i runs in this thread
                p = apply_node_to(i, q, delta, count, 1, q)
                qd[i] = (p - x_prev[i]) * (damping_factor / h)
        per_block = threads // blocks
        if wp.static(BLOCK):
            per_block = threads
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

    suffix = (("_fastmath" if fast_math else "") + ("_profile" if PROFILE else "") + ("_one_tet" if ONE_TET else "")
              + ("_block" if BLOCK else ""))
    options = {"name": "solve_volumetric_persistent" + suffix, "enable_backward": False}
    if fast_math or PROFILE or ONE_TET or BLOCK:  # module options and variants: the kernel's own module
        options["module"] = "unique"
    if fast_math:
        options["module_options"] = {"fast_math": True}
    if BLOCK:
        options["cuda_max_registers"] = BLOCK_MAX_REGISTERS
    return wp.kernel(solve_volumetric_persistent, **options)


solve_volumetric_persistent = _make_kernel(False, False, False, False)
_KERNELS = {(False, False, False, False): solve_volumetric_persistent}


def persistent_kernel(fast_math: bool = False, profile: bool = False, one_tet: bool = False, block: bool = False):
    """The persistent frame kernel, with CUDA's fast math (approximate division, square root and exponential,
    denormals flushed to zero; Warp's CPU builds ignore it) or without; ``profile``: each block's thread 0 writes its
    cycles per phase (:data:`PROFILE_SLOTS`) to ``profile_out`` (``[blocks * PROFILE_SLOTS]``; else ``[1]``, unused);
    ``one_tet``: for a grid with a thread per moving tet, each tet's data held in registers over the frame (``lam``
    and ``rot`` unused) instead of read from the arrays every pass; ``block``: one block of ``threads`` threads per
    scene (``Schedule.BLOCK``; the moving tets grouped by scene, ``scene_moving_start``), block barriers instead of
    grid barriers, so blocks need not be resident together (on the CPU one thread per block). Each variant but the
    plain one is its own small module, compiled when first used."""
    key = (bool(fast_math), bool(profile), bool(one_tet), bool(block))
    if key not in _KERNELS:
        _KERNELS[key] = _make_kernel(*key)
    return _KERNELS[key]
