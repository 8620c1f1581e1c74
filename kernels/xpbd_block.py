"""CUDA Gauss-Seidel: one thread block per scene runs a whole frame (Sec. 4.3), barriers between passes.

The launch-per-colour path costs substeps x iterations x colours dependent launches per frame
(~2,500 for a 5k head), which bounds one head's frame rate by launch latency. Here one
block of ``block_dim`` threads owns one scene: it walks the same colours in the same order as
:mod:`decafsim.kernels.xpbd_sequential` (threads stride over a colour's elements, which share
no vertex) with a block barrier (``__syncthreads``) after every colour and pass, so the
result equals the CPU sequential path. One launch per frame; forward only; CUDA only (on CPU one
thread per block, for tests).

With ``shared_capacity`` > 0 the block keeps its scene's positions in shared memory for the whole
frame (a vec3 per vertex, :func:`block_kernel`; the inverse masses stay in global memory): the element
passes' gathers and scatters then cost shared-memory latency instead of L2 / DRAM latency (H100,
1,024 heads: 221.7 -> 91.5 ms per frame with 3 blocks per SM). Same operations in the same order,
so the same result bitwise. The hand contact runs only for vertices inside a capsule's cull
sphere, as in the sequential kernel (an exact test), with this substep's packed capsules.

Every scene of a model is a replica of one scene, so all blocks read the same element list (scene-local
vertex indices and rest values, ``Model.scene_elem_idx`` / ``scene_elem_rest``: ~360 KB for a 5k head,
resident in L2) and only each scene's compliance and multipliers stream (24 of the 48 B per element
and iteration). The model's colours are balanced for 256 threads (``decafsim.sim.scene.COLOUR_LANES``):
fewer rounds of a block's threads per colour. Both together: 92.4 -> 76.8 ms per frame for 1,024
heads on an H100 (3.5x Newton's XPBD in the same call; benchmarks/README.md).
"""

import warp as wp

from decafsim.kernels.xpbd_contact import SOURCE_NONE, hand_capsules_now
from decafsim.kernels.xpbd_element import element_correction, element_force, element_stiffness_diag
from decafsim.kernels.xpbd_integrate import finish_vertex, predict_vertex
from decafsim.kernels.xpbd_planes import contact_plane, hand_plane_sums
from decafsim.kernels.xpbd_solve import vertex_correction
from decafsim.kernels.xpbd_warm import warm_scale_of, warm_start_move

wp.set_module_options({"enable_backward": False})


@wp.func_native("#if defined(__CUDA_ARCH__)\n__syncthreads();\n#endif\n")
def block_sync():
    """Barrier of the thread block (a no-op on CPU, where only block_dim = 1 is valid)."""
    ...


def _vertex_access(shared: bool, capacity: int):
    """Loads and stores of a scene's positions [m] and inverse masses [1/kg] by scene-local vertex index j
    (global index v0 + j): from the global arrays, or (``shared``) positions from the block's shared tile of
    ``capacity`` vec3 entries at j (12 B per vertex; masses always from the global array)."""
    dtype = wp.vec3
    tile_type = wp.tile(dtype=dtype, shape=(capacity,), storage="shared")

    # element access without the barrier that Warp's tile element assignment adds (the passes below
    # write from divergent loops and place their own barriers)
    @wp.func_native("auto& e = t.data.ptr[i];\ne[0] = v[0];\ne[1] = v[1];\ne[2] = v[2];\n")
    def sh_store_xyz(t: tile_type, i: int, v: wp.vec3): ...

    @wp.func_native("return t.data.ptr[i];\n")
    def sh_load(t: tile_type, i: int) -> dtype: ...

    @wp.func
    def vload(q: wp.array[wp.vec3], sh: tile_type, j: int, v0: int):
        if wp.static(shared):
            return sh_load(sh, j)
        return q[v0 + j]

    @wp.func
    def wload(inv_mass: wp.array[float], sh: tile_type, j: int, v0: int):
        return inv_mass[v0 + j]

    @wp.func
    def vstore(q: wp.array[wp.vec3], sh: tile_type, j: int, v0: int, p: wp.vec3):
        if wp.static(shared):
            sh_store_xyz(sh, j, p)
        else:
            q[v0 + j] = p

    @wp.func
    def vfill(q: wp.array[wp.vec3], inv_mass: wp.array[float], sh: tile_type, j: int, v0: int):
        """Copy vertex v0 + j into the shared tile (frame start)."""
        sh_store_xyz(sh, j, q[v0 + j])

    return vfill, vload, wload, vstore


