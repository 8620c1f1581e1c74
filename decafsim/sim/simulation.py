"""Run a :class:`~decafsim.sim.scenario.Scenario`: assets -> stiffness -> model -> solver -> Recording.

This is the whole data path of the main job in one readable function; ``decafsim demo``,
``decafsim simulate`` and the examples call it. The kinematic reference (the undeformed
head, the hand on its keyframed path) interpenetrates; XPBD with SSD stiffness resolves
it (paper Sec. 4.3).

Contact labels: a head vertex is in contact at a frame when its signed distance to the
hand's surface is at most :data:`CONTACT_DISTANCE` (5 mm, the touch tolerance of the
Decaf/DICE plausibility metrics).
"""

import time
from dataclasses import dataclass

import numpy as np

from ..errors import SceneError
from .recording import Recording
from .scenario import Scenario
from ..geometry.topology import vertex_normals

__all__ = ["CONTACT_DISTANCE", "TRACK_WEIGHT_MIN", "skull_backing_weights", "SimulationResult", "load_scene_head", "scene_stiffness", "run_scenario"]

CONTACT_DISTANCE = 0.005
"""Head vertices within this distance [m] of the hand surface are labelled as in contact."""

SKULL_CLEARANCE = 0.001
"""Skin vertices stay at least this far [m] outside the skull (head.skull_collision)."""

TRACK_WEIGHT_MIN = 0.05
"""Smallest skull-backing tracking weight (see :func:`skull_backing_weights`)."""


def skull_backing_weights(stiffness, *, minimum: float = TRACK_WEIGHT_MIN, scale: float = 0.01) -> np.ndarray:
    """Tracking weights (paper Eq. 20) that stand in for the skull under a surface head [float64, n].

    A surface head is a hollow shell: pushed, it would swing about its pinned neck. The
    tracking constraint ties every vertex to its reference position with weight
    ``scale * max(s, minimum)``: thin tissue over bone (s near 1) is held firmly, thick soft
    tissue (cheeks, s near 0) only weakly, so it dents under the finger and returns after.
    With the solver's default tracking compliance (1e-3 m/N at weight 1) the default scale
    0.01 gives 0.5-10 N/m per vertex: enough to hold the shell, small beside the stretch
    stiffness (10-1e4 N/m per edge), so the dent spreads over the tissue.
    """
    s = np.asarray(getattr(stiffness, "stiffness", stiffness), np.float64)
    return scale * np.maximum(s, minimum)


@dataclass
class SimulationResult:
    """What one run produced.

    Attributes:
        recording: frames of the run (head, hand, contacts, stiffness, parameters).
        metrics: summary numbers (see :func:`run_scenario`), JSON-able.
        penetration_before: per-frame max penetration of the kinematic reference [m], float64 [frames].
        penetration_after: per-frame max penetration of the simulated head [m], float64 [frames].
    """

    recording: Recording
    metrics: dict
    penetration_before: np.ndarray
    penetration_after: np.ndarray


def load_scene_head(scenario: Scenario):
    """The scenario's head: the embedded default or the user's skin (+ skull) files -> HeadAsset."""
    skin = scenario.asset_path(scenario.head.get("skin"))
    skull = scenario.asset_path(scenario.head.get("skull"))
    if skin is None:
        if skull is not None:
            raise SceneError(f"{scenario.source}: head.skull is given but head.skin is the default; give both or neither")
        from ..assets import default_head

        return default_head()
    from ..io import load_head

    return load_head(skin, skull)


def scene_stiffness(scenario: Scenario, head, *, kind: str | None = None, device=None):
    """Stiffness map of ``head`` as the scenario asks (``kind`` overrides: "ssd" | "uniform" | "file")."""
    from .. import stiffness as st

    kind = kind or scenario.stiffness["kind"]
    if kind == "file":
        smap = st.StiffnessMap.load(scenario.asset_path(scenario.stiffness["path"]))
        if smap.stiffness.shape[0] != head.V.shape[0]:
            raise SceneError(
                f"{scenario.source}: stiffness file has {smap.stiffness.shape[0]} vertices, the head has {head.V.shape[0]}"
            )
        return smap
    ssd_kwargs = {"exponent": scenario.stiffness["exponent"], "device": device}
    if scenario.stiffness.get("max_distance") is not None:
        ssd_kwargs["max_distance"] = float(scenario.stiffness["max_distance"])
    ssd = st.ssd_stiffness(head.V, head.F, head.skull_V, head.skull_F, **ssd_kwargs)
    if kind == "ssd":
        return ssd
    value = scenario.stiffness.get("value")
    if value is None:  # same mean stiffness as the SSD map, so only the distribution differs
        value = float(np.mean(ssd.stiffness))
    return st.uniform_stiffness(head.F, head.V.shape[0], value=float(value), device=device)


