"""A software grid barrier for the persistent frame kernel (:mod:`~decafsim.kernels.xpbd_gather_shared`).

CUDA has no barrier across the blocks of an ordinary launch; these kernels launch at most as many
blocks as are resident at once (:func:`decafsim.solvers.xpbd.launch.persistent_layout`) and count arrivals in
``sync[0]``. Measured on an H100 (``benchmarks/gpu/barrier_probe.py``, ``barrier_probe_h100.json``): 0.9 us
for one block, 1.3 us for 132 blocks of 256 threads, 1.7 us with one dependent load per thread
after each barrier. The fences make every block's stores before the barrier visible to every
block after it (and invalidate L1: loads after a barrier go to L2).

If a block waits longer than ~1 s (blocks not co-resident), it sets ``sync[1] = 1`` and goes
on, and the acquire / release barrier's later waits of that launch fall through once they see the flag; the solver
turns that flag into a SolverError instead of hanging the GPU.
"""

import warp as wp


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


ACQUIRE_WAIT = """    long long spins = 0;
    int seen;
    while (true) {  // the acquiring load orders this block's later loads after every block's release
        asm volatile("ld.acquire.gpu.global.s32 %0, [%1];" : "=r"(seen) : "l"(s) : "memory");
        if (seen >= target) break;
        if (++spins > 256) {
            __nanosleep(64);
            if (((volatile int*)s)[1]) break;  // an earlier barrier of this launch timed out: do not wait again
        }
        if (spins > 20000000LL) { atomicExch(&s[1], 1); break; }
    }
"""
"""Thread 0 of a block waits until the counter ``s[0]`` (``int* s``) reaches ``target``, acquiring what the arriving
blocks released; after ~1 s it sets ``s[1] = 1`` and goes on, and a later wait that sees the flag falls through (CUDA
source, shared with kernels/static_types.py's scene barrier)."""


@wp.func_native("""
#if defined(__CUDA_ARCH__)
__syncthreads();
if (threadIdx.x == 0) {
    int* s = sync.data;
    asm volatile("red.release.gpu.global.add.s32 [%0], 1;" :: "l"(s) : "memory");
""" + ACQUIRE_WAIT + """}
__syncthreads();
#endif
return 0;
""")
def grid_barrier_acq_rel(sync: wp.array[wp.int32], target: int) -> int:
    """:func:`grid_barrier` with a releasing add and acquiring loads (PTX ``red.release.gpu``,
    ``ld.acquire.gpu``) instead of two sequentially consistent fences (``__threadfence``); measured
    beside it by ``benchmarks/gpu/barrier_probe.py`` and in the surface's shared kernel, whose grid-barrier
    form and the volumetric persistent kernel (kernels/xpbd_tet_persistent.py) use it."""
    ...

