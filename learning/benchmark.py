"""The capture benchmark (paper Sec. 5, Tables 2-4): DefConNet -> DePriNet -> global fitting on held-out episodes.

:func:`run_capture_benchmark` (``decafsim benchmark capture --out DIR``) runs five stages, each finished
with an atomic marker ``DIR/stages/<stage>.json`` (its wall time) so that ``resume=True`` skips it:

1. ``split``: a training and a test dataset sharing no subject and no episode seed
   (:func:`~decafsim.learning.benchmark_data.make_split`), or a split of ``data``; a Decaf release is split by its
   own train/ and test/ subjects.
2. ``train_defconnet``, ``train_deprinet`` (and ``train_defconnet_unseen`` with ``unseen_action``):
   :func:`~decafsim.learning.train.train` on the training episodes into ``DIR/train/<network>/``
   (checkpoints, metrics.json, loss_curve.png: the training curves); on resume an interrupted training continues
   after its last finished epoch (``resume.pt``).
3. ``ground_truth``: ``DIR/predictions/ground_truth/ep_XXXXXX.npz`` per test episode.
4. ``fit``: every row (:data:`ROWS`) on every test episode from observations only
   (:func:`~decafsim.learning.observe.observe_episode`: detector keypoints, DefConNet's contacts and
   deformation, DePriNet's depth prior inside the fit, a start from the keypoints) into
   ``DIR/predictions/<row>/ep_XXXXXX.npz``; a file already there is kept on resume. The ``oracle`` row
   alone replaces the contacts and p0 by the ground truth (an upper bound, labelled so). The stage runs in
   :mod:`.benchmark_fit`, ``fit_batch`` episodes to a fit where they share a length and models.
5. ``score``: ``DIR/predictions/index.json`` (with each test episode's ``hand_sides`` and the fitted frames per
   side, ``frames_left`` / ``frames_right``, which table.json repeats), then :func:`decafsim.capture.table.rescore`
   (table.json, table.md, Fig. 12 from the npz files alone) and Fig. 13 (:func:`write_fig13`).

Left hands (``Preset.left_hand_share``, :mod:`.benchmark_data`): a left-hand test episode is fitted with the left
hand model (:func:`decafsim.io.decaf.episode_models` takes the episode's side), and DefConNet, a right-hand network
trained on flipped left-hand items, reads its crops flipped and its predictions are mapped back
(:func:`~decafsim.learning.observe.observe_episode`, :mod:`decafsim.learning.flip`); the rows score it as a right one.

Models: per test episode, :func:`decafsim.io.decaf.episode_models`: on a Decaf release the release's FLAME and
MANO (the labels' topologies), with DefConNet's deformation zeroed on ``FLAME_neck_idx``, its contacts on
``neck_idx``, and every FLAME vertex scored (the paper's PVE is over the whole face mesh; FLAME has no neck region
to leave out); on episodes generated with a user's FLAME / MANO files (``models``, or a ``data`` folder whose
generator parameters name them) those files' head and hand, the generator's pinned neck zeroed and not scored;
elsewhere decafsim's head and hand, whose ``neck`` region is zeroed and not scored. On a release the
detector model defaults to ``scale`` 0: the release's keypoints already are a detector's output.

Rows: ``ours`` (every term), ``ours_without_touch`` / ``_collision`` / ``_depth`` (one term off),
``ours_without_refinement`` (p = DefConNet's p0, not optimised; L_col still on), ``ours_exact_keypoints`` (``ours``
with the detector model at ``scale`` 0, the same DefConNet outputs: the ceiling the detector's noise leaves; not run
where the detector's noise is 0 already, as on a Decaf release), ``benchmark`` (keypoints
only: no contacts, no deformation, no depth prior: the paper's MediaPipe + FLAME baseline), ``oracle``,
and ``ours_unseen_action`` (a DefConNet trained without one action, on every test episode).
"""

import dataclasses
import json
import os
import subprocess
import time
from dataclasses import dataclass

import numpy as np

from decafsim.errors import DatasetError

from .benchmark_data import ground_truth_arrays, make_split, read_split
from .benchmark_fit import FitTask, fit_episodes, fit_row, fit_worker_start, row_config

