"""The capture benchmark's pipeline (decafsim benchmark capture): the detector model against its closed forms, the
smoke preset end to end (every row and table key), --rescore, --resume, and the no-ground-truth guarantee of the fit."""

import argparse
import json
import shutil

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from capture_checks import check_fit_ignores_ground_truth, check_rows, prediction_differences  # noqa: E402
from decafsim.errors import DatasetError  # noqa: E402
from decafsim.learning.benchmark import PRESETS, ROWS, STAGES, run_capture_benchmark  # noqa: E402
from decafsim.learning.detector import DetectorModel  # noqa: E402

pytestmark = pytest.mark.usefixtures("torch_one_thread")

GROUND_TRUTH_FIELDS = ("head_vertices", "head_rest", "hand_vertices", "hand_joints3d", "face_joints3d", "head_displacement",
                       "head_contact", "hand_contact", "head_signed_distance", "hand_signed_distance", "head_param_shape",
                       "head_param_expression", "head_param_jaw", "head_param_rotation", "head_param_translation",
                       "hand_param_pose", "hand_param_shape", "hand_param_rotation", "hand_param_translation",
                       "hand_param_reference_depth")


# ------------------------------------------------------------------------------------------------ detector
def _keypoints(T=4000):
    """A face of inter-ocular distance 60 px and a hand of palm size 40 px, every keypoint inside a 640 px image."""
    rng = np.random.default_rng(1)
    face = 320 + rng.uniform(-50, 50, (T, 68, 2))
    face[:, 36] = [290.0, 300.0]
    face[:, 45] = [350.0, 300.0]
    hand = 200 + rng.uniform(-30, 30, (T, 21, 2))
    hand[:, 0] = [200.0, 240.0]
    hand[:, 9] = [200.0, 200.0]
    return face, hand


def test_detector_scale_zero_reports_exact_keypoints_with_the_confidence_convention():
    face, hand = _keypoints(6)
    fv, hv = np.ones((6, 68), bool), np.ones((6, 21), bool)
    fv[:, 3], hv[:, 5] = False, False  # occluded but inside the image
    hand[2, 7] = [-5.0, 10.0]  # outside the image
    d = DetectorModel(scale=0.0).detect(face, fv, hand, hv, (640, 480), key=(3,))
    inside = np.ones((6, 21), bool)
    inside[2, 7] = False
    assert np.array_equal(d.face_keypoints2d, face) and np.array_equal(d.hand_keypoints2d[inside], hand[inside])
    assert np.isnan(d.hand_keypoints2d[2, 7]).all() and d.hand_confidence[2, 7] == 0.0
    assert (d.face_confidence[:, 3] == 0.5).all() and (d.hand_confidence[:, 5] == 0.5).all()
    assert d.face_confidence.sum() == 6 * 67 + 6 * 0.5, d.face_confidence.sum()


def test_detector_noise_matches_the_published_mean_errors():
    """Mean 2D error = 3.5 % of the inter-ocular distance (60 px -> 2.1 px) and 10.05 % of the palm (40 px -> 4.02 px),
    doubled on occluded keypoints; misses and drops at their rates; the same key gives the same detections."""
    face, hand = _keypoints()
    T = len(face)
    fv, hv = np.ones((T, 68), bool), np.ones((T, 21), bool)
    hv[:, 15:] = False
    det = DetectorModel()
    d = det.detect(face, fv, hand, hv, (640, 640), key=(7,))
    ok_f = np.isfinite(d.face_keypoints2d).all(-1)
    err_f = np.linalg.norm(d.face_keypoints2d - face, axis=-1)[ok_f]
    err_f = err_f[np.isfinite(err_f)]
    ok_h = np.isfinite(d.hand_keypoints2d).all(-1)
    err_vis = np.linalg.norm(d.hand_keypoints2d - hand, axis=-1)[:, :15][ok_h[:, :15]]
    err_occ = np.linalg.norm(d.hand_keypoints2d - hand, axis=-1)[:, 15:][ok_h[:, 15:]]
    # the eye corners themselves are noisy too: compare the non-reference keypoints only where exact
    assert abs(err_f.mean() / 2.1 - 1) < 0.03, f"face mean error {err_f.mean():.3f} px, expected 2.1 px"
    assert abs(err_vis.mean() / 4.02 - 1) < 0.03, f"hand mean error {err_vis.mean():.3f} px, expected 4.02 px"
    assert abs(err_occ.mean() / 8.04 - 1) < 0.04, f"occluded hand mean error {err_occ.mean():.3f} px, expected 8.04 px"
    miss_h = (~ok_h).all(1).mean()
    assert abs(miss_h - 0.02) < 0.008, f"hand miss rate {miss_h:.4f}, expected 0.02"
    drop = (~ok_h[:, 15:] & ok_h[:, :1]).mean()
    assert abs(drop - 0.2) < 0.02, f"occluded drop rate {drop:.3f}, expected 0.2"
    again = det.detect(face, fv, hand, hv, (640, 640), key=(7,))
    assert np.array_equal(again.hand_keypoints2d, d.hand_keypoints2d, equal_nan=True)
    other = det.detect(face, fv, hand, hv, (640, 640), key=(8,))
    assert not np.array_equal(other.hand_keypoints2d, d.hand_keypoints2d, equal_nan=True)


