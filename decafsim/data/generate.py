"""Synthetic dataset generation at scale: per-episode seeds, worker processes or Ray, resume.

``generate(out, episodes=N, seed=S, ...)`` writes episodes ``0 .. N-1`` of the run seeded
``S`` into a dataset folder (docs/dataset.md) that one :class:`decafsim.data.dataset.EpisodeWriter`
in this process owns (lock, manifest); the episodes themselves are computed by
:class:`decafsim.data.episode.EpisodeRunner` in this process (``workers=1``), in ``workers`` spawned
processes, which write their episode folders themselves
(:func:`decafsim.data.dataset.writer.write_episode_folder`) and return only the manifest entries, or
as Ray tasks (``ray="auto"`` or a cluster address, :mod:`decafsim.data.ray_tasks`), which write
their episodes into the dataset folder (a path every node shares) and return only the entries as
well. On CUDA the worker processes spread over every visible GPU, or over ``gpus``, round robin,
with one MPS daemon per GPU (:mod:`decafsim.data.placement`). Episode ``i`` depends only on
``(S, i)`` and the :class:`~decafsim.data.episode.SimConfig` (:func:`decafsim.data.actions.episode_seed`),
so the dataset is the same whatever the worker count, GPUs, nodes, batch size or order of completion.

Resume: an episode is published with one atomic rename; the manifest is rewritten after each
batch of episodes; an interrupted run (Ctrl-C, kill -9) leaves only complete episodes plus a
``.partial`` folder that the next writer deletes. ``resume=True`` keeps the complete episodes that
still verify (listed ones: every file's sha256 as the manifest records it; a folder the manifest
missed: its arrays and episode.json against their own digests), deletes and recomputes the ones
that do not (one line each on stderr), and computes the rest; the generator parameters must match
the stored ones. The episode files are the same bytes whatever was interrupted.

Checksums: each episode's ``episode.json`` carries ``content_sha256``
(:func:`decafsim.data.dataset.content_digest`, over the array bytes); :func:`dataset_digest` hashes the
arrays themselves as they load, so it compares two runs (or a copy) by content, independently of
the npz containers and of any stored checksum.
"""

import contextlib
import multiprocessing as mp
import os
import time
import warnings
from dataclasses import dataclass

from . import _cuda_mps, placement
from .actions import alternate_side, sample_episode
from .episode import EpisodeRunner, SimConfig
from ..errors import DatasetError, SceneError

__all__ = ["GenerateResult", "generate", "generator_params", "dataset_digest", "batches"]


@dataclass
class GenerateResult:
    """What :func:`generate` did.

    Attributes:
        root: dataset folder; episodes: episodes requested; written: episodes computed now;
        skipped: episodes already complete (resume); frames: frames written now;
        seconds: wall time [s]; frames_per_s: frames written now per second of wall time;
        cuda_mps: whether the workers ran under private CUDA MPS daemons (one per GPU);
        regenerated: ids of episodes found on disk that failed verification on resume, deleted and
            computed again (counted in ``written``);
        gpus: indices of the GPUs the workers ran on (visible to this process; empty on the CPU and on Ray);
        nodes: Ray node ids that computed episodes now (empty without Ray).
    """

    root: str
    episodes: int
    written: int
    skipped: int
    frames: int
    seconds: float
    frames_per_s: float
    cuda_mps: bool = False
    regenerated: tuple = ()
    gpus: tuple = ()
    nodes: tuple = ()


def generator_params(seed: int, config: SimConfig, *, hand_side: str = "right", models=None) -> dict:
    """The manifest's generator parameters: everything that decides an episode's content (with ``models``,
    a :class:`decafsim.io.UserModels`, the FLAME / MANO / skull files' paths and sha256)."""
    from .. import __version__

    params = {"generator": "decafsim.data.generate", "seed": int(seed), "hand_side": hand_side, "sim": config.to_dict(),
              "decafsim_version": __version__}
    if models is not None:
        params["models"] = models.describe()
    return params


