"""CPU frame kernel of the volumetric solver (``Schedule.SEQUENTIAL``): one launch per frame.

Warp runs a CPU kernel on one thread, so a launch of ``dim = scene_count`` that loops over the
substeps, the iterations and the tets is Gauss-Seidel (as kernels/xpbd_sequential.py does for the
surface head): no per-colour or per-substep launch, no atomics (the skin friction's Jacobi pass adds into
``delta`` / ``count`` from one thread). The tets run in the coloured order of the COLOURED path
(``order``: colour by colour, scene by scene), so both paths compute the same Gauss-Seidel sweep of the tets,
but only the tets with a moving node: a tet whose four nodes are kinematic moves nothing, and its
multipliers never reach a position.

Per frame the kernel packs what every projection of a tet reads into arrays in that order (nodes,
their inverse masses, Dm^-1, compliance / h^2; a sequential stream instead of gathers through
``order``), copies each full run of LANES tets of a colour into a structure-of-arrays group (the SIMD
lanes load every field as one vector), and starts each tet's polar rotation from the rotation of F at
the frame's start.
Every projection then warm-starts :func:`~decafsim.kernels.xpbd_tet.polar_rotation_warm` from the
tet's previous rotation (usually one Newton step) instead of the cold scaled-Newton iteration. The
frame stays a function of the input state alone (no rotation carried between frames), so a
captured frame replays bitwise like an eager one. Forward only (the differentiable path is the
COLOURED / JACOBI launches).

The skin contact passes read the hand's capsules at the substep's time from one buffer with a cull
sphere per capsule (:func:`~decafsim.kernels.xpbd_contact.hand_capsules_now`, as the surface frame
kernel), and are Gauss-Seidel over the skin points: each point's correction moves its nodes at once.
The COLOURED launches visit the skin points by colour (kernels/xpbd_volumetric.py's ``contact_skin_colour``), so
the two paths agree exactly where no two touching skin points share a node and otherwise differ by the order of
their Gauss-Seidel sweeps; JACOBI averages the corrections of the points that share a node, which biases the rest
state whatever the substeps (docs/volumetric.md).
"""

import warp as wp
from decafsim.kernels.capsule_sweep import inside_box
from decafsim.kernels.xpbd_contact import (
    SOURCE_NONE,
    contact_hands_now,
    hand_capsules_now,
)
from decafsim.kernels.xpbd_contact import near_hands as near_hands_now
from decafsim.kernels.xpbd_embedded import (
    apply_node,
    apply_node_to,
    embed,
    embedded_inverse_mass,
    move_embedded,
    skin_friction,
)
from decafsim.kernels.xpbd_tet import (
    MATERIAL_NEOHOOKEAN,
    polar_rotation,
    polar_rotation_warm,
    tet_corotated_from_f,
    tet_deformation_gradient,
    tet_neohookean_correction,
)

wp.set_module_options({"enable_backward": False})


# ---------------------------------------------------------------------------------------------
# Several corotated tets at once (CPU SIMD), as project_lanes of kernels/xpbd_sequential.py does for the
# surface: one colour's tets share no node, so LANES consecutive ones are independent. The kernel copies the
# per-tet data of every full run of LANES tets into one group of a structure of arrays (field f of lane j at
# grp[GROUP_FIELDS * LANES * g + LANES * f + j]), so corotated_group loads each field as one vector (only the
# node positions are gathered), runs the warm-started polar Newton steps of polar_rotation_warm and the coupled
# 2x2 solve of tet_corotated_from_f lane by lane in clang vector types, and scatters. Lanes that
# polar_rotation_warm would send to its fallback (inverted / flat tet, indefinite step, 6 steps without
# converging) make the whole group return untouched with ``bad[0] = 1``; the kernel then projects those tets
# one by one. CPU only.

