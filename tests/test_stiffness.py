"""SSD stiffness (paper Sec. 4.2, Eq. 15-16): distances, normalisation, element means, transfer, I/O, errors.

Analytic cases (nested / offset icospheres, an asymmetric blob) run always; the default-head
cases run once ``decafsim.assets.head`` exists.
"""

import math

import numpy as np
import pytest

from decafsim.errors import MeshError, ShapeError, StiffnessError
from decafsim.stiffness import (
    DEFAULT_MAX_DISTANCE,
    StiffnessMap,
    align_similarity,
    fit_similarity,
    ssd_stiffness,
    transfer_stiffness,
    uniform_stiffness,
)
from decafsim.geometry.topology import bend_quads, unique_edges

trimesh = pytest.importorskip("trimesh")
igl = pytest.importorskip("igl")

R_OUT, R_IN = 0.10, 0.08  # [m]
F32_TOL = 2.0e-7  # [m]: float32 round-off of |p - c| for coordinates ~0.1 m (eps 6e-8 x a few ops)


def _icosphere(subdivisions, radius, centre=(0.0, 0.0, 0.0)):
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(m.vertices) + np.asarray(centre), np.asarray(m.faces)


def _min_face_plane_distance(V, F, centre):
    """Smallest distance from ``centre`` to the planes of the faces: the inradius of a convex mesh."""
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return float(np.abs(np.einsum("ij,ij->i", a - centre, n)).min())


def _blob(subdivisions, radius=0.1):
    """An egg with a nose-like bump and no mirror or rotation symmetry (so ICP has one answer)."""
    d, F = _icosphere(subdivisions, 1.0)
    r = radius * (1 + 0.35 * np.exp(-((d - [0, 0, 1]) ** 2).sum(1) / 0.08) + 0.1 * d[:, 1] + 0.06 * d[:, 0] * d[:, 1] + 0.05 * d[:, 0] ** 3)
    return d * r[:, None] * [0.8, 1.1, 0.9], F


BLOB_SKULL_CENTRE = (0.005, 0.01, -0.01)


@pytest.fixture(scope="module")
def blob_case():
    V, F = _blob(3)
    SV, SF = _icosphere(3, 0.06, BLOB_SKULL_CENTRE)
    return V, F, SV, SF


def _eq16(d, b, clamp=math.inf):
    """Eq. 15-16 in float64 numpy: the oracle of the normalisation."""
    c = np.minimum(np.asarray(d, np.float64), clamp)
    d_hat = (c - c.min()) / (c.max() - c.min())
    return (1.0 - d_hat) ** b


# --------------------------------------------------------------------------------------------
# distances


def test_distance_matches_libigl(blob_case, device):
    """The kernel's skin->skull distance equals igl.point_mesh_squared_distance to float32 round-off."""
    V, F, SV, SF = blob_case
    m = ssd_stiffness(V, F, SV, SF, device=device)
    sqr, _, _ = igl.point_mesh_squared_distance(V.astype(np.float64), SV.astype(np.float64), SF.astype(np.int64))
    err = np.abs(m.distance - np.sqrt(sqr))
    assert err.max() < F32_TOL, f"max |d_warp - d_igl| = {err.max():.3g} m at vertex {err.argmax()} (tol {F32_TOL})"


def test_nested_spheres_distance_is_radius_gap(device):
    """Skin sphere R_out over skull sphere R_in: d = R_out - R_in within the skull's tessellation error.

    The skull polyhedron lies inside its circumsphere R_in and contains its insphere r_min (the
    smallest centre-to-face-plane distance), so R_out - R_in <= d <= R_out - r_min exactly.
    Different subdivisions put skin vertices over skull face centres, so the upper bound is
    approached, not only the lower one.
    """
    V, F = _icosphere(4, R_OUT)
    SV, SF = _icosphere(2, R_IN)
    r_min = _min_face_plane_distance(SV, SF, np.zeros(3))
    m = ssd_stiffness(V, F, SV, SF, device=device)
    gap = R_OUT - R_IN
    lo, hi = float(m.distance.min()), float(m.distance.max())
    assert lo >= gap - F32_TOL, f"min d {lo:.9f} m below R_out - R_in = {gap} m"
    assert hi <= R_OUT - r_min + F32_TOL, f"max d {hi:.9f} m above R_out - r_min = {R_OUT - r_min:.9f} m"
    assert hi - gap > 0.5 * (R_IN - r_min), f"tessellation error {hi - gap:.3g} m never approaches its bound {R_IN - r_min:.3g} m"


