"""Evaluating a trained DefConNet / DePriNet checkpoint on a decafsim dataset, with per-episode numbers and a picture.

``evaluate_checkpoint(checkpoint, data)`` runs the checkpoint's network (evaluation mode) on every frame of the
chosen episodes and returns the metrics of :func:`decafsim.learning.train.evaluate` (same names, units and
definitions: DefE ``defe_mm`` [mm], micro-averaged contact F1 / IoU, DePriNet ``mpjpe_recon_mm`` /
``mpjpe_prior_mm`` [mm], the losses) over all of them and per episode. One pass: the network's outputs of
each batch are split into frames, and each frame's loss and metric sums come from the same code that
``train.evaluate`` uses (:func:`~decafsim.learning.train.compute_loss` and ``losses.deformation_error_mm`` /
``contact_counts`` / ``f1_iou``); the batches, their order and the CVAE noise are the ones ``train.evaluate``
draws for the same batch size, so the totals equal it (tested).

A DefConNet trained on windows of T frames (``sequence_length``, stored in the checkpoint) is evaluated on the
same causal windows (:class:`~decafsim.learning.data.FrameDataset` with that T): every frame is scored, its
window's earlier slots repeating the episode's first frame where the episode starts.

``write_evaluation(result, out)`` writes ``metrics.json`` and a PNG: DefConNet ``deformation.png`` (the frame
with the largest ground-truth displacement: the head in the canonical face frame coloured by |predicted
displacement| beside |ground truth| on one scale [mm], and predicted contact probability beside the true face
contacts), DePriNet ``hand_joints.png`` (true vs predicted hand joints in the canonical face frame for a few
frames, front and side views).
"""

import dataclasses
import json
import math
import os

import numpy as np

from decafsim._optional import require
from decafsim.errors import CheckpointError, DatasetError

from . import losses as L
from .data import EpisodeBlockSampler, FrameDataset, canonical_hand_joints, manifest_digest
from .flip import flip_prediction
from .train import _atomic, _batches, _write_text, compute_loss, load_checkpoint

torch = require("torch")

__all__ = ["evaluate_checkpoint", "write_evaluation", "plot_deformation", "plot_hand_joints", "ADDITIVE_METRICS",
           "HAND_PARENTS", "METRICS_FILE", "DEFORMATION_PNG", "HAND_JOINTS_PNG"]

METRICS_FILE, DEFORMATION_PNG, HAND_JOINTS_PNG = "metrics.json", "deformation.png", "hand_joints.png"
#: Metrics that are per-frame means: their frame-weighted mean over the episodes is the total. (defe_moved_mm
#: is weighted by moved vertices, F1 / IoU are micro-averaged over (frame, vertex) pairs: not frame-additive.)
ADDITIVE_METRICS = {"defconnet": ("loss", "labels", "deformation", "defe_mm"),
                    "deprinet": ("loss", "reconstruction", "kl", "mpjpe_recon_mm", "mpjpe_prior_mm")}
#: Parent of each of the 21 MediaPipe hand keypoints (-1: the wrist), for drawing bones.
HAND_PARENTS = (-1, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 0, 13, 14, 15, 0, 17, 18, 19)


def _choose_episodes(ck, data, episodes, path):
    """(episode ids, where they came from)."""
    import decafsim.data.dataset

    ids = decafsim.data.dataset.open(data).episode_ids
    if episodes is not None:
        chosen = [int(e) for e in episodes]
        bad = [e for e in chosen if e not in ids]
        if bad or not chosen:
            raise DatasetError(f"{data}: episode ids {bad if bad else '[]'} are not in the dataset (ids {ids[:20]}"
                               f"{'...' if len(ids) > 20 else ''}); pass ids listed by `decafsim dataset-check`")
        return chosen, "given"
    val = [int(e) for e in ck.dataset.get("val_episode_ids") or []]
    same = ck.dataset.get("manifest_sha256") == manifest_digest(data)
    if val and same:
        missing = [e for e in val if e not in ids]
        if missing:
            raise CheckpointError(f"{path}: validation episodes {missing} are not in {data} although its manifest "
                                  "digest is the training one; the dataset was edited: pass --episodes")
        return val, "validation"
    return list(ids), "all" if same or not ck.dataset.get("manifest_sha256") else "all (not the training dataset)"


def _sequence_length(ck) -> int:
    """Frames per item the checkpoint's network reads (DefConNet's T; 1 for DePriNet and older checkpoints)."""
    return int(getattr(ck.model, "sequence_length", 1))


