"""The capture benchmark's fit stage (:mod:`decafsim.learning.benchmark`, stage 4): every row on every test episode.

:func:`fit_row` fits one row of one episode from observations only; :func:`fit_episodes` runs a :class:`FitTask`
(a chunk of test episodes, every row) in the benchmark's process or a worker's. Within a chunk the episodes of one
length and the same head and hand models are fitted row by row in one batch (:func:`~decafsim.learning.fitting.
fit_sequences`), each keeping its own fit up to rounding; a chunk of one episode is the unbatched fit, bitwise.
"""

import dataclasses
import os
import time

import numpy as np

from .benchmark_data import to_camera

__all__ = ["FitTask", "fit_row", "fit_episodes", "row_config"]


def row_config(row: str, preset):
    """The :class:`~decafsim.learning.fitting.FitConfig` of a row (the paper's weights; the ablation switched off)."""
    from .fitting import FitConfig

    base = FitConfig(iterations=preset.fit_iterations, warmup_iterations=preset.fit_warmup,
                     depth_samples=preset.depth_samples, hand_pose_weight=preset.hand_pose_weight)
    return {"ours_without_touch": dataclasses.replace(base, use_touch=False),
            "ours_without_collision": dataclasses.replace(base, use_collision=False),
            "ours_without_depth": dataclasses.replace(base, use_depth=False),
            "ours_without_refinement": dataclasses.replace(base, refine_displacement=False),
            "benchmark": base.naive()}.get(row, base)


def _deprinet_seconds(deprinet, inputs, samples):
    """Wall time of one DePriNet pass (u samples per frame) on this episode's Theta."""
    import torch

    from .data import conditioning_vector

    cond = conditioning_vector(inputs.face_keypoints2d, inputs.face_confidence, inputs.hand_keypoints2d,
                               inputs.hand_confidence, inputs.image_size, np.tile(np.eye(3), (inputs.frame_count, 1, 1)))
    t0 = time.perf_counter()
    with torch.no_grad():
        deprinet.sample(torch.from_numpy(cond), int(samples), generator=torch.Generator().manual_seed(0))
    return time.perf_counter() - t0


def _row_inputs(episode, row, *, preset, detector, models, head, hand, neck_mask, contact_mask, frames, observed):
    """(FitInputs, FitConfig, depth prior, network seconds, start, start seconds) of one row's fit of one episode.

    The start (:func:`~decafsim.learning.fit_init.default_init`) reads only the keypoints, the camera and the identity,
    which every row but ``ours_exact_keypoints`` shares: it is solved once per episode and keypoint set (with 3D hand
    keypoints, inverse kinematics included, ~1 s a 30-frame episode on one core) and given each row with its own p0.
    """
    from .fit_init import default_init
    from .observe import observe_episode

    net = {"benchmark": None, "ours_unseen_action": "defconnet_unseen"}.get(row, "defconnet")
    if net not in observed:
        V = getattr(head, "model", head).vertex_count
        observed[net] = observe_episode(episode, detector=detector, vertex_counts=(V, hand.vertex_count),
                                        defconnet=models.get(net) if net else None, defconnet_image_size=models.get("image_size"),
                                        frames=frames, neck_mask=neck_mask, contact_mask=contact_mask,
                                        known_shapes=preset.known_shapes)
    inputs, net_s = observed[net]
    config = row_config(row, preset)
    if row == "ours_exact_keypoints":  # the ceiling: DefConNet's same outputs, the detector without its noise
        if "exact" not in observed:
            V = getattr(head, "model", head).vertex_count
            observed["exact"] = observe_episode(episode, detector=dataclasses.replace(detector, scale=0.0),
                                                vertex_counts=(V, hand.vertex_count), frames=frames,
                                                known_shapes=preset.known_shapes, pictures=False)
        exact = observed["exact"][0]
        inputs = dataclasses.replace(exact, face_contact=inputs.face_contact, hand_contact=inputs.hand_contact,
                                     displacement0=inputs.displacement0, rgb=inputs.rgb,
                                     source=inputs.source.replace("observations only", "observations only, exact keypoints"))
    if row == "oracle":  # the upper bound: the ground truth's contacts and deformation replace DefConNet's
        L = episode.labels
        sel = np.arange(episode.frames) if frames is None else np.asarray(frames, np.int64)
        inputs = dataclasses.replace(inputs, face_contact=np.asarray(L["head_contact"], np.float64)[sel],
                                     hand_contact=np.asarray(L["hand_contact"], np.float64)[sel],
                                     displacement0=np.asarray(L["head_displacement"], np.float64)[sel],
                                     source=inputs.source.replace("observations only", "oracle contacts and deformation"))
    prior = models.get("deprinet") if config.use_depth else None
    if prior is not None:
        net_s = net_s + _deprinet_seconds(prior, inputs, config.depth_samples)
    key = "start_exact" if row == "ours_exact_keypoints" else "start"
    if key not in observed:
        t0 = time.perf_counter()
        observed[key] = (default_init(inputs, getattr(head, "model", head), hand), time.perf_counter() - t0)
    start, start_s = observed[key]
    return inputs, config, prior, net_s, dataclasses.replace(start, displacement=inputs.displacement0), start_s


