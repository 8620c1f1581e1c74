"""Geometric loss terms of Decaf's global fitting (paper Sec. 3.3, Eq. 9-11), differentiable on ``wp.Tape``.

Layout: T frames are stacked. Head vertex ``i`` of frame ``t`` is ``head[t * V + i]``, hand vertex
``j`` of frame ``t`` is ``hand[t * Vh + j]`` (``V``, ``Vh`` the per-frame vertex counts); positions
in metres, all in one frame (the world frame: Eq. 9-11 are invariant to a common rigid motion).

Eq. 9 and the first term of Eq. 10 are two kinds of kernels each:

- a *search* kernel (``nearest_in_set``, ``collision_detect``) that picks, per query point, the
  index of the point its ``min`` selects. It is launched with ``record_tape=False``: an index is
  piecewise constant, so it has no gradient;
- a *value* kernel that accumulates the weighted squared distances / energies of the chosen pairs
  into one slot of a loss array with ``wp.atomic_add``. The gradient of ``min_j |a - b_j|^2`` is the
  gradient at the minimiser (exact wherever the minimiser is unique), which is what the value
  kernel's adjoint gives.

The two L_regDef energies (``edge_length_energy``, ``dihedral_energy``) are *fused* instead: one
kernel accumulates the energy and, on request, its analytic gradient with respect to the deformed and
the undeformed points into gradient buffers (the caller scales them by the loss slot's upstream
gradient); they are launched outside the tape. Their energies are the largest of the fit (tens of
thousands of hinges per frame), and a taped kernel's adjoint replays the forward and differentiates
both angles of every hinge, ~3x the cost of the hand-written gradient.

Search and fused kernels are compiled without adjoints (``enable_backward=False``).

On CPU the atomic sums run in thread order, so values and gradients are bitwise reproducible.
"""

import warp as wp


@wp.kernel(enable_backward=False)
def nearest_in_set(
    # Model:
    query_index: wp.array[int],
    query_frame: wp.array[int],
    target_index: wp.array[int],
    target_start: wp.array[int],
    target_count: wp.array[int],
    # State in:
    query_points_in: wp.array[wp.vec3],
    target_points_in: wp.array[wp.vec3],
    # State out:
    nearest_out: wp.array[int],
):
    """Eq. 9 search: for query ``k`` (point ``query_points_in[query_index[k]]`` of frame ``query_frame[k]``)
    the index into ``target_points_in`` of the nearest point of that frame's target set.

    The target set of frame t is ``target_index[target_start[t] : target_start[t] + target_count[t]]``
    (global indices); brute force. Ties go to the first in that order. -1 when the set is empty.
    """
    k = wp.tid()
    p = query_points_in[query_index[k]]
    t = query_frame[k]
    start = target_start[t]
    best = int(-1)
    best_d = float(1.0e30)
    for m in range(target_count[t]):
        j = target_index[start + m]
        d = wp.length_sq(target_points_in[j] - p)
        if d < best_d:
            best_d = d
            best = j
    nearest_out[k] = best


@wp.kernel
def touch_chamfer(
    # Model:
    query_index: wp.array[int],
    query_weight: wp.array[float],
    slot: int,
    # State in:
    query_points_in: wp.array[wp.vec3],
    target_points_in: wp.array[wp.vec3],
    nearest_in: wp.array[int],
    # State out:
    loss_out: wp.array[float],
):
    """One direction of the touch loss, Eq. 9: ``loss_out[slot] += w_k |a_k - b_nearest(k)|^2`` [m^2].

    With ``w_k = 1 / |C_f|`` (per frame, times the frame weight) for the face-to-hand pass and
    ``1 / |C_h|`` for the hand-to-face pass, the two passes sum to Eq. 9's Chamfer distance between
    the effective contact sets C_f (c_f > 0.5) and C_h (c_h > 0.5). Queries with ``nearest_in`` -1
    (empty target set) add nothing.
    """
    k = wp.tid()
    j = nearest_in[k]
    if j >= 0:
        d = query_points_in[query_index[k]] - target_points_in[j]
        wp.atomic_add(loss_out, slot, query_weight[k] * wp.dot(d, d))


