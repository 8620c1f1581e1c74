"""Per-frame labels: projection, visibility, boxes, crops and contact labels against numpy oracles."""

import numpy as np
import pytest

from decafsim.assets.head_model import axis_angle_to_matrix
from decafsim.data.dataset.format import schema_problems
from decafsim.errors import SceneError, ShapeError
from decafsim.data.labels import (
    FrameLabeller,
    bounding_box,
    canonical_displacement,
    crop_camera,
    crop_image,
    from_crop,
    in_image,
    mesh_signed_distance,
    project,
    square_crop_box,
    to_crop,
    visibility,
)
from decafsim.sim.recording import Camera
from decafsim.render import Renderer, look_at

trimesh = pytest.importorskip("trimesh")


def sphere(radius, center=(0.0, 0.0, 0.0), subdivisions=4):
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return (np.asarray(s.vertices) + center).astype(np.float32), np.asarray(s.faces, np.int32)


def random_camera(rng, width=160, height=120):
    eye = rng.normal(size=3)
    eye = 0.8 * eye / np.linalg.norm(eye)
    cam = look_at(eye, rng.normal(scale=0.02, size=3), width=width, height=height, focal_length_px=rng.uniform(100, 200))
    cam.K[0, 1] = 0.5  # a little skew so K is used as a full matrix
    cam.K[1, 1] *= 1.1
    return cam


def test_project_matches_numpy_pinhole():
    """project() equals K [R | t] X / z for random cameras and points, and returns camera depth."""
    rng = np.random.default_rng(1)
    for _ in range(5):
        cam = random_camera(rng)
        X = rng.normal(scale=0.1, size=(50, 3))
        P = cam.K @ cam.world_to_camera[:3] @ np.concatenate([X, np.ones((50, 1))], axis=1).T
        uv, z = project(X, cam)
        np.testing.assert_allclose(uv, (P[:2] / P[2]).T, rtol=0, atol=1e-9, err_msg="pixel coordinates")
        np.testing.assert_allclose(z, P[2], rtol=0, atol=1e-12, err_msg="depth")
    uv, z = project(np.zeros((2, 4, 3)), cam)
    assert uv.shape == (2, 4, 2) and z.shape == (2, 4), f"batched shapes {uv.shape}, {z.shape}"


def test_points_behind_camera_and_outside_image():
    """Points behind the camera have NaN pixels and are not in the image; the image spans -0.5 .. W - 0.5."""
    cam = look_at((0, 0, 1.0), (0, 0, 0), width=10, height=8, focal_length_px=10.0)
    uv, z = project(np.array([[0.0, 0.0, 2.0]]), cam)
    assert z[0] < 0 and np.isnan(uv).all() and not in_image(uv, z, width=10, height=8)[0], f"behind: uv {uv}, z {z}"
    uv = np.array([[-0.5, 0.0], [-0.51, 0.0], [9.49, 7.49], [9.5, 0.0], [0.0, 7.5]])
    assert in_image(uv, np.ones(5), width=10, height=8).tolist() == [True, False, True, False, False]


def test_visibility_occlusion_and_image_bounds(device):
    """A point behind a sphere is not visible, one on its front is, one outside the image is not."""
    V, F = sphere(0.1)
    cam = look_at((0, 0, 1.0), (0, 0, 0), width=101, height=101, focal_length_px=150.0)
    depth = Renderer(cam, vertices=[V], faces=[F], device=device).render().numpy()[1]
    pts = np.array([[0.0, 0.0, 0.1], [0.0, 0.0, -0.1], [0.0, 0.0, 0.095], [0.0, 0.0, 0.07], [1.0, 0.0, 0.0], [0.0, 0.15, 0.2]])
    uv, z = project(pts, cam)
    vis = visibility(uv, z, depth, tolerance=0.01)
    assert vis.tolist() == [True, False, True, False, False, True], \
        f"visibility {vis.tolist()} for front, back, 5 mm below, 30 mm below, outside image, beside the sphere"


