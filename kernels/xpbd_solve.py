"""XPBD projection passes shared by every solver path (paper Sec. 4.3, Eq. 17-20).

Elements live in one structure-of-arrays list sorted by (colour, scene). One element is an
edge (p1, p2) with its stretch constraint (Eq. 17) and, for an interior edge, the bending
constraint (Eq. 18) of the two triangles that share it, (p1, p2, p3, p4): both projected by
one thread from the same positions, which halves the element count and the colours. ``elem_idx[c]``
is (p1, p2, p3, p4), or (p1, p2, -1, -1) for a boundary edge; rest, compliance and lambda
are vec2 (stretch, bend); one element's correction and its adjoint are kernels/xpbd_element.py. One colour
shares no vertex, so a launch over one colour's range is race-free
Gauss-Seidel; the same kernel is pure (out-of-place) when ``q_in``/``q_out`` differ, which
is what the differentiable path uses (:func:`~decafsim.kernels.xpbd_misc.copy_untouched` fills the vertices
the colour does not move). In and out arrays may alias in every kernel here.

The kernels defined at module level here are templates: the solvers launch their copies in :data:`FORWARD` (no
adjoints) and :func:`taped` (one module per differentiable path), so a cold cache compiles only what a path runs.
"""

import functools
import types

import warp as wp

from decafsim.kernels import forward_only, local_kernel
from decafsim.kernels.xpbd_contact import contact_hands, contact_hands_now, contact_mesh, near_hands
from decafsim.kernels.xpbd_element import element_correction
from decafsim.kernels.xpbd_planes import needs_exact_contact, plane_push
from decafsim.kernels.xpbd_track import track_correction
from decafsim.kernels.xpbd_warm import warm_start_move


@wp.kernel
def solve_elements(
    # Model:
    offset: int,
    elem_idx: wp.array[wp.vec4i],
    elem_rest: wp.array[wp.vec2],
    elem_compliance: wp.array[wp.vec2],
    inv_mass: wp.array[float],
    inv_h2: float,
    # State in:
    q_in: wp.array[wp.vec3],
    lambda_in: wp.array[wp.vec2],
    # State out:
    q_out: wp.array[wp.vec3],
    lambda_out: wp.array[wp.vec2],
):
    """Gauss-Seidel pass over the elements [offset, offset + dim) of one colour (Eq. 17, 18)."""
    c = offset + wp.tid()
    e = elem_idx[c]
    i1 = e[0]
    i2 = e[1]
    i3 = wp.max(e[2], 0)
    i4 = wp.max(e[3], 0)
    d1, d2, d3, d4, dl = element_correction(
        e, q_in[i1], q_in[i2], q_in[i3], q_in[i4],
        inv_mass[i1], inv_mass[i2], inv_mass[i3], inv_mass[i4],
        elem_rest[c], elem_compliance[c] * inv_h2, lambda_in[c],
    )
    q_out[i1] = q_in[i1] + d1
    q_out[i2] = q_in[i2] + d2
    if e[2] >= 0:
        q_out[i3] = q_in[i3] + d3
        q_out[i4] = q_in[i4] + d4
    lambda_out[c] = lambda_in[c] + dl


