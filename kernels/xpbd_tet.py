"""Tetrahedral XPBD constraints of volumetric tissue: stable Neo-Hookean (Macklin & Mueller 2021) and corotated.

"A Constraint-based Formulation of Stable Neo-Hookean Materials" (MIG 2021) splits the
stable Neo-Hookean energy (Smith, de Goes, Kim 2018)

    psi = mu/2 (tr(F^T F) - 3) + lambda/2 (det F - gamma)^2,   gamma = 1 + mu / lambda

into two XPBD constraints per tet, with F = Ds Dm^-1 the deformation gradient:

    C_D = sqrt(tr(F^T F))     compliance alpha_D = 1 / (mu V0)       (deviatoric)
    C_H = det(F) - gamma      compliance alpha_H = 1 / (lambda V0)   (hydrostatic)

grad_F C_D = F / C_D and grad_F C_H = cof(F) = [f1 x f2, f2 x f0, f0 x f1] (columns f_k of F);
the node gradients are the columns of grad_F C Dm^-T for nodes 1..3, and minus their sum
for node 0. The pair is solved coupled in one 2x2 XPBD solve per tet (see :func:`tet_neohookean_correction`).

Also the rest-free corotated pair C_D = ||F - R||_F, C_H = det F - 1 (:func:`tet_corotated_correction`,
the same coupled solve), its rotation extraction :func:`polar_rotation` (scaled Newton polar iteration,
SVD fallback for inverted tets) and the ``wp.svd3`` reference :func:`svd_rotation`;
:func:`tet_correction` picks the pair of a ``material`` (``MATERIAL_COROTATED``,
``MATERIAL_NEOHOOKEAN``) with its compliances, and :func:`tet_project` projects one tet of the
volumetric solver's arrays (the kernels of kernels/xpbd_volumetric.py).
"""

import warp as wp


@wp.func
def tet_deformation_gradient(x0: wp.vec3, x1: wp.vec3, x2: wp.vec3, x3: wp.vec3, dm_inv: wp.mat33):
    """F = [x1-x0, x2-x0, x3-x0] Dm^-1 (3x3)."""
    ds = wp.matrix_from_cols(x1 - x0, x2 - x0, x3 - x0)
    return ds * dm_inv


@wp.func
def _node_gradients(g_f: wp.mat33, dm_inv: wp.mat33):
    """Node gradients (g0, g1, g2, g3) of a tet constraint from its F-gradient: columns of g_F Dm^-T."""
    g = g_f * wp.transpose(dm_inv)
    g1 = wp.vec3(g[0, 0], g[1, 0], g[2, 0])
    g2 = wp.vec3(g[0, 1], g[1, 1], g[2, 1])
    g3 = wp.vec3(g[0, 2], g[1, 2], g[2, 2])
    return -(g1 + g2 + g3), g1, g2, g3


