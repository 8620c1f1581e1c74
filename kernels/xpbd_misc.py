"""Solver utilities: fills, the differentiable Gauss-Seidel colours' copy of the vertices they do not move, the hand's
per-frame advance and its substep capsules, and hand distances (the frame's start is kernels/xpbd_frame.py, the
colliders' rest clearance kernels/mesh_clearance.py)."""

import warp as wp

from decafsim.kernels.capsule_sweep import hand_sdf_lerp
from decafsim.kernels.xpbd_contact import hand_capsules_now, hand_sdf_now


@wp.kernel
def copy_untouched(
    # Model:
    touched: wp.array[wp.int32],
    # State in:
    q_in: wp.array[wp.vec3],
    # State out:
    q_out: wp.array[wp.vec3],
):
    """q_out[i] = q_in[i] for the vertices one colour does not move (touched[i] == 0)."""
    i = wp.tid()
    if touched[i] == 0:
        q_out[i] = q_in[i]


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
    """A new frame of hand motion (decafsim.sim.scene.Control.advance_hand): frame end -> start, the new end [m]."""
    i = wp.tid()
    a0[i] = a1[i]
    a1[i] = a_new[i]
    b0[i] = b1[i]
    b1[i] = b_new[i]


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
