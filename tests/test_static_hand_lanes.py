"""The hand's contact terms shared by a warp's lanes (kernels/static_hand_lanes.py), on the CPU: with one lane the
cooperative union and its curvature are kernels/static_energy.py's serial forms bit for bit, near and far from a posed
hand of 21 tapered capsules swept between two poses; and SolverStatic's ``hand_lanes`` refusals."""

import numpy as np
import pytest
import warp as wp

from decafsim.errors import SolverError
from decafsim.kernels.static_energy import NOT_FOUND, hand_box, hand_constraint, hand_hessian
from decafsim.kernels.static_hand_lanes import drop_lowest_bit, group_ballot, group_hand_constraint, group_hand_hessian
from decafsim.kernels.static_hand_lanes import group_shfl3, group_shfl_int, lowest_bit
from decafsim.sim.scene import SceneBuilder
from decafsim.solvers import SolverStatic
from decafsim.solvers.static.solver import HAND_LANES_MAX, hand_lanes_per_vertex
from shapes import grid

SMOOTH, THICKNESS = 1.0e-3, 5.0e-4
"""The hand's soft-min length and thickness [m] (bench_static's hand: smooth 1 mm)."""


@wp.kernel
def _hand_bounds(start: wp.array[wp.int32], count: wp.array[wp.int32], smooth: wp.array[float],
                 thickness: wp.array[float], a0: wp.array[wp.vec3], b0: wp.array[wp.vec3], a1: wp.array[wp.vec3],
                 b1: wp.array[wp.vec3], r0: wp.array[wp.vec2], r1: wp.array[wp.vec2], lo: wp.array[wp.vec3],
                 hi: wp.array[wp.vec3]):
    h = wp.tid()
    lo_h, hi_h, lip = hand_box(h, start, count, smooth, thickness, a0, b0, a1, b1, r0, r1)
    lo[h] = lo_h
    hi[h] = hi_h


@wp.kernel
def _serial_and_group(points: wp.array[wp.vec3], frac: wp.array[float], start: wp.array[wp.int32],
                      count: wp.array[wp.int32], smooth: wp.array[float], thickness: wp.array[float],
                      lo: wp.array[wp.vec3], hi: wp.array[wp.vec3], a0: wp.array[wp.vec3], b0: wp.array[wp.vec3],
                      a1: wp.array[wp.vec3], b1: wp.array[wp.vec3], r0: wp.array[wp.vec2], r1: wp.array[wp.vec2],
                      out: wp.array2d[float]):
    """Per point: (g, grad) serial, then with one lane; the curvature serial, then with one lane; g inactive."""
    t = wp.tid()
    p = points[t]
    s = frac[t]
    g, n = hand_constraint(p, 0, s, start, count, smooth, thickness, lo, hi, a0, b0, a1, b1, r0, r1)
    gg, ng = group_hand_constraint(p, 0, s, 1, 0, 1, start, count, smooth, thickness, lo, hi, a0, b0, a1, b1, r0, r1)
    H = hand_hessian(p, 0, s, start, count, smooth, thickness, lo, hi, a0, b0, a1, b1, r0, r1)
    Hg = group_hand_hessian(p, 0, s, 1, 0, 1, start, count, smooth, thickness, lo, hi, a0, b0, a1, b1, r0, r1)
    gi, ni = group_hand_constraint(p, 0, s, 0, 0, 1, start, count, smooth, thickness, lo, hi, a0, b0, a1, b1, r0, r1)
    out[t, 0] = g
    out[t, 4] = gg
    for k in range(3):
        out[t, 1 + k] = n[k]
        out[t, 5 + k] = ng[k]
        for m in range(3):
            out[t, 8 + 3 * k + m] = H[k, m]
            out[t, 17 + 3 * k + m] = Hg[k, m]
    out[t, 26] = gi + wp.length(ni)


