"""Video frames of the Decaf release, decoded lazily with PyAV, and the on-disk cache of face and hand crops.

PyAV (``pip install 'decafsim[decaf]'``) is imported when a video is first opened. Frames are RGB uint8
[H, W, 3]; frame ``i`` of a video is its ``i``-th frame in presentation order. Crops are made by
:func:`decafsim.data.labels.crop_image` from the square crop boxes, exactly as decafsim's own data, and cached as
one .npy per video, part and crop size under ``$DECAFSIM_CACHE/decaf-crops`` (default ``~/.cache/decafsim``); a
cache file is keyed by the video's path, size and modification time and by the boxes, so a changed file is
cropped again. Cache files are written as ``*.tmp`` and renamed.
"""

import hashlib
import json
import os
from pathlib import Path

import numpy as np

from ..._optional import require
from ...errors import DatasetError

__all__ = ["video_info", "VideoFrames", "crop_cache_dir", "cached_crops"]

_HOW = "download the release again or re-encode the video"


def _av():
    return require("av")


def _open(path):
    av = _av()
    try:
        return av.open(os.fspath(path))
    except (av.error.FFmpegError, OSError) as exc:
        raise DatasetError(f"{path}: the video is missing or unreadable ({type(exc).__name__}: {exc}); {_HOW}") from None


def video_info(path):
    """(frame count, (W, H) px) of the video at ``path`` from its header (packets counted when the header has no
    frame count); DatasetError naming the file when it is missing, unreadable or holds no video stream."""
    with _open(path) as container:
        if not container.streams.video:
            raise DatasetError(f"{path}: holds no video stream; {_HOW}")
        stream = container.streams.video[0]
        n = int(stream.frames or 0)
        if n == 0:
            n = sum(1 for packet in container.demux(stream) if packet.size)
        return n, (int(stream.codec_context.width), int(stream.codec_context.height))


def _frame_index(frame, stream):
    """Presentation index of a decoded frame from its timestamp, or None when it has none."""
    if frame.pts is None or not stream.average_rate or not stream.time_base:
        return None
    start = stream.start_time or 0
    return int(round(float((frame.pts - start) * stream.time_base * stream.average_rate)))


def _decode(path, first=0, stop=None, gray=False):
    """Yield (index, frame uint8 [H, W, 3] or [H, W]) for the frames first <= index < stop, in order."""
    fmt = "gray" if gray else "rgb24"
    with _open(path) as container:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        seeked = False
        if first > 0 and stream.average_rate and stream.time_base:
            target = int((stream.start_time or 0) + first / (stream.average_rate * stream.time_base))
            container.seek(target, stream=stream, backward=True, any_frame=False)
            seeked = True
        counter = 0
        for frame in container.decode(stream):
            index = _frame_index(frame, stream) if seeked else counter
            counter += 1
            if index is None:
                raise DatasetError(f"{path}: frames without timestamps cannot be sought; {_HOW}")
            if index < first:
                continue
            if stop is not None and index >= stop:
                return
            yield index, frame.to_ndarray(format=fmt)


class VideoFrames:
    """Frames ``first .. stop - 1`` of a video as a lazy array uint8 [T, H, W, 3] ([T, H, W] for ``gray``).

    ``frames[i]`` decodes one frame, ``frames[a:b]`` / ``frames[[i, j]]`` decode the ones asked for (seeking to the
    key frame before the first), ``np.asarray(frames)`` decodes all T.
    """

    def __init__(self, path, first: int, stop: int, size, *, gray: bool = False):
        self.path, self.first, self.stop, self.gray = os.fspath(path), int(first), int(stop), bool(gray)
        W, H = (int(s) for s in size)
        self.shape = (self.stop - self.first, H, W) if gray else (self.stop - self.first, H, W, 3)
        self.dtype = np.dtype(np.uint8)
        self.ndim = len(self.shape)

    def __len__(self) -> int:
        return self.shape[0]

    def _read(self, indices) -> np.ndarray:
        want = np.asarray(indices, np.int64)
        out = np.zeros((len(want),) + self.shape[1:], np.uint8)
        if len(want) == 0:
            return out
        where = {}
        for k, i in enumerate(want.tolist()):
            where.setdefault(i, []).append(k)
        got = set()
        lo, hi = int(want.min()), int(want.max()) + 1
        for index, image in _decode(self.path, self.first + lo, self.first + hi, self.gray):
            for k in where.get(index - self.first, ()):
                out[k] = image
            got.add(index - self.first)
        missing = sorted(set(where) - got)
        if missing:
            raise DatasetError(f"{self.path}: frames {[self.first + i for i in missing[:5]]} could not be decoded; {_HOW}")
        return out

    def __getitem__(self, index):
        T = len(self)
        if isinstance(index, (int, np.integer)):
            i = int(index) + (T if index < 0 else 0)
            if not 0 <= i < T:
                raise IndexError(f"frame {index} out of range for {T} frames of {self.path}")
            return self._read([i])[0]
        if isinstance(index, slice):
            return self._read(range(*index.indices(T)))
        idx = np.asarray(index)
        if idx.dtype == bool:
            idx = np.flatnonzero(idx)
        idx = np.where(idx < 0, idx + T, idx).reshape(-1)
        if len(idx) and (idx.min() < 0 or idx.max() >= T):
            raise IndexError(f"frames {idx.tolist()[:5]} out of range for {T} frames of {self.path}")
        return self._read(idx).reshape(np.shape(index) + self.shape[1:])

    def __array__(self, dtype=None, copy=None):
        a = self._read(range(len(self)))
        return a if dtype is None else a.astype(dtype)

    def __repr__(self):
        return f"VideoFrames({self.path!r}, frames {self.first}..{self.stop - 1}, shape={self.shape})"


