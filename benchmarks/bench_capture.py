"""Capture cost per frame: the global fit (paper Sec. 3.3) and DefConNet / DePriNet inference.

The bounds: fitting costs at most 1 s per frame on the 2-core CPU, and at least 20 frames/s on an H100 with
``--device cuda`` (the fit's torch tensors and Warp kernels on the GPU; the start and the DePriNet draws stay on
the CPU). On CUDA each row is also fitted once on the CPU, and the record keeps how far apart the two fits
end (``cpu_agreement``: largest vertex distance [mm], PVE difference [mm], final loss ratio). ``--batch B`` fits B
sequences in one optimisation (``fit_sequences``: the episode as B detector seeds see it), the launches of a step
shared by the batch; ``fit_s`` is then the batch's time over B (per sequence), ``fit_s_each`` the batch's times,
and the errors and the CPU agreement are those of the first sequence. One generated episode
(``--frames`` 30 at 128 px, seed 5, XPBD 2 x 2; generation is not timed; ``--data`` reuses a dataset) is
fitted the way the capture benchmark's ``ours`` row fits it under the ``paper`` preset
(``learning.benchmark.row_config``: 150 warm-up + 50 full steps, u = 100 DePriNet candidates re-drawn
every 50 steps) from the detector model's keypoints (``DetectorModel()``, default noise) and a start from
the keypoints alone, with the episode's contacts and deformation standing in for DefConNet's (the fit's
cost does not depend on where they come from); DePriNet is the paper preset's size with seeded random
weights (its inference costs the same untrained; pass ``--deprinet`` for a checkpoint). Each fit is
timed ``--repeat`` times after one compiling run; the record keeps every time and their median, the
load average when it started (the machine is shared: other jobs slow it) and the fit's errors against
the episode's ground truth (the same every repeat: the fit is deterministic).

Inference: DefConNet at the paper preset's size (224 px crops resampled from the stored ones, T = 5,
decoder 1024, seeded random weights: the cost of a forward pass does not depend on them) over every
frame of the episode (windows of 5, batches of 8), and one DePriNet draw of u = 100 candidates per frame.

    python benchmarks/tables.py --record python benchmarks/bench_capture.py --json benchmarks/results/bench_capture_cpu.json
    python benchmarks/bench_capture.py --frames 8 --repeat 1                 # a quick look
    python benchmarks/bench_capture.py --device cuda --json OUT/bench_capture_h100.json   # benchmarks/gpu: fit
"""

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def episode_dataset(data, frames, seed, resolution):
    """An existing dataset folder, or one episode generated into a temporary folder (kept in the record's ``data``)."""
    if data:
        return data
    from decafsim.data.episode import SimConfig
    from decafsim.data.generate import generate

    root = os.path.join(tempfile.mkdtemp(prefix="bench_capture_"), "ds")
    generate(root, episodes=1, seed=seed, config=SimConfig(frames=frames, resolution=resolution, crop_size=32, substeps=2,
                                                           iterations=2),
             workers=1, device="cpu", progress=False, contact_sheet=False)
    return root


