"""The quasi-static solve by Newton's method (``decafsim.solvers.static``, method "newton"): one scene per thread
group (kernels/static_types.py), the whole solve in one launch (paper Sec. 4.3; energy: kernels/static_energy.py;
vertex terms and the contacts: kernels/static_vertex.py).

Per scene and load increment (the hand at frame fraction s = k / increments, the pins at their targets there;
from the third increment on, the secant prediction of the last two equilibria as the start) the free vertices are
first moved out of the colliders (a feasible start); then augmented-Lagrangian stages (Powell-Hestenes-Rockafellar
multipliers per contact, :func:`~decafsim.kernels.static_energy.al_term`; a stage's first pass gives every contact
just touching its KKT multiplier estimate) each minimise the merit function by inexact Newton (Dembo, Eisenstat,
Steihaug 1982):

* the gradient and a PSD Hessian (kernels/static_energy.py), the contacts' blocks with the colliders' curvature
  once a full step was accepted (without it Newton slides along a curved finger only linearly: ~0.97 per
  iteration on the default head against quadratic with it);
* conjugate gradients preconditioned by the inverse 3 x 3 diagonal blocks (block Jacobi), to a relative residual
  eta = min(eta_max, sqrt(|g| / |g_0|)), truncated at negative curvature (Steihaug), the Hessian applied matrix-free
  (per element its stretch block and sqrt(k_b) grad theta: on CUDA gathered per vertex through its incidences, no
  atomics; on the CPU, one thread per scene, scattered by the elements);
* a backtracking Armijo line search (c = 1e-4, halving) on the merit's change, the elements' energies in float64
  from the float32 positions (:func:`~decafsim.kernels.static_energy.element_energy64`: near the minimum the
  decrease is far below float32 rounding of the terms), every vertex's step capped at ``cap`` [m].

A stage ends when a full (unshortened) step is at most max(tol, rtol x the largest displacement from rest) [m], or
when no step decreases the merit any more (float32's floor); the multipliers then take the contact forces mu, and
the stages end when the update moved no contact by more than max(tol_contact, rtol x the displacement) [m].

On CUDA a scene spread over several blocks has about one vertex per thread, so the pass's barrier waits for its
slowest thread: a vertex the hand presses, whose hand terms evaluate the smooth union of the hand's capsules up to 9
times (the multiplier estimate, the terms, the curvature's distance and 6 differenced points; the stage's lagged
friction once more, per lane, in a stage's first pass). The assembly's and the line search's
vertex loops (:func:`assemble_pass`, :func:`merit_change`) therefore share that work among aligned groups of
``StaticWork.hand_lanes`` consecutive threads of a warp (kernels/static_hand_lanes.py). Those loops are warp-uniform:
a group's lanes iterate the same ``base`` (vertex ``base + lane % hand_lanes``, inactive past the scene's vertices or
where pinned), with no early exit before the group calls, and every lane-dependent condition of a hand evaluation
(free, near the hand, in contact) is the call's ``active`` flag rather than a branch around it. The element terms,
the mesh collider and the stores stay per lane; the multiplier update and the increment's start keep the per-lane
forms of kernels/static_vertex.py (their loops are not uniform). With one lane, and on the CPU, the shared forms are
the serial ones bit for bit.
"""

import warp as wp

from decafsim.kernels.static_energy import block_inverse, element_energy64, hinge_terms, stretch_terms
from decafsim.kernels.static_hand_lanes import group_contact_curvature, group_estimate_multipliers, group_vertex_contact
from decafsim.kernels.static_types import (BAD_RESULT, STAT_CONVERGED, STAT_GRADIENT, STAT_INNER, STAT_ITERATIONS,
                                           STAT_OUTER, STAT_STEP, STAT_VIOLATION, StaticControl, StaticModel,
                                           StaticWork, elem_global, scene_reduce, scene_sum, scene_sync)
from decafsim.kernels.static_vertex import (is_free, lag_friction, setup_pass, start_increment, update_multipliers,
                                            vertex_energy_change, vertex_terms)

wp.set_module_options({"enable_backward": False})


@wp.func
def predict_increment(sm: StaticModel, wk: StaticWork, x: wp.array[wp.vec3], b: int, lane: int, bd: int, k: int):
    """Continuation's secant predictor between load increments: from the third on, every free vertex starts at
    2 x_k - x_(k-1) (the increments are equal steps of the hand's sweep); ``x_prev`` keeps the last equilibrium."""
    n = sm.scene_vertex_count
    for il in range(lane, n, bd):
        i = b * n + il
        xi = x[i]
        if k >= 2 and is_free(sm, i) != 0:
            x[i] = xi * 2.0 - wk.x_prev[i]
        wk.x_prev[i] = xi
    scene_sync(wk, b)


