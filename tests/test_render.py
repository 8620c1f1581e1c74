"""Warp ray-cast renderer against closed forms: sphere depth and silhouette, planes, z-order, shading."""

import numpy as np
import pytest
import warp as wp

from decafsim.errors import MeshError, SceneError, ShapeError
from decafsim.sim.recording import Camera
from decafsim.render import SEGMENT_FACE, SEGMENT_HAND, Light, Renderer, check_camera, contact_sheet, look_at, random_light

trimesh = pytest.importorskip("trimesh")


def sphere(radius, center=(0.0, 0.0, 0.0), subdivisions=4):
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return (np.asarray(s.vertices) + center).astype(np.float32), np.asarray(s.faces, np.int32)


def axis_camera(z0, *, size=225, f=300.0):
    """Camera at (0, 0, z0) looking at the origin along -Z; principal point on the centre pixel."""
    return look_at((0.0, 0.0, z0), (0.0, 0.0, 0.0), width=size, height=size, focal_length_px=f)


def test_sphere_depth_and_silhouette(device):
    """A sphere of radius r at distance z0 renders depth z0 - r at the principal point and a silhouette of radius f r / sqrt(z0^2 - r^2)."""
    r, z0, f = 0.1, 1.0, 300.0
    V, F = sphere(r)
    cam = axis_camera(z0, f=f)
    out = Renderer(cam, vertices=[V], faces=[F], device=device).render()
    rgb, depth, mask = out.numpy()
    c = 112  # (225 - 1) / 2
    assert abs(depth[c, c] - (z0 - r)) < 1e-4, f"depth at principal point {depth[c, c]:.6f} m, expected {z0 - r:.6f} m"
    expected = f * r / np.sqrt(z0**2 - r**2)
    area_radius = np.sqrt((mask > 0).sum() / np.pi)
    row_radius = (mask[c] > 0).sum() / 2.0
    assert abs(area_radius - expected) < 1.0, f"silhouette radius from area {area_radius:.3f} px, expected {expected:.3f} px"
    assert abs(row_radius - expected) < 1.0, f"silhouette half-width {row_radius:.3f} px, expected {expected:.3f} px"
    assert set(np.unique(mask)) == {0, 1}, f"mask values {np.unique(mask)}"
    assert np.all(depth[mask == 0] == 0.0), "background depth must be 0"
    assert np.all(rgb[mask == 0] == 0), "background colour must be the default black"
    fg = depth[mask > 0]
    assert fg.min() >= z0 - r - 1e-4 and fg.max() <= z0 + 1e-3, f"foreground depth range {fg.min():.5f}..{fg.max():.5f}"


def test_planes_at_known_depth(device):
    """A fronto-parallel plane renders constant depth; a tilted plane n.X = c renders z = c / (n . K^-1 [u, v, 1])."""
    cam = look_at((0.0, 0.0, 0.0), (0.0, 0.0, -1.0), width=64, height=48, focal_length_px=60.0)
    # camera looks along world -Z, so camera coordinates are (x, -y, -z) of world ones
    d = 0.75
    quad = np.array([[-5, -5, -d], [5, -5, -d], [5, 5, -d], [-5, 5, -d]], np.float32)
    F = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    r = Renderer(cam, vertices=[quad], faces=[F], device=device)
    depth = r.render().numpy()[1]
    assert np.abs(depth - d).max() < 1e-5, f"fronto-parallel plane: depth error {np.abs(depth - d).max():.2e} m"
    # tilted plane in the camera frame: n_c . X_c = c
    n_c = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
    c = 0.9
    u, v = np.meshgrid(np.arange(-8.0, 9.0) * 2.0, np.arange(-8.0, 9.0) * 2.0)
    pts_c = np.stack([u.ravel(), v.ravel(), (c - n_c[0] * u.ravel() - n_c[1] * v.ravel()) / n_c[2]], axis=1)
    E = cam.world_to_camera
    pts_w = (pts_c - E[:3, 3]) @ E[:3, :3]
    grid = np.arange(17 * 17).reshape(17, 17)
    Ft = np.concatenate([np.stack([grid[:-1, :-1].ravel(), grid[1:, :-1].ravel(), grid[1:, 1:].ravel()], 1),
                         np.stack([grid[:-1, :-1].ravel(), grid[1:, 1:].ravel(), grid[:-1, 1:].ravel()], 1)])
    depth = Renderer(cam, vertices=[pts_w.astype(np.float32)], faces=[Ft], device=device).render().numpy()[1]
    jj, ii = np.mgrid[0:48, 0:64]
    rays = np.stack([ii, jj, np.ones_like(ii)], axis=-1).astype(np.float64) @ np.linalg.inv(cam.K).T
    expected = c / (rays @ n_c)
    err = np.abs(depth - expected) / expected
    assert err.max() < 1e-5, f"tilted plane: max relative depth error {err.max():.2e} at {np.unravel_index(err.argmax(), err.shape)}"


