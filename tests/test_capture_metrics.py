"""The capture benchmark's metrics (decafsim.capture), each on a hand-made case with its answer worked out here.

The face mesh is an axis-aligned cube of side 0.2 m (closed, wound outward), the hand a few points at known
depths above its top face (z = 0.2 m) or inside it, so every signed distance is a difference of z values.
"""

import json
import os

import numpy as np
import pytest

from decafsim.capture import metrics as M
from decafsim.capture import predictions as P
from decafsim.capture import table as TB
from decafsim.errors import DatasetError, ShapeError

S = 0.2  # cube side [m]
CUBE_V = np.array([[x, y, z] for x in (0, S) for y in (0, S) for z in (0, S)], np.float64)
CUBE_F = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],
                   [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], np.int32)


def _above(*heights_mm):
    """Hand points over the cube's centre at these heights [mm] above its top face (negative: inside)."""
    return np.array([[S / 2, S / 2, S + h * 1e-3] for h in heights_mm])


# ------------------------------------------------------------------ PVE, PVE†

def test_pve_pools_face_and_hand_vertices_and_respects_the_mask():
    tf = np.array([[[0.0, 0, 0], [1.0, 0, 0]]])
    pf = tf + np.array([[[0.001, 0, 0], [0, 0.003, 0]]])  # 1 mm, 3 mm
    th = np.array([[[0.0, 1, 0]]])
    ph = th + [0, 0, 0.002]  # 2 mm
    r = M.pve_frames(pf, tf, ph, th)
    for key, want in (("pve", (1 + 3 + 2) / 3), ("face", 2.0), ("hand", 2.0)):
        assert r[key] == pytest.approx([want]), f"{key}: {r[key]} != {want}"
    r = M.pve_frames(pf, tf, ph, th, face_mask=[True, False])
    assert r["pve"] == pytest.approx([(1 + 2) / 2]) and r["face"] == pytest.approx([1.0]), r


def test_pve_rel_is_zero_for_a_rigidly_translated_pair_while_pve_is_not():
    tf = CUBE_V[None]
    th = _above(3, 20)[None]
    shift = np.array([0.1, -0.05, 0.02])
    pve = M.pve_frames(tf + shift, tf, th + shift, th)["pve"]
    rel = M.pve_rel_frames(tf + shift, tf, th + shift, th)["pve"]
    assert pve == pytest.approx([np.linalg.norm(shift) * 1e3]), pve
    assert rel == pytest.approx([0.0], abs=1e-9), rel


def test_pve_rel_keeps_the_hand_error_relative_to_the_face():
    tf, th = CUBE_V[None], _above(3, 20)[None]
    a, b = np.array([0.05, 0, 0]), np.array([0.05, 0.004, 0])  # face moves 50 mm, hand 50 mm and 4 mm more
    rel = M.pve_rel_frames(tf + a, tf, th + b, th)
    want = 4.0 * 2 / (8 + 2)  # the two hand vertices 4 mm off, the eight face vertices 0
    assert rel["pve"] == pytest.approx([want]) and rel["hand"] == pytest.approx([4.0]), rel


def test_pve_rel_centres_on_the_scored_face_vertices():
    tf, th = CUBE_V[None], _above(3)[None]
    pf = tf.copy()
    pf[0, 7] += [0.08, 0, 0]  # a masked vertex: must not move the centre
    rel = M.pve_rel_frames(pf, tf, th, th, face_mask=np.arange(8) != 7)
    assert rel["pve"] == pytest.approx([0.0], abs=1e-9), rel


# ------------------------------------------------------------------ DefE, +DefE

def test_defe_and_defe_plus_count_only_true_deformations_longer_than_5_mm():
    true = np.zeros((2, 3, 3))
    true[0, 0] = [0.006, 0, 0]  # 6 mm: scored by +DefE
    true[0, 1] = [0.004, 0, 0]  # 4 mm: not
    true[1, 2] = [0.0, 0.005, 0]  # exactly 5 mm: not (strictly longer)
    zero = np.zeros_like(true)
    assert M.defe_frames(zero, true) == pytest.approx([(6 + 4 + 0) / 3, 5 / 3]), M.defe_frames(zero, true)
    assert M.defe_plus_sums(zero, true) == pytest.approx((6.0, 1)), M.defe_plus_sums(zero, true)
    pred = zero.copy()
    pred[0, 0] = [0.005, 0, 0]  # 1 mm off on the deformed vertex
    s, n = M.defe_plus_sums(pred, true)
    assert n == 1 and s / n == pytest.approx(1.0), (s, n)
    assert M.defe_plus_sums(zero, np.zeros_like(true)) == (0.0, 0)


# ------------------------------------------------------------------ collisions, touch