def _frame_records(model, ds, config, network):
    """Per-frame loss parts and metric sums (list of dicts, dataset order of the batches)."""
    gen = torch.Generator().manual_seed(int(config.seed) + 7)  # train.evaluate's CVAE noise
    sampler = EpisodeBlockSampler(ds, block_episodes=config.cache_episodes, shuffle=False)
    records = []
    for batch in _batches(ds, sampler, config.batch_size, drop_single=False):
        _, _, out = compute_loss(model, batch, config, generator=gen)
        if network == "deprinet":
            mu, _ = model.encode(batch["hand_joints"], batch["condition"])
            pred = {name: model.decode(z, batch["condition"]) for name, z in (("recon", mu), ("prior", torch.zeros_like(mu)))}
        for i in range(len(batch["episode"])):
            one = {k: v[i : i + 1] for k, v in batch.items()}
            oo = {k: v[i : i + 1] for k, v in out.items()}
            loss, parts, _ = compute_loss(lambda *a, oo=oo, **k: oo, one, config)  # the network's output, this frame
            r = {"episode": int(one["episode"]), "frame": int(one["frame"]), "loss": loss.item(), **parts}
            if network == "defconnet":
                r["defe"] = L.deformation_error_mm(oo["displacement"], one["displacement"])
                r["face"] = L.contact_counts(oo["face_contact_logits"], one["face_contact"])
                r["hand"] = L.contact_counts(oo["hand_contact_logits"], one["hand_contact"])
                r["gt_max_mm"] = float(torch.linalg.vector_norm(one["displacement"][0], dim=-1).max()) * 1e3
            else:
                for name, J in pred.items():
                    r[name] = float(torch.linalg.vector_norm(J[i] - one["hand_joints"][0], dim=-1).sum()) * 1e3
                r["joints"] = int(one["hand_joints"].shape[1])
            records.append(r)
    return records


def _aggregate(records, network) -> dict:
    """train.evaluate's metrics from per-frame records."""
    n = max(len(records), 1)
    keys = ("loss", "labels", "deformation") if network == "defconnet" else ("loss", "reconstruction", "kl")
    m = {k: sum(r[k] for r in records) / n for k in keys}
    if network == "defconnet":
        de = [sum(r["defe"][i] for r in records) for i in range(4)]
        m["defe_mm"] = de[0] / max(de[1], 1)
        m["defe_moved_mm"] = de[2] / de[3] if de[3] else None
        for side in ("face", "hand"):
            m[f"{side}_f1"], m[f"{side}_iou"] = L.f1_iou(*(sum(r[side][i] for r in records) for i in range(3)))
    else:
        joints = max(sum(r["joints"] for r in records), 1)
        m["mpjpe_recon_mm"] = sum(r["recon"] for r in records) / joints
        m["mpjpe_prior_mm"] = sum(r["prior"] for r in records) / joints
    return m


