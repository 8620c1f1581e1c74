"""``WriterUSD``: stream decafsim frames into a USD stage that DCC tools import well.

Conventions (see docs/usd.md and /work/shared/reference/usd.md):

- every layer written authors upAxis Y, metersPerUnit 1, kilogramsPerUnit 1,
  timeCodesPerSecond = framesPerSecond = fps, start/end time codes and defaultPrim /World;
- time codes are ``start_frame + frame`` from an integer frame counter (never float time);
- ``/World/Head`` (Mesh): topology once at default time, subdivisionScheme none, per frame
  points, extent, vertex normals and the vertex primvars ``contact`` (float 0/1),
  ``displacement`` (vector3f, simulated minus undeformed [m]) and ``displayColor`` (indexed:
  a palette of at most 1024 colour-map levels plus one index per vertex);
  static primvars ``stiffness`` (float) and ``rest`` (point3f, the undeformed pose; Houdini's
  ``rest`` attribute; time-sampled when the reference moves);
- every time-sampled attribute (points, extent, normals, the per-frame primvars and their
  indices) also holds frame 0's value at the default time, so a reader that evaluates the
  default time (NVIDIA's asset validator, tools that ignore time) sees frame 0 whole rather
  than topology and normals without points;
- ``/World/Skull`` static Mesh, ``/World/Hand`` time-sampled Mesh (points, not UsdSkel);
- ``/World/Camera`` from pinhole intrinsics (usd.md section 6) with the raw K, image size and
  OpenCV extrinsics as ``decafsim:*`` attributes;
- simulation parameters as ``decafsim:params:*`` on /World, mirrored as
  ``userProperties:decafsim:params:*`` (Blender's "User" custom properties), and
  ``decafsim:version``.

Layouts: ``"split"`` writes ``NAME.usda`` (metadata, /World parameters and camera, a sublayer)
over ``NAME.usdc`` (all geometry and time samples); ``"single"`` writes one ``.usda``, ``.usdc``,
``.usd`` or ``.usdz`` file. Files are built in memory and moved into place only by
:meth:`WriterUSD.close`, so a failure never leaves a half-written file.
"""

import os
import tempfile
from numbers import Integral
from pathlib import Path

import numpy as np

from .._optional import require
from ..errors import UsdError
from . import _geometry as geo
from ._stage import VERSION_ATTR, USER_NS, author_layer_metadata, params_to_prim, pxr
from .colors import colormap, indexed_colormap

__all__ = ["WriterUSD", "write_recording", "camera_to_usd"]

COLOR_BY = ("displacement", "stiffness", "contact")
LAYOUTS = ("split", "single")
SENSOR_WIDTH = 0.36  # 36 mm full-frame sensor width, in tenths of a metre (USD aperture unit)


