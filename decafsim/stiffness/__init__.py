"""Skull-skin distance (SSD) stiffness of a head mesh (paper Sec. 4.2, Eq. 15-16).

The paper assumes facial tissue is stiffer where the skin lies close to the skull
(forehead, nose bridge) and softer where the soft tissue is thick (cheeks, nose tip):

    d_i     = min over skull points x of |v_i - x|                 (skin vertex i)
    d_hat_i = (d_i - min D) / (max D - min D)                       (Eq. 16)
    s_i     = (1 - d_hat_i)^b,  b = 4                               (Eq. 15)

and the edge / bending stiffness of Eq. 11 and 17-18 is the mean of s over the vertices of
the edge / bending quad. :func:`ssd_stiffness` evaluates this with the Warp kernels of
``decafsim.kernels.ssd``; :func:`uniform_stiffness` is the Fig. 6 ablation baseline.

Vertices with no skull beneath them (neck, the back of a head whose skull stops short)
are handled by clamping: d_i is replaced by min(d_i, max_distance) before Eq. 16, with
``max_distance`` = 25 mm unless given. Such vertices then get the softest value s = 0
instead of stretching the normalisation, which would otherwise push every facial vertex
towards s = 1. Pass ``max_distance=math.inf`` for the paper's unclamped Eq. 16. The clamp
is absolute [m], so Eq. 16 stays scale invariant only if it is scaled with the head.

This module is the public face of the stiffness maps: it also exports the map container
:class:`StiffnessMap` (its element order and ``.npz`` file: :mod:`decafsim.stiffness.map`) and
the transfer to other heads and topologies, :func:`transfer_stiffness` (and
:func:`transfer_default_stiffness`, the default head's map on a user's mesh) with its similarity
alignment :func:`align_similarity` / :func:`fit_similarity` (:mod:`decafsim.stiffness.transfer`),
as the paper transfers its map from the Achenbach et al. skin to FLAME.
"""

import math

import numpy as np
import warp as wp

from ..errors import MeshError, StiffnessError
from .map import StiffnessMap, _as_faces, _as_points
from .transfer import align_similarity, fit_similarity, transfer_default_stiffness, transfer_stiffness

__all__ = [
    "DEFAULT_EXPONENT",
    "DEFAULT_MAX_DISTANCE",
    "StiffnessMap",
    "ssd_stiffness",
    "uniform_stiffness",
    "transfer_stiffness",
    "transfer_default_stiffness",
    "fit_similarity",
    "align_similarity",
]

DEFAULT_EXPONENT = 4.0
"""The paper's b in Eq. 15."""

DEFAULT_MAX_DISTANCE = 0.025
"""Clamp [m] on the skin-skull distance before Eq. 16: soft tissue is thicker than this only
over the buccal fat pad, the nose tip and where no skull lies beneath the skin (neck)."""

_MIN_DISTANCE_SPAN = 1.0e-6
"""Smallest max(D) - min(D) [m] Eq. 16 accepts: float32 query round-off is ~1e-8 m on a head."""

_SIZE_RATIO = (0.05, 2.0)
"""Accepted skull / skin bounding-box-diagonal ratio; outside it the units almost surely differ."""


