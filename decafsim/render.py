"""Warp ray-cast renderer: RGB, depth and segmentation of the head and hand meshes.

One camera ray per pixel against a BVH per mesh (``wp.Mesh`` + ``wp.mesh_query_ray``, kernels in
``decafsim.kernels.raycast``). Meshes are refit each frame after their points are updated in
place (``mesh.refit()``); after the first frame of a given image size nothing is allocated.
A renderer with ``frames=T`` holds T copies of every mesh and renders T frames in one launch
(:meth:`Renderer.update_frames`, :meth:`Renderer.render_frames`).
Runs on CPU and CUDA with only warp + numpy.

Image conventions (also in docs/dataset.md):
- Camera: :class:`decafsim.sim.recording.Camera`, OpenCV pinhole (x right, y down, z forward),
  ``K`` [px] 3x3 and ``world_to_camera`` 4x4; integer pixel coordinates are pixel centres.
- ``rgb``: uint8 [H, W, 3], linear Lambert + ambient shading of per-vertex albedo (no gamma),
  hard shadows from one shadow ray per lit pixel (``shadows=True``).
- ``depth``: float32 [H, W], camera-frame z [m] of the nearest surface; **0 for background**
  (0 keeps files finite and compresses well; test ``depth > 0`` for foreground).
- ``mask``: uint8 [H, W], the hit mesh's segment id: 0 background, 1 face, 2 hand.

Example::

    r = Renderer(camera, vertices=[head_V, hand_V], faces=[head_F, hand_F])
    out = r.render([head_V_t, hand_V_t], light=Light())
    rgb, depth, mask = out.numpy()
"""

import os
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import warp as wp

from .errors import MeshError, SceneError, ShapeError
from .sim.recording import Camera

__all__ = [
    "SEGMENT_BACKGROUND",
    "SEGMENT_FACE",
    "SEGMENT_HAND",
    "Light",
    "random_light",
    "look_at",
    "check_camera",
    "RenderOutput",
    "Renderer",
    "contact_sheet",
]

SEGMENT_BACKGROUND = 0
SEGMENT_FACE = 1
SEGMENT_HAND = 2

def _env_count(name: str, default: int) -> int:
    value = os.environ.get(name, str(default))
    if not value.strip().isdigit() or int(value) < 1:
        raise SceneError(f"environment variable {name}={value!r} must be a whole number >= 1")
    return int(value)


REFIT_STREAMS = _env_count("DECAFSIM_REFIT_STREAMS", 4)
"""CUDA streams over which :meth:`Renderer.update_frames` spreads the refits of its frame slots' BVHs
(each refit walks its tree bottom-up, a chain of dependent steps that leaves the GPU mostly idle, so
refits of different slots overlap); 1 refits them one after another on the current stream. The
result is the same (each refit writes only its own tree). Environment: ``DECAFSIM_REFIT_STREAMS``."""


@dataclass
class Light:
    """A directional light plus ambient term.

    Attributes:
        direction: unit vector in the world frame pointing from the surface *towards* the light, [3].
        color: directional light colour/intensity per channel (multiplies the albedo), [3].
        ambient: ambient light per channel, [3].
    """

    direction: tuple = (0.25, 0.35, 1.0)
    color: tuple = (0.8, 0.8, 0.8)
    ambient: tuple = (0.25, 0.25, 0.25)

    def __post_init__(self):
        d = np.asarray(self.direction, np.float64).reshape(-1)
        n = np.linalg.norm(d) if d.shape == (3,) else 0.0
        if d.shape != (3,) or not np.isfinite(n) or n < 1e-12:
            raise SceneError(f"Light.direction must be a finite non-zero 3-vector, got {self.direction!r}")
        self.direction = tuple(float(x) for x in d / n)
        for name in ("color", "ambient"):
            c = np.broadcast_to(np.asarray(getattr(self, name), np.float64), (3,))
            if not np.all(np.isfinite(c)) or np.any(c < 0.0):
                raise SceneError(f"Light.{name} must be three finite values >= 0, got {getattr(self, name)!r}")
            setattr(self, name, tuple(float(x) for x in c))


