"""The energy the XPBD constraints define, per element and per vertex, for the quasi-static solve
(``decafsim.solvers.static``): its value, gradient and a positive semi-definite Hessian (paper Sec. 4.3).

XPBD with compliance alpha is the implicit integration of the potential C^2 / (2 alpha) (Macklin et al. 2016),
so its rest state minimises::

    E(x) = sum_e C_s^2 / (2 alpha_s) + C_b^2 / (2 alpha_b)       stretch (Eq. 17) and hinge (Eq. 18) of element e
         + sum_i w_i / (2 c_i) |x_i - t_i|^2 - m_i g . x_i      tracking (Eq. 20, c = track_compliance) and gravity

subject to the contacts (Eq. 19) g(x_i) = phi(x_i) - thickness >= 0 of every hand and mesh collider, which
:func:`al_term` turns into augmented-Lagrangian terms (Powell-Hestenes-Rockafellar) (mu^2 - lambda^2) / (2 rho),
mu = max(0, lambda - rho g). The geometry is the solver's: C_s = |x_1 - x_2| - l0, the signed dihedral angle of
:func:`~decafsim.kernels.xpbd_bend.dihedral_angle` (its ``fast_atan2``, ``wrap_angle`` and ``MIN_AREA2`` guard:
a hinge with a degenerate triangle has no bending term, as in the XPBD passes) with Bridson et al.'s (2003)
exact gradient, the compliance of :func:`~decafsim.kernels.xpbd_frame.element_alpha`. The Hessian blocks are
projected to be positive semi-definite (Teran et al. 2005): a compressed edge keeps only its axial stiffness,
the hinge its Gauss-Newton term k grad(theta) grad(theta)^T, a contact rho grad(g) grad(g)^T.
"""

import warp as wp

from decafsim.kernels.capsule_sweep import hand_sdf_lerp, inside_box
from decafsim.kernels.xpbd_bend import MIN_AREA2, fast_atan2, wrap_angle
from decafsim.kernels.xpbd_frame import capsule_sweep_box, padded_hand_box

wp.set_module_options({"enable_backward": False})

NOT_FOUND = wp.constant(1.0e10)
"""Constraint value g [m] of a vertex no collider can reach (outside the hand's box, beyond the mesh's reach)."""


@wp.func(inline=True)
def stretch_terms(q1: wp.vec3, q2: wp.vec3, l0: float, k: float):
    """Stretch of Eq. 17 with stiffness k = 1 / alpha [N/m]: (energy [J], dE/dq1 = -dE/dq2 [N], PSD block K).

    E = k/2 (|q1 - q2| - l0)^2; K = k (n n^T (1 - c) + c I), c = max(0, 1 - l0 / |q1 - q2|) (the exact block
    with the transverse term of a compressed edge dropped). A zero-length edge has no direction: (0, 0, 0), as
    in the XPBD passes and the reference.
    """
    d = q1 - q2
    length = wp.sqrt(wp.dot(d, d))
    if length < 1.0e-12:
        return float(0.0), wp.vec3(0.0, 0.0, 0.0), wp.mat33(0.0)
    c = length - l0
    n = d * (1.0 / length)
    t = wp.max(c / length, 0.0)
    K = wp.outer(n, n) * (k * (1.0 - t)) + wp.identity(n=3, dtype=float) * (k * t)
    return 0.5 * k * c * c, n * (k * c), K


