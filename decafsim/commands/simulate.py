"""``decafsim simulate SCENE``: run a scenario from a YAML or JSON scene file.

Writes the same outputs as the demo for that one stiffness kind: ``<name>_frames.npz``,
``displacement.png`` (|displacement| at the deepest frame), ``<name>.usda`` (+ ``.usdc``) and
``summary.json``. See ``decafsim.sim.scenario`` for the file format and ``examples/`` for files.
"""

from pathlib import Path

NAME = "simulate"
HELP = "run a scene file (YAML or JSON: head, hand keyframes, stiffness, solver options)"


def add_arguments(parser):
    parser.add_argument("scene", help="scene file (.yaml, .yml or .json)")
    parser.add_argument("--out", default=None, help="output folder (default: ./<scene name>-out)")
    parser.add_argument("--device", default=None, help="Warp device: cpu or cuda")
    parser.add_argument("--frames", type=int, default=None, help="override the scene's frame count")


def run(args) -> int:
    from decafsim.plotting import render_head_scalar
    from decafsim.sim.scenario import load_scenario
    from decafsim.sim.simulation import run_scenario

    from ._outputs import deepest_displacement_mm, write_run, write_summary

    scenario = load_scenario(args.scene)
    if args.frames is not None:
        if args.frames < 1:
            from decafsim.errors import SceneError

            raise SceneError(f"--frames must be at least 1, got {args.frames}")
        scenario.frames = args.frames
    name = Path(args.scene).stem
    out = Path(args.out) if args.out else Path(f"{name}-out")
    result = run_scenario(scenario, device=args.device, progress=not args.quiet)
    paths = write_run(result, out, name=name, usd=scenario.output["usd"], color_by=scenario.output["color_by"],
                      progress=not args.quiet)
    render_head_scalar(result.recording.head_rest, result.recording.head_faces, deepest_displacement_mm(result),
                       path=out / "displacement.png", title=f"{name}: |displacement| at frame {result.metrics['deepest_frame']}",
                       label="|displacement| [mm]")
    summary = dict(result.metrics)
    summary["outputs"] = {"displacement_png": str(out / "displacement.png"), **paths}
    summary["scenario"] = scenario.to_dict()
    path = write_summary(summary, out)
    if not args.quiet:
        m = result.metrics
        print(f"{name}: max displacement {m['max_displacement_mm']:.2f} mm, penetration {m['max_penetration_before_mm']:.2f}"
              f" -> {m['max_penetration_after_mm']:.3f} mm, {m['ms_per_frame']:.1f} ms/frame; wrote {path}")
    return 0
