"""The embedded hand: Warp FK / LBS vs NumPy, mesh quality, shape, mirroring, SDF, gradients, aiming."""

import numpy as np
import pytest
import warp as wp

from decafsim.assets import hand_build
from decafsim.assets.hand import (HandModel, align_fingertip, default_hand, fist_pose, mirror_pose, open_pose,
                                  pointing_pose)
from decafsim.errors import ShapeError
from decafsim.assets.hand_kinematics import HandKinematics
from decafsim.kernels.capsule_sdf import eval_hand_sdf


@pytest.fixture(scope="module")
def hand():
    return default_hand()


def _random_params(rng, B):
    return (rng.normal(0, 0.4, (B, 45)), rng.normal(0, 1.0, (B, 10)), rng.normal(0, 0.6, (B, 3)),
            rng.normal(0, 0.1, (B, 3)))


def _sdf(pose, points, device, smooth):
    a = wp.array(pose.capsule_a, dtype=wp.vec3, device=device)
    b = wp.array(pose.capsule_b, dtype=wp.vec3, device=device)
    r = wp.array(pose.capsule_radius, dtype=wp.vec2, device=device)
    p = wp.array(np.asarray(points, np.float32), dtype=wp.vec3, device=device)
    phi = wp.zeros(len(points), dtype=float, device=device)
    g = wp.zeros(len(points), dtype=wp.vec3, device=device)
    wp.launch(eval_hand_sdf, len(points), inputs=[a, b, r, 0, len(pose.capsule_a), smooth, p], outputs=[phi, g],
              device=device)
    return phi.numpy(), g.numpy()


def test_kernels_match_numpy_on_random_poses(hand, device):
    """FK, LBS, keypoint and capsule kernels equal the NumPy model on random poses, shapes and placements."""
    rng = np.random.default_rng(1)
    B = 3
    pose, shape, rot, trans = _random_params(rng, B)
    hk = HandKinematics(hand, batch_size=B, device=device)
    hk.set_parameters(pose, shape, rot, trans)
    hk.update()
    for b in range(B):
        ref = hand.forward64(pose[b], shape[b], rot[b], trans[b])
        got = hk.numpy(b)
        for name, r, g in zip(("vertices", "joints", "capsule_a", "capsule_b", "capsule_radius"), ref,
                              (got.vertices, got.joints, got.capsule_a, got.capsule_b, got.capsule_radius)):
            err = np.abs(r - g).max()
            assert err < 1e-5, f"hand {b}: {name} kernel vs numpy max error {err:.3g} m"


def test_numpy_fk_is_rigid_per_bone(hand):
    """Bending the index MCP moves only the index chain, rigidly about the MCP; global motion is rigid."""
    pose = np.zeros(45)
    pose[0:3] = [0.1, -0.2, 0.9]
    rest, bent = hand.forward(), hand.forward(pose)
    moved = np.flatnonzero(np.linalg.norm(bent.joints - rest.joints, axis=1) > 1e-7)
    assert moved.tolist() == [6, 7, 8], f"keypoints moved by an index MCP bend: {moved.tolist()}"
    for k in (6, 7, 8):
        d0 = np.linalg.norm(rest.joints[k] - rest.joints[5])
        d1 = np.linalg.norm(bent.joints[k] - bent.joints[5])
        assert abs(d0 - d1) < 1e-6, f"keypoint {k}: distance to the MCP {d0:.6f} -> {d1:.6f} m"
    placed = hand.forward(pose, rotation=[0.3, 1.0, -0.5], translation=[0.1, -0.2, 0.3])
    D0 = np.linalg.norm(bent.vertices[:, None] - bent.vertices[None], axis=2)
    D1 = np.linalg.norm(placed.vertices[:, None] - placed.vertices[None], axis=2)
    assert np.abs(D0 - D1).max() < 1e-6, f"global rotation changed distances by {np.abs(D0 - D1).max():.3g} m"


