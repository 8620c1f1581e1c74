"""decafsim.learning: losses (Eq. 1-3, 12-14) against closed forms, ResNet-18 against torchvision's parameter
count, the torch datasets against the reader's arrays, training (over-fit, determinism, checkpoints), the CLI."""

import json
import math
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from decafsim.errors import DatasetError  # noqa: E402
from decafsim.learning import (  # noqa: E402
    CONDITION_DIM, CheckpointError, DefConNet, DePriNet, FrameDataset, ResNet18Encoder, TrainConfig, TrainingError,
    build_network, canonical_hand_joints, compute_loss, contact_loss, cvae_loss, deformation_loss, kl_standard_normal,
    load_checkpoint, manifest_digest, sample_weights, save_checkpoint, split_episodes, train)

LN2 = math.log(2.0)


pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.fixture(scope="module")
def data(small_dataset):
    """3 episodes x 4 frames, 64 px images, 32 px crops, a 2 x 2 solver."""
    return small_dataset(episodes=3, frames=4, seed=3)


# ------------------------------------------------------------------------------------------------ losses
def test_contact_loss_eq1_closed_form():
    """Eq. 1: BCE means per surface, summed; sigmoid(0) = 1/2, sigmoid(ln 3) = 3/4."""
    face_logits = torch.tensor([[0.0, math.log(3.0)]])
    face_labels = torch.tensor([[1.0, 0.0]])
    hand_logits, hand_labels = torch.tensor([[-math.log(3.0)]]), torch.tensor([[1.0]])
    got = float(contact_loss(face_logits, face_labels, hand_logits, hand_labels))
    want = (LN2 + 2 * LN2) / 2 + 2 * LN2  # face: (ln 2 + ln 4) / 2; hand: ln 4
    assert abs(got - want) < 1e-6, f"L_labels {got}, closed form {want}"
    got2 = float(contact_loss(face_logits, face_labels, hand_logits, hand_labels, pos_weight=2.0))
    want2 = (2 * LN2 + 2 * LN2) / 2 + 4 * LN2
    assert abs(got2 - want2) < 1e-6, f"pos_weight 2: {got2}, closed form {want2}"


def test_deformation_loss_eq2_eq3_closed_form():
    """Eq. 2-3 on three vertices: one at rest (w 0.3), two moved (w 1), one prediction beyond psi = 0.1 m (b 1)."""
    target = torch.tensor([[[0.0, 0.0, 0.0], [0.003, 0.0, 0.0], [0.0, 0.004, 0.0]]])
    pred = torch.tensor([[[0.001, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.15, 0.0]]], requires_grad=True)
    want_m = (0.3 * 1e-6 + 9e-6 + 0.146 ** 2 + 0.15) / 3
    got_m = deformation_loss(pred, target)  # noqa: the graph is kept for the gradient check below
    assert abs(got_m.item() - want_m) < 1e-7, f"L_def [m] {got_m.item()}, closed form {want_m}"
    want_mm = (0.3 * 1.0 + 9.0 + 146.0 ** 2 + 150.0) / 3
    got_mm = deformation_loss(pred, target, length_unit=1e-3).item()
    assert abs(got_mm - want_mm) < 1e-2, f"L_def [mm] {got_mm}, closed form {want_mm}"
    got_m.backward()  # d/dp_2y = (2 (0.15 - 0.004) + 1) / 3: the b_def term is differentiated through |p|
    g = float(pred.grad[0, 2, 1])
    assert abs(g - (2 * 0.146 + 1.0) / 3) < 1e-6, f"gradient {g}"
    # a target below the rest tolerance (1e-6 m) is "= 0": weight 0.3
    tiny = torch.tensor([[[5e-7, 0.0, 0.0]]])
    got_t = float(deformation_loss(torch.tensor([[[0.001, 0.0, 0.0]]]), tiny))
    assert abs(got_t - 0.3 * (0.001 - 5e-7) ** 2) < 1e-12, f"rest-tolerance weight: {got_t}"


