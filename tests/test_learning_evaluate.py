"""decafsim.learning.evaluate_checkpoint and `decafsim evaluate`: totals against train.evaluate (the oracle),
per-episode numbers against train.evaluate on each episode and against the totals, the files, the errors."""

import dataclasses
import json
import shutil

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from decafsim.errors import CheckpointError, DatasetError  # noqa: E402
from decafsim.learning import (  # noqa: E402
    DefConNet, FrameDataset, TrainConfig, evaluate, evaluate_checkpoint, load_checkpoint, save_checkpoint, train,
    write_evaluation)
from decafsim.learning.evaluation import ADDITIVE_METRICS  # noqa: E402


pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.fixture(scope="module")
def data(small_dataset):
    """3 episodes x 4 frames, 64 px images, 32 px crops, a 2 x 2 solver (the one tests/test_learning.py reads)."""
    return small_dataset(episodes=3, frames=4, seed=3)


@pytest.fixture(scope="module")
def runs(data, tmp_path_factory):
    """One-epoch DefConNet (32 px, hidden 32) and two-epoch DePriNet checkpoints on ``data``."""
    root = tmp_path_factory.mktemp("runs")
    d = train(data, root / "defconnet", TrainConfig(epochs=1, batch_size=4, image_size=32, decoder_hidden=32, sequence_length=1),
              progress=False, plot=False)
    p = train(data, root / "deprinet", TrainConfig(network="deprinet", epochs=2, batch_size=4), progress=False,
              plot=False)
    return {"defconnet": d.checkpoint, "deprinet": p.checkpoint}


def _positions(data, ids):
    import decafsim.data.dataset

    all_ids = decafsim.data.dataset.open(data).episode_ids
    return [all_ids.index(e) for e in ids]


def _oracle(ckpt, data, ids, batch):
    ck = load_checkpoint(ckpt)
    ds = FrameDataset(data, network=ck.network, episodes=_positions(data, ids), image_size=ck.dataset["image_size"])
    return evaluate(ck.model, ds, dataclasses.replace(ck.config, batch_size=batch))


def _close(got, want, where, rel=1e-5):
    assert set(got) == set(want), f"{where}: keys {sorted(got)} vs train.evaluate {sorted(want)}"
    for k, w in want.items():
        g = got[k]
        if w is None or g is None:
            assert g is w, f"{where} {k}: {g} vs train.evaluate {w}"
        else:
            assert abs(g - w) <= rel * max(1.0, abs(w)), f"{where} {k}: {g} vs train.evaluate {w} (diff {g - w:.3g})"


@pytest.mark.parametrize("network", ["defconnet", "deprinet"])
def test_totals_and_per_episode_match_train_evaluate(runs, data, network):
    """Totals == train.evaluate on the same episodes and batch size (DePriNet: the same CVAE noise); each
    episode == train.evaluate on that episode alone; additive metrics: frame-weighted mean of episodes == total."""
    import decafsim.data.dataset

    ckpt = runs[network]
    ck = load_checkpoint(ckpt)
    res = evaluate_checkpoint(ckpt, data, batch=3)
    assert res["episodes_from"] == "validation" and res["episode_ids"] == ck.dataset["val_episode_ids"], res["episode_ids"]
    assert res["trained_on_this_dataset"] and res["frames"] == 4 * len(res["episode_ids"])
    _close(res["metrics"], _oracle(ckpt, data, res["episode_ids"], 3), f"{network} validation")
    ids = decafsim.data.dataset.open(data).episode_ids
    full = evaluate_checkpoint(ckpt, data, episodes=ids, batch=3)  # 12 frames: batches cross episode boundaries
    assert full["episodes_from"] == "given" and full["frames"] == 12 and len(full["per_frame"]) == 12
    _close(full["metrics"], _oracle(ckpt, data, ids, 3), f"{network} all episodes")
    assert [e["episode"] for e in full["per_episode"]] == ids
    for e in full["per_episode"]:
        want = _oracle(ckpt, data, [e["episode"]], 4)
        got = {k: v for k, v in e.items() if k not in ("episode", "frames")}
        if network == "deprinet":  # other batches draw other CVAE noise: the loss differs, the z = mu / 0 errors not
            for k in ("loss", "reconstruction", "kl"):
                got.pop(k), want.pop(k)
        _close(got, want, f"{network} episode {e['episode']}", rel=1e-4)
    n = sum(e["frames"] for e in full["per_episode"])
    for k in ADDITIVE_METRICS[network]:
        avg = sum(e[k] * e["frames"] for e in full["per_episode"]) / n
        assert abs(avg - full["metrics"][k]) <= 1e-6 * max(1.0, abs(avg)), f"{k}: episodes average {avg}, total {full['metrics'][k]}"
    if network == "defconnet":
        ld = full["largest_deformation"]
        worst = max(full["per_frame"], key=lambda f: f["gt_max_mm"])
        ep = decafsim.data.dataset.open(data).episode_by_id(ld["episode"])
        true_max = float(np.linalg.norm(ep.labels["head_displacement"][ld["frame"]], axis=-1).max()) * 1e3
        assert (ld["episode"], ld["frame"]) == (worst["episode"], worst["frame"]) and abs(true_max - ld["gt_max_mm"]) < 1e-3, (
            ld, true_max)
        assert ld["gt_max_mm"] > 0.1, f"the largest true displacement is {ld['gt_max_mm']} mm: the picture would be empty"


def _png(path):
    import matplotlib.image as mpimg

    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", path
    return mpimg.imread(path)[..., :3]


