"""Scene files: what to simulate, as a small YAML or JSON document.

A scenario names the head, its stiffness, the hand and how it moves, and the solver
settings. ``decafsim demo`` runs :data:`DEMO_SCENARIO`; ``decafsim simulate SCENE`` runs a
file. Every key is optional; unknown keys are errors (a typo must not silently fall back
to a default). Example (``examples/poke_cheek.yaml``)::

    fps: 50                     # frames per second [1/s]
    frames: 50
    head: {skin: default}       # or {skin: my_head.obj, skull: my_skull.obj} (any mesh, .usd)
                                # skull_collision: true keeps the skin outside the skull
                                # volumetric: true simulates tet tissue between skin and skull
    stiffness: {kind: ssd, exponent: 4}        # ssd | uniform | file (path: map.npz)
    hand:
      side: right
      pose: pointing            # pointing | open | fist
      finger: index
      target: left_cheek        # a named point of the head, or a vertex index
      keyframes: [[0, -0.02], [25, 0.015], [49, -0.02]]   # [frame, depth [m]]; > 0 = into the skin
    solver: {substeps: 10, iterations: 10, schedule: auto, track_scale: 0.01}
    output: {usd: true, color_by: displacement, start_frame: 1}

``solver.track_scale`` scales the skull-backing tracking weights (paper Eq. 20, see
:func:`decafsim.sim.simulation.skull_backing_weights`); 0 turns tracking off. ``solver.dynamics``
(optional) picks the time stepping: ``xpbd`` (the default, SolverXPBD at ``substeps`` x
``iterations`` on ``schedule``), ``xpbd_warm`` (the same with its multipliers warm-started: rests at the
material's equilibrium at any substep count; surface head, any ``schedule`` but persistent) or ``implicit``
(SolverImplicit: backward Euler, rests at the material's equilibrium; the hand's friction on; substeps, iterations
and schedule unused).

Depth is measured along the inward skin normal at the target: the fingertip's skin point
sits ``depth`` metres below the undeformed surface (negative: in front of it). Between
keyframes depth follows a smoothstep, so the finger starts and stops without a jolt.
"""

import copy
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import SceneError
from ..solvers.schedule import Schedule

__all__ = ["Scenario", "DEMO_SCENARIO", "load_scenario", "depth_profile"]

DEMO_SCENARIO = {
    "fps": 50.0,
    "frames": 50,
    "seed": 0,
    "head": {"skin": "default", "skull": None, "skull_collision": True, "volumetric": False},
    "stiffness": {"kind": "ssd", "exponent": 4.0},
    "hand": {
        "side": "right",
        "pose": "pointing",
        "finger": "index",
        "target": "left_cheek",
        # 20 mm in front of the cheek -> 15 mm deep at frame 25 -> back out by frame 49
        "keyframes": [[0, -0.02], [25, 0.015], [49, -0.02]],
    },
    "solver": {"substeps": 10, "iterations": 10, "schedule": "auto", "damping": 0.0, "track_scale": 0.01},
    "output": {"usd": True, "color_by": "displacement", "start_frame": 1},
}
"""The main job: the index finger pokes the left cheek 15 mm deep and withdraws, 50 frames at 50 fps."""

DYNAMICS = ("xpbd", "xpbd_warm", "implicit")
"""``solver.dynamics``: SolverXPBD (the default) or SolverImplicit (docs/solver.md, "Which to use")."""

_SECTIONS = {
    "fps": None,
    "frames": None,
    "seed": None,
    "head": {"skin", "skull", "skull_collision", "volumetric"},
    "stiffness": {"kind", "exponent", "max_distance", "value", "path"},
    "hand": {"side", "pose", "finger", "target", "keyframes"},
    "solver": {"substeps", "iterations", "schedule", "damping", "track_scale", "dynamics"},
    "output": {"usd", "color_by", "start_frame"},
}


