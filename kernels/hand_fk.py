"""Hand forward kinematics, linear blend skinning and posed capsules (MANO's model, batched).

The model follows MANO (Romero et al., "Embodied Hands", SIGGRAPH Asia 2017), whose
articulation Decaf's hand tracking uses (paper Sec. 3.1: the hand mesh is MANO driven by
pose theta_h and shape beta_h):

    J(beta)      = J_rest + S_J beta                                  shaped joints
    T(beta, th)  = T_rest + S beta + P (R(th) - I)                    shaped (and pose-corrected) rest mesh
    G_j          = G_parent(j) [R(th_j) | J_j - J_parent(j)]          joint world transforms (G_0 uses the
                                                                      global rotation about J_0)
    v_i          = sum_j w_ij (G_j.R (T_i - J_j) + G_j.t) + t         linear blend skinning

Batch layout: hand ``b`` of ``B`` owns joints ``[b*J, (b+1)*J)``, vertices ``[b*n, (b+1)*n)``,
keypoints ``[b*21, (b+1)*21)`` and capsules ``[b*C, (b+1)*C)`` of the flat outputs.

Warp notes (1.19): forward kinematics walks each joint's ancestor chain (root first, padded
with -1 to ``HAND_MAX_CHAIN``) in a loop of constant length, which Warp unrolls. Loops of
data-dependent length live in small functions that only accumulate a sum and return it:
Warp's backward pass does not replay a dynamic loop before the code that follows it, so
a sum used nonlinearly after the loop in the same kernel or function gets wrong gradients
(measured: 28 % error w.r.t. pose once shape was non-zero); a returned sum is recomputed
by the caller's replay and is differentiated correctly.
"""

import warp as wp

#: Longest root-to-joint chain (joints included) the FK kernel walks; MANO's is 4.
HAND_MAX_CHAIN = wp.constant(5)


@wp.func
def axis_angle_to_mat33(r: wp.vec3):
    """Rodrigues' formula R = I + a K + b K^2 (a = sin t / t, b = (1 - cos t) / t^2, t = |r|).

    Below t^2 = 1e-6 the Taylor series of a and b is used, so value and derivative are
    exact (to float32) at r = 0.
    """
    t2 = wp.dot(r, r)
    a = 1.0 - t2 / 6.0
    b = 0.5 - t2 / 24.0
    if t2 > 1.0e-6:
        t = wp.sqrt(t2)
        a = wp.sin(t) / t
        b = (1.0 - wp.cos(t)) / t2
    K = wp.skew(r)
    return wp.identity(n=3, dtype=float) + a * K + b * (K @ K)


@wp.func
def blend_vec3(dirs: wp.array2d[wp.vec3], row: int, coeffs: wp.array2d[float], b: int, count: int):
    """sum_k dirs[row, k] coeffs[b, k] (a blendshape offset)."""
    acc = wp.vec3(0.0, 0.0, 0.0)
    for k in range(count):
        acc += dirs[row, k] * coeffs[b, k]
    return acc


@wp.func
def blend_vec2(dirs: wp.array2d[wp.vec2], row: int, coeffs: wp.array2d[float], b: int, count: int):
    """sum_k dirs[row, k] coeffs[b, k] (a radius offset)."""
    acc = wp.vec2(0.0, 0.0)
    for k in range(count):
        acc += dirs[row, k] * coeffs[b, k]
    return acc


@wp.func
def pose_corrective(
    posedirs: wp.array2d[wp.vec3], row: int, joint_local_rotation: wp.array[wp.mat33], base: int, joint_count: int
):
    """MANO pose corrective sum_e posedirs[row, e] (R_local - I)_e over joints 1..J-1 (row-major entries)."""
    acc = wp.vec3(0.0, 0.0, 0.0)
    for q in range(joint_count - 1):
        Rl = joint_local_rotation[base + q + 1]
        for r in range(3):
            for c in range(3):
                delta = Rl[r, c]
                if r == c:
                    delta = delta - 1.0
                acc += posedirs[row, 9 * q + 3 * r + c] * delta
    return acc


@wp.func
def skin_sum(
    weights: wp.array2d[float],
    row: int,
    joint_rotation: wp.array[wp.mat33],
    skin_translation: wp.array[wp.vec3],
    base: int,
    joint_count: int,
    v: wp.vec3,
):
    """sum_j w_rowj (R_j v + t_j), the LBS sum."""
    out = wp.vec3(0.0, 0.0, 0.0)
    for j in range(joint_count):
        w = weights[row, j]
        if w != 0.0:
            out += w * (joint_rotation[base + j] @ v + skin_translation[base + j])
    return out


