"""Volumetric head kernels: node prediction, coloured / Jacobi / sequential tet passes,
hand contact and friction on the embedded skin points, velocity update.

Tets: the coupled stable Neo-Hookean pair of :mod:`decafsim.kernels.xpbd_tet` (Macklin &
Mueller 2021), compliance alpha_H = 1 / (lambda V0), alpha_D = 1 / (mu V0) per tet.

Embedded-point contact (the paper's Eq. 19 applied to the *visible* skin): a skin vertex is
p = sum_k w_k x_k (barycentric in its tet). With C(p) = phi(p) - thickness >= 0 and
grad_{x_k} C = w_k grad phi, the hard XPBD step is

    dlambda = -C / (W |grad phi|^2),   W = sum_k w_k^2 / m_k,
    dx_k = (w_k / m_k) grad phi dlambda = (w_k / (m_k W)) dp,   dp = -C grad phi / |grad phi|^2,

which moves p by exactly dp (sum_k w_k dx_k = dp). Friction (Mueller et al. 2007, as the
surface solver) corrects p by the Coulomb displacement of :func:`coulomb_friction` relative to
the hand surface and distributes it over the 4 nodes the same way. Skin points share nodes,
so contact and friction are Jacobi passes: every point adds its node corrections to ``delta``
and ``count`` (atomics), then :func:`apply_delta` moves each node by delta / count (averaging,
Macklin et al. 2014) and clears both. The CPU sequential kernel runs the same passes in one
thread per scene (the tets then in the coloured order, so both paths compute the same tets).

Differentiable path (decafsim.volumetric, ``requires_grad``): the per-substep kernels below take
separate in / out arrays that the fast path aliases (in place) and the taped path keeps
distinct (pure launches, Warp backward enabled); :func:`apply_node_to` then does not clear
delta / count, which the backward pass reads again. The CPU sequential kernel is forward only.
"""

import warp as wp

from decafsim.kernels.xpbd_contact import SOURCE_NONE, contact_hands, friction_vertex, inside_box
from decafsim.kernels.xpbd_tet import (
    _node_gradients,
    polar_rotation,
    tet_deformation_gradient,
    tet_neohookean_correction,
)

MATERIAL_COROTATED = wp.constant(0)
MATERIAL_NEOHOOKEAN = wp.constant(1)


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
    r = polar_rotation(f)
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
def embed(nodes: wp.vec4i, w: wp.vec4, q: wp.array[wp.vec3]):
    """Embedded point sum_k w_k q[nodes_k] [m]."""
    return q[nodes[0]] * w[0] + q[nodes[1]] * w[1] + q[nodes[2]] * w[2] + q[nodes[3]] * w[3]


@wp.func
def embedded_inverse_mass(nodes: wp.vec4i, w: wp.vec4, inv_mass: wp.array[float]):
    """W = sum_k w_k^2 / m_k [1/kg] of an embedded point."""
    return (w[0] * w[0] * inv_mass[nodes[0]] + w[1] * w[1] * inv_mass[nodes[1]]
            + w[2] * w[2] * inv_mass[nodes[2]] + w[3] * w[3] * inv_mass[nodes[3]])


@wp.func
def scatter(nodes: wp.vec4i, w: wp.vec4, inv_mass: wp.array[float], big_w: float, dp: wp.vec3,
            delta: wp.array[wp.vec3], count: wp.array[float]):
    """Add the node corrections (w_k / (m_k W)) dp of an embedded point to ``delta`` / ``count``.

    The averaging count grows by |w_k| / max_j |w_j| (the node's share of the point), so a
    point lying on a node does not dilute the neighbouring nodes' averages with zero moves.
    """
    wmax = wp.max(wp.max(wp.abs(w[0]), wp.abs(w[1])), wp.max(wp.abs(w[2]), wp.abs(w[3])))
    for k in range(4):
        n = nodes[k]
        wk = inv_mass[n]
        if wk > 0.0 and w[k] != 0.0:
            wp.atomic_add(delta, n, dp * (w[k] * wk / big_w))
            wp.atomic_add(count, n, wp.abs(w[k]) / wmax)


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


