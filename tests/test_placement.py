"""decafsim.data.placement: workers and MPS daemons over the GPUs of a host, Ray task resources; the
multi-GPU driver path of generate run on the CPU (fake GPU list, stand-in MPS control program)."""

import multiprocessing as mp
import os
import stat
from dataclasses import replace

import pytest

from decafsim.data import _cuda_mps, _cuda_sync, placement
from decafsim.data import generate as gen
from decafsim.data.episode import SimConfig
from decafsim.errors import SceneError

CFG = SimConfig(frames=2, fps=30.0, resolution=16, crop_size=8, substeps=1, iterations=1)
EPISODES, SEED = 4, 5


# ---------------------------------------------------------------------------------- pure logic
@pytest.mark.parametrize("gpus", [(0,), (0, 1), (0, 2, 3), (1, 2, 5, 7)])
def test_round_robin_over_n_gpus(gpus):
    """Worker k runs on gpus[k % G]; per GPU floor(W/G) or one more; every prefix as even; no-MPS env
    names the GPU in CUDA_VISIBLE_DEVICES and the worker uses cuda:0."""
    G = len(gpus)
    for W in range(1, 3 * G + 2):
        places = placement.place_workers(gpus, W)
        got = [p.gpu for p in places]
        assert got == [gpus[k % G] for k in range(W)], f"{W} workers on {gpus}: {got}"
        counts = {g: got.count(g) for g in gpus}
        assert counts == placement.workers_per_gpu(gpus, W), (counts, placement.workers_per_gpu(gpus, W))
        assert max(counts.values()) - min(counts.values()) <= 1 and sum(counts.values()) == W, counts
        assert all(p.device == "cuda:0" and p.env == {"CUDA_VISIBLE_DEVICES": str(p.gpu)} for p in places), places
        assert [p.worker for p in places] == list(range(W))
    assert placement.workers_per_gpu((0, 1, 2), 7) == {0: 3, 1: 2, 2: 2}


def test_cuda_visible_devices_of_the_driver_are_mapped_to_its_entries():
    """GPU index g of a driver with CUDA_VISIBLE_DEVICES=A,B,C is entry g (an index or a UUID)."""
    places = placement.place_workers((0, 2), 3, cuda_visible_devices="3,GPU-5f1e,7")
    assert [p.env["CUDA_VISIBLE_DEVICES"] for p in places] == ["3", "7", "3"], places
    assert placement.mps_daemons((1, 2), "3,GPU-5f1e,7") == {1: {"CUDA_VISIBLE_DEVICES": "GPU-5f1e"},
                                                           2: {"CUDA_VISIBLE_DEVICES": "7"}}
    assert placement.mps_daemons((0, 1), None) == {0: {"CUDA_VISIBLE_DEVICES": "0"}, 1: {"CUDA_VISIBLE_DEVICES": "1"}}
    with pytest.raises(SceneError, match="not among CUDA_VISIBLE_DEVICES"):
        placement.gpu_tokens((2,), "0,1")


def test_workers_are_clients_of_their_gpus_daemon():
    """Private daemons: worker k's pipe folder is its GPU's, CUDA_VISIBLE_DEVICES unset, cuda:0; the
    user's daemon: environment unchanged and cuda:<gpu>; CPU: no environment."""
    pipes = {0: "/tmp/decafsim-mps-a", 3: "/tmp/decafsim-mps-b"}
    places = placement.place_workers((0, 3), 5, mps=pipes)
    assert [p.env["CUDA_MPS_PIPE_DIRECTORY"] for p in places] == [pipes[g] for g in (0, 3, 0, 3, 0)]
    assert all(p.env["CUDA_MPS_LOG_DIRECTORY"] == p.env["CUDA_MPS_PIPE_DIRECTORY"] + "/log" for p in places)
    assert all(p.env["CUDA_VISIBLE_DEVICES"] is None and p.device == "cuda:0" for p in places)
    user = placement.place_workers((0, 3), 3, mps=placement.MPS_USER)
    assert [(p.device, p.env) for p in user] == [("cuda:0", {}), ("cuda:3", {}), ("cuda:0", {})]
    assert [(p.gpu, p.device, p.env) for p in placement.place_workers(None, 2)] == [(None, "cpu", {})] * 2
    with pytest.raises(SceneError, match="no MPS daemon for GPU 3"):
        placement.place_workers((0, 3), 2, mps={0: "/tmp/x"})
    with pytest.raises(SceneError, match="workers 0 must be >= 1"):
        placement.place_workers((0,), 0)