@wp.func
def assemble_pass(sm: StaticModel, sc: StaticControl, wk: StaticWork, x: wp.array[wp.vec3], b: int, lane: int,
                  bd: int, s0: float, s: float, touch: float, curvature: int, reuse: int):
    """Energy, gradient and PSD Hessian at ``x``: per element its energy, gradient per slot, stretch block and
    sqrt(k_b) grad theta; per vertex the gradient, the vertex block (tracking + contacts) and the inverse
    diagonal block. With ``touch`` > 0 (a stage's first pass) every contact within ``touch`` [m] of its collider
    first takes the multiplier estimate max(lambda, n . dE/dx) (the force with which the tissue presses on it:
    the KKT estimate; vertices just moved onto a collider then start active) and, with friction, the stage's
    lagged friction terms from there (:func:`~decafsim.kernels.static_vertex.lag_friction`, the hand's move from
    load fraction ``s0`` to ``s``). ``curvature`` 1 adds the colliders'
    curvature to the contact blocks (:func:`contact_curvature`: the exact Hessian, used once a full Newton step
    was accepted, near the minimum, as the reference does; farther away it can make the Hessian indefinite and
    the Gauss-Newton blocks globalise better). ``reuse`` 1: ``x`` is the last line search's last trial point, whose
    float64 element energies ``elem_e64_trial`` holds (copied, not evaluated again); 2: ``elem_e64`` already holds
    them (the line search stayed at its start). The vertex loop is warp-uniform and its hand terms are the group
    forms of kernels/static_hand_lanes.py (module docstring). Returns (max |gradient| over free vertices [N], elastic
    energy [J], 1 if a value is not finite)."""
    zero = wp.vec3(0.0, 0.0, 0.0)
    e_sum = wp.float64(0.0)
    m1 = sm.scene_element_count
    for e in range(lane, m1, bd):
        c = b * m1 + e
        ei = sm.elem_v[c]
        q1 = x[ei[0]]
        q2 = x[ei[1]]
        rest = sm.elem_rest[elem_global(sm, e, b)]
        kk = wk.elem_k[c]
        es, f, K = stretch_terms(q1, q2, rest[0], kk[0])
        wk.elem_k3[c] = K
        en = es
        f1 = f
        f2 = -f
        u1 = zero
        u2 = zero
        u3 = zero
        u4 = zero
        f3 = zero
        f4 = zero
        if ei[2] >= 0:
            eb, kc, g1, g2, g3, g4 = hinge_terms(q1, q2, x[ei[2]], x[ei[3]], rest[1], kk[1])
            en += eb
            f1 += g1 * kc
            f2 += g2 * kc
            f3 = g3 * kc
            f4 = g4 * kc
            sk = wp.sqrt(kk[1])
            u1 = g1 * sk
            u2 = g2 * sk
            u3 = g3 * sk
            u4 = g4 * sk
        if reuse == 1:
            wk.elem_e64[c] = wk.elem_e64_trial[c]
        elif reuse == 0:
            wk.elem_e64[c] = element_energy64(ei, q1, q2, x[wp.max(ei[2], 0)], x[wp.max(ei[3], 0)], rest, kk)
        wk.elem_f[4 * c] = f1
        wk.elem_f[4 * c + 1] = f2
        wk.elem_f[4 * c + 2] = f3
        wk.elem_f[4 * c + 3] = f4
        wk.elem_u[4 * c] = u1
        wk.elem_u[4 * c + 1] = u2
        wk.elem_u[4 * c + 2] = u3
        wk.elem_u[4 * c + 3] = u4
        e_sum += wp.float64(en)
    scene_sync(wk, b)
    n = sm.scene_vertex_count
    gmax = float(0.0)
    bad = float(0.0)
    eye = wp.identity(n=3, dtype=float)
    lanes = wk.hand_lanes
    gi = lane % lanes
    for base in range(lane - gi, n, bd):  # warp-uniform: every lane of a hand group the same trips (module docstring)
        il = base + gi
        i = b * n + il
        free = int(0)
        if il < n:
            free = is_free(sm, i)
            if free == 0:
                wk.grad[i] = zero
                wk.v_hess[i] = wp.mat33(0.0)
                wk.m_inv[i] = wp.mat33(0.0)
                wk.v_al[i] = 0.0
        p = zero
        G = zero
        kt = float(0.0)
        D = wp.mat33(0.0)
        if free != 0:
            p = x[i]
            E, G, kt = vertex_terms(sm, sc, i, p)
            for inc in range(sm.inc_start[il], sm.inc_start[il + 1]):
                code = sm.inc_code[inc]
                a = code % 4
                c = b * m1 + code / 4
                G += wk.elem_f[4 * c + a]
                u = wk.elem_u[4 * c + a]
                D += wp.outer(u, u)
                if a < 2:
                    D += wk.elem_k3[c]
        if touch > 0.0:
            group_estimate_multipliers(sm, sc, wk, i, b, p, s, G, touch, free, gi, lanes)
            if sm.friction != 0 and free != 0:  # per lane (once per stage; no group call inside)
                lag_friction(sm, sc, wk, i, b, p, s0, s)
        P, Gc, Hc, deep = group_vertex_contact(sm, sc, wk, i, b, p, s, free, gi, lanes)
        bent = int(0)
        if free != 0 and curvature != 0 and Hc[0, 0] + Hc[1, 1] + Hc[2, 2] > 0.0:
            bent = 1
        Hk = wp.mat33(0.0)
        if curvature != 0:  # uniform
            Hk = group_contact_curvature(sm, sc, wk, i, b, p, s, bent, gi, lanes)
        if free != 0:
            G += Gc
            H = eye * kt + Hc
            D += H  # the preconditioner: Gauss-Newton contact blocks (positive semi-definite)
            if bent != 0:
                H += Hk
            wk.grad[i] = G
            wk.v_hess[i] = H
            wk.v_al[i] = P
            wk.m_inv[i] = block_inverse(D)
            gl = wp.length(G)
            gmax = wp.max(gmax, gl)
            if not wp.isfinite(gl):
                bad = 1.0
    e_all, g_all, bad_all, unused = scene_reduce(wk, b, e_sum, gmax, bad, 0.0)
    return g_all, e_all, bad_all


