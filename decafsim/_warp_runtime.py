"""Start Warp's runtime without its CUDA-driver warning, for the command line on a CPU machine.

On a machine without an NVIDIA driver, ``wp.init()`` prints to standard error::

    Warp CUDA warning: Could not find or load the NVIDIA CUDA driver. GPU execution will not be available.

Warp's native library writes this line with ``fprintf(stderr, ...)`` from ``init_cuda_driver()``
(``warp/native/cuda_util.cpp``) while ``wp.init()`` runs. No ``warp.config`` setting turns it
off, and Python's ``warnings`` filters never see it. A CPU machine is a normal, supported case
for decafsim, so the command line says it once, where it is useful: ``decafsim info`` reports
that no CUDA driver was found and that the CPU is used, and ``--device cuda`` fails with a
one-line error. :func:`init_warp` keeps the line out of every other command's output. It runs
``wp.init()`` with file descriptor 2 pointed at a temporary file, then writes back everything
except that one line, in the same order. Other warnings and errors printed during
initialisation still reach the user.

The command line sets :data:`ENV` to ``1`` so that processes it spawns (the ``decafsim generate``
workers, which start Warp through :class:`decafsim.data.episode.EpisodeRunner`) drop the line too.
Library code that calls :func:`init_warp` without that variable gets Warp's plain ``wp.init()``.
"""

import contextlib
import os
import sys
import tempfile

__all__ = ["CUDA_DRIVER_WARNING", "ENV", "drop_cuda_driver_warning", "hide_in_spawned_processes", "init_warp"]

CUDA_DRIVER_WARNING = (
    "Warp CUDA warning: Could not find or load the NVIDIA CUDA driver. GPU execution will not be available."
)
"""The exact line Warp 1.19 prints on a machine without an NVIDIA CUDA driver."""

ENV = "DECAFSIM_HIDE_CUDA_DRIVER_WARNING"
"""Environment variable: ``1`` makes :func:`init_warp` (by default) drop :data:`CUDA_DRIVER_WARNING`."""


def drop_cuda_driver_warning(data: bytes) -> bytes:
    """``data`` (what Warp wrote to standard error) without the :data:`CUDA_DRIVER_WARNING` line(s)."""
    target = CUDA_DRIVER_WARNING.encode()
    return b"".join(line for line in data.splitlines(keepends=True) if line.strip() != target)


@contextlib.contextmanager
def hide_in_spawned_processes():
    """Set :data:`ENV` to ``1`` inside the ``with`` block, so that processes spawned there drop the
    line in their :func:`init_warp`; restore the environment after the block."""
    before = os.environ.get(ENV)
    os.environ[ENV] = "1"
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(ENV, None)
        else:
            os.environ[ENV] = before


def init_warp(*, hide_cuda_driver_warning: bool | None = None) -> None:
    """Run ``wp.init()``, dropping Warp's CUDA-driver warning if asked to.

    Args:
        hide_cuda_driver_warning: drop :data:`CUDA_DRIVER_WARNING` from what ``wp.init()``
            prints. ``None`` means: only if the environment variable :data:`ENV` is ``1``.

    Calling it again, or after Warp has started, is harmless: ``wp.init()`` then prints nothing.
    """
    import warp as wp

    if hide_cuda_driver_warning is None:
        hide_cuda_driver_warning = os.environ.get(ENV, "") == "1"
    if not hide_cuda_driver_warning:
        wp.init()
        return
    _flush(sys.stderr)
    try:
        saved = os.dup(2)
    except OSError:  # no file descriptor 2 (a detached process): nothing would be seen anyway
        wp.init()
        return
    with tempfile.TemporaryFile() as captured:
        os.dup2(captured.fileno(), 2)
        try:
            wp.init()
        finally:
            _flush(sys.stderr)  # Python-level output during init goes through fd 2 as well, in order
            os.dup2(saved, 2)
            os.close(saved)
            captured.seek(0)
            kept = memoryview(drop_cuda_driver_warning(captured.read()))
            while kept:
                kept = kept[os.write(2, kept):]


def _flush(stream) -> None:
    try:
        stream.flush()
    except (AttributeError, OSError, ValueError):  # replaced, closed or detached stream
        pass