FRAMES_MM = [(-2, 3), (3, 20), (10, 20), (-100, 20)]  # hand heights over the cube's top face per frame


@pytest.fixture(scope="module")
def cube_sd():
    hand = np.stack([_above(*h) for h in FRAMES_MM])
    return M.hand_face_signed_distance(np.repeat(CUBE_V[None], len(FRAMES_MM), 0), CUBE_F, hand)


def test_signed_distance_to_the_cube_has_no_depth_cut_off(cube_sd):
    want = np.array(FRAMES_MM, np.float64) * 1e-3
    want[3, 0] = -0.1  # the cube's centre: 100 mm from every face, deeper than any 5 cm search radius
    assert np.allclose(cube_sd, want, atol=1e-6), f"{cube_sd} != {want}"


def test_col_dist_non_col_touchness_and_f_score_on_the_cube(cube_sd):
    col = M.col_dist_frames(cube_sd)
    assert col == pytest.approx([1.0, 0.0, 0.0, 50.0], abs=1e-3), col  # depth / Vh = 2/2, 0, 0, 100/2 mm
    collided = M.collision_frames(cube_sd)
    assert collided.tolist() == [True, False, False, True], collided
    touching = M.touching_frames(cube_sd)
    assert touching.tolist() == [True, True, False, True], touching  # 10 mm is not within 5 mm
    non_col = M.non_collision_pct(int((~collided).sum()), len(collided))
    assert non_col == pytest.approx(50.0), non_col
    gt = M.ground_truth_contact_frames(np.array([[1], [0], [0], [0]], bool), np.array([[0], [0], [1], [1]], bool))
    assert gt.tolist() == [True, False, True, True], gt
    touch = M.touchness_pct(int((touching & gt).sum()), int(gt.sum()))
    assert touch == pytest.approx(200 / 3), touch
    f = M.f_score_pct(non_col, touch)
    assert f == pytest.approx(2 * 50 * (200 / 3) / (50 + 200 / 3)), f


def test_a_vertex_just_inside_is_a_collision_and_ratios_are_undefined_without_frames():
    sd = np.array([[1e-4, -1e-5]])
    assert M.collision_frames(sd).tolist() == [True]
    assert M.collision_frames(np.array([[0.0, 1e-4]])).tolist() == [False]
    assert M.touchness_pct(0, 0) is None and M.non_collision_pct(0, 0) is None
    assert M.f_score_pct(None, 50.0) is None and M.f_score_pct(0.0, 0.0) == 0.0
    assert M.f_score_pct(100.0, 50.0) == pytest.approx(200 / 3)


# ------------------------------------------------------------------ contacts (Table 4)

def test_contact_scores_from_hand_counted_confusion():
    prob = np.array([[0.9, 0.2, 0.6], [0.4, 0.7, 0.5]])  # 0.5 is not above the threshold
    truth = np.array([[1, 0, 0], [1, 1, 0]], bool)
    c = M.contact_counts(prob, truth)
    assert c == {"tp": 2, "fp": 1, "fn": 1, "tn": 2}, c
    s = M.contact_scores(c)
    want = {"precision": 2 / 3, "recall": 2 / 3, "f1": 4 / 6, "accuracy": 4 / 6}
    assert all(s[k] == pytest.approx(v) for k, v in want.items()), s
    c = M.contact_counts(prob, truth, mask=[True, False, False])
    assert c == {"tp": 1, "fp": 0, "fn": 1, "tn": 0}, c


def test_contact_scores_are_none_where_denominators_are_zero():
    s = M.contact_scores(M.contact_counts(np.full((2, 3), 0.1), np.zeros((2, 3), bool)))
    assert s == {"f1": None, "precision": None, "recall": None, "accuracy": 1.0}, s
    s = M.contact_scores(M.contact_counts(np.full((2, 3), 0.1), np.eye(2, 3, dtype=bool)))
    assert s["precision"] is None and s["recall"] == 0.0 and s["f1"] == 0.0, s
    assert M.contact_counts(np.full((2, 3), np.nan), np.zeros((2, 3), bool)) is None
    assert M.contact_scores(None) == {"f1": None, "precision": None, "recall": None, "accuracy": None}


# ------------------------------------------------------------------ files, table, round trip

def _ground_truth(hand_mm, contact_frames, deformed_frame=None):
    T = len(hand_mm)
    disp = np.zeros((T, 8, 3))
    if deformed_frame is not None:
        disp[deformed_frame, 0] = [0.006, 0, 0]
    face_contact = np.zeros((T, 8), bool)
    hand_contact = np.zeros((T, 2), bool)
    face_contact[contact_frames, 0] = True
    hand_contact[contact_frames, 0] = True
    return dict(face_vertices=np.repeat(CUBE_V[None], T, 0), hand_vertices=np.stack([_above(*h) for h in hand_mm]),
                face_contact=face_contact, hand_contact=hand_contact, displacement=disp, face_faces=CUBE_F,
                hand_faces=np.array([[0, 1, 1]]), frames=np.arange(T) * 2, face_occlusion=np.linspace(0, 0.5, T),
                hand_occlusion=np.zeros(T), face_mask=np.ones(8, bool))


