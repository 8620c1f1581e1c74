"""Which thread of the shared-memory persistent kernel (kernels/xpbd_gather_shared.py) evaluates which
element, and where each vertex finds its corrections: the kernel's block layout, built on the host.

Block b owns some vertices (``vertex[vertex_start[b]:vertex_start[b + 1]]``, one group of ``lanes``
threads each) and a tile of shared memory holding one correction per incidence of those vertices
(vertex g's at ``vertex_slot[vertex_start[b] + b + g]`` up to the next vertex's start, in the order of
:func:`decafsim.solvers.xpbd.launch.vertex_incidences`, which is the order the Jacobi atomics add them on CPU).
Thread t of the block evaluates element ``elem[elem_start[b] + t]`` and writes its correction of the
element's vertex r into the tile at ``elem_slot[...][r]`` (-1: that vertex belongs to another block).
Every tile slot has exactly one writer, so the sums and their order are those of the other Jacobi paths.

The layout (:func:`element_layout`): vertices ordered by recursive coordinate bisection of their rest
positions (compact patches), one thread per element of the block: an element is evaluated once per block
it touches. On the default head (4,980 vertices, 14,934 elements), 8 lanes: 125 blocks of 320 threads with
at most 233 elements each; one thread per incidence instead (each element evaluated at each of its
vertices) needed 126 blocks of 480 threads (59,736 incidences) and fewer registers per thread
(docs/design/solver.md).
"""

from dataclasses import dataclass

import numpy as np

__all__ = ["SharedLayout", "BlockHalo", "element_layout", "rcb_order", "block_halo"]


@dataclass(frozen=True)
class SharedLayout:
    """Host arrays of a shared-kernel layout (int32). ``threads`` per block; ``tile``: the tile's entries
    (the most incidences of any block, rounded up to a multiple of 32)."""

    threads: int
    tile: int
    elem_start: np.ndarray  # [blocks + 1]
    elem: np.ndarray  # [entries] element index
    elem_slot: np.ndarray  # [entries, 4] tile slot of the element's vertex r in this block, or -1
    vertex_start: np.ndarray  # [blocks + 1]
    vertex: np.ndarray  # [vertices] vertex index, each vertex once
    vertex_slot: np.ndarray  # [vertices + blocks] block b's vertices' tile starts, then the block's end

    @property
    def blocks(self) -> int:
        return len(self.elem_start) - 1


