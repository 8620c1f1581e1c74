"""The embedded default head: topology, scale and frame, skull inside, tissue depths, landmarks,
regions, determinism, cache and the parametric model."""

import numpy as np
import pytest

from decafsim.errors import AssetError, MeshError, ShapeError

MM = 1e-3


@pytest.fixture(scope="module")
def head(tmp_path_factory):
    """The default head built into a private cache folder (the user's cache is not touched)."""
    from decafsim.assets import head as head_mod

    mp = pytest.MonkeyPatch()
    mp.setenv("DECAFSIM_CACHE", str(tmp_path_factory.mktemp("cache")))
    head_mod._MEMO.clear()
    asset = head_mod.default_head()
    yield asset
    mp.undo()
    head_mod._MEMO.clear()


def _topology_report(V, F, name):
    from decafsim.geometry.topology import edge_face_incidence

    edges, _, counts = edge_face_incidence(F)
    half = np.stack([F, np.roll(F, -1, axis=1)], axis=2).reshape(-1, 2).astype(np.int64)
    directed_unique = len(np.unique(half, axis=0))
    a, b, c = (V[F[:, k]].astype(np.float64) for k in range(3))
    vol = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0
    area2 = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    euler = len(V) - len(edges) + len(F)
    assert np.all(counts == 2), f"{name}: {np.sum(counts != 2)} edges not used by exactly 2 faces"
    assert directed_unique == len(half), f"{name}: {len(half) - directed_unique} half-edges repeated (winding)"
    assert vol > 0, f"{name}: signed volume {vol:.3e} m^3 not positive"
    assert area2.min() > 1e-12, f"{name}: degenerate face, min 2*area {area2.min():.3e} m^2"
    assert euler == 2, f"{name}: Euler characteristic {euler}, expected 2 (one closed sphere-like surface)"
    return vol


def test_skin_and_skull_closed_manifold_outward(head):
    """Skin and skull are each one closed, manifold, outward-wound genus-0 surface."""
    vs = _topology_report(head.V, head.F, "skin")
    vk = _topology_report(head.skull_V, head.skull_F, "skull")
    assert 2.5e-3 < vs < 6e-3, f"skin volume {vs * 1e3:.2f} L outside a head's 2.5-6 L"
    assert vk < vs, f"skull volume {vk * 1e3:.2f} L not below the skin's {vs * 1e3:.2f} L"


