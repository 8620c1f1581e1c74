"""Per-vertex terms and passes of the quasi-static solve that Newton (kernels/static_newton.py) and VBD
(kernels/static_vbd.py) share (``decafsim.solvers.static``): tracking and gravity (Eq. 20), the contacts'
augmented-Lagrangian terms (Eq. 19, kernels/static_energy.py's :func:`~decafsim.kernels.static_energy.al_term`) with
their curvature and multiplier estimates, the solve's setup, the start of a load increment and the multiplier update.

The hand's distance is the costly term (21 capsules, two passes, per vertex and evaluation), and most vertices lie
far from it: each vertex keeps its last exact distance g_ref at x_ref per hand (``StaticWork.hand_ref``), and since the
distance is Lipschitz with constant L (``hand_lip``: 1 + the steepest capsule taper |rb - ra| / |b - a|), g(x) >=
g_ref - L |x - x_ref|; while that bound exceeds the distance below which the contact acts (lambda / rho, and the
multiplier estimate's ``touch``), the exact value is not needed: the bound gives the same terms (mu = 0) exactly.

These are the per-lane forms: one thread evaluates a vertex's hand. Newton's assembly and line search
(kernels/static_newton.py) call their group forms instead (kernels/static_hand_lanes.py: the bound per lane, each exact
evaluation of the union shared by ``StaticWork.hand_lanes`` lanes of a warp, bitwise these with one lane); the setup,
the increment's start, the multiplier update and VBD (kernels/static_vbd.py) call these.
"""

import warp as wp

from decafsim.kernels.capsule_sweep import hand_surface_motion
from decafsim.kernels.static_energy import (NOT_FOUND, al_term, friction_term, hand_box, hand_constraint, hand_hessian,
                                            mesh_constraint, mesh_hessian, project_out, track_stiffness)
from decafsim.kernels.static_types import StaticControl, StaticModel, StaticWork, elem_global, scene_reduce, scene_sync
from decafsim.kernels.xpbd_frame import element_alpha

wp.set_module_options({"enable_backward": False})

UNKNOWN = wp.constant(-1.0e30)
"""``hand_ref``'s g_ref before any exact evaluation (no bound)."""


@wp.func(inline=True)
def hand_distance_bounded(sm: StaticModel, sc: StaticControl, wk: StaticWork, i: int, hk: int, h: int, p: wp.vec3,
                          s: float, needed: float):
    """(g, grad g, 1) of hand ``h`` (the scene's ``hk``-th) at ``p`` for vertex ``i``, or (a lower bound > ``needed``,
    0, 0) where the cached bound (module docstring) shows g > ``needed`` without evaluating it."""
    li = i * sm.hands_per_scene + hk
    ref = wk.hand_ref[li]
    bound = ref[3] - wk.hand_lip[h] * wp.length(p - wp.vec3(ref[0], ref[1], ref[2]))
    if bound > needed:
        return bound, wp.vec3(0.0, 0.0, 0.0), 0
    g, n = hand_constraint(p, h, s, sm.hand_capsule_start, sm.hand_capsule_count, sm.hand_smooth, sm.hand_thickness,
                           wk.hand_lo, wk.hand_hi, sc.a0, sc.b0, sc.a1, sc.b1, sc.r0, sc.r1)
    if g < NOT_FOUND:
        wk.hand_ref[li] = wp.vec4(p[0], p[1], p[2], g)
    return g, n, 1


@wp.func(inline=True)
def is_free(sm: StaticModel, i: int):
    """1 for a vertex the solve moves (not pinned, finite mass), else 0."""
    if sm.pinned[i] == 0 and sm.inv_mass[i] > 0.0:
        return 1
    return 0


@wp.func(inline=True)
def vertex_terms(sm: StaticModel, sc: StaticControl, i: int, p: wp.vec3):
    """Tracking (Eq. 20), gravity and the implicit step's inertia m / (2 h^2) |p - x~|^2 of free vertex ``i`` at
    ``p``: (energy [J], gradient [N], the isotropic stiffness k_track + m / h^2 [N/m])."""
    kt = track_stiffness(i, 1, sc.track_weight, sm.track_compliance)
    dt = p - sc.track_target[i]
    m = 1.0 / sm.inv_mass[i]
    mg = sm.gravity * m
    E = 0.5 * kt * wp.dot(dt, dt) - wp.dot(mg, p)
    G = dt * kt - mg
    if sc.inertia > 0.0:
        km = m * sc.inertia
        di = p - sc.inertia_target[i]
        E += 0.5 * km * wp.dot(di, di)
        G += di * km
        kt += km
    return E, G, kt


