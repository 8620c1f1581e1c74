"""Parameter sweeps of tissue stiffness as batched scenes (issue #7).

:class:`TuneProblem` is one scene file's data path (head, pinned neck, skull collider,
skull-backing tracking, hand trajectory, solver settings) as plain arrays, following
:func:`decafsim.sim.simulation.run_scenario` step by step, so a batched or differentiable
rollout here reproduces ``decafsim simulate`` (same model, same frames). It holds P
"pokes" (hand trajectories) that share the head; the CLI has P = 1.

:func:`simulate_batch` runs B stiffness settings as B scenes of one Model
(``SceneBuilder.replicate`` + per-scene ``vertex_stiffness``, ``stiffness_scale`` and
tracking weights): one solver, one launch sequence for all of them.
:func:`run_sweep` runs every combination of swept values, and :func:`write_sweep`
writes the table (CSV + JSON) and the plots.

Sweepable parameters: ``exponent`` (b of Eq. 15, needs the SSD distance), ``scale``
(``model.stiffness_scale``: multiplies stretch and bending stiffness), ``track_scale``
(skull-backing tracking weight scale, Eq. 20) and any region name (a stiffness factor on
that region, see :mod:`decafsim.tuning.params`).
"""

import csv
import itertools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import SceneError, ShapeError
from .params import LOG_RATIO, disjoint_regions, normalised_distance

__all__ = ["TuneProblem", "build_model", "set_frame", "track_weights", "simulate_batch", "run_metrics",
           "parse_param", "run_sweep", "write_sweep"]

TRACK_WEIGHT_MIN = 0.05  # as decafsim.sim.simulation.TRACK_WEIGHT_MIN