@pytest.mark.parametrize("near_first", [True, False])
def test_segmentation_nearer_mesh_wins(device, near_first):
    """Where a hand sphere is in front of a face sphere the hand's id and depth win, whatever the mesh order."""
    face = sphere(0.1, (0.0, 0.0, 0.0))
    hand = sphere(0.03, (0.05, 0.0, 0.15))
    cam = axis_camera(1.0)
    meshes = [(hand, SEGMENT_HAND), (face, SEGMENT_FACE)] if near_first else [(face, SEGMENT_FACE), (hand, SEGMENT_HAND)]
    r = Renderer(cam, vertices=[m[0][0] for m in meshes], faces=[m[0][1] for m in meshes], segment_ids=[m[1] for m in meshes],
                 device=device)
    _, depth, mask = r.render().numpy()
    uv = cam.K @ (cam.world_to_camera[:3, :3] @ np.array([0.05, 0.0, 0.15]) + cam.world_to_camera[:3, 3])
    i, j = (uv[:2] / uv[2]).round().astype(int)
    ray = np.linalg.inv(cam.K) @ np.array([i, j, 1.0])
    # exact near intersection of the ray with the hand sphere (camera frame, centre at z = 0.85)
    cc = np.array([0.05, 0.0, 0.85])
    b = ray @ cc
    z_exact = (b - np.sqrt(b * b - (ray @ ray) * (cc @ cc - 0.03**2))) / (ray @ ray)
    assert mask[j, i] == SEGMENT_HAND, f"pixel ({i}, {j}) in front of both meshes has id {mask[j, i]}"
    assert abs(depth[j, i] - z_exact) < 2e-4, f"depth {depth[j, i]:.5f} m, nearer surface at {z_exact:.5f} m"
    assert mask[112, 112 - 20] == SEGMENT_FACE and mask[0, 0] == 0, "face-only and background pixels"
    hand_pixels = mask == SEGMENT_HAND
    assert np.all(depth[hand_pixels] < 0.9), "every hand pixel is nearer than the face sphere's front"


def _sphere_shading_oracle(cam, r, light, albedo):
    """Exact per-pixel colour and mask of a sphere at the world origin."""
    H, W = cam.height, cam.width
    jj, ii = np.mgrid[0:H, 0:W]
    d_c = np.stack([ii, jj, np.ones_like(ii)], axis=-1).astype(np.float64) @ np.linalg.inv(cam.K).T
    R, t = cam.world_to_camera[:3, :3], cam.world_to_camera[:3, 3]
    d_w = d_c @ R  # R^T d
    o = -R.T @ t
    a = (d_w * d_w).sum(-1)
    b = d_w @ o
    disc = b * b - a * (o @ o - r * r)
    hit = disc > 0
    s = (-b - np.sqrt(np.where(hit, disc, 0.0))) / a
    n = (o + s[..., None] * d_w) / r
    lam = np.clip(n @ np.asarray(light.direction), 0.0, None)
    color = np.asarray(albedo) * (np.asarray(light.ambient) + lam[..., None] * np.asarray(light.color))
    return np.clip(color, 0, 1) * 255.0, hit


