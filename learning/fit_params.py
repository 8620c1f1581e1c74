"""The parameters that the global fitting (:mod:`decafsim.learning.fitting`) optimises, as float64 NumPy arrays."""

import dataclasses
from dataclasses import dataclass

import numpy as np

from decafsim.errors import ShapeError

__all__ = ["FitParams"]


@dataclass
class FitParams:
    """Head and hand parameters of T frames (float64 NumPy).

    Attributes:
        head_shape [S] (beta_f, shared), head_expression [T, E] (Psi), head_jaw [T, 3] [rad],
        head_rotation [T, 3] (axis-angle [rad] about the root joint), head_translation [T, 3] [m];
        hand_pose [T, 45] [rad], hand_shape [Sh] (beta_h, shared), hand_rotation [T, 3] [rad],
        hand_translation [T, 3] [m]; displacement p [T, V, 3] [m], canonical head frame.
    """

    head_shape: np.ndarray
    head_expression: np.ndarray
    head_jaw: np.ndarray
    head_rotation: np.ndarray
    head_translation: np.ndarray
    hand_pose: np.ndarray
    hand_shape: np.ndarray
    hand_rotation: np.ndarray
    hand_translation: np.ndarray
    displacement: np.ndarray

    def __post_init__(self):
        for f in dataclasses.fields(self):
            setattr(self, f.name, np.array(getattr(self, f.name), np.float64))
        T = len(self.head_rotation)
        want = {"head_expression": (T, None), "head_jaw": (T, 3), "head_rotation": (T, 3), "head_translation": (T, 3),
                "hand_pose": (T, 45), "hand_rotation": (T, 3), "hand_translation": (T, 3), "displacement": (T, None, 3),
                "head_shape": (None,), "hand_shape": (None,)}
        for name, shape in want.items():
            a = getattr(self, name)
            if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape)):
                raise ShapeError(f"FitParams: {name} has shape {list(a.shape)}, expected "
                                 f"[{', '.join('*' if s is None else str(s) for s in shape)}] (T = {T} frames)")
            if not np.isfinite(a).all():
                raise ShapeError(f"FitParams: {name} holds non-finite values")

    @property
    def frame_count(self) -> int:
        return len(self.head_rotation)

    def copy(self) -> "FitParams":
        return FitParams(**{f.name: getattr(self, f.name).copy() for f in dataclasses.fields(self)})

    def perturbed(self, *, seed: int = 0, rotation: float = 0.0, translation: float = 0.0, pose: float = 0.0,
                  shape: float = 0.0, expression: float = 0.0, hand_translation=None) -> "FitParams":
        """A copy with Gaussian noise (deterministic per seed): rotation [rad] and pose [rad] per
        component, translation [m] per component, shape / expression per coefficient (standard
        deviations); ``hand_translation`` [3] [m] adds a fixed offset to every frame's hand."""
        rng = np.random.default_rng(seed)
        p = self.copy()
        T = p.frame_count
        p.head_rotation += rng.normal(0.0, rotation, (T, 3))
        p.head_translation += rng.normal(0.0, translation, (T, 3))
        p.hand_rotation += rng.normal(0.0, rotation, (T, 3))
        p.hand_translation += rng.normal(0.0, translation, (T, 3))
        p.hand_pose += rng.normal(0.0, pose, p.hand_pose.shape)
        p.head_shape += rng.normal(0.0, shape, p.head_shape.shape)
        p.hand_shape += rng.normal(0.0, shape, p.hand_shape.shape)
        p.head_expression += rng.normal(0.0, expression, p.head_expression.shape)
        if hand_translation is not None:
            p.hand_translation += np.asarray(hand_translation, np.float64).reshape(1, 3)
        return p

    def to_dict(self) -> dict:
        """JSON-able lists (displacement left out: it is [T, V, 3])."""
        return {f.name: getattr(self, f.name).tolist() for f in dataclasses.fields(self) if f.name != "displacement"}
