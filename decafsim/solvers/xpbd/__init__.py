"""The surface XPBD solver (paper Sec. 4.3, Eq. 17-20): :class:`SolverXPBD` and :func:`hand_distance`."""

from .solver import SolverXPBD, hand_distance

__all__ = ["SolverXPBD", "hand_distance"]
