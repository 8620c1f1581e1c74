"""The persistent Jacobi frame with one thread per element (or element incidence), summed per vertex in
shared memory (Sec. 4.3, Eq. 17-20).

:mod:`~decafsim.kernels.xpbd_gather` gives each vertex a group of ``lanes`` threads, and each lane
evaluates up to ``slots`` (3 for the default head) of the vertex's elements one after the other. A
form of it that kept each vertex's state in registers (eleventh session, since removed: this kernel
does the same and more) was profiled on an H100 (``benchmarks/gpu/profile_persistent.py`` under ncu):
it issued an instruction every 4.7-6.8 cycles per scheduler with 2.5 warps each, so the iteration was
the latency of each warp's ~1,000 serial instructions (3 fused stretch + hinge corrections), not memory.

Here block b owns the vertices and the elements of its layout (:mod:`decafsim.shared_layout`: one
thread per incidence of consecutive vertices, or one per element of a compact patch). An iteration:

1. every thread evaluates its element (Eq. 17, 18) from the positions of the last iteration and
   writes its correction of each of the element's vertices that the block owns to that incidence's
   slot of the block's shared tile (every slot has one writer);
2. the block waits (``__syncthreads``);
3. lane l of vertex g's group (``lanes`` threads, as in :mod:`~decafsim.kernels.xpbd_gather`) adds
   the tile's entries g's incidences at l, l + lanes, ... in order, the group sums the lanes with a
   butterfly, and every lane applies the average, tracking (Eq. 20) and contact (Eq. 19); lane 0
   stores the position in the other buffer;
4. the grid waits (one software grid barrier).

The sums are those of the gather kernels, added in the same order, so the result is their bits.
Each vertex's state (position, velocity, contact accumulator, tracking multiplier, constants, the
box around its scene's hands) and each thread's element's XPBD multipliers stay in registers for the
frame. Compiled per block size, tile capacity, register cap and capsule options;
CUDA only, for meshes whose blocks are all resident at once. Forward only.
"""

import warp as wp

from decafsim.kernels.grid_barrier import grid_barrier
from decafsim.kernels.xpbd_block import block_sync
from decafsim.kernels.xpbd_contact import NOW_STRIDE, SOURCE_NONE, capsules_now_strided, contact_mesh, hand_capsules_now
from decafsim.kernels.xpbd_gather import group_friction, group_hand_contact, group_sum3, strided_stretch_residual
from decafsim.kernels.xpbd_integrate import predict_vertex
from decafsim.kernels.xpbd_solve import element_correction
from decafsim.kernels.xpbd_track import track_correction

wp.set_module_options({"enable_backward": False})