LANES = 8
LANES_C = wp.constant(LANES)
GROUP_FIELDS = 21  # w 0-3, Dm^-1 4-12 (row major), alpha_H / h^2 13, alpha_D / h^2 14, lambda 15-16, quaternion 17-20
GROUP_FIELDS_C = wp.constant(GROUP_FIELDS)

_COROTATED_GROUP_SRC = r"""#if defined(__CUDA_ARCH__)
    __trap();  // CPU only
#elif !defined(__clang__)
#error "corotated_group needs clang vector extensions (Warp's CPU compiler is clang)"
#else
    {
    typedef float fv __attribute__((ext_vector_type(LANES)));
    typedef int iv __attribute__((ext_vector_type(LANES)));
#define SEL(m, a, b) ((fv)((((iv)(fv)(a)) & (m)) | (((iv)(fv)(b)) & ~(m))))
#define ANY(m) __builtin_reduce_or(m)
    const int* E = (const int*)grp_e.data + 4 * LANES * g;
    float* G = (float*)grp.data + GROUP_FIELDS * LANES * g;
    float* X = (float*)q.data;
#define LD(v, fld) __builtin_memcpy(&(v), G + LANES * (fld), sizeof(fv))
#define ST(v, fld) __builtin_memcpy(G + LANES * (fld), &(v), sizeof(fv))
    fv p[4][3], w[4], dm[9], ah, ad, lh, ld, qx, qy, qz, qw;
    for (int k = 0; k < 4; ++k) LD(w[k], k);
    for (int k = 0; k < 9; ++k) LD(dm[k], 4 + k);
    LD(ah, 13); LD(ad, 14); LD(lh, 15); LD(ld, 16); LD(qx, 17); LD(qy, 18); LD(qz, 19); LD(qw, 20);
    for (int k = 0; k < 4; ++k)
        for (int j = 0; j < LANES; ++j) {
            const float* x = X + 3 * E[LANES * k + j];
            p[k][0][j] = x[0]; p[k][1][j] = x[1]; p[k][2][j] = x[2];
        }
    // F = [x1-x0, x2-x0, x3-x0] Dm^-1, f[i][j] = F_ij
    fv ds[3][3], f[3][3];
    for (int i = 0; i < 3; ++i)
        for (int k = 0; k < 3; ++k) ds[i][k] = p[k + 1][i] - p[0][i];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) f[i][j] = ds[i][0] * dm[j] + ds[i][1] * dm[3 + j] + ds[i][2] * dm[6 + j];
    // cofactor columns c_j (cof F = [f1 x f2, f2 x f0, f0 x f1], f_j the columns of F), det F
    fv cf[3][3];
    for (int j = 0; j < 3; ++j) {
        const int a = (j + 1) % 3, b = (j + 2) % 3;
        cf[0][j] = f[1][a] * f[2][b] - f[2][a] * f[1][b];
        cf[1][j] = f[2][a] * f[0][b] - f[0][a] * f[2][b];
        cf[2][j] = f[0][a] * f[1][b] - f[1][a] * f[0][b];
    }
    const fv detf = f[0][0] * cf[0][0] + f[1][0] * cf[1][0] + f[2][0] * cf[2][0];
    fv n2 = 0.0f;
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) n2 += f[i][j] * f[i][j];
    iv bad = ~(detf > 1.0e-6f * n2 * __builtin_elementwise_sqrt(n2));
    // polar_rotation_warm: Newton steps on the rotation from the stored quaternion
    fv r[3][3];
    iv done = bad;
    for (int step = 0; step < 6; ++step) {
        const fv xx = qx * qx, yy = qy * qy, zz = qz * qz, xy = qx * qy, xz = qx * qz, yz = qy * qz;
        const fv wx = qw * qx, wy = qw * qy, wz = qw * qz;
        r[0][0] = 1.0f - 2.0f * (yy + zz); r[0][1] = 2.0f * (xy - wz); r[0][2] = 2.0f * (xz + wy);
        r[1][0] = 2.0f * (xy + wz); r[1][1] = 1.0f - 2.0f * (xx + zz); r[1][2] = 2.0f * (yz - wx);
        r[2][0] = 2.0f * (xz - wy); r[2][1] = 2.0f * (yz + wx); r[2][2] = 1.0f - 2.0f * (xx + yy);
        if (!ANY(~done)) break;
        fv m[3][3];
        for (int i = 0; i < 3; ++i)
            for (int j = 0; j < 3; ++j) m[i][j] = r[0][i] * f[0][j] + r[1][i] * f[1][j] + r[2][i] * f[2][j];
        const fv tr = m[0][0] + m[1][1] + m[2][2];
        const fv a00 = tr - m[0][0], a11 = tr - m[1][1], a22 = tr - m[2][2];
        const fv a01 = -0.5f * (m[0][1] + m[1][0]), a02 = -0.5f * (m[0][2] + m[2][0]), a12 = -0.5f * (m[1][2] + m[2][1]);
        const fv j00 = a11 * a22 - a12 * a12, j01 = a02 * a12 - a01 * a22, j02 = a01 * a12 - a02 * a11;
        const fv j11 = a00 * a22 - a02 * a02, j12 = a01 * a02 - a00 * a12, j22 = a00 * a11 - a01 * a01;
        const fv deta = a00 * j00 + a01 * j01 + a02 * j02;
        const iv ok = (tr > 0.0f) & (deta > 1.0e-3f * tr * tr * tr);
        bad |= ~done & ~ok;
        const fv go = SEL(~done & ok, 0.5f / SEL(ok, deta, 1.0f), 0.0f);
        const fv v0 = m[2][1] - m[1][2], v1 = m[0][2] - m[2][0], v2 = m[1][0] - m[0][1];
        const fv w0 = (j00 * v0 + j01 * v1 + j02 * v2) * go;
        const fv w1 = (j01 * v0 + j11 * v1 + j12 * v2) * go;
        const fv w2 = (j02 * v0 + j12 * v1 + j22 * v2) * go;
        // q (w, 1), Hamilton product, normalised (lanes done: w = 0, q unchanged up to rounding: keep them)
        const fv nx = qw * w0 + qx + qy * w2 - qz * w1;
        const fv ny = qw * w1 - qx * w2 + qy + qz * w0;
        const fv nz = qw * w2 + qx * w1 - qy * w0 + qz;
        const fv nw = qw - qx * w0 - qy * w1 - qz * w2;
        const fv inv = 1.0f / __builtin_elementwise_sqrt(nx * nx + ny * ny + nz * nz + nw * nw);
        const iv upd = ~done;
        qx = SEL(upd, nx * inv, qx); qy = SEL(upd, ny * inv, qy); qz = SEL(upd, nz * inv, qz); qw = SEL(upd, nw * inv, qw);
        done |= (w0 * w0 + w1 * w1 + w2 * w2) < 2.25e-8f;
        if (step == 5) bad |= ~done;
    }
    if (ANY(bad)) {
        bad_out[0] = 1;
    } else {
    bad_out[0] = 0;
    // tet_corotated_from_f: node gradients of C_H (cof F Dm^-T) and C_D ((F - R) / c_d Dm^-T)
    fv dv[3][3];
    fv cd2 = 0.0f;
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) { dv[i][j] = f[i][j] - r[i][j]; cd2 += dv[i][j] * dv[i][j]; }
    const fv cdv = __builtin_elementwise_sqrt(__builtin_elementwise_max(cd2, (fv)1.0e-30f));
    const iv live_d = ~(cdv < 1.0e-7f);
    const fv inv_cd = 1.0f / cdv;
    fv gh[4][3], gd[4][3];
    for (int i = 0; i < 3; ++i) {
        gh[0][i] = 0.0f; gd[0][i] = 0.0f;
        for (int k = 0; k < 3; ++k) {
            gh[k + 1][i] = cf[i][0] * dm[3 * k] + cf[i][1] * dm[3 * k + 1] + cf[i][2] * dm[3 * k + 2];
            gd[k + 1][i] = (dv[i][0] * dm[3 * k] + dv[i][1] * dm[3 * k + 1] + dv[i][2] * dm[3 * k + 2]) * inv_cd;
            gh[0][i] -= gh[k + 1][i];
            gd[0][i] -= gd[k + 1][i];
        }
    }
    fv sa = ah, sb = 0.0f, sd = ad;
    for (int k = 0; k < 4; ++k) {
        const fv hh = gh[k][0] * gh[k][0] + gh[k][1] * gh[k][1] + gh[k][2] * gh[k][2];
        const fv hd = gh[k][0] * gd[k][0] + gh[k][1] * gd[k][1] + gh[k][2] * gd[k][2];
        const fv dd = gd[k][0] * gd[k][0] + gd[k][1] * gd[k][1] + gd[k][2] * gd[k][2];
        sa += w[k] * hh; sb += w[k] * hd; sd += w[k] * dd;
    }
    const fv rh = -(detf - 1.0f) - ah * lh;
    const fv rd = -cdv - ad * ld;
    const fv det2 = sa * sd - sb * sb;
    const iv live2 = live_d & ~(__builtin_elementwise_abs(det2) < 1.0e-30f);
    const iv live1 = ~live_d & ~(sa < 1.0e-30f);
    const fv inv2 = 1.0f / SEL(live2, det2, 1.0f);
    const fv dlh = SEL(live2, (sd * rh - sb * rd) * inv2, SEL(live1, rh / SEL(live1, sa, 1.0f), 0.0f));
    const fv dld = SEL(live2, (sa * rd - sb * rh) * inv2, 0.0f);
    for (int j = 0; j < LANES; ++j)
        for (int k = 0; k < 4; ++k) {
            float* x = X + 3 * E[LANES * k + j];
            for (int i = 0; i < 3; ++i) x[i] += (gh[k][i][j] * dlh[j] + gd[k][i][j] * dld[j]) * w[k][j];
        }
    lh += dlh; ld += dld;
    ST(lh, 15); ST(ld, 16); ST(qx, 17); ST(qy, 18); ST(qz, 19); ST(qw, 20);
    }
#undef LD
#undef ST
#undef ANY
#undef SEL
    }
#endif"""
_COROTATED_GROUP = _COROTATED_GROUP_SRC.replace("GROUP_FIELDS", str(GROUP_FIELDS)).replace("LANES", str(LANES)) + "\n"


