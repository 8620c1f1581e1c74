"""Positions exchanged between the blocks of a persistent kernel without a grid barrier: each float
travels with the version that wrote it (kernels/xpbd_gather_shared.py, ``dataflow``).

A grid barrier makes every block wait for the slowest one and costs a fence, an atomic and a poll per
iteration (~1 us on an H100, ``benchmarks/gpu/barrier_probe.py``). The shared kernel's blocks exchange
only positions, and a block reads only the vertices of its elements, which belong to itself or to its
neighbours. So each position is stored as three 64-bit words ``(float bits, version)``: a word is read
and written whole (the PTX memory model's single-copy atomicity holds for aligned accesses up to 64
bits; vector accesses are sets of such words), and a reader that finds a word's version older than the
one it needs reads it again. This is the status-and-value packing of decoupled look-back scans (Merrill
and Garland 2016), per value instead of per block.

``buf`` holds two versions of N vertices: version v of vertex i at words ``4 ((v & 1) N + i) + [0, 3)``
(32 bytes a vertex, one L2 sector). Two suffice: a block writes version v + 1 of its vertices only after
it has read version v of every vertex its elements touch, so every neighbour (which reads this block's
vertices exactly when this block reads some of its, the elements being shared) has written v, hence
finished reading v - 1, the version v + 1 overwrites. Versions are 32-bit counters that wrap; a reader
compares for equality and only v - 1 (two writes back) or v can be in the slot.

Who reads: one thread per halo vertex of a block (:func:`tagged_wait`, into the block's shared memory),
not every element thread: 24,000 threads each polling its element's four positions flooded L2 (0.51 ms
per frame against 0.43 with the grid barrier; the halo form 0.36-0.39, benchmarks/README.md).
"""

import warp as wp

__all__ = ["SPIN_LIMIT", "tagged_store", "tagged_load", "tagged_wait"]

SPIN_LIMIT = wp.constant(1 << 22)
"""Reads of a stale position (each an L2 round trip, ~0.3-0.5 us) before a reader gives up: it sets
``sync[1]`` (the solver raises SolverError, as for a grid barrier that timed out) and goes on."""


@wp.func_native("""
union { float f[3]; unsigned int u[3]; } x;
x.f[0] = p[0]; x.f[1] = p[1]; x.f[2] = p[2];
unsigned long long t = ((unsigned long long)(unsigned int)version) << 32;
unsigned long long a = t | x.u[0], b = t | x.u[1], c = t | x.u[2];
unsigned long long* w = (unsigned long long*)buf.data + 4 * ((long long)(version & 1) * n + i);
#if defined(__CUDA_ARCH__)
asm volatile("st.relaxed.gpu.global.v2.u64 [%0], {%1, %2};" :: "l"(w), "l"(a), "l"(b) : "memory");
asm volatile("st.relaxed.gpu.global.u64 [%0], %1;" :: "l"(w + 2), "l"(c) : "memory");
#else
w[0] = a; w[1] = b; w[2] = c;
#endif
""")
def tagged_store(buf: wp.array[wp.uint64], n: int, i: int, version: int, p: wp.vec3):
    """Store position ``p`` [m] of vertex ``i`` as ``version`` (``buf``: [8 n] words, ``n`` vertices)."""
    ...


@wp.func_native("""
unsigned long long* w = (unsigned long long*)buf.data + 4 * ((long long)(version & 1) * n + i);
unsigned long long a, b, c;
#if defined(__CUDA_ARCH__)
asm volatile("ld.relaxed.gpu.global.v2.u64 {%0, %1}, [%2];" : "=l"(a), "=l"(b) : "l"(w));
asm volatile("ld.relaxed.gpu.global.u64 %0, [%1];" : "=l"(c) : "l"(w + 2));
#else
a = w[0]; b = w[1]; c = w[2];
#endif
unsigned long long t = (unsigned long long)(unsigned int)version;
union { unsigned int u[3]; float f[3]; } x;
x.u[0] = (unsigned int)a; x.u[1] = (unsigned int)b; x.u[2] = (unsigned int)c;
float ok = ((a >> 32) == t && (b >> 32) == t && (c >> 32) == t) ? 1.0f : 0.0f;
return wp::vec4(x.f[0], x.f[1], x.f[2], ok);
""")
def tagged_load(buf: wp.array[wp.uint64], n: int, i: int, version: int) -> wp.vec4:
    """(x, y, z, ok) of vertex ``i`` at ``version``: ok = 1 if all three words hold that version, else 0
    (read again)."""
    ...


@wp.func
def tagged_wait(buf: wp.array[wp.uint64], n: int, i: int, version: int, sync: wp.array[wp.int32]):
    """Position [m] of vertex ``i`` at ``version``, read until its writer's store has arrived; after
    :data:`SPIN_LIMIT` stale reads ``sync[1]`` is set and the stale value returned."""
    r = tagged_load(buf, n, i, version)
    spins = int(0)
    while r[3] == 0.0:
        spins += 1
        if spins > SPIN_LIMIT:
            sync[1] = 1
            break
        r = tagged_load(buf, n, i, version)
    return wp.vec3(r[0], r[1], r[2])
