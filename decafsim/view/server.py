"""The viser page of ``decafsim view``: the head, hand and skull of a :class:`~decafsim.view.loaders.ViewData`.

viser (MIT, nerfstudio-project/viser) serves a three.js page from Python over a websocket: it runs
on a headless GPU machine and is used from a laptop browser, and its scene and GUI are plain
Python handles. The scene is in decafsim's frame (metres, Y up, face along +Z).

:class:`HeadScene` draws the meshes and the colouring (shared with the live mode);
:class:`RecordingViewer` adds the timeline (play / pause / scrub at the recording's frame rate),
the colour choice, the episode camera and images, and the vertex information on click.
"""

import contextlib
import io
import socket
import threading
import time

import numpy as np

from ..errors import DecafsimError
from .glb import colorbar_image, colormap_rgb, mesh_glb
from .loaders import COLOR_FIELDS, ViewData

__all__ = ["ViewerError", "HeadScene", "RecordingViewer", "start_server", "stop_server", "camera_pose", "place_camera", "pick_vertex"]

SKIN_RGB = np.array([0.86, 0.67, 0.55])
CONTACT_RGB = np.array([0.85, 0.12, 0.10])
HAND_RGB = (205, 150, 120)
SKULL_RGB = (235, 228, 210)
SKIN_BELOW_MM = 0.5
"""Coloured by |displacement|, vertices that moved less than this [mm] blend into skin colour."""


class ViewerError(DecafsimError):
    """The viewer cannot start (port in use, no browser for a screenshot) or was misused."""


def start_server(host: str, port: int, *, quiet: bool = True):
    """A ``viser.ViserServer`` on exactly (host, port); port 0 picks a free one.

    Raises:
        ViewerError: the port is in use (viser itself would silently move to the next one).
    """
    from .._optional import require

    viser = require("viser")
    if port:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
            try:
                probe.bind((host if host not in ("", "0.0.0.0") else "0.0.0.0", int(port)))
            except OSError as exc:
                raise ViewerError(f"port {port} on {host} is in use ({exc.strerror}); pick another with --port") from None
    with contextlib.redirect_stdout(io.StringIO()):  # viser prints its address table whatever `verbose` says
        server = viser.ViserServer(host=host, port=int(port), verbose=not quiet)
    if port and server.get_port() != int(port):
        stop_server(server)
        raise ViewerError(f"port {port} on {host} is in use; pick another with --port")
    server.scene.set_up_direction("+y")
    return server


def stop_server(server) -> None:
    """Stop a server of :func:`start_server` (without viser's "Server stopped" line)."""
    with contextlib.redirect_stdout(io.StringIO()):
        server.stop()


def camera_pose(camera):
    """(position [m], look_at [m], up, vertical fov [rad]) of an OpenCV :class:`~decafsim.sim.recording.Camera`."""
    E = np.asarray(camera.world_to_camera, np.float64)
    R, t = E[:3, :3], E[:3, 3]
    centre = -R.T @ t
    forward, up = R.T @ np.array([0.0, 0.0, 1.0]), -(R.T @ np.array([0.0, 1.0, 0.0]))
    fov = 2.0 * np.arctan(0.5 * camera.height / float(camera.K[1, 1]))
    return centre, centre + 0.5 * forward, up, float(fov)


def place_camera(server, head_vertices, eye=None, *, distance: float = 0.6, fov_deg: float = 35.0, pan: float = 0.06):
    """Point the page's camera at the head's centre from ``distance`` [m] along the direction of ``eye``
    [m] (a recorded camera's centre), or from the front-left of the face; vertical field of view ``fov_deg``.
    The view is panned ``pan`` [m] to the right, so the head sits left of the control panel."""
    centre = np.asarray(head_vertices, np.float64).mean(axis=0)
    direction = np.array([0.45, 0.1, 0.89]) if eye is None else np.asarray(eye, np.float64) - centre
    direction = direction / max(np.linalg.norm(direction), 1e-12)
    up = np.array([0.0, 1.0, 0.0])
    right = np.cross(-direction, up)
    right = right / max(np.linalg.norm(right), 1e-12)
    target = centre + pan * right
    cam = server.initial_camera
    cam.position, cam.look_at, cam.up, cam.fov = target + distance * direction, target, up, np.radians(fov_deg)


