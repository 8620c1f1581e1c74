"""``decafsim view``: look at any result in the browser, or press the head live (docs/view.md).

Examples::

    decafsim view decafsim-demo                      # a run folder of demo / simulate
    decafsim view dataset/ --episode 3               # one episode of `decafsim generate`
    decafsim view decafsim-demo/ssd.usda             # a USD stage written by decafsim
    decafsim view decafsim-demo --screenshot view.png   # a picture from headless Chromium, then exit
    decafsim view --live                             # press the embedded head (or --live scene.yaml)

The page is served on ``--host``/``--port`` (default 127.0.0.1:8080; ``--host 0.0.0.0`` to reach a
headless machine from a laptop, or forward the port with ``ssh -L 8080:localhost:8080``).
"""

from pathlib import Path
from types import SimpleNamespace

NAME = "view"
HELP = "look at a run, dataset, episode or USD stage in the browser, or press the head live (--live)"


def add_arguments(parser):
    parser.add_argument("path", nargs="?", default=None,
                        help="run folder, frames .npz, dataset, episode folder or USD stage (not with --live)")
    parser.add_argument("--port", type=int, default=8080, help="port of the page (default 8080; 0: any free one)")
    parser.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1; 0.0.0.0: every interface)")
    parser.add_argument("--episode", type=int, default=None, help="episode id of a dataset (default: its first)")
    parser.add_argument("--frame", type=int, default=0, help="frame to show first (default 0; -1: the last)")
    parser.add_argument("--screenshot", default=None, metavar="OUT.png",
                        help="render the page in headless Chromium, write OUT.png and exit")
    parser.add_argument("--live", nargs="?", const="default", default=None, metavar="SCENE",
                        help="press the head live: the embedded head, or a scene file's head, hand and stiffness")
    parser.add_argument("--device", default=None, help="Warp device of the live solver: cpu or cuda")
    parser.add_argument("--out", default="decafsim-live", help="folder of the live mode's recorded takes (default ./decafsim-live)")
    parser.add_argument("--size", default="1200x800", metavar="WxH", help="screenshot size in pixels (default 1200x800)")


def write_live_run(recording, folder: Path) -> dict:
    """A take of the live mode as a run folder: ``live_frames.npz``, ``live.usda`` (+ ``.usdc``) when usd-core is
    installed, ``summary.json`` -- what ``decafsim view``, ``decafsim usd-check`` and ``tune fit --observed`` read."""
    import importlib.util

    import numpy as np

    from ._outputs import write_run, write_summary

    usd = importlib.util.find_spec("pxr") is not None
    paths = write_run(SimpleNamespace(recording=recording), folder, name="live", usd=usd, color_by="displacement", progress=False)
    disp = np.linalg.norm(recording.displacement(), axis=2)
    summary = {"frames": recording.frame_count, "vertices": recording.vertex_count, "fps": recording.fps,
               "max_displacement_mm": float(disp.max() * 1e3), "deepest_frame": int(np.argmax(disp.max(axis=1))),
               "contact_vertices_max": int(recording.head_contact.sum(axis=1).max()), "params": recording.params,
               "outputs": paths}
    paths["summary"] = str(write_summary(summary, folder))
    return paths


def _size(text: str):
    from decafsim.errors import DecafsimError

    try:
        w, h = (int(v) for v in text.lower().split("x"))
        if w >= 200 and h >= 200:
            return w, h
    except ValueError:
        pass
    raise DecafsimError(f"--size must be WIDTHxHEIGHT of at least 200x200 pixels, got {text!r}")


def _screenshot(server, out: Path, size, ready_check, say):
    from decafsim.view.browser import HeadlessPage

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".partial.png")
    host = "127.0.0.1" if server.get_host() in ("0.0.0.0", "") else server.get_host()
    with HeadlessPage(f"http://{host}:{server.get_port()}", width=size[0], height=size[1]) as page:
        page.hide_notifications()
        page.wait_until(ready_check, what="the head")
        page.screenshot(tmp)
    tmp.replace(out)
    say(f"wrote {out}")


def run(args) -> int:
    import time

    from decafsim.errors import DecafsimError
    from decafsim.view.browser import head_drawn
    from decafsim.view.server import start_server, stop_server

    say = (lambda *a: None) if args.quiet else print
    size = _size(args.size)
    if args.live is not None:
        if args.path is not None:
            raise DecafsimError(f"give either PATH ({args.path}) or --live [SCENE], not both")
        from decafsim.sim.scenario import DEMO_SCENARIO, load_scenario, scenario_from_dict
        from decafsim.view.live import LiveSolver, LiveViewer

        scenario = scenario_from_dict(DEMO_SCENARIO, where="live") if args.live == "default" else load_scenario(args.live)
        solver = LiveSolver(scenario, device=args.device)
        server = start_server(args.host, args.port, quiet=True)
        viewer = LiveViewer(server, solver, write_run=write_live_run, out=args.out)
    else:
        if args.path is None:
            raise DecafsimError("give a run folder, dataset, episode or USD stage to view, or --live [SCENE]")
        from decafsim.view.loaders import USD_SUFFIXES, load_view
        from decafsim.view.server import RecordingViewer

        def read_usd(path):
            from decafsim.usd import read_recording

            return read_recording(path)

        wants_usd = Path(args.path).suffix.lower() in USD_SUFFIXES or Path(args.path).is_dir()
        view = load_view(args.path, read_usd=read_usd if wants_usd else None, episode=args.episode)
        server = start_server(args.host, args.port, quiet=True)
        viewer = RecordingViewer(server, view)
        viewer.slider.value = args.frame % view.frame_count if args.frame < 0 else min(args.frame, view.frame_count - 1)
    try:
        if args.screenshot:
            _screenshot(server, Path(args.screenshot), size, head_drawn, say)
            return 0
        say(f"decafsim view: open http://{args.host}:{server.get_port()} in a browser (Ctrl-C stops)")
        while True:
            time.sleep(3600.0)
    except KeyboardInterrupt:
        return 0
    finally:
        viewer.close()
        stop_server(server)
