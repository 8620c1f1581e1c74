"""Episodes and the generate driver: batch determinism, physics of the solve, workers, Ray, kill -9 + resume, USD."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from decafsim.data.actions import sample_episode
from decafsim.data.episode import EpisodeRunner, SimConfig, content_digest, set_scene_rest
from decafsim.errors import DatasetError, SceneError

# tiny settings: few frames, small images, a cheap solver
CFG = SimConfig(frames=5, fps=30.0, resolution=32, crop_size=16, substeps=3, iterations=3)
EPISODES, SEED = 3, 11


@pytest.fixture(scope="module")
def runner():
    return EpisodeRunner(CFG, batch_size=2, device="cpu")


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
    """One uninterrupted single-process run, the oracle of the worker, Ray and resume tests."""
    from decafsim.data.generate import generate

    out = tmp_path_factory.mktemp("gen") / "single"
    result = generate(out, episodes=EPISODES, seed=SEED, config=CFG, workers=1, device="cpu", progress=False,
                      contact_sheet=False)
    assert result.written == EPISODES and result.frames == EPISODES * CFG.frames, result
    return out


def _arrays(root):
    from decafsim.data.dataset import open as open_dataset

    out = {}
    for ep in open_dataset(root):
        out[ep.id] = ({k: v for k, v in ep.labels.items()}, {k: ep.images(k) for k in ("rgb", "depth", "mask")})
    return out


def _assert_same_dataset(a, b):
    from decafsim.data.generate import dataset_digest

    A, B = _arrays(a), _arrays(b)
    assert sorted(A) == sorted(B), f"episode ids {sorted(A)} vs {sorted(B)}"
    for eid in A:
        for group in (0, 1):
            for name, arr in A[eid][group].items():
                other = B[eid][group][name]
                assert arr.dtype == other.dtype and np.array_equal(arr, other, equal_nan=arr.dtype.kind == "f"), (
                    f"episode {eid} '{name}' differs: max |diff| "
                    f"{np.nanmax(np.abs(arr.astype(np.float64) - other.astype(np.float64))) if arr.size else 0}")
    assert dataset_digest(a) == dataset_digest(b)


def test_set_scene_rest_matches_a_model_built_on_that_shape(runner):
    """Rest lengths (Eq. 17) and angles (Eq. 18) written per scene equal those of a model built from that shape."""
    from decafsim.sim.scene import SceneBuilder

    refs = runner.references([sample_episode(SEED, 0), sample_episode(SEED, 1)])
    set_scene_rest(runner.model, np.stack([r.head_canonical for r in refs]))
    b = SceneBuilder()
    b.add_head(refs[1].head_canonical, runner.head.F)
    own = b.finalize(device="cpu")
    m = runner.model
    scene1 = m.elem_scene.numpy() == 1
    got, want = m.elem_rest.numpy()[scene1], own.elem_rest.numpy()
    err = np.abs(got - want).max()
    assert got.shape == want.shape and err < 1e-6, f"rest values differ by {err}"
    q = m.rest_q.numpy()[m.scene_vertex_count:]
    assert np.array_equal(q, refs[1].head_canonical)
    with pytest.raises(SceneError, match="expected"):
        set_scene_rest(m, refs[0].head_canonical[None])


def test_batch_result_equals_single_episode(runner):
    """An episode solved in a batch of 2 is bitwise the same as solved alone (scenes do not interact)."""
    p0, p1 = sample_episode(SEED, 0), sample_episode(SEED, 4)
    both = runner.simulate(runner.references([p0, p1]))
    alone = EpisodeRunner(CFG, batch_size=1, device="cpu").simulate(runner.references([p1]))
    assert np.array_equal(both[1], alone[0]), f"max |diff| {np.abs(both[1] - alone[0]).max()} m"
    padded = runner.simulate(runner.references([p1]))  # a short batch is padded
    assert padded.shape[0] == 1 and np.array_equal(padded[0], alone[0])


def test_implicit_batch_result_equals_single_episode():
    """With --dynamics implicit too: an episode solved in a batch of 2 (each scene its own rest shape and hand, one
    thread per scene) is bitwise the episode solved alone."""
    from dataclasses import replace

    cfg = replace(CFG, dynamics="implicit")
    pair = EpisodeRunner(cfg, batch_size=2, device="cpu")
    p0, p1 = sample_episode(SEED, 0), sample_episode(SEED, 4)
    both = pair.simulate(pair.references([p0, p1]))
    alone = EpisodeRunner(cfg, batch_size=1, device="cpu").simulate(pair.references([p1]))
    assert np.array_equal(both[1], alone[0]), f"max |diff| {np.abs(both[1] - alone[0]).max()} m"


@pytest.mark.parametrize("dynamics", ["xpbd", "xpbd_warm", "implicit"])
def test_solve_deforms_only_under_the_hand(dynamics):
    """No contact -> the head stays at the reference (zero displacement); contact -> the skin yields and the
    hand's penetration of the reference (several mm) is resolved to below 1 mm; with either dynamics."""
    from decafsim.data.reference import capsule_distance
    from decafsim.solvers import SolverImplicit, SolverXPBD

    cfg = SimConfig(frames=8, fps=30.0, resolution=32, crop_size=16, substeps=4, iterations=4, dynamics=dynamics)
    r = EpisodeRunner(cfg, batch_size=1, device="cpu")
    assert isinstance(r.solver, SolverImplicit if dynamics == "implicit" else SolverXPBD), type(r.solver)
    assert getattr(r.solver, "warm_start", False) == (dynamics == "xpbd_warm"), dynamics
    ref = r.references([sample_episode(SEED, 1)])[0]
    q = r.simulate([ref])[0]
    disp = np.linalg.norm(q - ref.head_canonical[None], axis=2)
    pen_ref, pen_sim = [], []
    for f in range(cfg.frames):
        R, t = ref.head_to_world_R[f], ref.head_to_world_t[f]
        a, b = (ref.capsule_a[f] - t) @ R, (ref.capsule_b[f] - t) @ R
        pen_ref.append(-capsule_distance(ref.head_canonical, a, b, ref.capsule_radius[f]).min())
        pen_sim.append(-capsule_distance(q[f], a, b, ref.capsule_radius[f]).min())
    pen_ref, pen_sim = np.array(pen_ref), np.array(pen_sim)
    free = np.flatnonzero(np.maximum.accumulate(pen_ref) < -0.002)  # frames before the hand came near
    assert len(free) >= 1 and disp[free].max() < 1e-6, f"displacement without contact: {disp[free].max(axis=1)} m"
    pressed = pen_ref > 0.003
    assert pressed.any(), f"reference penetration {np.round(pen_ref * 1e3, 1)} mm never exceeds 3 mm"
    assert pen_sim[pressed].max() < 1e-3, f"penetration after the solve {np.round(pen_sim * 1e3, 2)} mm"
    assert disp[pressed].max() > 0.5 * pen_ref[pressed].max(), (
        f"skin moved {disp[pressed].max() * 1e3:.2f} mm for {pen_ref[pressed].max() * 1e3:.2f} mm of reference penetration")
    assert np.isfinite(q).all()