__all__ = ["Preset", "PRESETS", "ROWS", "benchmark_rows", "run_capture_benchmark", "fit_row", "row_config", "write_fig13",
           "STAGES"]

ROWS = ("ours", "ours_without_touch", "ours_without_collision", "ours_without_depth", "ours_without_refinement",
        "ours_exact_keypoints", "benchmark", "oracle")


def benchmark_rows(detector_noise: float, unseen_action=None) -> list:
    """The rows a run fits: :data:`ROWS`, less ``ours_exact_keypoints`` where the detector's noise is 0 already (it
    would repeat ``ours``), plus ``ours_unseen_action`` with an unseen action."""
    rows = [r for r in ROWS if not (r == "ours_exact_keypoints" and float(detector_noise) == 0.0)]
    return rows + (["ours_unseen_action"] if unseen_action is not None else [])


DEPRINET_DEVICE = "cpu"
"""Where the benchmark trains DePriNet, whatever ``device``: a CVAE of three 128-wide layers at batch 64 is bound by
kernel launches on a GPU. The paper preset's 50 epochs on 216 episodes took 115-183 s on an H100 / H200 and 37 s on
one core of a 2-core CPU (``decafsim train deprinet --epochs 50 --batch 64 --val-fraction 0.1 --threads 1``)."""

STAGES = ("split", "train_defconnet", "train_deprinet", "train_defconnet_unseen", "ground_truth", "fit", "score")
SETTINGS_FILE = "benchmark.json"


@dataclass(frozen=True)
class Preset:
    """Every setting of a benchmark run (stored in DIR/benchmark.json; ``--resume`` requires the same).

    Data: ``train_episodes`` / ``test_episodes`` generated with seeds ``train_seed`` / ``test_seed``;
    ``full_coverage`` generates the test episodes with alternating cheek sides, so 48 hold every action x
    expression x side (more, in steps of 24 up to ``max_test_episodes``, only while one is missing); ``frames``, ``resolution``, ``crop_size`` [px] and the XPBD
    ``sim_substeps`` x ``sim_iterations`` of the generator. Networks: DefConNet (T = ``sequence_length``,
    ``defconnet_*`` epochs, batch, crop side fed [px], decoder width), DePriNet (``deprinet_*``), Adam ``lr``.
    Fit: ``fit_warmup`` + ``fit_iterations`` Adam steps (:class:`~decafsim.learning.fitting.FitConfig`),
    ``depth_samples`` u of Eq. 13, ``fit_frames`` frames per test episode (None: all). ``left_hand_share``: the
    share of generated episodes with a left hand, in training and test (:func:`~.benchmark_data.is_left_hand`).
    """

    name: str
    train_episodes: int
    test_episodes: int
    max_test_episodes: int
    full_coverage: bool
    frames: int
    resolution: int
    crop_size: int
    sim_substeps: int
    sim_iterations: int
    train_seed: int
    test_seed: int
    sequence_length: int
    defconnet_epochs: int
    defconnet_batch: int
    defconnet_image_size: int
    defconnet_hidden: int
    deprinet_epochs: int
    deprinet_batch: int
    deprinet_hidden: int
    lr: float
    val_fraction: float
    fit_iterations: int
    fit_warmup: int
    depth_samples: int
    fit_frames: int | None = None
    left_hand_share: float = 0.5
    known_shapes: bool = True  # the paper's protocol: the subject's identity is known (Sec. 3), the fit holds it
    hand_pose_weight: float = 0.0  # FitConfig.hand_pose_weight of every row (0: the paper's objective)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