@wp.func(inline=True)
def direction(wk: StaticWork, j: int, beta: float, fold: int):
    """Vertex j's conjugate direction: z_j + beta p_j (``fold`` 1: the update of p not yet stored) or p_j."""
    if fold != 0:
        return wk.z[j] + wk.p[j] * beta
    return wk.p[j]


@wp.func
def hessian_product(sm: StaticModel, wk: StaticWork, b: int, lane: int, bd: int, scatter: int, beta: float):
    """ap = H p and p . H p (float64, the scene's sum), matrix-free: per element K (p1 - p2) and
    s = sqrt(k_b) grad theta . p. ``scatter`` 0 (CUDA): on several blocks per scene p is first updated to
    z + beta p (the last iteration's update, folded in here: the elements compute it for their vertices, each vertex
    stores its own after the elements' pass, which saves a scene barrier per iteration; on one block the update's own
    pass costs less than the elements' second loads), the element terms go to ``elem_hv`` and every vertex gathers
    its incidences' (no atomics, deterministic); 1 (a CPU thread per scene): p is already updated, each
    element adds its terms to its vertices, onto ap = (vertex block) p that the previous pass left
    (:func:`conjugate_gradients`), and p . H p = sum over elements of (p1 - p2) . K (p1 - p2) + s^2 plus the vertex
    blocks' part ``vpp``."""
    m1 = sm.scene_element_count
    pap = wp.float64(0.0)
    fold = int(scatter == 0 and wk.group > 1)
    for e in range(lane, m1, bd):
        c = b * m1 + e
        ei = sm.elem_v[c]
        p1 = direction(wk, ei[0], beta, fold)
        p2 = direction(wk, ei[1], beta, fold)
        dp = p1 - p2
        kd = wk.elem_k3[c] * dp
        sb = float(0.0)
        if ei[2] >= 0:
            sb = (wp.dot(wk.elem_u[4 * c], p1) + wp.dot(wk.elem_u[4 * c + 1], p2)
                  + wp.dot(wk.elem_u[4 * c + 2], direction(wk, ei[2], beta, fold))
                  + wp.dot(wk.elem_u[4 * c + 3], direction(wk, ei[3], beta, fold)))
        if scatter != 0:
            wk.ap[ei[0]] = wk.ap[ei[0]] + kd + wk.elem_u[4 * c] * sb
            wk.ap[ei[1]] = wk.ap[ei[1]] - kd + wk.elem_u[4 * c + 1] * sb
            if ei[2] >= 0:
                wk.ap[ei[2]] = wk.ap[ei[2]] + wk.elem_u[4 * c + 2] * sb
                wk.ap[ei[3]] = wk.ap[ei[3]] + wk.elem_u[4 * c + 3] * sb
            pap += wp.float64(wp.dot(dp, kd) + sb * sb)
        else:
            wk.elem_hv[c] = wp.vec4(kd[0], kd[1], kd[2], sb)
    if scatter != 0:
        return pap
    scene_sync(wk, b)
    n = sm.scene_vertex_count
    for il in range(lane, n, bd):
        i = b * n + il
        if is_free(sm, i) == 0:
            wk.ap[i] = wp.vec3(0.0, 0.0, 0.0)
            continue
        pi = direction(wk, i, beta, fold)
        if fold != 0:
            wk.p[i] = pi
        ap = wk.v_hess[i] * pi
        for inc in range(sm.inc_start[il], sm.inc_start[il + 1]):
            code = sm.inc_code[inc]
            a = code % 4
            c = b * m1 + code / 4
            hv = wk.elem_hv[c]
            if a == 0:
                ap += wp.vec3(hv[0], hv[1], hv[2])
            elif a == 1:
                ap -= wp.vec3(hv[0], hv[1], hv[2])
            ap += wk.elem_u[4 * c + a] * hv[3]
        wk.ap[i] = ap
        pap += wp.float64(wp.dot(pi, ap))
    return scene_sum(wk, b, pap)


