"""Stiffness gradients of the checkpointed tuning rollout (decafsim.tuning.fit.Rollout) with the multipliers
warm-started (a scene's ``solver.dynamics: xpbd_warm``): the frames hand their multipliers on, so the backward hands
their adjoints back frame by frame; against finite differences of the same rollout."""

import dataclasses

import numpy as np
import pytest

from decafsim.errors import SceneError
from decafsim.tuning import params as tp
from decafsim.tuning.fit import Rollout, _loss, observation_weights
from finite_difference import fd_slope
from test_tuning import TRUE, sphere_problem


def test_warm_rollout_gradient_matches_finite_differences():
    """dL/dx of the poked regions' factors through 6 warm-started frames against a cubic least-squares slope over 9
    steps of +-6 %, at a start off the truth: within 2 % plus four standard errors, the slope resolved to 2 %."""
    pr = dataclasses.replace(sphere_problem(), dynamics="xpbd_warm")
    p = tp.RegionParams(pr.base_stiffness, {k: pr.regions[k] for k in TRUE})
    ro = Rollout(pr)
    assert ro.solver.warm_start, "the xpbd_warm scene should warm-start the rollout's solver"
    observed = ro.forward(p.stiffness(np.log([TRUE[k] for k in p.names])), 1.0)
    obs, w = observation_weights(pr, observed, pr.frames)
    x0 = np.log([TRUE[k] for k in p.names]) + np.array([0.3, -0.4, 0.2])
    loss, adj = _loss(ro.forward(p.stiffness(x0), p.scale(x0)), obs, w)
    g = p.vjp(x0, *ro.backward(adj))
    for k, name in enumerate(p.names):
        if name == "top":
            continue  # never touched: no gradient to compare
        e = np.zeros_like(x0)
        e[k] = 1.0
        slope, se = fd_slope(lambda eps: _loss(ro.forward(p.stiffness(x0 + eps * e), 1.0), obs, w)[0], eps=0.06, points=9)
        assert 4 * se < 0.02 * abs(slope), f"{name}: the finite differences do not resolve 2 % ({slope:.3e} +- {se:.1e})"
        assert abs(g[k] - slope) <= 0.02 * abs(slope) + 4 * se, (
            f"{name}: tape {g[k]:.6e} vs finite differences {slope:.6e} +- {se:.1e} mm^2 (loss {loss:.4g})")


def test_implicit_dynamics_is_refused_by_the_xpbd_rollouts():
    pr = dataclasses.replace(sphere_problem(), dynamics="implicit")
    with pytest.raises(SceneError, match="solver.dynamics 'implicit' has none"):
        Rollout(pr)
