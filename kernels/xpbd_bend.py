"""Bending constraint of the paper's Eq. 18: dihedral angle of two adjacent triangles, XPBD.

Quad (p1, p2, p3, p4): p1-p2 is the shared edge e = p2 - p1, triangle A = (p1, p2, p3),
triangle B = (p2, p1, p4), with area normals nA = e x (p3 - p1), nB = (p1 - p2) x (p4 - p2).
theta = atan2((nA x nB) . e/|e|, nA . nB) is 0 for a flat hinge and robust there.
Exact gradient (Bridson et al. 2003, "Simulation of clothing with folds and wrinkles"):
    g3 = -|e| nA / |nA|^2,   g4 = -|e| nB / |nB|^2,
    g1 = -(1 - t3) g3 - (1 - t4) g4,   g2 = -t3 g3 - t4 g4,
with t_k = (p_k - p1) . e / |e|^2 (verified against finite differences in the tests).
"""

import warp as wp

MIN_AREA2 = wp.constant(1.0e-20)
"""|n|^2 [m^4] (squared doubled triangle area) below which the element passes skip a hinge (no direction)."""


@wp.func
def fast_atan2(y: float, x: float):
    """atan2(y, x) [rad] by range reduction and an odd degree-15 polynomial (max error 1.5e-7 rad in float32).

    About twice as fast as the libm call on CPU; differentiable (its derivative is within 1e-6
    relative of 1 / (1 + a^2)). The polynomial in t = a^2 is evaluated by Estrin's scheme
    (pairs, then t^2, t^4), whose dependency chain is a third of Horner's: the CPU solver's
    element projection waits on this chain.
    """
    ax = wp.abs(x)
    ay = wp.abs(y)
    mx = wp.max(ax, ay)
    mn = wp.min(ax, ay)
    r = float(0.0)
    if mx > 0.0:
        a = mn / mx
        t = a * a
        t2 = t * t
        t4 = t2 * t2
        p01 = 0.9999993443489075 - 0.33329859375953674 * t
        p23 = 0.19946566224098206 - 0.1390863060951233 * t
        p45 = 0.09642202407121658 - 0.055912431329488754 * t
        p67 = 0.021863048896193504 - 0.004054596647620201 * t
        r = ((p01 + p23 * t2) + (p45 + p67 * t2) * t4) * a
        if ay > ax:
            r = 1.5707963267948966 - r
        if x < 0.0:
            r = 3.141592653589793 - r
        if y < 0.0:
            r = -r
    return r


@wp.func
def dihedral_angle(p1: wp.vec3, p2: wp.vec3, p3: wp.vec3, p4: wp.vec3):
    """Signed dihedral angle [rad] of the hinge (Eq. 18) and |nA|^2, |nB|^2, |e|^2."""
    e = p2 - p1
    na = wp.cross(e, p3 - p1)
    nb = wp.cross(p1 - p2, p4 - p2)
    e2 = wp.dot(e, e)
    elen = wp.sqrt(wp.max(e2, 1.0e-30))
    s = wp.dot(wp.cross(na, nb), e) / elen
    c = wp.dot(na, nb)
    return fast_atan2(s, c), wp.dot(na, na), wp.dot(nb, nb), e2


@wp.func
def wrap_angle(a: float):
    """Wrap an angle [rad] to (-pi, pi]."""
    pi = 3.14159265358979
    r = a
    if r > pi:
        r = r - 2.0 * pi
    if r <= -pi:
        r = r + 2.0 * pi
    return r


@wp.func
def bend_correction(
    p1: wp.vec3,
    p2: wp.vec3,
    p3: wp.vec3,
    p4: wp.vec3,
    w1: float,
    w2: float,
    w3: float,
    w4: float,
    theta0: float,
    alpha_t: float,
    lam: float,
    min_area2: float,
):
    """XPBD correction of one hinge (Eq. 18): returns (dp1, dp2, dp3, dp4, dlambda).

    Skipped (zero) when a triangle's squared doubled area |n|^2 < ``min_area2`` [m^4].
    """
    zero = wp.vec3(0.0, 0.0, 0.0)
    # dihedral_angle inlined so the normals are computed once
    e = p2 - p1
    na = wp.cross(e, p3 - p1)
    nb = wp.cross(p1 - p2, p4 - p2)
    e2 = wp.dot(e, e)
    na2 = wp.dot(na, na)
    nb2 = wp.dot(nb, nb)
    if na2 < min_area2 or nb2 < min_area2 or e2 < 1.0e-24:
        return zero, zero, zero, zero, 0.0
    elen = wp.sqrt(e2)
    inv_e2 = 1.0 / e2
    theta = fast_atan2(wp.dot(wp.cross(na, nb), e) / elen, wp.dot(na, nb))
    g3 = na * (-elen / na2)
    g4 = nb * (-elen / nb2)
    t3 = wp.dot(p3 - p1, e) * inv_e2
    t4 = wp.dot(p4 - p1, e) * inv_e2
    g1 = g3 * (t3 - 1.0) + g4 * (t4 - 1.0)
    g2 = g3 * (-t3) + g4 * (-t4)
    denom = (
        w1 * wp.dot(g1, g1) + w2 * wp.dot(g2, g2) + w3 * wp.dot(g3, g3) + w4 * wp.dot(g4, g4) + alpha_t
    )
    if denom <= 1.0e-30:
        return zero, zero, zero, zero, 0.0
    c = wrap_angle(theta - theta0)
    dlam = (-c - alpha_t * lam) / denom
    return g1 * (w1 * dlam), g2 * (w2 * dlam), g3 * (w3 * dlam), g4 * (w4 * dlam), dlam


@wp.kernel
def eval_dihedral(
    # Model:
    bends: wp.array[wp.vec4i],
    # State in:
    q_in: wp.array[wp.vec3],
    # State out:
    theta_out: wp.array[float],
):
    """theta_out[c] = dihedral angle [rad] of hinge c (rest angles at finalize, tests)."""
    c = wp.tid()
    b = bends[c]
    theta, na2, nb2, e2 = dihedral_angle(q_in[b[0]], q_in[b[1]], q_in[b[2]], q_in[b[3]])
    theta_out[c] = theta
