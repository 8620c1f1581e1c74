"""Ray-cast rendering and mesh distance queries for synthetic data (``decafsim.render``, ``decafsim.data.labels``).

One camera ray per pixel against every scene ``wp.Mesh`` (BVH, ``wp.mesh_query_ray``); the
nearest hit gives depth, the segment id of its mesh and a shaded colour (per-vertex albedo
interpolated with the hit's barycentrics, Lambert + ambient). The contact labels use the
closest-point query with the winding-number sign (``wp.mesh_query_point_sign_winding_number``).

Conventions (shared with the host code):
- OpenCV pinhole camera: x right, y down, z forward; integer pixel coordinates are pixel
  centres, so pixel (row ``j``, column ``i``) is the ray through image point (u, v) = (i, j).
- The ray direction is ``camera_to_world_rotation @ K^-1 (u, v, 1)``; its camera z is 1, so the
  ray parameter ``t`` of a hit *is* the camera-frame depth z [m] (no normalisation needed).
- Barycentrics as ``wp.mesh_eval_position``: p = u p0 + v p1 + (1 - u - v) p2.

Batched frames: every kernel runs over a leading frame index ``f`` (launch dim ``(T, ...)``), with
one BVH per frame and mesh (``mesh_ids[m, f]``: the renderer's ``frame_mesh_ids``), so that T
frames of an episode are one launch of T times the threads: a single frame's rays and contact
queries occupy only a small part of a GPU while each thread's BVH traversal is latency-bound.
One frame is T = 1.

Kernels only; all buffers are allocated by :class:`decafsim.render.Renderer`.
"""

import warp as wp


@wp.kernel
def accumulate_vertex_normals(
    # Model:
    mesh_ids: wp.array[wp.uint64],
    vertex_offset: int,
    # State out:
    normal_out: wp.array2d[wp.vec3],
):
    """Add each face's area-weighted normal (cross product, winding order) to its three vertices.

    Launch dim (T, face_count of the mesh); frame ``fr`` reads the mesh ``mesh_ids[fr]``;
    normal_out [T, total vertex count]."""
    fr, f = wp.tid()
    mesh = mesh_ids[fr]
    i0 = wp.mesh_get_index(mesh, f * 3 + 0)
    i1 = wp.mesh_get_index(mesh, f * 3 + 1)
    i2 = wp.mesh_get_index(mesh, f * 3 + 2)
    p0 = wp.mesh_get_point(mesh, f * 3 + 0)
    p1 = wp.mesh_get_point(mesh, f * 3 + 1)
    p2 = wp.mesh_get_point(mesh, f * 3 + 2)
    n = wp.cross(p1 - p0, p2 - p0)
    wp.atomic_add(normal_out, fr, vertex_offset + i0, n)
    wp.atomic_add(normal_out, fr, vertex_offset + i1, n)
    wp.atomic_add(normal_out, fr, vertex_offset + i2, n)


@wp.kernel
def normalize_vectors(
    # State out:
    vector_out: wp.array2d[wp.vec3],
):
    """Normalise in place (zero vectors stay zero); launch dim (T, count)."""
    f, i = wp.tid()
    v = vector_out[f, i]
    length = wp.length(v)
    if length > 0.0:
        vector_out[f, i] = v / length


