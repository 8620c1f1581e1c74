"""Volumetric tissue: fTetWild shell between skin and skull, orientation, quality, embedding."""

import numpy as np
import pytest

trimesh = pytest.importorskip("trimesh")
pytest.importorskip("pytetwild")

from decafsim.geometry.tetra import tet_min_dihedral_deg, tet_volumes, tetrahedralize_tissue  # noqa: E402

R_OUT, R_IN = 0.08, 0.06


@pytest.fixture(scope="module")
def shell():
    outer = trimesh.creation.icosphere(3, radius=R_OUT)
    inner = trimesh.creation.icosphere(2, radius=R_IN)
    tissue = tetrahedralize_tissue(outer.vertices, outer.faces, inner.vertices, inner.faces, edge_length=0.01)
    return outer, inner, tissue


def test_single_tet_volume_and_dihedral_closed_forms():
    regular = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float)
    t = np.array([[0, 1, 2, 3]])
    vol = tet_volumes(regular, t)[0]
    edge = 2 * np.sqrt(2)
    assert abs(abs(vol) - edge**3 / (6 * np.sqrt(2))) < 1e-12, vol
    if vol < 0:
        t = t[:, [0, 2, 1, 3]]
    assert tet_min_dihedral_deg(regular, t)[0] == pytest.approx(np.degrees(np.arccos(1 / 3)), abs=1e-9)


def test_shell_volume_matches_the_tessellated_spheres(shell):
    outer, inner, tissue = shell
    expected = outer.volume - inner.volume  # the polyhedral shell fTetWild sees
    vol = tet_volumes(tissue.nodes, tissue.tets)
    assert vol.min() > 0, f"{int((vol <= 0).sum())} inverted tets, min volume {vol.min():.3e}"
    assert abs(vol.sum() - expected) / expected < 0.02, f"tet volume {vol.sum():.4e} vs shell {expected:.4e} m^3"
    assert tissue.quality["inverted_tets"] == 0 and tissue.quality["tet_count"] == len(tissue.tets)
    assert tissue.quality["min_dihedral_deg"] > 1.0, tissue.quality


def test_skull_nodes_lie_on_the_inner_surface(shell):
    _, _, tissue = shell
    r = np.linalg.norm(tissue.nodes, axis=1)
    tagged = r[tissue.skull_nodes]
    assert len(tagged) > 50, f"only {len(tagged)} skull nodes tagged"
    assert np.all(np.abs(tagged - R_IN) < 0.004), f"skull node radii in [{tagged.min():.4f}, {tagged.max():.4f}] m"
    assert np.all(r[~tissue.skull_nodes] > R_IN - 1e-3), "an untagged node lies inside the skull"


def test_embedding_reproduces_the_skin(shell):
    outer, _, tissue = shell
    back = tissue.embed(tissue.nodes)
    err = np.linalg.norm(back - outer.vertices, axis=1).max()
    assert err < 1e-6, f"embedded skin differs from the input by {err:.2e} m"
    assert tissue.quality["embedding_error_max"] < 1e-6, tissue.quality
    # a rigid motion of the nodes moves the embedded skin rigidly
    c, s = np.cos(0.3), np.sin(0.3)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], np.float32)
    moved = tissue.embed(tissue.nodes @ Rz.T + 0.01)
    assert np.abs(moved - (outer.vertices @ Rz.T + 0.01)).max() < 2e-6


def test_skull_outside_skin_is_a_mesh_error():
    from decafsim.errors import MeshError

    small = trimesh.creation.icosphere(1, radius=0.01)
    far = trimesh.creation.icosphere(1, radius=0.01)
    far.apply_translation([1.0, 0, 0])
    with pytest.raises(MeshError, match="skull vertex"):
        tetrahedralize_tissue(small.vertices, small.faces, far.vertices, far.faces, edge_length=0.005)


def test_ftetwild_leaves_no_file_in_the_working_directory(shell, tmp_path, monkeypatch):
    outer, inner, _ = shell
    monkeypatch.chdir(tmp_path)
    tetrahedralize_tissue(outer.vertices, outer.faces, inner.vertices, inner.faces, edge_length=0.02, optimize=False)
    assert list(tmp_path.iterdir()) == [], f"files left in cwd: {list(tmp_path.iterdir())}"