@pytest.mark.parametrize("smooth", [True, False])
def test_lambert_shading_of_sphere(device, smooth):
    """Pixel colours follow albedo * (ambient + light * max(0, n.l)); the brightest pixel's normal points at the light."""
    r = 0.1
    V, F = sphere(r, subdivisions=5)
    cam = axis_camera(1.0)
    light = Light(direction=(0.4, 0.3, 1.0), color=(0.7, 0.6, 0.5), ambient=(0.1, 0.15, 0.2))
    albedo = (0.9, 0.8, 0.7)
    rgb, depth, mask = Renderer(cam, vertices=[V], faces=[F], albedo=[albedo], smooth_normals=smooth,
                                device=device).render(light=light).numpy()
    expected, hit = _sphere_shading_oracle(cam, r, light, albedo)
    both = hit & (mask > 0)
    err = np.abs(rgb.astype(np.float64) - expected)[both]
    # measured: smooth 0.25 / 1.8 LSB, flat 0.58 / 3.2 LSB (facets of a 20k-triangle sphere tilt ~1 deg)
    mean_limit, max_limit = (0.5, 3.0) if smooth else (1.0, 5.0)
    assert err.mean() < mean_limit and err.max() < max_limit, \
        f"colour error mean {err.mean():.2f} LSB, max {err.max():.1f} LSB, smooth={smooth}"
    lum = rgb.astype(np.float64).sum(-1)
    jj, ii = np.nonzero(lum == lum.max())
    j, i = jj.mean(), ii.mean()
    X_c = depth[int(round(j)), int(round(i))] * (np.linalg.inv(cam.K) @ np.array([i, j, 1.0]))
    X_w = cam.world_to_camera[:3, :3].T @ (X_c - cam.world_to_camera[:3, 3])
    angle = np.degrees(np.arccos(np.clip(X_w / np.linalg.norm(X_w) @ np.asarray(light.direction), -1, 1)))
    assert angle < 3.0, f"brightest pixel's normal is {angle:.2f} deg from the light direction"


def test_vertex_albedo_barycentric(device):
    """A triangle with red, green and blue vertices shows the barycentric blend at each pixel."""
    cam = look_at((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), width=41, height=41, focal_length_px=40.0)
    V = np.array([[-0.4, -0.4, 0.0], [0.4, -0.4, 0.0], [0.0, 0.4, 0.0]], np.float32)
    albedo = np.eye(3, dtype=np.float32)
    light = Light(direction=(0.0, 0.0, 1.0), color=(1.0, 1.0, 1.0), ambient=(0.0, 0.0, 0.0))
    rgb, _, mask = Renderer(cam, vertices=[V], faces=[np.array([[0, 1, 2]])], albedo=[albedo], device=device).render(light=light).numpy()
    # barycentrics of each pixel's ray hit on the z = 0 plane
    jj, ii = np.nonzero(mask)
    E = cam.world_to_camera
    d = (np.stack([ii, jj, np.ones_like(ii)], 1) @ np.linalg.inv(cam.K).T) @ E[:3, :3]
    o = -E[:3, :3].T @ E[:3, 3]
    P = o + d * (-o[2] / d[:, 2])[:, None]
    T = np.stack([V[0, :2] - V[2, :2], V[1, :2] - V[2, :2]], axis=1)
    uv = np.linalg.solve(T, (P[:, :2] - V[2, :2]).T).T
    bary = np.stack([uv[:, 0], uv[:, 1], 1 - uv.sum(1)], 1)
    inside = (bary > 0.02).all(1)
    err = np.abs(rgb[jj, ii].astype(np.float64) - 255.0 * bary)[inside]
    assert inside.sum() > 100 and err.max() <= 1.0, f"{inside.sum()} interior pixels, max colour error {err.max():.2f} LSB"


def test_update_refits_without_reallocating(device):
    """Moving the vertices moves the depth by the same amount, and the output buffers are reused."""
    V, F = sphere(0.1)
    r = Renderer(axis_camera(1.0), vertices=[V], faces=[F], device=device)
    out0 = r.render()
    d0 = float(out0.depth.numpy()[112, 112])
    out1 = r.render([V + np.array([0.0, 0.0, 0.2], np.float32)])
    d1 = float(out1.depth.numpy()[112, 112])
    assert out1.rgb is out0.rgb and out1.depth is out0.depth, "render() must reuse its buffers"
    assert abs((d0 - d1) - 0.2) < 1e-4, f"depth moved by {d0 - d1:.6f} m, the sphere by 0.2 m"
    moved = wp.array(V - np.array([0.0, 0.0, 0.1], np.float32), dtype=wp.vec3, device=device)
    d2 = float(r.render([moved]).depth.numpy()[112, 112])
    assert abs((d2 - d0) - 0.1) < 1e-4, f"wp.array input: depth moved by {d2 - d0:.6f} m, expected 0.1 m"


