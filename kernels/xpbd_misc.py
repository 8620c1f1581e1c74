"""Solver utilities: stiffness-to-compliance mapping, the hands' boxes and per-frame advance, the non-finite check."""

import warp as wp

from decafsim.kernels.xpbd_contact import capsule_at, hand_capsules_now, hand_sdf_lerp, hand_sdf_now  # noqa: F401


@wp.func
def element_alpha(
    c: int,
    # Model:
    elem_idx: wp.array[wp.vec4i],
    elem_scene: wp.array[wp.int32],
    vertex_stiffness: wp.array[float],
    stiffness_scale: wp.array[float],
    elem_log_alpha: wp.array[wp.vec4],
):
    """XPBD compliance (stretch, bend) of element ``c`` from the SSD stiffness (Sec. 4.2 -> 4.3).

    s = mean vertex stiffness (2 edge vertices for stretch, 4 hinge vertices for bending),
    alpha = exp((1 - s) log alpha_soft + s log alpha_stiff) / scale, with the element's
    (log alpha_stiff, log alpha_soft) pairs [stretch, bend] and the scene's scale (> 0).
    """
    e = elem_idx[c]
    la = elem_log_alpha[c]
    inv_scale = 1.0 / stiffness_scale[elem_scene[c]]
    s2 = (vertex_stiffness[e[0]] + vertex_stiffness[e[1]]) * 0.5
    bend = float(0.0)
    if e[2] >= 0:
        s4 = (vertex_stiffness[e[0]] + vertex_stiffness[e[1]] + vertex_stiffness[e[2]] + vertex_stiffness[e[3]]) * 0.25
        bend = wp.exp(la[3] + (la[2] - la[3]) * s4) * inv_scale
    return wp.vec2(wp.exp(la[1] + (la[0] - la[1]) * s2) * inv_scale, bend)


@wp.kernel
def element_compliance(
    # Model:
    elem_idx: wp.array[wp.vec4i],
    elem_scene: wp.array[wp.int32],
    vertex_stiffness: wp.array[float],
    stiffness_scale: wp.array[float],
    elem_log_alpha: wp.array[wp.vec4],
    # State out:
    compliance_out: wp.array[wp.vec2],
):
    """Each element's :func:`element_alpha` (the persistent CUDA kernel computes its elements' itself)."""
    c = wp.tid()
    compliance_out[c] = element_alpha(c, elem_idx, elem_scene, vertex_stiffness, stiffness_scale, elem_log_alpha)


@wp.kernel(enable_backward=False)
def flag_nonfinite_vec3(
    # State in:
    x_in: wp.array[wp.vec3],
    # State out:
    flag_out: wp.array[wp.int32],
):
    """flag_out[0] = 1 if any component of ``x_in`` is NaN or infinite."""
    i = wp.tid()
    v = x_in[i]
    if not (wp.isfinite(v[0]) and wp.isfinite(v[1]) and wp.isfinite(v[2])):
        flag_out[0] = 1


@wp.kernel(enable_backward=False)
def flag_nonfinite_float(
    # State in:
    x_in: wp.array[float],
    # State out:
    flag_out: wp.array[wp.int32],
):
    """flag_out[0] = 1 if any entry of ``x_in`` is NaN or infinite."""
    i = wp.tid()
    if not wp.isfinite(x_in[i]):
        flag_out[0] = 1


@wp.kernel(enable_backward=False)
def begin_frame(
    # State in:
    q_in: wp.array[wp.vec3],
    qd_in: wp.array[wp.vec3],
    # State out:
    q_out: wp.array[wp.vec3],
    qd_out: wp.array[wp.vec3],
    contact_out: wp.array[float],
):
    """Copy the input state to the output state and clear the contact flags (a kernel, so it captures on CPU too)."""
    i = wp.tid()
    q_out[i] = q_in[i]
    qd_out[i] = qd_in[i]
    contact_out[i] = 0.0


@wp.kernel(enable_backward=False)
def fill_float(
    value: float,
    # State out:
    x_out: wp.array[float],
):
    """x_out[i] = value."""
    x_out[wp.tid()] = value


