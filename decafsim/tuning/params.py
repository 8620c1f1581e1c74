"""Stiffness parameterisations for sweeps and calibration (issue #7).

The solver maps a per-vertex stiffness s to XPBD compliance log-linearly
(``decafsim.sim.scene``): ``alpha = alpha_stiff^s alpha_soft^(1 - s) / stiffness_scale``, so the
stiffness k = 1 / alpha of an element is ``k(s) = k_soft exp(s L)`` with
``L = log(alpha_soft / alpha_stiff)`` (log 1000 for the default ranges). A stiffness factor
c on a vertex is therefore the shift ``s -> s + log(c) / L``: exact, linear in log(c), with
no clipping, so gradients never vanish. The solver does not clamp s, so a shifted value
outside [0, 1] extrapolates the same exponential (stiffer than alpha_stiff or softer than
alpha_soft); :func:`decafsim.tuning.fit.fitted_map` clips only when a map is saved.

Every parameterisation works on a vector x of *log* parameters (log factor, log exponent)
with box bounds, and gives

* ``stiffness(x)`` -> per-vertex s, float64 [n] (may leave [0, 1], see above);
* ``scale(x)`` -> the global ``model.stiffness_scale`` (multiplies stretch and bending
  stiffness of the scene; 1 where the parameterisation has no global scale);
* ``vjp(x, grad_s, grad_scale)`` -> dLoss/dx from dLoss/ds [n] and dLoss/dscale (chain rule
  on the host: the map is cheap and this keeps the Warp tape to the solver);
* ``prior(x)`` -> (value, gradient) of a regulariser added to the loss (0 unless given);
* ``values(x)`` -> {name: physical value} (factor or exponent).

Kinds: :class:`ExponentParams` (the SSD exponent b of Eq. 15 with a global scale),
:class:`RegionParams` (one stiffness factor per region) and :class:`VertexParams` (one
factor per vertex with a cotangent-Laplacian smoothness prior).
"""

import math

import numpy as np

from ..errors import StiffnessError

__all__ = [
    "LOG_RATIO",
    "DEFAULT_REGIONS",
    "log_ratio",
    "disjoint_regions",
    "normalised_distance",
    "ExponentParams",
    "RegionParams",
    "VertexParams",
]

LOG_RATIO = math.log(1.0e-1 / 1.0e-4)
"""L = log(alpha_soft / alpha_stiff) of SceneBuilder.add_head's default stretch and bending ranges (both 1000)."""

DEFAULT_REGIONS = ("forehead", "nose", "left_cheek", "right_cheek", "chin", "lips", "jaw", "neck")
"""Regions of the default head, in the priority order :func:`disjoint_regions` uses."""


def log_ratio(compliance_range=(1.0e-4, 1.0e-1)) -> float:
    """L = log(alpha_soft / alpha_stiff) of a (alpha_stiff, alpha_soft) compliance range."""
    stiff, soft = (float(a) for a in compliance_range)
    if not 0.0 < stiff < soft:
        raise StiffnessError(f"compliance range needs 0 < alpha_stiff < alpha_soft, got {compliance_range}")
    return math.log(soft / stiff)


def disjoint_regions(regions: dict, names=None) -> dict:
    """Make region masks disjoint: a vertex in several regions belongs to the first in ``names``.

    Args:
        regions: {name: bool mask [n] or vertex indices}. names: order (default: the dict's).
    Returns:
        {name: bool [n]} in ``names`` order; regions left empty are dropped.
    """
    names = list(regions) if names is None else list(names)
    missing = [k for k in names if k not in regions]
    if missing:
        raise StiffnessError(f"unknown region(s) {missing}; the head has {sorted(regions)}")
    masks = {}
    n = None
    for k in regions:
        a = np.asarray(regions[k])
        if a.dtype == bool:
            n = len(a)
            break
    if n is None:
        n = 1 + max(int(np.max(regions[k])) for k in regions if np.size(regions[k]))
    taken = np.zeros(n, bool)
    for k in names:
        a = np.asarray(regions[k])
        m = a.astype(bool) if a.dtype == bool else np.isin(np.arange(n), a)
        m = m & ~taken
        taken |= m
        if m.any():
            masks[k] = m
    return masks