@wp.func
def penetration_depth(mesh: wp.uint64, p: wp.vec3, leak_distance: float, use_winding_number: int,
                      winding_accuracy: float, winding_threshold: float):
    """Distance [m] from p to the closest point of the mesh when p is inside it (negative sign), else 0."""
    if use_winding_number != 0:
        q = wp.mesh_query_point_sign_winding_number(mesh, p, leak_distance, winding_accuracy, winding_threshold)
        if q.result:
            if q.sign < 0.0:
                return wp.max(wp.length(p - wp.mesh_eval_position(mesh, q.face, q.u, q.v)), 1.0e-12)
        return 0.0
    qn = wp.mesh_query_point_sign_normal(mesh, p, leak_distance)
    if qn.result:
        if qn.sign < 0.0:
            return wp.max(wp.length(p - wp.mesh_eval_position(mesh, qn.face, qn.u, qn.v)), 1.0e-12)
    return 0.0


@wp.kernel(enable_backward=False)
def collision_detect(
    # Model:
    head_meshes: wp.array[wp.uint64],
    head_vertex_count: int,
    hand_vertex_count: int,
    leak_distance: float,
    use_winding_number: int,
    winding_accuracy: float,
    winding_threshold: float,
    cull_directions: wp.array[wp.vec3],
    # State in:
    head_lower_in: wp.array2d[float],
    head_upper_in: wp.array2d[float],
    head_points_in: wp.array[wp.vec3],
    hand_points_in: wp.array[wp.vec3],
    # State out:
    nearest_out: wp.array[int],
    penetration_out: wp.array[float],
):
    """Eq. 10 search: hand vertices inside the face mesh, and each one's nearest head vertex.

    One thread per (frame, hand vertex). A point outside frame t's head bounding volume, the slabs
    ``head_lower_in[t, k] <= p . cull_directions[k] <= head_upper_in[t, k]`` (the extent of the head's
    vertices along each direction: with the 13 axis, face- and body-diagonal directions a 26-DOP, a
    convex volume around the mesh), is outside the mesh and skips the mesh query (most of the hand,
    most of the time: the cull that makes the test cheap). Inside = negative sign of the
    closest-point query on frame t's head mesh: with ``use_winding_number`` 1 the generalised winding
    number (``wp.mesh_query_point_sign_winding_number``, robust on the open neck, what the dataset
    labels use; ~25 us per point on CPU, the mesh must support it), with 0 the normal of the closest
    face (``wp.mesh_query_point_sign_normal``, ~1 us, the same answer for points near a smooth
    surface). Points farther than ``leak_distance`` [m] from the surface are not counted (DICE
    suppresses signed distances beyond 5 cm the same way). Writes the global index of the nearest
    head vertex (brute force over the frame's V vertices) or -1, and the penetration depth [m] (0 outside).
    """
    tid = wp.tid()
    t = tid // hand_vertex_count
    p = hand_points_in[tid]
    nearest_out[tid] = -1
    penetration_out[tid] = 0.0
    for k in range(cull_directions.shape[0]):
        s = wp.dot(p, cull_directions[k])
        if s < head_lower_in[t, k] or s > head_upper_in[t, k]:
            return
    depth = penetration_depth(head_meshes[t], p, leak_distance, use_winding_number, winding_accuracy, winding_threshold)
    if depth > 0.0:
        penetration_out[tid] = depth
        base = t * head_vertex_count
        best = int(-1)
        best_d = float(1.0e30)
        for i in range(head_vertex_count):
            d = wp.length_sq(head_points_in[base + i] - p)
            if d < best_d:
                best_d = d
                best = base + i
        nearest_out[tid] = best


@wp.kernel
def collision_penalty(
    # Model:
    frame_weight: float,
    slot: int,
    # State in:
    hand_points_in: wp.array[wp.vec3],
    head_points_in: wp.array[wp.vec3],
    nearest_in: wp.array[int],
    # State out:
    loss_out: wp.array[float],
):
    """First term of the collision loss, Eq. 10: ``sum_{i in P} min_j |V_h^i - V_f^j|^2`` [m^2].

    P = hand vertices with ``nearest_in`` >= 0 (inside the face mesh, from :func:`collision_detect`);
    the gradient moves the hand vertex and its nearest head vertex towards each other (the head
    vertex moves through the deformation p, which resolves a collision by deforming the face).
    """
    tid = wp.tid()
    j = nearest_in[tid]
    if j >= 0:
        d = hand_points_in[tid] - head_points_in[j]
        wp.atomic_add(loss_out, slot, frame_weight * wp.dot(d, d))


