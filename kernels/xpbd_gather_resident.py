"""The vertex-gathered persistent Jacobi frame with each vertex's state in registers (Sec. 4.3, Eq. 17-20).

:mod:`~decafsim.kernels.xpbd_gather` stores everything between iterations in global memory, and
after every grid barrier each load goes to L2 again (the barrier's fence invalidates L1). With one
group per vertex for the whole frame (the default CUDA grid for a head), the group can instead keep
what only it reads or writes in registers:

- its incidences: each lane's ``slots`` element codes and element vertex lists, loaded once per
  frame, and their XPBD multipliers (which live with the incidence, so no other thread reads them);
- the vertex's position, velocity, start-of-substep position, contact accumulator and source,
  tracking multiplier, and its constants (inverse mass, 1 / count, tracking target, weight and
  compliance), and the box around its scene's hands for this frame.

An iteration then has one round of dependent loads (the element's positions, inverse masses, rest
values and compliances, addresses all in registers, issued for every slot before any is used: an
empty slot loads the vertex itself and adds nothing), the shuffle sum, the contact (only inside the
hands' box), lane 0's store of the new position, and the barrier. Same arithmetic, in the same
order, as :mod:`~decafsim.kernels.xpbd_gather`: the result is its bits (checked on the GPU by
``benchmarks/gpu/check_solver.py``; on CPU the solver runs that kernel with one thread).

Compiled per (slots, register cap): ``slots`` = ceil(largest incidence count / lanes) is a
compile-time constant so the slot loops unroll and their data stay in registers. CUDA only, and
only when every vertex has its group (:func:`decafsim.solver.gather_grid`). Forward only.
"""

import warp as wp

from decafsim.kernels.xpbd_contact import NOW_STRIDE, SOURCE_NONE, contact_mesh, hand_capsules_now
from decafsim.kernels.xpbd_gather import group_friction, group_hand_contact, group_sum3
from decafsim.kernels.xpbd_integrate import predict_vertex
from decafsim.kernels.grid_barrier import grid_barrier
from decafsim.kernels.xpbd_solve import element_correction
from decafsim.kernels.xpbd_track import track_correction

wp.set_module_options({"enable_backward": False})

MAX_SLOTS = 4
"""Largest ``slots`` compiled (more would not stay in registers): beyond it the solver uses
:mod:`~decafsim.kernels.xpbd_gather`."""


