"""Lazy imports of optional packages with an error that names the extra to install."""

import importlib

from .errors import MissingDependencyError

# import name -> (pip package, decafsim extra)
_EXTRAS = {
    "pxr": ("usd-core", "usd"),
    "trimesh": ("trimesh", "mesh"),
    "igl": ("libigl", "mesh"),
    "scipy": ("scipy", "mesh"),
    "fast_simplification": ("fast-simplification", "mesh"),
    "pytetwild": ("pytetwild", "tetra"),
    "pyvista": ("pyvista", "tetra"),
    "matplotlib": ("matplotlib", "viz"),
    "PIL": ("pillow", "viz"),
    "torch": ("torch==2.13.0", "learning"),
    "yaml": ("pyyaml", "data"),
    "ray": ("ray", "data"),
    "isal": ("isal", "data"),
}


def require(module: str):
    """Import ``module`` (e.g. ``"pxr.Usd"``) or raise :class:`MissingDependencyError`.

    The error names the pip package and the decafsim extra that provides it.
    """
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        top = module.split(".")[0]
        package, extra = _EXTRAS.get(top, (top, "all"))
        raise MissingDependencyError(
            f"decafsim needs the optional package '{package}' for this feature "
            f"(import of '{module}' failed: {exc}). Install it with "
            f"`pip install 'decafsim[{extra}]'` or `make install`."
        ) from exc