def _make_shared_kernel(block_threads: int, tile_entries: int, max_registers, capsule_capacity: int, serial_capsules: bool):
    T = int(block_threads)
    TILE = int(tile_entries)
    CAPSULES = int(capsule_capacity)  # vec4 entries of a substep's capsules kept in shared memory (0: none)
    CAPSULE_TILE = max(CAPSULES, 1)
    SERIAL = bool(serial_capsules)
    tile_type = wp.tile(dtype=wp.vec3, shape=(TILE,), storage="shared")
    capsule_tile = wp.tile(dtype=wp.vec4, shape=(CAPSULE_TILE,), storage="shared")

    @wp.func_native("t.data.ptr[i] = v;\n")
    def capsule_store(t: capsule_tile, i: int, v: wp.vec4): ...

    @wp.func_native("return wp::array_t<wp::vec4>(t.data.ptr, n);\n")
    def capsule_view(t: capsule_tile, n: int) -> wp.array(dtype=wp.vec4):
        """The first ``n`` entries of the shared tile as an array (what the contact functions take)."""
        ...

    # element access without the barrier that Warp's tile element assignment adds
    @wp.func_native("auto& e = t.data.ptr[i];\ne[0] = v[0];\ne[1] = v[1];\ne[2] = v[2];\n")
    def tile_store(t: tile_type, i: int, v: wp.vec3): ...

    @wp.func_native("return t.data.ptr[i];\n")
    def tile_load(t: tile_type, i: int) -> wp.vec3: ...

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
        elem_compliance: wp.array[wp.vec2],
        inc_start: wp.array[wp.int32],
        inc_code: wp.array[wp.int32],
        inc_elem: wp.array[wp.vec4i],
        blk_elem_start: wp.array[wp.int32],
        blk_elem: wp.array[wp.int32],
        blk_elem_slot: wp.array[wp.vec4i],
        blk_vertex_start: wp.array[wp.int32],
        blk_vertex: wp.array[wp.int32],
        blk_vertex_slot: wp.array[wp.int32],
        inv_count: wp.array[float],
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
    ):
        """One whole frame, as :func:`~decafsim.kernels.xpbd_gather.solve_frame_gather` (the same arguments,
        of which ``inc_*`` and ``slots`` are unused, and the ``blk_*`` arrays of a
        :class:`decafsim.shared_layout.SharedLayout`; ``threads`` = blocks x the compiled block size). ``x_prev`` and ``lam_pair`` are not used; ``acc``, ``src`` and
        ``lam_track`` get the last substep's values at the end."""
        tid = wp.tid()
        b = tid // T
        t = tid - b * T
        sh = wp.tile_zeros(shape=TILE, dtype=wp.vec3, storage="shared")
        csh = wp.tile_zeros(shape=CAPSULE_TILE, dtype=wp.vec4, storage="shared")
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
        w1 = inv_mass[i1]
        w2 = inv_mass[i2]
        w3 = inv_mass[i3]
        w4 = inv_mass[i4]
        rest = elem_rest[c]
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
        p = q[vi]
        v = qd[vi]
        x = p
        w = inv_mass[vi]
        ic = inv_count[vi]
        tt = track_target[vi]
        tw = track_weight[vi]
        tc = track_compliance[vi]
        scene = vertex_scene[vi]
        lo = wp.vec3(1.0e30, 1.0e30, 1.0e30)
        hi = wp.vec3(-1.0e30, -1.0e30, -1.0e30)
        h0 = scene_hand_start[scene]
        for hk in range(scene_hand_count[scene]):
            bl = hand_lo[h0 + hk]
            bh = hand_hi[h0 + hk]
            if bl == bl and bh == bh:
                lo = wp.min(lo, bl)
                hi = wp.max(hi, bh)
            else:  # NaN bounds: every vertex goes through the contact, which reports them
                lo = wp.vec3(-1.0e30, -1.0e30, -1.0e30)
                hi = wp.vec3(1.0e30, 1.0e30, 1.0e30)
        ac = float(0.0)
        sr = int(SOURCE_NONE)
        lt = float(0.0)
        lam = wp.vec2(0.0, 0.0)
        touched = float(0.0)
        arrivals = int(0)
        parity = int(0)  # 0: the latest positions are in q, 1: in q_alt
        for sub in range(substeps):
            s0 = float(sub) / float(substeps)
            s = float(sub + 1) / float(substeps)
            base = (sub % 2) * NOW_STRIDE * capsule_count
            x = p
            p = predict_vertex(vi, x, v, inv_mass, pinned, gravity, h, s, pin_target0, pin_target1)
            if active and lane == 0:
                if parity == 1:
                    q_alt[vi] = p
                else:
                    q[vi] = p
            ac = float(0.0)
            sr = int(SOURCE_NONE)
            lt = float(0.0)
            lam = wp.vec2(0.0, 0.0)
            alpha = elem_compliance[c] * inv_h2
            if wp.static(SERIAL):  # one thread per hand (the eleventh session's form, for comparison)
                for hh in range(tid, hand_count, threads):
                    hand_capsules_now(hh, base, hand_capsule_start, hand_capsule_count, hand_smooth, hand_thickness,
                                      a0, b0, a1, b1, r0, r1, s, capsule_now)
            else:  # one thread per capsule
                capsules_now_strided(tid, threads, base, hand_count, capsule_count, hand_capsule_start,
                                     hand_capsule_count, hand_smooth, hand_thickness, a0, b0, a1, b1, r0, r1, s,
                                     capsule_now)
            arrivals += blocks
            grid_barrier(sync, arrivals)
            # this substep's capsules: from the block's shared tile (copied once per substep; the last
            # reads of the previous substep's were before the barrier above) or from L2 after every barrier
            caps = capsule_now
            cbase = base
            if wp.static(CAPSULES > 0):
                n_caps = NOW_STRIDE * capsule_count
                for j in range(t, n_caps, T):
                    capsule_store(csh, j, capsule_now[base + j])
                block_sync()
                caps = capsule_view(csh, n_caps)
                cbase = 0
            for it in range(iterations):
                buf = q
                out = q_alt
                if parity == 1:
                    buf = q_alt
                    out = q
                x1 = buf[i1]
                x2 = buf[i2]
                x3 = buf[i3]
                x4 = buf[i4]
                if has_el:
                    d1, d2, d3, d4, dl = element_correction(e, x1, x2, x3, x4, w1, w2, w3, w4, rest, alpha, lam)
                    lam = lam + dl
                    if slot[0] >= 0:
                        tile_store(sh, slot[0], d1)
                    if slot[1] >= 0:
                        tile_store(sh, slot[1], d2)
                    if slot[2] >= 0:
                        tile_store(sh, slot[2], d3)
                    if slot[3] >= 0:
                        tile_store(sh, slot[3], d4)
                block_sync()
                dsum = wp.vec3(0.0, 0.0, 0.0)
                for j in range(j0 + lane, j1, lanes):
                    dsum = dsum + tile_load(sh, j)
                dsum = group_sum3(dsum, lanes)
                p = p + dsum * ic
                if w > 0.0:  # as vertex_correction: tracking (Eq. 20), hand, mesh (Eq. 19)
                    p, lt = track_correction(p, w, tt, tw, tc, inv_h2, lt)
                    if active and not (p[0] < lo[0] or p[1] < lo[1] or p[2] < lo[2] or p[0] > hi[0]
                                       or p[1] > hi[1] or p[2] > hi[2]):
                        dp, dacc, sr = group_hand_contact(
                            p, sr, scene, lane, lanes, cbase, scene_hand_start, scene_hand_count, hand_capsule_start,
                            hand_capsule_count, hand_smooth, hand_thickness, hand_lo, hand_hi, caps,
                        )
                        p = p + dp
                        ac = ac + dacc
                    if mesh != wp.uint64(0) and wp.length(p - mesh_rest[vi]) > mesh_clearance[vi]:
                        p, ac, sr = contact_mesh(p, ac, sr, mesh, mesh_thickness, mesh_max_dist)
                if active and lane == 0:
                    out[vi] = p
                parity = 1 - parity
                # the grid barrier starts with __syncthreads: no thread overwrites the tile before every
                # lane of the block has read it (after the last iteration, the next write follows the
                # next substep's barrier)
                if it < iterations - 1 or record != 0:
                    arrivals += blocks
                    grid_barrier(sync, arrivals)
                if record != 0:
                    r = strided_stretch_residual(tid, threads, element_count, elem_idx, elem_rest, q, q_alt, parity)
                    wp.atomic_max(residual_out, sub * iterations + it, r)
                    if it == iterations - 1:
                        arrivals += blocks
                        grid_barrier(sync, arrivals)
            # friction and velocity; the next substep's predict starts from p
            if active:
                p = group_friction(
                    p, x, ac, sr, lane, lanes, hand_capsule_start, hand_capsule_count, hand_smooth, hand_mu_static,
                    hand_mu_kinetic, mesh, mesh_thickness, mesh_max_dist, mesh_mu_static, mesh_mu_kinetic,
                    a0, b0, a1, b1, r0, r1, s0, s,
                )
                v = (p - x) * (damping_factor / h)
                if ac > 0.0:
                    touched = 1.0
        if active and lane == 0:
            q[vi] = p
            qd[vi] = v
            if touched > 0.0:
                contact[vi] = 1.0
            acc[vi] = ac
            src[vi] = sr
            lam_track[vi] = lt

    suffix = (f"_t{T}" + (f"_s{TILE}" if TILE != T else "") + (f"_c{CAPSULES}" if CAPSULES else "") + ("_serial" if SERIAL else "")
              + (f"_r{int(max_registers)}" if max_registers else ""))
    options = {"name": "solve_frame_shared" + suffix, "module": "unique", "enable_backward": False}
    if max_registers:
        options["cuda_max_registers"] = int(max_registers)
    return wp.kernel(solve_frame_shared, **options)


