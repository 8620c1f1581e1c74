"""Which thread of the shared-memory persistent kernel (kernels/xpbd_gather_shared.py) evaluates which
element, and where each vertex finds its corrections: the kernel's block layout, built on the host.

Block b owns some vertices (``vertex[vertex_start[b]:vertex_start[b + 1]]``, one group of ``lanes``
threads each) and a tile of shared memory holding one correction per incidence of those vertices
(vertex g's at ``vertex_slot[vertex_start[b] + b + g]`` up to the next vertex's start, in the order of
:func:`decafsim.solver.vertex_incidences`, which is the order the Jacobi atomics add them on CPU).
Thread t of the block evaluates element ``elem[elem_start[b] + t]`` and writes its correction of the
element's vertex r into the tile at ``elem_slot[...][r]`` (-1: that vertex belongs to another block).
Every tile slot has exactly one writer, so the sums and their order are those of the other Jacobi paths.

Two layouts:

* :func:`incidence_layout` (the eleventh session's): consecutive vertices, one thread per incidence:
  an element is evaluated once at each of its vertices (up to 4 times; its copies stay equal).
* :func:`element_layout`: vertices ordered by recursive coordinate bisection of their rest
  positions (compact patches), one thread per element of the block: an element is evaluated once
  per block it touches. On the default head (4,980 vertices, 14,934 elements), 8 lanes: 125 blocks
  of 320 threads with at most 233 elements each, against 126 blocks of 480 threads (59,736
  incidences) for the incidence layout; 320 threads per SM leave 168 registers per thread, not 128.
"""

from dataclasses import dataclass

import numpy as np

__all__ = ["SharedLayout", "incidence_layout", "element_layout", "rcb_order", "block_neighbours"]


@dataclass(frozen=True)
class SharedLayout:
    """Host arrays of a shared-kernel layout (int32). ``threads`` per block; ``tile``: the tile's entries
    (the most incidences of any block, rounded up to a multiple of 32)."""

    kind: str  # "incidence" or "element"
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


def _layout(order, cuts, inc_start, inc_code, threads, per_incidence: bool):
    """The layout of blocks ``order[cuts[b]:cuts[b + 1]]``: one entry per incidence of the block's vertices
    (``per_incidence``) or per element they touch, in ascending element order."""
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
        if per_incidence:
            uniq, row = c, np.arange(len(c))
        else:
            uniq, row = np.unique(c, return_inverse=True)
        s = np.full((len(uniq), 4), -1, np.int64)
        s[row, r] = np.arange(len(c))
        elems.append(uniq)
        slots.append(s)
        elem_start.append(elem_start[-1] + len(uniq))
    tile = max(32, -(-max(int(v[-1]) for v in vslot) // 32) * 32)
    i32 = lambda x: np.ascontiguousarray(x, dtype=np.int32)  # noqa: E731
    return SharedLayout(
        kind="incidence" if per_incidence else "element", threads=int(threads), tile=int(tile), elem_start=i32(elem_start), elem=i32(np.concatenate(elems)),
        elem_slot=i32(np.concatenate(slots)).reshape(-1, 4), vertex_start=i32(cuts), vertex=i32(order),
        vertex_slot=i32(np.concatenate(vslot)))


def incidence_layout(inc_start, inc_code, threads, block_vertex) -> SharedLayout:
    """One thread per incidence, blocks of consecutive vertices ``block_vertex`` [blocks + 1]
    (:func:`decafsim.solver.incidence_blocks`, which chose ``threads``)."""
    n = len(inc_start) - 1
    return _layout(np.arange(n), np.asarray(block_vertex, np.int64), inc_start, inc_code, threads, True)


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
                return _layout(order, np.asarray(cuts), start, code, T, False)
    return None


def block_neighbours(layout: SharedLayout, elem_idx):
    """(start [blocks + 1], neighbour [...]) int32: the other blocks owning a vertex of block b's elements,
    ascending, at ``neighbour[start[b]:start[b + 1]]``. Symmetric, as a block holds every element its vertices
    touch; the dataflow kernel waits for exactly these (kernels/tagged_positions.py)."""
    e = np.asarray(elem_idx, np.int64).reshape(-1, 4)
    owner = np.full(len(layout.vertex), -1, np.int64)
    for b in range(layout.blocks):
        owner[layout.vertex[layout.vertex_start[b]:layout.vertex_start[b + 1]]] = b
    start, nbrs = [0], []
    for b in range(layout.blocks):
        v = e[layout.elem[layout.elem_start[b]:layout.elem_start[b + 1]]].ravel()
        o = np.unique(owner[v[v >= 0]])
        o = o[o != b]
        nbrs.append(o)
        start.append(start[-1] + len(o))
    i32 = lambda x: np.ascontiguousarray(x, dtype=np.int32)  # noqa: E731
    return i32(start), i32(np.concatenate(nbrs) if nbrs else np.zeros(0))
