"""EpisodeWriter: writes episodes atomically into a versioned, checksummed dataset folder.

Each episode is written into ``episodes/ep_000123.partial/`` and renamed to ``ep_000123`` with
one ``os.replace`` once every file is on disk, so a reader never sees half an episode; the
manifest is then rewritten atomically (temporary file + ``os.replace``). Opening a writer on an
existing folder resumes it: stray ``.partial`` folders are deleted; the episodes the manifest lists
are kept if every file still has its recorded sha256, a complete folder that a crash left out of
the manifest (between the rename and the manifest update) is registered if its arrays and its
episode.json match their own digests (:mod:`decafsim.data.dataset.integrity`); an episode that fails is
deleted, reported in one line, and written again by the caller (``has_episode`` is False).

One writer per folder at a time (an advisory ``flock`` on ``DIR/.writer.lock`` enforces it on
POSIX). Parallel workers either hand their arrays to that writer or write complete episode folders
themselves with :func:`write_episode_folder` (the same temporary name + rename) and hand the
writer only the manifest entries it returns (:meth:`EpisodeWriter.add_episodes`).
"""

import builtins
import datetime
import json
import os
import shutil
import sys
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from ... import __version__
from .. import _deflate
from ...errors import DatasetError
from . import format as fmt
from .integrity import content_digest, listed_episode_problem, meta_digest, sha256_file, unlisted_episode_problem

__all__ = ["EpisodeWriter", "EpisodeBuilder", "sha256_file", "write_episode_folder", "VERIFY_THREADS"]

VERIFY_THREADS = 4
"""Threads that re-hash the listed episodes' files when a writer opens an existing folder (hashlib
and file reads release the GIL): each file is read once, several at a time."""


def _jsonable(obj, where):
    try:
        return json.loads(json.dumps(obj, sort_keys=True, default=_json_default))
    except (TypeError, ValueError) as exc:
        raise DatasetError(f"{where} must be JSON-serialisable: {exc}") from exc


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON-serialisable")


def _write_json(path, obj):
    """Write ``obj`` as JSON to ``path`` atomically: a flushed, fsynced ``.tmp`` file, then ``os.replace``."""
    tmp = path + ".tmp"
    with builtins.open(tmp, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)  # fixed entry time: the same arrays give the same bytes (and checksums)


DEFLATE_LEVEL = _deflate.LEVEL
"""Deflate level of compressed members (ISA-L when installed, else zlib: :mod:`decafsim.data._deflate`)."""


def _deflates(array, fast: bool) -> bool:
    """Whether a member is worth deflating. Images, depth, masks, distances, integers and booleans shrink
    to 1-35 %; float coordinates [..., 3] (vertices, joints, displacements) only to ~92 %: deflated
    with ISA-L (``fast``, ~0.1 ms per 60 kB), stored with zlib (~40 MB/s, 1.5 ms per 60 kB)."""
    a = np.asanyarray(array)
    return fast or not (a.dtype.kind == "f" and a.ndim >= 1 and a.shape[-1] == 3 and a.size > 64)


def _run_length(array) -> bool:
    """Whether zlib deflates a member with its Z_RLE strategy: single-channel image stacks [T, H, W]
    (depth, mask), whose long constant runs it finds ~2x faster than the default strategy and as
    small (depth 0.27 vs 0.28 of the bytes, mask 0.015 vs 0.031); RGB stacks would double in size."""
    a = np.asanyarray(array)
    return a.ndim == 3 and a.shape[1] >= 16 and a.shape[2] >= 16


def _savez(path, arrays, compress):
    """An ``.npz`` numpy reads, written byte-for-byte repeatably (np.savez stamps entries with the clock).

    ``compress``: deflate (level :data:`DEFLATE_LEVEL`, ISA-L when installed, else zlib) the members
    :func:`_deflates` picks, store the rest. The bytes depend on the deflater, the arrays do not
    (``content_sha256`` in episode.json is the same either way)."""
    import zipfile

    fast = _deflate.ISAL is not None
    with builtins.open(path, "wb") as f:
        with zipfile.ZipFile(f, "w", allowZip64=True) as zf:
            for name in sorted(arrays):
                array = np.asanyarray(arrays[name])
                info = zipfile.ZipInfo(name + ".npy", date_time=_ZIP_EPOCH)
                deflate = compress and _deflates(array, fast)
                info.compress_type = zipfile.ZIP_DEFLATED if deflate else zipfile.ZIP_STORED
                info._compresslevel = DEFLATE_LEVEL  # what ZipFile.writestr sets; open(info, "w") reads it
                info.external_attr = 0o644 << 16
                with zf.open(info, "w", force_zip64=True) as entry:
                    if deflate:  # a raw deflate stream (wbits -15) as zipfile's own, from the chosen deflater
                        entry._compressor = _deflate.compressobj(-15, run_length=_run_length(array))
                    np.lib.format.write_array(entry, array, allow_pickle=False)
        f.flush()
        os.fsync(f.fileno())


