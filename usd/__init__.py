"""decafsim.usd: USD scene exchange (the only part of decafsim that imports pxr).

Export a :class:`decafsim.sim.recording.Recording` with :func:`write_recording` (or stream frames
with :class:`WriterUSD`), read any stage's meshes with :func:`read_meshes` / :func:`read_head`,
read decafsim's own stages back with :func:`read_recording` / :func:`read_primvars`, and
validate with :func:`check_stage` (the ``decafsim usd-check`` command: OpenUSD's validators,
NVIDIA's asset validator when installed, and decafsim's checks). Layout and DCC notes:
docs/usd.md.

Importing this package does not import pxr; the submodules import it on first use and raise
:class:`decafsim.MissingDependencyError` naming the ``usd`` extra when usd-core is missing.
"""

import importlib

__all__ = [
    "WriterUSD",
    "write_recording",
    "write_episode",
    "camera_to_usd",
    "read_meshes",
    "read_head",
    "read_recording",
    "read_primvars",
    "check_stage",
    "Issue",
    "colormap",
]

_WHERE = {
    "WriterUSD": "writer",
    "write_recording": "writer",
    "write_episode": "episode",
    "camera_to_usd": "writer",
    "read_meshes": "reader",
    "read_head": "reader",
    "read_recording": "reader",
    "read_primvars": "reader",
    "check_stage": "check",
    "Issue": "check",
    "colormap": "colors",
}


def __getattr__(name):
    if name in _WHERE:
        return getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
    raise AttributeError(f"module 'decafsim.usd' has no attribute '{name}'")


def __dir__():
    return sorted(list(globals()) + __all__)
