"""USD import: round trips of decafsim stages, meshes of foreign stages (units, up axis, transforms), errors."""

import shutil

import numpy as np
import pytest

from decafsim.errors import UsdError
from decafsim.usd import read_head, read_meshes, read_primvars, read_recording, write_recording
from decafsim.usd._synthetic import icosphere, synthetic_recording

pytest.importorskip("pxr")
from pxr import Gf, Sdf, Usd, UsdGeom, Vt  # noqa: E402

ARRAYS = ["head_vertices", "head_rest", "head_contact", "stiffness", "head_faces",
          "hand_vertices", "hand_faces", "skull_vertices", "skull_faces"]  # fmt: skip


@pytest.mark.parametrize("name,layout", [("r.usda", "split"), ("r.usda", "single"), ("r.usdc", "single"), ("r.usdz", "single")])
@pytest.mark.parametrize("moving_rest", [False, True])
def test_recording_round_trip(tmp_path, name, layout, moving_rest):
    """Read back every field of a Recording bit for bit, in every layout, static or moving rest."""
    rec = synthetic_recording(frame_count=4, fps=24.0, start_frame=7, moving_rest=moving_rest, seed=5)
    write_recording(rec, tmp_path / name, layout=layout)
    back = read_recording(tmp_path / name)
    for key in ARRAYS:
        a, b = getattr(rec, key), getattr(back, key)
        assert a.dtype == b.dtype and a.shape == b.shape, (key, a.dtype, b.dtype, a.shape, b.shape)
        assert np.array_equal(a, b), f"{key}: max difference {np.abs(a.astype(float) - b.astype(float)).max()}"
    assert (back.fps, back.start_frame, back.frame_count) == (24.0, 7, 4)
    assert back.params == rec.params, (back.params, rec.params)
    assert np.array_equal(back.camera.K, rec.camera.K) and np.array_equal(back.camera.world_to_camera, rec.camera.world_to_camera)
    assert (back.camera.width, back.camera.height) == (640, 480)
    pv = read_primvars(tmp_path / name)
    assert np.array_equal(pv["displacement"], rec.displacement()), "displacement primvar"
    assert pv["displacement"].dtype == np.float32 and pv["contact"].shape == (4, rec.vertex_count)
    assert np.array_equal(pv["stiffness"], rec.stiffness)
    assert pv["displayColor"].shape == (4, rec.vertex_count, 3), "displayColor should come back flattened"


def _index(pv, times):
    """Re-author a primvar as indexed (unique values + indices) at ``times``, keeping its flattened values."""
    flats = {t: np.asarray(pv.ComputeFlattened(t)) for t in times}  # all before any indices exist
    for t, flat in flats.items():
        values, indices = np.unique(flat.reshape(len(flat), -1), axis=0, return_inverse=True)
        values = values.reshape((-1,) + flat.shape[1:]).astype(flat.dtype)
        pv.Set(type(pv.Get(t)).FromNumpy(values), t)
        pv.SetIndices(Vt.IntArray.FromNumpy(indices.ravel().astype(np.int32)), t)


def test_indexed_primvars_round_trip(tmp_path):
    """Read contact, stiffness and rest back exactly after another tool re-authored them as indexed primvars."""
    rec = synthetic_recording(frame_count=3, moving_rest=True)
    rec.stiffness[::2] = 1.0  # repeated values, as an SSD map clipped at 1 has
    (path,) = write_recording(rec, tmp_path / "i.usdc", layout="single")
    stage = Usd.Stage.Open(str(path))
    api = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/World/Head"))
    frames = [Usd.TimeCode(float(t)) for t in range(3)] + [Usd.TimeCode.Default()]
    _index(api.GetPrimvar("contact"), frames)
    _index(api.GetPrimvar("rest"), frames)
    _index(api.GetPrimvar("stiffness"), [Usd.TimeCode.Default()])
    assert all(api.GetPrimvar(k).IsIndexed() for k in ("contact", "rest", "stiffness"))
    assert len(api.GetPrimvar("contact").Get(1)) == 2, "contact should now hold only 0 and 1"
    stage.Save()
    back = read_recording(path)
    for key in ("head_contact", "stiffness", "head_rest", "head_vertices"):
        assert np.array_equal(getattr(back, key), getattr(rec, key)), key
    pv = read_primvars(path)
    assert pv["contact"].shape == (3, rec.vertex_count) and pv["stiffness"].shape == (rec.vertex_count,)