@dataclass
class TuneProblem:
    """One head, P hand trajectories and the solver settings of a tuning run.

    Attributes:
        V: rest head vertices [m], float64 [n, 3]. F: int [f, 3].
        regions: {name: bool [n]} disjoint masks (:func:`decafsim.tuning.params.disjoint_regions`).
        pinned: bool [n] (the neck). base_stiffness: the scene's s [n] in [0, 1].
        distance_hat: d_hat of Eq. 16 [n] or None (then ``exponent`` cannot be swept / fitted).
        hand_a, hand_b: capsule end points [m] float32 [P, T, C, 3]; hand_r: radii [m] [P, T, C, 2].
        hand_smooth: capsule union width [m]. skull_V, skull_F: skull collider or None.
        track_scale: skull-backing weight scale (0: no tracking). fps [1/s], substeps,
        iterations, schedule, damping: as the scene file's solver section; dynamics: its ``dynamics``, "xpbd" or
        "xpbd_warm" (the multipliers warm-started, taped too); "implicit" is refused by the XPBD rollouts.
        hand_faces / hand_vertices [P, T, h, 3]: the hand mesh for recordings (optional).
        params: JSON-able provenance (scene dict).
    """

    V: np.ndarray
    F: np.ndarray
    regions: dict
    pinned: np.ndarray
    base_stiffness: np.ndarray
    hand_a: np.ndarray
    hand_b: np.ndarray
    hand_r: np.ndarray
    distance_hat: np.ndarray | None = None
    exponent: float = 4.0
    hand_smooth: float = 0.0025
    skull_V: np.ndarray | None = None
    skull_F: np.ndarray | None = None
    skull_clearance: float = 0.001
    track_scale: float = 0.01
    fps: float = 50.0
    substeps: int = 10
    iterations: int = 10
    schedule: str = "auto"
    damping: float = 0.0
    dynamics: str = "xpbd"
    hand_faces: np.ndarray | None = None
    hand_vertices: np.ndarray | None = None
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        self.V = np.asarray(self.V, np.float64)
        n = len(self.V)
        self.F = np.asarray(self.F, np.int64)
        self.pinned = np.asarray(self.pinned, bool)
        self.base_stiffness = np.asarray(self.base_stiffness, np.float64)
        for name, a, width in (("hand_a", self.hand_a, 3), ("hand_b", self.hand_b, 3), ("hand_r", self.hand_r, 2)):
            a = np.asarray(a, np.float32)
            if a.ndim == 3:
                a = a[None]
            if a.ndim != 4 or a.shape[3] != width:
                raise ShapeError(f"TuneProblem.{name} must have shape [pokes, frames, capsules, {width}], got {a.shape}")
            setattr(self, name, a)
        if not (self.hand_a.shape[:3] == self.hand_b.shape[:3] == self.hand_r.shape[:3]):
            raise ShapeError(f"hand_a {self.hand_a.shape}, hand_b {self.hand_b.shape}, hand_r {self.hand_r.shape} disagree")
        if self.pinned.shape != (n,) or self.base_stiffness.shape != (n,):
            raise ShapeError(f"pinned {self.pinned.shape} and base_stiffness {self.base_stiffness.shape} must be [{n}]")
        if self.distance_hat is not None:
            self.distance_hat = np.asarray(self.distance_hat, np.float64)

    @property
    def vertex_count(self) -> int:
        return len(self.V)

    @property
    def poke_count(self) -> int:
        return self.hand_a.shape[0]

    @property
    def frames(self) -> int:
        return self.hand_a.shape[1]

    @property
    def dt(self) -> float:
        return 1.0 / self.fps

    @classmethod
    def from_scenario(cls, scenario, *, device=None, head=None) -> "TuneProblem":
        """The data path of :func:`decafsim.sim.simulation.run_scenario` for ``scenario``, as arrays."""
        from ..assets import default_hand
        from ..sim.simulation import SKULL_CLEARANCE, hand_trajectory, load_scene_head, scene_stiffness

        head = head if head is not None else load_scene_head(scenario)
        smap = scene_stiffness(scenario, head, device=device)
        dist = smap if len(smap.distance) else scene_stiffness(scenario, head, kind="ssd", device=device)
        dhat = normalised_distance(dist.distance, max_distance=dist.max_distance)
        hand_model = default_hand(scenario.hand["side"])
        poses = hand_trajectory(scenario, head, hand_model)
        names = [k for k in ("forehead", "nose", "left_cheek", "right_cheek", "chin", "lips", "jaw", "neck") if k in head.regions]
        names += [k for k in head.regions if k not in names]
        return cls(
            V=head.V, F=head.F, regions=disjoint_regions(head.regions, names), pinned=head.regions["neck"],
            base_stiffness=smap.stiffness, distance_hat=dhat, exponent=float(scenario.stiffness["exponent"]),
            hand_a=np.stack([p.capsule_a for p in poses]), hand_b=np.stack([p.capsule_b for p in poses]),
            hand_r=np.stack([p.capsule_radius for p in poses]), hand_smooth=hand_model.sdf_smooth,
            skull_V=head.skull_V if scenario.head.get("skull_collision", True) else None,
            skull_F=head.skull_F if scenario.head.get("skull_collision", True) else None,
            skull_clearance=SKULL_CLEARANCE, track_scale=scenario.solver["track_scale"], fps=scenario.fps,
            substeps=scenario.solver["substeps"], iterations=scenario.solver["iterations"],
            schedule=scenario.solver["schedule"], damping=scenario.solver["damping"],
            dynamics=scenario.solver.get("dynamics", "xpbd"), hand_faces=hand_model.faces,
            hand_vertices=np.stack([p.vertices for p in poses])[None],
            params={"scenario": scenario.to_dict(), "source": scenario.source},
        )


def track_weights(s, track_scale) -> np.ndarray:
    """Skull-backing weights of :func:`decafsim.sim.simulation.skull_backing_weights` for per-vertex s."""
    return float(track_scale) * np.maximum(np.asarray(s, np.float64), TRACK_WEIGHT_MIN)


