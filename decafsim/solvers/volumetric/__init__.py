"""The volumetric head's solver: tetrahedral tissue between skin and skull (:class:`SolverVolumetric`)."""

from .solver import NEOHOOKEAN_STEP_LIMIT, SolverVolumetric

__all__ = ["NEOHOOKEAN_STEP_LIMIT", "SolverVolumetric"]