@wp.func
def conjugate_gradients(sm: StaticModel, wk: StaticWork, b: int, lane: int, bd: int, eta: float, cg_max: int,
                        scatter: int):
    """d ~ -H^-1 grad by block-Jacobi preconditioned conjugate gradients to |r|_M <= eta |r_0|_M (Steihaug's
    truncation where p . H p <= 0); returns the iterations. (``scatter``: :func:`hessian_product`.)"""
    n = sm.scene_vertex_count
    rz_l = wp.float64(0.0)
    vpp = wp.float64(0.0)
    for il in range(lane, n, bd):
        i = b * n + il
        r = -wk.grad[i]
        z = wk.m_inv[i] * r
        wk.d[i] = wp.vec3(0.0, 0.0, 0.0)
        wk.r[i] = r
        wk.z[i] = z
        wk.p[i] = z
        if scatter != 0:
            ap = wk.v_hess[i] * z
            wk.ap[i] = ap
            vpp += wp.float64(wp.dot(z, ap))
        rz_l += wp.float64(wp.dot(r, z))
    rz = scene_sum(wk, b, rz_l)
    stop = wp.float64(eta) * wp.float64(eta) * rz
    it = int(0)
    beta = float(0.0)  # p = z already
    while it < cg_max and rz > stop:
        pap = hessian_product(sm, wk, b, lane, bd, scatter, beta) + vpp
        if not (pap > wp.float64(0.0)):  # negative curvature (Steihaug): keep d, or take p (= M^-1 (-g)) first
            if it == 0:
                for il in range(lane, n, bd):
                    wk.d[b * n + il] = wk.p[b * n + il]
                scene_sync(wk, b)
            break
        alpha = float(rz / pap)
        rz_l = wp.float64(0.0)
        for il in range(lane, n, bd):
            i = b * n + il
            wk.d[i] = wk.d[i] + wk.p[i] * alpha
            r = wk.r[i] - wk.ap[i] * alpha
            z = wk.m_inv[i] * r
            wk.r[i] = r
            wk.z[i] = z
            rz_l += wp.float64(wp.dot(r, z))
        rz_new = scene_sum(wk, b, rz_l)
        beta = float(rz_new / rz)
        rz = rz_new
        if scatter != 0 or wk.group == 1:  # several CUDA blocks: p = z + beta p in the next hessian_product
            vpp = wp.float64(0.0)
            for il in range(lane, n, bd):
                i = b * n + il
                pn = wk.z[i] + wk.p[i] * beta
                wk.p[i] = pn
                if scatter != 0:
                    ap = wk.v_hess[i] * pn
                    wk.ap[i] = ap
                    vpp += wp.float64(wp.dot(pn, ap))
            if scatter == 0:
                scene_sync(wk, b)
        it += 1
    return it


