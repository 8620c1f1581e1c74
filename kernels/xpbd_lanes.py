"""Groups of ``lanes`` threads of a warp that work on one vertex together (the persistent kernels,
kernels/xpbd_group.py and kernels/xpbd_gather_shared.py): sums, minimum and vote over the group by warp
shuffles, and the hand's soft-min SDF with its capsules split over the lanes. With one lane (and on
CPU, where the shuffles are no-ops) each function is its serial form, bit for bit."""

import warp as wp

from decafsim.kernels.xpbd_contact import soft_min_sums_now

_GROUP_MASK = """
    const unsigned lane_id = threadIdx.x & 31u;
    const unsigned mask = lanes >= 32 ? 0xffffffffu : (((1u << lanes) - 1u) << (lane_id & ~(unsigned)(lanes - 1)));
"""


@wp.func_native("""
#if defined(__CUDA_ARCH__)
""" + _GROUP_MASK + """
    for (int o = lanes >> 1; o > 0; o >>= 1) {
        v.c[0] += __shfl_xor_sync(mask, v.c[0], o, lanes);
        v.c[1] += __shfl_xor_sync(mask, v.c[1], o, lanes);
        v.c[2] += __shfl_xor_sync(mask, v.c[2], o, lanes);
    }
#endif
return v;
""")
def group_sum3(v: wp.vec3, lanes: int) -> wp.vec3:
    """Sum of ``v`` over the ``lanes`` (a power of two <= 32) aligned threads of a group; every
    lane gets the same bits (a butterfly: each step adds two equal partial sums in either order)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
""" + _GROUP_MASK + """
    for (int o = lanes >> 1; o > 0; o >>= 1) x += __shfl_xor_sync(mask, x, o, lanes);
#endif
return x;
""")
def group_sum(x: float, lanes: int) -> float:
    """Sum of ``x`` over the group (see :func:`group_sum3`)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
""" + _GROUP_MASK + """
    for (int o = lanes >> 1; o > 0; o >>= 1) x = fminf(x, __shfl_xor_sync(mask, x, o, lanes));
#endif
return x;
""")
def group_min(x: float, lanes: int) -> float:
    """Minimum of ``x`` over the group (see :func:`group_sum3`)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
""" + _GROUP_MASK + """
    return (__ballot_sync(mask, x != 0) & mask) != 0u ? 1 : 0;
#endif
return x != 0 ? 1 : 0;
""")
def group_any(x: int, lanes: int) -> int:
    """1 when ``x`` != 0 on any lane of the group, else 0."""
    ...


@wp.func
def group_hand_sdf(p: wp.vec3, lane: int, lanes: int, base: int, start: int, count: int, smooth: float,
                   capsule_now: wp.array[wp.vec4]):
    """The hand's (phi, grad) at ``p``, the capsules [start, start + count) of ``capsule_now[base + ...]`` split
    over the group's lanes: each lane runs the one-pass soft-minimum sums
    (:func:`~decafsim.kernels.xpbd_contact.soft_min_sums_now`) on its own capsules, and the group merges the
    lanes' (minimum m, weight sum, gradient sum) by rescaling to the common minimum. With one lane the
    rescaling multiplies by exp(0) = 1 and the result is hand_sdf_now's bits. Call with every lane of the group."""
    m, wsum, gsum = soft_min_sums_now(p, capsule_now, base, start, lane, count, lanes, smooth)
    mm = group_min(m, lanes)
    rescale = float(0.0)
    if wsum > 0.0:  # a lane without capsules (m = 1e10) adds nothing
        rescale = wp.exp((mm - m) / smooth)
    wsum = group_sum(wsum * rescale, lanes)
    gsum = group_sum3(gsum * rescale, lanes)
    return mm - smooth * wp.log(wsum), gsum / wsum


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return (long long)clock64();
#else
return 0;
#endif
""")
def cycle_clock() -> wp.int64:
    """The SM's cycle counter (0 on CPU): differences within a warp time a kernel's phases."""
    ...
