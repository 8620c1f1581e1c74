"""Colour maps for displayColor without matplotlib: 33-entry viridis and magma tables, linearly interpolated.

The tables are matplotlib's viridis and magma sampled at 33 evenly spaced points (rounded to
4 decimals); linear interpolation between them stays within 0.011 (per channel) of matplotlib's 256-entry maps.
:func:`indexed_colormap` gives the same colours quantised to :data:`COLOR_LEVELS` levels as a
palette plus one index per value: what the writer stores as an indexed ``displayColor``.
"""

import numpy as np

from ..errors import UsdError

__all__ = ["colormap", "indexed_colormap", "COLORMAPS", "COLOR_LEVELS"]

COLOR_LEVELS = 1024  # quantisation error below half a step of an 8-bit display (see indexed_colormap)

_VIRIDIS = np.array(
    [
        (0.2670, 0.0049, 0.3294),
        (0.2770, 0.0503, 0.3757),
        (0.2823, 0.0950, 0.4173),
        (0.2829, 0.1359, 0.4534),
        (0.2788, 0.1755, 0.4834),
        (0.2706, 0.2141, 0.5071),
        (0.2590, 0.2515, 0.5247),
        (0.2450, 0.2877, 0.5373),
        (0.2297, 0.3224, 0.5457),
        (0.2143, 0.3556, 0.5512),
        (0.1994, 0.3876, 0.5546),
        (0.1856, 0.4186, 0.5568),
        (0.1727, 0.4488, 0.5579),
        (0.1607, 0.4785, 0.5581),
        (0.1490, 0.5081, 0.5573),
        (0.1378, 0.5375, 0.5549),
        (0.1276, 0.5669, 0.5506),
        (0.1206, 0.5964, 0.5436),
        (0.1206, 0.6258, 0.5335),
        (0.1323, 0.6550, 0.5197),
        (0.1579, 0.6838, 0.5017),
        (0.1966, 0.7118, 0.4792),
        (0.2461, 0.7389, 0.4520),
        (0.3041, 0.7647, 0.4199),
        (0.3692, 0.7889, 0.3829),
        (0.4401, 0.8111, 0.3410),
        (0.5160, 0.8312, 0.2943),
        (0.5958, 0.8487, 0.2433),
        (0.6785, 0.8637, 0.1895),
        (0.7624, 0.8764, 0.1371),
        (0.8456, 0.8873, 0.0997),
        (0.9261, 0.8973, 0.1041),
        (0.9932, 0.9062, 0.1439),
    ],
    np.float32,
)

_MAGMA = np.array(
    [
        (0.0015, 0.0005, 0.0139),
        (0.0137, 0.0118, 0.0687),
        (0.0396, 0.0311, 0.1335),
        (0.0743, 0.0520, 0.2027),
        (0.1131, 0.0655, 0.2768),
        (0.1590, 0.0684, 0.3527),
        (0.2117, 0.0620, 0.4186),
        (0.2654, 0.0602, 0.4618),
        (0.3167, 0.0717, 0.4854),
        (0.3660, 0.0903, 0.4980),
        (0.4147, 0.1104, 0.5047),
        (0.4635, 0.1299, 0.5077),
        (0.5128, 0.1482, 0.5076),
        (0.5629, 0.1654, 0.5047),
        (0.6136, 0.1818, 0.4985),
        (0.6649, 0.1981, 0.4888),
        (0.7164, 0.2150, 0.4753),
        (0.7674, 0.2337, 0.4578),
        (0.8169, 0.2559, 0.4365),
        (0.8633, 0.2837, 0.4124),
        (0.9043, 0.3196, 0.3881),
        (0.9372, 0.3649, 0.3686),
        (0.9609, 0.4183, 0.3596),
        (0.9767, 0.4762, 0.3645),
        (0.9867, 0.5356, 0.3822),
        (0.9928, 0.5949, 0.4103),
        (0.9961, 0.6537, 0.4462),
        (0.9973, 0.7118, 0.4882),
        (0.9969, 0.7696, 0.5349),
        (0.9951, 0.8271, 0.5857),
        (0.9924, 0.8843, 0.6401),
        (0.9894, 0.9415, 0.6975),
        (0.9871, 0.9914, 0.7495),
    ],
    np.float32,
)

