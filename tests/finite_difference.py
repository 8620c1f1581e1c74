"""Finite differences of float32 rollouts whose loss scatters by round-off: a least-squares slope and its error."""

import numpy as np


def fd_slope(loss, eps=0.03, points=9):
    """Slope of ``loss(x)`` at x = 0 from a cubic least-squares fit on ``points`` steps in [-eps, eps], and its
    standard error from the fit's residuals.

    A float32 rollout's loss scatters by its round-off (~1e-5 of it), which a two-point central difference divides
    by the step; the fit averages the scatter over the points, the cubic term keeps the curvature of a wide step
    out of the slope, and the residuals measure the scatter on the machine at hand instead of assuming it.
    Returns (slope, standard error).
    """
    xs = np.linspace(-eps, eps, points)
    values = np.array([loss(float(x)) for x in xs])
    design = np.stack([np.ones_like(xs), xs, xs**2, xs**3], axis=1)
    coef, *_ = np.linalg.lstsq(design, values, rcond=None)
    resid = values - design @ coef
    sigma = float(np.sqrt(resid @ resid / (points - design.shape[1])))
    return float(coef[1]), sigma * float(np.sqrt(np.sum(np.linalg.pinv(design)[1] ** 2)))
