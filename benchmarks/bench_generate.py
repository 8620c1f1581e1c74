"""Benchmark ``decafsim generate``: labelled frames per second (simulate + render + label + write).

Cases:

- ``generate``: the whole driver (``decafsim.data.generate.generate``) into a temporary folder, once per
  ``--workers`` value (CPU) or with ``--batch`` scenes per solve (CUDA); frames_per_s is frames
  written / wall time including worker start-up (kernels come from Warp's cache).
- ``--volumetric``: both cases with the skull-backed volumetric head (``decafsim generate --volumetric``,
  :mod:`decafsim.data.volumetric_episode`) instead of the surface head; ``head`` in every record says which.
  Run the same settings with and without it to compare labelled frames/s.
- ``stages`` (``--stages``): one in-process EpisodeRunner batch, timed per stage (reference on
  the host, XPBD solve, labels + images, writing the episode folders), to show where the time
  goes; ``host_top`` lists the functions with the most own time in the label + write stages
  (cProfile), ms per frame, and ``host_ms_per_frame`` the host work a GPU worker pays too: the reference, and
  the label + write stages' CPU time, profiled (on the CPU: their own time less Warp's kernel runs, mesh builds /
  refits and fsync), and with ``--volumetric`` the rest shapes (timed apart; the solve stage makes them again).
  On CUDA also ``gpu_ms_per_frame``: the GPU's busy time (kernels, Warp's built-in kernels such as BVH refits,
  copies; CUDA activity timing) per labelled frame of the solve and of the labelling of up to 8 episodes, with
  the largest activities in ``gpu_top``. Worker
  processes time-slice one GPU, so their GPU busy times add up; by default (``--cuda-mps auto``)
  several CUDA workers share it through a private MPS daemon instead, and their kernels overlap
  (``cuda_mps`` in the record: whether they did).

Every ``generate`` record also says how busy the machine was and how fast the dataset grew:
``cpu_util`` (all cores of this host from ``/proc/stat`` over the run: busy, user and system
fractions, and the CPU seconds of this process and its reaped worker processes), ``gpu_util``
(per GPU, the mean of nvidia-smi's utilisation sampled every 200 ms; only on CUDA where nvidia-smi
runs) and ``bytes_written`` / ``bytes_per_s`` (the finished dataset folder's size over the wall
time). ``--gpus 0,2`` spreads the workers over those GPUs (``generate(gpus=...)``; default: every
visible GPU); ``--ray ADDRESS`` (``auto``: a running cluster, else a local one) runs Ray tasks
instead of worker processes (``--workers`` then ignored; ``workers`` in the record is the cluster's
task slots). One configuration per results file: name it by device and configuration.

Runs with warp + numpy only (tqdm and pillow are optional: no contact sheets are written). On a
machine without trimesh / libigl, copy the built assets first: ``DECAFSIM_CACHE=DIR`` with
``DIR/assets/head-*.npz`` and ``hand-*.npz`` from ``~/.cache/decafsim/assets``.

Examples::

    python benchmarks/bench_generate.py --json benchmarks/results/bench_generate_cpu.json
    python benchmarks/bench_generate.py --device cuda --batch 64 --episodes 128 --workers 1 --stages \\
        --json bench_generate_h100.json
    python benchmarks/bench_generate.py --device cuda --batch 128 --episodes 2048 --workers 16 --solver 10x10 \\
        --cuda-mps on --json bench_generate_h100_w16_mps.json
    python benchmarks/bench_generate.py --device cuda --gpus 0,1 --batch 128 --episodes 6144 --workers 48 --solver 10x10 \\
        --json bench_generate_h100x2_w48.json
    python benchmarks/bench_generate.py --ray auto --workers 1 --episodes 4 --frames 30 --resolution 224 --solver 10x10 \\
        --json benchmarks/results/bench_generate_cpu_ray.json
    python benchmarks/bench_generate.py --volumetric --workers 1 --episodes 2 --frames 30 --solver 10x10 \\
        --json benchmarks/results/bench_generate_cpu_volumetric.json
"""

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _device_name(device):
    import warp as wp

    d = wp.get_device(device)
    return d.name if d.is_cuda else (platform.processor() or platform.machine() or "cpu")


def _deflater():
    from decafsim.data import _deflate

    return "isal" if _deflate.ISAL is not None else "zlib"


def _refit_streams(device):
    from decafsim import render

    return render.REFIT_STREAMS if str(device).startswith("cuda") else 1


