"""Gradients of SolverXPBD(warm_start=True) through wp.Tape against central finite differences (CPU).

The rollout, loss and parameters of tests/test_solver_grad.py, with the multipliers warm-started: the taped COLOURED
and JACOBI passes carry them from substep to substep and through the States from frame to frame
(solvers/xpbd/tape.py), and FD rollouts the fast CPU path of the same iteration with the warm start. The warm-started
loss bends more over the parameters than the restarted one (the stiffness FD moves 16 % between steps of 0.05 and
0.005), so the steps here are ten times smaller than there: at them the FD has settled to 0.3 % of its limit.
"""

import numpy as np
import pytest

import test_solver_grad as g

EPS_STIFFNESS = 0.005
EPS_TARGET = 1.0e-5
EPS_SHIFT = 1.0e-4


@pytest.fixture(scope="module", params=["coloured", "jacobi"])
def taped(request):
    return g.tape_grads(request.param, warm_start=True)


def _forward(taped, **kw):
    return g.forward(schedule=taped["fast"], warm_start=True, **kw)


def test_warm_forward_matches_the_fast_path_and_differs_from_the_restart(taped):
    """The taped warm-started forward equals the fast one of the same iteration (SEQUENTIAL or JACOBI) to float32, and
    differs from the restarted rollout (the comparison sees the warm start)."""
    fast, cold = _forward(taped), g.forward(schedule=taped["fast"])
    assert abs(taped["loss"] - fast) < 1e-6 * max(1.0, abs(fast)), f"{taped['schedule']}: {taped['loss']} vs {fast}"
    assert abs(fast - cold) > 1e-5, f"{taped['schedule']}: warm {fast} and restarted {cold} rollouts agree"


def test_warm_grad_vertex_stiffness(taped):
    """Along a random per-vertex direction of one sign (a zero-mean one moves the Jacobi loss by ~1e-7 of itself at
    these steps, below its float32 scatter)."""
    u = (0.5 + np.random.default_rng(7).random(len(g.V))) * ~g.PIN
    fd = (_forward(taped, stiffness=g.S0 + EPS_STIFFNESS * u) - _forward(taped, stiffness=g.S0 - EPS_STIFFNESS * u)) / (
        2 * EPS_STIFFNESS)
    g.check(f"stiffness ({taped['schedule']})", float(taped["stiffness"] @ u), fd)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_warm_grad_hand_translation(taped, axis):
    e = np.zeros(3)
    e[axis] = EPS_SHIFT
    fd = (_forward(taped, shift=e) - _forward(taped, shift=-e)) / (2 * EPS_SHIFT)
    g.check(f"hand translation[{axis}] ({taped['schedule']})", float(taped["translation"][axis]), fd)


def test_warm_grad_tracking_targets(taped):
    d = np.random.default_rng(11).normal(size=g.V.shape)
    fd = (_forward(taped, target=g.TARGET + EPS_TARGET * d) - _forward(taped, target=g.TARGET - EPS_TARGET * d)) / (
        2 * EPS_TARGET)
    g.check(f"tracking targets ({taped['schedule']})", float(np.sum(taped["target"] * d)), fd)