@wp.kernel(enable_backward=False)
def fill_vec2(
    # State out:
    x_out: wp.array[wp.vec2],
):
    """x_out[i] = 0."""
    x_out[wp.tid()] = wp.vec2(0.0, 0.0)


@wp.kernel(enable_backward=False)
def fill_vec3(
    # State out:
    x_out: wp.array[wp.vec3],
):
    """x_out[i] = 0."""
    x_out[wp.tid()] = wp.vec3(0.0, 0.0, 0.0)


@wp.kernel(enable_backward=False)
def advance_hand(
    # Control in:
    a_new: wp.array[wp.vec3],
    b_new: wp.array[wp.vec3],
    # Control (in place):
    a0: wp.array[wp.vec3],
    a1: wp.array[wp.vec3],
    b0: wp.array[wp.vec3],
    b1: wp.array[wp.vec3],
):
    """A new frame of hand motion (decafsim.scene.Control.advance_hand): frame end -> start, the new end [m]."""
    i = wp.tid()
    a0[i] = a1[i]
    a1[i] = a_new[i]
    b0[i] = b1[i]
    b1[i] = b_new[i]


@wp.func
def capsule_sweep_box(
    i: int,
    # Control:
    a0: wp.array[wp.vec3],
    b0: wp.array[wp.vec3],
    a1: wp.array[wp.vec3],
    b1: wp.array[wp.vec3],
    r0: wp.array[wp.vec2],
    r1: wp.array[wp.vec2],
):
    """(lo, hi [m], largest radius [m]) of capsule ``i``'s four ends over the frame."""
    lo = wp.min(a0[i], wp.min(wp.min(b0[i], a1[i]), b1[i]))
    hi = wp.max(a0[i], wp.max(wp.max(b0[i], a1[i]), b1[i]))
    return lo, hi, wp.max(wp.max(r0[i][0], r0[i][1]), wp.max(r1[i][0], r1[i][1]))


@wp.func
def padded_hand_box(lo: wp.vec3, hi: wp.vec3, rmax: float, thickness: float, smooth: float, count: int):
    """(lo, hi) [m] of a hand's box of capsule ends grown so that C > 0 outside it: by the largest radius, the
    thickness, and smooth * log(count), by which the soft minimum lies at most below the hard one."""
    m = rmax + wp.max(thickness, 0.0) + smooth * wp.log(float(wp.max(count, 1))) + 1.0e-4
    pad = wp.vec3(m, m, m)
    return lo - pad, hi + pad


@wp.kernel(enable_backward=False)
def hand_bounds(
    # Model:
    hand_capsule_start: wp.array[wp.int32],
    hand_capsule_count: wp.array[wp.int32],
    hand_smooth: wp.array[float],
    hand_thickness: wp.array[float],
    # Control:
    a0: wp.array[wp.vec3],
    b0: wp.array[wp.vec3],
    a1: wp.array[wp.vec3],
    b1: wp.array[wp.vec3],
    r0: wp.array[wp.vec2],
    r1: wp.array[wp.vec2],
    # State out:
    lo_out: wp.array[wp.vec3],
    hi_out: wp.array[wp.vec3],
):
    """Box of hand h over the whole frame's sweep, inflated so that C > 0 outside it (:func:`padded_hand_box`):
    every capsule point lies within its largest radius of the hull of its four ends (:func:`capsule_sweep_box`).
    The min / max are exact in any order: the persistent CUDA kernel's own boxes are these (but for its pad's
    fast-math log)."""
    h = wp.tid()
    start = hand_capsule_start[h]
    count = hand_capsule_count[h]
    lo = wp.vec3(1.0e30, 1.0e30, 1.0e30)
    hi = wp.vec3(-1.0e30, -1.0e30, -1.0e30)
    rmax = float(0.0)
    for k in range(count):
        clo, chi, cr = capsule_sweep_box(start + k, a0, b0, a1, b1, r0, r1)
        lo = wp.min(lo, clo)
        hi = wp.max(hi, chi)
        rmax = wp.max(rmax, cr)
    lo, hi = padded_hand_box(lo, hi, rmax, hand_thickness[h], hand_smooth[h], count)
    lo_out[h] = lo
    hi_out[h] = hi