def idle_workers_note(workers: int, jobs: int, batch_size: int) -> str | None:
    """The warning :func:`generate` gives when there are fewer batches than workers (each worker
    process takes whole batches), else None."""
    if jobs >= workers:
        return None
    return (f"generate: {jobs} batch{'es' if jobs != 1 else ''} of up to {batch_size} episodes for {workers} workers: "
            f"{workers - jobs} would have nothing to do, so only {jobs} run; use batch_size <= "
            f"{max(1, jobs * batch_size // workers)} (--batch) or more episodes to use them all")


GPU_WORKERS_PER_CORE = 1.5
"""Worker processes per CPU core that :func:`single_gpu_worker_note` suggests on CUDA: under MPS a
worker's host work fills another's wait for its kernels (H100, 16 cores: 16 workers 1,101-1,249
labelled frames/s, 24 workers 1,336-1,415; benchmarks/README.md)."""


def single_gpu_worker_note(device, workers: int, jobs: int, cores: int | None = None) -> str | None:
    """The hint :func:`generate` gives when one process would drive a GPU through several batches
    (one worker kept an H100 ~10 % busy: ~150 labelled frames/s), else None."""
    if not str(device).startswith("cuda") or int(workers) != 1 or jobs < 2:
        return None
    suggested = max(2, min(jobs, round(GPU_WORKERS_PER_CORE * (cores or os.cpu_count() or 1))))
    return (f"generate: one worker drives the GPU through {jobs} batches and leaves it mostly idle (~150 labelled "
            f"frames/s on an H100); --workers {suggested} (~{GPU_WORKERS_PER_CORE:g} x the CPU cores, one batch each at "
            f"least) made ~1,300 there")


def batches(ids, size: int) -> list:
    """Consecutive groups of at most ``size`` episode ids."""
    ids = list(ids)
    return [ids[k:k + size] for k in range(0, len(ids), max(int(size), 1))]


# ---------------------------------------------------------------------------------- worker side
_RUNNER = {}


def _runner(config: SimConfig, batch_size: int, device, hand_side: str, models=None) -> EpisodeRunner:
    key = (config, batch_size, str(device), hand_side, models)
    if key not in _RUNNER:
        import warp as wp

        wp.config.log_level = wp.LOG_WARNING
        _RUNNER.clear()
        if config.volumetric:  # the skull-backed tet head (decafsim.data.volumetric_episode)
            from .volumetric_episode import VolumetricEpisodeRunner as cls
        else:
            cls = EpisodeRunner
        if models is None:
            _RUNNER[key] = cls(config, batch_size=batch_size, device=device, hand_side=hand_side)
        else:  # the user's FLAME head (its SSD map: decafsim.io.user_models) and MANO hand
            head = models.head()
            _RUNNER[key] = cls(config, batch_size=batch_size, device=device, head=head, hand_side=hand_side,
                               hand=models.hand(hand_side), stiffness=models.stiffness(head, device=device))
    return _RUNNER[key]


def iter_episodes(seed: int, ids, config: SimConfig, batch_size: int, device, hand_side: str, models=None):
    """The episodes ``ids`` of the run seeded ``seed``, computed in the calling process, one
    :class:`~decafsim.data.episode.EpisodeResult` at a time as each is labelled (``models``: None, or the
    :class:`decafsim.io.UserModels` whose FLAME head / MANO hand replace decafsim's own)."""
    runner = _runner(config, batch_size, device, hand_side, models)
    side = alternate_side if config.cheek_sides == "alternate" else (lambda i: None)
    return runner.iter_batch([sample_episode(seed, i, hand_side=hand_side, side=side(i)) for i in ids])


WRITE_THREADS = 1
"""Threads per process that write labelled episodes while the next ones are simulated and labelled
(deflate, sha256, file writes and fsync release the GIL); 0 writes in the computing thread."""


CUDA_BATCH = 128
"""Default batch on CUDA (``generate --batch``): episodes per solve. The block kernel needs >=
``decafsim.solvers.schedule.BLOCK_MIN_SCENES`` (64) scenes; on an H100 a solve of 128 kept the GPU 0.25 ms per
labelled frame, one of 64 0.43 (benchmarks/README.md; same solver)."""