PRESETS = {
    # a few minutes on a 2-core CPU: tiny images, 4 frames, one epoch; every row and table key is produced
    "smoke": Preset(name="smoke", train_episodes=4, test_episodes=2, max_test_episodes=2, full_coverage=False, frames=4,
                    resolution=64, crop_size=32, sim_substeps=2, sim_iterations=2, train_seed=101, test_seed=202,
                    sequence_length=5, defconnet_epochs=1, defconnet_batch=4, defconnet_image_size=32,
                    defconnet_hidden=32, deprinet_epochs=2, deprinet_batch=8, deprinet_hidden=32, lr=3e-4,
                    val_fraction=0.25, fit_iterations=8, fit_warmup=12, depth_samples=8),
    # the paper's settings: 224 px crops, T = 5, Adam 3e-4 (Sec. 5.1), decoder 1024, CVAE 128 / 50,
    # 10 DefConNet epochs (batch 8) and 50 DePriNet epochs (batch 64) as docs/capture.md, u = 100 (Eq. 13)
    "paper": Preset(name="paper", train_episodes=240, test_episodes=48, max_test_episodes=192, full_coverage=True,
                    frames=30, resolution=224, crop_size=224, sim_substeps=10, sim_iterations=10, train_seed=1001,
                    test_seed=2002, sequence_length=5, defconnet_epochs=10, defconnet_batch=8, defconnet_image_size=224,
                    defconnet_hidden=1024, deprinet_epochs=50, deprinet_batch=64, deprinet_hidden=128, lr=3e-4,
                    val_fraction=0.1, fit_iterations=50, fit_warmup=150, depth_samples=100),
}


def _atomic_json(path, doc):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(doc, f, indent=1)
        f.write("\n")
    os.replace(tmp, path)


def _stage_path(out, stage):
    return os.path.join(os.fspath(out), "stages", f"{stage}.json")


def _commit():
    """The decafsim commit measured: ``$DECAFSIM_COMMIT`` (the GPU runner stages a tree without .git and sets it),
    else ``git rev-parse HEAD`` of this checkout, else None."""
    if os.environ.get("DECAFSIM_COMMIT"):
        return os.environ["DECAFSIM_COMMIT"]
    try:
        here = os.path.dirname(os.path.abspath(__file__))
        r = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=10)
        return r.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def _check_settings(out, settings, resume):
    path = os.path.join(os.fspath(out), SETTINGS_FILE)
    if os.path.exists(path):
        if not resume:
            raise DatasetError(f"{out} already holds a capture benchmark; pass --resume to finish it, --rescore to "
                               "score it again, or choose a new --out folder")
        with open(path) as f:
            old = json.load(f)
        if old != settings:
            diff = sorted(k for k in set(old) | set(settings) if old.get(k) != settings.get(k))
            raise DatasetError(f"{out}: --resume with other settings than the stored ones ({', '.join(diff)} differ); "
                               "rerun with the same preset and flags or choose a new --out folder")
    _atomic_json(path, settings)


def _model_sources(chosen) -> dict:
    """index.json's ``models``: the topologies and the head / hand model files (``source``) the test episodes used."""
    chosen = list(chosen)
    return {"topology": sorted({m.topology for m in chosen}),
            "head": sorted({str(getattr(m.head, "source", "")) for m in chosen}),
            "hand": sorted({str(getattr(m.hand, "source", "")) for m in chosen})}


def _train(out, name, data, episodes, preset, network, *, weights, progress, log, device=None, resume=False):
    from .train import TrainConfig, train

    if network == "defconnet":
        cfg = TrainConfig(network="defconnet", epochs=preset.defconnet_epochs, batch_size=preset.defconnet_batch,
                          lr=preset.lr, image_size=preset.defconnet_image_size, decoder_hidden=preset.defconnet_hidden,
                          sequence_length=preset.sequence_length, val_fraction=preset.val_fraction, encoder_weights=weights)
    else:
        cfg = TrainConfig(network="deprinet", epochs=preset.deprinet_epochs, batch_size=preset.deprinet_batch, lr=preset.lr,
                          cvae_hidden=preset.deprinet_hidden, val_fraction=preset.val_fraction,
                          detector_noise=preset_detector_noise(out))
    folder = os.path.join(os.fspath(out), "train", name)
    r = train(data, folder, cfg, progress=progress, log=None, episodes=episodes, device=device, resume=resume)
    last = r.history[-1]
    if log:
        log(f"benchmark: {name}: {len(r.history)} epochs, train loss {last['train_loss']:.4g}; {folder}/loss_curve.png")
    return {"checkpoint": r.best, "curve": os.path.join(folder, "loss_curve.png"), "epochs": r.history,
            "device": str(device or "cpu")}


def preset_detector_noise(out) -> float:
    with open(os.path.join(os.fspath(out), SETTINGS_FILE)) as f:
        return float(json.load(f)["detector_noise"])