@wp.func_native(_COROTATED_GROUP)
def corotated_group(g: int, grp: wp.array[float], grp_e: wp.array[wp.int32], q: wp.array[wp.vec3],
                    bad_out: wp.array[wp.int32]):
    """Project the corotated tets of group ``g`` in place (the structure-of-arrays copy (``grp`` [G * GROUP_FIELDS * LANES],
    ``grp_e`` [G * 4 * LANES]: node k of lane j at 4 LANES g + LANES k + j); ``bad_out[0]`` = 1 when it left them
    for the scalar path."""
    ...


@wp.func
def group_to_packed(g: int, c: int, grp: wp.array[float], pk_lam: wp.array[wp.vec2], pk_rot: wp.array[wp.quat]):
    """Copy the multipliers and rotations of group ``g`` to packed tets [c, c + LANES)."""
    base = GROUP_FIELDS_C * LANES_C * g
    for j in range(LANES_C):
        pk_lam[c + j] = wp.vec2(grp[base + LANES_C * 15 + j], grp[base + LANES_C * 16 + j])
        pk_rot[c + j] = wp.quat(grp[base + LANES_C * 17 + j], grp[base + LANES_C * 18 + j], grp[base + LANES_C * 19 + j],
                                grp[base + LANES_C * 20 + j])


