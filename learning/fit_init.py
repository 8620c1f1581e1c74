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
    Ks, Es = np.asarray(inputs.camera_K, np.float64), np.asarray(inputs.world_to_camera, np.float64)

    def seen(kp, conf):
        ok = (np.asarray(conf) > 0) & np.isfinite(kp).all(-1)
        return ok if ok.sum() >= 2 else None

    def point_at(t, uv, depth):
        Rwc, twc = Es[t, :3, :3], Es[t, :3, 3]
        return Rwc.T @ (depth * (np.linalg.inv(Ks[t]) @ np.array([uv[0], uv[1], 1.0])) - twc)

    # the head: a coarse pose per frame, then one Levenberg-Marquardt solve over every frame with >= 4 landmarks
    depth, lm_seen = np.full(T, 0.6), []
    centre = np.tile([inputs.image_size[0] / 2, inputs.image_size[1] / 2], (T, 1)).astype(np.float64)
    for t in range(T):
        Rwc = Es[t, :3, :3]
        fwd, up = Rwc.T @ [0.0, 0.0, 1.0], Rwc.T @ [0.0, -1.0, 0.0]
        z = -fwd
        y = up - z * (up @ z)
        y /= np.linalg.norm(y)
        p.head_rotation[t] = matrix_to_axis_angle(np.stack([np.cross(y, z), y, z], axis=1))
        fk, ok = inputs.face_keypoints2d[t], seen(inputs.face_keypoints2d[t], inputs.face_confidence[t])
        if ok is not None:
            s2 = np.sqrt(((fk[ok] - fk[ok].mean(0)) ** 2).sum(-1).mean())
            s3 = np.sqrt((((lms[ok] - lms[ok].mean(0))[:, :2]) ** 2).sum(-1).mean())  # the face seen from the front
            depth[t] = float(np.clip(float(Ks[t, 0, 0]) * s3 / max(s2, 1e-6), 0.1, 10.0))
            centre[t] = fk[ok].mean(0)
        lm_seen.append(ok)
        lm_ok = lms[ok].mean(0) if ok is not None else lm
        R0 = axis_angle_to_matrix(p.head_rotation[t])
        p.head_translation[t] = point_at(t, centre[t], depth[t]) - R0 @ (lm_ok - J0) - J0
    solve = [t for t in range(T) if lm_seen[t] is not None and lm_seen[t].sum() >= 4 and pose_iterations > 0]
    if solve:
        w = np.stack([np.asarray(inputs.face_confidence[t], np.float64) * lm_seen[t] for t in solve])
        kp = np.nan_to_num(np.asarray(inputs.face_keypoints2d, np.float64)[solve])
        n = len(solve)
        R, tr, _ = _rigid_pose_lm(np.broadcast_to(lms - J0, (n,) + lms.shape), np.broadcast_to(J0, (n, 3)), Ks[solve],
                                  Es[solve], kp, w, axis_angle_to_matrix(p.head_rotation[solve]),
                                  p.head_translation[solve], pose_iterations)
        for k, t in enumerate(solve):
            p.head_rotation[t], p.head_translation[t] = matrix_to_axis_angle(R[k]), tr[k]
            ok = lm_seen[t]
            world = (lms[ok] - J0) @ R[k].T + J0 + tr[k]
            depth[t] = float(np.mean(world @ Es[t, :3, :3].T + Es[t, :3, 3], axis=0)[2])
    # the hand: its keypoints' centroid on their ray at the face's depth, then one solve over every frame with >= 4
    # keypoints whose place on the hand the start knows, from the IK's rotation or the 24 cube rotations
    problems = []
    for t in range(T):
        hk, okh = inputs.hand_keypoints2d[t], seen(inputs.hand_keypoints2d[t], inputs.hand_confidence[t])
        Jr = rest_hand[t]  # the hand turns rigidly about its wrist Jr[0]
        J = (Jr - Jr[0]) @ axis_angle_to_matrix(p.hand_rotation[t]).T + Jr[0]
        sel = okh if okh is not None else np.ones(21, bool)
        uv = hk[sel].mean(0) if okh is not None else centre[t]
        p.hand_translation[t] = point_at(t, uv, depth[t]) - J[sel].mean(0)
        known = np.ones(21, bool) if ik[t] else np.isin(np.arange(21), PALM_KEYPOINTS)
        w = np.asarray(inputs.hand_confidence[t], np.float64) * (okh if okh is not None else False) * known
        if np.count_nonzero(w) >= 4 and pose_iterations > 0:
            problems.append((t, w, [p.hand_rotation[t]] if ik[t] else list(_ROTATION_STARTS),
                             p.hand_translation[t] + J[sel].mean(0)))
    best = _hand_poses(rest_hand, Ks, Es, inputs.hand_keypoints2d, problems, pose_iterations)
    # the previous frame's solution as one more start (the turn seldom jumps between frames)
    again = [(t, w, [best[t - 1][0]], c) for t, w, _, c in problems if not ik[t] and t - 1 in best]
    for t, (r, tr, e) in _hand_poses(rest_hand, Ks, Es, inputs.hand_keypoints2d, again, pose_iterations).items():
        if e < best[t][2]:
            best[t] = (r, tr, e)
    for t, (r, tr, _) in best.items():
        p.hand_rotation[t], p.hand_translation[t] = r, tr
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