def build_model(problem: TuneProblem, scene_count: int, *, device=None, requires_grad=False):
    """A Model of ``scene_count`` copies of the problem's scene (as run_scenario builds one)."""
    from ..sim.scene import SceneBuilder

    b = SceneBuilder()
    b.add_head(problem.V, problem.F, stiffness=np.clip(problem.base_stiffness, 0.0, 1.0), pinned=problem.pinned)
    if problem.skull_V is not None:
        b.add_mesh_collider(problem.skull_V, problem.skull_F, thickness=problem.skull_clearance)
    b.add_hand(capsule_count=problem.hand_a.shape[2], smooth=problem.hand_smooth)
    b.replicate(scene_count)
    return b.finalize(device, requires_grad=requires_grad)


def set_frame(control, problem: TuneProblem, frame: int, pokes) -> None:
    """Hand of frame ``frame`` for every scene: sweep from pose frame-1 (frame 0: from itself) to pose frame.

    ``pokes`` [B]: which hand trajectory scene b follows. Same sequence as run_scenario's set_hand calls.
    """
    prev = max(frame - 1, 0)
    p = np.asarray(pokes)
    for arr0, arr1, src in ((control.capsule_a0, control.capsule_a1, problem.hand_a),
                            (control.capsule_b0, control.capsule_b1, problem.hand_b),
                            (control.capsule_radius0, control.capsule_radius1, problem.hand_r)):
        w = src.shape[3]
        arr0.assign(np.ascontiguousarray(src[p, prev].reshape(-1, w)))
        arr1.assign(np.ascontiguousarray(src[p, frame].reshape(-1, w)))


def _solver(problem, model, **kw):
    from ..errors import SceneError
    from ..solvers import SolverXPBD

    if problem.dynamics not in ("xpbd", "xpbd_warm"):
        raise SceneError(f"tuning runs the scene's XPBD rollout; solver.dynamics {problem.dynamics!r} has none (use "
                         "'xpbd' or 'xpbd_warm', or `decafsim tune fit --solver static`)")
    return SolverXPBD(model, schedule=problem.schedule, substeps=problem.substeps, iterations=problem.iterations,
                      damping=problem.damping, warm_start=problem.dynamics == "xpbd_warm", **kw)


def simulate_batch(problem: TuneProblem, stiffness, *, scales=None, track_scales=None, pokes=None, frames=None,
                   device=None) -> dict:
    """Run B stiffness settings as B scenes of one Model (forward only, fast path).

    Args:
        stiffness: per-vertex s [B, n] (may leave [0, 1], see tuning.params).
        scales: stiffness_scale [B] (default 1). track_scales: tracking scale [B] (default the problem's).
        pokes: hand trajectory per scene [B] (default 0). frames: frames to run (default all).
    Returns:
        {"q": float32 [B, T, n, 3] positions [m], "phi_min": [B, T] min signed distance [m] of the
        head to the hand after each frame, "contact": bool [B, T, n] (within 5 mm of the hand)}.
    """
    import warp as wp

    from ..sim.simulation import CONTACT_DISTANCE
    from ..solvers import hand_distance

    S = np.atleast_2d(np.asarray(stiffness, np.float64))
    B, n = S.shape
    if n != problem.vertex_count:
        raise ShapeError(f"stiffness has {n} vertices per scene, the head has {problem.vertex_count}")
    scales = np.ones(B) if scales is None else np.broadcast_to(np.asarray(scales, np.float64), (B,))
    ts = np.full(B, problem.track_scale) if track_scales is None else np.broadcast_to(np.asarray(track_scales, np.float64), (B,))
    pokes = np.zeros(B, int) if pokes is None else np.asarray(pokes, int)
    if not np.all(scales > 0):
        raise SceneError(f"stiffness scales must be > 0, got {scales.tolist()}")
    T = problem.frames if frames is None else int(frames)
    model = build_model(problem, B, device=device)
    model.vertex_stiffness.assign(S.reshape(-1).astype(np.float32))
    model.stiffness_scale.assign(scales.astype(np.float32))
    control = model.control()
    control.track_weight.assign(np.concatenate([track_weights(S[b], ts[b]) for b in range(B)]).astype(np.float32))
    solver = _solver(problem, model)
    sa, sb = model.state(), model.state()
    q = np.empty((B, T, n, 3), np.float32)
    phi_min = np.empty((B, T))
    contact = np.empty((B, T, n), bool)
    for f in range(T):
        set_frame(control, problem, f, pokes)
        solver.step(sa, sb, control, problem.dt)
        sa, sb = sb, sa
        qf = sa.q.numpy()
        q[:, f] = qf.reshape(B, n, 3)
        phi = hand_distance(model, control, qf).reshape(B, n)
        phi_min[:, f] = phi.min(axis=1)
        contact[:, f] = phi <= CONTACT_DISTANCE
    wp.synchronize_device(model.device)
    return {"q": q, "phi_min": phi_min, "contact": contact}


