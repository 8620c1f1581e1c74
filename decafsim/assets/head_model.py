"""A FLAME-like parametric head: identity and expression blendshapes plus a jaw joint.

``vertices = model(shape, expression, jaw, rotation, translation)``

The same class carries the embedded default head model and FLAME models loaded from
user files (``decafsim.io.flame``), so fitting code sees one interface.
"""

from dataclasses import dataclass, field

import numpy as np

from ..errors import ShapeError

__all__ = ["HeadModel", "axis_angle_to_matrix"]


def axis_angle_to_matrix(r: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: axis-angle [..., 3] (radians) -> rotation matrices [..., 3, 3]."""
    r = np.asarray(r, dtype=np.float64)
    theta = np.linalg.norm(r, axis=-1, keepdims=True)
    safe = np.where(theta > 1e-12, theta, 1.0)
    k = r / safe
    kx, ky, kz = k[..., 0], k[..., 1], k[..., 2]
    zero = np.zeros_like(kx)
    K = np.stack([zero, -kz, ky, kz, zero, -kx, -ky, kx, zero], axis=-1).reshape(r.shape[:-1] + (3, 3))
    s = np.sin(theta)[..., None]
    c = np.cos(theta)[..., None]
    eye = np.broadcast_to(np.eye(3), K.shape)
    R = eye + s * K + (1.0 - c) * (K @ K)
    return np.where((theta > 1e-12)[..., None], R, eye)


@dataclass
class HeadModel:
    """Linear blend-skinned head with blendshapes, FLAME's layout reduced to what decafsim uses.

    Attributes:
        v_template: rest vertices [m], float32 [vertex_count, 3].
        faces: triangles, int32 [face_count, 3], counter-clockwise from outside.
        shapedirs: identity blendshapes [m per unit coefficient], float32 [vertex_count, 3, shape_count].
        exprdirs: expression blendshapes [m per unit coefficient], float32 [vertex_count, 3, expression_count].
        joints: rest joint positions [m], float32 [joint_count, 3]; joint 0 is the root (neck base),
            ``jaw_joint`` the jaw hinge.
        parents: int32 [joint_count], parent joint index, -1 for the root.
        weights: skinning weights, float32 [vertex_count, joint_count], rows sum to 1.
        jaw_joint: index of the jaw joint in ``joints``.
        expression_names: optional names of the expression components (e.g. "open_mouth", "smile").
        source: where the model came from ("embedded" or a file path).
        shape_names: optional names of the identity components (e.g. "scale", "nose_length").
    """

    v_template: np.ndarray
    faces: np.ndarray
    shapedirs: np.ndarray
    exprdirs: np.ndarray
    joints: np.ndarray
    parents: np.ndarray
    weights: np.ndarray
    jaw_joint: int
    expression_names: list = field(default_factory=list)
    source: str = "embedded"
    shape_names: list = field(default_factory=list)

    def __post_init__(self):
        n = len(self.v_template)
        checks = [
            ("v_template", self.v_template, (n, 3)),
            ("shapedirs", self.shapedirs, (n, 3, None)),
            ("exprdirs", self.exprdirs, (n, 3, None)),
            ("weights", self.weights, (n, len(self.joints))),
            ("joints", self.joints, (len(self.parents), 3)),
        ]
        for name, arr, shape in checks:
            if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
                raise ShapeError(f"HeadModel ({self.source}): {name} has shape {arr.shape}, expected {shape}")
        self.v_template = np.ascontiguousarray(self.v_template, np.float32)
        self.faces = np.ascontiguousarray(self.faces, np.int32)
        self.shapedirs = np.ascontiguousarray(self.shapedirs, np.float32)
        self.exprdirs = np.ascontiguousarray(self.exprdirs, np.float32)
        self.joints = np.ascontiguousarray(self.joints, np.float32)
        self.parents = np.ascontiguousarray(self.parents, np.int32)
        self.weights = np.ascontiguousarray(self.weights, np.float32)

    @property
    def vertex_count(self) -> int:
        return len(self.v_template)

    @property
    def shape_count(self) -> int:
        return self.shapedirs.shape[2]

    @property
    def expression_count(self) -> int:
        return self.exprdirs.shape[2]

    def __call__(self, shape=None, expression=None, jaw=None, rotation=None, translation=None) -> np.ndarray:
        """Posed vertices [m], float32 [vertex_count, 3].

        Args:
            shape: identity coefficients [shape_count] (fewer are zero-padded); default zeros.
            expression: expression coefficients [expression_count]; default zeros.
            jaw: jaw rotation, axis-angle [3] in radians about the jaw joint (X opens the mouth).
            rotation: global head rotation, axis-angle [3] in radians about the root joint.
            translation: global translation [m], [3].
        """
        v = self.v_template.astype(np.float64)
        v = v + self._blend(self.shapedirs, shape, "shape")
        v = v + self._blend(self.exprdirs, expression, "expression")
        pose = np.zeros((len(self.joints), 3))
        if rotation is not None:
            pose[0] = np.asarray(rotation, np.float64).reshape(3)
        if jaw is not None:
            pose[self.jaw_joint] = np.asarray(jaw, np.float64).reshape(3)
        joints = self._joints(v)
        w = self.weights.astype(np.float64)
        G = self._forward_kinematics(joints, pose)
        vh = np.concatenate([v, np.ones((len(v), 1))], axis=1)
        T = np.einsum("vj,jab->vab", w, G)
        out = np.einsum("vab,vb->va", T, vh)[:, :3]
        if translation is not None:
            out = out + np.asarray(translation, np.float64).reshape(1, 3)
        return out.astype(np.float32)

    def rest_joints(self, shape=None, expression=None) -> np.ndarray:
        """The joints [m], float64 [joint_count, 3], of the unposed head with this identity and expression (the
        pivots :meth:`__call__` rotates about: ``rotation`` turns the head rigidly about joint 0)."""
        v = self.v_template.astype(np.float64)
        return self._joints(v + self._blend(self.shapedirs, shape, "shape") + self._blend(self.exprdirs, expression, "expression"))

    def _joints(self, v):
        """Joints that follow the identity: each template joint moved by the mean offset of the vertices it drives."""
        w = self.weights.astype(np.float64)
        wsum = np.maximum(w.sum(axis=0), 1e-12)
        return self.joints.astype(np.float64) + (w.T @ (v - self.v_template)) / wsum[:, None]

    def pose_frames(self, shape=None, expression=None, jaw=None, rotations=None, translations=None) -> np.ndarray:
        """``self(shape, expression, jaw, rotations[t], translations[t])`` for T frames, float32 [T, vertex_count, 3].

        Bitwise equal to calling the model per frame; the pose-independent part (blendshapes,
        joints) is computed once. rotations: axis-angle [T, 3] (radians); translations: [T, 3] [m];
        either may be None (zeros) if the other gives T. A subclass that overrides ``__call__`` is
        called per frame.
        """
        if rotations is None and translations is None:
            raise ShapeError("HeadModel.pose_frames: give rotations [T, 3] or translations [T, 3]")
        T = len(rotations if rotations is not None else translations)
        if type(self).__call__ is not HeadModel.__call__:
            return np.stack([self(shape, expression, jaw, None if rotations is None else rotations[t],
                                  None if translations is None else translations[t]) for t in range(T)])
        v = self.v_template.astype(np.float64) + self._blend(self.shapedirs, shape, "shape")
        v = v + self._blend(self.exprdirs, expression, "expression")
        w = self.weights.astype(np.float64)
        joints = self.joints.astype(np.float64) + (w.T @ (v - self.v_template)) / np.maximum(w.sum(axis=0), 1e-12)[:, None]
        vh = np.concatenate([v, np.ones((len(v), 1))], axis=1)
        out = np.empty((T, len(v), 3), np.float32)
        pose = np.zeros((len(self.joints), 3))
        if jaw is not None:
            pose[self.jaw_joint] = np.asarray(jaw, np.float64).reshape(3)
        for t in range(T):
            if rotations is not None:
                pose[0] = np.asarray(rotations[t], np.float64).reshape(3)
            G = np.einsum("vj,jab->vab", w, self._forward_kinematics(joints, pose))
            x = np.einsum("vab,vb->va", G, vh)[:, :3]
            out[t] = x if translations is None else x + np.asarray(translations[t], np.float64).reshape(1, 3)
        return out

    def _blend(self, dirs, coeffs, name):
        if coeffs is None:
            return 0.0
        c = np.asarray(coeffs, np.float64).reshape(-1)
        if len(c) > dirs.shape[2]:
            raise ShapeError(f"HeadModel: {len(c)} {name} coefficients given, the model has {dirs.shape[2]}")
        return np.einsum("vck,k->vc", dirs[:, :, : len(c)].astype(np.float64), c)

    def _forward_kinematics(self, joints, pose):
        """World transforms (4x4 per joint) that map rest space to posed space."""
        R = axis_angle_to_matrix(pose)
        G = np.zeros((len(joints), 4, 4))
        for j in range(len(joints)):
            local = np.eye(4)
            local[:3, :3] = R[j]
            p = self.parents[j]
            local[:3, 3] = joints[j] - (joints[p] if p >= 0 else 0.0)
            G[j] = local if p < 0 else G[p] @ local
        # remove the rest pose so G maps rest positions
        rest = np.zeros((len(joints), 4, 4))
        rest[:] = np.eye(4)
        rest[:, :3, 3] = -joints
        return G @ rest
