"""Left hands in the capture benchmark (paper Sec. 5.1: the left hand through the right-hand DefConNet by flipping).

One smoke run (its preset's ``left_hand_share`` 0.5: training episodes 1 and 3 and test episode 1 have a left hand)
serves every test: the rule and the split's counts, table.json's per-side frames, the left-hand test episode fitted
with the left hand model and scored like the right one, DefConNet fed its crops mirrored (against
:mod:`decafsim.learning.flip`'s functions), and its fit independent of the ground truth."""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from capture_checks import check_fit_ignores_ground_truth, check_rows, prediction_differences  # noqa: E402
from decafsim.data.actions import ACTIONS  # noqa: E402
from decafsim.learning.benchmark import PRESETS, fit_row, run_capture_benchmark  # noqa: E402
from decafsim.learning.benchmark_data import episode_facts, is_left_hand, read_split  # noqa: E402
from decafsim.learning.detector import DetectorModel  # noqa: E402

pytestmark = pytest.mark.usefixtures("torch_one_thread")

P = PRESETS["smoke"]
GROUND_TRUTH_FIELDS = ("head_vertices", "head_rest", "hand_vertices", "hand_joints3d", "face_joints3d", "head_displacement",
                       "head_contact", "hand_contact", "head_signed_distance", "hand_signed_distance", "head_param_shape",
                       "head_param_expression", "head_param_jaw", "head_param_rotation", "head_param_translation",
                       "hand_param_pose", "hand_param_shape", "hand_param_rotation", "hand_param_translation",
                       "hand_param_reference_depth")


def test_the_left_hand_rule_spreads_both_sides_over_every_action():
    for share, left in ((0.0, 0), (0.25, 12), (0.5, 24), (1.0, 48)):
        sides = [is_left_hand(i, share) for i in range(48)]
        assert sum(sides) == left, (share, sum(sides), left)
    half = [is_left_hand(i, 0.5) for i in range(2 * len(ACTIONS))]
    assert half[:4] == [False, True, False, True] and half[8:12] == [True, False, True, False], half
    for a in range(len(ACTIONS)):  # over two cycles of the actions every action has a left and a right hand
        assert {half[a], half[a + len(ACTIONS)]} == {False, True}, (a, half)
    with pytest.raises(ValueError, match="left_hand_share"):
        is_left_hand(0, 1.5)


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    out = tmp_path_factory.mktemp("capture_left") / "bench"
    run_capture_benchmark(out, preset="smoke", progress=False, log=None, command="pytest smoke left")
    return out


@pytest.fixture(scope="module")
def episodes(bench):
    """{"right": the right-hand test episode, "left": the left-hand one} and the split."""
    import decafsim.data.dataset
    from decafsim.learning.flip import episode_hand_side

    s = read_split(bench)
    ds = decafsim.data.dataset.open(s.test_root)
    eps = [ds.episode(i) for i in s.test_episodes]
    by_side = {episode_hand_side(ep): ep for ep in eps}
    assert set(by_side) == {"right", "left"}, [episode_hand_side(ep) for ep in eps]
    return by_side, s


def _networks(out):
    from decafsim.learning import load_checkpoint

    ck = {k: load_checkpoint(out / "train" / k / "best.pt") for k in ("defconnet", "deprinet")}
    models = {k: c.model for k, c in ck.items()}
    models["image_size"] = ck["defconnet"].dataset["image_size"]
    return models


def test_the_split_has_left_hands_in_training_and_test(bench, episodes):
    import decafsim.data.dataset

    _, s = episodes
    tr, te = decafsim.data.dataset.open(s.train_root), decafsim.data.dataset.open(s.test_root)
    train = [episode_facts(tr.episode(i)) for i in s.train_episodes]
    test = [episode_facts(te.episode(i)) for i in s.test_episodes]
    for facts in (train, test):
        got = [f["hand_side"] for f in facts]
        want = ["left" if is_left_hand(f["id"], P.left_hand_share) else "right" for f in facts]
        assert got == want, (got, want)
    count = lambda facts, side: sum(f["hand_side"] == side for f in facts)  # noqa: E731
    assert s.coverage["hand_sides"] == {"right": count(test, "right"), "left": count(test, "left")}, s.coverage
    assert s.coverage["train_hand_sides"] == {"right": count(train, "right"), "left": count(train, "left")}, s.coverage
    assert count(train, "left") >= 1 and count(test, "left") >= 1, (s.coverage["hand_sides"], s.coverage["train_hand_sides"])
    # the DefConNet checkpoint was trained on the left-hand episodes too (flipped, decafsim.learning.data)
    from decafsim.learning import load_checkpoint

    ck = load_checkpoint(bench / "train" / "defconnet" / "best.pt")
    assert ck.dataset.get("left_hand_episode_ids"), ck.dataset


def test_table_json_counts_the_frames_of_each_side(bench, episodes):
    doc = json.loads((bench / "table.json").read_text())
    by_side, s = episodes
    frames = P.test_episodes * P.frames
    check_rows(doc, frames)  # every row and key as for right hands only
    n_left = s.coverage["hand_sides"]["left"] * P.frames
    assert (doc["frames_left"], doc["frames_right"]) == (n_left, frames - n_left), (doc["frames_left"], doc["frames_right"])
    index = json.loads((bench / "predictions" / "index.json").read_text())
    assert index["hand_sides"] == {str(ep.id): side for side, ep in by_side.items()}, index["hand_sides"]


