"""DefConNet's training step (paper Sec. 3.4, 5.1) at the capture benchmark's ``paper`` sizes, by numeric variant.

One step is what ``decafsim.learning.train`` runs per batch: the forward pass of both ResNet-18 encoders over
B x T face and hand crops, the three decoders, Eq. 1 + Eq. 2 (``train.compute_loss``), the backward pass and
Adam. The batch is synthetic (random crops and labels at the preset's sizes: a step's cost does not depend on the
pixels), built once on the device, so the time is the network's alone (the dataset's batching is not in it).

Variants (``--variants``, comma separated):

* ``fp32``: what ``train`` runs: float32, deterministic algorithms on (cuDNN's convolutions may use TF32,
  torch's default);
* ``fp32-nondet``: the same without deterministic algorithms (cuDNN picks its fastest kernels);
* ``channels-last``: float32, the encoders and crops in channels-last memory layout;
* ``bf16``: the forward pass under ``torch.autocast(dtype=bfloat16)`` (weights, gradients and Adam in float32);
* ``bf16-channels-last``: both.

Each variant runs ``--warmup`` steps, then ``--steps`` timed steps (synchronised at the end); the record has the
median of ``--rounds`` rounds in ms per step and the images per second through the encoders.

``--train DATASET`` also times ``decafsim.learning.train`` itself (a dataset with the preset's crop size, e.g.
224 px): ``--epochs`` epochs at the preset's DefConNet settings, no validation split, nothing written; the record has
the run's time per training step (start-up and the per-epoch evaluation pass included) beside the network's own.

    python benchmarks/bench_defconnet.py --device cpu --image-size 64 --steps 2 --rounds 1      # a quick look
    python benchmarks/bench_defconnet.py --device cpu --train DS --epochs 1 --image-size 32 --variants fp32
    bash benchmarks/gpu/run.sh ~/w $OUT python benchmarks/bench_defconnet.py --device cuda \\
        --json $OUT/bench_defconnet_h100.json                                             # on a GPU
"""

import argparse
import contextlib
import json
import os
import platform
import statistics
import sys
import time

VARIANTS = ("fp32", "fp32-nondet", "channels-last", "bf16", "bf16-channels-last")


def synthetic_batch(torch, *, batch, frames, image_size, face_vertices, hand_vertices, device, seed=0):
    """A batch of :class:`~decafsim.learning.data.FrameDataset`'s DefConNet keys at the given sizes: crops float
    [B, T, 3, P, P] in [0, 1], contacts float [B, V] / [B, Vh] (~3 % in contact), displacement float [B, V, 3] [m]
    (a few mm where in contact)."""
    g = torch.Generator().manual_seed(seed)
    shape = (batch, frames, 3, image_size, image_size)
    face_contact = (torch.rand(batch, face_vertices, generator=g) < 0.03).float()
    disp = torch.randn(batch, face_vertices, 3, generator=g) * 0.003 * face_contact[..., None]
    out = {"face_image": torch.rand(shape, generator=g), "hand_image": torch.rand(shape, generator=g),
           "face_contact": face_contact, "hand_contact": (torch.rand(batch, hand_vertices, generator=g) < 0.03).float(),
           "displacement": disp}
    return {k: v.to(device) for k, v in out.items()}


def time_variant(variant, *, config, batch, face_vertices, hand_vertices, device, warmup, steps, rounds):
    """{"variant", "ms_per_step" (median of the rounds), "ms_rounds", "images_per_s", "loss"} of one variant."""
    import torch

    from decafsim.learning.train import build_network, compute_loss

    prev = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(variant != "fp32-nondet")
    torch.backends.cudnn.benchmark = variant == "fp32-nondet"
    try:
        torch.manual_seed(0)
        model = build_network(config, face_vertex_count=face_vertices, hand_vertex_count=hand_vertices).to(device)
        model.train()
        data = dict(batch)
        if "channels-last" in variant:
            model = model.to(memory_format=torch.channels_last)
            for key in ("face_image", "hand_image"):  # [B, T, 3, P, P]: channels-last per frame once flattened
                b = data[key]
                flat = b.reshape(-1, *b.shape[2:]).contiguous(memory_format=torch.channels_last)
                data[key] = flat.view(b.shape)
        opt = torch.optim.Adam(model.parameters(), lr=config.lr)
        autocast = (torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16)
                    if variant.startswith("bf16") else contextlib.nullcontext())

        def step():
            with autocast:
                loss, _, _ = compute_loss(model, data, config)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            return loss

        sync = torch.cuda.synchronize if torch.device(device).type == "cuda" else (lambda: None)
        for _ in range(warmup):
            loss = step()
        sync()
        times = []
        for _ in range(rounds):
            t0 = time.perf_counter()
            for _ in range(steps):
                loss = step()
            sync()
            times.append((time.perf_counter() - t0) / steps * 1e3)
        ms = statistics.median(times)
        images = 2 * data["face_image"].shape[0] * data["face_image"].shape[1]
        return {"variant": variant, "ms_per_step": ms, "ms_rounds": times, "images_per_s": images / ms * 1e3,
                "loss": float(loss.item())}
    finally:
        torch.use_deterministic_algorithms(prev)
        torch.backends.cudnn.benchmark = False


