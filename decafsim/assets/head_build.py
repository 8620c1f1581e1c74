"""Construction of the embedded default head (deterministic; cached by :mod:`.head`).

Pipeline (millimetres inside, metres out):

1. Evaluate the sculpted skull SDF (:func:`~.head_features.skull_sdf`) on a 2 mm grid
   (:func:`sample_field`), extract it with Warp's marching cubes (``warp.geometry.IsoSurfaceMarchingCubes``),
   decimate with fast-simplification to :data:`SKULL_VERTEX_TARGET` vertices, then
   :func:`~.head_meshing.refine` against the marching-cubes surface: every edge within
   [:data:`~.head_meshing.EDGE_MIN_MM`, :data:`~.head_meshing.EDGE_MAX_MM`] and no needle or cap
   triangles (the decimation alone leaves edges of 1 um and angles of 0.01 deg, which ruin the
   XPBD conditioning). The meshing steps are :mod:`.head_meshing`.
2. Skin field = exact distance to that skull mesh (libigl, in a band) minus the tissue
   depth field ``t(x)``, smoothly united with the nose, lips, eyes, ears and the neck;
   extract, decimate to :data:`SKIN_VERTEX_TARGET` vertices and refine (about 5,000
   vertices). The nearest skin-to-skull distance therefore equals ``t`` up to meshing
   error (~0.5 mm).
3. Check: one closed, manifold, outward component, no degenerate faces
   (:func:`~.head_meshing.check_closed_manifold`).
4. Landmarks (iBUG-68), named points and region masks from ray casts and geometric rules
   (this module); the parametric model from smooth displacement fields (``head_features.shape_basis``,
   ``head_features.expression_basis``).

Measured on the built head (tests/test_head.py asserts with a margin): skin 4,980 vertices,
edges 1.52-21.2 mm, smallest angle 15.1 deg; skull 4,440 vertices, edges 1.53-14.2 mm,
smallest angle 16.9 deg.
"""

import numpy as np

from .._optional import require
from ..errors import MeshError
from . import head_features as hf
from .head_meshing import check_closed_manifold, decimate, mesh_field, refine

__all__ = ["BUILD_VERSION", "build_head_arrays"]

#: Bump when the construction changes in a way the source hash would not see.
BUILD_VERSION = "2"
#: Quadric-decimation targets; :func:`~.head_meshing.refine` then splits the long slivers on flat parts (neck,
#: scalp), which ends at about 5,000 skin and 4,500 skull vertices.
SKIN_VERTEX_TARGET = 4400
SKULL_VERTEX_TARGET = 4500
GRID_MM = 2.0
SKIN_BLUR_MM = 6.0


def _grid(lower, upper, h):
    axes = [np.arange(lo, hi + 0.5 * h, h) for lo, hi in zip(lower, upper)]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    P = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)
    return axes, P


def sample_field(fn, lower, upper, h, *, coarse=4, margin=10.0):
    """Evaluate the field ``fn(P [N, 3] mm) -> [N]`` on a grid, exactly only near its zero set.

    The field is first evaluated on a grid ``coarse`` times coarser and interpolated
    trilinearly; fine nodes whose interpolated value is within ``margin`` mm of zero are
    evaluated exactly (the fields are near-distance fields, so signs elsewhere are right).

    Returns:
        axes: three 1D coordinate arrays [mm]; field: float64 [nx * ny * nz] ("ij" order).
    """
    n = [int(np.ceil((hi - lo) / (h * coarse))) * coarse + 1 for lo, hi in zip(lower, upper)]
    axes = [lo + h * np.arange(k) for lo, k in zip(lower, n)]
    caxes = [a[::coarse] for a in axes]
    C = np.stack(np.meshgrid(*caxes, indexing="ij"), axis=-1).reshape(-1, 3)
    fc = fn(C).reshape([len(a) for a in caxes])
    # trilinear upsampling, axis by axis
    f = fc
    for ax in range(3):
        m = f.shape[ax]
        u = np.arange((m - 1) * coarse + 1) / coarse
        i0 = np.minimum(np.floor(u).astype(int), m - 2)
        w = (u - i0).reshape([-1 if k == ax else 1 for k in range(3)])
        f = np.take(f, i0, axis=ax) * (1.0 - w) + np.take(f, i0 + 1, axis=ax) * w
    f = f.ravel()
    near = np.flatnonzero(np.abs(f) < margin)
    idx = np.unravel_index(near, [len(a) for a in axes])
    P = np.stack([axes[k][idx[k]] for k in range(3)], axis=1)
    f[near] = fn(P)
    return axes, f