def _row_prediction(result, inputs, row, seconds, net_s, episode, frames) -> dict:
    """The arrays of ``DIR/predictions/<row>/`` from a fit: vertices in the camera frame, contacts, p, timings."""
    if row == "benchmark":
        nan = lambda a: np.full(np.shape(a), np.nan)  # noqa: E731
        contacts = (nan(inputs.face_contact), nan(inputs.hand_contact))
    else:
        contacts = (inputs.face_contact, inputs.hand_contact)
    E = inputs.world_to_camera
    pred = {"face_vertices": to_camera(result.head_vertices, E), "hand_vertices": to_camera(result.hand_vertices, E),
            "face_contact": contacts[0], "hand_contact": contacts[1], "displacement": result.params.displacement,
            "frames": np.arange(episode.frames) if frames is None else np.asarray(frames, np.int64),
            "fit_seconds": float(seconds), "network_seconds": float(net_s)}
    if row == "benchmark":
        pred["displacement"] = np.zeros_like(pred["displacement"])
    return pred


def fit_row(episode, row, *, preset, detector, models, head, hand, neck_mask, contact_mask=None, frames=None,
            observed=None, device="cpu") -> dict:
    """One row's prediction for one test episode (the arrays of ``DIR/predictions/<row>/``).

    ``models``: {"defconnet", "defconnet_unseen", "deprinet", "image_size"}. ``head`` / ``hand``: the episode's
    models (:func:`decafsim.io.decaf.episode_models`); ``neck_mask`` bool [V]: head vertices DefConNet's
    deformation (and contact, unless ``contact_mask`` bool [V] is given) is zeroed on. Every row but ``oracle``
    reads the episode through :func:`~decafsim.learning.observe.observe_episode` only. ``observed`` caches
    {network name: (inputs, network seconds)} between the rows of one episode. ``device``: where the fit runs
    (:func:`~decafsim.learning.fitting.fit_sequence`).
    """
    return _fit_rows([episode], row, preset=preset, detector=detector, models=models, head=head, hand=hand,
                     masks=[(neck_mask, contact_mask)], frames=[frames], observed=[{} if observed is None else observed],
                     device=device)[0]


def _fit_rows(episodes, row, *, preset, detector, models, head, hand, masks, frames, observed, device) -> list:
    """One row's predictions for episodes of one length and the same models, in one fit; each episode's
    ``fit_seconds`` is its start's solve time plus its share of the batch's wall time (the batch's over the episode
    count)."""
    from .fitting import fit_sequences

    prepared = [_row_inputs(ep, row, preset=preset, detector=detector, models=models, head=head, hand=hand,
                            neck_mask=nm, contact_mask=cm, frames=f, observed=o)
                for ep, (nm, cm), f, o in zip(episodes, masks, frames, observed)]
    config, prior = prepared[0][1], prepared[0][2]
    t0 = time.perf_counter()
    results = fit_sequences([p[0] for p in prepared], config, head_model=head, hand_model=hand, depth_prior=prior,
                            inits=[p[4] for p in prepared], progress=False, device=device)
    seconds = (time.perf_counter() - t0) / len(episodes)
    return [_row_prediction(r, p[0], row, p[5] + seconds, p[3], ep, f)
            for r, p, ep, f in zip(results, prepared, episodes, frames)]


