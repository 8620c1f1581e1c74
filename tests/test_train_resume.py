"""train(resume=True) continues after the last finished epoch and gives the uninterrupted run's network, bitwise."""

import os

import pytest
import torch

from decafsim.learning.train import RESUME_FILE, TrainConfig, train


class Interrupt(Exception):
    pass


def _stop_at(epoch):
    def log(line):
        if f"epoch={epoch} " in line + " ":
            raise Interrupt(line)
    return log


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    from decafsim.data.episode import SimConfig
    from decafsim.data.generate import generate

    out = tmp_path_factory.mktemp("resume") / "ds"
    generate(out, episodes=3, seed=4, config=SimConfig(frames=3, resolution=32, crop_size=16, substeps=1, iterations=1),
             progress=False, contact_sheet=False)
    return out


@pytest.mark.parametrize("network", ["deprinet", "defconnet"])
def test_resumed_training_equals_uninterrupted(data, tmp_path, network):
    kw = dict(image_size=32, decoder_hidden=16, sequence_length=2) if network == "defconnet" else dict(cvae_hidden=16)
    cfg = TrainConfig(network=network, epochs=3, batch_size=2, lr=1e-3, val_fraction=0.34, **kw)
    whole = train(data, tmp_path / "whole", cfg, progress=False, plot=False)
    with pytest.raises(Interrupt):
        train(data, tmp_path / "cut", cfg, progress=False, plot=False, log=_stop_at(2))
    state = torch.load(os.path.join(tmp_path / "cut", RESUME_FILE), map_location="cpu", weights_only=False)
    assert state["epoch"] == 1, f"the resume file holds epoch {state['epoch']}, the interruption came in epoch 2"
    logged = []
    resumed = train(data, tmp_path / "cut", cfg, progress=False, plot=False, resume=True, log=logged.append)
    assert [line.split()[0] for line in logged] == ["epoch=2", "epoch=3"], f"the resumed call trained {logged}"
    assert [h["epoch"] for h in resumed.history] == [1, 2, 3]
    assert resumed.step_losses == whole.step_losses, "the resumed run's step losses differ from the uninterrupted run's"
    a, b = whole.model.state_dict(), resumed.model.state_dict()
    worst = max(float((a[k].double() - b[k].double()).abs().max()) for k in a)
    assert worst == 0.0, f"resumed network differs from the uninterrupted one by {worst}"


def test_resume_with_other_settings_starts_over(data, tmp_path):
    cfg = TrainConfig(network="deprinet", epochs=2, batch_size=2, lr=1e-3, val_fraction=0.34, cvae_hidden=16)
    train(data, tmp_path / "run", cfg, progress=False, plot=False)
    other = TrainConfig(network="deprinet", epochs=2, batch_size=2, lr=5e-4, val_fraction=0.34, cvae_hidden=16)
    fresh = train(data, tmp_path / "fresh", other, progress=False, plot=False)
    logged = []
    again = train(data, tmp_path / "run", other, progress=False, plot=False, resume=True, log=logged.append)
    assert len(logged) == 2 and again.step_losses == fresh.step_losses, f"a resume file of other settings was used: {logged}"


def test_deprinet_runs_the_detector_model_once_per_episode(data, monkeypatch):
    """DePriNet keeps every episode's Theta (~35 kB each) whatever ``cache_episodes`` says: over 4 epochs the detector
    model runs once per episode (the sampler's blocks of 1 episode would otherwise evict each one every epoch)."""
    from decafsim.learning.detector import DetectorModel

    calls = []
    real = DetectorModel.detect
    monkeypatch.setattr(DetectorModel, "detect", lambda self, *a, **k: calls.append(k.get("key")) or real(self, *a, **k))
    cfg = TrainConfig(network="deprinet", epochs=4, batch_size=2, lr=1e-3, val_fraction=0.34, cvae_hidden=16,
                      cache_episodes=1)
    train(data, None, cfg, progress=False, plot=False)
    assert sorted(calls) == [(0,), (1,), (2,)], calls
