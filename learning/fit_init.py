"""The global fit's start from the observations alone (:func:`default_init`): head facing the camera at the depth
its landmarks' spread implies, the hand by inverse kinematics from 3D keypoints when there are any."""

import numpy as np
import torch

from decafsim.errors import ShapeError

from .fitting_terms import HandFK

__all__ = ["default_init"]


def default_init(inputs, model, hand_model, *, ik_iterations: int = 150):
    """A start for :func:`~decafsim.learning.fitting.fit_sequence` from the observations alone.

    Head: zero shape and expression, rotated to face the camera (its +Z towards the camera, +Y up in
    the image), its landmark centroid on the ray through the observed landmarks' mean at the depth
    where the template's landmark spread [m] projects to the observed spread [px] (z = f s_3D / s_2D).
    Hand: zero shape; with ``inputs.hand_keypoints3d`` (wrist-relative 3D keypoints, MediaPipe's
    world landmarks in the paper) pose and rotation by inverse kinematics (``ik_iterations`` Adam steps
    on :class:`HandFK`, as the paper's optional step), else the flat rest hand; its keypoint centroid
    on the ray through the observed hand keypoints' mean, at the face's depth (the hand touches it).
    """
    from decafsim.assets.hand import matrix_to_axis_angle
    from decafsim.assets.head_model import axis_angle_to_matrix

    from .fit_params import FitParams

    T = inputs.frame_count
    p = FitParams(head_shape=np.zeros(model.shape_count), head_expression=np.zeros((T, model.expression_count)),
                  head_jaw=np.zeros((T, 3)), head_rotation=np.zeros((T, 3)), head_translation=np.zeros((T, 3)),
                  hand_pose=np.zeros((T, 45)), hand_shape=np.zeros(hand_model.shape_count), hand_rotation=np.zeros((T, 3)),
                  hand_translation=np.zeros((T, 3)), displacement=np.asarray(inputs.displacement0, np.float64))
    lms = model.v_template[np.asarray(inputs.face_landmark_indices)].astype(np.float64)
    lm, J0 = lms.mean(0), model.joints[0].astype(np.float64)
    if getattr(inputs, "hand_keypoints3d", None) is not None:
        p.hand_pose, p.hand_rotation = _hand_ik(hand_model, np.asarray(inputs.hand_keypoints3d, np.float64), ik_iterations)
    for t in range(T):
        Rwc, twc = inputs.world_to_camera[t][:3, :3], inputs.world_to_camera[t][:3, 3]
        fwd, up = Rwc.T @ [0.0, 0.0, 1.0], Rwc.T @ [0.0, -1.0, 0.0]
        z = -fwd
        y = up - z * (up @ z)
        y /= np.linalg.norm(y)
        p.head_rotation[t] = matrix_to_axis_angle(np.stack([np.cross(y, z), y, z], axis=1))
        Kinv, f = np.linalg.inv(inputs.camera_K[t]), float(inputs.camera_K[t][0, 0])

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
        hk, okh = inputs.hand_keypoints2d[t], seen(inputs.hand_keypoints2d[t], inputs.hand_confidence[t])
        J = hand_model.forward64(p.hand_pose[t], None, p.hand_rotation[t], None)[1]
        sel = okh if okh is not None else np.ones(21, bool)
        uv = hk[sel].mean(0) if okh is not None else centre
        p.hand_translation[t] = point_at(uv, depth) - J[sel].mean(0)
    return p


def _hand_ik(hand_model, keypoints3d, iterations):
    """Pose [T, 45] and rotation [T, 3] whose wrist-relative keypoints match ``keypoints3d`` [T, 21, 3] (Adam, HandFK)."""
    from decafsim.assets.hand_kinematics import HandKinematics

    T = len(keypoints3d)
    if keypoints3d.shape != (T, 21, 3):
        raise ShapeError(f"default_init: hand_keypoints3d has shape {list(keypoints3d.shape)}, expected [T, 21, 3]")
    kin = HandKinematics(hand_model, batch_size=T, device="cpu", requires_grad=True)
    target = torch.from_numpy((keypoints3d - keypoints3d[:, :1]).astype(np.float32))
    pose = torch.zeros(T, 45, requires_grad=True)
    rot = torch.zeros(T, 3, requires_grad=True)
    shape = torch.zeros(T, max(hand_model.shape_count, 0))
    zero = torch.zeros(T, 3)
    opt = torch.optim.Adam([{"params": [rot], "lr": 0.05}, {"params": [pose], "lr": 0.02}])
    for it in range(int(iterations)):
        opt.zero_grad(set_to_none=True)
        _, J = HandFK.apply(kin, pose, shape, rot, zero)
        loss = ((J - J[:, :1]) - target).pow(2).sum(-1).mean() + 1e-4 * pose.pow(2).mean()
        loss.backward()
        opt.step()
    return pose.detach().double().numpy(), rot.detach().double().numpy()