@wp.func
def tet_neohookean_correction(
    x0: wp.vec3, x1: wp.vec3, x2: wp.vec3, x3: wp.vec3,
    w0: float, w1: float, w2: float, w3: float,
    dm_inv: wp.mat33, gamma: float, alpha_h_t: float, alpha_d_t: float, lam_h: float, lam_d: float,
):
    """Both constraints of one tet solved together (a 2x2 XPBD system).

    Solving C_H and C_D one after the other is not rest-stable: at rest C_H = -mu/lambda and
    C_D = sqrt(3) are both non-zero and only their forces cancel, so with multipliers reset
    every substep the sequential pair drifts. The coupled update
        [gH.W.gH + aH, gH.W.gD; gD.W.gH, gD.W.gD + aD] [dlH; dlD] = [-C_H - aH lH; -C_D - aD lD]
    moves the nodes by W (gH dlH + gD dlD), which vanishes at rest (gD is parallel to gH there).

    Returns (dx0, dx1, dx2, dx3, dlambda_h, dlambda_d).
    """
    f = tet_deformation_gradient(x0, x1, x2, x3, dm_inv)
    f0 = wp.vec3(f[0, 0], f[1, 0], f[2, 0])
    f1 = wp.vec3(f[0, 1], f[1, 1], f[2, 1])
    f2 = wp.vec3(f[0, 2], f[1, 2], f[2, 2])
    cof = wp.matrix_from_cols(wp.cross(f1, f2), wp.cross(f2, f0), wp.cross(f0, f1))
    c_h = wp.determinant(f) - gamma
    c_d = wp.sqrt(wp.ddot(f, f))
    zero = wp.vec3(0.0, 0.0, 0.0)
    if c_d < 1.0e-9:
        return zero, zero, zero, zero, 0.0, 0.0
    h0, h1, h2, h3 = _node_gradients(cof, dm_inv)
    d0, d1, d2, d3 = _node_gradients(f / c_d, dm_inv)
    a = w0 * wp.dot(h0, h0) + w1 * wp.dot(h1, h1) + w2 * wp.dot(h2, h2) + w3 * wp.dot(h3, h3) + alpha_h_t
    b = w0 * wp.dot(h0, d0) + w1 * wp.dot(h1, d1) + w2 * wp.dot(h2, d2) + w3 * wp.dot(h3, d3)
    d = w0 * wp.dot(d0, d0) + w1 * wp.dot(d1, d1) + w2 * wp.dot(d2, d2) + w3 * wp.dot(d3, d3) + alpha_d_t
    det = a * d - b * b
    if wp.abs(det) < 1.0e-30:
        return zero, zero, zero, zero, 0.0, 0.0
    r_h = -c_h - alpha_h_t * lam_h
    r_d = -c_d - alpha_d_t * lam_d
    dl_h = (d * r_h - b * r_d) / det
    dl_d = (a * r_d - b * r_h) / det
    return (
        (h0 * dl_h + d0 * dl_d) * w0,
        (h1 * dl_h + d1 * dl_d) * w1,
        (h2 * dl_h + d2 * dl_d) * w2,
        (h3 * dl_h + d3 * dl_d) * w3,
        dl_h,
        dl_d,
    )


@wp.kernel
def solve_tets_sequential(
    tets: wp.array[wp.vec4i],
    dm_inv: wp.array[wp.mat33],
    rest_volume: wp.array[float],
    mu: wp.array[float],
    lam_lame: wp.array[float],
    inv_mass: wp.array[float],
    inv_h2: float,
    q: wp.array[wp.vec3],
    lam_h: wp.array[float],
    lam_d: wp.array[float],
):
    """One Gauss-Seidel sweep over all tets in order (launch with dim=1 on CPU), in place."""
    for t in range(tets.shape[0]):
        e = tets[t]
        v0 = rest_volume[t]
        d0, d1, d2, d3, dlh, dld = tet_neohookean_correction(
            q[e[0]], q[e[1]], q[e[2]], q[e[3]],
            inv_mass[e[0]], inv_mass[e[1]], inv_mass[e[2]], inv_mass[e[3]],
            dm_inv[t], 1.0 + mu[t] / lam_lame[t],
            inv_h2 / (lam_lame[t] * v0), inv_h2 / (mu[t] * v0), lam_h[t], lam_d[t])
        q[e[0]] = q[e[0]] + d0
        q[e[1]] = q[e[1]] + d1
        q[e[2]] = q[e[2]] + d2
        q[e[3]] = q[e[3]] + d3
        lam_h[t] = lam_h[t] + dlh
        lam_d[t] = lam_d[t] + dld


@wp.func
def svd_rotation(f: wp.mat33):
    """Rotation R (det R = +1) closest to F in the Frobenius norm, from ``wp.svd3`` (reference path).

    F = U S V^T with S sorted descending; R = U V^T, and when det(U V^T) < 0 (inverted or flat
    tet) the column of U of the smallest singular value is negated, R = U diag(1, 1, -1) V^T.
    """
    u, sig, v = wp.svd3(f)
    r = u * wp.transpose(v)
    if wp.determinant(r) < 0.0:
        u = wp.matrix_from_cols(wp.vec3(u[0, 0], u[1, 0], u[2, 0]), wp.vec3(u[0, 1], u[1, 1], u[2, 1]),
                                wp.vec3(-u[0, 2], -u[1, 2], -u[2, 2]))
        r = u * wp.transpose(v)
    return r


