"""One element's XPBD correction (paper Eq. 17, 18) and its hand-written adjoint.

An element is an edge (p1, p2) with its stretch constraint and, for an interior edge, the hinge of the two
triangles that share it (kernels/xpbd_solve.py). Every solver path projects it with :func:`element_correction`.

Its correction is d_k = w_k g_k dlambda, g the exact gradient of the dihedral angle (Bridson et al. 2003), so its
adjoint needs the derivative of g. Warp's generated reverse of it cost 3.1x the element pass on the CPU (2.67 ms
against 0.86 ms for the default head's 14,934 elements); :func:`adj_element_correction`, registered in its place
with ``wp.func_grad``, recomputes the forward once and reverses it by hand, sharing its scalars (|e|,
1/|nA|^2, ...): 1.77 ms. It follows ``element_correction`` from the bottom up. atan2's derivative is the exact
one, x/(x^2+y^2) and -y/(x^2+y^2), where the forward uses :func:`~decafsim.kernels.xpbd_bend.fast_atan2` (whose
derivative is within 1e-6 relative of it). Inverse masses and rest values are constants of the model: no adjoint
is formed for them. Tested against Warp's generated reverse (tests/test_element_adjoint.py), and whole taped
rollouts against central differences (tests/test_solver_grad.py).
"""

import warp as wp

from decafsim.kernels.xpbd_bend import MIN_AREA2, fast_atan2, wrap_angle
from decafsim.kernels.static_energy import hinge_terms


@wp.func(inline=True)
def element_correction(
    e: wp.vec4i,
    q1: wp.vec3,
    q2: wp.vec3,
    q3: wp.vec3,
    q4: wp.vec3,
    w1: float,
    w2: float,
    w3: float,
    w4: float,
    rest: wp.vec2,
    alpha_t: wp.vec2,
    lam: wp.vec2,
):
    """Corrections of one element: stretch of (p1, p2) plus the hinge if e[2] >= 0: (dp1..dp4, dlambda).

    The stretch part is :func:`~decafsim.kernels.xpbd_stretch.stretch_correction` (Eq. 17),
    the hinge part :func:`~decafsim.kernels.xpbd_bend.bend_correction` (Eq. 18), fused: the
    edge vector, its length and 1 / length are shared, the hinge's gradient norms are
    formed from scalars (|g3|^2 = |e|^2 / |nA|^2, |g4|^2 = |e|^2 / |nB|^2,
    g3 . g4 = |e|^2 nA . nB / (|nA|^2 |nB|^2)) and atan2(y / |e|, x) is taken as
    atan2(y, x |e|), so one element costs 6 divisions and 1 square root instead of 11.
    """
    zero = wp.vec3(0.0, 0.0, 0.0)
    d = q1 - q2
    e2 = wp.dot(d, d)
    length = wp.sqrt(e2)
    wsum = w1 + w2
    if length < 1.0e-12:
        # degenerate edge: neither constraint has a direction (both passes return zero)
        return zero, zero, zero, zero, wp.vec2(0.0, 0.0)
    inv_len = 1.0 / length
    dls = float(0.0)
    if wsum + alpha_t[0] > 0.0:
        # times the reciprocal, not a division: CUDA's IEEE division takes a slow subroutine when its
        # quick check (FCHK) fails, which it did for 81 % of the default head's stretch divisions (ncu,
        # most likely the zero dividend of an element at rest); 1 / x has no such path
        dls = (-(length - rest[0]) - alpha_t[0] * lam[0]) * (1.0 / (wsum + alpha_t[0]))
    cs = dls * inv_len
    if e[2] < 0:
        return (d * cs) * w1, (d * cs) * (-w2), zero, zero, wp.vec2(dls, 0.0)
    # both from the same positions (independent, so the CPU overlaps them): the stretch
    # gradient lies along the edge and the hinge gradient at p1, p2 across it, so the sum is
    # (to first order) what projecting one after the other gives
    ev = q2 - q1
    na = wp.cross(ev, q3 - q1)
    nb = wp.cross(d, q4 - q2)
    na2 = wp.dot(na, na)
    nb2 = wp.dot(nb, nb)
    if na2 < MIN_AREA2 or nb2 < MIN_AREA2 or e2 < 1.0e-24:
        return (d * cs) * w1, (d * cs) * (-w2), zero, zero, wp.vec2(dls, 0.0)
    cosn = wp.dot(na, nb)
    theta = fast_atan2(wp.dot(wp.cross(na, nb), ev), cosn * length)
    inv_na2 = 1.0 / na2
    inv_nb2 = 1.0 / nb2
    inv_e2 = inv_len * inv_len
    t3 = wp.dot(q3 - q1, ev) * inv_e2
    t4 = wp.dot(q4 - q1, ev) * inv_e2
    u3 = t3 - 1.0
    u4 = t4 - 1.0
    ga = e2 * inv_na2
    gb = e2 * inv_nb2
    gx = cosn * ga * inv_nb2
    g1sq = u3 * u3 * ga + u4 * u4 * gb + 2.0 * u3 * u4 * gx
    g2sq = t3 * t3 * ga + t4 * t4 * gb + 2.0 * t3 * t4 * gx
    denom = w1 * g1sq + w2 * g2sq + w3 * ga + w4 * gb + alpha_t[1]
    if denom <= 1.0e-30:
        return (d * cs) * w1, (d * cs) * (-w2), zero, zero, wp.vec2(dls, 0.0)
    dlb = (-wrap_angle(theta - rest[1]) - alpha_t[1] * lam[1]) * (1.0 / denom)
    k3 = -length * inv_na2 * dlb
    k4 = -length * inv_nb2 * dlb
    d1 = (na * (k3 * u3) + nb * (k4 * u4) + d * cs) * w1
    d2 = (na * (k3 * t3) + nb * (k4 * t4) + d * cs) * (-w2)
    return d1, d2, na * (k3 * w3), nb * (k4 * w4), wp.vec2(dls, dlb)