@wp.func
def near_hands(p: wp.vec3, scene: int, scene_hand_start: wp.array[wp.int32], scene_hand_count: wp.array[wp.int32],
               hand_lo: wp.array[wp.vec3], hand_hi: wp.array[wp.vec3]):
    """True when ``p`` lies in the swept box of one of its scene's hands.

    A function of its own: Warp 1.19's adjoint does not replay a dynamic loop before the code
    after it in the same function (see kernels/xpbd_contact.py), a call it does replay.
    """
    near = bool(False)
    for hk in range(scene_hand_count[scene]):
        hh = scene_hand_start[scene] + hk
        if inside_box(p, hand_lo[hh], hand_hi[hh]):
            near = True
    return near


@wp.func
def skin_contact(
    j: int,
    scene: int,
    # Model:
    skin_nodes: wp.array[wp.vec4i],
    skin_weights: wp.array[wp.vec4],
    inv_mass: wp.array[float],
    scene_hand_start: wp.array[wp.int32],
    scene_hand_count: wp.array[wp.int32],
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
    s: float,
    # State:
    q: wp.array[wp.vec3],
    acc_in: wp.array[float],
    src_in: wp.array[wp.int32],
    delta: wp.array[wp.vec3],
    count: wp.array[float],
    acc_out: wp.array[float],
    src_out: wp.array[wp.int32],
):
    """Collision of skin point ``j`` with its scene's hands (Eq. 19 on the embedded point).

    Adds the node corrections to ``delta`` / ``count``; acc_out = acc_in + removed penetration
    (in and out may alias).
    """
    nodes = skin_nodes[j]
    w = skin_weights[j]
    p = embed(nodes, w, q)
    ac = acc_in[j]
    sr = src_in[j]
    if near_hands(p, scene, scene_hand_start, scene_hand_count, hand_lo, hand_hi):
        big_w = embedded_inverse_mass(nodes, w, inv_mass)
        if big_w > 0.0:
            dp, dacc, sr_new = contact_hands(
                p, sr, scene, scene_hand_start, scene_hand_count, hand_capsule_start, hand_capsule_count,
                hand_smooth, hand_thickness, hand_lo, hand_hi, a0, b0, a1, b1, r0, r1, s,
            )
            if dacc > 0.0:
                scatter(nodes, w, inv_mass, big_w, dp, delta, count)
                ac = ac + dacc
                sr = sr_new
    acc_out[j] = ac
    src_out[j] = sr


@wp.func
def skin_friction(
    j: int,
    # Model:
    skin_nodes: wp.array[wp.vec4i],
    skin_weights: wp.array[wp.vec4],
    inv_mass: wp.array[float],
    hand_capsule_start: wp.array[wp.int32],
    hand_capsule_count: wp.array[wp.int32],
    hand_smooth: wp.array[float],
    hand_mu_static: wp.array[float],
    hand_mu_kinetic: wp.array[float],
    # Control:
    a0: wp.array[wp.vec3],
    b0: wp.array[wp.vec3],
    a1: wp.array[wp.vec3],
    b1: wp.array[wp.vec3],
    r0: wp.array[wp.vec2],
    r1: wp.array[wp.vec2],
    s0: float,
    s1: float,
    # State:
    x_prev: wp.array[wp.vec3],
    q: wp.array[wp.vec3],
    acc: wp.array[float],
    src: wp.array[wp.int32],
    delta: wp.array[wp.vec3],
    count: wp.array[float],
    contact: wp.array[float],
):
    """Coulomb friction of skin point ``j`` against the hand it touched in this substep."""
    ac = acc[j]
    if ac > 0.0:
        nodes = skin_nodes[j]
        w = skin_weights[j]
        big_w = embedded_inverse_mass(nodes, w, inv_mass)
        contact[j] = 1.0
        if big_w > 0.0:
            p = embed(nodes, w, q)
            x = embed(nodes, w, x_prev)
            p_new = friction_vertex(p, x, ac, src[j], hand_capsule_start, hand_capsule_count, hand_smooth, hand_mu_static,
                                    hand_mu_kinetic, wp.uint64(0), 0.0, 0.0, 0.0, a0, b0, a1, b1, r0, r1, s0, s1)
            scatter(nodes, w, inv_mass, big_w, p_new - p, delta, count)