def test_bounding_box_contains_projected_points():
    """The box holds every in-image projected vertex, is tight when all are inside, clipped otherwise, -1s when none is in view."""
    rng = np.random.default_rng(2)
    cam = random_camera(rng)
    V, _ = sphere(0.05, (0.01, 0.0, 0.0), subdivisions=2)
    uv, z = project(V, cam)
    box = bounding_box(uv, z, width=cam.width, height=cam.height)
    assert np.all(uv[:, 0] >= box[0] - 1e-4) and np.all(uv[:, 0] <= box[2] + 1e-4), f"box {box}, u {uv[:, 0].min()}..{uv[:, 0].max()}"
    assert np.all(uv[:, 1] >= box[1] - 1e-4) and np.all(uv[:, 1] <= box[3] + 1e-4), f"box {box}, v {uv[:, 1].min()}..{uv[:, 1].max()}"
    np.testing.assert_allclose(box, [*uv.min(0), *uv.max(0)], atol=1e-4, err_msg="tight box")
    clipped = bounding_box(np.array([[-20.0, 5.0], [50.0, 500.0]]), np.ones(2), width=100, height=80)
    assert clipped.tolist() == [0.0, 5.0, 50.0, 79.0], f"clipped box {clipped.tolist()}"
    across = bounding_box(np.array([[-20.0, 5.0], [500.0, 7.0]]), np.ones(2), width=100, height=80)
    assert across.tolist() == [0.0, 5.0, 99.0, 7.0], f"no vertex inside but the mesh spans the image: {across.tolist()}"
    none = bounding_box(np.array([[-20.0, 5.0], [-5.0, 50.0]]), np.ones(2), width=100, height=80)
    assert none.tolist() == [-1, -1, -1, -1], f"no point in the image: {none.tolist()}"


def test_square_crop_box():
    """The crop box is square, centred on the box, with side (1 + 2 margin) times its longer side."""
    crop = square_crop_box(np.array([10.0, 20.0, 50.0, 40.0]), margin=0.25)
    np.testing.assert_allclose(crop, [0.0, 0.0, 60.0, 60.0], atol=1e-5, err_msg="crop of a 40x20 box with margin 0.25")
    assert square_crop_box(np.full(4, -1.0)).tolist() == [-1, -1, -1, -1]
    assert (square_crop_box(np.array([5.0, 5.0, 5.0, 5.0]), min_side=8.0)[2:] - [1.0, 1.0]).tolist() == [8.0, 8.0]


def test_crop_maps_points_back_exactly():
    """to_crop / from_crop invert each other, crop_camera projects to the same crop pixels, and the bilinear crop samples there."""
    rng = np.random.default_rng(4)
    cam = random_camera(rng)
    box = np.array([30.3, 12.7, 101.1, 83.5])
    X = rng.normal(scale=0.05, size=(20, 3))
    uv, _ = project(X, cam)
    c = to_crop(uv, box, size=224)
    np.testing.assert_allclose(from_crop(c, box, size=224), uv, atol=1e-9, err_msg="round trip")
    uv_c, _ = project(X, crop_camera(cam, box, size=224))
    np.testing.assert_allclose(uv_c, c, atol=1e-8, err_msg="crop camera vs to_crop")
    # image whose value is its own coordinate: the bilinear crop returns the coordinate it maps back to
    H, W = 120, 160
    jj, ii = np.mgrid[0:H, 0:W].astype(np.float32)
    coords = np.stack([ii, jj], axis=-1)
    crop = crop_image(coords, box, size=64)
    rc = np.stack(np.meshgrid(np.arange(64), np.arange(64)), axis=-1)  # (col, row) per crop pixel
    np.testing.assert_allclose(crop, from_crop(rc, box, size=64), atol=1e-3, err_msg="bilinear crop samples from_crop(c, r)")
    # corners: crop edges are the box edges
    np.testing.assert_allclose(from_crop(np.array([[-0.5, -0.5], [63.5, 63.5]]), box, size=64), [box[:2], box[2:]], atol=1e-9)
    labels = (ii.astype(np.int32) % 7).astype(np.uint8)
    nearest = crop_image(labels, box, size=64, interpolation="nearest")
    src = np.floor(from_crop(rc, box, size=64) + 0.5).astype(int)
    assert np.array_equal(nearest, labels[src[..., 1], src[..., 0]]), "nearest crop picks the rounded source pixel"
    outside = crop_image(np.ones((10, 10), np.uint8), np.array([5.0, 5.0, 25.0, 25.0]), size=20, fill=0)
    assert outside[:4, :4].min() == 1 and outside[4:, 4:].max() == 0, "pixels outside the image get the fill value"


