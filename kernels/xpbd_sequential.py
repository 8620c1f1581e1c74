"""CPU Gauss-Seidel: one thread per scene walks all its constraints in order (Sec. 4.3).

Warp runs CPU kernels on one thread, so a launch of ``dim = scene_count`` that loops over
the iterations, the colours, the elements of each colour and then the vertices *is*
Gauss-Seidel: deterministic, cache-friendly and without per-colour launch cost. It visits
the elements in the same colour order and calls the same projections as the coloured GPU
passes of :mod:`decafsim.kernels.xpbd_solve`, so both paths give the same physics. Forward
only (in place): the differentiable path uses the pure coloured passes instead.

Speed (measured on the default head, see benchmarks/README.md): the elements of one colour
share no vertex, so they are projected LANES at a time with SIMD (:func:`project_lanes`,
bitwise equal to the scalar :func:`~decafsim.kernels.xpbd_element.element_correction`); during
the frame positions and inverse masses live together in ``qw`` (vec4) and per-element rest
values with compliance / h^2 in ``elem_k``; the hand contact runs only for vertices inside a
capsule's cull sphere.
"""

import warp as wp

from decafsim.kernels.capsule_sweep import inside_box
from decafsim.kernels.xpbd_contact import SOURCE_NONE, contact_hands_now, contact_mesh, hand_capsules_now, near_capsules
from decafsim.kernels.xpbd_element import element_correction, element_force, element_stiffness_diag
from decafsim.kernels.xpbd_integrate import finish_vertex, predict_vertex
from decafsim.kernels.xpbd_planes import contact_plane, hand_plane_sums, needs_exact_contact, plane_push
from decafsim.kernels.xpbd_track import track_correction
from decafsim.kernels.xpbd_warm import warm_scale_of, warm_start_move

wp.set_module_options({"enable_backward": False})

# ---------------------------------------------------------------------------------------------
# Several elements at once (CPU SIMD). One colour's elements share no vertex, so LANES
# consecutive ones are independent: project_lanes gathers them, evaluates
# :func:`~decafsim.kernels.xpbd_element.element_correction` lane by lane with clang vector
# types (one SIMD instruction per operation for all lanes) and scatters the corrections.
# Every lane performs exactly the scalar function's IEEE operations in the same order
# (FMA contraction off, as in the scalar code; degenerate cases by exact selects instead
# of early returns), so the result equals projecting the elements one by one. CPU only:
# this module's kernel is never launched on CUDA (the GPU has kernels/xpbd_block.py).

LANES = 8
LANES_C = wp.constant(LANES)

