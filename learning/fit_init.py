"""The global fit's start from the observations alone (:func:`default_init`): the head's pose from its landmarks and
the hand's from its palm keypoints (perspective-n-point solves, :func:`_rigid_pose_lm`), the hand's pose by inverse
kinematics from 3D keypoints when there are any."""

import numpy as np
import torch

from decafsim.errors import ShapeError

from .fitting_terms import HandFK

__all__ = ["default_init"]


def default_init(inputs, model, hand_model, *, ik_iterations: int = 200, pose_iterations: int = 30):
    """A start for :func:`~decafsim.learning.fitting.fit_sequence` from the observations alone.

    Head: the identity ``inputs.head_shape`` when known (else zero shape), zero expression. Its pose per frame
    is the perspective-n-point solution on the observed landmarks: a coarse start facing the camera (its +Z
    towards the camera, +Y up in the image) with its landmark centroid on the ray through the landmarks' mean,
    at the depth where the template's landmark spread [m] projects to the observed spread [px] (z = f s_3D /
    s_2D), then ``pose_iterations`` Levenberg-Marquardt steps on the six pose parameters minimising the
    confidence-weighted reprojection error of the rigid template landmarks (:func:`_rigid_pose_lm`). The
    coarse start alone is off by the head's turn (up to ~0.6 rad in generated data) and leaves the fit in a
    valley where rotation and translation trade against each other.
    Hand: the identity ``inputs.hand_shape`` when known (else zero shape); with ``inputs.hand_keypoints3d``
    (wrist-relative 3D keypoints, MediaPipe's world landmarks in the paper) pose and rotation by inverse
    kinematics (at most ``ik_iterations`` L-BFGS iterations on :class:`HandFK`, as the paper's optional step), else
    the flat rest hand. Its rotation and translation per frame are then the perspective-n-point solution
    (:func:`_hand_pose`) on the observed keypoints whose place on the hand the start knows: all 21 when the
    pose came from 3D keypoints, else the six palm points (:data:`PALM_KEYPOINTS`), which move with the wrist
    alone, so that the known hand size fixes the depth. A frame with fewer than four such keypoints puts the
    hand's keypoint centroid on the ray through the observed hand keypoints' mean, at the depth of the face's
    landmarks (the hand touches it).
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
    ik = np.zeros(T, bool)  # frames whose hand pose came from 3D keypoints
    if getattr(inputs, "hand_keypoints3d", None) is not None:
        k3 = np.asarray(inputs.hand_keypoints3d, np.float64)
        p.hand_pose, p.hand_rotation = _hand_ik(hand_model, k3, ik_iterations, hand_shape)
        ik = np.isfinite(k3).all(axis=(1, 2))
    rest_hand = hand_model.forward64_batch(p.hand_pose, hand_shape)[1]  # [T, 21, 3], each frame's pose unrotated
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
            w = np.asarray(inputs.face_confidence[t], np.float64) * ok
            R, tr, _ = _rigid_pose_lm((lms - J0)[w > 0], J0, K, E, fk[w > 0], w[w > 0],
                                      axis_angle_to_matrix(p.head_rotation[t])[None], p.head_translation[t][None],
                                      pose_iterations)
            R, p.head_translation[t] = R[0], tr[0]
            p.head_rotation[t] = matrix_to_axis_angle(R)
            depth = float(np.mean(((lms[ok] - J0) @ R.T + J0 + p.head_translation[t]) @ Rwc.T + twc, axis=0)[2])
        hk, okh = inputs.hand_keypoints2d[t], seen(inputs.hand_keypoints2d[t], inputs.hand_confidence[t])
        Jr = rest_hand[t]  # the hand turns rigidly about its wrist Jr[0]
        J = (Jr - Jr[0]) @ axis_angle_to_matrix(p.hand_rotation[t]).T + Jr[0]
        sel = okh if okh is not None else np.ones(21, bool)
        uv = hk[sel].mean(0) if okh is not None else centre
        p.hand_translation[t] = point_at(uv, depth) - J[sel].mean(0)
        known = np.ones(21, bool) if ik[t] else np.isin(np.arange(21), PALM_KEYPOINTS)
        w = np.asarray(inputs.hand_confidence[t], np.float64) * (okh if okh is not None else False) * known
        if np.count_nonzero(w) >= 4 and pose_iterations > 0:
            starts = [p.hand_rotation[t]] if ik[t] else [*_ROTATION_STARTS] + ([p.hand_rotation[t - 1]] if t else [])
            p.hand_rotation[t], p.hand_translation[t] = _hand_pose(Jr - Jr[0], Jr[0], K, E, hk, w, starts,
                                                                   p.hand_translation[t] + J[sel].mean(0),
                                                                   int(pose_iterations))
    return p


def _octahedral_rotations():
    """The 24 rotations of the cube, as axis-angle [24, 3]: starts spread over SO(3) (no two closer than 90 deg)."""
    from itertools import permutations, product

    from decafsim.assets.hand import matrix_to_axis_angle

    out = []
    for perm in permutations(range(3)):
        for signs in product((1.0, -1.0), repeat=3):
            R = np.zeros((3, 3))
            R[np.arange(3), perm] = signs
            if np.linalg.det(R) > 0:
                out.append(matrix_to_axis_angle(R))
    return np.array(out)


PALM_KEYPOINTS = (0, 1, 5, 9, 13, 17)
"""MediaPipe keypoints of the wrist and the five finger bases (thumb CMC, index to pinky MCP): MANO joints whose
parent is the wrist, so their places depend on the hand's shape and global rotation only, not on its pose."""
_ROTATION_STARTS = _octahedral_rotations()