def random_light(rng: np.random.Generator, *, towards=(0.0, 0.0, 1.0), cone_deg: float = 60.0,
                 intensity=(0.5, 1.0), ambient=(0.15, 0.4), tint: float = 0.1) -> Light:
    """A random :class:`Light` whose direction lies in a cone around ``towards`` (world frame).

    Args:
        rng: numpy Generator (seed it for reproducible episodes).
        towards: cone axis, pointing from the scene towards the light side; default +Z, the side
            the FLAME face looks at, so the face is lit.
        cone_deg: half-angle of the cone [deg], directions uniform on the spherical cap.
        intensity: range of the directional intensity; ambient: range of the ambient level.
        tint: per-channel relative colour jitter (0 = white light).
    """
    axis = np.asarray(towards, np.float64)
    axis = axis / np.linalg.norm(axis)
    cos_max = np.cos(np.radians(cone_deg))
    cos_t = rng.uniform(cos_max, 1.0)
    phi = rng.uniform(0.0, 2.0 * np.pi)
    sin_t = np.sqrt(max(0.0, 1.0 - cos_t * cos_t))
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    d = cos_t * axis + sin_t * (np.cos(phi) * e1 + np.sin(phi) * e2)
    color = rng.uniform(*intensity) * (1.0 + tint * rng.uniform(-1.0, 1.0, 3))
    amb = rng.uniform(*ambient) * (1.0 + tint * rng.uniform(-1.0, 1.0, 3))
    return Light(direction=tuple(d), color=tuple(np.maximum(color, 0.0)), ambient=tuple(np.maximum(amb, 0.0)))


def look_at(eye, target, *, width: int, height: int, focal_length_px: float, up=(0.0, 1.0, 0.0)) -> Camera:
    """An OpenCV camera at ``eye`` [m] looking at ``target`` [m], principal point at the image centre.

    The image y axis points along ``-up`` (world Y up gives an upright image); ``cx = (width - 1) / 2``,
    ``cy = (height - 1) / 2`` because integer pixel coordinates are pixel centres.
    """
    eye = np.asarray(eye, np.float64)
    z = np.asarray(target, np.float64) - eye
    if np.linalg.norm(z) < 1e-12:
        raise SceneError(f"look_at: eye {eye.tolist()} and target coincide; move the camera away from the target")
    z /= np.linalg.norm(z)
    down = -np.asarray(up, np.float64)
    x = np.cross(down, z)
    if np.linalg.norm(x) < 1e-9:
        raise SceneError(f"look_at: viewing direction {z.tolist()} is parallel to up {list(up)}; pass another up")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world coordinates
    E = np.eye(4)
    E[:3, :3] = R
    E[:3, 3] = -R @ eye
    K = np.array([[focal_length_px, 0.0, (width - 1) / 2.0], [0.0, focal_length_px, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
    return Camera(K=K, world_to_camera=E, width=int(width), height=int(height))


def check_camera(camera: Camera) -> None:
    """Raise ShapeError / SceneError unless ``camera`` is a valid OpenCV pinhole camera."""
    K = np.asarray(camera.K, np.float64)
    E = np.asarray(camera.world_to_camera, np.float64)
    if K.shape != (3, 3) or E.shape != (4, 4):
        raise ShapeError(f"Camera: K has shape {K.shape} (expected (3, 3)), world_to_camera {E.shape} (expected (4, 4))")
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(E))):
        raise SceneError("Camera: K or world_to_camera contains NaN/inf")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise SceneError(f"Camera: K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {K.tolist()}")
    R = E[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0 or not np.allclose(E[3], [0, 0, 0, 1]):
        raise SceneError("Camera: world_to_camera must be a rigid transform [R t; 0 0 0 1] with R a rotation")
    if int(camera.width) < 1 or int(camera.height) < 1:
        raise SceneError(f"Camera: image size {camera.width}x{camera.height} px must be at least 1x1")


@dataclass
class RenderOutput:
    """Buffers of one rendered image; owned by the renderer and overwritten by its next call at this size.

    Attributes:
        rgb: wp.array3d uint8 [H, W, 3]; depth: wp.array2d float32 [H, W] [m], 0 = background;
        mask: wp.array2d uint8 [H, W] (0 background, 1 face, 2 hand).
    """

    rgb: wp.array
    depth: wp.array
    mask: wp.array

    def numpy(self, *, copy: bool = True):
        """(rgb uint8 [H, W, 3], depth float32 [H, W], mask uint8 [H, W]) as numpy; ``copy=False`` gives
        views on CPU that the next render overwrites."""
        arrays = (self.rgb.numpy(), self.depth.numpy(), self.mask.numpy())
        return tuple(a.copy() for a in arrays) if copy and self.rgb.device.is_cpu else arrays


def _as_vertices(V, name):
    if isinstance(V, wp.array):
        return V
    V = np.asarray(V, np.float32)
    if V.ndim != 2 or V.shape[1] != 3:
        raise ShapeError(f"Renderer: {name} vertices have shape {V.shape}, expected [vertex_count, 3]")
    if not np.all(np.isfinite(V)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(V), axis=1))[0])
        raise MeshError(f"Renderer: {name} vertex {bad} is not finite ({V[bad].tolist()}); the simulation diverged upstream")
    return V