@wp.func(inline=True)
def hinge_terms(q1: wp.vec3, q2: wp.vec3, q3: wp.vec3, q4: wp.vec3, theta0: float, k: float):
    """Hinge of Eq. 18 with stiffness k = 1 / alpha [N m]: (energy [J], k C [N m], grad theta at q1..q4 [1/m]).

    theta as :func:`~decafsim.kernels.xpbd_bend.dihedral_angle` (e = q2 - q1, nA = e x (q3 - q1),
    nB = (q1 - q2) x (q4 - q2)), C = wrap(theta - theta0); the gradient of Bridson et al. 2003 (the one the
    XPBD element correction projects along). Zero when a triangle is degenerate (|n|^2 < MIN_AREA2).
    """
    zero = wp.vec3(0.0, 0.0, 0.0)
    e = q2 - q1
    na = wp.cross(e, q3 - q1)
    nb = wp.cross(q1 - q2, q4 - q2)
    e2 = wp.dot(e, e)
    na2 = wp.dot(na, na)
    nb2 = wp.dot(nb, nb)
    if na2 < MIN_AREA2 or nb2 < MIN_AREA2 or e2 < 1.0e-24:
        return float(0.0), float(0.0), zero, zero, zero, zero
    el = wp.sqrt(e2)
    theta = fast_atan2(wp.dot(wp.cross(na, nb), e) / el, wp.dot(na, nb))
    c = wrap_angle(theta - theta0)
    g3 = na * (-el / na2)
    g4 = nb * (-el / nb2)
    t3 = wp.dot(q3 - q1, e) / e2
    t4 = wp.dot(q4 - q1, e) / e2
    g1 = g3 * (t3 - 1.0) + g4 * (t4 - 1.0)
    g2 = -(g3 * t3 + g4 * t4)
    return 0.5 * k * c * c, k * c, g1, g2, g3, g4


@wp.func
def fast_atan2_64(y: wp.float64, x: wp.float64):
    """:func:`~decafsim.kernels.xpbd_bend.fast_atan2` (the solver's polynomial, within 1.5e-7 rad of atan2) in
    float64: the line search's energy then has the angle the float32 gradient differentiates, without its
    rounding (and costs a fraction of libm's atan2)."""
    ax = wp.abs(x)
    ay = wp.abs(y)
    mx = wp.max(ax, ay)
    mn = wp.min(ax, ay)
    r = wp.float64(0.0)
    if mx > wp.float64(0.0):
        a = mn / mx
        t = a * a
        t2 = t * t
        t4 = t2 * t2
        p01 = wp.float64(0.9999993443489075) - wp.float64(0.33329859375953674) * t
        p23 = wp.float64(0.19946566224098206) - wp.float64(0.1390863060951233) * t
        p45 = wp.float64(0.09642202407121658) - wp.float64(0.055912431329488754) * t
        p67 = wp.float64(0.021863048896193504) - wp.float64(0.004054596647620201) * t
        r = ((p01 + p23 * t2) + (p45 + p67 * t2) * t4) * a
        if ay > ax:
            r = wp.float64(1.5707963267948966) - r
        if x < wp.float64(0.0):
            r = wp.float64(3.141592653589793) - r
        if y < wp.float64(0.0):
            r = -r
    return r


@wp.func(inline=True)
def element_energy64(e: wp.vec4i, q1: wp.vec3, q2: wp.vec3, q3: wp.vec3, q4: wp.vec3, rest: wp.vec2, k: wp.vec2):
    """Energy [J] of one element (stretch + hinge when e[2] >= 0) in float64 from float32 positions: the line
    search compares energies whose difference is far below float32 rounding of the terms near the minimum (the
    same terms as :func:`stretch_terms` and :func:`hinge_terms`, theta by :func:`fast_atan2_64`)."""
    p1 = wp.vec3d(q1)
    p2 = wp.vec3d(q2)
    d = p1 - p2
    length = wp.sqrt(wp.dot(d, d))
    en = wp.float64(0.0)
    if length >= wp.float64(1.0e-12):
        c = length - wp.float64(rest[0])
        en = wp.float64(0.5) * wp.float64(k[0]) * c * c
    if e[2] < 0:
        return en
    p3 = wp.vec3d(q3)
    p4 = wp.vec3d(q4)
    ev = p2 - p1
    na = wp.cross(ev, p3 - p1)
    nb = wp.cross(p1 - p2, p4 - p2)
    e2 = wp.dot(ev, ev)
    if wp.dot(na, na) < wp.float64(MIN_AREA2) or wp.dot(nb, nb) < wp.float64(MIN_AREA2) or e2 < wp.float64(1.0e-24):
        return en
    theta = fast_atan2_64(wp.dot(wp.cross(na, nb), ev) / wp.sqrt(e2), wp.dot(na, nb))
    pi = wp.float64(3.14159265358979)
    cb = theta - wp.float64(rest[1])
    if cb > pi:
        cb = cb - wp.float64(2.0) * pi
    if cb <= -pi:
        cb = cb + wp.float64(2.0) * pi
    return en + wp.float64(0.5) * wp.float64(k[1]) * cb * cb


