"""Reading a decafsim dataset: ``decafsim.data.dataset.open(path)`` -> :class:`Dataset` -> :class:`Episode`.

Only complete episodes listed in the manifest are visible. Arrays load lazily: ``episode.labels``
reads labels.npz once; ``episode.images(kind)`` reads one image stack (deflated npz members are
decompressed whole, so a stack is read once per Episode object and cached there).
Checksums are verified by :func:`decafsim.data.dataset.check_dataset`, not on every read; a lost or
truncated manifest is rebuilt by :func:`decafsim.data.dataset.repair_manifest`.
"""

import builtins
import json
import os
import zipfile
import zlib

import numpy as np

from ...errors import DatasetError
from . import format as fmt

_READ_ERRORS = (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error)

__all__ = ["open_dataset", "read_manifest", "manifest_json", "repair_hint", "Dataset", "Episode"]


def repair_hint(root) -> str:
    """The advice for a lost or unreadable manifest: the command that rebuilds it."""
    return f"rebuild it from the episode folders with `decafsim dataset-check --repair {os.fspath(root)}`"


def manifest_json(root):
    """(parsed manifest.json or None, None or why it cannot be parsed): "missing" or the read/JSON error."""
    path = os.path.join(os.fspath(root), fmt.MANIFEST_FILE)
    try:
        with builtins.open(path) as f:
            return json.load(f), None
    except FileNotFoundError:
        return None, "missing"
    except (OSError, ValueError) as exc:
        return None, f"{type(exc).__name__}: {exc}"


def read_manifest(root) -> dict:
    """The parsed manifest of the dataset folder ``root``; DatasetError if it is missing, corrupt or
    of an unknown format or version (one line; for a lost or truncated manifest it names
    ``decafsim dataset-check --repair``)."""
    path = os.path.join(os.fspath(root), fmt.MANIFEST_FILE)
    manifest, why = manifest_json(root)
    if why == "missing":
        if os.path.isdir(os.path.join(os.fspath(root), fmt.EPISODES_DIR)):
            raise DatasetError(f"{path}: no manifest beside the {fmt.EPISODES_DIR}/ folder; {repair_hint(root)}")
        raise DatasetError(f"{path}: no manifest; {root} is not a decafsim dataset (write one with EpisodeWriter)")
    if why is not None:
        raise DatasetError(f"{path}: unreadable manifest ({why}); {repair_hint(root)}")
    if not isinstance(manifest, dict) or manifest.get("format") != fmt.FORMAT_NAME:
        found = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
        raise DatasetError(f"{path}: format is {found!r}, expected {fmt.FORMAT_NAME!r}; this is not a decafsim dataset")
    version = manifest.get("version")
    if version != fmt.FORMAT_VERSION:
        raise DatasetError(
            f"{path}: format version {version!r} is not supported by this decafsim (it reads version "
            f"{fmt.FORMAT_VERSION}); use the decafsim release that wrote it or regenerate the dataset")
    if not isinstance(manifest.get("episodes"), list):
        raise DatasetError(f"{path}: 'episodes' is missing or not a list; {repair_hint(root)}")
    return manifest


def open_dataset(path) -> "Dataset":
    """Open the dataset folder ``path`` (see docs/dataset.md); raises DatasetError on a bad manifest. A Decaf
    release folder (or its train/ or test/ folder) opens as a :class:`decafsim.io.decaf.DecafRelease`."""
    from ...io.decaf.layout import is_decaf_release

    if is_decaf_release(path):
        from ...io.decaf import open_release

        return open_release(path)
    return Dataset(path)


