"""Where the workers of ``decafsim generate`` run: GPUs of one host, MPS daemons, Ray resources.

Pure logic, no CUDA: :func:`select_gpus` turns ``--device`` / ``--gpus`` and the number of visible
GPUs into the GPU list (or an error), :func:`mps_daemons` gives the environment of one private MPS
daemon per GPU, :func:`place_workers` the device and environment of each worker process, and
:func:`ray_task_resources` what one Ray task asks for.

Workers go round robin over the GPUs (worker ``k`` on ``gpus[k % len(gpus)]``): every GPU carries
``workers // G`` or one more, and any prefix of the workers is spread as evenly, which matters
because ``generate`` starts only ``min(workers, batches)`` processes and a pool may replace a
worker that exits (its index wraps around). The workers take batches from one shared queue, so a
faster GPU (or one whose workers wait less) simply computes more batches. Where an episode is
computed never changes its content (it depends only on the run seed, its index and the settings:
:func:`decafsim.data.actions.episode_seed`), so every placement gives the same dataset.

Inside a worker the GPU is always Warp's ``cuda:0``: without MPS the worker's
``CUDA_VISIBLE_DEVICES`` names its one GPU; with a private daemon per GPU the daemon is started
with ``CUDA_VISIBLE_DEVICES`` of its GPU and its clients leave the variable unset (NVIDIA's MPS
guide: a client sees the devices of its daemon); under a daemon of the user's own
(``CUDA_MPS_PIPE_DIRECTORY`` or the system one) nothing is changed and the worker uses
``cuda:<index>``.
"""

from dataclasses import dataclass, field

from ..errors import SceneError

__all__ = [
    "MAX_TASKS_PER_GPU",
    "RAY_RESOURCE_UNIT",
    "WorkerPlacement",
    "gpu_tokens",
    "mps_daemons",
    "parse_gpus",
    "place_workers",
    "ray_task_resources",
    "select_gpus",
    "workers_per_gpu",
]

MPS_USER = "user"
"""``place_workers(mps=...)``: the workers are clients of an MPS daemon the user runs (environment unchanged)."""


@dataclass(frozen=True)
class WorkerPlacement:
    """Where worker process ``worker`` runs.

    Attributes:
        worker: index of the worker (start order). gpu: index of its GPU among the GPUs visible to
            the driver (Warp's ``cuda:<gpu>`` there), None on the CPU.
        device: the Warp device the worker passes to the solver ("cpu", "cuda:0", ...).
        env: environment variables the worker sets before CUDA starts; a value None removes the variable.
    """

    worker: int
    gpu: int | None
    device: str
    env: dict = field(default_factory=dict)


def parse_gpus(text) -> tuple | None:
    """``--gpus 0,2`` -> (0, 2); None or "" -> None (every visible GPU).

    Raises:
        SceneError: an entry that is not an integer >= 0, or the same GPU twice.
    """
    if text is None or (isinstance(text, str) and not text.strip()):
        return None
    items = [s.strip() for s in text.split(",")] if isinstance(text, str) else [text] if isinstance(text, int) else list(text)
    try:
        gpus = tuple(int(s) for s in items)
    except (TypeError, ValueError):
        raise SceneError(f"--gpus {text!r}: expected GPU indices separated by commas, e.g. --gpus 0,2") from None
    bad = [g for g in gpus if g < 0]
    if bad or not gpus:
        raise SceneError(f"--gpus {text!r}: GPU indices must be >= 0 (got {list(gpus)})")
    twice = sorted({g for g in gpus if gpus.count(g) > 1})
    if twice:
        raise SceneError(f"--gpus {text!r} names GPU {', '.join(map(str, twice))} twice; list each GPU once")
    return gpus


def select_gpus(device, gpus, visible: int) -> tuple | None:
    """The GPUs a run uses -> a tuple of visible indices, or None for the CPU.

    Args:
        device: ``--device``: "cpu", "cuda" (every visible GPU unless ``gpus``) or "cuda:K" (GPU K).
        gpus: ``--gpus`` as :func:`parse_gpus` takes it (indices among the visible GPUs), or None.
        visible: number of CUDA devices visible to this process (0 without a driver).

    Raises:
        SceneError (one line): ``gpus`` with a CPU device or with ``cuda:K``, an index that is not
            visible, a duplicate, or a CUDA device where none is visible.
    """
    device = str(device or "cpu")
    chosen = parse_gpus(gpus)
    if not device.startswith("cuda"):
        if chosen is not None:
            raise SceneError(f"--gpus {','.join(map(str, chosen))} needs --device cuda (got --device {device})")
        return None
    if device != "cuda":
        try:
            index = int(device.split(":", 1)[1])
        except (IndexError, ValueError):
            raise SceneError(f"--device {device!r}: expected cpu, cuda or cuda:K") from None
        if chosen is not None:
            raise SceneError(f"--device {device} names one GPU and --gpus {','.join(map(str, chosen))} others; "
                             "pass --device cuda with --gpus")
        chosen = (index,)
    if int(visible) < 1:
        raise SceneError(f"--device {device}: no CUDA device is visible to this process (CUDA_VISIBLE_DEVICES, driver)")
    if chosen is None:
        return tuple(range(int(visible)))
    missing = [g for g in chosen if g >= int(visible)]
    if missing:
        raise SceneError(f"GPU {', '.join(map(str, missing))} is not visible: this process sees {int(visible)} "
                         f"(indices 0..{int(visible) - 1}); pick --gpus among them")
    return chosen


