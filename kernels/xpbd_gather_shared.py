"""The persistent Jacobi frame (``Schedule.PERSISTENT``): one thread per element of a compact vertex patch, each
vertex's corrections summed in shared memory (Sec. 4.3, Eq. 17-20).

Block b owns the vertices and elements of its layout (:mod:`decafsim.solvers.xpbd.shared_layout`). Per iteration
every thread writes its element's (Eq. 17, 18) corrections of the block's vertices into their slots of a shared
tile; lane l of vertex g's group (:mod:`~decafsim.kernels.xpbd_group`) adds g's entries l, l + lanes, ..., the
group sums the lanes and applies the average, tracking (Eq. 20) and the substep's contact plane (Eq. 19); lane 0
stores the position tagged with its version (:mod:`~decafsim.kernels.tagged_positions`). The next iteration's halo
vertices (:class:`decafsim.solvers.xpbd.shared_layout.BlockHalo`) wait for their version, no grid barrier
(``dataflow``); where the residual is recorded or the capsules and hand tables do not fit shared memory
(``shared_contact``), an acquire / release grid barrier per iteration takes its place. The sums are the Jacobi
launches' in their order; each vertex's state and each element's multipliers stay in registers. Built with CUDA's
fast math (3.7e-9 m from the CPU on the press check). With ``warm_start`` (the dataflow form) the multipliers are
kept, and each substep starts with their forces' move at the substep's start, exchanged and gathered as an
iteration's corrections, then a contact pass (kernels/xpbd_warm.py; the JACOBI launches' warm start in one kernel).
CUDA only, forward only, for meshes whose blocks are all resident at once; what was tried and measured on the way:
docs/design/solver.md.
"""

import warp as wp

from decafsim.kernels.grid_barrier import grid_barrier_acq_rel
from decafsim.kernels.xpbd_block import block_sync
from decafsim.kernels.xpbd_contact import NOW_STRIDE, SOURCE_NONE, capsules_now_strided
from decafsim.kernels.xpbd_gather_tiles import shared_tiles
from decafsim.kernels.xpbd_group import group_friction, strided_stretch_residual
from decafsim.kernels.xpbd_lanes import cycle_clock
from decafsim.kernels.xpbd_planes import contact_plane, hand_plane_sums
from decafsim.kernels.xpbd_integrate import predict_vertex
from decafsim.kernels.xpbd_frame import capsule_sweep_box, element_alpha, padded_hand_box
from decafsim.kernels.tagged_positions import tagged_store, tagged_wait
from decafsim.kernels.xpbd_element import element_correction, element_force, element_stiffness_diag
from decafsim.kernels.xpbd_track import track_correction
from decafsim.kernels.xpbd_warm import warm_scale_of, warm_start_move

wp.set_module_options({"enable_backward": False})


