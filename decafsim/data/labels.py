"""Per-frame labels of synthetic hand-face data: projection, visibility, boxes, crops, contacts.

Paper Secs. 3.1-3.2 and 4: the networks take 224x224 face and hand crops around the bounding
boxes, and learn per-vertex face displacements and face/hand contact labels; the fitting uses
68 face landmarks and 21 hand keypoints in the image.

Conventions:
- Camera: :class:`decafsim.sim.recording.Camera` (OpenCV: x right, y down, z forward; ``K`` 3x3 [px],
  ``world_to_camera`` 4x4). Integer pixel coordinates are pixel centres; a point is *in the image*
  when its nearest pixel exists: -0.5 <= u < W - 0.5 and -0.5 <= v < H - 0.5, and z > 0.
- Visibility of a keypoint: in the image and not occluded, i.e. the rendered depth at its nearest
  pixel is background (0) or ``z <= depth + tolerance``. The tolerance absorbs the distance from
  a keypoint to the visible surface (hand joints lie ~1 cm inside the skin).
- Boxes: [x1, y1, x2, y2] px from the projected vertices in front of the camera, clipped to
  [0, W - 1] x [0, H - 1]; [-1, -1, -1, -1] when that box misses the image (Decaf's "no detection").
- Crop box: a square [x1, y1, x2, y2] around a box; the crop image of ``size`` px covers it edge to
  edge: crop coordinate c = (u - x1) * size / (x2 - x1) - 0.5 (and the same for v), see
  :func:`to_crop` / :func:`from_crop`; :func:`crop_camera` renders exactly that view.
- Contact (paper Sec. 3.2's labels c_f, c_h): a head vertex is in contact when its signed distance
  to the hand surface is <= ``contact_threshold`` (5 mm), a hand vertex when its signed distance to
  the deformed head surface is; distances are negative inside, signs from the generalised winding
  number (``wp.mesh_query_point_sign_winding_number``, robust on the open neck of the head), and
  +inf beyond ``search_radius`` (5 cm, DICE's leak-suppression depth) so deeper points are not
  labelled.
- Displacement: deformed minus undeformed head [m] in the canonical head frame,
  ``R_head^T (v_deformed - v_rest)`` (Decaf's ``deforms.npy`` stores the opposite sign).
"""

import numpy as np
import warp as wp

from ..errors import SceneError, ShapeError
from ..sim.recording import Camera

__all__ = [
    "to_camera",
    "project",
    "in_image",
    "visibility",
    "bounding_box",
    "square_crop_box",
    "to_crop",
    "from_crop",
    "crop_camera",
    "crop_image",
    "mesh_signed_distance",
    "canonical_displacement",
    "FrameLabeller",
]

NO_BOX = np.array([-1.0, -1.0, -1.0, -1.0], np.float32)


def _camera_columns(points, camera: Camera, where: str):
    """The camera-frame x, y, z [m] of world points [..., 3], each float64 [...] (per coordinate: a 3 x 3 product
    over the long axis of [N, 3] is several times slower)."""
    P = np.asarray(points, np.float64)
    if P.shape[-1] != 3:
        raise ShapeError(f"{where}: points have shape {P.shape}, expected [..., 3]")
    E = np.asarray(camera.world_to_camera, np.float64)
    x, y, z = P[..., 0], P[..., 1], P[..., 2]
    return [x * E[i, 0] + y * E[i, 1] + z * E[i, 2] + E[i, 3] for i in range(3)]


def to_camera(points, camera: Camera) -> np.ndarray:
    """World points [m], [..., 3] -> camera-frame points [m], float64 [..., 3]."""
    return np.stack(_camera_columns(points, camera, "to_camera"), axis=-1)


