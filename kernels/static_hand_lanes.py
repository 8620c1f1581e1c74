"""The hand's contact terms of the Newton solve (kernels/static_newton.py) shared by a group of a warp's lanes.

A contact vertex's hand terms cost 21 tapered capsules, two passes, per evaluation of the hand's smooth union, and a
vertex pressed by the hand evaluates it up to 9 times per pass (the multiplier estimate, the terms themselves, the
curvature's distance and 6 differenced points), on one thread while the scene's other threads wait at the barrier
that ends the pass (kernels/static_types.py). Here an aligned group of ``lanes`` threads (a power of two <= 32,
consecutive threads of one warp: ``StaticWork.hand_lanes``) evaluates it together: the lanes that need an
evaluation are served one after another (a ballot over the group, then that lane's point broadcast), each lane of the
group takes the capsules ``k = lane_in_group, lane_in_group + lanes, ...``, and the two passes of
:func:`~decafsim.kernels.capsule_sweep.hand_sdf_lerp` become group reductions: the hard minimum
(:func:`~decafsim.kernels.xpbd_lanes.group_min`, exact in any order), then the soft-min sums over each lane's capsules
with the serial form's culls (:func:`~decafsim.kernels.xpbd_lanes.group_sum`, ``group_sum3``). Each lane gets its own
(g, grad g) back. With one lane (and on the CPU, where the group primitives are the identity) every function here is
its serial form in kernels/static_vertex.py bit for bit: the same loop order, culls, box test and NOT_FOUND.

Every lane of a group must call these functions together (convergent: the same calls with the same trip counts; a
lane with nothing to evaluate passes ``active`` 0 and reads no array of its vertex). The loops over the scene's hands
are uniform (a group lies in one scene); the served lanes' loop runs as many times on every lane (the ballot is the
group's); the capsule loops may diverge but reconverge before each reduction. The stage's lagged friction
(:func:`~decafsim.kernels.static_vertex.lag_friction`, a stage's first pass only) stays per lane: it holds no group
call, so its divergence is harmless.
"""

import warp as wp

from decafsim.kernels.capsule_sdf import tapered_capsule_sdf
from decafsim.kernels.capsule_sweep import SKIP, capsule_at, capsule_lower_bound, inside_box
from decafsim.kernels.static_energy import FD_STEP, NOT_FOUND, al_term, friction_term, mesh_constraint, mesh_hessian
from decafsim.kernels.static_types import StaticControl, StaticModel, StaticWork
from decafsim.kernels.xpbd_lanes import _GROUP_MASK, group_min, group_sum, group_sum3

wp.set_module_options({"enable_backward": False})

_GROUP_FIRST = """
    const unsigned first = lane_id & ~(unsigned)(lanes - 1);
"""


@wp.func_native("""
#if defined(__CUDA_ARCH__)
""" + _GROUP_MASK + _GROUP_FIRST + """
    return (int)((__ballot_sync(mask, x != 0) & mask) >> first);
#endif
return x != 0 ? 1 : 0;
""")
def group_ballot(x: int, lanes: int) -> int:
    """Bit j set for each lane j of the group (j = lane_in_group) whose ``x`` != 0: the same bits on every lane
    (CPU: one lane, bit 0)."""
    ...


@wp.func_native("""
unsigned u = (unsigned)m;
#if defined(__CUDA_ARCH__)
return __ffs(u) - 1;
#endif
for (int k = 0; k < 32; ++k)
    if ((u >> k) & 1u) return k;
return -1;
""")
def lowest_bit(m: int) -> int:
    """The index of the lowest set bit of ``m`` (-1 for 0)."""
    ...


@wp.func_native("""
unsigned u = (unsigned)m;
return (int)(u & (u - 1u));
""")
def drop_lowest_bit(m: int) -> int:
    """``m`` without its lowest set bit (unsigned arithmetic: bit 31 too)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
""" + _GROUP_MASK + """
    return __shfl_sync(mask, x, src, lanes);
#endif
return x;
""")
def group_shfl_int(x: int, src: int, lanes: int) -> int:
    """``x`` of lane ``src`` (lane_in_group) of the group, to every lane (CPU: ``x``)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
""" + _GROUP_MASK + """
    v.c[0] = __shfl_sync(mask, v.c[0], src, lanes);
    v.c[1] = __shfl_sync(mask, v.c[1], src, lanes);
    v.c[2] = __shfl_sync(mask, v.c[2], src, lanes);
#endif
return v;
""")
def group_shfl3(v: wp.vec3, src: int, lanes: int) -> wp.vec3:
    """``v`` of lane ``src`` of the group, to every lane (CPU: ``v``)."""
    ...