@wp.kernel
def solve_elements_jacobi(
    # Model:
    elem_idx: wp.array[wp.vec4i],
    elem_rest: wp.array[wp.vec2],
    elem_compliance: wp.array[wp.vec2],
    inv_mass: wp.array[float],
    inv_h2: float,
    # State in:
    q_in: wp.array[wp.vec3],
    lambda_in: wp.array[wp.vec2],
    # State out:
    delta_out: wp.array[wp.vec3],
    lambda_out: wp.array[wp.vec2],
):
    """Jacobi pass over all elements: corrections are atomically summed into ``delta_out``. ``inv_mass``: the
    split inverse masses (``Model.split_inv_mass``, w_i times the elements at vertex i) for mass splitting, the
    plain ones for atomic-add Jacobi."""
    c = wp.tid()
    e = elem_idx[c]
    i1 = e[0]
    i2 = e[1]
    i3 = wp.max(e[2], 0)
    i4 = wp.max(e[3], 0)
    d1, d2, d3, d4, dl = element_correction(
        e, q_in[i1], q_in[i2], q_in[i3], q_in[i4],
        inv_mass[i1], inv_mass[i2], inv_mass[i3], inv_mass[i4],
        elem_rest[c], elem_compliance[c] * inv_h2, lambda_in[c],
    )
    wp.atomic_add(delta_out, i1, d1)
    wp.atomic_add(delta_out, i2, d2)
    if e[2] >= 0:
        wp.atomic_add(delta_out, i3, d3)
        wp.atomic_add(delta_out, i4, d4)
    lambda_out[c] = lambda_in[c] + dl


@wp.kernel
def apply_delta(
    # Model:
    inv_count: wp.array[float],
    # State in:
    q_in: wp.array[wp.vec3],
    delta_in: wp.array[wp.vec3],
    # State out:
    q_out: wp.array[wp.vec3],
):
    """q_out = q_in + delta * inv_count: 1/(elements at the vertex) averages (Macklin et al. 2014; with the elements
    projected on split masses, SolverXPBD's mass splitting), 1 is plain Jacobi."""
    i = wp.tid()
    q_out[i] = q_in[i] + delta_in[i] * inv_count[i]


@wp.kernel
def stretch_residual(
    # Model:
    elem_idx: wp.array[wp.vec4i],
    elem_rest: wp.array[wp.vec2],
    slot: int,
    # State in:
    q_in: wp.array[wp.vec3],
    # State out:
    residual_out: wp.array[float],
):
    """residual_out[slot] = max over edges of |C| / l0 (Eq. 17), by atomic max."""
    c = wp.tid()
    e = elem_idx[c]
    l0 = elem_rest[c][0]
    if l0 > 0.0:
        r = wp.abs(wp.length(q_in[e[0]] - q_in[e[1]]) - l0) / l0
        wp.atomic_max(residual_out, slot, r)


