"""The capture benchmark's tables, recomputed from ``DIR/predictions/`` alone (:mod:`.predictions`).

:func:`score_directory` scores every row of the index on every test episode with :mod:`.metrics` and
pools the episodes frame-weighted (per-frame values: the mean over all frames of all episodes; ratios:
summed frame counts; +DefE: summed (frame, vertex) pairs; contacts: summed confusion counts; fit time:
summed seconds over summed frames). :func:`write_tables` writes ``DIR/table.json`` and ``DIR/table.md``,
the latter in the paper's layout with the paper's published numbers (Decaf, Tables 2, 3 and 4: real
captures; not the same data unless the benchmark ran on the Decaf release, index.json's ``split.source``
``"decaf-release"``) in their own columns. :func:`rescore` does both and draws Fig. 12.
"""

import json
import os

import numpy as np

from ..errors import DatasetError
from . import metrics as M
from .predictions import ROWS, check_prediction_fits, read_ground_truth, read_index, read_prediction

__all__ = ["TABLE_KEYS", "LABELS", "PAPER_TABLE2", "PAPER_TABLE3", "PAPER_TABLE4", "score_episode",
           "aggregate", "score_directory", "write_tables", "rescore"]

TABLE_KEYS = ("row", "pve_mm", "pve_rel_mm", "col_dist_mm", "non_col_pct", "touchness_pct", "f_score_pct",
              "defe_mm", "defe_plus_mm", "face_contact_f1", "face_contact_precision", "face_contact_recall",
              "face_contact_accuracy", "hand_contact_f1", "hand_contact_precision", "hand_contact_recall",
              "hand_contact_accuracy", "fit_s_per_frame", "frames")
"""The keys of every row of table.json, in this order."""

LABELS = {
    "ours": "Ours",
    "ours_without_touch": "Ours w/o L_touch",
    "ours_without_collision": "Ours w/o L_col.",
    "ours_without_depth": "Ours w/o L_depth",
    "ours_without_refinement": "Ours w/o refinement",
    "ours_exact_keypoints": "Ours, exact keypoints (detector noise 0: the ceiling)",
    "benchmark": "Benchmark (keypoints only)",
    "oracle": "Oracle: ground-truth contacts and deformations (upper bound)",
    "ours_unseen_action": "Ours, action unseen in training (Fig. 11)",
}
"""Row name -> its label in table.md."""

# Decaf paper (Shimada et al., SIGGRAPH Asia 2023), real captures: Table 2 (PVE, PVE†, Col. Dist., Non. Col.,
# Touchness, F-Score), Table 3 (DefE, +DefE; "*" computed with zero displacements), Table 4 (ours only:
# F-score, precision, recall, accuracy of the contacts).
PAPER_TABLE2 = {
    "ours": (11.9, 9.65, 1.03, 83.6, 96.6, 89.6),
    "ours_without_touch": (17.4, 15.2, 6.83, 68.7, 78.5, 73.2),
    "ours_without_collision": (15.7, 12.9, 14.4, 59.6, 87.7, 71.0),
    "ours_without_depth": (15.9, 13.8, 11.0, 77.2, 85.5, 81.1),
    "benchmark": (18.9, 17.7, 19.3, 64.2, 73.2, 68.4),
}
PAPER_TABLE2_OTHERS = {"PIXIE (hand+face)": (41.6, 26.3, 7.04, 75.9, 75.1, 75.5), "PIXIE": (51.9, 39.7, 0.11, 97.1, 51.8, 67.6)}
PAPER_TABLE3 = {"ours": ("0.08", "2.28"), "ours_without_refinement": ("0.09", "2.35"), "benchmark": ("0.13*", "7.28*")}
PAPER_TABLE4 = {"face": (0.57, 0.69, 0.49, 0.99), "hand": (0.47, 0.62, 0.39, 0.98)}
_PAPER = "paper (real captures, not the same data)"
_PAPER_RELEASE = "paper (the same captures: the Decaf release's test subjects)"
_P = " (paper)"