def _edge_and_angle_extremes(V, F):
    """(shortest edge, longest edge) [m] and (smallest, largest) triangle angle [deg]."""
    from decafsim.geometry.topology import unique_edges

    V = V.astype(np.float64)
    E = unique_edges(F)
    L = np.linalg.norm(V[E[:, 0]] - V[E[:, 1]], axis=1)
    P = [V[F[:, k]] for k in range(3)]
    ang = []
    for k in range(3):
        u, v = P[(k + 1) % 3] - P[k], P[(k + 2) % 3] - P[k]
        cos = np.einsum("ij,ij->i", u, v) / (np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1))
        ang.append(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    ang = np.stack(ang, axis=1)
    return (L.min(), L.max()), (ang.min(), ang.max())


@pytest.mark.parametrize("part", ["skin", "skull"])
def test_mesh_quality_edges_and_angles(head, part):
    """No edge under 1 mm or over 24 mm, no triangle angle under 12 deg or over 150 deg.

    Measured at build version 2: skin edges 1.52-21.2 mm, angles 15.1-127 deg; skull edges
    1.53-14.2 mm, angles 16.9-138 deg (before the cleanup: skin edges from 0.8 um, 13 of them
    under 0.1 mm, angles down to 0.01 deg). The XPBD solver and the skull collider need this.
    """
    V, F = (head.V, head.F) if part == "skin" else (head.skull_V, head.skull_F)
    (lmin, lmax), (amin, amax) = _edge_and_angle_extremes(V, F)
    msg = f"{part}: edges {lmin / MM:.3f}-{lmax / MM:.2f} mm, angles {amin:.2f}-{amax:.1f} deg"
    assert lmin >= 1.0 * MM, msg
    assert lmax <= 24.0 * MM, msg
    assert amin >= 12.0, msg
    assert amax <= 150.0, msg


def _split_near_end(V, F, a, b, t):
    """Insert a vertex at ``V[a] + t (V[b] - V[a])`` on edge (a, b): two needle triangles."""
    V = np.vstack([V, V[a] + t * (V[b] - V[a])])
    m = len(V) - 1
    out = []
    for f in F.tolist():
        for k in range(3):
            u, v, w = f[k], f[(k + 1) % 3], f[(k + 2) % 3]
            if {u, v} == {a, b}:
                out += [[u, m, w], [m, v, w]]
                break
        else:
            out.append(f)
    return V, np.array(out)


def test_refine_removes_needles_and_caps():
    """refine() on a sphere with needles (0.02 mm edges): short edges collapsed, slivers gone, still closed."""
    trimesh = pytest.importorskip("trimesh")
    from decafsim.assets.head_meshing import check_closed_manifold, refine
    from decafsim.geometry.topology import unique_edges

    fine = trimesh.creation.icosphere(subdivisions=5, radius=40.0)  # reference, edges ~2.5 mm
    coarse = trimesh.creation.icosphere(subdivisions=3, radius=40.0)  # edges ~5 mm
    V, F = np.asarray(coarse.vertices), np.asarray(coarse.faces)
    for a, b in unique_edges(F)[::97][:6]:
        V, F = _split_near_end(V, F, int(a), int(b), 0.003)
    (lmin0, _), (amin0, amax0) = _edge_and_angle_extremes(V, F)
    assert lmin0 < 0.05 and amin0 < 1.0, f"set-up: min edge {lmin0:.3f} mm, min angle {amin0:.2f} deg"
    R, G = refine(V, F, np.asarray(fine.vertices), np.asarray(fine.faces), edge_min=2.0, edge_max=12.0)
    (lmin, lmax), (amin, amax) = _edge_and_angle_extremes(R, G)
    check_closed_manifold(R, G, "refined sphere")
    r = np.linalg.norm(R, axis=1)
    msg = (f"before: min edge {lmin0:.3f} mm, angles {amin0:.2f}-{amax0:.1f} deg; after: {len(R)} vertices "
           f"(from {len(V)}), edges {lmin:.2f}-{lmax:.2f} mm, angles {amin:.1f}-{amax:.1f} deg, "
           f"radius {r.min():.3f}-{r.max():.3f} mm")
    assert lmin >= 2.0 and lmax <= 12.0 and amin >= 20.0 and amax <= 130.0, msg
    assert len(R) == len(V) - 6, msg  # each of the 6 needle vertices merged away
    assert np.abs(r - 40.0).max() < 0.1, msg  # every vertex on the reference (chord sag < 0.03 mm)


def test_counts_scale_and_frame(head):
    """About 5,000 vertices, 0.14-0.18 m wide, Y up, the face looking along +Z."""
    assert 4000 <= head.vertex_count <= 6000, f"vertex_count {head.vertex_count}"
    assert head.face_count == 2 * head.vertex_count - 4, "closed genus-0 mesh: F = 2V - 4"
    assert 3000 <= len(head.skull_V) <= 6000, f"skull vertex count {len(head.skull_V)}"
    width = float(np.ptp(head.V[:, 0]))
    assert 0.14 <= width <= 0.18, f"width {width:.4f} m"
    n = head.named_points
    face = head.V[:, 2] > 0.0
    tip = head.V[n["nose_tip"]]
    assert tip[2] == head.V[face, 2].max(), f"nose tip z {tip[2]:.4f} is not the max z {head.V[face, 2].max():.4f}"
    assert head.V[:, 1].max() > head.V[n["menton"], 1] + 0.18, "top of head not >= 18 cm above the menton"
    assert head.V[n["forehead"], 1] > head.V[n["nasion"], 1] > head.V[n["nose_tip"], 1] > head.V[n["menton"], 1]
    assert head.V[n["left_cheek"], 0] > 0.03 and head.V[n["right_cheek"], 0] < -0.03


def test_skull_strictly_inside_skin(head):
    """Every skull vertex is inside the skin (winding number 1) with at least 1.5 mm of tissue."""
    import igl

    V, F = head.V.astype(np.float64), head.F.astype(np.int64)
    P = head.skull_V.astype(np.float64)
    w = igl.winding_number(V, F, P)
    assert np.all(w > 0.99), f"{np.sum(w <= 0.99)} skull vertices outside the skin (min winding {w.min():.3f})"
    gap = np.sqrt(igl.point_mesh_squared_distance(P, V, F)[0]).min()
    assert gap > 1.5 * MM, f"min skull-to-skin gap {gap / MM:.2f} mm"
    depth = head.tissue_depth()
    assert depth.shape == (head.vertex_count,) and depth.dtype == np.float32
    assert depth.min() > 1.5 * MM, f"min tissue depth {depth.min() / MM:.2f} mm"


def test_tissue_depth_matches_literature(head, capsys):
    """Skin-to-skull distance at the named points matches the published soft-tissue depths."""
    from decafsim.assets.head_features import TISSUE_TARGETS_MM

    depth = head.tissue_depth() / MM
    rows, bad = [], []
    for name, (target, tol) in TISSUE_TARGETS_MM.items():
        got = float(depth[head.named_points[name]])
        rows.append(f"{name:14s} {got:6.2f} mm  target {target:5.2f} +- {tol:.1f}")
        if abs(got - target) > tol:
            bad.append(rows[-1])
    with capsys.disabled():
        print("\n" + "\n".join(rows))
    assert not bad, "tissue depth off: " + "; ".join(bad)


MIRROR_PAIRS = ([(i, 16 - i) for i in range(8)] + [(17 + i, 26 - i) for i in range(5)]
                + [(31, 35), (32, 34), (36, 45), (37, 44), (38, 43), (39, 42), (40, 47), (41, 46)]
                + [(48, 54), (49, 53), (50, 52), (59, 55), (58, 56), (60, 64), (61, 63), (67, 65)])


def test_landmarks_ibug68(head):
    """68 unique landmarks, mirror pairs symmetric in x, brows above eyes above mouth above chin."""
    lm = head.landmarks
    assert lm.shape == (68,) and lm.dtype == np.int32
    assert len(np.unique(lm)) == 68, "landmarks not unique"
    assert lm.min() >= 0 and lm.max() < head.vertex_count
    P = head.V[lm] / MM
    # the decimated mesh is not exactly symmetric and a landmark is the vertex nearest its
    # target, so a pair may be off its mirror image by up to about 1.5 face edge lengths
    from decafsim.geometry.topology import unique_edges

    E = unique_edges(head.F)
    face_edges = E[(head.V[E[:, 0], 2] > 0.05)]
    h = np.linalg.norm(head.V[face_edges[:, 0]] - head.V[face_edges[:, 1]], axis=1).mean() / MM
    for i, j in MIRROR_PAIRS:
        assert P[i, 0] < -2.0 < 2.0 < P[j, 0], f"pair ({i}, {j}): x {P[i, 0]:.1f}, {P[j, 0]:.1f} mm"
        err = np.linalg.norm(P[i] * (-1, 1, 1) - P[j])
        assert err < 1.5 * h, f"pair ({i}, {j}) mirror error {err:.1f} mm (mean face edge {h:.2f} mm)"
    for i in (8, 27, 28, 29, 30, 33, 51, 57, 62, 66):
        assert abs(P[i, 0]) < 3.0, f"midline landmark {i} at x {P[i, 0]:.1f} mm"
    assert P[17:27, 1].min() > P[36:48, 1].max(), "brows not above the eyes"
    assert P[36:48, 1].min() > P[27:36, 1].min() > P[48:68, 1].max(), "eyes / nose / mouth order"
    assert P[48:68, 1].min() > P[8, 1], "mouth not above the chin"
    assert P[30, 2] == P[:, 2].max(), "landmark 30 is not the nose tip"


def test_regions(head):
    """Regions exist, sit where anatomy puts them and do not overlap where they must not."""
    r = head.regions
    assert set(r) == {"forehead", "nose", "left_cheek", "right_cheek", "chin", "lips", "jaw", "neck"}
    for name, mask in r.items():
        assert mask.dtype == bool and mask.shape == (head.vertex_count,)
        assert mask.sum() >= 30, f"region {name} has {mask.sum()} vertices"
    V = head.V
    assert np.all(V[r["left_cheek"], 0] > 0) and np.all(V[r["right_cheek"], 0] < 0)
    for a, b in [("left_cheek", "right_cheek"), ("nose", "left_cheek"), ("nose", "right_cheek"),
                 ("lips", "nose"), ("neck", "chin"), ("neck", "forehead"), ("lips", "chin")]:
        both = np.sum(r[a] & r[b])
        assert both == 0, f"regions {a} and {b} share {both} vertices"
    n = head.named_points
    assert r["nose"][n["nose_tip"]] and r["left_cheek"][n["left_cheek"]] and r["chin"][n["pogonion"]]
    assert r["forehead"][n["forehead"]] and r["right_cheek"][n["right_cheek"]]
    assert V[r["neck"], 1].mean() < V[n["menton"], 1], "neck region not below the chin on average"
    assert V[r["forehead"], 1].min() > V[n["nasion"], 1]


def test_build_deterministic_and_cache_roundtrip(head, tmp_path, monkeypatch):
    """Two uncached builds give identical arrays, equal to what the cache stores and loads."""
    from decafsim.assets import head as head_mod

    a = head_mod.build_default_head_arrays()
    b = head_mod.build_default_head_arrays()
    assert a.keys() == b.keys()
    for k in a:
        assert np.array_equal(a[k], b[k]), f"array {k} differs between two builds"
    np.testing.assert_array_equal(a["V"], head.V)
    np.testing.assert_array_equal(a["F"], head.F)
    path = head_mod.head_cache_path()
    assert path.is_file() and path.name.startswith("head-"), f"cache file {path}"
    head_mod._MEMO.clear()
    again = head_mod.default_head()
    np.testing.assert_array_equal(again.V, head.V)
    assert again.named_points == head.named_points
    assert head_mod.default_head() is again, "second call not memoised"


def test_corrupt_cache_raises_asset_error(head, tmp_path, monkeypatch):
    """An unreadable cache file gives AssetError naming the file."""
    from decafsim.assets import head as head_mod

    monkeypatch.setenv("DECAFSIM_CACHE", str(tmp_path))
    path = head_mod.head_cache_path()
    path.parent.mkdir(parents=True)
    path.write_bytes(b"not an npz")
    head_mod._MEMO.pop(str(path), None)
    with pytest.raises(AssetError, match="unreadable"):
        head_mod.default_head()


def test_mesh_checks_raise():
    """An open or inward-wound mesh is rejected with MeshError; bad landmarks with ShapeError."""
    from decafsim.assets.head import HeadAsset
    from decafsim.assets.head_meshing import check_closed_manifold

    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float64)
    F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    assert check_closed_manifold(V, F, "tet") == pytest.approx(1 / 6)
    with pytest.raises(MeshError, match="used by 1 faces"):
        check_closed_manifold(V, F[:3], "open")
    with pytest.raises(MeshError, match="not positive"):
        check_closed_manifold(V, F[:, ::-1], "inward")
    with pytest.raises(ShapeError, match="landmarks"):
        HeadAsset(V=V, F=F, skull_V=V, skull_F=F, landmarks=np.zeros(5), named_points={}, regions={}, model=None)


