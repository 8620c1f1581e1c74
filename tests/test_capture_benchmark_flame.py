"""``decafsim benchmark capture --data`` and ``decafsim fit`` on synthetic episodes in FLAME / MANO topology.

The model files are tests/flame_models.py's fakes (a FLAME-format head of ~2,000 vertices, a MANO-format hand of
~750). One smoke run through the CLI on 4 episodes generated with ``--head-model`` / ``--hand-model`` (2 train,
2 test) serves the benchmark tests: every row and table key, predictions in the files' vertex counts, the
generator's pinned neck zeroed and unscored. Then ``decafsim fit`` on the same dataset, the files moved (found again
with ``--head-model`` / ``--hand-model``) or changed (sha256), and the vertex-count guard.
"""

import copy
import json
import shutil
import time

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("fast_simplification", reason="decimates the fake FLAME / MANO meshes")

from capture_checks import check_rows  # noqa: E402
from flame_models import write_models  # noqa: E402

import decafsim.data.dataset  # noqa: E402
from decafsim import cli  # noqa: E402
from decafsim.errors import DatasetError  # noqa: E402
from decafsim.io import UserModels  # noqa: E402
from decafsim.io.decaf import episode_models  # noqa: E402
from decafsim.io.flame import read_flame  # noqa: E402
from decafsim.io.mano import read_mano  # noqa: E402
from decafsim.learning.benchmark import ROWS  # noqa: E402
from decafsim.learning.benchmark_data import read_split  # noqa: E402

pytestmark = pytest.mark.usefixtures("torch_one_thread")

GEN = ["--seed", "5", "--frames", "4", "--resolution", "64", "--crop-size", "32", "--substeps", "2", "--iterations", "2",
       "--no-contact-sheet", "--quiet"]


def _generate(out, flame, mano, episodes):
    from decafsim.commands.generate import main

    assert main(["--out", str(out), "--episodes", str(episodes), *GEN, "--head-model", str(flame),
                 "--hand-model", str(mano)]) == 0
    return out


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """(FLAME file, MANO file, head vertex count, hand vertex count)."""
    flame, mano = write_models(tmp_path_factory.mktemp("models"))
    return flame, mano, len(read_flame(flame)["v_template"]), len(read_mano(mano)["v_template"])


@pytest.fixture(scope="module")
def dataset(models, tmp_path_factory):
    return _generate(tmp_path_factory.mktemp("gen") / "flame", models[0], models[1], 4)


@pytest.fixture(scope="module")
def run(dataset, tmp_path_factory):
    """(benchmark folder, wall time [s]) of ``decafsim benchmark capture --data FLAME_DATASET`` (smoke)."""
    out = tmp_path_factory.mktemp("flame-bench") / "bench"
    t0 = time.perf_counter()
    assert cli.main(["--quiet", "benchmark", "capture", "--data", str(dataset), "--out", str(out), "--threads", "1"]) == 0
    return out, time.perf_counter() - t0


def _one_line_error(info, *needles):
    msg = str(info.value)
    assert "\n" not in msg and all(n in msg for n in needles), msg
    return msg


def test_every_row_and_key_with_finite_values(run):
    out, seconds = run
    doc = json.loads((out / "table.json").read_text())
    split = read_split(out)
    assert len(split.test_episodes) == 2 and len(split.train_episodes) == 2, split
    rows = check_rows(doc, sum(decafsim.data.dataset.open(split.test_root).episode(i).frames for i in split.test_episodes))
    assert rows["benchmark"]["face_contact_f1"] is None, rows["benchmark"]
    assert "flame topology" in (out / "table.md").read_text()
    assert seconds < 60, f"the smoke benchmark on the FLAME dataset took {seconds:.1f} s"