def test_offset_sphere_distance_and_eq16_closed_form(device):
    """Skull sphere off-centre by c: d_i = |v_i - c| - R_in (+ tessellation error in [0, R_in - r_min]).

    Stiffness equals Eq. 15-16 evaluated in float64 on the kernel's own distances (unclamped and clamped).
    """
    centre = np.array([0.012, -0.004, 0.007])
    V, F = _icosphere(3, R_OUT)
    SV, SF = _icosphere(4, R_IN, centre)
    r_min = _min_face_plane_distance(SV, SF, centre)
    exact = np.linalg.norm(V - centre, axis=1) - R_IN
    for b, clamp in ((4.0, math.inf), (2.5, 0.025)):
        m = ssd_stiffness(V, F, SV, SF, exponent=b, max_distance=clamp, device=device)
        err = m.distance - exact
        assert err.min() >= -F32_TOL and err.max() <= (R_IN - r_min) + F32_TOL, (
            f"d - exact in [{err.min():.3g}, {err.max():.3g}] m, allowed [0, {R_IN - r_min:.3g}] m"
        )
        oracle = _eq16(m.distance, b, clamp)
        assert np.abs(m.stiffness - oracle).max() < 1e-5, f"b={b} clamp={clamp}: max |s - Eq.16| = {np.abs(m.stiffness - oracle).max():.3g}"
        assert m.stiffness.max() == pytest.approx(1.0, abs=1e-6) and m.stiffness.min() == pytest.approx(0.0, abs=1e-6)
        assert m.exponent == b and m.max_distance == clamp


def test_clamp_gives_far_vertices_zero_and_keeps_near_ones(blob_case, device):
    """Vertices at least max_distance from the skull get s = 0; the nearest vertex gets s = 1."""
    V, F, SV, SF = blob_case
    m = ssd_stiffness(V, F, SV, SF, device=device)
    assert m.max_distance == DEFAULT_MAX_DISTANCE
    far = m.distance >= DEFAULT_MAX_DISTANCE
    assert 0 < far.sum() < len(V), f"{far.sum()} of {len(V)} vertices beyond the clamp: the case tests nothing"
    assert np.all(m.stiffness[far] == 0.0), f"clamped vertices have s up to {m.stiffness[far].max()}"
    assert m.stiffness[np.argmin(m.distance)] == pytest.approx(1.0, abs=1e-6)
    assert np.all(m.stiffness[~far] > 0.0), f"unclamped vertices with s = 0: {np.flatnonzero(~far & (m.stiffness == 0))[:5]}"


def test_edge_and_bend_stiffness_are_vertex_means_in_topology_order(blob_case, device):
    """edge / bend stiffness = mean of s over unique_edges / bend_quads rows, in that order (Sec. 4.2)."""
    V, F, SV, SF = blob_case
    m = ssd_stiffness(V, F, SV, SF, device=device)
    np.testing.assert_array_equal(m.edges, unique_edges(F))
    np.testing.assert_array_equal(m.bends, bend_quads(F))
    s = m.stiffness.astype(np.float64)
    np.testing.assert_allclose(m.edge_stiffness, s[m.edges].mean(1), atol=1e-6)
    np.testing.assert_allclose(m.bend_stiffness, s[m.bends].mean(1), atol=1e-6)
    assert m.edges.dtype == np.int32 and m.stiffness.dtype == np.float32
    m.validate(vertex_count=len(V), F=F)


def test_uniform_baseline(blob_case, device):
    """The Fig. 6 ablation map: every vertex, edge and bend has the given value."""
    V, F, _, _ = blob_case
    u = uniform_stiffness(F, len(V), value=0.3, device=device)
    for name in ("stiffness", "edge_stiffness", "bend_stiffness"):
        np.testing.assert_allclose(getattr(u, name), 0.3, atol=1e-7, err_msg=name)
    assert u.exponent == 0.0 and len(u.distance) == 0 and len(u.edge_stiffness) == len(unique_edges(F))
    with pytest.raises(StiffnessError, match="1.5"):
        uniform_stiffness(F, len(V), value=1.5)


# --------------------------------------------------------------------------------------------
# save / load / validate