@wp.func
def polar_rotation(f: wp.mat33):
    """Rotation R of the polar decomposition F = R S (S symmetric positive definite) [3x3, unitless].

    Scaled Newton iteration (Higham 1986, "Computing the polar decomposition with applications"):
    X_0 = F, X_{k+1} = (g X_k + X_k^-T / g) / 2 with X^-T = cof(X) / det X and the Frobenius
    scaling g = sqrt(||X^-1|| / ||X||); it converges quadratically to the orthogonal polar factor
    (a rotation when det F > 0). Stops when ||X_{k+1} - X_k||_F < 3e-4 (the next error is then
    ~1e-7); a tet near rest (strain ~1e-2) takes 2-3 iterations instead of ``wp.svd3``'s Jacobi
    sweeps.

    Inverted or nearly flat tets (det F <= 1e-6 ||F||^3) and the rare F where 8 iterations do
    not converge fall back to :func:`svd_rotation`, i.e. the closest proper rotation
    U diag(1, 1, -1) V^T: the polar factor itself would be a reflection there.
    """
    x = f
    n2 = wp.ddot(f, f)
    if wp.determinant(f) <= 1.0e-6 * n2 * wp.sqrt(n2):
        return svd_rotation(f)
    for _ in range(8):
        x0 = wp.vec3(x[0, 0], x[1, 0], x[2, 0])
        x1 = wp.vec3(x[0, 1], x[1, 1], x[2, 1])
        x2 = wp.vec3(x[0, 2], x[1, 2], x[2, 2])
        c0 = wp.cross(x1, x2)
        cof = wp.matrix_from_cols(c0, wp.cross(x2, x0), wp.cross(x0, x1))
        det = wp.dot(x0, c0)
        if det <= 0.0:
            return svd_rotation(f)
        g = wp.sqrt(wp.sqrt(wp.ddot(cof, cof) / wp.ddot(x, x)) / det)
        xn = x * (0.5 * g) + cof * (0.5 / (g * det))
        dx = xn - x
        x = xn
        if wp.ddot(dx, dx) < 9.0e-8:
            return x
    return svd_rotation(f)


@wp.func
def polar_rotation_warm(f: wp.mat33, start: wp.quat):
    """Polar rotation R of F from a nearby rotation ``start`` (unit quaternion): returns (R [3x3], R as a quaternion).

    Newton on the rotation: with M = R_k^T F and its symmetric part S, the small rotation w that makes
    exp(-[w]) M symmetric solves (tr S I - S) w = vee(M - M^T) (first order, S positive definite near
    a polar factor); R_{k+1} = R_k exp([w]), taken as the quaternion product q_k (w/2, 1), normalised.
    Quadratic, so from the rotation of the previous projection of the same tet (the CPU frame kernel's
    warm start) one step usually leaves |w| < 3e-4 rad and stops (next error ~1e-7, as
    :func:`polar_rotation`'s test). Inverted / flat tets (det F <= 1e-6 ||F||^3), an indefinite
    tr S I - S (start far from R) or 6 steps without converging fall back to :func:`polar_rotation`.
    """
    n2 = wp.ddot(f, f)
    q = start
    if wp.determinant(f) > 1.0e-6 * n2 * wp.sqrt(n2):
        for _ in range(6):
            m = wp.transpose(wp.quat_to_matrix(q)) * f
            tr = m[0, 0] + m[1, 1] + m[2, 2]
            s01 = 0.5 * (m[0, 1] + m[1, 0])
            s02 = 0.5 * (m[0, 2] + m[2, 0])
            s12 = 0.5 * (m[1, 2] + m[2, 1])
            a = wp.mat33(tr - m[0, 0], -s01, -s02, -s01, tr - m[1, 1], -s12, -s02, -s12, tr - m[2, 2])
            det = wp.determinant(a)
            if tr <= 0.0 or det <= 1.0e-3 * tr * tr * tr:
                break
            w = (wp.inverse(a) * wp.vec3(m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1])) * 0.5
            q = wp.normalize(q * wp.quat(w[0], w[1], w[2], 1.0))
            if wp.dot(w, w) < 2.25e-8:
                return wp.quat_to_matrix(q), q
    r = polar_rotation(f)
    return r, wp.quat_from_matrix(r)