def _posed_hand(seed):
    """21 tapered capsules (a palm, five fingers of four segments) at a frame-start and a frame-end pose [m]."""
    rng = np.random.default_rng(seed)
    a, b, r = [np.zeros(3)], [np.array([0.0, 0.08, 0.0])], [(0.03, 0.028)]
    for f in range(5):
        p = np.array([-0.03 + 0.015 * f, 0.08, 0.0])
        d = np.array([0.0, 1.0, 0.0])
        for seg in range(4):
            d = d + rng.normal(0.0, 0.25, 3)
            d /= np.linalg.norm(d)
            q = p + d * rng.uniform(0.02, 0.035)
            ra = 0.009 - 0.001 * seg
            a.append(p), b.append(q), r.append((ra, ra - rng.uniform(0.0, 0.001)))
            p = q
    a0, b0, rr = np.array(a), np.array(b), np.array(r)
    shift = rng.normal(0.0, 0.004, 3)
    return a0, b0, a0 + shift, b0 + shift * 1.3, rr


def test_group_union_with_one_lane_is_the_serial_union_bitwise():
    """4,000 points (on the skin within a few mm of a random capsule, anywhere in the hand's box, and outside it) at
    random frame fractions: the one-lane union's (g, grad g) and curvature equal hand_constraint's and
    hand_hessian's bits; an inactive lane gets NOT_FOUND and a zero gradient."""
    rng = np.random.default_rng(7)
    a0, b0, a1, b1, rr = _posed_hand(3)
    c = len(a0)
    v3 = lambda x: wp.array(np.asarray(x, np.float32), dtype=wp.vec3, device="cpu")  # noqa: E731
    arrs = [v3(a0), v3(b0), v3(a1), v3(b1), wp.array(rr.astype(np.float32), dtype=wp.vec2, device="cpu"),
            wp.array(rr.astype(np.float32), dtype=wp.vec2, device="cpu")]
    start = wp.array([0], dtype=wp.int32, device="cpu")
    count = wp.array([c], dtype=wp.int32, device="cpu")
    smooth = wp.array([SMOOTH], dtype=float, device="cpu")
    thick = wp.array([THICKNESS], dtype=float, device="cpu")
    lo, hi = wp.zeros(1, dtype=wp.vec3, device="cpu"), wp.zeros(1, dtype=wp.vec3, device="cpu")
    wp.launch(_hand_bounds, dim=1, inputs=[start, count, smooth, thick] + arrs, outputs=[lo, hi], device="cpu")
    n_near, n_box, n_out = 2500, 1000, 500
    k = rng.integers(0, c, n_near)
    t = rng.uniform(0.0, 1.0, n_near)[:, None]
    d = rng.normal(size=(n_near, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    near = a0[k] + (b0[k] - a0[k]) * t + d * (rr[k, :1] + rng.normal(0.0, 0.003, (n_near, 1)))
    box_lo, box_hi = lo.numpy()[0], hi.numpy()[0]
    inside = rng.uniform(box_lo, box_hi, (n_box, 3))
    outside = box_hi + rng.uniform(0.001, 0.05, (n_out, 3))
    pts = np.concatenate([near, inside, outside])
    frac = rng.uniform(0.0, 1.0, len(pts)).astype(np.float32)
    frac[:200] = 1.0
    out = wp.zeros((len(pts), 27), dtype=float, device="cpu")
    wp.launch(_serial_and_group, dim=len(pts), inputs=[v3(pts), wp.array(frac, dtype=float, device="cpu"), start,
                                                       count, smooth, thick, lo, hi] + arrs, outputs=[out],
              device="cpu")
    o = out.numpy()
    g = o[:, 0]
    assert (g < 0.0).sum() > 200 and (np.abs(g) < 0.003).sum() > 1000 and (g == NOT_FOUND).sum() >= n_out, (
        f"points: {(g < 0).sum()} inside the hand, {(np.abs(g) < 0.003).sum()} within 3 mm, "
        f"{(g == NOT_FOUND).sum()} outside its box")
    for name, a, b in (("(g, grad)", o[:, 0:4], o[:, 4:8]), ("curvature", o[:, 8:17], o[:, 17:26])):
        same = (a.view(np.uint32) == b.view(np.uint32)).all(axis=1)
        worst = np.flatnonzero(~same)[:3]
        assert same.all(), (f"{name}: {int((~same).sum())} of {len(pts)} points differ, e.g. "
                            f"{[(int(w), a[w].tolist(), b[w].tolist()) for w in worst]}")
    assert (o[:, 26] == NOT_FOUND).all(), f"inactive lanes: {np.unique(o[:, 26])[:5].tolist()}"


@wp.kernel
def _primitives(m: wp.array[wp.int32], out: wp.array2d[wp.int32], fout: wp.array2d[float]):
    t = wp.tid()
    out[t, 0] = group_ballot(m[t], 1)
    out[t, 1] = lowest_bit(m[t])
    out[t, 2] = drop_lowest_bit(m[t])
    out[t, 3] = group_shfl_int(m[t], 0, 1)
    fout[t, 0] = group_shfl3(wp.vec3(float(t) + 0.5, 2.0, float(t)), 0, 1)[0]
    fout[t, 1] = group_shfl3(wp.vec3(1.0, 2.0, float(t)), 0, 1)[2]


def test_group_primitives_on_the_cpu_are_one_lane():
    """The ballot of one lane is its flag; the bit helpers are exact for any 32-bit mask (bit 31 too); a broadcast
    from lane 0 of a one-lane group is the lane's own value."""
    masks = np.array([0, 1, 6, 0x50, -2 ** 31, -1], np.int32)
    out = wp.zeros((len(masks), 4), dtype=wp.int32, device="cpu")
    fout = wp.zeros((len(masks), 2), dtype=float, device="cpu")
    wp.launch(_primitives, dim=len(masks), inputs=[wp.array(masks, dtype=wp.int32, device="cpu")],
              outputs=[out, fout], device="cpu")
    got = out.numpy()
    u = masks.view(np.uint32).astype(np.int64)
    want_low = [int(v & -v).bit_length() - 1 for v in u]
    want_drop = (u & (u - 1)).astype(np.uint32).view(np.int32)
    assert got[:, 0].tolist() == (masks != 0).astype(int).tolist(), got[:, 0]
    assert got[:, 1].tolist() == want_low and got[:, 2].tolist() == want_drop.tolist(), got
    assert got[:, 3].tolist() == masks.tolist(), got[:, 3]
    t = np.arange(len(masks))
    assert fout.numpy()[:, 0].tolist() == (t + 0.5).tolist() and fout.numpy()[:, 1].tolist() == t.tolist(), fout


def test_hand_lanes_default_and_refusals():
    """32 lanes for a scene over several blocks, 1 for a block per scene; a value that is not a power of two in
    [1, 32] is refused, and so is any value > 1 on the CPU or with VBD; the CPU runs 1."""
    assert hand_lanes_per_vertex(32) == HAND_LANES_MAX == 32 and hand_lanes_per_vertex(1) == 1
    assert [hand_lanes_per_vertex(8, g) for g in (1, 2, 16, 32)] == [1, 2, 16, 32]
    for bad in (0, 3, 24, 64, -4, 2.0, "8"):
        with pytest.raises(SolverError, match=r"hand_lanes must be a power of two in \[1, 32\]"):
            hand_lanes_per_vertex(1, bad)
    V, F = grid(4, 4, 0.003)
    bld = SceneBuilder()
    bld.add_head(V, F, pinned=np.arange(len(V)) < 4)
    bld.add_hand(1)
    model = bld.finalize("cpu")
    assert SolverStatic(model).hand_lanes == 1 and SolverStatic(model, hand_lanes=1).hand_lanes == 1
    assert SolverStatic(model)._wk.hand_lanes == 1
    with pytest.raises(SolverError, match="hand_lanes applies to CUDA"):
        SolverStatic(model, hand_lanes=32)
    with pytest.raises(SolverError, match="hand_lanes must be a power of two"):
        SolverStatic(model, hand_lanes=5)
    with pytest.raises(SolverError, match="measured for the newton method only"):
        SolverStatic(model, method="vbd", hand_lanes=2)
    assert SolverStatic(model, method="vbd").hand_lanes == 1