@wp.func(inline=True)
def vertex_energy_change(sm: StaticModel, sc: StaticControl, i: int, p: wp.vec3, pb: wp.vec3):
    """vertex_terms' energy at ``p`` minus at ``pb`` [J], in the factored form that keeps float32's relative precision
    for a small step (0.5 k (p - pb) . (p + pb - 2 t) per quadratic term)."""
    kt = track_stiffness(i, 1, sc.track_weight, sm.track_compliance)
    step = p - pb
    m = 1.0 / sm.inv_mass[i]
    dv = 0.5 * kt * wp.dot(step, p + pb - sc.track_target[i] * 2.0) - wp.dot(sm.gravity, step) * m
    if sc.inertia > 0.0:
        dv += 0.5 * m * sc.inertia * wp.dot(step, p + pb - sc.inertia_target[i] * 2.0)
    return dv


@wp.func(inline=True)
def vertex_contact(sm: StaticModel, sc: StaticControl, wk: StaticWork, i: int, b: int, p: wp.vec3, s: float,
                   update: int):
    """The augmented-Lagrangian terms of every contact of free vertex ``i`` at ``p`` (:func:`al_term`) and, with
    ``sm.friction``, the hands' lagged friction (:func:`friction_term`, :func:`lag_friction`): (energy, gradient, PSD
    block, deepest penetration max(0, -g) [m], largest multiplier change |mu - lambda| / rho [m]); ``update`` 1
    stores the new multipliers."""
    P = float(0.0)
    G = wp.vec3(0.0, 0.0, 0.0)
    H = wp.mat33(0.0)
    deep = float(0.0)
    change = float(0.0)
    rho = wk.rho[i]
    h0 = sm.scene_hand_start[b]
    for hk in range(sm.scene_hand_count[b]):
        li = i * sm.hands_per_scene + hk
        lam = wk.lam[li]
        g, n, exact = hand_distance_bounded(sm, sc, wk, i, hk, h0 + hk, p, s, wp.max(lam, 0.0) / rho)
        e, f, hh, mu = al_term(g, n, lam, rho)
        P += e
        G += f
        H += hh
        deep = wp.max(deep, -g)
        if update != 0:
            change = wp.max(change, wp.abs(mu - wk.lam[li]) / rho)
            wk.lam[li] = mu
        if sm.friction != 0:
            nl = wk.fric_nl[li]
            if nl[3] > 0.0:
                ef, ff, hf = friction_term(p - wk.x_prev[i] - wk.fric_m[li], wp.vec3(nl[0], nl[1], nl[2]), nl[3],
                                           sm.friction_slip)
                P += ef
                G += ff
                H += hf
    if sm.has_mesh != 0:
        g, n = mesh_constraint(p, i, sm.mesh, sm.mesh_thickness, sm.mesh_max_dist, sm.mesh_rest, sm.mesh_clearance)
        e, f, hh, mu = al_term(g, n, wk.lam_mesh[i], rho)
        P += e
        G += f
        H += hh
        deep = wp.max(deep, -g)
        if update != 0:
            change = wp.max(change, wp.abs(mu - wk.lam_mesh[i]) / rho)
            wk.lam_mesh[i] = mu
    return P, G, H, deep, change


