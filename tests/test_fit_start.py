"""The fit's start and what the camera sees: the generator frames the head and the whole hand, the start solves the
head's pose from its landmarks and the hand's from its palm keypoints (perspective-n-point), and a known identity is
held fixed through the fit."""

import dataclasses

import numpy as np
import pytest

from decafsim.errors import ShapeError


# ``assets`` and ``episode``: tests/conftest.py


def test_camera_frames_the_head_and_the_whole_hand():
    """Every head and hand vertex of every frame projects FRAME_MARGIN of the width inside the image, for episodes
    whose sampled focal length would cut the hand; and where it fits, the sampled focal length is kept."""
    from decafsim.data.actions import sample_episode
    from decafsim.data.episode import FRAME_MARGIN, EpisodeRunner, SimConfig, episode_camera
    from decafsim.data.labels import project

    n = 224
    runner = EpisodeRunner(SimConfig(frames=6, resolution=n, crop_size=n, substeps=2, iterations=2), device="cpu")
    shortened = kept = 0
    for i in range(6):
        p = sample_episode(2002, i)
        ref = runner.references([p])[0]
        cam = episode_camera(p, ref, resolution=n)
        points = np.concatenate([ref.head_vertices.reshape(-1, 3), ref.hand_vertices.reshape(-1, 3)])
        uv, z = project(points, cam)
        assert np.all(z > 0), f"episode {i}: a point behind the camera (min z {z.min():.3f} m)"
        lo, hi = FRAME_MARGIN * (n - 1) - 1e-6, (1 - FRAME_MARGIN) * (n - 1) + 1e-6
        assert uv.min() >= lo and uv.max() <= hi, f"episode {i}: projections span {uv.min():.2f}..{uv.max():.2f} px, " \
                                                  f"the framed image {lo:.2f}..{hi:.2f}"
        f = cam.K[0, 0]
        if f < p.camera_focal_scale * n - 1e-9:
            shortened += 1
            assert max(-uv.min() + lo, uv.max() - hi) > -1e-3, f"episode {i}: focal {f:.1f} px shortened more than needed"
        else:
            kept += 1
    assert shortened > 0, "no sampled camera needed a shorter focal length: the test checks nothing"


def _template_landmarks(head, rotation, translation, K, E):
    """(landmarks in the world [68, 3], their exact projections [68, 2] px) of the zero-shape head at a pose."""
    from decafsim.data.labels import Camera, project

    X = head.model(rotation=rotation, translation=translation)[np.asarray(head.landmarks)].astype(np.float64)
    uv, _ = project(X, Camera(K=K, world_to_camera=E, width=256, height=256))
    return X, uv


def test_head_pose_from_exact_landmarks(assets):
    """Exact projections of the head's 68 landmarks at a turned pose (0.55 rad about Y, 0.2 about X): the start's
    Levenberg-Marquardt recovers rotation and translation to 1e-6 (the data are exact), while the coarse start
    alone (pose_iterations = 0) is centimetres off: the valley the fit used to creep along."""
    from decafsim.assets.head_model import axis_angle_to_matrix
    from decafsim.learning.fit_init import default_init
    from decafsim.learning.fit_inputs import FitInputs
    from decafsim.render import look_at

    head, hand = assets
    cam = look_at((0.0, 0.02, 0.55), (0.0, 0.0, 0.0), width=256, height=256, focal_length_px=420.0)
    r_true, t_true = np.array([0.2, 0.55, -0.05]), np.array([0.01, -0.015, 0.02])
    _, uv = _template_landmarks(head, r_true, t_true, cam.K, cam.world_to_camera)
    V, Vh = head.model.vertex_count, hand.vertex_count
    inputs = FitInputs(face_keypoints2d=uv[None], face_confidence=np.ones((1, 68)),
                       hand_keypoints2d=np.full((1, 21, 2), np.nan), hand_confidence=np.zeros((1, 21)),
                       camera_K=cam.K[None], world_to_camera=cam.world_to_camera[None], image_size=(256, 256),
                       face_landmark_indices=np.asarray(head.landmarks), face_contact=np.zeros((1, V)),
                       hand_contact=np.zeros((1, Vh)), displacement0=np.zeros((1, V, 3)))
    p = default_init(inputs, head.model, hand)
    R_err = axis_angle_to_matrix(p.head_rotation[0]) @ axis_angle_to_matrix(r_true).T
    angle = np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1))
    t_err = np.abs(p.head_translation[0] - t_true).max()
    assert angle < 1e-6 and t_err < 1e-6, f"pose from exact landmarks: {angle:.2e} rad, {t_err:.2e} m off"
    coarse = default_init(inputs, head.model, hand, pose_iterations=0)
    off = np.abs(coarse.head_translation[0] - t_true).max()
    assert off > 0.01, f"the coarse start is only {off * 1e3:.2f} mm off: the test's pose is too easy"