def test_cli_writes_metrics_and_pictures(runs, data, tmp_path, capsys):
    from decafsim import cli

    out = tmp_path / "eval_def"
    rc = cli.main(["evaluate", str(runs["defconnet"]), "--data", str(data), "--out", str(out), "--batch", "4",
                   "--threads", "1"])
    printed = capsys.readouterr()
    assert rc == 0, printed
    assert "defe_mm" in printed.out and "deformation.png" in printed.out, printed.out
    doc = json.loads((out / "metrics.json").read_text())
    want = evaluate_checkpoint(runs["defconnet"], data, batch=4)
    assert doc["network"] == "defconnet" and doc["episode_ids"] == want["episode_ids"]
    _close(doc["metrics"], want["metrics"], "metrics.json", rel=1e-12)
    img = _png(out / "deformation.png")
    assert img.shape == (1496, 759, 3), f"deformation.png is {img.shape}, (2 x (3.2 x 2 + 0.4)) x (3 x 2 + 0.9) in at 110 dpi"
    coloured = float((img.min(axis=-1) < 0.95).mean())
    assert float(img.var()) > 0.01 and coloured > 0.1, f"variance {img.var():.4g}, non-white share {coloured:.3f}"
    top, bottom = img[: img.shape[0] // 2], img[img.shape[0] // 2 :]
    assert float(np.abs(top - bottom).mean()) > 0.01, "the displacement and contact halves are the same picture"

    out = tmp_path / "eval_pri"
    rc = cli.main(["evaluate", str(runs["deprinet"]), "--data", str(data), "--out", str(out), "--quiet",
                   "--episodes", *map(str, want["episode_ids"])])
    assert rc == 0, capsys.readouterr()
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["network"] == "deprinet" and doc["episodes_from"] == "given" and doc["frames"] == 4
    assert doc["metrics"]["mpjpe_prior_mm"] > 0 and doc["outputs"]["png"].endswith("hand_joints.png")
    img = _png(out / "hand_joints.png")
    assert img.shape == (748, 1320, 3), f"hand_joints.png is {img.shape}, 6.8 x (3 x 4 frames) in at 110 dpi"
    red = float(((img[..., 0] > 0.6) & (img[..., 1] < 0.4) & (img[..., 2] < 0.4)).mean())
    assert float(img.var()) > 1e-3 and red > 1e-4, f"variance {img.var():.4g}, red (predicted bones) share {red:.2g}"

    out = tmp_path / "noplot"
    assert cli.main(["evaluate", str(runs["deprinet"]), "--data", str(data), "--out", str(out), "--quiet", "--no-plot"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["metrics.json"]


def test_errors(runs, data, tmp_path, capsys):
    """Checkpoint of another topology -> CheckpointError; missing / foreign checkpoint -> CheckpointError; missing
    dataset, unknown episode ids, DePriNet without head rotations -> DatasetError; batch 0 -> ValueError."""
    from decafsim import cli

    ds = FrameDataset(data)
    V, Vh = ds.face_vertex_count, ds.hand_vertex_count
    cfg = TrainConfig(decoder_hidden=8, image_size=32, sequence_length=1)
    save_checkpoint(tmp_path / "other.pt", DefConNet(V + 3, Vh, hidden=8), cfg,
                    {"face_vertex_count": V + 3, "hand_vertex_count": Vh, "image_size": 32}, epoch=0, metrics={})
    with pytest.raises(CheckpointError, match=f"trained for {V + 3} head"):
        evaluate_checkpoint(tmp_path / "other.pt", data)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        evaluate_checkpoint(tmp_path / "missing.pt", data)
    torch.save({"weights": torch.zeros(2)}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not a decafsim checkpoint"):
        evaluate_checkpoint(tmp_path / "foreign.pt", data)
    with pytest.raises(DatasetError, match="no manifest"):
        evaluate_checkpoint(runs["defconnet"], tmp_path / "nothing")
    with pytest.raises(DatasetError, match=r"episode ids \[99\]"):
        evaluate_checkpoint(runs["defconnet"], data, episodes=[99])
    with pytest.raises(ValueError, match="batch 0"):
        evaluate_checkpoint(runs["defconnet"], data, batch=0)
    bad = tmp_path / "bad"
    shutil.copytree(data, bad)
    for lab in sorted((bad / "episodes").glob("*/labels.npz")):
        with np.load(lab) as z:
            arrays = {k: z[k] for k in z.files if k != "head_param_rotation"}
        np.savez(lab, **arrays)
    with pytest.raises(DatasetError, match="head_param_rotation"):
        evaluate_checkpoint(runs["deprinet"], bad)
    rc = cli.main(["evaluate", str(tmp_path / "other.pt"), "--data", str(data), "--out", str(tmp_path / "x"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 1 and "decafsim evaluate: error:" in err and "topology" in err, err
    assert cli.main(["evaluate", str(runs["deprinet"]), "--data", str(data), "--out", str(tmp_path / "y"),
                     "--batch", "0"]) == 2
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_default_episodes_on_another_dataset_are_all(runs, data, tmp_path):
    """The validation split means nothing on another dataset (other manifest digest): every episode is evaluated."""
    import decafsim.data.dataset

    other = tmp_path / "other"
    shutil.copytree(data, other)
    m = json.loads((other / "manifest.json").read_text())
    m["generator"] = {**(m.get("generator") or {}), "note": "edited"}
    (other / "manifest.json").write_text(json.dumps(m))
    res = evaluate_checkpoint(runs["defconnet"], other)
    assert res["episodes_from"] == "all (not the training dataset)" and not res["trained_on_this_dataset"]
    assert res["episode_ids"] == decafsim.data.dataset.open(other).episode_ids and res["frames"] == 12
    paths = write_evaluation(res, tmp_path / "w", plot=False)
    assert json.loads(open(paths["metrics"]).read())["frames"] == 12