def _target_vertex(scenario: Scenario, head) -> int:
    target = scenario.hand["target"]
    if isinstance(target, (int, np.integer)):
        if not 0 <= int(target) < head.V.shape[0]:
            raise SceneError(f"{scenario.source}: hand.target vertex {target} is outside [0, {head.V.shape[0]})")
        return int(target)
    if target not in head.named_points:
        raise SceneError(
            f"{scenario.source}: hand.target '{target}' is not a named point of the head; "
            f"choose one of {sorted(head.named_points)} or a vertex index"
        )
    return int(head.named_points[target])


def hand_trajectory(scenario: Scenario, head, hand_model):
    """Per-frame hand poses of the scenario: a list of HandPose, one per frame.

    The finger's distal bone points along the inward normal at the target; its skin tip
    sits ``depth`` below the undeformed surface (see :func:`decafsim.sim.scenario.depth_profile`).
    """
    from ..assets import hand as hand_mod

    poses = {"pointing": hand_mod.pointing_pose, "open": hand_mod.open_pose, "fist": hand_mod.fist_pose}
    pose = poses[scenario.hand["pose"]]()
    vid = _target_vertex(scenario, head)
    normal = vertex_normals(head.V, head.F)[vid]
    surface = np.asarray(head.V[vid], np.float64)
    out = []
    for depth in scenario.depths():
        target = surface - depth * normal
        rotation, translation = hand_mod.align_fingertip(
            hand_model, pose, finger=scenario.hand["finger"], target=target, direction=-normal
        )
        out.append(hand_model.forward(pose, rotation=rotation, translation=translation))
    return out


