"""``decafsim view --live [SCENE]``: press the head yourself while the solver runs in the background.

:class:`LiveSolver` is the solver thread: the scenario's head (the embedded one by default) with
SSD stiffness and skull backing as in :func:`decafsim.sim.simulation.run_scenario`, and its hand
posed as at the scenario's first frame, then moved rigidly by whatever transform the page's
handle holds (``x -> R x + t`` of the first-frame hand). It steps ``fps`` frames per second of
wall time at most (each a frame of ``dt = 1 / fps``) and publishes the newest head; settings
(SSD exponent b, distance clamp, stiffness scale, stretch compliance range, substeps, iterations)
take effect between two frames.

:class:`LiveViewer` is the page: a transform handle at the fingertip (or at the wrist, to turn
the whole hand), the sliders, the colouring, and a record button that writes a run folder. A
display thread draws the newest published frame at its own rate: the page never waits on the
solver and the solver never waits on the page.
"""

import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..errors import SceneError
from .server import HeadScene, ViewerError, place_camera

__all__ = ["LiveSettings", "LiveSolver", "LiveViewer"]


@dataclass(frozen=True)
class LiveSettings:
    """What the sliders set.

    Attributes:
        exponent: SSD exponent b of Eq. 15. max_distance: SSD distance clamp [m].
        stiffness_scale: multiplies all stiffness (``Model.stiffness_scale``).
        stretch_compliance: (alpha at s = 1, alpha at s = 0) [m/N] of Eq. 17.
        substeps, iterations: solver settings (4 x 4: over 20 frames/s on two CPU cores, benchmarks/bench_view.py). fps: frames per second of wall time (dt = 1 / fps).
    """

    exponent: float = 4.0
    max_distance: float = 0.025
    stiffness_scale: float = 1.0
    stretch_compliance: tuple = (1.0e-4, 1.0e-1)
    substeps: int = 4
    iterations: int = 4
    fps: float = 50.0


@dataclass
class LiveFrame:
    """One published frame: head [n, 3] [m], hand [k, 3] [m] and its pose (rotation [3, 3], translation [3] [m]
    of the first-frame hand), contact [n] bool, its index and step time [s]."""

    index: int
    head: np.ndarray
    hand: np.ndarray
    hand_pose: tuple
    contact: np.ndarray
    step_s: float


def _rotation_of(wxyz) -> np.ndarray:
    w, x, y, z = (float(c) for c in np.asarray(wxyz, np.float64) / max(np.linalg.norm(wxyz), 1e-30))
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