def _make_resident_kernel(slots: int, max_registers):
    SLOTS = int(slots)
    slot_int = wp.types.vector(length=SLOTS, dtype=wp.int32)
    slot_elem = wp.types.matrix(shape=(SLOTS, 4), dtype=wp.int32)
    slot_lam = wp.types.matrix(shape=(SLOTS, 2), dtype=float)

    def solve_frame_resident(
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
        """One whole frame, as :func:`~decafsim.kernels.xpbd_gather.solve_frame_gather` (the same
        arguments; ``slots`` must equal the compiled count), group g owning vertex g for the frame.
        ``x_prev`` and ``lam_pair`` are not used; ``acc``, ``src`` and ``lam_track`` get the last
        substep's values at the end."""
        tid = wp.tid()
        lane = tid % lanes
        i = tid // lanes
        active = i < vertex_count
        vi = wp.min(i, vertex_count - 1)  # an idle group's loads stay in bounds; it stores nothing
        # the lane's incidences for the frame; an empty slot points at the vertex itself and adds nothing
        codes = slot_int()
        elems = slot_elem()
        lams = slot_lam()
        k0 = inc_start[vi]
        k1 = inc_start[vi + 1]
        for slot in range(SLOTS):
            k = k0 + slot * lanes + lane
            codes[slot] = -1
            elems[slot] = wp.vec4i(vi, vi, -1, -1)
            if active and k < k1:
                codes[slot] = inc_code[k]
                elems[slot] = inc_elem[k]
        # the vertex's state and constants for the frame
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
            lams = slot_lam()
            for hh in range(tid, hand_count, threads):
                hand_capsules_now(hh, base, hand_capsule_start, hand_capsule_count, hand_smooth, hand_thickness,
                                  a0, b0, a1, b1, r0, r1, s, capsule_now)
            arrivals += blocks
            grid_barrier(sync, arrivals)
            for it in range(iterations):
                buf = q
                out = q_alt
                if parity == 1:
                    buf = q_alt
                    out = q
                dsum = wp.vec3(0.0, 0.0, 0.0)
                for slot in range(SLOTS):
                    e = elems[slot]
                    code = codes[slot]
                    c = wp.max(code, 0) >> 2
                    i1 = e[0]
                    i2 = e[1]
                    i3 = wp.max(e[2], 0)
                    i4 = wp.max(e[3], 0)
                    x1 = buf[i1]
                    x2 = buf[i2]
                    x3 = buf[i3]
                    x4 = buf[i4]
                    w1 = inv_mass[i1]
                    w2 = inv_mass[i2]
                    w3 = inv_mass[i3]
                    w4 = inv_mass[i4]
                    rest = elem_rest[c]
                    alpha = elem_compliance[c] * inv_h2
                    if code >= 0:
                        lam = lams[slot]
                        d1, d2, d3, d4, dl = element_correction(e, x1, x2, x3, x4, w1, w2, w3, w4, rest, alpha, lam)
                        role = code & 3
                        dv = d1
                        if role == 1:
                            dv = d2
                        elif role == 2:
                            dv = d3
                        elif role == 3:
                            dv = d4
                        dsum = dsum + dv
                        lams[slot] = lam + dl
                dsum = group_sum3(dsum, lanes)
                p = p + dsum * ic
                if w > 0.0:  # as vertex_correction: tracking (Eq. 20), hand, mesh (Eq. 19)
                    p, lt = track_correction(p, w, tt, tw, tc, inv_h2, lt)
                    if active and not (p[0] < lo[0] or p[1] < lo[1] or p[2] < lo[2] or p[0] > hi[0]
                                       or p[1] > hi[1] or p[2] > hi[2]):
                        dp, dacc, sr = group_hand_contact(
                            p, sr, scene, lane, lanes, base, scene_hand_start, scene_hand_count, hand_capsule_start,
                            hand_capsule_count, hand_smooth, hand_thickness, hand_lo, hand_hi, capsule_now,
                        )
                        p = p + dp
                        ac = ac + dacc
                    if mesh != wp.uint64(0) and wp.length(p - mesh_rest[vi]) > mesh_clearance[vi]:
                        p, ac, sr = contact_mesh(p, ac, sr, mesh, mesh_thickness, mesh_max_dist)
                if active and lane == 0:
                    out[vi] = p
                parity = 1 - parity
                if it < iterations - 1 or record != 0:
                    arrivals += blocks
                    grid_barrier(sync, arrivals)
                if record != 0:
                    r = float(0.0)
                    for ce in range(tid, element_count, threads):
                        ee = elem_idx[ce]
                        l0 = elem_rest[ce][0]
                        if l0 > 0.0:
                            y1 = q[ee[0]]
                            y2 = q[ee[1]]
                            if parity == 1:
                                y1 = q_alt[ee[0]]
                                y2 = q_alt[ee[1]]
                            r = wp.max(r, wp.abs(wp.length(y1 - y2) - l0) / l0)
                    wp.atomic_max(residual_out, sub * iterations + it, r)
                    if it == iterations - 1:
                        arrivals += blocks
                        grid_barrier(sync, arrivals)
            # friction and velocity; the next substep's predict starts from p (no store needed:
            # predict stores its result before the barrier every other group waits at)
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

    suffix = f"_s{SLOTS}" + (f"_r{int(max_registers)}" if max_registers else "")
    options = {"name": "solve_frame_resident" + suffix, "module": "unique", "enable_backward": False}
    if max_registers:
        options["cuda_max_registers"] = int(max_registers)
    return wp.kernel(solve_frame_resident, **options)


_KERNELS = {}


def resident_kernel(slots: int, max_registers=None):
    """The register-resident frame kernel for ``slots`` (1..:data:`MAX_SLOTS`) incidences per lane,
    compiled with at most ``max_registers`` registers per thread (its own module, compiled when first used)."""
    if not 1 <= int(slots) <= MAX_SLOTS:
        raise ValueError(f"resident kernel: slots must be in [1, {MAX_SLOTS}], got {slots!r}")
    key = (int(slots), None if max_registers is None else int(max_registers))
    if key not in _KERNELS:
        _KERNELS[key] = _make_resident_kernel(*key)
    return _KERNELS[key]