@wp.func
def apply_node(i: int, q: wp.array[wp.vec3], delta: wp.array[wp.vec3], count: wp.array[float]):
    """q_i += delta_i / max(count_i, 1), then clear delta_i and count_i."""
    c = count[i]
    if c > 0.0:
        q[i] = q[i] + delta[i] / wp.max(c, 1.0)
        delta[i] = wp.vec3(0.0, 0.0, 0.0)
        count[i] = 0.0


@wp.func
def apply_node_to(i: int, q_in: wp.array[wp.vec3], delta: wp.array[wp.vec3], count: wp.array[float], clear: int,
                  q_out: wp.array[wp.vec3]):
    """q_out_i = q_in_i + delta_i / max(count_i, 1) (arrays may alias); ``clear``: zero delta_i, count_i.

    The tape path passes clear = 0: its backward pass re-reads delta and count.
    """
    x = q_in[i]
    c = count[i]
    if c > 0.0:
        x = x + delta[i] / wp.max(c, 1.0)
        if clear != 0:
            delta[i] = wp.vec3(0.0, 0.0, 0.0)
            count[i] = 0.0
    q_out[i] = x
    return x


# ---------------------------------------------------------------------------------------------
# kernels, launched per substep. "In" and "out" arrays may alias: the fast path passes the
# same array (in place), the differentiable path fresh pre-allocated ones (pure launches a
# wp.Tape can reverse). The kernels the tape records keep Warp's backward pass.


@wp.kernel
def predict_nodes(
    # Model:
    inv_mass: wp.array[float],
    kinematic: wp.array[wp.int32],
    gravity: wp.vec3,
    h: float,
    s1: float,
    # Control:
    pin_target0: wp.array[wp.vec3],
    pin_target1: wp.array[wp.vec3],
    # State in:
    q_in: wp.array[wp.vec3],
    qd_in: wp.array[wp.vec3],
    # State out:
    x_prev: wp.array[wp.vec3],
    q_out: wp.array[wp.vec3],
):
    """x_prev = q; q = q + h (v + h g), or a kinematic node's target at frame fraction ``s1``."""
    i = wp.tid()
    x = q_in[i]
    x_prev[i] = x
    p = x
    if kinematic[i] != 0:
        p = pin_target0[i] * (1.0 - s1) + pin_target1[i] * s1
    elif inv_mass[i] > 0.0:
        p = x + (qd_in[i] + gravity * h) * h
    q_out[i] = p


@wp.kernel(enable_backward=False)
def clear_skin(
    # State out:
    acc: wp.array[float],
    src: wp.array[wp.int32],
):
    """Reset the per-substep contact multipliers of the skin points."""
    j = wp.tid()
    acc[j] = 0.0
    src[j] = SOURCE_NONE


@wp.kernel(enable_backward=False)
def clear_tets(lam: wp.array[wp.vec2]):
    """Reset the per-substep XPBD multipliers of the tets."""
    lam[wp.tid()] = wp.vec2(0.0, 0.0)


@wp.kernel
def solve_tets_colour(
    offset: int,
    material: int,
    # Model:
    tets: wp.array[wp.vec4i],
    dm_inv: wp.array[wp.mat33],
    rest_volume: wp.array[float],
    tet_mu: wp.array[float],
    tet_lambda: wp.array[float],
    inv_mass: wp.array[float],
    inv_h2: float,
    # State in:
    q_in: wp.array[wp.vec3],
    lam_in: wp.array[wp.vec2],
    # State out:
    q_out: wp.array[wp.vec3],
    lam_out: wp.array[wp.vec2],
):
    """Gauss-Seidel over one colour of tets (no two share a node), launched with dim = colour size.

    Out of place it moves only the colour's nodes: fill the others with ``copy_untouched``.
    """
    tet_project(material, offset + wp.tid(), tets, dm_inv, rest_volume, tet_mu, tet_lambda, inv_mass, inv_h2,
                q_in, lam_in, q_out, lam_out)