COLORMAPS = {"viridis": _VIRIDIS, "magma": _MAGMA}


def colormap(values, *, name: str = "viridis", vmin: float | None = None, vmax: float | None = None) -> np.ndarray:
    """Map scalars to RGB colours in [0, 1].

    Args:
        values: scalars, any shape [...]; non-finite values raise.
        name: ``"viridis"`` or ``"magma"``.
        vmin, vmax: the values mapped to the first and last colour; default the min and max of
            ``values``. Values outside are clamped. ``vmin == vmax`` maps everything to the first colour.

    Returns:
        float32 [..., 3] colours (linear interpolation in the table).

    Raises:
        UsdError: unknown ``name`` or non-finite ``values``.
    """
    if name not in COLORMAPS:
        raise UsdError(f"unknown colour map '{name}': choose one of {sorted(COLORMAPS)}")
    table = COLORMAPS[name]
    v = np.asarray(values, np.float64)
    if v.size and not np.all(np.isfinite(v)):
        bad = int(np.flatnonzero(~np.isfinite(v.ravel()))[0])
        raise UsdError(f"colormap: value at flat index {bad} is {v.ravel()[bad]}; colours need finite values")
    if vmin is None:
        vmin = float(v.min()) if v.size else 0.0
    if vmax is None:
        vmax = float(v.max()) if v.size else 1.0
    lo, hi = float(vmin), float(vmax)
    span = hi - lo
    u = np.zeros_like(v) if span <= 0 else np.clip((v - lo) / span, 0.0, 1.0)
    x = u * (len(table) - 1)
    i = np.minimum(x.astype(np.int64), len(table) - 2)
    w = (x - i)[..., None]
    return ((1.0 - w) * table[i] + w * table[i + 1]).astype(np.float32)


def indexed_colormap(values, *, name: str = "viridis", vmin: float, vmax: float, levels: int = COLOR_LEVELS):
    """Map scalars to a palette of at most ``levels`` colours and one palette index per value.

    Each value is clamped to [vmin, vmax], scaled to [0, 1] and rounded to the nearest of
    ``levels`` evenly spaced levels, which are coloured with :func:`colormap`; the palette holds
    only the levels that occur, in increasing order. ``palette[indices]`` differs from
    ``colormap(values, ...)`` by at most half a level times the map's steepest slope (2.7 per
    channel for viridis, 2.4 for magma): 0.0013 for the default 1024 levels, a third of an
    8-bit display step.

    Args:
        values: scalars, float [n]; non-finite values raise.
        name: ``"viridis"`` or ``"magma"``.
        vmin, vmax: the values mapped to the first and last colour; ``vmin >= vmax`` maps
            everything to the first colour (as :func:`colormap` does).
        levels: number of quantisation levels, at least 2.

    Returns:
        (palette float32 [k, 3] with k <= levels, indices int32 [n] into the palette).

    Raises:
        UsdError: unknown ``name``, non-finite ``values`` or ``levels`` < 2.
    """
    if int(levels) < 2:
        raise UsdError(f"indexed_colormap: levels={levels} must be at least 2")
    v = np.asarray(values, np.float64).ravel()
    colormap(v[:1], name=name)  # validates the name
    if v.size and not np.all(np.isfinite(v)):
        bad = int(np.flatnonzero(~np.isfinite(v))[0])
        raise UsdError(f"indexed_colormap: value {bad} is {v[bad]}; colours need finite values")
    lo, hi = float(vmin), float(vmax)
    span = hi - lo
    u = np.zeros_like(v) if span <= 0 else np.clip((v - lo) / span, 0.0, 1.0)
    level = np.rint(u * (levels - 1)).astype(np.int64)
    present = np.flatnonzero(np.bincount(level, minlength=levels))
    remap = np.zeros(levels, np.int32)
    remap[present] = np.arange(present.size, dtype=np.int32)
    palette = colormap(present / (levels - 1), name=name, vmin=0.0, vmax=1.0)
    return palette, remap[level]