def run_scenario(scenario: Scenario, *, stiffness_kind: str | None = None, device=None, progress: bool = True,
                 head=None, stiffness_map=None) -> SimulationResult:
    """Simulate ``scenario`` and return its frames and metrics.

    Args:
        stiffness_kind: override the scenario's stiffness kind ("ssd" | "uniform" | "file").
        device: Warp device ("cpu", "cuda", ...; default Warp's default).
        progress: show a progress bar over frames.
        head, stiffness_map: reuse an already loaded head / map (the demo runs two stiffness kinds).

    metrics: frames, vertices, max_displacement_mm (max over frames and vertices of
    |x - x_rest|), deepest_frame, max_penetration_before_mm / max_penetration_after_mm (deepest
    point of a head vertex inside the hand, over all frames, of the kinematic reference / the
    simulated head), contact_vertices_max, ms_per_frame (solver steps only, excluding the first
    frame, which includes kernel compilation), first_frame_s, device.
    """
    import warp as wp
    from tqdm import tqdm

    from ..assets import default_hand
    from .scene import SceneBuilder
    from ..solvers import SolverImplicit, SolverVolumetric, SolverXPBD, hand_distance

    wp.init()
    device = wp.get_device(device)
    head = head if head is not None else load_scene_head(scenario)
    smap = stiffness_map if stiffness_map is not None else scene_stiffness(scenario, head, kind=stiffness_kind, device=device)
    hand_model = default_hand(scenario.hand["side"])
    hand_poses = hand_trajectory(scenario, head, hand_model)
    capsule_count = hand_poses[0].capsule_a.shape[0]

    builder = SceneBuilder()
    volumetric = bool(scenario.head.get("volumetric", False))
    if volumetric:  # tet tissue between skin and skull; the skull nodes are the bone
        builder.add_head(head.V, head.F, stiffness=smap, pinned=head.regions["neck"], volumetric=True,
                         skull_V=head.skull_V, skull_F=head.skull_F)
    else:
        builder.add_head(head.V, head.F, stiffness=smap, pinned=head.regions["neck"],
                         track_weight=skull_backing_weights(smap, scale=scenario.solver["track_scale"]))
    if scenario.head.get("skull_collision", True) and not volumetric:
        # skin cannot be pushed through the bone: thin tissue (forehead, nose bridge) bottoms out
        builder.add_mesh_collider(head.skull_V, head.skull_F, thickness=SKULL_CLEARANCE)
    builder.add_hand(capsule_count=capsule_count, smooth=hand_model.sdf_smooth)
    model = builder.finalize(device=device)
    state_in, state_out = model.state(), model.state()
    control = model.control()
    if scenario.solver.get("dynamics", "xpbd") == "implicit":
        solver = SolverImplicit(model, damping=scenario.solver["damping"], friction=True)
    else:
        solver_class = SolverVolumetric if volumetric else SolverXPBD
        warm = {"warm_start": True} if scenario.solver.get("dynamics") == "xpbd_warm" else {}
        solver = solver_class(model, schedule=scenario.solver["schedule"], substeps=scenario.solver["substeps"],
                              iterations=scenario.solver["iterations"], damping=scenario.solver["damping"], **warm)

    T, n = scenario.frames, head.V.shape[0]
    rest = np.asarray(head.V, np.float32)
    head_frames = np.empty((T, n, 3), np.float32)
    contact = np.empty((T, n), bool)
    pen_before = np.empty(T)
    pen_after = np.empty(T)
    first = hand_poses[0]
    control.set_hand(first.capsule_a, first.capsule_b, first.capsule_radius)
    step_seconds = []
    first_frame_s = 0.0
    label = f"simulate {scenario.stiffness['kind'] if stiffness_kind is None else stiffness_kind}"
    for f in tqdm(range(T), desc=label, unit="frame", disable=not progress, leave=False):
        pose = hand_poses[f]
        control.set_hand(pose.capsule_a, pose.capsule_b, pose.capsule_radius)
        t0 = time.perf_counter()
        solver.step(state_in, state_out, control, scenario.dt)
        wp.synchronize_device(device)
        elapsed = time.perf_counter() - t0
        if f == 0:
            first_frame_s = elapsed
        else:
            step_seconds.append(elapsed)
        state_in, state_out = state_out, state_in
        q = model.skin_positions(state_in) if volumetric else state_in.q.numpy()
        head_frames[f] = q
        phi_after = hand_distance(model, control, q)
        phi_before = hand_distance(model, control, rest)
        contact[f] = phi_after <= CONTACT_DISTANCE
        pen_after[f] = max(0.0, -float(phi_after.min()))
        pen_before[f] = max(0.0, -float(phi_before.min()))

    disp = np.linalg.norm(head_frames - rest[None], axis=2)
    deepest = int(np.argmax(disp.max(axis=1)))
    params = {
        "scenario": scenario.to_dict(),
        "stiffness_kind": stiffness_kind or scenario.stiffness["kind"],
        "volumetric": volumetric,
        "ssd_exponent": float(getattr(smap, "exponent", scenario.stiffness["exponent"])),
        "device": str(device),
    }
    from .. import __version__

    params["decafsim_version"] = __version__
    recording = Recording(
        fps=scenario.fps,
        head_faces=head.F,
        head_rest=rest,
        head_vertices=head_frames,
        head_contact=contact,
        stiffness=np.asarray(smap.stiffness, np.float32),
        hand_faces=hand_model.faces,
        hand_vertices=np.stack([p.vertices for p in hand_poses]).astype(np.float32),
        skull_vertices=head.skull_V,
        skull_faces=head.skull_F,
        start_frame=scenario.output["start_frame"],
        params=params,
    )
    metrics = {
        "frames": T,
        "vertices": n,
        "max_displacement_mm": float(disp.max() * 1e3),
        "deepest_frame": deepest,
        "max_penetration_before_mm": float(pen_before.max() * 1e3),
        "max_penetration_after_mm": float(pen_after.max() * 1e3),
        "contact_vertices_max": int(contact.sum(axis=1).max()),
        "ms_per_frame": float(np.mean(step_seconds) * 1e3) if step_seconds else float(first_frame_s * 1e3),
        "first_frame_s": float(first_frame_s),
        "device": str(device),
        "device_name": device.name,
    }
    return SimulationResult(recording, metrics, pen_before, pen_after)
