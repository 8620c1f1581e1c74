"""Volumetric head kernels, launched per substep: node prediction, coloured / Jacobi / sequential tet
passes, hand contact and friction on the embedded skin points, velocity update.

Tets: the coupled pairs of :mod:`decafsim.kernels.xpbd_tet` (stable Neo-Hookean, Macklin &
Mueller 2021, or corotated; ``material`` is its ``MATERIAL_*``), compliance
alpha_H = 1 / (lambda V0), alpha_D = 1 / (mu V0) per tet, one tet projected by
:func:`~decafsim.kernels.xpbd_tet.tet_project`.

Skin: contact (the paper's Eq. 19 on the embedded points) and friction of
:mod:`decafsim.kernels.xpbd_embedded`. Skin points share nodes, so contact and friction are
Jacobi passes: every point adds its node corrections to ``delta`` and ``count`` (atomics), then
:func:`apply_delta` moves each node by delta / count (averaging, Macklin et al. 2014) and clears
both. The CPU frame kernel (kernels/xpbd_tet_sequential.py) runs the same passes in one thread per
scene (the tets in the coloured order, so both paths compute the same tets).

Differentiable path (decafsim.sim.volumetric, ``requires_grad``): the per-substep kernels below take
separate in / out arrays that the fast path aliases (in place) and the taped path keeps
distinct (pure launches, Warp backward enabled); :func:`~decafsim.kernels.xpbd_embedded.apply_node_to`
then does not clear delta / count, which the backward pass reads again.
"""

import warp as wp
from decafsim.kernels.xpbd_contact import SOURCE_NONE
from decafsim.kernels.xpbd_embedded import (
    apply_node_to,
    embed,
    skin_contact,
    skin_contact_correction,
    skin_friction,
)
from decafsim.kernels.xpbd_tet import tet_correction, tet_project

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
def contact_skin_colour(
    offset: int,
    skin_order: wp.array[wp.int32],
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
    q_in: wp.array[wp.vec3],
    acc_in: wp.array[float],
    src_in: wp.array[wp.int32],
    # State out:
    q_out: wp.array[wp.vec3],
    acc_out: wp.array[float],
    src_out: wp.array[wp.int32],
):
    """Hand collision of one colour of skin points (``skin_order[offset + tid]``: no two share a node of nonzero
    weight), Gauss-Seidel: each point's correction (w_k / (m_k W)) dp moves its nodes at once. Every node of
    nonzero weight of the point is written to ``q_out`` (unmoved ones as in ``q_in``; the arrays may alias), so
    ``copy_untouched`` of the colour's nodes completes an out-of-place pass."""
    j = skin_order[offset + wp.tid()]
    nodes = skin_nodes[j]
    w = skin_weights[j]
    dp, big_w, ac, sr, hit = skin_contact_correction(
        nodes, w, skin_scene[j], inv_mass, scene_hand_start, scene_hand_count, hand_capsule_start, hand_capsule_count,
        hand_smooth, hand_thickness, hand_lo, hand_hi, a0, b0, a1, b1, r0, r1, s, q_in, acc_in[j], src_in[j])
    for k in range(4):
        if w[k] != 0.0:
            n = nodes[k]
            x = q_in[n]
            wk = inv_mass[n]
            if hit != 0 and wk > 0.0:
                x = x + dp * (w[k] * wk / big_w)
            q_out[n] = x
    acc_out[j] = ac
    src_out[j] = sr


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
