"""Digests of a dataset's files and arrays, and the checks a writer runs before it keeps an episode.

Three digests protect an episode (docs/dataset.md, "Integrity"):

- the manifest's ``sha256`` of every file (:func:`sha256_file`): cheap to recheck (one streaming
  pass over the bytes), it is what ``--resume`` rechecks for every episode the manifest lists;
- ``content_sha256`` in episode.json (:func:`content_digest`): sha256 over the names, dtypes,
  shapes and bytes of every array, independent of the npz container (deflater, zip metadata);
- ``meta_sha256`` in episode.json (:func:`meta_digest`): sha256 of episode.json's other fields,
  so that a changed digit anywhere in it (parameters, frame count, ``content_sha256`` itself) shows.

A folder the manifest does not list (a crash between its rename and the manifest update) has no
manifest checksums: it is registered only when its arrays match its own ``content_sha256`` and
its episode.json its own ``meta_sha256`` (:func:`unlisted_episode_problem`).
"""

import builtins
import hashlib
import json
import os
import zipfile
import zlib

import numpy as np

from ...errors import DatasetError
from . import format as fmt

__all__ = ["sha256_file", "content_digest", "meta_digest", "episode_content_digest", "recorded_content_digest",
           "listed_episode_problem", "unlisted_episode_problem", "dataset_digest"]

# what numpy / zipfile raise on damaged bytes: bad headers, CRC-32 or deflate errors, a flipped
# compression-method or encryption flag (NotImplementedError, RuntimeError), a truncated member
_READ_ERRORS = (OSError, ValueError, EOFError, KeyError, RuntimeError, NotImplementedError, zipfile.BadZipFile, zlib.error)


