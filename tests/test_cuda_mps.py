"""decafsim.data._cuda_mps: the private MPS daemon of a generate run, against a stand-in control program."""

import multiprocessing as mp
import os
import stat

import pytest

from decafsim.data import _cuda_mps, _cuda_sync, generate as gen
from decafsim.errors import SceneError

# Stand-in for nvidia-cuda-mps-control: "-d" starts (a file "running" in the pipe folder), "quit" on
# stdin stops a running one (exit 1 when none runs), FAIL_START=1 refuses to start; every call is
# logged as "<pipe folder> <what>" to $FAKE_MPS_LOG.
FAKE_CONTROL = """#!/bin/sh
if [ "$1" = "-d" ]; then
  [ "$FAIL_START" = 1 ] && { echo "An instance of this daemon is already running" >&2; exit 1; }
  echo "$CUDA_MPS_PIPE_DIRECTORY start" >> "$FAKE_MPS_LOG"; touch "$CUDA_MPS_PIPE_DIRECTORY/running"; exit 0
fi
read line
echo "$CUDA_MPS_PIPE_DIRECTORY $line" >> "$FAKE_MPS_LOG"
[ -f "$CUDA_MPS_PIPE_DIRECTORY/running" ] || exit 1
rm "$CUDA_MPS_PIPE_DIRECTORY/running"
"""


@pytest.fixture
def fake_control(tmp_path, monkeypatch):
    """The stand-in on PATH, no MPS in the environment, and the context probe answering None (served)."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    program = bin_dir / _cuda_mps.CONTROL
    program.write_text(FAKE_CONTROL)
    program.chmod(program.stat().st_mode | stat.S_IXUSR)
    log = tmp_path / "mps.log"
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    monkeypatch.setenv("FAKE_MPS_LOG", str(log))
    for k in ("CUDA_MPS_PIPE_DIRECTORY", "CUDA_MPS_LOG_DIRECTORY"):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setattr(_cuda_mps, "user_mps", lambda: False)
    monkeypatch.setattr(_cuda_mps, "probe", lambda pipe_dir: None)
    return lambda: log.read_text().splitlines() if log.exists() else []


def _child_env(_):
    return os.environ.get("CUDA_MPS_PIPE_DIRECTORY")


def test_private_daemon_runs_for_the_block_and_its_workers(tmp_path, fake_control):
    """Inside the block spawned processes see the daemon's pipe folder, the record names it; afterwards
    the daemon got quit, its folder, the record and the environment variables are gone."""
    record = tmp_path / ".cuda-mps"
    with _cuda_mps.private_mps(record) as pipe_dir:
        assert os.path.isfile(os.path.join(pipe_dir, "running")), "the daemon was not started"
        assert record.read_text().strip() == pipe_dir
        assert len(os.path.join(pipe_dir, "control_pipe")) < 108, pipe_dir
        with mp.get_context("spawn").Pool(1) as pool:
            seen = pool.map(_child_env, [0])
        assert seen == [pipe_dir], f"a spawned worker saw {seen}, not {pipe_dir}"
    assert fake_control() == [f"{pipe_dir} start", f"{pipe_dir} quit"], fake_control()
    assert not os.path.exists(pipe_dir) and not record.exists()
    assert "CUDA_MPS_PIPE_DIRECTORY" not in os.environ and "CUDA_MPS_LOG_DIRECTORY" not in os.environ


def test_daemon_stops_after_an_error_and_a_killed_runs_daemon_is_stopped_first(tmp_path, fake_control):
    record = tmp_path / ".cuda-mps"
    with pytest.raises(KeyboardInterrupt):
        with _cuda_mps.private_mps(record) as first:
            raise KeyboardInterrupt
    assert fake_control()[-1] == f"{first} quit" and not os.path.exists(first), fake_control()
    stale = tmp_path / "decafsim-mps-killed"  # as a SIGKILLed run leaves it: daemon running, record on disk
    stale.mkdir()
    (stale / "running").touch()
    record.write_text(f"{stale}\n")
    with _cuda_mps.private_mps(record) as second:
        assert fake_control()[-2:] == [f"{stale} quit", f"{second} start"], fake_control()
        assert not stale.exists()
    foreign = tmp_path / "someone-elses"  # a record naming a folder private_mps did not make: left alone
    foreign.mkdir()
    assert _cuda_mps.stop_daemon(str(foreign)) is False and foreign.is_dir()


def test_missing_program_or_failed_start_is_a_clear_error(tmp_path, fake_control, monkeypatch):
    monkeypatch.setenv("FAIL_START", "1")
    with pytest.raises(SceneError, match="already running"):
        with _cuda_mps.private_mps(tmp_path / ".cuda-mps"):
            pass
    assert not (tmp_path / ".cuda-mps").exists() and "CUDA_MPS_PIPE_DIRECTORY" not in os.environ
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    assert _cuda_mps.available() is False
    with pytest.raises(SceneError, match="nvidia-cuda-mps-control is not on PATH"):
        with _cuda_mps.for_workers("on", tmp_path / ".cuda-mps"):
            pass
    with pytest.warns(UserWarning, match="without MPS.*not on PATH"):
        with _cuda_mps.for_workers("auto", tmp_path / ".cuda-mps") as pipe_dir:
            assert pipe_dir is None


def test_a_daemon_that_serves_no_context_is_stopped(tmp_path, fake_control, monkeypatch):
    """on: the probe's failure is the error; auto: a warning naming it, the block runs without MPS."""
    monkeypatch.setattr(_cuda_mps, "probe", lambda pipe_dir: "cuDevicePrimaryCtxRetain failed with CUDA error 805")
    record = tmp_path / ".cuda-mps"
    with pytest.raises(SceneError, match="error 805"):
        with _cuda_mps.for_workers("on", record):
            pass
    started = [line.split()[0] for line in fake_control() if line.endswith(" start")]
    assert len(started) == 1 and fake_control()[-1] == f"{started[0]} quit" and not os.path.exists(started[0])
    with pytest.warns(UserWarning, match="without MPS.*error 805"):
        with _cuda_mps.for_workers("auto", record) as pipe_dir:
            assert pipe_dir is None and "CUDA_MPS_PIPE_DIRECTORY" not in os.environ
    assert not record.exists()