def test_select_gpus_and_its_one_line_errors():
    assert placement.select_gpus("cuda", None, 4) == (0, 1, 2, 3)
    assert placement.select_gpus("cuda", "0,2", 4) == (0, 2)
    assert placement.select_gpus("cuda", [3, 1], 4) == (3, 1)
    assert placement.select_gpus("cuda:1", None, 2) == (1,)
    assert placement.select_gpus("cpu", None, 0) is None and placement.select_gpus("cpu", "", 8) is None
    bad = [(("cuda", "0,4", 4), "GPU 4 is not visible: this process sees 4"),
           (("cuda", "0,2,0", 4), "names GPU 0 twice"),
           (("cpu", "0", 4), "--gpus 0 needs --device cuda"),
           (("cuda", "0", 0), "no CUDA device is visible"),
           (("cuda", "a,1", 2), "expected GPU indices"),
           (("cuda", "-1", 2), "must be >= 0"),
           (("cuda:1", "0", 2), "pass --device cuda with --gpus"),
           (("cuda:x", None, 2), "expected cpu, cuda or cuda:K"),
           (("cuda:2", None, 2), "GPU 2 is not visible")]
    for args, message in bad:
        with pytest.raises(SceneError, match=message) as info:
            placement.select_gpus(*args)
        assert "\n" not in str(info.value), str(info.value)


def test_ray_gpu_share_fits_exactly_k_tasks_per_gpu():
    """num_gpus = 1/K rounded down to Ray's 1e-4 unit: K tasks fit on a GPU, K + 1 do not
    (1/24 = 0.041666... -> 0.0416: 24 x 0.0416 = 0.9984, 25 x 0.0416 = 1.04)."""
    assert placement.ray_task_resources("cuda", tasks_per_gpu=24)["num_gpus"] == 0.0416
    assert placement.ray_task_resources("cuda", tasks_per_gpu=3)["num_gpus"] == 0.3333
    assert placement.ray_task_resources("cuda", tasks_per_gpu=1) == {"num_cpus": 1.0, "num_gpus": 1.0}
    for k in range(1, placement.MAX_TASKS_PER_GPU + 1):
        units = round(placement.ray_task_resources("cuda", tasks_per_gpu=k)["num_gpus"] * 1e4)
        assert k * units <= 10_000 < (k + 1) * units, f"{k} tasks per GPU: share {units} x 1e-4"
    assert placement.ray_task_resources("cpu", cpus_per_task=2) == {"num_cpus": 2.0, "num_gpus": 0}
    for kwargs, message in (({"tasks_per_gpu": 0}, "1..100"), ({"tasks_per_gpu": 101}, "1..100"),
                            ({"cpus_per_task": 0}, "> 0")):
        with pytest.raises(SceneError, match=message):
            placement.ray_task_resources("cuda", **kwargs)
    with pytest.raises(SceneError, match="Ray assigns each task its GPU"):
        placement.ray_task_resources("cuda:1")


def test_worker_init_takes_the_next_placement(monkeypatch):
    """The k-th worker started takes placements[k % len]: its environment (None removes) and device."""
    calls = []
    monkeypatch.setattr(_cuda_sync, "set_blocking_sync", lambda: calls.append(1) or True)
    monkeypatch.delenv(_cuda_sync.ENV, raising=False)
    monkeypatch.setattr(gen, "_WORKER", {})
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "0,1")
    monkeypatch.delenv("CUDA_MPS_PIPE_DIRECTORY", raising=False)
    monkeypatch.delenv("CUDA_MPS_LOG_DIRECTORY", raising=False)
    places = placement.place_workers((0, 1), 2, mps={0: "/tmp/decafsim-mps-a", 1: "/tmp/decafsim-mps-b"})
    counter = mp.get_context("spawn").Value("i", 0)
    seen = []
    for _ in range(3):
        gen._worker_init("cuda", places, counter)
        seen.append((gen._WORKER["device"], os.environ.get("CUDA_MPS_PIPE_DIRECTORY"), os.environ.get("CUDA_VISIBLE_DEVICES")))
    want = [("cuda:0", "/tmp/decafsim-mps-a", None), ("cuda:0", "/tmp/decafsim-mps-b", None), ("cuda:0", "/tmp/decafsim-mps-a", None)]
    assert seen == want and counter.value == 3 and calls == [1, 1, 1], (seen, counter.value, calls)
    job = (SEED, [0], CFG, 1, "cuda", "right")
    monkeypatch.setattr(gen, "write_episodes", lambda out, *job, **kw: job)
    assert gen._pool_task((job, "out", {}))[4] == "cuda:0"