@wp.func
def group_hand_constraint(
    p: wp.vec3,
    h: int,
    s: float,
    active: int,
    gl: int,
    lanes: int,
    # Model:
    hand_capsule_start: wp.array[wp.int32],
    hand_capsule_count: wp.array[wp.int32],
    hand_smooth: wp.array[float],
    hand_thickness: wp.array[float],
    # Control:
    hand_lo: wp.array[wp.vec3],
    hand_hi: wp.array[wp.vec3],
    a0: wp.array[wp.vec3],
    b0: wp.array[wp.vec3],
    a1: wp.array[wp.vec3],
    b1: wp.array[wp.vec3],
    r0: wp.array[wp.vec2],
    r1: wp.array[wp.vec2],
):
    """:func:`~decafsim.kernels.static_energy.hand_constraint` of every lane of the group whose ``active`` != 0, at
    its own ``p`` and hand ``h`` (``s``: the group's frame fraction), the capsules split over the group's lanes
    (``gl``: this lane's index in the group; module docstring): (g [m], grad g), NOT_FOUND outside the hand's box or
    where ``active`` is 0. Call with every lane of the group."""
    g = float(NOT_FOUND)
    n = wp.vec3(0.0, 0.0, 0.0)
    want = int(0)
    if active != 0:
        if inside_box(p, hand_lo[h], hand_hi[h]):
            want = 1
    pending = group_ballot(want, lanes)
    while pending != 0:  # the group's bits: the same trip count on every lane
        src = lowest_bit(pending)
        pending = drop_lowest_bit(pending)
        q = group_shfl3(p, src, lanes)
        hq = group_shfl_int(h, src, lanes)
        start = hand_capsule_start[hq]
        count = hand_capsule_count[hq]
        smooth = hand_smooth[hq]
        dmin = float(1.0e10)  # hand_min_distance_lerp over this lane's capsules
        for k in range(gl, count, lanes):
            a, b, ra, rb = capsule_at(start + k, a0, b0, a1, b1, r0, r1, s)
            if not (capsule_lower_bound(q, a, b, ra, rb) >= dmin):  # NaN capsules are evaluated
                d, gd = tapered_capsule_sdf(q, a, b, ra, rb)
                dmin = wp.min(dmin, d)
        dmin = group_min(dmin, lanes)
        wsum = float(0.0)  # hand_soft_min_sums_lerp over this lane's capsules
        gsum = wp.vec3(0.0, 0.0, 0.0)
        for k in range(gl, count, lanes):
            a, b, ra, rb = capsule_at(start + k, a0, b0, a1, b1, r0, r1, s)
            if not (capsule_lower_bound(q, a, b, ra, rb) - dmin >= SKIP * smooth):
                d, gd = tapered_capsule_sdf(q, a, b, ra, rb)
                w = wp.exp(-(d - dmin) / smooth)
                wsum += w
                gsum += gd * w
        wsum = group_sum(wsum, lanes)
        gsum = group_sum3(gsum, lanes)
        if gl == src:
            g = dmin - smooth * wp.log(wsum) - hand_thickness[hq]
            n = gsum / wsum
    return g, n


