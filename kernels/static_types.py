"""What the quasi-static solve kernels share (``decafsim.solvers.static``): the model, control and scratch arrays
as Warp structs, the scene reductions and barriers, and the map from a scene's local elements to the model's.

Both solve kernels (kernels/static_newton.py, kernels/static_vbd.py) run one scene per thread group: on the CPU
a group is one thread (the scene's loops are then plain serial loops, one launch per solve); on CUDA it is
``StaticWork.group`` blocks of ``block_dim`` threads (one block for batches; several for a few scenes, which then
spread over several SMs), whose threads stride over the scene's vertices and elements with a scene barrier
(:func:`scene_sync`) between passes. The scalars of the iteration (dot products, step norms) are scene reductions
(:func:`scene_reduce`) every thread of the group receives, summed in a fixed order (deterministic, and the same
value in every block), so the group's control flow stays uniform.
"""

import warp as wp

from decafsim.kernels.grid_barrier import ACQUIRE_WAIT

wp.set_module_options({"enable_backward": False})

STAT_ITERATIONS = wp.constant(0)
STAT_INNER = wp.constant(1)
STAT_OUTER = wp.constant(2)
STAT_STEP = wp.constant(3)
STAT_VIOLATION = wp.constant(4)
STAT_GRADIENT = wp.constant(5)
STAT_CONVERGED = wp.constant(6)
STAT_COUNT = 7
"""Columns of ``StaticWork.stat``: Newton iterations (VBD: sweeps), inner iterations (conjugate gradients), AL
stages, last step [m], deepest penetration [m], max |gradient| [N], converged (1.0 / 0.0)."""

BAD_STATE = wp.constant(0)
BAD_PIN = wp.constant(1)
BAD_TRACK_TARGET = wp.constant(2)
BAD_TRACK_WEIGHT = wp.constant(3)
BAD_HAND = wp.constant(4)
BAD_STIFFNESS = wp.constant(5)
BAD_RESULT = wp.constant(6)
BAD_KINDS = 7
"""Kinds of bad input or result flagged in ``StaticWork.bad`` (bit k of column 0; column 1 + k: first index)."""

__all__ = ["StaticModel", "StaticControl", "StaticWork", "scene_sync", "scene_reduce", "scene_sum", "elem_global"]


@wp.struct
class StaticModel:
    """The model's arrays the solve reads (decafsim.sim.scene.Model) and the scene topology of
    decafsim.solvers.static.layout (scene-local: every scene's topology is a replica of scene 0's; rest values,
    stiffness and masses are each scene's own, read through :func:`elem_global` from the model's arrays, so
    ``set_scene_rest`` and stiffness changes reach the solve)."""

    scene_vertex_count: int
    scene_element_count: int
    hands_per_scene: int
    gravity: wp.vec3
    rest: wp.array[wp.vec3]
    elem_idx: wp.array[wp.vec4i]
    elem_rest: wp.array[wp.vec2]
    elem_scene: wp.array[wp.int32]
    elem_log_alpha: wp.array[wp.vec4]
    vertex_stiffness: wp.array[float]
    stiffness_scale: wp.array[float]
    inv_mass: wp.array[float]
    pinned: wp.array[wp.int32]
    track_compliance: wp.array[float]
    elem_v: wp.array[wp.vec4i]
    elem_base: wp.array[wp.int32]
    elem_stride: wp.array[wp.int32]
    inc_start: wp.array[wp.int32]
    inc_code: wp.array[wp.int32]
    vcolour_start: wp.array[wp.int32]
    vcolour_vertex: wp.array[wp.int32]
    scene_hand_start: wp.array[wp.int32]
    scene_hand_count: wp.array[wp.int32]
    hand_capsule_start: wp.array[wp.int32]
    hand_capsule_count: wp.array[wp.int32]
    hand_smooth: wp.array[float]
    hand_thickness: wp.array[float]
    has_mesh: int
    mesh: wp.uint64
    mesh_thickness: float
    mesh_max_dist: float
    mesh_rest: wp.array[wp.vec3]
    mesh_clearance: wp.array[float]
    friction: int
    friction_slip: float
    hand_mu: wp.array[float]


@wp.struct
class StaticControl:
    """The Control's arrays (decafsim.sim.control.Control): hand capsules at frame start / end, pin and tracking
    targets; and the implicit step's inertia (decafsim.solvers.implicit): ``inertia`` 1 / h^2 [1/s^2] (0: the
    quasi-static solve, ``inertia_target`` then unread) and the predicted positions x~ = x_n + h v_n [m, N]."""

    a0: wp.array[wp.vec3]
    b0: wp.array[wp.vec3]
    a1: wp.array[wp.vec3]
    b1: wp.array[wp.vec3]
    r0: wp.array[wp.vec2]
    r1: wp.array[wp.vec2]
    pin_target0: wp.array[wp.vec3]
    pin_target1: wp.array[wp.vec3]
    track_target: wp.array[wp.vec3]
    track_weight: wp.array[float]
    inertia: float
    inertia_target: wp.array[wp.vec3]


