"""Synthetic recordings for tests and benchmarks of the USD exchange (no simulation needed)."""

import numpy as np

from ..sim.recording import Camera, Recording

__all__ = ["icosphere", "synthetic_recording"]


def icosphere(subdivisions: int = 1, *, radius: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """A geodesic sphere.

    Args:
        subdivisions: number of 4:1 subdivisions of the icosahedron (12, 42, 162, 642, 2562,
            10242 vertices for 0..5).
        radius: radius [m].

    Returns:
        (V float32 [vertex_count, 3] [m], F int32 [face_count, 3]) with outward counter-clockwise faces.
    """
    t = (1.0 + 5.0**0.5) / 2.0
    V = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t),
         (0, -1, -t), (0, 1, -t), (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]  # fmt: skip
    F = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2), (10, 7, 6),
         (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5), (2, 4, 11), (6, 2, 10),
         (8, 6, 7), (9, 8, 1)]  # fmt: skip
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    for _ in range(subdivisions):
        edges = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
        uniq, inverse = np.unique(edges, axis=0, return_inverse=True)
        mid = len(V) + inverse.reshape(3, -1).T  # midpoints of edges (01, 12, 20) per face
        V = np.concatenate([V, 0.5 * (V[uniq[:, 0]] + V[uniq[:, 1]])])
        a, b, c = F.T
        ab, bc, ca = mid.T
        F = np.concatenate([np.stack(x, 1) for x in ((a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca))])
    V = radius * V / np.linalg.norm(V, axis=1, keepdims=True)
    return V.astype(np.float32), F.astype(np.int32)


def synthetic_recording(
    *,
    subdivisions: int = 1,
    frame_count: int = 4,
    fps: float = 30.0,
    start_frame: int = 0,
    seed: int = 0,
    moving_rest: bool = False,
    with_hand: bool = True,
    with_skull: bool = True,
    with_camera: bool = True,
) -> Recording:
    """A small deforming icosphere "head" with a skull, a hand sphere, a camera and random contact.

    Args:
        subdivisions: head icosphere subdivisions (see :func:`icosphere`).
        frame_count: number of frames.
        fps: frame rate [1/s].
        start_frame: time code of frame 0.
        seed: seed of the random contact labels and dents.
        moving_rest: the undeformed reference translates per frame ([T, n, 3]) instead of static.
        with_hand, with_skull, with_camera: include those parts.

    Returns:
        A :class:`Recording` whose head is dented inward by up to 5 mm where in contact.
    """
    rng = np.random.default_rng(seed)
    V, F = icosphere(subdivisions, radius=0.1)
    n = len(V)
    T = frame_count
    shift = np.zeros((T, 1, 3), np.float32)
    shift[:, 0, 0] = 0.001 * np.arange(T)
    rest = (V[None] + shift).astype(np.float32) if moving_rest else V
    contact = rng.random((T, n)) < 0.2
    depth = (0.005 * rng.random((T, n)) * contact).astype(np.float32)
    base = rest if moving_rest else np.broadcast_to(V, (T, n, 3))
    verts = (base - depth[..., None] * V[None] / 0.1).astype(np.float32)
    stiffness = rng.random(n).astype(np.float32)
    rec = Recording(
        fps=fps,
        head_faces=F,
        head_rest=rest,
        head_vertices=verts,
        head_contact=contact,
        stiffness=stiffness,
        start_frame=start_frame,
        params={
            "ssd_exponent": 2.5,
            "seed": seed,
            "solver": {"iterations": 8, "substeps": 4, "dt": 1.0 / (fps * 4), "name": "xpbd"},
            "enabled": True,
            "weights": [0.25, 0.5],
            "note": None,
        },
    )
    if with_skull:
        rec.skull_vertices, rec.skull_faces = icosphere(max(subdivisions - 1, 0), radius=0.08)
    if with_hand:
        hv, hf = icosphere(0, radius=0.03)
        path = np.linspace(0.25, 0.12, T, dtype=np.float32)
        rec.hand_vertices = (hv[None] + np.stack([np.zeros(T), np.zeros(T), path], 1)[:, None, :]).astype(np.float32)
        rec.hand_faces = hf
    if with_camera:
        K = np.array([[900.0, 0.0, 310.0], [0.0, 880.0, 250.0], [0.0, 0.0, 1.0]])
        E = np.eye(4)
        E[:3, :3] = np.diag([1.0, -1.0, -1.0])  # camera on +Z looking back at the face (-Z), y down
        E[:3, 3] = (0.0, 0.0, 0.6)
        rec.camera = Camera(K=K, world_to_camera=E, width=640, height=480)
    return rec
