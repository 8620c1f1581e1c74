"""USD export: metadata on every layer, time sampling, primvars, colours, camera, parameters, errors."""

import numpy as np
import pytest

from decafsim.errors import UsdError
from decafsim.sim.recording import Camera
from decafsim.usd import WriterUSD, camera_to_usd, colormap, write_recording
from decafsim.usd.colors import COLOR_LEVELS, indexed_colormap
from decafsim.usd._synthetic import icosphere, synthetic_recording

pxr = pytest.importorskip("pxr")
from pxr import Sdf, Usd, UsdGeom, UsdUtils  # noqa: E402

LAYOUTS = [("demo.usda", "split"), ("one.usda", "single"), ("one.usdc", "single"), ("one.usd", "single"), ("one.usdz", "single")]


def _layers(paths):
    """Sdf layers of the written files (for a .usdz, the layer inside the package)."""
    return [Sdf.Layer.FindOrOpen(str(p)) for p in paths]


@pytest.mark.parametrize("name,layout", LAYOUTS)
def test_metadata_on_every_layer(tmp_path, name, layout):
    """Author upAxis, units, rates, frame range and defaultPrim on every layer of every layout."""
    rec = synthetic_recording(frame_count=3, fps=48.0, start_frame=1)
    paths = write_recording(rec, tmp_path / name, layout=layout)
    expected = [tmp_path / "demo.usda", tmp_path / "demo.usdc"] if layout == "split" else [tmp_path / name]
    assert paths == expected, paths
    if name.endswith(".usd"):
        assert (tmp_path / name).read_bytes()[:8] == b"PXR-USDC"
    for layer in _layers(paths):
        info = {k: layer.pseudoRoot.GetInfo(k) for k in ("upAxis", "metersPerUnit", "kilogramsPerUnit")}
        assert info == {"upAxis": "Y", "metersPerUnit": 1.0, "kilogramsPerUnit": 1.0}, (layer.identifier, info)
        got = (layer.timeCodesPerSecond, layer.framesPerSecond, layer.startTimeCode, layer.endTimeCode, layer.defaultPrim)
        assert got == (48.0, 48.0, 1.0, 3.0, "World"), (layer.identifier, got)
        assert layer.HasTimeCodesPerSecond() and layer.HasFramesPerSecond()
    if layout == "split":
        root = Sdf.Layer.OpenAsAnonymous(str(paths[0]))
        assert list(root.subLayerPaths) == ["./demo.usdc"], list(root.subLayerPaths)
        assert not root.ListAllTimeSamples(), "the .usda root should hold no time samples"


def test_time_samples_topology_normals_extent(tmp_path):
    """Time-sample points, extent and normals at integer frame codes; keep topology at default time."""
    rec = synthetic_recording(frame_count=5, start_frame=1001)
    write_recording(rec, tmp_path / "s.usda")
    stage = Usd.Stage.Open(str(tmp_path / "s.usda"))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Head"))
    times = [1001.0 + i for i in range(5)]
    for attr in (mesh.GetPointsAttr(), mesh.GetExtentAttr(), mesh.GetNormalsAttr()):
        assert attr.GetTimeSamples() == times, (attr.GetName(), attr.GetTimeSamples())
    for attr in (mesh.GetFaceVertexCountsAttr(), mesh.GetFaceVertexIndicesAttr(), mesh.GetSubdivisionSchemeAttr()):
        assert attr.GetNumTimeSamples() == 0 and attr.HasAuthoredValue(), attr.GetName()
    assert mesh.GetSubdivisionSchemeAttr().Get() == "none"
    assert mesh.GetNormalsInterpolation() == "vertex"
    np.testing.assert_array_equal(np.asarray(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3), rec.head_faces)
    F = rec.head_faces
    for i, t in enumerate(times):
        V = np.asarray(mesh.GetPointsAttr().Get(t))
        np.testing.assert_array_equal(V, rec.head_vertices[i])
        E = np.asarray(mesh.GetExtentAttr().Get(t))
        np.testing.assert_array_equal(E, np.stack([V.min(0), V.max(0)]), err_msg=f"extent at {t}")
        # oracle: area-weighted normals summed face by face in float64
        N_ref = np.zeros_like(V, dtype=np.float64)
        for a, b, c in F:
            fn = np.cross(V[b].astype(np.float64) - V[a], V[c].astype(np.float64) - V[a])
            N_ref[[a, b, c]] += fn
        N_ref /= np.linalg.norm(N_ref, axis=1, keepdims=True)
        N = np.asarray(mesh.GetNormalsAttr().Get(t))
        err = np.abs(N - N_ref).max()
        assert err < 1e-5, f"normals differ from the oracle by {err} at time {t}"
        # outward: a sphere's normals point away from its centre
        assert (np.sum(N * V, axis=1) > 0).all()