def _hand_poses(rest_hand, Ks, Es, keypoints2d, problems, iterations) -> dict:
    """The hand's rigid pose in several frames at once: ``problems`` [(frame t, weights [21], starts [axis-angle],
    centre [3] world [m])] -> {t: (rotation [3] axis-angle about the wrist [rad], translation [3] [m], weighted squared
    reprojection error [px^2])}, the best of each frame's starts (:func:`_hand_pose`'s solve, one
    :func:`_rigid_pose_lm` over every (frame, start) pair)."""
    from decafsim.assets.hand import matrix_to_axis_angle
    from decafsim.assets.head_model import axis_angle_to_matrix

    if not problems:
        return {}
    frame, X, pivot, K, E, kp, w, R, t = [], [], [], [], [], [], [], [], []
    n = max(int(np.count_nonzero(weights)) for _, weights, _, _ in problems)  # the used keypoints, padded to n
    for f, weights, starts, centre in problems:
        offsets, pv = rest_hand[f] - rest_hand[f][0], rest_hand[f][0]
        use = np.flatnonzero(weights > 0)
        c = (weights[use, None] * offsets[use]).sum(0) / weights[use].sum()
        pad = lambda a: np.concatenate([a, np.zeros((n - len(use),) + a.shape[1:])])  # noqa: E731  weight 0
        Xf, kf, wf = pad(offsets[use]), pad(np.asarray(keypoints2d[f], np.float64)[use]), pad(weights[use])
        for Rk in axis_angle_to_matrix(np.asarray(starts, np.float64).reshape(-1, 3)):
            frame.append(f)
            X.append(Xf), pivot.append(pv), K.append(Ks[f]), E.append(Es[f]), kp.append(kf), w.append(wf)
            R.append(Rk), t.append(centre - Rk @ c - pv)
    R, t, err = _rigid_pose_lm(np.stack(X), np.stack(pivot), np.stack(K), np.stack(E), np.stack(kp), np.stack(w),
                               np.stack(R), np.stack(t), iterations)
    out = {}
    for k, f in enumerate(frame):
        if f not in out or err[k] < out[f][2]:
            out[f] = (matrix_to_axis_angle(R[k]), t[k], float(err[k]))
    return out


