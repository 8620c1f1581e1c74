"""The global fit's start from the observations alone (:func:`default_init`): the head's pose from its landmarks
(a perspective-n-point solve), the hand by inverse kinematics from 3D keypoints when there are any."""

import numpy as np
import torch

from decafsim.errors import ShapeError

from .fitting_terms import HandFK

__all__ = ["default_init"]


def default_init(inputs, model, hand_model, *, ik_iterations: int = 150, pose_iterations: int = 30):
    """A start for :func:`~decafsim.learning.fitting.fit_sequence` from the observations alone.

    Head: the identity ``inputs.head_shape`` when known (else zero shape), zero expression. Its pose per frame
    is the perspective-n-point solution on the observed landmarks: a coarse start facing the camera (its +Z
    towards the camera, +Y up in the image) with its landmark centroid on the ray through the landmarks' mean,
    at the depth where the template's landmark spread [m] projects to the observed spread [px] (z = f s_3D /
    s_2D), then ``pose_iterations`` Levenberg-Marquardt steps on the six pose parameters minimising the
    confidence-weighted reprojection error of the rigid template landmarks (:func:`_head_pose_lm`). The
    coarse start alone is off by the head's turn (up to ~0.6 rad in generated data) and leaves the fit in a
    valley where rotation and translation trade against each other.
    Hand: the identity ``inputs.hand_shape`` when known (else zero shape); with ``inputs.hand_keypoints3d``
    (wrist-relative 3D keypoints, MediaPipe's world landmarks in the paper) pose and rotation by inverse
    kinematics (``ik_iterations`` Adam steps on :class:`HandFK`, as the paper's optional step), else the flat
    rest hand; its keypoint centroid on the ray through the observed hand keypoints' mean, at the depth of
    the face's landmarks (the hand touches it).
    """
    from decafsim.assets.hand import matrix_to_axis_angle
    from decafsim.assets.head_model import axis_angle_to_matrix

    from .fit_params import FitParams

    T = inputs.frame_count
    head_shape = np.zeros(model.shape_count) if inputs.head_shape is None else np.asarray(inputs.head_shape, np.float64)
    hand_shape = (np.zeros(hand_model.shape_count) if inputs.hand_shape is None
                  else np.asarray(inputs.hand_shape, np.float64))
    p = FitParams(head_shape=head_shape.copy(), head_expression=np.zeros((T, model.expression_count)),
                  head_jaw=np.zeros((T, 3)), head_rotation=np.zeros((T, 3)), head_translation=np.zeros((T, 3)),
                  hand_pose=np.zeros((T, 45)), hand_shape=hand_shape.copy(), hand_rotation=np.zeros((T, 3)),
                  hand_translation=np.zeros((T, 3)), displacement=np.asarray(inputs.displacement0, np.float64))
    lms = model(shape=head_shape)[np.asarray(inputs.face_landmark_indices)].astype(np.float64)
    lm, J0 = lms.mean(0), model.rest_joints(head_shape)[0]
    if getattr(inputs, "hand_keypoints3d", None) is not None:
        p.hand_pose, p.hand_rotation = _hand_ik(hand_model, np.asarray(inputs.hand_keypoints3d, np.float64), ik_iterations,
                                                hand_shape)
    for t in range(T):
        E, K = inputs.world_to_camera[t], inputs.camera_K[t]
        Rwc, twc = E[:3, :3], E[:3, 3]
        fwd, up = Rwc.T @ [0.0, 0.0, 1.0], Rwc.T @ [0.0, -1.0, 0.0]
        z = -fwd
        y = up - z * (up @ z)
        y /= np.linalg.norm(y)
        p.head_rotation[t] = matrix_to_axis_angle(np.stack([np.cross(y, z), y, z], axis=1))
        Kinv, f = np.linalg.inv(K), float(K[0, 0])

        def seen(kp, conf):
            ok = (np.asarray(conf) > 0) & np.isfinite(kp).all(-1)
            return ok if ok.sum() >= 2 else None

        def point_at(uv, depth):
            return Rwc.T @ (depth * (Kinv @ np.array([uv[0], uv[1], 1.0])) - twc)

        fk, ok = inputs.face_keypoints2d[t], seen(inputs.face_keypoints2d[t], inputs.face_confidence[t])
        depth = 0.6
        centre = np.array([inputs.image_size[0] / 2, inputs.image_size[1] / 2], np.float64)
        if ok is not None:
            s2 = np.sqrt(((fk[ok] - fk[ok].mean(0)) ** 2).sum(-1).mean())
            s3 = np.sqrt((((lms[ok] - lms[ok].mean(0))[:, :2]) ** 2).sum(-1).mean())  # the face seen from the front
            depth = float(np.clip(f * s3 / max(s2, 1e-6), 0.1, 10.0))
            centre = fk[ok].mean(0)
        lm_ok = lms[ok].mean(0) if ok is not None else lm
        p.head_translation[t] = point_at(centre, depth) - axis_angle_to_matrix(p.head_rotation[t]) @ (lm_ok - J0) - J0
        if ok is not None and ok.sum() >= 4 and pose_iterations > 0:
            p.head_rotation[t], p.head_translation[t] = _head_pose_lm(
                lms - J0, J0, K, E, fk, np.asarray(inputs.face_confidence[t], np.float64) * ok, p.head_rotation[t],
                p.head_translation[t], int(pose_iterations))
            R = axis_angle_to_matrix(p.head_rotation[t])
            depth = float(np.mean(((lms[ok] - J0) @ R.T + J0 + p.head_translation[t]) @ Rwc.T + twc, axis=0)[2])
        hk, okh = inputs.hand_keypoints2d[t], seen(inputs.hand_keypoints2d[t], inputs.hand_confidence[t])
        J = hand_model.forward64(p.hand_pose[t], hand_shape, p.hand_rotation[t], None)[1]
        sel = okh if okh is not None else np.ones(21, bool)
        uv = hk[sel].mean(0) if okh is not None else centre
        p.hand_translation[t] = point_at(uv, depth) - J[sel].mean(0)
    return p