def test_kl_of_a_known_gaussian_and_cvae_loss():
    """KL(N(mu, diag(s^2)) || N(0, I)) = 0.5 sum(mu^2 + s^2 - ln s^2 - 1), against the closed form and torch.distributions."""
    mu, logvar = torch.tensor([[1.0, -2.0]]), torch.tensor([[math.log(4.0), 0.0]])
    got = float(kl_standard_normal(mu, logvar)[0])
    want = 0.5 * ((1 + 4 - math.log(4) - 1) + (4 + 1 - 0 - 1))  # = 4 - ln 2
    assert abs(got - want) < 1e-6 and abs(want - (4 - LN2)) < 1e-12, f"KL {got}, closed form {want}"
    d = torch.distributions
    oracle = float(d.kl_divergence(d.Normal(mu, (0.5 * logvar).exp()), d.Normal(0.0, 1.0)).sum())
    assert abs(got - oracle) < 1e-6, f"KL {got}, torch.distributions {oracle}"
    assert float(kl_standard_normal(torch.zeros(1, 50), torch.zeros(1, 50))[0]) == 0.0
    # Eq. 12: squared error summed over the joints (in cm), mean over the batch, + KL
    pred, target = torch.zeros(2, 21, 3), torch.zeros(2, 21, 3)
    target[0, 3, 1], target[1, 0, 0] = 0.02, 0.01  # 2 cm and 1 cm
    total, recon, kl = cvae_loss(pred, target, mu.expand(2, 2), logvar.expand(2, 2), length_unit=0.01)
    assert abs(float(recon) - (4.0 + 1.0) / 2) < 1e-5 and abs(float(total) - (2.5 + want)) < 1e-5, (
        f"recon {float(recon)} (want 2.5 cm^2), total {float(total)} (want {2.5 + want})")


def test_sample_weights_eq14():
    """Eq. 14: w = 1 - (eta - min) / (max - min) with eta = |Z|_1."""
    z = torch.tensor([[[0.0, 0.0], [0.5, -0.5], [-2.0, 1.0]]])  # eta = 0, 1, 3
    w = sample_weights(z)
    assert torch.allclose(w, torch.tensor([[1.0, 2.0 / 3.0, 0.0]])), w
    assert torch.equal(sample_weights(torch.ones(1, 4, 3)), torch.ones(1, 4))


# ------------------------------------------------------------------------------------------------ networks
def test_resnet18_matches_torchvision_parameter_count_and_shapes():
    """torchvision's resnet18 has 11,689,512 parameters, 513,000 of them in fc (512 x 1000 + 1000)."""
    enc = ResNet18Encoder()
    count = sum(p.numel() for p in enc.parameters())
    assert count == 11_689_512 - 513_000 == 11_176_512, f"ResNet-18 without fc: {count} parameters"
    V, Vh = 10, 7
    net = DefConNet(V, Vh, hidden=32).eval()
    with torch.no_grad():
        out = net(torch.rand(2, 3, 64, 64), torch.rand(2, 3, 64, 64))
    assert out["displacement"].shape == (2, V, 3) and out["face_contact_logits"].shape == (2, V)
    assert out["hand_contact_logits"].shape == (2, Vh), {k: v.shape for k, v in out.items()}
    dec = net.deformation_decoder.net
    assert [m.out_features for m in dec if isinstance(m, torch.nn.Linear)] == [32, 32, 3 * V]
    assert dec[0].in_features == 1024, "the decoders read the concatenated 2 x 512 features"


def test_deprinet_shapes_and_sampling():
    """CVAE: 3 linear layers each side, hidden 128, latent 50; sample() uses running statistics and restores the mode."""
    net = DePriNet()
    assert net.condition_dim == CONDITION_DIM == 273 and net.latent == 50
    lin = [m for m in net.encoder if isinstance(m, torch.nn.Linear)]
    assert [m.out_features for m in lin] == [128, 128, 100] and lin[0].in_features == 63 + 273
    out = net(torch.rand(4, 21, 3) * 0.1, torch.rand(4, 273))
    assert out["joints"].shape == (4, 21, 3) and out["mu"].shape == (4, 50) and out["z"].shape == (4, 50)
    J, z = net.sample(torch.rand(3, 273), 6, generator=torch.Generator().manual_seed(5))
    assert J.shape == (3, 6, 21, 3) and z.shape == (3, 6, 50) and net.training, "sample() changed the mode"
    cond = torch.rand(3, 273)
    a, _ = net.sample(cond, 2, generator=torch.Generator().manual_seed(1))
    b, _ = net.sample(cond, 2, generator=torch.Generator().manual_seed(1))
    assert torch.equal(a, b), "the same generator seed gave other samples"