def test_primvars_static_and_per_frame(tmp_path):
    """Author stiffness static, contact and displacement per frame, all vertex-interpolated arrays."""
    rec = synthetic_recording(frame_count=4)
    write_recording(rec, tmp_path / "p.usda")
    stage = Usd.Stage.Open(str(tmp_path / "p.usda"))
    pvs = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/World/Head"))
    expect_types = {"stiffness": "float[]", "contact": "float[]", "displacement": "vector3f[]", "displayColor": "color3f[]", "rest": "point3f[]"}
    for name, type_name in expect_types.items():
        pv = pvs.GetPrimvar(name)
        assert pv and str(pv.GetTypeName()) == type_name, (name, pv.GetTypeName() if pv else None)
        assert pv.GetInterpolation() == "vertex", (name, pv.GetInterpolation())
    assert pvs.GetPrimvar("stiffness").GetAttr().GetNumTimeSamples() == 0
    np.testing.assert_array_equal(np.asarray(pvs.GetPrimvar("stiffness").Get()), rec.stiffness)
    for i in range(4):
        np.testing.assert_array_equal(np.asarray(pvs.GetPrimvar("contact").Get(i)), rec.head_contact[i].astype(np.float32))
        np.testing.assert_array_equal(np.asarray(pvs.GetPrimvar("displacement").Get(i)), rec.displacement()[i])
    assert np.abs(rec.displacement()).max() > 1e-4, "the synthetic recording should deform"


def _flat_colors(color, time):
    """displayColor at ``time`` as Blender, Houdini and Hydra read it: flattened through its indices."""
    assert color.IsIndexed(), "displayColor should be an indexed primvar"
    return np.asarray(color.ComputeFlattened(time))


def test_display_color_by_displacement_and_stiffness(tmp_path):
    """Colour displayColor by |displacement| (scaled to the maximum over frames) or by stiffness, indexed."""
    rec = synthetic_recording(frame_count=3)
    write_recording(rec, tmp_path / "d.usda", color_by="displacement")
    write_recording(rec, tmp_path / "s.usda", color_by="stiffness", color_map="magma")
    d = np.linalg.norm(rec.displacement(), axis=2)
    stage_d = Usd.Stage.Open(str(tmp_path / "d.usda"))
    color = UsdGeom.PrimvarsAPI(stage_d.GetPrimAtPath("/World/Head")).GetPrimvar("displayColor")
    assert color.GetAttr().GetTimeSamples() == [0.0, 1.0, 2.0]
    assert color.GetIndicesAttr().GetTimeSamples() == [0.0, 1.0, 2.0]
    for i in range(3):
        palette, indices = indexed_colormap(d[i], vmin=0.0, vmax=d.max())
        np.testing.assert_array_equal(np.asarray(color.Get(i)), palette)
        np.testing.assert_array_equal(np.asarray(color.GetIndices(i)), indices)
        flat = _flat_colors(color, i)
        assert flat.shape == (rec.vertex_count, 3) and len(palette) <= COLOR_LEVELS
        err = np.abs(flat - colormap(d[i], vmin=0.0, vmax=d.max())).max()
        assert err < 0.5 / 255, f"frame {i}: quantised colours differ from the colour map by {err}"
    stage_s = Usd.Stage.Open(str(tmp_path / "s.usda"))
    color = UsdGeom.PrimvarsAPI(stage_s.GetPrimAtPath("/World/Head")).GetPrimvar("displayColor")
    assert color.GetAttr().GetNumTimeSamples() == 0 and color.GetIndicesAttr().GetNumTimeSamples() == 0
    err = np.abs(_flat_colors(color, Usd.TimeCode.Default()) - colormap(rec.stiffness, name="magma", vmin=0, vmax=1)).max()
    assert err < 0.5 / 255, err


