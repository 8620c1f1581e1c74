"""Transfer of a stiffness map to another head mesh (paper Sec. 4.2): similarity alignment, then nearest neighbours.

The paper transfers its map from the Achenbach et al. skin to FLAME. :func:`align_similarity`
aligns the source head onto the target by a similarity (Umeyama's fit, :func:`fit_similarity`,
to corresponding landmarks, or scaled ICP without them); :func:`transfer_stiffness` then gives
each target vertex the stiffness of its nearest aligned source vertex, or the barycentric
interpolation at the closest point of the aligned source surface (Warp kernel
``interpolate_at_closest`` of ``decafsim.kernels.ssd``). :func:`transfer_default_stiffness` does
both for decafsim's own head: its SSD map carried onto a user's mesh (a FLAME template, another
topology), as a :class:`~decafsim.stiffness.StiffnessMap` of that mesh. Import these from
``decafsim.stiffness``.
"""

import numpy as np
import warp as wp

from ..errors import MeshError, ShapeError
from .map import _as_faces, _as_points, _as_scalar, _first

__all__ = ["fit_similarity", "align_similarity", "transfer_stiffness", "transfer_default_stiffness"]


def fit_similarity(source_points, target_points):
    """Least-squares similarity (Umeyama 1991): ``target ~= scale * source @ R.T + t``.

    Args:
        source_points, target_points: corresponding points [m], shape [k, 3], k >= 3, not collinear.

    Returns:
        (scale, R [3, 3] proper rotation, t [3]) as float64.
    """
    X = np.asarray(source_points, np.float64)
    Y = np.asarray(target_points, np.float64)
    mx, my = X.mean(0), Y.mean(0)
    Xc, Yc = X - mx, Y - my
    var_x = (Xc**2).sum() / len(X)
    cov = Yc.T @ Xc / len(X)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1.0
    R = U @ D @ Vt
    if var_x <= 0.0 or S[1] <= 1e-12 * max(S[0], 1e-300):
        raise MeshError(f"cannot fit a similarity to {len(X)} coincident or collinear points; give 3+ spread landmarks")
    scale = float(np.trace(np.diag(S) @ D) / var_x)
    t = my - scale * R @ mx
    return scale, R, t


def _landmark_points(V, landmarks, name):
    lm = np.asarray(landmarks)
    if lm.ndim == 1 and np.issubdtype(lm.dtype, np.integer):
        bad = np.flatnonzero((lm < 0) | (lm >= len(V)))
        if bad.size:
            raise MeshError(f"{name} indices {lm[bad[:5]].tolist()} (at positions {_first(bad)}) are outside [0, {len(V)})")
        return V[lm].astype(np.float64)
    return _as_points(lm, name, min_count=3).astype(np.float64)


