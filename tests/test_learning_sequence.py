"""DefConNet on T successive frames (paper Sec. 3.1-3.2): the causal frame windows of FrameDataset (indices, the
repeat at the episode start, shapes, the last frame's labels), T = 1 against the single-frame network (an oracle
built from its parts in the single-frame constructor order), T = 5 forward / backward, training, checkpoints,
evaluation and the CLI with --sequence-length, and the errors for a bad T."""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from decafsim.errors import ShapeError  # noqa: E402
from decafsim.learning import (  # noqa: E402
    DefConNet, FrameDataset, MLPDecoder, ResNet18Encoder, TrainConfig, build_network, compute_loss, evaluate,
    evaluate_checkpoint, load_checkpoint, save_checkpoint, train)
from decafsim.learning.data import window_frames  # noqa: E402

T5 = 5


pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.fixture(scope="module")
def data(small_dataset):
    """3 episodes x 6 frames, 64 px images: windows of 5 with and without repeats."""
    return small_dataset(episodes=3, frames=6, seed=5)


def _batch(ds, idx):
    return torch.utils.data.default_collate([ds[i] for i in idx])


def _small(**kw):
    return TrainConfig(**{"epochs": 1, "batch_size": 4, "image_size": 32, "decoder_hidden": 32, "seed": 0,
                          "sequence_length": 1, **kw})


# ------------------------------------------------------------------------------------------------ data
def test_window_frames_repeat_the_first_frame():
    """Slot j of the window ending at t is frame max(t - T + 1 + j, 0), oldest first, t last."""
    cases = {(0, 5): [0, 0, 0, 0, 0], (2, 5): [0, 0, 0, 1, 2], (4, 5): [0, 1, 2, 3, 4], (7, 5): [3, 4, 5, 6, 7],
             (3, 1): [3], (1, 3): [0, 0, 1]}
    for (t, T), want in cases.items():
        got = window_frames(t, T)
        assert got.dtype == np.int64 and got.tolist() == want, f"window_frames({t}, {T}) = {got.tolist()}, want {want}"


def test_sequence_items_are_windows_of_single_frame_items(data):
    """T = 5 items: [5, 3, P, P] crops whose slot j is bitwise the T = 1 item of frame max(t - 4 + j, 0) of the same
    episode; the labels, episode and frame are frame t's; T = 1 (explicit) is bitwise the default item, no window."""
    one, seq = FrameDataset(data), FrameDataset(data, sequence_length=T5)
    assert len(one) == len(seq) == 18 and np.array_equal(one.index, seq.index), (len(one), len(seq))
    assert seq.sequence_length == T5 and one.sequence_length == 1
    explicit = FrameDataset(data, sequence_length=1)
    for i in (0, 7, 17):
        a, b = one[i], explicit[i]
        assert set(a) == set(b) and "window" not in a, sorted(b)
        for k in a:
            assert a[k].shape == b[k].shape and torch.equal(a[k], b[k]), f"T = 1 item {i} {k} differs from the default"
    checked_repeat = checked_full = 0
    for i in range(len(seq)):
        k, t = (int(v) for v in seq.index[i])
        item = seq[i]
        assert set(item) == set(one[i]) | {"window"}, sorted(item)
        w = item["window"].tolist()
        want = [max(t - T5 + 1 + j, 0) for j in range(T5)]
        assert w == want, f"item {i} (episode position {k}, frame {t}): window {w}, want {want}"
        for key in ("face_image", "hand_image"):
            x = item[key]
            assert x.dtype == torch.float32 and x.shape == (T5, 3, 32, 32), f"{key} {x.dtype} {tuple(x.shape)}"
            for j, f in enumerate(w):
                ref = one[int(np.flatnonzero((one.index[:, 0] == k) & (one.index[:, 1] == f))[0])][key]
                assert torch.equal(x[j], ref), f"item {i} slot {j}: {key} is not frame {f}'s crop"
        ref = one[i]
        for key in ("displacement", "face_contact", "hand_contact", "episode", "frame"):
            assert torch.equal(item[key], ref[key]), f"item {i}: {key} is not frame {t}'s"
        checked_repeat += w[0] == w[1]
        checked_full += len(set(w)) == T5
    assert checked_repeat == 3 * 4 and checked_full == 3 * 2, (checked_repeat, checked_full)
    # the crops of one episode differ between frames, so the slot checks above can tell frames apart
    e0 = [one[i]["face_image"] for i in range(6)]
    assert min(float((e0[j] - e0[j + 1]).abs().max()) for j in range(5)) > 0, "successive face crops are identical"
    b = _batch(FrameDataset(data, sequence_length=T5, image_size=48), [0, 5, 11])
    assert b["face_image"].shape == (3, T5, 3, 48, 48) and b["hand_image"].shape == (3, T5, 3, 48, 48)
    assert b["window"].tolist()[1] == [1, 2, 3, 4, 5] and b["displacement"].shape == (3, one.face_vertex_count, 3)