def test_label_shapes_and_digest(runner):
    """An episode's labels pass the dataset schema; the digest changes when one value changes."""
    from decafsim.data.dataset.format import schema_problems

    p = sample_episode(SEED, 2)
    res = runner.run_batch([p])[0]
    assert schema_problems(res.labels, res.images) == []
    T, n = CFG.frames, runner.head.vertex_count
    assert res.labels["head_vertices"].shape == (T, n, 3) and res.images["rgb"].shape == (T, 32, 32, 3)
    err = np.abs(res.labels["head_rest"][0] - runner.references([p])[0].head_vertices[0]).max()
    assert err < 1e-5, f"undeformed head differs from the HeadModel reference by {err} m"
    d = res.meta["content_sha256"]
    assert d == content_digest(res.labels, res.images)
    changed = dict(res.labels)
    changed["head_vertices"] = changed["head_vertices"].copy()
    changed["head_vertices"][0, 0, 0] += 1e-3
    assert content_digest(changed, res.images) != d
    json.dumps(res.meta)


def test_writing_in_the_computing_thread_gives_the_same_dataset(reference_run, tmp_path, monkeypatch):
    """The reference run writes in a background thread (WRITE_THREADS = 1); writing in the computing
    thread (0) gives the same dataset, and the manifest lists every episode with a valid checksum."""
    import decafsim.data.generate as g
    from decafsim.data.dataset.check import check_dataset

    assert g.WRITE_THREADS >= 1, "the reference run should exercise the background writer"
    monkeypatch.setattr(g, "WRITE_THREADS", 0)
    out = tmp_path / "inline"
    g.generate(out, episodes=EPISODES, seed=SEED, config=CFG, workers=1, device="cpu", progress=False, contact_sheet=False)
    _assert_same_dataset(reference_run, out)
    problems = check_dataset(reference_run)
    assert problems == [], problems