def test_model_template_jaw_and_rigid(head):
    """Zero parameters give the template; the jaw lowers the menton, not the forehead; pose is rigid."""
    m = head.model
    assert m.v_template is head.model.v_template
    np.testing.assert_array_equal(m.v_template, head.V)
    np.testing.assert_array_equal(m.faces, head.F)
    np.testing.assert_array_equal(m(), head.V)
    zero = m(np.zeros(m.shape_count), np.zeros(m.expression_count), np.zeros(3), np.zeros(3), np.zeros(3))
    np.testing.assert_allclose(zero, head.V, atol=1e-7)
    n = head.named_points
    opened = m(jaw=[0.25, 0.0, 0.0])
    drop = (head.V[n["menton"], 1] - opened[n["menton"], 1]) / MM
    assert drop > 5.0, f"jaw 0.25 rad lowers the menton by only {drop:.2f} mm"
    fore = np.abs(opened[head.regions["forehead"]] - head.V[head.regions["forehead"]]).max()
    assert fore < 1e-6, f"forehead moved {fore / MM:.4f} mm when the jaw opened"
    assert np.abs(opened[head.regions["neck"]] - head.V[head.regions["neck"]]).max() < 2 * MM
    P = m(rotation=[0.3, -0.5, 0.2], translation=[0.1, -0.2, 0.3])
    idx = np.arange(0, head.vertex_count, 37)
    d0 = np.linalg.norm(head.V[idx, None] - head.V[None, idx], axis=-1)
    d1 = np.linalg.norm(P[idx, None] - P[None, idx], axis=-1)
    assert np.abs(d0 - d1).max() < 1e-6, f"rigid motion changed a distance by {np.abs(d0 - d1).max():.2e} m"
    assert np.abs(P - head.V).max() > 0.05