@wp.kernel
def render_rays(
    # Model:
    mesh_ids: wp.array2d[wp.uint64],
    segment_ids: wp.array[wp.int32],
    vertex_offsets: wp.array[wp.int32],
    vertex_albedo: wp.array[wp.vec3],
    vertex_normal: wp.array2d[wp.vec3],
    smooth_normals: int,
    shadows: int,
    shadow_offset: float,
    # Camera:
    inverse_K: wp.mat33,
    camera_to_world_rotation: wp.mat33,
    camera_origin: wp.vec3,
    depth_far: float,
    # Light (world frame):
    light_direction: wp.vec3,
    light_color: wp.vec3,
    ambient_color: wp.vec3,
    background_color: wp.vec3,
    # State out:
    rgb_out: wp.array4d[wp.uint8],
    depth_out: wp.array3d[float],
    mask_out: wp.array3d[wp.uint8],
):
    """One ray per pixel of each frame (launch dim (T, H, W), frame ``f`` sees the meshes
    ``mesh_ids[:, f]``, mesh_ids [meshes, T]); nearest hit over all meshes wins (z-buffer).

    With ``shadows`` a second ray from the hit point (lifted ``shadow_offset`` [m] off the surface)
    towards the light drops the directional term where any mesh blocks it (hard shadows).
    Outputs per pixel (row j, column i): rgb uint8 = 255 * clamp(albedo * (ambient + light_color *
    max(0, n . light_direction))), n turned towards the camera (two-sided); depth = camera z [m]
    of the hit, 0 for background; mask = segment id of the hit mesh, 0 for background.
    """
    f, j, i = wp.tid()
    d_cam = inverse_K * wp.vec3(float(i), float(j), 1.0)
    d_cam = d_cam / d_cam[2]
    direction = camera_to_world_rotation * d_cam

    best_t = depth_far
    best_mesh = int(-1)
    best_face = int(0)
    best_u = float(0.0)
    best_v = float(0.0)
    best_normal = wp.vec3(0.0, 0.0, 0.0)
    for m in range(mesh_ids.shape[0]):
        q = wp.mesh_query_ray(mesh_ids[m, f], camera_origin, direction, best_t)
        if q.result:
            if q.t > 0.0 and q.t < best_t:
                best_t = q.t
                best_mesh = m
                best_face = q.face
                best_u = q.u
                best_v = q.v
                best_normal = q.normal

    if best_mesh < 0:
        depth_out[f, j, i] = 0.0
        mask_out[f, j, i] = wp.uint8(0)
        for c in range(3):
            rgb_out[f, j, i, c] = wp.uint8(int(wp.clamp(background_color[c], 0.0, 1.0) * 255.0 + 0.5))
        return

    mesh = mesh_ids[best_mesh, f]
    offset = vertex_offsets[best_mesh]
    i0 = offset + wp.mesh_get_index(mesh, best_face * 3 + 0)
    i1 = offset + wp.mesh_get_index(mesh, best_face * 3 + 1)
    i2 = offset + wp.mesh_get_index(mesh, best_face * 3 + 2)
    w = 1.0 - best_u - best_v
    albedo = best_u * vertex_albedo[i0] + best_v * vertex_albedo[i1] + w * vertex_albedo[i2]
    # two-sided: the geometric normal decides which side faces the camera; smooth normals follow it
    side = 1.0
    if wp.dot(best_normal, direction) > 0.0:
        side = -1.0
    n = side * best_normal
    if smooth_normals != 0:
        ns = best_u * vertex_normal[f, i0] + best_v * vertex_normal[f, i1] + w * vertex_normal[f, i2]
        if wp.length(ns) > 0.0:
            n = side * wp.normalize(ns)
    lambert = wp.max(wp.dot(n, light_direction), 0.0)
    if shadows != 0 and lambert > 0.0:
        # shadow ray from just above the surface (geometric normal side) towards the light
        p = camera_origin + best_t * direction + (side * shadow_offset) * best_normal
        for m in range(mesh_ids.shape[0]):
            if wp.mesh_query_ray_anyhit(mesh_ids[m, f], p, light_direction, depth_far, -1):
                lambert = 0.0
    shade = ambient_color + lambert * light_color
    depth_out[f, j, i] = best_t
    mask_out[f, j, i] = wp.uint8(segment_ids[best_mesh])
    for c in range(3):
        value = wp.clamp(albedo[c] * shade[c], 0.0, 1.0)
        rgb_out[f, j, i, c] = wp.uint8(int(value * 255.0 + 0.5))


@wp.kernel
def signed_distance_to_mesh(
    # Model:
    mesh_ids: wp.array[wp.uint64],
    search_radius: float,
    winding_accuracy: float,
    winding_threshold: float,
    # State in:
    point_in: wp.array2d[wp.vec3],
    # State out:
    distance_out: wp.array2d[float],
):
    """Signed distance [m] of each point to the mesh surface, negative inside; launch dim (T, N):
    frame ``f``'s points [f, :] against the mesh ``mesh_ids[f]``.

    Inside/outside from the generalised winding number (robust on open meshes such as FLAME's
    neck opening). Points farther than ``search_radius`` from every face get +inf.
    """
    f, k = wp.tid()
    mesh = mesh_ids[f]
    p = point_in[f, k]
    q = wp.mesh_query_point_sign_winding_number(mesh, p, search_radius, winding_accuracy, winding_threshold)
    if q.result:
        closest = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
        distance_out[f, k] = q.sign * wp.length(p - closest)
    else:
        distance_out[f, k] = wp.inf