def _cast(name, value, table=None):
    spec = (table or {**fmt.FRAME_LABELS, **fmt.STATIC_LABELS, **fmt.OPTIONAL_STATIC_LABELS}).get(name)
    if spec is None and fmt.PARAM_PATTERN.match(name):
        spec = fmt.PARAM_SPEC
    arr = np.asarray(value)
    return arr.astype(spec[0], copy=False) if spec is not None else arr


def _folder_entry(eid, path):
    """The manifest entry of a complete episode folder: its files' sha256 and sizes, its frame count."""
    files = {}
    for name in sorted(os.listdir(path)):
        full = os.path.join(path, name)
        if os.path.isfile(full):
            files[name] = {"sha256": sha256_file(full), "bytes": os.path.getsize(full)}
    try:
        with builtins.open(os.path.join(path, fmt.META_FILE)) as f:
            frames = int(json.load(f)["frames"])
    except (OSError, ValueError, KeyError) as exc:
        raise DatasetError(f"{path}: complete episode folder without a readable {fmt.META_FILE} ({exc}); "
                           "delete the folder and resume the writer") from exc
    return {"id": int(eid), "folder": f"{fmt.EPISODES_DIR}/{fmt.episode_folder(eid)}", "frames": frames, "files": files}


def write_episode_folder(episodes_dir, episode_id: int, *, labels: dict, images: dict, meta: dict | None = None,
                         compress: bool = True, contact_sheet: bool = True, generator: dict | None = None,
                         content_sha256: str | None = None) -> dict:
    """Validate and write one complete episode folder under ``episodes_dir`` -> its manifest entry.

    The folder is written under a ``.partial`` name and renamed when every file is on disk (a
    reader never sees half an episode). Arguments as :meth:`EpisodeWriter.write_episode`; the
    entry goes to :meth:`EpisodeWriter.add_episodes` (workers that write their own episodes).
    ``generator``: the run's generator parameters, recorded in episode.json (so a lost manifest
    can be rebuilt, and a resume can tell another run's folder; None records none).

    Raises:
        DatasetError: a bad id, arrays that do not match the schema (all problems listed), or a
            complete folder of that id already on disk; nothing is left on disk then.
    """
    eid = int(episode_id)
    if eid < 0:
        raise DatasetError(f"episode id {eid} must be >= 0")
    labels = {k: _cast(k, v) for k, v in labels.items()}
    images = {k: _cast(k, v, fmt.IMAGES) for k, v in images.items()}
    frames = int(np.asarray(labels["head_vertices"]).shape[0]) if "head_vertices" in labels else 0
    problems = fmt.schema_problems(labels, images)
    if frames < 1:
        problems.append(fmt.Problem(fmt.LABELS_FILE, "episode has no frames", "add at least one frame"))
    if problems:
        raise DatasetError(f"episode {eid} does not match the dataset schema:\n  " + "\n  ".join(map(str, problems)))
    folder = fmt.episode_folder(eid)
    final = os.path.join(episodes_dir, folder)
    if os.path.isdir(final):
        raise DatasetError(f"{final} is already a complete episode; resume skips it (EpisodeWriter.has_episode)")
    if content_sha256 is None:
        content_sha256 = content_digest(labels, images)
    tmp = final + fmt.PARTIAL_SUFFIX
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    try:
        _savez(os.path.join(tmp, fmt.LABELS_FILE), labels, compress)
        _savez(os.path.join(tmp, fmt.IMAGES_FILE), images, compress)
        H, W = images["rgb"].shape[1:3]
        meta_out = {"id": eid, "frames": frames, "image_size": [int(W), int(H)],
                    "crop_size": int(images["face_crop"].shape[1]),
                    "params": _jsonable(meta or {}, f"episode {eid} meta"), "content_sha256": str(content_sha256)}
        if generator is not None:
            meta_out["generator"] = _jsonable(generator, "generator parameters")
        meta_out["meta_sha256"] = meta_digest(meta_out)
        _write_json(os.path.join(tmp, fmt.META_FILE), meta_out)
        if contact_sheet:
            from ...render import contact_sheet as draw_contact_sheet

            draw_contact_sheet(os.path.join(tmp, fmt.SHEET_FILE), images["rgb"], mask=images["mask"], depth=images["depth"],
                               keypoints=[(labels["face_keypoints2d"], labels["face_keypoints_visible"], (60, 230, 60)),
                                          (labels["hand_keypoints2d"], labels["hand_keypoints_visible"], (240, 60, 200))],
                               crops=[images["face_crop"], images["hand_crop"]])
        entry = _folder_entry(eid, tmp)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return entry