def test_save_load_round_trip_is_exact(blob_case, tmp_path, device):
    """StiffnessMap.save -> load gives bit-identical arrays and the same scalars."""
    V, F, SV, SF = blob_case
    for m in (ssd_stiffness(V, F, SV, SF, device=device), ssd_stiffness(V, F, SV, SF, max_distance=math.inf, device=device)):
        path = tmp_path / "sub" / "map.npz"
        m.save(path)
        back = StiffnessMap.load(path)
        for name in ("stiffness", "edge_stiffness", "bend_stiffness", "edges", "bends", "distance"):
            a, b = getattr(m, name), getattr(back, name)
            assert a.dtype == b.dtype and np.array_equal(a, b), name
        assert back.exponent == m.exponent and back.max_distance == m.max_distance
        assert [p.name for p in path.parent.iterdir()] == ["map.npz"], "a temporary file was left behind"
        with np.load(path) as data:
            assert {"stiffness", "edge_stiffness", "bend_stiffness", "distance", "edges", "bends", "exponent"} <= set(data.files)


def test_load_and_validate_errors(blob_case, tmp_path, device):
    """Missing file, missing keys, inconsistent arrays and another head's topology raise StiffnessError."""
    V, F, SV, SF = blob_case
    m = ssd_stiffness(V, F, SV, SF, device=device)
    with pytest.raises(StiffnessError, match="nope.npz"):
        StiffnessMap.load(tmp_path / "nope.npz")
    (tmp_path / "garbage.npz").write_bytes(b"PK\x03\x04 not a zip archive")
    with pytest.raises(StiffnessError, match="garbage.npz"):
        StiffnessMap.load(tmp_path / "garbage.npz")
    np.save(tmp_path / "single.npy", m.stiffness)
    with pytest.raises(StiffnessError, match="single .npy"):
        StiffnessMap.load(tmp_path / "single.npy")
    np.savez(tmp_path / "odd.npz", **{**m.__dict__, "edges": np.arange(5)})
    with pytest.raises(StiffnessError, match="corrupt"):
        StiffnessMap.load(tmp_path / "odd.npz")
    np.savez(tmp_path / "partial.npz", stiffness=m.stiffness)
    with pytest.raises(StiffnessError, match="lacks keys"):
        StiffnessMap.load(tmp_path / "partial.npz")
    bad = dict(stiffness=m.stiffness, edge_stiffness=m.edge_stiffness[:-1], bend_stiffness=m.bend_stiffness,
               distance=m.distance, edges=m.edges, bends=m.bends, exponent=4.0)
    np.savez(tmp_path / "bad.npz", **bad)
    with pytest.raises(StiffnessError, match="inconsistent"):
        StiffnessMap.load(tmp_path / "bad.npz")
    with pytest.raises(StiffnessError, match=f"{len(V)} vertices but the head has {len(V) + 1}"):
        m.validate(vertex_count=len(V) + 1)
    F_flip = np.roll(F, 1, axis=0)  # same triangles, another face order -> other bend rows
    with pytest.raises(StiffnessError, match="bend"):
        m.validate(vertex_count=len(V), F=F_flip)
    V2, F2 = _icosphere(2, 0.1)
    with pytest.raises(StiffnessError, match="vertices"):
        m.validate(vertex_count=len(V2), F=F2)
    s = m.stiffness.copy()
    s[7] = 1.5
    with pytest.raises(StiffnessError, match=r"\[7\]"):
        StiffnessMap.from_vertex_stiffness(s, F)


# --------------------------------------------------------------------------------------------
# bad input


