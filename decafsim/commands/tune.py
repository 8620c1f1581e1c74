"""``decafsim tune``: stiffness sweeps and gradient-based calibration (issue #7, docs/tuning.md).

Examples::

    decafsim tune sweep poke.yaml --param exponent=1,2,4,8 --param scale=0.5,1,2 --out sweep/
    decafsim tune fit poke.yaml --observed poke-out/poke_frames.npz --params region --start uniform --out fit/

``sweep`` runs every combination as batched scenes of one Model and writes ``sweep.csv``,
``sweep.json``, ``metrics.png`` and ``heatmaps.png``. ``fit`` calibrates the stiffness
parameters against observed head vertices (any npz with ``head_vertices`` [T, n, 3] [m],
e.g. what ``decafsim simulate`` writes) by Adam through the differentiable XPBD rollout and
writes ``stiffness.npz`` (StiffnessMap), ``fit.npz``, ``fit.json`` (values, loss curve,
identifiability), ``loss.png``, ``stiffness.png``, ``fitted_frames.npz`` and ``fitted.usda``
(+ ``.usdc``, coloured by stiffness).
"""

import json
from pathlib import Path

NAME = "tune"
HELP = "tune tissue stiffness: parameter sweeps (batched) and calibration against observed deformation"


def add_arguments(parser):
    """Sub-commands ``sweep`` and ``fit`` (the cli adds ``--quiet`` to both, and to ``tune`` itself)."""
    sub = parser.add_subparsers(dest="tune_command", metavar="{sweep,fit}", required=True)
    sw = sub.add_parser("sweep", help="run every combination of parameter values as batched scenes")
    sw.add_argument("scene", help="scene file (.yaml/.json)")
    sw.add_argument("--param", action="append", default=[], metavar="NAME=V1,V2",
                    help="exponent | scale | track_scale | <region> (a stiffness factor); repeat for a grid")
    sw.add_argument("--out", required=True, help="output folder")
    sw.add_argument("--frames", type=int, default=None, help="override the scene's frame count")
    sw.add_argument("--batch", type=int, default=16, help="scenes per Model (default 16)")
    sw.add_argument("--device", default=None, help="Warp device: cpu or cuda")
    ft = sub.add_parser("fit", help="fit stiffness parameters to observed head vertices by gradient descent")
    ft.add_argument("scene", help="scene file (.yaml/.json) of the observed motion")
    ft.add_argument("--observed", required=True, help="npz with head_vertices [frames, vertices, 3] [m] (NaN = unobserved)")
    ft.add_argument("--params", choices=("region", "exponent", "vertex"), default="region", help="parameterisation")
    ft.add_argument("--regions", default=None, help="comma-separated regions to fit (default: all of the head's)")
    ft.add_argument("--start", choices=("scene", "uniform"), default="scene",
                    help="start from the scene's stiffness map or a uniform s (--start-value)")
    ft.add_argument("--start-value", type=float, default=0.5, help="s of the uniform start (default 0.5)")
    ft.add_argument("--iterations", type=int, default=40, help="Adam iterations (default 40)")
    ft.add_argument("--lr", type=float, default=0.1, help="Adam step in log units, cosine-decayed to lr/10 (default 0.1)")
    ft.add_argument("--bounds", default="0.05,20", help="low,high box of each factor (default 0.05,20)")
    ft.add_argument("--smoothness", type=float, default=1.0e-3, help="vertex params: cotangent-Laplacian prior weight")
    ft.add_argument("--frames", type=int, default=None, help="frames of the rollout (default: all observed)")
    ft.add_argument("--probes", type=int, default=8, help="random probes of the identifiability estimate (0: skip)")
    ft.add_argument("--noise-mm", type=float, default=0.1, help="observation noise [mm] for the identifiability report")
    ft.add_argument("--no-usd", action="store_true", help="do not write the USD of the fitted run")
    ft.add_argument("--solver", choices=("dynamic", "static"), default="dynamic",
                    help="dynamic: the scene's XPBD rollout (taped); static: each frame's equilibrium (SolverStatic, "
                         "adjoint gradients: the fit does not depend on substeps; for observations at rest)")
    ft.add_argument("--device", default=None, help="Warp device: cpu or cuda")
    ft.add_argument("--out", required=True, help="output folder")