def _now():
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def _lock_folder(root):
    """An exclusive advisory ``flock`` on ``root/.writer.lock`` (the open file), None where there is no fcntl.

    Raises:
        DatasetError: another process holds it.
    """
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock
        return None
    f = builtins.open(os.path.join(root, fmt.LOCK_FILE), "w")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        f.close()
        raise DatasetError(f"{root}: another EpisodeWriter holds this folder ({exc}); "
                           "use one writer per dataset folder") from exc
    return f


def _discard_folder(path):
    """Delete an episode folder so that no crash leaves it half-deleted under its complete name:
    renamed to ``.partial`` first (which the next writer deletes), then removed."""
    tmp = path + fmt.PARTIAL_SUFFIX
    shutil.rmtree(tmp, ignore_errors=True)
    os.replace(path, tmp)
    shutil.rmtree(tmp, ignore_errors=True)


def _manifest_update(manifest: dict, entries: dict) -> dict:
    """``manifest`` with the episode list ``entries`` (id -> entry), counts, version and time stamp."""
    episodes = [entries[k] for k in sorted(entries)]
    manifest.update({"format": fmt.FORMAT_NAME, "version": fmt.FORMAT_VERSION, "updated": _now(),
                     "decafsim_version": __version__, "episodes": episodes,
                     "episode_count": len(episodes), "frame_count": sum(e["frames"] for e in episodes)})
    return manifest