@wp.kernel
def solve_tets_jacobi(
    material: int,
    # Model:
    tets: wp.array[wp.vec4i],
    dm_inv: wp.array[wp.mat33],
    rest_volume: wp.array[float],
    tet_mu: wp.array[float],
    tet_lambda: wp.array[float],
    inv_mass: wp.array[float],
    inv_h2: float,
    # State in:
    q: wp.array[wp.vec3],
    lam_in: wp.array[wp.vec2],
    # State out:
    lam_out: wp.array[wp.vec2],
    delta: wp.array[wp.vec3],
    count: wp.array[float],
):
    """Jacobi: every tet from the same positions, corrections summed into delta / count."""
    t = wp.tid()
    e = tets[t]
    v0 = rest_volume[t]
    mu = tet_mu[t]
    la = tet_lambda[t]
    l = lam_in[t]
    d0, d1, d2, d3, dlh, dld = tet_correction(
        material, q[e[0]], q[e[1]], q[e[2]], q[e[3]],
        inv_mass[e[0]], inv_mass[e[1]], inv_mass[e[2]], inv_mass[e[3]],
        dm_inv[t], mu, la, v0, inv_h2, l[0], l[1])
    wp.atomic_add(delta, e[0], d0)
    wp.atomic_add(delta, e[1], d1)
    wp.atomic_add(delta, e[2], d2)
    wp.atomic_add(delta, e[3], d3)
    for k in range(4):
        wp.atomic_add(count, e[k], 1.0)
    lam_out[t] = wp.vec2(l[0] + dlh, l[1] + dld)


@wp.kernel
def apply_delta(
    clear: int,
    # State in:
    q_in: wp.array[wp.vec3],
    delta: wp.array[wp.vec3],
    count: wp.array[float],
    # State out:
    q_out: wp.array[wp.vec3],
):
    """q_out_i = q_in_i + delta_i / count_i (Jacobi averaging); ``clear``: then zero delta_i, count_i."""
    apply_node_to(wp.tid(), q_in, delta, count, clear, q_out)


@wp.kernel
def contact_skin(
    # Model:
    skin_scene: wp.array[wp.int32],
    skin_nodes: wp.array[wp.vec4i],
    skin_weights: wp.array[wp.vec4],
    inv_mass: wp.array[float],
    scene_hand_start: wp.array[wp.int32],
    scene_hand_count: wp.array[wp.int32],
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
    s: float,
    # State in:
    q: wp.array[wp.vec3],
    acc_in: wp.array[float],
    src_in: wp.array[wp.int32],
    # State out:
    delta: wp.array[wp.vec3],
    count: wp.array[float],
    acc_out: wp.array[float],
    src_out: wp.array[wp.int32],
):
    """Hand collision of every skin point (Jacobi; apply with :func:`apply_delta`)."""
    j = wp.tid()
    skin_contact(j, skin_scene[j], skin_nodes, skin_weights, inv_mass, scene_hand_start, scene_hand_count,
                 hand_capsule_start, hand_capsule_count, hand_smooth, hand_thickness, hand_lo, hand_hi,
                 a0, b0, a1, b1, r0, r1, s, q, acc_in, src_in, delta, count, acc_out, src_out)


@wp.kernel
def friction_skin(
    # Model:
    skin_nodes: wp.array[wp.vec4i],
    skin_weights: wp.array[wp.vec4],
    inv_mass: wp.array[float],
    hand_capsule_start: wp.array[wp.int32],
    hand_capsule_count: wp.array[wp.int32],
    hand_smooth: wp.array[float],
    hand_mu_static: wp.array[float],
    hand_mu_kinetic: wp.array[float],
    # Control:
    a0: wp.array[wp.vec3],
    b0: wp.array[wp.vec3],
    a1: wp.array[wp.vec3],
    b1: wp.array[wp.vec3],
    r0: wp.array[wp.vec2],
    r1: wp.array[wp.vec2],
    s0: float,
    s1: float,
    # State:
    x_prev: wp.array[wp.vec3],
    q: wp.array[wp.vec3],
    acc: wp.array[float],
    src: wp.array[wp.int32],
    delta: wp.array[wp.vec3],
    count: wp.array[float],
    contact: wp.array[float],
):
    """Friction of every skin point that touched a hand in this substep (Jacobi)."""
    skin_friction(wp.tid(), skin_nodes, skin_weights, inv_mass, hand_capsule_start, hand_capsule_count, hand_smooth,
                  hand_mu_static, hand_mu_kinetic, a0, b0, a1, b1, r0, r1, s0, s1, x_prev, q, acc, src, delta, count,
                  contact)