def _problem(args):
    from decafsim.errors import SceneError
    from decafsim.sim.scenario import load_scenario
    from decafsim.tuning.sweep import TuneProblem

    scenario = load_scenario(args.scene)
    if args.frames is not None:
        if args.frames < 1:
            raise SceneError(f"--frames must be at least 1, got {args.frames}")
        scenario.frames = args.frames
    return TuneProblem.from_scenario(scenario, device=args.device)


def _write_json(path, doc):
    tmp = Path(str(path) + ".partial")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    tmp.replace(path)


def run_sweep_command(args) -> int:
    from decafsim.errors import SceneError
    from decafsim.tuning.sweep import parse_param, run_sweep, write_sweep

    if not args.param:
        raise SceneError("tune sweep: give at least one --param NAME=V1,V2,... (e.g. --param exponent=1,2,4,8)")
    grid = dict(parse_param(p) for p in args.param)
    problem = _problem(args)
    rows = run_sweep(problem, grid, batch=args.batch, device=args.device, progress=not args.quiet)
    paths = write_sweep(problem, rows, grid, args.out)
    if not args.quiet:
        for r in rows:
            label = ", ".join(f"{k}={r[k]:g}" for k in grid)
            print(f"{label:32s} max |u| {r['max_displacement_mm']:6.2f} mm  penetration {r['max_penetration_mm']:.3f} mm"
                  f"  residual {r['residual']:.4f}")
        print(f"wrote {paths['csv']}, {paths['json']}, {paths['metrics_png']}, {paths['heatmaps_png']}")
    return 0


def _params(args, problem):
    import numpy as np

    from decafsim.errors import StiffnessError
    from decafsim.tuning import params as tp

    try:
        bounds = tuple(float(b) for b in args.bounds.split(","))
    except ValueError:
        raise StiffnessError(f"--bounds must be LOW,HIGH factors, got {args.bounds!r}") from None
    if len(bounds) != 2:
        raise StiffnessError(f"--bounds must be LOW,HIGH factors, got {args.bounds!r}")
    if args.start == "uniform":
        if not 0.0 <= args.start_value <= 1.0:
            raise StiffnessError(f"--start-value must lie in [0, 1], got {args.start_value}")
        problem.base_stiffness = np.full(problem.vertex_count, float(args.start_value))
    if args.params == "exponent":
        if problem.distance_hat is None:
            raise StiffnessError("--params exponent needs the skull-skin distance of the head")
        b0 = problem.exponent if args.start == "scene" else 4.0
        return tp.ExponentParams(problem.distance_hat, exponent=b0, scale_bounds=bounds)
    if args.params == "vertex":
        return tp.VertexParams(problem.base_stiffness, problem.V, problem.F, free=~problem.pinned,
                               smoothness=args.smoothness, bounds=bounds)
    names = list(problem.regions) if args.regions is None else [r.strip() for r in args.regions.split(",") if r.strip()]
    unknown = [r for r in names if r not in problem.regions]
    if unknown:
        raise StiffnessError(f"--regions: unknown region(s) {unknown}; the head has {sorted(problem.regions)}")
    return tp.RegionParams(problem.base_stiffness, {r: problem.regions[r] for r in names}, bounds=bounds)


def _loss_plot(result, path, names):
    import numpy as np

    from decafsim._optional import require

    mpl = require("matplotlib")
    mpl.use("Agg")
    plt = require("matplotlib.pyplot")
    loss = np.array([h["loss"] for h in result.history])
    loss = np.maximum(loss, loss[loss > 0].min() if (loss > 0).any() else 1e-12)  # an exact fit has loss 0
    xs = np.array([h["x"] for h in result.history])
    fig, axes = plt.subplots(1, 2 if len(names) <= 16 else 1, figsize=(9 if len(names) <= 16 else 4.5, 3.2), squeeze=False)
    axes[0, 0].semilogy(loss, "k.-")
    axes[0, 0].set_xlabel("iteration")
    axes[0, 0].set_ylabel("loss [mm$^2$]")
    if len(names) <= 16:
        for k, n in enumerate(names):
            axes[0, 1].semilogy(np.exp(xs[:, k]), label=n)
        axes[0, 1].set_xlabel("iteration")
        axes[0, 1].set_ylabel("factor / exponent")
        axes[0, 1].legend(fontsize=6)
    fig.tight_layout()
    tmp = str(path) + ".partial.png"
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    Path(tmp).replace(path)