@wp.kernel(enable_backward=False)
def edge_length_energy(
    # Model:
    edges: wp.array2d[int],
    edge_stiffness: wp.array[float],
    edge_count: int,
    vertex_count: int,
    frame_weight: float,
    slot: int,
    points_gradient: int,
    rest_gradient: int,
    # State in:
    points_in: wp.array[wp.vec3],
    rest_points_in: wp.array[wp.vec3],
    # State out:
    loss_out: wp.array[float],
    points_grad_out: wp.array[wp.vec3],
    rest_grad_out: wp.array[wp.vec3],
):
    """Edge term of L_regDef, Eq. 11: ``sum_i s_edge^i (l_i - l0_i)^2`` [m^2]; one thread per (frame, edge).

    l_i = edge length of the deformed head, l0_i of the undeformed head of the same frame (the
    fitted model F(Phi_f) without p), so shape and expression changes are not penalised. Fused:
    with ``points_gradient`` / ``rest_gradient`` 1 also accumulates d(loss_out[slot]) / d(points_in)
    into ``points_grad_out`` and d / d(rest_points_in) into ``rest_grad_out`` [m]
    (dl/dx_j = (x_j - x_i) / l, the zero-length edge contributing no gradient).
    """
    tid = wp.tid()
    t = tid // edge_count
    e = tid - t * edge_count
    base = t * vertex_count
    i = base + edges[e, 0]
    j = base + edges[e, 1]
    d = points_in[j] - points_in[i]
    d0 = rest_points_in[j] - rest_points_in[i]
    l = wp.length(d)
    l0 = wp.length(d0)
    c = frame_weight * edge_stiffness[e]
    wp.atomic_add(loss_out, slot, c * (l - l0) * (l - l0))
    if points_gradient != 0 and l > 0.0:
        g = (2.0 * c * (l - l0) / l) * d
        wp.atomic_add(points_grad_out, j, g)
        wp.atomic_sub(points_grad_out, i, g)
    if rest_gradient != 0 and l0 > 0.0:
        g0 = (-2.0 * c * (l - l0) / l0) * d0
        wp.atomic_add(rest_grad_out, j, g0)
        wp.atomic_sub(rest_grad_out, i, g0)


@wp.func
def angle_difference(s: float, c: float, s0: float, c0: float):
    """phi - phi0 [rad] wrapped to (-pi, pi], from unnormalised (sin, cos) pairs (s, c) of phi and (s0, c0) of phi0.

    atan2(s c0 - c s0, c c0 + s s0) (one atan2 for two angles); when the difference is below 0.1 rad
    (y < 0.1 x, nearly every hinge of a regularised head) the series z - z^3/3 + z^5/5 - z^7/7 of
    atan(z), z = y / x, whose first omitted term (z^9 / 9 < 1.2e-10) is below float32 rounding:
    Warp's CPU atan2 costs ~35 ns, most of the bending kernel otherwise.
    """
    y = s * c0 - c * s0
    x = c * c0 + s * s0
    if x > 0.0 and wp.abs(y) < 0.1 * x:
        z = y / x
        z2 = z * z
        return z * (1.0 - z2 * (1.0 / 3.0 - z2 * (0.2 - z2 * (1.0 / 7.0))))
    return wp.atan2(y, x)


@wp.func
def add_hinge_angle_gradient(grad: wp.array[wp.vec3], i1: int, i2: int, i3: int, i4: int, p1: wp.vec3, p2: wp.vec3,
                             p3: wp.vec3, p4: wp.vec3, scale: float):
    """grad[i_k] += scale * d(angle) / d(p_k) for a non-degenerate hinge (Bridson et al. 2003).

    With e = p2 - p1, nA, nB as :func:`hinge_sin_cos`: d/dp3 = -|e| nA / |nA|^2, d/dp4 = -|e| nB / |nB|^2,
    and for the hinge's own vertices, with t_k = (p_k - p1) . e / |e|^2 the position of wing k along e,
    d/dp1 = -(1 - t3) d/dp3 - (1 - t4) d/dp4, d/dp2 = -t3 d/dp3 - t4 d/dp4 (a rigid motion leaves the
    angle unchanged).
    """
    e = p2 - p1
    na = wp.cross(e, p3 - p1)
    nb = wp.cross(p1 - p2, p4 - p2)
    e2 = wp.dot(e, e)
    elen = wp.sqrt(e2)
    g3 = (-elen / wp.dot(na, na)) * na
    g4 = (-elen / wp.dot(nb, nb)) * nb
    t3 = wp.dot(p3 - p1, e) / e2
    t4 = wp.dot(p4 - p1, e) / e2
    wp.atomic_add(grad, i1, scale * (-(1.0 - t3) * g3 - (1.0 - t4) * g4))
    wp.atomic_add(grad, i2, scale * (-t3 * g3 - t4 * g4))
    wp.atomic_add(grad, i3, scale * g3)
    wp.atomic_add(grad, i4, scale * g4)


