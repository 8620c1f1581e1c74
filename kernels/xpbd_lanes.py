"""Groups of ``lanes`` threads of a warp that work on one vertex together (the persistent kernels,
kernels/xpbd_gather.py and kernels/xpbd_gather_shared.py): sums, minimum and vote over the group by warp
shuffles, and the hand's soft-min SDF with its capsules split over the lanes. With one lane (and on
CPU, where the shuffles are no-ops) each function is its serial form, bit for bit.

For the rare vertices that need the hand's SDF (a substep's planes, friction) the whole warp can serve
one vertex after the other instead (:func:`warp_hand_sdf`): one capsule per lane instead of 21 / lanes
serial capsules per lane. On CPU a "warp" is one thread (:func:`warp_width` 1), the serial form again."""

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
return 32;
#else
return 1;
#endif
""")
def warp_width() -> int:
    """Threads of a warp: 32 on CUDA, 1 on CPU (where a kernel's thread runs alone)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return (int)(threadIdx.x & 31u);
#else
return 0;
#endif
""")
def warp_lane() -> int:
    """This thread's lane in its warp (0 on CPU)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return (int)__ballot_sync(0xffffffffu, x != 0);
#else
return x != 0 ? 1 : 0;
#endif
""")
def warp_ballot(x: int) -> int:
    """Bit l set where lane l has ``x`` != 0 (call with the whole warp)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return __ffs(mask) - 1;
#else
for (int l = 0; l < 32; ++l) if (mask & (1 << l)) return l;
return -1;
#endif
""")
def lowest_lane(mask: int) -> int:
    """The lowest set bit of ``mask`` (-1 for 0)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return wp::vec3(__shfl_sync(0xffffffffu, v.c[0], src), __shfl_sync(0xffffffffu, v.c[1], src),
                __shfl_sync(0xffffffffu, v.c[2], src));
#else
return v;
#endif
""")
def warp_broadcast3(v: wp.vec3, src: int) -> wp.vec3:
    """Lane ``src``'s ``v`` on every lane (call with the whole warp)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return __shfl_sync(0xffffffffu, x, src);
#else
return x;
#endif
""")
def warp_broadcast(x: float, src: int) -> float:
    """Lane ``src``'s ``x`` on every lane."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return __shfl_sync(0xffffffffu, x, src);
#else
return x;
#endif
""")
def warp_broadcast_int(x: int, src: int) -> int:
    """Lane ``src``'s ``x`` on every lane."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return (int)__reduce_max_sync(0xffffffffu, (unsigned)x);
#else
return x;
#endif
""")
def warp_max_count(x: int) -> int:
    """The largest ``x`` >= 0 of the warp (call with the whole warp)."""
    ...


@wp.func
def warp_hand_sdf(p: wp.vec3, need: int, h: int, lanes: int, base: int, hand_capsule_start: wp.array[wp.int32],
                  hand_capsule_count: wp.array[wp.int32], hand_smooth: wp.array[float], capsule_now: wp.array[wp.vec4]):
    """(phi [m], grad) of hand ``h`` at ``p`` for every lane whose group's ``need`` lane asked (one lane per group of
    ``lanes``), the whole warp evaluating one vertex after the other (:func:`group_hand_sdf` over the warp, capsules of
    ``capsule_now[base + ...]``); (1e10, 0) on the other lanes. Call with the whole warp."""
    mask = warp_ballot(need)
    me = warp_lane()
    width = warp_width()
    phi = float(1.0e10)
    grad = wp.vec3(0.0, 0.0, 0.0)
    while mask != 0:
        src = lowest_lane(mask)
        mask = mask & (mask - 1)
        hs = warp_broadcast_int(h, src)
        ph, gr = group_hand_sdf(warp_broadcast3(p, src), me, width, base, hand_capsule_start[hs], hand_capsule_count[hs],
                                hand_smooth[hs], capsule_now)
        if me // lanes == src // lanes:
            phi = ph
            grad = gr
    return phi, grad