def run_fit_command(args) -> int:
    import numpy as np

    from decafsim.plotting import render_head_scalar
    from decafsim.tuning.fit import fit_stiffness, fitted_map, fitted_recording, load_observed

    problem = _problem(args)
    observed = load_observed(args.observed, problem)
    params = _params(args, problem)
    frames = min(problem.frames, observed.shape[0])
    rollout = None
    if args.solver == "static":
        from decafsim.tuning.static_fit import StaticRollout

        rollout = StaticRollout(problem, frames=frames, device=args.device)
    result = fit_stiffness(problem, observed, params, iterations=args.iterations, lr=args.lr, lr_final=args.lr / 10.0,
                           frames=frames, device=args.device, progress=not args.quiet, probes=args.probes,
                           noise_mm=args.noise_mm, rollout=rollout)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    smap, clipped = fitted_map(problem, result)
    smap.save(out / "stiffness.npz")
    tmp = out / "fit.partial.npz"
    np.savez(tmp, names=np.array(result.names), x=result.x, stiffness=result.stiffness, scale=np.float64(result.scale),
             loss=np.array([h["loss"] for h in result.history]))
    tmp.replace(out / "fit.npz")
    _loss_plot(result, out / "loss.png", result.names)
    render_head_scalar(problem.V, problem.F, np.clip(result.stiffness, 0.0, 1.0), out / "stiffness.png",
                       title=f"fitted ({args.params})", label="stiffness s", vmin=0.0, vmax=1.0)
    rec = fitted_recording(problem, result, frames=frames, device=args.device, rollout=rollout)
    rec.save(out / "fitted_frames.npz")
    usd = []
    if not args.no_usd:
        from decafsim.usd import write_recording

        usd = [str(p) for p in write_recording(rec, out / "fitted.usda", color_by="stiffness")]
    small = len(result.names) <= 64
    summary = {
        "scene": str(args.scene), "observed": str(args.observed), "params": args.params, "solver": args.solver,
        "frames": frames,
        "values": result.values if small else None, "scale": result.scale, "loss_mm2": result.loss,
        "loss_history_mm2": [h["loss"] for h in result.history], "iterations": args.iterations,
        "clipped_vertices": clipped, "seconds": result.seconds, "forward_s": result.forward_s,
        "backward_s": result.backward_s,
        "identifiability": result.identifiability if small or result.identifiability is None else {
            k: v for k, v in result.identifiability.items() if k != "parameters"},
        "outputs": {"stiffness": str(out / "stiffness.npz"), "fit": str(out / "fit.npz"), "loss_png": str(out / "loss.png"),
                    "stiffness_png": str(out / "stiffness.png"), "frames": str(out / "fitted_frames.npz"), "usd": usd},
    }
    _write_json(out / "fit.json", summary)
    if not args.quiet:
        print(f"fit {args.params}: loss {result.history[0]['loss']:.4g} -> {result.loss:.4g} mm^2 in {len(result.history) - 1} "
              f"iterations, {result.seconds:.1f} s")
        ident = (result.identifiability or {}).get("parameters", {})
        if small:
            for name in result.names:
                line = f"  {name:14s} {result.values[name]:8.4g}"
                if name in ident:
                    d = ident[name]
                    pct = f"{d['std_percent']:6.2f}" if d["std_percent"] < 1000 else " >1000"
                    line += (f"  +-{pct} % at {args.noise_mm:g} mm noise, relative {d['relative']:.3f}"
                             f"  {'constrained' if d['constrained'] else 'NOT constrained by the observation'}")
                print(line)
        elif ident:
            c = sum(d["constrained"] for d in ident.values())
            print(f"  {c} of {len(ident)} vertex parameters constrained at {args.noise_mm:g} mm noise")
        if clipped:
            print(f"  note: {clipped} vertices have s outside [0, 1]; stiffness.npz clips them, fit.npz keeps the raw values")
        print(f"wrote {out / 'fit.json'}, {out / 'stiffness.npz'}" + (f", {usd[0]}" if usd else ""))
    return 0


def run(args) -> int:
    """Dispatch ``tune sweep`` / ``tune fit`` (argparse requires one); returns 0. Raises DecafsimError subclasses."""
    args.quiet = getattr(args, "quiet", False)
    if args.tune_command == "sweep":
        return run_sweep_command(args)
    return run_fit_command(args)