@pytest.mark.parametrize("name,layout", [("o.usda", "split"), ("o.usdc", "single")])
def test_rewrite_while_a_stage_is_open(tmp_path, name, layout):
    """Read the new content after overwriting a file that an open stage still holds."""
    first, second = synthetic_recording(seed=1), synthetic_recording(seed=2)
    write_recording(first, tmp_path / name, layout=layout)
    held = Usd.Stage.Open(str(tmp_path / name))
    write_recording(second, tmp_path / name, layout=layout)
    back = read_recording(tmp_path / name)
    assert np.array_equal(back.head_vertices, second.head_vertices), "read the stale cached layer"
    head = UsdGeom.Mesh(held.GetPrimAtPath("/World/Head"))
    assert np.array_equal(np.asarray(head.GetPointsAttr().Get(0)), second.head_vertices[0])


def test_params_round_trip_nested(tmp_path):
    """Round-trip scenario-like parameters: nested dicts, keyframe lists, None, numpy values, odd keys."""
    rec = synthetic_recording(frame_count=2)
    rec.params = {
        "scenario": {"fps": 50.0, "head": {"skin": "default", "skull": None},
                     "hand": {"keyframes": [[0, -0.02], [25, 0.015]], "target": "left_cheek"},
                     "solver": {"substeps": 10, "damping": 0.0}, "output": {"usd": True, "start_frame": 1}},
        "regions": {"left-cheek": 0.4, "3": 1},
        "empty": {}, "no_values": [], "mixed": [1, 2.5, "x"], "big": 2**70,
        "exponent": np.float32(4.0), "counts": np.arange(3),
    }  # fmt: skip
    write_recording(rec, tmp_path / "p.usda")
    back = read_recording(tmp_path / "p.usda").params
    expected = dict(rec.params, exponent=4.0, counts=[0, 1, 2])
    assert back == expected, back
    assert isinstance(back["counts"][0], int) and isinstance(back["scenario"]["fps"], float)


def test_round_trip_without_optional_parts(tmp_path):
    """Round-trip a head-only recording: no hand, skull or camera come back."""
    rec = synthetic_recording(frame_count=2, with_hand=False, with_skull=False, with_camera=False)
    rec.params = {}
    write_recording(rec, tmp_path / "h.usda")
    back = read_recording(tmp_path / "h.usda")
    assert back.hand_vertices is None and back.skull_vertices is None and back.camera is None
    assert back.params == {}
    assert np.array_equal(back.head_vertices, rec.head_vertices)


def _foreign_stage(path):
    """A Z-up centimetre stage: a transformed left-handed quad+pentagon mesh, a mirrored one, a hole."""
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    root = UsdGeom.Xform.Define(stage, "/Root")
    root.AddTranslateOp().Set(Gf.Vec3d(10, 20, 30))
    root.AddRotateZOp().Set(90.0)
    P = np.array([[0, 0, 0], [4, 0, 0], [4, 2, 0], [0, 2, 0], [-1, 1, 0], [2, 5, 1], [1, 6, 1]], np.float32)
    m = UsdGeom.Mesh.Define(stage, "/Root/Poly")
    m.CreatePointsAttr(P)
    m.CreateFaceVertexCountsAttr([4, 5])
    m.CreateFaceVertexIndicesAttr([0, 1, 2, 3, 0, 3, 6, 5, 4])
    m.CreateOrientationAttr(UsdGeom.Tokens.leftHanded)
    mirror = UsdGeom.Mesh.Define(stage, "/Mirror")
    mirror.AddScaleOp().Set(Gf.Vec3f(-1, 1, 1))
    mirror.CreatePointsAttr(P[:3])
    mirror.CreateFaceVertexCountsAttr([3])
    mirror.CreateFaceVertexIndicesAttr([0, 1, 2])
    holed = UsdGeom.Mesh.Define(stage, "/Holed")
    holed.CreatePointsAttr(P[:4])
    holed.CreateFaceVertexCountsAttr([3, 3])
    holed.CreateFaceVertexIndicesAttr([0, 1, 2, 0, 2, 3])
    holed.CreateHoleIndicesAttr([0])
    UsdGeom.Mesh.Define(stage, "/Empty")
    stage.GetRootLayer().Save()
    return P


