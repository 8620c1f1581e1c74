"""repair_manifest: rebuild a lost or truncated manifest.json from the episode folders that are intact.

``decafsim dataset-check --repair DIR`` runs it. An episode folder is intact when its episode.json
matches its own ``meta_sha256`` and the arrays numpy loads from its labels.npz and images.npz match
its ``content_sha256`` (:func:`decafsim.data.dataset.integrity.unlisted_episode_problem`); its manifest
entry (files, sizes, sha256, frame count) is then recomputed from the files, exactly as the writer
makes it. Folders that fail are left on disk and out of the manifest, one line each says why
(``decafsim generate --resume`` deletes and regenerates them). The generator parameters come from
the old manifest when it still parses, else from the ``generator`` the intact episodes record.
"""

import json
import os
import shutil

from ...errors import DatasetError
from . import format as fmt
from .integrity import unlisted_episode_problem
from .reader import manifest_json, read_manifest
from .writer import _folder_entry, _lock_folder, _manifest_update, _now, _write_json

__all__ = ["repair_manifest"]


def repair_manifest(path) -> list:
    """Rebuild ``path/manifest.json`` from the intact episode folders (module docstring) -> the
    report: one line per change (stray ``.partial`` folder deleted, folder left out and why, where
    the generator parameters came from), the last line the episode and frame counts.

    Holds the writer's folder lock while it runs; the new manifest replaces the old one atomically.

    Raises:
        DatasetError: no ``episodes/`` folder; another writer holds the folder; a manifest that parses
            but is of another format or version (not rewritten); intact episodes that record
            different generator parameters (episodes of different runs).
    """
    root = os.fspath(path)
    episodes_dir = os.path.join(root, fmt.EPISODES_DIR)
    if not os.path.isdir(episodes_dir):
        raise DatasetError(f"{root}: no {fmt.EPISODES_DIR}/ folder to rebuild a manifest from; this is not a decafsim dataset")
    lock = _lock_folder(root)
    try:
        return _repair(root, episodes_dir)
    finally:
        if lock is not None:
            lock.close()


def _repair(root, episodes_dir):
    lines = []
    old, why = manifest_json(root)
    if why is None:
        old = read_manifest(root)  # parses: of another format or version it is an error, not something to overwrite
    else:
        lines.append(f"{fmt.MANIFEST_FILE}: {why}; rebuilding it from the episode folders")
    entries, generators = {}, {}
    for name in sorted(os.listdir(episodes_dir)):
        rel = f"{fmt.EPISODES_DIR}/{name}"
        full = os.path.join(episodes_dir, name)
        if name.endswith(fmt.PARTIAL_SUFFIX):
            shutil.rmtree(full, ignore_errors=True)
            lines.append(f"{rel}: incomplete episode of an interrupted writer; deleted")
            continue
        eid = fmt.parse_episode_folder(name)
        if eid is None or not os.path.isdir(full):
            lines.append(f"{rel}: not an episode folder; left alone")
            continue
        meta, problem = unlisted_episode_problem(full, eid)
        if problem is not None:
            lines.append(f"{rel}: {problem}; left out of the manifest (`decafsim generate --resume` regenerates it)")
            continue
        recorded = meta.get("generator")
        if old is not None and recorded is not None and recorded != old.get("generator", {}):
            lines.append(f"{rel}: written with generator parameters {recorded}, not the manifest's {old.get('generator', {})} "
                         "(another run's episode); left out of the manifest")
            continue
        entries[eid] = _folder_entry(eid, full)
        if recorded is not None:
            generators.setdefault(json.dumps(recorded, sort_keys=True), (eid, recorded))
    if old is not None:
        manifest = old
    else:
        if len(generators) > 1:
            (a, ga), (b, gb) = list(generators.values())[:2]
            raise DatasetError(f"{root}: episodes {a} and {b} record different generator parameters ({ga} vs {gb}): they "
                               "are from different runs; move one run's folders out, then repair again")
        generator = next(iter(generators.values()))[1] if generators else {}
        lines.append(f"{fmt.MANIFEST_FILE}: generator parameters from the episodes' episode.json" if generators else
                     f"{fmt.MANIFEST_FILE}: no episode records generator parameters; the rebuilt manifest has none")
        manifest = {"format": fmt.FORMAT_NAME, "version": fmt.FORMAT_VERSION, "created": _now(), "generator": generator}
    manifest = _manifest_update(manifest, entries)
    _write_json(os.path.join(root, fmt.MANIFEST_FILE), manifest)
    lines.append(f"{root}: manifest rebuilt with {manifest['episode_count']} episodes ({manifest['frame_count']} frames)")
    return lines