def test_rendered_crop_matches_resampled_crop(device):
    """Rendering through crop_camera shows the same mask as cropping a rendered high-resolution image."""
    V, F = sphere(0.1)
    cam = look_at((0, 0, 1.0), (0, 0, 0), width=400, height=400, focal_length_px=600.0)
    r = Renderer(cam, vertices=[V], faces=[F], device=device)
    mask_full = r.render().numpy()[2]
    box = np.array([150.0, 120.0, 250.0, 220.0])
    mask_crop = r.render(camera=crop_camera(cam, box, size=50)).numpy()[2]
    resampled = crop_image(mask_full, box, size=50, interpolation="nearest")
    agree = (mask_crop == resampled).mean()
    assert agree > 0.98, f"rendered and resampled crops agree on {agree:.3%} of the pixels"


def test_mesh_signed_distance_sphere(device):
    """Signed distance to a sphere mesh is |p| - r (negative inside), +inf beyond the search radius."""
    r = 0.1
    V, F = sphere(r, subdivisions=5)
    rng = np.random.default_rng(5)
    dirs = rng.normal(size=(40, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    radii = rng.uniform(0.06, 0.14, size=40)
    d = mesh_signed_distance(dirs * radii[:, None], V, F, search_radius=0.05, device=device)
    err = np.abs(d - (radii - r))
    assert err.max() < 1e-4, f"max signed distance error {err.max():.2e} m"
    far = mesh_signed_distance(np.array([[0.0, 0.0, 0.3], [0.0, 0.0, 0.0]]), V, F, search_radius=0.05, device=device)
    assert np.isinf(far).all() and far[0] > 0, f"beyond the search radius: {far}"


def test_canonical_displacement_undoes_head_rotation():
    """R^T (deformed - rest) recovers a displacement defined in the canonical frame, whatever the pose."""
    rng = np.random.default_rng(6)
    rest_c = rng.normal(size=(30, 3))
    disp_c = rng.normal(scale=0.003, size=(30, 3))
    rot = np.array([0.3, -0.5, 0.2])
    R = axis_angle_to_matrix(rot)
    t = np.array([0.1, 0.2, -0.3])
    out = canonical_displacement((rest_c + disp_c) @ R.T + t, rest_c @ R.T + t, rot)
    np.testing.assert_allclose(out, disp_c, atol=1e-6, err_msg="canonical displacement")
    np.testing.assert_allclose(canonical_displacement((rest_c + disp_c) @ R.T, rest_c @ R.T, R), disp_c, atol=1e-6)


def _scene(device, gap=0.002, **kwargs):
    head_V, head_F = sphere(0.1)
    hand_c = np.array([0.0, 0.0, 0.1 + 0.02 + gap])  # hand sphere 2 cm radius, `gap` in front of the head
    hand_V, hand_F = sphere(0.02, hand_c, subdivisions=3)
    cam = look_at((0.15, 0.05, 0.6), (0, 0, 0.05), width=96, height=80, focal_length_px=120.0)
    lab = FrameLabeller(cam, head_vertices=head_V, head_faces=head_F, hand_vertices=hand_V, hand_faces=hand_F,
                        face_landmark_indices=np.arange(68), crop_size=32, hand_tolerance=0.01, device=device, **kwargs)
    return lab, head_V, hand_V, hand_c


@pytest.mark.parametrize("crop_mode", ["render", "resample"])
def test_frame_labeller_contacts_and_schema(device, crop_mode):
    """Contact labels follow the 5 mm rule on both surfaces; every output matches the dataset schema."""
    lab, head_V, hand_V, hand_c = _scene(device, crop_mode=crop_mode)
    hand_joints = hand_c + np.zeros((21, 3))
    labels, images = lab.label(head_vertices=head_V, head_rest=head_V, hand_vertices=hand_V, hand_joints=hand_joints,
                               head_rotation=np.zeros(3), params={"head_shape": np.zeros(4), "hand_pose": np.ones(6)})
    d_head = np.linalg.norm(head_V - hand_c, axis=1) - 0.02
    d_hand = np.linalg.norm(hand_V, axis=1) - 0.1
    for name, dist, exact in (("head", labels["head_signed_distance"], d_head), ("hand", labels["hand_signed_distance"], d_hand)):
        near = exact < 0.045
        err = np.abs(dist[near] - exact[near])
        assert err.max() < 2e-4, f"{name} signed distance error {err.max():.2e} m"
        clear = np.abs(exact - 0.005) > 2e-4
        expected = exact <= 0.005
        got = labels[f"{name}_contact"]
        assert np.array_equal(got[clear], expected[clear]), \
            f"{name}: {int((got[clear] != expected[clear]).sum())} contact labels disagree with distance <= 5 mm"
        assert expected.sum() > 3, f"{name}: only {expected.sum()} vertices in contact; the scene is wrong"
    assert np.allclose(labels["head_displacement"], 0.0), "undeformed head has zero displacement"
    assert labels["hand_keypoints_visible"].sum() == 0, "hand joints at the centre of the hand sphere are occluded by 2 cm of it"
    assert images["face_crop"].shape == (32, 32, 3) and images["face_crop"].any(), "face crop rendered"
    if crop_mode == "resample":  # the device kernel's crops are the host crop_image of the rendered frame
        for part in ("face", "hand"):
            want = crop_image(images["rgb"], labels[f"{part}_crop_box"], size=32)
            diff = np.abs(images[f"{part}_crop"].astype(int) - want.astype(int))
            assert diff.max() <= (0 if device == "cpu" else 1), f"{part} crop differs from crop_image by up to {diff.max()}"
    assert labels["head_param_shape"].shape == (4,) and labels["hand_param_pose"].dtype == np.float32
    stacked = {k: v[None] for k, v in labels.items()}
    stacked.update(lab.static_labels())
    problems = schema_problems(stacked, {k: v[None] for k, v in images.items()})
    assert problems == [], f"labeller output does not match the schema: {problems}"


def test_frame_labeller_moves_with_vertices(device):
    """Refit per frame: moving the hand away clears the contacts; pushing the head in gives a displacement."""
    lab, head_V, hand_V, hand_c = _scene(device)
    away = np.array([0.0, 0.0, 0.05], np.float32)
    pushed = head_V.copy()
    pushed[head_V[:, 2] > 0.099] -= np.array([0.0, 0.0, 0.004], np.float32)
    labels, _ = lab.label(head_vertices=pushed, head_rest=head_V, hand_vertices=hand_V + away, hand_joints=np.zeros((21, 3)),
                          head_rotation=np.zeros(3))
    assert not labels["head_contact"].any() and not labels["hand_contact"].any(), "hand 5 cm away still labelled in contact"
    moved = np.abs(labels["head_displacement"][:, 2] + 0.004) < 1e-6
    assert moved.sum() == (head_V[:, 2] > 0.099).sum(), "displacement of the pushed vertices is -4 mm along z"


def test_labels_bad_input():
    """Documented errors of the label functions."""
    with pytest.raises(SceneError, match="interpolation"):
        crop_image(np.zeros((4, 4)), np.array([0.0, 0.0, 2.0, 2.0]), size=2, interpolation="cubic")
    with pytest.raises(ShapeError, match="x2 > x1"):
        to_crop(np.zeros(2), np.array([5.0, 0.0, 1.0, 4.0]))
    with pytest.raises(ShapeError, match="expected \\[..., 3\\]"):
        project(np.zeros((3, 2)), Camera(np.eye(3), np.eye(4), 4, 4))
    with pytest.raises(ShapeError, match="expected \\[4\\]"):
        square_crop_box(np.zeros(3))


def test_frame_labeller_bad_input(device):
    """FrameLabeller rejects a bad crop mode, landmark indices and parameter names, and a missing landmark source."""
    with pytest.raises(SceneError, match="crop_mode"):
        _scene(device, crop_mode="zoom")
    head_V, head_F = sphere(0.1, subdivisions=1)
    cam = look_at((0, 0, 1.0), (0, 0, 0), width=16, height=16, focal_length_px=20.0)
    with pytest.raises(ShapeError, match="face_landmark_indices"):
        FrameLabeller(cam, head_vertices=head_V, head_faces=head_F, hand_vertices=head_V + 1, hand_faces=head_F,
                      face_landmark_indices=[0, len(head_V)], device=device)
    lab = FrameLabeller(cam, head_vertices=head_V, head_faces=head_F, hand_vertices=head_V + 1, hand_faces=head_F, device=device)
    kwargs = dict(head_vertices=head_V, head_rest=head_V, hand_vertices=head_V + 1, hand_joints=np.zeros((21, 3)), head_rotation=np.zeros(3))
    with pytest.raises(SceneError, match="face_landmarks"):
        lab.label(**kwargs)
    with pytest.raises(SceneError, match="must start with"):
        lab.label(face_landmarks=np.zeros((68, 3)), params={"jaw": np.zeros(3)}, **kwargs)


def _crop_bilinear_oracle(img, box, size):
    """Oracle: crop_image's bilinear path before the row-shared rewrite (four float32 gathers per pixel)."""
    H, W = img.shape[:2]
    grid = from_crop(np.stack([np.arange(size), np.arange(size)], axis=1), box, size=size)
    u, v = grid[:, 0], grid[:, 1]
    i0, j0 = np.floor(u).astype(np.intp), np.floor(v).astype(np.intp)
    fu, fv = (u - i0).astype(np.float32)[None, :], (v - j0).astype(np.float32)[:, None]
    if img.ndim == 3:
        fu, fv = fu[..., None], fv[..., None]
    ic0, ic1 = np.clip(i0, 0, W - 1), np.clip(i0 + 1, 0, W - 1)
    rows0, rows1 = img[np.clip(j0, 0, H - 1)], img[np.clip(j0 + 1, 0, H - 1)]
    a, b = rows0[:, ic0].astype(np.float32), rows0[:, ic1].astype(np.float32)
    c, d = rows1[:, ic0].astype(np.float32), rows1[:, ic1].astype(np.float32)
    top = a + (b - a) * fu
    out = top + ((c + (d - c) * fu) - top) * fv
    if np.issubdtype(img.dtype, np.integer):
        info = np.iinfo(img.dtype)
        out = np.clip(out + 0.5 if info.min == 0 else np.floor(out + 0.5), info.min, info.max)
    out = out.astype(img.dtype)
    out[~(((v >= -0.5) & (v < H - 0.5))[:, None] & ((u >= -0.5) & (u < W - 0.5))[None, :])] = 0
    return out


def test_bilinear_crop_is_bitwise_the_per_pixel_oracle():
    """The row-shared bilinear crop equals the per-pixel oracle bit for bit: zoom in and out, boxes past the
    image edges, uint8 / int16 / float32, with and without channels."""
    rng = np.random.default_rng(11)
    for trial in range(60):
        H, W = (int(x) for x in rng.integers(8, 120, 2))
        dtype = (np.uint8, np.int16, np.float32)[trial % 3]
        shape = (H, W) if trial % 2 else (H, W, 3)
        img = rng.uniform(-300.0 if dtype == np.int16 else 0.0, 255.0, shape).astype(dtype)
        x1, y1 = rng.uniform(-40.0, 100.0, 2)
        side = rng.uniform(2.0, 250.0)
        box = np.array([x1, y1, x1 + side, y1 + side], np.float32)
        size = int(rng.integers(8, 130))
        got, want = crop_image(img, box, size=size), _crop_bilinear_oracle(img, box, size)
        assert got.dtype == want.dtype and got.shape == want.shape, f"trial {trial}: {got.dtype}{got.shape} vs {want.dtype}{want.shape}"
        diff = np.abs(got.astype(np.float64) - want).max()
        assert got.tobytes() == want.tobytes(), f"trial {trial} ({dtype.__name__}, {shape}, box {box}, size {size}): max diff {diff}"
        into = np.full(want.shape, 7, want.dtype)
        assert crop_image(img, box, size=size, out=into) is into and into.tobytes() == want.tobytes(), \
            f"trial {trial}: the out path differs from the oracle by {np.abs(into.astype(np.float64) - want).max()}"
    with pytest.raises(ShapeError, match="out is"):
        crop_image(np.zeros((8, 8, 3), np.uint8), np.array([0.0, 0.0, 4.0, 4.0]), size=4, out=np.zeros((4, 4, 3), np.float32))


def _box_oracle(uv, z, W, H):
    """Oracle: bounding_box before the batched rewrite (one frame, boolean selection, python branches)."""
    front = z > 0
    if not front.any():
        return np.full(4, -1.0, np.float32)
    p = uv[front]
    if np.any(p.max(axis=0) < 0.0) or np.any(p.min(axis=0) > [W - 1, H - 1]):
        return np.full(4, -1.0, np.float32)
    lo, hi = np.clip(p.min(axis=0), 0.0, [W - 1, H - 1]), np.clip(p.max(axis=0), 0.0, [W - 1, H - 1])
    return np.array([lo[0], lo[1], hi[0], hi[1]], np.float32)


def _square_oracle(b, margin):
    b = np.asarray(b, np.float64)
    if np.all(b == -1):
        return np.full(4, -1.0, np.float32)
    c = 0.5 * (b[:2] + b[2:])
    side = max(float(max(b[2] - b[0], b[3] - b[1])) * (1.0 + 2.0 * margin), 8.0)
    return np.array([c[0] - side / 2, c[1] - side / 2, c[0] + side / 2, c[1] + side / 2], np.float32)


def _visibility_oracle(uv, z, depth, tol):
    H, W = depth.shape
    ok = in_image(uv, z, width=W, height=H)
    out = np.zeros(ok.shape, bool)
    for k in np.flatnonzero(ok):
        i = min(max(int(np.floor(uv[k, 0] + 0.5)), 0), W - 1)
        j = min(max(int(np.floor(uv[k, 1] + 0.5)), 0), H - 1)
        out[k] = depth[j, i] <= 0 or z[k] <= depth[j, i] + np.float32(tol)
    return out


def test_batched_boxes_and_visibility_equal_the_per_frame_oracles():
    """bounding_box, square_crop_box and visibility (one frame through the batched helpers) equal the old
    per-frame code bit for bit: points behind the camera, boxes off the image, occluded and background keypoints."""
    from decafsim.data.labels import _boxes, _square_boxes, _visible

    rng = np.random.default_rng(12)
    W, H, T = 60, 40, 40
    uv = rng.uniform(-30.0, 90.0, (T, 50, 2)) + rng.uniform(-60.0, 60.0, (T, 1, 2))
    z = rng.uniform(-0.2, 1.0, (T, 50))
    z[0] = -1.0  # all behind the camera
    uv[1] += 500.0  # entirely right of / below the image
    depth = np.where(rng.uniform(size=(T, H, W)) < 0.3, 0.0, rng.uniform(0.1, 1.0, (T, H, W))).astype(np.float32)
    boxes = _boxes(uv, z, width=W, height=H)
    squares = _square_boxes(boxes, margin=0.2, min_side=8.0)
    vis = _visible(uv, z, depth, tolerance=0.05)
    for f in range(T):
        want = _box_oracle(uv[f], z[f], W, H)
        assert boxes[f].tobytes() == want.tobytes() == bounding_box(uv[f], z[f], width=W, height=H).tobytes(), \
            f"frame {f}: box {boxes[f]} vs oracle {want}"
        sq = _square_oracle(want, 0.2)
        assert squares[f].tobytes() == sq.tobytes() == square_crop_box(want).tobytes(), f"frame {f}: {squares[f]} vs {sq}"
        v = _visibility_oracle(uv[f], z[f], depth[f], 0.05)
        assert np.array_equal(vis[f], v) and np.array_equal(visibility(uv[f], z[f], depth[f], tolerance=0.05), v), \
            f"frame {f}: {int((vis[f] != v).sum())} visibility flags differ"
    assert boxes[0].tolist() == [-1] * 4 and boxes[1].tolist() == [-1] * 4 and (boxes[2:] != -1).any()


@pytest.mark.parametrize("crop_mode", ["render", "resample"])
def test_label_frames_equals_label_per_frame(device, crop_mode):
    """label_frames over T frames gives, per frame, exactly the arrays of label() on that frame alone."""
    lab, head_V, hand_V, hand_c = _scene(device, crop_mode=crop_mode)
    rng = np.random.default_rng(13)
    T = 4
    shift = np.array([0.0, 0.0, 1.0]) * np.linspace(-0.004, 0.03, T)[:, None]
    hv = (head_V[None] + rng.normal(scale=1e-3, size=(T,) + head_V.shape)).astype(np.float64)
    kv = (hand_V[None] + shift[:, None]).astype(np.float32)
    kj = hand_c + shift[:, None] + rng.normal(scale=0.01, size=(T, 21, 3))
    rot = rng.normal(scale=0.3, size=(T, 3))
    params = {"head_shape": np.tile(np.arange(4.0), (T, 1)), "hand_pose": rng.normal(size=(T, 6))}
    labels, images = lab.label_frames(head_vertices=hv, head_rest=np.repeat(head_V[None], T, 0), hand_vertices=kv,
                                      hand_joints=kj, head_rotation=rot, params=params)
    for f in range(T):
        one_l, one_i = lab.label(head_vertices=hv[f], head_rest=head_V, hand_vertices=kv[f], hand_joints=kj[f],
                                 head_rotation=rot[f], params={k: v[f] for k, v in params.items()})
        assert list(one_l) == list(labels) and list(one_i) == list(images), "same keys in the same order"
        for group, one in ((labels, one_l), (images, one_i)):
            for k, v in one.items():
                assert group[k][f].dtype == v.dtype and group[k][f].tobytes() == v.tobytes(), \
                    f"frame {f} {k}: max diff {np.abs(group[k][f].astype(np.float64) - v).max()}"
    assert labels["head_contact"][0].any() and not labels["head_contact"][-1].any(), "the hand leaves contact over the frames"
    with pytest.raises(ShapeError, match="hand_vertices"):
        lab.label_frames(head_vertices=hv, head_rest=hv, hand_vertices=kv[:2], hand_joints=kj, head_rotation=rot)


@pytest.mark.parametrize("crop_mode", ["render", "resample"])
def test_frames_per_launch_change_no_label(device, crop_mode):
    """A labeller with 3 frame slots (5 frames: launches of 3 + 2) gives bitwise the labels and images of
    one with 1 slot (a launch per frame), and the same again after labelling another episode with other
    albedo in between (the BVHs are refit from the same topology, whatever came before)."""
    rng = np.random.default_rng(5)
    T = 5
    runs = []
    for slots in (1, 3):
        lab, head_V, hand_V, hand_c = _scene(device, crop_mode=crop_mode, frames=slots)
        shift = np.array([0.0, 0.0, 1.0]) * np.linspace(-0.004, 0.03, T)[:, None]
        kw = dict(head_vertices=(head_V[None] + rng.normal(scale=1e-3, size=(T,) + head_V.shape)),
                  head_rest=np.repeat(head_V[None], T, 0), hand_vertices=(hand_V[None] + shift[:, None]),
                  hand_joints=hand_c + shift[:, None] + np.zeros((T, 21, 3)), head_rotation=np.zeros((T, 3)))
        first = lab.label_frames(**kw)
        lab.set_albedo((0.2, 0.9, 0.1), (0.5, 0.5, 0.5))
        lab.label_frames(**{**kw, "hand_vertices": kw["hand_vertices"][:, ::-1] * 1.1})  # another "episode"
        lab.set_albedo(None, None)
        runs.append((first, lab.label_frames(**kw)))
        rng = np.random.default_rng(5)
    (one, one_again), (three, three_again) = runs
    assert one[0]["head_contact"].any() and not one[0]["head_contact"][-1].any(), "contact comes and goes"
    for name, (labels, images) in (("3 slots", three), ("3 slots, second time", three_again), ("1 slot, second time", one_again)):
        for group, ref in ((labels, one[0]), (images, one[1])):
            assert list(group) == list(ref), f"{name}: keys differ"
            for k, v in ref.items():
                assert group[k].dtype == v.dtype and group[k].tobytes() == v.tobytes(), \
                    f"{name} {k}: {int((group[k] != v).sum())} values differ, max {np.abs(group[k].astype(np.float64) - v).max()}"


def test_label_frames_images_equal_a_renderer_fed_each_frame(device):
    """label_frames uploads all frames once and copies each into the meshes on the device; its images and
    signed distances equal a second renderer fed each frame's numpy vertices (and mesh_signed_distance)
    bit for bit. Non-finite vertices raise the renderer's MeshError naming the vertex."""
    from decafsim.errors import MeshError
    from decafsim.render import SEGMENT_FACE, SEGMENT_HAND

    lab, head_V, hand_V, hand_c = _scene(device)
    head_F, hand_F = (m.indices.numpy().reshape(-1, 3) for m in lab.renderer.meshes)
    T = 3
    shift = np.array([0.0, 0.0, 0.01], np.float32) * np.arange(T)[:, None]
    kwargs = dict(head_vertices=np.repeat(head_V[None], T, 0), head_rest=np.repeat(head_V[None], T, 0),
                  hand_vertices=hand_V[None] + shift[:, None], hand_joints=hand_c + np.zeros((T, 21, 3)) + shift[:, None],
                  head_rotation=np.zeros((T, 3)))
    labels, images = lab.label_frames(**kwargs)
    other = Renderer(lab.camera, vertices=[head_V, hand_V], faces=[head_F, hand_F], segment_ids=[SEGMENT_FACE, SEGMENT_HAND],
                     device=device)
    for f in range(T):
        for name, want in zip(("rgb", "depth", "mask"), other.render([head_V, kwargs["hand_vertices"][f]]).numpy()):
            got = images[name][f]
            assert got.tobytes() == want.tobytes(), f"frame {f} {name}: {int((got != want).sum())} pixels differ"
        d = mesh_signed_distance(head_V, kwargs["hand_vertices"][f], hand_F, device=device)
        assert labels["head_signed_distance"][f].tobytes() == d.tobytes(), f"frame {f}: head signed distances differ"
    assert (images["mask"][0] != images["mask"][-1]).any(), "the hand moves between the frames"
    kwargs["hand_vertices"] = kwargs["hand_vertices"].copy()
    kwargs["hand_vertices"][2, 5, 1] = np.nan
    with pytest.raises(MeshError, match="mesh 1 vertex 5"):
        lab.label_frames(**kwargs)


def test_device_crop_kernel_equals_crop_image():
    """The labeller's crops come from the device kernel (kernels/image_crop.py): on CPU it equals the
    host crop_image bitwise for boxes inside, across the border, fully outside and invalid."""
    import warp as wp

    from decafsim.kernels.image_crop import crop_bilinear_rgb

    rng = np.random.default_rng(3)
    T, H, W, S = 5, 60, 80, 32
    img = rng.integers(0, 256, (T, H, W, 3), dtype=np.uint8)
    boxes = np.array([[10.3, 5.7, 50.1, 45.5], [-20.0, -10.0, 30.0, 40.0], [-1.0] * 4, [60.2, 40.0, 100.0, 80.0],
                      [90.0, 70.0, 120.0, 100.0]], np.float32)
    out = wp.empty((T, S, S, 3), dtype=wp.uint8, device="cpu")
    wp.launch(crop_bilinear_rgb, dim=(T, S, S), inputs=[wp.array(img, device="cpu"), wp.array(boxes.astype(np.float64)), S],
              outputs=[out], device="cpu")
    got = out.numpy()
    for t in range(T):
        want = crop_image(img[t], boxes[t], size=S)
        diff = np.abs(got[t].astype(int) - want.astype(int))
        assert diff.max() == 0, f"box {boxes[t].tolist()}: {int((diff > 0).sum())} pixels differ, by up to {diff.max()}"
    assert got[2].max() == 0 and got[4].max() == 0, "an invalid box and a box outside the image give black crops"
    assert got[0].std() > 10, "the crop inside the image should show the image"