@wp.func
def packed_to_group(g: int, c: int, full: int, pk_tet: wp.array[wp.vec4i], pk_w: wp.array[wp.vec4],
                    pk_dm: wp.array[wp.mat33], pk_k: wp.array[wp.vec4], pk_lam: wp.array[wp.vec2],
                    pk_rot: wp.array[wp.quat], grp: wp.array[float], grp_e: wp.array[wp.int32]):
    """Copy packed tets [c, c + LANES) into group ``g``: all fields (``full``) or the multipliers and rotations."""
    base = GROUP_FIELDS_C * LANES_C * g
    for j in range(LANES_C):
        cc = c + j
        if full != 0:
            e = pk_tet[cc]
            w = pk_w[cc]
            dm = pk_dm[cc]
            kk = pk_k[cc]
            for k in range(4):
                grp_e[4 * LANES_C * g + LANES_C * k + j] = e[k]
                grp[base + LANES_C * k + j] = w[k]
            for r in range(3):
                for k in range(3):
                    grp[base + LANES_C * (4 + 3 * r + k) + j] = dm[r, k]
            grp[base + LANES_C * 13 + j] = kk[0]
            grp[base + LANES_C * 14 + j] = kk[1]
        l = pk_lam[cc]
        rq = pk_rot[cc]
        grp[base + LANES_C * 15 + j] = l[0]
        grp[base + LANES_C * 16 + j] = l[1]
        for k in range(4):
            grp[base + LANES_C * (17 + k) + j] = rq[k]