@wp.func
def group_hand_hessian(
    p: wp.vec3,
    h: int,
    s: float,
    active: int,
    gl: int,
    lanes: int,
    hand_capsule_start: wp.array[wp.int32],
    hand_capsule_count: wp.array[wp.int32],
    hand_smooth: wp.array[float],
    hand_thickness: wp.array[float],
    hand_lo: wp.array[wp.vec3],
    hand_hi: wp.array[wp.vec3],
    a0: wp.array[wp.vec3],
    b0: wp.array[wp.vec3],
    a1: wp.array[wp.vec3],
    b1: wp.array[wp.vec3],
    r0: wp.array[wp.vec2],
    r1: wp.array[wp.vec2],
):
    """:func:`~decafsim.kernels.static_energy.hand_hessian` [1/m] of the group's lanes whose ``active`` != 0, each
    of its 6 differenced points one :func:`group_hand_constraint` (zero where ``active`` is 0): the points p + h e_k,
    p - h e_k in turn, k = 0, 1, 2, with the serial form's operations in its order. Call with every lane of the
    group."""
    H = wp.mat33(0.0)
    n_plus = wp.vec3(0.0, 0.0, 0.0)
    for j in range(2 * 3):  # an expression: a dynamic loop (Warp unrolls a literal range), one copy of the union
        k = j / 2
        u = wp.vec3(wp.where(k == 0, 1.0, 0.0), wp.where(k == 1, 1.0, 0.0), wp.where(k == 2, 1.0, 0.0))
        e = u * FD_STEP
        q = p + e
        if j % 2 != 0:
            q = p - e
        gq, nq = group_hand_constraint(q, h, s, active, gl, lanes, hand_capsule_start, hand_capsule_count,
                                       hand_smooth, hand_thickness, hand_lo, hand_hi, a0, b0, a1, b1, r0, r1)
        if j % 2 == 0:
            n_plus = nq
        else:
            H += wp.outer((n_plus - nq) * (0.5 / FD_STEP), u)
    return (H + wp.transpose(H)) * 0.5


@wp.func
def group_hand_distance_bounded(sm: StaticModel, sc: StaticControl, wk: StaticWork, i: int, hk: int, h: int,
                                p: wp.vec3, s: float, needed: float, active: int, gl: int, lanes: int):
    """:func:`~decafsim.kernels.static_vertex.hand_distance_bounded` of the group's lanes: each active lane its own
    cached bound, the exact evaluations shared (:func:`group_hand_constraint`); (g, grad g, 1), (the bound, 0, 0),
    or (NOT_FOUND, 0, 0) where ``active`` is 0 (nothing read). Call with every lane of the group."""
    bound = float(NOT_FOUND)
    li = int(0)
    exact = int(0)
    if active != 0:
        li = i * sm.hands_per_scene + hk
        ref = wk.hand_ref[li]
        bound = ref[3] - wk.hand_lip[h] * wp.length(p - wp.vec3(ref[0], ref[1], ref[2]))
        if not (bound > needed):
            exact = 1
    g, n = group_hand_constraint(p, h, s, exact, gl, lanes, sm.hand_capsule_start, sm.hand_capsule_count,
                                 sm.hand_smooth, sm.hand_thickness, wk.hand_lo, wk.hand_hi, sc.a0, sc.b0, sc.a1,
                                 sc.b1, sc.r0, sc.r1)
    if exact == 0:
        return bound, wp.vec3(0.0, 0.0, 0.0), 0
    if g < NOT_FOUND:
        wk.hand_ref[li] = wp.vec4(p[0], p[1], p[2], g)
    return g, n, 1


@wp.func
def group_vertex_contact(sm: StaticModel, sc: StaticControl, wk: StaticWork, i: int, b: int, p: wp.vec3, s: float,
                         active: int, gl: int, lanes: int):
    """:func:`~decafsim.kernels.static_vertex.vertex_contact` (without its multiplier update) of the group's lanes
    whose free vertex ``i`` is ``active``: (energy [J], gradient [N], PSD block [N/m], deepest penetration [m]),
    zeros where ``active`` is 0. The hands' distances through :func:`group_hand_distance_bounded`; the terms, the
    friction and the mesh collider per lane. Call with every lane of the group."""
    P = float(0.0)
    G = wp.vec3(0.0, 0.0, 0.0)
    H = wp.mat33(0.0)
    deep = float(0.0)
    rho = float(1.0)
    if active != 0:
        rho = wk.rho[i]
    h0 = sm.scene_hand_start[b]
    for hk in range(sm.scene_hand_count[b]):  # b: the group's scene (uniform)
        li = i * sm.hands_per_scene + hk
        lam = float(0.0)
        if active != 0:
            lam = wk.lam[li]
        g, n, exact = group_hand_distance_bounded(sm, sc, wk, i, hk, h0 + hk, p, s, wp.max(lam, 0.0) / rho, active,
                                                  gl, lanes)
        if active != 0:
            e, f, hh, mu = al_term(g, n, lam, rho)
            P += e
            G += f
            H += hh
            deep = wp.max(deep, -g)
            if sm.friction != 0:
                nl = wk.fric_nl[li]
                if nl[3] > 0.0:
                    ef, ff, hf = friction_term(p - wk.x_prev[i] - wk.fric_m[li], wp.vec3(nl[0], nl[1], nl[2]), nl[3],
                                               sm.friction_slip)
                    P += ef
                    G += ff
                    H += hf
    if active != 0 and sm.has_mesh != 0:
        g, n = mesh_constraint(p, i, sm.mesh, sm.mesh_thickness, sm.mesh_max_dist, sm.mesh_rest, sm.mesh_clearance)
        e, f, hh, mu = al_term(g, n, wk.lam_mesh[i], rho)
        P += e
        G += f
        H += hh
        deep = wp.max(deep, -g)
    return P, G, H, deep