def test_random_light_stays_in_cone():
    """random_light directions lie within the cone and are reproducible from the seed."""
    a = [random_light(np.random.default_rng(3), cone_deg=30.0) for _ in range(2)]
    assert a[0] == a[1], "same seed, same light"
    rng = np.random.default_rng(0)
    for _ in range(50):
        light = random_light(rng, towards=(0.0, 1.0, 0.0), cone_deg=30.0)
        angle = np.degrees(np.arccos(light.direction[1]))
        assert angle <= 30.0 + 1e-6, f"light {light.direction} is {angle:.2f} deg off the axis"


def test_look_at_convention():
    """look_at: a camera on +Z looking at the origin sees world +X on the right and world +Y up."""
    cam = look_at((0.0, 0.0, 2.0), (0.0, 0.0, 0.0), width=101, height=81, focal_length_px=100.0)
    check_camera(cam)
    E = cam.world_to_camera
    p = cam.K @ (E[:3, :3] @ np.array([[0.1, 0.2, 0.0]]).T + E[:3, 3:4])
    u, v = p[:2, 0] / p[2, 0]
    assert u > 50 and v < 40, f"world (+X, +Y) projected to ({u:.1f}, {v:.1f}); expected right of and above the centre (50, 40)"


def test_bad_input_raises(device):
    """Bad cameras, meshes, vertices and lights raise the documented errors."""
    V, F = sphere(0.1, subdivisions=1)
    cam = axis_camera(1.0)
    with pytest.raises(SceneError, match="K must be"):
        Renderer(Camera(K=np.diag([300.0, 300.0, 2.0]), world_to_camera=np.eye(4), width=8, height=8), vertices=[V], faces=[F])
    with pytest.raises(SceneError, match="rigid transform"):
        check_camera(Camera(K=cam.K, world_to_camera=np.diag([2.0, 1.0, 1.0, 1.0]), width=8, height=8))
    with pytest.raises(ShapeError, match="expected \\(3, 3\\)"):
        check_camera(Camera(K=np.eye(2), world_to_camera=np.eye(4), width=8, height=8))
    with pytest.raises(MeshError, match="face 0"):
        Renderer(cam, vertices=[V], faces=[np.array([[0, 1, len(V)]])], device=device)
    with pytest.raises(ShapeError, match="faces have shape"):
        Renderer(cam, vertices=[V], faces=[np.array([0, 1, 2])], device=device)
    bad = V.copy()
    bad[5] = np.nan
    with pytest.raises(MeshError, match="vertex 5"):
        Renderer(cam, vertices=[bad], faces=[F], device=device)
    with pytest.raises(ShapeError, match="vertices have shape"):
        Renderer(cam, vertices=[V[:, :2]], faces=[F], device=device)
    with pytest.raises(SceneError, match="segment_ids"):
        Renderer(cam, vertices=[V], faces=[F], segment_ids=[0], device=device)
    with pytest.raises(SceneError, match="one of each"):
        Renderer(cam, vertices=[V, V], faces=[F], device=device)
    r = Renderer(cam, vertices=[V], faces=[F], device=device)
    with pytest.raises(ShapeError, match="built with"):
        r.update([V[:-1]])
    with pytest.raises(SceneError, match="1 meshes"):
        r.update([V, V])
    with pytest.raises(ShapeError, match="albedo"):
        Renderer(cam, vertices=[V], faces=[F], albedo=[np.ones((2, 3))], device=device)
    with pytest.raises(SceneError, match="direction"):
        Light(direction=(0.0, 0.0, 0.0))
    with pytest.raises(SceneError, match="ambient"):
        Light(ambient=(-1.0, 0.0, 0.0))
    with pytest.raises(SceneError, match="coincide"):
        look_at((0, 0, 0), (0, 0, 0), width=8, height=8, focal_length_px=10.0)
    with pytest.raises(SceneError, match="parallel"):
        look_at((0, 1, 0), (0, 0, 0), width=8, height=8, focal_length_px=10.0)