def pick_vertex(vertices, faces, origin, direction):
    """Vertex of the triangle a ray hits first (Moller-Trumbore), nearest the hit point; None on a miss.

    Args:
        vertices: [n, 3] [m]; faces: int [f, 3]; origin [3] [m]; direction [3] (any length).
    """
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces)
    o, d = np.asarray(origin, np.float64), np.asarray(direction, np.float64)
    d = d / max(np.linalg.norm(d), 1e-30)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    e1, e2 = b - a, c - a
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > 1e-18
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = o - a
    u = np.einsum("ij,ij->i", s, p) * inv
    q = np.cross(s, e1)
    v = (q @ d) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    if not hit.any():
        return None
    k = int(np.flatnonzero(hit)[np.argmin(t[hit])])
    point = o + t[k] * d
    corners = F[k]
    return int(corners[np.argmin(np.linalg.norm(V[corners] - point, axis=1))])


class HeadScene:
    """Head (GLB, coloured per vertex), hand, skull and colour bar in a viser server.

    Args:
        server: a ``viser.ViserServer``.
        faces: head triangles, int [f, 3]; hand_faces / skull (V, F): optional meshes.
    """

    def __init__(self, server, faces, *, hand_faces=None, skull=None):
        self.server = server
        self.faces = np.asarray(faces, np.int32)
        self.hand_faces = None if hand_faces is None else np.asarray(hand_faces, np.int32)
        self.head = None
        self.hand = None
        self.skull = None
        self.updates = 0  # head pictures sent to the browser
        if skull is not None and skull[0] is not None:
            self.skull = server.scene.add_mesh_simple("/skull", np.asarray(skull[0], np.float32), np.asarray(skull[1], np.int32),
                                                      color=SKULL_RGB, opacity=0.6, visible=False)
        server.scene.add_light_directional("/light", color=(255, 255, 255), intensity=1.6,
                                           position=(0.3, 0.5, 0.8))
        self._bar = None
        self._bar_key = None

    def colors(self, field: str, values) -> np.ndarray:
        """sRGB per vertex [n, 3] of ``values`` for colour ``field`` ("displacement" [mm], "stiffness", "contact")."""
        values = np.asarray(values)
        if field == "contact":
            return np.where(values.astype(bool)[:, None], CONTACT_RGB, SKIN_RGB)
        vmax = self.range(field)[1]
        rgb = colormap_rgb(values, vmin=0.0, vmax=vmax)
        if field == "displacement":  # skin where the tissue has not moved, as the demo's scene.png
            weight = np.clip(values / SKIN_BELOW_MM, 0.0, 1.0)[:, None]
            rgb = (1.0 - weight) * SKIN_RGB + weight * rgb
        return rgb

    def range(self, field: str):
        return (0.0, self.displacement_max_mm) if field == "displacement" else (0.0, 1.0)

    displacement_max_mm = 1.0
    """Top of the |displacement| colour bar [mm]."""

    def colorbar(self, gui, field: str):
        """Show the colour bar of ``field`` in ``gui`` (once per field and range)."""
        key = (field, self.range(field))
        if key == self._bar_key:
            return
        if field == "contact":
            image = np.empty((20, 256, 3), np.uint8)
            image[:, :128], image[:, 128:] = (SKIN_RGB * 255).astype(np.uint8), (CONTACT_RGB * 255).astype(np.uint8)
            label = "skin | in contact (within 5 mm of the hand)"
        else:
            label = f"|displacement| [mm] (skin below {SKIN_BELOW_MM} mm)" if field == "displacement" else "SSD stiffness s"
            image = colorbar_image(vmin=key[1][0], vmax=key[1][1], label=label)
        if self._bar is None:
            self._bar = gui.add_image(image, label=None, format="png")
            self._bar_text = gui.add_markdown(f"*{label}*" if field == "contact" else "")
        else:
            self._bar.image = image
            self._bar_text.content = f"*{label}*" if field == "contact" else ""
        self._bar_key = key

    def show(self, vertices, colors, hand_vertices=None, *, hand_pose=None):
        """Draw the head at ``vertices`` [n, 3] [m] with sRGB ``colors`` [n, 3], and the hand: its vertices
        [k, 3] [m] (a recording), or ``hand_pose`` = (rotation [3, 3], translation [3] [m]) of the hand
        ``hand_vertices`` given once (the live mode moves a rigid hand: only its pose travels)."""
        data = mesh_glb(vertices, self.faces, colors)
        with self.server.atomic():
            if self.head is None:
                self.head = self.server.scene.add_glb("/head", data)
            else:
                self.head.glb_data = data
            if hand_vertices is not None and self.hand_faces is not None and (self.hand is None or hand_pose is None):
                hv = np.asarray(hand_vertices, np.float32)
                if self.hand is None:
                    self.hand = self.server.scene.add_mesh_simple("/hand", hv, self.hand_faces, color=HAND_RGB)
                else:
                    self.hand.vertices = hv
            if hand_pose is not None and self.hand is not None:
                from .._optional import require

                R, t = hand_pose
                self.hand.wxyz = require("viser.transforms").SO3.from_matrix(np.asarray(R, np.float64)).wxyz
                self.hand.position = np.asarray(t, np.float64)
        self.updates += 1