def test_two_workers_give_the_single_process_dataset(reference_run, tmp_path):
    """--workers 2 (spawned processes, batches of 2) writes the same dataset as one process."""
    from decafsim.data.generate import generate

    out = tmp_path / "two"
    generate(out, episodes=EPISODES, seed=SEED, config=CFG, workers=2, batch_size=2, device="cpu", progress=False,
             contact_sheet=False)
    _assert_same_dataset(reference_run, out)


def test_worker_processes_start_with_one_blas_thread(monkeypatch):
    """Spawned workers inherit OMP / OpenBLAS / MKL thread counts of WORKER_BLAS_THREADS (a variable the
    user set is kept); the parent's environment is restored afterwards."""
    import multiprocessing as mp

    from decafsim.data import generate as gen

    for k in gen._BLAS_ENV:
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("MKL_NUM_THREADS", "3")
    with gen._worker_env(), mp.get_context("spawn").Pool(1) as pool:
        child = dict(zip(gen._BLAS_ENV, pool.map(os.getenv, gen._BLAS_ENV)))
    want = {"OMP_NUM_THREADS": str(gen.WORKER_BLAS_THREADS), "OPENBLAS_NUM_THREADS": str(gen.WORKER_BLAS_THREADS),
            "MKL_NUM_THREADS": "3"}
    assert child == want, f"worker environment {child}, expected {want}"
    parent = {k: os.environ.get(k) for k in gen._BLAS_ENV}
    assert parent == {"OMP_NUM_THREADS": None, "OPENBLAS_NUM_THREADS": None, "MKL_NUM_THREADS": "3"}, parent


def test_ray_local_cluster_gives_the_single_process_dataset(reference_run, tmp_path):
    """A local Ray cluster with 2 workers writes the same dataset (digests of the manifest episodes equal)."""
    ray = pytest.importorskip("ray")
    from decafsim.data.generate import generate

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        out = tmp_path / "ray"
        generate(out, episodes=EPISODES, seed=SEED, config=CFG, ray="auto", device="cpu", progress=False,
                 contact_sheet=False)
    finally:
        ray.shutdown()
    _assert_same_dataset(reference_run, out)


def test_kill9_then_resume_equals_uninterrupted(reference_run, tmp_path):
    """kill -9 of a running `generate` after its first episode, then --resume: same dataset as one clean run."""
    from decafsim.data.generate import generate

    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "decafsim.commands.generate", "--out", str(out), "--episodes", str(EPISODES),
           "--seed", str(SEED), "--frames", str(CFG.frames), "--resolution", str(CFG.resolution),
           "--crop-size", str(CFG.crop_size), "--substeps", str(CFG.substeps), "--iterations", str(CFG.iterations),
           "--no-contact-sheet", "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    manifest = out / "manifest.json"
    deadline = time.time() + 240
    done = 0
    while time.time() < deadline and proc.poll() is None:
        try:
            done = len(json.loads(manifest.read_text())["episodes"])
        except (OSError, ValueError, KeyError):
            done = 0
        if done >= 1:
            break
        time.sleep(0.02)
    assert proc.poll() is None, f"generate ended before it could be killed (rc {proc.returncode}): {proc.stderr.read()[-2000:]}"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    proc.stderr.close()
    before = len(json.loads(manifest.read_text())["episodes"])
    assert 1 <= before < EPISODES, f"{before} episodes complete at the kill"
    result = generate(out, episodes=EPISODES, seed=SEED, config=CFG, resume=True, device="cpu", progress=False,
                      contact_sheet=False)
    assert result.skipped == before and result.written == EPISODES - before, result
    assert not [p for p in (out / "episodes").iterdir() if p.name.endswith(".partial")]
    _assert_same_dataset(reference_run, out)
    from decafsim.data.dataset import check_dataset

    assert check_dataset(out) == [], check_dataset(out)