def vertex_pass(module: str, *, culled_contact: bool, mesh_colliders: bool, enable_backward: bool,
                methods=("gauss_seidel", "jacobi")) -> types.SimpleNamespace:
    """The per-vertex pass (tracking Eq. 20, collisions Eq. 19) built for one set of features, in Warp module ``module``.

    Returns ``vertex_correction`` and the kernels of ``methods``: ``solve_vertices`` (Gauss-Seidel),
    ``solve_vertices_jacobi`` (Jacobi) and ``warm_vertices`` ("warm": the warm start's substep start; Warp compiles a
    module whole, so a path builds only its own). The features are
    fixed when the code is generated (``wp.static``): ``culled_contact`` compiles the culled hand contact of the
    forward-only passes, which the kernels' ``cull`` argument then chooses at run time (without the feature ``cull`` is
    ignored and the contact is the exact one); ``mesh_colliders`` compiles the mesh colliders (without it the ``mesh``
    argument is ignored). The taped path leaves out what it does not run: its adjoints are most of a cold compile
    (benchmarks/bench_cold_start.py).
    """

    @wp.func(inline=True)
    def vertex_correction(
        i: int,
        p: wp.vec3,
        acc: float,
        src: int,
        lam_t: float,
        plane: wp.vec4,
        plane_mode: int,
        track: int,
        held: float,
        # Model:
        inv_mass: wp.array[float],
        vertex_scene: wp.array[wp.int32],
        track_compliance: wp.array[float],
        scene_hand_start: wp.array[wp.int32],
        scene_hand_count: wp.array[wp.int32],
        hand_capsule_start: wp.array[wp.int32],
        hand_capsule_count: wp.array[wp.int32],
        hand_smooth: wp.array[float],
        hand_thickness: wp.array[float],
        mesh: wp.uint64,
        mesh_thickness: float,
        mesh_max_dist: float,
        mesh_rest: wp.array[wp.vec3],
        mesh_clearance: wp.array[float],
        inv_h2: float,
        s: float,
        cull: int,
        capsule_now: wp.array[wp.vec4],
        # Control:
        track_weight: wp.array[float],
        track_target: wp.array[wp.vec3],
        hand_lo: wp.array[wp.vec3],
        hand_hi: wp.array[wp.vec3],
        a0: wp.array[wp.vec3],
        b0: wp.array[wp.vec3],
        a1: wp.array[wp.vec3],
        b1: wp.array[wp.vec3],
        r0: wp.array[wp.vec2],
        r1: wp.array[wp.vec2],
    ):
        """Per-vertex constraints of one iteration: tracking (Eq. 20), then collisions (Eq. 19).

        ``track`` 0 leaves the tracking out and ``held`` [m] is added to a plane contact's removed depth: the warm
        start's contact pass (kernels/xpbd_warm.py); the sweeps pass 1 and 0.0.

        The hand: the substep's plane of :mod:`~decafsim.kernels.xpbd_planes` (``plane``, ``plane_mode``) where the
        vertex has one, else the exact contact below where :func:`~decafsim.kernels.xpbd_planes.needs_exact_contact`.

        With ``cull`` != 0 (the forward-only passes, built with ``culled_contact``) the hand contact reads this
        substep's capsules from ``capsule_now`` (:func:`~decafsim.kernels.xpbd_contact.hand_capsules_now`), runs
        only for vertices inside a capsule's cull sphere (exact: elsewhere C > 0) and takes the one-pass soft
        minimum :func:`~decafsim.kernels.xpbd_contact.hand_sdf_now`. The taped path is built without it: the
        two-pass soft minimum of the interpolated capsules, whose adjoint Warp generates (a buffer per
        substep would be needed for the replay of ``capsule_now``).
        """
        w = inv_mass[i]
        if w > 0.0:
            if track != 0:
                p, lam_t = track_correction(p, w, track_target[i], track_weight[i], track_compliance[i], inv_h2, lam_t)
            b = vertex_scene[i]
            if plane_mode >= 0:  # the substep's contact plane (kernels/xpbd_planes.py)
                dp, removed = plane_push(p, plane)
                if removed != 0.0:
                    p = p + dp
                    acc = acc + removed
                    src = plane_mode
                    if held != 0.0:
                        acc = acc + held
            elif needs_exact_contact(p, plane, plane_mode):
                culled = False
                if wp.static(culled_contact):
                    culled = cull != 0
                if not culled:
                    dp, dacc, src = contact_hands(
                        p, src, b, scene_hand_start, scene_hand_count, hand_capsule_start,
                        hand_capsule_count, hand_smooth, hand_thickness, hand_lo, hand_hi, a0, b0, a1, b1, r0, r1, s,
                    )
                    p = p + dp
                    acc = acc + dacc
                elif wp.static(culled_contact):
                    if near_hands(p, b, scene_hand_start, scene_hand_count, hand_capsule_start, hand_capsule_count,
                                  hand_lo, hand_hi, capsule_now):
                        dp, dacc, src = contact_hands_now(
                            p, src, b, scene_hand_start, scene_hand_count, hand_capsule_start,
                            hand_capsule_count, hand_smooth, hand_thickness, hand_lo, hand_hi, capsule_now,
                        )
                        p = p + dp
                        acc = acc + dacc
            if wp.static(mesh_colliders):
                # cull: a vertex closer to its rest position than that position's clearance cannot touch
                if mesh != wp.uint64(0) and wp.length(p - mesh_rest[i]) > mesh_clearance[i]:
                    p, acc, src = contact_mesh(p, acc, src, mesh, mesh_thickness, mesh_max_dist)
        return p, acc, src, lam_t

    passes = types.SimpleNamespace(vertex_correction=vertex_correction)
    if "gauss_seidel" in methods:

        @local_kernel(module, enable_backward=enable_backward)
        def solve_vertices(
            # Model:
            inv_mass: wp.array[float],
            vertex_scene: wp.array[wp.int32],
            track_compliance: wp.array[float],
            scene_hand_start: wp.array[wp.int32],
            scene_hand_count: wp.array[wp.int32],
            hand_capsule_start: wp.array[wp.int32],
            hand_capsule_count: wp.array[wp.int32],
            hand_smooth: wp.array[float],
            hand_thickness: wp.array[float],
            mesh: wp.uint64,
            mesh_thickness: float,
            mesh_max_dist: float,
            mesh_rest: wp.array[wp.vec3],
            mesh_clearance: wp.array[float],
            inv_h2: float,
            s: float,
            cull: int,
            capsule_now: wp.array[wp.vec4],
            # Control:
            track_weight: wp.array[float],
            track_target: wp.array[wp.vec3],
            hand_lo: wp.array[wp.vec3],
            hand_hi: wp.array[wp.vec3],
            a0: wp.array[wp.vec3],
            b0: wp.array[wp.vec3],
            a1: wp.array[wp.vec3],
            b1: wp.array[wp.vec3],
            r0: wp.array[wp.vec2],
            r1: wp.array[wp.vec2],
            # State in:
            q_in: wp.array[wp.vec3],
            acc_in: wp.array[float],
            src_in: wp.array[wp.int32],
            lam_track_in: wp.array[float],
            plane: wp.array[wp.vec4],
            plane_mode: wp.array[wp.int32],
            # State out:
            q_out: wp.array[wp.vec3],
            acc_out: wp.array[float],
            src_out: wp.array[wp.int32],
            lam_track_out: wp.array[float],
        ):
            """One iteration of the per-vertex constraints (tracking Eq. 20, collision Eq. 19)."""
            i = wp.tid()
            p, acc, src, lam_t = vertex_correction(
                i, q_in[i], acc_in[i], src_in[i], lam_track_in[i], plane[i], plane_mode[i], 1, 0.0,
                inv_mass, vertex_scene, track_compliance, scene_hand_start, scene_hand_count, hand_capsule_start,
                hand_capsule_count, hand_smooth, hand_thickness, mesh, mesh_thickness, mesh_max_dist, mesh_rest, mesh_clearance, inv_h2, s,
                cull, capsule_now, track_weight, track_target, hand_lo, hand_hi, a0, b0, a1, b1, r0, r1,
            )
            q_out[i] = p
            acc_out[i] = acc
            src_out[i] = src
            lam_track_out[i] = lam_t

        passes.solve_vertices = solve_vertices
    if "jacobi" in methods:

        @local_kernel(module, enable_backward=enable_backward)
        def solve_vertices_jacobi(
            # Model:
            inv_count: wp.array[float],
            clear_delta: int,
            inv_mass: wp.array[float],
            vertex_scene: wp.array[wp.int32],
            track_compliance: wp.array[float],
            scene_hand_start: wp.array[wp.int32],
            scene_hand_count: wp.array[wp.int32],
            hand_capsule_start: wp.array[wp.int32],
            hand_capsule_count: wp.array[wp.int32],
            hand_smooth: wp.array[float],
            hand_thickness: wp.array[float],
            mesh: wp.uint64,
            mesh_thickness: float,
            mesh_max_dist: float,
            mesh_rest: wp.array[wp.vec3],
            mesh_clearance: wp.array[float],
            inv_h2: float,
            s: float,
            cull: int,
            capsule_now: wp.array[wp.vec4],
            # Control:
            track_weight: wp.array[float],
            track_target: wp.array[wp.vec3],
            hand_lo: wp.array[wp.vec3],
            hand_hi: wp.array[wp.vec3],
            a0: wp.array[wp.vec3],
            b0: wp.array[wp.vec3],
            a1: wp.array[wp.vec3],
            b1: wp.array[wp.vec3],
            r0: wp.array[wp.vec2],
            r1: wp.array[wp.vec2],
            # State in:
            q_in: wp.array[wp.vec3],
            delta_in: wp.array[wp.vec3],
            acc_in: wp.array[float],
            src_in: wp.array[wp.int32],
            lam_track_in: wp.array[float],
            plane: wp.array[wp.vec4],
            plane_mode: wp.array[wp.int32],
            # State out:
            q_out: wp.array[wp.vec3],
            acc_out: wp.array[float],
            src_out: wp.array[wp.int32],
            lam_track_out: wp.array[float],
        ):
            """Jacobi apply (q += delta * inv_count) fused with the per-vertex constraints (Eq. 19, 20).

            With ``clear_delta`` the delta is reset for the next iteration (fast path only: the
            differentiable path gives every iteration a fresh delta buffer instead).
            """
            i = wp.tid()
            p = q_in[i] + delta_in[i] * inv_count[i]
            if clear_delta != 0:
                delta_in[i] = wp.vec3(0.0, 0.0, 0.0)
            p, acc, src, lam_t = vertex_correction(
                i, p, acc_in[i], src_in[i], lam_track_in[i], plane[i], plane_mode[i], 1, 0.0,
                inv_mass, vertex_scene, track_compliance, scene_hand_start, scene_hand_count, hand_capsule_start,
                hand_capsule_count, hand_smooth, hand_thickness, mesh, mesh_thickness, mesh_max_dist, mesh_rest, mesh_clearance, inv_h2, s,
                cull, capsule_now, track_weight, track_target, hand_lo, hand_hi, a0, b0, a1, b1, r0, r1,
            )
            q_out[i] = p
            acc_out[i] = acc
            src_out[i] = src
            lam_track_out[i] = lam_t

        passes.solve_vertices_jacobi = solve_vertices_jacobi
    if "warm" in methods:

        @local_kernel(module, enable_backward=enable_backward)
        def warm_vertices(
            # Model:
            inv_mass: wp.array[float],
            vertex_scene: wp.array[wp.int32],
            track_compliance: wp.array[float],
            scene_hand_start: wp.array[wp.int32],
            scene_hand_count: wp.array[wp.int32],
            hand_capsule_start: wp.array[wp.int32],
            hand_capsule_count: wp.array[wp.int32],
            hand_smooth: wp.array[float],
            hand_thickness: wp.array[float],
            mesh: wp.uint64,
            mesh_thickness: float,
            mesh_max_dist: float,
            mesh_rest: wp.array[wp.vec3],
            mesh_clearance: wp.array[float],
            gravity: wp.vec3,
            h: float,
            s: float,
            cull: int,
            capsule_now: wp.array[wp.vec4],
            # Control:
            track_weight: wp.array[float],
            track_target: wp.array[wp.vec3],
            hand_lo: wp.array[wp.vec3],
            hand_hi: wp.array[wp.vec3],
            a0: wp.array[wp.vec3],
            b0: wp.array[wp.vec3],
            a1: wp.array[wp.vec3],
            b1: wp.array[wp.vec3],
            r0: wp.array[wp.vec2],
            r1: wp.array[wp.vec2],
            # State in:
            warm_move: wp.array[wp.vec3],
            x_prev: wp.array[wp.vec3],
            lam_track: wp.array[float],
            warm_scale: wp.array[float],
            plane: wp.array[wp.vec4],
            plane_mode: wp.array[wp.int32],
            q_in: wp.array[wp.vec3],
            acc_in: wp.array[float],
            src_in: wp.array[wp.int32],
            # State out:
            q_out: wp.array[wp.vec3],
            acc_out: wp.array[float],
            src_out: wp.array[wp.int32],
            warm_held: wp.array[float],
        ):
            """The warm start's substep start at each vertex (kernels/xpbd_warm.py): the move by the multipliers'
            forces (:func:`~decafsim.kernels.xpbd_warm.warm_start_move`), then :func:`vertex_correction`'s contact
            pass without tracking, the held push counted into a plane contact."""
            i = wp.tid()
            pl = plane[i]
            mode = plane_mode[i]
            f, held = warm_start_move(warm_move[i], x_prev[i], inv_mass[i], track_weight[i], lam_track[i],
                                      track_target[i], warm_scale[i], pl, mode, gravity, h)
            warm_held[i] = held
            p, acc, src, _lt = vertex_correction(
                i, q_in[i] + f, acc_in[i], src_in[i], lam_track[i], pl, mode, 0, held,
                inv_mass, vertex_scene, track_compliance, scene_hand_start, scene_hand_count, hand_capsule_start,
                hand_capsule_count, hand_smooth, hand_thickness, mesh, mesh_thickness, mesh_max_dist, mesh_rest,
                mesh_clearance, 0.0, s, cull, capsule_now, track_weight, track_target, hand_lo, hand_hi, a0, b0, a1, b1,
                r0, r1,
            )
            q_out[i] = p
            acc_out[i] = acc
            src_out[i] = src

        passes.warm_vertices = warm_vertices
    return passes