# ------------------------------------------------------------------------------------------------ the smoke preset
@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    out = tmp_path_factory.mktemp("capture") / "bench"
    res = run_capture_benchmark(out, preset="smoke", progress=False, log=None, command="pytest smoke")
    return out, res


def _table(out):
    return json.loads((out / "table.json").read_text())


def test_the_table_records_the_commit_the_gpu_runner_gives(monkeypatch):
    """table.json's commit: $DECAFSIM_COMMIT where set (the GPU runner's staged tree has no .git), else this
    checkout's HEAD."""
    import re

    from decafsim.learning.benchmark import _commit

    monkeypatch.setenv("DECAFSIM_COMMIT", "2e1cd65")
    assert _commit() == "2e1cd65"
    monkeypatch.delenv("DECAFSIM_COMMIT")
    head = _commit()
    assert head is None or re.fullmatch(r"[0-9a-f]{40}", head), head


def test_every_row_and_key_with_finite_values(bench):
    out, res = bench
    doc = _table(out)
    assert [r["row"] for r in doc["rows"]] == list(ROWS), [r["row"] for r in doc["rows"]]
    for k in ("command", "commit", "preset", "device", "wall_time_s"):
        assert doc.get(k) is not None, (k, doc.get(k))
    assert doc["preset"] == "smoke" and doc["command"] == "pytest smoke" and doc["wall_time_s"] > 0
    rows = check_rows(doc, PRESETS["smoke"].test_episodes * PRESETS["smoke"].frames)
    for r in doc["rows"]:
        assert 0 < r["pve_rel_mm"] < 500 and r["pve_mm"] < 2000, r
    assert rows["benchmark"]["face_contact_f1"] is None and rows["benchmark"]["hand_contact_accuracy"] is None, rows["benchmark"]
    for row in ("ours", "oracle"):
        assert rows[row]["face_contact_accuracy"] is not None and 0 <= rows[row]["face_contact_accuracy"] <= 100, rows[row]
    # the oracle fits with the true displacement: its DefE is far below the untrained network's
    assert rows["oracle"]["defe_mm"] < 0.5 * rows["ours"]["defe_mm"], (rows["oracle"]["defe_mm"], rows["ours"]["defe_mm"])
    for f in ("table.md", "fig13_reconstructions.png", "train/defconnet/loss_curve.png", "train/deprinet/loss_curve.png"):
        assert (out / f).stat().st_size > 500, f
    split = json.loads((out / "split.json").read_text())
    assert len(split["test_episodes"]) == PRESETS["smoke"].test_episodes and split["train_episodes"], split


def test_split_shares_no_subject_and_no_episode_seed(bench):
    import decafsim.data.dataset
    from decafsim.learning.benchmark_data import episode_facts, read_split

    out, _ = bench
    s = read_split(out)
    tr, te = decafsim.data.dataset.open(s.train_root), decafsim.data.dataset.open(s.test_root)
    train = [episode_facts(tr.episode(i)) for i in s.train_episodes]
    test = [episode_facts(te.episode(i)) for i in s.test_episodes]
    assert not {f["head_shape"] for f in train} & {f["head_shape"] for f in test}
    assert not {f["hand_shape"] for f in train} & {f["hand_shape"] for f in test}
    seeds = lambda ds, idx: {(ds.episode(i).meta["params"]["params"]["seed"], ds.episode(i).meta["params"]["params"]["index"]) for i in idx}  # noqa: E731
    assert not seeds(tr, s.train_episodes) & seeds(te, s.test_episodes)
    assert {a for a, _ in seeds(tr, s.train_episodes)} != {a for a, _ in seeds(te, s.test_episodes)}


