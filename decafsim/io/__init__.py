"""Loaders for user assets: triangle meshes (trimesh), FLAME and MANO model files, heads.

Names load lazily, so ``import decafsim.io`` pulls in neither trimesh nor libigl:

- ``load_mesh(path, *, weld="auto", scale=1.0, require_closed=False)`` -> ``(V, F)``
  float32 [n, 3] / int32 [m, 3] (:mod:`decafsim.io.mesh`)
- ``load_flame(path, *, shape_count=10, expression_count=10)`` -> :class:`~decafsim.assets.head_model.HeadModel`
  (:mod:`decafsim.io.flame`)
- ``load_head(skin, skull=None, *, landmarks=None)`` -> :class:`~decafsim.assets.head.HeadAsset`
  (:mod:`decafsim.io.head`)
- ``load_mano(...)`` -> the hand model (:mod:`decafsim.io.mano`)
- ``UserModels(head_model, hand_model, skull)``, ``flame_stiffness(path, skull=None)``: a user's FLAME
  head (and its SSD stiffness) and MANO hand for synthetic data in their topologies
  (:mod:`decafsim.io.user_models`)
"""

import importlib

_LAZY = {
    "load_mesh": "mesh",
    "weld_vertices": "mesh",
    "read_obj": "mesh",
    "load_flame": "flame",
    "read_flame": "flame",
    "load_head": "head",
    "load_mano": "mano",
    "UserModels": "user_models",
    "flame_stiffness": "user_models",
}

__all__ = sorted(_LAZY)


def __getattr__(name):
    if name in _LAZY:
        module = importlib.import_module(f".{_LAZY[name]}", __name__)
        return getattr(module, name)
    raise AttributeError(f"module 'decafsim.io' has no attribute '{name}'")


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
