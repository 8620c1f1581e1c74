"""Persistent Jacobi frame: one launch runs every substep and iteration (Sec. 4.3, Eq. 17-20).

The Jacobi fast path launches ~2 kernels per iteration (elements, then vertices), ~230 per
frame, so one head on a GPU is bound by launch latency rather than by work. Here a grid of
``blocks`` co-resident thread blocks (at most one per SM) walks the same passes in the same
order and meets at a software grid barrier between dependent passes: 2 per iteration.

Phases of substep ``sub`` (``i`` over vertices and ``c`` over elements, grid-strided; a thread
owns the same vertices in every vertex phase, so vertex phases that follow each other need
no barrier):

    (from the second substep on, with hands: barrier, as the capsules below overwrite those the last
    vertex phase read)
    predict (i), clear multipliers (c), capsule cull spheres (hands) | barrier
    per iteration: elements, atomic deltas (c)              | barrier
                   apply delta / count + tracking + contact (i) | barrier (not after the last)
    friction and velocity (i)

On CPU the kernel runs with one thread (``threads == 1``, the barrier is a no-op), in the
order of the launch-per-pass Jacobi path, which it equals bitwise (tested). Forward only.

The barrier needs every block resident at once: the solver launches at most one block per
SM. The per-vertex pass is :func:`~decafsim.kernels.xpbd_solve.vertex_correction` with the hand
contact only for vertices inside a capsule's cull sphere (an exact test). On an H200, before
this cull, the per-vertex passes with tracking and contact made a frame 3.20 instead of 0.90 ms; every vertex inside the hand's box then evaluated all capsules,
which is what the cull removes (not yet re-timed on a GPU).

If a block waits longer than ~1 s (blocks not co-resident), it sets ``sync[1] = 1`` and
goes on; the solver turns that flag into a SolverError instead of hanging the GPU.
"""

import warp as wp

from decafsim.kernels.xpbd_contact import SOURCE_NONE, hand_capsules_now
from decafsim.kernels.xpbd_integrate import finish_vertex, predict_vertex
from decafsim.kernels.xpbd_solve import element_correction, vertex_correction

wp.set_module_options({"enable_backward": False})


@wp.func_native("""
#if defined(__CUDA_ARCH__)
__syncthreads();
if (threadIdx.x == 0) {
    __threadfence();
    atomicAdd(&sync.data[0], 1);
    volatile int* arrived = (volatile int*)sync.data;
    long long spins = 0;
    while (arrived[0] < target) {  // spin on L2; back off only after a while (a short wait costs no sleep quantum)
        if (++spins > 256) __nanosleep(64);
        if (spins > 20000000LL) { atomicExch(&sync.data[1], 1); break; }
    }
    __threadfence();
}
__syncthreads();
#endif
return 0;
""")
def grid_barrier(sync: wp.array[wp.int32], target: int) -> int:
    """Wait until ``sync[0]`` (arrivals, one per block) reaches ``target``; a no-op on CPU."""
    ...


