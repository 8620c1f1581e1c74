"""``generate(ray=...)``: Ray tasks that compute and write their own episodes into the dataset folder.

The dataset folder must be a path that every node of the cluster mounts at the same place (NFS,
a cluster file system, a shared volume; docs/generate.md). Each task (:func:`write_batch`) asks Ray
for its resources (:func:`decafsim.data.placement.ray_task_resources`: ``num_cpus``, a fraction of a
GPU when several tasks share one), simulates, renders and labels its batch of episodes and writes
each one as soon as it is labelled, atomically and checksummed as
:func:`decafsim.data.dataset.writer.write_episode_folder` does. It returns only the manifest entries
of its episodes (ids, frame counts, every file's sha256 and size) and a few numbers: no array goes
back to the driver, whose :class:`~decafsim.data.dataset.EpisodeWriter` only registers the entries
and rewrites the manifest (:func:`run_on_ray`).

Retries: Ray runs a task again when its worker process dies or its node leaves the cluster
(:data:`MAX_RETRIES`). A task may therefore run more than once, even at the same time on two nodes
(a node that lost contact but still runs): each attempt writes into a staging folder of its own
(``episodes/.ray-XXXX.partial/``, on the same file system) and publishes an episode with one
``rename`` to its final name. An episode that is already there (an earlier attempt published it)
is kept when it matches its own digests (the same content, since an episode depends only on the
seed, its index and the settings) and not computed again; one that fails them is deleted and
computed again. The staging folder of an attempt that was killed is deleted by the next writer
that opens the folder (``--resume``).
"""

import os
import shutil
import socket
import time
import uuid

from ..errors import DatasetError, DecafsimError

__all__ = ["MAX_RETRIES", "STAGING_PREFIX", "connect", "remove_staging", "run_on_ray", "write_batch"]

MAX_RETRIES = 3
"""Times Ray runs a task again after its worker process died or its node left (Ray's ``max_retries``);
an error the task raises itself (a bad setting, a folder the node cannot see) is not retried."""

STAGING_PREFIX = ".ray-"
"""Name start of a task attempt's staging folder in ``episodes/`` (it ends in ``.partial``)."""

_PREPARED = set()


def _prepare_process(device):
    """Once per Ray worker process, before Warp makes its CUDA contexts: blocking waits on CUDA
    (``DECAFSIM_CUDA_SYNC``), as the worker processes of :func:`decafsim.data.generate.generate` wait."""
    if str(device) not in _PREPARED:
        from . import _cuda_sync

        if str(device).startswith("cuda") and _cuda_sync.requested():
            _cuda_sync.set_blocking_sync()
        _PREPARED.add(str(device))


def _node():
    """The Ray node id of this worker (the host name outside Ray: a direct call)."""
    try:
        import ray
    except ImportError:
        return socket.gethostname()
    return ray.get_runtime_context().get_node_id() if ray.is_initialized() else socket.gethostname()


def _kept_entry(final, eid, generator):
    """The manifest entry of a complete episode folder already on disk when it matches its own
    digests, else None (the folder is deleted: it is computed again)."""
    from .dataset.integrity import unlisted_episode_problem
    from .dataset.writer import _discard_folder, _folder_entry

    meta, problem = unlisted_episode_problem(final, eid)
    if problem is None and generator is not None and meta.get("generator") not in (None, generator):
        raise DatasetError(f"{final}: written with generator parameters {meta.get('generator')}, not {generator} "
                           "(another run's episode); move it out or write to a new folder")
    if problem is not None:
        _discard_folder(final)
        return None
    return _folder_entry(eid, final)


def _publish(staging_episodes, episodes_dir, entry, generator):
    """Move a written episode from the staging folder to its final name -> its manifest entry (the
    entry of the folder already there, if another attempt published it first)."""
    name = os.path.basename(entry["folder"])
    final = os.path.join(episodes_dir, name)
    try:
        os.rename(os.path.join(staging_episodes, name), final)
        return entry
    except OSError as exc:
        kept = _kept_entry(final, int(entry["id"]), generator) if os.path.isdir(final) else None
        if kept is not None:
            return kept
        raise DatasetError(f"{final}: could not publish episode {entry['id']} ({exc})") from exc