def camera_to_usd(K: np.ndarray, world_to_camera: np.ndarray, width: int, height: int) -> dict:
    """Map an OpenCV pinhole camera to UsdGeom.Camera attributes (usd.md section 6).

    Args:
        K: intrinsics [px], [3, 3] (fx, fy, cx, cy; skew must be 0).
        world_to_camera: OpenCV extrinsics [m], [4, 4] (x right, y down, z forward).
        width, height: image size [px].

    Returns:
        dict with focalLength, horizontalAperture, verticalAperture, horizontalApertureOffset,
        verticalApertureOffset (tenths of a metre) and ``camera_to_world``: the [4, 4] USD camera
        transform (column-vector convention; the camera looks down -Z with +Y up).
    """
    K = np.asarray(K, np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not (fx > 0 and fy > 0 and width > 0 and height > 0):
        raise UsdError(f"camera: fx={fx}, fy={fy}, width={width}, height={height} must all be positive")
    s = SENSOR_WIDTH / width
    cam_to_world = np.linalg.inv(np.asarray(world_to_camera, np.float64)) @ np.diag([1.0, -1.0, -1.0, 1.0])
    return {
        "focalLength": fx * s,
        "horizontalAperture": width * s,
        "verticalAperture": height * s * fx / fy,
        "horizontalApertureOffset": (width / 2 - cx) * s,
        "verticalApertureOffset": (cy - height / 2) * s * fx / fy,
        "camera_to_world": cam_to_world,
    }


class WriterUSD:
    """Write a hand-face sequence frame by frame; :meth:`close` moves the files into place.

    Args:
        path: output file. ``layout="split"``: a ``.usda`` root; the data goes to the same name
            with ``.usdc``. ``layout="single"``: ``.usda``, ``.usdc``, ``.usd`` or ``.usdz``.
        fps: frame rate [1/s]; becomes timeCodesPerSecond and framesPerSecond.
        start_frame: time code of frame 0 (e.g. 1 for Houdini's timeline).
        layout: ``"split"`` or ``"single"``.
        color_by: displayColor from ``"displacement"`` magnitude (scaled to the largest over all
            frames unless ``color_range`` is given), ``"stiffness"`` (0..1) or ``"contact"``.
        color_map: ``"viridis"`` or ``"magma"``.
        color_range: (low, high) mapped to the ends of the colour map [m or 1]; None: automatic.
        normals: author time-sampled vertex normals (required by NVIDIA's asset validator for
            meshes with subdivisionScheme none).
        clipping_range: camera near/far [m].

    Example:
        >>> with WriterUSD("out.usda", fps=30) as w:           # doctest: +SKIP
        ...     w.set_head(faces=F, stiffness=s, rest=V0)
        ...     for i, V in enumerate(frames):
        ...         w.write_frame(i, head_vertices=V, head_contact=C[i])
    """

    def __init__(
        self,
        path,
        *,
        fps: float,
        start_frame: int = 0,
        layout: str = "split",
        color_by: str = "displacement",
        color_map: str = "viridis",
        color_range: tuple[float, float] | None = None,
        normals: bool = True,
        clipping_range: tuple[float, float] = (0.01, 10.0),
    ):
        p = pxr()
        self.path = Path(path)
        suffix = self.path.suffix.lower()
        if layout not in LAYOUTS:
            raise UsdError(f"WriterUSD: layout '{layout}' is not one of {LAYOUTS}")
        if layout == "split" and suffix != ".usda":
            raise UsdError(f"WriterUSD: layout 'split' needs a .usda root path, got {self.path}; use layout='single' for {suffix}")
        if suffix not in (".usda", ".usdc", ".usd", ".usdz"):
            raise UsdError(f"WriterUSD: {self.path} must end in .usda, .usdc, .usd or .usdz")
        if color_by not in COLOR_BY:
            raise UsdError(f"WriterUSD: color_by '{color_by}' is not one of {COLOR_BY}")
        if not (np.isfinite(fps) and fps > 0):
            raise UsdError(f"WriterUSD: fps={fps} must be a positive number")
        if not isinstance(start_frame, Integral):
            raise UsdError(f"WriterUSD: start_frame={start_frame!r} must be an integer frame number")
        colormap([0.0], name=color_map)  # validates the name
        if not self.path.parent.is_dir():
            raise UsdError(f"WriterUSD: folder {self.path.parent} does not exist; create it first")
        self.fps = float(fps)
        self.start_frame = int(start_frame)
        self.layout = layout
        self.color_by = color_by
        self.color_map = color_map
        self.color_range = color_range
        self.normals = normals
        self.clipping_range = tuple(float(c) for c in clipping_range)
        self.frame_count = 0
        self._closed = False
        self._head = None  # dict of head state once set_head ran
        self._hand = self._hand_faces = None
        self._disp_norms = []  # per-frame |displacement| for automatic colour scaling

        data_format = ".usdc" if layout == "split" or suffix in (".usdc", ".usd", ".usdz") else ".usda"
        self._data_layer = p.Sdf.Layer.CreateAnonymous("decafsim_data" + data_format)
        self._data = p.Usd.Stage.Open(self._data_layer)
        if layout == "split":
            # the sublayer path is added in close(), once no stage composes this layer any more
            self._root_layer = p.Sdf.Layer.CreateAnonymous("decafsim_root.usda")
            self._meta = p.Usd.Stage.Open(self._root_layer)
        else:
            self._root_layer = self._data_layer
            self._meta = self._data
        for stage in {id(self._data): self._data, id(self._meta): self._meta}.values():
            world = p.UsdGeom.Xform.Define(stage, "/World")
            p.Usd.ModelAPI(world.GetPrim()).SetKind("component")
        self._world = self._meta.GetPrimAtPath("/World")
        import decafsim

        for name in (VERSION_ATTR, f"{USER_NS}:{VERSION_ATTR}"):
            self._world.CreateAttribute(name, p.Sdf.ValueTypeNames.String, custom=True).Set(decafsim.__version__)

    # ------------------------------------------------------------------ static content

    def _define_mesh(self, path: str, faces: np.ndarray):
        p = pxr()
        mesh = p.UsdGeom.Mesh.Define(self._data, path)
        mesh.CreateFaceVertexCountsAttr(p.Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
        mesh.CreateFaceVertexIndicesAttr(p.Vt.IntArray.FromNumpy(np.ascontiguousarray(faces.ravel(), np.int32)))
        mesh.CreateSubdivisionSchemeAttr(p.UsdGeom.Tokens.none)
        mesh.CreateOrientationAttr(p.UsdGeom.Tokens.rightHanded)
        if self.normals:
            mesh.CreateNormalsAttr()
            mesh.SetNormalsInterpolation(p.UsdGeom.Tokens.vertex)
        return mesh

    def _primvar(self, mesh, name, type_name):
        pxr_ = pxr()
        return pxr_.UsdGeom.PrimvarsAPI(mesh).CreatePrimvar(name, type_name, pxr_.UsdGeom.Tokens.vertex)

    def _set_points(self, mesh, V: np.ndarray, F: np.ndarray, times):
        """Author points, extent and (``normals``) vertex normals of ``V`` at each of ``times``."""
        p = pxr()
        V = np.ascontiguousarray(V, np.float32)
        points = p.Vt.Vec3fArray.FromNumpy(V)
        extent = p.Vt.Vec3fArray.FromNumpy(np.stack([V.min(axis=0), V.max(axis=0)]))
        normals = p.Vt.Vec3fArray.FromNumpy(geo.vertex_normals(V, F)) if self.normals else None
        for time in times:
            mesh.GetPointsAttr().Set(points, time)
            mesh.GetExtentAttr().Set(extent, time)
            if normals is not None:
                mesh.GetNormalsAttr().Set(normals, time)

    def _times(self, frame: int) -> list:
        """Time codes a value of ``frame`` is authored at: ``start_frame + frame``, and for frame 0
        also the default time, so that a reader at the default time (NVIDIA's asset validator,
        tools that ignore time) sees frame 0 whole: points with their normals, extent and primvars."""
        p = pxr()
        t = p.Usd.TimeCode(float(self.start_frame + frame))
        return [t, p.Usd.TimeCode.Default()] if frame == 0 else [t]

    @staticmethod
    def _set(primvar, value, times):
        for time in times:
            primvar.Set(value, time)

    def _set_color(self, values, lo: float, hi: float, times):
        """Author displayColor as an indexed primvar: the colour-map palette and one index per vertex."""
        p = pxr()
        palette, indices = indexed_colormap(values, name=self.color_map, vmin=lo, vmax=hi)
        palette, indices = p.Vt.Vec3fArray.FromNumpy(palette), p.Vt.IntArray.FromNumpy(indices)
        color = self._head["color"]
        for time in times:
            color.Set(palette, time)
            color.SetIndices(indices, time)

    def set_head(self, *, faces: np.ndarray, stiffness: np.ndarray, rest: np.ndarray | None = None):
        """Author /World/Head's topology and static primvars.

        Args:
            faces: triangles, int [head_face_count, 3].
            stiffness: per-vertex SSD stiffness in [0, 1], float [head_vertex_count].
            rest: undeformed vertices [m], float [head_vertex_count, 3]; None if every
                :meth:`write_frame` passes ``head_rest``.
        """
        p = pxr()
        T = p.Sdf.ValueTypeNames
        self._check_open()
        stiffness = np.ascontiguousarray(stiffness, np.float32)
        if stiffness.ndim != 1:
            raise UsdError(f"set_head: stiffness has shape {stiffness.shape}, expected [head_vertex_count]")
        n = stiffness.shape[0]
        geo.check_finite("head stiffness", stiffness[:, None])
        faces = geo.check_faces("head faces", faces, n)
        mesh = self._define_mesh("/World/Head", faces)
        self._primvar(mesh, "stiffness", T.FloatArray).Set(p.Vt.FloatArray.FromNumpy(stiffness))
        rest_pv = self._primvar(mesh, "rest", T.Point3fArray)
        if rest is not None:
            rest = self._check_vertices("head rest", rest, n)
            rest_pv.Set(p.Vt.Vec3fArray.FromNumpy(rest))
        self._primvar(mesh, "contact", T.FloatArray)
        self._primvar(mesh, "displacement", T.Vector3fArray)
        color = mesh.CreateDisplayColorPrimvar(p.UsdGeom.Tokens.vertex)
        mesh.GetPrim().CreateAttribute("decafsim:colorBy", T.Token, custom=True).Set(self.color_by)
        self._head = {"mesh": mesh, "faces": faces, "n": n, "rest": rest, "color": color}
        if self.color_by == "stiffness":
            lo, hi = self.color_range or (0.0, 1.0)
            self._set_color(stiffness, lo, hi, [p.Usd.TimeCode.Default()])

    def set_skull(self, *, vertices: np.ndarray, faces: np.ndarray):
        """Author the static /World/Skull mesh: vertices [m] [skull_vertex_count, 3], faces int [skull_face_count, 3]."""
        self._check_open()
        V = self._check_vertices("skull vertices", vertices, None)
        F = geo.check_faces("skull faces", faces, V.shape[0])
        self._set_points(self._define_mesh("/World/Skull", F), V, F, [pxr().Usd.TimeCode.Default()])

    def set_hand(self, *, faces: np.ndarray, vertex_count: int):
        """Author /World/Hand's topology; its points come with each :meth:`write_frame`.

        Args:
            faces: triangles, int [hand_face_count, 3].
            vertex_count: number of hand vertices.
        """
        self._check_open()
        F = geo.check_faces("hand faces", faces, int(vertex_count))
        self._hand = self._define_mesh("/World/Hand", F)
        self._hand_faces = F
        self._hand_n = int(vertex_count)

    def set_camera(self, camera):
        """Author /World/Camera from a :class:`decafsim.sim.recording.Camera` (OpenCV pinhole)."""
        p = pxr()
        T = p.Sdf.ValueTypeNames
        self._check_open()
        K = np.asarray(camera.K, np.float64)
        E = np.asarray(camera.world_to_camera, np.float64)
        if K.shape != (3, 3) or E.shape != (4, 4) or not (np.isfinite(K).all() and np.isfinite(E).all()):
            raise UsdError(f"set_camera: K {K.shape} must be finite [3, 3] and world_to_camera {E.shape} finite [4, 4]")
        m = camera_to_usd(K, E, int(camera.width), int(camera.height))
        cam = p.UsdGeom.Camera.Define(self._meta, "/World/Camera")
        cam.CreateProjectionAttr(p.UsdGeom.Tokens.perspective)
        for name in ("focalLength", "horizontalAperture", "verticalAperture", "horizontalApertureOffset", "verticalApertureOffset"):
            cam.GetPrim().GetAttribute(name).Set(float(m[name]))
        cam.CreateClippingRangeAttr(p.Gf.Vec2f(*self.clipping_range))
        cam.AddTransformOp().Set(p.Gf.Matrix4d(m["camera_to_world"].T.tolist()))
        prim = cam.GetPrim()
        prim.CreateAttribute("decafsim:intrinsics", T.Matrix3d, custom=True).Set(p.Gf.Matrix3d(K.tolist()))
        prim.CreateAttribute("decafsim:worldToCamera", T.Matrix4d, custom=True).Set(p.Gf.Matrix4d(E.tolist()))
        prim.CreateAttribute("decafsim:imageWidth", T.Int, custom=True).Set(int(camera.width))
        prim.CreateAttribute("decafsim:imageHeight", T.Int, custom=True).Set(int(camera.height))

    def set_params(self, params: dict):
        """Author simulation parameters as ``decafsim:params:*`` (+ ``userProperties:`` mirror) on /World."""
        self._check_open()
        if not isinstance(params, dict):
            raise UsdError(f"set_params: params must be a dict, got {type(params).__name__}")
        params_to_prim(self._world, params)

    # ------------------------------------------------------------------ frames

    def _check_open(self):
        if self._closed:
            raise UsdError(f"WriterUSD for {self.path} is closed; create a new writer")

    def _check_vertices(self, name, V, n, frame=None):
        V = np.asarray(V, np.float32)
        if V.ndim != 2 or V.shape[1] != 3 or (n is not None and V.shape[0] != n) or V.shape[0] == 0:
            at = f" at frame {frame}" if frame is not None else ""
            raise UsdError(f"{name}{at} has shape {V.shape}, expected [{n if n is not None else 'vertex_count'}, 3]")
        geo.check_finite(name, V, frame=frame)
        return np.ascontiguousarray(V)

    def write_frame(self, frame: int, *, head_vertices, head_contact, head_rest=None, hand_vertices=None):
        """Write one frame at time code ``start_frame + frame``.

        Args:
            frame: integer frame counter, 0 for the first frame and consecutive after that.
            head_vertices: simulated head [m], float [head_vertex_count, 3].
            head_contact: contact labels, bool or 0/1 [head_vertex_count].
            head_rest: undeformed head this frame [m], [head_vertex_count, 3]; default the
                ``rest`` given to :meth:`set_head`.
            hand_vertices: hand [m], [hand_vertex_count, 3]; required when :meth:`set_hand` ran.
        """
        p = pxr()
        self._check_open()
        if self._head is None:
            raise UsdError("write_frame: call set_head(...) before the first frame")
        if not isinstance(frame, Integral) or isinstance(frame, bool):
            raise UsdError(f"write_frame: frame={frame!r} must be an integer frame counter, never float time")
        if frame != self.frame_count:
            raise UsdError(f"write_frame: got frame {frame}, expected {self.frame_count} (frames are consecutive from 0)")
        h = self._head
        n = h["n"]
        times = self._times(frame)
        V = self._check_vertices("head vertices", head_vertices, n, frame)
        contact = np.asarray(head_contact)
        if contact.shape != (n,):
            raise UsdError(f"head contact at frame {frame} has shape {contact.shape}, expected [{n}]")
        contact = contact.astype(np.float32)
        geo.check_finite("head contact", contact[:, None], frame=frame)
        mesh = h["mesh"]
        pv = p.UsdGeom.PrimvarsAPI(mesh)
        if head_rest is not None:
            rest = self._check_vertices("head rest", head_rest, n, frame)
            self._set(pv.GetPrimvar("rest"), p.Vt.Vec3fArray.FromNumpy(rest), times)
        elif h["rest"] is not None:
            rest = h["rest"]
        else:
            raise UsdError(f"write_frame {frame}: no head_rest given here or in set_head(rest=...)")
        if self._hand_faces is not None:
            if hand_vertices is None:
                raise UsdError(f"write_frame {frame}: set_hand ran, so hand_vertices are required")
            H = self._check_vertices("hand vertices", hand_vertices, self._hand_n, frame)
        self._set_points(mesh, V, h["faces"], times)
        disp = V - rest
        self._set(pv.GetPrimvar("contact"), p.Vt.FloatArray.FromNumpy(contact), times)
        self._set(pv.GetPrimvar("displacement"), p.Vt.Vec3fArray.FromNumpy(disp), times)
        if self.color_by == "displacement":
            self._disp_norms.append(np.linalg.norm(disp, axis=1))
        elif self.color_by == "contact":
            self._set_color(contact, 0.0, 1.0, times)
        if self._hand_faces is not None:
            self._set_points(self._hand, H, self._hand_faces, times)
        self.frame_count += 1

    # ------------------------------------------------------------------ finish

    def _finish_colors(self):
        if self.color_by != "displacement" or not self._disp_norms:
            return
        lo, hi = self.color_range or (0.0, max(float(max(d.max() for d in self._disp_norms)), 1e-12))
        for frame, d in enumerate(self._disp_norms):
            self._set_color(d, lo, hi, self._times(frame))

    def close(self) -> list[Path]:
        """Finish the stage and move the file(s) into place; returns the paths written (root first)."""
        p = pxr()
        self._check_open()
        if self.frame_count == 0:
            raise UsdError(f"WriterUSD for {self.path}: no frame was written; call write_frame at least once")
        self._finish_colors()
        end = self.start_frame + self.frame_count - 1
        layers = [self._root_layer] + ([self._data_layer] if self._data_layer is not self._root_layer else [])
        for layer in layers:
            author_layer_metadata(layer, fps=self.fps, start_time_code=self.start_frame, end_time_code=end)
        self._closed = True
        self._data = self._meta = self._world = self._head = self._hand = None  # release the stages
        if self.layout == "split":
            self._root_layer.subLayerPaths.append("./" + self.path.with_suffix(".usdc").name)
        folder = self.path.parent
        with tempfile.TemporaryDirectory(dir=folder, prefix=".decafsim-usd-") as tmp:
            tmp = Path(tmp)
            moves = []
            try:
                if self.layout == "split":
                    data_path = self.path.with_suffix(".usdc")
                    self._export(self._data_layer, tmp / data_path.name)
                    self._export(self._root_layer, tmp / self.path.name)
                    moves = [(tmp / data_path.name, data_path), (tmp / self.path.name, self.path)]
                elif self.path.suffix.lower() == ".usdz":
                    inner = tmp / (self.path.stem + ".usdc")
                    self._export(self._data_layer, inner)
                    if not _package_usdz(inner, tmp / self.path.name):
                        raise UsdError(f"WriterUSD: packaging {self.path} as usdz failed")
                    moves = [(tmp / self.path.name, self.path)]
                else:
                    self._export(self._data_layer, tmp / self.path.name)
                    moves = [(tmp / self.path.name, self.path)]
            except p.Tf.ErrorException as exc:
                raise UsdError(f"WriterUSD: writing {self.path} failed: {' '.join(str(exc).split())}") from None
            for src, dst in moves:
                os.replace(src, dst)
        for _, dst in moves:
            # a stage opened on the old file in this process keeps its layer in Sdf's registry;
            # reload it, or the next Usd.Stage.Open of this path would return the stale content
            cached = p.Sdf.Layer.Find(str(dst.resolve()))
            if cached is not None:
                cached.Reload(force=True)
        return [dst for _, dst in reversed(moves)]

    @staticmethod
    def _export(layer, path: Path):
        if not layer.Export(str(path)):
            raise UsdError(f"WriterUSD: could not write {path}")

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None and not self._closed:
            self.close()
        self._closed = True
        return False


def _package_usdz(src: Path, dst: Path) -> bool:
    """Package ``src`` (a .usdc) into the .usdz ``dst``."""
    UsdUtils = require("pxr.UsdUtils")
    return bool(UsdUtils.CreateNewUsdzPackage(pxr().Sdf.AssetPath(str(src)), str(dst)))


def write_recording(
    recording,
    path,
    *,
    color_by: str = "displacement",
    layout: str = "split",
    params: dict | None = None,
    start_frame: int | None = None,
    color_map: str = "viridis",
    color_range: tuple[float, float] | None = None,
    normals: bool = True,
) -> list[Path]:
    """Write a :class:`decafsim.sim.recording.Recording` to USD in one call.

    Args:
        recording: the frames, meshes, camera and parameters to write.
        path: ``demo.usda`` (``layout="split"`` also writes ``demo.usdc`` beside it), or with
            ``layout="single"`` one ``.usda``, ``.usdc``, ``.usd`` or ``.usdz`` file.
        color_by: displayColor from ``"displacement"`` (|offset| [m]), ``"stiffness"`` or ``"contact"``.
        layout: ``"split"`` or ``"single"``.
        params: extra simulation parameters, merged over ``recording.params`` (the keys of
            ``params`` win); authored as ``decafsim:params:*`` on /World.
        start_frame: time code of frame 0; default ``recording.start_frame``.
        color_map: ``"viridis"`` or ``"magma"``.
        color_range: (low, high) mapped to the ends of the colour map; None: automatic.
        normals: author per-frame vertex normals (on by default; NVIDIA's asset validator
            requires them on meshes with subdivisionScheme none).

    Returns:
        The paths written, the root layer first.

    Raises:
        UsdError: bad options, non-finite or mis-shaped data (naming the frame and vertex),
            or a write failure. Nothing is left on disk when it raises.
    """
    r = recording
    merged = dict(r.params or {})
    if params is not None:
        if not isinstance(params, dict):
            raise UsdError(f"write_recording: params must be a dict, got {type(params).__name__}")
        merged.update(params)
    w = WriterUSD(
        path,
        fps=r.fps,
        start_frame=r.start_frame if start_frame is None else start_frame,
        layout=layout,
        color_by=color_by,
        color_map=color_map,
        color_range=color_range,
        normals=normals,
    )
    static_rest = r.head_rest.ndim == 2
    w.set_head(faces=r.head_faces, stiffness=r.stiffness, rest=r.head_rest if static_rest else None)
    if r.skull_vertices is not None:
        w.set_skull(vertices=r.skull_vertices, faces=r.skull_faces)
    if r.hand_vertices is not None:
        w.set_hand(faces=r.hand_faces, vertex_count=r.hand_vertices.shape[1])
    if r.camera is not None:
        w.set_camera(r.camera)
    w.set_params(merged)
    for i in range(r.frame_count):
        w.write_frame(
            i,
            head_vertices=r.head_vertices[i],
            head_contact=r.head_contact[i],
            head_rest=None if static_rest else r.head_rest[i],
            hand_vertices=None if r.hand_vertices is None else r.hand_vertices[i],
        )
    return w.close()