def _prediction(gt, face_shift, hand, fit_seconds, contacts=True, displacement=None):
    T = len(gt["frames"])
    face_p = np.full((T, 8), 0.1)
    face_p[:, 0] = 0.9
    return dict(face_vertices=gt["face_vertices"] + face_shift, hand_vertices=hand,
                face_contact=face_p if contacts else np.full((T, 8), np.nan),
                hand_contact=np.full((T, 2), 0.1) if contacts else np.full((T, 2), np.nan),
                displacement=gt["displacement"] if displacement is None else displacement,
                frames=gt["frames"], fit_seconds=fit_seconds, network_seconds=0.01 * T)


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    """Two episodes (4 and 2 frames) and two rows, ``ours`` and ``benchmark``."""
    d = tmp_path_factory.mktemp("bench")
    gt1 = _ground_truth(FRAMES_MM, [0, 2, 3], deformed_frame=3)
    gt2 = _ground_truth([(10, 20), (10, 20)], [])
    P.write_ground_truth(d, 1, **gt1)
    P.write_ground_truth(d, 2, **gt2)
    # ours: ep 1 hand 2 mm off along x (depths under the top face unchanged; the centre point is then 98 mm from
    # the face x = S), face exact; ep 2 frame 0 hand vertex 0 pushed 3 mm inside
    P.write_prediction(d, "ours", 1, **_prediction(gt1, 0.0, gt1["hand_vertices"] + [0.002, 0, 0], 2.0))
    hand2 = gt2["hand_vertices"].copy()
    hand2[0, 0, 2] = S - 0.003
    P.write_prediction(d, "ours", 2, **_prediction(gt2, 0.0, hand2, 1.0))
    # benchmark: face and hand translated together by 10 mm, no contacts, zero displacement
    shift = np.array([0.01, 0, 0])
    for ep, gt in ((1, gt1), (2, gt2)):
        P.write_prediction(d, "benchmark", ep, **_prediction(gt, shift, gt["hand_vertices"] + shift, 0.5,
                                                             contacts=False, displacement=np.zeros((len(gt["frames"]), 8, 3))))
    P.write_index(d, rows=["benchmark", "ours"], episodes=[1, 2], command="decafsim benchmark capture --out X",
                  commit="abc123", preset="smoke", device="cpu", wall_time_s=12.5)
    return d


def test_score_directory_gives_the_hand_computed_rows(bench):
    rows = {r["row"]: r for r in TB.score_directory(bench)}
    assert list(rows) == ["ours", "benchmark"], list(rows)  # table order, not index order
    want = {
        "ours": dict(pve_mm=(4 * 0.4 + 1.3 + 0) / 6, pve_rel_mm=(4 * 0.4 + 1.3 + 0) / 6, col_dist_mm=(1 + 49 + 1.5) / 6,
                     non_col_pct=50.0, touchness_pct=200 / 3, f_score_pct=2 * 50 * (200 / 3) / (50 + 200 / 3),
                     defe_mm=0.0, defe_plus_mm=0.0, face_contact_f1=6 / 9, face_contact_precision=0.5,
                     face_contact_recall=1.0, face_contact_accuracy=45 / 48, hand_contact_f1=0.0,
                     hand_contact_precision=None, hand_contact_recall=0.0, hand_contact_accuracy=9 / 12,
                     fit_s_per_frame=3.0 / 6, frames=6),
        "benchmark": dict(pve_mm=10.0, pve_rel_mm=0.0, col_dist_mm=(1 + 50) / 6, non_col_pct=400 / 6,
                          touchness_pct=200 / 3, f_score_pct=200 / 3, defe_mm=(6 / 8) / 6, defe_plus_mm=6.0,
                          face_contact_f1=None, face_contact_precision=None, face_contact_recall=None,
                          face_contact_accuracy=None, hand_contact_f1=None, hand_contact_precision=None,
                          hand_contact_recall=None, hand_contact_accuracy=None, fit_s_per_frame=1.0 / 6, frames=6),
    }
    for name, expected in want.items():
        got = rows[name]
        assert tuple(got) == TB.TABLE_KEYS, f"{name}: keys {tuple(got)}"
        for k, v in expected.items():
            if v is None:
                assert got[k] is None, f"{name}.{k} = {got[k]}, want None (undefined)"
            else:
                assert got[k] == pytest.approx(v, abs=2e-4), f"{name}.{k} = {got[k]}, want {v}"