@pytest.mark.parametrize("side", ["right", "left"])
def test_hand_pose_from_exact_palm_keypoints(assets, side):
    """Exact projections of 20 hands in random poses, turns (up to ~3.5 rad) and places, without 3D keypoints, right
    and left: the start's perspective-n-point solve on the six palm keypoints (which the finger pose does not move)
    recovers the hand's rotation and translation to 1e-6, whatever the fingers do; from the one start facing the
    camera alone, some of the same hands land in a wrong valley (the reason for the several starts)."""
    from decafsim.assets.head_model import axis_angle_to_matrix
    from decafsim.data.labels import Camera, project
    from decafsim.learning.fit_init import PALM_KEYPOINTS, _hand_pose, default_init
    from decafsim.learning.fit_inputs import FitInputs
    from decafsim.render import look_at

    head, hand = assets
    hand = hand if side == "right" else hand.mirrored()
    cam = look_at((0.0, 0.02, 0.55), (0.0, 0.0, 0.0), width=256, height=256, focal_length_px=420.0)
    camera = Camera(K=cam.K, world_to_camera=cam.world_to_camera, width=256, height=256)
    rng = np.random.default_rng(0)
    T = 20
    pose, rot, trans = rng.normal(0.0, 0.3, (T, 45)), rng.normal(0.0, 1.2, (T, 3)), rng.normal(0.0, 0.03, (T, 3))
    uv = np.stack([project(hand.forward64(pose[t], None, rot[t], trans[t])[1], camera)[0] for t in range(T)])
    V, Vh = head.model.vertex_count, hand.vertex_count
    inputs = FitInputs(face_keypoints2d=np.full((T, 68, 2), np.nan), face_confidence=np.zeros((T, 68)),
                       hand_keypoints2d=uv, hand_confidence=np.ones((T, 21)), camera_K=np.repeat(cam.K[None], T, 0),
                       world_to_camera=np.repeat(cam.world_to_camera[None], T, 0), image_size=(256, 256),
                       face_landmark_indices=np.asarray(head.landmarks), face_contact=np.zeros((T, V)),
                       hand_contact=np.zeros((T, Vh)), displacement0=np.zeros((T, V, 3)))
    p = default_init(inputs, head.model, hand)

    def angle(r, r_true):
        R = axis_angle_to_matrix(r) @ axis_angle_to_matrix(r_true).T
        return float(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))

    worst = max(angle(p.hand_rotation[t], rot[t]) for t in range(T))
    t_err = np.abs(p.hand_translation - trans).max()
    assert worst < 1e-6 and t_err < 1e-6, f"hand pose from exact palm keypoints: {worst:.2e} rad, {t_err:.2e} m off"
    assert np.abs(p.hand_pose).max() == 0, "without 3D keypoints the start keeps the flat hand's pose"
    J0 = hand.forward64(np.zeros(45), None, None, None)[1]
    w = np.isin(np.arange(21), PALM_KEYPOINTS).astype(np.float64)
    single = [angle(_hand_pose(J0 - J0[0], J0[0], cam.K, cam.world_to_camera, uv[t], w, [np.zeros(3)],
                               J0[PALM_KEYPOINTS, :].mean(0) + trans[t], 30)[0], rot[t]) for t in range(T)]
    assert max(single) > 0.1, f"one start recovers every turn (worst {max(single):.2e} rad): the test checks nothing"