MATERIAL_COROTATED = wp.constant(0)
MATERIAL_NEOHOOKEAN = wp.constant(1)


@wp.func
def tet_corotated_from_f(
    f: wp.mat33, r: wp.mat33,
    w0: float, w1: float, w2: float, w3: float,
    dm_inv: wp.mat33, alpha_h_t: float, alpha_d_t: float, lam_h: float, lam_d: float,
):
    """:func:`tet_corotated_correction` from the tet's deformation gradient ``f`` and its polar rotation ``r``
    (the CPU frame kernel passes a warm-started rotation, kernels/xpbd_tet_sequential.py)."""
    f0 = wp.vec3(f[0, 0], f[1, 0], f[2, 0])
    f1 = wp.vec3(f[0, 1], f[1, 1], f[2, 1])
    f2 = wp.vec3(f[0, 2], f[1, 2], f[2, 2])
    cof = wp.matrix_from_cols(wp.cross(f1, f2), wp.cross(f2, f0), wp.cross(f0, f1))
    c_h = wp.determinant(f) - 1.0
    dev = f - r
    # max(., 1e-30): same value wherever c_d is used, and a finite adjoint of sqrt at F == R
    c_d = wp.sqrt(wp.max(wp.ddot(dev, dev), 1.0e-30))
    zero = wp.vec3(0.0, 0.0, 0.0)
    h0, h1, h2, h3 = _node_gradients(cof, dm_inv)
    a = w0 * wp.dot(h0, h0) + w1 * wp.dot(h1, h1) + w2 * wp.dot(h2, h2) + w3 * wp.dot(h3, h3) + alpha_h_t
    r_h = -c_h - alpha_h_t * lam_h
    if c_d < 1.0e-7:
        # deviatoric constraint satisfied (its direction undefined): volume alone
        if a < 1.0e-30:
            return zero, zero, zero, zero, 0.0, 0.0
        dl = r_h / a
        return h0 * (dl * w0), h1 * (dl * w1), h2 * (dl * w2), h3 * (dl * w3), dl, 0.0
    d0, d1, d2, d3 = _node_gradients(dev / c_d, dm_inv)
    b = w0 * wp.dot(h0, d0) + w1 * wp.dot(h1, d1) + w2 * wp.dot(h2, d2) + w3 * wp.dot(h3, d3)
    d = w0 * wp.dot(d0, d0) + w1 * wp.dot(d1, d1) + w2 * wp.dot(d2, d2) + w3 * wp.dot(d3, d3) + alpha_d_t
    det = a * d - b * b
    if wp.abs(det) < 1.0e-30:
        return zero, zero, zero, zero, 0.0, 0.0
    r_d = -c_d - alpha_d_t * lam_d
    dl_h = (d * r_h - b * r_d) / det
    dl_d = (a * r_d - b * r_h) / det
    return (
        (h0 * dl_h + d0 * dl_d) * w0,
        (h1 * dl_h + d1 * dl_d) * w1,
        (h2 * dl_h + d2 * dl_d) * w2,
        (h3 * dl_h + d3 * dl_d) * w3,
        dl_h,
        dl_d,
    )


