"""Reader of the Decaf dataset release (the MPI captures of Shimada et al. 2023; docs/dataset.md, "Real captures").

``open_release(path)`` -> :class:`DecafRelease` (``len``, ``episode_ids``, ``episode(i)``) -> :class:`DecafEpisode`
(``frames``, ``labels``, ``images(kind)``, ``frame(t)``, ``meta``): the interface of
``decafsim.data.dataset.open(path)``, which opens a release folder through this module. :func:`check_release`
lists a folder's problems (missing files, frame counts that differ, unreadable pickles). Nothing of the release,
FLAME or MANO ships with decafsim. :func:`episode_models` gives the head and hand models (and neck masks) that fit
an episode, of a release or not. Video decoding needs PyAV (``pip install 'decafsim[decaf]'``).
"""

from .layout import CAMERAS, OFFICIAL_SPLIT, find_release, is_decaf_release, segments_from_cuts
from .release import DecafEpisode, DecafRelease, is_release_episode, open_release
from .topology import EpisodeModels, episode_models, user_models

__all__ = ["open_release", "check_release", "is_decaf_release", "find_release", "segments_from_cuts", "DecafRelease",
           "DecafEpisode", "EpisodeModels", "episode_models", "user_models", "is_release_episode", "OFFICIAL_SPLIT", "CAMERAS"]


def check_release(path, *, videos: bool = True) -> list:
    """Every problem of the release folder ``path`` as :class:`decafsim.data.dataset.format.Problem` (file relative
    to the release folder, what, fix); empty for a sound release. Reads pickles and array / video headers, and loads
    the FLAME and MANO files (their errors become problems)."""
    import os

    from ...errors import AssetError, MeshError
    from .layout import scan

    layout = scan(path, videos=videos)
    problems = list(layout.problems)
    if not problems:
        from ...data.dataset.format import Problem
        from ..mano import load_mano
        from .models import FlameLayer

        for model_path, load in ((layout.flame_path, FlameLayer), (layout.mano_path, load_mano)):
            try:
                load(model_path)
            except (AssetError, MeshError) as exc:
                problems.append(Problem(os.path.relpath(model_path, layout.root), str(exc).removeprefix(f"{model_path}: "),
                                        "use FLAME 2020's generic_model.pkl / mano_v1_2's MANO_RIGHT.pkl"))
    return problems