class Renderer:
    """Ray-casts a fixed set of triangle meshes whose vertices move every frame.

    Args:
        camera: default :class:`decafsim.sim.recording.Camera` (each :meth:`render` may pass another).
        vertices: initial vertices [m] per mesh, float32 [vertex_count_m, 3] each (head first, hand second);
            they fix the vertex counts and the BVH topology that every later frame refits.
        faces: triangles per mesh, int32 [face_count_m, 3].
        segment_ids: mask value per mesh, default ``[1, 2, 3, ...]`` (1 = face, 2 = hand).
        albedo: per mesh an RGB in [0, 1] ([3]) or per-vertex colours [vertex_count_m, 3]; default skin tones.
        smooth_normals: interpolate area-weighted vertex normals (True) or use face normals.
        shadows: cast a shadow ray per lit pixel (hard shadows of the hand on the face, ~1.3x the cost).
        shadow_offset: lift of the shadow ray's origin off the surface [m], against self-shadowing acne.
        background_color: RGB in [0, 1] of background pixels.
        depth_far: farthest depth considered [m].
        device: Warp device (default: Warp's default device).
        support_winding_number: build meshes able to answer winding-number sign queries (the contact
            labels in ``decafsim.data.labels`` reuse these refit meshes).
        frames: frame slots: every mesh has this many copies (BVHs), so that :meth:`render_frames`
            renders up to ``frames`` frames in one launch (one ray per pixel of every frame; on a GPU
            one frame's rays are too few to hide the BVH traversals' latency). Slot 0 is the one
            :meth:`update` and :meth:`render` use.

    Attributes:
        meshes: slot 0's wp.Mesh per mesh; frame_meshes: per mesh its wp.Mesh per slot;
        frame_points: per mesh the slots' points, wp.array of vec3 [frames, vertex_count_m];
        frame_mesh_ids: uint64 [meshes, frames], the slots' mesh ids (the ray cast reads a column per
        frame, the contact and normal launches a row per mesh).
    """

    def __init__(self, camera: Camera, *, vertices: Sequence, faces: Sequence, segment_ids: Sequence[int] | None = None,
                 albedo: Sequence | None = None, smooth_normals: bool = True, shadows: bool = True,
                 shadow_offset: float = 1e-4, background_color=(0.0, 0.0, 0.0),
                 depth_far: float = 100.0, device=None, support_winding_number: bool = True, frames: int = 1):
        if len(vertices) != len(faces) or len(vertices) == 0:
            raise SceneError(f"Renderer: got {len(vertices)} vertex arrays and {len(faces)} face arrays; pass one of each per mesh")
        if int(frames) < 1:
            raise SceneError(f"Renderer: frames {frames} must be >= 1")
        self.device = wp.get_device(device)
        self.mesh_count = len(vertices)
        self.frames = int(frames)
        segment_ids = list(range(1, self.mesh_count + 1)) if segment_ids is None else [int(s) for s in segment_ids]
        if len(segment_ids) != self.mesh_count or any(not 0 < s < 256 for s in segment_ids):
            raise SceneError(f"Renderer: segment_ids {segment_ids} must be one value in 1..255 per mesh")
        self.smooth_normals = bool(smooth_normals)
        self.shadows, self.shadow_offset = bool(shadows), float(shadow_offset)
        self.background_color = tuple(float(c) for c in np.broadcast_to(np.asarray(background_color, np.float64), (3,)))
        self.depth_far = float(depth_far)
        # per mesh: points [frames, V] (row f is frame slot f's mesh points), staging, one wp.Mesh per slot
        self.frame_points, self._staging, self.frame_meshes, self.face_counts, offsets = [], [], [], [], [0]
        for m, (V, F) in enumerate(zip(vertices, faces)):
            V = _as_vertices(V, f"mesh {m}")
            n = V.shape[0]
            F = np.asarray(F)
            if F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
                raise ShapeError(f"Renderer: mesh {m} faces have shape {F.shape}, expected [face_count >= 1, 3]")
            if F.min() < 0 or F.max() >= n:
                bad = int(np.flatnonzero((F < 0).any(axis=1) | (F >= n).any(axis=1))[0])
                raise MeshError(f"Renderer: mesh {m} face {bad} = {F[bad].tolist()} indexes outside 0..{n - 1}")
            V = np.asarray(V.numpy() if isinstance(V, wp.array) else V, np.float32)
            points = wp.array(np.ascontiguousarray(np.broadcast_to(V, (self.frames, n, 3))), dtype=wp.vec3, device=self.device)
            self.frame_points.append(points)
            self._staging.append(None if self.device.is_cpu else wp.zeros(n, dtype=wp.vec3, device="cpu", pinned=True))
            indices = wp.array(np.ascontiguousarray(F, np.int32).reshape(-1), dtype=wp.int32, device=self.device)
            self.frame_meshes.append([wp.Mesh(points=points[f], indices=indices, support_winding_number=support_winding_number)
                                      for f in range(self.frames)])
            self.face_counts.append(len(F))
            offsets.append(offsets[-1] + n)
        self.vertex_offsets = offsets[:-1]
        self.meshes = [ms[0] for ms in self.frame_meshes]  # slot 0: what update() and render() use
        self._points = [p[0] for p in self.frame_points]
        ids = np.array([[mesh.id for mesh in ms] for ms in self.frame_meshes], np.uint64)  # [meshes, frames]
        self.frame_mesh_ids = wp.array(ids, dtype=wp.uint64, device=self.device)
        self._segment_ids = wp.array(np.array(segment_ids, np.int32), dtype=wp.int32, device=self.device)
        self._offsets = wp.array(np.array(self.vertex_offsets, np.int32), dtype=wp.int32, device=self.device)
        self._albedo = wp.zeros(offsets[-1], dtype=wp.vec3, device=self.device)
        self.set_albedo(albedo)
        self._normals = wp.zeros((self.frames, offsets[-1]), dtype=wp.vec3, device=self.device)
        self._buffers = {}
        self.segment_ids = segment_ids
        check_camera(camera)
        self.camera = camera
        self._normals_dirty = self.frames  # frame slots [0, n) whose normals are stale
        self._streams = []  # CUDA streams of the refits (_refit)
        self._ray_setup = None  # (camera key, K^-1, R^T, camera origin) of the last render

    def set_albedo(self, albedo: Sequence | None) -> None:
        """Per mesh an RGB in [0, 1] ([3]) or per-vertex colours [vertex_count_m, 3]; None (or a None
        entry): the default skin tones."""
        default_albedo = [(0.86, 0.67, 0.55), (0.80, 0.58, 0.47)]
        albedo_all = []
        for m, n in enumerate(p.shape[1] for p in self.frame_points):
            a = default_albedo[m % 2] if albedo is None or albedo[m] is None else albedo[m]
            a = np.asarray(a, np.float32)
            a = np.broadcast_to(a, (n, 3)) if a.shape == (3,) else a
            if a.shape != (n, 3):
                raise ShapeError(f"Renderer: albedo of mesh {m} has shape {a.shape}, expected [3] or [{n}, 3]")
            albedo_all.append(a)
        self._albedo.assign(np.concatenate(albedo_all).astype(np.float32))

    # ------------------------------------------------------------------ per-frame updates
    def _upload(self, m, V):
        points = self._points[m]
        if isinstance(V, wp.array):
            if V.shape != points.shape:
                raise ShapeError(f"Renderer: mesh {m} got {V.shape[0]} vertices, it was built with {points.shape[0]}")
            wp.copy(points, V)
            return
        if V.shape[0] != points.shape[0]:
            raise ShapeError(f"Renderer: mesh {m} got {V.shape[0]} vertices, it was built with {points.shape[0]}")
        if self.device.is_cpu:
            points.numpy()[...] = V
        else:
            wp.synchronize_device(self.device)  # the previous async copy out of the staging buffer must be done
            self._staging[m].numpy()[...] = V
            wp.copy(points, self._staging[m])

    def update(self, vertices: Sequence) -> None:
        """Set new vertex positions [m] of frame slot 0 (numpy or wp.array [vertex_count_m, 3] per mesh,
        None = unchanged) and refit its BVHs; allocates nothing."""
        if len(vertices) != self.mesh_count:
            raise SceneError(f"Renderer.update: got {len(vertices)} vertex arrays for {self.mesh_count} meshes (use None to keep one)")
        for m, V in enumerate(vertices):
            if V is None:
                continue
            self._upload(m, _as_vertices(V, f"mesh {m}"))
            self.meshes[m].refit()
        self._normals_dirty = max(self._normals_dirty, 1)

    def update_frames(self, vertices: Sequence) -> int:
        """Set the vertices [m] of frame slots ``0 .. T-1`` and refit their BVHs -> T.

        ``vertices``: per mesh a wp.array of vec3 [T, vertex_count_m] on this device (e.g. rows of an
        episode's uploaded frames), T <= :attr:`frames`, the same T for every mesh."""
        if len(vertices) != self.mesh_count:
            raise SceneError(f"Renderer.update_frames: got {len(vertices)} vertex arrays for {self.mesh_count} meshes")
        T = None
        for m, V in enumerate(vertices):
            P = self.frame_points[m]
            if not isinstance(V, wp.array) or V.ndim != 2 or V.shape[1] != P.shape[1] or V.device != self.device:
                raise ShapeError(f"Renderer.update_frames: mesh {m} needs a wp.array [T, {P.shape[1]}] of vec3 on "
                                 f"{self.device}, got {getattr(V, 'shape', type(V))}")
            if T is None:
                T = V.shape[0]
            if not 1 <= V.shape[0] <= self.frames or V.shape[0] != T:
                raise ShapeError(f"Renderer.update_frames: mesh {m} has {V.shape[0]} frames; expected the same "
                                 f"1 <= T <= {self.frames} for every mesh")
            wp.copy(P[:T], V)
        self._refit([mesh for ms in self.frame_meshes for mesh in ms[:T]])
        self._normals_dirty = max(self._normals_dirty, T)
        return T

    def _refit(self, meshes):
        """Refit ``meshes``; on CUDA spread over :data:`REFIT_STREAMS` streams that start after and end
        before the current stream's work (no host synchronisation)."""
        count = min(int(REFIT_STREAMS), len(meshes)) if self.device.is_cuda else 1
        if count <= 1:
            for mesh in meshes:
                mesh.refit()
            return
        if len(self._streams) < count:
            self._streams = [wp.Stream(self.device) for _ in range(count)]
        main = wp.get_stream(self.device)
        for k, stream in enumerate(self._streams[:count]):
            with wp.ScopedStream(stream, sync_enter=True):  # waits for the points copied on the current stream
                for mesh in meshes[k::count]:
                    mesh.refit()
        for stream in self._streams[:count]:
            main.wait_stream(stream)

    def _update_normals(self):
        if not self.smooth_normals or self._normals_dirty == 0:
            return
        from .kernels import raycast

        n = self._normals_dirty
        normals = self._normals[:n]
        normals.zero_()
        for m in range(self.mesh_count):
            wp.launch(raycast.accumulate_vertex_normals, dim=(n, self.face_counts[m]),
                      inputs=[self.frame_mesh_ids[m, :n], self.vertex_offsets[m]], outputs=[normals], device=self.device)
        wp.launch(raycast.normalize_vectors, dim=normals.shape, outputs=[normals], device=self.device)
        self._normals_dirty = 0

    def _buffers_for(self, width, height):
        key = (int(height), int(width))
        if key not in self._buffers:
            self._buffers[key] = RenderOutput(
                rgb=wp.zeros((key[0], key[1], 3), dtype=wp.uint8, device=self.device),
                depth=wp.zeros(key, dtype=wp.float32, device=self.device),
                mask=wp.zeros(key, dtype=wp.uint8, device=self.device),
            )
        return self._buffers[key]

    def render(self, vertices: Sequence | None = None, *, camera: Camera | None = None, light: Light | None = None,
               out: RenderOutput | None = None, frame: int = 0) -> RenderOutput:
        """Render one image of frame slot ``frame`` (0: the one :meth:`update` sets).

        Args:
            vertices: new positions per mesh of slot 0 (see :meth:`update`), or None to render the current ones.
            camera: camera for this image (default: the renderer's), e.g. a crop camera from
                :func:`decafsim.data.labels.crop_camera`; buffers are allocated once per image size.
            light: :class:`Light` (default ``Light()``).
            out: buffers to render into instead of the renderer's own (on this device, the camera's
                size), e.g. one frame's views of [T, H, W(, 3)] arrays, so frames need no copy.

        Returns:
            :class:`RenderOutput` with rgb uint8 [H, W, 3], depth float32 [H, W] [m] (0 = background),
            mask uint8 [H, W].

        Raises:
            ShapeError: ``out`` buffers of another size or type.
        """
        if vertices is not None:
            self.update(vertices)
        camera = self.camera if camera is None else camera
        if camera is not self.camera:
            check_camera(camera)
        if out is None:
            out = self._buffers_for(camera.width, camera.height)
        H, W = int(camera.height), int(camera.width)
        self._check_out(out, (H, W))
        self.render_frames(1, camera=camera, light=light, first=frame,
                           out=RenderOutput(out.rgb.reshape((1, H, W, 3)), out.depth.reshape((1, H, W)), out.mask.reshape((1, H, W))))
        return out

    def _check_out(self, out, lead):
        want = ((*lead, 3), wp.uint8), (lead, wp.float32), (lead, wp.uint8)
        if any(tuple(a.shape) != shp or a.dtype != dt or a.device != self.device or not a.is_contiguous
               for a, (shp, dt) in zip((out.rgb, out.depth, out.mask), want)):
            shape = ", ".join(map(str, lead))
            raise ShapeError(f"Renderer.render: out buffers rgb {out.rgb.shape}, depth {out.depth.shape}, mask "
                             f"{out.mask.shape} must be contiguous uint8 [{shape}, 3], float32 and uint8 [{shape}] on {self.device}")

    def render_frames(self, count: int, *, camera: Camera | None = None, light: Light | None = None,
                      out: RenderOutput, first: int = 0) -> RenderOutput:
        """Render frame slots ``first .. first + count - 1`` (set by :meth:`update_frames`) in one launch.

        Args:
            count: frames; camera, light: as in :meth:`render`, the same for every frame.
            out: :class:`RenderOutput` of rgb uint8 [count, H, W, 3], depth float32 [count, H, W],
                mask uint8 [count, H, W] on this device.

        Raises:
            ShapeError: ``out`` of another size or type, slots outside ``0 .. frames-1``.
        """
        from .kernels import raycast

        camera = self.camera if camera is None else camera
        if camera is not self.camera:
            check_camera(camera)
        light = Light() if light is None else light
        count, first = int(count), int(first)
        if count < 1 or first < 0 or first + count > self.frames:
            raise ShapeError(f"Renderer.render_frames: slots {first} .. {first + count - 1} are not in 0 .. {self.frames - 1}")
        H, W = int(camera.height), int(camera.width)
        self._check_out(out, (count, H, W))
        self._update_normals()
        K = np.asarray(camera.K, np.float64)
        E = np.asarray(camera.world_to_camera, np.float64)
        key = K.tobytes() + E.tobytes()
        if self._ray_setup is None or self._ray_setup[0] != key:  # the same camera frame after frame: once
            R, t = E[:3, :3], E[:3, 3]
            self._ray_setup = (key, wp.mat33(*np.linalg.inv(K).astype(np.float32).reshape(-1)),
                               wp.mat33(*R.T.astype(np.float32).reshape(-1)), wp.vec3(*(-R.T @ t).astype(np.float32)))
        wp.launch(
            raycast.render_rays,
            dim=(count, H, W),
            inputs=[
                self.frame_mesh_ids[:, first:first + count], self._segment_ids, self._offsets, self._albedo,
                self._normals[first:first + count], int(self.smooth_normals),
                int(self.shadows), self.shadow_offset, *self._ray_setup[1:],
                self.depth_far,
                wp.vec3(*light.direction), wp.vec3(*light.color), wp.vec3(*light.ambient), wp.vec3(*self.background_color),
            ],
            outputs=[out.rgb, out.depth, out.mask],
            device=self.device,
        )
        return out


