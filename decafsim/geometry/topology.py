"""Triangle-mesh topology shared by stiffness, validation and the solver (numpy, host side).

Conventions: ``F`` is int [face_count, 3], counter-clockwise seen from outside.
"""

import numpy as np

__all__ = ["unique_edges", "bend_quads", "edge_face_incidence", "vertex_normals"]


def edge_face_incidence(F: np.ndarray):
    """Directed half-edges of ``F`` grouped by undirected edge.

    Returns:
        edges: int32 [edge_count, 2], each row sorted (i < j), rows sorted lexicographically.
        inverse: int64 [3 * face_count], undirected edge index of half-edge ``3 * f + k``
            (from ``F[f, k]`` to ``F[f, (k + 1) % 3]``).
        counts: int64 [edge_count], number of faces that use each edge.
    """
    F = np.asarray(F, dtype=np.int64)
    half = np.stack([F, np.roll(F, -1, axis=1)], axis=2).reshape(-1, 2)
    undirected = np.sort(half, axis=1)
    edges, inverse, counts = np.unique(undirected, axis=0, return_inverse=True, return_counts=True)
    return edges.astype(np.int32), inverse.reshape(-1), counts


def unique_edges(F: np.ndarray) -> np.ndarray:
    """Undirected edges of a triangle mesh, int32 [edge_count, 2] with ``i < j``."""
    return edge_face_incidence(F)[0]


def bend_quads(F: np.ndarray) -> np.ndarray:
    """Pairs of triangles sharing an interior edge, as in the paper's Eq. 18.

    Returns int32 [bend_count, 4] rows ``(p1, p2, p3, p4)``: ``p1, p2`` is the shared
    edge, oriented as in the first triangle (p1, p2, p3), and ``p4`` is the opposite
    vertex of the second triangle (p2, p1, p4). Edges used by other than exactly two
    faces (boundary or non-manifold) give no bending constraint.
    """
    F = np.asarray(F, dtype=np.int64)
    if F.size == 0:
        return np.zeros((0, 4), np.int32)
    _, inverse, counts = edge_face_incidence(F)
    face = np.repeat(np.arange(len(F)), 3)
    corner = np.tile(np.arange(3), len(F))
    order = np.argsort(inverse, kind="stable")
    inv_sorted = inverse[order]
    # interior edges: exactly two half-edges, adjacent after the stable sort
    first = order[:-1][(inv_sorted[:-1] == inv_sorted[1:]) & (counts[inv_sorted[:-1]] == 2)]
    second = order[1:][(inv_sorted[:-1] == inv_sorted[1:]) & (counts[inv_sorted[:-1]] == 2)]
    fa, ka = face[first], corner[first]
    fb, kb = face[second], corner[second]
    p1 = F[fa, ka]
    p2 = F[fa, (ka + 1) % 3]
    p3 = F[fa, (ka + 2) % 3]
    p4 = F[fb, (kb + 2) % 3]
    return np.stack([p1, p2, p3, p4], axis=1).astype(np.int32)


def vertex_normals(V, F) -> np.ndarray:
    """Area-weighted unit vertex normals, float64 [vertex_count, 3] (outward for CCW faces).

    Each vertex sums the cross products of its faces (|cross| = 2 area); a vertex in no
    non-degenerate face gets the zero vector.
    """
    V = np.asarray(V, np.float64)
    F = np.asarray(F)
    n = np.zeros_like(V)
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    for k in range(3):
        np.add.at(n, F[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