@wp.kernel
def hand_shape_joints(
    # Model:
    joints_rest: wp.array[wp.vec3],
    joint_shapedirs: wp.array2d[wp.vec3],
    joint_count: int,
    shape_count: int,
    # State in:
    shape_in: wp.array2d[float],
    # State out:
    joints_shaped_out: wp.array[wp.vec3],
):
    """Shaped rest joints J(beta) = J_rest + S_J beta [m]; one thread per (hand, joint)."""
    tid = wp.tid()
    b = tid // joint_count
    j = tid - b * joint_count
    joints_shaped_out[tid] = joints_rest[j] + blend_vec3(joint_shapedirs, j, shape_in, b, shape_count)


@wp.kernel
def hand_forward_kinematics(
    # Model:
    joint_chain: wp.array2d[int],
    joint_count: int,
    # State in:
    joints_shaped_in: wp.array[wp.vec3],
    pose_in: wp.array2d[float],
    rotation_in: wp.array[wp.vec3],
    translation_in: wp.array[wp.vec3],
    # State out:
    joint_rotation_out: wp.array[wp.mat33],
    joint_local_rotation_out: wp.array[wp.mat33],
    joint_position_out: wp.array[wp.vec3],
    skin_translation_out: wp.array[wp.vec3],
):
    """World transform of each joint (MANO FK); one thread per (hand, joint).

    ``pose_in[b]`` holds axis-angle [rad] of joints 1..J-1 (3 each, in the parent frame,
    which at rest is the world frame); ``rotation_in[b]`` rotates the hand about its wrist
    J_0; ``translation_in[b]`` [m] is added last. Writes the world rotation G_j.R, the local
    rotation R(theta_j), the posed joint position [m] and the skinning translation
    G_j.t - G_j.R J_j + t [m].
    """
    tid = wp.tid()
    b = tid // joint_count
    j = tid - b * joint_count
    base = b * joint_count
    R = wp.identity(n=3, dtype=float)
    t = wp.vec3(0.0, 0.0, 0.0)
    local = wp.identity(n=3, dtype=float)
    for level in range(HAND_MAX_CHAIN):
        a = joint_chain[j, level]
        if a >= 0:
            offset = joints_shaped_in[base + a]
            rl = rotation_in[b]
            if level > 0:
                parent = joint_chain[j, level - 1]
                offset = offset - joints_shaped_in[base + parent]
                rl = wp.vec3(pose_in[b, 3 * a - 3], pose_in[b, 3 * a - 2], pose_in[b, 3 * a - 1])
            Rl = axis_angle_to_mat33(rl)
            t = t + R @ offset
            R = R @ Rl
            local = Rl
    tr = translation_in[b]
    joint_rotation_out[tid] = R
    joint_local_rotation_out[tid] = local
    joint_position_out[tid] = t + tr
    skin_translation_out[tid] = t - R @ joints_shaped_in[tid] + tr


@wp.func
def skinned_vertex(
    i: int,
    b: int,
    v_template: wp.array[wp.vec3],
    shapedirs: wp.array2d[wp.vec3],
    posedirs: wp.array2d[wp.vec3],
    weights: wp.array2d[float],
    joint_count: int,
    shape_count: int,
    posedir_count: int,
    shape_in: wp.array2d[float],
    joint_rotation_in: wp.array[wp.mat33],
    joint_local_rotation_in: wp.array[wp.mat33],
    skin_translation_in: wp.array[wp.vec3],
):
    """Vertex ``i`` of hand ``b`` by linear blend skinning (:func:`hand_skin_vertices`' formula) [m]."""
    base = b * joint_count
    v = v_template[i] + blend_vec3(shapedirs, i, shape_in, b, shape_count)
    if posedir_count > 0:
        v = v + pose_corrective(posedirs, i, joint_local_rotation_in, base, joint_count)
    return skin_sum(weights, i, joint_rotation_in, skin_translation_in, base, joint_count, v)