BLOCK_FLOOR = wp.constant(1.0e-7)
"""Floor of a vertex block's eigenvalues in units of its trace (:func:`block_inverse`)."""


@wp.func
def block_inverse(D: wp.mat33):
    """(D + BLOCK_FLOOR tr(D) I)^-1 of a positive semi-definite 3 x 3 block (a vertex's diagonal block), inverted
    in float64: positive definite however ill-conditioned D is. A sliver triangle's hinge term sqrt(k_b) grad theta
    makes a block of eigenvalues ~1e2 and ~1e9 N/m (3.8e9 at a fingertip on the pressed default head); its float32
    sum carries ~1e2 N/m of rounding and a float32 cofactor inverse of it came out indefinite, so the conjugate
    gradients broke down at once (r . M^-1 r < 0: no step, the stage ended as if converged). The floor lies just
    above float32's rounding of the trace (1e-7 x tr against 6e-8) and bounds the condition of the float32 result
    by 1e7; the inverse itself is taken in float64."""
    Dd = wp.mat33d(wp.float64(D[0, 0]), wp.float64(D[0, 1]), wp.float64(D[0, 2]),
                   wp.float64(D[1, 0]), wp.float64(D[1, 1]), wp.float64(D[1, 2]),
                   wp.float64(D[2, 0]), wp.float64(D[2, 1]), wp.float64(D[2, 2]))
    floor = wp.float64(BLOCK_FLOOR) * (Dd[0, 0] + Dd[1, 1] + Dd[2, 2]) + wp.float64(1.0e-30)
    for k in range(3):
        Dd[k, k] = Dd[k, k] + floor
    Id = wp.inverse(Dd)
    return wp.mat33(float(Id[0, 0]), float(Id[0, 1]), float(Id[0, 2]), float(Id[1, 0]), float(Id[1, 1]),
                    float(Id[1, 2]), float(Id[2, 0]), float(Id[2, 1]), float(Id[2, 2]))


@wp.func(inline=True)
def track_stiffness(i: int, free: int, weight: wp.array[float], compliance: wp.array[float]):
    """Tracking stiffness w_i / c_i [N/m] of Eq. 20 (0: off, or a pinned vertex)."""
    w = weight[i]
    if free == 0 or w == 0.0:
        return float(0.0)
    return w / compliance[i]


@wp.func(inline=True)
def al_term(g: float, grad: wp.vec3, lam: float, rho: float):
    """Augmented-Lagrangian term of one contact g(x) >= 0 (Eq. 19): (energy [J], gradient [N], PSD block, mu [N]).

    (mu^2 - lambda^2) / (2 rho) with mu = max(0, lambda - rho g): its gradient is -mu grad(g), its Gauss-Newton
    block rho grad(g) grad(g)^T where mu > 0; mu is the next multiplier (the contact force).
    """
    mu = wp.max(lam - rho * g, 0.0)
    H = wp.mat33(0.0)
    if mu > 0.0:
        H = wp.outer(grad, grad) * rho
    return (mu * mu - lam * lam) / (2.0 * rho), grad * (-mu), H, mu