def _head_pose_lm(offsets, J0, K, world_to_camera, keypoints, weights, rotation, translation, iterations):
    """Levenberg-Marquardt on a rigid pose: (rotation [3] axis-angle [rad], translation [3] [m]) such that the
    points R ``offsets`` + J0 + t ([N, 3] world [m]; ``offsets`` relative to the pivot J0) project through K,
    ``world_to_camera`` onto ``keypoints`` [N, 2] px, weighted by ``weights`` [N] (0: unused). Rotation updates
    left-multiply (R <- exp(d) R); a step that raises the error or puts a point behind the camera is refused
    and the damping raised. Returns the refined (rotation, translation), float64."""
    from decafsim.assets.hand import matrix_to_axis_angle
    from decafsim.assets.head_model import axis_angle_to_matrix

    use = weights > 0
    X0, k, w = offsets[use], keypoints[use], np.sqrt(weights[use])[:, None]
    Rwc, twc = world_to_camera[:3, :3], world_to_camera[:3, 3]

    def residual(R, t):
        xc = (X0 @ R.T + J0 + t) @ Rwc.T + twc
        if np.min(xc[:, 2]) <= 1e-6:
            return None
        uvw = xc @ K.T
        return ((uvw[:, :2] / uvw[:, 2:3] - k) * w).ravel()

    def moved(R, t, d):
        return axis_angle_to_matrix(d[:3]) @ R, t + d[3:]

    R, t = axis_angle_to_matrix(np.asarray(rotation, np.float64)), np.asarray(translation, np.float64).copy()
    r = residual(R, t)
    if r is None:
        return np.asarray(rotation, np.float64), t
    damping, eps = 1e-3, 1e-7
    for _ in range(iterations):
        cols = []
        for i in range(6):
            d = np.zeros(6)
            d[i] = eps
            hi, lo = residual(*moved(R, t, d)), residual(*moved(R, t, -d))
            if hi is None or lo is None:
                return matrix_to_axis_angle(R), t
            cols.append((hi - lo) / (2 * eps))
        J = np.stack(cols, axis=1)
        A, g = J.T @ J, J.T @ r
        while damping < 1e8:
            step = np.linalg.solve(A + damping * np.diag(np.diag(A) + 1e-12), -g)
            Rn, tn = moved(R, t, step)
            rn = residual(Rn, tn)
            if rn is not None and rn @ rn < r @ r:
                done = (r @ r - rn @ rn) <= 1e-12 * (r @ r)
                R, t, r, damping = Rn, tn, rn, max(damping / 3, 1e-9)
                break
            damping *= 5
        else:
            break
        if done:
            break
    return matrix_to_axis_angle(R), t


def _hand_ik(hand_model, keypoints3d, iterations, shape=None):
    """Pose [T, 45] and rotation [T, 3] whose wrist-relative keypoints match ``keypoints3d`` [T, 21, 3] (Adam, HandFK);
    frames without them (NaN: the hand not detected) keep the flat rest hand."""
    from decafsim.assets.hand_kinematics import HandKinematics

    T = len(keypoints3d)
    if keypoints3d.shape != (T, 21, 3):
        raise ShapeError(f"default_init: hand_keypoints3d has shape {list(keypoints3d.shape)}, expected [T, 21, 3]")
    kin = HandKinematics(hand_model, batch_size=T, device="cpu", requires_grad=True)
    seen = torch.from_numpy(np.isfinite(keypoints3d).all(axis=(1, 2)))  # frames the detector reported the hand in
    target = torch.from_numpy(np.nan_to_num(keypoints3d - keypoints3d[:, :1]).astype(np.float32))
    pose = torch.zeros(T, 45, requires_grad=True)
    rot = torch.zeros(T, 3, requires_grad=True)
    beta = np.zeros(max(hand_model.shape_count, 0)) if shape is None else np.asarray(shape, np.float64)
    shape = torch.from_numpy(np.tile(beta.astype(np.float32), (T, 1)))
    zero = torch.zeros(T, 3)
    opt = torch.optim.Adam([{"params": [rot], "lr": 0.05}, {"params": [pose], "lr": 0.02}])
    for it in range(int(iterations)):
        opt.zero_grad(set_to_none=True)
        _, J = HandFK.apply(kin, pose, shape, rot, zero)
        loss = (((J - J[:, :1]) - target).pow(2).sum(-1).mean(-1) * seen).mean() + 1e-4 * pose.pow(2).mean()
        loss.backward()
        opt.step()
    return pose.detach().double().numpy(), rot.detach().double().numpy()
