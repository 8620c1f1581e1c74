"""The simulated scene: builders, the static :class:`Model`, the per-frame :class:`State` and :class:`Control`.

- :mod:`.scene`: :class:`SceneBuilder` -> :class:`Model` (surface heads, hands, mesh colliders), :class:`State`.
- :mod:`.control`: :class:`Control` (hand capsules, pin and tracking targets over a frame), the checked hand entry.
- :mod:`.volumetric`: the tetrahedral head (``VolumetricHead``, ``VolumetricBuilder`` -> ``ModelVolumetric``).
- :mod:`.recording`: :class:`~decafsim.sim.recording.Recording`, the frames of a run.
- :mod:`.scenario` and :mod:`.simulation`: scene files and the main job (``run_scenario``).

The solvers that step these models are in :mod:`decafsim.solvers`.
"""

from .control import Control
from .scene import Model, SceneBuilder, State

__all__ = ["Control", "Model", "SceneBuilder", "State"]