def test_known_identity_is_held_and_read_from_the_calibration(episode, assets):
    """observe_episode(known_shapes=True) reads the subject's identity (and nothing of it without); the fit starts
    from it and returns it unchanged; a batch where only some sequences give it is refused in one line."""
    from decafsim.learning.detector import DetectorModel
    from decafsim.learning.fitting import FitConfig, fit_sequence, fit_sequences
    from decafsim.learning.observe import observe_episode

    _, episode = episode
    head, hand = assets
    counts = (head.model.vertex_count, hand.vertex_count)
    known, _ = observe_episode(episode, detector=DetectorModel(), vertex_counts=counts, known_shapes=True, pictures=False)
    plain, _ = observe_episode(episode, detector=DetectorModel(), vertex_counts=counts, pictures=False)
    assert plain.head_shape is None and plain.hand_shape is None
    L = episode.labels
    np.testing.assert_array_equal(known.head_shape, np.asarray(L["head_param_shape"], np.float64)[0])
    np.testing.assert_array_equal(known.hand_shape, np.asarray(L["hand_param_shape"], np.float64)[0])
    assert np.abs(known.head_shape).max() > 0, "the episode's subject has the mean identity: the test checks nothing"
    cfg = FitConfig(iterations=3, warmup_iterations=3, use_touch=False, use_collision=False, use_depth=False)
    res = fit_sequence(known, cfg, head_model=head, hand_model=hand, progress=False)
    np.testing.assert_array_equal(res.params.head_shape, known.head_shape)
    np.testing.assert_allclose(res.params.hand_shape, known.hand_shape, rtol=0, atol=1e-6)  # float32 parameters
    free = fit_sequence(plain, cfg, head_model=head, hand_model=hand, progress=False)
    assert np.abs(free.params.head_shape).max() > 0, "without a known identity the shape is fitted"
    with pytest.raises(ShapeError, match="give it for all or none"):
        fit_sequences([known, dataclasses.replace(known, head_shape=None)], cfg, head_model=head, hand_model=hand,
                      progress=False)


def test_detector_3d_hand_keypoints_have_the_set_mean_error():
    """DetectorModel(hand_world_error_m=e): wrist-relative 3D hand keypoints whose mean error is e (Maxwell), NaN in
    the frames whose hand is missed, exact at scale 0, none by default; the 2D detections are the same either way."""
    from decafsim.learning.detector import DetectorModel

    T, rng = 3000, np.random.default_rng(2)
    face = 320 + rng.uniform(-50, 50, (T, 68, 2))
    hand = 200 + rng.uniform(-30, 30, (T, 21, 2))
    joints = rng.normal(0.0, 0.05, (T, 21, 3))
    vis_f, vis_h = np.ones((T, 68), bool), np.ones((T, 21), bool)
    plain = DetectorModel().detect(face, vis_f, hand, vis_h, (640, 640), key=(3,), hand_joints3d=joints)
    assert plain.hand_keypoints3d is None
    det = DetectorModel(hand_world_error_m=0.01).detect(face, vis_f, hand, vis_h, (640, 640), key=(3,), hand_joints3d=joints)
    np.testing.assert_array_equal(det.hand_keypoints2d, plain.hand_keypoints2d)
    truth = joints - joints[:, :1]
    missed = ~np.isfinite(det.hand_keypoints2d).any(axis=(1, 2))
    assert np.isnan(det.hand_keypoints3d[missed]).all() and np.isfinite(det.hand_keypoints3d[~missed]).all()
    assert 0.005 < missed.mean() < 0.04, f"hand miss rate {missed.mean():.4f}, expected 0.02"
    err = np.linalg.norm(det.hand_keypoints3d[~missed] - truth[~missed], axis=-1)
    # the wrist-relative keypoints carry the noise as drawn: the sample mean of ~60,000 errors is within 1 %
    assert abs(err.mean() / 0.01 - 1) < 0.01, f"mean 3D error {err.mean() * 1e3:.3f} mm, expected 10 mm"
    exact = DetectorModel(scale=0.0, hand_world_error_m=0.01).detect(face, vis_f, hand, vis_h, (640, 640), key=(3,),
                                                                    hand_joints3d=joints)
    np.testing.assert_array_equal(exact.hand_keypoints3d, truth)
    with pytest.raises(ValueError, match="hand_world_error_m"):
        DetectorModel(hand_world_error_m=-0.01)