@wp.func
def contact_curvature(sm: StaticModel, sc: StaticControl, wk: StaticWork, i: int, b: int, p: wp.vec3, s: float):
    """sum over the active contacts of vertex ``i`` (mu > 0) of -mu grad^2(g): the part of the contacts' exact Hessian
    that :func:`al_term`'s Gauss-Newton block leaves out (negative where the collider is convex)."""
    H = wp.mat33(0.0)
    rho = wk.rho[i]
    h0 = sm.scene_hand_start[b]
    for hk in range(sm.scene_hand_count[b]):
        h = h0 + hk
        lam = wk.lam[i * sm.hands_per_scene + hk]
        g, n, exact = hand_distance_bounded(sm, sc, wk, i, hk, h, p, s, wp.max(lam, 0.0) / rho)
        mu = lam - rho * g
        if mu > 0.0:
            H -= hand_hessian(p, h, s, sm.hand_capsule_start, sm.hand_capsule_count, sm.hand_smooth, sm.hand_thickness,
                              wk.hand_lo, wk.hand_hi, sc.a0, sc.b0, sc.a1, sc.b1, sc.r0, sc.r1) * mu
    if sm.has_mesh != 0:
        g, n = mesh_constraint(p, i, sm.mesh, sm.mesh_thickness, sm.mesh_max_dist, sm.mesh_rest, sm.mesh_clearance)
        mu = wk.lam_mesh[i] - rho * g
        if mu > 0.0:
            H -= mesh_hessian(p, sm.mesh, sm.mesh_thickness, sm.mesh_max_dist) * mu
    return H


@wp.func
def lag_friction(sm: StaticModel, sc: StaticControl, wk: StaticWork, i: int, b: int, p: wp.vec3, s0: float, s: float):
    """The friction terms of vertex ``i``'s hand contacts for the stage that starts at ``p``: per contact with a
    multiplier lambda > 0 the collider's normal there, mu lambda (mu: the hand's kinetic coefficient) and the hand
    surface's move near p from load fraction ``s0`` to ``s``
    (:func:`~decafsim.kernels.capsule_sweep.hand_surface_motion`); none where lambda = 0. Held fixed through the
    stage, so the merit is a function of x alone (IPC's lagging)."""
    h0 = sm.scene_hand_start[b]
    for hk in range(sm.scene_hand_count[b]):
        h = h0 + hk
        li = i * sm.hands_per_scene + hk
        lam = wk.lam[li]
        if lam > 0.0:
            g, n = hand_constraint(p, h, s, sm.hand_capsule_start, sm.hand_capsule_count, sm.hand_smooth,
                                   sm.hand_thickness, wk.hand_lo, wk.hand_hi, sc.a0, sc.b0, sc.a1, sc.b1, sc.r0, sc.r1)
            nn = wp.length(n)
            if g < NOT_FOUND and nn > 1.0e-6:
                n = n / nn
                wk.fric_nl[li] = wp.vec4(n[0], n[1], n[2], sm.hand_mu[h] * lam)
                wk.fric_m[li] = hand_surface_motion(p, sc.a0, sc.b0, sc.a1, sc.b1, sc.r0, sc.r1, s0, s,
                                                    sm.hand_capsule_start[h], sm.hand_capsule_count[h],
                                                    sm.hand_smooth[h])
                continue
        wk.fric_nl[li] = wp.vec4(0.0, 0.0, 0.0, 0.0)


@wp.func(inline=True)
def estimate_multipliers(sm: StaticModel, sc: StaticControl, wk: StaticWork, i: int, b: int, p: wp.vec3, s: float,
                         g_el: wp.vec3, touch: float):
    """lambda <- max(lambda, n . g_el) for every contact of vertex ``i`` within ``touch`` [m] (g_el: the gradient
    without the contacts; the KKT multiplier of a vertex resting on its collider)."""
    h0 = sm.scene_hand_start[b]
    for hk in range(sm.scene_hand_count[b]):
        g, n, exact = hand_distance_bounded(sm, sc, wk, i, hk, h0 + hk, p, s, touch)
        if g <= touch:
            li = i * sm.hands_per_scene + hk
            wk.lam[li] = wp.max(wk.lam[li], wp.dot(n, g_el) / wp.max(wp.dot(n, n), 1.0e-12))
    if sm.has_mesh != 0:
        g, n = mesh_constraint(p, i, sm.mesh, sm.mesh_thickness, sm.mesh_max_dist, sm.mesh_rest, sm.mesh_clearance)
        if g <= touch:
            wk.lam_mesh[i] = wp.max(wk.lam_mesh[i], wp.dot(n, g_el))