def ssd_stiffness(
    head_V,
    head_F,
    skull_V,
    skull_F,
    *,
    exponent: float = DEFAULT_EXPONENT,
    max_distance: float | None = None,
    device=None,
) -> StiffnessMap:
    """Skull-skin distance stiffness of a head (paper Sec. 4.2, Eq. 15-16) on a Warp device.

    Args:
        head_V: skin vertices [m], shape [vertex_count, 3].
        head_F: skin triangles, int [face_count, 3].
        skull_V: skull vertices [m], shape [skull_vertex_count, 3]; the skull need not be closed.
        skull_F: skull triangles, int [skull_face_count, 3].
        exponent: b of Eq. 15 (> 0); larger b concentrates the stiffness on the thinnest tissue.
        max_distance: clamp [m] on d before Eq. 16 (default :data:`DEFAULT_MAX_DISTANCE`, 25 mm):
            vertices farther from the skull (neck, no bone beneath) get s = 0 and do not stretch
            the normalisation. ``math.inf`` reproduces the paper's unclamped Eq. 16.
        device: Warp device (``"cpu"``, ``"cuda:0"``); default: Warp's default device.

    Returns:
        :class:`StiffnessMap` with s in [0, 1]: s = 1 at the vertex closest to the skull, s = 0
        at the farthest (clamped) one.

    Raises:
        ShapeError, MeshError: malformed or non-finite meshes (the message gives indices).
        StiffnessError: bad exponent or max_distance, or all clamped distances equal (check units
        and that the skull lies inside the skin).
    """
    if not (np.isfinite(exponent) and exponent > 0.0):
        raise StiffnessError(f"exponent b of Eq. 15 must be finite and > 0, got {exponent}")
    if max_distance is None:
        max_distance = DEFAULT_MAX_DISTANCE
    if not (max_distance > 0.0) or math.isnan(max_distance):
        raise StiffnessError(f"max_distance must be > 0 [m] (math.inf for no clamp), got {max_distance}")
    head_V = _as_points(head_V, "head_V", min_count=3)
    head_F = _as_faces(head_F, len(head_V), "head_F")
    skull_V = _as_points(skull_V, "skull_V", min_count=3)
    skull_F = _as_faces(skull_F, len(skull_V), "skull_F")
    size_head = float(np.linalg.norm(head_V.max(0) - head_V.min(0)))
    size_skull = float(np.linalg.norm(skull_V.max(0) - skull_V.min(0)))
    if not (_SIZE_RATIO[0] * size_head <= size_skull <= _SIZE_RATIO[1] * size_head):
        raise MeshError(
            f"the skull's bounding box diagonal is {size_skull:.6g} and the skin's {size_head:.6g}: a skull lies "
            f"inside its skin, so the ratio should lie in [{_SIZE_RATIO[0]}, {_SIZE_RATIO[1]}], not "
            f"{size_skull / max(size_head, 1e-300):.3g}. Give both meshes in metres (e.g. divide millimetres by 1000)"
        )

    from ..kernels.ssd import distance_range, skin_skull_distance, ssd_vertex_stiffness

    device = wp.get_device(device)
    n = len(head_V)
    both = np.concatenate([head_V, skull_V]).astype(np.float64)
    query_max = float(10.0 * np.linalg.norm(both.max(0) - both.min(0)) + 1.0)
    clamp = float(min(max_distance, 1.0e30))

    skull_mesh = wp.Mesh(
        points=wp.array(skull_V, dtype=wp.vec3, device=device),
        indices=wp.array(skull_F.ravel(), dtype=wp.int32, device=device),
    )
    points = wp.array(head_V, dtype=wp.vec3, device=device)
    distance = wp.empty(n, dtype=float, device=device)
    wp.launch(skin_skull_distance, dim=n, inputs=[skull_mesh.id, query_max, points], outputs=[distance], device=device)

    rng = wp.array(np.array([np.inf, -np.inf], np.float32), dtype=float, device=device)
    wp.launch(distance_range, dim=n, inputs=[clamp, distance], outputs=[rng], device=device)
    lo, hi = (float(x) for x in rng.numpy())
    if not hi - lo > _MIN_DISTANCE_SPAN:
        raise StiffnessError(
            f"the clamped skull distances of the {n} skin vertices span only [{lo:.9g}, {hi:.9g}] m "
            f"(max_distance={max_distance} m): Eq. 16 would normalise round-off. Check that both meshes are "
            "in metres, that the skull lies beneath the skin and that max_distance exceeds the smallest distance"
        )
    stiffness = wp.empty(n, dtype=float, device=device)
    wp.launch(ssd_vertex_stiffness, dim=n, inputs=[clamp, float(exponent), distance, rng], outputs=[stiffness], device=device)
    return StiffnessMap.from_vertex_stiffness(
        stiffness.numpy(),
        head_F,
        exponent=float(exponent),
        distance=distance.numpy(),
        max_distance=float(max_distance),
        device=device,
    )


def uniform_stiffness(head_F, vertex_count: int, *, value: float = 1.0, device=None) -> StiffnessMap:
    """The uniform-stiffness baseline of the paper's Fig. 6 ablation: s = ``value`` everywhere.

    Args:
        head_F: head triangles, int [face_count, 3].
        vertex_count: number of head vertices.
        value: the stiffness of every vertex, edge and bend, in [0, 1].
        device: Warp device for the edge / bend means.
    """
    if not (0.0 <= value <= 1.0):
        raise StiffnessError(f"uniform stiffness value must lie in [0, 1], got {value}")
    s = np.full(int(vertex_count), value, np.float32)
    return StiffnessMap.from_vertex_stiffness(s, head_F, exponent=0.0, device=device)
