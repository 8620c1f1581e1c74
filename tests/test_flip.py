"""Left hands by flipping (decafsim.learning.flip): the head's mirror map and its residual, the hand correspondence,
image / keypoint / label flips, the union of hands, inference on a left-hand episode against the back-mapped
prediction on its flipped inputs, and training on a mixed left / right dataset with the loader's flipped items."""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from decafsim.assets import default_hand, default_head  # noqa: E402
from decafsim.data.labels import crop_image, to_crop  # noqa: E402
from decafsim.errors import AssetError, ShapeError  # noqa: E402
from decafsim.learning import flip  # noqa: E402
from decafsim.learning.data import FrameDataset  # noqa: E402
from decafsim.learning.networks import DefConNet  # noqa: E402
from decafsim.learning.observe import defconnet_on_crops, defconnet_on_hands, observe_episode  # noqa: E402

pytestmark = pytest.mark.usefixtures("torch_one_thread")
M = np.array([-1.0, 1.0, 1.0])


def _symmetric_mesh():
    """Vertices [2 * 60 + 8, 3] [m] with mirrored vertex order: a random right half, its mirror, 8 on the plane."""
    rng = np.random.default_rng(5)
    half = rng.uniform([0.005, -0.1, -0.1], [0.08, 0.1, 0.1], (60, 3))
    plane = np.c_[np.zeros(8), rng.uniform(-0.1, 0.1, (8, 2))]
    return np.concatenate([half, half * M, plane])


# ------------------------------------------------------------------------------------------------ the maps
def test_default_head_mirror_map_and_its_documented_residual():
    m = flip.default_mirror()
    V = default_head().V.astype(np.float64)
    assert m.head.shape == (len(V),) and m.hand.shape == (default_hand().vertex_count,)
    # the residuals the docstring states: max 8.89 mm (within the tolerance), mean 1.97 mm, plane at 0.003 mm
    assert m.max_residual_mm <= flip.HEAD_MIRROR_TOLERANCE * 1e3, m
    assert abs(m.max_residual_mm - 8.89) < 0.01 and abs(m.head_residual.mean() * 1e3 - 1.97) < 0.01, m
    assert abs(m.plane_offset) < 1e-5, m.plane_offset
    np.testing.assert_allclose(m.head_residual, np.linalg.norm(V * M + [2 * m.plane_offset, 0, 0] - V[m.head], axis=1),
                               atol=1e-9)
    # an involution up to the resampling: applied twice it moves a vertex by at most 11.3 mm (documented); 81 % of
    # the vertices come back exactly (the decimated mesh is triangulated apart on the two sides)
    twice = np.linalg.norm(V[m.head[m.head]] - V, axis=1)
    assert twice.max() <= 11.3e-3 and twice.max() <= 2 * m.head_residual.max(), twice.max()
    assert abs(m.mutual_fraction - 0.81) < 0.005, m.mutual_fraction
    regions = default_head().regions
    assert np.mean(regions["left_cheek"][m.head] == regions["right_cheek"]) > 0.99
    assert np.array_equal(regions["nose"][m.head], regions["nose"]) or np.mean(regions["nose"][m.head] == regions["nose"]) > 0.99


def test_mirror_map_is_an_exact_involution_on_a_mesh_of_mirrored_order():
    V = _symmetric_mesh()
    idx, res, x0 = flip.head_mirror_map(V)
    assert np.array_equal(idx[idx], np.arange(len(V))) and res.max() < 1e-12 and abs(x0) < 1e-12
    assert np.array_equal(idx[:60], np.arange(60, 120)) and np.array_equal(idx[120:], np.arange(120, 128))
    # the same mesh shifted 7 mm along x: the plane is found
    idx2, res2, x02 = flip.head_mirror_map(V + [0.007, 0.0, 0.0])
    assert np.array_equal(idx2, idx) and abs(x02 - 0.007) < 1e-12 and res2.max() < 1e-12


