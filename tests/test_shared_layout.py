"""Block layouts of the shared-memory persistent kernel (decafsim/solvers/xpbd/shared_layout.py), checked on the host.

The kernel itself runs only on CUDA (benchmarks/gpu/check_solver.py compares it with the CPU); what it
sums is fixed here: every tile slot has exactly one writer, and a vertex's slots hold its incidences'
corrections in the order of the Jacobi atomics, so a float32 emulation of the tile gives the bits of
summing in incidence order.
"""

import numpy as np
import pytest

from decafsim.sim.scene import SceneBuilder
from decafsim.solvers.xpbd.launch import vertex_incidences
from decafsim.solvers.xpbd.shared_layout import block_halo, element_layout, rcb_order
from shapes import grid


def _model(n, scenes=1):
    V, F = grid(n, n, 0.005)
    b = SceneBuilder()
    b.add_head(V, F, stiffness=0.4, pinned=np.arange(len(V)) < n)
    if scenes > 1:
        b.replicate(scenes)
    m = b.finalize("cpu")
    start, code = vertex_incidences(m.elem_idx_host, m.vertex_count)
    return m, start, code


def _check(layout, m, start, code, lanes, sm_count):
    """Coverage, limits and the one-writer, incidence-order property; returns the emulated vertex sums."""
    L, E = layout, m.elem_idx_host
    assert L.blocks <= sm_count, f"{L.blocks} blocks on {sm_count} SMs"
    assert sorted(L.vertex.tolist()) == list(range(m.vertex_count)), "each vertex in exactly one block"
    assert L.tile % 32 == 0 and L.threads % 32 == 0 and L.threads % lanes == 0, (L.tile, L.threads)
    rng = np.random.default_rng(1)
    d = rng.normal(size=(len(E), 4, 3)).astype(np.float32)  # an element's correction of its vertex r
    sums = np.zeros((m.vertex_count, 3), np.float32)
    for b in range(L.blocks):
        e0, e1, v0, v1 = L.elem_start[b], L.elem_start[b + 1], L.vertex_start[b], L.vertex_start[b + 1]
        assert e1 - e0 <= L.threads and (v1 - v0) * lanes <= L.threads, (b, e1 - e0, v1 - v0, L.threads)
        assert len(set(L.elem[e0:e1].tolist())) == e1 - e0, f"block {b} evaluates an element twice"
        end = L.vertex_slot[v1 + b]
        assert end <= L.tile, (b, end, L.tile)
        writer = np.full(end, -1, np.int64)  # element * 4 + role of each slot's writer
        tile = np.zeros((L.tile, 3), np.float32)
        for k in range(e0, e1):
            for r in range(4):
                s = L.elem_slot[k, r]
                if s >= 0:
                    assert writer[s] == -1, f"block {b}: slot {s} written twice"
                    writer[s] = L.elem[k] * 4 + r
                    tile[s] = d[L.elem[k], r]
        assert (writer >= 0).all(), f"block {b}: slots {np.nonzero(writer < 0)[0][:5]} without a writer"
        for g, v in enumerate(L.vertex[v0:v1]):
            j0, j1 = L.vertex_slot[v0 + b + g], L.vertex_slot[v0 + b + g + 1]
            assert writer[j0:j1].tolist() == code[start[v]:start[v + 1]].tolist(), f"vertex {v}: slots out of order"
            acc = np.zeros(3, np.float32)
            for j in range(j0, j1):
                acc = acc + tile[j]
            sums[v] = acc
    ref = np.zeros((m.vertex_count, 3), np.float32)  # summed in incidence order, as the Jacobi atomics on CPU
    for v in range(m.vertex_count):
        acc = np.zeros(3, np.float32)
        for c4 in code[start[v]:start[v + 1]]:
            acc = acc + d[c4 >> 2, c4 & 3]
        ref[v] = acc
    assert np.array_equal(sums, ref), f"max |tile sum - incidence-order sum| {np.abs(sums - ref).max():.3g}"


@pytest.mark.parametrize("n, scenes, lanes, sm_count", [(9, 1, 8, 132), (9, 3, 2, 4), (30, 1, 8, 132), (30, 2, 4, 32)])
def test_layouts_give_every_slot_one_writer_in_incidence_order(n, scenes, lanes, sm_count):
    """The element layout: every tile slot has one writer and each vertex's slots hold its incidences in order."""
    m, start, code = _model(n, scenes)
    el = element_layout(m.elem_idx_host, start, code, m.rest_q.numpy(), m.scene_vertex_start.numpy(), lanes,
                        sm_count=sm_count)
    assert el is not None
    _check(el, m, start, code, lanes, sm_count)