def test_write_tables_json_keys_and_markdown_layout(bench):
    rows, details = TB.score_directory(bench, details=True)
    meta = P.read_index(bench)
    json_path, md_path = TB.write_tables(bench, rows, meta, details=details)
    doc = json.load(open(json_path))
    assert {"command", "commit", "preset", "device", "wall_time_s", "rows"} <= set(doc), sorted(doc)
    assert doc["wall_time_s"] == 12.5 and doc["commit"] == "abc123", doc
    for r in doc["rows"]:
        assert list(r) == list(TB.TABLE_KEYS), list(r)
    assert doc["rows"][1]["face_contact_f1"] is None  # benchmark: no contacts -> null, not 0
    md = open(md_path).read()
    lines = md.splitlines()
    for table in ("Table 2", "Table 3", "Table 4"):
        assert any(table in line for line in lines), f"{table} missing from table.md"
    assert "paper (real captures, not the same data)" in md and "upper bound" in md
    for label in (TB.LABELS["ours"], TB.LABELS["benchmark"]):
        n = sum(line.startswith(f"| {label} |") for line in lines)
        assert n == 5, f"'{label}' appears in {n} table rows of table.md, want 5 (Tables 2, 3, 4 face/hand, time)"
    t2 = next(line for line in lines if line.startswith("| Ours |"))
    assert "| 11.9 | 9.65 | 1.03 | 83.6 | 96.6 | 89.6 |" in t2, t2  # paper Table 2, Ours
    assert any(line.startswith("| Benchmark (keypoints only) | 0.125 | 6.00 | 0.13* | 7.28* |") for line in lines), md
    t4 = [line for line in lines if line.startswith("| Benchmark (keypoints only) | face |")]
    assert t4 and t4[0].count("—") == 8, t4  # no contacts predicted, no paper numbers for the row


def test_rescore_writes_tables_and_fig12(bench):
    out = TB.rescore(bench, progress=False)
    assert os.path.getsize(out["fig12"]) > 10_000 and out["fig12"].endswith("fig12_occlusion_deformation.png"), out
    from decafsim.capture.figures import fig12_data

    data = fig12_data(bench)
    assert data["deformation_mm"] == pytest.approx([0, 0, 0, 6, 0, 0]), data["deformation_mm"]
    assert data["pve_mm"]["ours"] == pytest.approx([0.4, 0.4, 0.4, 0.4, 1.3, 0.0], abs=1e-4), data["pve_mm"]
    assert list(data["pve_mm"]) == ["ours"], "Fig. 12 draws ours and its ablations, not the benchmark row"


def test_bad_shapes_give_one_line_shape_errors_naming_the_key(bench):
    gt = P.read_ground_truth(bench, 1)
    good = _prediction(gt, 0.0, gt["hand_vertices"], 1.0)
    with pytest.raises(ShapeError, match="'hand_vertices'") as e:
        P.write_prediction(bench, "ours", 1, **{**good, "hand_vertices": gt["hand_vertices"][:, :1]})
    assert "\n" not in str(e.value)
    with pytest.raises(ShapeError, match="'face_contact'") as e:
        P.write_prediction(bench, "ours", 1, **{**good, "face_contact": good["face_contact"][:, :3]})
    with pytest.raises(ShapeError, match="'frames'"):
        P.write_prediction(bench, "ours", 1, **{**good, "frames": good["frames"] + 1})
    with pytest.raises(ShapeError, match="'face_mask'"):
        P.write_ground_truth(bench, 9, **{**_ground_truth(FRAMES_MM, []), "face_mask": np.ones(7, bool)})
    with pytest.raises(ShapeError, match="'face_mask' scores no vertex"):
        P.write_ground_truth(bench, 9, **{**_ground_truth(FRAMES_MM, []), "face_mask": np.zeros(8, bool)})
    with pytest.raises(ShapeError, match="'hand_contact' is NaN only in part"):
        hc = good["hand_contact"].copy()
        hc[0, 0] = np.nan
        P.write_prediction(bench, "ours", 1, **{**good, "hand_contact": hc})
    assert not os.path.exists(P.ground_truth_path(bench, 9)), "nothing half-written on error"
    # a file written by another tool is checked on read
    path = P.prediction_path(bench, "stray", 1)
    os.makedirs(os.path.dirname(path))
    np.savez(path, **{**good, "displacement": np.zeros((4, 8))})
    with pytest.raises(ShapeError, match="'displacement'"):
        P.read_prediction(bench, "stray", 1)
    with pytest.raises(DatasetError, match="no file"):
        P.read_prediction(bench, "ours", 7)