class _Params:
    """Shared parts: names, x0, bounds, prior = 0."""

    names: list
    x0: np.ndarray
    lower: np.ndarray
    upper: np.ndarray

    def _bounds(self, count, bounds):
        lo, hi = (float(b) for b in bounds)
        if not 0.0 < lo <= 1.0 <= hi < math.inf:
            raise StiffnessError(f"factor bounds must satisfy 0 < low <= 1 <= high < inf, got {bounds}")
        self.lower = np.full(count, math.log(lo))
        self.upper = np.full(count, math.log(hi))

    def clip(self, x) -> np.ndarray:
        """x projected onto the bounds."""
        return np.clip(np.asarray(x, np.float64), self.lower, self.upper)

    def scale(self, x) -> float:
        return 1.0

    def prior(self, x):
        return 0.0, np.zeros(len(self.names))

    def values(self, x) -> dict:
        """{name: stiffness factor} (exp of the log parameters)."""
        return {k: float(math.exp(v)) for k, v in zip(self.names, np.asarray(x, np.float64))}


class ExponentParams(_Params):
    """The SSD exponent b of Eq. 15 and a global stiffness scale: x = (log b, log scale).

    s_i = (1 - d_hat_i)^b with the normalised skull-skin distance d_hat [n] in [0, 1]
    (Eq. 16); the scale goes to ``model.stiffness_scale`` (k -> scale k for every element).

    Args:
        distance_hat: d_hat [n] (e.g. from :func:`normalised_distance`).
        exponent, scale: start values (b > 0, scale > 0).
        exponent_bounds, scale_bounds: (low, high) box of b and of the scale.
    """

    def __init__(self, distance_hat, *, exponent=4.0, scale=1.0, exponent_bounds=(0.25, 32.0), scale_bounds=(0.05, 20.0)):
        d = np.asarray(distance_hat, np.float64)
        if d.ndim != 1 or not np.all(np.isfinite(d)) or d.min() < 0.0 or d.max() > 1.0:
            raise StiffnessError(f"distance_hat must be finite values in [0, 1], shape [n]; got shape {d.shape}")
        if not (exponent > 0 and scale > 0):
            raise StiffnessError(f"exponent and scale must be > 0, got {exponent}, {scale}")
        self.base = 1.0 - d
        self.names = ["exponent", "scale"]
        self.x0 = np.array([math.log(exponent), math.log(scale)])
        eb = [math.log(float(b)) for b in exponent_bounds]
        sb = [math.log(float(b)) for b in scale_bounds]
        if not (eb[0] < eb[1] and sb[0] <= 0.0 <= sb[1]):
            raise StiffnessError(f"bad bounds: exponent {exponent_bounds}, scale {scale_bounds} (scale must include 1)")
        self.lower = np.array([eb[0], sb[0]])
        self.upper = np.array([eb[1], sb[1]])

    def stiffness(self, x) -> np.ndarray:
        return self.base ** math.exp(float(x[0]))

    def scale(self, x) -> float:
        return float(math.exp(float(x[1])))

    def vjp(self, x, grad_s, grad_scale) -> np.ndarray:
        b = math.exp(float(x[0]))
        s = self.base ** b
        with np.errstate(divide="ignore", invalid="ignore"):
            ds_dlogb = np.where(self.base > 0.0, b * s * np.log(np.where(self.base > 0.0, self.base, 1.0)), 0.0)
        return np.array([float(np.dot(grad_s, ds_dlogb)), float(grad_scale) * self.scale(x)])


def normalised_distance(distance, *, max_distance=math.inf) -> np.ndarray:
    """d_hat of Eq. 16 from raw skin-skull distances [m] [n], clamped at ``max_distance`` [m] first."""
    d = np.minimum(np.asarray(distance, np.float64), float(max_distance))
    span = d.max() - d.min()
    if not span > 0.0:
        raise StiffnessError("all skin-skull distances are equal: Eq. 16 is undefined")
    return (d - d.min()) / span