def test_rescore_reproduces_table_json(bench, tmp_path):
    from decafsim.commands import benchmark as cmd

    out, _ = bench
    copy = tmp_path / "copy"
    shutil.copytree(out / "predictions", copy / "predictions")  # the npz files and index.json alone
    p = argparse.ArgumentParser()
    p.add_argument("--quiet", action="store_true")
    cmd.add_arguments(p)
    assert cmd.run(p.parse_args(["--quiet", "capture", "--rescore", str(copy)])) == 0
    assert _table(copy) == _table(out)
    assert cmd.run(p.parse_args(["--quiet", "capture"])) == 2
    assert cmd.run(p.parse_args(["--quiet", "capture", "--out", str(tmp_path / "x"), "--detector-noise", "-1"])) == 2
    assert cmd.run(p.parse_args(["--quiet", "capture", "--out", str(tmp_path / "x"), "--hand-pose-weight", "nan"])) == 2
    assert not (tmp_path / "x").exists(), "a refused command wrote its output folder"


def test_rescore_in_worker_processes_gives_the_same_table(bench, tmp_path, monkeypatch):
    """score_directory(workers=2): every (row, episode) pair scored in spawned processes (a pool of 2 is made and
    runs every pair), pooled in the same order: table.json equal to the one-process table, value for value."""
    import concurrent.futures as cf

    from decafsim.capture.table import rescore

    pools = []

    class Counted(cf.ProcessPoolExecutor):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            self.tasks = 0
            pools.append(self)

        def submit(self, *a, **kw):
            self.tasks += 1
            return super().submit(*a, **kw)

    monkeypatch.setattr(cf, "ProcessPoolExecutor", Counted)
    out, _ = bench
    copy = tmp_path / "copy"
    shutil.copytree(out / "predictions", copy / "predictions")
    rescore(copy, progress=False, figure=False, workers=2)
    index = json.loads((out / "predictions" / "index.json").read_text())
    assert [(p._max_workers, p.tasks) for p in pools] == [(2, len(index["rows"]) * len(index["episodes"]))], pools
    assert _table(copy) == _table(out)
    with pytest.raises(ValueError, match="workers 0 must be >= 1"):
        rescore(copy, progress=False, figure=False, workers=0)


def _prediction_files(out):
    return sorted((out / "predictions").rglob("*.npz"))


def test_resume_does_not_redo_finished_stages(bench):
    out, _ = bench
    markers = {s: (out / "stages" / f"{s}.json").read_text() for s in STAGES if (out / "stages" / f"{s}.json").exists()}
    assert set(markers) == set(STAGES) - {"train_defconnet_unseen"}, sorted(markers)
    before = {p: p.stat().st_mtime_ns for p in _prediction_files(out)}
    ckpt = out / "train" / "defconnet" / "best.pt"
    ck_time = ckpt.stat().st_mtime_ns
    # one fit lost: only it is fitted again, and bitwise as before (the fit is deterministic)
    lost = out / "predictions" / "ours" / "ep_000001.npz"
    old = dict(np.load(lost))
    lost.unlink()
    (out / "stages" / "fit.json").unlink()
    run_capture_benchmark(out, preset="smoke", resume=True, progress=False, log=None, command="pytest smoke")
    assert ckpt.stat().st_mtime_ns == ck_time, "the trained network was trained again"
    for s in ("split", "train_defconnet", "train_deprinet", "ground_truth"):
        assert (out / "stages" / f"{s}.json").read_text() == markers[s], f"stage {s} was redone"
    changed = [p.relative_to(out) for p in _prediction_files(out) if p != lost and p.stat().st_mtime_ns != before[p]]
    assert not changed, f"resume rewrote {changed}"
    diff = prediction_differences(old, dict(np.load(lost)))
    assert not diff, f"refit of {lost.name}: {diff} differ"
    with pytest.raises(DatasetError, match="already holds"):
        run_capture_benchmark(out, preset="smoke", progress=False, log=None)
    with pytest.raises(DatasetError, match="other settings"):
        run_capture_benchmark(out, preset="smoke", resume=True, detector_noise=0.5, progress=False, log=None)


def test_fit_workers_give_the_one_process_predictions(bench, tmp_path):
    """The fit stage with 2 worker processes (one torch thread each) on a copy of the benchmark whose predictions
    were deleted: every prediction bitwise as the single process wrote it (the timings aside)."""
    out, _ = bench
    copy = tmp_path / "bench"
    shutil.copytree(out, copy)
    before = {p.relative_to(copy): dict(np.load(p)) for p in _prediction_files(copy) if p.parent.name != "ground_truth"}
    assert before, "no predictions to compare"
    for p in before:
        (copy / p).unlink()
    (copy / "stages" / "fit.json").unlink()
    run_capture_benchmark(copy, preset="smoke", resume=True, workers=2, progress=False, log=None, command="pytest smoke")
    stage = json.loads((copy / "stages" / "fit.json").read_text())
    assert stage["workers"] == 2 and stage["device"] == "cpu", stage
    for p, old in before.items():
        diff = prediction_differences(old, dict(np.load(copy / p)))
        assert not diff, f"{p}: {diff} differ with 2 workers"
    with pytest.raises(ValueError, match="workers"):
        run_capture_benchmark(copy, preset="smoke", resume=True, workers=0, progress=False, log=None)