@wp.func(inline=True)
def friction_term(u: wp.vec3, n: wp.vec3, mu_force: float, eps: float):
    """Lagged smoothed Coulomb friction of one contact (Li et al. 2020, IPC, Sec. 5): (energy [J], gradient [N],
    PSD block [N/m]) of D = mu_force f0(|P u|), P = I - n n^T, u the vertex's move relative to the collider's surface
    since the load increment began [m], mu_force = mu x the normal force [N] and n both from the stage's start.

    f0(y) = y^2 / eps - y^3 / (3 eps^2) + eps / 3 below the slip ``eps`` [m] (sticking: a stiffness ~2 mu_force /
    eps), y above (sliding: the force mu_force along the slip); C1 at eps. The block is D's exact Hessian, which is
    positive semi-definite for this f0.
    """
    ut = u - n * wp.dot(n, u)
    y = wp.length(ut)
    P = wp.identity(n=3, dtype=float) - wp.outer(n, n)
    if y < eps:
        e = mu_force * (y * y / eps - y * y * y / (3.0 * eps * eps) + eps / 3.0)
        f1y = 2.0 / eps - y / (eps * eps)  # f0'(y) / y
        H = P * (mu_force * f1y)
        if y > 0.0:
            t = ut / y
            H -= wp.outer(t, t) * (mu_force * y / (eps * eps))
        return e, ut * (mu_force * f1y), H
    t = ut / y
    return mu_force * y, t * mu_force, (P - wp.outer(t, t)) * (mu_force / y)


