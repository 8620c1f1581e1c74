"""One generated episode of a decafsim dataset as a USD stage (head, hand, contacts, camera)."""

import os

import numpy as np

from .writer import write_recording

__all__ = ["write_episode"]


def write_episode(dataset, index: int, path, *, by_id: bool = True) -> list:
    """Write one generated episode as USD (head, hand, contacts; :func:`decafsim.usd.write_recording`).

    Args:
        dataset: dataset folder or an opened :class:`decafsim.data.dataset.Dataset`.
        index: episode id (``by_id``) or position in id order.
        path: ``.usda`` path (a ``.usdc`` with the frames is written beside it).

    Returns:
        the paths written.
    """
    from decafsim.data.dataset import open as open_dataset
    from decafsim.sim.recording import Camera, Recording

    ds = open_dataset(dataset) if isinstance(dataset, (str, os.PathLike)) else dataset
    ep = ds.episode_by_id(index) if by_id else ds.episode(index)
    L = ep.labels
    params = ep.meta.get("params", {})
    sim = params.get("sim", {})
    stiffness = np.zeros(L["head_vertices"].shape[1], np.float32)
    try:
        from decafsim.assets import default_head

        head = default_head()
        if head.vertex_count == len(stiffness):
            from decafsim.stiffness import ssd_stiffness

            stiffness = np.asarray(ssd_stiffness(head.V, head.F, head.skull_V, head.skull_F).stiffness, np.float32)
    except Exception:  # noqa: BLE001 - stiffness is only a colour option of the stage
        pass
    images = ep.images("rgb")
    camera = Camera(K=L["camera_K"][0], world_to_camera=L["camera_world_to_camera"][0], width=int(images.shape[2]),
                    height=int(images.shape[1]))
    rec = Recording(fps=float(sim.get("fps", 30.0)), head_faces=L["head_faces"], head_rest=L["head_rest"],
                    head_vertices=L["head_vertices"], head_contact=L["head_contact"], stiffness=stiffness,
                    hand_faces=L["hand_faces"], hand_vertices=L["hand_vertices"], camera=camera, start_frame=1,
                    params={"episode": int(ep.id), "action": params.get("action"), "expression": params.get("expression"),
                            "seed": params.get("params", {}).get("seed")})
    os.makedirs(os.path.dirname(os.path.abspath(os.fspath(path))), exist_ok=True)
    return write_recording(rec, path)