@wp.func
def merit_change(sm: StaticModel, sc: StaticControl, wk: StaticWork, x: wp.array[wp.vec3], b: int, lane: int,
                 bd: int, s: float):
    """E(x) - E(x_base) of the merit function [J] (float64; per element and vertex from the stored terms); each
    element's energy at ``x`` is kept in ``elem_e64_trial`` (:func:`assemble_pass`'s ``reuse``); the vertices' hand
    terms by the group forms, in a warp-uniform loop as :func:`assemble_pass`'s."""
    de = wp.float64(0.0)
    m1 = sm.scene_element_count
    for e in range(lane, m1, bd):
        c = b * m1 + e
        ei = sm.elem_v[c]
        q3 = x[wp.max(ei[2], 0)]
        q4 = x[wp.max(ei[3], 0)]
        en = element_energy64(ei, x[ei[0]], x[ei[1]], q3, q4, sm.elem_rest[elem_global(sm, e, b)], wk.elem_k[c])
        wk.elem_e64_trial[c] = en
        de += en - wk.elem_e64[c]
    n = sm.scene_vertex_count
    lanes = wk.hand_lanes
    gi = lane % lanes
    for base in range(lane - gi, n, bd):  # warp-uniform, as assemble_pass's
        il = base + gi
        i = b * n + il
        free = int(0)
        if il < n:
            free = is_free(sm, i)
        p = wp.vec3(0.0, 0.0, 0.0)
        dv = float(0.0)
        if free != 0:
            p = x[i]
            dv = vertex_energy_change(sm, sc, i, p, wk.x_base[i])
        P, G, H, deep = group_vertex_contact(sm, sc, wk, i, b, p, s, free, gi, lanes)
        if free != 0:
            de += wp.float64(dv) + wp.float64(P - wk.v_al[i])
    return scene_sum(wk, b, de)


@wp.func
def line_search(sm: StaticModel, sc: StaticControl, wk: StaticWork, x: wp.array[wp.vec3], b: int, lane: int,
                bd: int, s: float, cap: float, e_el: float, ls_max: int):
    """x = x_base + t d with the largest t = t0 / 2^k, t0 = min(1, cap / max|d|), that satisfies Armijo's rule,
    halving at most ``ls_max`` times and not below a few float32 ulps of the positions (x stays at x_base if none
    does); returns (t max|d| [m], 1 if the first step was accepted, 0 if a shorter one, -1 if none decreased the
    merit (or only a step of float32's resolution did): near the minimum, where float32 positions and contact
    distances can no longer resolve the decrease the float32 gradient promises; the largest displacement from
    rest [m]; 1 if x is the last trial point (``elem_e64_trial`` holds its element energies), 2 if it is x_base
    (``elem_e64`` does))."""
    n = sm.scene_vertex_count
    slope_l = wp.float64(0.0)
    dmax = float(0.0)
    peak = float(0.0)
    xmax = float(0.0)
    for il in range(lane, n, bd):
        i = b * n + il
        wk.x_base[i] = x[i]
        slope_l += wp.float64(wp.dot(wk.grad[i], wk.d[i]))
        dmax = wp.max(dmax, wp.length(wk.d[i]))
        peak = wp.max(peak, wp.length(x[i] - sm.rest[i]))
        xmax = wp.max(xmax, wp.max(wp.abs(x[i][0]), wp.max(wp.abs(x[i][1]), wp.abs(x[i][2]))))
    slope, dmax, peak, xmax = scene_reduce(wk, b, slope_l, dmax, peak, xmax)
    t = float(1.0)
    if dmax > cap:
        t = cap / dmax
    slack = wp.float64(1.0e-12 * e_el + 1.0e-30)  # the rounding of the float64 sums
    floor = 4.8e-7 * xmax  # a few float32 ulps of the positions: a step this short resolves no decrease
    ok = int(0)
    tries = int(0)
    while tries <= ls_max and ok == 0 and (tries == 0 or t * dmax > floor):
        for il in range(lane, n, bd):
            i = b * n + il
            x[i] = wk.x_base[i] + wk.d[i] * t
        scene_sync(wk, b)
        de = merit_change(sm, sc, wk, x, b, lane, bd, s)
        if de <= wp.float64(1.0e-4 * t) * slope + slack:
            ok = 1
        else:
            t *= 0.5
            tries += 1
    moved = int(1)
    if ok == 0:  # no decrease down to float32's resolution: stay at x_base
        for il in range(lane, n, bd):
            i = b * n + il
            x[i] = wk.x_base[i]
        scene_sync(wk, b)
        t = 0.0
        moved = 2
    result = int(0)  # 0: shortened, 1: the first step, -1: no decrease found (the merit's float32 floor)
    if ok == 0 or t * dmax <= floor:  # no step, or one of a few float32 ulps of the positions
        result = -1
    elif tries == 0:
        result = 1
    return t * dmax, result, peak, moved