def test_fit_batch_fits_episodes_of_one_length_and_hand_together(tmp_path, monkeypatch):
    """The smoke benchmark with right hands only, then its fit stage again with fit_batch=2 on a copy whose predictions
    were deleted: the two test episodes (one length, one hand model) go into one fit per row (counted at
    fit_sequences), and every prediction stays within the batched fit's bound of the unbatched one
    (tests/test_fitting.py: 2 lr_displacement per full step for p, 0.1 mm for the rest); the stage records the batch
    size. (The shared smoke benchmark has a right and a left hand: nothing to batch there.)"""
    import dataclasses
    import decafsim.data.dataset
    import decafsim.learning.fitting as fitting
    from decafsim.learning.benchmark_data import read_split
    from decafsim.learning.fitting import FitConfig
    from decafsim.learning.flip import episode_hand_side

    right = dataclasses.replace(PRESETS["smoke"], left_hand_share=0.0)
    out = tmp_path / "right"
    run_capture_benchmark(out, preset=right, progress=False, log=None, command="pytest")
    copy = tmp_path / "bench"
    shutil.copytree(out, copy)
    before = {p.relative_to(copy): dict(np.load(p)) for p in _prediction_files(copy) if p.parent.name != "ground_truth"}
    for p in before:
        (copy / p).unlink()
    (copy / "stages" / "fit.json").unlink()
    sizes, real = [], fitting.fit_sequences
    monkeypatch.setattr(fitting, "fit_sequences", lambda seqs, *a, **k: sizes.append(len(seqs)) or real(seqs, *a, **k))
    run_capture_benchmark(copy, preset=right, resume=True, fit_batch=2, progress=False, log=None, command="pytest")
    assert json.loads((copy / "stages" / "fit.json").read_text())["batch"] == 2
    split = read_split(copy)
    test = decafsim.data.dataset.open(split.test_root)
    eps = [test.episode(i) for i in split.test_episodes]
    assert len(eps) == 2, split.test_episodes
    assert {(episode_hand_side(ep), ep.frames) for ep in eps} == {("right", right.frames)}, split.test_episodes
    assert sizes == [2] * len(ROWS), sizes
    limit_mm = 2 * FitConfig().lr_displacement * 1e3 * PRESETS["smoke"].fit_iterations + 0.1
    for p, old in before.items():
        new = dict(np.load(copy / p))
        for key in ("face_vertices", "hand_vertices"):
            gap = np.abs(old[key] - new[key]).max() * 1e3
            assert gap < limit_mm, f"{p}: {key} {gap:.3f} mm from the unbatched fit (bound {limit_mm:.3f} mm)"


def test_fit_reads_no_ground_truth(bench):
    """Every ground-truth field of a test episode but the subject's identity corrupted (vertices, parameters,
    displacement, contacts, 3D joints):
    the observation-only rows give bitwise the stored predictions; the oracle row, which reads them, changes."""
    import decafsim.data.dataset
    from decafsim.assets import default_hand, default_head
    from decafsim.learning import load_checkpoint
    from decafsim.learning.benchmark_data import read_split

    out, _ = bench
    s = read_split(out)
    ep = decafsim.data.dataset.open(s.test_root).episode(s.test_episodes[0])
    rng = np.random.default_rng(0)
    labels = dict(ep.labels)
    missing = [k for k in GROUND_TRUTH_FIELDS if k not in labels]
    assert not missing, missing
    from decafsim.learning.observe import CALIBRATION_LABELS

    # the one ground truth the fit reads: the subject's identity, known in the paper's protocol (Sec. 3)
    assert CALIBRATION_LABELS == ("head_param_shape", "hand_param_shape"), CALIBRATION_LABELS
    for k in GROUND_TRUTH_FIELDS:
        if k in CALIBRATION_LABELS:
            continue
        a = np.asarray(labels[k])
        labels[k] = (~a if a.dtype == bool else (rng.normal(0.0, 1.0, a.shape) * 0.3 + 1.0).astype(a.dtype))
    ep._labels = labels
    ck = {k: load_checkpoint(out / "train" / k / "best.pt") for k in ("defconnet", "deprinet")}
    models = {k: c.model for k, c in ck.items()}
    models["image_size"] = ck["defconnet"].dataset["image_size"]
    head = default_head()
    check_fit_ignores_ground_truth(ep, out, preset=PRESETS["smoke"], detector=DetectorModel(), models=models, head=head,
                                   hand=default_hand("right"), neck_mask=np.asarray(head.regions["neck"], bool))