def _make_block_kernel(shared_capacity: int, max_registers, module, fast_math: bool = False, warm_start: bool = False):
    """Build one variant of the block kernel (see :func:`block_kernel`); the body is the same for all."""
    SHARED = shared_capacity > 0
    WARM = bool(warm_start)
    CAPACITY = max(int(shared_capacity), 1)
    vfill, vload, wload, vstore = _vertex_access(SHARED, CAPACITY)
    TILE_DTYPE = wp.vec3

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
        colour_start: wp.array[wp.int32],
        scene_elem_idx: wp.array[wp.vec4i],
        scene_elem_rest: wp.array[wp.vec2],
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
        capsule_now: wp.array[wp.vec4],
        plane: wp.array[wp.vec4],
        plane_mode: wp.array[wp.int32],
        warm_move: wp.array[wp.vec3],
        warm_scale: wp.array[float],
        warm_held: wp.array[float],
    ):
        """One whole frame of one scene per thread block (Eq. 17-20), in place, barriers between passes.

        Built with ``warm_start``: the multipliers are kept and each substep starts with their forces' move and a
        contact pass, the same steps in the same order as the sequential kernel's ``warm`` (kernels/xpbd_warm.py);
        ``warm_move``, ``warm_scale``, ``warm_held`` [N] are its scratch (unused otherwise)."""
        tid = wp.tid()
        b = tid / block_dim
        lane = tid - b * block_dim
        v0 = scene_vertex_start[b]
        v1 = scene_vertex_start[b + 1]
        sh = wp.tile_zeros(shape=CAPACITY, dtype=TILE_DTYPE, storage="shared")
        if wp.static(SHARED):
            for j in range(lane, v1 - v0, block_dim):
                vfill(q, inv_mass, sh, j, v0)
            block_sync()
        if wp.static(WARM):  # each vertex's scale of the warm start's move, from the frame's start positions
            for i in range(v0 + lane, v1, block_dim):
                warm_scale[i] = warm_scale_of(track_weight[i], track_compliance[i], inv_h2, warm_gain)
            block_sync()
            for k in range(colour_count):
                t0 = colour_start[k]
                n = colour_start[k + 1] - t0
                dc = t0 * (scene_count - 1) + b * n
                for t in range(t0 + lane, t0 + n, block_dim):
                    e = scene_elem_idx[t]
                    g = element_stiffness_diag(e, vload(q, sh, e[0], v0), vload(q, sh, e[1], v0),
                                               vload(q, sh, wp.max(e[2], 0), v0), vload(q, sh, wp.max(e[3], 0), v0),
                                               elem_compliance[t + dc] * inv_h2)
                    warm_scale[v0 + e[0]] = warm_scale[v0 + e[0]] + g[0]
                    warm_scale[v0 + e[1]] = warm_scale[v0 + e[1]] + g[1]
                    if e[2] >= 0:
                        warm_scale[v0 + e[2]] = warm_scale[v0 + e[2]] + g[2]
                        warm_scale[v0 + e[3]] = warm_scale[v0 + e[3]] + g[3]
                block_sync()
            for i in range(v0 + lane, v1, block_dim):
                warm_scale[i] = 1.0 / (1.0 + inv_mass[i] * warm_scale[i] / warm_gain)
            block_sync()
        for sub in range(substeps):
            s0 = float(sub) / float(substeps)
            s = float(sub + 1) / float(substeps)
            for i in range(v0 + lane, v1, block_dim):
                x = vload(q, sh, i - v0, v0)
                x_prev[i] = x
                vstore(q, sh, i - v0, v0, predict_vertex(i, x, qd[i], inv_mass, pinned, gravity, h, s, pin_target0, pin_target1))
                acc[i] = 0.0
                src[i] = SOURCE_NONE
                if not wp.static(WARM):
                    lam_track[i] = 0.0
            if not wp.static(WARM):  # the multipliers restart every substep
                for k in range(colour_count):
                    t0 = colour_start[k]
                    n = colour_start[k + 1] - t0
                    c0 = t0 * scene_count + b * n
                    for c in range(c0 + lane, c0 + n, block_dim):
                        lam[c] = wp.vec2(0.0, 0.0)
            for hk in range(lane, scene_hand_count[b], block_dim):
                hand_capsules_now(scene_hand_start[b] + hk, 0, hand_capsule_start, hand_capsule_count, hand_smooth, hand_thickness,
                                  a0, b0, a1, b1, r0, r1, s, capsule_now)
            block_sync()
            for i in range(v0 + lane, v1, block_dim):  # the substep's contact planes (kernels/xpbd_planes.py)
                p0 = vload(q, sh, i - v0, v0)
                ps, n, md = hand_plane_sums(p0, b, 0, 1, 0, scene_hand_start, scene_hand_count, hand_capsule_start,
                                            hand_capsule_count, hand_smooth, hand_thickness, hand_lo, hand_hi, capsule_now)
                pl, mode = contact_plane(p0, inv_mass[i], ps, n, md)
                plane[i] = pl
                plane_mode[i] = mode
            if wp.static(WARM):  # the multipliers' forces at the substep's start, then one contact pass
                for i in range(v0 + lane, v1, block_dim):
                    warm_move[i] = wp.vec3(0.0, 0.0, 0.0)
                block_sync()
                for k in range(colour_count):
                    t0 = colour_start[k]
                    n = colour_start[k + 1] - t0
                    dc = t0 * (scene_count - 1) + b * n
                    for t in range(t0 + lane, t0 + n, block_dim):
                        e = scene_elem_idx[t]
                        i3 = wp.max(e[2], 0)
                        i4 = wp.max(e[3], 0)
                        f1, f2, f3, f4 = element_force(
                            e, x_prev[v0 + e[0]], x_prev[v0 + e[1]], x_prev[v0 + i3], x_prev[v0 + i4], inv_mass[v0 + e[0]],
                            inv_mass[v0 + e[1]], inv_mass[v0 + i3], inv_mass[v0 + i4], lam[t + dc])
                        warm_move[v0 + e[0]] = warm_move[v0 + e[0]] + f1
                        warm_move[v0 + e[1]] = warm_move[v0 + e[1]] + f2
                        if e[2] >= 0:
                            warm_move[v0 + e[2]] = warm_move[v0 + e[2]] + f3
                            warm_move[v0 + e[3]] = warm_move[v0 + e[3]] + f4
                    block_sync()
                for i in range(v0 + lane, v1, block_dim):
                    f, held = warm_start_move(warm_move[i], x_prev[i], inv_mass[i], track_weight[i], lam_track[i],
                                              track_target[i], warm_scale[i], plane[i], plane_mode[i], gravity, h)
                    warm_held[i] = held
                    p, ac, sr, _lt = vertex_correction(  # the contact pass: no tracking, the held push counted
                        i, vload(q, sh, i - v0, v0) + f, acc[i], src[i], lam_track[i], plane[i], plane_mode[i], 0, held,
                        inv_mass, vertex_scene, track_compliance, scene_hand_start, scene_hand_count, hand_capsule_start,
                        hand_capsule_count, hand_smooth, hand_thickness, mesh, mesh_thickness, mesh_max_dist, mesh_rest,
                        mesh_clearance, inv_h2, s, 1, capsule_now, track_weight, track_target, hand_lo, hand_hi, a0, b0,
                        a1, b1, r0, r1,
                    )
                    vstore(q, sh, i - v0, v0, p)
                    acc[i] = ac
                    src[i] = sr
                block_sync()
            for it in range(iterations):
                for k in range(colour_count):
                    t0 = colour_start[k]
                    n = colour_start[k + 1] - t0
                    dc = t0 * (scene_count - 1) + b * n  # element t of this scene is c = t + dc
                    for t in range(t0 + lane, t0 + n, block_dim):
                        c = t + dc
                        e = scene_elem_idx[t]
                        i1 = e[0]
                        i2 = e[1]
                        i3 = wp.max(e[2], 0)
                        i4 = wp.max(e[3], 0)
                        le = lam[c]  # one load: the compiler cannot tell the shared stores below from lam
                        d1, d2, d3, d4, dl = element_correction(
                            e, vload(q, sh, i1, v0), vload(q, sh, i2, v0), vload(q, sh, i3, v0), vload(q, sh, i4, v0),
                            wload(inv_mass, sh, i1, v0), wload(inv_mass, sh, i2, v0), wload(inv_mass, sh, i3, v0),
                            wload(inv_mass, sh, i4, v0),
                            scene_elem_rest[t], elem_compliance[c] * inv_h2, le,
                        )
                        vstore(q, sh, i1, v0, vload(q, sh, i1, v0) + d1)
                        vstore(q, sh, i2, v0, vload(q, sh, i2, v0) + d2)
                        if e[2] >= 0:
                            vstore(q, sh, i3, v0, vload(q, sh, i3, v0) + d3)
                            vstore(q, sh, i4, v0, vload(q, sh, i4, v0) + d4)
                        lam[c] = le + dl
                    block_sync()
                for i in range(v0 + lane, v1, block_dim):
                    # tracking, hand (culled by the capsule spheres: exact), mesh: as the per-colour path
                    p, ac, sr, lt = vertex_correction(
                        i, vload(q, sh, i - v0, v0), acc[i], src[i], lam_track[i], plane[i], plane_mode[i], 1, 0.0,
                        inv_mass, vertex_scene, track_compliance, scene_hand_start, scene_hand_count, hand_capsule_start,
                        hand_capsule_count, hand_smooth, hand_thickness, mesh, mesh_thickness, mesh_max_dist, mesh_rest,
                        mesh_clearance, inv_h2, s, 1, capsule_now, track_weight, track_target, hand_lo, hand_hi, a0, b0, a1, b1, r0, r1,
                    )
                    vstore(q, sh, i - v0, v0, p)
                    acc[i] = ac
                    src[i] = sr
                    lam_track[i] = lt
                block_sync()
                if record != 0:
                    r = float(0.0)
                    for t in range(lane, colour_start[colour_count], block_dim):
                        e = scene_elem_idx[t]
                        l0 = scene_elem_rest[t][0]
                        if l0 > 0.0:
                            r = wp.max(r, wp.abs(wp.length(vload(q, sh, e[0], v0) - vload(q, sh, e[1], v0)) - l0) / l0)
                    wp.atomic_max(residual_out, sub * iterations + it, r)
                    block_sync()
            for i in range(v0 + lane, v1, block_dim):
                x = x_prev[i]
                ac = acc[i]
                p = vload(q, sh, i - v0, v0)
                if ac > 0.0:
                    p = finish_vertex(
                        i, x, p, ac, src[i], hand_capsule_start, hand_capsule_count, hand_smooth, hand_mu_static,
                        hand_mu_kinetic, mesh, mesh_thickness, mesh_max_dist, mesh_mu_static, mesh_mu_kinetic, a0, b0, a1, b1, r0, r1,
                        s0, s,
                    )
                vstore(q, sh, i - v0, v0, p)
                qd[i] = (p - x) * (damping_factor / h)
                if ac > 0.0:
                    contact[i] = 1.0
        if wp.static(SHARED):
            block_sync()
            for i in range(v0 + lane, v1, block_dim):
                q[i] = vload(q, sh, i - v0, v0)

    suffix = ((f"_shared{shared_capacity}" if SHARED else "") + (f"_r{max_registers}" if max_registers else "")
              + ("_fastmath" if fast_math else "") + ("_warm" if WARM else ""))
    options = {"module": module, "enable_backward": False}
    if fast_math:  # a module option: the kernel's own module
        options["module"] = "unique"
        options["module_options"] = {"fast_math": True}
    if max_registers:
        options["cuda_max_registers"] = int(max_registers)
    return wp.kernel(_solve_scene_block, name="solve_scene_block" + suffix, **options)