def build_skull(h=GRID_MM):
    axes, d = sample_field(hf.skull_sdf, (-80.0, -98.0, -112.0), (80.0, 124.0, 108.0), h)
    fine_V, fine_F = mesh_field(d, axes)
    V, F = decimate(fine_V, fine_F, SKULL_VERTEX_TARGET)
    return refine(V, F, fine_V, fine_F)


def offset_field(P, skull_V, skull_F):
    """Skull distance minus tissue depth [mm] at points ``P`` [N, 3] mm (negative inside the skin)."""
    igl = require("igl")
    dist = igl.signed_distance(np.ascontiguousarray(P, np.float64), skull_V, skull_F,
                               igl.SignedDistanceType.SIGNED_DISTANCE_TYPE_PSEUDONORMAL)[0]
    return dist - hf.tissue_depth_field(P)


def _soft(P):
    return hf.smin(hf.smin(hf.nose_sdf(P), hf.lips_sdf(P), 2.0), hf.soft_parts_sdf(P)[0], 2.0)


def build_skin(skull_V, skull_F, h=GRID_MM):
    """Skin mesh [mm] around the skull mesh: blurred bone offset united with the soft parts."""
    lower, upper = (-92.0, -170.0, -118.0), (92.0, 136.0, 128.0)
    axes, off = sample_field(lambda P: offset_field(P, skull_V, skull_F), lower, upper, h)
    shape = [len(a) for a in axes]
    # fill the concave creases of the offset surface (where different bones are nearest):
    # the union with a blurred copy fills creases and keeps convex ridges (nasal bones)
    ndimage = require("scipy.ndimage")
    blurred = ndimage.gaussian_filter(off.reshape(shape), SKIN_BLUR_MM / h, mode="nearest").ravel()
    off = hf.smin(off, blurred, 1.0)
    _, soft = sample_field(_soft, lower, upper, h)
    _, neck = sample_field(lambda P: hf.soft_parts_sdf(P)[1], lower, upper, h)
    _, slits = sample_field(hf.eye_slits_sdf, lower, upper, h)
    f = hf.smin(off, soft, 3.0)
    f = hf.smin(f, neck, 14.0)
    f = hf.smax(f, -slits, 1.0)
    fine_V, fine_F = mesh_field(f, axes)
    V, F = decimate(fine_V, fine_F, SKIN_VERTEX_TARGET)
    return refine(V, F, fine_V, fine_F)


# ----------------------------------------------------------------------------- annotation


def ray_exit(V, F, origin, direction):
    """First hit [mm] of the ray ``origin + s * direction`` (s > 0) with the mesh, or None."""
    o = np.asarray(origin, np.float64)
    d = np.asarray(direction, np.float64)
    d = d / np.linalg.norm(d)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    e1, e2 = b - a, c - a
    h = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, h)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = o - a
    u = inv * np.einsum("ij,ij->i", s, h)
    q = np.cross(s, e1)
    v = inv * (q @ d)
    t = inv * np.einsum("ij,ij->i", e2, q)
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-9)
    if not hit.any():
        return None
    return o + t[hit].min() * d


def _nearest_free(V, point, used):
    order = np.argsort(np.linalg.norm(V - point, axis=1))
    for i in order:
        if int(i) not in used:
            used.add(int(i))
            return int(i)
    raise MeshError("no free vertex left for a landmark")