class Dataset:
    """A dataset folder: ``len(ds)`` episodes, ``ds.episode(i)`` the i-th in id order.

    Attributes:
        root: the folder; manifest: the parsed manifest.json; generator: generator parameters.
        episode_ids: ids of the complete episodes, sorted.
    """

    def __init__(self, path):
        self.root = os.fspath(path)
        self.manifest = read_manifest(self.root)
        self._entries = sorted(self.manifest["episodes"], key=lambda e: int(e["id"]))
        self.episode_ids = [int(e["id"]) for e in self._entries]
        self.generator = self.manifest.get("generator", {})

    def __len__(self) -> int:
        return len(self._entries)

    @property
    def frame_count(self) -> int:
        """Frames over all episodes."""
        return sum(int(e["frames"]) for e in self._entries)

    def episode(self, index: int) -> "Episode":
        """The ``index``-th episode (0 <= index < len(self)), in id order."""
        if not -len(self) <= index < len(self):
            raise IndexError(f"episode index {index} out of range for {len(self)} episodes in {self.root}")
        return Episode(self.root, self._entries[index])

    def episode_by_id(self, episode_id: int) -> "Episode":
        """The episode with id ``episode_id``."""
        try:
            return self.episode(self.episode_ids.index(int(episode_id)))
        except ValueError:
            raise DatasetError(f"{self.root}: no episode with id {episode_id} (ids {self.episode_ids[:10]}...)") from None

    def __iter__(self):
        for i in range(len(self)):
            yield self.episode(i)

    def __repr__(self):
        return f"Dataset({self.root!r}, episodes={len(self)}, frames={self.frame_count})"


class Episode:
    """One complete episode.

    Attributes:
        id: episode id; path: its folder; frames: frame count T; meta: episode.json contents
            (``params`` are the generator's per-episode parameters).
    """

    def __init__(self, root, entry):
        self.id = int(entry["id"])
        self.path = os.path.join(root, entry["folder"])
        self.frames = int(entry["frames"])
        self._labels = None
        self._images = {}
        meta_path = os.path.join(self.path, fmt.META_FILE)
        try:
            with builtins.open(meta_path) as f:
                self.meta = json.load(f)
        except (OSError, ValueError) as exc:
            raise DatasetError(f"{meta_path}: missing or unreadable ({exc}); run `decafsim dataset-check`") from exc

    def _load(self, name):
        path = os.path.join(self.path, name)
        try:
            return np.load(path, allow_pickle=False)
        except _READ_ERRORS as exc:
            raise DatasetError(f"{path}: missing or unreadable ({exc}); run `decafsim dataset-check` on the dataset") from exc

    @property
    def labels(self) -> dict:
        """All label arrays: per-frame ones [T, ...] and static ones (head_faces, hand_faces, ...)."""
        if self._labels is None:
            with self._load(fmt.LABELS_FILE) as data:
                try:
                    self._labels = {k: data[k] for k in data.files}
                except _READ_ERRORS as exc:
                    raise DatasetError(f"{self.path}/{fmt.LABELS_FILE}: corrupt ({exc}); run `decafsim dataset-check`") from exc
        return self._labels

    def images(self, kind: str) -> np.ndarray:
        """Image stack ``kind``: rgb uint8 [T, H, W, 3], depth float32 [T, H, W] [m] (0 = background),
        mask uint8 [T, H, W], face_crop / hand_crop uint8 [T, S, S, 3]."""
        if kind not in fmt.IMAGES:
            raise DatasetError(f"unknown image kind {kind!r}; one of {sorted(fmt.IMAGES)}")
        if kind not in self._images:
            with self._load(fmt.IMAGES_FILE) as data:
                if kind not in data.files:
                    raise DatasetError(f"{self.path}/{fmt.IMAGES_FILE}: no '{kind}' stack; run `decafsim dataset-check`")
                try:
                    self._images[kind] = data[kind]
                except _READ_ERRORS as exc:
                    raise DatasetError(f"{self.path}/{fmt.IMAGES_FILE}: corrupt ({exc}); run `decafsim dataset-check`") from exc
        return self._images[kind]

    def forget(self):
        """Drop the labels and image stacks this episode keeps once read (:attr:`labels`, :meth:`images`), so that
        a caller with its own bounded cache bounds the memory; the next access reads the files again."""
        self._labels = None
        self._images = {}

    def frame(self, t: int, *, images=tuple(fmt.IMAGES)) -> dict:
        """Frame ``t``: every per-frame label at t, the static labels, and the image kinds asked for."""
        if not -self.frames <= t < self.frames:
            raise IndexError(f"frame {t} out of range for episode {self.id} with {self.frames} frames")
        labels = self.labels
        out = {k: (v[t] if k not in fmt.STATIC_LABELS and k not in fmt.OPTIONAL_STATIC_LABELS else v) for k, v in labels.items()}
        for kind in images:
            out[kind] = self.images(kind)[t]
        return out

    def __repr__(self):
        return f"Episode(id={self.id}, frames={self.frames}, path={self.path!r})"