def test_bad_input_errors_name_the_index(blob_case):
    """Shapes, non-finite points, bad faces, exponent, max_distance, units and flat distances raise with indices."""
    V, F, SV, SF = blob_case
    with pytest.raises(ShapeError, match=r"\[n, 3\]"):
        ssd_stiffness(V[:, :2], F, SV, SF)
    with pytest.raises(ShapeError, match="integer"):
        ssd_stiffness(V, F.astype(float), SV, SF)
    Vn = V.copy()
    Vn[42, 1] = np.nan
    with pytest.raises(MeshError, match=r"\[42\]"):
        ssd_stiffness(Vn, F, SV, SF)
    Fb = F.copy()
    Fb[17, 2] = len(V)
    with pytest.raises(MeshError, match=r"face indices \[17\]"):
        ssd_stiffness(V, Fb, SV, SF)
    with pytest.raises(MeshError, match="skull_F"):
        ssd_stiffness(V, F, SV, SF[:, :3] + len(SV))
    for b in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(StiffnessError, match="exponent"):
            ssd_stiffness(V, F, SV, SF, exponent=b)
    for md in (0.0, -0.01, math.nan):
        with pytest.raises(StiffnessError, match="max_distance"):
            ssd_stiffness(V, F, SV, SF, max_distance=md)
    with pytest.raises(MeshError, match="metres"):
        ssd_stiffness(V, F, SV * 1000.0, SF)  # skull in millimetres
    # same tessellation, concentric: every distance is R_out - R_in, Eq. 16 divides by ~0
    Vs, Fs = _icosphere(2, R_OUT)
    with pytest.raises(StiffnessError, match="span only"):
        ssd_stiffness(Vs, Fs, Vs * (R_IN / R_OUT), Fs)
    # a clamp below every distance also leaves nothing to normalise
    with pytest.raises(StiffnessError, match="span only"):
        ssd_stiffness(V, F, SV, SF, max_distance=1e-4)


# --------------------------------------------------------------------------------------------
# alignment and transfer


def _rotation(rx, ry, rz):
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("xyz", [rx, ry, rz], degrees=True).as_matrix()


def test_fit_similarity_recovers_known_transform():
    """Umeyama on exact correspondences returns the scale, rotation and translation used."""
    rng = np.random.default_rng(0)
    X = rng.normal(size=(12, 3))
    R, s, t = _rotation(30, -50, 120), 0.7, np.array([0.3, -1.0, 2.0])
    s2, R2, t2 = fit_similarity(X, s * X @ R.T + t)
    assert abs(s2 - s) < 1e-12 and np.abs(R2 - R).max() < 1e-12 and np.abs(t2 - t).max() < 1e-12
    assert np.linalg.det(R2) == pytest.approx(1.0)
    with pytest.raises(MeshError, match="collinear"):
        fit_similarity(np.outer(np.arange(5.0), [1, 2, 3]), np.outer(np.arange(5.0), [1, 2, 3]))


@pytest.fixture(scope="module")
def transfer_case(blob_case):
    """The blob map and a subdivided (4x faces), rotated, scaled, moved copy with its direct map."""
    V, F, SV, SF = blob_case
    src = ssd_stiffness(V, F, SV, SF)
    Vt, Ft = trimesh.remesh.subdivide(V, F)  # keeps V as the first vertices, adds edge midpoints
    R, scale, t = _rotation(20, -35, 10), 1.3, np.array([0.1, -0.2, 0.05])
    Vt = scale * Vt @ R.T + t
    direct = ssd_stiffness(Vt, Ft, scale * SV @ R.T + t, SF, max_distance=DEFAULT_MAX_DISTANCE * scale)
    return V, F, src, Vt, Ft, direct, (scale, R, t)


def test_icp_recovers_the_similarity(transfer_case):
    """Scaled ICP (no landmarks) finds the known similarity of the re-meshed copy."""
    V, _, _, Vt, _, _, (scale, R, t) = transfer_case
    (s2, R2, t2), rms = align_similarity(V, Vt)
    angle = np.degrees(np.arccos(np.clip((np.trace(R2.T @ R) - 1) / 2, -1, 1)))
    assert abs(s2 / scale - 1) < 1e-4 and angle < 0.01 and np.abs(t2 - t).max() < 1e-5, (
        f"scale {s2} vs {scale}, rotation error {angle:.3g} deg, translation error {np.abs(t2 - t).max():.3g} m, rms {rms:.3g}"
    )