@wp.func
def project_one(material: int, c: int, pk_tet: wp.array[wp.vec4i], pk_w: wp.array[wp.vec4], pk_dm: wp.array[wp.mat33],
                pk_k: wp.array[wp.vec4], pk_lam: wp.array[wp.vec2], pk_rot: wp.array[wp.quat], q: wp.array[wp.vec3]):
    """Project packed tet ``c`` in place (scalar)."""
    e = pk_tet[c]
    w = pk_w[c]
    kk = pk_k[c]
    l = pk_lam[c]
    dm = pk_dm[c]
    x0 = q[e[0]]
    x1 = q[e[1]]
    x2 = q[e[2]]
    x3 = q[e[3]]
    d0 = wp.vec3()
    d1 = wp.vec3()
    d2 = wp.vec3()
    d3 = wp.vec3()
    dlh = float(0.0)
    dld = float(0.0)
    if material == MATERIAL_NEOHOOKEAN:
        d0, d1, d2, d3, dlh, dld = tet_neohookean_correction(
            x0, x1, x2, x3, w[0], w[1], w[2], w[3], dm, kk[2], kk[0], kk[1], l[0], l[1])
    else:
        f = tet_deformation_gradient(x0, x1, x2, x3, dm)
        r, rq = polar_rotation_warm(f, pk_rot[c])
        pk_rot[c] = rq
        d0, d1, d2, d3, dlh, dld = tet_corotated_from_f(f, r, w[0], w[1], w[2], w[3], dm, kk[0], kk[1], l[0], l[1])
    q[e[0]] = x0 + d0
    q[e[1]] = x1 + d1
    q[e[2]] = x2 + d2
    q[e[3]] = x3 + d3
    pk_lam[c] = wp.vec2(l[0] + dlh, l[1] + dld)



