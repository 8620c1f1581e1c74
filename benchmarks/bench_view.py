"""`decafsim view --live` on the default head: simulated and displayed frames per second.

The live page's two threads run as in the command (solver at most ``--fps`` frames/s of wall time,
display at most 25 head pictures/s) while a third moves the fingertip handle in and out of the left
cheek at 1 Hz (20 mm in front of the skin to 15 mm deep), so every frame differs and is sent. Counted
over ``--seconds``: frames stepped by the solver, head pictures encoded and queued to the page
(``HeadScene.updates``; no browser connected: what a laptop's browser would draw is its own business),
and their minimum, the "simulated and displayed" rate. Also the milliseconds of one solver step and of
one head picture (GLB encoding).

    python benchmarks/bench_view.py --device cpu --seconds 10 --json out.json
"""

import argparse
import json
import threading
import time

import numpy as np


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--fps", type=float, default=50.0, help="the solver's frames per second of wall time at most")
    parser.add_argument("--substeps", type=int, default=4)
    parser.add_argument("--iterations", type=int, default=4)
    parser.add_argument("--json", help="write the record to this file")
    args = parser.parse_args()

    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    from decafsim.geometry.topology import vertex_normals
    from decafsim.sim.scenario import DEMO_SCENARIO, scenario_from_dict
    from decafsim.view.glb import colormap_rgb, mesh_glb
    from decafsim.view.live import LiveSettings, LiveSolver, LiveViewer
    from decafsim.view.server import start_server, stop_server

    settings = LiveSettings(substeps=args.substeps, iterations=args.iterations, fps=args.fps)
    solver = LiveSolver(scenario_from_dict(DEMO_SCENARIO, where="bench"), device=args.device, settings=settings)
    head = solver.head
    normal = vertex_normals(head.V, head.F)[head.named_points["left_cheek"]]
    server = start_server("127.0.0.1", 0)
    viewer = LiveViewer(server, solver)
    stop = threading.Event()

    def press():
        t0 = time.perf_counter()
        while not stop.is_set():
            depth = 0.0175 * (1.0 - np.cos(2.0 * np.pi * (time.perf_counter() - t0)))  # 0 .. 35 mm along -normal
            viewer.handle.position = tuple(solver.tip - depth * normal)
            stop.wait(0.01)

    presser = threading.Thread(target=press, daemon=True)
    time.sleep(2.0)  # first frames: kernel loading
    presser.start()
    steps0, shown0, t0 = solver.steps, viewer.scene.updates, time.perf_counter()
    step_ms = []
    while time.perf_counter() - t0 < args.seconds:
        time.sleep(0.1)
        frame = solver.latest()
        step_ms.append(frame.step_s * 1e3)
    elapsed = time.perf_counter() - t0
    steps, shown = solver.steps - steps0, viewer.scene.updates - shown0
    stop.set()
    presser.join()
    frame = solver.latest()
    viewer.close()
    stop_server(server)
    colors = colormap_rgb(np.linalg.norm(frame.head - head.V, axis=1) * 1e3, vmin=0.0, vmax=10.0)
    t = time.perf_counter()
    for _ in range(10):
        mesh_glb(frame.head, head.F, colors)
    glb_ms = (time.perf_counter() - t) / 10 * 1e3
    record = {"case": "view_live_default_head", "device": args.device, "vertices": int(len(head.V)),
              "substeps": args.substeps, "iterations": args.iterations, "solver_fps_cap": args.fps, "seconds": elapsed,
              "simulated_fps": steps / elapsed, "displayed_fps": shown / elapsed,
              "simulated_and_displayed_fps": min(steps, shown) / elapsed,
              "step_ms_median": float(np.median(step_ms)), "head_picture_ms": glb_ms}
    print(f"live view, default head ({record['vertices']} vertices) on {args.device}, {args.substeps} substeps x "
          f"{args.iterations} iterations: simulated {record['simulated_fps']:.1f} frames/s (step {record['step_ms_median']:.1f} ms), "
          f"displayed {record['displayed_fps']:.1f} frames/s (picture {glb_ms:.1f} ms) -> simulated and displayed "
          f"{record['simulated_and_displayed_fps']:.1f} frames/s over {elapsed:.1f} s")
    if args.json:
        with open(args.json, "w") as f:
            json.dump([record], f, indent=2)


if __name__ == "__main__":
    main()