def score_episode(ground_truth: dict, prediction: dict, *, contact_threshold: float = M.CONTACT_THRESHOLD,
                  device=None) -> dict:
    """One row's scores on one episode: per-frame arrays [T] and counts, to pool with :func:`aggregate`.

    Keys: ``pve``, ``pve_rel``, ``pve_face``, ``pve_hand``, ``col_dist``, ``defe`` (float64 [T] [mm]),
    ``collision`` and ``touching`` and ``gt_contact`` (bool [T]), ``defe_plus`` ((sum [mm], count)),
    ``face_counts`` / ``hand_counts`` (:func:`~decafsim.capture.metrics.contact_counts` or None),
    ``fit_seconds``, ``network_seconds``, ``frames``.
    """
    check_prediction_fits(ground_truth, prediction)
    gt, pr = ground_truth, prediction
    mask = gt["face_mask"]
    pve = M.pve_frames(pr["face_vertices"], gt["face_vertices"], pr["hand_vertices"], gt["hand_vertices"], mask)
    rel = M.pve_rel_frames(pr["face_vertices"], gt["face_vertices"], pr["hand_vertices"], gt["hand_vertices"], mask)
    sd = M.hand_face_signed_distance(pr["face_vertices"], gt["face_faces"], pr["hand_vertices"], device=device)
    return {
        "pve": pve["pve"], "pve_face": pve["face"], "pve_hand": pve["hand"], "pve_rel": rel["pve"],
        "col_dist": M.col_dist_frames(sd), "collision": M.collision_frames(sd), "touching": M.touching_frames(sd),
        "gt_contact": M.ground_truth_contact_frames(gt["face_contact"], gt["hand_contact"]),
        "defe": M.defe_frames(pr["displacement"], gt["displacement"], mask),
        "defe_plus": M.defe_plus_sums(pr["displacement"], gt["displacement"], mask),
        "face_counts": M.contact_counts(pr["face_contact"], gt["face_contact"], mask, threshold=contact_threshold),
        "hand_counts": M.contact_counts(pr["hand_contact"], gt["hand_contact"], threshold=contact_threshold),
        "fit_seconds": float(pr["fit_seconds"]), "network_seconds": float(pr["network_seconds"]),
        "frames": int(len(gt["frames"])),
    }


def _sum_counts(parts, where):
    present = [c for c in parts if c is not None]
    if not present:
        return None
    if len(present) != len(parts):
        raise DatasetError(f"{where}: contacts are predicted on some episodes and not on others (all NaN); "
                           "a row predicts contacts everywhere or nowhere")
    return {k: sum(c[k] for c in present) for k in ("tp", "fp", "fn", "tn")}


def aggregate(row: str, episodes: list) -> tuple:
    """(table.json row with exactly :data:`TABLE_KEYS`, details) from the :func:`score_episode` dicts of one row.

    details: ``pve_face_mm``, ``pve_hand_mm``, ``network_s_per_frame``, ``contact_frames`` (ground-truth
    contact frames), ``defe_plus_pairs`` (the (frame, vertex) pairs +DefE averages).
    """
    frames = sum(e["frames"] for e in episodes)
    free = int(sum((~e["collision"]).sum() for e in episodes))
    contact = int(sum(e["gt_contact"].sum() for e in episodes))
    touch = int(sum((e["touching"] & e["gt_contact"]).sum() for e in episodes))
    non_col = M.non_collision_pct(free, frames)
    touchness = M.touchness_pct(touch, contact)
    plus_sum, plus_count = (sum(e["defe_plus"][i] for e in episodes) for i in (0, 1))
    face = M.contact_scores(_sum_counts([e["face_counts"] for e in episodes], f"row '{row}' face"))
    hand = M.contact_scores(_sum_counts([e["hand_counts"] for e in episodes], f"row '{row}' hand"))
    out = {
        "row": row,
        "pve_mm": M.pooled_mean(e["pve"] for e in episodes),
        "pve_rel_mm": M.pooled_mean(e["pve_rel"] for e in episodes),
        "col_dist_mm": M.pooled_mean(e["col_dist"] for e in episodes),
        "non_col_pct": non_col, "touchness_pct": touchness, "f_score_pct": M.f_score_pct(non_col, touchness),
        "defe_mm": M.pooled_mean(e["defe"] for e in episodes),
        "defe_plus_mm": None if plus_count == 0 else plus_sum / plus_count,
        **{f"face_contact_{k}": face[k] for k in ("f1", "precision", "recall", "accuracy")},
        **{f"hand_contact_{k}": hand[k] for k in ("f1", "precision", "recall", "accuracy")},
        "fit_s_per_frame": None if frames == 0 else sum(e["fit_seconds"] for e in episodes) / frames,
        "frames": int(frames),
    }
    details = {"pve_face_mm": M.pooled_mean(e["pve_face"] for e in episodes),
               "pve_hand_mm": M.pooled_mean(e["pve_hand"] for e in episodes),
               "network_s_per_frame": None if frames == 0 else sum(e["network_seconds"] for e in episodes) / frames,
               "contact_frames": contact, "defe_plus_pairs": int(plus_count)}
    return {k: out[k] for k in TABLE_KEYS}, details


