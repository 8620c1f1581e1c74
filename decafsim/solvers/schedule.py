"""Which kernels a solver runs: the :class:`Schedule` and the AUTO choice (docs/solver.md, "Schedules").

Every schedule computes the same XPBD physics with the same per-constraint functions; they differ in
how the constraints are ordered (Gauss-Seidel in colour order, or Jacobi with mass splitting) and in
how the work is launched. AUTO takes the fastest path measured for the device, the batch and the
model's features (benchmarks/README.md, docs/design/solver.md), and falls back, with a reason, where
a path's limits (a shared-memory tile, one block per SM) do not hold.
"""

import enum

from ..errors import SolverError

__all__ = ["Schedule", "parse_schedule", "choose_xpbd", "choose_volumetric", "BLOCK_MIN_SCENES",
           "VOLUMETRIC_BLOCK_MIN_SCENES"]


class Schedule(str, enum.Enum):
    """The solver paths. Gauss-Seidel: SEQUENTIAL, COLOURED, BLOCK; Jacobi (mass splitting): JACOBI, PERSISTENT."""

    AUTO = "auto"
    """The fastest verified path for the device, batch size and features (the table in docs/solver.md)."""
    SEQUENTIAL = "sequential"
    """Gauss-Seidel, one CPU thread per scene walks every constraint in colour order: one launch per frame."""
    COLOURED = "coloured"
    """Gauss-Seidel, one launch per colour of constraints (any device; the differentiable path)."""
    BLOCK = "block"
    """One CUDA block per scene runs the whole frame in one launch (batches): Gauss-Seidel for the surface solver, the
    persistent kernel's Jacobi phases for the volumetric one."""
    JACOBI = "jacobi"
    """Jacobi with mass splitting, launches per iteration (any device; differentiable): two for the surface solver,
    four for the volumetric one."""
    PERSISTENT = "persistent"
    """Jacobi with mass splitting, one persistent CUDA launch per frame (the surface solver: the mesh in shared-memory
    tiles; the volumetric one: its launches' passes between grid barriers, and a one-thread CPU reference)."""

    @property
    def method(self) -> str:
        """"gauss_seidel" or "jacobi" (AUTO: undecided until a solver resolves it)."""
        if self is Schedule.AUTO:
            raise SolverError("Schedule.AUTO has no method until a solver resolves it (solver.schedule)")
        return "jacobi" if self in (Schedule.JACOBI, Schedule.PERSISTENT) else "gauss_seidel"


BLOCK_MIN_SCENES = 64
"""From this many scenes on, AUTO runs BLOCK on CUDA: fewer cannot hide one block's latency (H200, default
head, 10 x 10: one scene 32.9 ms per frame in BLOCK vs 22.0 COLOURED; 64 scenes 37.9 vs 39.1; 256 55.9 vs 93.4)."""


VOLUMETRIC_BLOCK_MIN_SCENES = 64
"""From this many volumetric heads on, AUTO runs BLOCK on CUDA (H100, default head, 10 x 10, ms per frame of all
heads, BLOCK / persistent kernel / Jacobi launches: 16 heads 40.4 / 13.0 / 19.3; 64 heads 45.0 / 47.8 / 49.9; 128 heads
67.5 / 102.5 / 95.8; benchmarks/results/bench_volumetric_h100_x*.json)."""


def parse_schedule(value) -> Schedule:
    """A :class:`Schedule` from itself or its name (case-insensitive); SolverError naming the valid ones."""
    if isinstance(value, Schedule):
        return value
    if isinstance(value, str):
        try:
            return Schedule(value.strip().lower())
        except ValueError:
            pass
    names = ", ".join(s.value for s in Schedule)
    raise SolverError(f"schedule must be one of {names} (or a decafsim.solvers.Schedule), got {value!r}")


def choose_xpbd(requested: Schedule, *, device_is_cuda: bool, scene_count: int, requires_grad: bool,
                persistent_fit, warm_start: bool = False) -> tuple[Schedule, str]:
    """The surface solver's schedule and the reason for it.

    Args:
        requested: the user's schedule (AUTO or a path).
        persistent_fit: callable -> (fits: bool, why: str), whether the mesh fits the persistent kernel's
            shared-memory blocks on this device (called only where PERSISTENT is considered).
        warm_start: warm-started multipliers (kernels/xpbd_warm.py), which every schedule runs (PERSISTENT where
            ``persistent_fit`` admits it: its dataflow form); the choice is the same, its reason says so.

    Raises:
        SolverError: an explicit schedule the model or device cannot run, with the reason.
    """
    schedule, why = _choose_xpbd(requested, device_is_cuda=device_is_cuda, scene_count=scene_count,
                                 requires_grad=requires_grad, persistent_fit=persistent_fit)
    return schedule, (why + ", warm start" if warm_start else why)


