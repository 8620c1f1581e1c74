"""Geometric loss terms of Decaf's global fitting (paper Sec. 3.3, Eq. 9-11), differentiable on ``wp.Tape``.

Layout: T frames are stacked. Head vertex ``i`` of frame ``t`` is ``head[t * V + i]``, hand vertex
``j`` of frame ``t`` is ``hand[t * Vh + j]`` (``V``, ``Vh`` the per-frame vertex counts); positions
in metres, all in one frame (the world frame: Eq. 9-11 are invariant to a common rigid motion).

Each term is two kinds of kernels:

- a *search* kernel (``nearest_in_set``, ``collision_detect``) that picks, per query point, the
  index of the point its ``min`` selects. It is launched with ``record_tape=False``: an index is
  piecewise constant, so it has no gradient;
- a *value* kernel that accumulates the weighted squared distances / energies of the chosen pairs
  into one slot of a loss array with ``wp.atomic_add``. The gradient of ``min_j |a - b_j|^2`` is the
  gradient at the minimiser (exact wherever the minimiser is unique), which is what the value
  kernel's adjoint gives.

On CPU the atomic sums run in thread order, so values and gradients are bitwise reproducible.
"""

import warp as wp


@wp.kernel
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


@wp.kernel
def collision_detect(
    # Model:
    head_meshes: wp.array[wp.uint64],
    head_vertex_count: int,
    hand_vertex_count: int,
    leak_distance: float,
    use_winding_number: int,
    winding_accuracy: float,
    winding_threshold: float,
    # State in:
    head_points_in: wp.array[wp.vec3],
    hand_points_in: wp.array[wp.vec3],
    # State out:
    nearest_out: wp.array[int],
    penetration_out: wp.array[float],
):
    """Eq. 10 search: hand vertices inside the face mesh, and each one's nearest head vertex.

    One thread per (frame, hand vertex). Inside = negative sign of the closest-point query on frame
    t's head mesh: with ``use_winding_number`` 1 the generalised winding number
    (``wp.mesh_query_point_sign_winding_number``, robust on the open neck, what the dataset labels
    use; ~25 us per point on CPU), with 0 the normal of the closest face
    (``wp.mesh_query_point_sign_normal``, ~1 us, the same answer for points near a smooth surface).
    Points farther than ``leak_distance`` [m] from the surface are not counted (DICE suppresses
    signed distances beyond 5 cm the same way). Writes the global index of the nearest head vertex
    (brute force over the frame's V vertices) or -1, and the penetration depth [m] (0 outside).
    """
    tid = wp.tid()
    t = tid // hand_vertex_count
    p = hand_points_in[tid]
    nearest_out[tid] = -1
    penetration_out[tid] = 0.0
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


@wp.kernel
def edge_length_energy(
    # Model:
    edges: wp.array2d[int],
    edge_stiffness: wp.array[float],
    edge_count: int,
    vertex_count: int,
    frame_weight: float,
    slot: int,
    # State in:
    points_in: wp.array[wp.vec3],
    rest_points_in: wp.array[wp.vec3],
    # State out:
    loss_out: wp.array[float],
):
    """Edge term of L_regDef, Eq. 11: ``sum_i s_edge^i (l_i - l0_i)^2`` [m^2]; one thread per (frame, edge).

    l_i = edge length of the deformed head, l0_i of the undeformed head of the same frame (the
    fitted model F(Phi_f) without p), so shape and expression changes are not penalised.
    """
    tid = wp.tid()
    t = tid // edge_count
    e = tid - t * edge_count
    base = t * vertex_count
    i = base + edges[e, 0]
    j = base + edges[e, 1]
    l = wp.length(points_in[j] - points_in[i])
    l0 = wp.length(rest_points_in[j] - rest_points_in[i])
    wp.atomic_add(loss_out, slot, frame_weight * edge_stiffness[e] * (l - l0) * (l - l0))


@wp.func
def hinge_angle(p1: wp.vec3, p2: wp.vec3, p3: wp.vec3, p4: wp.vec3):
    """Signed dihedral angle [rad] of the hinge p1-p2 between triangles (p1, p2, p3) and (p2, p1, p4).

    The convention of :mod:`decafsim.kernels.xpbd_bend` (Eq. 18): nA = e x (p3 - p1),
    nB = (p1 - p2) x (p4 - p2), angle = atan2((nA x nB) . e / |e|, nA . nB), 0 for a flat hinge.
    Returns (angle, ok) with ok = 0 for a degenerate hinge (zero-area triangle), whose angle is 0.
    """
    e = p2 - p1
    na = wp.cross(e, p3 - p1)
    nb = wp.cross(p1 - p2, p4 - p2)
    elen = wp.length(e)
    angle = float(0.0)
    ok = float(0.0)
    if elen > 0.0:
        s = wp.dot(wp.cross(na, nb), e) / elen
        c = wp.dot(na, nb)
        if s * s + c * c > 0.0:
            angle = wp.atan2(s, c)
            ok = 1.0
    return angle, ok


@wp.kernel
def dihedral_energy(
    # Model:
    bends: wp.array2d[int],
    bend_stiffness: wp.array[float],
    bend_count: int,
    vertex_count: int,
    frame_weight: float,
    slot: int,
    # State in:
    points_in: wp.array[wp.vec3],
    rest_points_in: wp.array[wp.vec3],
    # State out:
    loss_out: wp.array[float],
):
    """Bending term of L_regDef, Eq. 11: ``sum_i s_bend^i (phi_i - phi0_i)^2`` [rad^2]; one thread per (frame, quad).

    ``bends`` rows are (p1, p2, p3, p4) of :func:`decafsim.geometry.topology.bend_quads` (p1-p2 the shared
    edge); phi of the deformed head, phi0 of the undeformed head of the same frame.
    """
    tid = wp.tid()
    t = tid // bend_count
    b = tid - t * bend_count
    base = t * vertex_count
    i1 = base + bends[b, 0]
    i2 = base + bends[b, 1]
    i3 = base + bends[b, 2]
    i4 = base + bends[b, 3]
    phi, ok = hinge_angle(points_in[i1], points_in[i2], points_in[i3], points_in[i4])
    phi0, ok0 = hinge_angle(rest_points_in[i1], rest_points_in[i2], rest_points_in[i3], rest_points_in[i4])
    if ok * ok0 > 0.0:
        d = phi - phi0
        wp.atomic_add(loss_out, slot, frame_weight * bend_stiffness[b] * d * d)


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