@wp.func
def group_contact_curvature(sm: StaticModel, sc: StaticControl, wk: StaticWork, i: int, b: int, p: wp.vec3,
                            s: float, active: int, gl: int, lanes: int):
    """:func:`~decafsim.kernels.static_vertex.contact_curvature` of the group's lanes whose ``active`` != 0 (zero
    elsewhere): each active hand contact's curvature by :func:`group_hand_hessian`, the mesh's per lane. Call with
    every lane of the group."""
    H = wp.mat33(0.0)
    rho = float(1.0)
    if active != 0:
        rho = wk.rho[i]
    h0 = sm.scene_hand_start[b]
    for hk in range(sm.scene_hand_count[b]):
        h = h0 + hk
        lam = float(0.0)
        if active != 0:
            lam = wk.lam[i * sm.hands_per_scene + hk]
        g, n, exact = group_hand_distance_bounded(sm, sc, wk, i, hk, h, p, s, wp.max(lam, 0.0) / rho, active, gl,
                                                  lanes)
        mu = lam - rho * g
        bent = int(0)
        if active != 0 and mu > 0.0:
            bent = 1
        Hh = group_hand_hessian(p, h, s, bent, gl, lanes, sm.hand_capsule_start, sm.hand_capsule_count,
                                sm.hand_smooth, sm.hand_thickness, wk.hand_lo, wk.hand_hi, sc.a0, sc.b0, sc.a1, sc.b1,
                                sc.r0, sc.r1)
        if bent != 0:
            H -= Hh * mu
    if active != 0 and sm.has_mesh != 0:
        g, n = mesh_constraint(p, i, sm.mesh, sm.mesh_thickness, sm.mesh_max_dist, sm.mesh_rest, sm.mesh_clearance)
        mu = wk.lam_mesh[i] - rho * g
        if mu > 0.0:
            H -= mesh_hessian(p, sm.mesh, sm.mesh_thickness, sm.mesh_max_dist) * mu
    return H


@wp.func
def group_estimate_multipliers(sm: StaticModel, sc: StaticControl, wk: StaticWork, i: int, b: int, p: wp.vec3,
                               s: float, g_el: wp.vec3, touch: float, active: int, gl: int, lanes: int):
    """:func:`~decafsim.kernels.static_vertex.estimate_multipliers` of the group's lanes whose ``active`` != 0 (the
    hands' distances shared, the mesh's per lane). Call with every lane of the group."""
    h0 = sm.scene_hand_start[b]
    for hk in range(sm.scene_hand_count[b]):
        g, n, exact = group_hand_distance_bounded(sm, sc, wk, i, hk, h0 + hk, p, s, touch, active, gl, lanes)
        if active != 0 and g <= touch:
            li = i * sm.hands_per_scene + hk
            wk.lam[li] = wp.max(wk.lam[li], wp.dot(n, g_el) / wp.max(wp.dot(n, n), 1.0e-12))
    if active != 0 and sm.has_mesh != 0:
        g, n = mesh_constraint(p, i, sm.mesh, sm.mesh_thickness, sm.mesh_max_dist, sm.mesh_rest, sm.mesh_clearance)
        if g <= touch:
            wk.lam_mesh[i] = wp.max(wk.lam_mesh[i], wp.dot(n, g_el))
