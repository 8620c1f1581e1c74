"""The quasi-static solve by vertex block descent (``decafsim.solvers.static``, method "vbd"; Chen, Macklin, Yuksel,
Wang, Karamouzas 2024, "Vertex Block Descent", TOG 43(4)), kept beside Newton's method for comparison.

One scene per thread group (kernels/static_types.py), the whole solve in one launch. A sweep visits the vertices
colour by colour (two vertices of a colour share no element, so a colour's vertices update in parallel:
Gauss-Seidel): each takes the Newton step of its local energy, -H_i^-1 g_i with the gradient and PSD 3 x 3 block of
its incident stretch and hinge terms (kernels/static_energy.py), tracking and the contacts' augmented-Lagrangian
terms, capped at ``cap`` [m]. With ``spectral_radius`` > 0 the sweeps are Chebyshev-accelerated (Wang 2015, as VBD
does) with that estimate. The contacts' multipliers take the contact forces after every sweep (as Augmented VBD
does, Giles et al. 2025); the solve ends when a sweep moves no vertex more than the tolerance and no multiplier
moves a contact more than the contact tolerance.
"""

import warp as wp

from decafsim.kernels.static_energy import block_inverse, hinge_terms, stretch_terms
from decafsim.kernels.static_vertex import (is_free, setup_pass, start_increment, update_multipliers, vertex_contact,
                                            vertex_terms)
from decafsim.kernels.static_types import (STAT_CONVERGED, STAT_ITERATIONS, STAT_OUTER, STAT_STEP, STAT_VIOLATION,
                                           StaticControl, StaticModel, StaticWork, elem_global, scene_reduce,
                                           scene_sync)

wp.set_module_options({"enable_backward": False})


@wp.func(inline=True)
def slot_terms(ei: wp.vec4i, a: int, q1: wp.vec3, q2: wp.vec3, q3: wp.vec3, q4: wp.vec3, rest: wp.vec2, kk: wp.vec2):
    """Gradient [N] and PSD 3 x 3 block of one element's energy with respect to its vertex in slot ``a``."""
    es, f, K = stretch_terms(q1, q2, rest[0], kk[0])
    g = wp.vec3(0.0, 0.0, 0.0)
    H = wp.mat33(0.0)
    if a == 0:
        g = f
        H = K
    elif a == 1:
        g = -f
        H = K
    if ei[2] >= 0:
        eb, kc, g1, g2, g3, g4 = hinge_terms(q1, q2, q3, q4, rest[1], kk[1])
        ga = g1
        if a == 1:
            ga = g2
        elif a == 2:
            ga = g3
        elif a == 3:
            ga = g4
        g += ga * kc
        H += wp.outer(ga, ga) * kk[1]
    return g, H


@wp.func
def sweep(sm: StaticModel, sc: StaticControl, wk: StaticWork, x: wp.array[wp.vec3], b: int, lane: int, bd: int,
          s: float, cap: float):
    """One Gauss-Seidel sweep of local Newton steps in vertex-colour order; returns (the largest move [m], the
    largest displacement from rest [m])."""
    n = sm.scene_vertex_count
    move = float(0.0)
    peak = float(0.0)
    eye = wp.identity(n=3, dtype=float)
    for k in range(sm.vcolour_start.shape[0] - 1):
        for j in range(sm.vcolour_start[k] + lane, sm.vcolour_start[k + 1], bd):
            il = sm.vcolour_vertex[j]
            i = b * n + il
            if is_free(sm, i) == 0:
                continue
            p = x[i]
            E, G, kt = vertex_terms(sm, sc, i, p)
            P, Gc, Hc, deep, change = vertex_contact(sm, sc, wk, i, b, p, s, 0)
            G += Gc
            H = eye * kt + Hc
            for inc in range(sm.inc_start[il], sm.inc_start[il + 1]):
                code = sm.inc_code[inc]
                c = b * sm.scene_element_count + code / 4
                ei = sm.elem_v[c]
                g, he = slot_terms(ei, code % 4, x[ei[0]], x[ei[1]], x[wp.max(ei[2], 0)], x[wp.max(ei[3], 0)],
                                   sm.elem_rest[elem_global(sm, code / 4, b)], wk.elem_k[c])
                G += g
                H += he
            dx = -(block_inverse(H) * G)
            dl = wp.length(dx)
            if dl > cap:
                dx = dx * (cap / dl)
                dl = cap
            x[i] = p + dx
            move = wp.max(move, dl)
            peak = wp.max(peak, wp.length(p + dx - sm.rest[i]))
        scene_sync(wk, b)
    unused, move_all, peak_all, none = scene_reduce(wk, b, wp.float64(0.0), move, peak, 0.0)
    return move_all, peak_all