class RecordingViewer:
    """The page of one recording: scene, timeline, colouring, camera, images, vertex info.

    Attributes:
        frame: the frame drawn now; field: the colouring; scene: the :class:`HeadScene`.
    """

    def __init__(self, server, view: ViewData):
        self.server = server
        self.view = view
        rec = view.recording
        self._lock = threading.Lock()
        self._disp_mm = view.displacement_mm()
        self.frame = 0
        self.field = "displacement"
        skull = (rec.skull_vertices, rec.skull_faces) if rec.skull_vertices is not None else None
        self.scene = HeadScene(server, rec.head_faces, hand_faces=rec.hand_faces, skull=skull)
        self.scene.displacement_max_mm = max(float(self._disp_mm.max()), 0.5)
        self._marker = None
        self._stop = threading.Event()
        self._build_gui()
        self._place_camera()
        self.show(0)
        self._player = threading.Thread(target=self._play_loop, name="decafsim-view-player", daemon=True)
        self._player.start()

    def fields(self) -> list:
        return [f for f in COLOR_FIELDS if f != "stiffness" or self.view.has_stiffness]

    def _build_gui(self):
        gui, view = self.server.gui, self.view
        T, fps = view.frame_count, view.recording.fps
        gui.configure_theme(control_width="large", dark_mode=False, show_logo=False)
        gui.add_markdown(f"**decafsim view** `{view.source}`  \n{T} frames at {fps:g} fps, {view.recording.vertex_count} vertices")
        with gui.add_folder("Timeline"):
            self.slider = gui.add_slider("frame", min=0, max=max(T - 1, 1), step=1, initial_value=0, disabled=T < 2)
            self.play = gui.add_checkbox("play", initial_value=False)
            self.speed = gui.add_slider("speed", min=0.1, max=2.0, step=0.1, initial_value=1.0)
            self.frame_info = gui.add_markdown("")
        with gui.add_folder("Colour"):
            self.color_by = gui.add_dropdown("colour by", options=tuple(self.fields()), initial_value="displacement")
            self.scene.colorbar(gui, "displacement")
        with gui.add_folder("Show"):
            self.skull_box = gui.add_checkbox("skull", initial_value=False, disabled=self.scene.skull is None)
            self.hand_box = gui.add_checkbox("hand", initial_value=True)
        self.vertex_info = gui.add_markdown("*click the head for vertex information*")
        self._images = {}
        if view.images:
            with gui.add_folder("Images"):
                for kind, stack in view.images.items():
                    self._images[kind] = gui.add_image(stack[0], label=kind, format="jpeg")
        self.slider.on_update(lambda _: self.show(int(self.slider.value)))
        self.color_by.on_update(lambda _: self.set_field(self.color_by.value))
        self.skull_box.on_update(lambda _: self._set_visible(self.scene.skull, self.skull_box.value))
        self.hand_box.on_update(lambda _: self._set_visible(self.scene.hand, self.hand_box.value))
        self.server.scene.on_click()(self._on_click)

    @staticmethod
    def _set_visible(handle, visible):
        if handle is not None:
            handle.visible = bool(visible)

    def _place_camera(self):
        view = self.view
        camera = view.camera(0)
        place_camera(self.server, view.rest(0), None if camera is None else camera_pose(camera)[0])
        self._frustum = None
        if view.cameras:
            c = view.cameras[0]
            wxyz, position = self._camera_node(c)
            image = view.images.get("rgb")
            self._frustum = self.server.scene.add_camera_frustum(
                "/camera", fov=camera_pose(c)[3], aspect=c.width / c.height, scale=0.08, color=(60, 60, 60),
                image=None if image is None else image[0], wxyz=wxyz, position=position)

    @staticmethod
    def _camera_node(camera):
        """(wxyz, position [m]) of a camera's frustum node: camera-to-world, OpenCV axes as viser's frustums."""
        from .._optional import require

        E = np.asarray(camera.world_to_camera, np.float64)
        return require("viser.transforms").SO3.from_matrix(E[:3, :3].T).wxyz, -E[:3, :3].T @ E[:3, 3]

    def set_field(self, field: str):
        """Colour the head by ``field`` (one of :meth:`fields`) and redraw."""
        if field not in self.fields():
            raise ViewerError(f"cannot colour by {field!r}; choose one of {self.fields()}")
        self.field = field
        self.scene.colorbar(self.server.gui, field)
        self.show(self.frame)

    def values(self, frame: int) -> np.ndarray:
        """The per-vertex values of the current colouring at ``frame``."""
        rec = self.view.recording
        if self.field == "stiffness":
            return rec.stiffness
        if self.field == "contact":
            return rec.head_contact[frame]
        return self._disp_mm[frame]

    def show(self, frame: int):
        """Draw ``frame`` (clipped to the recording)."""
        rec, view = self.view.recording, self.view
        frame = int(np.clip(frame, 0, view.frame_count - 1))
        with self._lock:
            self.frame = frame
            hand = rec.hand_vertices[frame] if rec.hand_vertices is not None else None
            self.scene.show(rec.head_vertices[frame], self.scene.colors(self.field, self.values(frame)), hand)
            self.frame_info.content = (
                f"frame **{frame}** of {view.frame_count} · t = {frame / rec.fps:.3f} s  \n"
                f"max |displacement| {self._disp_mm[frame].max():.2f} mm · {int(rec.head_contact[frame].sum())} vertices in contact")
            for kind, handle in self._images.items():
                handle.image = view.images[kind][frame]
            if self._frustum is not None:
                self._frustum.wxyz, self._frustum.position = self._camera_node(view.cameras[frame])
                if "rgb" in view.images:
                    self._frustum.image = view.images["rgb"][frame]

    def describe_vertex(self, vertex: int, frame: int) -> str:
        """One markdown line about ``vertex`` at ``frame``: stiffness, |displacement| [mm], contact, position."""
        rec = self.view.recording
        x = rec.head_vertices[frame, vertex] * 1e3
        parts = [f"vertex **{vertex}** at frame {frame}", f"|displacement| {self._disp_mm[frame, vertex]:.3f} mm"]
        if self.view.has_stiffness:
            parts.append(f"stiffness s {rec.stiffness[vertex]:.3f}")
        parts.append("in contact" if rec.head_contact[frame, vertex] else "not in contact")
        parts.append(f"x = ({x[0]:.1f}, {x[1]:.1f}, {x[2]:.1f}) mm")
        return " · ".join(parts)

    def _on_click(self, event):
        frame = self.frame
        vertex = pick_vertex(self.view.recording.head_vertices[frame], self.view.recording.head_faces,
                             event.ray_origin, event.ray_direction)
        if vertex is None:
            self.vertex_info.content = "*no head vertex under the click*"
            return
        self.vertex_info.content = self.describe_vertex(vertex, frame)
        position = self.view.recording.head_vertices[frame, vertex]
        if self._marker is None:
            self._marker = self.server.scene.add_icosphere("/picked", radius=0.0015, color=(255, 40, 40), position=position)
        else:
            self._marker.position = position

    def _play_loop(self):
        last = time.perf_counter()
        while not self._stop.is_set():
            fps = self.view.recording.fps * float(self.speed.value)
            time.sleep(max(0.002, 0.25 / fps))
            now = time.perf_counter()
            if not self.play.value or self.view.frame_count < 2:
                last = now
                continue
            if now - last >= 1.0 / fps:
                last = now
                self.slider.value = (self.frame + 1) % self.view.frame_count  # on_update draws it

    def close(self):
        self._stop.set()
        self._player.join(timeout=2.0)