# ------------------------------------------------------------------------------------------------ networks
def _old_parts(V, Vh, hidden, seed):
    """The single-frame DefConNet's modules, created in its constructor's order from ``seed``."""
    torch.manual_seed(seed)
    face, hand = ResNet18Encoder(), ResNet18Encoder()
    decs = [MLPDecoder(1024, n, hidden=hidden) for n in (3 * V, V, Vh)]
    return face, hand, decs


def test_t1_is_bitwise_the_single_frame_network():
    """DefConNet(sequence_length=1) from seed s == the single-frame network from s: the same parameter names,
    shapes, count and values, and bitwise the same outputs (train and eval mode) for [B, 3, P, P] and [B, 1, 3, P, P]."""
    V, Vh, hidden, seed = 40, 15, 48, 11
    face, hand, decs = _old_parts(V, Vh, hidden, seed)
    names = {"face_encoder": face, "hand_encoder": hand, "deformation_decoder": decs[0],
             "face_contact_decoder": decs[1], "hand_contact_decoder": decs[2]}
    oracle = {f"{m}.{k}": v for m, mod in names.items() for k, v in mod.state_dict().items()}
    g = torch.Generator().manual_seed(2)
    x, y = torch.rand(3, 3, 64, 64, generator=g), torch.rand(3, 3, 64, 64, generator=g)
    for mode in ("train", "eval"):
        torch.manual_seed(seed)
        net = DefConNet(V, Vh, hidden=hidden, sequence_length=1)
        torch.manual_seed(seed)
        net5d = DefConNet(V, Vh, hidden=hidden)
        sd = net.state_dict()
        assert list(sd) == list(oracle), f"parameter names differ: {sorted(set(sd) ^ set(oracle))[:6]}"
        bad = [k for k in sd if sd[k].shape != oracle[k].shape or not torch.equal(sd[k], oracle[k])]
        assert not bad, f"seeded T = 1 weights differ from the single-frame network's: {bad[:5]}"
        count = sum(p.numel() for p in net.parameters())
        dec = sum((1024 * hidden + hidden) + (hidden * hidden + hidden) + (hidden * n + n) for n in (3 * V, V, Vh))
        assert count == 2 * 11_176_512 + dec, f"{count} parameters, single-frame network {2 * 11_176_512 + dec}"
        parts = _old_parts(V, Vh, hidden, seed)
        for m in (net, net5d, parts[0], parts[1]):
            m.train(mode == "train")
        out, out5 = net(x, y), net5d(x[:, None], y[:, None])
        f = torch.cat([parts[0](x), parts[1](y)], dim=1)
        want = {"displacement": parts[2][0](f).view(-1, V, 3) * 1e-3, "face_contact_logits": parts[2][1](f),
                "hand_contact_logits": parts[2][2](f)}
        for k, w in want.items():
            assert torch.equal(out[k], w), f"{mode}: {k} max |diff| {float((out[k] - w).abs().max()):.3g}"
            assert torch.equal(out5[k], w), f"{mode} [B, 1, 3, P, P]: {k} max |diff| {float((out5[k] - w).abs().max()):.3g}"