def test_an_asymmetric_head_is_refused_in_one_line():
    V = _symmetric_mesh()
    V[V[:, 0] > 0, 0] *= 1.5  # the subject's left half 50 % wider
    with pytest.raises(AssetError, match="not mirror-symmetric") as err:
        flip.head_mirror_map(V, source="skewed head")
    assert "\n" not in str(err.value) and "skewed head" in str(err.value)
    with pytest.raises(ShapeError):
        flip.head_mirror_map(np.zeros((4, 2)))


def test_hand_correspondence_is_the_identity_with_x_negated():
    right, left = default_hand("right"), default_hand("left")
    assert np.array_equal(left.v_template, right.v_template * M.astype(np.float32))  # measured, not assumed
    assert np.array_equal(left.faces, right.faces[:, ::-1])
    assert np.array_equal(flip.hand_mirror_map(right.v_template, left.v_template), np.arange(right.vertex_count))
    with pytest.raises(AssetError, match="vertex order mirrored") as err:
        flip.hand_mirror_map(right.v_template, right.v_template)
    assert "\n" not in str(err.value)


def test_face_keypoint_mirror_matches_the_default_head():
    P = flip.FACE_KEYPOINT_MIRROR
    assert np.array_equal(P[P], np.arange(68)) and sorted(P) == list(range(68))
    h = default_head()
    V, lm = h.V.astype(np.float64), h.landmarks
    err = np.linalg.norm(V[lm] * M - V[lm[P]], axis=1)  # a landmark reflected lands on its mirror landmark
    assert err.max() < flip.HEAD_MIRROR_TOLERANCE, err.max()
    assert np.array_equal(flip.HAND_KEYPOINT_MIRROR, np.arange(21))


# ------------------------------------------------------------------------------------------------ flips
def test_crop_and_keypoint_flips_are_exact_and_their_own_inverse():
    rng = np.random.default_rng(0)
    crops = rng.integers(0, 256, (3, 16, 16, 3), dtype=np.uint8)
    once = flip.flip_image(crops)
    assert np.array_equal(once[:, :, 0], crops[:, :, 15]) and np.array_equal(flip.flip_image(once), crops)
    kp = rng.uniform(0, 63, (2, 68, 2))
    kp[0, 5] = np.nan
    back = flip.flip_keypoints(flip.flip_keypoints(kp, 64, order=flip.FACE_KEYPOINT_MIRROR), 64,
                               order=flip.FACE_KEYPOINT_MIRROR)
    np.testing.assert_allclose(back, kp, rtol=0, atol=1e-13)  # W - 1 - (W - 1 - x): x up to one rounding
    assert np.isnan(back[0, 5]).all() and np.array_equal(flip.flip_keypoints(np.array([[3.0, 2.0]]), 64), [[60.0, 2.0]])
    box = np.array([[10.5, 3.0, 40.25, 33.0], [-1, -1, -1, -1]])
    assert np.array_equal(flip.flip_box(flip.flip_box(box, 64), 64), box)
    # the convention: the crop of the flipped image at the flipped box is the flipped crop, and a keypoint's crop
    # coordinates flip with it (pixel centres at integers: x -> W - 1 - x)
    img = rng.uniform(0, 1, (48, 64, 3)).astype(np.float32)
    b = box[0]
    direct = crop_image(img, b, size=16)
    mirrored = crop_image(flip.flip_image(img), flip.flip_box(b, 64), size=16)
    np.testing.assert_allclose(mirrored, flip.flip_image(direct), atol=2e-6)
    uv = rng.uniform(12, 38, (5, 2))
    np.testing.assert_allclose(to_crop(flip.flip_keypoints(uv, 64), flip.flip_box(b, 64), size=16),
                               flip.flip_keypoints(to_crop(uv, b, size=16), 16), atol=1e-9)