solve_scene_block = _make_block_kernel(0, None, module=None)
_KERNELS = {(0, None, False, False): solve_scene_block}

SHARED_GRANULE = 512
"""Shared capacities are rounded up to a multiple of this many vertices (one compiled kernel each)."""


def shared_capacity_for(max_scene_vertices: int) -> int:
    """Vertices the shared tile holds for scenes of up to ``max_scene_vertices`` vertices."""
    return -(-max(int(max_scene_vertices), 1) // SHARED_GRANULE) * SHARED_GRANULE


def block_kernel(shared_capacity: int = 0, max_registers=None, fast_math: bool = False, warm_start: bool = False):
    """The block kernel: positions in global memory (``shared_capacity`` 0, :data:`solve_scene_block`)
    or in a shared tile of that many vertices (at least the largest scene's vertex count; see
    :func:`shared_capacity_for`) holding the positions (12 B per vertex), compiled with at most ``max_registers`` registers per thread (CUDA
    ``__maxnreg__``; None: the compiler's choice), with CUDA's fast math (``fast_math``: approximate division,
    square root and exponential, denormals flushed to zero; CUDA builds only, Warp's CPU builds ignore it).

    Resident blocks (scenes) per SM are bounded by registers (65,536 per SM: the kernel's ~120 per
    thread allow 2 blocks of 256 threads, a cap of 80 allows 3) and by shared memory (228 KB per
    H100 SM: 2 tiles of 80 KB, 3 of 60 KB); capped kernels spill what does not fit to L1-cached
    local memory (benchmarks/gpu/kernel_registers.py). Every variant is the same code with the same
    result; each is its own small module, compiled when first used.
    """
    key = (int(shared_capacity), None if max_registers is None else int(max_registers), bool(fast_math), bool(warm_start))
    if key not in _KERNELS:
        _KERNELS[key] = _make_block_kernel(key[0], key[1], module="unique", fast_math=key[2], warm_start=key[3])
    return _KERNELS[key]