@wp.struct
class StaticWork:
    """Scratch of the solve, allocated once by the solver. Per vertex [N]: x_base (line-search start), d (step), r, z,
    p, ap (conjugate gradients), grad [N], v_hess (tracking + contact block), m_inv (block-Jacobi preconditioner),
    rho (contact penalty [N/m]), v_al (the vertex's augmented-Lagrangian energy [J]), lam (hand multipliers [N], N x
    hands_per_scene), lam_mesh; per element [M]: elem_k (k_s, k_b), elem_e64 (energy, float64, at the line search's
    start), elem_e64_trial (the same at its last trial point: the next assembly at that point copies it instead of
    evaluating it again), elem_k3 (PSD stretch block), elem_f / elem_u [4 M] (gradient, sqrt(k_b) grad theta per
    slot), elem_hv (Hessian-vector scratch); hand boxes and Lipschitz constants [hands], each vertex's last exact
    hand distance (x, g) [N x hands_per_scene] (kernels/static_vertex.py); the friction's lagged terms per contact [N
    x hands_per_scene]: fric_nl (normal, mu x normal force [N]) and fric_m (the hand surface's move over the load
    increment [m]); per scene [B]: ``stat`` [B, STAT_COUNT] (STAT_* columns) and ``bad`` [B, 1 + BAD_KINDS] (the
    input flags' bits, then the first flagged index of each kind); ``group``: CUDA blocks per scene; ``hand_lanes``:
    the lanes of a warp that evaluate one contact vertex's hand together in the Newton solve's vertex passes (a power
    of two <= 32; 1 on the CPU and in VBD: kernels/static_hand_lanes.py); ``sync`` [2 B]
    per scene its barrier's arrivals and a timeout flag (zeroed before each launch); ``red`` [B x 2 x group x 4] the
    blocks' partial reductions (two slots: :func:`scene_reduce`)."""

    x_base: wp.array[wp.vec3]
    x_prev: wp.array[wp.vec3]
    d: wp.array[wp.vec3]
    r: wp.array[wp.vec3]
    z: wp.array[wp.vec3]
    p: wp.array[wp.vec3]
    ap: wp.array[wp.vec3]
    grad: wp.array[wp.vec3]
    v_hess: wp.array[wp.mat33]
    m_inv: wp.array[wp.mat33]
    rho: wp.array[float]
    v_al: wp.array[float]
    lam: wp.array[float]
    lam_mesh: wp.array[float]
    elem_k: wp.array[wp.vec2]
    elem_e64: wp.array[wp.float64]
    elem_e64_trial: wp.array[wp.float64]
    elem_k3: wp.array[wp.mat33]
    elem_f: wp.array[wp.vec3]
    elem_u: wp.array[wp.vec3]
    elem_hv: wp.array[wp.vec4]
    hand_lo: wp.array[wp.vec3]
    hand_hi: wp.array[wp.vec3]
    hand_lip: wp.array[float]
    hand_ref: wp.array[wp.vec4]
    fric_nl: wp.array[wp.vec4]
    fric_m: wp.array[wp.vec3]
    stat: wp.array2d[float]
    trace: wp.array2d[float]
    bad: wp.array2d[wp.int32]
    group: int
    hand_lanes: int
    sync: wp.array[wp.int32]
    red: wp.array[wp.float64]


_ARRIVE_AND_WAIT = """
    int* s = sync.data + 2 * scene;
    int old;
    asm volatile("atom.add.release.gpu.s32 %0, [%1], 1;" : "=r"(old) : "l"(s) : "memory");
    const int target = (old / group + 1) * group;
""" + ACQUIRE_WAIT
"""Thread 0 of a block: arrive at scene ``scene``'s counter (releasing the block's stores) and wait until all
``group`` blocks have arrived (acquiring theirs): kernels/grid_barrier.py's acquire / release wait, on a counter
that needs no per-block state (the target is the next multiple of ``group`` above the arrival). A wait of
more than ~1 s (blocks not co-resident) sets ``sync[2 scene + 1]`` and goes on (``SolverStatic`` raises)."""


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    __syncthreads();
    if (group > 1) {
        if (threadIdx.x == 0) {""" + _ARRIVE_AND_WAIT + """        }
        __syncthreads();
    }
#endif
    return 0;