def test_existing_folder_needs_resume_and_same_parameters(reference_run):
    """Rerunning into a dataset needs --resume; a resume with another seed is refused."""
    from decafsim.data.generate import generate

    with pytest.raises(DatasetError, match="--resume"):
        generate(reference_run, episodes=EPISODES, seed=SEED, config=CFG, progress=False)
    with pytest.raises(DatasetError, match="generator parameters"):
        generate(reference_run, episodes=EPISODES, seed=SEED + 1, config=CFG, resume=True, progress=False)
    result = generate(reference_run, episodes=EPISODES, seed=SEED, config=CFG, resume=True, progress=False)
    assert result.written == 0 and result.skipped == EPISODES
    with pytest.raises(SceneError, match="episodes"):
        generate(reference_run, episodes=0, seed=SEED, config=CFG, resume=True, progress=False)
    with pytest.raises(SceneError, match="frames"):
        SimConfig(frames=0)


def test_sim_config_dynamics_is_checked_and_recorded_only_when_not_xpbd():
    with pytest.raises(SceneError, match="dynamics must be one of xpbd, xpbd_warm, implicit"):
        SimConfig(dynamics="euler")
    for dynamics in ("implicit", "xpbd_warm"):
        with pytest.raises(SceneError, match="surface head only"):
            SimConfig(dynamics=dynamics, volumetric=True)
        assert SimConfig(dynamics=dynamics).to_dict()["dynamics"] == dynamics
    assert "dynamics" not in SimConfig().to_dict(), "the default must serialise as before (dataset digests)"


def test_write_episode_usd_round_trip(reference_run, tmp_path):
    """decafsim.usd.write_episode writes a stage whose frames read back equal the dataset's head vertices."""
    pytest.importorskip("pxr")
    from decafsim.data.dataset import open as open_dataset
    from decafsim.usd import write_episode
    from decafsim.usd import read_recording

    paths = write_episode(reference_run, 1, tmp_path / "ep1.usda")
    rec = read_recording(paths[0])
    want = open_dataset(reference_run).episode_by_id(1).labels["head_vertices"]
    assert rec.head_vertices.shape == want.shape and np.array_equal(rec.head_vertices, want)


def test_cli_main_writes_and_reports_errors(tmp_path, capsys):
    """`python -m decafsim.commands.generate` entry: a tiny run succeeds, a bad count exits 1 with a message."""
    from decafsim.commands import generate as cmd

    rc = cmd.main(["--out", str(tmp_path / "cli"), "--episodes", "1", "--frames", "2", "--resolution", "16",
                   "--crop-size", "8", "--substeps", "1", "--iterations", "1", "--no-contact-sheet"])
    assert rc == 0 and (tmp_path / "cli" / "episodes" / "ep_000000" / "labels.npz").is_file()
    assert "wrote 1 episodes" in capsys.readouterr().out
    rc = cmd.main(["--out", str(tmp_path / "bad"), "--episodes", "0", "--quiet"])
    assert rc == 1 and "episodes 0 >= 1" in capsys.readouterr().err


def test_cli_dynamics_implicit_reaches_the_generator_parameters(tmp_path):
    """`--dynamics implicit` runs the episodes with SolverImplicit and records it in the dataset's generator
    parameters, so such a dataset is not taken for (or resumed as) an XPBD one."""
    from decafsim.commands import generate as cmd
    from decafsim.data.dataset import open as open_dataset
    from decafsim.data.generate import generate

    out = tmp_path / "implicit"
    rc = cmd.main(["--out", str(out), "--episodes", "1", "--frames", "2", "--resolution", "16", "--crop-size", "8",
                   "--dynamics", "implicit", "--no-contact-sheet", "--quiet"])
    assert rc == 0
    params = open_dataset(out).generator
    assert params["sim"]["dynamics"] == "implicit", params["sim"]
    with pytest.raises(DatasetError, match="generator parameters"):
        generate(out, episodes=1, seed=0, config=SimConfig(frames=2, resolution=16, crop_size=8), resume=True,
                 progress=False)