@wp.kernel
def finish_nodes(
    h: float,
    damping_factor: float,
    clear: int,
    # State in:
    x_prev: wp.array[wp.vec3],
    q_in: wp.array[wp.vec3],
    delta: wp.array[wp.vec3],
    count: wp.array[float],
    # State out:
    q_out: wp.array[wp.vec3],
    qd: wp.array[wp.vec3],
):
    """Apply the friction corrections, then v = (q - x_prev) / h * damping_factor."""
    i = wp.tid()
    p = apply_node_to(i, q_in, delta, count, clear, q_out)
    qd[i] = (p - x_prev[i]) * (damping_factor / h)


@wp.kernel(enable_backward=False)
def iterate_scene_sequential(
    material: int,
    iterations: int,
    colour_count: int,
    scene_count: int,
    # Model:
    seg_start: wp.array[wp.int32],
    scene_node_start: wp.array[wp.int32],
    scene_skin_start: wp.array[wp.int32],
    tets: wp.array[wp.vec4i],
    dm_inv: wp.array[wp.mat33],
    rest_volume: wp.array[float],
    tet_mu: wp.array[float],
    tet_lambda: wp.array[float],
    inv_mass: wp.array[float],
    inv_h2: float,
    skin_nodes: wp.array[wp.vec4i],
    skin_weights: wp.array[wp.vec4],
    scene_hand_start: wp.array[wp.int32],
    scene_hand_count: wp.array[wp.int32],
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
    s: float,
    # State (in place):
    q: wp.array[wp.vec3],
    lam: wp.array[wp.vec2],
    acc: wp.array[float],
    src: wp.array[wp.int32],
    delta: wp.array[wp.vec3],
    count: wp.array[float],
):
    """All iterations of one substep for scene ``tid`` (CPU: one thread per scene, one launch).

    Tets in the coloured order of :func:`solve_tets_colour`, then the skin contacts and their
    averaged application exactly as :func:`contact_skin` + :func:`apply_delta`.
    """
    b = wp.tid()
    for it in range(iterations):
        for k in range(colour_count):
            for t in range(seg_start[k * scene_count + b], seg_start[k * scene_count + b + 1]):
                tet_project(material, t, tets, dm_inv, rest_volume, tet_mu, tet_lambda, inv_mass, inv_h2, q, lam, q, lam)
        for j in range(scene_skin_start[b], scene_skin_start[b + 1]):
            skin_contact(j, b, skin_nodes, skin_weights, inv_mass, scene_hand_start, scene_hand_count,
                         hand_capsule_start, hand_capsule_count, hand_smooth, hand_thickness, hand_lo, hand_hi,
                         a0, b0, a1, b1, r0, r1, s, q, acc, src, delta, count, acc, src)
        for i in range(scene_node_start[b], scene_node_start[b + 1]):
            apply_node(i, q, delta, count)


@wp.kernel
def embed_skin(
    # Model:
    skin_nodes: wp.array[wp.vec4i],
    skin_weights: wp.array[wp.vec4],
    # State in:
    q_in: wp.array[wp.vec3],
    # State out:
    skin_out: wp.array[wp.vec3],
):
    """Skin vertex positions [m] from the nodes: skin_out[j] = sum_k w_jk q[n_jk]."""
    j = wp.tid()
    skin_out[j] = embed(skin_nodes[j], skin_weights[j], q_in)


@wp.kernel(enable_backward=False)
def begin_nodes(
    # State in:
    q_in: wp.array[wp.vec3],
    qd_in: wp.array[wp.vec3],
    # State out:
    q_out: wp.array[wp.vec3],
    qd_out: wp.array[wp.vec3],
):
    """Copy the input node state to the output state (a kernel, so it captures on CPU too)."""
    i = wp.tid()
    q_out[i] = q_in[i]
    qd_out[i] = qd_in[i]