@wp.func(inline=True)
def element_force(
    e: wp.vec4i,
    q1: wp.vec3,
    q2: wp.vec3,
    q3: wp.vec3,
    q4: wp.vec3,
    w1: float,
    w2: float,
    w3: float,
    w4: float,
    lam: wp.vec2,
):
    """Displacements w_k grad_k C lambda of one element's multipliers at the given positions (dp1..dp4); the hinge's
    gradient is :func:`~decafsim.kernels.static_energy.hinge_terms`' (zero on a degenerate triangle)."""
    zero = wp.vec3(0.0, 0.0, 0.0)
    d = q1 - q2
    length = wp.length(d)
    if length < 1.0e-12:
        return zero, zero, zero, zero
    gs = d * (lam[0] / length)
    d1 = gs * w1
    d2 = gs * (-w2)
    d3 = zero
    d4 = zero
    if e[2] >= 0 and lam[1] != 0.0:
        _energy, _kc, g1, g2, g3, g4 = hinge_terms(q1, q2, q3, q4, 0.0, 0.0)
        d1 = d1 + g1 * (lam[1] * w1)
        d2 = d2 + g2 * (lam[1] * w2)
        d3 = g3 * (lam[1] * w3)
        d4 = g4 * (lam[1] * w4)
    return d1, d2, d3, d4


@wp.func
def element_stiffness_diag(e: wp.vec4i, q1: wp.vec3, q2: wp.vec3, q3: wp.vec3, q4: wp.vec3, alpha_t: wp.vec2):
    """sum_c |grad_k C|^2 / alpha_t of the element's constraints at each of its vertices k (vec4)."""
    out = wp.vec4(0.0, 0.0, 0.0, 0.0)
    if alpha_t[0] > 0.0:
        out = wp.vec4(1.0 / alpha_t[0], 1.0 / alpha_t[0], 0.0, 0.0)
    if e[2] >= 0 and alpha_t[1] > 0.0:
        _energy, _kc, g1, g2, g3, g4 = hinge_terms(q1, q2, q3, q4, 0.0, 0.0)
        ib = 1.0 / alpha_t[1]
        out = out + wp.vec4(wp.dot(g1, g1) * ib, wp.dot(g2, g2) * ib, wp.dot(g3, g3) * ib, wp.dot(g4, g4) * ib)
    return out