def _check_transfer(V, F, src, Vt, direct, similarity, *, mean_tol):
    """Assert transfer of ``src`` onto ``Vt`` (ICP-aligned) obeys a Lipschitz bound against ``direct``.

    ICP's estimate moves a source point by at most ``eps`` (source units) from the true
    similarity, so nearest-vertex transfer gives target t the value s_S(v) of a source vertex v
    with |t - v| <= min_w |t - w| + 2 eps (true coordinates). The unsigned distance is
    1-Lipschitz and the skull moved with the skin, so |d_T(t) - d_S(v)| <= |t - v| in source
    units: d_hat_T(t) lies in an interval computed from d_S(v), |t - v| and the copy's own
    min/max D, and since s = (1 - d_hat)^b is monotone, |s_T(t) - s_S(v)| is bounded by its
    values at the interval ends. Barycentric transfer must do better on average.
    Returns (eps [m], mean nearest error, mean barycentric error).
    """
    from scipy.spatial import cKDTree

    scale, R, t = similarity
    est = align_similarity(V, Vt)[0]
    eps = float(np.linalg.norm((est[0] * V @ est[1].T + est[2]) - (scale * V @ R.T + t), axis=1).max() / scale)
    nn = transfer_stiffness(V, src.stiffness, Vt, similarity=est)
    back = ((Vt - t) @ R) / scale  # the copy in source coordinates
    tree = cKDTree(V)
    dmin, _ = tree.query(back)
    pick = np.full(len(Vt), -1)
    for i, cand in enumerate(tree.query_ball_point(back, dmin + 2 * eps + 1e-9)):
        match = [w for w in cand if src.stiffness[w] == nn[i]]
        if match:
            pick[i] = min(match, key=lambda w: np.linalg.norm(back[i] - V[w]))
    assert np.all(pick >= 0), f"{(pick < 0).sum()} target vertices took no near source vertex's value (eps {eps:.3g} m)"

    b, M = src.exponent, src.max_distance
    c_T = np.minimum(direct.distance / scale, M)
    lo_T, hi_T = c_T.min(), c_T.max()
    c_S = np.minimum(src.distance[pick].astype(np.float64), M)
    delta = np.linalg.norm(back - V[pick], axis=1) + 1e-6  # + float32 slack [m]
    x_lo = np.clip((np.minimum(c_S - delta, M) - lo_T) / (hi_T - lo_T), 0, 1)
    x_hi = np.clip((np.minimum(c_S + delta, M) - lo_T) / (hi_T - lo_T), 0, 1)
    s_T = direct.stiffness.astype(np.float64)
    bound = np.maximum(np.abs((1 - x_lo) ** b - nn), np.abs((1 - x_hi) ** b - nn)) + 1e-5
    err = np.abs(s_T - nn)
    worst = int(np.argmax(err - bound))
    assert np.all(err <= bound), f"vertex {worst}: |s_direct - s_nn| = {err[worst]:.4f} > bound {bound[worst]:.4f}"

    bary = transfer_stiffness(V, src.stiffness, Vt, source_F=F, similarity=est)
    e_nn, e_bary = err.mean(), np.abs(s_T - bary).mean()
    # interpolating at the closest surface point must beat snapping to the nearest vertex
    # (measured: 0.77 of the nearest-vertex error on head build 1, 0.91 on build 2)
    assert e_bary < 0.95 * e_nn, f"mean error barycentric {e_bary:.4f} vs nearest {e_nn:.4f}"
    assert 0 < e_nn < mean_tol, f"mean nearest-vertex transfer error {e_nn:.4f} >= {mean_tol}"
    return eps, e_nn, e_bary


def test_transfer_matches_direct_computation(transfer_case):
    """Transfer onto a 4x finer, rotated, scaled copy agrees with its direct SSD map within the derived bound."""
    V, F, src, Vt, _, direct, similarity = transfer_case
    _check_transfer(V, F, src, Vt, direct, similarity, mean_tol=0.05)


def test_transfer_with_landmarks_onto_permuted_copy_is_exact(blob_case):
    """A rotated, scaled, vertex-permuted copy aligned by landmarks gets exactly the permuted map."""
    V, F, SV, SF = blob_case
    m = ssd_stiffness(V, F, SV, SF)
    perm = np.random.default_rng(1).permutation(len(V))
    Vt = 0.8 * V[perm] @ _rotation(0, 90, 15).T + [1.0, 2.0, 3.0]
    inv = np.argsort(perm)
    landmarks = np.array([0, 10, 100, 300, 500])
    out = transfer_stiffness(V, m.stiffness, Vt, source_landmarks=landmarks, target_landmarks=inv[landmarks])
    np.testing.assert_array_equal(out, m.stiffness[perm])
    bary = transfer_stiffness(V, m.stiffness, Vt, source_F=F, source_landmarks=landmarks, target_landmarks=inv[landmarks])
    np.testing.assert_allclose(bary, m.stiffness[perm], atol=2e-5)