def run_capture_benchmark(out, *, preset="smoke", data=None, device="cpu", resume=False, detector_noise=None,
                          weights=None, unseen_action=None, models=None, workers=1, fit_device="cpu", fit_batch=1,
                          hand_world_error_m=None, progress=True, command=None, log=print) -> dict:
    """Run (or resume) the capture benchmark into ``out`` (module docstring); returns {"json", "md", "fig12", "fig13", "rows"}.

    Args:
        preset: "smoke" / "paper" or a :class:`Preset`; data: an existing dataset to split instead of generating,
            or a Decaf release folder (its train/ and test/ subjects; the release's FLAME and MANO are fitted);
        device: Warp device of the generator and torch device of DefConNet's training ("cuda": both on the GPU;
            DePriNet always trains on :data:`DEPRINET_DEVICE`);
            resume: skip finished stages;
        detector_noise: the detector model's ``scale`` (0: exact keypoints, the ceiling; None: 1, or 0 on a Decaf
            release, whose keypoints are the detectors' output already);
        hand_world_error_m: the detector model's 3D hand keypoints (MediaPipe's world landmarks, the paper's
            inverse-kinematics start of the hand) with this mean error [m], scaled by ``detector_noise``; None: none;
        weights: a local ResNet-18 state dict for DefConNet's encoders; unseen_action: an action
        (:data:`decafsim.data.actions.ACTIONS`) held out of a second DefConNet's training (row ``ours_unseen_action``);
        models: None, or a :class:`decafsim.io.UserModels`: without ``data`` the episodes are generated in its FLAME /
            MANO topologies; with ``data`` its files replace the ones the dataset records (same sha256,
            :func:`decafsim.io.decaf.user_models`); a dataset generated with user models is fitted with its recorded
            files without it;
        workers: test episodes fitted side by side in that many processes (one torch thread each: the same
            predictions as one process, bitwise), and the (row, episode) pairs scored in as many (the same
            table); fit_device: where the fits run (:func:`~decafsim.learning.fitting.fit_sequence`; not a setting
            ``resume`` compares: the devices' fits agree to float32 rounding), recorded in the fit stage; fit_batch:
            test episodes of one length and the same models fitted row by row in one batch (:mod:`.benchmark_fit`;
            1: each alone, bitwise the single-process predictions), recorded in the fit stage too; progress: bars;
            command: the command line recorded in index.json;
            log: callable(str) or None.

    Raises:
        DatasetError: ``out`` holds a benchmark and not ``resume``, or other settings on resume; too few episodes;
            ``unseen_action`` or ``models`` on a Decaf release (it labels no action and has its own FLAME and MANO);
            a model file of the dataset missing or changed, or labels in another topology than the models'.
    """
    import decafsim.data.dataset
    from decafsim.capture import write_ground_truth, write_index
    from decafsim.capture.table import rescore
    from decafsim.data.actions import ACTIONS
    from decafsim.io.decaf import episode_models, is_decaf_release

    from .detector import DetectorModel
    from .flip import episode_hand_side

    P = PRESETS[preset] if isinstance(preset, str) else preset
    if int(workers) < 1 or int(fit_batch) < 1:
        raise ValueError(f"workers {workers} and fit_batch {fit_batch} must be >= 1")
    if unseen_action is not None and unseen_action not in ACTIONS:
        raise ValueError(f"unseen_action {unseen_action!r} must be one of {ACTIONS}")
    release = data is not None and is_decaf_release(data)
    if release and unseen_action is not None:
        raise DatasetError(f"{data}: --unseen-action needs episodes labelled with their action; a Decaf release labels "
                           "none (run without --unseen-action)")
    if release and models is not None:
        raise DatasetError(f"{data}: a Decaf release is fitted with its own FLAME and MANO files; drop --head-model / "
                           "--hand-model / --skull")
    if detector_noise is None:
        detector_noise = 0.0 if release else 1.0
    if release and P.known_shapes:  # the release's labels hold a per-frame FLAME fit, not one calibrated identity
        P = dataclasses.replace(P, known_shapes=False)
    if hand_world_error_m is not None and not float(hand_world_error_m) >= 0:
        raise ValueError(f"hand_world_error_m {hand_world_error_m} must be >= 0 [m]")
    settings = {"preset": P.to_dict(), "detector_noise": float(detector_noise), "data": None if data is None else os.path.abspath(data),
                "weights": weights, "unseen_action": unseen_action, "device": str(device)}
    if hand_world_error_m is not None:  # recorded only when set: settings of earlier runs resume unchanged
        settings["hand_world_error_m"] = float(hand_world_error_m)
    if models is not None:
        settings["models"] = models.describe()
    _check_settings(out, settings, resume)
    say = log or (lambda s: None)

    def stage(name, work):
        path = _stage_path(out, name)
        if resume and os.path.exists(path):
            with open(path) as f:
                doc = json.load(f)
            say(f"benchmark: stage {name} done ({doc['seconds']:.1f} s), skipped")
            return doc
        t0 = time.perf_counter()
        doc = work() or {}
        doc["seconds"] = time.perf_counter() - t0
        _atomic_json(path, doc)
        return doc

    train_device = str(device) if str(device).startswith("cuda") else "cpu"
    devices = {"defconnet": train_device, "deprinet": DEPRINET_DEVICE}
    stage("split", lambda: make_split(out, P, data=data, device=device, resume=resume, progress=progress,
                                      workers=workers, models=None if data is not None else models).to_dict())
    split = read_split(out)
    common = {"progress": progress, "log": log, "resume": bool(resume)}
    trained = {net: stage(f"train_{net}", lambda net=net: _train(
        out, net, split.train_root, split.train_episodes, P, net, weights=weights if net == "defconnet" else None,
        device=devices[net], **common)) for net in ("defconnet", "deprinet")}
    train_ds, test_ds = decafsim.data.dataset.open(split.train_root), decafsim.data.dataset.open(split.test_root)
    if unseen_action is not None:
        seen = [i for i in split.train_episodes if train_ds.episode(i).meta.get("params", {}).get("action") != unseen_action]
        trained["defconnet_unseen"] = stage("train_defconnet_unseen", lambda: _train(
            out, "defconnet_unseen", split.train_root, seen, P, "defconnet", weights=weights, device=devices["defconnet"],
            **common))
    test_eps = [test_ds.episode(i) for i in split.test_episodes]
    # the release's FLAME / MANO, a generated dataset's recorded FLAME / MANO files (sha256 checked), or decafsim's own
    chosen = {ep.id: episode_models(ep, models=models if data is not None else None) for ep in test_eps}
    frames = (lambda ep: None if P.fit_frames is None else np.arange(min(P.fit_frames, ep.frames)))

    def write_truth():
        for ep in test_eps:
            sel = np.arange(ep.frames) if frames(ep) is None else frames(ep)
            write_ground_truth(out, ep.id, **ground_truth_arrays(ep, sel, chosen[ep.id].scored))
        return {"episodes": [ep.id for ep in test_eps]}

    stage("ground_truth", write_truth)
    rows = benchmark_rows(detector_noise, unseen_action)
    detector = DetectorModel(scale=float(detector_noise), hand_world_error_m=hand_world_error_m)

    def fit_all():
        from tqdm import tqdm

        checkpoints = {k: v["checkpoint"] for k, v in trained.items()}
        ids = [int(i) for i in split.test_episodes]
        chunks = [tuple(ids[k:k + int(fit_batch)]) for k in range(0, len(ids), int(fit_batch))]
        tasks = [FitTask(out=os.fspath(out), test_root=split.test_root, episode_indices=c, rows=tuple(rows),
                         preset=P, detector=detector, checkpoints=checkpoints, resume=bool(resume),
                         user_models=models if data is not None else None, device=str(fit_device)) for c in chunks]
        bar = tqdm(total=len(rows) * len(ids), desc="fit", unit="fit", disable=not progress, dynamic_ncols=True)
        fitted = 0

        def done(results):
            nonlocal fitted
            for result in results:
                for row, s_per_frame in result["rows"]:
                    fitted += s_per_frame is not None
                    if s_per_frame is not None:
                        bar.set_postfix(row=row, episode=result["episode"], s_per_frame=f"{s_per_frame:.2f}")
                    bar.update(1)

        if int(workers) <= 1:
            for task in tasks:
                done(fit_episodes(task))
        else:
            import concurrent.futures as cf
            import multiprocessing as mp

            with cf.ProcessPoolExecutor(max_workers=int(workers), mp_context=mp.get_context("spawn"),
                                        initializer=fit_worker_start) as pool:
                for fut in cf.as_completed([pool.submit(fit_episodes, t) for t in tasks]):
                    done(fut.result())
        bar.close()
        return {"fits": fitted, "workers": int(workers), "device": str(fit_device), "batch": int(fit_batch)}

    stage("fit", fit_all)
    wall = 0.0
    for name in STAGES:
        if name != "score" and os.path.exists(_stage_path(out, name)):
            with open(_stage_path(out, name)) as f:
                wall += float(json.load(f)["seconds"])
    t0 = time.perf_counter()
    sides = {ep.id: episode_hand_side(ep) for ep in test_eps}
    per_side = {s: sum(len(np.arange(ep.frames) if frames(ep) is None else frames(ep)) for ep in test_eps
                       if sides[ep.id] == s) for s in ("left", "right")}
    write_index(out, rows=rows, episodes=[ep.id for ep in test_eps], contact_threshold=0.5, command=command,
                hand_sides={str(k): v for k, v in sides.items()}, frames_left=per_side["left"],
                frames_right=per_side["right"],
                commit=_commit(), preset=P.name, device=str(device), wall_time_s=wall, detector=detector.to_dict(),
                split={"train_episodes": len(split.train_episodes), "test_episodes": len(split.test_episodes),
                       "coverage": split.coverage, "subjects_dropped": split.subjects_dropped, "source": split.source,
                       "subjects": split.subjects},
                models=_model_sources(chosen.values()),
                training_curves={k: os.path.relpath(v["curve"], out) for k, v in trained.items()})
    res = rescore(out, progress=progress, device=device, workers=workers)
    res["fig13"] = write_fig13(out, test_ds, [ep.id for ep in test_eps])
    _atomic_json(_stage_path(out, "score"), {"seconds": time.perf_counter() - t0, "wall_time_s": wall})
    return res


