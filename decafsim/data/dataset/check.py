"""check_dataset: verify a dataset folder's manifest, checksums, own digests, schema and frame counts."""

import builtins
import json
import os
import numpy as np

from ...errors import DatasetError
from . import format as fmt
from .format import Problem
from .integrity import content_digest, meta_digest, recorded_content_digest, sha256_file
from .reader import manifest_json, read_manifest, repair_hint

__all__ = ["check_dataset"]

_IGNORED_ROOT = {fmt.MANIFEST_FILE, fmt.EPISODES_DIR, fmt.LOCK_FILE, fmt.MPS_RECORD_FILE}


def _npz(path, rel, problems):
    """name -> array of an npz file, or None (problem recorded)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except Exception as exc:  # any decoding failure of a damaged file is a finding, not a crash
        problems.append(Problem(rel, f"cannot be read as npz ({type(exc).__name__}: {exc})", "regenerate the episode"))
        return None


def check_dataset(path, *, checksums: bool = True) -> list:
    """Every problem found in the dataset folder ``path``, as :class:`decafsim.data.dataset.format.Problem`
    (file relative to ``path``, what is wrong, how to fix it); an empty list means the dataset is sound.

    Checks: manifest format/version; per episode the listed files exist with the recorded size and
    sha256 (``checksums=False`` skips hashing), episode.json matches its own ``meta_sha256``, its id
    and frame count those of the manifest, the arrays their ``content_sha256`` (skipped with
    ``checksums=False``), every array matches the schema (names, dtypes, shapes, shared T / vertex
    counts / image size, finite values); stray ``.partial`` or unlisted episode folders.
    """
    root = os.fspath(path)
    if not os.path.isfile(os.path.join(root, fmt.MANIFEST_FILE)):
        from ...io.decaf import check_release, is_decaf_release

        if is_decaf_release(root):  # a Decaf release folder (docs/dataset.md, "Real captures")
            return check_release(root)
    try:
        manifest = read_manifest(root)
    except DatasetError as exc:
        lost = manifest_json(root)[1] is not None and os.path.isdir(os.path.join(root, fmt.EPISODES_DIR))
        return [Problem(fmt.MANIFEST_FILE, str(exc), repair_hint(root) if lost else
                        "regenerate the dataset or point to the right folder")]
    problems = []
    listed = set()
    ids = [e.get("id") for e in manifest["episodes"]]
    if len(ids) != len(set(ids)):
        problems.append(Problem(fmt.MANIFEST_FILE, "episode ids are not unique", "regenerate the dataset"))
    total = 0
    for entry in manifest["episodes"]:
        try:
            eid, folder, frames, files = int(entry["id"]), entry["folder"], int(entry["frames"]), entry["files"]
        except (KeyError, TypeError, ValueError) as exc:
            problems.append(Problem(fmt.MANIFEST_FILE, f"malformed episode entry {entry!r} ({exc})", "regenerate the dataset"))
            continue
        total += frames
        listed.add(os.path.basename(folder))
        problems += _check_episode(root, eid, folder, frames, files, checksums, manifest.get("generator", {}))
    if "frame_count" in manifest and manifest["frame_count"] != total:
        problems.append(Problem(fmt.MANIFEST_FILE, f"frame_count is {manifest['frame_count']} but the episodes sum to {total}",
                                "resume the writer on the folder to rewrite the manifest"))
    episodes_dir = os.path.join(root, fmt.EPISODES_DIR)
    names = sorted(os.listdir(episodes_dir)) if os.path.isdir(episodes_dir) else []
    for name in names:
        rel = f"{fmt.EPISODES_DIR}/{name}"
        if name.endswith(fmt.PARTIAL_SUFFIX):
            problems.append(Problem(rel, "incomplete episode left by an interrupted writer",
                                    "resume the writer (it deletes .partial folders) or delete the folder"))
        elif name not in listed:
            what = "complete episode folder not listed in the manifest" if fmt.parse_episode_folder(name) is not None \
                else "unexpected entry in the episodes folder"
            problems.append(Problem(rel, what, "resume the writer: it registers the folder if its arrays and episode.json "
                                    "match their own digests and regenerates it otherwise; or delete it"))
    for name in sorted(os.listdir(root)):
        if name not in _IGNORED_ROOT and not name.endswith(".tmp"):
            problems.append(Problem(name, "unexpected file in the dataset folder", "move it elsewhere"))
    return problems


def _check_episode(root, eid, folder, frames, files, checksums, generator):
    problems = []
    ep_dir = os.path.join(root, folder)
    if folder != f"{fmt.EPISODES_DIR}/{fmt.episode_folder(eid)}":
        problems.append(Problem(fmt.MANIFEST_FILE, f"episode {eid} has folder {folder!r}, expected "
                                f"'{fmt.EPISODES_DIR}/{fmt.episode_folder(eid)}'", "regenerate the dataset"))
    if not os.path.isdir(ep_dir):
        return problems + [Problem(folder, f"episode {eid} is listed in the manifest but its folder is missing",
                                   "regenerate the episode (resuming the writer drops the entry and rewrites it)")]
    for required in (fmt.LABELS_FILE, fmt.IMAGES_FILE, fmt.META_FILE):
        if required not in files:
            problems.append(Problem(f"{folder}/{required}", "required file not listed in the manifest", "regenerate the episode"))
    for name, info in sorted(files.items()):
        rel = f"{folder}/{name}"
        full = os.path.join(ep_dir, name)
        if not os.path.isfile(full):
            problems.append(Problem(rel, "file listed in the manifest is missing", "regenerate the episode"))
            continue
        size = os.path.getsize(full)
        if "bytes" in info and size != info["bytes"]:
            problems.append(Problem(rel, f"size is {size} bytes, the manifest says {info['bytes']}", "regenerate the episode"))
        elif checksums and sha256_file(full) != info.get("sha256"):
            problems.append(Problem(rel, "sha256 checksum does not match the manifest (the file changed or is corrupt)",
                                    "regenerate the episode"))
    for name in sorted(os.listdir(ep_dir)):
        if name not in files:
            problems.append(Problem(f"{folder}/{name}", "file not listed in the manifest", "delete it or regenerate the episode"))
    meta_path = os.path.join(ep_dir, fmt.META_FILE)
    meta = None
    if os.path.isfile(meta_path):
        meta_rel = f"{folder}/{fmt.META_FILE}"
        try:
            with builtins.open(meta_path) as f:
                meta = json.load(f)
            if not isinstance(meta, dict):
                raise ValueError(f"a JSON {type(meta).__name__}, not an object")
        except (OSError, ValueError) as exc:
            problems.append(Problem(meta_rel, f"unreadable ({exc})", "regenerate the episode"))
            meta = None
    if meta is not None:
        stored = meta.get("meta_sha256")
        if stored is not None and stored != meta_digest(meta):
            problems.append(Problem(meta_rel, f"does not match its own meta_sha256 (stored {str(stored)[:12]}..., computed "
                                    f"{meta_digest(meta)[:12]}...): a value in it changed", "regenerate the episode"))
        if meta.get("generator") is not None and meta["generator"] != generator:
            problems.append(Problem(meta_rel, f"written with generator parameters {meta['generator']}, the manifest's are "
                                    f"{generator} (another run's episode)", "move it out or regenerate the episode"))
        if "id" in meta and meta["id"] != eid:
            problems.append(Problem(meta_rel, f"id is {meta['id']!r}, the manifest says {eid}", "regenerate the episode"))
        try:
            meta_frames = int(meta.get("frames", -1))
        except (TypeError, ValueError):
            meta_frames = None
        if meta_frames != frames:
            problems.append(Problem(meta_rel, f"frames is {meta.get('frames')}, the manifest says {frames}",
                                    "regenerate the episode"))
    labels_path, images_path = os.path.join(ep_dir, fmt.LABELS_FILE), os.path.join(ep_dir, fmt.IMAGES_FILE)
    if os.path.isfile(labels_path) and os.path.isfile(images_path):
        labels = _npz(labels_path, f"{folder}/{fmt.LABELS_FILE}", problems)
        images = _npz(images_path, f"{folder}/{fmt.IMAGES_FILE}", problems)
        if labels is not None and images is not None:
            problems += fmt.schema_problems(labels, images, frame_count=frames, labels_where=f"{folder}/{fmt.LABELS_FILE}",
                                            images_where=f"{folder}/{fmt.IMAGES_FILE}")
            want = recorded_content_digest(meta) if meta is not None else None
            got = content_digest(labels, images) if checksums and want is not None else want
            if got != want:
                problems.append(Problem(f"{folder}/{fmt.LABELS_FILE}", f"the arrays of {fmt.LABELS_FILE} and {fmt.IMAGES_FILE} "
                                        f"have content sha256 {got[:12]}..., {fmt.META_FILE} records {want[:12]}...",
                                        "regenerate the episode"))
    return problems
