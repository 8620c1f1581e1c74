"""Friction of head vertices against the hands and the mesh colliders.

Friction (Mueller et al. 2007; Macklin et al. 2014), once per substep after the iterations,
with d = (p - x) - (motion of the hand surface point under p during the substep) and its
tangential part d_t = d - (d.n) n:
    |d_t| <  mu_s acc  ->  p -= d_t                          (static: stick to the hand)
    else               ->  p -= d_t min(mu_k acc / |d_t|, 1)  (kinetic: slide, slowed)
On a flat support under gravity g this gives the Coulomb laws: acc = g_n h^2 per substep,
so sliding decelerates by mu_k g_n and sticking holds while the surface accelerates by
less than mu_s g_n. ``acc`` is the depth the collision of :mod:`~decafsim.kernels.xpbd_contact`
removed in the substep (its position-level normal multiplier).

Inside: :func:`coulomb_friction` (the law above), :func:`mesh_friction` (along the nearest face
normal of the mesh colliders) and ``friction_vertex`` (:func:`friction_function`), which picks the
collider a vertex touched; the hand's surface motion is
:func:`~decafsim.kernels.capsule_sweep.hand_surface_motion`.
"""

import functools

import warp as wp

from decafsim.kernels.capsule_sweep import hand_sdf_lerp, hand_surface_motion
from decafsim.kernels.xpbd_contact import SOURCE_MESH


@wp.func
def coulomb_friction(p: wp.vec3, x: wp.vec3, disp: wp.vec3, n: wp.vec3, acc: float, mu_s: float, mu_k: float):
    """Position-level static / kinetic friction (module docstring): returns the corrected p."""
    d = (p - x) - disp
    dt = d - n * wp.dot(d, n)
    lt = wp.length(dt)
    if lt < mu_s * acc:
        p = p - dt
    elif lt > 1.0e-12:
        p = p - dt * wp.min(mu_k * acc / lt, 1.0)
    return p


@wp.func
def mesh_friction(p: wp.vec3, x: wp.vec3, acc: float, mesh: wp.uint64, max_dist: float, mu_s: float, mu_k: float):
    """Friction against the static mesh colliders, along the normal of the face nearest ``p``."""
    q = wp.mesh_query_point_sign_normal(mesh, p, max_dist)
    if q.result:
        n = wp.mesh_eval_face_normal(mesh, q.face)
        p = coulomb_friction(p, x, wp.vec3(0.0, 0.0, 0.0), n, acc, mu_s, mu_k)
    return p


@functools.cache
def friction_function(mesh_colliders: bool):
    """``friction_vertex`` with the mesh colliders' friction compiled in (``mesh_colliders``) or left out (``wp.static``:
    a vertex whose source is a mesh then keeps its position; the taped path of a model without meshes)."""

    @wp.func(inline=True)
    def friction_vertex(
        p: wp.vec3,
        x: wp.vec3,
        acc: float,
        src: int,
        # Model:
        hand_capsule_start: wp.array[wp.int32],
        hand_capsule_count: wp.array[wp.int32],
        hand_smooth: wp.array[float],
        hand_mu_static: wp.array[float],
        hand_mu_kinetic: wp.array[float],
        mesh: wp.uint64,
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
        """Friction against the collider ``src`` the vertex touched in this substep."""
        if acc > 0.0 and src >= 0:
            start = hand_capsule_start[src]
            count = hand_capsule_count[src]
            smooth = hand_smooth[src]
            phi, grad = hand_sdf_lerp(p, a0, b0, a1, b1, r0, r1, s1, start, count, smooth)
            g = wp.length(grad)
            if g > 1.0e-6:
                disp = hand_surface_motion(p, a0, b0, a1, b1, r0, r1, s0, s1, start, count, smooth)
                p = coulomb_friction(p, x, disp, grad / g, acc, hand_mu_static[src], hand_mu_kinetic[src])
        elif wp.static(mesh_colliders):
            if acc > 0.0 and src == SOURCE_MESH:
                p = mesh_friction(p, x, acc, mesh, mesh_max_dist, mesh_mu_static, mesh_mu_kinetic)
        return p

    return friction_vertex


friction_vertex = friction_function(True)