def gpu_tokens(gpus, cuda_visible_devices: str | None) -> dict:
    """GPU index (as the driver sees it) -> the entry of ``CUDA_VISIBLE_DEVICES`` that names it for a
    child process: the driver's own entry where it sets the variable (an index or a UUID), else the index."""
    entries = [s.strip() for s in cuda_visible_devices.split(",")] if cuda_visible_devices else None
    out = {}
    for g in gpus:
        if entries is not None and g >= len(entries):
            raise SceneError(f"GPU {g} is not among CUDA_VISIBLE_DEVICES={cuda_visible_devices!r}")
        out[int(g)] = entries[g] if entries is not None else str(int(g))
    return out


def workers_per_gpu(gpus, workers: int) -> dict:
    """GPU index -> number of workers :func:`place_workers` puts there (round robin: they differ by at most 1)."""
    gpus = tuple(gpus)
    return {g: int(workers) // len(gpus) + (k < int(workers) % len(gpus)) for k, g in enumerate(gpus)}


def mps_daemons(gpus, cuda_visible_devices: str | None) -> dict:
    """GPU index -> the environment variables of its private MPS control daemon: the daemon sees only
    that GPU (``CUDA_VISIBLE_DEVICES``), so its clients' ``cuda:0`` is it."""
    return {g: {"CUDA_VISIBLE_DEVICES": token} for g, token in gpu_tokens(gpus, cuda_visible_devices).items()}


def place_workers(gpus, workers: int, *, mps=None, cuda_visible_devices: str | None = None) -> list:
    """Device and environment of each of ``workers`` worker processes -> [WorkerPlacement].

    Args:
        gpus: GPU indices (:func:`select_gpus`), or None / () for CPU workers.
        workers: number of worker processes >= 1.
        mps: None (no MPS: each worker's ``CUDA_VISIBLE_DEVICES`` is its GPU), :data:`MPS_USER` (the
            user's daemon: no change, device ``cuda:<gpu>``), or {gpu: pipe folder} of the private
            daemons (:func:`mps_daemons`): the worker is that daemon's client.
        cuda_visible_devices: the driver's ``CUDA_VISIBLE_DEVICES`` (None: unset).

    Raises:
        SceneError: ``workers`` < 1, or a private daemon missing for a GPU.
    """
    if int(workers) < 1:
        raise SceneError(f"workers {workers} must be >= 1")
    if not gpus:
        return [WorkerPlacement(k, None, "cpu") for k in range(int(workers))]
    gpus = tuple(int(g) for g in gpus)
    tokens = gpu_tokens(gpus, cuda_visible_devices)
    if isinstance(mps, dict):
        missing = [g for g in gpus if g not in mps]
        if missing:
            raise SceneError(f"no MPS daemon for GPU {', '.join(map(str, missing))}")
    placements = []
    for k in range(int(workers)):
        g = gpus[k % len(gpus)]
        if mps == MPS_USER:
            placements.append(WorkerPlacement(k, g, f"cuda:{g}"))
        elif isinstance(mps, dict):
            pipe = mps[g]
            env = {"CUDA_MPS_PIPE_DIRECTORY": pipe, "CUDA_MPS_LOG_DIRECTORY": f"{pipe}/log", "CUDA_VISIBLE_DEVICES": None}
            placements.append(WorkerPlacement(k, g, "cuda:0", env))
        elif mps is None:
            placements.append(WorkerPlacement(k, g, "cuda:0", {"CUDA_VISIBLE_DEVICES": tokens[g]}))
        else:
            raise SceneError(f"mps {mps!r} must be None, {MPS_USER!r} or a dict of pipe folders")
    return placements


RAY_RESOURCE_UNIT = 1e-4
"""Ray counts resources in units of 1e-4 (a fraction is rounded to it): a GPU share is rounded down
to it, so that ``k`` tasks of ``1/k`` GPU each do fit on one GPU."""

MAX_TASKS_PER_GPU = 100
"""Most Ray tasks per GPU: beyond it a share rounded to :data:`RAY_RESOURCE_UNIT` fits more tasks than asked."""


def ray_task_resources(device, *, tasks_per_gpu: int = 1, cpus_per_task: float = 1.0) -> dict:
    """The resources one Ray task of ``generate`` asks for -> {"num_cpus": c, "num_gpus": g}.

    On a CUDA device ``g`` = 1 / ``tasks_per_gpu`` rounded down to :data:`RAY_RESOURCE_UNIT`, so Ray
    puts exactly ``tasks_per_gpu`` tasks on each GPU (they share it, as worker processes do on one
    host); on the CPU ``g`` = 0.

    Raises:
        SceneError: ``tasks_per_gpu`` outside 1..:data:`MAX_TASKS_PER_GPU`, ``cpus_per_task`` <= 0, or
            a ``cuda:K`` device (Ray chooses the GPU of each task: pass ``cuda``).
    """
    device = str(device or "cpu")
    if not 1 <= int(tasks_per_gpu) <= MAX_TASKS_PER_GPU:
        raise SceneError(f"tasks per GPU {tasks_per_gpu} must be in 1..{MAX_TASKS_PER_GPU}")
    if not float(cpus_per_task) > 0:
        raise SceneError(f"CPUs per Ray task {cpus_per_task} must be > 0")
    if device.startswith("cuda") and device != "cuda":
        raise SceneError(f"--device {device} with --ray: Ray assigns each task its GPU; pass --device cuda")
    if not device.startswith("cuda"):
        return {"num_cpus": float(cpus_per_task), "num_gpus": 0}
    units = round(1 / RAY_RESOURCE_UNIT) // int(tasks_per_gpu)
    return {"num_cpus": float(cpus_per_task), "num_gpus": round(units * RAY_RESOURCE_UNIT, 4)}
