"""The paper's Fig. 12 for decafsim: per-frame PVE of ``ours`` and its ablations against occlusion and deformation.

Drawn with matplotlib (Agg, imported lazily through :func:`decafsim._optional.require`; ``pip install
'decafsim[viz]'``) from ``DIR/predictions/`` alone. The amount of occlusion is the ground truth's
``face_occlusion`` / ``hand_occlusion`` (fraction of the 68 face / 21 hand keypoints not visible: a
keypoint-level stand-in for the paper's fraction of face pixels hidden by the hand); the amount of
deformation is the largest true displacement of a scored face vertex in the frame [mm] (the paper plots
the per-frame sum; the maximum does not grow with the mesh's vertex count).
"""

import os

import numpy as np

from ..errors import DatasetError
from . import metrics as M
from .predictions import read_ground_truth, read_index, read_prediction

__all__ = ["FIG12_ROWS", "fig12_data", "write_fig12"]

FIG12_ROWS = ("ours", "ours_without_touch", "ours_without_collision", "ours_without_depth", "ours_without_refinement")
"""Rows Fig. 12 draws (those the index lists); ``benchmark`` and ``oracle`` are not ablations."""


def fig12_data(dir) -> dict:
    """Per-frame data of Fig. 12, every test episode concatenated in index order.

    Returns {"episode": int [N], "frame": int [N], "face_occlusion", "hand_occlusion": float [N] (fractions),
    "deformation_mm": float [N] (max |true displacement| over the scored face vertices), "pve_mm": {row: float [N]}}
    with N the total frame count.
    """
    index = read_index(dir)
    rows = [r for r in FIG12_ROWS if r in index["rows"]] or list(index["rows"])
    if not rows or not index["episodes"]:
        raise DatasetError(f"{dir}: index.json lists no rows or no episodes; nothing to plot")
    parts = {k: [] for k in ("episode", "frame", "face_occlusion", "hand_occlusion", "deformation_mm")}
    pve = {r: [] for r in rows}
    for ep in index["episodes"]:
        gt = read_ground_truth(dir, ep)
        mask = gt["face_mask"]
        parts["episode"].append(np.full(len(gt["frames"]), int(ep)))
        parts["frame"].append(gt["frames"])
        parts["face_occlusion"].append(gt["face_occlusion"])
        parts["hand_occlusion"].append(gt["hand_occlusion"])
        parts["deformation_mm"].append(np.linalg.norm(gt["displacement"][:, mask].astype(np.float64), axis=-1).max(1) * 1e3)
        for r in rows:
            pr = read_prediction(dir, r, ep)
            pve[r].append(M.pve_frames(pr["face_vertices"], gt["face_vertices"], pr["hand_vertices"],
                                       gt["hand_vertices"], mask)["pve"])
    out = {k: np.concatenate(v) for k, v in parts.items()}
    out["pve_mm"] = {r: np.concatenate(v) for r, v in pve.items()}
    return out


def _binned(x, y, bins):
    """Bin centres, means and standard deviations of y over equal-width bins of x (empty bins dropped)."""
    lo, hi = float(x.min()), float(x.max())
    if hi <= lo:
        return np.array([lo]), np.array([y.mean()]), np.array([y.std()])
    edges = np.linspace(lo, hi, bins + 1)
    which = np.clip(np.digitize(x, edges) - 1, 0, bins - 1)
    keep = [b for b in range(bins) if (which == b).any()]
    centres = np.array([(edges[b] + edges[b + 1]) / 2 for b in keep])
    return centres, np.array([y[which == b].mean() for b in keep]), np.array([y[which == b].std() for b in keep])


def write_fig12(dir, *, bins: int = 8, dpi: int = 100) -> str:
    """Write ``DIR/fig12_occlusion_deformation.png``; returns its path.

    Top: per-frame PVE of every Fig. 12 row over the frames of the episode with the largest deformation, with the
    face occlusion and the deformation on a second axis (the paper's per-sequence plot). Bottom: PVE of every
    row against face occlusion, hand occlusion and deformation over all test frames (mean and standard deviation
    in ``bins`` equal-width bins).
    """
    from .._optional import require

    mpl = require("matplotlib")
    mpl.use("Agg")
    plt = require("matplotlib.pyplot")
    data = fig12_data(dir)
    rows = list(data["pve_mm"])
    fig = plt.figure(figsize=(13, 7.5))
    grid = fig.add_gridspec(2, 3, height_ratios=(1.0, 1.0))
    top = fig.add_subplot(grid[0, :])
    episode = int(data["episode"][np.argmax(data["deformation_mm"])])
    sel = data["episode"] == episode
    frames = data["frame"][sel]
    for r in rows:
        top.plot(frames, data["pve_mm"][r][sel], lw=1.6 if r == "ours" else 1.0, label=r)
    top.set_xlabel(f"frame (episode {episode})")
    top.set_ylabel("PVE [mm]")
    top.legend(fontsize=7, loc="upper left")
    twin = top.twinx()
    twin.fill_between(frames, data["face_occlusion"][sel], step="mid", color="0.5", alpha=0.2, label="face occlusion")
    scale = max(float(data["deformation_mm"][sel].max()), 1e-9)
    twin.plot(frames, data["deformation_mm"][sel] / scale, "k--", lw=0.8,
              label=f"deformation / {scale:.1f} mm")
    twin.set_ylim(0.0, 1.05)
    twin.set_ylabel("occlusion fraction, scaled deformation")
    twin.legend(fontsize=7, loc="upper right")
    for j, (key, name) in enumerate((("face_occlusion", "face occlusion (fraction of 68 keypoints hidden)"),
                                     ("hand_occlusion", "hand occlusion (fraction of 21 keypoints hidden)"),
                                     ("deformation_mm", "deformation: max |true displacement| [mm]"))):
        ax = fig.add_subplot(grid[1, j])
        for r in rows:
            x, mean, std = _binned(data[key], data["pve_mm"][r], bins)
            ax.errorbar(x, mean, yerr=std, marker="o", ms=3, capsize=2, lw=1.6 if r == "ours" else 1.0, label=r)
        ax.set_xlabel(name, fontsize=8)
        ax.set_ylabel("PVE [mm]")
    fig.suptitle(f"Fig. 12 for decafsim: per-frame PVE against occlusion and deformation ({len(data['frame'])} frames)")
    fig.tight_layout()
    path = os.path.join(os.fspath(dir), "fig12_occlusion_deformation.png")
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=dpi)
    plt.close(fig)
    os.replace(tmp, path)
    return path