def default_batch(batch, device, *, episodes=None, workers=1) -> int:
    """``batch``, or its default: 1 on CPU (and for ``device`` None), :data:`CUDA_BATCH` on CUDA; with ``episodes``, at
    most what gives each of ``workers`` processes a batch (``ceil(episodes / workers)``, at least 1)."""
    if batch is not None:
        return int(batch)
    if not str(device).startswith("cuda"):
        return 1
    if episodes is None:
        return CUDA_BATCH
    return max(1, min(CUDA_BATCH, -(-int(episodes) // max(1, int(workers)))))


def write_episodes(out, seed: int, ids, config: SimConfig, batch_size: int, device, hand_side: str, *,
                   compress: bool = True, contact_sheet: bool = True, write_threads: int | None = None,
                   on_written=None, generator: dict | None = None, models=None) -> list:
    """Compute the episodes ``ids`` and write each as a complete folder of the dataset ``out`` once it
    is labelled (the driver's EpisodeWriter owns the folder and registers the entries) -> their
    manifest entries, in the order of ``ids``.

    ``write_threads`` (None: :data:`WRITE_THREADS`) > 0 writes in that many background threads, at most 2 episodes per thread
    waiting, so the next episode is computed meanwhile; ``on_written(entry)`` is called in order as
    each episode is complete on disk. ``generator``: the parameters recorded in each episode.json
    (the driver's manifest ones; None: :func:`generator_params` of this run). ``models``: as :func:`iter_episodes`.
    """
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor

    from .dataset import format as fmt
    from .dataset.writer import write_episode_folder

    episodes_dir = os.path.join(os.fspath(out), fmt.EPISODES_DIR)
    entries = []
    if generator is None:
        generator = generator_params(seed, config, hand_side=hand_side, models=models)

    def write(r):
        return write_episode_folder(episodes_dir, r.index, labels=r.labels, images=r.images, meta=r.meta,
                                    compress=compress, contact_sheet=contact_sheet, generator=generator,
                                    content_sha256=r.meta.get("content_sha256"))

    def done(entry):
        entries.append(entry)
        if on_written is not None:
            on_written(entry)

    episodes = iter_episodes(seed, ids, config, batch_size, device, hand_side, models)
    write_threads = WRITE_THREADS if write_threads is None else int(write_threads)
    if write_threads <= 0:
        for r in episodes:
            done(write(r))
        return entries
    with ThreadPoolExecutor(max_workers=int(write_threads), thread_name_prefix="decafsim-write") as pool:
        pending = deque()
        try:
            for r in episodes:
                pending.append(pool.submit(write, r))
                while len(pending) > 2 * int(write_threads):  # bound the labelled episodes held in memory
                    done(pending.popleft().result())
            while pending:
                done(pending.popleft().result())
        finally:
            for f in pending:  # an error: let the queued writes finish (each publishes atomically) or not start
                f.cancel()
    return entries


WORKER_BLAS_THREADS = 1
"""BLAS / OpenMP threads of each worker process (``OMP_NUM_THREADS``, ``OPENBLAS_NUM_THREADS``,
``MKL_NUM_THREADS``, unless already set in the environment): numpy's OpenBLAS otherwise starts one
thread per core in every worker, K workers then hold K x cores threads that spin between calls (Ray
sets ``OMP_NUM_THREADS=1`` in its workers for the same reason)."""

_BLAS_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@contextlib.contextmanager
def _worker_env():
    """The environment spawned workers inherit: :data:`WORKER_BLAS_THREADS` for the variables not set."""
    added = [k for k in _BLAS_ENV if k not in os.environ]
    for k in added:
        os.environ[k] = str(int(WORKER_BLAS_THREADS))
    try:
        yield
    finally:
        for k in added:
            os.environ.pop(k, None)


_WORKER = {}  # the placement of this worker process (worker side)


def _worker_init(device, placements=None, counter=None):
    """Start of a worker process, before Warp creates its CUDA contexts: take the next placement
    (``placements[k % len]`` for the k-th worker started, ``counter`` a shared integer), set its
    environment (GPU, MPS daemon) and device; then let the contexts sleep instead of spin while
    waiting for the GPU (``DECAFSIM_CUDA_SYNC``, blocking by default: :mod:`decafsim.data._cuda_sync`)."""
    from . import _cuda_sync

    if placements:
        with counter.get_lock():
            k = counter.value
            counter.value += 1
        here = placements[k % len(placements)]
        for key, value in here.env.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
        device = here.device
        _WORKER["device"] = device
    if str(device).startswith("cuda") and _cuda_sync.requested():
        _cuda_sync.set_blocking_sync()


def _pool_task(args):
    job, out, options = args
    if "device" in _WORKER:  # this worker's own GPU
        job = (*job[:4], _WORKER["device"], *job[5:])
    return write_episodes(out, *job, **options)


def _visible_gpus() -> int:
    import warp as wp

    return int(wp.get_cuda_device_count())


def gpu_note(gpus, workers: int) -> str | None:
    """The warning :func:`generate` gives when fewer workers than GPUs run, else None."""
    if gpus is None or len(gpus) <= int(workers):
        return None
    used = ", ".join(map(str, gpus[:int(workers)]))
    return (f"generate: {workers} worker{'s' if int(workers) != 1 else ''} for {len(gpus)} GPUs: only GPU {used} "
            f"computes; use --workers >= {len(gpus)} (and episodes >= workers x batch) to use them all")


# ---------------------------------------------------------------------------------- driver
class _NoBar:
    def update(self, n):
        pass

    def close(self):
        pass


def _progress(total, enabled, volumetric=False):
    try:
        from tqdm import tqdm
    except ImportError:  # the GPU machines may have only warp + numpy
        return _NoBar()
    return tqdm(total=total, unit="frame", desc="generate volumetric" if volumetric else "generate", disable=not enabled,
                smoothing=0.1, dynamic_ncols=True)


def generate(out, *, episodes: int, seed: int = 0, config: SimConfig | None = None, workers: int = 1,
             ray: str | None = None, resume: bool = False, device=None, batch_size: int = 1, hand_side: str = "right",
             progress: bool = True, contact_sheet: bool = True, compress: bool = True, after_episode=None,
             cuda_mps: str = "auto", gpus=None, ray_tasks_per_gpu: int = 1, ray_cpus_per_task: float = 1.0,
             models=None) -> GenerateResult:
    """Generate episodes ``0 .. episodes-1`` into the dataset folder ``out``.

    Args:
        out: dataset folder (created). It must be new or empty unless ``resume``.
        episodes: number of episodes N >= 1; seed: run seed >= 0.
        config: frames, fps, resolution, crop size, solver settings (:class:`SimConfig`).
        workers: worker processes (1 = this process). ray: None, "auto" (connect to a running
            cluster, or start a local one) or a cluster address; uses Ray tasks instead of processes,
            which write into ``out``: a path every node of the cluster shares.
        resume: keep the complete episodes that verify, recompute those that fail (one line each on
            stderr) and compute the rest.
        device: Warp device of the workers: "cpu", "cuda" (every visible GPU, or ``gpus``) or "cuda:K".
        gpus: None, or the indices of the GPUs to use ("0,2" or a sequence; among those visible here):
            the worker processes go round robin over them, one MPS daemon per GPU
            (:mod:`decafsim.data.placement`); one worker runs on the first.
        ray_tasks_per_gpu, ray_cpus_per_task: with ``ray`` on CUDA each task asks for
            1 / ``ray_tasks_per_gpu`` of a GPU (so that many share one) and ``ray_cpus_per_task`` CPUs.
        batch_size: episodes solved as scenes of one Model per worker call.
        progress: show a progress bar (frames, rate, ETA).
        contact_sheet, compress: passed to :class:`decafsim.data.dataset.EpisodeWriter`.
        after_episode: None, or called with (``out``, episode id) after each episode is written in this
            process (``decafsim generate --usd`` writes the episode's USD stage there,
            :func:`decafsim.usd.write_episode`).
        cuda_mps: worker processes (``workers`` > 1) on a CUDA ``device`` run under a private CUDA MPS
            daemon, so their kernels share the GPU instead of time-slicing it: ``auto`` where one
            starts and serves a context (else a warning), ``on`` (required), ``off``
            (:mod:`decafsim.data._cuda_mps`); one daemon per GPU. Ignored on the CPU, with one worker
            and on Ray (a node runs its own MPS daemon, if any).
        models: None (decafsim's head and hand), or a :class:`decafsim.io.UserModels`: episodes in the
            topologies of the user's FLAME head and / or MANO hand (every worker loads the files; on
            Ray they must be at the same path on every node). Recorded in the generator parameters.
            With ``config.volumetric`` (the skull-backed tet head, :mod:`decafsim.data.volumetric_episode`)
            only a MANO hand applies.

    Raises:
        DatasetError: ``out`` holds a dataset and ``resume`` is False, it holds a run with other
            generator parameters, or its manifest is unreadable (the message names
            ``decafsim dataset-check --repair``).
        SceneError: bad counts or settings; ``config.volumetric`` with a FLAME head; ``gpus`` with a CPU
            device, with Ray, naming a GPU that is not visible or one twice; ``cuda_mps="on"`` without a CUDA
            device and worker processes, or where no MPS daemon starts.
    """
    from .dataset import EpisodeWriter
    from .dataset import format as fmt

    config = config or SimConfig()
    if int(episodes) < 1 or int(seed) < 0 or int(workers) < 1 or int(batch_size) < 1:
        raise SceneError(f"generate: episodes {episodes} >= 1, seed {seed} >= 0, workers {workers} >= 1 and "
                         f"batch_size {batch_size} >= 1 are required")
    if config.volumetric and models is not None and models.head_model is not None:
        raise SceneError("generate: --volumetric simulates decafsim's own head (its shipped tet mesh between skin and "
                         "skull) and does not take --head-model / --skull; drop one of them")
    if cuda_mps not in _cuda_mps.SETTINGS:
        raise SceneError(f"generate: cuda_mps {cuda_mps!r} must be one of {_cuda_mps.SETTINGS}")
    cuda_workers = str(device).startswith("cuda") and int(workers) > 1 and ray is None
    if cuda_mps == "on" and not cuda_workers:
        raise SceneError(f"cuda_mps='on' (--cuda-mps on) shares one GPU among worker processes: it needs a CUDA device and "
                         f"workers > 1 without Ray (got device {device!r}, workers {workers}, ray {ray!r})")
    if ray is not None:
        if gpus is not None:
            raise SceneError("--gpus does not apply to --ray: Ray assigns each task its GPU (--ray-tasks-per-gpu sets the share)")
        resources = placement.ray_task_resources(device, tasks_per_gpu=ray_tasks_per_gpu, cpus_per_task=ray_cpus_per_task)
        gpu_list = None
    else:
        cuda = str(device).startswith("cuda")
        gpu_list = placement.select_gpus(device, gpus, _visible_gpus() if cuda else 0)
    out = os.fspath(out)
    if not resume and os.path.exists(os.path.join(out, fmt.MANIFEST_FILE)):
        raise DatasetError(f"{out} already holds a dataset; pass --resume to finish it or choose a new folder")
    t0 = time.perf_counter()
    writer = EpisodeWriter(out, generator_params=generator_params(seed, config, hand_side=hand_side, models=models),
                           contact_sheet=contact_sheet, compress=compress)
    written = frames = 0
    used_mps = False
    nodes = set()
    gpus_used = ()
    try:
        todo = [i for i in range(int(episodes)) if not writer.has_episode(i)]
        skipped = int(episodes) - len(todo)
        jobs = [(int(seed), ids, config, int(batch_size), device, hand_side) for ids in batches(todo, batch_size)]
        if config.volumetric and todo and (ray is not None or int(workers) > 1):
            from .volumetric_episode import prepare_volumetric

            prepare_volumetric()  # the rest-shape operators' cache, once here rather than in every worker at once
        bar = _progress(len(todo) * config.frames, progress and bool(todo), volumetric=config.volumetric)

        def published(ids):
            nonlocal written, frames
            for i in ids:
                if after_episode is not None:
                    after_episode(out, i)
                written += 1
                frames += config.frames
                bar.update(config.frames)

        def registered(result):  # a Ray task's entries: its episodes are on disk
            writer.add_episodes(result["entries"])
            nodes.add(result["node"])
            published([e["id"] for e in result["entries"]])

        options = {"compress": compress, "contact_sheet": contact_sheet, "generator": writer.manifest["generator"]}
        if models is not None:
            options["models"] = models
        try:
            if not jobs:
                pass
            elif ray is not None:
                from .ray_tasks import run_on_ray

                run_on_ray(jobs, ray, out, options, resources, registered, write_episodes)
            elif int(workers) == 1:  # computed here, written by a background thread while the next is computed
                note = single_gpu_worker_note(device, int(workers), len(jobs)) or gpu_note(gpu_list, 1)
                if note:
                    warnings.warn(note, stacklevel=2)
                if gpu_list is not None:
                    gpus_used = gpu_list[:1]
                    jobs = [(*job[:4], f"cuda:{gpu_list[0]}", *job[5:]) for job in jobs]
                for job in jobs:
                    writer.add_episodes(write_episodes(out, *job, **options, on_written=lambda e: published([e["id"]])))
            else:  # the workers write their episode folders; this process registers them
                from . import _cuda_sync

                _cuda_sync.requested()  # a bad DECAFSIM_CUDA_SYNC fails here, not in every worker's initializer
                processes = min(int(workers), len(jobs))
                for note in (idle_workers_note(int(workers), len(jobs), int(batch_size)), gpu_note(gpu_list, processes)):
                    if note:
                        warnings.warn(note, stacklevel=2)
                ctx = mp.get_context("spawn")
                used = gpu_list[:processes] if gpu_list is not None else None
                daemons = placement.mps_daemons(used, os.environ.get("CUDA_VISIBLE_DEVICES")) if used else {}
                mps = _cuda_mps.for_gpus(cuda_mps if cuda_workers else "off", os.path.join(out, fmt.MPS_RECORD_FILE), daemons)
                with mps as pipes:
                    used_mps = isinstance(pipes, dict)
                    places = placement.place_workers(used, processes, mps=placement.MPS_USER if pipes == "user" else pipes,
                                                     cuda_visible_devices=os.environ.get("CUDA_VISIBLE_DEVICES"))
                    gpus_used = tuple(used or ())
                    with _worker_env(), ctx.Pool(processes=processes, initializer=_worker_init,
                                                 initargs=(device, places, ctx.Value("i", 0))) as pool:
                        for entries in pool.imap_unordered(_pool_task, [(job, out, options) for job in jobs]):
                            writer.add_episodes(entries)
                            published([e["id"] for e in entries])
        finally:
            bar.close()
    finally:
        writer.close()
    seconds = time.perf_counter() - t0
    return GenerateResult(root=out, episodes=int(episodes), written=written, skipped=skipped, frames=frames,
                          seconds=seconds, frames_per_s=frames / seconds if seconds > 0 else 0.0, cuda_mps=used_mps,
                          regenerated=tuple(eid for eid, _ in writer.discarded if eid < int(episodes)), gpus=tuple(gpus_used),
                          nodes=tuple(sorted(nodes)))


def dataset_digest(root) -> str:
    """sha256 of a dataset's episode ids and arrays as loaded (:func:`decafsim.data.dataset.dataset_digest`):
    equal digests mean the same episodes with the same arrays; a corrupted copy differs or raises
    DatasetError naming the file that cannot be decoded."""
    from .dataset import dataset_digest as digest

    return digest(root)
