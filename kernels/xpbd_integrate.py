"""XPBD substep integration: prediction with kinematic pins, friction and velocity update.

Paper Sec. 4.3 / Macklin et al. 2016: positions are predicted explicitly, projected by the
constraints of Eq. 17-20, then friction is applied to vertices that touched a collider and
velocities are recovered from the change of position, v = (p - x) / h. No velocity clamp.
In and out arrays may alias in every kernel here.
"""

import functools
import types

import warp as wp

from decafsim.kernels import forward_only, local_kernel
from decafsim.kernels.xpbd_contact import SOURCE_NONE, contact_mesh
from decafsim.kernels.xpbd_friction import friction_function


@wp.func(inline=True)
def predict_vertex(
    i: int,
    x: wp.vec3,
    v: wp.vec3,
    inv_mass: wp.array[float],
    pinned: wp.array[wp.int32],
    gravity: wp.vec3,
    h: float,
    s1: float,
    pin_target0: wp.array[wp.vec3],
    pin_target1: wp.array[wp.vec3],
):
    """Predicted position of vertex i: x + h (v + h g), or its pin target at fraction s1."""
    p = x
    if pinned[i] != 0:
        p = pin_target0[i] * (1.0 - s1) + pin_target1[i] * s1
    elif inv_mass[i] > 0.0:
        p = x + (v + gravity * h) * h
    return p


@wp.kernel
def predict(
    # Model:
    inv_mass: wp.array[float],
    pinned: wp.array[wp.int32],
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
    x_prev_out: wp.array[wp.vec3],
    q_out: wp.array[wp.vec3],
    acc_out: wp.array[float],
    src_out: wp.array[wp.int32],
    lam_track_out: wp.array[float],
):
    """p = x + h (v + h g); a pinned vertex goes to its target at frame fraction ``s1``.

    Pinned vertices are kinematic: their target moves linearly from ``pin_target0`` (frame
    start) to ``pin_target1`` (frame end). Also clears the per-substep contact and tracking
    multipliers.
    """
    i = wp.tid()
    x = q_in[i]
    x_prev_out[i] = x
    q_out[i] = predict_vertex(i, x, qd_in[i], inv_mass, pinned, gravity, h, s1, pin_target0, pin_target1)
    acc_out[i] = 0.0
    src_out[i] = SOURCE_NONE
    lam_track_out[i] = 0.0


def finish_pass(module: str, *, mesh_colliders: bool, enable_backward: bool) -> types.SimpleNamespace:
    """``finish_vertex`` and the kernel ``finish`` in Warp module ``module``, with the mesh colliders' friction and
    projection compiled in (``mesh_colliders``) or left out (``wp.static``; the ``mesh`` argument is then ignored)."""

    @wp.func(inline=True)
    def finish_vertex(
        i: int,
        x: wp.vec3,
        p: wp.vec3,
        acc: float,
        src: int,
        # Model:
        hand_capsule_start: wp.array[wp.int32],
        hand_capsule_count: wp.array[wp.int32],
        hand_smooth: wp.array[float],
        hand_mu_static: wp.array[float],
        hand_mu_kinetic: wp.array[float],
        mesh: wp.uint64,
        mesh_thickness: float,
        mesh_max_dist: float,
        mesh_mu_static: float,
        mesh_mu_kinetic: float,
        # Control:
        a0: wp.array[wp.vec3],
        b0: wp.array[wp.vec3],
        a1: wp.array[wp.vec3],
        b1: wp.array[wp.vec3],
        r0: wp.array[wp.vec2],
        r1: wp.array[wp.vec2],
        s0: float,
        s1: float,
    ):
        """Friction of one vertex, returns the corrected position.

        Friction moves a vertex tangentially to the surface it touched; a vertex squeezed between
        the hand and a mesh collider (skin between a finger and the skull) could be dragged into
        the collider that way, so mesh colliders are projected once more afterwards: bone wins.
        """
        if acc > 0.0:
            p = wp.static(friction_function(mesh_colliders))(
                p, x, acc, src, hand_capsule_start, hand_capsule_count, hand_smooth, hand_mu_static,
                hand_mu_kinetic, mesh, mesh_max_dist, mesh_mu_static, mesh_mu_kinetic, a0, b0, a1, b1, r0, r1, s0, s1,
            )
            if wp.static(mesh_colliders):
                if mesh != wp.uint64(0):
                    p, _acc, _src = contact_mesh(p, acc, src, mesh, mesh_thickness, mesh_max_dist)
        return p

    @local_kernel(module, enable_backward=enable_backward)
    def finish(
        # Model:
        hand_capsule_start: wp.array[wp.int32],
        hand_capsule_count: wp.array[wp.int32],
        hand_smooth: wp.array[float],
        hand_mu_static: wp.array[float],
        hand_mu_kinetic: wp.array[float],
        mesh: wp.uint64,
        mesh_thickness: float,
        mesh_max_dist: float,
        mesh_mu_static: float,
        mesh_mu_kinetic: float,
        h: float,
        damping_factor: float,
        s0: float,
        s1: float,
        # Control:
        a0: wp.array[wp.vec3],
        b0: wp.array[wp.vec3],
        a1: wp.array[wp.vec3],
        b1: wp.array[wp.vec3],
        r0: wp.array[wp.vec2],
        r1: wp.array[wp.vec2],
        # State in:
        x_prev_in: wp.array[wp.vec3],
        q_in: wp.array[wp.vec3],
        acc_in: wp.array[float],
        src_in: wp.array[wp.int32],
        # State out:
        q_out: wp.array[wp.vec3],
        qd_out: wp.array[wp.vec3],
        contact_out: wp.array[float],
    ):
        """Friction, then v = (p - x) / h * damping_factor (damping_factor = max(0, 1 - damping h)).

        ``contact_out[i]`` is set to 1 when the vertex touched a collider in this substep (never cleared here).
        """
        i = wp.tid()
        x = x_prev_in[i]
        acc = acc_in[i]
        p = finish_vertex(
            i, x, q_in[i], acc, src_in[i], hand_capsule_start, hand_capsule_count, hand_smooth, hand_mu_static,
            hand_mu_kinetic, mesh, mesh_thickness, mesh_max_dist, mesh_mu_static, mesh_mu_kinetic, a0, b0, a1, b1, r0, r1,
            s0, s1,
        )
        q_out[i] = p
        qd_out[i] = (p - x) * (damping_factor / h)
        if acc > 0.0:
            contact_out[i] = 1.0

    return types.SimpleNamespace(finish_vertex=finish_vertex, finish=finish)


# for models without requires_grad (kernels.forward_only: with adjoints this module compiles ~4x longer cold)
_FORWARD_FINISH = finish_pass(__name__ + "_forward", mesh_colliders=True, enable_backward=False)
finish_vertex = _FORWARD_FINISH.finish_vertex  # with mesh colliders (kernels/xpbd_sequential.py calls it)
FORWARD = forward_only(__name__ + "_forward", predict)
FORWARD.finish = _FORWARD_FINISH.finish


@functools.cache
def taped(mesh_colliders: bool) -> types.SimpleNamespace:
    """``predict`` and ``finish`` with adjoints for the differentiable path, in a Warp module per ``mesh_colliders``
    (the mesh colliders' friction and projection only for a model that has some)."""
    name = f"{__name__}_taped{'_mesh' if mesh_colliders else ''}"
    ns = types.SimpleNamespace(predict=wp.kernel(predict.func, module=name))
    ns.finish = finish_pass(name, mesh_colliders=mesh_colliders, enable_backward=True).finish
    return ns