def project(points, camera: Camera):
    """Pinhole projection ``K [R | t] X``.

    Args:
        points: world points [m], [..., 3].
    Returns:
        (uv, z): pixel coordinates float64 [..., 2] (NaN where z <= 0) and camera depth z [m] [...].
    """
    x, y, z = _camera_columns(points, camera, "project")
    K = np.asarray(camera.K, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([(x * K[i, 0] + y * K[i, 1] + z * K[i, 2]) / z for i in range(2)], axis=-1)
    uv[z <= 0] = np.nan
    return uv, z


def in_image(uv, z, *, width: int, height: int) -> np.ndarray:
    """True where a projected point lies in front of the camera and on a pixel, bool [...]."""
    uv = np.asarray(uv, np.float64)
    with np.errstate(invalid="ignore"):
        return (np.asarray(z) > 0) & (uv[..., 0] >= -0.5) & (uv[..., 0] < width - 0.5) & (uv[..., 1] >= -0.5) & (uv[..., 1] < height - 0.5)


def visibility(uv, z, depth, *, tolerance: float) -> np.ndarray:
    """Keypoints that are in the image and not occluded, bool [K].

    Args:
        uv: pixel coordinates [K, 2]; z: camera depths [m] [K].
        depth: rendered depth [m], float [H, W], 0 = background.
        tolerance: how far behind the rendered surface [m] a point still counts as visible.
    """
    uv = np.asarray(uv, np.float64)
    return _visible(uv.reshape((1,) + uv.shape), np.asarray(z).reshape((1,) + np.shape(z)), np.asarray(depth)[None],
                    tolerance=tolerance)[0]


def _visible(uv, z, depth, *, tolerance):
    """:func:`visibility` of T frames: uv [T, K, 2], z [T, K], depth [T, H, W] -> bool [T, K]."""
    H, W = depth.shape[1:]
    ok = in_image(uv, z, width=W, height=H)
    out = np.zeros(ok.shape, bool)
    t, k = np.nonzero(ok.reshape(len(ok), -1))
    if len(t):
        uvf = uv.reshape(len(uv), -1, 2)[t, k]
        i = np.clip(np.floor(uvf[:, 0] + 0.5).astype(int), 0, W - 1)
        j = np.clip(np.floor(uvf[:, 1] + 0.5).astype(int), 0, H - 1)
        d = depth[t, j, i]
        zf = np.asarray(z, np.float64).reshape(len(uv), -1)[t, k]
        out.reshape(len(out), -1)[t, k] = (d <= 0) | (zf <= d + tolerance)
    return out


def bounding_box(uv, z, *, width: int, height: int) -> np.ndarray:
    """[x1, y1, x2, y2] px of the points in front of the camera, clipped to the image, float32 [4].

    Returns [-1, -1, -1, -1] when their box does not overlap the image (or all are behind the camera).
    """
    return _boxes(np.asarray(uv, np.float64).reshape(1, -1, 2), np.asarray(z).reshape(1, -1), width=width, height=height)[0]


def _boxes(uv, z, *, width, height):
    """:func:`bounding_box` of T frames: uv [T, N, 2], z [T, N] -> float32 [T, 4] (min / max are exact in any order)."""
    front = z > 0
    lim = np.array([width - 1, height - 1], np.float64)
    every = bool(front.all())  # per coordinate: a reduction over the middle axis of [T, N, 2] is ~10x slower
    lo = np.stack([(c if every else np.where(front, c, np.inf)).min(axis=1) for c in (uv[..., 0], uv[..., 1])], axis=1)
    hi = np.stack([(c if every else np.where(front, c, -np.inf)).max(axis=1) for c in (uv[..., 0], uv[..., 1])], axis=1)
    none = ~front.any(axis=1) | (hi < 0.0).any(axis=1) | (lo > lim).any(axis=1)
    out = np.concatenate([np.clip(lo, 0.0, lim), np.clip(hi, 0.0, lim)], axis=1).astype(np.float32)
    out[none] = NO_BOX
    return out


def square_crop_box(box, *, margin: float = 0.2, min_side: float = 8.0) -> np.ndarray:
    """Square crop box [x1, y1, x2, y2] px centred on ``box``; side = longer side * (1 + 2 margin).

    ``margin`` is the fraction of the longer box side added on every side; the crop may reach past
    the image (those pixels are filled). An invalid box ([-1]*4) gives [-1]*4.
    """
    b = np.asarray(box, np.float64)
    if b.shape != (4,):
        raise ShapeError(f"square_crop_box: box has shape {b.shape}, expected [4]")
    return _square_boxes(b[None], margin=margin, min_side=min_side)[0]


def _square_boxes(b, *, margin, min_side):
    """:func:`square_crop_box` of T boxes [T, 4] -> float32 [T, 4]."""
    b = np.asarray(b, np.float64)
    c = 0.5 * (b[:, :2] + b[:, 2:])
    side = np.maximum(np.maximum(b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]) * (1.0 + 2.0 * margin), float(min_side))
    half = (side / 2)[:, None]
    out = np.concatenate([c - half, c + half], axis=1).astype(np.float32)
    out[np.all(b == -1, axis=1)] = NO_BOX
    return out