def test_model_components_move_the_face(head):
    """At least 10 identity and 10 expression components (open mouth, smile, ...) each move > 1 mm."""
    m = head.model
    assert m.shape_count >= 10 and m.expression_count >= 10
    assert {"open_mouth", "smile"} <= set(m.expression_names) and len(m.expression_names) == m.expression_count
    assert len(m.shape_names) == m.shape_count
    for kind, count, names in (("shape", m.shape_count, m.shape_names),
                               ("expression", m.expression_count, m.expression_names)):
        for k in range(count):
            c = np.zeros(count)
            c[k] = 1.0
            d = np.linalg.norm((m(shape=c) if kind == "shape" else m(expression=c)) - head.V, axis=1).max() / MM
            assert 1.0 < d < 20.0, f"{kind} {names[k]}: max displacement {d:.2f} mm at coefficient 1"
    lm = head.landmarks
    smile = m(expression=np.eye(m.expression_count)[m.expression_names.index("smile")])
    assert smile[lm[48], 1] > head.V[lm[48], 1] + 2 * MM and smile[lm[54], 1] > head.V[lm[54], 1] + 2 * MM
    openm = m(expression=np.eye(m.expression_count)[m.expression_names.index("open_mouth")])
    gap0 = head.V[lm[62], 1] - head.V[lm[66], 1]
    gap1 = openm[lm[62], 1] - openm[lm[66], 1]
    assert gap1 > gap0 + 3 * MM, f"open_mouth parts the lips by {(gap1 - gap0) / MM:.2f} mm"