@dataclass
class Scenario:
    """A parsed, validated scene description (see the module docstring for the file format).

    Attributes:
        fps: frame rate [1/s]; frames: frame count; seed: recorded in the outputs.
        head, stiffness, hand, solver, output: the sections, defaults filled in.
        base_dir: folder that relative asset paths are resolved against.
    """

    fps: float
    frames: int
    seed: int
    head: dict
    stiffness: dict
    hand: dict
    solver: dict
    output: dict
    base_dir: Path = field(default_factory=Path.cwd)
    source: str = "<demo>"

    @property
    def dt(self) -> float:
        """Frame time step [s]."""
        return 1.0 / self.fps

    def asset_path(self, value) -> Path | None:
        """Resolve a head/skull/stiffness path relative to the scene file; None/"default" -> None."""
        if value in (None, "default"):
            return None
        p = Path(value)
        return p if p.is_absolute() else self.base_dir / p

    def depths(self) -> np.ndarray:
        """Fingertip depth below the undeformed skin per frame [m], float64 [frames]."""
        return depth_profile(self.hand["keyframes"], self.frames)

    def to_dict(self) -> dict:
        """The scenario as plain JSON-able data (what the outputs record)."""
        return {
            "fps": self.fps,
            "frames": self.frames,
            "seed": self.seed,
            "head": self.head,
            "stiffness": self.stiffness,
            "hand": self.hand,
            "solver": self.solver,
            "output": self.output,
        }


def depth_profile(keyframes, frame_count: int) -> np.ndarray:
    """Smoothstep interpolation of ``[[frame, depth_m], ...]`` to every frame, float64 [frame_count].

    Frames before the first key hold its depth, frames after the last hold the last.
    """
    keys = sorted((int(f), float(d)) for f, d in keyframes)
    frames = np.array([k[0] for k in keys], dtype=np.float64)
    depth = np.array([k[1] for k in keys], dtype=np.float64)
    t = np.arange(frame_count, dtype=np.float64)
    if len(keys) == 1:
        return np.full(frame_count, depth[0])
    idx = np.clip(np.searchsorted(frames, t, side="right") - 1, 0, len(keys) - 2)
    span = frames[idx + 1] - frames[idx]
    u = np.clip((t - frames[idx]) / span, 0.0, 1.0)
    u = u * u * (3.0 - 2.0 * u)
    return depth[idx] + (depth[idx + 1] - depth[idx]) * u


def _merge(defaults: dict, given: dict, where: str) -> dict:
    out = copy.deepcopy(defaults)
    for key, value in given.items():
        if key not in _SECTIONS:
            raise SceneError(f"{where}: unknown key '{key}'; expected one of {sorted(_SECTIONS)}")
        allowed = _SECTIONS[key]
        if allowed is None:
            out[key] = value
            continue
        if not isinstance(value, dict):
            raise SceneError(f"{where}: '{key}' must be a mapping, got {type(value).__name__}")
        unknown = set(value) - allowed
        if key == "solver" and "method" in unknown:
            raise SceneError(f"{where}: solver.method is now solver.schedule: one of {', '.join(x.value for x in Schedule)} "
                             "(default auto; gauss_seidel ran as sequential / coloured / block, jacobi as jacobi / persistent)")
        if unknown:
            raise SceneError(f"{where}: unknown key(s) {sorted(unknown)} in '{key}'; expected some of {sorted(allowed)}")
        section = dict(out.get(key) or {})
        section.update(value)
        out[key] = section
    return out


def _number(data: dict, key: str, where: str, *, kind=float, low=None, high=None):
    value = data[key]
    try:
        value = kind(value)
    except (TypeError, ValueError):
        raise SceneError(f"{where}: '{key}' must be a {kind.__name__}, got {data[key]!r}") from None
    if isinstance(value, float) and not math.isfinite(value):
        raise SceneError(f"{where}: '{key}' must be finite, got {value}")
    if (low is not None and value < low) or (high is not None and value > high):
        raise SceneError(f"{where}: '{key}' = {value} is outside [{low}, {high}]")
    return value