_KERNELS = {}


MAX_SHARED_CAPSULES = 64
"""Most capsules (all hands of a model) whose substep positions the kernel can keep in shared memory
(NOW_STRIDE vec4 each: 3 KB)."""


def shared_kernel(block_threads: int, tile_entries: int, max_registers=None, capsule_count: int = 0,
                  serial_capsules: bool = False):
    """The shared-memory incidence kernel for blocks of ``block_threads`` (a multiple of 32 in [32, 1024])
    threads, compiled with at most ``max_registers`` registers per thread (its own module, compiled when
    first used). ``capsule_count`` in [1, :data:`MAX_SHARED_CAPSULES`]: each substep's capsules are copied
    to shared memory for the contact (0: read from global memory). ``serial_capsules``: one thread per hand
    writes a substep's capsules (the eleventh session's form, kept to measure against; else one per capsule)."""
    if not 32 <= int(block_threads) <= 1024 or int(block_threads) % 32:
        raise ValueError(f"shared kernel: block_threads must be a multiple of 32 in [32, 1024], got {block_threads!r}")
    if not 0 <= int(capsule_count) <= MAX_SHARED_CAPSULES:
        raise ValueError(f"shared kernel: capsule_count must be in [0, {MAX_SHARED_CAPSULES}], got {capsule_count!r}")
    if not 1 <= int(tile_entries) <= 4096:
        raise ValueError(f"shared kernel: tile_entries must be in [1, 4096], got {tile_entries!r}")
    key = (int(block_threads), int(tile_entries), None if max_registers is None else int(max_registers),
           int(capsule_count) * int(NOW_STRIDE), bool(serial_capsules))
    if key not in _KERNELS:
        _KERNELS[key] = _make_shared_kernel(*key)
    return _KERNELS[key]