@wp.func_grad(element_correction)
def adj_element_correction(
    e: wp.vec4i,
    q1: wp.vec3,
    q2: wp.vec3,
    q3: wp.vec3,
    q4: wp.vec3,
    w1: float,
    w2: float,
    w3: float,
    w4: float,
    rest: wp.vec2,
    alpha_t: wp.vec2,
    lam: wp.vec2,
    adj_d1: wp.vec3,
    adj_d2: wp.vec3,
    adj_d3: wp.vec3,
    adj_d4: wp.vec3,
    adj_dl: wp.vec2,
):
    """Reverse of :func:`element_correction`: from the adjoints of its outputs (dp1..dp4, dlambda) adds those of
    (q1, q2, q3, q4, alpha_t, lambda); see the module docstring."""
    zero = wp.vec3(0.0, 0.0, 0.0)
    g1 = zero
    g2 = zero
    g3 = zero
    g4 = zero
    ga = wp.vec2(0.0, 0.0)
    gl = wp.vec2(0.0, 0.0)
    d = q1 - q2
    e2 = wp.dot(d, d)
    length = wp.sqrt(e2)
    if length < 1.0e-12:
        return  # neither constraint has a direction: the correction is zero around here
    inv_len = 1.0 / length
    wsum = w1 + w2
    dls = float(0.0)
    r_s = float(0.0)
    n_s = float(0.0)
    if wsum + alpha_t[0] > 0.0:
        r_s = 1.0 / (wsum + alpha_t[0])
        n_s = -(length - rest[0]) - alpha_t[0] * lam[0]
        dls = n_s * r_s
    cs = dls * inv_len
    # adjoints of the shared edge quantities (d = q1 - q2 = -ev, |e|, |e|^2), filled by both constraints; first the
    # stretch outputs d1 += w1 cs d, d2 -= w2 cs d
    bw1 = adj_d1 * w1
    bw2 = adj_d2 * w2
    adj_cs = wp.dot(bw1 - bw2, d)
    adj_d = (bw1 - bw2) * cs
    adj_len = float(0.0)
    adj_e2 = float(0.0)
    if e[2] >= 0:
        ev = q2 - q1
        p3 = q3 - q1
        p4 = q4 - q2
        p41 = q4 - q1
        na = wp.cross(ev, p3)
        nb = wp.cross(d, p4)
        na2 = wp.dot(na, na)
        nb2 = wp.dot(nb, nb)
        if not (na2 < MIN_AREA2 or nb2 < MIN_AREA2 or e2 < 1.0e-24):
            cosn = wp.dot(na, nb)
            m = wp.cross(na, nb)
            y = wp.dot(m, ev)
            x = cosn * length
            theta = fast_atan2(y, x)
            inv_na2 = 1.0 / na2
            inv_nb2 = 1.0 / nb2
            inv_e2 = inv_len * inv_len
            s3 = wp.dot(p3, ev)
            s4 = wp.dot(p41, ev)
            t3 = s3 * inv_e2
            t4 = s4 * inv_e2
            u3 = t3 - 1.0
            u4 = t4 - 1.0
            gam_a = e2 * inv_na2
            gam_b = e2 * inv_nb2
            gx = cosn * gam_a * inv_nb2
            g1sq = u3 * u3 * gam_a + u4 * u4 * gam_b + 2.0 * u3 * u4 * gx
            g2sq = t3 * t3 * gam_a + t4 * t4 * gam_b + 2.0 * t3 * t4 * gx
            denom = w1 * g1sq + w2 * g2sq + w3 * gam_a + w4 * gam_b + alpha_t[1]
            if denom > 1.0e-30:
                r_b = 1.0 / denom
                n_b = -wrap_angle(theta - rest[1]) - alpha_t[1] * lam[1]
                dlb = n_b * r_b
                k3 = -length * inv_na2 * dlb
                k4 = -length * inv_nb2 * dlb
                # outputs: d1 = w1 (k3 u3 na + k4 u4 nb), d2 = -w2 (k3 t3 na + k4 t4 nb), d3 = w3 k3 na, d4 = w4 k4 nb
                va = bw1 * u3 - bw2 * t3 + adj_d3 * w3
                vb = bw1 * u4 - bw2 * t4 + adj_d4 * w4
                adj_na = va * k3
                adj_nb = vb * k4
                adj_k3 = wp.dot(na, va)
                adj_k4 = wp.dot(nb, vb)
                adj_u3 = k3 * wp.dot(na, bw1)
                adj_u4 = k4 * wp.dot(nb, bw1)
                adj_t3 = -k3 * wp.dot(na, bw2)
                adj_t4 = -k4 * wp.dot(nb, bw2)
                # k3 = -|e| dlb / |nA|^2, k4 = -|e| dlb / |nB|^2
                adj_dlb = adj_dl[1] - length * (adj_k3 * inv_na2 + adj_k4 * inv_nb2)
                adj_len = -dlb * (adj_k3 * inv_na2 + adj_k4 * inv_nb2)
                adj_inv_na2 = -length * dlb * adj_k3
                adj_inv_nb2 = -length * dlb * adj_k4
                # dlb = (-wrap(theta - theta0) - at lambda) / denom
                adj_nb_ = adj_dlb * r_b
                adj_denom = -adj_dlb * dlb * r_b
                adj_theta = -adj_nb_
                ga = wp.vec2(0.0, adj_denom - adj_nb_ * lam[1])
                gl = wp.vec2(0.0, -adj_nb_ * alpha_t[1])
                # denom = w1 |g1|^2 + w2 |g2|^2 + w3 |g3|^2 + w4 |g4|^2 + at
                a1s = w1 * adj_denom
                a2s = w2 * adj_denom
                adj_u3 += a1s * 2.0 * (u3 * gam_a + u4 * gx)
                adj_u4 += a1s * 2.0 * (u4 * gam_b + u3 * gx)
                adj_t3 += a2s * 2.0 * (t3 * gam_a + t4 * gx)
                adj_t4 += a2s * 2.0 * (t4 * gam_b + t3 * gx)
                adj_gx = 2.0 * (a1s * u3 * u4 + a2s * t3 * t4)
                adj_ga = w3 * adj_denom + a1s * u3 * u3 + a2s * t3 * t3 + adj_gx * cosn * inv_nb2
                adj_gb = w4 * adj_denom + a1s * u4 * u4 + a2s * t4 * t4
                adj_cosn = adj_gx * gam_a * inv_nb2
                adj_inv_nb2 += adj_gx * cosn * gam_a + adj_gb * e2
                adj_inv_na2 += adj_ga * e2
                adj_e2 = adj_ga * inv_na2 + adj_gb * inv_nb2
                # t = s inv_e2, u = t - 1, inv_e2 = inv_len^2
                adj_t3 += adj_u3
                adj_t4 += adj_u4
                adj_inv_len = 2.0 * inv_len * (adj_t3 * s3 + adj_t4 * s4)
                adj_len += -adj_inv_len * inv_e2
                adj_p3 = ev * (adj_t3 * inv_e2)
                adj_p41 = ev * (adj_t4 * inv_e2)
                adj_ev = p3 * (adj_t3 * inv_e2) + p41 * (adj_t4 * inv_e2)
                # theta = atan2(y, x), y = (nA x nB) . e, x = (nA . nB) |e|
                r2 = x * x + y * y
                adj_y = adj_theta * x / r2
                adj_x = -adj_theta * y / r2
                adj_cosn += adj_x * length
                adj_len += adj_x * cosn
                adj_ev += m * adj_y
                adj_m = ev * adj_y
                adj_na += wp.cross(nb, adj_m) + nb * adj_cosn - na * (2.0 * adj_inv_na2 * inv_na2 * inv_na2)
                adj_nb += wp.cross(adj_m, na) + na * adj_cosn - nb * (2.0 * adj_inv_nb2 * inv_nb2 * inv_nb2)
                # nA = ev x p3, nB = d x p4
                adj_ev += wp.cross(p3, adj_na)
                adj_p3 += wp.cross(adj_na, ev)
                adj_d += wp.cross(p4, adj_nb)
                adj_p4 = wp.cross(adj_nb, d)
                adj_d -= adj_ev
                g3 = adj_p3
                g4 = adj_p4 + adj_p41
                g1 = -adj_p3 - adj_p41
                g2 = -adj_p4
    # stretch: cs = dls / |e|, dls = (-(|e| - l0) - at lambda) / (w1 + w2 + at)
    adj_dls = adj_dl[0] + adj_cs * inv_len
    adj_len += -adj_cs * dls * inv_len * inv_len
    if r_s > 0.0:
        adj_ns = adj_dls * r_s
        adj_len -= adj_ns
        ga = wp.vec2(-adj_ns * lam[0] - adj_dls * n_s * r_s * r_s, ga[1])
        gl = wp.vec2(-adj_ns * alpha_t[0], gl[1])
    # |e| = sqrt(e2), e2 = d . d
    adj_d += d * (adj_len * inv_len + 2.0 * adj_e2)
    g1 += adj_d
    g2 -= adj_d
    wp.adjoint[q1] += g1
    wp.adjoint[q2] += g2
    wp.adjoint[q3] += g3
    wp.adjoint[q4] += g4
    wp.adjoint[alpha_t] += ga
    wp.adjoint[lam] += gl