# ---------------------------------------------------------------------------------- MPS daemons per GPU
FAKE_CONTROL = """#!/bin/sh
if [ "$1" = "-d" ]; then
  [ "$FAIL_ON_GPU" = "$CUDA_VISIBLE_DEVICES" ] && { echo "cannot start on this GPU" >&2; exit 1; }
  echo "$CUDA_MPS_PIPE_DIRECTORY start $CUDA_VISIBLE_DEVICES" >> "$FAKE_MPS_LOG"; touch "$CUDA_MPS_PIPE_DIRECTORY/running"; exit 0
fi
read line
echo "$CUDA_MPS_PIPE_DIRECTORY $line" >> "$FAKE_MPS_LOG"
[ -f "$CUDA_MPS_PIPE_DIRECTORY/running" ] || exit 1
rm "$CUDA_MPS_PIPE_DIRECTORY/running"
"""


@pytest.fixture
def fake_control(tmp_path, monkeypatch):
    """A stand-in nvidia-cuda-mps-control on PATH that logs each daemon's GPU; probes answer 'served'."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    program = bin_dir / _cuda_mps.CONTROL
    program.write_text(FAKE_CONTROL)
    program.chmod(program.stat().st_mode | stat.S_IXUSR)
    log = tmp_path / "mps.log"
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    monkeypatch.setenv("FAKE_MPS_LOG", str(log))
    for k in ("CUDA_MPS_PIPE_DIRECTORY", "CUDA_MPS_LOG_DIRECTORY", "CUDA_VISIBLE_DEVICES", "FAIL_ON_GPU"):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setattr(_cuda_mps, "user_mps", lambda: False)
    probes = []
    monkeypatch.setattr(_cuda_mps, "probe", lambda pipe_dir, env=None: probes.append((pipe_dir, env)))
    return lambda: log.read_text().splitlines() if log.exists() else [], probes


def test_one_daemon_per_gpu_started_and_stopped(tmp_path, fake_control):
    """Each GPU's daemon sees only that GPU; the record lists both; afterwards both got quit and are gone;
    probes ran as clients (CUDA_VISIBLE_DEVICES unset); this process's environment is untouched."""
    log, probes = fake_control
    record = tmp_path / ".cuda-mps"
    with _cuda_mps.private_mps_per_gpu(record, placement.mps_daemons((0, 2), None)) as pipes:
        assert sorted(pipes) == [0, 2] and pipes[0] != pipes[2]
        assert log() == [f"{pipes[0]} start 0", f"{pipes[2]} start 2"], log()
        assert record.read_text().splitlines() == [pipes[0], pipes[2]]
        assert probes == [(pipes[0], {"CUDA_VISIBLE_DEVICES": None}), (pipes[2], {"CUDA_VISIBLE_DEVICES": None})]
        assert "CUDA_MPS_PIPE_DIRECTORY" not in os.environ
    assert log()[2:] == [f"{pipes[0]} quit", f"{pipes[2]} quit"], log()
    assert not record.exists() and not any(os.path.exists(p) for p in pipes.values())


def test_a_gpu_whose_daemon_fails_stops_the_others_and_a_killed_runs_daemons_go_first(tmp_path, fake_control, monkeypatch):
    log, _ = fake_control
    record = tmp_path / ".cuda-mps"
    monkeypatch.setenv("FAIL_ON_GPU", "1")
    with pytest.raises(SceneError, match="GPU 1: .*cannot start on this GPU"), \
            _cuda_mps.for_gpus("on", record, placement.mps_daemons((0, 1), None)):
        pass
    first = log()[0].split()[0]
    assert log() == [f"{first} start 0", f"{first} quit"] and not record.exists(), log()
    with pytest.warns(UserWarning, match="without MPS.*GPU 1"), \
            _cuda_mps.for_gpus("auto", record, placement.mps_daemons((0, 1), None)) as pipes:
        assert pipes is None
    monkeypatch.delenv("FAIL_ON_GPU")
    stale = [tmp_path / "decafsim-mps-k1", tmp_path / "decafsim-mps-k2"]  # a SIGKILLed two-GPU run's daemons
    for folder in stale:
        folder.mkdir()
        (folder / "running").touch()
    record.write_text("".join(f"{f}\n" for f in stale))
    before = len(log())
    with _cuda_mps.for_gpus("on", record, placement.mps_daemons((0,), None)) as pipes:
        assert log()[before:] == [f"{stale[0]} quit", f"{stale[1]} quit", f"{pipes[0]} start 0"], log()[before:]
    assert not any(f.exists() for f in stale)
    monkeypatch.setattr(_cuda_mps, "user_mps", lambda: True)
    with _cuda_mps.for_gpus("auto", record, placement.mps_daemons((0,), None)) as pipes:
        assert pipes == "user"
    with _cuda_mps.for_gpus("off", record, {}) as pipes:
        assert pipes is None