def _smoke_fit_args(out):
    """(first test episode, fit_row's keyword arguments) of the smoke run in ``out``, its trained networks."""
    import decafsim.data.dataset
    from decafsim.assets import default_hand, default_head
    from decafsim.learning import load_checkpoint
    from decafsim.learning.benchmark_data import read_split

    s = read_split(out)
    ep = decafsim.data.dataset.open(s.test_root).episode(s.test_episodes[0])
    ck = {k: load_checkpoint(out / "train" / k / "best.pt") for k in ("defconnet", "deprinet")}
    models = {k: c.model for k, c in ck.items()}
    models["image_size"] = ck["defconnet"].dataset["image_size"]
    head = default_head()
    return ep, dict(preset=PRESETS["smoke"], detector=DetectorModel(), models=models, head=head,
                    hand=default_hand(ep.meta.get("hand_side", "right")), neck_mask=np.asarray(head.regions["neck"], bool))


def test_the_exact_keypoint_row_reads_the_projections_and_ours_network_outputs(bench):
    """``ours_exact_keypoints``: the detector model at scale 0 (every reported keypoint is the exact projection,
    where ``ours`` reads noisy ones), DefConNet's contacts and deformation and the fit's settings as ``ours``."""
    from decafsim.learning.benchmark import row_config
    from decafsim.learning.benchmark_fit import _row_inputs

    ep, kw = _smoke_fit_args(bench[0])
    kw.update(contact_mask=None, frames=None, observed={})
    ours, exact = (_row_inputs(ep, row, **kw) for row in ("ours", "ours_exact_keypoints"))
    assert exact[1] == ours[1] == row_config("ours", PRESETS["smoke"]) and exact[2] is ours[2]  # config, DePriNet
    ours, exact = ours[0], exact[0]
    for part in ("face", "hand"):
        truth = np.asarray(ep.labels[f"{part}_keypoints2d"], np.float64)
        reported = getattr(exact, f"{part}_confidence") > 0
        assert reported.mean() > 0.5, (part, reported.mean())
        assert np.array_equal(getattr(exact, f"{part}_keypoints2d")[reported], truth[reported]), part
        noisy = np.abs(getattr(ours, f"{part}_keypoints2d") - truth)[getattr(ours, f"{part}_confidence") > 0]
        assert np.max(noisy) > 0.1, (part, np.max(noisy))  # ours reads the detector's noise
    for k in ("face_contact", "hand_contact", "displacement0"):
        assert np.array_equal(getattr(exact, k), getattr(ours, k)), k


def test_rows_share_one_start_per_keypoint_set_bitwise(bench, monkeypatch):
    """The start is solved once per episode and keypoint set for all rows (its own p0 each): the predictions equal,
    bitwise, those of rows that each solve their own start."""
    from decafsim.learning import benchmark_fit, fit_init

    ep, kw = _smoke_fit_args(bench[0])
    calls = []
    real = fit_init.default_init
    monkeypatch.setattr(fit_init, "default_init", lambda *a, **k: calls.append(1) or real(*a, **k))
    rows = ("ours", "ours_without_depth", "ours_exact_keypoints", "benchmark", "oracle")
    shared = {}
    together = {row: benchmark_fit.fit_row(ep, row, observed=shared, **kw) for row in rows}
    assert len(calls) == 2, len(calls)  # the detector's keypoints, and the exact ones
    for row in rows:
        alone = benchmark_fit.fit_row(ep, row, observed={}, **kw)
        assert not prediction_differences(alone, together[row]), (row, prediction_differences(alone, together[row]))
    assert not np.array_equal(together["ours"]["displacement"], together["benchmark"]["displacement"])


def test_fit_device_is_refused_before_any_work(tmp_path, capsys):
    """`benchmark capture --fit-device` names a device that is not there: one line, exit 1, no folder written."""
    from decafsim.cli import main

    out = tmp_path / "bench"
    assert main(["benchmark", "capture", "--out", str(out), "--fit-device", "tpu"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["decafsim benchmark: error: fit: device 'tpu' is not 'cpu', 'cuda' or 'cuda:K'"], err
    assert not out.exists(), "a refused run left files behind"
