"""``decafsim demo``: the main job on the embedded assets.

The index finger of the embedded right hand pokes the left cheek of the embedded head 15 mm
deep and withdraws over 50 frames at 50 fps; XPBD with skull-skin-distance (SSD) stiffness
resolves the contact, and the same poke with uniform stiffness (same mean) is run beside it
(paper Fig. 6). Writes into ``--out``:

- ``stiffness.png``   the SSD stiffness map (front and side views)
- ``displacement.png`` |displacement| at the deepest frame, SSD beside uniform (front and side)
- ``scene.png``       the deepest frame ray-traced (decafsim.render) from the demo camera, SSD beside uniform
- ``ssd_frames.npz``, ``uniform_frames.npz``  head vertices per frame, displacement, contact labels
- ``ssd.usda`` (+ ``ssd.usdc``)  the SSD run as a USD stage (check it with ``decafsim usd-check``)
- ``summary.json``    frames, vertices, max_displacement_mm, penetration before/after, ms_per_frame, device
"""

from pathlib import Path

NAME = "demo"
HELP = "run the main job on the embedded head, skull and hand (SSD vs uniform stiffness poke)"


def add_arguments(parser):
    parser.add_argument("--out", default="decafsim-demo", help="output folder (default: ./decafsim-demo)")
    parser.add_argument("--device", default=None, help="Warp device: cpu or cuda (default: Warp's default)")
    parser.add_argument("--frames", type=int, default=None, help="override the frame count (default 50)")
    parser.add_argument("--no-usd", action="store_true", help="skip the USD export")


def run(args) -> int:
    from decafsim.plotting import render_head_comparison, render_head_scalar
    from decafsim.sim.scenario import DEMO_SCENARIO, scenario_from_dict
    from decafsim.sim.simulation import load_scene_head, run_scenario, scene_stiffness

    from ._outputs import deepest_displacement_mm, demo_camera, render_frames, write_run, write_summary

    data = dict(DEMO_SCENARIO)
    if args.frames is not None:
        data["frames"] = args.frames
        data["hand"] = dict(DEMO_SCENARIO["hand"])
        f = args.frames
        data["hand"]["keyframes"] = [[0, -0.02], [f // 2, 0.015], [max(f - 1, 1), -0.02]]
    scenario = scenario_from_dict(data, where="demo")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    progress = not args.quiet
    say = (lambda *a: None) if args.quiet else print

    head = load_scene_head(scenario)
    ssd = scene_stiffness(scenario, head, kind="ssd", device=args.device)
    uniform = scene_stiffness(scenario, head, kind="uniform", device=args.device)
    render_head_scalar(head.V, head.F, ssd.stiffness, path=out / "stiffness.png",
                       title="SSD stiffness s (paper Eq. 15-16)", label="stiffness s")
    say(f"wrote {out / 'stiffness.png'}")

    results = {}
    for kind, smap in (("ssd", ssd), ("uniform", uniform)):
        results[kind] = run_scenario(scenario, stiffness_kind=kind, device=args.device, progress=progress,
                                     head=head, stiffness_map=smap)
    camera = demo_camera(head)
    for result in results.values():
        result.recording.camera = camera  # /World/Camera in the USD stage, the view of scene.png
    paths = {}
    for kind, result in results.items():
        paths[kind] = write_run(result, out, name=kind, usd=scenario.output["usd"] and kind == "ssd" and not args.no_usd,
                                color_by=scenario.output["color_by"], progress=progress)
    render_head_comparison(
        head.V, head.F,
        [deepest_displacement_mm(results["ssd"]), deepest_displacement_mm(results["uniform"])],
        titles=["SSD stiffness", "uniform stiffness (same mean)"],
        path=out / "displacement.png",
        label="|displacement| [mm]",
    )
    say(f"wrote {out / 'displacement.png'}")
    render_frames([results["ssd"].recording, results["uniform"].recording],
                  [results["ssd"].metrics["deepest_frame"], results["ssd"].metrics["deepest_frame"]],
                  ["SSD stiffness", "uniform stiffness (same mean)"], out / "scene.png", camera=camera)
    say(f"wrote {out / 'scene.png'}")
    summary = dict(results["ssd"].metrics)
    summary["stiffness"] = {
        "exponent": float(ssd.exponent),
        "mean": float(ssd.stiffness.mean()),
        "min": float(ssd.stiffness.min()),
        "max": float(ssd.stiffness.max()),
        "distance_mm_min": float(ssd.distance.min() * 1e3),
        "distance_mm_max": float(ssd.distance.max() * 1e3),
    }
    summary["uniform"] = results["uniform"].metrics
    summary["outputs"] = {"stiffness_png": str(out / "stiffness.png"), "displacement_png": str(out / "displacement.png"),
                          "scene_png": str(out / "scene.png"), **paths}
    summary["scenario"] = scenario.to_dict()
    path = write_summary(summary, out)
    m = results["ssd"].metrics
    say(
        f"SSD: max displacement {m['max_displacement_mm']:.2f} mm, penetration {m['max_penetration_before_mm']:.2f} mm "
        f"before -> {m['max_penetration_after_mm']:.3f} mm after, {m['ms_per_frame']:.1f} ms/frame on {m['device']}; "
        f"uniform: max displacement {results['uniform'].metrics['max_displacement_mm']:.2f} mm"
    )
    say(f"wrote {path}")
    return 0
