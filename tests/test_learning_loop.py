"""decafsim.learning's training loop and its data: the episode cache bounds what it keeps (an evicted episode is read
again, not held by the reader), the memory rule counts the bytes an episode really takes, and reading the losses back
every few steps (as on a GPU) trains bitwise as reading every step and reports a non-finite loss at its own step."""

import importlib
import json
import os

import pytest

torch = pytest.importorskip("torch")

from decafsim.data.dataset import format as fmt  # noqa: E402
from decafsim.data.dataset.reader import Episode  # noqa: E402
from decafsim.learning import FrameDataset, TrainConfig, TrainingError, train  # noqa: E402
from decafsim.learning.data import episodes_in_memory  # noqa: E402

train_module = importlib.import_module("decafsim.learning.train")  # the package's `train` is the function

pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.fixture(scope="module")
def data(small_dataset):
    """3 episodes x 4 frames, 64 px images, 32 px crops, a 2 x 2 solver."""
    return small_dataset(episodes=3, frames=4, seed=3)


@pytest.fixture
def image_reads(monkeypatch):
    """The list of episode ids whose image file is read (once per stack: face and hand crops are two reads)."""
    reads, load = [], Episode._load

    def counted(self, name):
        if name == fmt.IMAGES_FILE:
            reads.append(self.id)
        return load(self, name)

    monkeypatch.setattr(Episode, "_load", counted)
    return reads


def test_an_evicted_episode_is_read_again_and_a_cached_one_is_not(data, image_reads):
    """cache_episodes=1 over two episodes: each switch decodes the other episode's crops again (two reads: face and
    hand); with room for both, each is read once. Without `Episode.forget` the reader kept every decoded stack and
    the second visit read nothing, so the cache bounded no memory."""
    for cache, expected in ((1, 6), (2, 4)):
        image_reads.clear()
        fd = FrameDataset(data, network="defconnet", cache_episodes=cache, episodes=[0, 1])
        first = [i for i, (k, _) in enumerate(fd.index) if k == 0][0]
        second = [i for i, (k, _) in enumerate(fd.index) if k == 1][0]
        for i in (first, second, first):
            fd.batch([i])
        assert len(image_reads) == expected, (f"cache {cache}: {len(image_reads)} image reads for episodes 0, 1, 0 "
                                              f"(ids {image_reads}), expected {expected}")


def test_episodes_in_memory_counts_the_bytes_an_episode_takes(data):
    """The rule's bytes per episode equal the decoded arrays' (both crops, displacement, contacts) of the longest
    episode, so the count is floor(fraction x memory / those bytes)."""
    fd = FrameDataset(data, network="defconnet", cache_episodes=8)
    arrays = fd._episode(0)
    measured = sum(arrays[k].nbytes for k in ("face_crop", "hand_crop", "displacement", "face_contact", "hand_contact"))
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    for fraction in (1e-12, 1e-6, 0.25):
        got = episodes_in_memory(fd, fraction)
        want = int(total * fraction // measured)
        assert got == want, (f"fraction {fraction}: {got} episodes, expected {want} "
                             f"({measured} B an episode of {total} B)")


def _small(**kw):
    return TrainConfig(**{"epochs": 2, "batch_size": 4, "image_size": 32, "decoder_hidden": 32, "seed": 0,
                          "sequence_length": 1, "val_fraction": 0.34, **kw})


@pytest.mark.parametrize("network", ["defconnet", "deprinet"])
def test_reading_losses_every_few_steps_trains_bitwise_the_same(data, tmp_path, monkeypatch, network):
    """LOSS_READ_EVERY of 3 on the CPU (the GPU's deferred reads): the same weights, step losses and epoch losses as
    reading every step (with the cosine schedule, a function of the step index)."""
    runs = {}
    for every in (1, 3):
        monkeypatch.setitem(train_module.LOSS_READ_EVERY, "cpu", every)
        out = tmp_path / f"{network}{every}"
        r = train(data, out, _small(network=network, lr_schedule="cosine"), progress=False, plot=False)
        with open(out / "metrics.json") as f:
            doc = json.load(f)
        runs[every] = (r.model.state_dict(), doc["step_losses"], [e["train_loss"] for e in doc["epochs"]])
    (wa, la, ea), (wb, lb, eb) = runs[1], runs[3]
    assert len(la) > 3, f"only {len(la)} steps: the reads were never deferred"
    assert la == lb, f"step losses differ: {la} against {lb}"
    assert ea == eb, f"epoch losses differ: {ea} against {eb}"
    diff = [k for k in wa if not torch.equal(wa[k], wb[k])]
    assert not diff, f"weights differ: {diff[:5]}"


def test_a_non_finite_loss_is_reported_at_its_step_when_reads_are_deferred(data, monkeypatch):
    """A diverging run names the same epoch and step whether its losses are read every step or every 3 steps."""
    messages = {}
    for every in (1, 3):
        monkeypatch.setitem(train_module.LOSS_READ_EVERY, "cpu", every)
        with pytest.raises(TrainingError, match="non-finite loss") as err:
            train(data, None, TrainConfig(network="deprinet", lr=1e30, epochs=3, batch_size=4), progress=False)
        messages[every] = str(err.value).split(" at ", 1)[1]
    assert messages[1] == messages[3], f"every step: {messages[1]!r}; every 3 steps: {messages[3]!r}"