""")
def scene_barrier(sync: wp.array[wp.int32], scene: int, group: int) -> int:
    """Barrier of scene ``scene``'s ``group`` blocks (one block: ``__syncthreads``; a no-op on CPU, one thread)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    __shared__ double red_s[33];
    __shared__ float red_m[3][33];
    double a = total;
    float c1 = m1, c2 = m2, c3 = m3;
    for (int o = 16; o > 0; o >>= 1) {
        a += __shfl_down_sync(0xffffffff, a, o);
        c1 = fmaxf(c1, __shfl_down_sync(0xffffffff, c1, o));
        c2 = fmaxf(c2, __shfl_down_sync(0xffffffff, c2, o));
        c3 = fmaxf(c3, __shfl_down_sync(0xffffffff, c3, o));
    }
    const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5, warps = blockDim.x >> 5;
    __syncthreads();
    if (lane == 0) { red_s[warp] = a; red_m[0][warp] = c1; red_m[1][warp] = c2; red_m[2][warp] = c3; }
    __syncthreads();
    if (warp == 0) {
        a = lane < warps ? red_s[lane] : 0.0;
        c1 = lane < warps ? red_m[0][lane] : -INFINITY;
        c2 = lane < warps ? red_m[1][lane] : -INFINITY;
        c3 = lane < warps ? red_m[2][lane] : -INFINITY;
        for (int o = 16; o > 0; o >>= 1) {
            a += __shfl_down_sync(0xffffffff, a, o);
            c1 = fmaxf(c1, __shfl_down_sync(0xffffffff, c1, o));
            c2 = fmaxf(c2, __shfl_down_sync(0xffffffff, c2, o));
            c3 = fmaxf(c3, __shfl_down_sync(0xffffffff, c3, o));
        }
    }
    // the blocks' partials through slot k % 2 of the k-th reduction; warp 0 of every block sums them in the same
    // fixed order (lane j the blocks j, j + 32, ...; then a shuffle tree), so every block gets the same bits
    volatile double* slots = red.data + (size_t)(2 * scene) * group * 4;
    if (warp == 0 && group > 1) {
        int k = 0;
        if (lane == 0) k = ((volatile int*)sync.data)[2 * scene] / group;
        k = __shfl_sync(0xffffffff, k, 0);
        slots += (size_t)(k & 1) * group * 4;
        if (lane == 0) {
            volatile double* mine = slots + (size_t)(blockIdx.x % group) * 4;
            mine[0] = a; mine[1] = c1; mine[2] = c2; mine[3] = c3;
""" + _ARRIVE_AND_WAIT + """        }
        __syncwarp();
    }
    if (warp == 0) {
        if (group > 1) {
            a = 0.0; c1 = c2 = c3 = -INFINITY;
            for (int j = lane; j < group; j += 32) {
                a += slots[4 * j];
                c1 = fmaxf(c1, (float)slots[4 * j + 1]);
                c2 = fmaxf(c2, (float)slots[4 * j + 2]);
                c3 = fmaxf(c3, (float)slots[4 * j + 3]);
            }
            for (int o = 16; o > 0; o >>= 1) {
                a += __shfl_down_sync(0xffffffff, a, o);
                c1 = fmaxf(c1, __shfl_down_sync(0xffffffff, c1, o));
                c2 = fmaxf(c2, __shfl_down_sync(0xffffffff, c2, o));
                c3 = fmaxf(c3, __shfl_down_sync(0xffffffff, c3, o));
            }
        }
        if (lane == 0) { red_s[32] = a; red_m[0][32] = c1; red_m[1][32] = c2; red_m[2][32] = c3; }
    }
    __syncthreads();
    return wp::vec4d(red_s[32], (double)red_m[0][32], (double)red_m[1][32], (double)red_m[2][32]);
#else
    return wp::vec4d(total, (double)m1, (double)m2, (double)m3);
#endif
""")
def scene_reduce_native(total: wp.float64, m1: float, m2: float, m3: float, sync: wp.array[wp.int32],
                        red: wp.array[wp.float64], scene: int, group: int) -> wp.vec4d:
    """(sum of ``total``, max of ``m1``, ``m2``, ``m3``) over scene ``scene``'s ``group`` blocks, returned to every thread
    (a barrier). Slot k % 2 of the k-th barrier is safe to reuse: a block writes it again only after the next
    barrier, which every block reaches after reading it. CUDA blocks must be a multiple of 32 threads, all of which
    call it; NaN is dropped by fmaxf, so non-finite values are flagged separately. CPU: one thread, the inputs."""
    ...


@wp.func
def scene_sync(wk: StaticWork, b: int):
    """Barrier of scene ``b``'s thread group (:func:`scene_barrier`)."""
    scene_barrier(wk.sync, b, wk.group)


@wp.func
def scene_reduce(wk: StaticWork, b: int, s: wp.float64, m1: float, m2: float, m3: float):
    """(sum of ``s`` [float64], max of ``m1``, ``m2``, ``m3``) over scene ``b``'s thread group, one barrier."""
    r = scene_reduce_native(s, m1, m2, m3, wk.sync, wk.red, b, wk.group)
    return r[0], float(r[1]), float(r[2]), float(r[3])


@wp.func
def scene_sum(wk: StaticWork, b: int, s: wp.float64):
    """Sum of ``s`` over scene ``b``'s thread group (float64), every thread receives it."""
    return scene_reduce_native(s, 0.0, 0.0, 0.0, wk.sync, wk.red, b, wk.group)[0]


@wp.func(inline=True)
def elem_global(sm: StaticModel, e: int, b: int):
    """The model's index of scene ``b``'s local element ``e`` (Model: elements colour-major, then scene)."""
    return sm.elem_base[e] + b * sm.elem_stride[e]