def crop_cache_dir() -> Path:
    """``$DECAFSIM_CACHE/decaf-crops`` (default ``~/.cache/decafsim/decaf-crops``)."""
    return Path(os.environ.get("DECAFSIM_CACHE", Path.home() / ".cache" / "decafsim")) / "decaf-crops"


def _cache_key(video, boxes: dict, size: int) -> str:
    st = os.stat(video)
    h = hashlib.sha256(json.dumps({"video": os.path.abspath(video), "bytes": st.st_size, "mtime_ns": st.st_mtime_ns,
                                   "size": int(size)}, sort_keys=True).encode())
    for part in sorted(boxes):
        h.update(part.encode())
        h.update(np.ascontiguousarray(boxes[part], np.float32).tobytes())
    return h.hexdigest()[:24]


def cached_crops(video, crop_boxes: dict, *, size: int, frame_count: int, cache_dir=None, progress: bool = False) -> dict:
    """Crops of every frame of ``video``: part -> read-only memory-mapped uint8 [F, size, size, 3].

    Args:
        video: the .mp4; crop_boxes: part ("face", "hand") -> square crop boxes float [F, 4] px ([-1]*4: a black crop).
        size: crop side [px]; frame_count: F (the video must hold that many frames).
        cache_dir: folder of the cache (default :func:`crop_cache_dir`); progress: a tqdm bar while decoding.

    The first call decodes the video once and writes all parts; later calls read the cache.
    """
    from ...data.labels import crop_image

    folder = Path(cache_dir) if cache_dir is not None else crop_cache_dir()
    folder = folder / _cache_key(video, crop_boxes, size)
    paths = {part: folder / f"{part}_crop_{int(size)}.npy" for part in crop_boxes}
    if all(p.is_file() for p in paths.values()):
        try:
            out = {part: np.load(p, mmap_mode="c") for part, p in paths.items()}
            if all(a.shape == (frame_count, size, size, 3) for a in out.values()):
                return out
        except (OSError, ValueError):
            pass  # a damaged cache file is rebuilt below
    folder.mkdir(parents=True, exist_ok=True)
    tmp = {part: p.with_name(p.name + f".{os.getpid()}.tmp") for part, p in paths.items()}
    arrays = {part: np.lib.format.open_memmap(tmp[part], mode="w+", dtype=np.uint8, shape=(frame_count, size, size, 3))
              for part in paths}
    from tqdm import tqdm

    done = np.zeros(frame_count, bool)
    try:
        for index, image in tqdm(_decode(video, 0, frame_count), total=frame_count, desc=f"crop {Path(video).name}",
                                 unit="frame", disable=not progress, leave=False):
            for part, boxes in crop_boxes.items():
                crop_image(image, boxes[index], size=size, out=arrays[part][index])
            done[index] = True
        if not done.all():
            raise DatasetError(f"{video}: decoded {int(done.sum())} of {frame_count} frames; {_HOW}")
        for part in paths:
            arrays[part].flush()
            del arrays[part]
        for part, p in paths.items():
            os.replace(tmp[part], p)
    finally:
        for t in tmp.values():
            if t.exists():
                t.unlink()
    return {part: np.load(p, mmap_mode="c") for part, p in paths.items()}
