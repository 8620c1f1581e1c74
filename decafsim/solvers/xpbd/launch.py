"""Launch sizes of the surface solver's CUDA kernels: register caps, the block kernel's shared tile, the
persistent kernel's block layout (kernels/xpbd_block.py, kernels/xpbd_gather_shared.py).

Pure host arithmetic on the model's arrays and the device's SM count, so every rule is tested on the CPU.
"""

import numpy as np

from ...sim.scene import COLOUR_LANES
from .shared_layout import element_layout

__all__ = ["CUDA_BLOCK_DIM", "PERSISTENT_LANES", "block_register_cap", "register_cap",
           "vertex_incidences", "persistent_layout"]

CUDA_BLOCK_DIM = COLOUR_LANES
"""Threads per scene (256) of the one-block-per-scene Gauss-Seidel kernel that CUDA uses by default
(``Schedule.BLOCK``; AUTO from :data:`decafsim.solvers.schedule.BLOCK_MIN_SCENES` scenes on): the lanes the
model's colours are balanced for (``decafsim.sim.scene.COLOUR_LANES``), so the two cannot drift apart. Checked on an
H200 (benchmarks/gpu/check_solver.py): equal to the CPU sequential kernel within 3.7e-9 m and
deterministic; 1024 threads do not launch there (the kernel's registers)."""

PERSISTENT_LANES = 4
"""Threads per vertex for the contact, friction and sums of the persistent kernel: with the contact planes the fastest
measured on an H100 for the default head (0.45 ms per frame; 8 lanes 0.48, 2 lanes 0.46)."""

CUDA_SHARED_BLOCK_REGISTERS = 80
"""Register cap of the default CUDA block kernel (positions in shared memory) when a model has more
than two scenes per SM: 3 blocks of 256 threads then fit an SM (registers and 3 x 60 KB of shared
memory for a 5k head) instead of 2. H100, 1,024 heads, 10 x 10, full: 91.5 ms per frame capped vs
100.3 uncapped (benchmarks/README.md); with fewer scenes the cap would only add spills."""

CUDA_SHARED_BLOCK_REGISTERS_TWO = 128
"""The block kernel's cap for one to two scenes per SM: 2 blocks of 256 threads per SM. Uncapped, the kernel
takes 153 registers with the contact planes, one block per SM, so 256 heads ran in two waves: 31.3 ms per frame on
an H100 against 20.2 with the cap (docs/design/solver.md)."""


def block_register_cap(scene_count: int, sm_count: int):
    """The default block kernel's register cap for ``scene_count`` scenes on ``sm_count`` SMs: None up to one
    scene per SM, :data:`CUDA_SHARED_BLOCK_REGISTERS_TWO` up to two, :data:`CUDA_SHARED_BLOCK_REGISTERS` above."""
    if scene_count > 2 * sm_count:
        return CUDA_SHARED_BLOCK_REGISTERS
    if scene_count > sm_count:
        return CUDA_SHARED_BLOCK_REGISTERS_TWO
    return None


def vertex_incidences(elem_idx: np.ndarray, vertex_count: int):
    """The elements at each vertex, for the persistent Jacobi kernel (kernels/xpbd_gather_shared.py).

    ``elem_idx`` [M, 4] int (-1: no hinge). Returns (start [N + 1], code [incidences]) with vertex
    i's incidences at code[start[i]:start[i + 1]], each element index * 4 + the vertex's slot in the
    element (0..3), in element order (the order in which the Jacobi atomics add them on CPU).
    """
    e = np.asarray(elem_idx, np.int64).reshape(-1, 4)
    c, r = np.nonzero(e >= 0)  # row-major: element order, then slot
    v = e[c, r]
    order = np.argsort(v, kind="stable")
    start = np.zeros(int(vertex_count) + 1, np.int64)
    np.add.at(start, v + 1, 1)
    return np.cumsum(start).astype(np.int32), (c * 4 + r)[order].astype(np.int32)


def register_cap(threads_per_sm: int) -> int:
    """Most registers per thread at which ``threads_per_sm`` threads fit one H100 / H200 SM.

    An SM's 65,536 registers sit in 4 sub-partitions of 16,384, each holding whole warps, and a warp
    takes its registers in units of 256 (8 per thread): a warp of R registers takes
    ceil(32 R / 256) * 256 of them, and ceil(warps / 4) warps share a sub-partition. This is what the
    driver enforces (measured on an H100: a 104-register cap launches at most 512 threads per block,
    96 at most 640, 64 at most 1,024); 65,536 / threads alone overestimates it.
    """
    per_partition = -(-(-(-int(threads_per_sm) // 32)) // 4)
    return 16384 // per_partition // 256 * 256 // 32

def persistent_layout(elem_idx, inc_start, inc_code, points, scene_vertex_start, *, sm_count: int):
    """The block layout of the CUDA persistent kernel (kernels/xpbd_gather_shared.py), or None where it does not fit.

    :func:`decafsim.solvers.xpbd.shared_layout.element_layout`: one thread per element of compact vertex patches, at most one block
    per SM (the blocks exchange positions while all are resident). None: the mesh needs more blocks than the device
    has SMs, and AUTO runs another schedule.
    """
    return element_layout(elem_idx, inc_start, inc_code, points, scene_vertex_start, PERSISTENT_LANES,
                          sm_count=sm_count, threads=None)