@torch.no_grad()
def evaluate_checkpoint(checkpoint, data, *, episodes=None, batch: int = 8) -> dict:
    """Metrics of a checkpoint's network on every frame of some episodes of a dataset.

    Args:
        checkpoint: a ``.pt`` written by ``decafsim train`` (:func:`~decafsim.learning.train.save_checkpoint`).
        data: decafsim dataset folder.
        episodes: episode **ids** to evaluate; None: the checkpoint's validation episodes when it records
            some and ``data`` is its training dataset (same manifest digest), else every episode.
        batch: frames per forward pass (>= 1; batch norm is in evaluation mode). With the checkpoint's
            seed and this batch size the DePriNet loss uses the same CVAE noise as ``train.evaluate``.

    Returns:
        dict (JSON-ready): ``network``, ``checkpoint`` (path), ``epoch``, ``data`` (path), ``manifest_sha256``,
        ``trained_on_this_dataset`` (bool), ``episodes_from`` ("given", "validation", "all", ...),
        ``episode_ids``, ``frames``, ``image_size`` [px], ``sequence_length`` (frames per window T), ``metrics`` (as ``train.evaluate``: ``loss`` and its
        parts; DefConNet ``defe_mm``, ``defe_moved_mm`` [mm] (None without moved vertices), ``face_f1``,
        ``face_iou``, ``hand_f1``, ``hand_iou``; DePriNet ``mpjpe_recon_mm``, ``mpjpe_prior_mm`` [mm]),
        ``per_episode`` (list of {``episode``, ``frames``, the same metrics}), ``per_frame`` (list of
        {``episode``, ``frame``, ``loss``, DefConNet ``defe_mm``, ``gt_max_mm`` (largest |true displacement|),
        DePriNet ``mpjpe_prior_mm``}) and ``largest_deformation`` (DefConNet: {episode, frame, gt_max_mm}).

    Raises:
        CheckpointError: missing / unreadable / foreign checkpoint, or one trained for other head / hand vertex
            counts than the dataset's. DatasetError: missing dataset, unknown episode ids, episodes without the
            arrays the network needs (e.g. ``head_param_rotation`` for DePriNet). ValueError: batch < 1.
    """
    if int(batch) < 1:
        raise ValueError(f"evaluate_checkpoint: batch {batch} must be >= 1")
    path = os.fspath(checkpoint)
    ck = load_checkpoint(path)
    ids, source = _choose_episodes(ck, data, episodes, path)
    import decafsim.data.dataset

    all_ids = decafsim.data.dataset.open(data).episode_ids
    size = ck.dataset.get("image_size") or ck.config.image_size
    ds = FrameDataset(data, network=ck.network, episodes=[all_ids.index(e) for e in ids], image_size=size,
                      cache_episodes=ck.config.cache_episodes, sequence_length=_sequence_length(ck))
    ck = load_checkpoint(path, dataset=ds)  # the topology check
    config = dataclasses.replace(ck.config, batch_size=int(batch))
    records = _frame_records(ck.model, ds, config, ck.network)
    per_episode = []
    for e in ids:
        rs = [r for r in records if r["episode"] == e]
        per_episode.append({"episode": e, "frames": len(rs), **_aggregate(rs, ck.network)})
    per_frame = []
    for r in records:
        f = {"episode": r["episode"], "frame": r["frame"], "loss": r["loss"]}
        if ck.network == "defconnet":
            f["defe_mm"] = r["defe"][0] / max(r["defe"][1], 1)
            f["gt_max_mm"] = r["gt_max_mm"]
        else:
            f["mpjpe_prior_mm"] = r["prior"] / max(r["joints"], 1)
        per_frame.append(f)
    digest = manifest_digest(data)
    res = {"network": ck.network, "checkpoint": os.path.abspath(path), "epoch": ck.epoch,
           "data": os.path.abspath(os.fspath(data)), "manifest_sha256": digest,
           "trained_on_this_dataset": digest == ck.dataset.get("manifest_sha256"), "episodes_from": source,
           "episode_ids": ids, "frames": len(records), "image_size": ds.image_size,
           "sequence_length": ds.sequence_length, "batch": int(batch),
           "metrics": _aggregate(records, ck.network), "per_episode": per_episode, "per_frame": per_frame}
    if ck.network == "defconnet":
        k = int(np.argmax([f["gt_max_mm"] for f in per_frame]))
        res["largest_deformation"] = {"episode": per_frame[k]["episode"], "frame": per_frame[k]["frame"],
                                      "gt_max_mm": per_frame[k]["gt_max_mm"]}
    return res


def _item(ds, episode_id, frame):
    """(FrameDataset item, reader Episode) of (episode id, frame); DatasetError when the frame is not there."""
    import decafsim.data.dataset

    k = ds.episode_ids.index(int(episode_id))
    hit = np.flatnonzero((ds.index[:, 0] == k) & (ds.index[:, 1] == int(frame)))
    if hit.size == 0:
        raise DatasetError(f"{ds.root}: episode {episode_id} has no frame {frame}")
    return ds[int(hit[0])], decafsim.data.dataset.open(ds.root).episode_by_id(int(episode_id))


def _canonical(points, ep, t):
    """``points`` [N, 3] world -> the canonical face frame of frame t (R^T (x - c)); the world frame when the
    episode stores no head rotation."""
    lab = ep.labels
    if "head_param_rotation" not in lab:
        return np.asarray(points, np.float64)
    return canonical_hand_joints(points[None], lab["head_rest"][t : t + 1], lab["head_param_rotation"][t : t + 1])[0]


def _stack_png(paths, out):
    """Stack PNGs top to bottom (left aligned, white padding) into ``out``."""
    import matplotlib.image as mpimg

    imgs = [mpimg.imread(p)[..., :3] for p in paths]
    width = max(im.shape[1] for im in imgs)
    rows = [np.concatenate([im, np.ones((im.shape[0], width - im.shape[1], 3), im.dtype)], axis=1) for im in imgs]
    _atomic(os.fspath(out), lambda p: mpimg.imsave(p, np.clip(np.concatenate(rows, axis=0), 0.0, 1.0), format="png"))


