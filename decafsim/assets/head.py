"""The embedded default head: skin, skull, iBUG-68 landmarks, regions and a parametric model.

No download: the head is sculpted procedurally (:mod:`.head_features`, :mod:`.head_build`,
:mod:`.head_meshing`) on first use (4-14 s on a 2-core CPU), stored as ``head-<hash>.npz`` under
``$DECAFSIM_CACHE/assets`` (default ``~/.cache/decafsim/assets``) and memoised in-process.
The hash covers the construction's source, so a changed recipe rebuilds. The build is
deterministic: same arrays every time.

Frame and units: FLAME's (metres, Y up, the face looking along +Z, the subject's left = +X),
origin between the ear canals at the height of the Frankfort plane.
"""

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import AssetError, ShapeError
from .head_model import HeadModel

__all__ = ["HeadAsset", "default_head", "head_cache_path"]

_MEMO = {}


@dataclass
class HeadAsset:
    """A head skin with the skull inside it, annotations and its parametric model.

    Attributes:
        V: skin vertices [m], float32 [vertex_count, 3].
        F: skin triangles, int32 [face_count, 3], counter-clockwise seen from outside.
        skull_V: skull vertices [m], float32 [skull_vertex_count, 3].
        skull_F: skull triangles, int32 [skull_face_count, 3], wound outward.
        landmarks: int32 [68] skin vertex indices in iBUG-68 order.
        named_points: str -> skin vertex index: forehead, glabella, nasion, rhinion, nose_tip,
            subnasale, mid_philtrum, pogonion, menton, left_cheek, right_cheek, left_gonion,
            right_gonion (left = subject's left = +X).
        regions: str -> bool [vertex_count]: forehead, nose, left_cheek, right_cheek, chin,
            lips, jaw, neck (``neck`` is what a solver pins).
        model: :class:`HeadModel` with ``v_template == V`` and ``faces == F``.
        source: ``"decafsim-default"`` or a file path.
    """

    V: np.ndarray
    F: np.ndarray
    skull_V: np.ndarray
    skull_F: np.ndarray
    landmarks: np.ndarray
    named_points: dict
    regions: dict
    model: HeadModel
    source: str = "decafsim-default"
    _depth: np.ndarray = field(default=None, repr=False, compare=False)

    def __post_init__(self):
        self.V = np.ascontiguousarray(self.V, np.float32)
        self.F = np.ascontiguousarray(self.F, np.int32)
        self.skull_V = np.ascontiguousarray(self.skull_V, np.float32)
        self.skull_F = np.ascontiguousarray(self.skull_F, np.int32)
        self.landmarks = np.ascontiguousarray(self.landmarks, np.int32)
        n = len(self.V)
        if self.V.ndim != 2 or self.V.shape[1] != 3 or self.F.ndim != 2 or self.F.shape[1] != 3:
            raise ShapeError(f"HeadAsset ({self.source}): V {self.V.shape} and F {self.F.shape} must be [*, 3]")
        if self.F.size and (self.F.min() < 0 or self.F.max() >= n):
            raise ShapeError(f"HeadAsset ({self.source}): F indexes vertex {self.F.max()}, only {n} vertices")
        if self.landmarks.shape != (68,):
            raise ShapeError(f"HeadAsset ({self.source}): landmarks has shape {self.landmarks.shape}, expected (68,)")
        for name, mask in self.regions.items():
            if np.shape(mask) != (n,):
                raise ShapeError(f"HeadAsset ({self.source}): region '{name}' has shape {np.shape(mask)}, "
                                 f"expected ({n},)")

    @property
    def vertex_count(self) -> int:
        """Number of skin vertices."""
        return len(self.V)

    @property
    def face_count(self) -> int:
        """Number of skin triangles."""
        return len(self.F)

    def tissue_depth(self) -> np.ndarray:
        """Nearest skin-to-skull distance [m] per skin vertex, float32 [vertex_count].

        For reporting (libigl point-mesh distance on the host); the stiffness module owns
        the device kernel.
        """
        if self._depth is None:
            from .._optional import require

            igl = require("igl")
            d2 = igl.point_mesh_squared_distance(self.V.astype(np.float64), self.skull_V.astype(np.float64),
                                                 self.skull_F.astype(np.int64))[0]
            self._depth = np.sqrt(d2).astype(np.float32)
        return self._depth


def _build_hash() -> str:
    from . import head_build, head_features, head_meshing

    h = hashlib.sha256(head_build.BUILD_VERSION.encode())
    for mod in (head_features, head_meshing, head_build):
        h.update(Path(mod.__file__).read_bytes())
    return h.hexdigest()[:16]


def head_cache_path() -> Path:
    """Where the built default head is cached: ``$DECAFSIM_CACHE/assets/head-<hash>.npz``."""
    root = Path(os.environ.get("DECAFSIM_CACHE", Path.home() / ".cache" / "decafsim"))
    return root / "assets" / f"head-{_build_hash()}.npz"


def _asset_from_arrays(a, source) -> HeadAsset:
    model = HeadModel(
        v_template=a["V"], faces=a["F"], shapedirs=a["shapedirs"], exprdirs=a["exprdirs"],
        joints=a["joints"], parents=a["parents"], weights=a["weights"], jaw_joint=1,
        expression_names=[str(s) for s in a["expression_names"]], source="embedded",
        shape_names=[str(s) for s in a["shape_names"]],
    )
    named = {str(k): int(v) for k, v in zip(a["named_names"], a["named_index"])}
    regions = {str(k): np.asarray(m, bool) for k, m in zip(a["region_names"], a["region_masks"])}
    return HeadAsset(V=a["V"], F=a["F"], skull_V=a["skull_V"], skull_F=a["skull_F"], landmarks=a["landmarks"],
                     named_points=named, regions=regions, model=model, source=source)


def build_default_head_arrays() -> dict:
    """Run the construction (no cache): dict of NumPy arrays, see :func:`head_build.build_head_arrays`."""
    from .head_build import build_head_arrays

    return build_head_arrays()


def default_head(*, use_cache: bool = True) -> HeadAsset:
    """The embedded default head (about 5,000 skin vertices, FLAME scale and frame).

    Args:
        use_cache: read / write the on-disk cache and the in-process memo. ``False`` rebuilds.

    Returns:
        :class:`HeadAsset` (arrays shared with the memo: copy before modifying them).

    Raises:
        AssetError: the cache file exists but is unreadable (delete it to rebuild).
        MissingDependencyError: trimesh / libigl / fast-simplification missing for a build.
    """
    if not use_cache:
        return _asset_from_arrays(build_default_head_arrays(), "decafsim-default")
    path = head_cache_path()
    key = str(path)
    if key in _MEMO:
        return _MEMO[key]
    if path.is_file():
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except Exception as exc:  # corrupt or truncated file
            raise AssetError(f"{path}: cached default head is unreadable ({exc}). Delete the file to rebuild.") from exc
    else:
        arrays = build_default_head_arrays()
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + f".tmp{os.getpid()}")
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)
        os.replace(tmp, path)
    asset = _asset_from_arrays(arrays, "decafsim-default")
    _MEMO[key] = asset
    return asset