def test_pose_correctives_kernel_matches_numpy(hand, device):
    """With MANO-style posedirs, the skinning kernel still equals the NumPy model."""
    rng = np.random.default_rng(2)
    model = HandModel(**{k: getattr(hand, k) for k in (
        "v_template", "faces", "weights", "parents", "joints_rest", "shapedirs", "joint_shapedirs",
        "tip_vertex_ids", "capsule_joint_pairs", "capsule_radius", "capsule_radius_shapedirs")},
        posedirs=rng.normal(0, 0.002, (hand.vertex_count, 3, 135)))
    pose, shape, rot, trans = _random_params(rng, 2)
    hk = HandKinematics(model, batch_size=2, device=device)
    hk.set_parameters(pose, shape, rot, trans)
    hk.update()
    for b in range(2):
        ref = model.forward64(pose[b], shape[b], rot[b], trans[b])[0]
        err = np.abs(ref - hk.numpy(b).vertices).max()
        assert err < 1e-5, f"hand {b}: LBS with posedirs kernel vs numpy {err:.3g} m"
    assert np.abs(ref - hand.forward(pose[1], shape[1], rot[1], trans[1]).vertices).max() > 1e-4, \
        "posedirs had no effect"


@pytest.mark.parametrize("posedirs", [False, True])
def test_keypoints_only_equals_the_full_evaluation_and_its_gradient(hand, device, posedirs):
    """``HandKinematics(keypoints_only=True)`` (inverse kinematics' mode: FK and the 5 fingertip vertices): the 21
    keypoints bitwise the full update's, and the Tape gradient of a keypoint loss w.r.t. pose, shape, rotation and
    translation equal to the full path's within float32 summation order (1e-5 relative)."""
    rng = np.random.default_rng(9)
    model = hand
    if posedirs:
        model = HandModel(**{k: getattr(hand, k) for k in (
            "v_template", "faces", "weights", "parents", "joints_rest", "shapedirs", "joint_shapedirs",
            "tip_vertex_ids", "capsule_joint_pairs", "capsule_radius", "capsule_radius_shapedirs")},
            posedirs=rng.normal(0, 0.002, (hand.vertex_count, 3, 135)))
    pose, shape, rot, trans = _random_params(rng, 3)
    weights = wp.array(rng.normal(0, 1, (3 * 21, 3)).astype(np.float32), dtype=wp.vec3, device=device)
    out = {}
    for only in (False, True):
        hk = HandKinematics(model, batch_size=3, device=device, requires_grad=True, keypoints_only=only)
        hk.set_parameters(pose, shape, rot, trans)
        tape = wp.Tape()
        with tape:
            hk.update()
        tape.backward(grads={hk.joints: weights})
        out[only] = {"joints": hk.joints.numpy(), **{k: getattr(hk, k).grad.numpy().reshape(3, -1)
                                                   for k in ("pose", "shape", "rotation", "translation")}}
        tips = hk.vertices.numpy().reshape(3, -1, 3)[:, model.tip_vertex_ids]
        assert np.isfinite(tips).all() and np.abs(tips).max() > 0.01, "the tip vertices were not skinned"
    assert np.array_equal(out[True]["joints"], out[False]["joints"]), np.abs(out[True]["joints"] - out[False]["joints"]).max()
    for k in ("pose", "shape", "rotation", "translation"):
        a, b = out[True][k], out[False][k]
        rel = np.abs(a - b).max() / np.abs(b).max()
        assert rel < 1e-5 and np.abs(b).max() > 0, (k, rel)


def test_rest_pose_is_template(hand, device):
    """Zero parameters give v_template (NumPy and kernels) and the rest joints."""
    rest = hand.forward()
    assert np.abs(rest.vertices - hand.v_template).max() < 1e-7
    hk = HandKinematics(hand, device=device)
    hk.update()
    err = np.abs(hk.numpy().vertices - hand.v_template).max()
    assert err < 1e-6, f"kernel rest pose differs from v_template by {err:.3g} m"
    from decafsim.assets.hand import KEYPOINT_SOURCE
    joints = rest.joints[[int(np.flatnonzero(KEYPOINT_SOURCE == j)[0]) for j in range(16)]]
    assert np.abs(joints - hand.joints_rest).max() < 1e-7