class EpisodeWriter:
    """Writer of one dataset folder (see docs/dataset.md for the layout).

    Args:
        root: dataset folder, created if missing.
        generator_params: parameters of the generator run (JSON-able), stored in the manifest. On
            resume they must equal the stored ones (a different run belongs in a new folder).
        contact_sheet: write ``contact_sheet.png`` per episode (needs pillow).
        compress: deflate the npz members that shrink (images, depth, masks, distances, integers;
            float coordinates are stored): ~2.3x smaller than stored, see docs/dataset.md.
        verify: on an existing folder, re-hash every file of the episodes the manifest lists and
            drop (delete) those whose sha256 or size changed, so that they are written again. Folders
            the manifest does not list are always checked against their own digests before they are
            registered (:func:`decafsim.data.dataset.integrity.unlisted_episode_problem`).
        report: called with one line per episode dropped on opening (None: printed to stderr);
            :attr:`discarded` lists them too.

    Attributes:
        discarded: (episode id, what was wrong) of the episodes found on disk and deleted on opening,
            in id order; the caller writes them again.

    Example::

        with EpisodeWriter("out/ds", generator_params={"seed": 0}) as writer:
            for i in range(100):
                if writer.has_episode(i):
                    continue
                with writer.episode(i, static=labeller.static_labels()) as ep:
                    for t in range(T):
                        ep.add_frame(*labeller.label(...))
    """

    def __init__(self, root, *, generator_params: dict | None = None, contact_sheet: bool = True, compress: bool = True,
                 verify: bool = True, report=None):
        self.root = os.fspath(root)
        self.episodes_dir = os.path.join(self.root, fmt.EPISODES_DIR)
        os.makedirs(self.episodes_dir, exist_ok=True)
        self.contact_sheet = bool(contact_sheet)
        self.compress = bool(compress)
        self.discarded = []
        self._report = report if report is not None else (lambda line: print(line, file=sys.stderr, flush=True))
        self._lock_file = _lock_folder(self.root)
        try:
            params = _jsonable(generator_params or {}, "generator_params")
            manifest_path = os.path.join(self.root, fmt.MANIFEST_FILE)
            if os.path.exists(manifest_path):
                from .reader import read_manifest

                manifest = read_manifest(self.root)
                if generator_params is not None and manifest.get("generator", {}) != params:
                    raise DatasetError(
                        f"{manifest_path}: the folder was written with generator parameters {manifest.get('generator')}, "
                        f"not {params}; resume with the same parameters or write to a new folder")
                expected = manifest.get("generator", {})
            else:
                manifest = {"format": fmt.FORMAT_NAME, "version": fmt.FORMAT_VERSION, "created": _now(),
                            "generator": params, "episodes": []}
                expected = params if generator_params is not None else None
            self.manifest = manifest
            self._entries = {int(e["id"]): e for e in manifest.get("episodes", [])}
            self._dirty = False
            self._recover(bool(verify), expected)
        except BaseException:
            self._release()
            raise

    # ------------------------------------------------------------------ bookkeeping
    def _release(self):
        if self._lock_file is not None:
            self._lock_file.close()
            self._lock_file = None

    def close(self) -> None:
        """Rewrite the manifest if episodes were written without it, and release the folder lock."""
        if self._dirty:
            self._write_manifest()
        self._release()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _recover(self, verify, expected_generator):
        """Resume: delete ``.partial`` folders, drop listed episodes whose folder is gone, re-hash the
        listed ones (``verify``), check unlisted complete folders against their own digests, register
        those that pass and delete the ones that fail (each reported in one line)."""
        changed = False
        for name in sorted(os.listdir(self.episodes_dir)):
            if name.endswith(fmt.PARTIAL_SUFFIX):
                shutil.rmtree(os.path.join(self.episodes_dir, name), ignore_errors=True)  # interrupted: start it again
        for eid in [e for e in self._entries if not os.path.isdir(os.path.join(self.episodes_dir, fmt.episode_folder(e)))]:
            del self._entries[eid]  # listed but deleted by hand
            changed = True
        if verify and self._entries:
            ids = sorted(self._entries)
            check = lambda eid: listed_episode_problem(self.root, self._entries[eid])  # noqa: E731
            with ThreadPoolExecutor(max_workers=max(1, min(int(VERIFY_THREADS), len(ids))),
                                    thread_name_prefix="decafsim-verify") as pool:
                problems = list(pool.map(check, ids))
            for eid, problem in zip(ids, problems):
                if problem is not None:
                    self._discard(eid, problem)
                    del self._entries[eid]
                    changed = True
        for name in sorted(os.listdir(self.episodes_dir)):
            path = os.path.join(self.episodes_dir, name)
            eid = fmt.parse_episode_folder(name)
            if eid is None or eid in self._entries or not os.path.isdir(path):
                continue
            # renamed but not in the manifest (a crash in between): registered only if it matches its own digests
            meta, problem = unlisted_episode_problem(path, eid)
            recorded = meta.get("generator") if problem is None else None
            if expected_generator is not None and recorded is not None and recorded != expected_generator:
                raise DatasetError(f"{path}: written with generator parameters {recorded}, not {expected_generator} "
                                   "(another run's episode); move it out or write to a new folder")
            if problem is not None:
                self._discard(eid, f"not in the manifest and {problem}")
                changed = True
                continue
            self._entries[eid] = _folder_entry(eid, path)
            changed = True
        if changed or not os.path.exists(os.path.join(self.root, fmt.MANIFEST_FILE)):
            self._write_manifest()

    def _discard(self, eid, problem):
        folder = f"{fmt.EPISODES_DIR}/{fmt.episode_folder(eid)}"
        _discard_folder(os.path.join(self.root, folder))
        self.discarded.append((int(eid), problem))
        self._report(f"{self.root}: episode {eid} fails verification ({problem}); deleted {folder}, it is written again")

    def _write_manifest(self):
        _write_json(os.path.join(self.root, fmt.MANIFEST_FILE), _manifest_update(self.manifest, self._entries))
        self._dirty = False

    # ------------------------------------------------------------------ public API
    @property
    def complete_episodes(self) -> list:
        """Ids of the episodes already written, sorted."""
        return sorted(self._entries)

    def has_episode(self, episode_id: int) -> bool:
        """True if episode ``episode_id`` is complete on disk (skip it when resuming)."""
        return int(episode_id) in self._entries

    def episode(self, episode_id: int, *, static: dict | None = None, meta: dict | None = None) -> "EpisodeBuilder":
        """A builder that collects frames and writes the episode when its ``with`` block ends cleanly."""
        return EpisodeBuilder(self, episode_id, static=static, meta=meta)

    def write_episode(self, episode_id: int, *, labels: dict, images: dict, meta: dict | None = None,
                      manifest: bool = True, content_sha256: str | None = None) -> str:
        """Validate and write one complete episode; returns its folder.

        Args:
            episode_id: integer >= 0, unique in the dataset.
            labels: name -> array: every per-frame label [T, ...] and the static arrays (head_faces,
                hand_faces, ...), keys and shapes as in docs/dataset.md; cast to the schema dtypes.
            images: rgb, depth, mask, face_crop, hand_crop stacks [T, ...].
            meta: episode parameters (JSON-able: seed, action, ...), stored in episode.json.
            manifest: rewrite the manifest now (False: at the next :meth:`flush`; a crash before it
                loses nothing, the next writer registers the complete folder).
            content_sha256: :func:`decafsim.data.dataset.content_digest` of exactly these arrays (cast to
                the schema dtypes) when the caller computed it already; None computes it here.

        Raises:
            DatasetError: the episode exists already, or the arrays do not match the schema (all
                problems listed); nothing is left on disk then.
        """
        eid = int(episode_id)
        if eid in self._entries:
            raise DatasetError(f"{self.root}: episode {eid} is already complete; check has_episode() before writing it")
        entry = write_episode_folder(self.episodes_dir, eid, labels=labels, images=images, meta=meta,
                                     compress=self.compress, contact_sheet=self.contact_sheet,
                                     generator=self.manifest.get("generator"), content_sha256=content_sha256)
        self._entries[eid] = entry
        self._dirty = True
        if manifest:
            self._write_manifest()
        return os.path.join(self.episodes_dir, fmt.episode_folder(eid))

    def add_episodes(self, entries) -> None:
        """Register episodes that workers wrote with :func:`write_episode_folder` (its entries) and
        rewrite the manifest once.

        Raises:
            DatasetError: an entry's folder is missing, or its id is already registered.
        """
        for entry in entries:
            eid = int(entry["id"])
            if eid in self._entries:
                raise DatasetError(f"{self.root}: episode {eid} is registered twice")
            if not os.path.isdir(os.path.join(self.root, entry["folder"])):
                raise DatasetError(f"{self.root}: episode {eid} was reported written but {entry['folder']} is missing")
            self._entries[eid] = entry
        self._write_manifest()

    def flush(self) -> None:
        """Rewrite the manifest now (after :meth:`write_episode` calls with ``manifest=False``)."""
        self._write_manifest()


