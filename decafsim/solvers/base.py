"""What every decafsim solver shares: the step contract and the settings every path takes.

A solver advances a model's :class:`State` by one frame: ``step(state_in, state_out, control, dt)``
reads ``state_in`` and the :class:`Control` (hand pose, pin and tracking targets over the frame)
and writes ``state_out``; it allocates nothing, so a step can be captured as a CUDA graph and
taped with ``wp.Tape``. Which kernels run is the solver's :class:`~decafsim.solvers.schedule.Schedule`.
"""

from ..errors import SolverError
from .schedule import Schedule, parse_schedule

__all__ = ["SolverBase"]


class SolverBase:
    """Base of :class:`~decafsim.solvers.xpbd.SolverXPBD` and :class:`~decafsim.solvers.volumetric.SolverVolumetric`.

    Args:
        model: the finalized scene of the kind the solver takes (:attr:`model_kind`).
        schedule: a :class:`Schedule` or its name ("auto", "sequential", ...); AUTO picks the
            fastest path verified for the model's device, batch and features. After construction
            :attr:`schedule` is the path that runs and :attr:`schedule_reason` says why.
        substeps: substeps per frame (>= 1). iterations: constraint passes per substep (>= 1).
        damping: velocity damping [1/s] >= 0: v *= max(0, 1 - damping h) each substep.
        check_finite: after each step (not while capturing) raise :class:`SolverError` on NaN/inf.
        tape_frames: differentiable models only: frames one ``wp.Tape`` may hold (>= 1).
    """

    model_kind: type = object
    """The model class the solver takes (a clear error for any other)."""

    def __init__(self, model, *, schedule=Schedule.AUTO, substeps=10, iterations=10, damping=0.0, check_finite=True,
                 tape_frames=1):
        if not isinstance(model, self.model_kind):
            raise SolverError(f"{type(self).__name__} takes a {self.model_kind.__name__}, got {type(model).__name__}"
                              f"{self._other_solver_hint(model)}")
        if int(substeps) < 1 or int(iterations) < 1:
            raise SolverError(f"substeps and iterations must be >= 1, got {substeps}, {iterations}")
        if not damping >= 0.0:
            raise SolverError(f"damping must be >= 0 [1/s], got {damping}")
        if int(tape_frames) < 1:
            raise SolverError(f"tape_frames must be >= 1, got {tape_frames}")
        self.model = model
        self.substeps, self.iterations = int(substeps), int(iterations)
        self.damping = float(damping)
        self.check_finite = bool(check_finite)
        self.frame = 0
        self.schedule, self.schedule_reason = self._choose_schedule(parse_schedule(schedule))

    @staticmethod
    def _other_solver_hint(model) -> str:
        name = type(model).__name__
        if name == "ModelVolumetric":
            return ": a volumetric head is stepped by decafsim.solvers.SolverVolumetric"
        if name == "Model":
            return ": a surface scene is stepped by decafsim.solvers.SolverXPBD"
        return ""

    def _choose_schedule(self, requested: Schedule) -> tuple[Schedule, str]:
        raise NotImplementedError

    @property
    def method(self) -> str:
        """The iteration of the running schedule: "gauss_seidel" or "jacobi"."""
        return self.schedule.method

    def _check_step(self, state_in, state_out, dt) -> float:
        """The checks every step makes before it launches anything; returns dt as a float."""
        if not dt > 0.0:
            raise SolverError(f"dt must be > 0 [s], got {dt}")
        if state_in is state_out or state_in.q.ptr == state_out.q.ptr:
            raise SolverError("step needs two distinct States (double buffering): step(state_a, state_b, ...)")
        return float(dt)

    def step(self, state_in, state_out, control, dt) -> None:
        """Advance one frame of ``dt`` [s] from ``state_in`` to ``state_out`` (distinct States)."""
        raise NotImplementedError
