"""generate --ray on Ray's own multi-node test cluster (3 nodes of 1 CPU): every task writes its own
episodes into the shared folder and returns only manifest entries; a node that leaves mid-run and a
driver killed with SIGKILL change nothing in the finished dataset (same digest as one process)."""

import json
import os
import pickle
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

ray = pytest.importorskip("ray", reason="ray (the 'data' extra) is needed for the Ray tests")

from decafsim.data import generate as gen
from decafsim.data import ray_tasks
from decafsim.data.dataset import check_dataset
from decafsim.data.dataset import format as fmt
from decafsim.data.episode import SimConfig
from decafsim.errors import DatasetError

# the smallest episodes the generator takes: 2 frames, 16 px images, one substep and iteration
CFG = SimConfig(frames=2, fps=30.0, resolution=16, crop_size=8, substeps=1, iterations=1)
EPISODES, SEED = 6, 7
CLI = ["--episodes", str(EPISODES), "--seed", str(SEED), "--frames", "2", "--resolution", "16", "--crop-size", "8",
       "--substeps", "1", "--iterations", "1", "--no-contact-sheet", "--quiet"]


@pytest.fixture(scope="module")
def cluster():
    """A head node and two worker nodes with one CPU each, this process connected as the driver."""
    from ray.cluster_utils import Cluster

    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    workers = [c.add_node(num_cpus=1) for _ in range(2)]
    ray.init(address=c.address, log_to_driver=False)
    c.wait_for_nodes()
    yield c, workers
    ray.shutdown()
    c.shutdown()


@pytest.fixture(scope="module")
def single(tmp_path_factory):
    """The single-process run with the same seed: its digest is the oracle."""
    out = tmp_path_factory.mktemp("ray") / "single"
    gen.generate(out, episodes=EPISODES, seed=SEED, config=CFG, workers=1, device="cpu", progress=False, contact_sheet=False)
    return out, gen.dataset_digest(out)


def _leaves(obj):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield k
            yield from _leaves(v)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            yield from _leaves(v)
    else:
        yield obj


def _no_staging(out):
    return [n for n in os.listdir(out / fmt.EPISODES_DIR) if fmt.parse_episode_folder(n) is None]


def test_tasks_write_their_episodes_and_return_no_arrays(cluster, single, tmp_path, monkeypatch):
    """Digest equal to the single-process run; episodes written on more than one node; what reached the
    driver is manifest entries of plain str / int / float (no ndarray), < 1.5 kB per episode pickled,
    against ~1000x that in the episode's arrays; no staging folder left, the dataset checks clean."""
    c, _ = cluster
    received = []
    real = ray_tasks.run_on_ray

    def spy(jobs, address, out, options, resources, on_result, write, **kw):
        return real(jobs, address, out, options, resources, lambda r: received.append(r) or on_result(r), write, **kw)

    monkeypatch.setattr(ray_tasks, "run_on_ray", spy)
    out = tmp_path / "ray"
    result = gen.generate(out, episodes=EPISODES, seed=SEED, config=CFG, ray=c.address, device="cpu", progress=False,
                          contact_sheet=False)
    assert result.written == EPISODES and len(result.nodes) >= 2, result
    assert gen.dataset_digest(out) == single[1]
    assert sorted(e["id"] for r in received for e in r["entries"]) == list(range(EPISODES)), received
    kinds = {type(x) for r in received for x in _leaves(r)}
    assert kinds <= {str, int, float, bool}, f"the driver received {kinds}"
    per_episode = max(len(pickle.dumps(r)) / len(r["entries"]) for r in received)
    from decafsim.data.dataset import open as open_dataset

    ep = open_dataset(out).episode_by_id(0)
    array_bytes = sum(np.asarray(v).nbytes for v in ep.labels.values()) + sum(ep.images(k).nbytes for k in fmt.IMAGES)
    assert per_episode < 1500 and array_bytes > 500 * per_episode, (per_episode, array_bytes)
    assert _no_staging(out) == [] and check_dataset(out) == [], (_no_staging(out), check_dataset(out))


def test_a_node_that_leaves_mid_run_changes_nothing(cluster, single, tmp_path, monkeypatch):
    """When the first task result arrives, a worker node that did not send it is removed (3 slots, 6
    one-episode tasks: it holds one); Ray retries its task on the others and the digest equals the
    single-process run. The removed node (one CPU, one task at a time) delivers at most the one result that
    was already finished and on its way when it left (under load that race is real), never one of a task
    started later."""
    c, workers = cluster
    gone, after = [], []
    real = ray_tasks.run_on_ray

    def on_first(r):
        if gone:
            after.append(r["node"])
        else:
            node = next(w for w in workers if w.node_id != r["node"])
            gone.append(node.node_id)
            c.remove_node(node)
            workers[workers.index(node)] = c.add_node(num_cpus=1)  # joins later, for the tests after this one

    def spy(jobs, address, out_, options, resources, on_result, write, **kw):
        return real(jobs, address, out_, options, resources, lambda r: on_first(r) or on_result(r), write, **kw)

    monkeypatch.setattr(ray_tasks, "run_on_ray", spy)
    out = tmp_path / "leave"
    result = gen.generate(out, episodes=EPISODES, seed=SEED, config=CFG, ray=c.address, device="cpu", progress=False,
                          contact_sheet=False)
    assert gone and result.written == EPISODES, (gone, result)
    late = after.count(gone[0])
    assert late <= 1, f"the removed node {gone[0][:8]} delivered {late} results after it left"
    assert gen.dataset_digest(out) == single[1]
    assert _no_staging(out) == [] and check_dataset(out) == [], check_dataset(out)