def time_training(data, *, config, device, repeat=1):
    """{"case": "train", "s": [per run], "steps": training steps per run, "ms_per_step": the fastest run's time per
    step} of ``train(data, None, config, device=device)`` (wall time, the first run's CUDA start-up included)."""
    from decafsim.learning.train import train

    times, steps = [], 0
    for _ in range(repeat):
        t0 = time.perf_counter()
        r = train(data, None, config, progress=False, plot=False, device=device)
        times.append(time.perf_counter() - t0)
        steps = len(r.step_losses)
    return {"case": "train", "s": times, "steps": steps, "ms_per_step": min(times) / max(steps, 1) * 1e3}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda", help="torch device (cuda)")
    parser.add_argument("--variants", default=",".join(VARIANTS), help=f"comma list of {', '.join(VARIANTS)}")
    parser.add_argument("--batch", type=int, default=None, help="batch (default: the paper preset's, 8)")
    parser.add_argument("--image-size", type=int, default=None, help="crop side [px] (default: the preset's, 224)")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--train", default=None, metavar="DATASET",
                        help="also time decafsim.learning.train on this dataset (--epochs epochs)")
    parser.add_argument("--epochs", type=int, default=2, help="epochs of --train (2)")
    parser.add_argument("--repeat", type=int, default=2, help="runs of --train; the fastest counts (2)")
    parser.add_argument("--json", default=None, help="write the record here")
    args = parser.parse_args(argv)

    import torch

    from decafsim.learning.benchmark import PRESETS
    from decafsim.learning.train import TrainConfig, training_device

    preset = PRESETS["paper"]
    device = training_device(args.device)  # sets cuBLAS's fixed workspace for deterministic algorithms on CUDA
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = sorted(set(variants) - set(VARIANTS))
    if unknown:
        parser.error(f"unknown variant(s) {', '.join(unknown)}; choose from {', '.join(VARIANTS)}")
    size = args.image_size or preset.defconnet_image_size
    batch_size = args.batch or preset.defconnet_batch
    config = TrainConfig(network="defconnet", batch_size=batch_size, lr=preset.lr, image_size=size,
                         decoder_hidden=preset.defconnet_hidden, sequence_length=preset.sequence_length)
    face_vertices, hand_vertices = 4980, 1500  # the default head and the embedded hand
    batch = synthetic_batch(torch, batch=batch_size, frames=preset.sequence_length, image_size=size,
                            face_vertices=face_vertices, hand_vertices=hand_vertices, device=device)
    rows = []
    for v in variants:
        r = time_variant(v, config=config, batch=batch, face_vertices=face_vertices, hand_vertices=hand_vertices,
                         device=device, warmup=args.warmup, steps=args.steps, rounds=args.rounds)
        rows.append(r)
        print(f"{v:20s} {r['ms_per_step']:8.2f} ms/step  {r['images_per_s']:8.0f} images/s  loss {r['loss']:.4g}",
              flush=True)
    if args.train:
        cfg = TrainConfig(network="defconnet", epochs=args.epochs, batch_size=batch_size, lr=preset.lr,
                          image_size=size, decoder_hidden=preset.defconnet_hidden,
                          sequence_length=preset.sequence_length, val_fraction=0.0)
        r = time_training(args.train, config=cfg, device=str(device), repeat=args.repeat)
        rows.append(r)
        print(f"{'train':20s} {r['ms_per_step']:8.2f} ms/step  ({r['steps']} steps, runs {r['s']} s)", flush=True)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu"
    doc = {"command": " ".join([os.path.basename(sys.executable), *sys.argv]), "device": str(device),
           "device_name": name, "torch_version": str(torch.__version__), "batch": batch_size,
           "frames": preset.sequence_length, "image_size": size, "decoder_hidden": preset.defconnet_hidden,
           "face_vertices": face_vertices, "hand_vertices": hand_vertices, "warmup": args.warmup,
           "steps": args.steps, "rounds": args.rounds, "rows": rows}
    if args.json:
        tmp = args.json + ".tmp"
        with open(tmp, "w") as f:
            json.dump(doc, f, indent=1)
        os.replace(tmp, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