# ---------------------------------------------------------------------------------- contact sheet

_MASK_COLORS = np.array([[0, 0, 0], [230, 160, 120], [90, 160, 240]] + [[200, 200, 80]] * 253, np.uint8)


def contact_sheet(path, rgb: np.ndarray, *, mask: np.ndarray | None = None, depth: np.ndarray | None = None,
                  keypoints: Sequence = (), crops: Sequence[np.ndarray] = (), frame_count: int = 6) -> None:
    """Write a PNG for a person to look at: up to ``frame_count`` evenly spaced frames per column.

    Rows: RGB with keypoints (filled dot = visible, ring = not visible), then the mask (black background,
    orange face, blue hand), then depth (near = bright, background black), then each crop stack.

    Args:
        path: output PNG path (written to a temporary name and renamed).
        rgb: uint8 [T, H, W, 3]; mask: uint8 [T, H, W]; depth: float32 [T, H, W] [m].
        keypoints: sequence of (uv [T, K, 2] px, visible bool [T, K], (r, g, b)) to draw on the RGB row.
        crops: uint8 [T, h, w, 3] stacks (e.g. face and hand crops), one row each.
    """
    import os

    from ._optional import require

    Image = require("PIL.Image")
    ImageDraw = require("PIL.ImageDraw")
    rgb = np.asarray(rgb)
    if rgb.ndim != 4 or rgb.shape[3] != 3:
        raise ShapeError(f"contact_sheet: rgb has shape {rgb.shape}, expected [T, H, W, 3]")
    T, H, W, _ = rgb.shape
    frames = np.unique(np.linspace(0, T - 1, min(frame_count, T)).round().astype(int))
    tiles = []
    row = []
    for t in frames:
        img = Image.fromarray(np.ascontiguousarray(rgb[t]))
        draw = ImageDraw.Draw(img)
        radius = max(1.0, W / 160.0)
        for uv, vis, color in keypoints:
            for (u, v), ok in zip(np.asarray(uv)[t], np.asarray(vis)[t]):
                if np.isfinite(u) and np.isfinite(v):
                    box = [u - radius, v - radius, u + radius, v + radius]
                    draw.ellipse(box, fill=tuple(color) if ok else None, outline=tuple(color))
        row.append(np.asarray(img))
    tiles.append(row)
    if mask is not None:
        tiles.append([_MASK_COLORS[np.asarray(mask)[t]] for t in frames])
    if depth is not None:
        d = np.asarray(depth, np.float32)
        fg = d > 0
        near, far = (float(d[fg].min()), float(d[fg].max())) if fg.any() else (0.0, 1.0)
        scale = max(far - near, 1e-6)
        tiles.append([np.repeat(np.where(fg[t], 255 - 200 * (d[t] - near) / scale, 0).astype(np.uint8)[..., None], 3, axis=2)
                      for t in frames])
    side = min(H, W)
    for stack in crops:  # square crops, scaled to the tile height/width and centred
        stack = np.asarray(stack)
        row = []
        for t in frames:
            tile = np.zeros((H, W, 3), np.uint8)
            y0, x0 = (H - side) // 2, (W - side) // 2
            tile[y0:y0 + side, x0:x0 + side] = np.asarray(Image.fromarray(np.ascontiguousarray(stack[t])).resize((side, side)))
            row.append(tile)
        tiles.append(row)
    sheet = np.concatenate([np.concatenate(r, axis=1) for r in tiles], axis=0)
    path = os.fspath(path)
    tmp = path + ".partial.png"
    with open(tmp, "wb") as f:
        f.write(_encode_png(sheet))
    os.replace(tmp, path)