@dataclasses.dataclass(frozen=True)
class FitTask:
    """A chunk of test episodes' fits of every row (picklable: a worker process runs it, :func:`fit_episodes`)."""

    out: str
    test_root: str
    episode_indices: tuple
    rows: tuple
    preset: object
    detector: object
    checkpoints: dict
    resume: bool = False
    user_models: object = None
    device: str = "cpu"


_CHECKPOINTS = {}  # per process: (checkpoint path, mtime, size) -> the loaded checkpoint


def fit_worker_start():
    """A fit worker: one torch thread (the fits are run one per process, side by side)."""
    from .inference import set_torch_threads

    set_torch_threads(1)


def fit_episodes(task: FitTask) -> list:
    """Fit every row of ``task``'s episodes and write their predictions (rows already written are kept with
    ``resume``); returns [{"episode": id, "rows": [(row, fit seconds per frame, or None where kept)]}] in the task's
    order. The same in the benchmark's process and in a worker: each fit is one-threaded and reads only its
    episodes."""
    import decafsim.data.dataset
    from decafsim.capture import write_prediction
    from decafsim.capture.predictions import prediction_path, read_prediction
    from decafsim.io.decaf import episode_models

    from .train import load_checkpoint

    P = task.preset
    ck = {}
    for name, path in task.checkpoints.items():
        st = os.stat(path)
        key = (os.path.abspath(path), st.st_mtime_ns, st.st_size)
        if key not in _CHECKPOINTS:
            _CHECKPOINTS[key] = load_checkpoint(path)
        ck[name] = _CHECKPOINTS[key]
    nets = {k: c.model for k, c in ck.items()}
    nets["image_size"] = ck["defconnet"].dataset.get("image_size") or P.defconnet_image_size
    ds = decafsim.data.dataset.open(task.test_root)
    eps = [ds.episode(i) for i in task.episode_indices]
    chosen = [episode_models(ep, models=task.user_models) for ep in eps]
    frames = [None if P.fit_frames is None else np.arange(min(P.fit_frames, ep.frames)) for ep in eps]
    observed = [{} for _ in eps]
    out = [[] for _ in eps]

    def kept(row, ep):
        if not (task.resume and os.path.exists(prediction_path(task.out, row, ep.id))):
            return False
        try:
            read_prediction(task.out, row, ep.id)
            return True
        except Exception:  # noqa: BLE001  a damaged file is fitted again
            return False

    for row in task.rows:
        groups = {}  # (head, hand, frame count) -> episodes that can share one fit
        for k, ep in enumerate(eps):
            if kept(row, ep):
                out[k].append((row, None))
            else:
                n = ep.frames if frames[k] is None else len(frames[k])
                groups.setdefault((id(chosen[k].head), id(chosen[k].hand), n), []).append(k)
        for ks in groups.values():
            m = chosen[ks[0]]
            preds = _fit_rows([eps[k] for k in ks], row, preset=P, detector=task.detector, models=nets, head=m.head,
                              hand=m.hand, masks=[(chosen[k].no_deformation, chosen[k].no_contact) for k in ks],
                              frames=[frames[k] for k in ks], observed=[observed[k] for k in ks], device=task.device)
            for k, pred in zip(ks, preds):
                write_prediction(task.out, row, eps[k].id, **pred)
                out[k].append((row, pred["fit_seconds"] / len(pred["frames"])))
    return [{"episode": int(ep.id), "rows": rows} for ep, rows in zip(eps, out)]
