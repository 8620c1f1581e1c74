"""SSD stiffness on a user's FLAME topology: the default head's map carried over, or Eq. 15-16 against the user's skull.

The FLAME-format files are written here (protocol-2 pickles with a chumpy-like ``shapedirs``, as FLAME 2020's
generic_model.pkl is) on decafsim's own head re-indexed by a random permutation, with random smooth bases. Closed
forms: such a head gets back the default map per vertex (value of vertex i = default value of vertex p[i]); a target
vertex on an edge of the source (a subdivision midpoint) gets the mean of the edge's two values; the closest-surface
transfer of a smooth field is within the linear-interpolation bound L^2 |k|^2 / 8 of the edge length L.
"""

import argparse

import numpy as np
import pytest

from decafsim.assets import default_head
from decafsim.commands import stiffness as cmd
from decafsim.errors import AssetError
from decafsim.stiffness import StiffnessMap, ssd_stiffness, transfer_default_stiffness, transfer_stiffness
from test_io_mano import _Ch, _dump as _dump_chumpy  # pickles _Ch as chumpy.ch.Ch, as FLAME files are

IDENTITY = (1.0, np.eye(3), np.zeros(3))


def flame_arrays(V, F, *, seed=0, components=(300, 100)):
    """FLAME's keys for a head mesh (V [n, 3] [m], F): 5 joints regressed from vertices near the default head's
    joints, skinning weights from the nearest default vertex (its root weight on FLAME's neck, its jaw weight on the
    jaw), smooth random identity and expression bases (``components`` = identity, expression count)."""
    head = default_head()
    rng = np.random.default_rng(seed)
    V = np.asarray(V, np.float64)
    n = len(V)
    model = head.model
    J_reg = np.zeros((5, n))
    root, jaw = model.joints.astype(np.float64)
    for j, point in enumerate((root, root + [0.0, 0.02, 0.0], jaw, [0.03, 0.03, 0.07], [-0.03, 0.03, 0.07])):
        J_reg[j, np.argsort(np.linalg.norm(V - point, axis=1))[:6]] = 1.0 / 6.0
    nearest = np.argmin(((V[:, None] - head.V[None].astype(np.float64)) ** 2).sum(2), axis=1)
    W = np.zeros((n, 5))
    W[:, 1], W[:, 2] = model.weights[nearest, 0], model.weights[nearest, 1]
    W /= W.sum(1, keepdims=True)
    k = sum(components)
    waves = rng.normal(0.0, 20.0, (k, 3))  # smooth bases: 1 mm sinusoids of random direction and phase per component
    phase = rng.uniform(0, 2 * np.pi, (k, 3))
    dirs = 1e-3 * np.sin((V @ waves.T)[:, None, :] + phase.T[None])
    return {"v_template": V, "f": np.asarray(F).astype(np.uint32), "shapedirs": _Ch(dirs),
            "posedirs": np.zeros((n, 3, 36)), "J_regressor": J_reg, "weights": W,
            "kintree_table": np.array([[2**32 - 1, 0, 1, 1, 1], [0, 1, 2, 3, 4]], np.int64), "bs_style": "lbs"}


def reindexed_default_head(seed=0):
    """(V, F, p): the default head with vertex i of the new order = default vertex p[i]."""
    head = default_head()
    p = np.random.default_rng(seed).permutation(len(head.V))
    inverse = np.argsort(p)
    return head.V[p], inverse[head.F].astype(np.int32), p


def write_flame(path, V, F, **kwargs):
    _dump_chumpy(path, flame_arrays(V, F, **kwargs))
    return path


def _write_obj(path, V, F):
    with open(path, "w") as f:
        f.writelines(f"v {v[0]:.9g} {v[1]:.9g} {v[2]:.9g}\n" for v in V)
        f.writelines(f"f {t[0] + 1} {t[1] + 1} {t[2] + 1}\n" for t in F)
    return path


@pytest.fixture(scope="module")
def flame_file(tmp_path_factory):
    V, F, p = reindexed_default_head()
    path = write_flame(tmp_path_factory.mktemp("flame") / "generic_model.pkl", V, F, components=(12, 0))
    return path, V, F, p


@pytest.fixture(scope="module")
def default_map():
    head = default_head()
    return ssd_stiffness(head.V, head.F, head.skull_V, head.skull_F, device="cpu")


def _edge_values(smap, relabel=None):
    edges = smap.edges if relabel is None else np.sort(relabel[smap.edges], axis=1)
    return {tuple(e): float(v) for e, v in zip(edges.tolist(), smap.edge_stiffness)}


def _parse(argv):
    p = argparse.ArgumentParser(prog="decafsim stiffness")
    p.add_argument("--quiet", action="store_true")
    cmd.add_arguments(p)
    return p.parse_args(argv)


def test_a_reindexed_default_head_gets_back_the_default_map_per_vertex(flame_file, default_map, tmp_path, capsys):
    """decafsim stiffness --head-model: ICP finds the identity; vertex i gets the default value of p[i], and each
    edge the default value of its edge."""
    path, V, F, p = flame_file
    out = tmp_path / "flame_map.npz"
    assert cmd.run(_parse(["--head-model", str(path), "--out", str(out)])) == 0
    smap = StiffnessMap.load(out)
    smap.validate(vertex_count=len(V), F=F)
    err = np.abs(smap.stiffness - default_map.stiffness[p]).max()
    assert err < 1e-5, f"per-vertex stiffness differs from the default map's by {err:.3g}"
    derr = np.abs(smap.distance - default_map.distance[p]).max()
    assert derr < 1e-7, f"carried skin-skull distance differs by {derr:.3g} m"
    got, want = _edge_values(smap, relabel=p), _edge_values(default_map)
    assert got.keys() == want.keys(), "the FLAME edges are not the default head's edges re-indexed"
    eerr = max(abs(got[e] - want[e]) for e in want)
    assert eerr < 1e-5, f"edge stiffness differs by {eerr:.3g}"
    text = capsys.readouterr().out
    assert f"{len(V)} vertices" in text and "carried over" in text, text


