"""The grid of SolverVolumetric's persistent kernel (``Schedule.PERSISTENT``, kernels/xpbd_tet_persistent.py) and of
its one-block-per-scene form (``Schedule.BLOCK``): the tets it sweeps, the work of its largest phase, whether one item
per thread fits the device, its blocks and threads (host arithmetic, tested without a GPU)."""

import numpy as np

PERSISTENT_MAX_THREADS = 256
"""The persistent kernel's largest block: one block per SM, resident at any register count (65,536 per SM over at most
255 per thread; benchmarks/gpu/kernel_registers.py counts 140 to 248 across its variants for sm_90); more work than
SMs x this many threads loops in each thread."""


BLOCK_THREADS = 512
"""BLOCK's threads per block (one block per scene, one per SM at the kernel's register cap,
kernels/xpbd_tet_persistent.py BLOCK_MAX_REGISTERS). H100, 256 default heads, ms per frame: 512 threads 134.8, 384
137.0, 256 (two blocks per SM, 256 heads at once) 167.5; the Jacobi launches 225.5, Newton's tet XPBD 255.6
(benchmarks/results/bench_volumetric_h100_x256.json)."""

BLOCK_MAX_THREADS = 512
"""BLOCK's largest block: one per SM at its register cap of 128."""

PERSISTENT_SKIN_LANES = 8
"""Threads per skin point in the persistent kernel's contact and friction phases on CUDA (a power of two <= 32): each
takes every 8th capsule of the hand's soft minimum, so the points under the finger cost a few capsules' latency
each instead of all of them in one thread."""


def moving_tets(model) -> np.ndarray:
    """Indices of the tets with a node of nonzero inverse mass (the others move nothing), int32."""
    return np.flatnonzero((model.inv_mass.numpy()[model.tets_host] > 0.0).any(axis=1)).astype(np.int32)


def persistent_work(model) -> int:
    """Items in the persistent kernel's largest phase: moving tets, nodes or skin points."""
    return max(len(moving_tets(model)), model.node_count, model.skin_count)


def persistent_fit(model, sm_count: int, block_threads=None) -> tuple[bool, str]:
    """(fits, why): whether the persistent grid on ``sm_count`` SMs of ``block_threads`` (default
    PERSISTENT_MAX_THREADS) gives each thread at most one moving tet, node and skin point of ``model``
    (:func:`persistent_work`), the regime it was measured in (AUTO's test); more work loops in each thread."""
    threads = PERSISTENT_MAX_THREADS if block_threads is None else int(block_threads)
    work, cap = persistent_work(model), int(sm_count) * threads
    return work <= cap, f"{work:,} items in its largest phase, {sm_count} SMs x {threads} threads = {cap:,}"


def persistent_grid(work: int, sm_count: int, block_threads=None) -> tuple[int, int]:
    """(blocks, threads per block) of the persistent kernel for ``work`` items in its largest phase (moving tets,
    nodes or skin points): at most one block per SM, so all are resident; ``block_threads`` None gives each thread
    one item where SMs x PERSISTENT_MAX_THREADS suffice (a multiple of 32, at least 64), else the largest block and
    grid-stride loops."""
    if block_threads is None:
        per_sm = -(-int(work) // int(sm_count))
        block_threads = min(max(32 * -(-per_sm // 32), 64), PERSISTENT_MAX_THREADS)
    return min(int(sm_count), max(-(-int(work) // int(block_threads)), 1)), int(block_threads)