def test_default_head_takes_the_shipped_tet_mesh_without_ftetwild(monkeypatch):
    """The default head at the default options gets the versioned package mesh, checked by its sha256, without
    running fTetWild; the mesh is sound (positive volumes, skull nodes on the skull, the skin embedded as stored)."""
    import hashlib

    import igl

    from decafsim.geometry import tetra
    from decafsim.assets import default_head
    from decafsim.sim.volumetric import VolumetricHead

    digest = hashlib.sha256(tetra.DEFAULT_TISSUE_PATH.read_bytes()).hexdigest()
    assert digest == tetra.DEFAULT_TISSUE_SHA256, f"shipped tet mesh sha256 {digest}, expected {tetra.DEFAULT_TISSUE_SHA256}"

    def no_ftetwild(*args, **kwargs):
        raise AssertionError("fTetWild ran for the default head")

    monkeypatch.setattr(tetra, "tetrahedralize_tissue", no_ftetwild)
    head = default_head()
    vh = VolumetricHead.from_surface(head.V, head.F, head.skull_V, head.skull_F, cache=False)
    with np.load(tetra.DEFAULT_TISSUE_PATH) as z:
        nodes, tets, skull_nodes = z["nodes"], z["tets"], z["skull_nodes"]
    assert vh.tet_count == len(tets) == 26177 and vh.node_count == len(nodes) == 6637, (vh.tet_count, vh.node_count)
    vol = tet_volumes(nodes.astype(np.float64), tets)
    assert vol.min() > 0.0, f"{int(np.sum(vol <= 0))} tets with volume <= 0 (min {vol.min():.3e} m^3)"
    d = np.sqrt(igl.point_mesh_squared_distance(nodes.astype(np.float64), head.skull_V.astype(np.float64),
                                                head.skull_F.astype(np.int64))[0])
    assert d[skull_nodes].max() <= 0.0025 + 1e-6, f"a skull node lies {d[skull_nodes].max() * 1e3:.3f} mm off the skull"
    assert d[~skull_nodes].min() > 0.0025 - 1e-6, f"a free node lies {d[~skull_nodes].min() * 1e3:.3f} mm from the skull"
    skin = np.einsum("nk,nkd->nd", vh.skin_weights.astype(np.float64), vh.nodes.astype(np.float64)[vh.tets[vh.skin_tet]])
    err = float(np.linalg.norm(skin - head.V, axis=1).max())
    assert err < 1e-6, f"the embedded skin is {err:.3e} m off the default head's skin at rest"


def test_another_head_or_option_does_not_take_the_shipped_mesh():
    """packaged_tissue answers None for a moved skin or a different edge length (those go through fTetWild)."""
    from decafsim.assets import default_head
    from decafsim.geometry.tetra import DEFAULT_TISSUE_OPTIONS, packaged_tissue

    head = default_head()
    args = (head.V, head.F, head.skull_V, head.skull_F)
    assert packaged_tissue(*args, **DEFAULT_TISSUE_OPTIONS) is not None
    assert packaged_tissue(*args, **{**DEFAULT_TISSUE_OPTIONS, "edge_length": 0.008}) is None
    moved = head.V + np.float32(1e-5)
    assert packaged_tissue(moved, *args[1:], **DEFAULT_TISSUE_OPTIONS) is None


def test_edge_frames_are_the_inverse_and_determinant_of_the_edge_matrix():
    """edge_frames(e1, e2, e3): for 1,000 random tets (edge lengths 1-10 mm, right- and left-handed) inverse @ M is the
    identity and det matches np.linalg.det, both within 1e-12 of their scale (float64 round-off times the
    condition numbers here, below 1e3); a degenerate tet gives a zero determinant and no finite inverse."""
    from decafsim.geometry.tetra import edge_frames

    rng = np.random.default_rng(5)
    e = [rng.uniform(1e-3, 1e-2, size=(1000, 1)) * rng.normal(size=(1000, 3)) for _ in range(3)]
    M = np.stack(e, axis=-1)  # columns e1, e2, e3
    cond = np.linalg.cond(M)
    keep = cond < 1e3
    inv, det = edge_frames(*e)
    err = np.abs(inv[keep] @ M[keep] - np.eye(3)).max()
    assert err < 1e-12 * 1e3, f"inverse @ M differs from the identity by {err:.2e}"
    ref = np.linalg.det(M)
    rel = np.abs(det - ref)[keep] / np.abs(ref[keep])
    assert rel.max() < 1e-12, f"determinants differ by {rel.max():.2e} (relative)"
    assert (det < 0).any() and (det > 0).any(), "the sample should hold both orientations"
    flat_inv, flat_det = edge_frames(np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]), np.array([[1.0, 1.0, 0]]))
    assert flat_det[0] == 0.0 and not np.isfinite(flat_inv).all(), (flat_det, flat_inv)
