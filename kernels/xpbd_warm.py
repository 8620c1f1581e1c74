"""The warm start's per-vertex steps (``SolverXPBD(warm_start=True)``), shared by the CPU sequential kernel
(kernels/xpbd_sequential.py) and the CUDA block kernel (kernels/xpbd_block.py), and the launches of the COLOURED and
JACOBI schedules (below).

XPBD (paper Sec. 4.3, Eq. 17-20) that restarts its multipliers at zero every substep comes to rest where its
substep's bias puts it, not at the energy's minimum (docs/solver.md, "XPBD's rest state against the float64
equilibrium"). Kept instead, each substep starts with a move by the multipliers' forces at the substep's start,

    x_i <- x_i + s_i (sum_c w_i grad_i C_c lambda_c + h^2 g) - h^2 g,    s_i = 1 / (1 + w_i D_i / gain),

with D_i = sum_c |grad_i C_c|^2 / alpha~_c at the frame's start (the tracking term counted ``gain`` times: at gain 1),
followed by one contact pass before the element sweeps. At rest that move is zero exactly where the energy is
stationary, so the rest state is the equilibrium at any substep count. The contact pass is
:func:`decafsim.kernels.xpbd_solve.vertex_correction` without tracking (its ``warm_vertices`` kernel runs the launch
schedules' substep start). The functions below are the per-vertex parts; every path sums the element terms (``element_force``, ``element_stiffness_diag`` of kernels/xpbd_element.py) in the
same colour order, so the Gauss-Seidel paths give the same bits on the CPU; Jacobi counts its split masses w_i n_i in
s_i, as its elements see them.
"""

import warp as wp

from decafsim.kernels.xpbd_element import element_force, element_stiffness_diag


@wp.func
def warm_scale_of(track_weight: float, track_compliance: float, inv_h2: float, gain: float):
    """The tracking spring's share of D_i, counted ``gain`` times (at gain 1): its push alone is then the exact local
    implicit step of the spring (at the elements' gain a stiff tracking pull diverged)."""
    dg = float(0.0)
    if track_weight > 0.0:
        dg = track_weight / (track_compliance * inv_h2) * gain
    return dg


@wp.func
def warm_start_move(
    f: wp.vec3,
    x_prev: wp.vec3,
    w: float,
    track_weight: float,
    lam_track: float,
    track_target: wp.vec3,
    scale: float,
    plane: wp.vec4,
    plane_mode: int,
    gravity: wp.vec3,
    h: float,
):
    """One vertex's warm-start move [m] and the normal push its scale holds back [m].

    ``f``: the summed element forces w_i grad_i C lambda at the substep's start; the tracking multiplier's force is
    added here. The move includes the prediction's gravity scaled alike, so at rest it is zero. The held push is
    counted into a touching vertex's removed depth so that the friction cone sees the whole normal force."""
    if track_weight > 0.0 and lam_track != 0.0 and w > 0.0:
        dd = x_prev - track_target
        cc = wp.length(dd)
        if cc > 1.0e-12:
            f = f + dd * (w * lam_track / cc)
    held = float(0.0)
    if w > 0.0:
        if plane_mode >= 0:
            held = (1.0 - scale) * wp.max(0.0, -wp.dot(wp.vec3(plane[0], plane[1], plane[2]), f + gravity * (h * h)))
        f = f * scale - gravity * ((1.0 - scale) * h * h)
    return f, held

# --------------------------------------------------------------------------------------------- the launch schedules
# COLOURED and JACOBI, forward and taped: the element terms as launches over one colour's elements (the per-vertex
# step is kernels/xpbd_solve.py's warm_vertices), each writing arrays it does not read (the forward passes alias them). A colour's elements share no vertex, so its
# atomic adds never meet: launched colour by colour, each vertex's element terms add in the sequential kernel's order
# on every device (deterministic on CUDA too).


@wp.kernel
def warm_scale_start(track_weight: wp.array[float], track_compliance: wp.array[float], inv_h2: float, gain: float,
                     diag: wp.array[float]):
    """D_i's tracking share (:func:`warm_scale_of`); the elements' shares follow (:func:`warm_scale_elements`)."""
    i = wp.tid()
    diag[i] = warm_scale_of(track_weight[i], track_compliance[i], inv_h2, gain)


@wp.kernel
def warm_scale_elements(offset: int, elem_idx: wp.array[wp.vec4i], compliance: wp.array[wp.vec2], inv_h2: float,
                        q: wp.array[wp.vec3], diag: wp.array[float]):
    """Each element's sum_c |grad_k C_c|^2 / alpha~_c added to its vertices' D (positions ``q`` at the frame's start);
    elements ``offset`` + thread (one colour)."""
    c = offset + wp.tid()
    e = elem_idx[c]
    g = element_stiffness_diag(e, q[e[0]], q[e[1]], q[wp.max(e[2], 0)], q[wp.max(e[3], 0)], compliance[c] * inv_h2)
    wp.atomic_add(diag, e[0], g[0])
    wp.atomic_add(diag, e[1], g[1])
    if e[2] >= 0:
        wp.atomic_add(diag, e[2], g[2])
        wp.atomic_add(diag, e[3], g[3])


@wp.kernel
def warm_scale_finish(inv_mass: wp.array[float], gain: float, diag: wp.array[float], scale: wp.array[float]):
    """s_i = 1 / (1 + w_i D_i / gain) (``inv_mass``: Jacobi's split masses w_i n_i, as its elements see them)."""
    i = wp.tid()
    scale[i] = 1.0 / (1.0 + inv_mass[i] * diag[i] / gain)


@wp.kernel
def warm_forces(offset: int, elem_idx: wp.array[wp.vec4i], x_prev: wp.array[wp.vec3], inv_mass: wp.array[float],
                lam: wp.array[wp.vec2], warm_move: wp.array[wp.vec3]):
    """Each element's w_k grad_k C lambda at the substep's start ``x_prev`` added to its vertices' ``warm_move``;
    elements ``offset`` + thread (one colour)."""
    c = offset + wp.tid()
    e = elem_idx[c]
    e3 = wp.max(e[2], 0)
    e4 = wp.max(e[3], 0)
    f1, f2, f3, f4 = element_force(e, x_prev[e[0]], x_prev[e[1]], x_prev[e3], x_prev[e4], inv_mass[e[0]], inv_mass[e[1]],
                                   inv_mass[e3], inv_mass[e4], lam[c])
    wp.atomic_add(warm_move, e[0], f1)
    wp.atomic_add(warm_move, e[1], f2)
    if e[2] >= 0:
        wp.atomic_add(warm_move, e[2], f3)
        wp.atomic_add(warm_move, e[3], f4)