@wp.kernel(enable_backward=False)
def capsules_now(
    # Model:
    hand_capsule_start: wp.array[wp.int32],
    hand_capsule_count: wp.array[wp.int32],
    hand_smooth: wp.array[float],
    hand_thickness: wp.array[float],
    s: float,
    # Control:
    a0: wp.array[wp.vec3],
    b0: wp.array[wp.vec3],
    a1: wp.array[wp.vec3],
    b1: wp.array[wp.vec3],
    r0: wp.array[wp.vec2],
    r1: wp.array[wp.vec2],
    # State out:
    capsule_now_out: wp.array[wp.vec4],
):
    """Every capsule of hand h at frame fraction ``s``: cull sphere, (a, ra), (b, rb) [m] (one thread per hand;
    :func:`~decafsim.kernels.xpbd_contact.hand_capsules_now`)."""
    hand_capsules_now(wp.tid(), 0, hand_capsule_start, hand_capsule_count, hand_smooth, hand_thickness, a0, b0, a1, b1, r0, r1, s, capsule_now_out)


@wp.kernel(enable_backward=False)
def eval_hand_sdf_now(
    capsule_now: wp.array[wp.vec4],
    start: int,
    count: int,
    smooth: float,
    points_in: wp.array[wp.vec3],
    phi_out: wp.array[float],
    grad_out: wp.array[wp.vec3],
):
    """:func:`~decafsim.kernels.xpbd_contact.hand_sdf_now` at many points (tests)."""
    i = wp.tid()
    phi, grad = hand_sdf_now(points_in[i], capsule_now, start, count, smooth)
    phi_out[i] = phi
    grad_out[i] = grad


@wp.kernel(enable_backward=False)
def eval_hand_distance(
    # Model:
    vertex_scene: wp.array[wp.int32],
    scene_hand_start: wp.array[wp.int32],
    scene_hand_count: wp.array[wp.int32],
    hand_capsule_start: wp.array[wp.int32],
    hand_capsule_count: wp.array[wp.int32],
    hand_smooth: wp.array[float],
    # Control:
    a0: wp.array[wp.vec3],
    b0: wp.array[wp.vec3],
    a1: wp.array[wp.vec3],
    b1: wp.array[wp.vec3],
    r0: wp.array[wp.vec2],
    r1: wp.array[wp.vec2],
    s: float,
    # State in:
    q_in: wp.array[wp.vec3],
    # State out:
    phi_out: wp.array[float],
):
    """phi_out[i] = min over the hands of vertex i's scene of the signed distance [m] (1e10: none)."""
    i = wp.tid()
    b = vertex_scene[i]
    best = float(1.0e10)
    for k in range(scene_hand_count[b]):
        h = scene_hand_start[b] + k
        phi, grad = hand_sdf_lerp(q_in[i], a0, b0, a1, b1, r0, r1, s, hand_capsule_start[h], hand_capsule_count[h], hand_smooth[h])
        best = wp.min(best, phi)
    phi_out[i] = best


@wp.kernel
def mesh_clearance(
    mesh: wp.uint64,
    rest: wp.array[wp.vec3],
    thickness: float,
    clearance_out: wp.array[float],
):
    """Per vertex: distance [m] its rest position may move before it can reach a mesh collider.

    clearance = dist(rest, mesh) - thickness - 0.1 mm (0 when at or inside the collider). By
    the triangle inequality a vertex at p with |p - rest| <= clearance is farther than
    ``thickness`` from the mesh, so the collider query can be skipped (exact, not a heuristic).
    """
    i = wp.tid()
    q = wp.mesh_query_point_sign_normal(mesh, rest[i], 10.0)
    c = float(0.0)
    if q.result:
        d = wp.length(rest[i] - wp.mesh_eval_position(mesh, q.face, q.u, q.v))
        if q.sign > 0.0:
            c = wp.max(d - thickness - 1.0e-4, 0.0)
    clearance_out[i] = c