def run_metrics(problem: TuneProblem, q, phi_min) -> dict:
    """Metrics of one run: q [T, n, 3] [m], phi_min [T] [m].

    max_displacement_mm, deepest_frame, max_penetration_mm (deepest head point inside the
    hand), residual (the solver's stretch residual max |C| / l0 over the edges, at the deepest
    frame), and per region r: ``<r>_max_mm`` (over frames and vertices) and ``<r>_mean_mm``
    (mean over the region at the deepest frame).
    """
    from ..geometry.topology import unique_edges

    rest = problem.V.astype(np.float32)
    d = np.linalg.norm(q - rest[None], axis=2)
    deepest = int(np.argmax(d.max(axis=1)))
    E = unique_edges(problem.F)
    l0 = np.linalg.norm(problem.V[E[:, 0]] - problem.V[E[:, 1]], axis=1)
    qd = q[deepest].astype(np.float64)
    res = float(np.max(np.abs(np.linalg.norm(qd[E[:, 0]] - qd[E[:, 1]], axis=1) - l0) / l0))
    out = {"max_displacement_mm": float(d.max() * 1e3), "deepest_frame": deepest,
           "max_penetration_mm": float(max(0.0, -float(np.min(phi_min))) * 1e3), "residual": res}
    for name, m in problem.regions.items():
        out[f"{name}_max_mm"] = float(d[:, m].max() * 1e3)
        out[f"{name}_mean_mm"] = float(d[deepest, m].mean() * 1e3)
    return out


_GLOBAL = ("exponent", "scale", "track_scale")


def parse_param(text: str):
    """``"name=v1,v2,..."`` -> (name, [floats > 0])."""
    if "=" not in text:
        raise SceneError(f"--param needs NAME=V1,V2,... (e.g. exponent=1,2,4), got {text!r}")
    name, values = text.split("=", 1)
    try:
        vals = [float(v) for v in values.split(",") if v.strip()]
    except ValueError:
        raise SceneError(f"--param {name}: values must be numbers, got {values!r}") from None
    if not vals or not all(math.isfinite(v) and v > 0 for v in vals):
        raise SceneError(f"--param {name}: give finite values > 0, got {values!r}")
    return name.strip(), vals


def _combo_stiffness(problem, combo):
    s = problem.base_stiffness.copy()
    if "exponent" in combo:
        if problem.distance_hat is None:
            raise SceneError("sweeping 'exponent' needs the skull-skin distance (an SSD scene)")
        s = (1.0 - problem.distance_hat) ** combo["exponent"]
    for name, c in combo.items():
        if name not in _GLOBAL:
            s = s + problem.regions[name] * (math.log(c) / LOG_RATIO)
    return s