def test_resume_after_the_driver_is_killed(cluster, single, tmp_path):
    """A `generate --ray ADDRESS` driver killed with SIGKILL after its first episode; --resume keeps the
    episodes on disk that verify (listed or not) and finishes with the single-process digest."""
    c, _ = cluster
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "decafsim.commands.generate", "--out", str(out), "--ray", c.address, *CLI],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    manifest, deadline = out / fmt.MANIFEST_FILE, time.time() + 150
    while time.time() < deadline and proc.poll() is None:
        try:
            if json.loads(manifest.read_text())["episodes"]:
                break
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.02)
    assert proc.poll() is None, f"the driver ended before the kill (rc {proc.returncode}): {proc.stderr.read()[-2000:]}"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    proc.stderr.close()
    on_disk = [n for n in os.listdir(out / fmt.EPISODES_DIR) if fmt.parse_episode_folder(n) is not None]
    assert 1 <= len(on_disk) < EPISODES, on_disk
    result = gen.generate(out, episodes=EPISODES, seed=SEED, config=CFG, ray=c.address, device="cpu", resume=True,
                          progress=False, contact_sheet=False)
    assert result.skipped >= len(on_disk) and result.skipped + result.written == EPISODES, (result, on_disk)
    assert gen.dataset_digest(out) == single[1]
    assert _no_staging(out) == [] and check_dataset(out) == [], check_dataset(out)


def test_a_retried_task_keeps_what_an_earlier_attempt_published(single, tmp_path):
    """write_batch run twice on a job (as a retry does): the second attempt keeps the published episodes
    (computed 0) with the same entries; a damaged one is deleted and computed again, bytes as before;
    an attempt that finds its episode already published by another keeps that one."""
    from decafsim.data.generate import write_episodes

    src, _ = single
    out = tmp_path / "retry"
    (out / fmt.EPISODES_DIR).mkdir(parents=True)
    options = {"compress": True, "contact_sheet": False,
               "generator": json.loads((src / fmt.MANIFEST_FILE).read_text())["generator"]}
    job = (SEED, [0, 1], CFG, 2, "cpu", "right")
    first = ray_tasks.write_batch(str(out), job, options, write_episodes)
    assert (first["computed"], first["kept"]) == (2, 0), first
    want = {e["id"]: e for e in json.loads((src / fmt.MANIFEST_FILE).read_text())["episodes"]}
    assert [e["files"] for e in first["entries"]] == [want[0]["files"], want[1]["files"]], "bytes differ from the single run"
    again = ray_tasks.write_batch(str(out), job, options, write_episodes)
    assert (again["computed"], again["kept"]) == (0, 2) and again["entries"] == first["entries"], again
    labels = out / fmt.EPISODES_DIR / "ep_000001" / fmt.LABELS_FILE
    data = bytearray(labels.read_bytes())
    data[len(data) // 2] ^= 0xFF
    labels.write_bytes(bytes(data))
    fixed = ray_tasks.write_batch(str(out), job, options, write_episodes)
    assert (fixed["computed"], fixed["kept"]) == (1, 1) and fixed["entries"] == first["entries"], fixed
    staging = out / fmt.EPISODES_DIR / f"{ray_tasks.STAGING_PREFIX}x{fmt.PARTIAL_SUFFIX}" / fmt.EPISODES_DIR
    staging.mkdir(parents=True)
    import shutil

    shutil.copytree(src / fmt.EPISODES_DIR / "ep_000000", staging / "ep_000000")
    kept = ray_tasks._publish(str(staging), str(out / fmt.EPISODES_DIR), first["entries"][0], options["generator"])
    assert kept == first["entries"][0] and (staging / "ep_000000").is_dir()
    assert ray_tasks.remove_staging(out) == 1 and _no_staging(out) == []


def test_a_folder_the_nodes_cannot_see_is_a_one_line_error(cluster, tmp_path):
    """A task on a node that does not see --out fails with the task's own one-line DatasetError."""
    from decafsim.data.generate import write_episodes

    c, _ = cluster
    with pytest.raises(DatasetError, match="shared file system path") as info:
        ray_tasks.run_on_ray([(SEED, [0], CFG, 1, "cpu", "right")], c.address, str(tmp_path / "nowhere"),
                             {"compress": True, "contact_sheet": False, "generator": None}, {"num_cpus": 1, "num_gpus": 0},
                             lambda r: None, write_episodes)
    assert "\n" not in str(info.value), str(info.value)
