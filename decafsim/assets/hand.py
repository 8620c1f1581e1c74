"""A MANO-like parametric hand: 16-joint skeleton, linear blend skinning and a capsule SDF.

``HandModel.forward(pose, shape, rotation, translation) -> HandPose`` is the NumPy
reference (float64 inside); :class:`decafsim.assets.hand_kinematics.HandKinematics` evaluates the
same model with Warp kernels, batched and differentiable. The same class holds the
embedded default hand (:func:`default_hand`) and MANO model files
(:func:`decafsim.io.mano.load_mano`).

Layouts:

- MANO joints (16): 0 wrist, 1-3 index (MCP, PIP, DIP), 4-6 middle, 7-9 pinky, 10-12 ring,
  13-15 thumb (CMC, MCP, IP). ``pose`` [45] is the axis-angle [rad] of joints 1..15, each in
  its parent's frame, which at rest is the model frame (MANO's convention); pose 0 is the
  rest (flat) hand.
- Keypoints (21, MediaPipe order): 0 wrist; thumb 1-4 CMC, MCP, IP, TIP; index 5-8 MCP, PIP,
  DIP, TIP; middle 9-12; ring 13-16; pinky 17-20. A TIP is a skin vertex
  (``tip_vertex_ids``), the point where the finger ends along its distal bone, as MANO's
  fingertip vertices are.
- Embedded hand frame (MANO's orientation, origin at the wrist): fingers along -X, palm
  facing -Y, thumb on the +Z side, metres. ``rotation`` turns the hand about its wrist
  joint, then ``translation`` [m] is added (as MANO / smplx do).
"""

import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..errors import AssetError, ShapeError
from .head_model import axis_angle_to_matrix

__all__ = [
    "HandModel", "HandPose", "default_hand", "pointing_pose", "fist_pose", "open_pose", "align_fingertip",
    "mirror_pose", "matrix_to_axis_angle", "FINGER_NAMES", "KEYPOINT_SOURCE",
]

FINGER_NAMES = ("thumb", "index", "middle", "ring", "pinky")
#: Per MediaPipe keypoint: the MANO joint it is (>= 0) or -1 - finger for a skin tip vertex.
KEYPOINT_SOURCE = np.array([0, 13, 14, 15, -1, 1, 2, 3, -2, 4, 5, 6, -3, 10, 11, 12, -4, 7, 8, 9, -5], np.int32)
_TIP_KEYPOINT = {"thumb": 4, "index": 8, "middle": 12, "ring": 16, "pinky": 20}


@dataclass
class HandPose:
    """One posed hand [m] (float32).

    Attributes:
        vertices: skinned mesh [vertex_count, 3].
        joints: 21 keypoints in MediaPipe order [21, 3] (tips are skin vertices).
        capsule_a, capsule_b: capsule end points [capsule_count, 3].
        capsule_radius: radius at each end [capsule_count, 2].
    """

    vertices: np.ndarray
    joints: np.ndarray
    capsule_a: np.ndarray
    capsule_b: np.ndarray
    capsule_radius: np.ndarray


def _as(name, a, shape, dtype, source):
    a = np.asarray(a)
    if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape)):
        want = "[" + ", ".join("n" if s is None else str(s) for s in shape) + "]"
        raise ShapeError(f"HandModel ({source}): {name} has shape {list(a.shape)}, expected {want}.")
    return np.ascontiguousarray(a, dtype)