@torch.no_grad()
def plot_deformation(checkpoint, data, episode: int, frame: int, path, *, dpi: int = 110) -> str:
    """PNG of one frame of DefConNet: the undeformed head in the canonical face frame (front and side views)
    coloured by |predicted displacement| beside |ground truth| (one colour scale, [mm]), and below it the
    predicted face-contact probability (sigmoid of the logits) beside the true contacts (0 / 1).

    The image is (3.0 * 2 + 0.9) x 2 (3.2 * 2 + 0.4) inches at ``dpi`` (759 x 1496 px at 110).

    Args:
        checkpoint: a DefConNet checkpoint; data: dataset folder; episode: episode id; frame: frame index;
        path: the PNG to write (atomically).
    """
    from decafsim.plotting import render_head_comparison

    ck = load_checkpoint(checkpoint)
    if ck.network != "defconnet":
        raise CheckpointError(f"{checkpoint}: a {ck.network} checkpoint; plot_deformation draws DefConNet's output")
    import decafsim.data.dataset

    ids = decafsim.data.dataset.open(data).episode_ids
    if int(episode) not in ids:
        raise DatasetError(f"{data}: no episode with id {episode} (ids {ids[:20]})")
    size = ck.dataset.get("image_size") or ck.config.image_size
    ds = FrameDataset(data, episodes=[ids.index(int(episode))], image_size=size, sequence_length=_sequence_length(ck))
    ck = load_checkpoint(checkpoint, dataset=ds)
    item, ep = _item(ds, episode, frame)
    out = ck.model(item["face_image"][None], item["hand_image"][None])
    pred = {"displacement": out["displacement"][0].double().numpy(), "face_contact":
            out["face_contact_logits"][0].double().numpy(), "hand_contact": out["hand_contact_logits"][0].double().numpy()}
    if ds.flipped(0):  # a left hand: the network saw the mirrored frame; draw on the episode's own head
        pred = flip_prediction(pred, ds.mirror(0))
    true_d = np.asarray(ep.labels["head_displacement"][int(frame)], np.float64)
    true_c = np.asarray(ep.labels["head_contact"][int(frame)], np.float64)
    pred_mm = np.linalg.norm(pred["displacement"], axis=-1) * 1e3
    true_mm = np.linalg.norm(true_d, axis=-1) * 1e3
    prob = torch.sigmoid(torch.from_numpy(pred["face_contact"])).numpy()
    F = ep.labels["head_faces"]
    V = _canonical(ep.labels["head_rest"][int(frame)], ep, int(frame))
    tp, fp, fn = L.contact_counts(torch.from_numpy(pred["face_contact"])[None], torch.from_numpy(true_c)[None])
    f1, _ = L.f1_iou(tp, fp, fn)
    defe = float(np.mean(np.linalg.norm(pred["displacement"] - true_d, axis=-1))) * 1e3
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    parts = [os.path.join(folder, f".{os.path.basename(path)}.{k}.png") for k in ("disp", "contact")]
    try:
        render_head_comparison(V, F, [pred_mm, true_mm], [f"predicted (max {pred_mm.max():.2f} mm)",
                                                           f"ground truth (max {true_mm.max():.2f} mm)"], parts[0],
                               vmin=0.0, vmax=max(float(pred_mm.max()), float(true_mm.max()), 1e-3), dpi=dpi,
                               label="|displacement| [mm]",
                               suptitle=f"DefConNet, episode {episode} frame {frame}: DefE {defe:.3f} mm")
        render_head_comparison(V, F, [prob, true_c], [f"predicted P(contact) ({tp + fp} > 0.5)",
                                                      f"true contact ({int(true_c.sum())} vertices)"], parts[1],
                               cmap="magma", vmin=0.0, vmax=1.0, dpi=dpi, label="face contact",
                               suptitle=f"face contacts: F1 {f1:.3f} (tp {tp}, fp {fp}, fn {fn})")
        _stack_png(parts, path)
    finally:
        for p in parts:
            if os.path.exists(p):
                os.unlink(p)
    return path