def _crop_scale(box, size):
    b = np.asarray(box, np.float64)
    if b.shape != (4,) or not (b[2] > b[0] and b[3] > b[1]):
        raise ShapeError(f"crop box {b.tolist()} must be [x1, y1, x2, y2] with x2 > x1 and y2 > y1")
    return b, np.array([size / (b[2] - b[0]), size / (b[3] - b[1])])


def to_crop(uv, box, *, size: int = 224) -> np.ndarray:
    """Image pixel coordinates [..., 2] -> crop pixel coordinates [..., 2] (c = (u - x1) s - 0.5)."""
    b, s = _crop_scale(box, size)
    return (np.asarray(uv, np.float64) - b[:2]) * s - 0.5


def from_crop(uv_crop, box, *, size: int = 224) -> np.ndarray:
    """Crop pixel coordinates [..., 2] -> image pixel coordinates [..., 2]; inverse of :func:`to_crop`."""
    b, s = _crop_scale(box, size)
    return (np.asarray(uv_crop, np.float64) + 0.5) / s + b[:2]


def crop_camera(camera: Camera, box, *, size: int = 224) -> Camera:
    """The camera whose ``size`` x ``size`` image is exactly the crop ``box`` of ``camera``'s image."""
    b, s = _crop_scale(box, size)
    A = np.array([[s[0], 0.0, -s[0] * b[0] - 0.5], [0.0, s[1], -s[1] * b[1] - 0.5], [0.0, 0.0, 1.0]])
    return Camera(K=A @ np.asarray(camera.K, np.float64), world_to_camera=np.asarray(camera.world_to_camera, np.float64).copy(),
                  width=int(size), height=int(size))


