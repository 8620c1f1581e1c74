"""``decafsim benchmark capture --data RELEASE`` on a tiny Decaf release (tests/decaf_replica.py), end to end.

One smoke run through the CLI on the replica (S2 trains, S1 tests; FLAME of 30 vertices, MANO of 1500) serves
every test: every row and table key, predictions in FLAME / MANO topology with the release's neck masks, the
release's own subject split, DefConNet and DePriNet trained on the release's crops, the no-ground-truth guarantee of
the fit, a failed detection fitted, ``--rescore`` and the one-line refusals.
"""

import dataclasses
import json
import shutil
import time

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("av", reason="PyAV (pip install 'decafsim[decaf]') encodes the replica's videos")

from capture_checks import check_fit_ignores_ground_truth, check_rows  # noqa: E402
from decaf_replica import N_HEAD, NECK_CONTACT, NECK_DEFORM, write_replica  # noqa: E402

import decafsim.data.dataset  # noqa: E402
from decafsim import cli  # noqa: E402
from decafsim.errors import DatasetError  # noqa: E402
from decafsim.io.decaf import OFFICIAL_SPLIT, episode_models, open_release  # noqa: E402
from decafsim.learning.benchmark import PRESETS, benchmark_rows, fit_row, run_capture_benchmark  # noqa: E402
from decafsim.learning.benchmark_data import episode_facts, read_split  # noqa: E402
from decafsim.learning.detector import DetectorModel  # noqa: E402
from decafsim.learning.observe import OBSERVED_LABELS  # noqa: E402

pytestmark = pytest.mark.usefixtures("torch_one_thread")

#: The release's ground-truth label fields (every one must exist; all are corrupted, with every other unobserved label).
RELEASE_GROUND_TRUTH = ("head_rest", "head_vertices", "head_displacement", "head_contact", "hand_contact", "hand_vertices",
                        "hand_joints3d", "face_joints3d", "head_param_shape", "head_param_expression", "head_param_jaw",
                        "head_param_root", "head_param_rotation", "head_param_translation",
                        "head_param_decaf_translation", "hand_param_pose", "hand_param_shape", "hand_param_rotation",
                        "hand_param_translation")
MANO_VERTICES = 1500  # the replica's MANO file has the embedded hand's mesh
FAILED_DETECTION = 10840001  # S1, camera 084, segment 1: the face detector failed at its frame 1


#: the smoke preset as the benchmark runs it on a release: the identity fitted (the release's labels hold a per-frame
#: FLAME fit, not one calibrated identity)
RELEASE_PRESET = dataclasses.replace(PRESETS["smoke"], known_shapes=False)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """(release folder, benchmark folder, wall time [s]) of ``decafsim benchmark capture --data RELEASE`` (smoke)."""
    base = tmp_path_factory.mktemp("release-bench")
    root, _ = write_replica(base / "DecafDataset")
    out = base / "bench"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DECAFSIM_CACHE", str(base / "cache"))  # the crop cache, not the user's
        t0 = time.perf_counter()
        rc = cli.main(["--quiet", "benchmark", "capture", "--data", str(root), "--out", str(out), "--threads", "1"])
        seconds = time.perf_counter() - t0
        assert rc == 0
        yield root, out, seconds


def _table(out):
    return json.loads((out / "table.json").read_text())


def _networks(out):
    from decafsim.learning import load_checkpoint

    ck = {k: load_checkpoint(out / "train" / k / "best.pt") for k in ("defconnet", "deprinet")}
    models = {k: c.model for k, c in ck.items()}
    models["image_size"] = ck["defconnet"].dataset["image_size"]
    return ck, models


def test_every_row_and_key_with_finite_values(run):
    root, out, seconds = run
    doc = _table(out)
    assert doc["preset"] == "smoke" and doc["data"] == "decaf-release" and doc["wall_time_s"] > 0, doc
    split = read_split(out)
    frames = sum(decafsim.data.dataset.open(split.test_root).episode(i).frames for i in split.test_episodes)
    rows = check_rows(doc, frames, benchmark_rows(0.0))  # the release's keypoints are detections: no exact row
    assert rows["benchmark"]["face_contact_f1"] is None and rows["oracle"]["face_contact_f1"] == 1.0, rows["oracle"]
    assert rows["oracle"]["defe_mm"] < rows["ours"]["defe_mm"], (rows["oracle"]["defe_mm"], rows["ours"]["defe_mm"])
    md = (out / "table.md").read_text()
    assert "the same captures" in md and "synthetic" not in md and "subjects: train S2; test S1" in md, md[:1500]
    for f in ("fig13_reconstructions.png", "train/defconnet/loss_curve.png", "train/deprinet/loss_curve.png"):
        assert (out / f).stat().st_size > 500, f
    assert seconds < 60, f"the smoke benchmark on the replica took {seconds:.1f} s"