def test_t5_forward_backward_and_fusion():
    """T = 5: one shared encoder pair per frame, decoders read the 5 x 1024 features oldest first; shapes, the
    parameter count, the fusion against per-frame encoding, every frame matters, gradients reach every parameter."""
    V, Vh, hidden = 30, 12, 32
    torch.manual_seed(0)
    net = DefConNet(V, Vh, hidden=hidden, sequence_length=T5)
    one = DefConNet(V, Vh, hidden=hidden)
    n5, n1 = (sum(p.numel() for p in m.parameters()) for m in (net, one))
    assert n5 - n1 == 3 * (T5 - 1) * 1024 * hidden, f"T = 5 has {n5}, T = 1 {n1} parameters"
    assert [d.net[0].in_features for d in (net.deformation_decoder, net.face_contact_decoder,
                                           net.hand_contact_decoder)] == [T5 * 1024] * 3
    g = torch.Generator().manual_seed(4)
    x, y = torch.rand(2, T5, 3, 32, 32, generator=g), torch.rand(2, T5, 3, 32, 32, generator=g)
    out = net(x, y)
    assert out["displacement"].shape == (2, V, 3) and out["face_contact_logits"].shape == (2, V)
    assert out["hand_contact_logits"].shape == (2, Vh), {k: tuple(v.shape) for k, v in out.items()}
    loss = out["displacement"].square().sum() * 1e6 + out["face_contact_logits"].sum() + out["hand_contact_logits"].sum()
    loss.backward()
    missing = [k for k, p in net.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()
               or float(p.grad.abs().max()) == 0.0]
    assert not missing, f"no / zero / non-finite gradient on {missing[:5]}"
    w = net.deformation_decoder.net[0].weight.grad  # [hidden, 5 * 1024]: every frame's block gets a gradient
    per_frame = [float(w[:, j * 1024 : (j + 1) * 1024].abs().sum()) for j in range(T5)]
    assert min(per_frame) > 0, f"first-layer gradient per frame block {per_frame}"
    net.eval()
    with torch.no_grad():
        out = net(x, y)
        f = torch.cat([torch.cat([net.face_encoder(x[:, j]), net.hand_encoder(y[:, j])], dim=1) for j in range(T5)], 1)
        want = net.deformation_decoder(f).view(-1, V, 3) * 1e-3
        err = float((out["displacement"] - want).abs().max())
        assert err < 1e-9, f"fusion differs from per-frame encoding + concatenation by {err} m"
        for j in (0, T5 - 1):
            x2 = x.clone()
            x2[:, j] = torch.rand(2, 3, 32, 32, generator=g)
            d = float((net(x2, y)["face_contact_logits"] - out["face_contact_logits"]).abs().max())
            assert d > 1e-6, f"changing frame {j}'s face crop changed the logits by {d}"
        d = float((net(x.flip(1), y.flip(1))["face_contact_logits"] - out["face_contact_logits"]).abs().max())
        assert d > 1e-6, f"reversing the frames changed the logits by {d}: the order is ignored"