def crop_image(image, box, *, size: int = 224, interpolation: str = "bilinear", fill=0, out=None) -> np.ndarray:
    """Resample the square ``box`` of ``image`` [H, W] or [H, W, C] to [size, size(, C)], same dtype.

    Crop pixel (row r, column c) shows image point ``from_crop((c, r))``. ``interpolation`` is
    "bilinear" (RGB) or "nearest" (masks, depth); pixels outside the image get ``fill``.
    An invalid box ([-1]*4) gives an image filled with ``fill``. ``out``: an array [size, size(, C)]
    of the image's dtype to write into (returned).
    """
    img = np.asarray(image)
    if img.ndim not in (2, 3):
        raise ShapeError(f"crop_image: image has shape {img.shape}, expected [H, W] or [H, W, C]")
    out_shape = (size, size) + img.shape[2:]
    if out is None:
        out = np.empty(out_shape, img.dtype)
    elif out.shape != out_shape or out.dtype != img.dtype:
        raise ShapeError(f"crop_image: out is {out.dtype} {list(out.shape)}, expected {img.dtype} {list(out_shape)}")
    if np.all(np.asarray(box) == -1):
        out[...] = fill
        return out
    H, W = img.shape[:2]
    grid = from_crop(np.stack([np.arange(size), np.arange(size)], axis=1), box, size=size)
    u, v = grid[:, 0], grid[:, 1]
    if interpolation == "nearest":
        i = np.floor(u + 0.5).astype(int)
        j = np.floor(v + 0.5).astype(int)
        out[...] = img[np.clip(j, 0, H - 1)][:, np.clip(i, 0, W - 1)]
        inside_v, inside_u = (j >= 0) & (j < H), (i >= 0) & (i < W)
    elif interpolation == "bilinear":
        i0 = np.floor(u).astype(np.intp)
        j0 = np.floor(v).astype(np.intp)
        C = img.shape[2:]
        fu = (u - i0).astype(np.float32)[None, :]
        fv = (v - j0).astype(np.float32)[:, None]
        if C:  # fu repeated per channel: a broadcast along the innermost axis is slow
            fu, fv = np.repeat(fu[..., None], C[0], axis=2), fv[..., None]
        ic0, ic1 = np.clip(i0, 0, W - 1), np.clip(i0 + 1, 0, W - 1)
        # horizontal pass once per source row the crop reads (a zoomed crop reads each row many times),
        # then the vertical pass: per crop pixel the same float32 operations as interpolating it alone
        rows, inverse = np.unique(np.concatenate([np.clip(j0, 0, H - 1), np.clip(j0 + 1, 0, H - 1)]), return_inverse=True)
        n = len(rows)
        src = np.empty((n, W) + C, np.float32)
        np.copyto(src, np.take(img, rows, axis=0, out=np.empty((n, W) + C, img.dtype), mode="clip"))
        a, across = np.empty((n, size) + C, np.float32), np.empty((n, size) + C, np.float32)
        if C:  # gather whole pixels: one C * 4-byte item per column
            item = np.dtype((np.void, 4 * C[0]))
            src, a_, b_ = (x.view(item).reshape(x.shape[:2]) for x in (src, a, across))
        else:
            a_, b_ = a, across
        np.take(src, ic0, axis=1, out=a_, mode="clip")  # mode "clip": indices are valid; "raise" would buffer out
        np.take(src, ic1, axis=1, out=b_, mode="clip")
        across -= a
        across *= fu
        across += a  # a + (b - a) * fu per source row
        top = np.take(across, inverse[:size], axis=0, out=np.empty(out_shape, np.float32), mode="clip")
        bottom = np.take(across, inverse[size:], axis=0, out=np.empty(out_shape, np.float32), mode="clip")
        bottom -= top
        bottom *= fv
        top += bottom
        if np.issubdtype(img.dtype, np.integer):
            info = np.iinfo(img.dtype)
            if info.min == 0:  # casting truncates: round half up
                top += 0.5
            else:
                np.floor(top + 0.5, out=top)
            np.clip(top, info.min, info.max, out=top)
        out[...] = top  # the same cast as astype
        inside_v = (v >= -0.5) & (v < H - 0.5)
        inside_u = (u >= -0.5) & (u < W - 0.5)
    else:
        raise SceneError(f"crop_image: interpolation {interpolation!r} is not 'bilinear' or 'nearest'")
    for axis, inside in ((0, inside_v), (1, inside_u)):  # u and v increase: the inside is one run of pixels
        if not inside.all():
            first, stop = (int(np.argmax(inside)), int(len(inside) - np.argmax(inside[::-1]))) if inside.any() else (0, 0)
            view = np.moveaxis(out, axis, 0)
            view[:first] = fill
            view[stop:] = fill
    return out


def mesh_signed_distance(points, vertices, faces, *, search_radius: float = 0.05, device=None) -> np.ndarray:
    """Signed distance [m] of points [N, 3] to the triangle mesh (vertices [V, 3], faces [F, 3]), float32 [N].

    Negative inside (winding number), +inf farther than ``search_radius`` [m]. Allocates; for
    per-frame use see :class:`FrameLabeller`, which reuses the renderer's refit meshes.
    """
    from ..kernels import raycast

    device = wp.get_device(device)
    P = wp.array(np.asarray(points, np.float32).reshape(-1, 3), dtype=wp.vec3, device=device)
    mesh = wp.Mesh(points=wp.array(np.asarray(vertices, np.float32), dtype=wp.vec3, device=device),
                   indices=wp.array(np.asarray(faces, np.int32).reshape(-1), dtype=wp.int32, device=device),
                   support_winding_number=True)
    out = wp.zeros((1, P.shape[0]), dtype=wp.float32, device=device)
    ids = wp.array(np.array([mesh.id], np.uint64), dtype=wp.uint64, device=device)
    wp.launch(raycast.signed_distance_to_mesh, dim=(1, P.shape[0]), inputs=[ids, float(search_radius), 2.0, 0.5,
              P.reshape((1, P.shape[0]))], outputs=[out], device=device)
    return out.numpy()[0]


