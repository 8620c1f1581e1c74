"""What ``decafsim view`` shows, read from disk into one in-memory :class:`ViewData`.

Accepted paths (:func:`load_view`):

- a run folder of ``decafsim demo`` / ``decafsim simulate`` (``*_frames.npz``, e.g. ``ssd_frames.npz``)
  or one such ``.npz`` file (:meth:`decafsim.sim.recording.Recording.load`);
- a dataset folder of ``decafsim generate`` (``manifest.json``; one episode, by id) or one episode
  folder (``labels.npz`` + ``episode.json``): meshes per frame, contact labels, cameras, and the
  rendered image and crops;
- a USD stage written by decafsim (``.usd``, ``.usda``, ``.usdc``), read by the ``read_usd``
  function the command passes in (``decafsim.usd.read_recording``): the core never imports usd/.

Only numpy: no pxr, no torch, no viser.
"""

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import DatasetError
from ..sim.recording import Camera, Recording

__all__ = ["ViewData", "load_view", "run_frames_file", "USD_SUFFIXES", "COLOR_FIELDS"]

USD_SUFFIXES = (".usd", ".usda", ".usdc")

COLOR_FIELDS = ("displacement", "stiffness", "contact")
"""What the head can be coloured by: |displacement| [mm], SSD stiffness s, contact label."""


@dataclass
class ViewData:
    """One recording as the viewer shows it.

    Attributes:
        recording: the frames (:class:`~decafsim.sim.recording.Recording`; head_rest [n, 3] or [T, n, 3]).
        source: the path it came from (the page title).
        kind: "run", "episode" or "usd".
        has_stiffness: whether ``recording.stiffness`` is a real map (an episode stores none).
        cameras: one :class:`~decafsim.sim.recording.Camera` per frame (episodes), else None.
        images: image stacks beside the 3D view: {"rgb" | "face_crop" | "hand_crop": uint8 [T, H, W, 3]}.
    """

    recording: Recording
    source: str
    kind: str
    has_stiffness: bool = True
    cameras: list | None = None
    images: dict = field(default_factory=dict)

    @property
    def frame_count(self) -> int:
        return self.recording.frame_count

    def rest(self, frame: int) -> np.ndarray:
        """Undeformed head at ``frame`` [m], float32 [n, 3]."""
        rest = self.recording.head_rest
        return rest if rest.ndim == 2 else rest[frame]

    def displacement_mm(self) -> np.ndarray:
        """|displacement| per frame and vertex [mm], float32 [T, n]."""
        return np.linalg.norm(self.recording.displacement(), axis=2) * np.float32(1e3)

    def camera(self, frame: int):
        """The camera at ``frame`` (per-frame episode camera, else the recording's), or None."""
        if self.cameras:
            return self.cameras[min(frame, len(self.cameras) - 1)]
        return self.recording.camera


def run_frames_file(folder: Path) -> Path | None:
    """The frames file of a run folder: ``ssd_frames.npz`` when present (the demo), else the first
    ``*_frames.npz`` by name; None when the folder holds none."""
    found = sorted(folder.glob("*_frames.npz"))
    if not found:
        return None
    preferred = [p for p in found if p.name == "ssd_frames.npz"]
    return (preferred or found)[0]


def _not_viewable(path: Path) -> DatasetError:
    return DatasetError(
        f"{path}: not a run folder (no *_frames.npz), dataset (no manifest.json), episode (no labels.npz) "
        f"or USD stage ({'/'.join(USD_SUFFIXES)}); give `decafsim view` one of those")


def _find_fps(generator: dict, default: float = 30.0) -> float:
    """The frame rate recorded in a dataset's generator parameters (``sim.fps``), else ``default``."""
    sim = generator.get("sim", {}) if isinstance(generator, dict) else {}
    try:
        fps = float(sim.get("fps", default))
    except (TypeError, ValueError):
        return default
    return fps if fps > 0 else default