def _hand_pose(offsets, pivot, K, world_to_camera, keypoints, weights, starts, centre, iterations):
    """The hand's (rotation [3] axis-angle about the wrist [rad], translation [3] [m]) whose keypoints ``pivot`` +
    R ``offsets`` + t ([21, 3], ``offsets`` relative to the wrist ``pivot`` at rotation zero) project onto
    ``keypoints`` [21, 2] px with ``weights`` [21]: :func:`_rigid_pose_lm` from every rotation in ``starts``
    at once, each with the keypoints' weighted centroid placed at ``centre`` [3] world [m], and the pose of least
    reprojection error kept. Several starts because a hand seen from one view fits a mirrored palm nearly as well
    as the true one, and a start facing the wrong way stays in that valley."""
    rest = (np.asarray(offsets, np.float64) + pivot)[None]
    r, t, _ = _hand_poses(rest, np.asarray(K)[None], np.asarray(world_to_camera)[None], np.asarray(keypoints)[None],
                          [(0, np.asarray(weights, np.float64), starts, np.asarray(centre, np.float64))], iterations)[0]
    return r, t


def _rigid_pose_lm(X, pivot, K, world_to_camera, keypoints, weights, R, t, iterations):
    """Levenberg-Marquardt on S rigid poses at once, with the analytic Jacobian: rotations R [S, 3, 3] and translations
    t [S, 3] [m] such that the points R ``X`` + ``pivot`` + t (``X`` [S, N, 3] relative to ``pivot`` [S, 3]) project
    through ``K`` [S, 3, 3], ``world_to_camera`` [S, 4, 4] onto ``keypoints`` [S, N, 2] px, weighted by ``weights``
    [S, N] >= 0 (0: the point is not used). Rotation updates left-multiply (R <- exp(d) R); per pose, a step that
    raises the error or puts a used point behind the camera is refused and its damping raised. Returns (R, t,
    weighted squared error [S] [px^2], inf for a pose with a used point behind the camera)."""
    from decafsim.assets.head_model import axis_angle_to_matrix

    X, pivot, K, E = (np.asarray(a, np.float64) for a in (X, pivot, K, world_to_camera))
    keypoints, weights = np.asarray(keypoints, np.float64), np.asarray(weights, np.float64)
    Rwc, twc, sw, used = E[:, :3, :3], E[:, :3, 3], np.sqrt(weights)[..., None], weights > 0

    def evaluate(R, t):
        xc = np.einsum("sij,snj->sni", Rwc, np.einsum("sij,snj->sni", R, X) + (pivot + t)[:, None]) + twc[:, None]
        uvw = np.einsum("snj,sij->sni", xc, K)
        z = uvw[..., 2:3]
        z = np.where(np.abs(z) > 1e-9, z, 1e-9)
        r = (uvw[..., :2] / z - keypoints) * sw  # [S, N, 2]
        e = np.where(np.where(used, xc[..., 2], np.inf).min(axis=1) > 1e-6, (r ** 2).sum((1, 2)), np.inf)
        return r, e, uvw, z

    S = len(R)
    r, e, uvw, z = evaluate(R, t)
    damping = np.full(S, 1e-3)
    for _ in range(int(iterations)):
        # d uv / d xc = (K[:2] - uv K[2]) / w ; d xc / d omega = -Rwc [R X]x ; d xc / d t = Rwc
        uv = uvw[..., :2] / z
        duv = (K[:, None, :2] - uv[..., None] * K[:, None, None, 2]) / z[..., None]  # [S, N, 2, 3]
        duv = np.einsum("snak,skj->snaj", duv, Rwc) * sw[..., None]
        RX = np.einsum("sij,snj->sni", R, X)
        cross = np.zeros(RX.shape + (3,))  # -[RX]x
        cross[..., 0, 1], cross[..., 0, 2], cross[..., 1, 2] = RX[..., 2], -RX[..., 1], RX[..., 0]
        cross[..., 1, 0], cross[..., 2, 0], cross[..., 2, 1] = -RX[..., 2], RX[..., 1], -RX[..., 0]
        Jac = np.concatenate([np.einsum("snaj,snjk->snak", duv, cross), duv], axis=-1).reshape(S, -1, 6)
        A, g = np.einsum("smi,smj->sij", Jac, Jac), np.einsum("smi,sm->si", Jac, r.reshape(S, -1))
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
    iterations leave 0.04-1.0 mm of keypoint error (~0.35 s a 30-frame episode on one core); 150 Adam steps on the
    same loss leave 10-21 mm, and Adam needs 2,000 for 0.04-1.1 mm.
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