# for models without requires_grad (kernels.forward_only: with adjoints this module compiles ~4x longer cold)
_FORWARD_VERTICES = vertex_pass(__name__ + "_forward", culled_contact=True, mesh_colliders=True, enable_backward=False,
                                methods=("gauss_seidel", "jacobi", "warm"))
vertex_correction = _FORWARD_VERTICES.vertex_correction  # with every feature (kernels/xpbd_block.py calls it)
FORWARD = forward_only(__name__ + "_forward", solve_elements, solve_elements_jacobi, apply_delta, stretch_residual)
FORWARD.solve_vertices = _FORWARD_VERTICES.solve_vertices
FORWARD.solve_vertices_jacobi = _FORWARD_VERTICES.solve_vertices_jacobi
FORWARD.warm_vertices = _FORWARD_VERTICES.warm_vertices


@functools.cache
def taped(method: str, mesh_colliders: bool, warm_start: bool = False) -> types.SimpleNamespace:
    """The passes of the differentiable path for ``method`` ("gauss_seidel" or "jacobi"), with adjoints.

    One Warp module per (method, mesh_colliders), holding only what that path launches: its element and vertex
    passes (the vertex pass without the culled contact, and with the mesh colliders only for a model that has
    some; :func:`vertex_pass`; ``warm_vertices`` with ``warm_start``) and ``stretch_residual`` (forward only), under the
    names :data:`FORWARD` gives them.
    A cold kernel cache compiles ~4 s here instead of ~10 s for every pass with every feature.
    """
    jacobi = method == "jacobi"
    name = f"{__name__}_taped_{'jacobi' if jacobi else 'gs'}{'_mesh' if mesh_colliders else ''}{'_warm' if warm_start else ''}"
    vertices = vertex_pass(name, culled_contact=False, mesh_colliders=mesh_colliders, enable_backward=True,
                           methods=(method, "warm") if warm_start else (method,))
    passes = (solve_elements_jacobi, apply_delta) if jacobi else (solve_elements,)
    ns = types.SimpleNamespace(**{k.func.__name__: wp.kernel(k.func, module=name) for k in passes})
    ns.stretch_residual = wp.kernel(stretch_residual.func, module=name, enable_backward=False)
    if jacobi:
        ns.solve_vertices_jacobi = vertices.solve_vertices_jacobi
    else:
        ns.solve_vertices = vertices.solve_vertices
    if warm_start:
        ns.warm_vertices = vertices.warm_vertices
    return ns