def episode_view(labels: dict, images: dict, *, fps: float, source: str) -> ViewData:
    """A :class:`ViewData` from an episode's label arrays (docs/dataset.md) and its image stacks."""
    try:
        head = labels["head_vertices"]
        T, n, _ = head.shape
        recording = Recording(
            fps=fps, head_faces=labels["head_faces"], head_rest=labels["head_rest"], head_vertices=head,
            head_contact=labels["head_contact"], stiffness=np.zeros(n, np.float32),
            hand_faces=labels.get("hand_faces"), hand_vertices=labels.get("hand_vertices"),
            params={"source": source})
    except KeyError as exc:
        raise DatasetError(f"{source}: episode labels lack {exc}; run `decafsim dataset-check` on the dataset") from None
    cameras = None
    if "camera_K" in labels and "camera_world_to_camera" in labels:
        h, w = (images["rgb"].shape[1:3] if "rgb" in images else (480, 640))
        cameras = [Camera(K, E, int(w), int(h)) for K, E in zip(labels["camera_K"], labels["camera_world_to_camera"])]
    return ViewData(recording, source, "episode", has_stiffness=False, cameras=cameras,
                    images={k: v for k, v in images.items() if k in ("rgb", "face_crop", "hand_crop")})


def _read_npz(path: Path, keys=None) -> dict:
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files if keys is None or k in keys}
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path}: missing or unreadable ({exc}); run `decafsim dataset-check` on the dataset") from exc


def _load_episode_folder(folder: Path) -> ViewData:
    from ..data.dataset import format as fmt
    from ..data.dataset.reader import read_manifest

    root = folder.parent.parent
    fps = _find_fps(read_manifest(root).get("generator", {})) if (root / fmt.MANIFEST_FILE).is_file() else 30.0
    labels = _read_npz(folder / fmt.LABELS_FILE)
    images = _read_npz(folder / fmt.IMAGES_FILE, ("rgb", "face_crop", "hand_crop")) if (folder / fmt.IMAGES_FILE).is_file() else {}
    return episode_view(labels, images, fps=fps, source=os.fspath(folder))


def _load_dataset(root: Path, episode_id: int | None) -> ViewData:
    from ..data.dataset import open_dataset

    ds = open_dataset(root)
    if len(ds) == 0:
        raise DatasetError(f"{root}: the dataset has no complete episode to view")
    ep = ds.episode(0) if episode_id is None else ds.episode_by_id(episode_id)
    images = {k: ep.images(k) for k in ("rgb", "face_crop", "hand_crop")}
    return episode_view(ep.labels, images, fps=_find_fps(ds.generator), source=f"{root} episode {ep.id}")


def load_view(path, *, read_usd=None, episode: int | None = None) -> ViewData:
    """Read what ``path`` holds (see the module docstring) into a :class:`ViewData`.

    Args:
        path: run folder, frames ``.npz``, dataset folder, episode folder or USD stage.
        read_usd: ``f(path) -> Recording`` for USD stages (``decafsim.usd.read_recording``); None: a
            stage is an error naming the ``usd`` extra.
        episode: episode id of a dataset (default: its first episode).

    Raises:
        DatasetError: ``path`` is missing or none of the accepted kinds (one line naming them).
    """
    from ..data.dataset import format as fmt

    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: no such file or folder; give a run folder, dataset, episode or USD stage")
    if path.is_file():
        if path.suffix.lower() in USD_SUFFIXES:
            if read_usd is None:
                raise DatasetError(f"{path}: reading USD needs the usd extra (`pip install 'decafsim[usd]'`)")
            return ViewData(read_usd(path), os.fspath(path), "usd")
        if path.suffix == ".npz":
            return ViewData(Recording.load(path), os.fspath(path), "run")
        raise _not_viewable(path)
    if (path / fmt.MANIFEST_FILE).is_file() or (path / fmt.EPISODES_DIR).is_dir():
        return _load_dataset(path, episode)
    if (path / fmt.LABELS_FILE).is_file():
        return _load_episode_folder(path)
    frames = run_frames_file(path)
    if frames is not None:
        return ViewData(Recording.load(frames), os.fspath(frames), "run")
    stages = sorted(p for p in path.iterdir() if p.suffix.lower() == ".usda")
    if stages and read_usd is not None:
        return ViewData(read_usd(stages[0]), os.fspath(stages[0]), "usd")
    raise _not_viewable(path)