def test_hand_start_from_3d_keypoints_skips_frames_without_them(assets):
    """The inverse-kinematics start on exact 3D keypoints of posed hands recovers their wrist-relative keypoints to a
    mean of 1 mm (L-BFGS on 45 joint angles from the flat hand; the pose term 1e-4 |theta|^2 holds its minimiser
    0.41-0.62 mm from these targets, reached by 200 iterations; 150 Adam steps left 10-21 mm on generated episodes);
    a frame the detector missed (NaN) keeps the flat rest hand, and the others' solutions do not depend on it (the
    frames share only L-BFGS's line search: the same keypoints within 0.1 mm; 0.04 mm measured)."""
    from decafsim.learning.fit_init import _hand_ik

    _, hand = assets
    rng = np.random.default_rng(4)
    pose = rng.normal(0.0, 0.25, (3, 45))
    rot = rng.normal(0.0, 0.5, (3, 3))
    J = np.stack([hand.forward64(pose[t], None, rot[t], None)[1] for t in range(3)])
    k3 = J - J[:, :1]
    k3[1] = np.nan
    p, r = _hand_ik(hand, k3, 200)

    def keypoints(pose, rotation, t):
        Jt = hand.forward64(pose[t], None, rotation[t], None)[1]
        return Jt - Jt[0]

    for t in (0, 2):
        err = np.linalg.norm(keypoints(p, r, t) - k3[t], axis=-1).mean() * 1e3
        assert err < 1.0, f"frame {t}: IK keypoints {err:.3f} mm from the targets on average"
    assert np.abs(p[1]).max() < 1e-6 and np.abs(r[1]).max() < 1e-9, "the missed frame moved"
    seen = k3.copy()
    seen[1] = (J - J[:, :1])[1]
    p_all, r_all = _hand_ik(hand, seen, 200)  # the same frames with frame 1 reported
    for t in (0, 2):
        d = np.linalg.norm(keypoints(p_all, r_all, t) - keypoints(p, r, t), axis=-1).max() * 1e3
        assert d < 0.1, f"frame {t}: its IK keypoints moved {d:.3f} mm when frame 1 was reported"


def test_hand_pose_weight_holds_the_start_pose(episode, assets):
    """FitConfig.hand_pose_weight: off (the paper's objective), the 2D fit bends the fingers away from the start's
    pose; at 1e3 the same fit keeps them within a hundredth of that, and the returned pose is otherwise fitted."""
    from decafsim.learning.detector import DetectorModel
    from decafsim.learning.fit_init import default_init
    from decafsim.learning.fitting import FitConfig, fit_sequence
    from decafsim.learning.observe import observe_episode

    _, episode = episode
    head, hand = assets
    inputs, _ = observe_episode(episode, detector=DetectorModel(), vertex_counts=(head.model.vertex_count,
                                                                                  hand.vertex_count), pictures=False)
    start = default_init(inputs, head.model, hand)
    moved = {}
    for w in (0.0, 1e3):
        cfg = FitConfig(iterations=40, hand_pose_weight=w).naive()
        res = fit_sequence(inputs, cfg, head_model=head, hand_model=hand, progress=False, init=start.copy())
        moved[w] = float(np.abs(res.params.hand_pose - start.hand_pose).max())
    assert moved[0.0] > 0.1, f"without the term the pose moved only {moved[0.0]:.3f} rad: the test checks nothing"
    assert moved[1e3] < 0.01 * moved[0.0], f"hand_pose_weight 1e3 let the pose move {moved[1e3]:.4f} rad ({moved})"