def sha256_file(path, *, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes, read in ``chunk``-byte blocks (one pass, constant memory)."""
    h = hashlib.sha256()
    with builtins.open(path, "rb") as f:
        for block in iter(lambda: f.read(chunk), b""):
            h.update(block)
    return h.hexdigest()


def _update(h, name, array):
    a = np.ascontiguousarray(array)
    h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
    h.update(a.reshape(-1).view(np.uint8))  # the array's bytes, without the copy tobytes() makes


def content_digest(labels: dict, images: dict) -> str:
    """sha256 over the names, dtypes, shapes and bytes of every array (labels, then images, each
    sorted by name).

    Independent of file containers and timestamps: equal digests mean equal episodes.

    Args:
        labels, images: name -> array, as written to labels.npz and images.npz (schema dtypes).
    """
    h = hashlib.sha256()
    for group in (labels, images):
        for name in sorted(group):
            _update(h, name, group[name])
    return h.hexdigest()


def meta_digest(meta: dict) -> str:
    """sha256 of an episode.json dict without its ``meta_sha256`` key, as canonical JSON (sorted
    keys, no spaces): what the writer stores as ``meta_sha256``."""
    body = {k: v for k, v in meta.items() if k != "meta_sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def recorded_content_digest(meta: dict) -> str | None:
    """The array digest an episode.json records: ``content_sha256``, or ``params.content_sha256``
    (episodes that ``decafsim generate`` wrote before the writer recorded its own); None if neither."""
    digest = meta.get("content_sha256")
    if digest is None and isinstance(meta.get("params"), dict):
        digest = meta["params"].get("content_sha256")
    return digest if isinstance(digest, str) else None


def _arrays_digest(episode_dir):
    """(content digest, None) of an episode folder's arrays, or (None, why they cannot be read)."""
    h = hashlib.sha256()
    for name in (fmt.LABELS_FILE, fmt.IMAGES_FILE):
        path = os.path.join(os.fspath(episode_dir), name)
        try:
            with np.load(path, allow_pickle=False) as data:
                for member in sorted(data.files):
                    _update(h, member, data[member])
        except _READ_ERRORS as exc:
            return None, f"{name} cannot be read ({type(exc).__name__}: {exc})"
    return h.hexdigest(), None


def episode_content_digest(episode_dir) -> str:
    """:func:`content_digest` of an episode folder's arrays as numpy loads them from labels.npz and
    images.npz, one member at a time (memory: the largest array).

    Raises:
        DatasetError: a file is missing or cannot be decoded (a damaged deflate stream, a CRC-32
            mismatch, ...); the message names the file.
    """
    digest, problem = _arrays_digest(episode_dir)
    if problem is not None:
        raise DatasetError(f"{os.fspath(episode_dir)}: {problem}; regenerate the episode (`decafsim generate --resume` "
                           "does) or run `decafsim dataset-check`")
    return digest


def listed_episode_problem(root, entry: dict) -> str | None:
    """What is wrong with an episode the manifest lists, in one line, or None when every file it
    lists exists with the recorded size and sha256 (each file hashed once, streaming)."""
    try:
        folder, files = entry["folder"], entry["files"]
        items = sorted(files.items())
    except (KeyError, TypeError, AttributeError) as exc:
        return f"malformed manifest entry ({type(exc).__name__}: {exc})"
    for required in (fmt.LABELS_FILE, fmt.IMAGES_FILE, fmt.META_FILE):
        if required not in files:
            return f"{required} is not listed in the manifest"
    for name, info in items:
        rel = f"{folder}/{name}"
        full = os.path.join(os.fspath(root), folder, name)
        if not os.path.isfile(full):
            return f"{rel} is missing"
        size = os.path.getsize(full)
        if isinstance(info, dict) and "bytes" in info and size != info["bytes"]:
            return f"{rel} has {size} bytes, the manifest says {info['bytes']}"
        want = info.get("sha256") if isinstance(info, dict) else None
        got = sha256_file(full)
        if got != want:
            return f"{rel} has sha256 {got[:12]}..., the manifest says {str(want)[:12]}..."
    return None


def _meta_or_problem(episode_dir):
    """(episode.json dict, None), or (None, why it cannot be read)."""
    try:
        with builtins.open(os.path.join(os.fspath(episode_dir), fmt.META_FILE)) as f:
            meta = json.load(f)
    except (OSError, ValueError) as exc:
        return None, f"{fmt.META_FILE} is missing or unreadable ({type(exc).__name__}: {exc})"
    if not isinstance(meta, dict):
        return None, f"{fmt.META_FILE} holds a JSON {type(meta).__name__}, not an object"
    return meta, None


def unlisted_episode_problem(episode_dir, episode_id: int) -> tuple:
    """Check an episode folder against its own digests -> (episode.json dict or None, problem or None).

    The folder passes when episode.json is readable, its ``meta_sha256`` (if recorded) matches its
    other fields, its ``id`` is ``episode_id``, and the arrays loaded from labels.npz and images.npz
    match its ``content_sha256``. A folder without a recorded array digest does not pass: there is
    nothing to check its arrays against.
    """
    meta, problem = _meta_or_problem(episode_dir)
    if problem is not None:
        return None, problem
    stored = meta.get("meta_sha256")
    if stored is not None and stored != meta_digest(meta):
        return meta, (f"{fmt.META_FILE} does not match its own meta_sha256 (stored {str(stored)[:12]}..., "
                      f"computed {meta_digest(meta)[:12]}...): a value in it changed")
    if "id" in meta and meta["id"] != int(episode_id):
        return meta, f"{fmt.META_FILE} says id {meta['id']!r}, the folder is episode {int(episode_id)}"
    want = recorded_content_digest(meta)
    if want is None:
        return meta, f"{fmt.META_FILE} records no content_sha256 to check the arrays against"
    got, problem = _arrays_digest(episode_dir)
    if problem is not None:
        return meta, problem
    if got != want:
        return meta, (f"the arrays of {fmt.LABELS_FILE} and {fmt.IMAGES_FILE} have content sha256 {got[:12]}..., "
                      f"{fmt.META_FILE} records {want[:12]}...")
    return meta, None


def dataset_digest(root) -> str:
    """sha256 over a dataset's episodes in id order, each as its id and the :func:`content_digest`
    of its arrays as loaded from labels.npz and images.npz: equal digests mean the same episode ids
    with the same arrays (names, dtypes, shapes, bytes).

    Computed from the decoded arrays, not from any stored checksum, so a copy whose arrays differ
    never passes as the original, whatever its episode.json says; independent of the npz containers
    (deflater, zip entry metadata). For intact episodes it equals the combination of their
    ``content_sha256``. Reads (inflates) every array once.

    Raises:
        DatasetError: a bad manifest, or an episode file that cannot be decoded (the message names it).
    """
    from .reader import open_dataset

    h = hashlib.sha256()
    for ep in open_dataset(root):
        h.update(f"{ep.id}:{episode_content_digest(ep.path)};".encode())
    return h.hexdigest()