@wp.func
def tet_corotated_correction(
    x0: wp.vec3, x1: wp.vec3, x2: wp.vec3, x3: wp.vec3,
    w0: float, w1: float, w2: float, w3: float,
    dm_inv: wp.mat33, alpha_h_t: float, alpha_d_t: float, lam_h: float, lam_d: float,
):
    """Rest-free pair C_D = ||F - R||_F (R the rotation of F's polar decomposition, scaled
    Newton :func:`polar_rotation`; inverted tets: the closest rotation from ``wp.svd3``) and
    C_H = det F - 1, solved coupled (2x2 XPBD) like :func:`tet_neohookean_correction`.

    Energy mu ||F - R||^2 + lambda/2 (J - 1)^2 (alpha_D = 1 / (2 mu V0), alpha_H = 1 / (lambda V0))
    is linear elasticity (E, nu) for small strain; both constraints vanish at rest, so the
    multipliers carry no prestress (the stable Neo-Hookean pair does, which makes it only
    conditionally stable across substeps, see docs/volumetric.md). grad_F C_D = (F - R) / C_D
    (the ARAP gradient; R's variation does not contribute), grad_F C_H = cof F.
    Returns (dx0, dx1, dx2, dx3, dlambda_h, dlambda_d).
    """
    f = tet_deformation_gradient(x0, x1, x2, x3, dm_inv)
    return tet_corotated_from_f(f, polar_rotation(f), w0, w1, w2, w3, dm_inv, alpha_h_t, alpha_d_t, lam_h, lam_d)


@wp.func
def tet_correction(
    material: int,
    x0: wp.vec3, x1: wp.vec3, x2: wp.vec3, x3: wp.vec3,
    w0: float, w1: float, w2: float, w3: float,
    dm_inv: wp.mat33, mu: float, la: float, v0: float, inv_h2: float, lam_h: float, lam_d: float,
):
    """The tet pair of ``material`` (MATERIAL_COROTATED or MATERIAL_NEOHOOKEAN) with its compliances."""
    if material == MATERIAL_NEOHOOKEAN:
        return tet_neohookean_correction(x0, x1, x2, x3, w0, w1, w2, w3, dm_inv, 1.0 + mu / la,
                                         inv_h2 / (la * v0), inv_h2 / (mu * v0), lam_h, lam_d)
    return tet_corotated_correction(x0, x1, x2, x3, w0, w1, w2, w3, dm_inv, inv_h2 / (la * v0),
                                    inv_h2 / (2.0 * mu * v0), lam_h, lam_d)


@wp.func
def tet_project(material: int, t: int, tets: wp.array[wp.vec4i], dm_inv: wp.array[wp.mat33], rest_volume: wp.array[float],
                tet_mu: wp.array[float], tet_lambda: wp.array[float], inv_mass: wp.array[float], inv_h2: float,
                q_in: wp.array[wp.vec3], lam_in: wp.array[wp.vec2], q_out: wp.array[wp.vec3], lam_out: wp.array[wp.vec2]):
    """Project tet ``t`` (coupled pair of ``material``) and update its multipliers.

    In and out may alias (in place, fast path); distinct arrays make it pure (the tape path).
    """
    e = tets[t]
    v0 = rest_volume[t]
    mu = tet_mu[t]
    la = tet_lambda[t]
    l = lam_in[t]
    x0 = q_in[e[0]]
    x1 = q_in[e[1]]
    x2 = q_in[e[2]]
    x3 = q_in[e[3]]
    d0, d1, d2, d3, dlh, dld = tet_correction(
        material, x0, x1, x2, x3,
        inv_mass[e[0]], inv_mass[e[1]], inv_mass[e[2]], inv_mass[e[3]],
        dm_inv[t], mu, la, v0, inv_h2, l[0], l[1])
    q_out[e[0]] = x0 + d0
    q_out[e[1]] = x1 + d1
    q_out[e[2]] = x2 + d2
    q_out[e[3]] = x3 + d3
    lam_out[t] = wp.vec2(l[0] + dlh, l[1] + dld)