class EpisodeBuilder:
    """Collects the frames of one episode (from :meth:`EpisodeWriter.episode`) and writes them on a clean exit.

    ``add_frame(labels, images)`` takes one frame's dicts (no T axis), e.g. the pair returned by
    :meth:`decafsim.data.labels.FrameLabeller.label`; ``static`` holds the arrays without a T axis.
    If the ``with`` block raises, nothing is written.
    """

    def __init__(self, writer, episode_id, *, static=None, meta=None):
        self.writer, self.episode_id = writer, int(episode_id)
        self.static = dict(static or {})
        self.meta = meta
        self._labels, self._images = [], []

    @property
    def frame_count(self) -> int:
        return len(self._labels)

    def add_frame(self, labels: dict, images: dict) -> None:
        """Append one frame (labels and images of that frame, no T axis)."""
        if self._labels and (set(labels) != set(self._labels[0]) or set(images) != set(self._images[0])):
            raise DatasetError(f"episode {self.episode_id} frame {len(self._labels)}: keys differ from frame 0 "
                               f"(labels {sorted(set(labels) ^ set(self._labels[0]))}, images "
                               f"{sorted(set(images) ^ set(self._images[0]))})")
        self._labels.append(labels)
        self._images.append(images)

    def commit(self) -> str:
        """Write the collected frames; returns the episode folder."""
        if not self._labels:
            raise DatasetError(f"episode {self.episode_id}: no frames were added")
        labels = {k: np.stack([np.asarray(f[k]) for f in self._labels]) for k in self._labels[0]}
        labels.update(self.static)
        images = {k: np.stack([np.asarray(f[k]) for f in self._images]) for k in self._images[0]}
        return self.writer.write_episode(self.episode_id, labels=labels, images=images, meta=self.meta)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.commit()
        return False