def test_predictions_are_in_flame_and_mano_topology_with_the_generator_neck(run, models, dataset):
    out, _ = run
    flame, mano, nh, nk = models
    index = json.loads((out / "predictions" / "index.json").read_text())
    m = index["models"]
    assert m["topology"] == ["flame"] and m["hand"] == [str(mano)], m
    assert len(m["head"]) == 1 and m["head"][0].startswith(str(flame)), m
    ds = decafsim.data.dataset.open(dataset)
    ep = ds.episode_by_id(index["episodes"][0])
    chosen = episode_models(ep)
    assert chosen.head is episode_models(ds.episode_by_id(index["episodes"][1])).head, "the FLAME head is loaded once"
    neck = UserModels.from_paths(flame).head().regions["neck"]  # what the generator pins
    assert neck.shape == (nh,) and 0 < neck.sum() < nh
    assert np.array_equal(chosen.no_deformation, neck) and np.array_equal(chosen.scored, ~neck)
    pinned = np.abs(ep.labels["head_displacement"][:, neck]).max()  # float32 rounding of deformed - rest only
    assert pinned < 1e-7, f"the generator's pinned neck moved {pinned:.3g} m"
    files = sorted((out / "predictions").rglob("ep_*.npz"))
    assert len(files) == (len(ROWS) + 1) * len(index["episodes"]), [f.name for f in files]
    for f in files:
        p = np.load(f)
        T = len(p["frames"])
        assert p["face_vertices"].shape == (T, nh, 3) and p["hand_vertices"].shape == (T, nk, 3), f
        assert p["displacement"].shape == (T, nh, 3) and p["hand_contact"].shape == (T, nk), f
        assert np.isfinite(p["face_vertices"]).all() and np.isfinite(p["hand_vertices"]).all(), f
        if f.parent.name == "ground_truth":
            assert np.array_equal(p["face_mask"], ~neck), f
            assert np.array_equal(p["face_faces"], read_flame(flame)["f"].astype(p["face_faces"].dtype)), f
    for eid in index["episodes"]:
        raw = np.load(out / "predictions" / "ours_without_refinement" / f"ep_{eid:06d}.npz")  # p = DefConNet's p0
        assert np.abs(raw["displacement"][:, neck]).max() == 0.0 and np.abs(raw["displacement"]).max() > 0
        assert raw["face_contact"][:, neck].max() == 0.0


def test_fit_on_the_flame_dataset(dataset, tmp_path):
    out = tmp_path / "fit"
    assert cli.main(["--quiet", "fit", str(dataset), "--episode", "1", "--out", str(out), "--iterations", "3",
                     "--no-plot"]) == 0
    doc = json.loads((out / "fit.json").read_text())
    assert doc["episode"] == 1 and np.shape(doc["params"]["head_shape"]) == (12,), doc["params"]["head_shape"]
    assert doc["detector"]["scale"] == 1.0, doc["detector"]  # generated data: the detector model by default
    for k in ("head_vertex_error_mm", "hand_vertex_error_mm", "face_reprojection_px"):
        v = doc["metrics"][k]
        assert v is not None and np.isfinite(v), (k, v)
    assert doc["metrics"]["head_vertex_error_mm"] < 50, doc["metrics"]  # from the perturbed ground truth


@pytest.fixture(scope="module")
def moved(models, tmp_path_factory):
    """(dataset of 1 episode generated from model files that were then moved, the folder they were moved to)."""
    base = tmp_path_factory.mktemp("moved")
    (base / "was").mkdir()
    flame, mano = (shutil.copy(p, base / "was" / p.name) for p in models[:2])
    ds = _generate(base / "ds", flame, mano, 1)
    (base / "was").rename(base / "moved")
    return ds, base / "moved"