def scenario_from_dict(data: dict, *, where: str = "<scene>", base_dir=None) -> Scenario:
    """Validate ``data`` (a parsed scene file) over :data:`DEMO_SCENARIO`'s defaults."""
    if not isinstance(data, dict):
        raise SceneError(f"{where}: a scene file must hold a mapping at the top level, got {type(data).__name__}")
    d = _merge(DEMO_SCENARIO, data, where)
    fps = _number(d, "fps", where, low=1.0, high=10000.0)
    frames = _number(d, "frames", where, kind=int, low=1, high=1_000_000)
    seed = _number(d, "seed", where, kind=int)
    stiff = d["stiffness"]
    if stiff.get("kind") not in ("ssd", "uniform", "file"):
        raise SceneError(f"{where}: stiffness.kind must be ssd, uniform or file, got {stiff.get('kind')!r}")
    if stiff["kind"] == "file" and not stiff.get("path"):
        raise SceneError(f"{where}: stiffness.kind 'file' needs stiffness.path (an npz written by `decafsim stiffness`)")
    stiff["exponent"] = _number(stiff, "exponent", where, low=0.0, high=64.0)
    hand = d["hand"]
    if hand.get("side") not in ("right", "left"):
        raise SceneError(f"{where}: hand.side must be right or left, got {hand.get('side')!r}")
    if hand.get("pose") not in ("pointing", "open", "fist"):
        raise SceneError(f"{where}: hand.pose must be pointing, open or fist, got {hand.get('pose')!r}")
    if hand.get("finger") not in ("thumb", "index", "middle", "ring", "pinky"):
        raise SceneError(f"{where}: hand.finger must name a finger, got {hand.get('finger')!r}")
    keys = hand.get("keyframes")
    try:
        keys = [[int(f), float(z)] for f, z in keys]
    except (TypeError, ValueError):
        raise SceneError(f"{where}: hand.keyframes must be a list of [frame, depth_m] pairs, got {keys!r}") from None
    if not keys or any(not math.isfinite(z) for _, z in keys):
        raise SceneError(f"{where}: hand.keyframes must be a non-empty list of finite [frame, depth_m] pairs")
    if any(abs(z) > 0.1 for _, z in keys):
        raise SceneError(f"{where}: hand.keyframes depth must be within ±0.1 m (metres, not millimetres?), got {keys}")
    hand["keyframes"] = keys
    solver = d["solver"]
    solver["substeps"] = _number(solver, "substeps", where, kind=int, low=1, high=1000)
    solver["iterations"] = _number(solver, "iterations", where, kind=int, low=1, high=1000)
    solver["damping"] = _number(solver, "damping", where, low=0.0)
    solver["track_scale"] = _number(solver, "track_scale", where, low=0.0)
    schedules = [s.value for s in Schedule]
    if str(solver.get("schedule")).lower() not in schedules:
        raise SceneError(f"{where}: solver.schedule must be one of {', '.join(schedules)}, got {solver.get('schedule')!r}")
    solver["schedule"] = str(solver["schedule"]).lower()
    if "dynamics" in solver:  # optional: absent is "xpbd", so scenes without it serialise as before
        dynamics = str(solver["dynamics"]).lower()
        if dynamics not in DYNAMICS:
            raise SceneError(f"{where}: solver.dynamics must be one of {', '.join(DYNAMICS)}, got {solver['dynamics']!r}")
        if dynamics != "xpbd" and d["head"].get("volumetric", False):
            raise SceneError(f"{where}: solver.dynamics {dynamics} steps the surface head only; a volumetric head runs "
                             "with SolverVolumetric (drop solver.dynamics or head.volumetric)")
        solver["dynamics"] = dynamics
    out = d["output"]
    if out.get("color_by") not in ("displacement", "stiffness"):
        raise SceneError(f"{where}: output.color_by must be displacement or stiffness, got {out.get('color_by')!r}")
    out["start_frame"] = _number(out, "start_frame", where, kind=int)
    out["usd"] = bool(out.get("usd"))
    return Scenario(
        fps=fps,
        frames=frames,
        seed=seed,
        head=d["head"],
        stiffness=stiff,
        hand=hand,
        solver=solver,
        output=out,
        base_dir=Path(base_dir) if base_dir is not None else Path.cwd(),
        source=where,
    )


def load_scenario(path) -> Scenario:
    """Read a ``.yaml``/``.yml`` or ``.json`` scene file (see the module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise SceneError(f"scene file {path} does not exist")
    text = path.read_text()
    try:
        if path.suffix.lower() in (".yaml", ".yml"):
            from .._optional import require

            data = require("yaml").safe_load(text)
        elif path.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            raise SceneError(f"scene file {path}: unknown extension '{path.suffix}'; use .yaml, .yml or .json")
    except SceneError:
        raise
    except Exception as exc:  # yaml.YAMLError, json.JSONDecodeError
        raise SceneError(f"scene file {path} could not be parsed: {exc}") from exc
    return scenario_from_dict(data if data is not None else {}, where=str(path), base_dir=path.parent)