@wp.kernel
def hand_skin_vertices(
    # Model:
    v_template: wp.array[wp.vec3],
    shapedirs: wp.array2d[wp.vec3],
    posedirs: wp.array2d[wp.vec3],
    weights: wp.array2d[float],
    vertex_count: int,
    joint_count: int,
    shape_count: int,
    posedir_count: int,
    # State in:
    shape_in: wp.array2d[float],
    joint_rotation_in: wp.array[wp.mat33],
    joint_local_rotation_in: wp.array[wp.mat33],
    skin_translation_in: wp.array[wp.vec3],
    # State out:
    vertices_out: wp.array[wp.vec3],
):
    """Linear blend skinning v = sum_j w_ij (G_j.R T_i + skin_t_j) [m]; one thread per (hand, vertex).

    T_i = v_template_i + sum_k shapedirs[i, k] beta_k + sum_e posedirs[i, e] (R_local - I)_e,
    with e running over the 9 entries (row-major) of joints 1..J-1 when ``posedir_count`` =
    9 (J - 1) (MANO's pose correctives), none when 0.
    """
    tid = wp.tid()
    b = tid // vertex_count
    i = tid - b * vertex_count
    vertices_out[tid] = skinned_vertex(i, b, v_template, shapedirs, posedirs, weights, joint_count, shape_count,
                                       posedir_count, shape_in, joint_rotation_in, joint_local_rotation_in,
                                       skin_translation_in)


@wp.kernel
def hand_skin_tips(
    # Model:
    v_template: wp.array[wp.vec3],
    shapedirs: wp.array2d[wp.vec3],
    posedirs: wp.array2d[wp.vec3],
    weights: wp.array2d[float],
    tip_vertex_ids: wp.array[int],
    vertex_count: int,
    joint_count: int,
    shape_count: int,
    posedir_count: int,
    # State in:
    shape_in: wp.array2d[float],
    joint_rotation_in: wp.array[wp.mat33],
    joint_local_rotation_in: wp.array[wp.mat33],
    skin_translation_in: wp.array[wp.vec3],
    # State out:
    vertices_out: wp.array[wp.vec3],
):
    """:func:`hand_skin_vertices` for the fingertip vertices only (the keypoints' skin tips); one thread per (hand,
    tip): the other vertices are not written."""
    tid = wp.tid()
    tips = tip_vertex_ids.shape[0]
    b = tid // tips
    i = tip_vertex_ids[tid - b * tips]
    vertices_out[b * vertex_count + i] = skinned_vertex(i, b, v_template, shapedirs, posedirs, weights, joint_count,
                                                        shape_count, posedir_count, shape_in, joint_rotation_in,
                                                        joint_local_rotation_in, skin_translation_in)


@wp.kernel
def hand_keypoints(
    # Model:
    keypoint_source: wp.array[int],
    tip_vertex_ids: wp.array[int],
    joint_count: int,
    vertex_count: int,
    # State in:
    joint_position_in: wp.array[wp.vec3],
    vertices_in: wp.array[wp.vec3],
    # State out:
    keypoints_out: wp.array[wp.vec3],
):
    """The 21 MediaPipe keypoints [m]: a joint (source >= 0) or a skin tip vertex (source = -1 - finger)."""
    tid = wp.tid()
    b = tid // 21
    k = tid - b * 21
    s = keypoint_source[k]
    if s >= 0:
        keypoints_out[tid] = joint_position_in[b * joint_count + s]
    else:
        keypoints_out[tid] = vertices_in[b * vertex_count + tip_vertex_ids[-1 - s]]


@wp.kernel
def hand_capsules(
    # Model:
    capsule_joint_pairs: wp.array2d[int],
    capsule_radius: wp.array[wp.vec2],
    capsule_radius_shapedirs: wp.array2d[wp.vec2],
    capsule_count: int,
    shape_count: int,
    # State in:
    shape_in: wp.array2d[float],
    keypoints_in: wp.array[wp.vec3],
    # State out:
    capsule_a_out: wp.array[wp.vec3],
    capsule_b_out: wp.array[wp.vec3],
    capsule_radius_out: wp.array[wp.vec2],
):
    """Posed tapered capsules for :func:`decafsim.kernels.capsule_sdf.hand_sdf`; one thread per (hand, capsule).

    Ends sit on keypoints, except that a capsule ending at a fingertip keypoint (the skin
    tip, index 4, 8, 12, 16 or 20) is shortened by its end radius along the bone, so its
    round cap passes through the tip. Radii [m] follow the shape: r = r0 + sum_k dr_k beta_k.
    """
    tid = wp.tid()
    b = tid // capsule_count
    c = tid - b * capsule_count
    i0 = capsule_joint_pairs[c, 0]
    i1 = capsule_joint_pairs[c, 1]
    r = capsule_radius[c] + blend_vec2(capsule_radius_shapedirs, c, shape_in, b, shape_count)
    pa = keypoints_in[b * 21 + i0]
    pb = keypoints_in[b * 21 + i1]
    if i1 > 0 and i1 % 4 == 0:
        pb = pb - wp.normalize(pb - pa) * r[1]
    capsule_a_out[tid] = pa
    capsule_b_out[tid] = pb
    capsule_radius_out[tid] = r
