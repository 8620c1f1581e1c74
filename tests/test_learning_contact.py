"""DefConNet's contact task (Eq. 1): the training frames' per-vertex contact rates, the contact decoders' start at
those rates (the output biases), the default positive-class weight, and a tiny DefConNet that learns the contacts
of its training frames with the defaults, against the same training without them."""

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from decafsim.learning import FrameDataset, TrainConfig, build_network, train  # noqa: E402
from decafsim.learning import losses as L  # noqa: E402
from decafsim.learning.train import DEFAULT_CONTACT_POS_WEIGHT  # noqa: E402

pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.fixture(scope="module")
def data(small_dataset):
    """3 episodes x 4 frames, 64 px images, 32 px crops, a 2 x 2 solver."""
    return small_dataset(episodes=3, frames=4, seed=3)


def _labels(ds):
    items = [ds[i] for i in range(len(ds))]
    return (torch.stack([it["face_contact"] for it in items]).numpy(),
            torch.stack([it["hand_contact"] for it in items]).numpy())


def test_contact_rates_are_the_items_label_means(data):
    """FrameDataset.contact_rates: per vertex the mean of the items' contact labels (the flipped ones for left hands)."""
    for flip in (True, False):
        ds = FrameDataset(data, image_size=32, flip_left=flip)
        face, hand = _labels(ds)
        got_f, got_h = ds.contact_rates()
        assert got_f.shape == (ds.face_vertex_count,) and got_h.shape == (ds.hand_vertex_count,)
        err = max(np.abs(got_f - face.mean(0)).max(), np.abs(got_h - hand.mean(0)).max())
        assert err < 1e-6, f"flip_left={flip}: rates differ from the label means by {err}"
        assert face.sum() > 0 and hand.sum() > 0, "the test dataset has no contacts"


def test_contact_decoders_start_at_the_training_rates(data):
    """With contact_prior_init (the default) the untrained network's mean contact probability over the training
    frames is the labels' rate to within a factor 2 (logit(rate) biases; the random weights add noise of about one
    logit); without it every vertex starts near 1/2, 10-100x the rates."""
    ds = FrameDataset(data, image_size=32)
    face, hand = _labels(ds)
    batch = ds.batch(range(len(ds)))
    got = {}
    for init in (True, False):
        cfg = TrainConfig(decoder_hidden=32, seed=0, sequence_length=1, image_size=32, contact_prior_init=init)
        net = build_network(cfg, face_vertex_count=ds.face_vertex_count, hand_vertex_count=ds.hand_vertex_count)
        if init:
            net.init_contact_bias(*ds.contact_rates())
            want = torch.log(torch.tensor(0.2) / 0.8)
            net.init_contact_bias(np.full(ds.face_vertex_count, 0.2), np.full(ds.hand_vertex_count, 0.2))
            b = net.face_contact_decoder.net[-1].bias
            assert torch.allclose(b, want.expand_as(b)), f"bias {b[:3]} != logit(0.2) {want}"
            net.init_contact_bias(*ds.contact_rates())
        net.eval()
        with torch.no_grad():
            out = net(batch["face_image"], batch["hand_image"])
        got[init] = (float(torch.sigmoid(out["face_contact_logits"]).mean()),
                     float(torch.sigmoid(out["hand_contact_logits"]).mean()))
    rates = (float(face.mean()), float(hand.mean()))
    for side, r, (a, b) in zip(("face", "hand"), rates, zip(got[True], got[False])):
        assert r / 2 < a < 2 * r + 2e-3, f"{side}: initialised mean probability {a:.4g}, label rate {r:.4g}"
        assert b > 0.3, f"{side}: default-initialised mean probability {b:.4g}, expected ~0.5"


def test_default_pos_weight_moves_the_decision_to_the_f1_threshold():
    """Eq. 1 with pos_weight w is minimised at sigmoid(logit) = w p / (w p + 1 - p) for a vertex in contact with
    probability p: the 0.5 decision of the metrics then falls at p = 1 / (1 + w), 0.2 for the default w = 4 (the
    F1-optimal threshold of calibrated probabilities is F1 / 2, Lipton et al. 2014: 0.2 at F1 0.4)."""
    w = DEFAULT_CONTACT_POS_WEIGHT
    assert TrainConfig().contact_pos_weight == w == 4.0
    p = 1.0 / (1.0 + w)
    logit = torch.zeros(1, 1, requires_grad=True)  # sigmoid = 0.5
    # expected loss of a vertex in contact with probability p: its gradient at logit 0 is 0 (the minimum)
    loss = p * L.contact_loss(logit, torch.ones(1, 1), logit, torch.ones(1, 1), pos_weight=w) + (1 - p) * L.contact_loss(
        logit, torch.zeros(1, 1), logit, torch.zeros(1, 1), pos_weight=w)
    loss.backward()
    assert abs(float(logit.grad)) < 1e-6, f"gradient at the 0.5 decision for p = {p}: {float(logit.grad)}"
    assert TrainConfig(contact_pos_weight=None).contact_pos_weight is None  # the paper's unweighted BCE on request
    assert math.isclose(TrainConfig(contact_pos_weight=1.0).contact_pos_weight, 1.0)


def test_tiny_defconnet_learns_its_training_contacts_with_the_defaults(data):
    """train() on the 12 frames of the test dataset (32 px, decoder 64, batch 4, lr 1e-3 to keep it short: 48 steps):
    with the default positive weight and contact-rate start the training frames' contact F1 (sigmoid > 0.5) reaches
    0.77 (face) and 0.77 (hand) at epoch 16; with the paper's unweighted Eq. 1 and torch's start 0.0 and 0.13."""
    def f1(**kw):
        cfg = TrainConfig(epochs=16, batch_size=4, image_size=32, decoder_hidden=64, seed=0, sequence_length=1,
                          val_fraction=0.0, lr=1e-3, **kw)
        last = train(data, None, cfg, progress=False, plot=False).history[-1]
        assert last["metrics_on"] == "train"
        return last["face_f1"], last["hand_f1"]

    face, hand = f1()
    assert face > 0.5 and hand > 0.5, f"defaults: training contact F1 face {face:.3f}, hand {hand:.3f} after 48 steps"
    face0, hand0 = f1(contact_pos_weight=None, contact_prior_init=False)
    assert face0 < 0.25 and face0 < face - 0.3, (f"the paper's unweighted Eq. 1 from torch's start: face F1 {face0:.3f} "
                                                 f"(hand {hand0:.3f}), the defaults {face:.3f} ({hand:.3f})")