@wp.kernel
def solve_frame_jacobi(
    # Model:
    threads: int,
    blocks: int,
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
    # State out (in place):
    q: wp.array[wp.vec3],
    qd: wp.array[wp.vec3],
    contact: wp.array[float],
    x_prev: wp.array[wp.vec3],
    lam: wp.array[wp.vec2],
    delta: wp.array[wp.vec3],
    acc: wp.array[float],
    src: wp.array[wp.int32],
    lam_track: wp.array[float],
    residual_out: wp.array[float],
    capsule_now: wp.array[wp.vec4],
    sync: wp.array[wp.int32],
):
    """One whole frame of every scene, Jacobi with averaging (Eq. 17-20), in place, grid barriers between passes."""
    tid = wp.tid()
    arrivals = int(0)
    for sub in range(substeps):
        s0 = float(sub) / float(substeps)
        s = float(sub + 1) / float(substeps)
        if sub > 0 and hand_count > 0 and record == 0:
            # the last vertex phase read capsule_now and ended without a barrier: wait for every block
            # before this substep's capsules overwrite it
            arrivals += blocks
            grid_barrier(sync, arrivals)
        for i in range(tid, vertex_count, threads):
            x = q[i]
            x_prev[i] = x
            q[i] = predict_vertex(i, x, qd[i], inv_mass, pinned, gravity, h, s, pin_target0, pin_target1)
            acc[i] = 0.0
            src[i] = SOURCE_NONE
            lam_track[i] = 0.0
            if sub == 0:
                delta[i] = wp.vec3(0.0, 0.0, 0.0)
        for c in range(tid, element_count, threads):
            lam[c] = wp.vec2(0.0, 0.0)
        for hh in range(tid, hand_count, threads):
            hand_capsules_now(hh, 0, hand_capsule_start, hand_capsule_count, hand_smooth, hand_thickness,
                              a0, b0, a1, b1, r0, r1, s, capsule_now)
        arrivals += blocks
        grid_barrier(sync, arrivals)
        for it in range(iterations):
            for c in range(tid, element_count, threads):
                e = elem_idx[c]
                i1 = e[0]
                i2 = e[1]
                i3 = wp.max(e[2], 0)
                i4 = wp.max(e[3], 0)
                d1, d2, d3, d4, dl = element_correction(
                    e, q[i1], q[i2], q[i3], q[i4],
                    inv_mass[i1], inv_mass[i2], inv_mass[i3], inv_mass[i4],
                    elem_rest[c], elem_compliance[c] * inv_h2, lam[c],
                )
                wp.atomic_add(delta, i1, d1)
                wp.atomic_add(delta, i2, d2)
                if e[2] >= 0:
                    wp.atomic_add(delta, i3, d3)
                    wp.atomic_add(delta, i4, d4)
                lam[c] = lam[c] + dl
            arrivals += blocks
            grid_barrier(sync, arrivals)
            for i in range(tid, vertex_count, threads):
                # tracking, hand (culled by the capsule spheres: exact), mesh: as the launch-per-pass Jacobi
                p0 = q[i] + delta[i] * inv_count[i]
                delta[i] = wp.vec3(0.0, 0.0, 0.0)
                p, ac, sr, lt = vertex_correction(
                    i, p0, acc[i], src[i], lam_track[i],
                    inv_mass, vertex_scene, track_compliance, scene_hand_start, scene_hand_count, hand_capsule_start,
                    hand_capsule_count, hand_smooth, hand_thickness, mesh, mesh_thickness, mesh_max_dist, mesh_rest,
                    mesh_clearance, inv_h2, s, 1, capsule_now, track_weight, track_target, hand_lo, hand_hi, a0, b0, a1, b1, r0, r1,
                )
                q[i] = p
                acc[i] = ac
                src[i] = sr
                lam_track[i] = lt
            if it < iterations - 1 or record != 0:
                arrivals += blocks
                grid_barrier(sync, arrivals)
            if record != 0:
                r = float(0.0)
                for c in range(tid, element_count, threads):
                    e = elem_idx[c]
                    l0 = elem_rest[c][0]
                    if l0 > 0.0:
                        r = wp.max(r, wp.abs(wp.length(q[e[0]] - q[e[1]]) - l0) / l0)
                wp.atomic_max(residual_out, sub * iterations + it, r)
                if it == iterations - 1:
                    arrivals += blocks
                    grid_barrier(sync, arrivals)
        for i in range(tid, vertex_count, threads):
            x = x_prev[i]
            ac = acc[i]
            p = finish_vertex(
                i, x, q[i], ac, src[i], hand_capsule_start, hand_capsule_count, hand_smooth, hand_mu_static,
                hand_mu_kinetic, mesh, mesh_thickness, mesh_max_dist, mesh_mu_static, mesh_mu_kinetic, a0, b0, a1, b1, r0, r1,
                s0, s,
            )
            q[i] = p
            qd[i] = (p - x) * (damping_factor / h)
            if ac > 0.0:
                contact[i] = 1.0
