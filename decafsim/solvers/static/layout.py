"""Host-side topology of the quasi-static solve: one scene's element map, vertex incidences and vertex colours
(numpy, once per solver; every scene of a model is a replica of scene 0)."""

from dataclasses import dataclass

import numpy as np

from ...geometry.coloring import color_constraints, color_order
from ..xpbd.launch import vertex_incidences

__all__ = ["SceneLayout", "scene_layout"]


@dataclass
class SceneLayout:
    """One scene's topology (n vertices, M1 elements, scene-local indices).

    Attributes:
        elem_v: int32 [scene_count * M1, 4]: the solve's element order, scene-major (element e of scene b at
            b * M1 + e; within a scene sorted by vertex, for locality), with the model's vertex indices (-1: no hinge).
        elem_base, elem_stride: int32 [M1]: scene b's element e is the model's element
            ``elem_base[e] + b * elem_stride[e]`` (the Model orders elements by colour, then scene).
        inc_start: int32 [n + 1], inc_code: int32 [incidences]: vertex i's elements and slots,
            ``inc_code[inc_start[i]:inc_start[i + 1]]`` = local element * 4 + slot (0..3).
        vcolour_start: int32 [vertex colours + 1], vcolour_vertex: int32 [n]: the vertices by colour; two vertices of
            one colour share no element (Gauss-Seidel order of the VBD sweeps).
        cap: the largest step a vertex may take per Newton iteration [m] (half the median rest length).
    """

    elem_v: np.ndarray
    elem_base: np.ndarray
    elem_stride: np.ndarray
    inc_start: np.ndarray
    inc_code: np.ndarray
    vcolour_start: np.ndarray
    vcolour_vertex: np.ndarray
    cap: float


def vertex_colours(idx: np.ndarray, vertex_count: int, inc_start: np.ndarray, inc_code: np.ndarray) -> np.ndarray:
    """Greedy vertex colours int32 [n] such that no element (row of ``idx`` [M, 4], -1 padded) has two vertices of
    one colour: :func:`~decafsim.geometry.coloring.color_constraints` on each vertex's list of elements."""
    counts = np.diff(inc_start)
    width = max(int(counts.max()) if len(counts) else 1, 1)
    rows = np.zeros((vertex_count, width), np.int64)
    for i in range(vertex_count):
        e = inc_code[inc_start[i]:inc_start[i + 1]] // 4
        rows[i] = e[0] if len(e) else 0
        rows[i, :len(e)] = e
    lonely = counts == 0  # a vertex in no element conflicts with nothing: give it its own (unused) element id
    rows[lonely] = len(idx)
    return color_constraints(rows, len(idx) + 1)


def scene_layout(model) -> SceneLayout:
    """The :class:`SceneLayout` of a surface Model (decafsim.sim.scene)."""
    B, n = model.scene_count, model.scene_vertex_count
    cs = np.asarray(model.colour_start.numpy(), np.int64)
    colour_major = np.asarray(model.scene_elem_idx.numpy(), np.int64).reshape(-1, 4)
    rest = np.asarray(model.scene_elem_rest.numpy(), np.float32).reshape(-1, 2)  # for the step cap only
    M1 = len(colour_major)
    perm = np.lexsort((colour_major[:, 1], colour_major[:, 0])) if M1 else np.zeros(0, np.int64)
    local = colour_major[perm]
    k = np.searchsorted(cs, perm, side="right") - 1
    base = (cs[k] * B + (perm - cs[k])).astype(np.int32)
    stride = (cs[k + 1] - cs[k]).astype(np.int32)
    elem_v = np.concatenate([np.where(local >= 0, local + b * n, -1) for b in range(B)]) if M1 else np.zeros((0, 4))
    inc_start, inc_code = vertex_incidences(local, n)
    colours = vertex_colours(local, n, inc_start, inc_code)
    order, offsets = color_order(colours)
    cap = 0.5 * float(np.median(rest[:, 0])) if M1 else 1.0e-3
    return SceneLayout(elem_v.astype(np.int32), base, stride, inc_start.astype(np.int32),
                       inc_code.astype(np.int32), offsets.astype(np.int32), order.astype(np.int32), cap)