def _hand_pose(offsets, pivot, K, world_to_camera, keypoints, weights, starts, centre, iterations):
    """The hand's (rotation [3] axis-angle about the wrist [rad], translation [3] [m]) whose keypoints ``pivot`` +
    R ``offsets`` + t ([21, 3], ``offsets`` relative to the wrist ``pivot`` at rotation zero) project onto
    ``keypoints`` [21, 2] px with ``weights`` [21]: :func:`_rigid_pose_lm` from every rotation in ``starts``
    at once, each with the keypoints' weighted centroid placed at ``centre`` [3] world [m], and the pose of least
    reprojection error kept. Several starts because a hand seen from one view fits a mirrored palm nearly as well
    as the true one, and a start facing the wrong way stays in that valley."""
    from decafsim.assets.hand import matrix_to_axis_angle
    from decafsim.assets.head_model import axis_angle_to_matrix

    use = weights > 0
    c = (weights[use, None] * offsets[use]).sum(0) / weights[use].sum()
    R = axis_angle_to_matrix(np.asarray(starts, np.float64))
    t = centre - R @ c - pivot
    R, t, err = _rigid_pose_lm(offsets[use], pivot, K, world_to_camera, keypoints[use], weights[use], R, t, iterations)
    b = int(np.argmin(err))
    return matrix_to_axis_angle(R[b]), t[b]


def _rigid_pose_lm(X, pivot, K, world_to_camera, keypoints, weights, R, t, iterations):
    """Levenberg-Marquardt on S rigid poses at once, with the analytic Jacobian: rotations R [S, 3, 3] and translations
    t [S, 3] [m] such that the points R ``X`` + ``pivot`` + t (``X`` [N, 3] relative to the pivot) project through K,
    ``world_to_camera`` onto ``keypoints`` [N, 2] px, weighted by ``weights`` [N] > 0. Rotation updates left-multiply
    (R <- exp(d) R); per pose, a step that raises the error or puts a point behind the camera is refused and its
    damping raised. Returns (R, t, weighted squared error [S] [px^2], inf for a pose with a point behind the camera)."""
    from decafsim.assets.head_model import axis_angle_to_matrix

    Rwc, twc, sw = world_to_camera[:3, :3], world_to_camera[:3, 3], np.sqrt(weights)[None, :, None]

    def evaluate(R, t):
        xc = np.einsum("ij,snj->sni", Rwc, np.einsum("sij,nj->sni", R, X) + pivot + t[:, None]) + twc
        uvw = xc @ K.T
        z = uvw[..., 2:3]
        z = np.where(np.abs(z) > 1e-9, z, 1e-9)
        r = (uvw[..., :2] / z - keypoints) * sw  # [S, N, 2]
        e = np.where(np.min(xc[..., 2], axis=1) > 1e-6, (r ** 2).sum((1, 2)), np.inf)
        return r, e, uvw, z

    r, e, uvw, z = evaluate(R, t)
    damping = np.full(len(R), 1e-3)
    for _ in range(int(iterations)):
        # d uv / d xc = (K[:2] - uv K[2]) / w ; d xc / d omega = -Rwc [R X]x ; d xc / d t = Rwc
        uv = uvw[..., :2] / z
        duv = (K[None, None, :2] - uv[..., None] * K[2][None, None, None]) / z[..., None]  # [S, N, 2, 3]
        duv = np.einsum("snak,kj->snaj", duv, Rwc) * sw[..., None]
        RX = np.einsum("sij,nj->sni", R, X)
        cross = np.zeros(RX.shape + (3,))  # -[RX]x
        cross[..., 0, 1], cross[..., 0, 2], cross[..., 1, 2] = RX[..., 2], -RX[..., 1], RX[..., 0]
        cross[..., 1, 0], cross[..., 2, 0], cross[..., 2, 1] = -RX[..., 2], RX[..., 1], -RX[..., 0]
        Jac = np.concatenate([np.einsum("snaj,snjk->snak", duv, cross), duv], axis=-1).reshape(len(R), -1, 6)
        A, g = np.einsum("smi,smj->sij", Jac, Jac), np.einsum("smi,sm->si", Jac, r.reshape(len(R), -1))
        step = np.linalg.solve(A + damping[:, None, None] * (np.diagonal(A, axis1=1, axis2=2)[:, :, None] * np.eye(6)
                                                             + 1e-12 * np.eye(6)), -g[..., None])[..., 0]
        Rn = axis_angle_to_matrix(step[:, :3]) @ R
        tn = t + step[:, 3:]
        rn, en, uvwn, zn = evaluate(Rn, tn)
        ok = en < e
        R, t, r, uvw, z = (np.where(ok.reshape((-1,) + (1,) * (a.ndim - 1)), an, a)
                           for a, an in ((R, Rn), (t, tn), (r, rn), (uvw, uvwn), (z, zn)))
        e = np.where(ok, en, e)
        damping = np.clip(np.where(ok, damping / 3, damping * 5), 1e-9, 1e8)
    return R, t, e