def test_read_meshes_units_up_axis_transforms(tmp_path):
    """Triangulate polygons, apply transforms, convert cm and Z up to metres and Y up, keep winding."""
    P = _foreign_stage(tmp_path / "f.usda").astype(np.float64)
    meshes = read_meshes(tmp_path / "f.usda")
    assert list(meshes) == ["/Root/Poly", "/Mirror", "/Holed"], list(meshes)
    Rz = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], np.float64)  # +90 degrees about Z
    z_to_y = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], np.float64)
    world_cm = P @ Rz.T + [10, 20, 30]
    V, F = meshes["/Root/Poly"]
    np.testing.assert_allclose(V, 0.01 * world_cm @ z_to_y.T, atol=1e-7)
    assert V.dtype == np.float32 and F.dtype == np.int32
    # fan triangulation (0,1,2,3) -> (0,1,2),(0,2,3); pentagon (0,3,6,5,4) -> 3 triangles; all reversed (leftHanded)
    expected = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 6], [0, 6, 5], [0, 5, 4]])[:, ::-1]
    np.testing.assert_array_equal(F, expected)
    Vm, Fm = meshes["/Mirror"]
    np.testing.assert_allclose(Vm, 0.01 * (P[:3] * [-1, 1, 1]) @ z_to_y.T, atol=1e-7)
    np.testing.assert_array_equal(Fm, [[2, 1, 0]])  # the mirror reverses the winding back to outward
    assert np.array_equal(meshes["/Holed"][1], [[0, 2, 3]]), meshes["/Holed"][1]
    # the winding stays right-handed: the mesh normal, as decafsim computes it, follows the rotation
    n_src = -np.cross(P[1] - P[0], P[2] - P[0])  # a leftHanded face's normal is the clockwise one
    a, b, c = V[F[0]]
    n = np.cross(b - a, c - a)
    assert np.dot(n / np.linalg.norm(n), z_to_y @ Rz @ n_src / np.linalg.norm(n_src)) > 0.999


def test_read_head_from_z_up_stage(tmp_path):
    """Read a head and skull exported Z-up (Blender's way) back into the FLAME frame."""
    V, F = icosphere(1, radius=0.1)
    K, G = icosphere(0, radius=0.08)
    stage = Usd.Stage.CreateNew(str(tmp_path / "z.usdc"))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    y_to_z = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], np.float32)  # Blender's import rotation: +90 degrees about X
    for path, (A, B) in (("/Scan/Skin", (V, F)), ("/Scan/Bone/Skull", (K, G))):
        m = UsdGeom.Mesh.Define(stage, path)
        m.CreatePointsAttr((A @ y_to_z.T).astype(np.float32))
        m.CreateFaceVertexCountsAttr(np.full(len(B), 3, np.int32))
        m.CreateFaceVertexIndicesAttr(B.ravel())
    stage.GetRootLayer().Save()
    sv, sf, kv, kf = read_head(tmp_path / "z.usdc")
    np.testing.assert_allclose(sv, V, atol=1e-7)
    np.testing.assert_allclose(kv, K, atol=1e-7)
    assert np.array_equal(sf, F) and np.array_equal(kf, G)
    # by path and by name; no skull when asked for the skin only in a one-mesh pick
    sv2, _, kv2, _ = read_head(tmp_path / "z.usdc", skin="/Scan/Skin", skull="skull")
    assert np.array_equal(sv2, sv) and np.array_equal(kv2, kv)
    with pytest.raises(UsdError, match="no Mesh prim named 'Face'.*meshes: /Scan/Skin, /Scan/Bone/Skull"):
        read_head(tmp_path / "z.usdc", skin="Face")


def test_read_head_of_decafsim_stage_uses_rest(tmp_path):
    """Read the undeformed head (primvars:rest) from a decafsim stage, not the deformed frame 0."""
    rec = synthetic_recording(frame_count=2)
    write_recording(rec, tmp_path / "d.usda")
    sv, sf, kv, kf = read_head(tmp_path / "d.usda")
    assert np.array_equal(sv, rec.head_rest) and np.array_equal(sf, rec.head_faces)
    assert np.array_equal(kv, rec.skull_vertices)
    sv0, *_ = read_head(tmp_path / "d.usda", prefer_rest=False)
    assert np.array_equal(sv0, rec.head_vertices[0]) and not np.array_equal(sv0, sv)
    sv1, *_ = read_head(tmp_path / "d.usda", prefer_rest=False, time=1)
    assert np.array_equal(sv1, rec.head_vertices[1])