def test_simulate_equals_the_per_frame_set_hand_loop(runner):
    """simulate() drives the hand on the device (all frames uploaded once, frame-end -> frame-start copies);
    the frames are bitwise those of the documented host loop: Control.set_hand per frame, then step.
    Non-positive capsule radii are refused as set_hand refuses them."""
    from dataclasses import replace

    import warp as wp

    refs = runner.references([sample_episode(SEED, 1), sample_episode(SEED, 5)])
    got = runner.simulate(refs)
    m, B, C = runner.model, runner.batch_size, runner.hand.capsule_count
    set_scene_rest(m, np.stack([r.head_canonical for r in refs]))
    s0, s1, control = m.state(), m.state(), m.control()
    Rs, ts = np.stack([r.head_to_world_R for r in refs]), np.stack([r.head_to_world_t for r in refs])
    ca, cb = (np.einsum("btji,btcj->btci", Rs, np.stack([getattr(r, k) for r in refs]) - ts[:, :, None])
              for k in ("capsule_a", "capsule_b"))
    cr = np.stack([r.capsule_radius for r in refs])
    for f in range(CFG.frames):
        control.set_hand(ca[:, f].reshape(B * C, 3), cb[:, f].reshape(B * C, 3), cr[:, f].reshape(B * C, 2))
        runner.solver.step(s0, s1, control, 1.0 / CFG.fps)
        s0, s1 = s1, s0
        want = s0.q.numpy().reshape(B, -1, 3)
        assert got[:, f].tobytes() == want.tobytes(), f"frame {f}: max |diff| {np.abs(got[:, f] - want).max()} m"
    wp.synchronize_device(m.device)
    bad = [replace(r, capsule_radius=-r.capsule_radius) for r in refs]
    with pytest.raises(SceneError, match="capsule_radius must be > 0"):
        runner.simulate(bad)


def test_bad_cuda_sync_setting_fails_before_workers_start(tmp_path, monkeypatch):
    """DECAFSIM_CUDA_SYNC is checked in the driver process (a failing Pool initializer would respawn
    workers forever); the error names the variable and nothing is written."""
    from decafsim.data.generate import generate

    monkeypatch.setenv("DECAFSIM_CUDA_SYNC", "sometimes")
    with pytest.raises(SceneError, match="DECAFSIM_CUDA_SYNC"):
        generate(tmp_path / "ds", episodes=2, seed=SEED, config=CFG, workers=2, device="cpu", progress=False,
                 contact_sheet=False)
    assert not list((tmp_path / "ds").glob("episodes/ep_*")), "no episode should have been written"


def test_idle_workers_note():
    """Fewer batches than workers: the note names the counts and a batch size that keeps every worker busy."""
    from decafsim.data.generate import batches, idle_workers_note

    jobs = len(batches(range(512), 128))
    note = idle_workers_note(8, jobs, 128)
    assert jobs == 4 and "4 batches of up to 128 episodes for 8 workers" in note and "batch_size <= 64" in note, note
    assert idle_workers_note(8, 8, 128) is None and idle_workers_note(1, 1, 4) is None
    assert len(batches(range(512), 64)) == 8, "the suggested batch size gives each of the 8 workers a batch"


def test_single_gpu_worker_note():
    """One CUDA worker with several batches: a hint naming ~1.5 x the cores, never more workers than batches;
    nothing on the CPU, with workers, or with one batch."""
    from decafsim.data.generate import single_gpu_worker_note

    note = single_gpu_worker_note("cuda", 1, 40, cores=16)
    assert "--workers 24" in note and "40 batches" in note, note
    assert "--workers 3 " in single_gpu_worker_note("cuda:0", 1, 3, cores=16)
    assert "--workers 2 " in single_gpu_worker_note("cuda", 1, 2, cores=1)
    for args in (("cpu", 1, 40), ("cuda", 2, 40), ("cuda", 1, 1)):
        assert single_gpu_worker_note(*args, cores=16) is None, args


def test_default_batch_is_one_on_cpu_and_in_the_block_kernel_range_on_cuda():
    """--batch defaults to 1 episode per solve on CPU and to CUDA_BATCH (128) scenes on CUDA, within the
    block kernel's range (>= BLOCK_MIN_SCENES, where AUTO picks BLOCK); an explicit value wins."""
    from decafsim.data.generate import CUDA_BATCH, default_batch
    from decafsim.solvers.schedule import BLOCK_MIN_SCENES

    got = (default_batch(None, "cpu"), default_batch(None, "cuda"), default_batch(None, "cuda:1"), default_batch(3, "cuda"))
    assert got == (1, 128, 128, 3) and CUDA_BATCH == 128, got
    assert CUDA_BATCH >= BLOCK_MIN_SCENES > 1, (CUDA_BATCH, BLOCK_MIN_SCENES)
    # with a run's size: every worker gets a batch (288 episodes over 16 workers: 18 each), never more than 128
    sized = tuple(default_batch(None, dev, episodes=n, workers=16)
                  for dev, n in (("cuda", 288), ("cuda", 5000), ("cuda", 3), ("cpu", 288)))
    assert sized == (18, 128, 1, 1), sized