def _hand_ik(hand_model, keypoints3d, iterations, shape=None):
    """Pose [T, 45] and rotation [T, 3] whose wrist-relative keypoints match ``keypoints3d`` [T, 21, 3]; frames without
    them (NaN: the hand not detected) keep the flat rest hand.

    L-BFGS (strong Wolfe line search, at most ``iterations`` iterations) on the frames' mean squared keypoint error plus
    1e-4 |theta|^2 [rad^2], through :class:`HandFK` with the keypoints-only kinematics. The frames are independent and
    share only the line search, so a converged frame's solution does not depend on the others (within 0.05 mm at 200
    iterations, 0.4 mm at 100: tests/test_fit_start.py). On exact keypoints of the paper preset's test episodes 100
    iterations leave 0.04-1.0 mm of keypoint error (~0.35 s a 30-frame episode on one core); the 150 Adam steps used
    before left 10-21 mm, and Adam needed 2,000 for 0.04-1.1 mm.
    """
    from decafsim.assets.hand_kinematics import HandKinematics

    T = len(keypoints3d)
    if keypoints3d.shape != (T, 21, 3):
        raise ShapeError(f"default_init: hand_keypoints3d has shape {list(keypoints3d.shape)}, expected [T, 21, 3]")
    kin = HandKinematics(hand_model, batch_size=T, device="cpu", requires_grad=True, keypoints_only=True)
    seen = torch.from_numpy(np.isfinite(keypoints3d).all(axis=(1, 2)))  # frames the detector reported the hand in
    target = torch.from_numpy(np.nan_to_num(keypoints3d - keypoints3d[:, :1]).astype(np.float32))
    pose = torch.zeros(T, 45, requires_grad=True)
    rot = torch.zeros(T, 3, requires_grad=True)
    beta = np.zeros(max(hand_model.shape_count, 0)) if shape is None else np.asarray(shape, np.float64)
    shape = torch.from_numpy(np.tile(beta.astype(np.float32), (T, 1)))
    zero = torch.zeros(T, 3)
    opt = torch.optim.LBFGS([rot, pose], lr=1.0, max_iter=int(iterations), history_size=20,
                            line_search_fn="strong_wolfe", tolerance_grad=1e-12, tolerance_change=1e-14)

    def closure():
        opt.zero_grad(set_to_none=True)
        _, J = HandFK.apply(kin, pose, shape, rot, zero)
        loss = (((J - J[:, :1]) - target).pow(2).sum(-1).mean(-1) * seen).mean() + 1e-4 * pose.pow(2).mean()
        loss.backward()
        return loss

    if int(iterations) > 0:
        opt.step(closure)
    return pose.detach().double().numpy(), rot.detach().double().numpy()