def _bone_lengths(pose):
    """Bone lengths [5 fingers, 4]; the distal bone ends at its capsule end (the skin tip is one radius on)."""
    joints = pose.joints.copy()
    joints[[4, 8, 12, 16, 20]] = pose.capsule_b[[3, 7, 11, 15, 19]]
    chains = [(0, 1, 2, 3, 4), (0, 5, 6, 7, 8), (0, 9, 10, 11, 12), (0, 13, 14, 15, 16), (0, 17, 18, 19, 20)]
    return np.array([[np.linalg.norm(joints[c[i + 1]] - joints[c[i]]) for i in range(4)] for c in chains])


def test_shape_changes_bone_lengths_as_documented(hand):
    """size: every bone +5 %; index_length: index phalanges +5 % only; thickness: radii +5 %, bones fixed."""
    rest = hand.forward()
    L0 = _bone_lengths(rest)
    names = hand_build.SHAPE_NAMES

    def with_unit(name):
        beta = np.zeros(10)
        beta[names.index(name)] = 1.0
        return hand.forward(shape=beta)

    big = with_unit("size")
    ratio = _bone_lengths(big) / L0
    assert np.abs(ratio - 1.05).max() < 1e-4, f"size: bone length ratios {ratio.round(4).tolist()}"
    idx = _bone_lengths(with_unit("index_length")) / L0
    assert np.abs(idx[1, 1:] - 1.05).max() < 1e-4, f"index phalanges ratio {idx[1].round(4).tolist()}"
    others = np.delete(idx, 1, axis=0)
    assert np.abs(idx[1, 0] - 1.0) < 1e-4 and np.abs(others - 1.0).max() < 1e-6, f"index_length ratios {idx.round(4)}"
    palm = _bone_lengths(with_unit("palm_length")) / L0
    assert np.abs(palm[:, 0] - 1.05).max() < 1e-4 and np.abs(palm[:, 1:] - 1.0).max() < 1e-4, palm.round(4)
    thick = with_unit("thickness")
    assert np.abs(thick.capsule_radius / rest.capsule_radius - 1.05).max() < 1e-5
    assert np.abs(_bone_lengths(thick) - L0).max() < 1e-6
    mid = np.linalg.norm(big.vertices - big.vertices.mean(0), axis=1).mean() / \
        np.linalg.norm(rest.vertices - rest.vertices.mean(0), axis=1).mean()
    assert abs(mid - 1.05) < 1e-4, f"size: skin spread ratio {mid:.5f}"