def run_sweep(problem: TuneProblem, grid: dict, *, batch=16, device=None, progress=True) -> list:
    """Every combination of ``grid`` ({name: [values]}, in order), batched ``batch`` scenes per Model.

    Returns a list of rows {"run", <param>: value, <metric>: value, ...} and, under the private
    key ``_u`` the per-vertex |displacement| [mm] at the deepest frame (for the heat maps).
    """
    from tqdm import tqdm

    for name in grid:
        if name not in _GLOBAL and name not in problem.regions:
            raise SceneError(f"cannot sweep '{name}': use exponent, scale, track_scale or a region {sorted(problem.regions)}")
    names = list(grid)
    combos = [dict(zip(names, vals)) for vals in itertools.product(*(grid[k] for k in names))]
    rows = []
    chunks = [combos[i:i + max(1, int(batch))] for i in range(0, len(combos), max(1, int(batch)))]
    for chunk in tqdm(chunks, desc="sweep", unit="batch", disable=not progress, leave=False):
        S = np.stack([_combo_stiffness(problem, c) for c in chunk])
        out = simulate_batch(problem, S, scales=[c.get("scale", 1.0) for c in chunk],
                             track_scales=[c.get("track_scale", problem.track_scale) for c in chunk], device=device)
        for b, c in enumerate(chunk):
            row = {"run": len(rows), **c}
            row.update(run_metrics(problem, out["q"][b], out["phi_min"][b]))
            row["_u"] = np.linalg.norm(out["q"][b, row["deepest_frame"]] - problem.V.astype(np.float32), axis=1) * 1e3
            rows.append(row)
    return rows


def _label(row, names):
    return ", ".join(f"{k}={row[k]:g}" for k in names)


def write_sweep(problem: TuneProblem, rows: list, grid: dict, out_dir) -> dict:
    """Write ``sweep.csv``, ``sweep.json``, ``metrics.png`` and ``heatmaps.png`` to ``out_dir``; return the paths."""
    from .._optional import require
    from ..plotting import render_head_comparison

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = list(grid)
    public = [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows]
    cols = list(public[0])
    tmp = out / "sweep.csv.partial"
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        w.writerows(public)
    tmp.replace(out / "sweep.csv")
    doc = {"parameters": grid, "runs": public, "problem": problem.params,
           "solver": {"substeps": problem.substeps, "iterations": problem.iterations, "fps": problem.fps}}
    tmp = out / "sweep.json.partial"
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    tmp.replace(out / "sweep.json")

    mpl = require("matplotlib")
    mpl.use("Agg")
    plt = require("matplotlib.pyplot")
    touched = sorted(problem.regions, key=lambda r: -max(row[f"{r}_max_mm"] for row in public))[:2]
    metrics = ["max_displacement_mm"] + [f"{r}_mean_mm" for r in touched] + ["max_penetration_mm", "residual"]
    fig, axes = plt.subplots(len(names), len(metrics), figsize=(3.2 * len(metrics), 2.8 * len(names)), squeeze=False)
    for i, p in enumerate(names):
        others = [k for k in names if k != p]
        groups = {}
        for r in public:
            groups.setdefault(tuple(r[k] for k in others), []).append(r)
        for j, m in enumerate(metrics):
            ax = axes[i, j]
            for key, rs in groups.items():
                rs = sorted(rs, key=lambda r: r[p])
                ax.plot([r[p] for r in rs], [r[m] for r in rs], "o-",
                        label=", ".join(f"{k}={v:g}" for k, v in zip(others, key)) or None)
            ax.set_xscale("log")
            ax.minorticks_off()
            ax.set_xticks(sorted(set(grid[p])), [f"{v:g}" for v in sorted(set(grid[p]))])
            ax.set_xlabel(p)
            ax.set_ylabel(m)
            if j == 0 and others and len(groups) <= 8:
                ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(out / "metrics.png", dpi=90)
    plt.close(fig)
    shown = rows[:24]
    render_head_comparison(problem.V, problem.F, [r["_u"] for r in shown], [_label(r, names) for r in shown],
                           out / "heatmaps.png", views=("front",), label="|displacement| at the deepest frame [mm]",
                           suptitle=f"{len(rows)} runs" + (" (first 24 shown)" if len(rows) > 24 else ""), dpi=70)
    return {"csv": str(out / "sweep.csv"), "json": str(out / "sweep.json"), "metrics_png": str(out / "metrics.png"),
            "heatmaps_png": str(out / "heatmaps.png")}