@wp.func
def contact_pass(
    b: int,
    j0: int,
    j1: int,
    box_lo: wp.vec3,
    box_hi: wp.vec3,
    skin_nodes: wp.array[wp.vec4i],
    skin_weights: wp.array[wp.vec4],
    inv_mass: wp.array[float],
    scene_hand_start: wp.array[wp.int32],
    scene_hand_count: wp.array[wp.int32],
    hand_capsule_start: wp.array[wp.int32],
    hand_capsule_count: wp.array[wp.int32],
    hand_smooth: wp.array[float],
    hand_thickness: wp.array[float],
    hand_lo: wp.array[wp.vec3],
    hand_hi: wp.array[wp.vec3],
    capsule_now: wp.array[wp.vec4],
    q: wp.array[wp.vec3],
    acc: wp.array[float],
    src: wp.array[wp.int32],
):
    """The skin contact pass of scene ``b`` (skin points [j0, j1)) with this substep's ``capsule_now``, Gauss-Seidel:
    each skin point's correction moves its nodes at once (:func:`~decafsim.kernels.xpbd_embedded.move_embedded`), so
    the next point sees them. Averaging the corrections of the points that share a node (the launches' Jacobi pass)
    leaves a rest state that is no equilibrium where embedded skin points share nodes, whatever the substeps
    (docs/volumetric.md). Points outside the union box ``box_lo, box_hi`` or every capsule's cull sphere touch no
    hand."""
    for j in range(j0, j1):
        nodes = skin_nodes[j]
        w = skin_weights[j]
        p = embed(nodes, w, q)
        if inside_box(p, box_lo, box_hi):
            if near_hands_now(p, b, scene_hand_start, scene_hand_count, hand_capsule_start, hand_capsule_count,
                              hand_lo, hand_hi, capsule_now):
                big_w = embedded_inverse_mass(nodes, w, inv_mass)
                if big_w > 0.0:
                    dp, dacc, sr = contact_hands_now(p, src[j], b, scene_hand_start, scene_hand_count, hand_capsule_start,
                                                     hand_capsule_count, hand_smooth, hand_thickness, hand_lo, hand_hi,
                                                     capsule_now)
                    if dacc > 0.0:
                        move_embedded(nodes, w, inv_mass, big_w, dp, q)
                        acc[j] = acc[j] + dacc
                        src[j] = sr