def align_similarity(source_V, target_V, *, source_landmarks=None, target_landmarks=None, iterations: int = 60, refine: bool | None = None):
    """Similarity aligning ``source_V`` onto ``target_V``: ``target ~= scale * source @ R.T + t``.

    With landmarks (vertex indices [k] or points [k, 3] [m], k >= 3, in corresponding order)
    the transform is Umeyama's fit to them. Without, it is scaled ICP started from five
    guesses (identity and the four proper principal-axes alignments, each with matched
    centroids and RMS radii) on a subsample of each set, refining the one with the lowest RMS
    on all points. Each ICP step fits
    a similarity to symmetric closest-point pairs (source->target and target->source), which
    keeps the scale from collapsing or growing; a last pass pairs each point of the sparser
    set with its closest point of the denser set, which removes the symmetric pass's bias of
    about half an edge length when both meshes sample one surface.

    Args:
        source_V: [m], shape [n, 3]. target_V: [m], shape [m, 3].
        iterations: ICP iterations at most.
        refine: run ICP after the landmark fit (default: only when no landmarks are given).

    Returns:
        ``((scale, R [3, 3], t [3]), rms)``: the similarity (pass it on as
        ``transfer_stiffness(..., similarity=...)``) and the final RMS distance [m] from the
        aligned source vertices to their closest target vertices.
    """
    src = _as_points(source_V, "source_V", min_count=3).astype(np.float64)
    tgt = _as_points(target_V, "target_V", min_count=3).astype(np.float64)
    cs, ct = src.mean(0), tgt.mean(0)
    radius_s = np.sqrt(((src - cs) ** 2).sum(1).mean())
    radius_t = np.sqrt(((tgt - ct) ** 2).sum(1).mean())
    if radius_s <= 0 or radius_t <= 0:
        raise MeshError("source_V or target_V has all points coincident; nothing to align")
    full = _IcpSets(src, tgt, tol=1e-7 * radius_t)

    if (source_landmarks is None) != (target_landmarks is None):
        raise MeshError("give both source_landmarks and target_landmarks, or neither")
    if source_landmarks is not None:
        ls = _landmark_points(src, source_landmarks, "source_landmarks")
        lt = _landmark_points(tgt, target_landmarks, "target_landmarks")
        if len(ls) != len(lt) or len(ls) < 3:
            raise MeshError(f"landmarks must correspond one to one, at least 3: got {len(ls)} source and {len(lt)} target")
        s, R, t = fit_similarity(ls, lt)
        if refine:
            s, R, t = full.icp(s, R, t, iterations)
        return (s, R, t), full.rms(s, R, t)

    # five starts on at most _ICP_COARSE_POINTS points of each set, the best refined on all points
    coarse = _IcpSets(src[:: max(1, len(src) // _ICP_COARSE_POINTS)], tgt[:: max(1, len(tgt) // _ICP_COARSE_POINTS)],
                      tol=1e-6 * radius_t)
    s0 = radius_t / radius_s
    _, Us = np.linalg.eigh(np.cov((src - cs).T))
    _, Ut = np.linalg.eigh(np.cov((tgt - ct).T))
    guesses = [np.eye(3)]
    for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        Rg = Ut @ np.diag([sx, sy, 1.0]) @ Us.T
        if np.linalg.det(Rg) < 0:
            Rg = Ut @ np.diag([sx, sy, -1.0]) @ Us.T
        guesses.append(Rg)
    best = None
    for R0 in guesses:
        s, R, t = coarse.icp(s0, R0, ct - s0 * R0 @ cs, iterations)
        err = coarse.rms(s, R, t)
        if best is None or err < best[3]:
            best = (s, R, t, err)
    s, R, t = full.icp(*best[:3], iterations)
    return (s, R, t), full.rms(s, R, t)


_ICP_COARSE_POINTS = 800
"""Points per set for choosing among the ICP starts (the winner is refined on every point)."""


class _IcpSets:
    """Scaled ICP of a source point set onto a target point set (see :func:`align_similarity`)."""

    def __init__(self, src, tgt, *, tol):
        self.src, self.tgt, self.tol = src, tgt, tol
        self.cKDTree = _ckdtree()
        self.tree_t = self.cKDTree(tgt)

    def rms(self, s, R, t):
        d, _ = self.tree_t.query(self.src @ R.T * s + t)
        return float(np.sqrt(np.mean(d**2)))

    def _pass(self, s, R, t, iterations, symmetric):
        src, tgt = self.src, self.tgt
        prev = np.inf
        for _ in range(iterations):
            P = src @ R.T * s + t
            if symmetric or len(src) <= len(tgt):
                _, i_t = self.tree_t.query(P)
                pairs_s, pairs_t = src, tgt[i_t]
            if symmetric or len(src) > len(tgt):
                _, i_s = self.cKDTree(P).query(tgt)
                if symmetric:
                    pairs_s, pairs_t = np.concatenate([pairs_s, src[i_s]]), np.concatenate([pairs_t, tgt])
                else:
                    pairs_s, pairs_t = src[i_s], tgt
            s, R, t = fit_similarity(pairs_s, pairs_t)
            cur = self.rms(s, R, t)
            if prev - cur < self.tol:
                break
            prev = cur
        return s, R, t

    def icp(self, s, R, t, iterations):
        # symmetric pairs converge without scale drift; a one-sided pass from the sparser to the
        # denser point set then removes their half-edge-length bias (sparse points lie on the
        # dense surface when the two meshes sample one shape)
        s, R, t = self._pass(s, R, t, iterations, True)
        return self._pass(s, R, t, iterations, False)


def _ckdtree():
    from .._optional import require

    return require("scipy.spatial").cKDTree


def transfer_stiffness(
    source_V,
    source_stiffness,
    target_V,
    *,
    source_F=None,
    source_landmarks=None,
    target_landmarks=None,
    similarity=None,
    device=None,
) -> np.ndarray:
    """Carry a per-vertex stiffness map to another head mesh, as the paper does (Sec. 4.2).

    The source is aligned onto the target by a similarity (:func:`align_similarity`: Umeyama on
    landmarks when given, else scaled ICP). Then, as in the paper, each target vertex takes the
    stiffness of its nearest aligned source vertex (scipy ``cKDTree``); with ``source_F`` it
    instead takes the barycentric interpolation of the source map at the closest point of the
    aligned source surface (Warp kernel ``interpolate_at_closest``), which removes the
    staircase of nearest-vertex transfer onto a finer mesh. Rebuild edge / bend values with
    :meth:`~decafsim.stiffness.StiffnessMap.from_vertex_stiffness`.

    Args:
        source_V: source vertices [m], shape [n, 3].
        source_stiffness: per-vertex stiffness of the source, shape [n].
        target_V: target vertices [m], shape [m, 3].
        source_F: source triangles, int [face_count, 3]; None: nearest-vertex transfer.
        source_landmarks, target_landmarks: corresponding landmarks, vertex indices [k] or points
            [k, 3] [m], k >= 3; both or neither.
        similarity: a known ``(scale, R [3, 3], t [3])`` with ``target ~= scale * source @ R.T + t``
            (e.g. the first result of :func:`align_similarity`, to transfer several maps
            with one alignment); skips the alignment.
        device: Warp device of the interpolation (only with ``source_F``).

    Returns:
        float32 [m], the stiffness of every target vertex.

    Raises:
        ShapeError, MeshError: malformed meshes or landmarks (with indices).
        StiffnessError: ``source_stiffness`` does not have one finite value per source vertex.
    """
    src = _as_points(source_V, "source_V", min_count=3)
    s = _as_scalar(source_stiffness, len(src), "source_stiffness")
    tgt = _as_points(target_V, "target_V", min_count=1)
    if source_F is not None:
        source_F = _as_faces(source_F, len(src), "source_F")
    if len(tgt) < 3 and source_landmarks is None and similarity is None:
        raise MeshError(f"target_V has {len(tgt)} points; ICP alignment needs at least 3 (or give landmarks)")
    if similarity is None:
        (scale, R, t), _ = align_similarity(src, tgt, source_landmarks=source_landmarks, target_landmarks=target_landmarks)
    else:
        scale, R, t = similarity
        scale, R, t = float(scale), np.asarray(R, np.float64), np.asarray(t, np.float64)
        if R.shape != (3, 3) or t.shape != (3,) or not (np.isfinite(scale) and scale > 0):
            raise ShapeError(f"similarity must be (scale > 0, R [3, 3], t [3]), got scale {scale}, R {R.shape}, t {t.shape}")
    aligned = src.astype(np.float64) @ R.T * scale + t
    if source_F is None:
        _, nearest = _ckdtree()(aligned).query(tgt.astype(np.float64))
        return s[nearest].astype(np.float32)

    from ..kernels.ssd import interpolate_at_closest

    device = wp.get_device(device)
    both = np.concatenate([aligned, tgt])
    query_max = float(10.0 * np.linalg.norm(both.max(0) - both.min(0)) + 1.0)
    indices = wp.array(source_F.ravel(), dtype=wp.int32, device=device)
    mesh = wp.Mesh(points=wp.array(aligned.astype(np.float32), dtype=wp.vec3, device=device), indices=indices)
    values = wp.empty(len(tgt), dtype=float, device=device)
    gap = wp.empty(len(tgt), dtype=float, device=device)
    wp.launch(
        interpolate_at_closest,
        dim=len(tgt),
        inputs=[mesh.id, indices, wp.array(s, dtype=float, device=device), query_max, wp.array(tgt, dtype=wp.vec3, device=device)],
        outputs=[values, gap],
        device=device,
    )
    return np.clip(values.numpy(), float(s.min()), float(s.max())).astype(np.float32)


def transfer_default_stiffness(target_V, target_F, *, target_landmarks=None, similarity=None, exponent: float = 4.0,
                               max_distance: float | None = None, device=None):
    """The SSD stiffness map of decafsim's default head carried onto another head mesh (paper Sec. 4.2).

    The default head's map is :func:`decafsim.stiffness.ssd_stiffness` of its skin and skull
    (``exponent``, ``max_distance``); the default skin is aligned onto ``target_V`` by
    :func:`align_similarity` (Umeyama on the iBUG-68 landmarks, refined by ICP, when
    ``target_landmarks`` are given; else scaled ICP) and each target vertex takes the barycentric
    interpolation of the map at the closest point of the aligned default surface
    (:func:`transfer_stiffness` with ``source_F``). The skin-skull distance is carried the same
    way and scaled by the similarity's scale. Use it when the target has no skull of its own
    (a FLAME template); with a skull, :func:`decafsim.stiffness.ssd_stiffness` of the target
    itself is the map.

    Args:
        target_V: target skin vertices [m], shape [n, 3] (FLAME frame: Y up, face along +Z).
        target_F: target triangles, int [face_count, 3].
        target_landmarks: the target's iBUG-68 landmarks, vertex indices [68] or points [68, 3] [m].
        similarity: a known ``(scale, R, t)`` taking the default skin onto the target; skips the alignment.
        exponent, max_distance: b of Eq. 15 and the distance clamp [m] of the default head's map.
        device: Warp device.

    Returns:
        :class:`~decafsim.stiffness.StiffnessMap` of the target mesh (``stiffness`` float32 [n],
        edge / bend means over ``target_F``, ``distance`` [m] [n] the carried skin-skull distance).

    Raises:
        ShapeError, MeshError: malformed target mesh or landmarks.
    """
    from ..assets import default_head
    from . import StiffnessMap, ssd_stiffness

    tgt = _as_points(target_V, "target_V", min_count=3)
    target_F = _as_faces(target_F, len(tgt), "target_F")
    head = default_head()
    source = ssd_stiffness(head.V, head.F, head.skull_V, head.skull_F, exponent=exponent, max_distance=max_distance,
                           device=device)
    if similarity is None:
        kwargs = {}
        if target_landmarks is not None:
            kwargs = {"source_landmarks": head.landmarks, "target_landmarks": target_landmarks, "refine": True}
        similarity, _ = align_similarity(head.V, tgt, **kwargs)
    values = transfer_stiffness(head.V, source.stiffness, tgt, source_F=head.F, similarity=similarity, device=device)
    distance = transfer_stiffness(head.V, source.distance, tgt, source_F=head.F, similarity=similarity, device=device)
    return StiffnessMap.from_vertex_stiffness(values, target_F, exponent=source.exponent,
                                              distance=distance * np.float32(similarity[0]),
                                              max_distance=source.max_distance, device=device)