def canonical_displacement(deformed, rest, rotation) -> np.ndarray:
    """Displacement in the canonical head frame [m], float32 [..., V, 3]: ``R^T (deformed - rest)``.

    Args:
        deformed, rest: head vertices in the world frame [m], [V, 3] (or T frames [T, V, 3]).
        rotation: the head's global rotation, axis-angle [3] (radians) or a matrix [3, 3]
            (T frames: [T, 3] or [T, 3, 3]).
    """
    from ..assets.head_model import axis_angle_to_matrix

    D = np.asarray(deformed, np.float64) - np.asarray(rest, np.float64)
    lead = D.shape[:-2]
    R = np.asarray(rotation, np.float64)
    R = axis_angle_to_matrix(R.reshape(lead + (3,))) if R.shape != lead + (3, 3) else R
    return (D @ R).astype(np.float32)  # T frames: one stacked matmul, per frame the same BLAS call


class FrameLabeller:
    """Renders frames of one head + hand scene and computes every per-frame label of the dataset.

    Owns a :class:`decafsim.render.Renderer` (head = mesh 0, segment 1; hand = mesh 1, segment 2)
    whose refit meshes also answer the contact queries; per frame it allocates only the numpy
    label arrays it returns. With ``frames`` > 1 it renders and queries up to that many frames
    per launch (one BVH per frame slot); reuse one labeller for many episodes (its camera, light
    and albedo are per call or :meth:`set_albedo`): the initial vertices fix the BVH topology
    that every frame refits, so a labeller built from the same vertices gives the same labels
    whatever it labelled before.

    Args:
        camera: camera of the full image.
        head_vertices, hand_vertices: initial vertices [m] (fix the vertex counts), [V, 3].
        head_faces, hand_faces: int [F, 3].
        face_landmark_indices: head vertex index of each of the 68 face landmarks, int [68];
            None means :meth:`label` gets ``face_landmarks`` positions.
        crop_size: side of the face and hand crops [px] (224, the networks' input).
        crop_margin: see :func:`square_crop_box`.
        crop_mode: "resample" (bilinear resampling of the full image, as a crop of a real photo; render
            the full image large enough, e.g. 512 px, for sharp crops) or "render" (ray-cast the crop
            camera: sharp at any zoom, costs two more renders per frame).
        contact_threshold: contact distance [m]; search_radius: deepest labelled point [m].
        face_tolerance, hand_tolerance: visibility depth tolerances [m] (hand joints sit inside the skin).
        head_albedo, hand_albedo, background_color, device: passed to the renderer.
        frames: frame slots of the renderer (frames per launch); the same labels for any value.
    """

    def __init__(self, camera: Camera, *, head_vertices, head_faces, hand_vertices, hand_faces,
                 face_landmark_indices=None, crop_size: int = 224, crop_margin: float = 0.2, crop_mode: str = "resample",
                 contact_threshold: float = 0.005, search_radius: float = 0.05, face_tolerance: float = 0.01,
                 hand_tolerance: float = 0.02, head_albedo=None, hand_albedo=None, background_color=(0.0, 0.0, 0.0),
                 device=None, frames: int = 1):
        from ..render import SEGMENT_FACE, SEGMENT_HAND, Renderer

        if crop_mode not in ("render", "resample"):
            raise SceneError(f"FrameLabeller: crop_mode {crop_mode!r} is not 'render' or 'resample'")
        self.renderer = Renderer(camera, vertices=[head_vertices, hand_vertices], faces=[head_faces, hand_faces],
                                 segment_ids=[SEGMENT_FACE, SEGMENT_HAND], albedo=[head_albedo, hand_albedo],
                                 background_color=background_color, device=device, support_winding_number=True,
                                 frames=frames)
        self.device = self.renderer.device
        nh, nk = (p.shape[1] for p in self.renderer.frame_points)
        self.head_vertex_count, self.hand_vertex_count = nh, nk
        if face_landmark_indices is not None:
            idx = np.asarray(face_landmark_indices)
            if idx.ndim != 1 or idx.min() < 0 or idx.max() >= nh:
                raise ShapeError(f"FrameLabeller: face_landmark_indices must be [K] indices in 0..{nh - 1}, got shape {idx.shape}")
            face_landmark_indices = idx.astype(np.int32)
        self.face_landmark_indices = face_landmark_indices
        self.camera = camera
        self.crop_size, self.crop_margin, self.crop_mode = int(crop_size), float(crop_margin), crop_mode
        self.contact_threshold, self.search_radius = float(contact_threshold), float(search_radius)
        self.face_tolerance, self.hand_tolerance = float(face_tolerance), float(hand_tolerance)
        self._pinned = {}  # (name, shape, dtype) -> pinned host buffer of the downloads (CUDA)

    def static_labels(self) -> dict:
        """Arrays shared by all frames: head_faces, hand_faces (and face_landmark_indices), int32."""
        out = {"head_faces": self.renderer.meshes[0].indices.numpy().reshape(-1, 3).copy(),
               "hand_faces": self.renderer.meshes[1].indices.numpy().reshape(-1, 3).copy()}
        if self.face_landmark_indices is not None:
            out["face_landmark_indices"] = self.face_landmark_indices.copy()
        return out

    def _to_host(self, arrays: dict) -> dict:
        """name -> numpy copy of each device array. CPU: the arrays themselves. CUDA: copies into pinned
        host buffers kept per name and shape (page-locked memory copies ~10x faster than the pageable
        memory of ``wp.array.numpy()``), one synchronisation, then host copies the caller owns."""
        if self.device.is_cpu:
            return {name: a.numpy() for name, a in arrays.items()}
        staged = {}
        for name, a in arrays.items():
            key = (name, tuple(a.shape), a.dtype)
            if key not in self._pinned:
                self._pinned = {k: v for k, v in self._pinned.items() if k[0] != name}  # drop the old size
                self._pinned[key] = wp.empty(a.shape, dtype=a.dtype, device="cpu", pinned=True)
            wp.copy(self._pinned[key], a)
            staged[name] = self._pinned[key]
        wp.synchronize_device(self.device)
        return {name: np.array(buf.numpy()) for name, buf in staged.items()}

    def set_albedo(self, head_albedo=None, hand_albedo=None) -> None:
        """Albedo of the head and the hand (as the constructor's), e.g. for the next episode."""
        self.renderer.set_albedo([head_albedo, hand_albedo])

    def _contacts(self, count, head_out, hand_out):
        """Signed distances [m] of frame slots 0 .. count-1 (head vertices to the hand, hand vertices to the
        head) into wp arrays [count, Vh], [count, Vk]: one launch each."""
        from ..kernels import raycast

        r = self.renderer
        head_pts, hand_pts = (r.frame_points[m][:count] for m in (0, 1))
        head_ids, hand_ids = (r.frame_mesh_ids[m, :count] for m in (0, 1))
        wp.launch(raycast.signed_distance_to_mesh, dim=head_pts.shape, inputs=[hand_ids, self.search_radius, 2.0, 0.5, head_pts],
                  outputs=[head_out], device=self.device)
        wp.launch(raycast.signed_distance_to_mesh, dim=hand_pts.shape, inputs=[head_ids, self.search_radius, 2.0, 0.5, hand_pts],
                  outputs=[hand_out], device=self.device)

    def label(self, *, head_vertices, head_rest, hand_vertices, hand_joints, head_rotation, face_landmarks=None,
              light=None, camera: Camera | None = None, params: dict | None = None):
        """Render one frame and label it.

        Args:
            head_vertices: deformed (simulated) head [m], [Vh, 3]; head_rest: undeformed head [m], [Vh, 3].
            hand_vertices: hand surface [m], [Vk, 3]; hand_joints: 21 hand joints [m], [21, 3].
            head_rotation: global head rotation, axis-angle [3] or a matrix [3, 3] (for the canonical displacement).
            face_landmarks: 68 landmark positions [m] [68, 3]; default the deformed head's
                ``face_landmark_indices`` vertices.
            light: :class:`decafsim.render.Light`; camera: this frame's camera (default the labeller's).
            params: head and hand parameters, ``{"head_shape": [k], "hand_pose": [45], ...}``; each name must
                start with ``head_`` or ``hand_`` and is stored as ``head_param_*`` / ``hand_param_*`` float32.

        Returns:
            (labels, images): dicts of numpy arrays of this frame, keys and shapes as in docs/dataset.md.
        """
        from ..assets.head_model import axis_angle_to_matrix

        R = np.asarray(head_rotation, np.float64)
        R = axis_angle_to_matrix(R.reshape(3)) if R.shape != (3, 3) else R
        one = lambda x: None if x is None else np.asarray(x)[None]  # noqa: E731
        labels, images = self.label_frames(
            head_vertices=one(head_vertices), head_rest=one(head_rest), hand_vertices=one(hand_vertices),
            hand_joints=one(hand_joints), head_rotation=R[None], face_landmarks=one(face_landmarks), light=light,
            camera=camera, params={k: one(v) for k, v in (params or {}).items()})
        return {k: v[0] for k, v in labels.items()}, {k: v[0] for k, v in images.items()}

    def label_frames(self, *, head_vertices, head_rest, hand_vertices, hand_joints, head_rotation, face_landmarks=None,
                     light=None, camera: Camera | None = None, params: dict | None = None):
        """:meth:`label` of T frames seen by one camera under one light: per frame the same arrays, stacked.

        Renders and queries contacts into [T, ...] device arrays, up to ``frames`` (the constructor's)
        frames per launch (on CUDA: one upload of the vertices, one pinned download per array and one
        host sync); projections, boxes, visibility and displacements are computed for all frames at
        once on the host, the resampled crops on the device (per frame bitwise equal to :meth:`label`).

        Args:
            head_vertices, head_rest: [T, Vh, 3] [m]; hand_vertices: [T, Vk, 3]; hand_joints: [T, 21, 3];
            head_rotation: [T, 3] axis-angle or [T, 3, 3]; face_landmarks: [T, 68, 3] or None;
            params: name -> [T, ...] (see :meth:`label`); light, camera: as in :meth:`label`.

        Returns:
            (labels, images): dicts of numpy arrays [T, ...], keys as in docs/dataset.md.

        Raises:
            ShapeError: arrays without the same leading frame count T >= 1 or with the wrong vertex counts.
            SceneError: no landmarks (see :meth:`label`), a parameter name without ``head_`` / ``hand_``.
        """
        from ..render import Light, RenderOutput, _as_vertices

        camera = self.camera if camera is None else camera
        light = Light() if light is None else light
        hv = np.array(head_vertices, np.float32)  # copies: the labels never alias the caller's arrays
        kv = np.array(hand_vertices, np.float32)
        rest = np.asarray(head_rest)
        kj = np.array(hand_joints, np.float32)
        T = len(hv) if hv.ndim == 3 else 0
        for name, a, n in (("head_vertices", hv, self.head_vertex_count), ("head_rest", rest, self.head_vertex_count),
                           ("hand_vertices", kv, self.hand_vertex_count), ("hand_joints", kj, None)):
            if a.ndim != 3 or a.shape[0] != T or T < 1 or a.shape[2] != 3 or (n is not None and a.shape[1] != n):
                raise ShapeError(f"FrameLabeller.label_frames: {name} has shape {list(a.shape)}, expected "
                                 f"[T >= 1, {n if n is not None else 'K'}, 3] with the T of head_vertices ({T})")
        if face_landmarks is None:
            if self.face_landmark_indices is None:
                raise SceneError("FrameLabeller.label: pass face_landmarks or build the labeller with face_landmark_indices")
            face_landmarks = hv[:, self.face_landmark_indices]
        fl = np.array(face_landmarks, np.float32)
        W, H, size = int(camera.width), int(camera.height), self.crop_size
        labels = {
            "head_vertices": hv,
            "head_rest": np.array(rest, np.float32),
            "head_displacement": canonical_displacement(hv, rest, head_rotation),
            "hand_vertices": kv,
            "face_joints3d": fl,
            "hand_joints3d": kj,
            "camera_K": np.repeat(np.asarray(camera.K, np.float64)[None], T, axis=0),
            "camera_world_to_camera": np.repeat(np.asarray(camera.world_to_camera, np.float64)[None], T, axis=0),
            "light_direction": np.repeat(np.asarray(light.direction, np.float32)[None], T, axis=0),
            "light_color": np.repeat(np.asarray(light.color, np.float32)[None], T, axis=0),
            "light_ambient": np.repeat(np.asarray(light.ambient, np.float32)[None], T, axis=0),
        }
        images = {}
        parts = (("face", fl, hv, self.face_tolerance), ("hand", kj, kv, self.hand_tolerance))
        projected = {}
        for part, joints, verts, _ in parts:
            projected[part] = project(joints, camera)
            box = _boxes(*project(verts, camera), width=W, height=H)
            labels[f"{part}_bbox"], labels[f"{part}_crop_box"] = box, _square_boxes(box, margin=self.crop_margin, min_side=8.0)
            if self.crop_mode == "render":
                images[f"{part}_crop"] = np.zeros((T, size, size, 3), np.uint8)
        r, dev = self.renderer, self.device
        for m, a in enumerate((hv, kv)):  # the renderer's MeshError, naming the first non-finite vertex
            bad = np.flatnonzero(~np.isfinite(a).all(axis=(1, 2)))
            if len(bad):
                _as_vertices(a[bad[0]], f"mesh {m}")
        sources = [wp.array(a, dtype=wp.vec3, device=dev) for a in (hv, kv)]  # one upload; per launch a copy into the frame slots
        img = (wp.empty((T, H, W, 3), dtype=wp.uint8, device=dev), wp.empty((T, H, W), dtype=wp.float32, device=dev),
               wp.empty((T, H, W), dtype=wp.uint8, device=dev))
        dist = (wp.empty((T, self.head_vertex_count), dtype=wp.float32, device=dev),
                wp.empty((T, self.hand_vertex_count), dtype=wp.float32, device=dev))
        for start in range(0, T, r.frames):  # up to r.frames frames per launch
            stop = min(start + r.frames, T)
            n = r.update_frames([sources[0][start:stop], sources[1][start:stop]])
            r.render_frames(n, camera=camera, light=light, out=RenderOutput(*(a[start:start + n] for a in img)))
            self._contacts(n, dist[0][start:start + n], dist[1][start:start + n])
            for f in range(start, start + n) if self.crop_mode == "render" else ():
                for part, *_ in parts:
                    crop_box = labels[f"{part}_crop_box"][f]
                    if not np.all(crop_box == -1):
                        cam = crop_camera(camera, crop_box, size=size)
                        images[f"{part}_crop"][f] = r.render(camera=cam, light=light, frame=f - start).numpy(copy=False)[0]
        device_out = dict(zip(("rgb", "depth", "mask", "head_signed_distance", "hand_signed_distance"), img + dist))
        if self.crop_mode == "resample":  # on the device, from the rendered stack (equal to crop_image on CPU)
            from ..kernels.image_crop import crop_bilinear_rgb

            for part, *_ in parts:
                boxes = wp.array(labels[f"{part}_crop_box"].astype(np.float64), dtype=wp.float64, device=dev)
                crops = wp.empty((T, size, size, 3), dtype=wp.uint8, device=dev)
                wp.launch(crop_bilinear_rgb, dim=(T, size, size), inputs=[img[0], boxes, size], outputs=[crops], device=dev)
                device_out[f"{part}_crop"] = crops
        for name, a in self._to_host(device_out).items():
            (labels if name.endswith("signed_distance") else images)[name] = a
        labels["head_contact"] = labels["head_signed_distance"] <= self.contact_threshold
        labels["hand_contact"] = labels["hand_signed_distance"] <= self.contact_threshold
        for part, _, _, tol in parts:
            uv, z = projected[part]
            labels[f"{part}_keypoints2d"] = uv.astype(np.float32)
            labels[f"{part}_keypoints_visible"] = _visible(uv, z, images["depth"], tolerance=tol)
        for name, value in (params or {}).items():
            part, _, rest_name = name.partition("_")
            if part not in ("head", "hand") or not rest_name:
                raise SceneError(f"FrameLabeller.label: parameter {name!r} must start with 'head_' or 'hand_'")
            labels[f"{part}_param_{rest_name}"] = np.ascontiguousarray(np.asarray(value, np.float32).reshape(T, -1))
        first = ("head_vertices", "head_rest", "head_displacement", "hand_vertices", "head_signed_distance",
                 "hand_signed_distance", "head_contact", "hand_contact", "face_joints3d", "hand_joints3d", "camera_K",
                 "camera_world_to_camera", "light_direction", "light_color", "light_ambient")
        per_part = [f"{p}_{k}" for p, *_ in parts for k in ("keypoints2d", "keypoints_visible", "bbox", "crop_box")]
        images = {k: images[k] for k in ("rgb", "depth", "mask", "face_crop", "hand_crop")}
        return {k: labels.pop(k) for k in first + tuple(per_part)} | labels, images  # keys in label()'s order