def test_hand_terms_do_not_move_the_head(episode, assets):
    """L_hand(Phi_h, p) (paper Eq. 8) holds the face's parameters constant: with the episode's true contacts and the
    hand started 5 cm off along its ray, the head's fitted pose and expression are bitwise the same at lambda_touch
    0.1 and 10 (only L_face moves them), while the hand's translation is not."""
    from decafsim.learning.fit_inputs import FitInputs
    from decafsim.learning.fitting import FitConfig, fit_sequence

    _, episode = episode
    head, hand = assets
    inputs = FitInputs.from_episode(episode, occluded_confidence=1.0)
    start = inputs.ground_truth["params"].copy()
    start.hand_translation = start.hand_translation + np.array([0.0, 0.0, 0.05])
    assert (np.asarray(inputs.face_contact) > 0.5).any(), "no contact in the episode: the test checks nothing"
    res = {}
    for w in (0.1, 10.0):
        cfg = FitConfig(iterations=15, touch_weight=w, use_collision=False, use_depth=False)
        res[w] = fit_sequence(inputs, cfg, head_model=head, hand_model=hand, progress=False, init=start.copy()).params
    for name in ("head_rotation", "head_translation", "head_expression", "head_jaw"):
        np.testing.assert_array_equal(getattr(res[0.1], name), getattr(res[10.0], name), err_msg=name)
    moved = np.abs(res[10.0].hand_translation - res[0.1].hand_translation).max()
    assert moved > 1e-4, f"lambda_touch 0.1 and 10 moved the hand alike ({moved:.2e} m): the test checks nothing"


def test_the_batched_pose_solve_ignores_zero_weight_points_and_solves_each_pose_alone():
    """_rigid_pose_lm over several poses with per-pose cameras and points: points of weight 0 (the padding of
    frames with fewer keypoints, here put behind the camera) change nothing, and each pose's solution equals its
    solve alone to 1e-9."""
    from decafsim.assets.head_model import axis_angle_to_matrix
    from decafsim.learning.fit_init import _rigid_pose_lm

    rng = np.random.default_rng(3)
    K = np.array([[400.0, 0.0, 128.0], [0.0, 400.0, 128.0], [0.0, 0.0, 1.0]])
    E = np.eye(4)
    E[:3, 3] = [0.0, 0.0, 0.6]
    X = rng.normal(0.0, 0.04, (3, 6, 3))
    R_true, t_true = axis_angle_to_matrix(rng.normal(0.0, 0.4, (3, 3))), rng.normal(0.0, 0.02, (3, 3))
    xc = np.einsum("sij,snj->sni", R_true, X) + t_true[:, None] + E[:3, 3]
    uv = (xc @ K.T)[..., :2] / (xc @ K.T)[..., 2:]
    R0, t0 = axis_angle_to_matrix(rng.normal(0.0, 0.1, (3, 3))) @ R_true, t_true + 0.01
    alone = [_rigid_pose_lm(X[s:s + 1], np.zeros((1, 3)), K[None], E[None], uv[s:s + 1], np.ones((1, 6)), R0[s:s + 1],
                            t0[s:s + 1], 30) for s in range(3)]
    pad = lambda a, v: np.concatenate([a, np.full(a.shape[:1] + (2,) + a.shape[2:], v)], axis=1)  # noqa: E731
    R, t, e = _rigid_pose_lm(pad(X, -10.0), np.zeros((3, 3)), np.repeat(K[None], 3, 0), np.repeat(E[None], 3, 0),
                             pad(uv, 1e3), pad(np.ones((3, 6)), 0.0), R0, t0, 30)
    for s in range(3):
        assert np.isfinite(e[s]) and np.abs(R[s] - alone[s][0][0]).max() < 1e-9, (s, e[s])
        assert np.abs(t[s] - alone[s][1][0]).max() < 1e-9 and np.abs(t[s] - t_true[s]).max() < 1e-6, s
