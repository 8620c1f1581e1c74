import os

import pytest
import warp as wp

wp.config.log_level = wp.LOG_WARNING  # no init banner (Warp 1.19 has no config.quiet)
os.environ.setdefault("DECAFSIM_QUIET", "1")


@pytest.fixture(scope="session")
def device():
    """The Warp device the tests run on: cuda:0 when present, else cpu."""
    wp.init()
    return "cuda:0" if wp.is_cuda_available() else "cpu"


@pytest.fixture(scope="module")
def torch_one_thread():
    """One torch thread for a module: on this shared 2-core machine two threads ran the learning
    over-fit test ~10x slower (9 s vs 100 s). Use: ``pytestmark = pytest.mark.usefixtures("torch_one_thread")``."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory):
    """``make(episodes=3, frames=4, seed=3, resolution=64)`` -> a dataset folder that ``decafsim.data.generate``
    wrote on the CPU (32 px crops, a 2 x 2 solver, ~0.5 s per episode), once per setting for the
    session: tests only read it (copy it before damaging it)."""
    made = {}

    def make(*, episodes=3, frames=4, seed=3, resolution=64):
        key = (episodes, frames, seed, resolution)
        if key not in made:
            from decafsim.data.episode import SimConfig
            from decafsim.data.generate import generate

            out = tmp_path_factory.mktemp("dataset") / "ds"
            cfg = SimConfig(frames=frames, fps=30.0, resolution=resolution, crop_size=32, substeps=2, iterations=2)
            r = generate(out, episodes=episodes, seed=seed, config=cfg, workers=1, device="cpu", progress=False,
                         contact_sheet=False)
            assert r.written == episodes, r
            made[key] = out
        return made[key]

    return make


@pytest.fixture(scope="module")
def assets():
    """(the default head asset, the default right hand model)."""
    from decafsim.assets import default_hand, default_head

    return default_head(), default_hand("right")


@pytest.fixture(scope="module")
def episode(small_dataset):
    """(dataset folder, its one 4-frame episode at 256 px): seed 3, a cheek poke with contacts in frames 1-2, ~1 s."""
    import decafsim.data.dataset

    out = small_dataset(episodes=1, frames=4, seed=3, resolution=256)
    return out, decafsim.data.dataset.open(out).episode(0)


@pytest.fixture
def warp_arrays_made(monkeypatch):
    """A function returning how many wp.arrays were constructed since the fixture began (counts
    ``wp.array.__init__``; checked to see one allocation before it is handed over)."""
    made = []
    init = wp.array.__init__

    def counting(self, *args, **kwargs):
        made.append(1)
        init(self, *args, **kwargs)

    monkeypatch.setattr(wp.array, "__init__", counting)
    wp.zeros(1, dtype=float)
    assert len(made) == 1, "the counter should see an allocation"
    made.clear()
    return lambda: len(made)
