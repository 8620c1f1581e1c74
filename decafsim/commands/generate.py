"""``decafsim generate --out DIR --episodes N --seed S``: synthetic hand-face episodes at scale.

Each episode is one of the paper's actions (Table 1) with a sampled identity, expression,
head and hand motion, camera and light, simulated with XPBD and written with labels and
images (docs/generate.md, docs/dataset.md). A progress bar shows frames, rate and ETA; an
interrupted run finishes with ``--resume``; the same seed gives the same dataset for any
``--workers`` / ``--gpus`` / ``--ray`` / ``--batch``.

``--head-model FLAME.pkl`` / ``--hand-model MANO_RIGHT.pkl`` write the episodes in the topologies
of those models (head and hand vertices, faces, landmarks and contacts; the SSD stiffness on the
FLAME template: against ``--skull`` when given, else the default head's map carried over, as
``decafsim stiffness --head-model`` computes it), so networks trained on them run on the Decaf
release's FLAME / MANO labels. Nothing of FLAME or MANO ships with decafsim (docs/dataset.md).

``--volumetric`` simulates the skull-backed tet head (:mod:`decafsim.data.volumetric_episode`) instead of the
surface shell: the same episodes, labels and images, the skin pushed by the hand through the tissue; it takes
decafsim's own head only (not ``--head-model``).

Also runnable without the CLI registry: ``python -m decafsim.commands.generate ...``.
"""

import sys

NAME = "generate"
HELP = "generate a synthetic dataset of hand-face interaction episodes (XPBD, labels, images)"


def add_arguments(parser):
    parser.add_argument("--out", required=True, help="dataset folder (new or empty; with --resume an interrupted one)")
    parser.add_argument("--episodes", type=int, required=True, help="number of episodes N (ids 0..N-1)")
    parser.add_argument("--seed", type=int, default=0, help="run seed (episode i uses SeedSequence(seed, spawn_key=(i,)))")
    parser.add_argument("--frames", type=int, default=30, help="frames per episode (default 30)")
    parser.add_argument("--fps", type=float, default=30.0, help="frame rate [1/s] (default 30)")
    parser.add_argument("--resolution", type=int, default=224, help="image width = height [px] (default 224)")
    parser.add_argument("--crop-size", type=int, default=None, help="face / hand crop side [px] (default: resolution)")
    parser.add_argument("--substeps", type=int, default=10, help="XPBD substeps per frame (default 10)")
    parser.add_argument("--iterations", type=int, default=10, help="XPBD iterations per substep (default 10)")
    parser.add_argument("--volumetric", action="store_true",
                        help="simulate the skull-backed volumetric head (tets between skin and skull, the skull nodes "
                             "kinematic) instead of the surface head; same episodes and file schema (docs/generate.md)")
    parser.add_argument("--dynamics", choices=("xpbd", "xpbd_warm", "implicit"), default="xpbd",
                        help="the surface head's time stepping: xpbd (default, --substeps x --iterations), xpbd_warm "
                             "(the same with warm-started multipliers: rests at the material's equilibrium) or implicit "
                             "(backward Euler: rests at the material's equilibrium; slower); docs/solver.md")
    parser.add_argument("--cheek-sides", choices=("random", "alternate"), default="random",
                        help="the cheek side of each episode's target: random (default) or alternate (per 24 episodes: "
                             "any 48 from a multiple of 24 hold every action x expression x side once)")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--workers", type=int, default=1,
                       help="worker processes on this machine (default 1); with --device cuda ~1.5 x the cores (24 workers "
                            "on a 16-core H100 machine made ~1,300 labelled frames/s, 1 worker ~150)")
    group.add_argument("--ray", default=None, metavar="ADDRESS",
                       help="run on Ray: 'auto' or a cluster address; every task writes its episodes into --out, which "
                            "must be a path every node mounts at the same place (docs/generate.md)")
    parser.add_argument("--gpus", default=None, metavar="LIST",
                        help="with --device cuda: the GPUs to use, e.g. 0,2 (default: every visible GPU); the workers go "
                             "round robin over them, one MPS daemon per GPU")
    parser.add_argument("--ray-tasks-per-gpu", type=int, default=1, metavar="K",
                        help="with --ray and --device cuda: K tasks share each GPU (each asks for 1/K of one; default 1)")
    parser.add_argument("--ray-cpus-per-task", type=float, default=1.0, metavar="C",
                        help="with --ray: CPUs each task asks for (default 1)")
    parser.add_argument("--batch", type=int, default=None,
                        help="episodes solved together as scenes of one model (default 1 on CPU, 128 on CUDA: the GPU "
                             "solver runs one thread block per scene, and 128 scenes cost ~0.25 ms per labelled frame on "
                             "an H100, 64 cost 0.43); give every worker a batch: episodes >= workers x batch")
    parser.add_argument("--resume", action="store_true", help="finish an interrupted run in --out")
    parser.add_argument("--device", default="cpu",
                        help="Warp device of the workers: cpu, cuda (every visible GPU, or --gpus) or cuda:K (default cpu)")
    parser.add_argument("--cuda-mps", choices=("auto", "on", "off"), default="auto",
                        help="with --device cuda and --workers > 1: run the workers under a private CUDA MPS daemon, so "
                             "their kernels share the GPU instead of time-slicing it; auto (default): where "
                             "nvidia-cuda-mps-control starts one that serves a context, on: required, off: never")
    parser.add_argument("--hand", default="right", choices=("right", "left"), help="hand side (default right)")
    parser.add_argument("--head-model", metavar="FLAME.pkl", default=None,
                        help="FLAME model file (generic_model.pkl / .npz): episodes in its topology (default: decafsim's head)")
    parser.add_argument("--hand-model", metavar="MANO.pkl", default=None,
                        help="MANO model file of the --hand side (MANO_RIGHT.pkl / .npz): episodes in its topology")
    parser.add_argument("--skull", metavar="SKULL", default=None,
                        help="with --head-model: the subject's skull mesh [m] inside the FLAME template, for the SSD "
                             "stiffness (default: the default head's map carried over)")
    parser.add_argument("--usd", action="store_true", help="also write usd/ep_XXXXXX.usda per episode")
    parser.add_argument("--no-contact-sheet", action="store_true", help="skip the per-episode preview PNG")
    parser.add_argument("--no-compress", action="store_true", help="store the npz files uncompressed (faster)")