def _ordered(rows):
    known = [r for r in ROWS if r in rows]
    return known + [r for r in rows if r not in ROWS]


def _score_pair(dir, row, ep, threshold, device):
    """:func:`score_episode` of one (row, episode) from the files (a worker process's task)."""
    return score_episode(read_ground_truth(dir, ep), read_prediction(dir, row, ep), contact_threshold=threshold,
                         device=device)


def score_directory(dir, *, progress: bool = False, details: bool = False, device=None, workers: int = 1):
    """Every row of ``DIR/predictions/index.json`` scored on every test episode, from the npz files alone.

    Returns the table.json rows (a list of dicts with exactly :data:`TABLE_KEYS`, in :data:`ROWS` order);
    with ``details=True`` the pair (rows, {row: details}) (see :func:`aggregate`). ``progress`` shows a bar
    over the (row, episode) pairs; ``workers`` > 1 scores them in that many processes (each reads its own
    files; the pooling is the same, so the table is too).
    """
    from tqdm import tqdm

    if int(workers) < 1:
        raise ValueError(f"workers {workers} must be >= 1")
    index = read_index(dir)
    rows, episodes = _ordered(index["rows"]), list(index["episodes"])
    if not rows or not episodes:
        raise DatasetError(f"{dir}: index.json lists no rows or no episodes; nothing to score")
    threshold = float(index["contact_threshold"])
    pairs = [(row, ep) for row in rows for ep in episodes]
    bar = tqdm(total=len(pairs), desc="score", unit="episode", disable=not progress, leave=False)
    parts = {}
    if int(workers) == 1:
        truths = {}
        for row, ep in pairs:
            if ep not in truths:
                truths[ep] = read_ground_truth(dir, ep)
            parts[row, ep] = score_episode(truths[ep], read_prediction(dir, row, ep), contact_threshold=threshold,
                                           device=device)
            bar.update(1)
    else:
        import concurrent.futures as cf
        import multiprocessing as mp

        with cf.ProcessPoolExecutor(max_workers=min(int(workers), len(pairs)),
                                    mp_context=mp.get_context("spawn")) as pool:
            futures = {pool.submit(_score_pair, str(dir), row, ep, threshold, device): (row, ep) for row, ep in pairs}
            for fut in cf.as_completed(futures):
                parts[futures[fut]] = fut.result()
                bar.update(1)
    bar.close()
    scored, extra = [], {}
    for row in rows:
        table_row, extra[row] = aggregate(row, [parts[row, ep] for ep in episodes])
        scored.append(table_row)
    return (scored, extra) if details else scored


def _fmt(value, digits):
    return "—" if value is None or (isinstance(value, float) and not np.isfinite(value)) else f"{value:.{digits}f}"


def _line(cells):
    return "| " + " | ".join(str(c) for c in cells) + " |"


def _table(header, body):
    return [_line(header), _line(["---"] * len(header)), *(_line(r) for r in body), ""]