def test_a_mirror_symmetric_deformation_maps_to_itself():
    # a linear field d(x) = A x with A commuting with the reflection: d(Mx) = M d(x)
    A = np.array([[0.02, 0.0, 0.0], [0.0, -0.01, 0.03], [0.0, 0.015, 0.005]])
    V = _symmetric_mesh()
    exact = flip.MirrorMap(*flip.head_mirror_map(V), np.arange(3))
    d = V @ A.T
    np.testing.assert_allclose(flip.flip_displacement(d, exact), d, atol=1e-15)
    c = (np.abs(V[:, 0]) < 0.04).astype(np.float64)  # a symmetric contact region
    assert np.array_equal(flip.flip_face_contact(c, exact), c)
    twice = flip.flip_prediction(flip.flip_prediction({"displacement": d * [1, 2, 3], "face_contact": c * V[:, 1],
                                                       "hand_contact": np.ones(3)}, exact), exact)
    assert np.array_equal(twice["displacement"], d * [1, 2, 3]) and np.array_equal(twice["face_contact"], c * V[:, 1])
    # on the default head it maps to itself up to the resampling: |d' - d| <= |A| * residual per vertex
    m = flip.default_mirror()
    Vd = default_head().V.astype(np.float64)
    dd = Vd @ A.T
    gap = np.linalg.norm(flip.flip_displacement(dd, m) - dd, axis=1)
    bound = np.linalg.norm(A, 2) * (m.head_residual + 2 * abs(m.plane_offset))  # the residual is about x = x0
    assert np.all(gap <= bound + 1e-12), (gap - bound).max()
    # an antisymmetric one (a push along +x everywhere) flips sign
    push = np.tile([1e-3, 0.0, 0.0], (len(Vd), 1))
    assert np.array_equal(flip.flip_displacement(push, m), -push)
    with pytest.raises(ShapeError):
        flip.flip_displacement(np.zeros((5, 3)), m)


def test_union_of_hands_on_two_synthetic_predictions():
    rng = np.random.default_rng(2)
    T, V = 3, 7
    a = {"displacement": rng.normal(0, 1e-3, (T, V, 3)), "face_contact": rng.uniform(0, 1, (T, V)),
         "hand_contact": np.zeros((T, 5))}
    b = {"displacement": rng.normal(0, 1e-3, (T, V, 3)), "face_contact": rng.uniform(0, 1, (T, V)),
         "hand_contact": np.ones((T, 5))}
    u = flip.union_of_hands([a, b])
    assert np.array_equal(u["face_contact"], np.maximum(a["face_contact"], b["face_contact"]))
    assert np.array_equal(u["face_contact"] > 0.5, (a["face_contact"] > 0.5) | (b["face_contact"] > 0.5))
    longer = np.linalg.norm(b["displacement"], axis=-1) > np.linalg.norm(a["displacement"], axis=-1)
    assert np.array_equal(u["displacement"], np.where(longer[..., None], b["displacement"], a["displacement"]))
    assert len(u["hand_contact"]) == 2 and np.array_equal(u["hand_contact"][1], b["hand_contact"])
    one = flip.union_of_hands([a])
    assert np.array_equal(one["face_contact"], a["face_contact"]) and np.array_equal(one["displacement"], a["displacement"])
    with pytest.raises(ShapeError):
        flip.union_of_hands([])
    with pytest.raises(ShapeError):
        flip.union_of_hands([a, {**b, "face_contact": np.zeros((T, V + 1))}])


# ------------------------------------------------------------------------------------------------ data, inference, training
@pytest.fixture(scope="module")
def mixed(tmp_path_factory):
    """A dataset of 2 right-hand (ids 0, 1) and 2 left-hand (ids 2, 3) episodes of 4 frames, 64 px, 32 px crops."""
    from decafsim.data.dataset.writer import EpisodeWriter
    from decafsim.data.episode import SimConfig
    from decafsim.data.generate import generate, write_episodes

    out = tmp_path_factory.mktemp("mixed") / "ds"
    cfg = SimConfig(frames=4, fps=30.0, resolution=64, crop_size=32, substeps=2, iterations=2)
    assert generate(out, episodes=2, seed=3, config=cfg, workers=1, device="cpu", progress=False,
                    contact_sheet=False).written == 2
    manifest = json.loads((out / "manifest.json").read_text())
    with EpisodeWriter(out, generator_params=manifest["generator"], contact_sheet=False) as writer:
        writer.add_episodes(write_episodes(out, 3, [2, 3], cfg, 1, "cpu", "left", contact_sheet=False))
    return out