@dataclass(kw_only=True)
class HandModel:
    """A MANO-layout hand (see the module docstring for joint, keypoint and frame conventions).

    Attributes:
        v_template: rest vertices [m], float32 [vertex_count, 3].
        faces: triangles, int32 [face_count, 3], counter-clockwise seen from outside.
        weights: skinning weights, float32 [vertex_count, 16], rows sum to 1.
        parents: int32 [16], parent joint (-1 for the wrist), parents before children.
        joints_rest: rest joints [m], float32 [16, 3].
        shapedirs: shape blendshapes [m per unit], float32 [vertex_count, 3, shape_count].
        joint_shapedirs: joint offsets [m per unit], float32 [16, 3, shape_count]; computed as
            ``J_regressor @ shapedirs`` when None and a regressor is given, else zeros.
        J_regressor: float32 [16, vertex_count] or None (MANO files).
        tip_vertex_ids: int32 [5], skin tip vertex of thumb, index, middle, ring, pinky.
        capsule_joint_pairs: int32 [capsule_count, 2], keypoint indices (21 layout) of each capsule.
        capsule_radius: float32 [capsule_count, 2], radius [m] at each end at shape 0.
        capsule_radius_shapedirs: float32 [capsule_count, 2, shape_count] [m per unit] or None (zeros).
        posedirs: float32 [vertex_count, 3, 135] pose correctives (MANO) or None.
        hands_components: float32 [k, 45] MANO pose PCA basis or None; hands_mean: float32 [45] or None.
        sdf_smooth: soft-minimum width [m] of the capsule union the skin was built for.
        side: "right" or "left".
        source: "embedded" or the model file path.
    """

    v_template: np.ndarray
    faces: np.ndarray
    weights: np.ndarray
    parents: np.ndarray
    joints_rest: np.ndarray
    shapedirs: np.ndarray
    tip_vertex_ids: np.ndarray
    capsule_joint_pairs: np.ndarray
    capsule_radius: np.ndarray
    joint_shapedirs: np.ndarray | None = None
    J_regressor: np.ndarray | None = None
    capsule_radius_shapedirs: np.ndarray | None = None
    posedirs: np.ndarray | None = None
    hands_components: np.ndarray | None = None
    hands_mean: np.ndarray | None = None
    sdf_smooth: float = 0.0025
    side: str = "right"
    source: str = "embedded"
    _chain: np.ndarray = field(default=None, init=False, repr=False)
    _skin_plan: tuple = field(default=None, init=False, repr=False, compare=False)  # (weights, plan) of _skin

    def __post_init__(self):
        src = self.source
        self.v_template = _as("v_template", self.v_template, (None, 3), np.float32, src)
        n = len(self.v_template)
        self.faces = _as("faces", self.faces, (None, 3), np.int32, src)
        self.parents = _as("parents", self.parents, (16,), np.int32, src)
        self.weights = _as("weights", self.weights, (n, 16), np.float32, src)
        self.joints_rest = _as("joints_rest", self.joints_rest, (16, 3), np.float32, src)
        self.shapedirs = _as("shapedirs", self.shapedirs, (n, 3, None), np.float32, src)
        S = self.shapedirs.shape[2]
        if self.J_regressor is not None:
            self.J_regressor = _as("J_regressor", self.J_regressor, (16, n), np.float32, src)
        if self.joint_shapedirs is None:
            self.joint_shapedirs = (np.einsum("jv,vck->jck", self.J_regressor.astype(np.float64), self.shapedirs)
                                    if self.J_regressor is not None else np.zeros((16, 3, S)))
        self.joint_shapedirs = _as("joint_shapedirs", self.joint_shapedirs, (16, 3, S), np.float32, src)
        self.tip_vertex_ids = _as("tip_vertex_ids", self.tip_vertex_ids, (5,), np.int32, src)
        self.capsule_joint_pairs = _as("capsule_joint_pairs", self.capsule_joint_pairs, (None, 2), np.int32, src)
        C = len(self.capsule_joint_pairs)
        self.capsule_radius = _as("capsule_radius", self.capsule_radius, (C, 2), np.float32, src)
        if self.capsule_radius_shapedirs is None:
            self.capsule_radius_shapedirs = np.zeros((C, 2, S))
        self.capsule_radius_shapedirs = _as("capsule_radius_shapedirs", self.capsule_radius_shapedirs, (C, 2, S),
                                            np.float32, src)
        if self.posedirs is not None:
            self.posedirs = _as("posedirs", self.posedirs, (n, 3, 135), np.float32, src)
        if self.hands_components is not None:
            self.hands_components = _as("hands_components", self.hands_components, (None, 45), np.float32, src)
        if self.hands_mean is not None:
            self.hands_mean = _as("hands_mean", self.hands_mean, (45,), np.float32, src)
        if self.side not in ("right", "left"):
            raise ShapeError(f"HandModel ({src}): side is {self.side!r}, expected 'right' or 'left'.")
        for name, idx, bound in (("faces", self.faces, n), ("tip_vertex_ids", self.tip_vertex_ids, n),
                                 ("capsule_joint_pairs", self.capsule_joint_pairs, 21)):
            bad = np.argwhere((idx < 0) | (idx >= bound))
            if len(bad):
                raise ShapeError(f"HandModel ({src}): {name} entry {tuple(int(x) for x in bad[0])} = "
                                 f"{int(idx[tuple(bad[0])])} is outside [0, {bound}).")
        if self.parents[0] != -1 or np.any(self.parents[1:] >= np.arange(1, 16)) or np.any(self.parents[1:] < 0):
            raise ShapeError(f"HandModel ({src}): parents {self.parents.tolist()} are not a tree rooted at joint 0 "
                             f"with parents before children.")
        chain = np.full((16, 5), -1, np.int32)
        for j in range(16):
            path = [j]
            while self.parents[path[-1]] >= 0:
                path.append(int(self.parents[path[-1]]))
            if len(path) > 5:
                raise ShapeError(f"HandModel ({src}): joint {j} is {len(path)} joints deep; at most 5 are supported.")
            chain[j, : len(path)] = path[::-1]
        self._chain = chain

    @property
    def vertex_count(self) -> int:
        return len(self.v_template)

    @property
    def shape_count(self) -> int:
        return self.shapedirs.shape[2]

    @property
    def capsule_count(self) -> int:
        return len(self.capsule_joint_pairs)

    @property
    def joint_chain(self) -> np.ndarray:
        """int32 [16, 5]: each joint's ancestors from the wrist to itself, padded with -1."""
        return self._chain

    # ------------------------------------------------------------------ parameters
    def check_parameters(self, pose=None, shape=None, rotation=None, translation=None):
        """Validated float64 parameters (pose [45], shape [shape_count], rotation [3], translation [3]).

        Raises:
            ShapeError: a parameter has the wrong length or holds non-finite values.
        """
        def vec(name, x, n, pad=False):
            if x is None:
                return np.zeros(n)
            a = np.asarray(x, np.float64).reshape(-1)
            if (len(a) > n if pad else len(a) != n):
                raise ShapeError(f"HandModel.forward: {name} has {len(a)} values, expected "
                                 f"{'at most ' if pad else ''}{n}" + (" (15 joints x 3 axis-angle)" if name == "pose" else ""))
            if not np.isfinite(a).all():
                raise ShapeError(f"HandModel.forward: {name} holds non-finite values at {np.flatnonzero(~np.isfinite(a)).tolist()}.")
            return np.concatenate([a, np.zeros(n - len(a))]) if pad else a
        return (vec("pose", pose, 45), vec("shape", shape, self.shape_count, pad=True),
                vec("rotation", rotation, 3), vec("translation", translation, 3))

    def pose_from_pca(self, coefficients, *, flat_hand_mean: bool = True) -> np.ndarray:
        """Axis-angle pose [45] from MANO PCA coefficients [k] (``coefficients @ hands_components[:k]``).

        With ``flat_hand_mean=False`` MANO's mean pose ``hands_mean`` is added (smplx's default).

        Raises:
            AssetError: the model has no PCA basis (the embedded hand).
            ShapeError: more coefficients than components.
        """
        if self.hands_components is None:
            raise AssetError(f"HandModel ({self.source}) has no pose PCA basis; only MANO files carry one.")
        c = np.asarray(coefficients, np.float64).reshape(-1)
        if len(c) > len(self.hands_components):
            raise ShapeError(f"pose_from_pca: {len(c)} coefficients, the basis has {len(self.hands_components)}.")
        pose = c @ self.hands_components[: len(c)].astype(np.float64)
        if not flat_hand_mean and self.hands_mean is not None:
            pose = pose + self.hands_mean
        return pose.astype(np.float32)

    # ------------------------------------------------------------------ evaluation
    def forward(self, pose=None, shape=None, rotation=None, translation=None) -> HandPose:
        """Pose the hand (NumPy reference of the Warp kernels).

        Args:
            pose: axis-angle [rad] of joints 1..15, [45] (or [15, 3]); default flat.
            shape: shape coefficients [<= shape_count] (zero-padded); default zeros.
            rotation: global axis-angle [rad] about the wrist joint, [3].
            translation: [m], [3].

        Returns:
            HandPose (float32).

        Raises:
            ShapeError: wrong parameter lengths or non-finite values.
        """
        f = np.float32
        return HandPose(*(x.astype(f) for x in self.forward64(pose, shape, rotation, translation)))

    def forward64(self, pose=None, shape=None, rotation=None, translation=None):
        """:meth:`forward` in float64: (vertices, joints, capsule_a, capsule_b, capsule_radius)."""
        pose, beta, rot, trans = self.check_parameters(pose, shape, rotation, translation)
        return tuple(x[0] for x in self._forward64(pose[None], beta, rot[None], trans[None]))

    def forward64_batch(self, poses, shape=None, rotations=None, translations=None):
        """:meth:`forward64` of T frames sharing one shape, in one pass; bitwise equal to T calls.

        Args:
            poses: axis-angle [rad], [T, 45] (or [T, 15, 3]).
            shape: shape coefficients [<= shape_count] (zero-padded); default zeros.
            rotations: global axis-angle about the wrist [rad], [T, 3]; translations: [m], [T, 3];
                None means zeros.

        Returns:
            (vertices [T, V, 3], joints [T, 21, 3], capsule_a [T, C, 3], capsule_b [T, C, 3],
            capsule_radius [T, C, 2]), float64.

        Raises:
            ShapeError: wrong lengths or non-finite values (the message names the frame).
        """
        P = np.asarray(poses, np.float64)
        T = len(P) if P.ndim >= 2 else -1
        if T < 0 or P[0].size != 45:
            raise ShapeError(f"HandModel.forward64_batch: poses have shape {list(P.shape)}, expected [T, 45] or [T, 15, 3]")
        rots, transl = (np.zeros((T, 3)) if x is None else np.asarray(x, np.float64) for x in (rotations, translations))
        if rots.shape != (T, 3) or transl.shape != (T, 3):
            raise ShapeError(f"HandModel.forward64_batch: rotations {list(rots.shape)} and translations {list(transl.shape)} "
                             f"must be [{T}, 3] like the poses")
        beta = self.check_parameters(shape=shape)[1]
        for f in range(T):
            try:
                self.check_parameters(P[f], None, rots[f], transl[f])
            except ShapeError as e:
                raise ShapeError(f"frame {f}: {e}") from None
        return self._forward64(P.reshape(T, 45), beta, rots, transl)

    def _forward64(self, pose, beta, rot, trans):
        """Validated pose [T, 45], beta [shape_count], rot / trans [T, 3] -> forward64 per frame, stacked.

        Per frame the same floating-point operations as one frame alone: frame-independent terms are
        computed once, small per-joint products are stacked matmuls (one BLAS call per frame, as
        before) or per-frame einsums, and the skinning sum is :meth:`_skin`.
        """
        T = len(pose)
        J = self.joints_rest + np.einsum("jck,k->jc", self.joint_shapedirs, beta)
        Tv = self.v_template + np.einsum("vck,k->vc", self.shapedirs, beta)
        R_local = axis_angle_to_matrix(np.concatenate([rot[:, None], pose.reshape(T, 15, 3)], axis=1))
        if self.posedirs is not None:
            Tv = np.stack([Tv + np.einsum("vce,e->vc", self.posedirs, (R_local[f, 1:] - np.eye(3)).reshape(-1)) for f in range(T)])
        R = np.zeros((T, 16, 3, 3))
        t = np.zeros((T, 16, 3))
        for j in range(16):
            p = self.parents[j]
            if p < 0:
                R[:, j], t[:, j] = R_local[:, j], J[j]
            else:
                R[:, j] = R[:, p] @ R_local[:, j]
                t[:, j] = t[:, p] + R[:, p] @ (J[j] - J[p])
        skin_t = np.stack([t[f] - np.einsum("jab,jb->ja", R[f], J) for f in range(T)])
        V = self._skin(R, Tv) + self.weights @ skin_t + trans[:, None]
        keypoints = np.zeros((T, 21, 3))
        for k, s in enumerate(KEYPOINT_SOURCE):
            keypoints[:, k] = t[:, s] + trans if s >= 0 else V[:, self.tip_vertex_ids[-1 - s]]
        r = self.capsule_radius + np.einsum("cek,k->ce", self.capsule_radius_shapedirs, beta)
        a = keypoints[:, self.capsule_joint_pairs[:, 0]]
        b = keypoints[:, self.capsule_joint_pairs[:, 1]].copy()
        tip = (self.capsule_joint_pairs[:, 1] > 0) & (self.capsule_joint_pairs[:, 1] % 4 == 0)
        axis = b[:, tip] - a[:, tip]
        b[:, tip] -= axis / np.linalg.norm(axis, axis=-1, keepdims=True) * r[tip, 1:]
        return V, keypoints, a, b, np.repeat(r[None], T, axis=0)

    def _skin(self, R, Tv):
        """Linear blend skinning sum_j w_vj R_j T_v [T, V, 3] of joint rotations R [T, 16, 3, 3] and
        rest-pose vertices Tv [V, 3] or [T, V, 3].

        Bitwise equal to ``np.einsum("vj,jab,vb->va", weights, R[f], Tv)`` per frame: that einsum adds,
        for every joint j in increasing order, s_j = sum_b (w_vj R_jab) T_vb (b = 0, 1, 2) to the
        output; joints with w_vj = 0 add exactly +0, so only the <= 5 joints of each vertex are visited (the
        plan is rebuilt when ``weights`` is replaced, not when it is edited in place).
        """
        if self._skin_plan is None or self._skin_plan[0] is not self.weights:  # (re)built when the weights change
            order = np.argsort(self.weights == 0, axis=1, kind="stable")  # nonzero joints first, ascending
            count = (self.weights != 0).sum(axis=1)
            plan = []
            for k in range(int(count.max(initial=0))):
                verts = np.flatnonzero(count > k)
                joints = order[verts, k]
                plan.append((None if len(verts) == len(count) else verts, joints, self.weights[verts, joints].astype(np.float64)))
            self._skin_plan = (self.weights, plan)
        T = len(R)
        Rt = np.ascontiguousarray(np.swapaxes(R, 2, 3))  # [T, 16, b, a]
        out = np.zeros((T, self.vertex_count, 3))
        for verts, joints, w in self._skin_plan[1]:
            wR = np.take(Rt, joints, axis=1)
            wR *= w[None, :, None, None]
            X = Tv if verts is None else Tv[..., verts, :]
            s = wR[:, :, 0] * X[..., 0:1]
            s += wR[:, :, 1] * X[..., 1:2]
            s += wR[:, :, 2] * X[..., 2:3]
            if verts is None:
                out += s
            else:
                out[:, verts] += s
        return out

    def mirrored(self) -> "HandModel":
        """The other hand by reflection x -> -x (faces reversed so they stay outward).

        Poses transfer with :func:`mirror_pose`: ``mirrored().forward(mirror_pose(p))`` is the
        reflection of ``forward(p)`` (rotation and translation mirror the same way).
        """
        s = np.array([-1.0, 1.0, 1.0])
        kw = {}
        if self.posedirs is not None:
            # (M R M - I)_{ab} = s_a s_b (R - I)_{ab}; displacement x flips
            sign = np.tile((s[:, None] * s[None, :]).reshape(-1), 15)
            kw["posedirs"] = self.posedirs * s[None, :, None] * sign[None, None, :]
        if self.hands_components is not None:
            kw["hands_components"] = mirror_pose(self.hands_components)
        if self.hands_mean is not None:
            kw["hands_mean"] = mirror_pose(self.hands_mean)
        return replace(
            self,
            v_template=self.v_template * s,
            faces=self.faces[:, ::-1].copy(),
            joints_rest=self.joints_rest * s,
            shapedirs=self.shapedirs * s[None, :, None],
            joint_shapedirs=self.joint_shapedirs * s[None, :, None],
            side="left" if self.side == "right" else "right",
            source=f"mirrored({self.source})",
            **kw,
        )