def test_deprinet_checkpoint_keeps_its_joint_unit(tmp_path):
    """A DePriNet saved with another joint unit (1 cm, the unit before 10 cm was chosen) loads with its own unit and
    weights: the same outputs bitwise, while a network of the default unit on the same weights gives others."""
    cfg = TrainConfig(network="deprinet", joint_unit=0.01, seed=0)
    assert TrainConfig(network="deprinet").joint_unit != cfg.joint_unit
    torch.manual_seed(0)
    net = build_network(cfg, face_vertex_count=0, hand_vertex_count=0).eval()
    save_checkpoint(tmp_path / "cm.pt", net, cfg, {"face_vertex_count": 0, "hand_vertex_count": 0}, epoch=1, metrics={})
    ck = load_checkpoint(tmp_path / "cm.pt")
    assert ck.model.joint_unit == 0.01 and ck.config.joint_unit == 0.01, (ck.model.joint_unit, ck.config)
    cond = torch.rand(4, CONDITION_DIM, generator=torch.Generator().manual_seed(2))
    z = torch.randn(4, 50, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        want, got = net.decode(z, cond), ck.model.eval().decode(z, cond)
        other = DePriNet()
        other.load_state_dict(net.state_dict())
        moved = other.eval().decode(z, cond)
    assert torch.equal(want, got), f"max |diff| {float((want - got).abs().max()):.3g} m"
    assert not torch.allclose(moved, want), "the unit should scale the decoder's output"


# ------------------------------------------------------------------------------------------------ data
def test_defconnet_items_match_the_reader(data):
    """Items have the documented shapes and dtypes and equal the reader's arrays."""
    import decafsim.data.dataset

    ds = FrameDataset(data)
    ep = decafsim.data.dataset.open(data).episode(1)
    assert len(ds) == 12 and (ds.face_vertex_count, ds.hand_vertex_count, ds.crop_size) == (
        ep.labels["head_contact"].shape[1], ep.labels["hand_contact"].shape[1], 32)
    item = ds[4 + 2]  # episode 1, frame 2
    assert int(item["episode"]) == ep.id and int(item["frame"]) == 2
    for key, kind in (("face_image", "face_crop"), ("hand_image", "hand_crop")):
        x = item[key]
        assert x.dtype == torch.float32 and x.shape == (3, 32, 32)
        want = ep.images(kind)[2].astype(np.float32) / np.float32(255.0)
        assert np.array_equal(x.permute(1, 2, 0).numpy(), want), f"{key} differs from {kind} / 255"
    assert item["displacement"].dtype == torch.float32 and item["displacement"].shape == (ds.face_vertex_count, 3)
    assert np.array_equal(item["displacement"].numpy(), ep.labels["head_displacement"][2])
    assert np.array_equal(item["face_contact"].numpy(), ep.labels["head_contact"][2].astype(np.float32))
    assert np.array_equal(item["hand_contact"].numpy(), ep.labels["hand_contact"][2].astype(np.float32))
    big = FrameDataset(data, image_size=48)[6]["face_image"]
    assert big.shape == (3, 48, 48) and 0.0 <= float(big.min()) and float(big.max()) <= 1.0


def test_deprinet_items_canonical_frame_and_condition(data):
    """J* = R^T (J - c) is head-fixed (the canonical rest head it implies is the same in every frame) and maps back
    to the world joints; Theta holds face-root relative keypoints / (W, H), visibility and the 6D camera rotation."""
    import decafsim.data.dataset
    from decafsim.assets.head_model import axis_angle_to_matrix

    ep = decafsim.data.dataset.open(data).episode(2)
    L = ep.labels
    rot = L["head_param_rotation"]
    R = axis_angle_to_matrix(rot)
    c = L["head_rest"].astype(np.float64).mean(axis=1)
    canon_rest = np.einsum("tji,tvj->tvi", R, L["head_rest"] - c[:, None])
    spread = np.abs(canon_rest - canon_rest[0]).max()
    assert spread < 2e-6, f"R^T (head_rest - c) varies over frames by {spread} m: not a head-fixed frame"
    assert np.abs(rot - rot[0]).max() > 1e-3, "the head does not turn in this episode: the check above is void"
    J = canonical_hand_joints(L["hand_joints3d"], L["head_rest"], rot)
    back = np.einsum("tij,tkj->tki", R, J) + c[:, None]
    assert np.abs(back - L["hand_joints3d"]).max() < 1e-6
    ds = FrameDataset(data, network="deprinet", episodes=[2])
    item = ds[1]
    assert item["condition"].shape == (273,) and item["hand_joints"].shape == (21, 3)
    assert item["condition"].dtype == torch.float32 and np.array_equal(item["hand_joints"].numpy(), J[1])
    W, H = ep.meta["image_size"]
    theta = item["condition"].numpy().astype(np.float64)
    fk, hk = L["face_keypoints2d"][1].astype(np.float64), L["hand_keypoints2d"][1].astype(np.float64)
    face, hand = theta[:204].reshape(68, 3), theta[204:267].reshape(21, 3)
    np.testing.assert_allclose(face[:, :2], (fk - fk[30]) / [W, H], atol=1e-6)
    np.testing.assert_allclose(hand[:, :2], (hk - fk[30]) / [W, H], atol=1e-6)
    assert np.array_equal(face[:, 2], L["face_keypoints_visible"][1].astype(float))
    assert np.array_equal(hand[:, 2], L["hand_keypoints_visible"][1].astype(float))
    Rc = L["camera_world_to_camera"][1][:3, :3] @ R[1]
    np.testing.assert_allclose(theta[267:], np.concatenate([Rc[:, 0], Rc[:, 1]]), atol=1e-6)


def test_split_by_episode():
    tr, va = split_episodes(10, val_fraction=0.2, seed=1)
    assert len(va) == 2 and sorted(tr + va) == list(range(10)) and not set(tr) & set(va), (tr, va)
    assert split_episodes(10, val_fraction=0.2, seed=1) == (tr, va)
    assert split_episodes(1, val_fraction=0.5) == ([0], []) and split_episodes(2, val_fraction=0.1)[1] != []


def test_dataset_errors(data, tmp_path):
    """Missing dataset, no episodes, mixed topologies, no head rotation -> DatasetError."""
    with pytest.raises(DatasetError, match="no manifest"):
        FrameDataset(tmp_path / "nothing")
    with pytest.raises(DatasetError, match="no episodes"):
        FrameDataset(data, episodes=[])
    with pytest.raises(DatasetError, match="out of range"):
        FrameDataset(data, episodes=[7])
    bad = tmp_path / "bad"
    shutil.copytree(data, bad)
    ep1 = bad / "episodes" / "ep_000001" / "labels.npz"
    with np.load(ep1) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["head_displacement"] = arrays["head_displacement"][:, :-1]
    del arrays["head_param_rotation"]
    np.savez(ep1, **arrays)
    ds = FrameDataset(bad)
    with pytest.raises(DatasetError, match="one topology"):
        ds[5]
    with pytest.raises(DatasetError, match="head_param_rotation"):
        FrameDataset(bad, network="deprinet", episodes=[1])


# ------------------------------------------------------------------------------------------------ training
def _batch(ds, idx):
    return torch.utils.data.default_collate([ds[i] for i in idx])


def test_overfits_one_batch(data):
    """Adam on one fixed batch (lr 1e-3 to keep the test short; training uses the paper's 3e-4): both losses drop
    by a clear factor."""
    ds = FrameDataset(data, image_size=32)
    frames = [i for i in range(len(ds)) if float(ds[i]["face_contact"].sum()) > 0][:2] + [0, 11]
    cfg = TrainConfig(decoder_hidden=64, seed=0, sequence_length=1)
    net = build_network(cfg, face_vertex_count=ds.face_vertex_count, hand_vertex_count=ds.hand_vertex_count)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    batch, losses = _batch(ds, frames), []
    for _ in range(25):
        loss, _, _ = compute_loss(net, batch, cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] / 5, f"DefConNet loss {losses[0]:.4g} -> {losses[-1]:.4g} in 25 steps"
    dp = FrameDataset(data, network="deprinet")
    cfg = TrainConfig(network="deprinet", seed=0)
    net = build_network(cfg, face_vertex_count=0, hand_vertex_count=0)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    batch, gen, losses = _batch(dp, range(8)), torch.Generator().manual_seed(0), []
    for _ in range(150):
        loss, _, _ = compute_loss(net, batch, cfg, generator=gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.mean(losses[-10:]) < losses[0] / 5, f"DePriNet loss {losses[0]:.4g} -> {np.mean(losses[-10:]):.4g}"


def _small(**kw):
    return TrainConfig(**{"epochs": 1, "batch_size": 4, "image_size": 32, "decoder_hidden": 32, "seed": 0,
                          "sequence_length": 1, **kw})


def test_training_is_deterministic_and_seeded(data):
    """Same seed -> bitwise the same weights; another seed -> other weights."""
    a = train(data, None, _small(), progress=False).model.state_dict()
    b = train(data, None, _small(), progress=False).model.state_dict()
    c = train(data, None, _small(seed=1), progress=False).model.state_dict()
    diff = [k for k in a if not torch.equal(a[k], b[k])]
    assert not diff, f"same seed, different tensors: {diff[:5]}"
    assert any(not torch.equal(a[k], c[k]) for k in a if a[k].is_floating_point()), "seed 1 gave seed 0's weights"


def test_checkpoint_round_trip_and_errors(data, tmp_path):
    out = tmp_path / "run"
    res = train(data, out, _small(epochs=2), progress=False, plot=False)
    assert len(res.history) == 2 and res.history[0]["metrics_on"] == "validation"
    for key in ("defe_mm", "face_f1", "face_iou", "hand_f1", "hand_iou", "val_loss"):
        assert res.history[-1][key] is not None and np.isfinite(res.history[-1][key]), (key, res.history[-1])
    ck = load_checkpoint(res.checkpoint, dataset=data)
    assert ck.network == "defconnet" and ck.epoch == 2 and ck.config == _small(epochs=2)
    assert ck.dataset["manifest_sha256"] == manifest_digest(data) and len(ck.dataset["val_episode_ids"]) == 1
    ds = FrameDataset(data, image_size=32)
    batch = _batch(ds, range(4))
    with torch.no_grad():
        want, got = res.model(batch["face_image"], batch["hand_image"]), ck.model(batch["face_image"], batch["hand_image"])
    for k in want:
        assert torch.equal(want[k], got[k]), f"{k}: max |diff| {float((want[k] - got[k]).abs().max())}"
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="unreadable"):
        load_checkpoint(tmp_path / "junk.pt")
    torch.save({"weights": torch.zeros(2)}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not a decafsim checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")
    blob = torch.load(res.checkpoint, weights_only=True)
    blob["version"] = 99
    torch.save(blob, tmp_path / "v99.pt")
    with pytest.raises(CheckpointError, match="version 99"):
        load_checkpoint(tmp_path / "v99.pt")
    V, Vh = ds.face_vertex_count, ds.hand_vertex_count
    cfg = _small(decoder_hidden=8)
    save_checkpoint(tmp_path / "other.pt", DefConNet(V + 1, Vh, hidden=8), cfg,
                    {"face_vertex_count": V + 1, "hand_vertex_count": Vh}, epoch=0, metrics={})
    assert load_checkpoint(tmp_path / "other.pt").model.face_vertex_count == V + 1
    with pytest.raises(CheckpointError, match="topology"):
        load_checkpoint(tmp_path / "other.pt", dataset=ds)


def test_training_errors(data, tmp_path):
    """Too few frames -> DatasetError; a diverging run -> TrainingError; bad settings -> ValueError."""
    from decafsim.data.episode import SimConfig
    from decafsim.data.generate import generate

    one = tmp_path / "one"
    generate(one, episodes=1, seed=0, config=SimConfig(frames=1, resolution=32, crop_size=32, substeps=1, iterations=1),
             device="cpu", progress=False, contact_sheet=False)
    with pytest.raises(DatasetError, match="training frames"):
        train(one, None, _small(), progress=False)
    with pytest.raises(TrainingError, match="non-finite loss"):
        train(data, None, TrainConfig(network="deprinet", lr=1e30, epochs=3, batch_size=4), progress=False)
    with pytest.raises(ValueError, match="batch_size"):
        TrainConfig(batch_size=1)
    with pytest.raises(ValueError, match="val_fraction"):
        TrainConfig(val_fraction=1.0)


def test_training_device_cpu_is_the_default_and_bad_devices_are_refused(data, tmp_path):
    """device="cpu" trains bitwise the default run, metrics.json names the device, checkpoints hold CPU tensors;
    an unknown device, a non-cpu/cuda one and CUDA where torch sees no GPU are one-line TrainingErrors."""
    from decafsim.learning.train import training_device

    a = train(data, None, _small(), progress=False).model.state_dict()
    res = train(data, tmp_path / "cpu", _small(), progress=False, plot=False, device="cpu")
    b = res.model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a), [k for k in a if not torch.equal(a[k], b[k])][:5]
    assert json.loads((tmp_path / "cpu" / "metrics.json").read_text())["device"] == "cpu"
    blob = torch.load(res.checkpoint, weights_only=True)
    assert {v.device.type for v in blob["state_dict"].values()} == {"cpu"}
    bad = [("tpu:3", "not a torch device|cpu or cuda"), ("meta", "cpu or cuda"), ("banana", "not a torch device")]
    if not torch.cuda.is_available():
        bad.append(("cuda", "sees no CUDA GPU"))
    for device, match in bad:
        with pytest.raises(TrainingError, match=match) as info:
            training_device(device)
        assert "\n" not in str(info.value), str(info.value)


# ------------------------------------------------------------------------------------------------ CLI
def test_cli_train_writes_its_files(data, tmp_path, capsys):
    from decafsim import cli

    for network, extra in (("defconnet", ["--image-size", "32", "--hidden", "32", "--contact-pos-weight", "20"]),
                           ("deprinet", [])):
        out = tmp_path / network
        rc = cli.main(["train", network, "--data", str(data), "--out", str(out), "--epochs", "2", "--batch", "4",
                       "--seed", "3", "--threads", "1", "--quiet", *extra])
        assert rc == 0, capsys.readouterr()
        for name in ("checkpoint.pt", "best.pt", "metrics.json", "loss_curve.png"):
            assert (out / name).is_file(), f"{network}: {name} missing in {sorted(os.listdir(out))}"
        doc = json.loads((out / "metrics.json").read_text())
        assert doc["network"] == network and len(doc["epochs"]) == 2 and doc["config"]["seed"] == 3
        assert doc["config"]["contact_pos_weight"] == (20.0 if network == "defconnet" else None), doc["config"]
        assert doc["dataset"]["manifest_sha256"] == manifest_digest(data)
        assert (out / "loss_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert load_checkpoint(out / "checkpoint.pt").network == network
    rc = cli.main(["train", "deprinet", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "x"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 1 and "no manifest" in err, err
    rc = cli.main(["train", "defconnet", "--data", str(data), "--out", str(tmp_path / "w"), "--contact-pos-weight", "0",
                   "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "contact_pos_weight 0.0 must be finite and > 0" in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "w").exists(), "a refused run left its output folder"
    if not torch.cuda.is_available():
        rc = cli.main(["train", "deprinet", "--data", str(data), "--out", str(tmp_path / "y"), "--device", "cuda",
                       "--quiet"])
        err = capsys.readouterr().err
        assert rc == 1 and "cuda" in err and "not available" in err and len(err.strip().splitlines()) == 1, err
        assert not (tmp_path / "y").exists(), "a refused run left its output folder"


def test_train_command_does_not_import_torch():
    code = ("import sys, decafsim, decafsim.cli, decafsim.commands.train; decafsim.cli.build_parser(); "
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "False", out