def test_predictions_are_in_flame_and_mano_topology_with_the_release_neck_masks(run):
    root, out, _ = run
    release = open_release(root, check_videos=False)
    assert release.flame.vertex_count == N_HEAD and release.mano.vertex_count == MANO_VERTICES
    index = json.loads((out / "predictions" / "index.json").read_text())
    assert index["models"] == {"topology": ["flame"], "head": [str(root / "assets" / "generic_model.pkl")],
                               "hand": [str(root / "assets" / "mano_v1_2" / "models" / "MANO_RIGHT.pkl")]}, index["models"]
    files = sorted((out / "predictions").rglob("ep_*.npz"))
    assert len(files) == (len(benchmark_rows(0.0)) + 1) * len(index["episodes"]), [f.name for f in files]
    for f in files:
        p = np.load(f)
        T = len(p["frames"])
        assert p["face_vertices"].shape == (T, N_HEAD, 3) and p["hand_vertices"].shape == (T, MANO_VERTICES, 3), f
        assert p["displacement"].shape == (T, N_HEAD, 3) and p["hand_contact"].shape == (T, MANO_VERTICES), f
        assert np.isfinite(p["face_vertices"]).all() and np.isfinite(p["hand_vertices"]).all(), f
        if f.parent.name == "ground_truth":  # FLAME has no neck region: every vertex is scored, as the paper does
            assert p["face_mask"].all() and np.array_equal(p["face_faces"], release.flame.faces), f
    for eid in index["episodes"]:
        raw = np.load(out / "predictions" / "ours_without_refinement" / f"ep_{eid:06d}.npz")  # p = DefConNet's p0
        assert np.abs(raw["displacement"][:, NECK_DEFORM]).max() == 0.0 and np.abs(raw["displacement"]).max() > 0
        assert raw["face_contact"][:, NECK_CONTACT].max() == 0.0 and raw["face_contact"].max() > 0
    ep = open_release(root / "test", check_videos=False).episode(0)
    m = episode_models(ep)
    assert m.topology == "flame" and m.head_vertex_count == N_HEAD and m.hand is ep.release.mano
    with pytest.raises(DatasetError, match="right hand only"):
        episode_models(ep, "left")


def test_the_split_follows_the_release_folders_and_shares_no_subject(run):
    root, out, _ = run
    s = read_split(out)
    assert (s.train_root, s.test_root) == (str(root / "train"), str(root / "test")), (s.train_root, s.test_root)
    train_ds, test_ds = decafsim.data.dataset.open(s.train_root), decafsim.data.dataset.open(s.test_root)
    train = {episode_facts(train_ds.episode(i))["subject"] for i in s.train_episodes}
    test = {episode_facts(test_ds.episode(i))["subject"] for i in s.test_episodes}
    assert train == {"S2"} and test == {"S1"} and not train & test, (train, test)
    assert train <= set(OFFICIAL_SPLIT["train"]) and test <= set(OFFICIAL_SPLIT["test"])
    assert s.subjects == {"train": ["S2"], "test": ["S1"]} and s.source == "decaf-release" and s.subjects_dropped == 0
    assert s.coverage["applicable"] is False and "missing" not in s.coverage, s.coverage
    assert len(s.test_episodes) == PRESETS["smoke"].test_episodes and len(s.train_episodes) == len(train_ds), s
    cams = {test_ds.episode(i).camera for i in s.test_episodes}
    assert cams == {"084", "100"}, f"the test episodes are spread over the cameras, got {cams}"