def mirror_pose(pose):
    """Axis-angle vectors under the reflection x -> -x: (x, y, z) -> (x, -y, -z); any [..., 3k] array."""
    p = np.array(pose, np.float32, copy=True)
    q = p.reshape(p.shape[:-1] + (-1, 3))
    q[..., 1:] *= -1.0
    return q.reshape(p.shape)


# ---------------------------------------------------------------------- named poses
def _finger_pose(curl, spread=None, thumb=(0.0, 0.0, 0.0), thumb_spread=0.0):
    """Pose [45] from per-finger curls (MCP, PIP, DIP) [rad] about +Z (flexion towards the palm, -Y)."""
    pose = np.zeros((16, 3))
    first = {"index": 1, "middle": 4, "pinky": 7, "ring": 10}
    for name, j0 in first.items():
        for i, angle in enumerate(curl.get(name, (0.0, 0.0, 0.0))):
            pose[j0 + i, 2] = angle
        if spread is not None:
            pose[j0, 1] = spread.get(name, 0.0)
    # thumb: flexion about an axis across the thumb, towards the palm centre
    d = np.array([-0.80, -0.18, 0.57])
    towards = np.array([-0.35, -0.55, -0.76])
    axis = np.cross(d, towards)
    axis /= np.linalg.norm(axis)
    for i, angle in enumerate(thumb):
        pose[13 + i] = axis * angle
    pose[13] += np.array([0.0, 1.0, 0.0]) * thumb_spread
    return pose[1:].reshape(45).astype(np.float32)