def _face_ray(V, F, x, y):
    return ray_exit(V, F, (x, y, 20.0), (0.0, 0.0, 1.0))


def _landmark_points(V, F):
    """Approximate iBUG-68 positions [mm] on the skin (subject's right = -X first)."""
    pts = []
    # 0-16 jaw contour: from the right (-X) temple-level cheek, round the chin, to the left
    for phi in np.radians(np.linspace(-84.0, 84.0, 17)):
        o = (0.0, -25.0 + 22.0 * np.sin(phi) ** 2, 45.0)
        dvec = (np.sin(phi), -np.cos(phi), 0.25 + 0.45 * np.cos(phi) ** 2)
        pts.append(ray_exit(V, F, o, dvec))
    brow_x = (48.0, 38.0, 28.0, 18.0, 9.0)
    brow_y = (32.0, 37.0, 39.0, 38.0, 35.0)
    pts += [_face_ray(V, F, -x, y) for x, y in zip(brow_x, brow_y)]              # 17-21
    pts += [_face_ray(V, F, x, y) for x, y in zip(brow_x[::-1], brow_y[::-1])]    # 22-26
    pts += [_face_ray(V, F, 0.0, y) for y in (24.0, 12.0, 0.0)]                   # 27-29
    front = V[np.abs(V[:, 0]) < 3.0]
    pts.append(front[np.argmax(front[:, 2])])                                      # 30 tip
    pts += [_face_ray(V, F, x, y) for x, y in ((-13.0, -20.0), (-6.5, -22.0), (0.0, -23.0),
                                                (6.5, -22.0), (13.0, -20.0))]     # 31-35
    eye = ((-45.0, 14.0), (-37.0, 19.0), (-27.0, 19.0), (-19.0, 14.0), (-27.0, 10.0), (-37.0, 10.0))
    pts += [_face_ray(V, F, x, y) for x, y in eye]                                 # 36-41
    eye_l = ((19.0, 14.0), (27.0, 19.0), (37.0, 19.0), (45.0, 14.0), (37.0, 10.0), (27.0, 10.0))
    pts += [_face_ray(V, F, x, y) for x, y in eye_l]                               # 42-47
    outer = ((-25.0, -44.0), (-16.0, -40.0), (-7.0, -38.0), (0.0, -38.5), (7.0, -38.0), (16.0, -40.0),
             (25.0, -44.0), (16.0, -50.5), (7.0, -53.0), (0.0, -53.5), (-7.0, -53.0), (-16.0, -50.5))
    pts += [_face_ray(V, F, x, y) for x, y in outer]                               # 48-59
    inner = ((-20.0, -44.0), (-8.0, -42.5), (0.0, -42.5), (8.0, -42.5), (20.0, -44.0),
             (8.0, -46.0), (0.0, -46.0), (-8.0, -46.0))
    pts += [_face_ray(V, F, x, y) for x, y in inner]                               # 60-67
    for i, p in enumerate(pts):
        if p is None:
            raise MeshError(f"landmark {i}: its ray missed the skin; the sculpt changed, fix _landmark_points")
    return np.array(pts)


def landmarks_ibug68(V, F):
    """Skin vertex indices int32 [68] in iBUG-68 order (unique; nearest free vertex)."""
    used = set()
    return np.array([_nearest_free(V, p, used) for p in _landmark_points(V, F)], np.int32)