def test_mesh_is_a_closed_outward_adult_hand(hand):
    """One watertight manifold outward component, 800-2,000 vertices, adult proportions in metres."""
    trimesh = pytest.importorskip("trimesh")
    V, F = hand.v_template, hand.faces
    assert 800 <= len(V) <= 2000, f"vertex count {len(V)}"
    mesh = trimesh.Trimesh(V, F, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert len(mesh.split(only_watertight=False)) == 1
    assert mesh.volume > 0, f"signed volume {mesh.volume:.3g} m^3 (inward faces)"
    assert mesh.euler_number == 2, f"Euler number {mesh.euler_number} (genus 0 expected)"
    rest = hand.forward()
    length = np.linalg.norm(rest.joints[12] - rest.joints[0])
    assert 0.18 <= length <= 0.19, f"wrist to middle tip {length:.4f} m"
    not_thumb = ~np.isin(hand.weights.argmax(1), [13, 14, 15])
    knuckles = V[(np.abs(V[:, 0] - rest.joints[[5, 9, 13, 17], 0].mean()) < 0.004) & not_thumb]
    width = np.ptp(knuckles[:, 2])
    assert 0.07 <= width <= 0.09, f"palm width at the knuckles {width:.4f} m"
    fingers = hand.capsule_radius[[5, 6, 7, 9, 10, 11, 13, 14, 15, 17, 18, 19]]
    assert 0.006 <= fingers.min() and fingers.max() <= 0.010, f"finger radii {fingers.min():.4f}-{fingers.max():.4f} m"
    assert np.abs(hand.weights.sum(1) - 1).max() < 1e-5 and hand.weights.min() >= 0


def test_left_hand_is_the_mirror(hand):
    """default_hand("left"): x negated, faces reversed, still outward; poses mirror with mirror_pose."""
    trimesh = pytest.importorskip("trimesh")
    left = default_hand("left")
    assert left.side == "left"
    np.testing.assert_array_equal(left.v_template, hand.v_template * np.array([-1, 1, 1], np.float32))
    np.testing.assert_array_equal(left.faces, hand.faces[:, ::-1])
    assert trimesh.Trimesh(left.v_template, left.faces, process=False).volume > 0
    rng = np.random.default_rng(3)
    pose, shape, rot, trans = (x[0] for x in _random_params(rng, 1))
    right = hand.forward(pose, shape, rot, trans)
    mirrored = left.forward(mirror_pose(pose), shape, mirror_pose(rot), trans * [-1, 1, 1])
    err = np.abs(mirrored.vertices - right.vertices * [-1, 1, 1]).max()
    assert err < 1e-6, f"left(mirror pose) vs mirrored right: {err:.3g} m"


def test_sdf_matches_the_skin(hand, device):
    """Skin vertices lie on phi = 0 at rest; in the pointing pose none lies > 1.5 mm outside; inside is negative."""
    rest = hand.forward()
    phi, _ = _sdf(rest, rest.vertices, device, hand.sdf_smooth)
    assert np.abs(phi).max() < 1e-4, f"rest pose: max |phi| at the skin {np.abs(phi).max() * 1e3:.3f} mm"
    point = hand.forward(pointing_pose())
    phi, _ = _sdf(point, point.vertices, device, hand.sdf_smooth)
    near = np.mean(np.abs(phi) < 1.5e-3)
    msg = (f"pointing pose: phi at the skin in [{phi.min() * 1e3:.2f}, {phi.max() * 1e3:.2f}] mm, "
           f"{near * 100:.1f} % within 1.5 mm")
    assert phi.max() < 1.5e-3, msg  # LBS skin never stands out of the SDF
    assert near > 0.9, msg  # only the inside of strong bends sinks in
    # a point on the index middle phalanx axis is inside by about the radius
    c = 6
    mid = 0.5 * (point.capsule_a[c] + point.capsule_b[c])
    phi_mid, _ = _sdf(point, mid[None], device, hand.sdf_smooth)
    r = point.capsule_radius[c].mean()
    assert -r - 2e-3 < phi_mid[0] < -r + 1e-4, f"phi on the finger axis {phi_mid[0]:.4f} m, radius {r:.4f} m"


def test_sdf_gradients_match_finite_differences(hand, device):
    """wp.Tape gradients of phi w.r.t. the query point and capsule endpoints match central differences."""
    pose = hand.forward(pointing_pose())
    rng = np.random.default_rng(4)
    pts = (pose.vertices[rng.choice(hand.vertex_count, 6, replace=False)]
           + rng.normal(0, 0.003, (6, 3))).astype(np.float32)
    C = hand.capsule_count
    a = wp.array(pose.capsule_a, dtype=wp.vec3, device=device, requires_grad=True)
    b = wp.array(pose.capsule_b, dtype=wp.vec3, device=device, requires_grad=True)
    r = wp.array(pose.capsule_radius, dtype=wp.vec2, device=device, requires_grad=True)
    p = wp.array(pts, dtype=wp.vec3, device=device, requires_grad=True)
    phi = wp.zeros(len(pts), dtype=float, device=device, requires_grad=True)
    g = wp.zeros(len(pts), dtype=wp.vec3, device=device, requires_grad=True)
    tape = wp.Tape()
    with tape:
        wp.launch(eval_hand_sdf, len(pts), inputs=[a, b, r, 0, C, hand.sdf_smooth, p], outputs=[phi, g], device=device)
    tape.backward(grads={phi: wp.ones(len(pts), dtype=float, device=device)})
    grad_p, grad_a, grad_b = p.grad.numpy(), a.grad.numpy(), b.grad.numpy()
    np.testing.assert_allclose(grad_p, g.numpy(), atol=1e-4, err_msg="tape gradient vs analytic gradient output")
    h = 2e-5

    def total(**kw):
        P = type(pose)(pose.vertices, pose.joints, kw.get("ca", pose.capsule_a), kw.get("cb", pose.capsule_b),
                       pose.capsule_radius)
        return _sdf(P, kw.get("pts", pts), device, hand.sdf_smooth)[0].astype(np.float64)

    fd_p = np.zeros_like(grad_p)
    for k in range(3):
        e = np.zeros(3, np.float32)
        e[k] = h
        fd_p[:, k] = (total(pts=pts + e) - total(pts=pts - e)) / (2 * h)
    err = np.abs(fd_p - grad_p).max()
    assert err < 5e-3, f"d phi / d p: tape {grad_p[0]} vs FD {fd_p[0]}, max error {err:.3g}"
    for name, grad, key, base in (("a", grad_a, "ca", pose.capsule_a), ("b", grad_b, "cb", pose.capsule_b)):
        c = int(np.argmax(np.abs(grad).sum(1)))
        for k in range(3):
            plus, minus = base.copy(), base.copy()
            plus[c, k] += h
            minus[c, k] -= h
            fd = (total(**{key: plus}).sum() - total(**{key: minus}).sum()) / (2 * h)
            assert abs(fd - grad[c, k]) < 5e-3 + 0.02 * abs(fd), \
                f"d sum(phi) / d capsule_{name}[{c}][{k}]: tape {grad[c, k]:.5f} vs FD {fd:.5f}"


def test_kinematics_gradients_match_finite_differences(hand, device):
    """Tape gradient of a loss on the skinned vertices w.r.t. pose and translation within 2 % of central FD."""
    rng = np.random.default_rng(5)
    pose = pointing_pose() + rng.normal(0, 0.1, 45)
    shape, rot, trans = rng.normal(0, 1, 10), rng.normal(0, 0.3, 3), np.array([0.01, 0.02, 0.03])
    hk = HandKinematics(hand, device=device, requires_grad=True)
    hk.set_parameters(pose, shape, rot, trans)
    weights = rng.normal(0, 1, (hand.vertex_count, 3))
    cap_weights = rng.normal(0, 1, (hand.capsule_count, 3))
    tape = wp.Tape()
    with tape:
        hk.update()
    tape.backward(grads={hk.vertices: wp.array(weights.astype(np.float32), dtype=wp.vec3, device=device),
                         hk.capsule_b: wp.array(cap_weights.astype(np.float32), dtype=wp.vec3, device=device)})
    got = {"pose": hk.pose.grad.numpy()[0], "translation": hk.translation.grad.numpy()[0],
           "shape": hk.shape.grad.numpy()[0]}
    base = {"pose": pose, "translation": trans, "shape": shape}

    def loss(**kw):
        p = {**base, **kw}
        out = hand.forward64(p["pose"], p["shape"], rot, p["translation"])
        return float((out[0] * weights).sum() + (out[3] * cap_weights).sum())

    h = 1e-5
    for name, x in base.items():
        fd = np.array([(loss(**{name: x + h * e}) - loss(**{name: x - h * e})) / (2 * h) for e in np.eye(len(x))])
        rel = np.linalg.norm(got[name] - fd) / np.linalg.norm(fd)
        assert rel < 0.02, f"{name} gradient: relative error {rel:.4f}; tape {got[name][:3]} FD {fd[:3]}"


@pytest.mark.parametrize("finger, back", [("index", None), ("index", [0.0, 1.0, 0.0]), ("thumb", None)])
def test_align_fingertip(hand, finger, back):
    """The fingertip lands on the target (< 0.1 mm) with its distal bone along the direction (< 0.5 deg)."""
    target = np.array([0.04, -0.01, 0.11])
    direction = np.array([-0.2, 0.1, -1.0])
    pose = pointing_pose()
    rot, trans = align_fingertip(hand, pose, finger=finger, target=target, direction=direction, back=back)
    posed = hand.forward(pose, rotation=rot, translation=trans)
    k = {"index": 8, "thumb": 4}[finger]
    err = np.linalg.norm(posed.joints[k] - target)
    bone = posed.joints[k] - posed.joints[k - 1]
    cosang = bone.dot(direction) / np.linalg.norm(bone) / np.linalg.norm(direction)
    angle = np.degrees(np.arccos(np.clip(cosang, -1, 1)))
    assert err < 1e-4 and angle < 0.5, f"{finger}: tip error {err * 1e3:.4f} mm, bone angle {angle:.4f} deg"
    assert np.abs(posed.vertices[hand.tip_vertex_ids[0 if finger == "thumb" else 1]] - posed.joints[k]).max() < 1e-7
    if back is not None:  # the back of the hand (+Y, made perpendicular to the bone) turns towards ``back``
        from decafsim.assets.head_model import axis_angle_to_matrix
        rest = hand.forward(pose)
        d0 = rest.joints[k] - rest.joints[k - 1]
        d0 /= np.linalg.norm(d0)
        d = direction / np.linalg.norm(direction)

        def perp(u, n):
            u = np.asarray(u, np.float64) - np.dot(u, n) * n
            return u / np.linalg.norm(u)

        turned = axis_angle_to_matrix(rot) @ perp([0.0, 1.0, 0.0], d0)
        assert np.abs(turned - perp(back, d)).max() < 1e-5, f"back of the hand {turned} vs {perp(back, d)}"


def test_named_poses_are_distinct_and_finite(hand):
    """open / fist / pointing are [45] float32; the fist brings the fingertips near the palm."""
    rest = hand.forward()
    for p in (open_pose(), fist_pose(), pointing_pose()):
        assert p.shape == (45,) and p.dtype == np.float32 and np.isfinite(p).all()
    fist = hand.forward(fist_pose())
    reach = np.linalg.norm(fist.joints[12] - fist.joints[0])
    assert reach < 0.6 * np.linalg.norm(rest.joints[12] - rest.joints[0]), f"fist wrist-middle tip {reach:.3f} m"
    point = hand.forward(pointing_pose())
    assert abs(np.linalg.norm(point.joints[8] - point.joints[0]) - np.linalg.norm(rest.joints[8] - rest.joints[0])) < 1e-6


def test_wrong_pose_length_raises(hand):
    """A pose of 48 values (MANO's global + hand) is a ShapeError that says 45 are expected."""
    with pytest.raises(ShapeError, match="pose has 48 values, expected 45"):
        hand.forward(np.zeros(48))
    hk = HandKinematics(hand)
    with pytest.raises(ShapeError, match="pose"):
        hk.set_parameters(pose=np.zeros((1, 44)))


def test_bad_model_arrays_raise(hand):
    """HandModel rejects weights of the wrong shape and an unknown side with a ShapeError."""
    kw = {k: getattr(hand, k) for k in ("v_template", "faces", "weights", "parents", "joints_rest", "shapedirs",
                                         "tip_vertex_ids", "capsule_joint_pairs", "capsule_radius")}
    with pytest.raises(ShapeError, match="weights has shape"):
        HandModel(**{**kw, "weights": hand.weights[:, :15]})
    with pytest.raises(ShapeError, match="side"):
        default_hand("middle")
    with pytest.raises(ShapeError, match="finger"):
        align_fingertip(hand, np.zeros(45), finger="toe", target=[0, 0, 0], direction=[0, 0, 1])


def test_build_is_deterministic_and_cached(hand, tmp_path, monkeypatch):
    """A rebuild without the cache gives identical arrays; the cache file lands under DECAFSIM_CACHE."""
    monkeypatch.setenv("DECAFSIM_CACHE", str(tmp_path))
    fresh = default_hand(use_cache=False)
    for name in ("v_template", "faces", "weights", "shapedirs", "tip_vertex_ids"):
        np.testing.assert_array_equal(getattr(fresh, name), getattr(hand, name), err_msg=name)
    from decafsim.assets import hand as hand_module
    hand_module._MEMO.clear()
    cached = default_hand()
    assert list((tmp_path / "assets").glob("hand-*.npz")), "no cache file written"
    np.testing.assert_array_equal(cached.v_template, hand.v_template)


def test_one_pass_soft_min_equals_two_pass_sdf(hand, device):
    """hand_sdf_now (the solver's forward passes: packed capsules, online log-sum-exp) equals the two-pass
    eval_hand_sdf on the posed hand, near the surface, inside and far away, to float rounding."""
    from decafsim.kernels.xpbd_misc import capsules_now, eval_hand_sdf_now

    pose = hand.forward(pointing_pose())
    C = len(pose.capsule_a)
    rng = np.random.default_rng(4)
    lo, hi = pose.capsule_a.min(0) - 0.03, pose.capsule_a.max(0) + 0.03
    pts = np.concatenate([rng.uniform(lo, hi, (3000, 3)), pose.capsule_a + rng.normal(0, 0.004, pose.capsule_a.shape),
                          rng.uniform(lo - 0.3, hi + 0.3, (200, 3))]).astype(np.float32)
    phi2, g2 = _sdf(pose, pts, device, hand.sdf_smooth)
    v3 = lambda x: wp.array(np.asarray(x, np.float32), dtype=wp.vec3, device=device)  # noqa: E731
    r = wp.array(pose.capsule_radius, dtype=wp.vec2, device=device)
    now = wp.zeros(3 * C, dtype=wp.vec4, device=device)
    # frame start far away, frame end the pose: fraction 1 gives the pose's capsules exactly
    one = lambda x: wp.array([x], dtype=float, device=device)  # noqa: E731
    wp.launch(capsules_now, dim=1, inputs=[wp.array([0], dtype=wp.int32, device=device),
              wp.array([C], dtype=wp.int32, device=device), one(hand.sdf_smooth), one(0.001), 1.0, v3(pose.capsule_a + 1.0), v3(pose.capsule_b + 1.0),
              v3(pose.capsule_a), v3(pose.capsule_b), r, r], outputs=[now], device=device)
    phi1 = wp.zeros(len(pts), dtype=float, device=device)
    g1 = wp.zeros(len(pts), dtype=wp.vec3, device=device)
    wp.launch(eval_hand_sdf_now, len(pts), inputs=[now, 0, C, hand.sdf_smooth, v3(pts)], outputs=[phi1, g1], device=device)
    phi1, g1 = phi1.numpy(), g1.numpy()
    assert (phi2 < 0).sum() > 50 and (phi2 > 0.05).sum() > 50, "the sample should cover inside and far points"
    dphi = np.abs(phi1 - phi2).max()
    dg = np.abs(g1 - g2).max()
    assert dphi < 5e-8, f"one-pass phi differs from the two-pass SDF by {dphi:.3e} m"
    assert dg < 1e-5, f"one-pass gradient differs from the two-pass SDF by {dg:.3e}"