def open_pose() -> np.ndarray:
    """Fingers straight and spread, thumb abducted; float32 [45] (axis-angle, rad)."""
    return _finger_pose({}, spread={"index": 0.12, "middle": 0.0, "ring": -0.10, "pinky": -0.22}, thumb_spread=0.25)


def fist_pose() -> np.ndarray:
    """A closed fist (MCP ~80 deg, PIP ~95 deg, DIP ~55 deg, thumb across); float32 [45]."""
    c = (1.4, 1.65, 0.95)
    return _finger_pose({"index": c, "middle": c, "ring": c, "pinky": c}, thumb=(0.45, 0.55, 0.7))


def pointing_pose() -> np.ndarray:
    """Index finger straight, the other fingers curled, thumb over the middle finger; float32 [45]."""
    c = (1.4, 1.65, 0.95)
    return _finger_pose({"middle": c, "ring": c, "pinky": c}, thumb=(0.45, 0.5, 0.6))


# ---------------------------------------------------------------------- aiming
def matrix_to_axis_angle(R) -> np.ndarray:
    """Rotation matrix [3, 3] -> axis-angle [3] [rad] (angle in [0, pi]), via the unit quaternion."""
    R = np.asarray(R, np.float64)
    tr = np.trace(R)
    # Shepperd's method: pick the largest of 4 quaternion components for stability
    cand = np.array([tr, R[0, 0], R[1, 1], R[2, 2]])
    k = int(np.argmax(cand))
    if k == 0:
        w = 0.5 * np.sqrt(max(1.0 + tr, 0.0))
        x, y, z = (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)
    else:
        i, j, m = k - 1, k % 3, (k + 1) % 3
        q = np.zeros(3)
        q[i] = 0.5 * np.sqrt(max(1.0 + R[i, i] - R[j, j] - R[m, m], 0.0))
        q[j] = (R[j, i] + R[i, j]) / (4 * q[i])
        q[m] = (R[m, i] + R[i, m]) / (4 * q[i])
        w = (R[m, j] - R[j, m]) / (4 * q[i])
        x, y, z = q
    v = np.array([x, y, z])
    if w < 0:
        w, v = -w, -v
    s = np.linalg.norm(v)
    if s < 1e-15:
        return 2.0 * v
    return v / s * 2.0 * np.arctan2(s, w)