def _data_lines(meta):
    """(list lines on the data, the sentence on what the paper's columns compare with, the (paper) column label)."""
    split, models = meta.get("split") or {}, meta.get("models") or {}
    lines = []
    if split.get("subjects"):
        order = {"train": 0, "test": 1}
        sides = sorted(split["subjects"].items(), key=lambda kv: order.get(kv[0], 2))
        lines.append("- subjects: " + "; ".join(f"{k} {', '.join(v)}" for k, v in sides))
    if models.get("head"):
        lines.append(f"- models: {', '.join(models.get('topology', []))} topology; head `{'`, `'.join(models['head'])}`, "
                     f"hand `{'`, `'.join(models.get('hand', []))}`")
    if split.get("source") == "decaf-release":
        return lines, ("decafsim's numbers are on test subjects of the Decaf release, the captures the paper evaluates "
                       "on, fitted with the release's FLAME and MANO; the paper's networks were trained to convergence on "
                       "all training subjects and scored on all test subjects, decafsim's follow the preset (episodes, "
                       "frames, epochs). Compare values knowing that."), _PAPER_RELEASE
    return lines, "decafsim's numbers are on its synthetic test split. Compare orderings, not values.", _PAPER


def _markdown(rows, meta, details):
    details = details or {}
    label = {r["row"]: LABELS.get(r["row"], r["row"]) for r in rows}
    out = ["# Capture benchmark (paper Sec. 5.3)", ""]
    for key in ("command", "commit", "preset", "device"):
        out.append(f"- {key}: `{meta.get(key)}`" if meta.get(key) is not None else f"- {key}: —")
    wall = meta.get("wall_time_s")
    out.append(f"- wall time: {_fmt(wall, 1)} s" if wall is not None else "- wall time: —")
    data_lines, where, paper_label = _data_lines(meta)
    out += data_lines
    out += [f"- frames scored per row: {rows[0]['frames'] if rows else 0}", "",
            "Columns marked (paper) are the numbers the Decaf paper publishes (Tables 2, 3 and 4) for its "
            f"real studio captures; {where} "
            "`oracle` fits with the ground-truth contacts and deformations: an upper bound, not a method. "
            "— marks a value that is undefined (e.g. no contact predicted, no frame with ground-truth contact).", ""]
    out += ["## Table 2: 3D error and plausibility", "",
            f"Columns marked (paper) = {paper_label}: the Decaf paper, Table 2.", ""]
    names = ["PVE [mm]↓", "PVE† [mm]↓", "Col. Dist. [mm]↓", "Non. Col. [%]↑", "Touchness [%]↑", "F-Score [%]↑"]
    keys = ["pve_mm", "pve_rel_mm", "col_dist_mm", "non_col_pct", "touchness_pct", "f_score_pct"]
    digits = [2, 2, 2, 1, 1, 1]
    body = []
    for r in rows:
        paper = PAPER_TABLE2.get(r["row"])
        body.append([label[r["row"]], *(_fmt(r[k], d) for k, d in zip(keys, digits)),
                     *((f"{v:g}" for v in paper) if paper else ["—"] * len(names))])
    out += _table(["Row", *names, *(n + _P for n in names)], body)
    out += ["Paper rows without a decafsim counterpart (Table 2): " + "; ".join(
        f"{k}: " + ", ".join(f"{n.split(' [')[0]} {v:g}" for n, v in zip(names, vals))
        for k, vals in PAPER_TABLE2_OTHERS.items()) + ".", ""]
    out += ["## Table 3: deformation error", "",
            f"Columns marked (paper) = {paper_label}: the Decaf paper, Table 3.", ""]
    body = [[label[r["row"]], _fmt(r["defe_mm"], 3), _fmt(r["defe_plus_mm"], 2),
             *PAPER_TABLE3.get(r["row"], ("—", "—"))] for r in rows]
    out += _table(["Row", "DefE [mm]↓", "+DefE [mm]↓ (true deformation > 5 mm)", "DefE" + _P, "+DefE" + _P], body)
    out += ["The paper's \\* marks DefE computed with zero displacements (methods without deformations); decafsim's "
            "`benchmark` row also predicts zeros.", ""]
    threshold = meta.get("contact_threshold", M.CONTACT_THRESHOLD)
    out += [f"## Table 4: contact estimation (probability > {threshold:g})", "",
            f"Columns marked (paper) = {paper_label}: the Decaf paper, Table 4 (its method only).", ""]
    body = []
    for r in rows:
        for part in ("face", "hand"):
            paper = PAPER_TABLE4[part] if r["row"] == "ours" else None
            body.append([label[r["row"]], part, *(_fmt(r[f"{part}_contact_{k}"], 2) for k in ("f1", "precision", "recall", "accuracy")),
                         *((f"{v:g}" for v in paper) if paper else ["—"] * 4)])
    cols = ["F-score↑", "Precision↑", "Recall↑", "Accuracy↑"]
    out += _table(["Row", "part", *cols, *(c + _P for c in cols)], body)
    out += ["## Time and per-part error", ""]
    body = [[label[r["row"]], _fmt(r["fit_s_per_frame"], 3), _fmt(details.get(r["row"], {}).get("network_s_per_frame"), 4),
             _fmt(details.get(r["row"], {}).get("pve_face_mm"), 2), _fmt(details.get(r["row"], {}).get("pve_hand_mm"), 2),
             r["frames"]] for r in rows]
    out += _table(["Row", "fit [s/frame]", "DefConNet + DePriNet [s/frame]", "PVE face [mm]", "PVE hand [mm]", "frames"], body)
    return "\n".join(out)