def test_bad_sequence_lengths_and_shapes(data):
    """T not an integer >= 1, T > 1 for DePriNet -> ValueError; images that are not [B, T, 3, H, W] -> ShapeError."""
    for bad in (0, -1, 2.5, True, "5", float("nan")):
        with pytest.raises(ValueError, match="sequence_length .* must be an integer >= 1"):
            DefConNet(4, 3, hidden=8, sequence_length=bad)
        with pytest.raises(ValueError, match="TrainConfig: sequence_length"):
            TrainConfig(sequence_length=bad)
    with pytest.raises(ValueError, match="FrameDataset: sequence_length 0"):
        FrameDataset(data, sequence_length=0)
    with pytest.raises(ValueError, match="sequence_length 5 is for DefConNet"):
        FrameDataset(data, network="deprinet", sequence_length=5)
    with pytest.raises(ValueError, match="sequence_length 5 is for DefConNet"):
        TrainConfig(network="deprinet", sequence_length=5)
    assert TrainConfig(sequence_length=np.int64(3)).sequence_length == 3 and DefConNet(4, 3, hidden=8,
                                                                                       sequence_length=5.0).sequence_length == 5
    net = DefConNet(4, 3, hidden=8, sequence_length=T5).eval()
    img = torch.rand(2, 3, 32, 32)
    with pytest.raises(ShapeError, match=r"face_image has shape \[2, 3, 32, 32\], expected \[B, 5, 3, H, W\]"):
        net(img, img)
    with pytest.raises(ShapeError, match=r"hand_image has shape \[2, 4, 3, 32, 32\]"):
        net(torch.rand(2, T5, 3, 32, 32), torch.rand(2, 4, 3, 32, 32))
    with pytest.raises(ShapeError, match="face_image batch 2 != hand_image batch 1"):
        net(torch.rand(2, T5, 3, 32, 32), torch.rand(1, T5, 3, 32, 32))
    with pytest.raises(ShapeError, match=r"expected \[B, 1, 3, H, W\] or \[B, 3, H, W\]"):
        DefConNet(4, 3, hidden=8)(torch.rand(2, 2, 3, 32, 32), torch.rand(2, 2, 3, 32, 32))


def test_defconnet_defaults_to_the_papers_window_and_deprinet_to_one_frame():
    from decafsim.cli import build_parser

    assert TrainConfig().sequence_length == 5 and TrainConfig(network="deprinet").sequence_length == 1
    args = build_parser().parse_args(["train", "defconnet", "--data", "D", "--out", "O"])
    assert args.sequence_length is None  # TrainConfig decides: 5 for DefConNet, 1 for DePriNet
    assert TrainConfig(network=args.network, sequence_length=args.sequence_length).sequence_length == 5


# ------------------------------------------------------------------------------------------------ training
def test_t5_overfits_one_batch(data):
    """Adam (lr 1e-3) on one fixed batch of 4 windows of 5 frames: the DefConNet loss drops by a clear factor."""
    ds = FrameDataset(data, sequence_length=T5)
    frames = [i for i in range(len(ds)) if float(ds[i]["face_contact"].sum()) > 0][:2] + [0, 17]
    cfg = TrainConfig(decoder_hidden=64, seed=0, sequence_length=T5)
    net = build_network(cfg, face_vertex_count=ds.face_vertex_count, hand_vertex_count=ds.hand_vertex_count)
    assert net.sequence_length == T5
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    batch, losses = _batch(ds, frames), []
    for _ in range(20):
        loss, _, _ = compute_loss(net, batch, cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] / 3, f"T = 5 DefConNet loss {losses[0]:.4g} -> {losses[-1]:.4g} in 20 steps"