@wp.kernel
def solve_newton(
    sm: StaticModel,
    sc: StaticControl,
    wk: StaticWork,
    block_dim: int,
    increments: int,
    max_iterations: int,
    max_outer: int,
    cg_max: int,
    ls_max: int,
    tol: float,
    rtol: float,
    tol_contact: float,
    eta_max: float,
    cap: float,
    rho_scale: float,
    # State (in place):
    x: wp.array[wp.vec3],
):
    """The quasi-static solve of scene tid / (block_dim x wk.group) (module docstring), in place on ``x``;
    statistics per scene in ``wk.stat`` (a scene whose inputs were flagged, ``wk.bad[scene, 0]`` != 0, is left as
    it is)."""
    tid = wp.tid()
    bd = block_dim * wk.group
    b = tid / bd
    lane = tid - b * bd
    if wk.bad[b, 0] != 0:
        return
    scatter = int(block_dim == 1)
    setup_pass(sm, sc, wk, b, lane, bd, rho_scale)
    total = int(0)
    inner = int(0)
    outer = int(0)
    step = float(0.0)
    deep = float(0.0)
    gmax = float(0.0)
    bad = float(0.0)
    peak = float(0.0)
    converged = int(1)
    touch = 10.0 * tol_contact
    for k in range(increments):
        s0 = float(k) / float(increments)
        s = float(k + 1) / float(increments)
        predict_increment(sm, wk, x, b, lane, bd, k)
        start_increment(sm, sc, wk, x, b, lane, bd, s)
        trial = int(0)  # 0: x moved since the last line search; else where its element energies are (line_search)
        stage_ok = int(0)
        o = int(0)
        while o < max_outer and stage_ok == 0 and bad == 0.0:
            g0 = float(0.0)
            first = int(1)
            done = int(0)
            near = int(0)
            while done == 0 and total < max_iterations:
                gmax, e_el, bad = assemble_pass(sm, sc, wk, x, b, lane, bd, s0, s, float(first) * touch, near,
                                                trial)
                if bad != 0.0:
                    break
                if first != 0:
                    g0 = gmax
                    first = 0
                if gmax <= 0.0:
                    step = 0.0
                    done = 1
                    break
                eta = wp.min(eta_max, wp.sqrt(gmax / g0))
                its = conjugate_gradients(sm, wk, b, lane, bd, eta, cg_max, scatter)
                inner += its
                step, full, peak, trial = line_search(sm, sc, wk, x, b, lane, bd, s, cap, float(e_el), ls_max)
                tol_step = wp.max(tol, rtol * peak)
                near = int(full == 1)
                if b == 0 and lane == 0 and total < wk.trace.shape[0]:
                    wk.trace[total, 0] = gmax
                    wk.trace[total, 1] = float(its)
                    wk.trace[total, 2] = step
                    wk.trace[total, 3] = float(full)
                    wk.trace[total, 4] = float(e_el)
                    wk.trace[total, 5] = float(o)
                total += 1
                # a shortened step is no sign of convergence, unless it is shortened to float32 resolution
                if (step <= tol_step and full == 1) or full == -1:
                    done = 1
            deep, change = update_multipliers(sm, sc, wk, x, b, lane, bd, s)
            o += 1
            if change <= wp.max(tol_contact, rtol * peak) and done != 0:
                stage_ok = 1
        outer += o
        if stage_ok == 0:
            converged = 0
    if lane == 0:
        wk.stat[b, STAT_ITERATIONS] = float(total)
        wk.stat[b, STAT_INNER] = float(inner)
        wk.stat[b, STAT_OUTER] = float(outer)
        wk.stat[b, STAT_STEP] = step
        wk.stat[b, STAT_VIOLATION] = deep
        wk.stat[b, STAT_GRADIENT] = gmax
        wk.stat[b, STAT_CONVERGED] = float(converged)
        if bad != 0.0:
            wp.atomic_or(wk.bad, b, 0, 1 << BAD_RESULT)

