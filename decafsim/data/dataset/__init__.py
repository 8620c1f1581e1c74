"""Versioned on-disk datasets of synthetic hand-face interaction (docs/dataset.md).

``decafsim.data.dataset.open(path)`` -> :class:`Dataset` (``len``, ``episode_ids``, ``episode(i)``) ->
:class:`Episode` (``frames``, ``labels``, ``images(kind)``, ``frame(t)``);
:class:`EpisodeWriter` writes episodes atomically and resumably (and re-verifies what it keeps);
:func:`check_dataset` verifies checksums, digests and the schema; :func:`repair_manifest` rebuilds
a lost or truncated manifest from the intact episode folders; :func:`dataset_digest` identifies a
dataset by its arrays. Needs only numpy (pillow for the optional contact sheets).
"""

from .check import check_dataset
from .format import FORMAT_NAME, FORMAT_VERSION, Problem
from .integrity import content_digest, dataset_digest
from .reader import Dataset, Episode, open_dataset, read_manifest
from .repair import repair_manifest
from .writer import EpisodeBuilder, EpisodeWriter

open = open_dataset  # noqa: A001  (the documented entry point: decafsim.data.dataset.open(path))

__all__ = [
    "open",
    "open_dataset",
    "read_manifest",
    "Dataset",
    "Episode",
    "EpisodeWriter",
    "EpisodeBuilder",
    "check_dataset",
    "repair_manifest",
    "content_digest",
    "dataset_digest",
    "Problem",
    "FORMAT_NAME",
    "FORMAT_VERSION",
]
