"""A simulated sequence as plain numpy arrays: what the solver hands to USD, datasets and plots.

``Recording`` is the single exchange type between the simulation and its writers
(``decafsim.usd``, ``decafsim.data.dataset``, pictures): every writer takes one and nothing
else, so a new output format never reaches into the solver.
"""

import json
import os
import zipfile
from dataclasses import dataclass, field

import numpy as np

from ..errors import DatasetError, ShapeError

__all__ = ["Recording", "Camera"]


@dataclass
class Camera:
    """Pinhole camera, OpenCV convention (x right, y down, z forward).

    Attributes:
        K: intrinsics [px], float64 [3, 3].
        world_to_camera: extrinsics, float64 [4, 4] mapping world points [m] to camera points [m].
        width, height: image size [px].
    """

    K: np.ndarray
    world_to_camera: np.ndarray
    width: int
    height: int


@dataclass
class Recording:
    """Frames of one hand-face scene.

    Attributes:
        fps: frame rate [1/s].
        head_faces: int32 [head_face_count, 3].
        head_rest: undeformed head vertices per frame [m] (the kinematic reference),
            float32 [frame_count, head_vertex_count, 3] or [head_vertex_count, 3] if static.
        head_vertices: simulated head vertices [m], float32 [frame_count, head_vertex_count, 3].
        head_contact: per-vertex contact labels, bool [frame_count, head_vertex_count].
        stiffness: per-vertex SSD stiffness s in [0, 1], float32 [head_vertex_count].
        hand_faces: int32 [hand_face_count, 3] or None.
        hand_vertices: float32 [frame_count, hand_vertex_count, 3] [m] or None.
        skull_vertices: float32 [skull_vertex_count, 3] [m] or None (static, head frame).
        skull_faces: int32 [skull_face_count, 3] or None.
        camera: optional :class:`Camera`.
        start_frame: index of the first frame (time code of frame 0).
        params: simulation parameters (SSD exponent, solver settings, seed, ...), JSON-able.
    """

    fps: float
    head_faces: np.ndarray
    head_rest: np.ndarray
    head_vertices: np.ndarray
    head_contact: np.ndarray
    stiffness: np.ndarray
    hand_faces: np.ndarray | None = None
    hand_vertices: np.ndarray | None = None
    skull_vertices: np.ndarray | None = None
    skull_faces: np.ndarray | None = None
    camera: Camera | None = None
    start_frame: int = 0
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        hv = np.asarray(self.head_vertices, np.float32)
        if hv.ndim != 3 or hv.shape[2] != 3:
            raise ShapeError(f"Recording.head_vertices has shape {hv.shape}, expected [frame_count, vertex_count, 3]")
        T, n, _ = hv.shape
        self.head_vertices = hv
        rest = np.asarray(self.head_rest, np.float32)
        if rest.shape not in ((n, 3), (T, n, 3)):
            raise ShapeError(f"Recording.head_rest has shape {rest.shape}, expected [{n}, 3] or [{T}, {n}, 3]")
        self.head_rest = rest
        self.head_faces = np.asarray(self.head_faces, np.int32)
        contact = np.asarray(self.head_contact, bool)
        if contact.shape != (T, n):
            raise ShapeError(f"Recording.head_contact has shape {contact.shape}, expected [{T}, {n}]")
        self.head_contact = contact
        s = np.asarray(self.stiffness, np.float32)
        if s.shape != (n,):
            raise ShapeError(f"Recording.stiffness has shape {s.shape}, expected [{n}]")
        self.stiffness = s
        if self.hand_vertices is not None:
            hand = np.asarray(self.hand_vertices, np.float32)
            if hand.ndim != 3 or hand.shape[0] != T:
                raise ShapeError(f"Recording.hand_vertices has shape {hand.shape}, expected [{T}, hand_vertex_count, 3]")
            self.hand_vertices = hand
            self.hand_faces = np.asarray(self.hand_faces, np.int32)

    @property
    def frame_count(self) -> int:
        return self.head_vertices.shape[0]

    @property
    def vertex_count(self) -> int:
        return self.head_vertices.shape[1]

    def displacement(self) -> np.ndarray:
        """Offset of the simulated head from the undeformed reference [m], float32 [frame_count, vertex_count, 3]."""
        return self.head_vertices - self.head_rest

    def save(self, path) -> None:
        """Write every field to one ``.npz`` (arrays as stored; params and camera as JSON).

        Keys: head_vertices, head_rest, displacement, head_contact, head_faces, stiffness,
        fps, start_frame, params_json, and hand_*/skull_*/camera_* when present. The file is
        written under a temporary name and renamed, so a reader never sees half of it.
        """
        arrays = {
            "head_vertices": self.head_vertices,
            "head_rest": self.head_rest,
            "displacement": self.displacement().astype(np.float32),
            "head_contact": self.head_contact,
            "head_faces": self.head_faces,
            "stiffness": self.stiffness,
            "fps": np.float64(self.fps),
            "start_frame": np.int64(self.start_frame),
            "params_json": np.array(json.dumps(self.params, sort_keys=True, default=str)),
        }
        for name in ("hand_vertices", "hand_faces", "skull_vertices", "skull_faces"):
            value = getattr(self, name)
            if value is not None:
                arrays[name] = np.asarray(value)
        if self.camera is not None:
            arrays["camera_K"] = np.asarray(self.camera.K, np.float64)
            arrays["camera_world_to_camera"] = np.asarray(self.camera.world_to_camera, np.float64)
            arrays["camera_size"] = np.array([self.camera.width, self.camera.height], np.int64)
        path = os.fspath(path)
        tmp = path + ".partial.npz"
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, path)

    @classmethod
    def load(cls, path) -> "Recording":
        """Read a file written by :meth:`save`; raises DatasetError naming the file if it is not one."""
        try:
            with np.load(path, allow_pickle=False) as data:
                d = {k: data[k] for k in data.files}
        except (OSError, ValueError, zipfile.BadZipFile) as exc:
            raise DatasetError(f"{path}: not a readable recording npz ({exc})") from exc
        missing = [k for k in ("head_vertices", "head_rest", "head_contact", "head_faces", "stiffness", "fps") if k not in d]
        if missing:
            raise DatasetError(f"{path}: not a decafsim recording, missing {missing}")
        camera = None
        if "camera_K" in d:
            w, h = (int(x) for x in d["camera_size"])
            camera = Camera(d["camera_K"], d["camera_world_to_camera"], w, h)
        return cls(
            fps=float(d["fps"]),
            head_faces=d["head_faces"],
            head_rest=d["head_rest"],
            head_vertices=d["head_vertices"],
            head_contact=d["head_contact"],
            stiffness=d["stiffness"],
            hand_faces=d.get("hand_faces"),
            hand_vertices=d.get("hand_vertices"),
            skull_vertices=d.get("skull_vertices"),
            skull_faces=d.get("skull_faces"),
            camera=camera,
            start_frame=int(d.get("start_frame", 0)),
            params=json.loads(str(d["params_json"])) if "params_json" in d else {},
        )