@wp.kernel
def solve_volumetric_frame(
    material: int,
    substeps: int,
    iterations: int,
    h: float,
    inv_h2: float,
    damping_factor: float,
    gravity: wp.vec3,
    scene_count: int,
    colour_count: int,
    # Model:
    seg_start: wp.array[wp.int32],
    order: wp.array[wp.int32],
    tets: wp.array[wp.vec4i],
    dm_inv: wp.array[wp.mat33],
    rest_volume: wp.array[float],
    tet_mu: wp.array[float],
    tet_lambda: wp.array[float],
    inv_mass: wp.array[float],
    kinematic: wp.array[wp.int32],
    scene_node_start: wp.array[wp.int32],
    scene_skin_start: wp.array[wp.int32],
    skin_nodes: wp.array[wp.vec4i],
    skin_weights: wp.array[wp.vec4],
    scene_hand_start: wp.array[wp.int32],
    scene_hand_count: wp.array[wp.int32],
    hand_capsule_start: wp.array[wp.int32],
    hand_capsule_count: wp.array[wp.int32],
    hand_smooth: wp.array[float],
    hand_thickness: wp.array[float],
    hand_mu_static: wp.array[float],
    hand_mu_kinetic: wp.array[float],
    # Control:
    pin_target0: wp.array[wp.vec3],
    pin_target1: wp.array[wp.vec3],
    hand_lo: wp.array[wp.vec3],
    hand_hi: wp.array[wp.vec3],
    a0: wp.array[wp.vec3],
    b0: wp.array[wp.vec3],
    a1: wp.array[wp.vec3],
    b1: wp.array[wp.vec3],
    r0: wp.array[wp.vec2],
    r1: wp.array[wp.vec2],
    # State (in place: q, qd hold the input state):
    q: wp.array[wp.vec3],
    qd: wp.array[wp.vec3],
    contact: wp.array[float],
    # Scratch:
    x_prev: wp.array[wp.vec3],
    acc: wp.array[float],
    src: wp.array[wp.int32],
    delta: wp.array[wp.vec3],
    count: wp.array[float],
    pk_tet: wp.array[wp.vec4i],
    pk_w: wp.array[wp.vec4],
    pk_dm: wp.array[wp.mat33],
    pk_k: wp.array[wp.vec4],
    pk_lam: wp.array[wp.vec2],
    pk_rot: wp.array[wp.quat],
    bad: wp.array[wp.int32],
    capsule_now: wp.array[wp.vec4],
    grp: wp.array[float],
    grp_e: wp.array[wp.int32],
    lanes: int,
):
    """One whole frame of scene ``tid``: the passes of SolverVolumetric's launches, in place.

    ``seg_start`` [colour_count * scene_count + 1] delimits, per colour and scene, the entries of
    ``order`` (global tet indices, tets with a moving node); the ``pk_*`` scratch arrays are indexed
    like ``order``: nodes, inverse masses, Dm^-1, (alpha_H / h^2, alpha_D / h^2, gamma, 0), the
    multipliers and the rotation (quaternion) of the tet's last projection. ``grp`` / ``grp_e`` hold the
    same data of every full run of LANES tets of a colour and scene as structure-of-arrays groups (corotated
    only), ``capsule_now`` [3 * capsule_count] the substep's capsules; ``lanes`` 0 projects every tet one by one.
    """
    b = wp.tid()
    n0 = scene_node_start[b]
    n1 = scene_node_start[b + 1]
    j0 = scene_skin_start[b]
    j1 = scene_skin_start[b + 1]
    hands = scene_hand_count[b] > 0
    # the union of the scene's hand boxes: a skin point outside it touches no hand (skin_contact leaves it as is),
    # so only the points inside it make the array-heavy contact call
    box_lo = wp.vec3(1.0e30, 1.0e30, 1.0e30)
    box_hi = wp.vec3(-1.0e30, -1.0e30, -1.0e30)
    for hk in range(scene_hand_count[b]):
        box_lo = wp.min(box_lo, hand_lo[scene_hand_start[b] + hk])
        box_hi = wp.max(box_hi, hand_hi[scene_hand_start[b] + hk])
    for j in range(j0, j1):
        contact[j] = 0.0
    for k in range(colour_count):
        for c in range(seg_start[k * scene_count + b], seg_start[k * scene_count + b + 1]):
            t = order[c]
            e = tets[t]
            pk_tet[c] = e
            pk_w[c] = wp.vec4(inv_mass[e[0]], inv_mass[e[1]], inv_mass[e[2]], inv_mass[e[3]])
            dm = dm_inv[t]
            pk_dm[c] = dm
            v0 = rest_volume[t]
            mu = tet_mu[t]
            la = tet_lambda[t]
            if material == MATERIAL_NEOHOOKEAN:
                pk_k[c] = wp.vec4(inv_h2 / (la * v0), inv_h2 / (mu * v0), 1.0 + mu / la, 0.0)
            else:
                pk_k[c] = wp.vec4(inv_h2 / (la * v0), inv_h2 / (2.0 * mu * v0), 1.0, 0.0)
                pk_rot[c] = wp.quat_from_matrix(polar_rotation(tet_deformation_gradient(q[e[0]], q[e[1]], q[e[2]], q[e[3]], dm)))
    groups = lanes != 0 and material != MATERIAL_NEOHOOKEAN
    g_first = int(0)  # the scene's first group: the groups of the scenes before it (all colours)
    if groups:
        for bb in range(b):
            for k in range(colour_count):
                g_first += (seg_start[k * scene_count + bb + 1] - seg_start[k * scene_count + bb]) // LANES_C
        g = g_first
        for k in range(colour_count):
            c0 = seg_start[k * scene_count + b]
            for gc in range((seg_start[k * scene_count + b + 1] - c0) // LANES_C):
                packed_to_group(g, c0 + LANES_C * gc, 1, pk_tet, pk_w, pk_dm, pk_k, pk_lam, pk_rot, grp, grp_e)
                g += 1
    for sub in range(substeps):
        s0 = float(sub) / float(substeps)
        s1 = float(sub + 1) / float(substeps)
        for i in range(n0, n1):  # predict_nodes
            x = q[i]
            x_prev[i] = x
            p = x
            if kinematic[i] != 0:
                p = pin_target0[i] * (1.0 - s1) + pin_target1[i] * s1
            elif inv_mass[i] > 0.0:
                p = x + (qd[i] + gravity * h) * h
            q[i] = p
        for j in range(j0, j1):
            acc[j] = 0.0
            src[j] = SOURCE_NONE
        for hk in range(scene_hand_count[b]):
            hand_capsules_now(scene_hand_start[b] + hk, 0, hand_capsule_start, hand_capsule_count, hand_smooth,
                              hand_thickness, a0, b0, a1, b1, r0, r1, s1, capsule_now)
        for k in range(colour_count):
            for c in range(seg_start[k * scene_count + b], seg_start[k * scene_count + b + 1]):
                pk_lam[c] = wp.vec2(0.0, 0.0)
        if groups:
            g = g_first
            for k in range(colour_count):
                for gc in range((seg_start[k * scene_count + b + 1] - seg_start[k * scene_count + b]) // LANES_C):
                    for j in range(2 * LANES_C):
                        grp[GROUP_FIELDS_C * LANES_C * g + LANES_C * 15 + j] = 0.0
                    g += 1
        for it in range(iterations):
            g = g_first
            for k in range(colour_count):
                c = seg_start[k * scene_count + b]
                c_end = seg_start[k * scene_count + b + 1]
                if groups:
                    while c + (LANES_C - 1) < c_end:
                        corotated_group(g, grp, grp_e, q, bad)
                        if bad[0] != 0:
                            group_to_packed(g, c, grp, pk_lam, pk_rot)
                            for cc in range(c, c + LANES_C):
                                project_one(material, cc, pk_tet, pk_w, pk_dm, pk_k, pk_lam, pk_rot, q)
                            packed_to_group(g, c, 0, pk_tet, pk_w, pk_dm, pk_k, pk_lam, pk_rot, grp, grp_e)
                        c += LANES_C
                        g += 1
                while c < c_end:
                    project_one(material, c, pk_tet, pk_w, pk_dm, pk_k, pk_lam, pk_rot, q)
                    c += 1
            if hands:  # the skin contact, Gauss-Seidel
                contact_pass(b, j0, j1, box_lo, box_hi, skin_nodes, skin_weights, inv_mass, scene_hand_start,
                             scene_hand_count, hand_capsule_start, hand_capsule_count, hand_smooth, hand_thickness,
                             hand_lo, hand_hi, capsule_now, q, acc, src)
        if hands:  # friction_skin + apply_delta, then the contact pass after friction
            for j in range(j0, j1):
                skin_friction(j, skin_nodes, skin_weights, inv_mass, hand_capsule_start, hand_capsule_count, hand_smooth,
                              hand_mu_static, hand_mu_kinetic, a0, b0, a1, b1, r0, r1, s0, s1, x_prev, q, acc, src, delta,
                              count, contact)
            for j in range(j0, j1):  # apply_delta: the points with a contact are the ones friction moved
                if acc[j] > 0.0:
                    nodes = skin_nodes[j]
                    for k in range(4):
                        apply_node(nodes[k], q, delta, count)
            contact_pass(b, j0, j1, box_lo, box_hi, skin_nodes, skin_weights, inv_mass, scene_hand_start, scene_hand_count,
                         hand_capsule_start, hand_capsule_count, hand_smooth, hand_thickness, hand_lo, hand_hi, capsule_now,
                         q, acc, src)
        for i in range(n0, n1):  # finish_nodes
            p = apply_node_to(i, q, delta, count, 1, q)
            qd[i] = (p - x_prev[i]) * (damping_factor / h)