def test_element_layout_evaluates_each_element_in_few_blocks_of_the_smallest_size():
    """A 72 x 72 sheet (5,184 vertices, as many as the default head) on 132 SMs, 8 lanes: compact patches
    evaluate each element in about 1.5 blocks, less than half of evaluating it at each of its vertices (what
    one thread per incidence did: 4.0 per element here); the block size is the smallest that fits, and on 4 SMs
    none does."""
    m, start, code = _model(72)
    el = element_layout(m.elem_idx_host, start, code, m.rest_q.numpy(), m.scene_vertex_start.numpy(), 8, sm_count=132)
    per_elem_inc, per_elem_el = len(code) / m.element_count, len(el.elem) / m.element_count
    assert per_elem_el < 0.5 * per_elem_inc, f"evaluations per element: element {per_elem_el:.2f}, per incidence {per_elem_inc:.2f}"
    assert element_layout(m.elem_idx_host, start, code, m.rest_q.numpy(), m.scene_vertex_start.numpy(), 8,
                          sm_count=132, threads=el.threads - 32) is None, "the smallest block size that fits"
    assert element_layout(m.elem_idx_host, start, code, m.rest_q.numpy(), m.scene_vertex_start.numpy(), 8,
                          sm_count=4) is None, "5,184 vertices do not fit 4 blocks of 1,024 threads"


def test_rcb_order_is_a_permutation_of_compact_runs():
    """Recursive bisection of a 32 x 32 grid (5 mm spacing) into leaves of <= 16 points: every leaf is a
    4 x 4 patch (15 mm across its diagonal extent per axis), where 16 consecutive indices form a strip."""
    V, _ = grid(32, 32, 0.005)
    o = rcb_order(V, leaf=16)
    assert sorted(o.tolist()) == list(range(len(V)))
    ext = np.ptp(V[o].reshape(-1, 16, 3), axis=1).max(1)
    assert ext.max() <= 0.015 + 1e-9, f"largest leaf extent {ext.max() * 1e3:.1f} mm"
    assert np.ptp(V[:16], axis=0).max() > 0.07, "consecutive indices of the grid form a strip"


@pytest.mark.parametrize("n, scenes", [(12, 1), (9, 3)])
def test_block_halo_slots_give_each_elements_vertices_and_the_halos_are_symmetric(n, scenes):
    """decafsim.solvers.xpbd.shared_layout.block_halo (the dataflow kernel): own vertices then halo at the local slots, the
    element's vertices found there, halo = exactly the other blocks' vertices the block's elements touch, and
    a touches b's vertices iff b touches a's (what makes two versions of each position enough)."""
    m, start, code = _model(n, scenes)
    L = element_layout(m.elem_idx_host, start, code, m.rest_q.numpy(), m.scene_vertex_start.numpy(), 4, sm_count=8)
    H = block_halo(L, m.elem_idx_host)
    E = m.elem_idx_host
    owner = np.empty(m.vertex_count, np.int64)
    reads = np.zeros((L.blocks, L.blocks), bool)
    for b in range(L.blocks):
        own = L.vertex[L.vertex_start[b]:L.vertex_start[b + 1]]
        owner[own] = b
    for b in range(L.blocks):
        own = L.vertex[L.vertex_start[b]:L.vertex_start[b + 1]]
        halo = H.halo[H.halo_start[b]:H.halo_start[b + 1]]
        assert len(own) + len(halo) <= H.capacity and H.capacity % 32 == 0, (b, len(own), len(halo), H.capacity)
        table = np.concatenate([own, halo])
        ev = E[L.elem[L.elem_start[b]:L.elem_start[b + 1]]]
        loc = H.elem_local[L.elem_start[b]:L.elem_start[b + 1]]
        assert np.array_equal(loc < 0, ev < 0), b
        assert np.array_equal(table[loc[loc >= 0]], ev[ev >= 0]), f"block {b}: local slots do not give the elements' vertices"
        touched = np.unique(ev[ev >= 0])
        assert np.array_equal(halo, touched[owner[touched] != b]), f"block {b}: halo {halo} is not the foreign vertices touched"
        reads[b, owner[halo]] = True
    assert reads.any() and np.array_equal(reads, reads.T), "the blocks' halos are not symmetric"