class LiveSolver:
    """The head of ``scenario`` pressed by a rigidly moved hand, stepped in a background thread.

    Args:
        scenario: a :class:`~decafsim.sim.scenario.Scenario` (surface head; SSD, uniform or file stiffness).
        device: Warp device ("cpu", "cuda").
        settings: the starting :class:`LiveSettings` (exponent and clamp from the scenario when it gives them).

    Attributes:
        head: the HeadAsset; hand_faces: int [f, 3]; tip, wrist: the first-frame fingertip and wrist [m];
        steps: frames stepped; stiffness: the current per-vertex s [n].
    """

    def __init__(self, scenario, *, device=None, settings: LiveSettings | None = None):
        import warp as wp

        from ..assets import default_hand
        from ..solvers import SolverXPBD
        from ..sim.scene import SceneBuilder
        from ..sim.simulation import SKULL_CLEARANCE, hand_trajectory, load_scene_head, scene_stiffness, skull_backing_weights

        if scenario.head.get("volumetric"):
            raise SceneError(f"{scenario.source}: live pressing runs the surface head; set head.volumetric: false")
        wp.init()
        self.device = wp.get_device(device)
        self.scenario = scenario
        stiff = scenario.stiffness
        base = settings or LiveSettings()
        self.settings = replace(base, exponent=float(stiff.get("exponent", base.exponent)),
                                max_distance=float(stiff.get("max_distance") or base.max_distance))
        self.ssd = stiff["kind"] == "ssd"
        self.head = load_scene_head(scenario)
        smap = scene_stiffness(scenario, self.head, device=self.device)
        self.stiffness = np.asarray(smap.stiffness, np.float32)
        hand_model = default_hand(scenario.hand["side"])
        first = hand_trajectory(replace(scenario, frames=1), self.head, hand_model)[0]
        self.hand_faces = hand_model.faces
        self._pose0 = first
        self.tip = np.asarray(first.joints[{"thumb": 4, "index": 8, "middle": 12, "ring": 16, "pinky": 20}[scenario.hand["finger"]]], np.float64)
        self.wrist = np.asarray(first.joints[0], np.float64)
        self._track_scale = float(scenario.solver["track_scale"])
        self._backing = skull_backing_weights
        builder = SceneBuilder()
        builder.add_head(self.head.V, self.head.F, stiffness=smap, pinned=self.head.regions["neck"],
                         track_weight=skull_backing_weights(smap, scale=self._track_scale))
        if scenario.head.get("skull_collision", True):
            builder.add_mesh_collider(self.head.skull_V, self.head.skull_F, thickness=SKULL_CLEARANCE)
        builder.add_hand(capsule_count=first.capsule_a.shape[0], smooth=hand_model.sdf_smooth)
        self.model = builder.finalize(device=self.device)
        self._logs = self.model.elem_log_alpha.numpy()
        self._solver_class = SolverXPBD
        self._states = [self.model.state(), self.model.state()]
        self.control = self.model.control()
        self._transform = (np.eye(3), np.zeros(3))
        self._pending = None
        self._lock = threading.Lock()
        self._latest = None
        self._recording = None
        self.steps = 0
        self.step_rate = 0.0  # frames stepped per second of wall time, over the last second
        self._stop = threading.Event()
        self._thread = None
        self._apply(self.settings, first_time=True)
        self.control.set_hand(*self._hand_now()[1:], teleport=True)

    # -- inputs (any thread) ----------------------------------------------------------------
    def set_transform(self, rotation, translation):
        """Move the hand: ``x -> rotation @ x + translation`` of the first-frame hand (rotation [3, 3], translation [3] [m])."""
        with self._lock:
            self._transform = (np.asarray(rotation, np.float64).reshape(3, 3), np.asarray(translation, np.float64).reshape(3))

    def update(self, **changes) -> LiveSettings:
        """Change settings (fields of :class:`LiveSettings`); they apply before the next frame."""
        with self._lock:
            self._pending = replace(self._pending or self.settings, **changes)
            return self._pending

    def latest(self) -> LiveFrame | None:
        """The newest published frame (None before the first)."""
        return self._latest

    # -- the solver thread ------------------------------------------------------------------
    def _apply(self, s: LiveSettings, *, first_time=False):
        from .. import stiffness as st

        old = self.settings
        if not (s.substeps >= 1 and s.iterations >= 1 and s.fps > 0):
            raise ViewerError(f"substeps {s.substeps} and iterations {s.iterations} must be >= 1 and fps {s.fps} > 0")
        if self.ssd and (first_time or (s.exponent, s.max_distance) != (old.exponent, old.max_distance)):
            smap = st.ssd_stiffness(self.head.V, self.head.F, self.head.skull_V, self.head.skull_F, exponent=s.exponent,
                                    max_distance=s.max_distance, device=self.device)
            self.stiffness = np.asarray(smap.stiffness, np.float32)
            self.model.vertex_stiffness.assign(self.stiffness)
            self.control.track_weight.assign(self._backing(smap, scale=self._track_scale).astype(np.float32))
        if first_time or s.stiffness_scale != old.stiffness_scale:
            self.model.stiffness_scale.assign(np.array([s.stiffness_scale], np.float32))
        if first_time or tuple(s.stretch_compliance) != tuple(old.stretch_compliance):
            stiff, soft = (float(a) for a in s.stretch_compliance)
            if not 0.0 < stiff <= soft:
                raise ViewerError(f"stretch compliance range needs 0 < alpha(s=1) <= alpha(s=0), got ({stiff}, {soft})")
            logs = self._logs.copy()
            logs[:, 0], logs[:, 1] = np.log(stiff), np.log(soft)
            self.model.elem_log_alpha.assign(logs)
        if first_time or (s.substeps, s.iterations) != (old.substeps, old.iterations):
            self.solver = self._solver_class(self.model, substeps=s.substeps, iterations=s.iterations,
                                             damping=float(self.scenario.solver["damping"]))
        self.settings = s

    def _hand_now(self):
        with self._lock:
            R, t = self._transform
        p = self._pose0
        move = lambda x: (np.asarray(x, np.float64) @ R.T + t).astype(np.float32)  # noqa: E731
        return move(p.vertices), move(p.capsule_a), move(p.capsule_b), p.capsule_radius

    def step(self) -> LiveFrame:
        """Step one frame with the current hand and settings and publish it."""
        import warp as wp

        from ..sim.simulation import CONTACT_DISTANCE
        from ..solvers import hand_distance

        with self._lock:
            pending, self._pending = self._pending, None
        if pending is not None:
            self._apply(pending)
        pose = self._transform
        hand, a, b, radius = self._hand_now()
        self.control.set_hand(a, b, radius)
        state_in, state_out = self._states
        t0 = time.perf_counter()
        self.solver.step(state_in, state_out, self.control, 1.0 / self.settings.fps)
        wp.synchronize_device(self.device)
        elapsed = time.perf_counter() - t0
        self._states = [state_out, state_in]
        q = state_out.q.numpy().copy()  # on the CPU numpy() is a view of the state, reused two frames on
        contact = hand_distance(self.model, self.control, state_out.q) <= CONTACT_DISTANCE
        frame = LiveFrame(self.steps, q, hand, pose, contact, elapsed)
        self.steps += 1
        self._latest = frame
        if self._recording is not None:
            self._recording.append((frame, self.stiffness))
        return frame

    def _run(self):
        window = []
        while not self._stop.is_set():
            start = time.perf_counter()
            self.step()
            window = [t for t in window if t > start - 1.0] + [start]
            self.step_rate = len(window) / max(1e-3, min(1.0, time.perf_counter() - window[0])) if len(window) > 1 else 0.0
            rest = 1.0 / self.settings.fps - (time.perf_counter() - start)
            if rest > 0:
                self._stop.wait(rest)

    def start(self):
        """Run :meth:`step` in a daemon thread, at most ``settings.fps`` frames per second."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="decafsim-live-solver", daemon=True)
            self._thread.start()

    def stop(self):
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
            self._thread = None

    # -- recording ---------------------------------------------------------------------------
    def start_recording(self):
        """Keep every frame stepped from now on (for :meth:`stop_recording`)."""
        self._recording = []

    @property
    def recording_frames(self) -> int:
        return 0 if self._recording is None else len(self._recording)

    def stop_recording(self):
        """The frames kept since :meth:`start_recording` as a :class:`~decafsim.sim.recording.Recording` (None if none)."""
        from .. import __version__
        from ..sim.recording import Recording

        kept, self._recording = self._recording, None
        if not kept:
            return None
        frames = [f for f, _ in kept]
        s = self.settings
        params = {"source": "decafsim view --live", "scenario": self.scenario.to_dict(), "stiffness_kind": self.scenario.stiffness["kind"],
                  "ssd_exponent": s.exponent, "max_distance": s.max_distance, "stiffness_scale": s.stiffness_scale,
                  "stretch_compliance": list(s.stretch_compliance), "substeps": s.substeps, "iterations": s.iterations,
                  "device": str(self.device), "decafsim_version": __version__}
        return Recording(
            fps=s.fps, head_faces=self.head.F, head_rest=np.asarray(self.head.V, np.float32),
            head_vertices=np.stack([f.head for f in frames]), head_contact=np.stack([f.contact for f in frames]),
            stiffness=kept[-1][1], hand_faces=self.hand_faces, hand_vertices=np.stack([f.hand for f in frames]),
            skull_vertices=self.head.skull_V, skull_faces=self.head.skull_F, params=params)


class LiveViewer:
    """The live page: the :class:`LiveSolver` shown and steered in a viser server.

    Args:
        server: a ``viser.ViserServer``; solver: a :class:`LiveSolver` (started here).
        write_run: ``f(recording, folder) -> list of paths`` for the record button (the command passes
            one that writes ``live_frames.npz``, ``live.usda`` and ``summary.json``); out: folder of the takes.
        display_hz: the most head pictures sent to the page per second.
    """

    def __init__(self, server, solver: LiveSolver, *, write_run=None, out="decafsim-live", display_hz: float = 25.0):
        self.server, self.solver = server, solver
        self.write_run, self.out = write_run, Path(out)
        self.display_hz = float(display_hz)
        self.scene = HeadScene(server, solver.head.F, hand_faces=solver.hand_faces, skull=(solver.head.skull_V, solver.head.skull_F))
        self.scene.displacement_max_mm = 10.0
        self.field = "displacement"
        self.shown = -1  # index of the solver frame on the page
        self.display_rate = 0.0
        self.takes = []
        self._pivot_name = "fingertip"
        self._handle_lock = threading.RLock()
        self._stop = threading.Event()
        self._build()
        solver.start()
        self._display = threading.Thread(target=self._display_loop, name="decafsim-live-display", daemon=True)
        self._display.start()

    def _build(self):
        gui, scene, s = self.server.gui, self.server.scene, self.solver.settings
        gui.configure_theme(control_width="large", dark_mode=False, show_logo=False)
        gui.add_markdown(f"**decafsim view --live** `{self.solver.scenario.source}`  \ndrag the handle at the fingertip; "
                         f"{len(self.solver.head.V)} vertices on {self.solver.device}")
        self.status = gui.add_markdown("")
        with gui.add_folder("Hand"):
            self.mode = gui.add_dropdown("handle at", options=("fingertip", "wrist"), initial_value="fingertip")
            self.reset = gui.add_button("reset hand")
        with gui.add_folder("Stiffness"):
            self.exponent = gui.add_slider("SSD exponent b", min=0.5, max=12.0, step=0.5, initial_value=s.exponent, disabled=not self.solver.ssd)
            self.clamp = gui.add_slider("SSD clamp [mm]", min=5.0, max=60.0, step=1.0, initial_value=s.max_distance * 1e3, disabled=not self.solver.ssd)
            self.scale = gui.add_slider("stiffness scale", min=0.1, max=10.0, step=0.1, initial_value=s.stiffness_scale)
            lo, hi = (float(np.log10(a)) for a in s.stretch_compliance)
            self.compliance = gui.add_multi_slider("log10 stretch compliance [m/N] (s=1, s=0)", min=-7.0, max=1.0, step=0.25,
                                                   initial_value=(lo, hi), min_range=0.0)
        with gui.add_folder("Solver"):
            self.substeps = gui.add_slider("substeps", min=1, max=20, step=1, initial_value=s.substeps)
            self.iterations = gui.add_slider("iterations", min=1, max=20, step=1, initial_value=s.iterations)
        with gui.add_folder("Colour"):
            self.color_by = gui.add_dropdown("colour by", options=("displacement", "stiffness", "contact"), initial_value="displacement")
            self.range_mm = gui.add_slider("|displacement| range [mm]", min=1.0, max=30.0, step=1.0, initial_value=10.0)
            self.scene.colorbar(gui, "displacement")
            self.skull_box = gui.add_checkbox("skull", initial_value=False)
        with gui.add_folder("Record"):
            self.record = gui.add_button("record")
            self.record_info = gui.add_markdown("*not recording*")
        self.handle = scene.add_transform_controls("/grab", scale=0.05, position=self.solver.tip, depth_test=False)
        self.handle.on_update(lambda _: self._from_handle())
        self.mode.on_update(lambda _: self._place_handle())
        self.reset.on_click(lambda _: self.reset_hand())
        self.exponent.on_update(lambda _: self.solver.update(exponent=float(self.exponent.value)))
        self.clamp.on_update(lambda _: self.solver.update(max_distance=float(self.clamp.value) * 1e-3))
        self.scale.on_update(lambda _: self.solver.update(stiffness_scale=float(self.scale.value)))
        self.compliance.on_update(lambda _: self.solver.update(stretch_compliance=tuple(10.0 ** float(v) for v in self.compliance.value)))
        self.substeps.on_update(lambda _: self.solver.update(substeps=int(self.substeps.value)))
        self.iterations.on_update(lambda _: self.solver.update(iterations=int(self.iterations.value)))
        self.color_by.on_update(lambda _: self._set_field(self.color_by.value))
        self.range_mm.on_update(lambda _: self._set_range(float(self.range_mm.value)))
        self.skull_box.on_update(lambda _: setattr(self.scene.skull, "visible", bool(self.skull_box.value)))
        self.record.on_click(lambda _: self.toggle_recording())
        place_camera(self.server, self.solver.head.V)

    def _pivot(self) -> np.ndarray:
        return self.solver.tip if self._pivot_name == "fingertip" else self.solver.wrist

    def _from_handle(self):
        """The hand transform from the handle: rotation R = the handle's, translation so the pivot sits at the handle."""
        with self._handle_lock:
            R = _rotation_of(self.handle.wxyz)
            self.solver.set_transform(R, np.asarray(self.handle.position, np.float64) - R @ self._pivot())

    def _place_handle(self):
        with self._handle_lock:
            R, t = self.solver._transform
            self._pivot_name = self.mode.value
            self.handle.position = R @ self._pivot() + t

    def reset_hand(self):
        """The hand back at the scenario's first frame."""
        with self._handle_lock:
            self.solver.set_transform(np.eye(3), np.zeros(3))
            self.handle.wxyz = (1.0, 0.0, 0.0, 0.0)
            self.handle.position = self._pivot()

    def _set_field(self, field):
        self.field = field
        self.scene.colorbar(self.server.gui, field)
        self.shown = -1

    def _set_range(self, mm):
        self.scene.displacement_max_mm = mm
        self.scene.colorbar(self.server.gui, self.field)
        self.shown = -1

    def toggle_recording(self):
        """Start recording, or stop and write the take to ``<out>/take_NNN`` in a background thread."""
        if self.solver._recording is None:
            self.solver.start_recording()
            self.record.label = "stop and save"
            return None
        recording = self.solver.stop_recording()
        self.record.label = "record"
        if recording is None:
            self.record_info.content = "*nothing recorded*"
            return None
        folder = self.out / f"take_{len(list(self.out.glob('take_*'))) + 1:03d}" if self.out.exists() else self.out / "take_001"
        self.record_info.content = f"writing {recording.frame_count} frames to `{folder}` ..."

        def write():
            try:
                paths = self.write_run(recording, folder) if self.write_run else (folder.mkdir(parents=True, exist_ok=True)
                                                                                  or recording.save(folder / "live_frames.npz"))
                self.record_info.content = f"wrote {recording.frame_count} frames to `{folder}`"
                self.takes.append((folder, paths))
            except Exception as exc:  # shown on the page; the solver keeps running
                self.record_info.content = f"**could not write** `{folder}`: {exc}"

        writer = threading.Thread(target=write, name="decafsim-live-writer", daemon=True)
        writer.start()
        return writer

    def _values(self, frame):
        if self.field == "stiffness":
            return self.solver.stiffness
        if self.field == "contact":
            return frame.contact
        return np.linalg.norm(frame.head - self.solver.head.V, axis=1) * 1e3

    def _changed(self, frame, last) -> bool:
        """Whether ``frame`` looks different from the frame ``last`` on the page (head moved by more than
        1 um, hand moved, or the colouring changed): a head at rest sends nothing."""
        if last is None or self.shown < 0:
            return True
        if not all(np.array_equal(a, b) for a, b in zip(frame.hand_pose, last.hand_pose)):
            return True
        return float(np.abs(frame.head - last.head).max()) > 1.0e-6 or not np.array_equal(frame.contact, last.contact)

    def _display_loop(self):
        shown_at, last, status_at = [], None, 0.0
        while not self._stop.is_set():
            start = time.perf_counter()
            self._from_handle()  # the handle as the page (a drag) or the server API last set it
            frame = self.solver.latest()
            if frame is not None and frame.index != getattr(last, "index", -1) and self._changed(frame, last):
                self.scene.show(frame.head, self.scene.colors(self.field, self._values(frame)), self.solver._pose0.vertices,
                                hand_pose=frame.hand_pose)
                self.shown, last = frame.index, frame
                shown_at = [t for t in shown_at if t > start - 1.0] + [start]
                span = min(1.0, time.perf_counter() - shown_at[0])
                self.display_rate = len(shown_at) / span if len(shown_at) > 1 and span > 0 else 0.0
            if frame is not None and start - status_at > 0.5:  # the numbers twice a second, also while at rest
                status_at = start
                if not shown_at or shown_at[-1] < start - 1.0:
                    self.display_rate = 0.0
                disp = np.linalg.norm(frame.head - self.solver.head.V, axis=1).max() * 1e3
                self.status.content = (f"solver **{self.solver.step_rate:.0f}** frames/s ({frame.step_s * 1e3:.1f} ms/step) · "
                                       f"page **{self.display_rate:.0f}** frames/s  \nmax |displacement| {disp:.2f} mm · "
                                       f"{int(frame.contact.sum())} vertices in contact")
            if self.solver.recording_frames:
                self.record_info.content = f"recording: {self.solver.recording_frames} frames"
            self._stop.wait(max(0.0, 1.0 / self.display_hz - (time.perf_counter() - start)))

    def close(self):
        self._stop.set()
        self._display.join(timeout=5.0)
        self.solver.stop()