def named_points(V, F):
    """Named skin points (name -> vertex index) found along the bone points' outward rays."""
    out = {}
    for name, (bone, direction) in hf.NAMED_BONE_POINTS.items():
        for side, sx in (("", 1.0), ("right", -1.0)):
            if side and not name.startswith("left_"):
                continue
            b = np.array(bone) * (sx, 1.0, 1.0)
            dvec = np.array(direction) * (sx, 1.0, 1.0)
            hit = ray_exit(V, F, b, dvec)
            if hit is None:
                raise MeshError(f"named point {name}: ray from the bone point {tuple(b)} mm missed the skin")
            key = name if not side else name.replace("left_", "right_")
            out[key] = int(np.argmin(np.linalg.norm(V - hit, axis=1)))
    front = np.flatnonzero(np.abs(V[:, 0]) < 3.0)
    out["nose_tip"] = int(front[np.argmax(V[front, 2])])
    hit = ray_exit(V, F, (0.0, -14.0, 90.0), (0.0, -1.0, 1.0))  # bisector of the nose-lip angle
    out["subnasale"] = int(np.argmin(np.linalg.norm(V - hit, axis=1)))
    order = ("forehead", "glabella", "nasion", "rhinion", "nose_tip", "subnasale", "mid_philtrum",
             "pogonion", "menton", "left_cheek", "right_cheek", "left_gonion", "right_gonion")
    return {k: out[k] for k in order}


def regions(V):
    """Vertex masks bool [vertex_count] per named region (coordinates in mm)."""
    x, y, z = V[:, 0], V[:, 1], V[:, 2]
    ax = np.abs(x)
    nose = (hf.nose_sdf(V) < 2.5) | ((ax < 13.0) & (y < 22.0) & (y > -26.0) & (z > 92.0))
    lips = (hf.lips_sdf(V) < 2.5) & (ax < 27.0) & (z > 80.0)
    neck = hf.neckness(V) >= 0.5
    forehead = (y > 42.0) & (y < 100.0) & (z > 40.0) & (ax < 55.0)
    cheek = (ax > 22.0) & (y > -60.0) & (y < 2.0) & (z > 20.0) & ~nose & ~lips & ~neck
    chin = (y < -56.0) & (ax < 26.0) & (z > 50.0) & ~lips & ~neck
    jaw = (y < -40.0) & (z > -15.0) & ~neck & ~lips & ((ax > 26.0) | (y < -56.0))
    return {
        "forehead": forehead,
        "nose": nose,
        "left_cheek": cheek & (x > 0),
        "right_cheek": cheek & (x < 0),
        "chin": chin,
        "lips": lips,
        "jaw": jaw,
        "neck": neck,
    }


# ----------------------------------------------------------------------------- everything


def build_head_arrays():
    """Build the default head; returns a dict of plain NumPy arrays (metres, float32 / int32)."""
    skull_V, skull_F = build_skull()
    check_closed_manifold(skull_V, skull_F, "default head skull")
    V, F = build_skin(skull_V, skull_F)
    check_closed_manifold(V, F, "default head skin")
    lm = landmarks_ibug68(V, F)
    named = named_points(V, F)
    reg = regions(V)
    N = hf.vertex_normals(V, F)
    wj = hf.jaw_weights(V)
    mm = 1e-3
    out = {
        "V": (V * mm).astype(np.float32),
        "F": F.astype(np.int32),
        "skull_V": (skull_V * mm).astype(np.float32),
        "skull_F": skull_F.astype(np.int32),
        "landmarks": lm,
        "named_names": np.array(list(named.keys())),
        "named_index": np.array(list(named.values()), np.int32),
        "region_names": np.array(list(reg.keys())),
        "region_masks": np.stack(list(reg.values()), axis=0),
        "shapedirs": (hf.shape_basis(V, N) * mm).astype(np.float32),
        "exprdirs": (hf.expression_basis(V, N) * mm).astype(np.float32),
        "joints": (np.array([hf.ROOT_JOINT_MM, hf.JAW_JOINT_MM]) * mm).astype(np.float32),
        "parents": np.array([-1, 0], np.int32),
        "weights": np.stack([1.0 - wj, wj], axis=1).astype(np.float32),
        "shape_names": np.array(hf.SHAPE_NAMES),
        "expression_names": np.array(hf.EXPRESSION_NAMES),
    }
    return out
