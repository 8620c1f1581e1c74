"""The FLAME and MANO forward passes of the Decaf release's conventions (DecafDatasetScript's FLAME_util / tracking_util).

Head: FLAME with 100 identity (``shapedirs`` columns 0..99) and 50 expression components (columns 300..349), the pose
corrective blendshapes, joints regressed from the shaped template, the full pose [root 3, neck 0, jaw 3, eyes 0];
then the global pose about the **vertex centroid**: ``x = R (v - mean(v)) + mean(v) + t``.
Hand: MANO (axis-angle pose of 15 joints, flat hand mean, no PCA) through :func:`decafsim.io.mano.load_mano`; its
21 keypoints in MediaPipe order with each fingertip pulled toward its parent joint to 0.7 of the bone
(``mano_tip_shortner``), the points the release's 2D hand keypoints correspond to.

The episode-model choice (:func:`decafsim.io.decaf.episode_models`) is in :mod:`decafsim.io.decaf.topology`.
"""

import io
import os

import numpy as np

from ...assets.head_model import axis_angle_to_matrix
from ...errors import AssetError, DatasetError
from .._pickle import RestrictedUnpickler
from ..flame import check_faces, model_array, parents_from_kintree, read_flame

__all__ = ["FlameLayer", "centroid_pose", "shorten_tips", "read_landmark_embedding", "TIP_FACTOR", "TIP_KEYPOINTS"]

#: Fingertips are moved to parent + TIP_FACTOR * (tip - parent).
TIP_FACTOR = 0.7
#: MediaPipe indices of the five fingertips (thumb, index, middle, ring, pinky); each one's parent is the index before.
TIP_KEYPOINTS = (4, 8, 12, 16, 20)
SHAPE_COUNT, EXPRESSION_COUNT, IDENTITY_BASIS = 100, 50, 300
_CHUNK = 128  # frames per pass of FlameLayer.canonical


class FlameLayer:
    """FLAME forward pass as the release computes it (see the module docstring).

    Attributes:
        v_template float64 [V, 3] [m]; faces int32 [Fh, 3]; dirs float64 [V, 3, 150] (identity then expression);
        posedirs float64 [V, 3, 36]; J_regressor float64 [5, V]; weights float64 [V, 5]; parents int32 [5].
    """

    def __init__(self, path):
        data = read_flame(path)
        kind = "FLAME"
        self.source = os.fspath(path)
        self.v_template = model_array(data, "v_template", (None, 3), path=path, kind=kind).astype(np.float64)
        n = len(self.v_template)
        self.faces = check_faces(model_array(data, "f", (None, 3), path=path, kind=kind, dtype_kind="iu"), n,
                                 path=path, kind=kind)
        dirs = model_array(data, "shapedirs", (n, 3, None), path=path, kind=kind)
        if dirs.shape[2] < IDENTITY_BASIS + EXPRESSION_COUNT:
            raise AssetError(f"{path}: FLAME shapedirs has {dirs.shape[2]} components; the Decaf release's parameters "
                             f"need {IDENTITY_BASIS + EXPRESSION_COUNT} (300 identity + 100 expression in FLAME 2020)")
        self.dirs = np.concatenate([dirs[:, :, :SHAPE_COUNT], dirs[:, :, IDENTITY_BASIS:IDENTITY_BASIS + EXPRESSION_COUNT]],
                                   axis=2).astype(np.float64)
        self.J_regressor = model_array(data, "J_regressor", (None, n), path=path, kind=kind).astype(np.float64)
        J = len(self.J_regressor)
        if J != 5:
            raise AssetError(f"{path}: FLAME J_regressor has {J} joints, expected 5 (root, neck, jaw, eyes)")
        self.weights = model_array(data, "weights", (n, J), path=path, kind=kind).astype(np.float64)
        self.parents = parents_from_kintree(model_array(data, "kintree_table", (2, J), path=path, kind=kind,
                                                        dtype_kind="iu"), path=path, kind=kind)
        if "posedirs" not in data:
            raise AssetError(f"{path}: the FLAME file lacks 'posedirs' (pose corrective blendshapes), which the release "
                             "applies; use FLAME 2020's generic_model.pkl")
        self.posedirs = model_array(data, "posedirs", (n, 3, 9 * (J - 1)), path=path, kind=kind).astype(np.float64)

    @property
    def vertex_count(self) -> int:
        return len(self.v_template)

    def canonical(self, shape, expression, pose) -> np.ndarray:
        """FLAME vertices before the global pose [m], float64 [T, V, 3].

        Args:
            shape: [T, 100]; expression: [T, 50]; pose: the release's ``pose_params`` [T, 6] = (root, jaw) axis-angle [rad].
        """
        shape, expression, pose = (np.atleast_2d(np.asarray(x, np.float64)) for x in (shape, expression, pose))
        T, n = len(pose), self.vertex_count
        if T > _CHUNK:  # bounded temporaries: [chunk, V, 3, 3] at a time
            return np.concatenate([self.canonical(shape[i:i + _CHUNK], expression[i:i + _CHUNK], pose[i:i + _CHUNK])
                                   for i in range(0, T, _CHUNK)])
        betas = np.concatenate([shape, expression], axis=1)
        v = self.v_template[None] + (self.dirs.reshape(n * 3, -1) @ betas.T).T.reshape(T, n, 3)
        joints = self.J_regressor @ v
        full = np.zeros((T, 5, 3))
        full[:, 0], full[:, 2] = pose[:, :3], pose[:, 3:6]
        R = axis_angle_to_matrix(full)
        feature = (R[:, 1:] - np.eye(3)).reshape(T, -1)
        v = v + (self.posedirs.reshape(n * 3, -1) @ feature.T).T.reshape(T, n, 3)
        G = np.zeros((T, 5, 3, 3))
        t = np.zeros((T, 5, 3))
        for j, p in enumerate(self.parents):
            if p < 0:
                G[:, j], t[:, j] = R[:, j], joints[:, j]
            else:
                G[:, j] = G[:, p] @ R[:, j]
                t[:, j] = t[:, p] + np.einsum("tab,tb->ta", G[:, p], joints[:, j] - joints[:, p])
        offset = t - np.einsum("tjab,tjb->tja", G, joints)
        M = (self.weights @ G.reshape(T, 5, 9)).reshape(T, n, 3, 3)  # blended rotation per vertex
        out = self.weights @ offset
        for b in range(3):
            out += M[..., b] * v[..., b : b + 1]
        return out

    def head_model(self):
        """This FLAME as a :class:`~decafsim.assets.head_model.HeadModel` with the release's 100 identity and 50
        expression components (``dirs``) and FLAME's 5 joints (regressed from the template, jaw = joint 2); without the
        pose correctives, which decafsim's fit does not model."""
        from ...assets.head_model import HeadModel
        from ..flame import FLAME_JAW_JOINT

        return HeadModel(v_template=self.v_template, faces=self.faces, shapedirs=self.dirs[:, :, :SHAPE_COUNT],
                         exprdirs=self.dirs[:, :, SHAPE_COUNT:], joints=self.J_regressor @ self.v_template,
                         parents=self.parents, weights=self.weights, jaw_joint=FLAME_JAW_JOINT, source=self.source)

    def root_joint(self, shape, expression) -> np.ndarray:
        """FLAME's root joint J_regressor[0] @ (shaped template) [m], float64 [T, 3] (the joint the root pose turns about)."""
        shape, expression = (np.atleast_2d(np.asarray(x, np.float64)) for x in (shape, expression))
        betas = np.concatenate([shape, expression], axis=1)
        n = self.vertex_count
        v = self.v_template[None] + (self.dirs.reshape(n * 3, -1) @ betas.T).T.reshape(len(betas), n, 3)
        return np.einsum("v,tvc->tc", self.J_regressor[0], v)