def test_display_color_by_contact_has_two_colors(tmp_path):
    """Store a contact-coloured displayColor as a two-entry palette and one index per vertex."""
    rec = synthetic_recording(frame_count=2)
    (path,) = write_recording(rec, tmp_path / "c.usdc", layout="single", color_by="contact")
    stage = Usd.Stage.Open(str(path))
    color = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/World/Head")).GetPrimvar("displayColor")
    for i in range(2):
        assert len(color.Get(i)) == 2, color.Get(i)
        expected = colormap(rec.head_contact[i].astype(np.float32), vmin=0.0, vmax=1.0)
        np.testing.assert_array_equal(_flat_colors(color, i), expected)


def test_indexed_colormap():
    """Quantise to at most 256 levels, keep only the levels used, and reject bad input."""
    x = np.linspace(-0.5, 1.5, 5000)
    palette, indices = indexed_colormap(x, name="magma", vmin=0.0, vmax=1.0)
    assert palette.dtype == np.float32 and indices.dtype == np.int32 and len(palette) == COLOR_LEVELS
    exact = colormap(x, name="magma", vmin=0.0, vmax=1.0)
    assert np.abs(palette[indices] - exact).max() < 0.5 / 255  # a third of an 8-bit display step
    palette, indices = indexed_colormap([0.2, 0.2, 0.9], vmin=0.0, vmax=1.0, levels=4)
    assert len(palette) == 2 and indices.tolist() == [0, 0, 1], (palette, indices)
    palette, indices = indexed_colormap([3.0, 4.0], vmin=1.0, vmax=1.0)  # empty range: the first colour
    np.testing.assert_array_equal(palette[indices], colormap([0.0, 0.0], vmin=0.0, vmax=1.0))
    with pytest.raises(UsdError, match="finite"):
        indexed_colormap([0.0, np.inf], vmin=0.0, vmax=1.0)
    with pytest.raises(UsdError, match="at least 2"):
        indexed_colormap([0.0], vmin=0.0, vmax=1.0, levels=1)


def test_default_time_holds_frame_zero(tmp_path):
    """Author frame 0 of every time-sampled attribute at the default time too, and no extra sample."""
    rec = synthetic_recording(frame_count=3, start_frame=5, moving_rest=True)
    write_recording(rec, tmp_path / "z.usda", color_by="contact")
    stage = Usd.Stage.Open(str(tmp_path / "z.usda"))
    default = Usd.TimeCode.Default()
    checked = []
    for path in ("/World/Head", "/World/Hand"):
        prim = stage.GetPrimAtPath(path)
        attrs = [a for a in prim.GetAttributes() if a.GetNumTimeSamples()]
        assert len(attrs) >= 3, [a.GetName() for a in attrs]
        for attr in attrs:
            assert attr.GetTimeSamples() == [5.0, 6.0, 7.0], (attr.GetPath(), attr.GetTimeSamples())
            at_default, at_first = attr.Get(default), attr.Get(5.0)
            assert at_default is not None, f"{attr.GetPath()} has no default-time value"
            np.testing.assert_array_equal(np.asarray(at_default), np.asarray(at_first), err_msg=str(attr.GetPath()))
            checked.append(attr.GetName())
    expected = {"points", "extent", "normals", "primvars:contact", "primvars:displacement", "primvars:rest",
                "primvars:displayColor", "primvars:displayColor:indices"}
    assert expected <= set(checked), sorted(checked)
    head = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Head"))
    np.testing.assert_array_equal(np.asarray(head.GetPointsAttr().Get(default)), rec.head_vertices[0])


