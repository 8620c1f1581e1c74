"""The frame's start on the solver's default paths: stiffness-to-compliance mapping (Sec. 4.2 -> 4.3), the input
state copied to the output, the hands' boxes over the frame's sweep, and the non-finite check.

Its own small module (``kernels/xpbd_misc.py`` holds the rest of the solver's utilities) because Warp compiles
modules whole: the CPU's default step needs only these and ``kernels/xpbd_sequential.py``, and a cold kernel
cache then compiles 0.7 s here instead of 2.2 s for all of xpbd_misc (benchmarks/bench_cold_start.py).
"""

import warp as wp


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