def test_defconnet_and_deprinet_train_on_the_release_crops_in_flame_topology(run):
    _, out, _ = run
    ck, _ = _networks(out)
    P = PRESETS["smoke"]
    d = ck["defconnet"].dataset
    assert (d["face_vertex_count"], d["hand_vertex_count"]) == (N_HEAD, MANO_VERTICES), d
    assert d["crop_size"] == 224 and d["image_size"] == P.defconnet_image_size and d["sequence_length"] == 5, d
    assert ck["defconnet"].model.face_vertex_count == N_HEAD
    assert ck["deprinet"].dataset["face_vertex_count"] == N_HEAD and ck["deprinet"].network == "deprinet"
    for name, epochs in (("defconnet", P.defconnet_epochs), ("deprinet", P.deprinet_epochs)):
        ids = ck[name].dataset["train_episode_ids"] + ck[name].dataset["val_episode_ids"]
        assert ids and all(i // 10**7 == 2 for i in ids), f"{name} trained on {ids}, not subject S2 only"
        history = json.loads((out / "stages" / f"train_{name}.json").read_text())["epochs"]
        assert len(history) == epochs and all(np.isfinite(h["train_loss"]) for h in history), history


def test_fit_reads_no_ground_truth(run):
    """Every unobserved label of a test episode corrupted (the release's ground truth among them): ``ours`` and
    ``benchmark`` give bitwise the stored predictions; the oracle row, which reads them, changes."""
    root, out, _ = run
    s = read_split(out)
    ep = decafsim.data.dataset.open(s.test_root).episode(s.test_episodes[0])
    labels = dict(ep.labels)
    missing = [k for k in RELEASE_GROUND_TRUTH if k not in labels]
    assert not missing, missing
    rng = np.random.default_rng(0)
    for k in set(labels) - set(OBSERVED_LABELS):
        a = np.asarray(labels[k])
        labels[k] = ~a if a.dtype == bool else (rng.normal(0.0, 1.0, a.shape) * 0.3 + 1.0).astype(a.dtype)
    ep._labels = labels
    _, models = _networks(out)
    m = episode_models(ep)
    noise = json.loads((out / "benchmark.json").read_text())["detector_noise"]
    assert noise == 0.0, "on a release the detector model defaults to scale 0: its keypoints are detections already"
    check_fit_ignores_ground_truth(ep, out, ("ours", "benchmark", "oracle"), preset=RELEASE_PRESET, detector=DetectorModel(scale=noise), models=models,
                                   head=m.head, hand=m.hand, neck_mask=m.no_deformation, contact_mask=m.no_contact)


def test_a_failed_detection_is_fitted_with_finite_results(run):
    root, out, _ = run
    ep = decafsim.data.dataset.open(root / "test").episode_by_id(FAILED_DETECTION)
    assert np.isnan(ep.labels["face_keypoints2d"][1]).all(), "the replica's failed face detection moved"
    _, models = _networks(out)
    m = episode_models(ep)
    pred = fit_row(ep, "ours", preset=RELEASE_PRESET, detector=DetectorModel(scale=0.0), models=models, head=m.head,
                   hand=m.hand, neck_mask=m.no_deformation, contact_mask=m.no_contact)
    for k in ("face_vertices", "hand_vertices", "displacement", "face_contact", "hand_contact"):
        assert np.isfinite(pred[k]).all(), k


def test_rescore_reproduces_table_json(run, tmp_path):
    _, out, _ = run
    copy = tmp_path / "copy"
    shutil.copytree(out / "predictions", copy / "predictions")  # the npz files and index.json alone
    assert cli.main(["--quiet", "benchmark", "capture", "--rescore", str(copy)]) == 0
    assert _table(copy) == _table(out)


def test_a_split_folder_and_an_unseen_action_are_refused_in_one_line(run, tmp_path):
    from decafsim.data.actions import ACTIONS

    root, _, _ = run
    with pytest.raises(DatasetError) as info:
        run_capture_benchmark(tmp_path / "a", data=root / "test", progress=False, log=None)
    msg = str(info.value)
    assert "\n" not in msg and "give the release folder" in msg and str(root) in msg, msg
    with pytest.raises(DatasetError) as info:
        run_capture_benchmark(tmp_path / "b", data=root, unseen_action=ACTIONS[0], progress=False, log=None)
    assert "\n" not in str(info.value) and "labels none" in str(info.value), info.value


def test_fit_on_a_release_takes_its_keypoints_as_detections(run, tmp_path):
    """`decafsim fit RELEASE/test` adds no simulated detector noise by default (the release's keypoints are a
    detector's output, as in the benchmark), and `--detector-noise 1` brings the detector model back."""
    root, _, _ = run
    for extra, scale in (([], 0.0), (["--detector-noise", "1"], 1.0)):
        out = tmp_path / f"fit{scale:g}"
        assert cli.main(["--quiet", "fit", str(root / "test"), "--episode", "10840000", "--out", str(out),
                         "--iterations", "1", "--no-plot", *extra]) == 0
        doc = json.loads((out / "fit.json").read_text())
        assert doc["detector"]["scale"] == scale, (extra, doc["detector"])