def test_moved_or_changed_model_files_are_found_or_refused_in_one_line(moved, tmp_path, capsys):
    ds, there = moved
    ep = decafsim.data.dataset.open(ds).episode(0)
    with pytest.raises(DatasetError) as info:
        episode_models(ep)
    _one_line_error(info, str(ds.parent / "was" / "generic_model.pkl"), "is missing", "--head-model PATH")
    flags = ["--head-model", str(there / "generic_model.pkl"), "--hand-model", str(there / "MANO_RIGHT.pkl")]
    assert cli.main(["--quiet", "fit", str(ds), "--out", str(tmp_path / "fit"), "--iterations", "1", "--no-plot",
                     *flags]) == 0
    changed = tmp_path / "generic_model.pkl"
    changed.write_bytes((there / "generic_model.pkl").read_bytes() + b"\0")
    assert cli.main(["--quiet", "fit", str(ds), "--out", str(tmp_path / "fit2"), "--iterations", "1", "--no-plot",
                     "--head-model", str(changed), "--hand-model", str(there / "MANO_RIGHT.pkl")]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(changed) in err and "changed" in err and "--head-model" in err, err


def test_a_file_changed_at_its_recorded_path_is_refused(models, dataset, tmp_path):
    """The recorded path pointed at a copy (same sha256): accepted; the copy edited: refused; deleted: missing."""
    ep = decafsim.data.dataset.open(dataset).episode(0)
    ep.meta = copy.deepcopy(ep.meta)
    here = shutil.copy(models[1], tmp_path / "MANO_RIGHT.pkl")
    ep.meta["generator"]["models"]["hand_model"]["path"] = str(here)
    assert episode_models(ep).hand.vertex_count == models[3]
    with open(here, "ab") as f:
        f.write(b"\0")
    with pytest.raises(DatasetError) as info:
        episode_models(ep)
    _one_line_error(info, str(here), "MANO hand model changed", "--hand-model PATH", "recorded")
    (tmp_path / "MANO_RIGHT.pkl").unlink()
    with pytest.raises(DatasetError) as info:
        episode_models(ep)
    _one_line_error(info, str(here), "is missing", "--hand-model PATH")


def test_labels_in_another_topology_than_the_models_are_refused_in_one_line(models, dataset):
    """The generator parameters' models removed: decafsim's head and hand (4,980 / 1,500 vertices) do not fit the
    FLAME / MANO labels; the error names the counts that differ and the flags to pass."""
    flame, _, nh, nk = models
    ep = decafsim.data.dataset.open(dataset).episode(0)
    ep.meta = copy.deepcopy(ep.meta)
    del ep.meta["generator"]["models"]
    with pytest.raises(DatasetError) as info:
        episode_models(ep)
    msg = _one_line_error(info, f"head_vertices has {nh} vertices", f"hand_vertices has {nk} vertices",
                          "--head-model FLAME.pkl", "--hand-model MANO.pkl")
    assert str(ep.path) in msg, msg
    with pytest.raises(DatasetError) as info:  # the FLAME head given: only the hand differs
        episode_models(ep, models=UserModels.from_paths(head_model=flame))
    msg = _one_line_error(info, f"hand_vertices has {nk} vertices", "--hand-model MANO.pkl")
    assert "head_vertices" not in msg and "--head-model" not in msg, msg


def test_the_benchmark_generates_in_the_topology_of_its_model_files(models, tmp_path):
    """``benchmark capture --head-model --hand-model`` without --data: the split's episodes are generated with
    the files (recorded in their generator parameters) and fitted with them."""
    import dataclasses

    from decafsim.learning.benchmark import PRESETS
    from decafsim.learning.benchmark_data import make_split

    flame, mano, nh, nk = models
    P = dataclasses.replace(PRESETS["smoke"], train_episodes=1, test_episodes=1, max_test_episodes=1, frames=2,
                            resolution=32, crop_size=16)
    split = make_split(tmp_path, P, device="cpu", progress=False, models=UserModels.from_paths(flame, mano))
    ep = decafsim.data.dataset.open(split.test_root).episode(split.test_episodes[0])
    assert ep.labels["head_vertices"].shape[1:] == (nh, 3) and ep.labels["hand_vertices"].shape[1:] == (nk, 3)
    assert ep.meta["generator"]["models"]["head_model"]["path"] == str(flame), ep.meta["generator"]
    m = episode_models(ep)
    assert m.topology == "flame" and m.head_vertex_count == nh and m.hand.vertex_count == nk, m.topology


def test_model_files_with_a_release_are_refused_in_one_line(models, tmp_path):
    pytest.importorskip("av", reason="the release replica needs PyAV (decafsim[decaf])")
    from decaf_replica import write_replica

    from decafsim.learning.benchmark import run_capture_benchmark

    root, _ = write_replica(tmp_path / "DecafDataset")
    with pytest.raises(DatasetError) as info:
        run_capture_benchmark(tmp_path / "bench", data=root, models=UserModels.from_paths(models[0]), progress=False,
                              log=None)
    _one_line_error(info, str(root), "its own FLAME and MANO", "drop --head-model")