def fit_errors(result, inputs, episode, face_mask):
    """PVE / PVE† (paper Sec. 5, camera frame) and the fit's own metrics against the episode's ground truth [mm, px]."""
    from decafsim.capture import metrics as M
    from decafsim.learning.benchmark_data import ground_truth_arrays, to_camera
    from decafsim.learning.fitting import fit_metrics

    gt = ground_truth_arrays(episode, np.arange(episode.frames), face_mask)
    E = inputs.world_to_camera
    pf, ph = to_camera(result.head_vertices, E), to_camera(result.hand_vertices, E)
    pve = M.pve_frames(pf, gt["face_vertices"], ph, gt["hand_vertices"], face_mask)
    rel = M.pve_rel_frames(pf, gt["face_vertices"], ph, gt["hand_vertices"], face_mask)
    m = fit_metrics(result, inputs)
    keep = ("head_vertex_error_mm", "hand_joint_error_mm", "hand_relative_error_mm", "face_reprojection_px",
            "hand_reprojection_px", "penetration_max_mm", "contact_distance_mm")
    return {"pve_mm": float(pve["pve"].mean()), "pve_face_mm": float(pve["face"].mean()),
            "pve_hand_mm": float(pve["hand"].mean()), "pve_rel_mm": float(rel["pve"].mean()), **{k: m[k] for k in keep}}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", help="an existing dataset (episode --episode); default: generate one episode")
    parser.add_argument("--episode", type=int, default=0)
    parser.add_argument("--frames", type=int, default=30, help="frames of the generated episode")
    parser.add_argument("--resolution", type=int, default=128, help="image side of the generated episode [px]")
    parser.add_argument("--seed", type=int, default=5, help="run seed of the generated episode")
    parser.add_argument("--preset", default="paper", help="the capture benchmark preset whose fit schedule runs")
    parser.add_argument("--repeat", type=int, default=2, help="timed fits per configuration")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (the capture benchmark's --threads)")
    parser.add_argument("--deprinet", help="a DePriNet checkpoint (default: the preset's size, seeded random weights)")
    parser.add_argument("--device", default="cpu", help="where the fits run: cpu, cuda or cuda:K (default cpu)")
    parser.add_argument("--batch", type=int, default=1, metavar="B",
                        help="fit B sequences in one optimisation (fit_sequences): the episode seen by B detector "
                             "seeds; s/frame is over all B x frames (default 1)")
    parser.add_argument("--no-inference", action="store_true", help="time the fits only (no DefConNet / DePriNet rows)")
    parser.add_argument("--json", help="write the records here")
    args = parser.parse_args(argv)

    import torch
    import warp as wp

    wp.config.quiet = True
    torch.set_num_threads(int(args.threads))
    import decafsim.data.dataset
    from decafsim.assets import default_hand, default_head
    from decafsim.learning.benchmark import PRESETS, row_config
    from decafsim.learning.detector import DetectorModel
    from decafsim.learning.fitting import FitInputs, fit_devices, fit_sequence, fit_sequences
    from decafsim.learning.networks import DefConNet, DePriNet
    from decafsim.learning.observe import defconnet_on_crops
    from decafsim.learning.train import load_checkpoint

    device = args.device
    wdev = fit_devices(device)[1]  # refused before any work
    if args.batch < 1:
        parser.error(f"--batch {args.batch} must be >= 1")
    preset = PRESETS[args.preset]
    root = episode_dataset(args.data, args.frames, args.seed, args.resolution)
    episode = decafsim.data.dataset.open(root).episode(args.episode)
    T = int(episode.frames)
    head, hand = default_head(), default_hand("right")
    face_mask = ~np.asarray(head.regions.get("neck", np.zeros(head.vertex_count, bool)), bool)
    inputs = FitInputs.from_episode(episode, detector=DetectorModel())
    batch = [inputs] + [FitInputs.from_episode(episode, detector=DetectorModel(seed=k)) for k in range(1, args.batch)]
    torch.manual_seed(0)
    deprinet = (load_checkpoint(args.deprinet).model if args.deprinet else DePriNet(hidden=preset.deprinet_hidden)).eval()
    common = {"frames": T, "batch": int(args.batch), "episode": int(episode.id), "data": os.path.abspath(root), "preset": preset.name,
              "torch_threads": int(args.threads), "device": str(device),
              "device_name": torch.cuda.get_device_name(wdev.ordinal) if wdev.is_cuda else "CPU",
              "machine": platform.processor() or platform.machine(), "cpu_count": os.cpu_count()}
    records = []

    fit_sequences(batch, row_config("ours", preset), head_model=head, hand_model=hand, depth_prior=deprinet,
                  progress=False, device=device)  # compiles the kernels
    for name, prior in (("ours", deprinet), ("ours_without_depth", None)):
        config = row_config(name, preset)
        load, times = os.getloadavg()[0], []
        for _ in range(max(int(args.repeat), 1)):
            t0 = time.perf_counter()
            result = fit_sequences(batch, config, head_model=head, hand_model=hand, depth_prior=prior, progress=False,
                                   device=device)[0]
            if wdev.is_cuda:
                torch.cuda.synchronize(wdev.ordinal)
            times.append(time.perf_counter() - t0)
        s = statistics.median(times) / len(batch)  # per sequence of T frames
        extra = {}
        if wdev.is_cuda:  # the same fit on the CPU: how far the two devices' fits end apart
            ref = fit_sequence(inputs, config, head_model=head, hand_model=hand, depth_prior=prior, progress=False)
            extra["cpu_agreement"] = agreement(result, ref, inputs, episode, face_mask, batched=len(batch) > 1)
        rec = {"case": "fit", "row": name, "warmup_iterations": config.warmup_iterations, "iterations": config.iterations,
               "depth_samples": config.depth_samples if prior is not None else 0, "fit_s": s, "fit_s_per_frame": s / T,
               "fit_s_each": times, "frames_per_s": T / s, "load_average_1min": load,
               "errors": fit_errors(result, inputs, episode, face_mask), **extra, **common}
        records.append(rec)
        print(f"fit {name:<20} {len(batch)} x {T} frames: {s:7.2f} s a sequence = {s / T:.3f} s/frame (each {', '.join(f'{x:.2f}' for x in times)} s; "
              f"load {load:.1f}); PVE {rec['errors']['pve_mm']:.2f} mm, PVE-rel {rec['errors']['pve_rel_mm']:.2f} mm"
              + (f"; against the CPU {extra['cpu_agreement']}" if extra else ""), flush=True)
    if args.no_inference:
        return write(records, args.json)

    defconnet = DefConNet(head.vertex_count, hand.vertex_count, hidden=preset.defconnet_hidden,
                          sequence_length=preset.sequence_length)
    face_crops, hand_crops = episode.images("face_crop"), episode.images("hand_crop")
    run_net = lambda: defconnet_on_crops(defconnet, face_crops, hand_crops, np.arange(T),  # noqa: E731
                                         image_size=preset.defconnet_image_size)
    run_net()
    load = os.getloadavg()[0]
    times = [run_net()["seconds"] for _ in range(max(int(args.repeat), 1))]
    s = statistics.median(times)
    records.append({"case": "defconnet", "image_size": preset.defconnet_image_size, "decoder_hidden": preset.defconnet_hidden,
                    "sequence_length": preset.sequence_length, "s": s, "s_per_frame": s / T, "s_each": times,
                    "load_average_1min": load, **common})
    print(f"DefConNet ({preset.defconnet_image_size} px, T = {preset.sequence_length}): {s / T * 1e3:.1f} ms/frame", flush=True)

    from decafsim.learning.data import conditioning_vector

    cond = torch.from_numpy(conditioning_vector(inputs.face_keypoints2d, inputs.face_confidence, inputs.hand_keypoints2d,
                                                inputs.hand_confidence, inputs.image_size, np.tile(np.eye(3), (T, 1, 1))))
    times = []
    with torch.no_grad():
        for r in range(max(int(args.repeat), 1) + 1):
            t0 = time.perf_counter()
            deprinet.sample(cond, preset.depth_samples, generator=torch.Generator().manual_seed(r))
            times.append(time.perf_counter() - t0)
    s = statistics.median(times[1:])
    records.append({"case": "deprinet", "samples": preset.depth_samples, "hidden": preset.deprinet_hidden, "s": s,
                    "s_per_frame": s / T, "s_each": times[1:], "load_average_1min": os.getloadavg()[0], **common})
    print(f"DePriNet (u = {preset.depth_samples}): {s / T * 1e3:.2f} ms/frame", flush=True)
    write(records, args.json)


def agreement(result, ref, inputs, episode, face_mask, *, batched=False) -> dict:
    """How far a device's fit ends from the CPU's fit of the same inputs: the largest head / hand vertex distance
    [mm], the PVE difference [mm] and the final loss ratio (None for a ``batched`` fit, whose final loss is the
    batch's sum over its sequences, not the first sequence's)."""
    mm = 1e3
    head = float(np.abs(result.head_vertices - ref.head_vertices).max() * mm)
    hand = float(np.abs(result.hand_vertices - ref.hand_vertices).max() * mm)
    pve = fit_errors(result, inputs, episode, face_mask)["pve_mm"] - fit_errors(ref, inputs, episode, face_mask)["pve_mm"]
    return {"head_max_mm": head, "hand_max_mm": hand, "pve_difference_mm": float(pve),
            "final_loss_ratio": None if batched else float(result.final["total"] / ref.final["total"])}


def write(records, path):
    if path:
        tmp = path + ".tmp"
        with open(tmp, "w") as f:
            json.dump(records, f, indent=2)
            f.write("\n")
        os.replace(tmp, path)


if __name__ == "__main__":
    main()