@pytest.mark.parametrize("T, size", [(1, None), (5, None), (5, 48)])
def test_a_batch_is_bitwise_the_collated_items(mixed, T, size):
    """FrameDataset.batch (the training loop's: uint8 crops gathered per window, converted once) against
    default_collate of the items, over right and flipped left frames, windows that repeat frame 0, a resampling."""
    ds = FrameDataset(mixed, sequence_length=T, image_size=size)
    idx = [1, 9, 14, 0, 12, 7]
    ref, got = torch.utils.data.default_collate([ds[i] for i in idx]), ds.batch(idx)
    assert sorted(ref) == sorted(got)
    for k in ref:
        assert ref[k].dtype == got[k].dtype and ref[k].shape == got[k].shape, (k, ref[k].shape, got[k].shape)
        assert torch.equal(ref[k], got[k]), (k, float((ref[k].double() - got[k].double()).abs().max()))
    assert got["flipped"].tolist() == [False, True, True, False, True, False]


def test_a_deprinet_batch_is_bitwise_the_collated_items(mixed):
    from decafsim.learning.detector import DetectorModel

    ds = FrameDataset(mixed, network="deprinet", detector=DetectorModel(scale=1.0))
    idx = [3, 8, 15, 0]
    ref, got = torch.utils.data.default_collate([ds[i] for i in idx]), ds.batch(idx)
    assert sorted(ref) == sorted(got) and all(torch.equal(ref[k], got[k]) for k in ref)


def _tiny_net(ds, T=1):
    torch.manual_seed(0)
    return DefConNet(ds.face_vertex_count, ds.hand_vertex_count, hidden=16, sequence_length=T).eval()


def test_the_loader_presents_left_samples_flipped(mixed):
    ds, raw = FrameDataset(mixed), FrameDataset(mixed, flip_left=False)
    assert ds.hand_sides == ["right", "right", "left", "left"] and ds.episode_ids == [0, 1, 2, 3]
    m = ds.mirror(2).head
    for i in (1, 9, 14):  # a right frame, two left frames
        a, b = ds[i], raw[i]
        left = ds.hand_sides[int(ds.index[i, 0])] == "left"
        assert bool(a["flipped"]) == left and not bool(b["flipped"])
        if not left:
            assert all(torch.equal(a[k], b[k]) for k in ("face_image", "hand_image", "displacement", "face_contact"))
            continue
        # by hand: columns reversed, head labels read at the mirror vertex, the deformation's x negated
        assert torch.equal(a["face_image"], b["face_image"][:, :, torch.arange(31, -1, -1)])
        assert torch.equal(a["hand_image"], b["hand_image"][:, :, torch.arange(31, -1, -1)])
        d = b["displacement"].numpy()[m].copy()
        d[:, 0] = -d[:, 0]
        assert np.array_equal(a["displacement"].numpy(), d)
        assert np.array_equal(a["face_contact"].numpy(), b["face_contact"].numpy()[m])
        assert torch.equal(a["hand_contact"], b["hand_contact"])
    # a left hand's contact on the subject's left cheek (+x) is a right-hand contact on the right cheek (-x)
    V = default_head().V
    hits = [(ds[i]["face_contact"].numpy() > 0.5, raw[i]["face_contact"].numpy() > 0.5) for i in range(8, 16)]
    flipped_x = [(V[f, 0].mean(), V[r, 0].mean()) for f, r in hits if r.any()]
    assert flipped_x and all(np.sign(f) == -np.sign(r) for f, r in flipped_x), flipped_x