@pytest.mark.parametrize("name", ["viridis", "magma"])
def test_colormap_matches_matplotlib(name):
    """The 33-entry tables interpolate matplotlib's 256-entry maps to within 0.011 per channel."""
    matplotlib = pytest.importorskip("matplotlib")
    x = np.linspace(0.0, 1.0, 1001)
    ref = matplotlib.colormaps[name](x)[:, :3]
    err = np.abs(colormap(x, name=name, vmin=0.0, vmax=1.0) - ref).max()
    assert err < 0.011, f"{name}: max channel error {err:.4f}"
    with pytest.raises(UsdError, match="unknown colour map"):
        colormap(x, name="jet")
    with pytest.raises(UsdError, match="finite"):
        colormap([0.0, np.nan])


def _look_at_camera():
    """An OpenCV camera at (0.1, 0.05, 0.5) looking at the origin, fx != fy, off-centre principal point."""
    eye = np.array([0.1, 0.05, 0.5])
    z = -eye / np.linalg.norm(eye)  # forward
    x = np.cross(z, [0.0, -1.0, 0.0])  # right, with image y pointing down (world -Y)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world
    E = np.eye(4)
    E[:3, :3] = R
    E[:3, 3] = -R @ eye
    K = np.array([[1100.0, 0.0, 330.0], [0.0, 1040.0, 228.0], [0.0, 0.0, 1.0]])
    return Camera(K=K, world_to_camera=E, width=640, height=480)


def test_camera_projects_like_opencv(tmp_path):
    """Project points through the authored UsdGeom.Camera frustum onto the OpenCV pinhole pixels."""
    rec = synthetic_recording(frame_count=2)
    rec.camera = _look_at_camera()
    write_recording(rec, tmp_path / "c.usda")
    stage = Usd.Stage.Open(str(tmp_path / "c.usda"))
    cam = UsdGeom.Camera(stage.GetPrimAtPath("/World/Camera"))
    assert tuple(cam.GetClippingRangeAttr().Get()) == pytest.approx((0.01, 10.0))
    frustum = cam.GetCamera(Usd.TimeCode.Default()).frustum
    M = np.array(frustum.ComputeViewMatrix()) @ np.array(frustum.ComputeProjectionMatrix())
    rng = np.random.default_rng(3)
    X = rng.uniform(-0.08, 0.08, (20, 3))
    h = np.concatenate([X, np.ones((20, 1))], 1) @ M
    ndc = h[:, :2] / h[:, 3:]
    usd_px = np.stack([(ndc[:, 0] + 1) / 2 * 640, (1 - ndc[:, 1]) / 2 * 480], 1)
    Xc = (rec.camera.world_to_camera @ np.concatenate([X, np.ones((20, 1))], 1).T).T[:, :3]
    K = rec.camera.K
    cv_px = np.stack([K[0, 0] * Xc[:, 0] / Xc[:, 2] + K[0, 2], K[1, 1] * Xc[:, 1] / Xc[:, 2] + K[1, 2]], 1)
    err = np.abs(usd_px - cv_px).max()
    assert err < 1e-3, f"USD camera and OpenCV disagree by {err} px"
    m = camera_to_usd(K, rec.camera.world_to_camera, 640, 480)
    assert m["focalLength"] == pytest.approx(1100 * 0.36 / 640)  # tenths of a metre: 36 mm sensor
    with pytest.raises(UsdError, match="must all be positive"):
        camera_to_usd(np.diag([0.0, 1.0, 1.0]), np.eye(4), 640, 480)