@wp.func
def setup_pass(sm: StaticModel, sc: StaticControl, wk: StaticWork, b: int, lane: int, bd: int, rho_scale: float):
    """Element stiffness k = 1 / alpha (:func:`~decafsim.kernels.xpbd_frame.element_alpha`), the hands' boxes and
    each vertex's contact penalty rho = rho_scale (k_track + sum k_s + sum k_b / l0^2) [N/m]."""
    m1 = sm.scene_element_count
    for e in range(lane, m1, bd):
        al = element_alpha(elem_global(sm, e, b), sm.elem_idx, sm.elem_scene, sm.vertex_stiffness, sm.stiffness_scale,
                           sm.elem_log_alpha)
        kb = float(0.0)
        if al[1] > 0.0:
            kb = 1.0 / al[1]
        wk.elem_k[b * m1 + e] = wp.vec2(1.0 / al[0], kb)
    h0 = sm.scene_hand_start[b]
    for hk in range(lane, sm.scene_hand_count[b], bd):
        lo, hi, lip = hand_box(h0 + hk, sm.hand_capsule_start, sm.hand_capsule_count, sm.hand_smooth,
                               sm.hand_thickness, sc.a0, sc.b0, sc.a1, sc.b1, sc.r0, sc.r1)
        wk.hand_lo[h0 + hk] = lo
        wk.hand_hi[h0 + hk] = hi
        wk.hand_lip[h0 + hk] = lip
    scene_sync(wk, b)
    n = sm.scene_vertex_count
    for il in range(lane, n, bd):
        i = b * n + il
        k = track_stiffness(i, is_free(sm, i), sc.track_weight, sm.track_compliance)
        for inc in range(sm.inc_start[il], sm.inc_start[il + 1]):
            code = sm.inc_code[inc]
            kk = wk.elem_k[b * m1 + code / 4]
            if code % 4 < 2:
                k += kk[0]
            l0 = sm.elem_rest[elem_global(sm, code / 4, b)][0]
            k += kk[1] / wp.max(l0 * l0, 1.0e-30)
        wk.rho[i] = rho_scale * wp.max(k, 1.0e-12)
    scene_sync(wk, b)


@wp.func
def start_increment(sm: StaticModel, sc: StaticControl, wk: StaticWork, x: wp.array[wp.vec3], b: int, lane: int,
                    bd: int, s: float):
    """Pins to their targets at fraction ``s``; free vertices inside a collider moved onto its surface (hands,
    then the mesh: bone wins), up to 8 first-order projections each; the hands' distance cache cleared (the
    hands moved)."""
    n = sm.scene_vertex_count
    for il in range(lane, n, bd):
        i = b * n + il
        for hk in range(sm.hands_per_scene):
            wk.hand_ref[i * sm.hands_per_scene + hk] = wp.vec4(0.0, 0.0, 0.0, UNKNOWN)
        if sm.pinned[i] != 0:
            x[i] = sc.pin_target0[i] * (1.0 - s) + sc.pin_target1[i] * s
        elif is_free(sm, i) != 0:
            p = x[i]
            h0 = sm.scene_hand_start[b]
            for hk in range(sm.scene_hand_count[b]):
                rep = int(0)
                g = float(-1.0)
                while rep < 8 and g < 0.0:
                    g, gr, exact = hand_distance_bounded(sm, sc, wk, i, hk, h0 + hk, p, s, 0.0)
                    p = p + project_out(g, gr)
                    rep += 1
            if sm.has_mesh != 0:
                g, gr = mesh_constraint(p, i, sm.mesh, sm.mesh_thickness, sm.mesh_max_dist, sm.mesh_rest,
                                        sm.mesh_clearance)
                p = p + project_out(g, gr)
            x[i] = p
    scene_sync(wk, b)


@wp.func
def update_multipliers(sm: StaticModel, sc: StaticControl, wk: StaticWork, x: wp.array[wp.vec3], b: int, lane: int,
                       bd: int, s: float):
    """lambda <- mu at x for every contact (the AL update); returns (the deepest penetration [m], the largest
    multiplier change |mu - lambda| / rho [m]: the distance by which the stage's penalty still moved a contact)."""
    n = sm.scene_vertex_count
    deep = float(0.0)
    change = float(0.0)
    for il in range(lane, n, bd):
        i = b * n + il
        if is_free(sm, i) != 0:
            P, G, H, d, c = vertex_contact(sm, sc, wk, i, b, x[i], s, 1)
            deep = wp.max(deep, d)
            change = wp.max(change, c)
    unused, deep_all, change_all, none = scene_reduce(wk, b, wp.float64(0.0), deep, change, 0.0)
    return deep_all, change_all