def _cpu_times():
    """(busy, user, system) jiffies of all cores since boot (/proc/stat), None where it cannot be read."""
    try:
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    user, system, idle = v[0] + v[1], v[2] + v[5] + v[6], v[3] + v[4]  # user + nice; system + irq + softirq; idle + iowait
    return sum(v[:8]) - idle, user, system, sum(v[:8])


class Usage:
    """CPU utilisation of the host and GPU utilisation (nvidia-smi, every 200 ms) over a ``with`` block."""

    def __init__(self, gpu: bool):
        self.gpu = gpu and shutil.which("nvidia-smi") is not None
        self.record = {}

    def __enter__(self):
        self._cpu0, self._proc0 = _cpu_times(), os.times()
        self._smi = None
        if self.gpu:
            self._smi = subprocess.Popen(["nvidia-smi", "--query-gpu=index,utilization.gpu", "--format=csv,noheader,nounits",
                                          "-lms", "200"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        return self

    def __exit__(self, *exc):
        cpu1, proc1 = _cpu_times(), os.times()
        p0, p1 = self._proc0, proc1
        process_s = sum(getattr(p1, k) - getattr(p0, k) for k in ("user", "system", "children_user", "children_system"))
        cpu = {"cores": os.cpu_count(), "process_cpu_s": round(process_s, 2)}
        if self._cpu0 and cpu1 and cpu1[3] > self._cpu0[3]:
            total = cpu1[3] - self._cpu0[3]
            cpu.update({k: round((cpu1[i] - self._cpu0[i]) / total, 3) for i, k in enumerate(("busy", "user", "system"))})
        self.record["cpu_util"] = cpu
        if self._smi is not None:
            self._smi.terminate()
            lines, _ = self._smi.communicate()
            per = {}
            for line in lines.splitlines():
                try:
                    index, util = (int(x) for x in line.split(","))
                except ValueError:
                    continue
                per.setdefault(index, []).append(util)
            self.record["gpu_util"] = {str(k): round(sum(v) / len(v) / 100, 3) for k, v in sorted(per.items())}
        return False


def _folder_bytes(root):
    return sum(os.path.getsize(os.path.join(d, f)) for d, _, files in os.walk(root) for f in files)


def _ray_slots(cpus_per_task):
    import ray

    return int(ray.cluster_resources().get("CPU", 0) // cpus_per_task)


def run_generate(args, workers, substeps, iterations):
    from decafsim.data.episode import SimConfig
    from decafsim.data.generate import batches, generate, idle_workers_note

    note = idle_workers_note(workers, len(batches(range(args.episodes), args.batch)), args.batch)
    if note and not args.ray:  # generate() warns too; the rate below is then that of fewer workers
        print(f"bench_generate: {note}; or --episodes {workers * args.batch}", file=sys.stderr)
    cfg = SimConfig(frames=args.frames, resolution=args.resolution, crop_size=min(args.resolution, 224),
                    substeps=substeps, iterations=iterations, volumetric=args.volumetric)
    tmp = Path(tempfile.mkdtemp(prefix="bench_generate_"))
    usage = Usage(args.device.startswith("cuda"))
    try:
        mps = args.cuda_mps if args.device.startswith("cuda") and workers > 1 and not args.ray else "off"
        with usage:
            r = generate(tmp / "ds", episodes=args.episodes, seed=0, config=cfg, workers=workers, device=args.device,
                         batch_size=args.batch, progress=False, contact_sheet=False, compress=not args.no_compress,
                         cuda_mps=mps, gpus=args.gpus, ray=args.ray, ray_tasks_per_gpu=args.ray_tasks_per_gpu)
        written = _folder_bytes(tmp / "ds")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if args.ray:
        workers = _ray_slots(1.0)
    return {"case": "generate", "head": _head(args), "device": args.device, "device_name": _device_name(args.device), "workers": workers,
            "batch": args.batch, "episodes": args.episodes, "resolution": args.resolution, "frames": r.frames,
            "substeps": substeps, "iterations": iterations, "compress": not args.no_compress, "deflater": _deflater(),
            "refit_streams": _refit_streams(args.device), "cuda_sync": _cuda_wait(workers),
            "cuda_mps": r.cuda_mps, "gpus": list(r.gpus), "ray": args.ray, "ray_nodes": len(r.nodes),
            "seconds": round(r.seconds, 3), "frames_per_s": round(r.frames_per_s, 2), "bytes_written": written,
            "bytes_per_s": round(written / r.seconds) if r.seconds > 0 else 0, **usage.record}


def _head(args):
    """Which head the run simulates: "volumetric" (``--volumetric``) or "surface"."""
    return "volumetric" if args.volumetric else "surface"


def _cuda_wait(workers):
    """How the run's CUDA contexts waited: the workers' setting (DECAFSIM_CUDA_SYNC, blocking by default);
    one worker is this process, whose contexts keep the driver's default (spin)."""
    from decafsim.data import _cuda_sync

    return ("blocking" if _cuda_sync.requested() else "spin") if workers > 1 else "spin"


def _gpu_activity(fn, frames):
    """(GPU busy ms per frame, [(activity, ms per frame)] largest first) of ``fn()`` on CUDA."""
    import warp as wp

    wp.timing_begin(cuda_filter=wp.TIMING_ALL)
    fn()
    per = {}
    for r in wp.timing_end():
        name = r.name.split(" ")[-1].rsplit("_", 1)[0] if "kernel" in r.name else r.name
        per[name] = per.get(name, 0.0) + r.elapsed
    top = sorted(per.items(), key=lambda kv: -kv[1])[:8]
    return round(sum(per.values()) / frames, 4), [(k, round(v / frames, 4)) for k, v in top]


def run_stages(args, substeps, iterations):
    import warp as wp

    from decafsim.data.actions import sample_episode
    from decafsim.data.episode import EpisodeRunner, SimConfig
    from decafsim.data.volumetric_episode import VolumetricEpisodeRunner

    cfg = SimConfig(frames=args.frames, resolution=args.resolution, crop_size=min(args.resolution, 224),
                    substeps=substeps, iterations=iterations, volumetric=args.volumetric)
    runner = (VolumetricEpisodeRunner if args.volumetric else EpisodeRunner)(cfg, batch_size=args.batch, device=args.device)
    params = [sample_episode(0, i) for i in range(args.batch)]
    runner.simulate(runner.references(params[:1]))  # compile / load kernels
    t0 = time.perf_counter()
    refs = runner.references(params)
    tr0 = t1 = time.perf_counter()
    host = {}
    if args.volumetric:  # the host's share of the solve stage: each episode's rest shape and the model's update
        from decafsim.sim.volumetric_rest import set_volumetric_rest

        tr = time.perf_counter()
        rests = runner.rest_shapes(refs)
        set_volumetric_rest(runner.model, rests + [rests[0]] * (runner.batch_size - len(rests)))
        host["rest_shapes"] = round(1e3 * (time.perf_counter() - tr) / (args.batch * args.frames), 3)
    t1 = time.perf_counter()
    deformed = runner.simulate(refs)
    wp.synchronize_device(runner.device)
    t2 = time.perf_counter()
    import cProfile
    import pstats

    from decafsim.data.dataset.writer import write_episode_folder

    tmp = Path(tempfile.mkdtemp(prefix="bench_generate_stages_"))
    profile = cProfile.Profile()
    write_s = 0.0
    try:
        cpu0 = time.process_time()
        profile.enable()
        for p, r, d in zip(params, refs, deformed):
            result = runner.label(p, r, d)
            tw = time.perf_counter()
            write_episode_folder(tmp, result.index, labels=result.labels, images=result.images, meta=result.meta,
                                 compress=not args.no_compress, contact_sheet=False,
                                 content_sha256=result.meta.get("content_sha256"))  # as generate writes it
            write_s += time.perf_counter() - tw
        profile.disable()
        cpu_s = time.process_time() - cpu0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    t3 = time.perf_counter()
    frames = args.batch * args.frames
    gpu = {}
    if runner.device.is_cuda:
        n = min(len(params), 8)
        solve_ms, solve_top = _gpu_activity(lambda: runner.simulate(refs), frames)
        label_ms, label_top = _gpu_activity(lambda: [runner.label(p, r, d) for p, r, d in
                                                     zip(params[:n], refs[:n], deformed[:n])], n * args.frames)
        gpu = {"gpu_ms_per_frame": {"solve": solve_ms, "label": label_ms}, "gpu_top": {"solve": solve_top, "label": label_top}}
    stats = pstats.Stats(profile).stats  # (file, line, name) -> (calls, primitive, own s, cumulative s, callers)
    top = sorted(stats.items(), key=lambda kv: -kv[1][2])[:15]
    # the label + write stages' host work a GPU worker pays too. CUDA: the process's CPU time (launches and copies
    # included, blocking waits not). CPU: their own time less Warp's kernel runs and mesh builds / refits (there CPU
    # kernels run on the host; on CUDA they are the GPU's) and fsync (the disk's), from the profile
    import inspect

    mesh = {(inspect.getsourcefile(f), inspect.getsourcelines(f)[1]) for f in (wp.Mesh.__init__, wp.Mesh.refit)}
    device_side = sum(v[2] for k, v in stats.items() if (k[0].endswith("context.py") and k[2] == "invoke")
                      or (k[0], k[1]) in mesh or k[2] == "<built-in method posix.fsync>")
    host_s = cpu_s if runner.device.is_cuda else sum(v[2] for v in stats.values()) - device_side
    host_ms = 1e3 * host_s / frames
    host_top = [{"function": f"{Path(k[0]).name}:{k[1]}({k[2]})", "calls": v[0], "own_ms_per_frame": round(v[2] * 1e3 / frames, 3)}
                for k, v in top]
    return {"case": "stages", "head": _head(args), "device": args.device, "device_name": _device_name(args.device), "workers": 1,
            "batch": args.batch, "resolution": args.resolution, "frames": frames, "substeps": substeps,
            "iterations": iterations, "reference_s": round(tr0 - t0, 3), "simulate_s": round(t2 - t1, 3),
            "label_render_s": round(t3 - t2 - write_s, 3), "write_s": round(write_s, 3), "compress": not args.no_compress,
            "deflater": _deflater(), "refit_streams": _refit_streams(args.device),
            "simulate_frames_per_s": round(frames / (t2 - t1), 1),
            "frames_per_s": round(frames / (t3 - t0 - (t1 - tr0)), 2),  # the stages, without the rest shapes' timing
            "host_ms_per_frame": {"reference": round(1e3 * (tr0 - t0) / frames, 3), **host,
                                  "label_write": round(host_ms, 3)},
            "host_top": host_top, **gpu}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--resolution", type=int, default=224)
    parser.add_argument("--solver", nargs="+", default=["10x10", "5x5"], help="substeps x iterations settings")
    parser.add_argument("--stages", action="store_true", help="also time the stages of one batch")
    parser.add_argument("--volumetric", action="store_true",
                        help="the skull-backed volumetric head (decafsim generate --volumetric) instead of the surface head")
    parser.add_argument("--no-compress", action="store_true")
    parser.add_argument("--cuda-sync", choices=("spin", "blocking"), default=None,
                        help="how worker processes wait for the GPU (sets DECAFSIM_CUDA_SYNC; default: the environment's, "
                             "else blocking)")
    parser.add_argument("--cuda-mps", choices=("auto", "on", "off"), default="auto",
                        help="several workers on CUDA share the GPU through a private MPS daemon (generate's cuda_mps)")
    parser.add_argument("--gpus", default=None, help="with --device cuda: GPUs to spread the workers over, e.g. 0,2 "
                                                     "(default: every visible GPU)")
    parser.add_argument("--ray", default=None, metavar="ADDRESS",
                        help="run Ray tasks ('auto': a running cluster, else a local one) instead of --workers processes")
    parser.add_argument("--ray-tasks-per-gpu", type=int, default=1, help="with --ray on CUDA: tasks sharing each GPU")
    parser.add_argument("--json", default=None, help="write the records to this JSON file")
    args = parser.parse_args(argv)
    if args.cuda_sync is not None:  # read by the worker processes generate() spawns
        os.environ["DECAFSIM_CUDA_SYNC"] = args.cuda_sync
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    records = []
    for setting in args.solver:
        s, i = (int(x) for x in setting.lower().split("x"))
        for w in (args.workers[:1] if args.ray else args.workers):
            records.append(run_generate(args, w, s, i))
            print(json.dumps(records[-1]), flush=True)
        if args.stages:
            records.append(run_stages(args, s, i))
            print(json.dumps(records[-1]), flush=True)
    print(f"\n{'case':8} {'head':10} {'device':10} {'workers':>7} {'batch':>5} {'solver':>7} {'frames':>6} {'frames/s':>9}")
    for r in records:
        print(f"{r['case']:8} {r['head']:10} {r['device']:10} {r['workers']:>7} {r['batch']:>5} {r['substeps']}x{r['iterations']:<5} "
              f"{r['frames']:>6} {r['frames_per_s']:>9.2f}")
    if args.json:
        out = {"benchmark": "bench_generate", "python": sys.version.split()[0], "warp": wp.__version__,
               "platform": platform.platform(), "records": records}
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