@torch.no_grad()
def plot_hand_joints(checkpoint, data, frames, path, *, dpi: int = 110) -> str:
    """PNG of DePriNet's hand joints in the canonical face frame (Y up, face along +Z) for a few frames: one
    column per (episode id, frame) in ``frames``, front (X-Y) and side (from +X) views; the truth in black,
    the decoder at z = 0 (the prior's mean, Theta only) in red, at z = mu (reconstruction) in blue dashed.

    The image is 3.0 * len(frames) x 6.8 inches at ``dpi``.
    """
    require("matplotlib")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from decafsim.plotting import VIEWS

    ck = load_checkpoint(checkpoint)
    if ck.network != "deprinet":
        raise CheckpointError(f"{checkpoint}: a {ck.network} checkpoint; plot_hand_joints draws DePriNet's output")
    frames = [(int(e), int(t)) for e, t in frames]
    if not frames:
        raise ValueError("plot_hand_joints: no frames to draw")
    import decafsim.data.dataset

    ids = decafsim.data.dataset.open(data).episode_ids
    want = sorted({e for e, _ in frames})
    bad = [e for e in want if e not in ids]
    if bad:
        raise DatasetError(f"{data}: no episodes with ids {bad} (ids {ids[:20]})")
    ds = FrameDataset(data, network="deprinet", episodes=[ids.index(e) for e in want])
    fig = Figure(figsize=(3.0 * len(frames), 6.8), dpi=dpi)
    FigureCanvasAgg(fig)
    for c, (e, t) in enumerate(frames):
        item, _ = _item(ds, e, t)
        cond, true = item["condition"][None], item["hand_joints"]
        mu, _ = ck.model.encode(true[None], cond)
        prior = ck.model.decode(torch.zeros_like(mu), cond)[0].numpy()
        recon = ck.model.decode(mu, cond)[0].numpy()
        true = true.numpy()
        err = float(np.linalg.norm(prior - true, axis=-1).mean()) * 1e3
        for r, view in enumerate(("front", "side")):
            ax = fig.add_subplot(2, len(frames), r * len(frames) + c + 1)
            basis = np.array(VIEWS[view])[:2]
            for J, style, label in ((true, dict(color="k", lw=1.6), "truth"),
                                    (recon, dict(color="tab:blue", lw=1.0, ls="--"), "z = mu"),
                                    (prior, dict(color="tab:red", lw=1.2), "z = 0")):  # the prediction on top
                P = J.astype(np.float64) @ basis.T * 1e3
                for j, p in enumerate(HAND_PARENTS):
                    if p >= 0:
                        ax.plot(P[[p, j], 0], P[[p, j], 1], **style, label=label if j == 1 else None)
                ax.plot(P[:, 0], P[:, 1], "o", ms=2.0, color=style["color"])
            ax.set_aspect("equal", adjustable="datalim")
            ax.tick_params(labelsize=7)
            ax.set_xlabel(f"{view} view [mm]", fontsize=8)
            if r == 0:
                ax.set_title(f"episode {e} frame {t}\nMPJPE (z = 0) {err:.1f} mm", fontsize=9)
            if r == 0 and c == 0:
                ax.legend(fontsize=7, loc="best")
    fig.suptitle("DePriNet hand joints, canonical face frame", fontsize=11)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(os.fspath(path))), exist_ok=True)
    _atomic(os.fspath(path), lambda p: fig.savefig(p, format="png", facecolor="white"))
    return os.fspath(path)


def write_evaluation(result: dict, out, *, plot: bool = True, joint_frames: int = 4, dpi: int = 110) -> dict:
    """Write ``metrics.json`` (``result``, from :func:`evaluate_checkpoint`) and, with ``plot``, the PNG
    (DefConNet ``deformation.png`` at ``result["largest_deformation"]``; DePriNet ``hand_joints.png`` for
    ``joint_frames`` frames spread evenly over the evaluated ones) into the folder ``out``. Returns {kind: path}."""
    os.makedirs(out, exist_ok=True)
    paths = {"metrics": os.path.join(out, METRICS_FILE)}
    if plot:
        if result["network"] == "defconnet":
            ld = result["largest_deformation"]
            paths["png"] = plot_deformation(result["checkpoint"], result["data"], ld["episode"], ld["frame"],
                                            os.path.join(out, DEFORMATION_PNG), dpi=dpi)
        else:
            pf = result["per_frame"]
            pick = np.unique(np.linspace(0, len(pf) - 1, min(int(joint_frames), len(pf))).round().astype(int))
            paths["png"] = plot_hand_joints(result["checkpoint"], result["data"],
                                            [(pf[k]["episode"], pf[k]["frame"]) for k in pick],
                                            os.path.join(out, HAND_JOINTS_PNG), dpi=dpi)
    doc = {**result, "outputs": paths}
    _atomic(paths["metrics"], lambda p: _write_text(p, json.dumps(doc, indent=1, default=_json)))
    return paths


def _json(x):
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return None if not math.isfinite(float(x)) else float(x)
    raise TypeError(f"{type(x).__name__} is not JSON serialisable")
