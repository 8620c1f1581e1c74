"""Embedded skin points of the volumetric head: embedding, hand contact and friction, Jacobi accumulation.

Embedded-point contact (the paper's Eq. 19 applied to the *visible* skin): a skin vertex is
p = sum_k w_k x_k (barycentric in its tet). With C(p) = phi(p) - thickness >= 0 and
grad_{x_k} C = w_k grad phi, the hard XPBD step is

    dlambda = -C / (W |grad phi|^2),   W = sum_k w_k^2 / m_k,
    dx_k = (w_k / m_k) grad phi dlambda = (w_k / (m_k W)) dp,   dp = -C grad phi / |grad phi|^2,

which moves p by exactly dp (sum_k w_k dx_k = dp): :func:`skin_contact`, with the hands'
projection :func:`~decafsim.kernels.xpbd_contact.contact_hands`. Friction (Mueller et al. 2007,
as the surface solver, :func:`~decafsim.kernels.xpbd_friction.friction_vertex`) corrects p by
the Coulomb displacement relative to the hand surface and distributes it over the 4 nodes the
same way (:func:`skin_friction`).

Skin points share nodes. The contact is Gauss-Seidel in the CPU frame kernel (:func:`move_embedded`, point by
point) and the COLOURED launches (kernels/xpbd_volumetric.py's ``contact_skin_colour``, colour by colour); JACOBI's
:func:`skin_contact` and the friction are Jacobi passes: :func:`scatter` adds a point's node corrections to
``delta`` and ``count`` (atomics), and :func:`apply_node` / :func:`apply_node_to` move a node by delta / count
(averaging, Macklin et al. 2014; with shared nodes the averaged contact rests off the equilibrium,
docs/volumetric.md); the Jacobi tet pass of kernels/xpbd_volumetric.py applies its sums the same way.
"""

import warp as wp

from decafsim.kernels.capsule_sweep import inside_box
from decafsim.kernels.xpbd_contact import contact_hands
from decafsim.kernels.xpbd_friction import friction_vertex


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
def move_embedded(nodes: wp.vec4i, w: wp.vec4, inv_mass: wp.array[float], big_w: float, dp: wp.vec3,
                  q: wp.array[wp.vec3]):
    """q_k += (w_k / (m_k W)) dp for the nodes of an embedded point: its correction applied at once, as a
    Gauss-Seidel pass over the skin points does (the CPU frame kernel, kernels/xpbd_tet_sequential.py)."""
    for k in range(4):
        n = nodes[k]
        wk = inv_mass[n]
        if wk > 0.0 and w[k] != 0.0:
            q[n] = q[n] + dp * (w[k] * wk / big_w)


@wp.func
def near_hands(p: wp.vec3, scene: int, scene_hand_start: wp.array[wp.int32], scene_hand_count: wp.array[wp.int32],
               hand_lo: wp.array[wp.vec3], hand_hi: wp.array[wp.vec3]):
    """True when ``p`` lies in the swept box of one of its scene's hands.

    A function of its own: Warp 1.19's adjoint does not replay a dynamic loop before the code
    after it in the same function (see kernels/capsule_sweep.py), a call it does replay.
    """
    near = bool(False)
    for hk in range(scene_hand_count[scene]):
        hh = scene_hand_start[scene] + hk
        if inside_box(p, hand_lo[hh], hand_hi[hh]):
            near = True
    return near


@wp.func
def skin_contact_correction(
    nodes: wp.vec4i,
    w: wp.vec4,
    scene: int,
    inv_mass: wp.array[float],
    scene_hand_start: wp.array[wp.int32],
    scene_hand_count: wp.array[wp.int32],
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
    s: float,
    q: wp.array[wp.vec3],
    acc: float,
    src: int,
):
    """The hand collision of one embedded skin point (Eq. 19): (dp [m], W [1/kg], acc + removed penetration, source,
    1 if the point touches a hand else 0); its nodes move by (w_k / (m_k W)) dp (:func:`scatter` for a Jacobi
    pass, directly for a Gauss-Seidel one)."""
    p = embed(nodes, w, q)
    dp = wp.vec3(0.0, 0.0, 0.0)
    big_w = float(0.0)
    hit = int(0)
    ac = acc
    sr = src
    if near_hands(p, scene, scene_hand_start, scene_hand_count, hand_lo, hand_hi):
        big_w = embedded_inverse_mass(nodes, w, inv_mass)
        if big_w > 0.0:
            d, dacc, sr_new = contact_hands(
                p, sr, scene, scene_hand_start, scene_hand_count, hand_capsule_start, hand_capsule_count,
                hand_smooth, hand_thickness, hand_lo, hand_hi, a0, b0, a1, b1, r0, r1, s,
            )
            if dacc > 0.0:
                dp = d
                ac = ac + dacc
                sr = sr_new
                hit = 1
    return dp, big_w, ac, sr, hit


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
    dp, big_w, ac, sr, hit = skin_contact_correction(
        nodes, w, scene, inv_mass, scene_hand_start, scene_hand_count, hand_capsule_start, hand_capsule_count,
        hand_smooth, hand_thickness, hand_lo, hand_hi, a0, b0, a1, b1, r0, r1, s, q, acc_in[j], src_in[j])
    if hit != 0:
        scatter(nodes, w, inv_mass, big_w, dp, delta, count)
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