# ---------------------------------------------------------------------------------- the driver on the CPU
@pytest.fixture(scope="module")
def single_process(tmp_path_factory):
    out = tmp_path_factory.mktemp("placement") / "single"
    gen.generate(out, episodes=EPISODES, seed=SEED, config=CFG, workers=1, device="cpu", progress=False, contact_sheet=False)
    return gen.dataset_digest(out)


def _cpu_stand_in(monkeypatch, visible):
    """GPUs that the driver sees (``visible``) but whose workers compute on the CPU: everything of the
    multi-GPU path (GPU list, daemons, per-worker placement and environment) except the device."""
    real = placement.place_workers
    seen = []

    def place(*args, **kwargs):
        places = real(*args, **kwargs)
        seen.extend(places)
        return [replace(p, device="cpu") for p in places]

    monkeypatch.setattr(gen, "_visible_gpus", lambda: visible)
    monkeypatch.setattr(placement, "place_workers", place)
    return seen


def test_two_gpus_with_mps_give_the_single_process_dataset(tmp_path, single_process, fake_control, monkeypatch):
    """--device cuda (2 visible GPUs), 2 workers, MPS on: one daemon per GPU, worker k on GPU k, and the
    dataset digest equals the single-process run's (the placement never changes an episode)."""
    log, _ = fake_control
    seen = _cpu_stand_in(monkeypatch, visible=2)
    result = gen.generate(tmp_path / "ds", episodes=EPISODES, seed=SEED, config=CFG, workers=2, batch_size=2, device="cuda",
                          cuda_mps="on", progress=False, contact_sheet=False)
    assert result.gpus == (0, 1) and result.cuda_mps is True and result.written == EPISODES, result
    assert [(p.gpu, p.device) for p in seen] == [(0, "cuda:0"), (1, "cuda:0")], seen
    starts = [line.split() for line in log() if " start " in line]
    assert [s[2] for s in starts] == ["0", "1"], log()
    assert [p.env["CUDA_MPS_PIPE_DIRECTORY"] for p in seen] == [s[0] for s in starts]
    assert sum(line.endswith(" quit") for line in log()) == 2 and not (tmp_path / "ds" / ".cuda-mps").exists(), log()
    assert gen.dataset_digest(tmp_path / "ds") == single_process


def test_gpus_list_of_one_gives_the_single_process_dataset(tmp_path, single_process, monkeypatch):
    """--gpus 1 of 2 visible GPUs, 2 workers, MPS off: both workers on GPU 1 (CUDA_VISIBLE_DEVICES=1),
    the same digest; the per-episode seeds and batches do not depend on the GPU list."""
    seen = _cpu_stand_in(monkeypatch, visible=2)
    jobs = []
    monkeypatch.setattr(gen, "batches", lambda ids, size, real=gen.batches: jobs.append(real(ids, size)) or jobs[-1])
    result = gen.generate(tmp_path / "ds", episodes=EPISODES, seed=SEED, config=CFG, workers=2, batch_size=2, device="cuda",
                          gpus="1", cuda_mps="off", progress=False, contact_sheet=False)
    assert result.gpus == (1,) and result.cuda_mps is False, result
    assert [p.env for p in seen] == [{"CUDA_VISIBLE_DEVICES": "1"}] * 2, seen
    assert jobs == [[[0, 1], [2, 3]]], jobs
    assert gen.dataset_digest(tmp_path / "ds") == single_process


def test_cli_refuses_bad_gpu_lists_in_one_line(tmp_path, capsys):
    """--gpus with --device cpu, or with --ray: exit 1, one line on stderr, nothing written."""
    from decafsim.commands import generate as cmd

    tiny = ["--episodes", "1", "--frames", "2", "--resolution", "16", "--crop-size", "8", "--quiet"]
    for extra, message in ((["--gpus", "0"], "--gpus 0 needs --device cuda"),
                           (["--gpus", "0", "--ray", "auto"], "--gpus does not apply to --ray")):
        rc = cmd.main(["--out", str(tmp_path / "ds"), *tiny, *extra])
        err = capsys.readouterr().err.strip()
        assert rc == 1 and message in err and len(err.splitlines()) == 1, (rc, err)
    assert not (tmp_path / "ds").exists()
