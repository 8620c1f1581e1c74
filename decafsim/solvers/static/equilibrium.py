"""One call for benchmarks and scripts: the quasi-static equilibrium of a model and control, timed
(:func:`solve_equilibrium`), with the same arguments as the float64 reference's ``equilibrium`` where they overlap
(``hand_path``, ``x0``), so the two can be compared pose for pose (benchmarks/bench_accuracy.py)."""

import time
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from .solver import SolverStatic

__all__ = ["StaticEquilibrium", "solve_equilibrium"]


@dataclass
class StaticEquilibrium:
    """What :func:`solve_equilibrium` found.

    Attributes:
        x: positions [m], float64 [N, 3] (pinned vertices at their targets).
        energy: E(x) [J] per scene, float64 [scene_count] (:meth:`SolverStatic.energy`: no contact term).
        seconds: wall time of the timed pass over the path [s] (solves only, device synchronised; kernel
            compilation excluded when ``warmup``). seconds_per_solve: per pose of the path, [len(path) + 1].
        stats: the :class:`StaticStats` of each pose (the path's, then the final control's).
        iterations, inner: Newton (VBD: sweep) and conjugate-gradient iterations summed over the path, per scene.
        converged: bool [scene_count], every pose converged.
        solver: the :class:`SolverStatic` used (reuse it: ``solve_equilibrium(..., solver=result.solver)``).
    """

    x: np.ndarray
    energy: np.ndarray
    seconds: float
    seconds_per_solve: list
    stats: list = field(repr=False)
    iterations: np.ndarray = None
    inner: np.ndarray = None
    converged: np.ndarray = None
    solver: SolverStatic = field(default=None, repr=False)


def _copy_control(model, control):
    """A fresh Control with ``control``'s arrays (the path sets hands on it, not on the caller's)."""
    out = model.control()
    if control is not None:
        for name in ("capsule_a0", "capsule_b0", "capsule_a1", "capsule_b1", "capsule_radius0", "capsule_radius1",
                     "pin_target0", "pin_target1", "track_target", "track_weight"):
            wp.copy(getattr(out, name), getattr(control, name))
        out._hand_set[:] = control._hand_set
    return out


def solve_equilibrium(model, control=None, *, hand_path=None, x0=None, solver=None, warmup=True, predict=True,
                      **options) -> StaticEquilibrium:
    """The quasi-static equilibrium of ``model`` under ``control`` by :class:`SolverStatic`, timed.

    Args:
        model: a surface Model (decafsim.sim.scene); control: its Control (None: the default one). The final pose
            is the control's frame-end hand (capsule_a1, capsule_b1, capsule_radius1), pins at pin_target1.
        hand_path: intermediate hand poses [(a [C, 3], b [C, 3], radius [C, 2]), ...] (every capsule of the model,
            as ``Control.capsule_a1``; the reference's argument), solved first in order, each from the last
            equilibrium: a deep press must approach as the simulation does (the energy is not convex).
        x0: start positions [m] [N, 3] (default: the rest pose).
        solver: a SolverStatic of this model to reuse (else one is made with ``options``, e.g. ``method="vbd"``,
            ``rtol=1e-3``).
        warmup: solve the whole path once untimed first (kernel compilation, caches), then time a second pass from
            the same start.
        predict: start each pose of the path from the secant extrapolation of the last two equilibria (by the
            finger's advance; continuation's predictor), which saves Newton iterations on a steady press.

    Returns:
        :class:`StaticEquilibrium` (x float64 [N, 3], energy, seconds, per-pose stats).
    """
    solver = solver or SolverStatic(model, **options)
    ctrl = _copy_control(model, control)
    final = tuple(a.numpy().copy() for a in (ctrl.capsule_a1, ctrl.capsule_b1, ctrl.capsule_radius1))
    poses = [tuple(np.asarray(p, np.float32) for p in pose) for pose in (hand_path or [])]
    if model.capsule_count:
        poses.append(final)
    state = model.state()
    start = model.rest_q.numpy() if x0 is None else np.asarray(x0, np.float32).reshape(-1, 3)

    def one_pass():
        state.q.assign(start)
        solver.reset()
        stats, seconds, history = [], [], []
        for k, pose in enumerate(poses or [None]):
            if pose is not None:
                ctrl.set_hand(pose[0], pose[1], pose[2].reshape(-1, 2), teleport=True)
            if predict and len(history) >= 2:
                state.q.assign(_secant(history, pose, poses[k - 1], poses[k - 2]))
            wp.synchronize_device(model.device)
            t0 = time.perf_counter()
            stats.append(solver.solve(state, ctrl))
            wp.synchronize_device(model.device)
            seconds.append(time.perf_counter() - t0)
            if predict:
                history = (history + [state.q.numpy().copy()])[-2:]
        return stats, seconds

    if warmup:
        one_pass()
    stats, seconds = one_pass()
    energy = solver.energy(state, ctrl)
    return StaticEquilibrium(x=state.q.numpy().astype(np.float64), energy=energy, seconds=float(sum(seconds)),
                             seconds_per_solve=seconds, stats=stats,
                             iterations=np.sum([s.iterations for s in stats], axis=0),
                             inner=np.sum([s.inner for s in stats], axis=0),
                             converged=np.all([s.converged for s in stats], axis=0), solver=solver)


def _secant(history, pose, last, before):
    """x_k + (x_k - x_{k-1}) * ratio, the ratio of the hand's advance to the next pose to its last advance
    (capsule end points, largest move); the last equilibrium where the hand stands still or turns back."""
    x1, x2 = history
    step = max(float(np.abs(pose[0] - last[0]).max()), float(np.abs(pose[1] - last[1]).max()))
    prev = max(float(np.abs(last[0] - before[0]).max()), float(np.abs(last[1] - before[1]).max()))
    d_now = (pose[0] - last[0]).reshape(-1)
    d_prev = (last[0] - before[0]).reshape(-1)
    if prev <= 0.0 or float(d_now @ d_prev) <= 0.0:
        return x2
    return x2 + (x2 - x1) * (step / prev)