def test_the_left_episode_is_scored_like_the_right_one(bench, episodes):
    """``ours`` on the left-hand test episode: every per-frame score finite, PVE and PVE† within a factor 3 of the
    right-hand episode's (measured on the smoke run: PVE 78.3 vs 63.7 mm, PVE† 53.0 vs 51.3 mm)."""
    from decafsim.capture.predictions import read_ground_truth, read_prediction
    from decafsim.capture.table import score_episode

    by_side, _ = episodes
    scores = {side: score_episode(read_ground_truth(bench, ep.id), read_prediction(bench, "ours", ep.id))
              for side, ep in by_side.items()}
    for side, sc in scores.items():
        for k in ("pve", "pve_rel", "pve_face", "pve_hand", "col_dist", "defe"):
            v = np.asarray(sc[k])
            assert v.shape == (P.frames,) and np.isfinite(v).all(), (side, k, v)
        assert sc["face_counts"] is not None and sc["hand_counts"] is not None, side
    for k in ("pve", "pve_rel"):
        left, right = float(np.mean(scores["left"][k])), float(np.mean(scores["right"][k]))
        assert 0 < left < 3 * right and 0 < right < 3 * left, (k, left, right)


def test_the_left_episode_is_fitted_with_the_left_hand(bench, episodes):
    """The stored ``ours`` fit of the left-hand episode is bitwise fit_row's with the left hand model (and the episode's
    models name the left hand); the right hand model gives other hand vertices."""
    from decafsim.io.decaf import episode_models

    ep = episodes[0]["left"]
    m = episode_models(ep)
    assert m.hand.side == "left", m.hand.side
    kw = dict(preset=P, detector=DetectorModel(), models=_networks(bench), head=m.head, neck_mask=m.no_deformation,
              contact_mask=m.no_contact)
    stored = dict(np.load(bench / "predictions" / "ours" / f"ep_{ep.id:06d}.npz"))
    observed = {}
    diff = prediction_differences(stored, fit_row(ep, "ours", hand=m.hand, observed=observed, **kw))
    assert not diff, f"refit with the left hand: {diff} differ"
    from decafsim.assets import default_hand

    other = fit_row(ep, "ours", hand=default_hand("right"), observed=observed, **kw)
    gap = float(np.abs(other["hand_vertices"] - stored["hand_vertices"]).max()) * 1e3
    assert gap > 1.0, f"the right hand model fits the left episode within {gap:.3g} mm of the left one"


def test_defconnet_reads_the_left_episode_mirrored(bench, episodes):
    """The crops DefConNet's encoders receive on the left-hand episode are flip_image of its crops (on the right-hand
    episode the crops themselves), and its contacts and deformation in the fit inputs are flip_prediction of the
    network's outputs on the flipped crops, the neck zeroed after."""
    from decafsim.io.decaf import episode_models
    from decafsim.learning.data import window_frames
    from decafsim.learning.flip import episode_mirror, flip_image, flip_prediction
    from decafsim.learning.observe import _crops_tensor, defconnet_on_crops, observe_episode

    nets = _networks(bench)
    net, size = nets["defconnet"], nets["image_size"]
    for side, ep in episodes[0].items():
        m = episode_models(ep)
        V, Vh = m.head.vertex_count, m.hand.vertex_count
        seen = {"face": [], "hand": []}
        hooks = [getattr(net, f"{k}_encoder").register_forward_hook(
                     lambda mod, x, y, k=k, seen=seen: seen[k].append(x[0].clone()))
                 for k in seen]
        try:
            inputs, _ = observe_episode(ep, detector=DetectorModel(), vertex_counts=(V, Vh), defconnet=net,
                                        defconnet_image_size=size, neck_mask=m.no_deformation, contact_mask=m.no_contact)
        finally:
            for h in hooks:
                h.remove()
        frames = np.unique(np.stack([window_frames(t, net.sequence_length) for t in range(ep.frames)]))
        fc, hc = ep.images("face_crop"), ep.images("hand_crop")
        if side == "left":
            fc, hc = flip_image(fc), flip_image(hc)
        for k, crops in (("face", fc), ("hand", hc)):
            got = torch.cat(seen[k])
            assert torch.equal(got, _crops_tensor(crops[frames], size)), (side, k, float((got - _crops_tensor(
                crops[frames], size)).abs().max()))
        if side == "left":  # the network on the flipped crops (a right hand), mapped back, then the neck masks
            raw = defconnet_on_crops(net, fc, hc, np.arange(ep.frames), image_size=size)
            want = flip_prediction(raw, episode_mirror(ep, V, Vh))
            want["displacement"][:, np.asarray(m.no_deformation, bool)] = 0.0
            want["face_contact"][:, np.asarray(m.no_contact, bool)] = 0.0
            for got, key in ((inputs.displacement0, "displacement"), (inputs.face_contact, "face_contact"),
                             (inputs.hand_contact, "hand_contact")):
                assert np.array_equal(got, want[key]), (key, float(np.abs(got - want[key]).max()))
            unflipped = defconnet_on_crops(net, ep.images("face_crop"), ep.images("hand_crop"), np.arange(ep.frames),
                                           image_size=size, neck_mask=m.no_deformation, contact_mask=m.no_contact)
            assert not np.array_equal(unflipped["face_contact"], inputs.face_contact), "the left crops were not flipped"


def test_the_left_fit_reads_no_ground_truth(bench, episodes):
    """Every ground-truth field of the left-hand test episode but the subject's identity corrupted: ``ours`` and
    ``benchmark`` give bitwise the stored predictions (with the left hand model), the oracle changes."""
    from decafsim.io.decaf import episode_models

    ep = episodes[0]["left"]
    m = episode_models(ep)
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
    check_fit_ignores_ground_truth(ep, bench, preset=P, detector=DetectorModel(), models=_networks(bench), head=m.head,
                                   hand=m.hand, neck_mask=m.no_deformation, contact_mask=m.no_contact)
