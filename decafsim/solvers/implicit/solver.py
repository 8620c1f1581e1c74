"""Backward-Euler dynamics by minimising the incremental potential, on the quasi-static solver's Newton method."""

import numpy as np
import warp as wp

from ...errors import SolverError
from ...kernels import implicit_step as ki
from ..static import SolverStatic

__all__ = ["SolverImplicit"]


class SolverImplicit(SolverStatic):
    """Dynamics that come to rest at the material's equilibrium: each step is one backward-Euler step,

    x_{n+1} = argmin  E(x) + sum_i m_i / (2 h^2) |x_i - x~_i|^2,   x~ = x_n + h v_n,   v_{n+1} = (x_{n+1} - x_n) / h

    over the free vertices, subject to the same contacts as :class:`~decafsim.solvers.static.SolverStatic` (E is its
    energy: stretch Eq. 17, bending Eq. 18, tracking Eq. 20, gravity), with h = ``dt`` (the optimisation view of
    implicit time stepping: Martin et al. 2011, Gast et al. 2015; IPC's incremental potential, Li et al. 2020). The
    minimisation is SolverStatic's inexact Newton with augmented-Lagrangian contacts; the inertia adds m / h^2 to every
    vertex block. Where the mesh has stopped (v = 0, x~ = x_n), x_n is a fixed point only if E is stationary there:
    the rest state is the static equilibrium to the solve's tolerance, whatever h, unlike XPBD, whose rest state
    moves with h^2 k / m (docs/solver.md, the convergence table).

    Args:
        model: the finalized surface scene (any scene count).
        damping: velocity damping [1/s] >= 0: v_{n+1} *= max(0, 1 - damping h) (backward Euler damps already).
        method: "newton" only (VBD has no inertia term measured here).
        **options: SolverStatic's (tol, rtol, max_iterations, increments, friction, strict, ...): per step.

    ``step`` allocates nothing; ``solve`` is SolverStatic's (no inertia: the equilibrium itself).
    """

    def __init__(self, model, *, damping=0.0, method="newton", **options):
        if method != "newton":
            raise SolverError(f"SolverImplicit minimises with the newton method only, got method {method!r}")
        if not (np.isfinite(damping) and damping >= 0.0):
            raise SolverError(f"damping must be finite and >= 0 [1/s], got {damping}")
        super().__init__(model, method=method, **options)
        self.damping = float(damping)
        self._x_tilde = wp.zeros(model.vertex_count, dtype=wp.vec3, device=model.device)
        self._sc.inertia_target = self._x_tilde  # read only while a step sets the inertia

    def step(self, state_in, state_out, control, dt):
        """One backward-Euler step of ``dt`` [s] from ``state_in`` into ``state_out`` (distinct States): the hand from
        its frame-start to its frame-end pose (in ``increments``), positions and velocities. Raises
        :class:`SolverError` for non-finite input or results (``check_finite``) and, with ``strict``, when the
        minimisation did not converge; otherwise :attr:`last_stats` holds the solve's statistics."""
        h = self._check_step(state_in, state_out, dt)
        m, dev = self.model, self.model.device
        wp.launch(ki.predict_positions, dim=m.vertex_count, inputs=[state_in.q, state_in.qd, h],
                  outputs=[self._x_tilde], device=dev)
        wp.copy(state_out.q, state_in.q)
        self._sc.inertia = 1.0 / (h * h)
        try:
            self.solve(state_out, control, check=self.check_finite or self.strict)
        finally:
            self._sc.inertia = 0.0
        scale = max(0.0, 1.0 - self.damping * h) / h
        wp.launch(ki.implicit_velocity, dim=m.vertex_count, inputs=[state_in.q, state_out.q, scale],
                  outputs=[state_out.qd], device=dev)
        self.frame += 1