def _encode_png(rgb: np.ndarray) -> bytes:
    """PNG bytes of an 8-bit RGB image uint8 [H, W, 3]: every row with the Up filter (difference to the
    row above), one IDAT chunk deflated by :mod:`decafsim.data._deflate` (ISA-L when installed). A 6-frame
    224 px contact sheet (1344 x 1120): 4.8 ms at 378 kB, where PIL at zlib level 1 takes 38 ms for 387 kB."""
    import struct
    import zlib

    from .data import _deflate

    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ShapeError(f"_encode_png: expected uint8 [H, W, 3], got {rgb.dtype} {rgb.shape}")
    H, W, _ = rgb.shape
    rows = rgb.reshape(H, W * 3)
    filtered = np.empty((H, W * 3 + 1), np.uint8)
    filtered[:, 0] = 2  # filter type Up
    filtered[0, 1:] = rows[0]
    np.subtract(rows[1:], rows[:-1], out=filtered[1:, 1:])  # modulo 256, as PNG defines it
    c = _deflate.compressobj(15)
    data = c.compress(filtered) + c.flush()

    def chunk(kind, body):
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(body, zlib.crc32(kind)))

    header = struct.pack(">IIBBBBB", W, H, 8, 2, 0, 0, 0)  # 8-bit RGB, deflate, adaptive filters, no interlace
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", data) + chunk(b"IEND", b"")