def test_read_head_ambiguous(tmp_path):
    """Ask for a path when two meshes share a name or none is called Head/Skin."""
    stage = Usd.Stage.CreateNew(str(tmp_path / "a.usda"))
    V, F = icosphere(0)
    for path in ("/A/Head", "/B/Head", "/C/Other"):
        m = UsdGeom.Mesh.Define(stage, path)
        m.CreatePointsAttr(V)
        m.CreateFaceVertexCountsAttr(np.full(len(F), 3, np.int32))
        m.CreateFaceVertexIndicesAttr(F.ravel())
    stage.GetRootLayer().Save()
    with pytest.raises(UsdError, match="cannot tell which Mesh is the head skin"):
        read_head(tmp_path / "a.usda")
    with pytest.raises(UsdError, match="2 Mesh prims are named 'head'"):
        read_head(tmp_path / "a.usda", skin="head")
    sv, *_ = read_head(tmp_path / "a.usda", skin="/B/Head")
    # no metersPerUnit authored: USD's fallback is centimetres, so the points shrink 100x
    np.testing.assert_allclose(sv, 0.01 * V, rtol=1e-6)


def test_bad_topology_names_prim(tmp_path):
    """Report an out-of-range face index with file and prim."""
    stage = Usd.Stage.CreateNew(str(tmp_path / "t.usda"))
    m = UsdGeom.Mesh.Define(stage, "/Bad")
    m.CreatePointsAttr([(0, 0, 0), (1, 0, 0), (0, 1, 0)])
    m.CreateFaceVertexCountsAttr([3])
    m.CreateFaceVertexIndicesAttr([0, 1, 7])
    stage.GetRootLayer().Save()
    with pytest.raises(UsdError, match=r"t\.usda:/Bad: invalid mesh topology: .*7"):
        read_meshes(tmp_path / "t.usda")


def test_unreadable_files_raise_usd_error(tmp_path):
    """Name the file and the problem for missing, folder, wrong-suffix, corrupt, truncated and incomplete files."""
    rec = synthetic_recording(frame_count=2)
    write_recording(rec, tmp_path / "ok.usda")
    (tmp_path / "garbage.usda").write_text("this is not usd")
    data = (tmp_path / "ok.usdc").read_bytes()
    (tmp_path / "trunc.usdc").write_bytes(data[: len(data) // 3])
    (tmp_path / "mesh.obj").write_text("v 0 0 0")
    (tmp_path / "sub").mkdir()
    shutil.copy(tmp_path / "ok.usda", tmp_path / "sub" / "orphan.usda")  # its sublayer ./ok.usdc is not in sub/
    cases = [
        ("nothere.usda", "does not exist"),
        (".", "is a folder"),
        ("mesh.obj", "has suffix '.obj'"),
        ("garbage.usda", r"garbage\.usda could not be opened .*not a valid usda layer"),
        ("trunc.usdc", r"trunc\.usdc could not be opened .*truncated"),
        ("sub/orphan.usda", r"orphan\.usda opened with 1 composition error.*Could not load sublayer .*sub/ok\.usdc"),
    ]
    for name, match in cases:
        for reader in (read_meshes, read_recording):
            with pytest.raises(UsdError, match=match):
                reader(tmp_path / name)


def test_orphan_sublayer_message(tmp_path):
    """A split root whose .usdc is gone says so instead of returning an empty recording."""
    rec = synthetic_recording(frame_count=2)
    write_recording(rec, tmp_path / "s.usda")
    (tmp_path / "s.usdc").unlink()
    with pytest.raises(UsdError, match=r"Could not load sublayer .*s\.usdc"):
        read_recording(tmp_path / "s.usda")


def test_read_recording_rejects_foreign_and_incomplete_stages(tmp_path):
    """Refuse a stage decafsim did not write, and one with a missing frame."""
    _foreign_stage(tmp_path / "f.usda")
    with pytest.raises(UsdError, match="not written by decafsim"):
        read_recording(tmp_path / "f.usda")
    rec = synthetic_recording(frame_count=3)
    write_recording(rec, tmp_path / "m.usda", layout="single")
    layer = Sdf.Layer.FindOrOpen(str(tmp_path / "m.usda"))
    layer.EraseTimeSample("/World/Head.points", 1.0)
    layer.Save()
    with pytest.raises(UsdError, match=r"points has 2 time samples, expected one at every frame 0\.\.2"):
        read_recording(tmp_path / "m.usda")


def test_unreadable_permissions(tmp_path, monkeypatch):
    """Say 'not readable' when the process may not read the file (simulated: tests may run as root)."""
    import os

    rec = synthetic_recording(frame_count=2)
    write_recording(rec, tmp_path / "p.usdc", layout="single")
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda path, mode: False if str(path).endswith("p.usdc") else real_access(path, mode))
    with pytest.raises(UsdError, match=r"p\.usdc is not readable: check its permissions"):
        read_recording(tmp_path / "p.usdc")