def test_contact_sheet_png(tmp_path, device):
    """The contact sheet stacks RGB (with keypoints), mask, depth and crop rows; a visible keypoint is drawn in its colour."""
    Image = pytest.importorskip("PIL.Image")
    V, F = sphere(0.1, subdivisions=2)
    cam = axis_camera(1.0, size=48, f=60.0)
    r = Renderer(cam, vertices=[V], faces=[F], device=device)
    frames = [r.render([V + np.array([0.01 * t, 0.0, 0.0], np.float32)]).numpy() for t in range(4)]
    rgb, depth, mask = (np.stack(x) for x in zip(*frames))
    uv = np.tile(np.array([[[10.0, 10.0]]]), (4, 1, 1))
    crops = [rgb[:, :32, :32]]
    path = tmp_path / "sheet.png"
    contact_sheet(path, rgb, mask=mask, depth=depth, keypoints=[(uv, np.ones((4, 1), bool), (0, 255, 0))], crops=crops, frame_count=3)
    img = np.asarray(Image.open(path))
    assert img.shape == (4 * 48, 3 * 48, 3), f"sheet shape {img.shape}, expected 4 rows x 3 columns of 48 px"
    assert tuple(img[10, 10]) == (0, 255, 0), f"keypoint pixel {img[10, 10]}"
    assert not any(p.name.endswith(".partial.png") for p in tmp_path.iterdir()), "temporary file left behind"


@pytest.mark.parametrize("deflater", ["isal", "zlib"])
def test_png_encoder_round_trips(monkeypatch, deflater):
    """_encode_png (Up filter, one IDAT, ISA-L or zlib) decodes with PIL to exactly the pixels, including
    rows whose differences wrap around 256; bad input is refused."""
    import io

    from decafsim.data import _deflate
    from decafsim.render import _encode_png

    Image = pytest.importorskip("PIL.Image")
    if deflater == "zlib":
        monkeypatch.setattr(_deflate, "ISAL", None)
    rng = np.random.default_rng(3)
    img = rng.integers(0, 256, (37, 29, 3), dtype=np.uint8)
    img[5:9] = 0  # flat rows below random ones: differences wrap
    img[9] = 255
    back = np.asarray(Image.open(io.BytesIO(_encode_png(img))).convert("RGB"))
    assert back.shape == img.shape and np.array_equal(back, img), \
        f"{deflater}: {np.count_nonzero(back != img) if back.shape == img.shape else back.shape} pixels differ"
    with pytest.raises(ShapeError, match="uint8"):
        _encode_png(img.astype(np.float32))


@pytest.mark.parametrize("shadows", [True, False])
def test_hard_shadow_of_occluder(device, shadows):
    """A sphere between the light and a plane darkens the plane to the ambient term along the light direction only with shadows on."""
    cam = look_at((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), width=81, height=81, focal_length_px=80.0)
    plane = np.array([[-2, -2, 0], [2, -2, 0], [2, 2, 0], [-2, 2, 0]], np.float32)
    light = Light(direction=(0.5, 0.0, 1.0), color=(0.8, 0.8, 0.8), ambient=(0.1, 0.1, 0.1))
    ball = sphere(0.05, (0.1, 0.0, 0.2))  # its shadow on z = 0 is centred at x = 0.1 - 0.2 * 0.5 = 0
    r = Renderer(cam, vertices=[plane, ball[0]], faces=[np.array([[0, 1, 2], [0, 2, 3]]), ball[1]], albedo=[(1, 1, 1), (1, 1, 1)],
                 shadows=shadows, device=device)
    rgb, _, mask = r.render(light=light).numpy()
    shadow_px, lit_px = rgb[40, 40, 0], rgb[40, 10, 0]  # plane at (0, 0, 0) and at (-0.375, 0, 0)
    lit = 255 * (0.1 + 0.8 * light.direction[2])
    assert mask[40, 40] == 1 and abs(lit_px - lit) <= 1, f"lit plane pixel {lit_px}, expected {lit:.1f}"
    expected = 255 * 0.1 if shadows else lit
    assert abs(shadow_px - expected) <= 1, f"shadows={shadows}: pixel in the ball's shadow is {shadow_px}, expected {expected:.1f}"