_PROJECT_LANES_SRC = r"""#if defined(__CUDA_ARCH__)
    __trap();  // CPU only: the GPU runs kernels/xpbd_block.py
#elif !defined(__clang__)
#error "project_lanes needs clang vector extensions (Warp's CPU compiler is clang)"
#else
    {
#pragma clang fp contract(off)
    typedef float fv __attribute__((ext_vector_type(LANES)));
    typedef int iv __attribute__((ext_vector_type(LANES)));
#define SEL(m, a, b) ((fv)((((iv)(fv)(a)) & (m)) | (((iv)(fv)(b)) & ~(m))))
    const wp::vec4i* E = (const wp::vec4i*)elem_idx.data + c;
    const wp::vec4* K = (const wp::vec4*)elem_k.data + c;
    wp::vec4* Q = (wp::vec4*)qw.data;
    wp::vec2* LM = (wp::vec2*)lam.data + c;
    fv x1, y1, z1, w1, x2, y2, z2, w2, x3, y3, z3, w3, x4, y4, z4, w4, l0, th0, als, alb, las, lab;
    iv hb;
    for (int j = 0; j < LANES; ++j) {
        const wp::vec4i e = E[j];
        const wp::vec4 a = Q[e[0]];
        const wp::vec4 b = Q[e[1]];
        const wp::vec4 p = Q[e[2] > 0 ? e[2] : 0];
        const wp::vec4 d = Q[e[3] > 0 ? e[3] : 0];
        x1[j] = a[0]; y1[j] = a[1]; z1[j] = a[2]; w1[j] = a[3];
        x2[j] = b[0]; y2[j] = b[1]; z2[j] = b[2]; w2[j] = b[3];
        x3[j] = p[0]; y3[j] = p[1]; z3[j] = p[2]; w3[j] = p[3];
        x4[j] = d[0]; y4[j] = d[1]; z4[j] = d[2]; w4[j] = d[3];
        const wp::vec4 k = K[j];
        l0[j] = k[0]; th0[j] = k[1]; als[j] = k[2]; alb[j] = k[3];
        las[j] = LM[j][0]; lab[j] = LM[j][1];
        hb[j] = e[2] >= 0 ? -1 : 0;
    }
    // stretch (Eq. 17)
    const fv dx = x1 - x2, dy = y1 - y2, dz = z1 - z2;
    const fv e2 = dx * dx + dy * dy + dz * dz;
    const fv length = __builtin_elementwise_sqrt(e2);
    const fv wsum = w1 + w2;
    const iv ok = ~(length < 1.0e-12f);
    const fv inv_len = 1.0f / SEL(ok, length, 1.0f);
    const fv den_s = wsum + als;
    const iv live = ok & (den_s > 0.0f);
    const fv dls = SEL(live, (-(length - l0) - als * las) * (1.0f / SEL(live, den_s, 1.0f)), 0.0f);
    const fv cs = dls * inv_len;
    // hinge (Eq. 18)
    const fv ex = x2 - x1, ey = y2 - y1, ez = z2 - z1;
    const fv ax3 = x3 - x1, ay3 = y3 - y1, az3 = z3 - z1;
    const fv bx4 = x4 - x2, by4 = y4 - y2, bz4 = z4 - z2;
    const fv nax = ey * az3 - ez * ay3, nay = ez * ax3 - ex * az3, naz = ex * ay3 - ey * ax3;
    const fv nbx = dy * bz4 - dz * by4, nby = dz * bx4 - dx * bz4, nbz = dx * by4 - dy * bx4;
    const fv na2 = nax * nax + nay * nay + naz * naz;
    const fv nb2 = nbx * nbx + nby * nby + nbz * nbz;
    iv mb = ok & hb & ~(na2 < 1.0e-20f) & ~(nb2 < 1.0e-20f) & ~(e2 < 1.0e-24f);
    const fv cosn = nax * nbx + nay * nby + naz * nbz;
    const fv cx = nay * nbz - naz * nby, cy = naz * nbx - nax * nbz, cz = nax * nby - nay * nbx;
    // fast_atan2(y, x) of decafsim.kernels.xpbd_bend, lane-wise
    const fv at_y = cx * ex + cy * ey + cz * ez;
    const fv at_x = cosn * length;
    const fv at_ax = __builtin_elementwise_abs(at_x), at_ay = __builtin_elementwise_abs(at_y);
    const fv at_mx = __builtin_elementwise_max(at_ax, at_ay), at_mn = __builtin_elementwise_min(at_ax, at_ay);
    const iv at_pos = at_mx > 0.0f;
    const fv at_a = at_mn / SEL(at_pos, at_mx, 1.0f);
    const fv at_t = at_a * at_a;
    const fv at_t2 = at_t * at_t;
    const fv at_t4 = at_t2 * at_t2;
    const fv p01 = 0.9999993443489075f - 0.33329859375953674f * at_t;
    const fv p23 = 0.19946566224098206f - 0.1390863060951233f * at_t;
    const fv p45 = 0.09642202407121658f - 0.055912431329488754f * at_t;
    const fv p67 = 0.021863048896193504f - 0.004054596647620201f * at_t;
    fv r = ((p01 + p23 * at_t2) + (p45 + p67 * at_t2) * at_t4) * at_a;
    r = SEL(at_ay > at_ax, 1.5707963267948966f - r, r);
    r = SEL(at_x < 0.0f, 3.141592653589793f - r, r);
    r = SEL(at_y < 0.0f, -r, r);
    const fv theta = SEL(at_pos, r, 0.0f);
    const fv inv_na2 = 1.0f / SEL(mb, na2, 1.0f);
    const fv inv_nb2 = 1.0f / SEL(mb, nb2, 1.0f);
    const fv inv_e2 = inv_len * inv_len;
    const fv t3 = (ax3 * ex + ay3 * ey + az3 * ez) * inv_e2;
    const fv t4 = ((x4 - x1) * ex + (y4 - y1) * ey + (z4 - z1) * ez) * inv_e2;
    const fv u3 = t3 - 1.0f, u4 = t4 - 1.0f;
    const fv ga = e2 * inv_na2, gb = e2 * inv_nb2;
    const fv gx = cosn * ga * inv_nb2;
    const fv g1sq = u3 * u3 * ga + u4 * u4 * gb + 2.0f * u3 * u4 * gx;
    const fv g2sq = t3 * t3 * ga + t4 * t4 * gb + 2.0f * t3 * t4 * gx;
    const fv denom = w1 * g1sq + w2 * g2sq + w3 * ga + w4 * gb + alb;
    mb = mb & ~(denom <= 1.0e-30f);
    // wrap_angle of decafsim.kernels.xpbd_bend, lane-wise
    const float pi = 3.14159265358979f;
    fv dth = theta - th0;
    dth = SEL(dth > pi, dth - 2.0f * pi, dth);
    dth = SEL(dth <= -pi, dth + 2.0f * pi, dth);
    const fv dlb = SEL(mb, (-dth - alb * lab) * (1.0f / SEL(mb, denom, 1.0f)), 0.0f);
    const fv k3 = -length * inv_na2 * dlb;
    const fv k4 = -length * inv_nb2 * dlb;
    const fv a1 = k3 * u3, b1 = k4 * u4, a2 = k3 * t3, b2 = k4 * t4;
    const fv d1x = (nax * a1 + nbx * b1 + dx * cs) * w1;
    const fv d1y = (nay * a1 + nby * b1 + dy * cs) * w1;
    const fv d1z = (naz * a1 + nbz * b1 + dz * cs) * w1;
    const fv d2x = (nax * a2 + nbx * b2 + dx * cs) * (-w2);
    const fv d2y = (nay * a2 + nby * b2 + dy * cs) * (-w2);
    const fv d2z = (naz * a2 + nbz * b2 + dz * cs) * (-w2);
    const fv k3w = k3 * w3, k4w = k4 * w4;
    const fv d3x = nax * k3w, d3y = nay * k3w, d3z = naz * k3w;
    const fv d4x = nbx * k4w, d4y = nby * k4w, d4z = nbz * k4w;
    for (int j = 0; j < LANES; ++j) {
        const wp::vec4i e = E[j];
        wp::vec4& a = Q[e[0]];
        a = wp::vec4(a[0] + d1x[j], a[1] + d1y[j], a[2] + d1z[j], a[3] + 0.0f);
        wp::vec4& b = Q[e[1]];
        b = wp::vec4(b[0] + d2x[j], b[1] + d2y[j], b[2] + d2z[j], b[3] + 0.0f);
        if (e[2] >= 0) {
            wp::vec4& p = Q[e[2]];
            p = wp::vec4(p[0] + d3x[j], p[1] + d3y[j], p[2] + d3z[j], p[3] + 0.0f);
            wp::vec4& d = Q[e[3]];
            d = wp::vec4(d[0] + d4x[j], d[1] + d4y[j], d[2] + d4z[j], d[3] + 0.0f);
        }
        LM[j] = wp::vec2(LM[j][0] + dls[j], LM[j][1] + dlb[j]);
    }
#undef SEL
    }
#endif"""
_PROJECT_LANES = _PROJECT_LANES_SRC.replace("LANES", str(LANES)) + "\n"