def test_t5_checkpoint_round_trip_evaluation_and_cli(data, tmp_path, capsys):
    """train(sequence_length=5) stores T in the network arguments, the config and the dataset record; the loaded
    model is T = 5 with bitwise the trained outputs; evaluate_checkpoint reads T (totals == train.evaluate on 5-frame
    windows); `decafsim train --sequence-length 5` / `decafsim evaluate` pass it through; a checkpoint without T
    (written before T existed) loads as T = 1."""
    from decafsim import cli

    res = train(data, tmp_path / "run", _small(sequence_length=T5), progress=False, plot=False)
    blob = torch.load(res.checkpoint, weights_only=True)
    got = (blob["network_args"]["sequence_length"], blob["config"]["sequence_length"], blob["dataset"]["sequence_length"])
    assert got == (T5, T5, T5), f"stored sequence lengths {got}"
    ck = load_checkpoint(res.checkpoint, dataset=data)
    assert ck.model.sequence_length == T5 and ck.config == _small(sequence_length=T5)
    ds = FrameDataset(data, image_size=32, sequence_length=T5)
    b = _batch(ds, [0, 3, 8, 17])
    with torch.no_grad():
        want, have = res.model(b["face_image"], b["hand_image"]), ck.model(b["face_image"], b["hand_image"])
    for k in want:
        assert torch.equal(want[k], have[k]), f"{k}: max |diff| {float((want[k] - have[k]).abs().max())}"
    ev = evaluate_checkpoint(res.checkpoint, data, batch=3)
    assert ev["sequence_length"] == T5 and ev["frames"] == 6 * len(ev["episode_ids"]), (ev["sequence_length"], ev["frames"])
    import decafsim.data.dataset

    ids = decafsim.data.dataset.open(data).episode_ids
    val = FrameDataset(data, episodes=[ids.index(e) for e in ev["episode_ids"]], image_size=32, sequence_length=T5)
    oracle = evaluate(ck.model, val, _small(sequence_length=T5, batch_size=3))
    for k, w in oracle.items():
        g = ev["metrics"][k]
        assert (g is None and w is None) or abs(g - w) <= 1e-5 * max(1.0, abs(w)), f"{k}: {g} vs train.evaluate {w}"

    out = tmp_path / "cli"
    rc = cli.main(["train", "defconnet", "--data", str(data), "--out", str(out), "--epochs", "1", "--batch", "4",
                   "--image-size", "32", "--hidden", "16", "--sequence-length", "5", "--threads", "1", "--quiet",
                   "--no-plot"])
    assert rc == 0, capsys.readouterr()
    assert load_checkpoint(out / "best.pt").model.sequence_length == T5
    assert json.loads((out / "metrics.json").read_text())["config"]["sequence_length"] == T5
    rc = cli.main(["evaluate", str(out / "best.pt"), "--data", str(data), "--out", str(tmp_path / "eval"), "--batch", "4",
                   "--threads", "1"])
    printed = capsys.readouterr().out
    assert rc == 0 and "windows of 5 frames" in printed, printed
    doc = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert doc["sequence_length"] == T5 and doc["outputs"]["png"].endswith("deformation.png"), doc["outputs"]
    assert (tmp_path / "eval" / "deformation.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for args in (["defconnet", "--sequence-length", "0"], ["deprinet", "--sequence-length", "5"]):
        rc = cli.main(["train", *args, "--data", str(data), "--out", str(tmp_path / "x"), "--quiet"])
        err = capsys.readouterr().err
        assert rc == 2 and "sequence_length" in err, (args, rc, err)

    V, Vh = ds.face_vertex_count, ds.hand_vertex_count
    cfg = _small(decoder_hidden=8)
    torch.manual_seed(1)
    save_checkpoint(tmp_path / "t1.pt", DefConNet(V, Vh, hidden=8), cfg,
                    {"face_vertex_count": V, "hand_vertex_count": Vh, "image_size": 32}, epoch=0, metrics={})
    old = torch.load(tmp_path / "t1.pt", weights_only=True)
    assert old["network_args"].pop("sequence_length") == 1 and old["config"].pop("sequence_length") == 1
    torch.save(old, tmp_path / "old.pt")
    a, o = load_checkpoint(tmp_path / "t1.pt"), load_checkpoint(tmp_path / "old.pt")
    assert o.model.sequence_length == 1 and o.config.sequence_length == 1
    one = _batch(FrameDataset(data, image_size=32), [0, 1])
    with torch.no_grad():
        pa, po = a.model(one["face_image"], one["hand_image"]), o.model(one["face_image"], one["hand_image"])
    assert all(torch.equal(pa[k], po[k]) for k in pa), "the checkpoint without sequence_length loads other weights"