def _make_shared_kernel(block_threads: int, tile_entries: int, max_registers, shared_contact: bool,
                        profile: bool = False, dataflow: int = 0, warm_start: bool = False):
    T = int(block_threads)
    TILE = int(tile_entries)
    CONTACT = bool(shared_contact)  # the contact's capsules and hand tables in shared memory
    # blocks exchange tagged positions instead of meeting at grid barriers (kernels/tagged_positions.py); each
    # block makes the substep's capsules itself, so it needs them in shared memory
    DATAFLOW = bool(dataflow) and CONTACT
    POS_TILE = int(dataflow) if DATAFLOW else 1  # the block's own and halo positions (decafsim.solvers.xpbd.shared_layout.BlockHalo)
    WARM = bool(warm_start) and DATAFLOW  # kept multipliers (kernels/xpbd_warm.py); the dataflow form only
    BUFFERS = 2 if DATAFLOW else 1  # the tile and the capsules double-buffered: no __syncthreads before a rewrite
    TILE_ALL = BUFFERS * TILE
    CAPSULE_TILE = BUFFERS * int(NOW_STRIDE) * MAX_SHARED_CAPSULES if CONTACT else 1
    HAND_TILE = MAX_SHARED_HANDS if CONTACT else 1
    BOX_TILE, INT_TILE, FLOAT_TILE = 2 * HAND_TILE, 4 * HAND_TILE, 2 * HAND_TILE
    barrier = grid_barrier_acq_rel
    PROFILE = bool(profile)  # per-warp cycles of each phase into residual_out (benchmarks/gpu/phase_profile.py)
    WARPS = (T + 31) // 32
    tl = shared_tiles(T, TILE_ALL, CAPSULE_TILE, BOX_TILE, INT_TILE, FLOAT_TILE, POS_TILE)  # the tiles' accessors
    (capsule_store, capsule_view, box_store, box_view, int_store, int_view, float_store, float_view, plane_store,
     plane_load, mode_store, float_slot_store, float_slot_load, mode_load, pos_store, pos_at, slot_store4, slot_sum,
     vertex_contact) = (
        tl.capsule_store, tl.capsule_view, tl.box_store, tl.box_view, tl.int_store, tl.int_view,
        tl.float_store, tl.float_view, tl.plane_store, tl.plane_load, tl.mode_store, tl.float_slot_store,
        tl.float_slot_load, tl.mode_load, tl.pos_store, tl.pos_at, tl.slot_store4, tl.slot_sum, tl.vertex_contact)

    def solve_frame_shared(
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
        blk_elem_start: wp.array[wp.int32],
        blk_elem: wp.array[wp.int32],
        blk_elem_slot: wp.array[wp.vec4i],
        blk_vertex_start: wp.array[wp.int32],
        blk_vertex: wp.array[wp.int32],
        blk_vertex_slot: wp.array[wp.int32],
        blk_halo_start: wp.array[wp.int32],
        blk_halo: wp.array[wp.int32],
        blk_elem_local: wp.array[wp.vec4i],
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
        warm_gain: float,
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
        acc: wp.array[float],
        src: wp.array[wp.int32],
        lam_track: wp.array[float],
        lam_io: wp.array[wp.vec2],
        residual_out: wp.array[float],
        capsule_now: wp.array[wp.vec4],
        sync: wp.array[wp.int32],
        plane: wp.array[wp.vec4],
        tagged: wp.array[wp.uint64],
        block_version: wp.array[wp.int32],
        # The frame's start (this kernel does begin_frame, element_compliance and, with the contact tables in
        # shared memory, hand_bounds of kernels/xpbd_frame.py itself):
        q_in: wp.array[wp.vec3],
        qd_in: wp.array[wp.vec3],
        elem_scene: wp.array[wp.int32],
        vertex_stiffness: wp.array[float],
        stiffness_scale: wp.array[float],
        elem_log_alpha: wp.array[wp.vec4],
    ):
        """One whole frame from ``q_in``, ``qd_in`` (``q``, ``qd`` and ``contact`` are written whole: no begin_frame
        before it), each thread's element compliance from the stiffness at the frame's start, the ``blk_*`` arrays of a
        :class:`decafsim.solvers.xpbd.shared_layout.SharedLayout` (``threads`` = blocks x the compiled block size);
        with ``shared_contact`` each block makes the hands' boxes (else ``hand_lo`` / ``hand_hi``). ``acc``, ``src``
        and ``lam_track`` get the last substep's values. Built with ``warm_start`` the element multipliers ``lam_io``
        and ``lam_track`` are read at the frame's start and written at its end. With ``dataflow`` the blocks exchange positions through
        ``tagged`` ([8 N] words, kernels/tagged_positions.py) and ``block_version[b]`` ([blocks], zero at first)
        holds the last version block b wrote (the next frame goes on from it)."""
        tid = wp.tid()
        b = tid // T
        t = tid - b * T
        sh = wp.tile_zeros(shape=TILE_ALL, dtype=wp.vec3, storage="shared")
        csh = wp.tile_zeros(shape=CAPSULE_TILE, dtype=wp.vec4, storage="shared")
        bsh = wp.tile_zeros(shape=BOX_TILE, dtype=wp.vec3, storage="shared")
        ish = wp.tile_zeros(shape=INT_TILE, dtype=wp.int32, storage="shared")
        fsh = wp.tile_zeros(shape=FLOAT_TILE, dtype=float, storage="shared")
        psh = wp.tile_zeros(shape=T, dtype=wp.vec4, storage="shared")
        tsh = wp.tile_zeros(shape=T, dtype=wp.vec4, storage="shared")
        csh_t = wp.tile_zeros(shape=T, dtype=float, storage="shared")
        msh = wp.tile_zeros(shape=T, dtype=wp.int32, storage="shared")
        xsh = wp.tile_zeros(shape=POS_TILE, dtype=wp.vec3, storage="shared")
        # the hand tables the contact reads after every barrier: constant over the frame, copied to
        # shared memory once (read before the first substep's grid barrier, which starts with __syncthreads)
        s_hand_start = scene_hand_start
        s_hand_count = scene_hand_count
        h_cap_start = hand_capsule_start
        h_cap_count = hand_capsule_count
        h_smooth = hand_smooth
        h_thick = hand_thickness
        h_lo = hand_lo
        h_hi = hand_hi
        if wp.static(CONTACT):
            n_scenes = scene_hand_start.shape[0]
            # each hand's box over the frame (hand_bounds': min and max are exact in any order, the pad's log is fast
            # math's): every capsule's box into the capsule tile's last half, which the first substep does not write,
            # then one thread per hand
            scratch = (BUFFERS - 1) * NOW_STRIDE * capsule_count
            cap_tile = capsule_view(csh, CAPSULE_TILE)
            for j in range(t, capsule_count, T):
                clo, chi, cr = capsule_sweep_box(j, a0, b0, a1, b1, r0, r1)
                capsule_store(csh, scratch + 2 * j, wp.vec4(clo[0], clo[1], clo[2], cr))
                capsule_store(csh, scratch + 2 * j + 1, wp.vec4(chi[0], chi[1], chi[2], 0.0))
            block_sync()
            for j in range(t, hand_count, T):
                lo = wp.vec3(1.0e30, 1.0e30, 1.0e30)
                hi = wp.vec3(-1.0e30, -1.0e30, -1.0e30)
                rmax = float(0.0)
                for kc in range(hand_capsule_start[j], hand_capsule_start[j] + hand_capsule_count[j]):
                    bl = cap_tile[scratch + 2 * kc]
                    bh = cap_tile[scratch + 2 * kc + 1]
                    lo = wp.min(lo, wp.vec3(bl[0], bl[1], bl[2]))
                    hi = wp.max(hi, wp.vec3(bh[0], bh[1], bh[2]))
                    rmax = wp.max(rmax, bl[3])
                lo, hi = padded_hand_box(lo, hi, rmax, hand_thickness[j], hand_smooth[j], hand_capsule_count[j])
                box_store(bsh, j, lo)
                box_store(bsh, HAND_TILE + j, hi)
                int_store(ish, j, hand_capsule_start[j])
                int_store(ish, HAND_TILE + j, hand_capsule_count[j])
                float_store(fsh, j, hand_smooth[j])
                float_store(fsh, HAND_TILE + j, hand_thickness[j])
            for j in range(t, n_scenes, T):
                int_store(ish, 2 * HAND_TILE + j, scene_hand_start[j])
                int_store(ish, 3 * HAND_TILE + j, scene_hand_count[j])
            h_lo = box_view(bsh, 0, hand_count)
            h_hi = box_view(bsh, HAND_TILE, hand_count)
            h_cap_start = int_view(ish, 0, hand_count)
            h_cap_count = int_view(ish, HAND_TILE, hand_count)
            s_hand_start = int_view(ish, 2 * HAND_TILE, n_scenes)
            s_hand_count = int_view(ish, 3 * HAND_TILE, n_scenes)
            h_smooth = float_view(fsh, 0, hand_count)
            h_thick = float_view(fsh, HAND_TILE, hand_count)
        # this thread's element and the tile slots of its vertices in this block (-1: another block's);
        # a thread past the block's elements evaluates none
        k = blk_elem_start[b] + t
        has_el = k < blk_elem_start[b + 1]
        c = int(0)
        e = wp.vec4i(0, 0, -1, -1)
        slot = wp.vec4i(-1, -1, -1, -1)
        if has_el:
            c = blk_elem[k]
            e = elem_idx[c]
            slot = blk_elem_slot[k]
        i1 = e[0]
        i2 = e[1]
        i3 = wp.max(e[2], 0)
        i4 = wp.max(e[3], 0)
        w1 = elem_inv_mass[i1]  # split masses (SolverXPBD._elem_inv_mass)
        w2 = elem_inv_mass[i2]
        w3 = elem_inv_mass[i3]
        w4 = elem_inv_mass[i4]
        rest = elem_rest[c]
        comp = wp.vec2(0.0, 0.0)  # the element's compliance (element_compliance's, with fast math's exp)
        if has_el:
            comp = element_alpha(c, elem_idx, elem_scene, vertex_stiffness, stiffness_scale, elem_log_alpha)
        # this thread's vertex lane: group g of the block owns vertex blk_vertex[blk_vertex_start[b] + g]
        lane = t % lanes
        g = t // lanes
        kv0 = blk_vertex_start[b]
        kv1 = blk_vertex_start[b + 1]
        active = kv0 + g < kv1
        kv = wp.min(kv0 + g, kv1 - 1)  # an idle group's loads stay in bounds; it stores nothing
        vi = blk_vertex[kv]
        j0 = blk_vertex_slot[kv + b]
        j1 = blk_vertex_slot[kv + b + 1]
        if not active:
            j1 = j0
        p = q_in[vi]
        v = qd_in[vi]
        x = p
        w = inv_mass[vi]
        ic = inv_count[vi]
        # the tracking target and weight, the plane, its mode: in this thread's slots of shared tiles, not in
        # registers (the kernel's register cap spills; a thread reads back only what it wrote, no barrier)
        tt = track_target[vi]
        plane_store(tsh, t, wp.vec4(tt[0], tt[1], tt[2], track_weight[vi]))
        float_slot_store(csh_t, t, track_compliance[vi])
        scene = vertex_scene[vi]
        ac = float(0.0)
        sr = int(SOURCE_NONE)
        lt = float(0.0)
        lam = wp.vec2(0.0, 0.0)
        touched = float(0.0)
        arrivals = int(0)
        parity = int(0)  # 0: the latest positions are in q, 1: in q_alt
        ver = int(0)  # dataflow: the version of the positions this iteration reads
        toff = int(0)  # dataflow: the offset of this iteration's half of the tile
        loc = wp.vec4i(-1, -1, -1, -1)  # dataflow: the local slots of the element's vertices
        if wp.static(DATAFLOW):
            ver = block_version[b]
            if has_el:
                loc = blk_elem_local[k]
        hv0 = blk_halo_start[b]
        hv1 = blk_halo_start[b + 1]
        n_own = kv1 - kv0
        fw = wp.vec3(0.0, 0.0, 0.0)  # warm start: the vertex's summed multiplier forces at the substep's start
        if wp.static(WARM):
            # the kept multipliers, and the vertex's scale s_i of the warm start's move (kernels/xpbd_warm.py) from
            # D_i at the frame's start: the tracking's share and its elements' terms, gathered like corrections
            wsh = wp.tile_zeros(shape=T, dtype=float, storage="shared")
            lt = lam_track[vi]
            if has_el:
                lam = lam_io[c]
                gd = element_stiffness_diag(e, q_in[i1], q_in[i2], q_in[i3], q_in[i4], comp * inv_h2)
                slot_store4(sh, toff, slot, wp.vec3(gd[0], 0.0, 0.0), wp.vec3(gd[1], 0.0, 0.0), wp.vec3(gd[2], 0.0, 0.0),
                            wp.vec3(gd[3], 0.0, 0.0))
            block_sync()
            dd = slot_sum(sh, toff, j0, j1, lane, lanes)[0] + warm_scale_of(track_weight[vi], track_compliance[vi],
                                                                            inv_h2, warm_gain)
            float_slot_store(wsh, t, 1.0 / (1.0 + elem_inv_mass[vi] * dd / warm_gain))  # Jacobi: the split mass
            toff = TILE - toff
        # profile: cycles in the element phase, the gather, tracking, the hand contact, the iteration's
        # store and barrier, each substep's start (predict, capsules, barrier, copy), friction, the frame
        c_el = wp.int64(0)
        c_ga = wp.int64(0)
        c_tr = wp.int64(0)
        c_co = wp.int64(0)
        c_ba = wp.int64(0)
        c_su = wp.int64(0)
        c_fr = wp.int64(0)
        t_frame = wp.int64(0)
        if wp.static(PROFILE):
            t_frame = cycle_clock()
        t_a = t_frame
        t_b = t_frame
        for sub in range(substeps):
            if wp.static(PROFILE):
                t_a = cycle_clock()
            s0 = float(sub) / float(substeps)
            s = float(sub + 1) / float(substeps)
            base = (sub % 2) * NOW_STRIDE * capsule_count
            x = p
            if wp.static(WARM):
                # every element's multiplier forces at the substep's start x (its vertices' positions exchanged as
                # an iteration's are), summed per vertex in the tile's next half
                ver += 1
                if active and lane == 0:
                    tagged_store(tagged, vertex_count, vi, ver, x)
                    pos_store(xsh, g, x)
                for kh in range(hv0 + t, hv1, T):
                    pos_store(xsh, n_own + kh - hv0, tagged_wait(tagged, vertex_count, blk_halo[kh], ver, sync))
                block_sync()
                if has_el:
                    f1, f2, f3, f4 = element_force(e, pos_at(xsh, loc[0]), pos_at(xsh, loc[1]), pos_at(xsh, loc[2]),
                                                   pos_at(xsh, loc[3]), inv_mass[i1], inv_mass[i2], inv_mass[i3],
                                                   inv_mass[i4], lam)
                    slot_store4(sh, toff, slot, f1, f2, f3, f4)
                block_sync()
                fw = slot_sum(sh, toff, j0, j1, lane, lanes)
                toff = TILE - toff
            p = predict_vertex(vi, x, v, inv_mass, pinned, gravity, h, s, pin_target0, pin_target1)
            if wp.static(DATAFLOW):
                if not wp.static(WARM):  # (warm: stored after the warm start's move, below)
                    ver += 1
                    if active and lane == 0:
                        tagged_store(tagged, vertex_count, vi, ver, p)
                        pos_store(xsh, g, p)
            elif active and lane == 0:
                if parity == 1:
                    q_alt[vi] = p
                else:
                    q[vi] = p
            ac = float(0.0)
            sr = int(SOURCE_NONE)
            if not wp.static(WARM):  # the multipliers restart every substep
                lt = float(0.0)
                lam = wp.vec2(0.0, 0.0)
            alpha = comp * inv_h2
            caps = capsule_now
            cbase = base
            if wp.static(DATAFLOW):
                # every block makes the substep's capsules in its own shared tile, into the half the previous
                # substep did not read (its last reads were before the block barrier below in that substep)
                caps = capsule_view(csh, 2 * NOW_STRIDE * capsule_count)
                capsules_now_strided(t, T, base, hand_count, capsule_count, hand_capsule_start, hand_capsule_count,
                                     hand_smooth, hand_thickness, a0, b0, a1, b1, r0, r1, s, caps)
                block_sync()
            else:
                capsules_now_strided(tid, threads, base, hand_count, capsule_count, hand_capsule_start,  # one per thread
                                     hand_capsule_count, hand_smooth, hand_thickness, a0, b0, a1, b1, r0, r1, s,
                                     capsule_now)
                arrivals += blocks
                barrier(sync, arrivals)
            # this substep's capsules: from the block's shared tile (copied once per substep; the last
            # reads of the previous substep's were before the barrier above) or from L2 after every barrier
            if wp.static(CONTACT and not DATAFLOW):
                n_caps = NOW_STRIDE * capsule_count
                for j in range(t, n_caps, T):
                    capsule_store(csh, j, capsule_now[base + j])
                block_sync()
                caps = capsule_view(csh, n_caps)
                cbase = 0
            # the substep's contact plane of this group's vertex (kernels/xpbd_planes.py), from the predicted p
            ps, n_in, md = hand_plane_sums(p, scene, lane, lanes, cbase, s_hand_start, s_hand_count, h_cap_start,
                                           h_cap_count, h_smooth, h_thick, h_lo, h_hi, caps)
            pl0, pmode0 = contact_plane(p, w, ps, n_in, md)
            plane_store(psh, t, pl0)
            mode_store(msh, t, pmode0)
            if wp.static(WARM):
                # the move by the multipliers' forces (with the prediction's gravity, scaled alike), then one contact
                # pass without the tracking; the predicted positions go to the neighbours from here
                tr = plane_load(tsh, t)
                fm, held = warm_start_move(fw, x, w, tr[3], lt, wp.vec3(tr[0], tr[1], tr[2]), float_slot_load(wsh, t),
                                           pl0, pmode0, gravity, h)
                p = p + fm
                if w > 0.0:
                    p, ac, sr = vertex_contact(p, ac, sr, held, pl0, pmode0, active, vi, scene, lane, lanes, cbase,
                                               s_hand_start, s_hand_count, h_cap_start, h_cap_count, h_smooth, h_thick,
                                               h_lo, h_hi, caps, mesh, mesh_thickness, mesh_max_dist, mesh_rest,
                                               mesh_clearance)
                ver += 1
                if active and lane == 0:
                    tagged_store(tagged, vertex_count, vi, ver, p)
                    pos_store(xsh, g, p)
            if wp.static(PROFILE):
                t_b = cycle_clock()
                c_su += t_b - t_a
                t_a = t_b
            for it in range(iterations):
                buf = q
                out = q_alt
                if parity == 1:
                    buf = q_alt
                    out = q
                x1 = wp.vec3(0.0, 0.0, 0.0)
                x2 = x1
                x3 = x1
                x4 = x1
                if wp.static(DATAFLOW):
                    # one thread per halo vertex reads its version ver, read again until the neighbour's store is
                    # there; then the elements take every position from shared memory (the block's own were put
                    # there by the gather, before the barrier below)
                    for kh in range(hv0 + t, hv1, T):
                        pos_store(xsh, n_own + kh - hv0, tagged_wait(tagged, vertex_count, blk_halo[kh], ver, sync))
                    block_sync()
                    if has_el:
                        x1 = pos_at(xsh, loc[0])
                        x2 = pos_at(xsh, loc[1])
                        x3 = pos_at(xsh, loc[2])
                        x4 = pos_at(xsh, loc[3])
                else:
                    x1 = buf[i1]
                    x2 = buf[i2]
                    x3 = buf[i3]
                    x4 = buf[i4]
                if has_el:
                    d1, d2, d3, d4, dl = element_correction(e, x1, x2, x3, x4, w1, w2, w3, w4, rest, alpha, lam)
                    lam = lam + dl
                    slot_store4(sh, toff, slot, d1, d2, d3, d4)
                block_sync()
                if wp.static(PROFILE):
                    t_b = cycle_clock()
                    c_el += t_b - t_a
                    t_a = t_b
                p = p + slot_sum(sh, toff, j0, j1, lane, lanes) * ic
                if wp.static(PROFILE):
                    t_b = cycle_clock()
                    c_ga += t_b - t_a
                    t_a = t_b
                if w > 0.0:  # as vertex_correction: tracking (Eq. 20), hand, mesh (Eq. 19)
                    tr = plane_load(tsh, t)
                    p, lt = track_correction(p, w, wp.vec3(tr[0], tr[1], tr[2]), tr[3], float_slot_load(csh_t, t), inv_h2, lt)
                if wp.static(PROFILE):
                    t_b = cycle_clock()
                    c_tr += t_b - t_a
                    t_a = t_b
                if w > 0.0:
                    p, ac, sr = vertex_contact(p, ac, sr, 0.0, plane_load(psh, t), mode_load(msh, t), active, vi, scene,
                                               lane, lanes, cbase, s_hand_start, s_hand_count, h_cap_start, h_cap_count,
                                               h_smooth, h_thick, h_lo, h_hi, caps, mesh, mesh_thickness, mesh_max_dist,
                                               mesh_rest, mesh_clearance)
                if wp.static(PROFILE):
                    t_b = cycle_clock()
                    c_co += t_b - t_a
                    t_a = t_b
                if wp.static(DATAFLOW):
                    # the next iteration's element phase writes the other half of the tile: this half is rewritten
                    # only after the block barrier that ends it, which every lane passes after this gather
                    toff = TILE - toff
                    if it < iterations - 1:  # the last iteration's positions go on in registers to the predict
                        ver += 1
                        if active and lane == 0:
                            tagged_store(tagged, vertex_count, vi, ver, p)
                            pos_store(xsh, g, p)
                    if active and lane == 0 and record != 0:
                        out[vi] = p
                elif active and lane == 0:
                    out[vi] = p
                parity = 1 - parity
                # the grid barrier starts with __syncthreads: no thread overwrites the tile before every
                # lane of the block has read it (after the last iteration, the next write follows the
                # next substep's barrier)
                if (it < iterations - 1 and not wp.static(DATAFLOW)) or record != 0:
                    arrivals += blocks
                    barrier(sync, arrivals)
                if record != 0:
                    r = strided_stretch_residual(tid, threads, element_count, elem_idx, elem_rest, q, q_alt, parity)
                    wp.atomic_max(residual_out, sub * iterations + it, r)
                    if it == iterations - 1:
                        arrivals += blocks
                        barrier(sync, arrivals)
                if wp.static(PROFILE):
                    t_b = cycle_clock()
                    c_ba += t_b - t_a
                    t_a = t_b
            # friction and velocity; the next substep's predict starts from p
            if active:
                p = group_friction(
                    p, x, ac, sr, lane, lanes, h_cap_start, h_cap_count, h_smooth, hand_mu_static,
                    hand_mu_kinetic, mesh, mesh_thickness, mesh_max_dist, mesh_mu_static, mesh_mu_kinetic,
                    a0, b0, a1, b1, caps, cbase, s0, s,
                )
                v = (p - x) * (damping_factor / h)
                if ac > 0.0:
                    touched = 1.0
            if wp.static(PROFILE):
                c_fr += cycle_clock() - t_a
        if wp.static(PROFILE):
            if t % 32 == 0:
                o = (b * WARPS + t // 32) * PROFILE_SLOTS
                residual_out[o + 0] = float(c_el)
                residual_out[o + 1] = float(c_ga)
                residual_out[o + 2] = float(c_tr)
                residual_out[o + 3] = float(c_co)
                residual_out[o + 4] = float(c_ba)
                residual_out[o + 5] = float(c_su)
                residual_out[o + 6] = float(c_fr)
                residual_out[o + 7] = float(cycle_clock() - t_frame)
        if wp.static(DATAFLOW):
            if t == 0:
                block_version[b] = ver  # the next frame's versions go on from here
        if active and lane == 0:
            q[vi] = p
            qd[vi] = v
            contact[vi] = touched
            acc[vi] = ac
            src[vi] = sr
            lam_track[vi] = lt
        if wp.static(WARM):
            if has_el:  # (an element of two blocks is evaluated in both, to the same bits)
                lam_io[c] = lam

    suffix = (f"_t{T}" + (f"_s{TILE}" if TILE != T else "") + ("_c" if CONTACT else "") + ("_profile" if PROFILE else "")
              + (f"_dataflow{POS_TILE}" if DATAFLOW else "") + ("_warm" if WARM else "")
              + (f"_r{int(max_registers)}" if max_registers else ""))
    options = {"name": "solve_frame_shared" + suffix, "module": "unique", "enable_backward": False,
               "module_options": {"fast_math": True}}
    if max_registers:
        options["cuda_max_registers"] = int(max_registers)
    return wp.kernel(solve_frame_shared, **options)


_KERNELS = {}

PROFILE_SLOTS = 8
"""Per-warp cycle sums a ``profile`` kernel writes (``residual_out[(block * warps + warp) * 8 + k]``): element
phase, gather, tracking, hand contact, the iteration's store and barrier, each substep's start, friction, frame."""

MAX_SHARED_CAPSULES = 64
"""Most capsules (all hands of a model) whose substep positions the kernel can keep in shared memory
(NOW_STRIDE vec4 each: 3 KB); :data:`MAX_SHARED_HANDS` hands and as many scenes for the hand tables."""
MAX_SHARED_HANDS = 16


def shared_kernel(block_threads: int, tile_entries: int, max_registers=None, shared_contact: bool = False,
                  profile: bool = False, dataflow: int = 0, warm_start: bool = False):
    """The persistent kernel for blocks of ``block_threads`` (a multiple of 32 in [32, 1024]) threads and a tile of
    ``tile_entries`` incidences, compiled with at most ``max_registers`` registers per thread (its own module,
    compiled when first used). ``shared_contact``: each substep's capsules and the hand tables in shared memory
    (at most :data:`MAX_SHARED_CAPSULES` capsules, :data:`MAX_SHARED_HANDS` hands and as many scenes; else read
    from global memory after every barrier). ``profile``: each warp's lane 0 writes its cycles per phase
    (:data:`PROFILE_SLOTS`) to ``residual_out`` instead of residuals (``record`` 0; for
    ``benchmarks/gpu/phase_profile.py``). ``dataflow`` > 0 (with ``shared_contact``): the shared position tile's
    entries (:attr:`decafsim.solvers.xpbd.shared_layout.BlockHalo.capacity`) and tagged positions instead of grid
    barriers; 0: a grid barrier per iteration. ``warm_start`` (the dataflow form only): the multipliers kept from
    substep to substep and frame to frame, each substep starting with their forces' move (kernels/xpbd_warm.py)."""
    if not 32 <= int(block_threads) <= 1024 or int(block_threads) % 32:
        raise ValueError(f"shared kernel: block_threads must be a multiple of 32 in [32, 1024], got {block_threads!r}")
    if not 1 <= int(tile_entries) <= 4096:
        raise ValueError(f"shared kernel: tile_entries must be in [1, 4096], got {tile_entries!r}")
    dataflow = int(dataflow) if shared_contact else 0
    if warm_start and not dataflow:
        raise ValueError("shared kernel: warm_start needs the dataflow form (shared_contact and dataflow > 0)")
    key = (int(block_threads), int(tile_entries), None if max_registers is None else int(max_registers),
           bool(shared_contact), bool(profile), dataflow, bool(warm_start))
    if key not in _KERNELS:
        _KERNELS[key] = _make_shared_kernel(*key)
    return _KERNELS[key]