@wp.func_native(_PROJECT_LANES)
def project_lanes(
    c: int,
    elem_idx: wp.array[wp.vec4i],
    elem_k: wp.array[wp.vec4],
    qw: wp.array[wp.vec4],
    lam: wp.array[wp.vec2],
):
    """Project elements [c, c + LANES) of one colour in place (Eq. 17, 18; arrays contiguous)."""
    ...


@wp.kernel
def solve_scene_sequential(
    # Model:
    substeps: int,
    iterations: int,
    h: float,
    damping_factor: float,
    gravity: wp.vec3,
    pinned: wp.array[wp.int32],
    hand_mu_static: wp.array[float],
    hand_mu_kinetic: wp.array[float],
    mesh_mu_static: float,
    mesh_mu_kinetic: float,
    colour_count: int,
    scene_count: int,
    seg_start: wp.array[wp.int32],
    elem_idx: wp.array[wp.vec4i],
    elem_rest: wp.array[wp.vec2],
    elem_compliance: wp.array[wp.vec2],
    scene_vertex_start: wp.array[wp.int32],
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
    record: int,
    warm: int,
    warm_gain: float,
    # Control:
    pin_target0: wp.array[wp.vec3],
    pin_target1: wp.array[wp.vec3],
    track_weight: wp.array[wp.float32],
    track_target: wp.array[wp.vec3],
    hand_lo: wp.array[wp.vec3],
    hand_hi: wp.array[wp.vec3],
    a0: wp.array[wp.vec3],
    b0: wp.array[wp.vec3],
    a1: wp.array[wp.vec3],
    b1: wp.array[wp.vec3],
    r0: wp.array[wp.vec2],
    r1: wp.array[wp.vec2],
    # State out (in place):
    q: wp.array[wp.vec3],
    qd: wp.array[wp.vec3],
    contact: wp.array[float],
    x_prev: wp.array[wp.vec3],
    lam: wp.array[wp.vec2],
    acc: wp.array[float],
    src: wp.array[wp.int32],
    lam_track: wp.array[float],
    residual_out: wp.array[float],
    # Scratch:
    capsule_now: wp.array[wp.vec4],
    qw: wp.array[wp.vec4],
    elem_k: wp.array[wp.vec4],
    plane: wp.array[wp.vec4],
    plane_mode: wp.array[wp.int32],
    warm_move: wp.array[wp.vec3],
    warm_scale: wp.array[float],
    warm_held: wp.array[float],
):
    """One whole frame (all substeps and iterations, Eq. 17-20) of scene ``tid``, in place.

    ``capsule_now`` [3 * capsule_count] is scratch: per substep, each capsule at this substep's
    fraction and its cull sphere (:func:`~decafsim.kernels.xpbd_contact.hand_capsules_now`); no
    point outside every sphere can touch the hand (the soft minimum lies at most smooth log(count)
    below the hard minimum), so the exact contact of Eq. 19 runs only for vertices inside one; it
    gives the same result as testing every vertex in the hand's box.
    ``qw`` [N] (position, inverse mass) and ``elem_k`` [elements] (rest values, compliance / h^2)
    are scratch: during the frame the positions live in ``qw`` so one element gathers a vertex
    with one aligned 16-byte load (same values, same arithmetic as with q and inv_mass).

    ``warm`` != 0 warm-starts the multipliers (``lam``, ``lam_track``: the previous substep's, the
    frame's first substep from the input state's): they are not reset; after the prediction each
    free vertex moves by s_i (sum_c w_i grad_i C_c lambda_c + h^2 g) - h^2 g (the multipliers'
    forces at the substep's start, summed before any is applied: ``warm_move``, with the
    prediction's gravity scaled alike), s_i = 1 / (1 + w_i D_i /
    ``warm_gain``), D_i = sum_c |grad_i C_c|^2 / alpha~_c at the frame's start (``warm_scale``; the
    tracking term counted ``warm_gain`` times, i.e. at gain 1: its push alone is the exact local
    implicit step of the spring, where at the elements' gain a stiff tracking pull diverged;
    ``warm_held``: the normal part of the move the scale holds back, added to a touching vertex's
    removed depth so that the friction cone sees the whole normal force, as without the scale),
    and one contact pass runs before the first element sweep (tracking there would pull a pushed
    contact vertex along its target, and the plane keeps only the normal part). At rest that
    move is zero exactly where sum_c grad C_c lambda_c + m g = 0 and C_c + alpha~_c lambda_c = 0, i.e.
    where the energy is stationary, so the rest state is the equilibrium at any substep count;
    from zero multipliers every substep (``warm`` 0) it is not (docs/solver.md).
    """
    b = wp.tid()
    v0 = scene_vertex_start[b]
    v1 = scene_vertex_start[b + 1]
    for k in range(colour_count):
        for c in range(seg_start[k * scene_count + b], seg_start[k * scene_count + b + 1]):
            r2 = elem_rest[c]
            a2 = elem_compliance[c] * inv_h2
            elem_k[c] = wp.vec4(r2[0], r2[1], a2[0], a2[1])
    if warm != 0:
        for i in range(v0, v1):
            warm_scale[i] = warm_scale_of(track_weight[i], track_compliance[i], inv_h2, warm_gain)
        for k in range(colour_count):
            for c in range(seg_start[k * scene_count + b], seg_start[k * scene_count + b + 1]):
                e = elem_idx[c]
                ek = elem_k[c]
                g = element_stiffness_diag(e, q[e[0]], q[e[1]], q[wp.max(e[2], 0)], q[wp.max(e[3], 0)], wp.vec2(ek[2], ek[3]))
                warm_scale[e[0]] = warm_scale[e[0]] + g[0]
                warm_scale[e[1]] = warm_scale[e[1]] + g[1]
                if e[2] >= 0:
                    warm_scale[e[2]] = warm_scale[e[2]] + g[2]
                    warm_scale[e[3]] = warm_scale[e[3]] + g[3]
        for i in range(v0, v1):
            warm_scale[i] = 1.0 / (1.0 + inv_mass[i] * warm_scale[i] / warm_gain)
    for sub in range(substeps):
        s0 = float(sub) / float(substeps)
        s = float(sub + 1) / float(substeps)
        for i in range(v0, v1):
            x = q[i]
            x_prev[i] = x
            pp = predict_vertex(i, x, qd[i], inv_mass, pinned, gravity, h, s, pin_target0, pin_target1)
            qw[i] = wp.vec4(pp[0], pp[1], pp[2], inv_mass[i])
            acc[i] = 0.0
            src[i] = SOURCE_NONE
            if warm == 0:
                lam_track[i] = 0.0
        for hk in range(scene_hand_count[b]):
            hand_capsules_now(scene_hand_start[b] + hk, 0, hand_capsule_start, hand_capsule_count, hand_smooth, hand_thickness,
                              a0, b0, a1, b1, r0, r1, s, capsule_now)
        for i in range(v0, v1):  # the substep's contact planes (kernels/xpbd_planes.py)
            xw = qw[i]
            p0 = wp.vec3(xw[0], xw[1], xw[2])
            ps, n, md = hand_plane_sums(p0, b, 0, 1, 0, scene_hand_start, scene_hand_count, hand_capsule_start,
                                        hand_capsule_count, hand_smooth, hand_thickness, hand_lo, hand_hi, capsule_now)
            pl, mode = contact_plane(p0, xw[3], ps, n, md)
            plane[i] = pl
            plane_mode[i] = mode
        if warm != 0:
            for i in range(v0, v1):
                warm_move[i] = wp.vec3(0.0, 0.0, 0.0)
            for k in range(colour_count):
                for c in range(seg_start[k * scene_count + b], seg_start[k * scene_count + b + 1]):
                    e = elem_idx[c]
                    e3 = wp.max(e[2], 0)
                    e4 = wp.max(e[3], 0)
                    f1, f2, f3, f4 = element_force(
                        e, x_prev[e[0]], x_prev[e[1]], x_prev[e3], x_prev[e4],
                        qw[e[0]][3], qw[e[1]][3], qw[e3][3], qw[e4][3], lam[c])
                    warm_move[e[0]] = warm_move[e[0]] + f1
                    warm_move[e[1]] = warm_move[e[1]] + f2
                    if e[2] >= 0:
                        warm_move[e[2]] = warm_move[e[2]] + f3
                        warm_move[e[3]] = warm_move[e[3]] + f4
            for i in range(v0, v1):
                xw = qw[i]
                f, held = warm_start_move(warm_move[i], x_prev[i], xw[3], track_weight[i], lam_track[i], track_target[i],
                                          warm_scale[i], plane[i], plane_mode[i], gravity, h)
                warm_held[i] = held
                qw[i] = wp.vec4(xw[0] + f[0], xw[1] + f[1], xw[2] + f[2], xw[3])
        if warm == 0:
            for k in range(colour_count):
                for c in range(seg_start[k * scene_count + b], seg_start[k * scene_count + b + 1]):
                    lam[c] = wp.vec2(0.0, 0.0)
        wx = int(0)
        if warm != 0:
            wx = 1
        for it0 in range(iterations + wx):
            it = it0 - wx
            for k in range(colour_count * int(it >= 0)):
                c = seg_start[k * scene_count + b]
                c_end = seg_start[k * scene_count + b + 1]
                # LANES elements per call (SIMD, see project_lanes), then one by one
                while c + (LANES_C - 1) < c_end:
                    project_lanes(c, elem_idx, elem_k, qw, lam)
                    c += LANES_C
                while c < c_end:
                    e = elem_idx[c]
                    x1 = qw[e[0]]
                    x2 = qw[e[1]]
                    x3 = qw[wp.max(e[2], 0)]
                    x4 = qw[wp.max(e[3], 0)]
                    ek = elem_k[c]
                    le = lam[c]
                    d1, d2, d3, d4, dl = element_correction(
                        e, wp.vec3(x1[0], x1[1], x1[2]), wp.vec3(x2[0], x2[1], x2[2]),
                        wp.vec3(x3[0], x3[1], x3[2]), wp.vec3(x4[0], x4[1], x4[2]),
                        x1[3], x2[3], x3[3], x4[3], wp.vec2(ek[0], ek[1]), wp.vec2(ek[2], ek[3]), le,
                    )
                    qw[e[0]] = x1 + wp.vec4(d1[0], d1[1], d1[2], 0.0)
                    qw[e[1]] = x2 + wp.vec4(d2[0], d2[1], d2[2], 0.0)
                    if e[2] >= 0:
                        qw[e[2]] = x3 + wp.vec4(d3[0], d3[1], d3[2], 0.0)
                        qw[e[3]] = x4 + wp.vec4(d4[0], d4[1], d4[2], 0.0)
                    lam[c] = le + dl
                    c += 1
            for i in range(v0, v1):
                # the per-vertex pass of vertex_correction inlined (same order: tracking,
                # hand, mesh): Warp passes array arguments by value, so the array-heavy
                # contact call is made only for vertices inside a hand's box
                xw = qw[i]
                w = xw[3]
                if w == 0.0:
                    continue
                p = wp.vec3(xw[0], xw[1], xw[2])
                tw = track_weight[i]
                if tw > 0.0 and it >= 0:  # the warm start's pass before the sweeps resolves the contacts only
                    p, lt = track_correction(p, w, track_target[i], tw, track_compliance[i], inv_h2, lam_track[i])
                    lam_track[i] = lt
                mode = plane_mode[i]
                near = bool(False)
                if mode >= 0:
                    dp, removed = plane_push(p, plane[i])
                    if removed != 0.0:
                        p = p + dp
                        acc[i] = acc[i] + removed
                        src[i] = mode
                        if it < 0:  # in contact: the friction cone counts the whole normal force
                            acc[i] = acc[i] + warm_held[i]
                elif needs_exact_contact(p, plane[i], mode):
                    for hk in range(scene_hand_count[b]):
                        hh = scene_hand_start[b] + hk
                        if inside_box(p, hand_lo[hh], hand_hi[hh]):
                            if near_capsules(p, capsule_now, 0, hand_capsule_start[hh], 0, hand_capsule_count[hh], 1,
                                             0.0):
                                near = True
                if near:
                    dp, dacc, sr = contact_hands_now(
                        p, src[i], b, scene_hand_start, scene_hand_count, hand_capsule_start, hand_capsule_count,
                        hand_smooth, hand_thickness, hand_lo, hand_hi, capsule_now,
                    )
                    p = p + dp
                    acc[i] = acc[i] + dacc
                    src[i] = sr
                if mesh != wp.uint64(0) and wp.length(p - mesh_rest[i]) > mesh_clearance[i]:
                    p, ac, sr = contact_mesh(p, acc[i], src[i], mesh, mesh_thickness, mesh_max_dist)
                    acc[i] = ac
                    src[i] = sr
                qw[i] = wp.vec4(p[0], p[1], p[2], w)
            if record != 0 and it >= 0:
                r = float(0.0)
                for k in range(colour_count):
                    for c in range(seg_start[k * scene_count + b], seg_start[k * scene_count + b + 1]):
                        e = elem_idx[c]
                        l0 = elem_rest[c][0]
                        if l0 > 0.0:
                            dx = qw[e[0]] - qw[e[1]]
                            r = wp.max(r, wp.abs(wp.length(wp.vec3(dx[0], dx[1], dx[2])) - l0) / l0)
                wp.atomic_max(residual_out, sub * iterations + it, r)
        for i in range(v0, v1):
            x = x_prev[i]
            ac = acc[i]
            xw = qw[i]
            p = wp.vec3(xw[0], xw[1], xw[2])
            if ac > 0.0:
                p = finish_vertex(
                    i, x, p, ac, src[i], hand_capsule_start, hand_capsule_count, hand_smooth, hand_mu_static,
                    hand_mu_kinetic, mesh, mesh_thickness, mesh_max_dist, mesh_mu_static, mesh_mu_kinetic, a0, b0, a1, b1, r0, r1,
                    s0, s,
                )
            q[i] = p
            qd[i] = (p - x) * (damping_factor / h)
            if ac > 0.0:
                contact[i] = 1.0