def _layout(order, cuts, inc_start, inc_code, threads):
    """The layout of blocks ``order[cuts[b]:cuts[b + 1]]``: one entry per element their vertices touch, in ascending
    element order."""
    start = np.asarray(inc_start, np.int64)
    code = np.asarray(inc_code, np.int64)
    elem_start, elems, slots, vslot = [0], [], [], []
    for b in range(len(cuts) - 1):
        verts = order[cuts[b]:cuts[b + 1]]
        counts = start[verts + 1] - start[verts]
        vstart = np.concatenate([[0], np.cumsum(counts)])
        vslot.append(vstart)
        k = np.concatenate([np.arange(start[v], start[v + 1]) for v in verts])  # the block's incidences, slot order
        c, r = code[k] >> 2, code[k] & 3
        uniq, row = np.unique(c, return_inverse=True)
        s = np.full((len(uniq), 4), -1, np.int64)
        s[row, r] = np.arange(len(c))
        elems.append(uniq)
        slots.append(s)
        elem_start.append(elem_start[-1] + len(uniq))
    tile = max(32, -(-max(int(v[-1]) for v in vslot) // 32) * 32)
    i32 = lambda x: np.ascontiguousarray(x, dtype=np.int32)  # noqa: E731
    return SharedLayout(
        threads=int(threads), tile=int(tile), elem_start=i32(elem_start), elem=i32(np.concatenate(elems)),
        elem_slot=i32(np.concatenate(slots)).reshape(-1, 4), vertex_start=i32(cuts), vertex=i32(order),
        vertex_slot=i32(np.concatenate(vslot)))


def rcb_order(points, leaf: int = 16) -> np.ndarray:
    """Indices of ``points`` [N, 3] in recursive-coordinate-bisection order: halve along the longest
    extent until at most ``leaf`` points remain (consecutive runs are compact patches)."""
    points = np.asarray(points, np.float64)
    out, stack = [], [np.arange(len(points))]
    while stack:
        idx = stack.pop()
        if len(idx) <= leaf:
            out.append(idx)
            continue
        p = points[idx]
        axis = int(np.argmax(p.max(0) - p.min(0)))
        idx = idx[np.argsort(p[:, axis], kind="stable")]
        h = len(idx) // 2
        stack += [idx[h:], idx[:h]]  # the lower half is taken first
    return np.concatenate(out) if out else np.zeros(0, np.int64)


def element_layout(elem_idx, inc_start, inc_code, points, scene_vertex_start, lanes: int, *, sm_count: int,
                   threads=None):
    """One thread per element of a block, vertices in :func:`rcb_order` within each scene, or None.

    Each block takes the next vertices of that order while the elements they touch fit its threads
    (one each) and their groups of ``lanes`` threads fit too. ``threads`` None: the smallest multiple of
    32 (>= 64) whose blocks number at most ``sm_count``; None where no block size <= 1,024 gives that few.
    """
    e = np.asarray(elem_idx, np.int64).reshape(-1, 4)
    start = np.asarray(inc_start, np.int64)
    code = np.asarray(inc_code, np.int64)
    n = len(start) - 1
    ss = np.asarray(scene_vertex_start, np.int64)
    order = np.concatenate([a + rcb_order(np.asarray(points)[a:b]) for a, b in zip(ss[:-1], ss[1:])] or [np.zeros(0, np.int64)])
    if n == 0 or len(e) == 0:
        return None
    per_vertex = [code[start[v]:start[v + 1]] >> 2 for v in order]
    widest = max(len(p) for p in per_vertex)
    sizes = [int(threads)] if threads else range(max(64, -(-widest // 32) * 32), 1025, 32)
    for T in sizes:
        if T % lanes or widest > T:
            continue
        mark = np.full(len(e), -1, np.int64)
        cuts, used, nv = [0], 0, 0
        for k, elems in enumerate(per_vertex):  # a vertex's elements are distinct
            new = elems[mark[elems] != len(cuts)]  # those not yet in the current block
            if nv and (used + len(new) > T or (nv + 1) * lanes > T):
                cuts.append(k)
                if len(cuts) - 1 >= sm_count:
                    break
                used, nv = 0, 0
                new = elems
            mark[new] = len(cuts)
            used += len(new)
            nv += 1
        else:
            cuts.append(len(order))
            if len(cuts) - 1 <= sm_count:
                return _layout(order, np.asarray(cuts), start, code, T)
    return None



@dataclass(frozen=True)
class BlockHalo:
    """Where the dataflow kernel's blocks keep their elements' positions (kernels/tagged_positions.py): block b's
    own vertices (``layout.vertex[vertex_start[b]:vertex_start[b + 1]]``) at local slots 0, 1, ..., then its halo,
    the other blocks' vertices its elements touch (``halo[halo_start[b]:halo_start[b + 1]]``, ascending). int32."""

    halo_start: np.ndarray  # [blocks + 1]
    halo: np.ndarray  # [entries] vertex index
    elem_local: np.ndarray  # [layout entries, 4] the local slot of each element vertex, -1 where the element has none
    capacity: int  # the most own + halo vertices of a block, a multiple of 32


def block_halo(layout: SharedLayout, elem_idx) -> BlockHalo:
    """The :class:`BlockHalo` of ``layout``. A block holds every element its vertices touch, so block a's halo holds
    one of b's vertices exactly when b's holds one of a's: the blocks that read a vertex are the ones its block
    reads from (what lets two versions of each position suffice)."""
    e = np.asarray(elem_idx, np.int64).reshape(-1, 4)
    owner = np.full(len(layout.vertex), -1, np.int64)
    local = np.full(len(layout.vertex), -1, np.int64)
    for b in range(layout.blocks):
        own = layout.vertex[layout.vertex_start[b]:layout.vertex_start[b + 1]]
        owner[own] = b
        local[own] = np.arange(len(own))
    start, halos, rows, widest = [0], [], [], 32
    for b in range(layout.blocks):
        ev = e[layout.elem[layout.elem_start[b]:layout.elem_start[b + 1]]]
        v = ev[ev >= 0]
        halo = np.unique(v[owner[v] != b])
        n_own = int(layout.vertex_start[b + 1] - layout.vertex_start[b])
        slot = np.where(owner[np.maximum(ev, 0)] == b, local[np.maximum(ev, 0)], n_own + np.searchsorted(halo, ev))
        rows.append(np.where(ev >= 0, slot, -1))
        halos.append(halo)
        start.append(start[-1] + len(halo))
        widest = max(widest, n_own + len(halo))
    i32 = lambda x: np.ascontiguousarray(x, dtype=np.int32)  # noqa: E731
    return BlockHalo(halo_start=i32(start), halo=i32(np.concatenate(halos) if halos else np.zeros(0)),
                     elem_local=i32(np.concatenate(rows) if rows else np.zeros((0, 4))).reshape(-1, 4),
                     capacity=int(-(-widest // 32) * 32))
