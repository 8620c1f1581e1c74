"""CUDA Gauss-Seidel: one thread block per scene runs a whole frame (Sec. 4.3), barriers between passes.

The launch-per-colour path costs substeps x iterations x colours dependent launches per frame
(~2,500 for a 5k head), which bounds one head's frame rate by launch latency. Here one
block of ``block_dim`` threads owns one scene: it walks the same colours in the same order as
:mod:`decafsim.kernels.xpbd_sequential` (threads stride over a colour's elements, which share
no vertex) with a block barrier (``__syncthreads``) after every colour and pass, so the
result equals the CPU sequential path. One launch per frame; forward only; CUDA only. The hand
contact runs only for vertices inside a capsule's cull sphere, as in the sequential kernel (an
exact test). On an H200, before this cull, the per-vertex passes (tracking + contact) added half
the element passes' time (32.9 vs 21.5 ms per frame for one head); every vertex inside the hand's
box then evaluated all capsules, which is what the cull removes (not yet re-timed on a GPU).
"""

import warp as wp

from decafsim.kernels.xpbd_contact import SOURCE_NONE, hand_cull_spheres
from decafsim.kernels.xpbd_integrate import finish_vertex, predict_vertex
from decafsim.kernels.xpbd_solve import element_correction, vertex_correction

wp.set_module_options({"enable_backward": False})


@wp.func_native("#if defined(__CUDA_ARCH__)\n__syncthreads();\n#endif\n")
def block_sync():
    """Barrier of the thread block (a no-op on CPU, where only block_dim = 1 is valid)."""
    ...


def _solve_scene_block(
    # Model:
    block_dim: int,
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
    colour_count: int,
    scene_count: int,
    seg_start: wp.array[wp.int32],
    elem_idx: wp.array[wp.vec4i],
    elem_rest: wp.array[wp.vec2],
    elem_compliance: wp.array[wp.vec2],
    scene_vertex_start: wp.array[wp.int32],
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
    acc: wp.array[float],
    src: wp.array[wp.int32],
    lam_track: wp.array[float],
    residual_out: wp.array[float],
    cull_sphere: wp.array[wp.vec4],
):
    """One whole frame of one scene per thread block (Eq. 17-20), in place, barriers between passes."""
    tid = wp.tid()
    b = tid / block_dim
    lane = tid - b * block_dim
    v0 = scene_vertex_start[b]
    v1 = scene_vertex_start[b + 1]
    for sub in range(substeps):
        s0 = float(sub) / float(substeps)
        s = float(sub + 1) / float(substeps)
        for i in range(v0 + lane, v1, block_dim):
            x = q[i]
            x_prev[i] = x
            q[i] = predict_vertex(i, x, qd[i], inv_mass, pinned, gravity, h, s, pin_target0, pin_target1)
            acc[i] = 0.0
            src[i] = SOURCE_NONE
            lam_track[i] = 0.0
        for k in range(colour_count):
            for c in range(seg_start[k * scene_count + b] + lane, seg_start[k * scene_count + b + 1], block_dim):
                lam[c] = wp.vec2(0.0, 0.0)
        for hk in range(lane, scene_hand_count[b], block_dim):
            hand_cull_spheres(scene_hand_start[b] + hk, hand_capsule_start, hand_capsule_count, hand_smooth, hand_thickness,
                              a0, b0, a1, b1, r0, r1, s, cull_sphere)
        block_sync()
        for it in range(iterations):
            for k in range(colour_count):
                for c in range(seg_start[k * scene_count + b] + lane, seg_start[k * scene_count + b + 1], block_dim):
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
                    q[i1] = q[i1] + d1
                    q[i2] = q[i2] + d2
                    if e[2] >= 0:
                        q[i3] = q[i3] + d3
                        q[i4] = q[i4] + d4
                    lam[c] = lam[c] + dl
                block_sync()
            for i in range(v0 + lane, v1, block_dim):
                # tracking, hand (culled by the capsule spheres: exact), mesh: as the per-colour path
                p, ac, sr, lt = vertex_correction(
                    i, q[i], acc[i], src[i], lam_track[i],
                    inv_mass, vertex_scene, track_compliance, scene_hand_start, scene_hand_count, hand_capsule_start,
                    hand_capsule_count, hand_smooth, hand_thickness, mesh, mesh_thickness, mesh_max_dist, mesh_rest,
                    mesh_clearance, inv_h2, s, 1, cull_sphere, track_weight, track_target, hand_lo, hand_hi, a0, b0, a1, b1, r0, r1,
                )
                q[i] = p
                acc[i] = ac
                src[i] = sr
                lam_track[i] = lt
            block_sync()
            if record != 0:
                r = float(0.0)
                for k in range(colour_count):
                    for c in range(seg_start[k * scene_count + b] + lane, seg_start[k * scene_count + b + 1], block_dim):
                        e = elem_idx[c]
                        l0 = elem_rest[c][0]
                        if l0 > 0.0:
                            r = wp.max(r, wp.abs(wp.length(q[e[0]] - q[e[1]]) - l0) / l0)
                wp.atomic_max(residual_out, sub * iterations + it, r)
                block_sync()
        for i in range(v0 + lane, v1, block_dim):
            x = x_prev[i]
            ac = acc[i]
            p = q[i]
            if ac > 0.0:
                p = finish_vertex(
                    i, x, p, ac, src[i], hand_capsule_start, hand_capsule_count, hand_smooth, hand_mu_static,
                    hand_mu_kinetic, mesh, mesh_thickness, mesh_max_dist, mesh_mu_static, mesh_mu_kinetic, a0, b0, a1, b1, r0, r1,
                    s0, s,
                )
            q[i] = p
            qd[i] = (p - x) * (damping_factor / h)
            if ac > 0.0:
                contact[i] = 1.0


solve_scene_block = wp.kernel(_solve_scene_block, name="solve_scene_block")
_CAPPED = {}


def solve_scene_block_capped(max_registers: int):
    """:data:`solve_scene_block` compiled with at most ``max_registers`` registers per thread.

    CUDA ``__maxnreg__``: the compiler spills what does not fit (to L1-cached local memory),
    and more blocks (scenes) are resident per SM: uncapped the kernel takes 119 registers, so 2
    blocks of 256 threads fit an SM's 65,536; at 64, 4 blocks (benchmarks/gpu/kernel_registers.py).
    Same code, same result; each cap is its own small module, compiled when first used. On an
    H200 at 1,024 heads a cap of 64 was 13-19 % slower than none: the spills cost more.
    """
    n = int(max_registers)
    if n not in _CAPPED:
        _CAPPED[n] = wp.kernel(_solve_scene_block, name=f"solve_scene_block_r{n}", cuda_max_registers=n,
                               module="unique", enable_backward=False)
    return _CAPPED[n]