@wp.func(inline=True)
def hand_constraint(
    p: wp.vec3,
    h: int,
    s: float,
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
    """(g = phi - thickness [m], grad g) of hand ``h`` at frame fraction ``s`` (the XPBD contact's smooth union,
    :func:`~decafsim.kernels.capsule_sweep.hand_sdf_lerp`); NOT_FOUND outside the hand's swept box."""
    if not inside_box(p, hand_lo[h], hand_hi[h]):
        return NOT_FOUND, wp.vec3(0.0, 0.0, 0.0)
    phi, grad = hand_sdf_lerp(p, a0, b0, a1, b1, r0, r1, s, hand_capsule_start[h], hand_capsule_count[h],
                              hand_smooth[h])
    return phi - hand_thickness[h], grad


@wp.func
def mesh_distance(p: wp.vec3, mesh: wp.uint64, thickness: float, max_dist: float):
    """(signed distance - thickness [m], outward normal) of ``p`` to the mesh collider, the query of
    :func:`~decafsim.kernels.xpbd_contact.contact_mesh`; NOT_FOUND farther than ``max_dist`` from the surface."""
    q = wp.mesh_query_point_sign_normal(mesh, p, max_dist)
    if not q.result:
        return NOT_FOUND, wp.vec3(0.0, 0.0, 0.0)
    cp = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
    d = p - cp
    dist = wp.length(d)
    n = wp.mesh_eval_face_normal(mesh, q.face)
    if dist > 1.0e-9:
        n = d * (q.sign / dist)
    return q.sign * dist - thickness, n


@wp.func(inline=True)
def mesh_constraint(p: wp.vec3, i: int, mesh: wp.uint64, thickness: float, max_dist: float,
                    mesh_rest: wp.array[wp.vec3], mesh_clearance: wp.array[float]):
    """:func:`mesh_distance` of vertex ``i`` at ``p``; NOT_FOUND while p lies within the vertex's rest clearance
    (exact: kernels/mesh_clearance.py)."""
    if wp.length(p - mesh_rest[i]) <= mesh_clearance[i]:
        return NOT_FOUND, wp.vec3(0.0, 0.0, 0.0)
    return mesh_distance(p, mesh, thickness, max_dist)


FD_STEP = wp.constant(1.0e-4)
"""Step [m] of the central differences of a collider's gradient (its curvature, :func:`hand_hessian`)."""


@wp.func
def hand_hessian(
    p: wp.vec3,
    h: int,
    s: float,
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
    """Hessian of hand ``h``'s distance at ``p`` (its surface curvature [1/m]) by central differences of
    :func:`hand_constraint`'s gradient, symmetrised: the contact block's -mu grad^2(g), without which Newton
    slides along a curved finger only linearly."""
    H = wp.mat33(0.0)
    for k in range(3):
        e = wp.vec3(0.0, 0.0, 0.0)
        e[k] = FD_STEP
        gp, np_ = hand_constraint(p + e, h, s, hand_capsule_start, hand_capsule_count, hand_smooth, hand_thickness,
                                  hand_lo, hand_hi, a0, b0, a1, b1, r0, r1)
        gm, nm = hand_constraint(p - e, h, s, hand_capsule_start, hand_capsule_count, hand_smooth, hand_thickness,
                                 hand_lo, hand_hi, a0, b0, a1, b1, r0, r1)
        e[k] = 1.0
        H += wp.outer((np_ - nm) * (0.5 / FD_STEP), e)
    return (H + wp.transpose(H)) * 0.5


@wp.func
def mesh_hessian(p: wp.vec3, mesh: wp.uint64, thickness: float, max_dist: float):
    """Hessian of the mesh collider's distance at ``p`` [1/m] (as :func:`hand_hessian`: zero over a face's
    interior, the curvature of its edges and corners elsewhere)."""
    H = wp.mat33(0.0)
    for k in range(3):
        e = wp.vec3(0.0, 0.0, 0.0)
        e[k] = FD_STEP
        gp, np_ = mesh_distance(p + e, mesh, thickness, max_dist)
        gm, nm = mesh_distance(p - e, mesh, thickness, max_dist)
        e[k] = 1.0
        H += wp.outer((np_ - nm) * (0.5 / FD_STEP), e)
    return (H + wp.transpose(H)) * 0.5


@wp.func(inline=True)
def project_out(g: float, grad: wp.vec3):
    """The step [m] that moves a point with g < 0 onto g = 0 along grad (first order; zero where g >= 0)."""
    g2 = wp.dot(grad, grad)
    if g < 0.0 and g2 > 1.0e-12:
        return grad * (-g * 1.000001 / g2)
    return wp.vec3(0.0, 0.0, 0.0)


@wp.func(inline=True)
def hand_box(
    h: int,
    hand_capsule_start: wp.array[wp.int32],
    hand_capsule_count: wp.array[wp.int32],
    hand_smooth: wp.array[float],
    hand_thickness: wp.array[float],
    a0: wp.array[wp.vec3],
    b0: wp.array[wp.vec3],
    a1: wp.array[wp.vec3],
    b1: wp.array[wp.vec3],
    r0: wp.array[wp.vec2],
    r1: wp.array[wp.vec2],
):
    """(lo, hi) [m] of hand ``h`` over the frame's sweep, grown so that g > 0 outside it: kernels/xpbd_frame.py's
    hand_bounds (:func:`~decafsim.kernels.xpbd_frame.capsule_sweep_box`,
    :func:`~decafsim.kernels.xpbd_frame.padded_hand_box`);
    and a Lipschitz constant of its distance, 1 + the steepest taper |rb - ra| / |b - a| of a capsule at either end
    pose (+1e-3; |grad d| = sqrt(1 + taper^2) for a tapered capsule, the soft minimum averages the gradients)."""
    start = hand_capsule_start[h]
    count = hand_capsule_count[h]
    lo = wp.vec3(1.0e30, 1.0e30, 1.0e30)
    hi = wp.vec3(-1.0e30, -1.0e30, -1.0e30)
    rmax = float(0.0)
    taper = float(0.0)
    for k in range(count):
        i = start + k
        clo, chi, cr = capsule_sweep_box(i, a0, b0, a1, b1, r0, r1)
        lo = wp.min(lo, clo)
        hi = wp.max(hi, chi)
        rmax = wp.max(rmax, cr)
        l0 = wp.length(b0[i] - a0[i])
        l1 = wp.length(b1[i] - a1[i])
        if l0 > 1.0e-9:
            taper = wp.max(taper, wp.abs(r0[i][1] - r0[i][0]) / l0)
        if l1 > 1.0e-9:
            taper = wp.max(taper, wp.abs(r1[i][1] - r1[i][0]) / l1)
    lo, hi = padded_hand_box(lo, hi, rmax, hand_thickness[h], hand_smooth[h], count)
    return lo, hi, 1.001 + taper