def run(args) -> int:
    from decafsim.data.episode import SimConfig
    from decafsim.data.generate import default_batch, generate
    from decafsim.io import UserModels

    config = SimConfig(frames=args.frames, fps=args.fps, resolution=args.resolution,
                       crop_size=args.crop_size if args.crop_size is not None else min(args.resolution, 224),
                       substeps=args.substeps, iterations=args.iterations, volumetric=bool(getattr(args, "volumetric", False)),
                       cheek_sides=getattr(args, "cheek_sides", "random"), dynamics=getattr(args, "dynamics", "xpbd"))
    quiet = getattr(args, "quiet", False)
    result = generate(args.out, episodes=args.episodes, seed=args.seed, config=config, workers=args.workers, ray=args.ray,
                      resume=args.resume, device=args.device, batch_size=default_batch(args.batch, args.device), hand_side=args.hand,
                      progress=not quiet, contact_sheet=not args.no_contact_sheet, compress=not args.no_compress,
                      after_episode=write_usd_stage if args.usd else None, cuda_mps=args.cuda_mps, gpus=args.gpus,
                      ray_tasks_per_gpu=args.ray_tasks_per_gpu, ray_cpus_per_task=args.ray_cpus_per_task,
                      models=UserModels.from_paths(getattr(args, "head_model", None), getattr(args, "hand_model", None),
                                                   getattr(args, "skull", None)))
    if not quiet:
        where = (f" on GPU {','.join(map(str, result.gpus))}" if result.gpus else
                 f" on {len(result.nodes)} Ray node{'s' if len(result.nodes) != 1 else ''}" if result.nodes else "")
        print(f"{result.root}: wrote {result.written} episodes ({result.frames} frames, {result.frames_per_s:.1f} frames/s)"
              f"{where}, {result.skipped} already complete")
    return 0


def write_usd_stage(out, episode_id) -> None:
    """``--usd``: the episode's stage as ``OUT/usd/ep_XXXXXX.usda`` (:func:`decafsim.usd.write_episode`)."""
    import os

    from decafsim.data.dataset import format as fmt
    from decafsim.usd import write_episode

    write_episode(out, episode_id, os.path.join(out, "usd", f"{fmt.episode_folder(episode_id)}.usda"))


def main(argv=None) -> int:
    """Entry point of ``python -m decafsim.commands.generate`` (same behaviour as ``decafsim generate``)."""
    import argparse

    from decafsim._warp_runtime import hide_in_spawned_processes
    from decafsim.cli import GLOBAL_FLAGS, start_warp
    from decafsim.errors import DecafsimError

    parser = argparse.ArgumentParser(prog="decafsim generate", description=HELP)
    for flag, help_text in GLOBAL_FLAGS.items():
        parser.add_argument(flag, action="store_true", help=help_text)
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        with hide_in_spawned_processes():
            if not start_warp("decafsim generate", args.device):
                return 1
            return run(args)
    except DecafsimError as exc:
        print(f"decafsim generate: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("decafsim generate: interrupted (rerun with --resume to finish)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
