"""The one error hierarchy of decafsim.

Every error decafsim raises on purpose derives from :class:`DecafsimError`. A message
says what was wrong, where (file, vertex or face index, frame) and what to do.
"""

__all__ = [
    "DecafsimError",
    "MissingDependencyError",
    "ShapeError",
    "MeshError",
    "AssetError",
    "StiffnessError",
    "SceneError",
    "SolverError",
    "UsdError",
    "DatasetError",
    "CheckpointError",
    "TrainingError",
]


class DecafsimError(Exception):
    """Base class of every error decafsim raises on purpose."""


class MissingDependencyError(DecafsimError, ImportError):
    """An optional package is not installed; the message names the extra to install."""


class ShapeError(DecafsimError, ValueError):
    """An array has the wrong shape or dtype."""


class MeshError(DecafsimError, ValueError):
    """A mesh is empty, non-finite, degenerate, non-manifold or inconsistently wound."""


class AssetError(DecafsimError):
    """An asset file (mesh, FLAME or MANO model) is missing, unreadable or malformed."""


class StiffnessError(DecafsimError, ValueError):
    """A stiffness map does not fit its head, or its values are out of range."""


class SceneError(DecafsimError, ValueError):
    """A scene description or SceneBuilder call is inconsistent."""


class SolverError(DecafsimError, RuntimeError):
    """The solver produced a non-finite value or was misused."""


class UsdError(DecafsimError):
    """A USD file is missing, corrupt or fails validation."""


class DatasetError(DecafsimError):
    """A dataset on disk is missing, corrupt or does not match its schema."""


class CheckpointError(DecafsimError, ValueError):
    """A checkpoint file is missing, unreadable, not a decafsim checkpoint or does not fit the data."""


class TrainingError(DecafsimError, RuntimeError):
    """Training diverged (a non-finite loss)."""