def test_auto_leaves_a_users_mps_alone_and_off_starts_nothing(tmp_path, fake_control, monkeypatch):
    for setting, users in (("off", False), ("auto", True)):
        monkeypatch.setattr(_cuda_mps, "user_mps", lambda users=users: users)
        with _cuda_mps.for_workers(setting, tmp_path / ".cuda-mps") as pipe_dir:
            assert pipe_dir is None
    assert fake_control() == []
    with _cuda_mps.for_workers("on", tmp_path / ".cuda-mps") as pipe_dir:  # on: private even beside the user's
        assert pipe_dir is not None
    with pytest.raises(SceneError, match="must be one of"):
        _cuda_mps.for_workers("yes", tmp_path / ".cuda-mps")
    monkeypatch.undo()  # the real user_mps reads the environment
    monkeypatch.setenv("CUDA_MPS_PIPE_DIRECTORY", str(tmp_path))
    assert _cuda_mps.user_mps() is True


def test_the_probe_reports_why_no_context_was_made(tmp_path):
    """Here (no GPU) the child process fails and says where: no driver, or cuInit's CUDA error."""
    failed = _cuda_mps.probe(str(tmp_path))
    assert failed and ("no CUDA driver" in failed or "failed with CUDA error" in failed), failed


def test_generate_refuses_mps_on_without_cuda_workers(tmp_path):
    for kwargs in ({"device": "cpu", "workers": 2}, {"device": "cuda", "workers": 1}):
        with pytest.raises(SceneError, match="cuda_mps='on'"):
            gen.generate(tmp_path / "ds", episodes=2, cuda_mps="on", progress=False, **kwargs)
    with pytest.raises(SceneError, match="must be one of"):
        gen.generate(tmp_path / "ds", episodes=2, cuda_mps=True, progress=False)
    assert not (tmp_path / "ds").exists()


def test_workers_block_while_waiting_on_cuda_only(monkeypatch):
    """A worker on a CUDA device sets blocking waits (the default), one on the CPU never loads the driver."""
    calls = []
    monkeypatch.setattr(_cuda_sync, "set_blocking_sync", lambda: calls.append(1) or True)
    monkeypatch.delenv(_cuda_sync.ENV, raising=False)
    gen._worker_init("cpu")
    assert calls == []
    gen._worker_init("cuda:0")
    assert calls == [1]
    monkeypatch.setenv(_cuda_sync.ENV, "spin")
    gen._worker_init("cuda")
    assert calls == [1]


def test_dataset_check_ignores_the_daemon_record_but_not_other_files(tmp_path, small_dataset):
    """A SIGKILLed run leaves DIR/.cuda-mps: the dataset is still valid; any other stray file is reported."""
    import shutil

    from decafsim.data.dataset import format as fmt
    from decafsim.data.dataset.check import check_dataset

    ds = tmp_path / "ds"
    shutil.copytree(small_dataset(), ds)
    (ds / fmt.MPS_RECORD_FILE).write_text("/tmp/decafsim-mps-x\n")
    assert check_dataset(ds) == [], check_dataset(ds)
    (ds / "stray.txt").write_text("x")
    problems = check_dataset(ds)
    assert [p.file for p in problems] == ["stray.txt"], problems