@wp.func
def hinge_sin_cos(p1: wp.vec3, p2: wp.vec3, p3: wp.vec3, p4: wp.vec3):
    """The dihedral angle of the hinge p1-p2 between triangles (p1, p2, p3) and (p2, p1, p4), as (sin, cos) times |nA| |nB|.

    The convention of :mod:`decafsim.kernels.xpbd_bend` (Eq. 18): nA = e x (p3 - p1), nB = (p1 - p2) x (p4 - p2),
    angle = atan2((nA x nB) . e / |e|, nA . nB), 0 for a flat hinge. (0, 0) for a degenerate hinge (a zero-area
    triangle or edge).
    """
    e = p2 - p1
    na = wp.cross(e, p3 - p1)
    nb = wp.cross(p1 - p2, p4 - p2)
    elen = wp.length(e)
    s = float(0.0)
    c = float(0.0)
    if elen > 0.0:
        s = wp.dot(wp.cross(na, nb), e) / elen
        c = wp.dot(na, nb)
    return s, c


@wp.kernel(enable_backward=False)
def dihedral_energy(
    # Model:
    bends: wp.array2d[int],
    bend_stiffness: wp.array[float],
    bend_count: int,
    vertex_count: int,
    frame_weight: float,
    slot: int,
    points_gradient: int,
    rest_gradient: int,
    # State in:
    points_in: wp.array[wp.vec3],
    rest_points_in: wp.array[wp.vec3],
    # State out:
    loss_out: wp.array[float],
    points_grad_out: wp.array[wp.vec3],
    rest_grad_out: wp.array[wp.vec3],
):
    """Bending term of L_regDef, Eq. 11: ``sum_i s_bend^i (phi_i - phi0_i)^2`` [rad^2]; one thread per (frame, quad).

    ``bends`` rows are (p1, p2, p3, p4) of :func:`decafsim.geometry.topology.bend_quads` (p1-p2 the shared
    edge); phi of the deformed head, phi0 of the undeformed head of the same frame (the difference wrapped to
    (-pi, pi], :func:`angle_difference`); a hinge degenerate in either adds nothing. Fused: with ``points_gradient`` / ``rest_gradient`` 1 also accumulates the
    analytic d(loss_out[slot]) / d(points_in) into ``points_grad_out`` and d / d(rest_points_in) into
    ``rest_grad_out`` [rad^2 / m] (:func:`add_hinge_angle_gradient`).
    """
    tid = wp.tid()
    t = tid // bend_count
    b = tid - t * bend_count
    base = t * vertex_count
    i1 = base + bends[b, 0]
    i2 = base + bends[b, 1]
    i3 = base + bends[b, 2]
    i4 = base + bends[b, 3]
    p1 = points_in[i1]
    p2 = points_in[i2]
    p3 = points_in[i3]
    p4 = points_in[i4]
    r1 = rest_points_in[i1]
    r2 = rest_points_in[i2]
    r3 = rest_points_in[i3]
    r4 = rest_points_in[i4]
    s, c = hinge_sin_cos(p1, p2, p3, p4)
    s0, c0 = hinge_sin_cos(r1, r2, r3, r4)
    # (not a product of squares: |nA| |nB| of millimetre triangles is ~1e-12, its fourth power underflows float32)
    if (s != 0.0 or c != 0.0) and (s0 != 0.0 or c0 != 0.0):
        k = frame_weight * bend_stiffness[b]
        d = angle_difference(s, c, s0, c0)
        wp.atomic_add(loss_out, slot, k * d * d)
        if points_gradient != 0:
            add_hinge_angle_gradient(points_grad_out, i1, i2, i3, i4, p1, p2, p3, p4, 2.0 * k * d)
        if rest_gradient != 0:
            add_hinge_angle_gradient(rest_grad_out, i1, i2, i3, i4, r1, r2, r3, r4, -2.0 * k * d)


@wp.kernel
def displacement_energy(
    # Model:
    frame_weight: float,
    slot: int,
    # State in:
    displacement_in: wp.array[wp.vec3],
    displacement0_in: wp.array[wp.vec3],
    # State out:
    loss_out: wp.array[float],
):
    """Last term of L_regDef, Eq. 11: ``|p - p0|^2`` [m^2] summed over vertices; one thread per (frame, vertex)."""
    tid = wp.tid()
    d = displacement_in[tid] - displacement0_in[tid]
    wp.atomic_add(loss_out, slot, frame_weight * wp.dot(d, d))