def _choose_xpbd(requested: Schedule, *, device_is_cuda: bool, scene_count: int, requires_grad: bool,
                 persistent_fit) -> tuple[Schedule, str]:
    if requires_grad:
        if requested is Schedule.AUTO:
            return Schedule.COLOURED, "differentiable model: the taped Gauss-Seidel colour launches"
        if requested not in (Schedule.COLOURED, Schedule.JACOBI):
            raise SolverError(f"schedule {requested.value!r} is not differentiable: a model with requires_grad runs "
                              "'coloured' or 'jacobi'")
        return requested, "requested (differentiable)"
    if not device_is_cuda:
        if requested is Schedule.AUTO:
            return Schedule.SEQUENTIAL, "CPU: one thread per scene, one launch per frame"
        if requested is Schedule.PERSISTENT:
            raise SolverError("schedule 'persistent' is a CUDA kernel; on the CPU 'jacobi' gives the same Jacobi iteration")
        return requested, "requested"
    if requested is Schedule.SEQUENTIAL:
        raise SolverError("schedule 'sequential' runs one thread per scene and is meant for the CPU; on CUDA use 'block' "
                          "(the same order and result) or 'auto'")
    if requested is Schedule.PERSISTENT:
        fits, why = persistent_fit()
        if not fits:
            raise SolverError(f"schedule 'persistent' does not fit this model: {why}")
        return requested, "requested"
    if requested is not Schedule.AUTO:
        return requested, "requested"
    if scene_count >= BLOCK_MIN_SCENES:
        return Schedule.BLOCK, f"CUDA, {scene_count} scenes >= {BLOCK_MIN_SCENES}: one block per scene"
    fits, why = persistent_fit()
    if fits:
        return Schedule.PERSISTENT, f"CUDA, {scene_count} scene(s): one persistent launch per frame ({why})"
    return Schedule.COLOURED, f"CUDA, {scene_count} scene(s); the persistent kernel does not fit ({why})"


def choose_volumetric(requested: Schedule, *, device_is_cuda: bool, requires_grad: bool,
                      persistent_fit=None, scene_count: int = 1) -> tuple[Schedule, str]:
    """The volumetric solver's schedule (SEQUENTIAL, COLOURED, JACOBI, PERSISTENT or BLOCK: the persistent kernel's
    Jacobi phases with one block per scene, block barriers) and the reason for it.

    AUTO: the CPU walks the tets in colour order in one thread per scene; CUDA runs the persistent Jacobi kernel
    where ``persistent_fit()`` -> (fits, why) says its grid gives every thread at most one item of a phase (H100,
    default head, 10 x 10 with the hand: 1.83 ms per frame against 9.25 for the Jacobi launches), BLOCK from
    VOLUMETRIC_BLOCK_MIN_SCENES scenes on, and between them the persistent kernel looping over its items; a
    differentiable model the colour launches.
    """
    allowed = (Schedule.AUTO, Schedule.SEQUENTIAL, Schedule.COLOURED, Schedule.JACOBI, Schedule.PERSISTENT,
               Schedule.BLOCK)
    if requested not in allowed:
        raise SolverError(f"SolverVolumetric runs the schedules {', '.join(s.value for s in allowed)}, got "
                          f"{requested.value!r}")
    if requires_grad:
        if requested is Schedule.SEQUENTIAL:
            raise SolverError("schedule 'sequential' is not differentiable: a model with requires_grad runs 'coloured' "
                              "or 'jacobi'")
        if requested is Schedule.AUTO:
            return Schedule.COLOURED, "differentiable model: the taped Gauss-Seidel colour launches"
        if requested in (Schedule.PERSISTENT, Schedule.BLOCK):
            raise SolverError(f"schedule {requested.value!r} is not differentiable: a model with requires_grad runs "
                              "'coloured' or 'jacobi'")
        return requested, "requested (differentiable)"
    if requested is Schedule.SEQUENTIAL and device_is_cuda:
        raise SolverError("schedule 'sequential' is meant for the CPU; on CUDA use 'jacobi' or 'coloured'")
    if requested is not Schedule.AUTO:
        return requested, "requested"
    if device_is_cuda:
        fits, why = persistent_fit() if persistent_fit is not None else (False, "no fit given")
        if fits:
            return Schedule.PERSISTENT, f"CUDA: the Jacobi passes in one persistent launch per frame ({why})"
        if scene_count >= VOLUMETRIC_BLOCK_MIN_SCENES:
            return Schedule.BLOCK, (f"CUDA, {scene_count} heads >= {VOLUMETRIC_BLOCK_MIN_SCENES}: the persistent "
                                    f"kernel's phases with one block per head (its whole grid would loop: {why})")
        return Schedule.PERSISTENT, (f"CUDA, {scene_count} heads < {VOLUMETRIC_BLOCK_MIN_SCENES}: one persistent "
                                     f"launch per frame, each thread looping over its items ({why})")
    return Schedule.SEQUENTIAL, "CPU: one thread per scene walks the tets in colour order"