def test_transfer_errors(blob_case):
    """Transfer rejects one-sided landmarks, out-of-range landmark indices and a map of the wrong length."""
    V, F, SV, SF = blob_case
    s = np.linspace(0, 1, len(V))
    with pytest.raises(MeshError, match="both"):
        transfer_stiffness(V, s, V, source_landmarks=[0, 1, 2])
    with pytest.raises(MeshError, match=str(len(V) + 5)):
        transfer_stiffness(V, s, V, source_landmarks=[0, 1, len(V) + 5], target_landmarks=[0, 1, 2])
    with pytest.raises(StiffnessError, match=f"{len(V) - 1} values"):
        transfer_stiffness(V, s[:-1], V)
    with pytest.raises(MeshError, match="source_F"):
        transfer_stiffness(V, s, V, source_F=F + 1)


# --------------------------------------------------------------------------------------------
# the default head


def _mean_edge_length(V, F):
    E = unique_edges(F)
    return float(np.linalg.norm(V[E[:, 0]] - V[E[:, 1]], axis=1).mean())


@pytest.fixture(scope="module")
def head():
    from decafsim.assets import default_head

    return default_head()


@pytest.fixture(scope="module")
def head_map(head):
    return ssd_stiffness(head.V, head.F, head.skull_V, head.skull_F)


def test_head_distance_matches_libigl(head, head_map):
    """On the default head the Warp distances equal igl.point_mesh_squared_distance to float32 round-off."""
    sqr, _, _ = igl.point_mesh_squared_distance(head.V.astype(np.float64), head.skull_V.astype(np.float64),
                                                head.skull_F.astype(np.int64))
    err = np.abs(head_map.distance - np.sqrt(sqr))
    assert err.max() < 5e-7, f"max |d_warp - d_igl| = {err.max():.3g} m at vertex {err.argmax()}"


def test_head_anatomy_forehead_stiffer_than_cheeks_nose_tip_softer_than_nasion(head, head_map):
    """Thin tissue is stiff: mean s(forehead) > mean s(cheeks), s(nose tip) < s(nasion) (paper Sec. 4.2)."""
    s, r, p = head_map.stiffness, head.regions, head.named_points
    fore = s[r["forehead"]].mean()
    cheeks = s[r["left_cheek"] | r["right_cheek"]].mean()
    assert fore > cheeks + 0.2, f"mean s forehead {fore:.3f}, cheeks {cheeks:.3f}"
    assert s[p["nose_tip"]] < s[p["nasion"]], f"s nose tip {s[p['nose_tip']]:.3f}, nasion {s[p['nasion']]:.3f}"
    # no skull beneath the neck: it is clamped soft and does not set the normalisation
    neck = r["neck"]
    assert s[neck].mean() < cheeks, f"mean s neck {s[neck].mean():.3f} vs cheeks {cheeks:.3f}"
    assert head_map.distance.max() > 2 * DEFAULT_MAX_DISTANCE, "the head has no far (neck) vertices: clamp untested"
    d_face = head_map.distance[r["forehead"] | r["nose"] | r["left_cheek"] | r["right_cheek"] | r["chin"]]
    assert np.median(d_face) < DEFAULT_MAX_DISTANCE


def test_head_transfer_onto_decimated_rotated_scaled_copy(head, head_map):
    """The head map carried onto a half-resolution, rotated, scaled, moved copy matches the copy's direct map.

    ICP must place every source point within a quarter of the mean edge length of the truth
    (finer than the vertex spacing the nearest-vertex transfer resolves), then the bound of
    :func:`_check_transfer` holds at every vertex.
    """
    fast_simplification = pytest.importorskip("fast_simplification")
    Vd, Fd = fast_simplification.simplify(head.V, head.F, target_reduction=0.5)
    R, scale, t = _rotation(15, -40, 5), 0.9, np.array([0.02, -0.5, 0.3])
    Vt = scale * Vd.astype(np.float64) @ R.T + t
    direct = ssd_stiffness(Vt, Fd, scale * head.skull_V.astype(np.float64) @ R.T + t, head.skull_F,
                           max_distance=DEFAULT_MAX_DISTANCE * scale)
    h = _mean_edge_length(head.V, head.F)
    eps, e_nn, e_bary = _check_transfer(head.V, head.F, head_map, Vt, direct, (scale, R, t), mean_tol=0.03)
    assert eps < 0.25 * h, f"ICP alignment error {eps * 1e3:.3f} mm vs mean edge {h * 1e3:.2f} mm"