def test_left_inference_equals_the_back_mapped_prediction_on_flipped_inputs(mixed):
    import decafsim.data.dataset

    ds = FrameDataset(mixed)
    ep = decafsim.data.dataset.open(mixed).episode(2)
    fc, hc = ep.images("face_crop"), ep.images("hand_crop")
    m = flip.episode_mirror(ep, ds.face_vertex_count, ds.hand_vertex_count)
    frames = np.arange(ep.frames)
    for T in (1, 2):
        net = _tiny_net(ds, T)
        got = defconnet_on_crops(net, fc, hc, frames, image_size=32, hand_side="left", mirror=m)
        plain = defconnet_on_crops(net, flip.flip_image(fc), flip.flip_image(hc), frames, image_size=32)
        want = flip.flip_prediction(plain, m)
        for k in ("displacement", "face_contact", "hand_contact"):  # the same operations on the same arrays: bitwise
            assert np.array_equal(got[k], want[k]), (k, np.abs(got[k] - want[k]).max())
    # the same network on the dataset's flipped items (T = 1), mapped back
    net = _tiny_net(ds)
    items = [ds[i] for i in range(8, 12)]
    with torch.no_grad():
        out = net(torch.stack([it["face_image"] for it in items]), torch.stack([it["hand_image"] for it in items]))
    direct = flip.flip_prediction({"displacement": out["displacement"].double().numpy(),
                                   "face_contact": torch.sigmoid(out["face_contact_logits"]).double().numpy(),
                                   "hand_contact": torch.sigmoid(out["hand_contact_logits"]).double().numpy()}, m)
    got = defconnet_on_crops(net, fc, hc, frames, image_size=32, hand_side="left", mirror=m)
    for k in direct:
        np.testing.assert_allclose(got[k], direct[k], rtol=1e-5, atol=1e-9, err_msg=k)
    # observe_episode reads the side and flips on its own; the neck is masked after the mapping back
    from decafsim.learning.detector import DetectorModel

    neck = np.asarray(default_head().regions["neck"], bool)
    inputs, _ = observe_episode(ep, detector=DetectorModel(scale=0.0), vertex_counts=(ds.face_vertex_count,
                                ds.hand_vertex_count), defconnet=net, defconnet_image_size=32, neck_mask=neck,
                                pictures=False)
    masked = got["displacement"].copy()
    masked[:, neck] = 0.0
    np.testing.assert_allclose(inputs.displacement0, masked, rtol=1e-6, atol=1e-12)
    # two hands (the same crops seen as a right and a left hand): one prediction each, and their union
    both = defconnet_on_hands(net, fc, [("right", hc), ("left", hc)], frames, image_size=32, mirror=m)
    right = defconnet_on_crops(net, fc, hc, frames, image_size=32)
    np.testing.assert_allclose(both["face_contact"], np.maximum(right["face_contact"], got["face_contact"]), atol=1e-12)
    assert len(both["hands"]) == 2 and np.allclose(both["hand_contact"][1], got["hand_contact"], atol=1e-12)
    with pytest.raises(ShapeError, match="mirror"):
        defconnet_on_crops(net, fc, hc, frames, image_size=32, hand_side="left")


def test_training_on_a_mixed_dataset_and_predicting_a_left_episode(mixed, tmp_path):
    from decafsim.learning import defconnet_predictions
    from decafsim.learning.train import TrainConfig, load_checkpoint, train

    cfg = TrainConfig(epochs=1, batch_size=4, image_size=32, decoder_hidden=16, val_fraction=0.25, seed=0,
                      sequence_length=1)
    res = train(mixed, tmp_path / "run", cfg, progress=False, plot=False)
    assert len(res.history) == 1 and np.isfinite(res.history[0]["train_loss"])
    ck = load_checkpoint(res.checkpoint)
    assert ck.dataset["left_hand_episode_ids"] == [2, 3], ck.dataset
    assert {2, 3} & set(ck.dataset["train_episode_ids"]) and {0, 1} & set(ck.dataset["train_episode_ids"]), ck.dataset
    pred = defconnet_predictions(res.checkpoint, mixed, 3)
    ds = FrameDataset(mixed, episodes=[3], image_size=32)
    import decafsim.data.dataset

    ep = decafsim.data.dataset.open(mixed).episode(3)
    want = defconnet_on_crops(ck.model, ep.images("face_crop"), ep.images("hand_crop"), np.arange(ep.frames),
                              image_size=32, hand_side="left", mirror=ds.mirror(0))
    for k in ("displacement", "face_contact", "hand_contact"):
        np.testing.assert_allclose(pred[k], want[k], rtol=1e-5, atol=1e-9, err_msg=k)
