"""Rest clearance of every vertex from the mesh colliders (``Model`` computes it once, at ``finalize``).

A module of its own so that a cold kernel cache compiles only this mesh query for it, not the rest of the
solver's utilities (kernels/xpbd_misc.py).
"""

import warp as wp


@wp.kernel
def mesh_clearance(
    mesh: wp.uint64,
    rest: wp.array[wp.vec3],
    thickness: float,
    clearance_out: wp.array[float],
):
    """Per vertex: distance [m] its rest position may move before it can reach a mesh collider.

    clearance = dist(rest, mesh) - thickness - 0.1 mm (0 when at or inside the collider). By
    the triangle inequality a vertex at p with |p - rest| <= clearance is farther than
    ``thickness`` from the mesh, so the collider query can be skipped (exact, not a heuristic).
    """
    i = wp.tid()
    q = wp.mesh_query_point_sign_normal(mesh, rest[i], 10.0)
    c = float(0.0)
    if q.result:
        d = wp.length(rest[i] - wp.mesh_eval_position(mesh, q.face, q.u, q.v))
        if q.sign > 0.0:
            c = wp.max(d - thickness - 1.0e-4, 0.0)
    clearance_out[i] = c