def write_fig13(out, dataset, episode_ids, *, rows=("ours", "benchmark"), count: int = 3, dpi: int = 100):
    """DIR/fig13_reconstructions.png (paper Fig. 13 style): for up to ``count`` test episodes, the input image and
    the reconstructions of ``rows`` and the ground truth projected over it (face vertices blue, hand red); the frame
    shown is the one where ``ours`` predicts the most face contact. None without matplotlib."""
    from decafsim._optional import require
    from decafsim.capture.predictions import read_ground_truth, read_prediction
    from decafsim.errors import MissingDependencyError

    try:
        plt = require("matplotlib.pyplot")
    except MissingDependencyError:
        return None
    ids = list(episode_ids)[:count]
    cols = ["input"] + list(rows) + ["ground truth"]
    fig, axes = plt.subplots(len(ids), len(cols), figsize=(2.6 * len(cols), 2.6 * len(ids)), squeeze=False)
    for r, eid in enumerate(ids):
        ep = dataset.episode_by_id(int(eid))
        preds = {row: read_prediction(out, row, eid) for row in rows}
        preds["ground truth"] = read_ground_truth(out, eid)
        c = preds[rows[0]]["face_contact"]
        k = int(np.nanargmax(np.nan_to_num(c, nan=0.0).sum(1))) if np.isfinite(c).any() else 0
        t = int(preds[rows[0]]["frames"][k])
        img = ep.images("rgb")[t]
        K = np.asarray(ep.labels["camera_K"][t], np.float64)
        for j, col in enumerate(cols):
            ax = axes[r, j]
            ax.imshow(img)
            if col != "input":
                for key, colour, step in (("face_vertices", "tab:blue", 7), ("hand_vertices", "tab:red", 3)):
                    X = np.asarray(preds[col][key][k], np.float64)[::step]
                    uvw = X @ K.T
                    ax.plot(uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2], ".", ms=0.8, color=colour, alpha=0.6)
            ax.set_xlim(-0.5, img.shape[1] - 0.5)
            ax.set_ylim(img.shape[0] - 0.5, -0.5)
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(col, fontsize=8)
        axes[r, 0].set_ylabel(f"episode {eid}, frame {t}", fontsize=7)
    fig.tight_layout()
    path = os.path.join(os.fspath(out), "fig13_reconstructions.png")
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=dpi)
    plt.close(fig)
    os.replace(tmp, path)
    return path
