"""The quasi-static rollout of a tuning problem: each frame's equilibrium, its gradient by the adjoint.

:class:`StaticRollout` has :class:`decafsim.tuning.fit.Rollout`'s interface (``forward(stiffness, scale)`` -> positions
[P, T, n, 3], ``backward(dL/dq)`` -> (dL/ds [n], dL/dscale)), so :func:`decafsim.tuning.fit.fit_stiffness` takes
either (``rollout=StaticRollout(problem)``; ``decafsim tune fit --solver static``). Frame t's head is the minimiser of
the XPBD energy (stretch, bending, tracking; the hand and the skull as contact constraints, no friction, no inertia)
for the hand at frame t's pose, found by :class:`decafsim.solvers.SolverStatic` from frame t-1's equilibrium (the
press is approached as the simulation approaches it); the gradient of each frame is
:func:`decafsim.solvers.static.equilibrium_vjp`'s (implicit differentiation: no tape, no iteration history).

So a stiffness fitted this way is the material's: it does not depend on substeps or iterations (which the static
solve does not have) but only on its tolerances, which set how close to the minimiser it stops (``rtol`` of the
largest displacement). Use it for observations at rest or slow presses (scans, quasi-static probing); a fast poke
whose inertia matters needs the dynamic rollout.
"""

import time

import numpy as np

from ..errors import ShapeError
from .sweep import TRACK_WEIGHT_MIN, TuneProblem, build_model, set_frame, track_weights

__all__ = ["StaticRollout"]


class StaticRollout:
    """Quasi-static rollout of a problem's P pokes (P scenes sharing one stiffness), CPU or CUDA.

    Args:
        problem: the scene. frames: frames to solve (default all). device: Warp device.
        increments: load increments per frame (the hand swept from the last frame's pose). tol [m], rtol: the
            static solve's convergence (``SolverStatic``; rtol of the largest displacement).
    """

    def __init__(self, problem: TuneProblem, *, frames=None, device=None, increments=1, tol=1.0e-8, rtol=1.0e-4):
        from ..solvers import SolverStatic

        self.problem = problem
        self.frames = problem.frames if frames is None else int(frames)
        if not 1 <= self.frames <= problem.frames:
            raise ShapeError(f"frames must be in [1, {problem.frames}], got {frames}")
        P, n = problem.poke_count, problem.vertex_count
        self.pokes = np.arange(P)
        self.model = build_model(problem, P, device=device)
        self.control = self.model.control()
        self.solver = SolverStatic(self.model, increments=increments, tol=tol, rtol=rtol, max_iterations=400)
        self.state = self.model.state()
        self.shape = (P, n)
        self.forward_s = 0.0
        self.backward_s = 0.0
        self._q = None
        self.contact = None

    def forward(self, stiffness, scale=1.0) -> np.ndarray:
        """Equilibria with per-vertex s [n] and stiffness scale; positions [m] float32 [P, T, n, 3] (and
        ``self.contact``: bool [P, T, n], the vertices each solve left in contact)."""
        import warp as wp

        pr, m = self.problem, self.model
        t0 = time.perf_counter()
        P, n = self.shape
        s = np.asarray(stiffness, np.float64)
        m.vertex_stiffness.assign(np.tile(s, P).astype(np.float32))
        m.stiffness_scale.assign(np.full(P, scale, np.float32))
        self.control.track_weight.assign(np.tile(track_weights(s, pr.track_scale), P).astype(np.float32))
        self._s = s
        wp.copy(self.state.q, m.rest_q)
        self.solver.reset()
        q = np.empty((P, self.frames, n, 3), np.float32)
        contact = np.empty((P, self.frames, n), bool)
        for f in range(self.frames):
            set_frame(self.control, pr, f, self.pokes)
            self.solver.solve(self.state, self.control)
            q[:, f] = self.state.q.numpy().reshape(P, n, 3)
            contact[:, f] = self.state.contact.numpy().reshape(P, n) > 0.0
        self._q, self.contact = q, contact
        self.forward_s += time.perf_counter() - t0
        return q

    def backward(self, adjoint) -> tuple:
        """Vector-Jacobian product of the last :meth:`forward`: adjoint dL/dq [P, T, n, 3] -> (dL/ds [n], dL/dscale),
        the tracking weights' dependence on s included (as :meth:`decafsim.tuning.fit.Rollout.backward`)."""
        from ..solvers.static import equilibrium_vjp

        pr = self.problem
        t0 = time.perf_counter()
        P, n = self.shape
        adj = np.asarray(adjoint, np.float64)
        if self._q is None:
            raise ShapeError("StaticRollout.backward: call forward first")
        if adj.shape != (P, self.frames, n, 3):
            raise ShapeError(f"adjoint must have shape {(P, self.frames, n, 3)}, got {adj.shape}")
        g_s, g_tw, g_scale = np.zeros(P * n), np.zeros(P * n), 0.0
        for f in range(self.frames):
            if not np.any(adj[:, f]):
                continue
            set_frame(self.control, pr, f, self.pokes)
            g = equilibrium_vjp(self.model, self.control, self._q[:, f].reshape(-1, 3), adj[:, f].reshape(-1, 3))
            g_s += g.vertex_stiffness
            g_tw += g.track_weight
            g_scale += float(g.stiffness_scale.sum())
        g_s = g_s.reshape(P, n).sum(axis=0)
        g_tw = g_tw.reshape(P, n).sum(axis=0)
        g_s += g_tw * pr.track_scale * (self._s > TRACK_WEIGHT_MIN)
        self.backward_s += time.perf_counter() - t0
        return g_s, g_scale