class RegionParams(_Params):
    """One stiffness factor per region: x_r = log(c_r); s_i = base_i + x_r / L for i in region r.

    Vertices in no region keep ``base``. Regions must be disjoint (see
    :func:`disjoint_regions`). A factor c_r multiplies the stretch and bending stiffness of
    every element whose vertices are all in r (elements on a border take the mean s).

    Args:
        base: start per-vertex s [n] (a map's ``stiffness`` or uniform).
        regions: {name: bool [n]} disjoint masks.
        bounds: (low, high) box of every factor.
        log_ratio: L (see :data:`LOG_RATIO`).
    """

    def __init__(self, base, regions: dict, *, bounds=(0.05, 20.0), log_ratio=LOG_RATIO):
        self.base = np.asarray(base, np.float64).copy()
        n = len(self.base)
        if not regions:
            raise StiffnessError("RegionParams needs at least one region")
        self.names = list(regions)
        M = np.zeros((len(self.names), n))
        for k, name in enumerate(self.names):
            m = np.asarray(regions[name], bool)
            if m.shape != (n,):
                raise StiffnessError(f"region '{name}' mask has shape {m.shape}, expected [{n}]")
            M[k] = m
        overlap = np.flatnonzero(M.sum(axis=0) > 1)
        if overlap.size:
            raise StiffnessError(f"regions overlap at vertices {overlap[:5].tolist()}; pass them through disjoint_regions")
        self.masks = M
        self.L = float(log_ratio)
        self.x0 = np.zeros(len(self.names))
        self._bounds(len(self.names), bounds)

    def stiffness(self, x) -> np.ndarray:
        return self.base + (np.asarray(x, np.float64) @ self.masks) / self.L

    def vjp(self, x, grad_s, grad_scale) -> np.ndarray:
        return self.masks @ np.asarray(grad_s, np.float64) / self.L


class VertexParams(_Params):
    """One stiffness factor per free vertex, x_i = log(c_i), s_i = base_i + x_i / L, with a smoothness prior.

    prior(x) = smoothness * x^T K x, K = -cotmatrix(V, F) (libigl; positive semi-definite,
    zero on constants): the Dirichlet energy of the log-factor field, so only its variation
    is penalised, not its mean. Pinned / unobserved vertices can be left out with ``free``.

    Args:
        base: start s [n]. V [m] [n, 3], F [f, 3]: the rest mesh for the cotangent weights.
        free: bool [n] of vertices that get a parameter (default all).
        smoothness: weight of the prior, in loss units (mm^2) per unit Dirichlet energy.
        bounds, log_ratio: as :class:`RegionParams`.
    """

    def __init__(self, base, V, F, *, free=None, smoothness=1.0e-3, bounds=(0.05, 20.0), log_ratio=LOG_RATIO):
        from .._optional import require

        igl = require("igl")
        self.base = np.asarray(base, np.float64).copy()
        n = len(self.base)
        self.free = np.ones(n, bool) if free is None else np.asarray(free, bool)
        if self.free.shape != (n,):
            raise StiffnessError(f"free must be a bool mask [{n}], got {self.free.shape}")
        self.index = np.flatnonzero(self.free)
        self.names = [f"v{i}" for i in self.index]
        C = igl.cotmatrix(np.asarray(V, np.float64), np.asarray(F, np.int64))
        K = (-C).tocsr()
        self.K = K[self.index][:, self.index].tocsr()
        if not smoothness >= 0.0:
            raise StiffnessError(f"smoothness must be >= 0, got {smoothness}")
        self.smoothness = float(smoothness)
        self.L = float(log_ratio)
        self.x0 = np.zeros(len(self.index))
        self._bounds(len(self.index), bounds)

    def stiffness(self, x) -> np.ndarray:
        s = self.base.copy()
        s[self.index] += np.asarray(x, np.float64) / self.L
        return s

    def vjp(self, x, grad_s, grad_scale) -> np.ndarray:
        return np.asarray(grad_s, np.float64)[self.index] / self.L

    def prior(self, x):
        x = np.asarray(x, np.float64)
        Kx = self.K @ x
        return float(self.smoothness * x @ Kx), 2.0 * self.smoothness * Kx