def test_with_the_users_skull_the_map_is_eq_15_16_of_the_flame_template(flame_file, default_map, tmp_path):
    """--head-model + --skull: Eq. 15-16 against that skull; the default skull gives the default map re-indexed."""
    path, V, F, p = flame_file
    head = default_head()
    skull = _write_obj(tmp_path / "skull.obj", head.skull_V, head.skull_F)
    out = tmp_path / "skull_map.npz"
    assert cmd.run(_parse(["--quiet", "--head-model", str(path), "--skull", str(skull), "--exponent", "4",
                           "--out", str(out)])) == 0
    smap = StiffnessMap.load(out)
    derr = np.abs(smap.distance - default_map.distance[p]).max()
    assert derr < 1e-6, f"skin-skull distance of the FLAME template differs by {derr:.3g} m (OBJ keeps 9 digits)"
    serr = np.abs(smap.stiffness - default_map.stiffness[p]).max()
    assert serr < 1e-4, f"stiffness differs by {serr:.3g}"
    from decafsim.io import flame_stiffness

    again = flame_stiffness(path, skull, device="cpu")
    assert np.array_equal(again.stiffness, smap.stiffness), "Python entry point and command disagree"


def test_a_vertex_on_a_source_edge_gets_the_mean_of_its_two_values(default_map):
    """One 1-to-4 subdivision of the default head (new topology): the vertices are the default's, the edge
    midpoints new; with the known similarity each midpoint's stiffness is the mean of its edge's two values."""
    head = default_head()
    edges = default_map.edges
    n = len(head.V)
    mid = {tuple(e): n + k for k, e in enumerate(edges.tolist())}
    V = np.concatenate([head.V, 0.5 * (head.V[edges[:, 0]] + head.V[edges[:, 1]])])
    m = lambda a, b: mid[(min(a, b), max(a, b))]  # noqa: E731
    F = np.array([t for a, b, c in head.F.tolist() for t in
                  ((a, m(a, b), m(c, a)), (b, m(b, c), m(a, b)), (c, m(c, a), m(b, c)), (m(a, b), m(b, c), m(c, a)))])
    smap = transfer_default_stiffness(V, F, similarity=IDENTITY, device="cpu")
    s = default_map.stiffness
    want = np.concatenate([s, 0.5 * (s[edges[:, 0]] + s[edges[:, 1]])])
    err = np.abs(smap.stiffness - want).max()
    assert err < 2e-6, f"subdivided head: worst |s - closed form| = {err:.3g}"
    assert len(smap.stiffness) == len(V) and len(smap.edges) == 2 * len(edges) + 3 * len(head.F)


def test_closest_surface_transfer_of_a_smooth_field_is_within_the_interpolation_bound():
    """f = sin(k . x) carried from the default head to its edge midpoints: |error| <= L^2 |k|^2 / 8 per midpoint
    (linear interpolation along the edge of length L); nearest-vertex transfer breaks that bound."""
    head = default_head()
    V = head.V.astype(np.float64)
    k = np.array([40.0, -25.0, 30.0])  # 1/m: a wavelength of ~11 cm, a few edge lengths of curvature
    f = np.sin(V @ k)
    smap_edges = ssd_stiffness(head.V, head.F, head.skull_V, head.skull_F, device="cpu").edges
    a, b = V[smap_edges[:, 0]], V[smap_edges[:, 1]]
    midpoints = 0.5 * (a + b)
    exact = np.sin(midpoints @ k)
    bound = (np.linalg.norm(b - a, axis=1) ** 2) * (k @ k) / 8.0
    got = transfer_stiffness(V, f, midpoints, source_F=head.F, similarity=IDENTITY, device="cpu").astype(np.float64)
    excess = np.abs(got - exact) - bound
    worst = int(np.argmax(excess))
    assert excess[worst] < 2e-6, (f"midpoint {worst}: error {abs(got[worst] - exact[worst]):.3g} exceeds the bound "
                                  f"{bound[worst]:.3g}")
    nearest = transfer_stiffness(V, f, midpoints, similarity=IDENTITY).astype(np.float64)
    assert (np.abs(nearest - exact) > bound + 1e-3).any(), "nearest-vertex transfer should break the bound"


def test_errors(flame_file, tmp_path):
    """--head with --head-model, a missing model file and a skull without a head model say what to do."""
    path, _, _, _ = flame_file
    with pytest.raises(AssetError, match="not both"):
        cmd.run(_parse(["--head", "skin.obj", "--head-model", str(path), "--out", str(tmp_path / "m.npz")]))
    with pytest.raises(AssetError, match="nothere.pkl"):
        cmd.run(_parse(["--head-model", str(tmp_path / "nothere.pkl"), "--out", str(tmp_path / "m.npz")]))
    from decafsim.io import UserModels

    with pytest.raises(AssetError, match="--head-model"):
        UserModels.from_paths(skull=str(tmp_path / "skull.obj"))
    assert not (tmp_path / "m.npz").exists()