def test_params_namespaced_and_mirrored(tmp_path):
    """Author parameters as decafsim:params:* on /World and mirror them under userProperties:."""
    rec = synthetic_recording(frame_count=2)
    write_recording(rec, tmp_path / "p.usda", params={"ssd_exponent": 3.0, "sweep": {"index": np.int64(4)}})
    stage = Usd.Stage.Open(str(tmp_path / "p.usda"))
    root = stage.GetPrimAtPath("/World")
    ns, user = "decafsim:params", "userProperties:decafsim:params"
    assert root.GetAttribute(f"{ns}:ssd_exponent").Get() == 3.0  # the keyword wins over recording.params
    assert root.GetAttribute(f"{ns}:solver:iterations").Get() == 8
    assert str(root.GetAttribute(f"{ns}:solver:iterations").GetTypeName()) == "int64"
    assert root.GetAttribute(f"{ns}:sweep:index").Get() == 4
    assert list(root.GetAttribute(f"{ns}:weights").Get()) == [0.25, 0.5]
    # the mirror uses the types Blender's importer reads (int, double, bool, string), never int64 or arrays
    blender_types = {"int", "float", "double", "half", "bool", "string", "token", "asset"}
    mirrored = [a for a in root.GetAttributes() if a.GetName().startswith(user + ":")]
    canonical = [a for a in root.GetAttributes() if a.GetName().startswith(ns + ":")]
    assert len(mirrored) == len(canonical) > 5, (len(mirrored), len(canonical))
    for a in mirrored:
        assert a.IsCustom() and str(a.GetTypeName()) in blender_types, (a.GetName(), a.GetTypeName())
    assert root.GetAttribute(f"{user}:ssd_exponent").Get() == 3.0
    assert root.GetAttribute(f"{user}:solver:iterations").Get() == 8
    assert root.GetAttribute(f"{user}:weights").Get() == "[0.25, 0.5]"
    assert root.GetAttribute("decafsim:version").Get() == root.GetAttribute("userProperties:decafsim:version").Get()
    # the params live in the small .usda root, readable without the heavy layer
    assert "decafsim:params:ssd_exponent" in (tmp_path / "p.usda").read_text()


def test_skull_static_hand_time_sampled(tmp_path):
    """Write /World/Skull without time samples and /World/Hand points per frame."""
    rec = synthetic_recording(frame_count=3)
    write_recording(rec, tmp_path / "h.usda")
    stage = Usd.Stage.Open(str(tmp_path / "h.usda"))
    skull = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Skull"))
    hand = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Hand"))
    assert skull.GetPointsAttr().GetNumTimeSamples() == 0
    np.testing.assert_array_equal(np.asarray(skull.GetPointsAttr().Get()), rec.skull_vertices)
    assert hand.GetPointsAttr().GetTimeSamples() == [0.0, 1.0, 2.0]
    np.testing.assert_array_equal(np.asarray(hand.GetPointsAttr().Get(2)), rec.hand_vertices[2])


def test_streaming_writer_and_frame_errors(tmp_path):
    """Stream frames with WriterUSD; reject float, skipped and early frames and a closed writer."""
    V, F = icosphere(1)
    n = len(V)
    w = WriterUSD(tmp_path / "w.usda", fps=30, start_frame=1)
    with pytest.raises(UsdError, match="set_head"):
        w.write_frame(0, head_vertices=V, head_contact=np.zeros(n, bool))
    w.set_head(faces=F, stiffness=np.full(n, 0.5, np.float32), rest=V)
    with pytest.raises(UsdError, match="integer frame counter"):
        w.write_frame(0.0, head_vertices=V, head_contact=np.zeros(n, bool))
    with pytest.raises(UsdError, match="expected 0"):
        w.write_frame(1, head_vertices=V, head_contact=np.zeros(n, bool))
    w.write_frame(0, head_vertices=V, head_contact=np.zeros(n, bool))
    with pytest.raises(UsdError, match=r"contact at frame 1 has shape \(3,\)"):
        w.write_frame(1, head_vertices=V, head_contact=np.zeros(3, bool))
    paths = w.close()
    assert [p.name for p in paths] == ["w.usda", "w.usdc"]
    with pytest.raises(UsdError, match="closed"):
        w.write_frame(1, head_vertices=V, head_contact=np.zeros(n, bool))


