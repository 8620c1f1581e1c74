"""Greedy graph colouring of constraints for Gauss-Seidel on parallel hardware (host, numpy).

Two constraints conflict when they share a vertex. Constraints of one colour can then be
projected by one kernel launch without races, which keeps Gauss-Seidel deterministic.
"""

import numpy as np

from ..errors import SceneError

__all__ = ["color_constraints", "color_order", "balance_colours"]

_MAX_COLORS = 62


def color_constraints(indices: np.ndarray, vertex_count: int) -> np.ndarray:
    """Greedy colouring: each constraint takes the lowest colour unused by its vertices.

    Args:
        indices: vertex indices of each constraint, int [constraint_count, k].
        vertex_count: number of vertices (indices must lie in [0, vertex_count)).

    Returns:
        colours, int32 [constraint_count], in [0, colour_count). The result depends only on
        the order of the rows, so disjoint meshes colour as they would alone.
    """
    idx = np.asarray(indices, dtype=np.int64)
    if idx.ndim != 2:
        raise SceneError(f"constraint indices must be 2-D [count, k], got shape {idx.shape}")
    if idx.size and (idx.min() < 0 or idx.max() >= vertex_count):
        raise SceneError(
            f"constraint vertex index out of range [0, {vertex_count}): min {idx.min()}, max {idx.max()}"
        )
    used = [0] * vertex_count
    colours = np.empty(len(idx), np.int32)
    for c, row in enumerate(idx.tolist()):
        mask = 0
        for v in row:
            mask |= used[v]
        col = (~mask & (mask + 1)).bit_length() - 1
        if col >= _MAX_COLORS:
            raise SceneError(f"constraint {c} needs more than {_MAX_COLORS} colours; the mesh valence is too high")
        bit = 1 << col
        for v in row:
            used[v] |= bit
        colours[c] = col
    return colours


def color_order(colours: np.ndarray):
    """Permutation grouping constraints by colour (stable) and the colour offsets.

    Returns:
        order: int64 [constraint_count], constraints sorted by colour, original order within one.
        offsets: int64 [colour_count + 1], colour k occupies ``order[offsets[k]:offsets[k + 1]]``.
    """
    colours = np.asarray(colours, dtype=np.int64)
    order = np.argsort(colours, kind="stable")
    n = int(colours.max()) + 1 if colours.size else 0
    offsets = np.zeros(n + 1, np.int64)
    offsets[1:] = np.cumsum(np.bincount(colours, minlength=n))
    return order, offsets


def balance_colours(indices: np.ndarray, colours: np.ndarray, lanes: int) -> np.ndarray:
    """Move constraints between colours so that fewer rounds of ``lanes`` parallel threads cover them.

    A block of ``lanes`` threads projects colour k in ceil(n_k / lanes) rounds, with a barrier after
    each colour: a colour of 1,109 constraints costs 5 rounds at 256 lanes, 4 would be full. For each
    colour of more than ``lanes`` constraints, smallest last round first, this tries to move the
    constraints of its last round into colours where they conflict with nothing and fill a free slot of
    that colour's last round (so no colour gains a round); a trial that cannot move the whole last round
    is undone. The result is again a valid colouring (no two constraints of a colour share a vertex) of
    the same colours, none emptied; a mesh whose colours all fit one round is left as it is.
    Deterministic: it depends only on the inputs.

    Args:
        indices: vertex indices of each constraint, int [constraint_count, k] (no -1).
        colours: a valid colouring of them, int [constraint_count] (e.g. :func:`color_constraints`).
        lanes: threads that project one colour's constraints side by side (e.g. a CUDA block's 256).

    Returns:
        colours, int32 [constraint_count].

    Default head (14,934 elements, 22 colours): 73 -> 59 rounds at 256 lanes (58.3 at best).
    """
    idx = np.asarray(indices, dtype=np.int64)
    col = np.asarray(colours, dtype=np.int64).copy()
    if len(col) == 0:
        return col.astype(np.int32)
    vertex_count = int(idx.max()) + 1
    C = int(col.max()) + 1
    used = [0] * vertex_count
    rows = idx.tolist()
    for row, c in zip(rows, col.tolist()):
        for v in row:
            used[v] |= 1 << c
    members = [list(np.flatnonzero(col == k)) for k in range(C)]
    size = [len(m) for m in members]

    def spare(j):
        return (-size[j]) % lanes

    tried = set()
    while True:
        # the colour with the fewest constraints in its last round that has not been tried since the last move
        candidates = sorted((size[k] % lanes, k) for k in range(C) if size[k] > lanes and size[k] % lanes and k not in tried)
        if not candidates:
            break
        excess, k = candidates[0]
        tried.add(k)
        moves = []
        free = {j: spare(j) for j in range(C) if j != k and spare(j) > 0}  # in colour order
        for e in reversed(members[k]):  # the last ones (any member would do: all share the colour)
            if len(moves) == excess:
                break
            mask = 0
            for v in rows[e]:
                mask |= used[v]
            for j in free:
                if free[j] > 0 and not mask >> j & 1:
                    moves.append((e, j))
                    free[j] -= 1
                    for v in rows[e]:  # reserve the vertices in j for this trial
                        used[v] |= 1 << j
                    break
        if len(moves) < excess:  # undo the trial reservations
            for e, j in moves:
                for v in rows[e]:
                    used[v] &= ~(1 << j)
            continue
        for e, j in moves:
            for v in rows[e]:
                used[v] &= ~(1 << k)
            col[e] = j
            members[j].append(e)
            size[j] += 1
        moved = {e for e, _ in moves}
        members[k] = [e for e in members[k] if e not in moved]
        size[k] -= len(moves)
        tried = set()  # the sizes changed: every colour may be tried again
    return col.astype(np.int32)