@wp.func
def chebyshev(sm: StaticModel, wk: StaticWork, x: wp.array[wp.vec3], b: int, lane: int, bd: int, omega: float):
    """x <- omega (x - x_base) + x_base, then x_base <- x_prev, x_prev <- x (x_base holds iterate k - 2)."""
    n = sm.scene_vertex_count
    for il in range(lane, n, bd):
        i = b * n + il
        if is_free(sm, i) == 0:
            continue
        xn = (x[i] - wk.x_base[i]) * omega + wk.x_base[i]
        wk.x_base[i] = wk.x_prev[i]
        wk.x_prev[i] = xn
        x[i] = xn
    scene_sync(wk, b)


@wp.kernel
def solve_vbd(
    sm: StaticModel,
    sc: StaticControl,
    wk: StaticWork,
    block_dim: int,
    increments: int,
    max_iterations: int,
    max_outer: int,
    tol: float,
    rtol: float,
    tol_contact: float,
    spectral_radius: float,
    cap: float,
    rho_scale: float,
    # State (in place):
    x: wp.array[wp.vec3],
):
    """The quasi-static solve of scene tid / (block_dim x wk.group) by VBD sweeps (module docstring), in place on
    ``x``."""
    tid = wp.tid()
    bd = block_dim * wk.group
    b = tid / bd
    lane = tid - b * bd
    if wk.bad[b, 0] != 0:
        return
    setup_pass(sm, sc, wk, b, lane, bd, rho_scale)
    n = sm.scene_vertex_count
    total = int(0)
    outer = int(0)
    move = float(0.0)
    deep = float(0.0)
    peak = float(0.0)
    converged = int(1)
    for k in range(increments):
        s = float(k + 1) / float(increments)
        start_increment(sm, sc, wk, x, b, lane, bd, s)
        for il in range(lane, n, bd):
            wk.x_base[b * n + il] = x[b * n + il]
            wk.x_prev[b * n + il] = x[b * n + il]
        scene_sync(wk, b)
        omega = float(1.0)
        sweeps = int(0)
        done = int(0)
        while done == 0 and total < max_iterations:
            move, peak = sweep(sm, sc, wk, x, b, lane, bd, s, cap)
            total += 1
            sweeps += 1
            if spectral_radius > 0.0:
                r2 = spectral_radius * spectral_radius
                if sweeps == 2:
                    omega = 2.0 / (2.0 - r2)
                elif sweeps > 2:
                    omega = 4.0 / (4.0 - r2 * omega)
                chebyshev(sm, wk, x, b, lane, bd, omega)
            deep, change = update_multipliers(sm, sc, wk, x, b, lane, bd, s)
            tol_step = wp.max(tol, rtol * peak)
            if move <= tol_step and change <= wp.max(tol_contact, rtol * peak):
                done = 1
        outer += sweeps
        if done == 0:
            converged = 0
    if lane == 0:
        wk.stat[b, STAT_ITERATIONS] = float(total)
        wk.stat[b, STAT_OUTER] = float(outer)
        wk.stat[b, STAT_STEP] = move
        wk.stat[b, STAT_VIOLATION] = deep
        wk.stat[b, STAT_CONVERGED] = float(converged)