def _atomic_text(path, text):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_tables(dir, rows, meta, *, details=None) -> tuple:
    """Write ``DIR/table.json`` and ``DIR/table.md``; returns (json_path, md_path).

    table.json: {"command", "commit", "preset", "device", "wall_time_s", "data" (the split's source: "generated",
    "dataset" or "decaf-release"), "models" (topologies and model files), "contact_threshold",
    "network_s_per_frame": {row: s}, "rows": [rows with exactly :data:`TABLE_KEYS`]}, undefined values as null;
    also "frames_left" / "frames_right" (the test frames of left- and right-hand episodes) where ``meta`` has them.
    ``meta`` gives command, commit, preset, device, wall_time_s, split, models (missing: null); ``details`` is
    :func:`score_directory`'s second value (adds the network time and per-part PVE to table.md).
    """
    for r in rows:
        if tuple(r) != TABLE_KEYS:
            raise DatasetError(f"table row {r.get('row')!r} has keys {sorted(r)}; a row has exactly {TABLE_KEYS}")
    meta = dict(meta or {})
    doc = {k: meta.get(k) for k in ("command", "commit", "preset", "device", "wall_time_s")}
    doc["data"], doc["models"] = (meta.get("split") or {}).get("source"), meta.get("models")
    doc["contact_threshold"] = meta.get("contact_threshold", M.CONTACT_THRESHOLD)
    doc.update({k: meta[k] for k in ("frames_left", "frames_right") if meta.get(k) is not None})
    doc["network_s_per_frame"] = {r: d.get("network_s_per_frame") for r, d in (details or {}).items()}
    doc["rows"] = [dict(r) for r in rows]
    os.makedirs(os.fspath(dir), exist_ok=True)
    json_path = os.path.join(os.fspath(dir), "table.json")
    md_path = os.path.join(os.fspath(dir), "table.md")
    _atomic_text(json_path, json.dumps(doc, indent=1, allow_nan=False) + "\n")
    _atomic_text(md_path, _markdown(rows, meta, details) + "\n")
    return json_path, md_path


def rescore(dir, *, progress: bool = True, figure: bool = True, device=None, workers: int = 1) -> dict:
    """Recompute DIR/table.json, DIR/table.md (and Fig. 12) from ``DIR/predictions/`` alone (``workers``:
    :func:`score_directory`'s).

    The metadata (command, commit, preset, device, wall_time_s) come from index.json. Returns
    {"json", "md", "fig12" (None without matplotlib or with ``figure=False``), "rows"}.
    """
    index = read_index(dir)
    rows, details = score_directory(dir, progress=progress, details=True, device=device, workers=workers)
    json_path, md_path = write_tables(dir, rows, index, details=details)
    fig = None
    if figure:
        from ..errors import MissingDependencyError
        from .figures import write_fig12

        try:
            fig = write_fig12(dir)
        except MissingDependencyError:  # matplotlib is optional (decafsim[viz]); the tables do not need it
            fig = None
    return {"json": json_path, "md": md_path, "fig12": fig, "rows": rows}
