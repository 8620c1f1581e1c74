"""Mesh topology helpers: edges, hinges and vertex normals against closed forms."""

import numpy as np

from decafsim.geometry.topology import bend_quads, unique_edges, vertex_normals
from shapes import colour_conflicts

# a regular octahedron, faces counter-clockwise seen from outside
OCT_V = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
OCT_F = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])


def test_octahedron_counts_follow_euler():
    E, B = unique_edges(OCT_F), bend_quads(OCT_F)
    assert len(E) == 12 and len(B) == 12, (len(E), len(B))  # V - E + F = 2; every edge interior
    assert len(np.unique(np.sort(E, axis=1), axis=0)) == 12


def test_vertex_normals_are_radial_on_the_octahedron():
    n = vertex_normals(OCT_V, OCT_F)
    err = np.abs(n - OCT_V).max()
    assert err < 1e-12, f"normals differ from the vertex directions by {err:.2e}"
    scaled = vertex_normals(OCT_V * 0.01 + [0.3, -0.2, 0.1], OCT_F)
    assert np.abs(scaled - OCT_V).max() < 1e-12, "normals depend on scale or translation"
    flipped = vertex_normals(OCT_V, OCT_F[:, ::-1])
    assert np.abs(flipped + OCT_V).max() < 1e-12, "reversed winding must flip the normals"


def test_balanced_colours_fill_the_rounds_of_a_block():
    """balance_colours keeps a valid colouring of the same colours and brings the rounds of 256 (and 128)
    lanes within 10 % of the bound ceil(total / lanes) on a grid's edge + hinge elements (greedy 50 and
    92 rounds, balanced 45 and 84, bounds 42 and 83)."""
    from decafsim.geometry.coloring import balance_colours, color_constraints

    n = 60
    ij = np.arange(n * n).reshape(n, n)
    quads = np.stack([ij[:-1, :-1], ij[:-1, 1:], ij[1:, 1:], ij[1:, :-1]], -1).reshape(-1, 4)
    F = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    hinges = bend_quads(F)  # one per interior edge (its two vertices first), as the model's elements
    E = np.sort(unique_edges(F), axis=1)
    interior = {tuple(sorted(h[:2])) for h in hinges.tolist()}
    boundary = np.array([e for e in E.tolist() if tuple(e) not in interior])
    idx = np.concatenate([hinges, boundary[:, [0, 1, 0, 0]]])  # boundary edges padded to 4 as the model pads them
    greedy = color_constraints(idx, n * n)
    for lanes in (256, 128):
        rounds = lambda c: int(np.ceil(np.bincount(c) / lanes).sum())  # noqa: E731
        balanced = balance_colours(idx, greedy, lanes)
        best = int(np.ceil(len(idx) / lanes))
        assert colour_conflicts(idx, balanced) == 0, f"{lanes} lanes: {colour_conflicts(idx, balanced)} conflicts"
        assert balanced.max() <= greedy.max(), f"{balanced.max() + 1} colours, greedy had {greedy.max() + 1}"
        assert rounds(balanced) <= int(np.ceil(1.1 * best)) and rounds(balanced) <= rounds(greedy) - 3, \
            f"{lanes} lanes: {rounds(balanced)} rounds after balancing, greedy {rounds(greedy)}, bound {best}"
        assert np.array_equal(balance_colours(idx, greedy, lanes), balanced), "not deterministic"
        assert np.array_equal(np.unique(balanced), np.unique(greedy)), "colours were emptied or added"
    small = idx[:200]  # every colour fits one round: left as it is
    assert np.array_equal(balance_colours(small, color_constraints(small, n * n), 256), color_constraints(small, n * n))