def test_bad_input_leaves_no_file(tmp_path):
    """A non-finite vertex raises naming frame and vertex, and nothing is written."""
    rec = synthetic_recording(frame_count=3)
    rec.head_vertices[2, 7, 1] = np.nan
    with pytest.raises(UsdError, match="at frame 2 has a non-finite value at vertex 7"):
        write_recording(rec, tmp_path / "nan.usda")
    assert list(tmp_path.iterdir()) == [], list(tmp_path.iterdir())


@pytest.mark.parametrize(
    "kwargs,path,match",
    [
        ({"layout": "tiled"}, "x.usda", "layout 'tiled'"),
        ({"layout": "split"}, "x.usdc", "needs a .usda root"),
        ({"layout": "single"}, "x.abc", "must end in"),
        ({"color_by": "heat"}, "x.usda", "color_by 'heat'"),
        ({"color_map": "jet"}, "x.usda", "unknown colour map"),
        ({"params": {"bad-name": 1}}, "x.usda", "not a valid USD attribute name"),
        ({"params": {"x": float("inf")}}, "x.usda", "must be finite"),
        ({"params": {"x": object()}}, "x.usda", "not JSON-able"),
        ({"params": [1, 2]}, "x.usda", "params must be a dict"),
        ({"start_frame": 1.5}, "x.usda", "must be an integer frame number"),
        ({}, "missing/x.usda", "does not exist"),
    ],
)
def test_option_errors(tmp_path, kwargs, path, match):
    """Reject bad layouts, colourings, parameters, start frames and output folders with UsdError."""
    rec = synthetic_recording(frame_count=2)
    with pytest.raises(UsdError, match=match):
        write_recording(rec, tmp_path / path, **kwargs)


def test_data_errors(tmp_path):
    """Reject out-of-range faces, wrong fps, mis-shaped vertices and a writer with no frames."""
    V, F = icosphere(0)
    with pytest.raises(UsdError, match=r"face 0 = \[0, 11, 5\] indexes outside \[0, 5\)"):
        WriterUSD(tmp_path / "a.usda", fps=30).set_head(faces=F, stiffness=np.zeros(5), rest=V[:5])
    with pytest.raises(UsdError, match="fps=0"):
        WriterUSD(tmp_path / "a.usda", fps=0)
    w = WriterUSD(tmp_path / "a.usda", fps=30)
    w.set_head(faces=F, stiffness=np.zeros(12), rest=V)
    with pytest.raises(UsdError, match=r"head vertices at frame 0 has shape \(11, 3\)"):
        w.write_frame(0, head_vertices=V[:11], head_contact=np.zeros(12))
    with pytest.raises(UsdError, match="no frame was written"):
        w.close()
    assert not (tmp_path / "a.usda").exists()


def test_usdz_is_a_valid_package(tmp_path):
    """Package a single-file .usdz that the usdz validators accept."""
    rec = synthetic_recording(frame_count=2)
    (path,) = write_recording(rec, tmp_path / "pkg.usdz", layout="single")
    from pxr import UsdValidation

    ctx = UsdValidation.ValidationContext(UsdValidation.ValidationRegistry().GetOrLoadAllValidators())
    errors = [e.GetErrorAsString() for e in ctx.Validate(Usd.Stage.Open(str(path))) if not e.HasNoError()]
    assert errors == []
    assert UsdUtils is not None