def _matrix_to_axis_angle(R):
    R = np.asarray(R, np.float64)
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(c)
    if angle < 1e-8:
        return np.zeros(3)
    if np.pi - angle < 1e-4:
        B = (R + np.eye(3)) / 2.0
        axis = B[np.argmax(np.diag(B))]
        axis = axis / np.linalg.norm(axis)
        return axis * angle
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2.0 * np.sin(angle))
    return axis * angle


def _frame(d, up):
    e1 = d / np.linalg.norm(d)
    u = np.asarray(up, np.float64)
    e2 = u - u.dot(e1) * e1
    if np.linalg.norm(e2) < 1e-9:
        raise ShapeError(f"align_fingertip: back direction {u.tolist()} is parallel to the finger direction.")
    e2 /= np.linalg.norm(e2)
    return np.stack([e1, e2, np.cross(e1, e2)], axis=1)


def align_fingertip(model: HandModel, pose, *, finger: str = "index", target, direction, shape=None, back=None):
    """Global rotation and translation that put a fingertip at ``target``, its distal bone along ``direction``.

    The tip is the finger's skin tip vertex (keypoint 4 / 8 / 12 / 16 / 20, where the finger
    ends along its distal bone); the distal bone runs from the DIP (thumb: IP) keypoint to it.

    Args:
        model: the hand.
        pose: axis-angle pose [45] [rad].
        finger: "thumb", "index", "middle", "ring" or "pinky".
        target: where the tip goes [m], [3].
        direction: where the distal bone points, [3] (any length > 0).
        shape: shape coefficients or None.
        back: optional [3] direction the back of the hand (+Y of the model frame) should face,
            made perpendicular to ``direction``; None gives the smallest rotation.

    Returns:
        (rotation [3] axis-angle [rad], translation [3] [m]), float64, for ``model.forward``.

    Raises:
        ShapeError: unknown finger, zero direction, or bad pose / shape.
    """
    if finger not in _TIP_KEYPOINT:
        raise ShapeError(f"align_fingertip: finger {finger!r} is not one of {FINGER_NAMES}.")
    target = np.asarray(target, np.float64).reshape(3)
    direction = np.asarray(direction, np.float64).reshape(3)
    if np.linalg.norm(direction) < 1e-12:
        raise ShapeError("align_fingertip: direction is zero; give the way the finger should point.")
    direction = direction / np.linalg.norm(direction)
    rest = model.forward(pose, shape=shape)
    k = _TIP_KEYPOINT[finger]
    tip = rest.joints[k].astype(np.float64)
    d0 = tip - rest.joints[k - 1]
    d0 /= np.linalg.norm(d0)
    if back is None:
        axis = np.cross(d0, direction)
        s, c = np.linalg.norm(axis), float(d0.dot(direction))
        if s < 1e-9:
            if c > 0:
                R = np.eye(3)
            else:
                perp = np.cross(d0, [1.0, 0.0, 0.0] if abs(d0[0]) < 0.9 else [0.0, 1.0, 0.0])
                R = axis_angle_to_matrix(perp / np.linalg.norm(perp) * np.pi)
        else:
            R = axis_angle_to_matrix(axis / s * np.arctan2(s, c))
    else:
        R = _frame(direction, back) @ _frame(d0, [0.0, 1.0, 0.0]).T
    wrist = rest.joints[0].astype(np.float64)
    rotation = _matrix_to_axis_angle(R)
    R = axis_angle_to_matrix(rotation)  # the matrix forward() will build
    translation = target - (R @ (tip - wrist) + wrist)
    return rotation, translation