def write_batch(out, job, options, write) -> dict:
    """A Ray task: compute the episodes of ``job`` and write each into the dataset folder ``out``.

    Args:
        out: absolute path of the dataset folder, the same on every node (the driver created it).
        job: (seed, episode ids, SimConfig, batch size, device, hand side), as
            :func:`decafsim.data.generate.write_episodes` takes them.
        options: ``compress``, ``contact_sheet`` and ``generator`` (the manifest's generator parameters).
        write: :func:`decafsim.data.generate.write_episodes` (passed by reference: computes and
            writes the episodes, calling ``on_written(entry)`` as each is on disk).

    Returns:
        {"entries": manifest entries in the order of the ids, "computed": episodes computed now,
        "kept": episodes an earlier attempt had published, "node": Ray node id, "seconds": wall time}:
        a few hundred bytes per episode.

    Raises:
        DatasetError: ``out`` is not visible on this node, or an episode cannot be published.
    """
    from .dataset import format as fmt

    t0 = time.perf_counter()
    seed, ids, config, batch_size, device, hand_side = job
    episodes_dir = os.path.join(os.fspath(out), fmt.EPISODES_DIR)
    if not os.path.isdir(episodes_dir):
        raise DatasetError(f"{episodes_dir} does not exist on Ray node {socket.gethostname()}: --out must be a shared "
                           "file system path that every node mounts at the same place")
    generator = options.get("generator")
    entries, todo = {}, []
    for eid in ids:
        final = os.path.join(episodes_dir, fmt.episode_folder(eid))
        kept = _kept_entry(final, int(eid), generator) if os.path.isdir(final) else None
        if kept is not None:
            entries[int(eid)] = kept
        else:
            todo.append(int(eid))
    if todo:
        _prepare_process(device)
        staging = os.path.join(episodes_dir, f"{STAGING_PREFIX}{uuid.uuid4().hex[:16]}{fmt.PARTIAL_SUFFIX}")
        staging_episodes = os.path.join(staging, fmt.EPISODES_DIR)
        os.makedirs(staging_episodes)
        try:
            def published(entry):
                entries[int(entry["id"])] = _publish(staging_episodes, episodes_dir, entry, generator)

            write(staging, seed, todo, config, batch_size, device, hand_side, on_written=published, **options)
        finally:
            shutil.rmtree(staging, ignore_errors=True)
    return {"entries": [entries[int(eid)] for eid in ids], "computed": len(todo), "kept": len(ids) - len(todo),
            "node": _node(), "seconds": round(time.perf_counter() - t0, 3)}


def remove_staging(out) -> int:
    """Delete the staging folders of task attempts that were killed (their node left) -> how many.
    Call it only when no task of the run is left (:func:`run_on_ray` does at its end)."""
    from .dataset import format as fmt

    episodes_dir = os.path.join(os.fspath(out), fmt.EPISODES_DIR)
    names = [n for n in os.listdir(episodes_dir) if n.startswith(STAGING_PREFIX) and n.endswith(fmt.PARTIAL_SUFFIX)]
    for name in names:
        shutil.rmtree(os.path.join(episodes_dir, name), ignore_errors=True)
    return len(names)


def connect(address):
    """Connect this process to Ray unless it is connected already: ``"auto"`` -> a running cluster
    (or a new local one), else the cluster at ``address``."""
    from .._optional import require

    ray = require("ray")
    if ray.is_initialized():
        return ray
    if address == "auto":
        try:
            ray.init(address="auto", include_dashboard=False, log_to_driver=False)
        except ConnectionError:
            ray.init(include_dashboard=False, log_to_driver=False)
    else:
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    return ray


def run_on_ray(jobs, address, out, options: dict, resources: dict, on_result, write, *, max_retries: int = MAX_RETRIES):
    """Run one :func:`write_batch` task per job on the Ray cluster at ``address`` and hand each
    task's result to ``on_result`` as it completes (the driver registers the entries).

    Args:
        jobs: [(seed, ids, config, batch size, device, hand side)]. out: the shared dataset folder.
        options: :func:`write_batch`'s. resources: ``num_cpus`` / ``num_gpus`` of each task
            (:func:`decafsim.data.placement.ray_task_resources`). write: :func:`write_batch`'s.

    Raises:
        The task's own DecafsimError (one line, as raised on the node); DatasetError when a task
        failed for good (its retries spent), naming the episodes and ``--resume``.
    """
    ray = connect(address)
    task = ray.remote(write_batch).options(**resources, max_retries=int(max_retries), retry_exceptions=False)
    out = os.path.abspath(os.fspath(out))
    pending = {task.remote(out, job, options, write): job for job in jobs}
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1)
        for ref in done:
            ids = pending.pop(ref)[1]
            try:
                result = ray.get(ref)
            except ray.exceptions.RayTaskError as exc:
                cause = getattr(exc, "cause", None)
                if isinstance(cause, DecafsimError):
                    raise type(cause)(str(cause)) from None
                raise DatasetError(f"the Ray task of episodes {ids[0]}..{ids[-1]} failed ({type(cause).__name__}: {cause}); "
                                   "the episodes written are kept: rerun with --resume") from exc
            except ray.exceptions.RayError as exc:
                raise DatasetError(f"the Ray task of episodes {ids[0]}..{ids[-1]} failed after {max_retries} retries "
                                   f"({type(exc).__name__}); the episodes written are kept: rerun with --resume") from exc
            on_result(result)
    remove_staging(out)