def centroid_pose(vertices, rotation, translation) -> np.ndarray:
    """The release's global head pose ``x = R (v - mean_v v) + mean_v v + t`` (rotation about the vertex centroid).

    Args:
        vertices: canonical vertices [T, V, 3] [m]; rotation: axis-angle [T, 3] [rad]; translation: [T, 3] [m].

    Returns:
        float64 [T, V, 3] [m].
    """
    v = np.asarray(vertices, np.float64)
    c = v.mean(axis=1, keepdims=True)
    R = axis_angle_to_matrix(np.asarray(rotation, np.float64))
    return np.einsum("tab,tvb->tva", R, v - c) + c + np.asarray(translation, np.float64)[:, None]


def shorten_tips(keypoints, factor: float = TIP_FACTOR) -> np.ndarray:
    """21 MediaPipe-order hand keypoints [..., 21, 3] with each fingertip moved to parent + factor (tip - parent)."""
    k = np.array(keypoints, np.float64)
    for tip in TIP_KEYPOINTS:
        k[..., tip, :] = k[..., tip - 1, :] + factor * (k[..., tip, :] - k[..., tip - 1, :])
    return k


class _TorchStub:
    """Stands in for a torch object inside DECA's landmark file (the dynamic contour landmarks are not used)."""

    def __init__(self, *args, **kwargs):
        pass

    def __setstate__(self, state):
        pass


class _LandmarkUnpickler(RestrictedUnpickler):
    def find_class(self, module, name):
        if module.split(".")[0] == "torch":
            return _TorchStub
        if (module, name) == ("collections", "OrderedDict"):
            import collections

            return collections.OrderedDict
        return super().find_class(module, name)


def read_landmark_embedding(path, face_count: int):
    """The 68 static landmarks of DECA's ``landmark_embedding.npy``: (face index int64 [68], barycentric float64 [68, 3]).

    The file is a .npy holding a pickled dict (``full_lmk_faces_idx``, ``full_lmk_bary_coords``, and torch tensors for
    the dynamic contour, which are skipped without torch). DatasetError naming the file when it is unreadable.
    """
    try:
        with open(path, "rb") as fh:
            version = np.lib.format.read_magic(fh)
            reader = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            _, _, dtype = reader(fh)
            if dtype != np.dtype(object):
                raise ValueError(f"a {dtype} array, expected a pickled dict")
            obj = _LandmarkUnpickler(io.BytesIO(fh.read()), source=str(path)).load()
        emb = obj[()] if isinstance(obj, np.ndarray) else obj
        faces = np.asarray(emb["full_lmk_faces_idx"]).reshape(-1).astype(np.int64)
        bary = np.asarray(emb["full_lmk_bary_coords"], np.float64).reshape(-1, 3)
    except (OSError, ValueError, KeyError, TypeError, EOFError, AssetError) as exc:
        raise DatasetError(f"{path}: the landmark embedding is unreadable ({type(exc).__name__}: {exc}); use DECA's "
                           "landmark_embedding.npy or remove the file (the labels then have no face landmarks)") from None
    if len(faces) != 68 or len(bary) != 68 or faces.min() < 0 or faces.max() >= face_count:
        raise DatasetError(f"{path}: the landmark embedding has {len(faces)} landmarks on faces up to {faces.max()}, "
                           f"expected 68 on the {face_count} FLAME faces")
    return faces, bary