# ---------------------------------------------------------------------- embedded asset
_MEMO = {}


def _cache_dir() -> Path:
    return Path(os.environ.get("DECAFSIM_CACHE", Path.home() / ".cache" / "decafsim")) / "assets"


def default_hand(side: str = "right", *, use_cache: bool = True) -> HandModel:
    """The embedded MANO-like hand (built once, ~2 s, then cached).

    Args:
        side: "right" or "left" (the mirror of the right hand).
        use_cache: read / write ``$DECAFSIM_CACHE/assets/hand-<hash>.npz`` (default
            ``~/.cache/decafsim``) and memoise in-process; False rebuilds.

    Returns:
        HandModel with 1,500 vertices, 21 capsules, 10 shape coefficients (see
        :data:`decafsim.assets.hand_build.SHAPE_NAMES`), source "embedded".

    Raises:
        ShapeError: ``side`` is not "right" or "left".
    """
    if side not in ("right", "left"):
        raise ShapeError(f"default_hand: side is {side!r}, expected 'right' or 'left'.")
    from . import hand_build

    key = hand_build.build_hash()
    if use_cache and (key, side) in _MEMO:
        return _MEMO[(key, side)]
    if side == "left":
        model = default_hand("right", use_cache=use_cache).mirrored()
        model.source = "embedded"
    else:
        path = _cache_dir() / f"hand-{key}.npz"
        arrays = None
        if use_cache and path.is_file():
            try:
                with np.load(path, allow_pickle=False) as z:
                    arrays = {k: z[k] for k in z.files}
            except Exception:
                arrays = None  # a corrupt cache is rebuilt
        if arrays is None:
            arrays = hand_build.build_default_hand_arrays()
            if use_cache:
                try:
                    path.parent.mkdir(parents=True, exist_ok=True)
                    tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
                    np.savez(tmp, **arrays)
                    os.replace(tmp, path)
                except OSError:
                    pass  # a read-only cache only costs a rebuild
        model = HandModel(**arrays, sdf_smooth=hand_build.SDF_SMOOTH, side="right", source="embedded")
    if use_cache:
        _MEMO[(key, side)] = model
    return model