def test_render_frames_equals_one_render_per_frame(device):
    """render_frames over 4 frame slots (one launch) is bitwise the image of render() fed each frame;
    set_albedo recolours; slots outside the renderer's frames and vertex arrays of the wrong size are refused."""
    from decafsim.render import RenderOutput

    V, F = sphere(0.1)
    W, F2 = sphere(0.03, subdivisions=2)
    cam = axis_camera(1.0, size=33, f=40.0)
    T = 4
    moves = np.array([0.02, 0.0, 0.0], np.float32) * np.arange(T)[:, None]
    head = np.stack([V + m for m in moves])
    hand = np.stack([W + np.array([0.0, 0.0, -0.12], np.float32) - m for m in moves])
    batched = Renderer(cam, vertices=[V, W], faces=[F, F2], device=device, frames=T)
    single = Renderer(cam, vertices=[V, W], faces=[F, F2], device=device)
    for albedo in (None, [(0.1, 0.8, 0.3), (0.9, 0.1, 0.1)]):
        batched.set_albedo(albedo)
        single.set_albedo(albedo)
        n = batched.update_frames([wp.array(a, dtype=wp.vec3, device=device) for a in (head, hand)])
        out = RenderOutput(wp.zeros((T, 33, 33, 3), dtype=wp.uint8, device=device), wp.zeros((T, 33, 33), dtype=wp.float32, device=device),
                           wp.zeros((T, 33, 33), dtype=wp.uint8, device=device))
        got = [a.numpy() for a in (batched.render_frames(n, out=out).rgb, out.depth, out.mask)]
        for f in range(T):
            want = single.render([head[f], hand[f]]).numpy()
            for name, g, w in zip(("rgb", "depth", "mask"), got, want):
                assert g[f].tobytes() == w.tobytes(), f"albedo {albedo}, frame {f} {name}: {int((g[f] != w).sum())} pixels differ"
            one = batched.render(frame=f).numpy()
            assert one[0].tobytes() == want[0].tobytes(), f"render(frame={f}) differs from the single renderer"
        assert (got[2][0] != got[2][-1]).any() and (got[2] == 2).any(), "the frames differ and the hand is seen"
    red = got[0][got[2] == 2].mean(axis=0)
    assert n == T and red[0] > 2 * red[1], f"set_albedo made the hand red: mean RGB {red}"
    with pytest.raises(ShapeError, match="slots"):
        batched.render_frames(2, out=out, first=3)
    with pytest.raises(ShapeError, match="update_frames"):
        batched.update_frames([wp.zeros((T + 1, len(V)), dtype=wp.vec3, device=device), wp.zeros((T + 1, len(W)), dtype=wp.vec3, device=device)])
    with pytest.raises(ShapeError, match="update_frames"):
        batched.update_frames([head, hand])


def test_render_into_given_buffers(device):
    """render(out=...) writes exactly the renderer's own image into frame slots of [T, H, W(, 3)] arrays;
    buffers of the wrong size or type are refused."""
    from decafsim.render import RenderOutput

    V, F = sphere(0.1)
    cam = axis_camera(1.0, size=33, f=40.0)
    r = Renderer(cam, vertices=[V], faces=[F], device=device)
    T = 3
    rgb, depth, mask = (wp.zeros((T, 33, 33, 3), dtype=wp.uint8, device=device), wp.zeros((T, 33, 33), dtype=wp.float32, device=device),
                        wp.zeros((T, 33, 33), dtype=wp.uint8, device=device))
    for f in range(T):
        shifted = V + np.array([0.02 * f, 0.0, 0.0], np.float32)
        r.render([shifted], out=RenderOutput(rgb[f], depth[f], mask[f]))
        own = r.render([shifted]).numpy()
        for name, got, want in zip(("rgb", "depth", "mask"), (rgb.numpy()[f], depth.numpy()[f], mask.numpy()[f]), own):
            assert got.tobytes() == want.tobytes(), f"frame {f} {name}: {int((got != want).sum())} pixels differ"
    assert (mask.numpy()[0] != mask.numpy()[2]).any(), "the frames show the sphere at different places"
    with pytest.raises(ShapeError, match="out buffers"):
        r.render(out=RenderOutput(rgb[0], depth[0], mask[0]), camera=axis_camera(1.0, size=32, f=40.0))


def test_refit_streams_setting_from_the_environment(monkeypatch):
    """DECAFSIM_REFIT_STREAMS: a whole number >= 1 (default 4); anything else is refused with its name."""
    from decafsim import render

    monkeypatch.delenv("DECAFSIM_REFIT_STREAMS", raising=False)
    assert render._env_count("DECAFSIM_REFIT_STREAMS", 4) == 4
    monkeypatch.setenv("DECAFSIM_REFIT_STREAMS", "2")
    assert render._env_count("DECAFSIM_REFIT_STREAMS", 4) == 2
    for bad in ("0", "-1", "two", ""):
        monkeypatch.setenv("DECAFSIM_REFIT_STREAMS", bad)
        with pytest.raises(SceneError, match="DECAFSIM_REFIT_STREAMS"):
            render._env_count("DECAFSIM_REFIT_STREAMS", 4)
