"""One synthetic episode: kinematic reference -> XPBD solve -> labels -> images.

``EpisodeRunner`` owns the per-worker state (head, hand, SSD stiffness, one batched Model and
its solver) and turns episode parameters (:func:`decafsim.data.actions.sample_episode`) into the
frames the dataset stores (:meth:`EpisodeRunner.run_batch`):

1. reference: :func:`decafsim.data.reference.build_reference` (head from the HeadModel with the
   episode's identity and expression, rigid head motion, hand on the action's trajectory);
2. solve (paper Sec. 4.3, Eq. 17-20): B episodes are B scenes of one Model
   (``SceneBuilder.replicate``) solved together by :class:`decafsim.solvers.SolverXPBD`.
   Each scene gets its episode's rest shape (identity + expression: rest lengths and rest
   angles of Eq. 17-18 recomputed), SSD stiffness of the default head (paper Sec. 4.2; the map
   is carried by vertex correspondence, as the paper carries it to FLAME), the pinned neck,
   skull-backing tracking (Eq. 20, :func:`decafsim.sim.simulation.skull_backing_weights`) and the
   hand capsules with collision and friction (Eq. 19, mu = 0.5);
3. labels and images: one :class:`decafsim.data.labels.FrameLabeller` per runner, built once from the
   canonical head and the hand template (the BVH topology every frame refits, so an episode's labels
   do not depend on the episodes labelled before it), with :data:`LABEL_FRAMES` frame slots (up to
   that many frames per ray-cast and contact launch); per episode its camera, light and albedo;
   written by the caller through :class:`decafsim.data.dataset.EpisodeWriter`.

Frame of the solve (a design choice, see docs/generate.md): the head moves rigidly, so the
solve runs in the head's canonical frame, where the reference is the static rest shape (track
targets = reference, pinned neck = reference) and only the hand moves (its capsules are mapped
by the inverse head transform). The world head is ``R_t q + t_t``. This keeps the deformation
exactly zero away from contact, needs no per-frame target uploads (fast batched GPU runs) and
neglects the fictitious forces of the head's motion (small beside tracking at these speeds).

Determinism: every scene reads and writes only its own vertices and constraints (CPU: one
thread per scene in colour order; CUDA: graph-coloured Gauss-Seidel, no atomics), so an
episode gives bitwise the same frames alone or in any batch (tested on CPU). Jacobi uses
atomic adds and is not bitwise reproducible on CUDA.
"""

from dataclasses import asdict, dataclass

import numpy as np

from .actions import EpisodeParams
from .dataset.integrity import content_digest  # sha256 of the arrays (names, dtypes, shapes, bytes); re-exported here
from .reference import Reference, build_reference
from ..errors import SceneError
from ..sim.scenario import DYNAMICS  # the time-stepping names a scene file takes too

__all__ = ["SimConfig", "EpisodeRunner", "EpisodeResult", "episode_camera", "episode_light", "content_digest",
           "set_scene_rest", "LABEL_FRAMES"]

LABEL_FRAMES = 32
"""Frame slots of the runner's labeller: an episode's frames are ray-cast and contact-queried up to this
many per launch (one BVH per slot and mesh). On an H100 one frame per launch left the GPU ~2 ms per
labelled frame, mostly waiting on the latency of few contact queries (benchmarks/README.md)."""


CHEEK_SIDES = ("random", "alternate")


@dataclass(frozen=True)
class SimConfig:
    """Settings shared by every episode of a run (they are part of the dataset's generator parameters).

    Attributes:
        frames: frames per episode; fps: frame rate [1/s].
        resolution: image width = height [px]; crop_size: face / hand crop side [px].
        substeps, iterations: XPBD substeps per frame and passes per substep.
        dynamics: "xpbd" (SolverXPBD at substeps x iterations), "xpbd_warm" (the same, multipliers warm-started:
            resting at the material's equilibrium; SolverXPBD(warm_start=True)) or "implicit"
            (SolverImplicit: backward Euler, the hand's friction on, resting at the material's equilibrium; substeps
            and iterations unused); both the surface head only; recorded in the generator parameters only when not
            "xpbd".
        track_scale: skull-backing tracking weight scale (see skull_backing_weights; the surface head only).
        damping: velocity damping [1/s].
        volumetric: simulate the skull-backed tet head (:mod:`decafsim.data.volumetric_episode`) instead of
            the surface head; recorded in the generator parameters only when on, so surface runs keep theirs.
        cheek_sides: "random" (each episode draws the cheek side of its target) or "alternate" (episode i takes
            :func:`decafsim.data.actions.alternate_side`: the first 48 episodes hold every action x expression x
            side once); recorded only when not "random".
    """

    frames: int = 30
    fps: float = 30.0
    resolution: int = 224
    crop_size: int = 224
    substeps: int = 10
    iterations: int = 10
    track_scale: float = 0.01
    damping: float = 0.0
    volumetric: bool = False
    cheek_sides: str = "random"
    dynamics: str = "xpbd"

    def __post_init__(self):
        if int(self.frames) < 1 or not self.fps > 0 or int(self.resolution) < 8 or int(self.crop_size) < 8:
            raise SceneError(f"SimConfig: frames {self.frames} >= 1, fps {self.fps} > 0, resolution {self.resolution} >= 8 "
                             f"and crop_size {self.crop_size} >= 8 px are required")
        if int(self.substeps) < 1 or int(self.iterations) < 1:
            raise SceneError(f"SimConfig: substeps {self.substeps} and iterations {self.iterations} must be >= 1")
        if not isinstance(self.volumetric, (bool, np.bool_)):
            raise SceneError(f"SimConfig: volumetric must be True or False, got {self.volumetric!r}")
        if self.cheek_sides not in CHEEK_SIDES:
            raise SceneError(f"SimConfig: cheek_sides must be one of {CHEEK_SIDES}, got {self.cheek_sides!r}")
        if self.dynamics not in DYNAMICS:
            raise SceneError(f"SimConfig: dynamics must be one of {', '.join(DYNAMICS)}, got {self.dynamics!r}")
        if self.dynamics != "xpbd" and self.volumetric:
            raise SceneError(f"SimConfig: dynamics {self.dynamics!r} steps the surface head only; the volumetric head "
                             "runs with SolverVolumetric")

    def to_dict(self) -> dict:
        """The settings as a JSON-able dict (``volumetric`` only when True, ``cheek_sides`` only when not "random",
        ``dynamics`` only when not "xpbd")."""
        out = asdict(self)
        if out["cheek_sides"] == "random":
            del out["cheek_sides"]
        if out["dynamics"] == "xpbd":
            del out["dynamics"]
        if not out["volumetric"]:
            del out["volumetric"]
        else:
            out["volumetric"] = True
        return out


@dataclass
class EpisodeResult:
    """One finished episode: what :meth:`decafsim.data.dataset.EpisodeWriter.write_episode` takes.

    Attributes:
        index: episode id; labels, images: name -> array [T, ...] (docs/dataset.md);
        meta: JSON-able episode parameters (sampled parameters, settings, content digest).
    """

    index: int
    labels: dict
    images: dict
    meta: dict


FRAME_MARGIN = 0.05
"""Share of the image width kept free on every side when :func:`episode_camera` frames the head and hand."""


def episode_camera(params: EpisodeParams, ref: Reference, *, resolution: int):
    """The episode's camera, fixed over the episode: it frames the head and the whole hand.

    It looks at the centre of the box around the head and the hand over all frames (plus
    ``camera_target_jitter``) from ``camera_distance`` [m] at the sampled azimuth / elevation (0, 0 = in front
    of the face, +Z). The focal length is ``camera_focal_scale * resolution`` [px], shortened where needed so
    that every head and hand vertex of every frame projects at least ``FRAME_MARGIN`` of the width inside the
    image: the monocular setting of the paper, where the detector sees all 21 hand keypoints and the
    face (a camera aimed at the face alone can leave the wrist, and most of the hand, outside the picture).
    """
    from ..render import look_at

    # per coordinate (contiguous columns): a reduction or a 3 x 3 product over the long axis of [N, 3] is ~15x slower
    cols = [np.concatenate([ref.head_vertices[..., k].ravel(), ref.hand_vertices[..., k].ravel()]).astype(np.float64)
            for k in range(3)]
    centre = 0.5 * (np.array([c.min() for c in cols]) + np.array([c.max() for c in cols]))
    centre = centre + np.asarray(params.camera_target_jitter)
    az, el = params.camera_azimuth, params.camera_elevation
    eye = centre + params.camera_distance * np.array([np.sin(az) * np.cos(el), np.sin(el), np.cos(az) * np.cos(el)])
    n = int(resolution)
    focal = params.camera_focal_scale * n
    camera = look_at(eye, centre, width=n, height=n, focal_length_px=focal)
    E = np.asarray(camera.world_to_camera, np.float64)
    xc = [cols[0] * E[i, 0] + cols[1] * E[i, 1] + cols[2] * E[i, 2] + E[i, 3] for i in range(3)]
    if xc[2].min() <= 1e-3:
        raise SceneError(f"episode_camera: the camera at {params.camera_distance:.3f} m is inside the head or hand "
                         f"(nearest point {xc[2].min():.4f} m in front of it); sample a larger camera_distance")
    # u - cx = f x / z must stay within (1/2 - margin) n: the largest f that keeps the farthest point inside
    half = (0.5 - FRAME_MARGIN) * (n - 1)
    reach = max(float(np.max(np.abs(xc[0]) / xc[2])), float(np.max(np.abs(xc[1]) / xc[2])))
    if reach * focal > half:
        camera = look_at(eye, centre, width=n, height=n, focal_length_px=half / reach)
    return camera


def episode_light(params: EpisodeParams, camera):
    """The episode's light: :func:`decafsim.render.random_light` in a cone around the camera side."""
    from ..render import random_light

    E = np.asarray(camera.world_to_camera, np.float64)
    towards_camera = -E[2, :3]  # camera z axis in the world, reversed
    return random_light(np.random.default_rng(params.light_seed), towards=towards_camera, cone_deg=50.0)


def set_scene_rest(model, rests) -> None:
    """Give every scene of a replicated ``model`` its own rest shape (same topology).

    Rewrites ``model.rest_q`` and the rest lengths (Eq. 17) / rest angles (Eq. 18) in
    ``model.elem_rest``; states and controls made afterwards start from these shapes.

    Args:
        model: :class:`decafsim.sim.scene.Model` with ``scene_count`` scenes of one head each.
        rests: rest vertices [m], float [scene_count, scene_vertex_count, 3].

    Raises:
        SceneError: wrong shape.
    """
    import warp as wp

    from ..sim.scene import _dihedral_np

    R = np.asarray(rests, np.float64)
    B, n = model.scene_count, model.scene_vertex_count
    if R.shape != (B, n, 3):
        raise SceneError(f"set_scene_rest: rests have shape {R.shape}, expected [{B}, {n}, 3]")
    V = R.reshape(B * n, 3)
    idx = model.elem_idx_host.astype(np.int64)
    hinge = idx[:, 2] >= 0
    q = idx[hinge]
    theta = _dihedral_np(V[q[:, 0]], V[q[:, 1]], V[q[:, 2]], V[q[:, 3]]) if len(q) else np.zeros(0)
    l0 = np.linalg.norm(V[idx[:, 0]] - V[idx[:, 1]], axis=1)
    if model.elem_rest.dtype == wp.vec2:  # one element per edge: (l0, theta0 of its hinge or 0)
        rest = np.stack([l0, np.zeros(len(idx))], axis=1)
        rest[hinge, 1] = theta
    else:  # separate stretch (p1, p2, -1, -1) and hinge elements
        rest = l0.copy()
        rest[hinge] = theta
    model.elem_rest.assign(rest.astype(np.float32))
    model.rest_q.assign(V.astype(np.float32))
    wp.synchronize_device(model.device)


def hand_ends(control) -> list:
    """The Control's (frame-start, frame-end) capsule arrays: [(a0, a1), (b0, b1), (radius0, radius1)]."""
    return [(control.capsule_a0, control.capsule_a1), (control.capsule_b0, control.capsule_b1),
            (control.capsule_radius0, control.capsule_radius1)]


def set_frame_hand(ends, hand, f: int) -> None:
    """Frame ``f``'s hand on the device: the previous frame-end pose becomes the frame-start pose (frame 0 starts
    where it ends), frame ``f``'s capsules the frame-end pose (``ends``: :func:`hand_ends`; ``hand``: the uploaded
    [T, B * C] arrays of :meth:`EpisodeRunner._hand_frames`). Copies only: nothing is allocated."""
    import warp as wp

    for (start, end), frames in zip(ends, hand):
        wp.copy(start, frames[f] if f == 0 else end)
        wp.copy(end, frames[f])


def _schema_cast(name, value):
    """Cast to the dataset schema's dtype (as the writer does) so the digest covers the stored bytes."""
    from .dataset import format as fmt

    spec = {**fmt.FRAME_LABELS, **fmt.STATIC_LABELS, **fmt.OPTIONAL_STATIC_LABELS}.get(name)
    if spec is None and fmt.PARAM_PATTERN.match(name):
        spec = fmt.PARAM_SPEC
    a = np.asarray(value)
    return a.astype(spec[0], copy=False) if spec is not None else a


class EpisodeRunner:
    """Simulates, labels and renders episodes; one per worker process (reuse it across batches).

    Args:
        config: :class:`SimConfig`.
        batch_size: episodes solved together as scenes of one Model (a shorter last batch is
            padded with copies of its first episode, which are discarded).
        device: Warp device ("cpu", "cuda:0", ...).
        head: :class:`decafsim.assets.head.HeadAsset` (default: the embedded head).
        hand_side: "right" (the Decaf capture) or "left".
        hand: :class:`decafsim.assets.hand.HandModel` of ``hand_side`` (default: the embedded hand), e.g. MANO.
        stiffness: :class:`decafsim.stiffness.StiffnessMap` of ``head`` (default: its SSD map against its skull).
    """

    def __init__(self, config: SimConfig, *, batch_size: int = 1, device=None, head=None, hand_side: str = "right",
                 hand=None, stiffness=None):
        import warp as wp

        from .._warp_runtime import init_warp
        from ..assets import default_hand, default_head
        from ..stiffness import ssd_stiffness

        if int(batch_size) < 1:
            raise SceneError(f"EpisodeRunner: batch_size {batch_size} must be >= 1")
        init_warp()  # wp.init(); in a `decafsim generate` worker without the CUDA-driver warning (decafsim._warp_runtime)
        self.config = config
        self.device = wp.get_device(device)
        self.batch_size = int(batch_size)
        self.head = head if head is not None else default_head()
        self.hand = hand if hand is not None else default_hand(hand_side)
        self.hand_side = hand_side
        h = self.head
        self.stiffness = stiffness if stiffness is not None else ssd_stiffness(h.V, h.F, h.skull_V, h.skull_F, device=self.device)
        self._labeller = None  # FrameLabeller, built by the first label()
        self._build_scene()

    def _build_scene(self):
        """The batched surface Model (``batch_size`` scenes) and its solver (``config.dynamics``)."""
        from ..sim.scene import SceneBuilder
        from ..sim.simulation import skull_backing_weights
        from ..solvers import SolverImplicit, SolverXPBD

        h, config = self.head, self.config
        builder = SceneBuilder()
        builder.add_head(h.V, h.F, stiffness=self.stiffness, pinned=h.regions["neck"],
                         track_weight=skull_backing_weights(self.stiffness, scale=config.track_scale))
        builder.add_hand(capsule_count=self.hand.capsule_count, smooth=self.hand.sdf_smooth)
        if self.batch_size > 1:
            builder.replicate(self.batch_size)
        self.model = builder.finalize(device=self.device)
        if config.dynamics == "implicit":
            self.solver = SolverImplicit(self.model, damping=config.damping, friction=True)
        else:
            self.solver = SolverXPBD(self.model, substeps=config.substeps, iterations=config.iterations,
                                     damping=config.damping, warm_start=config.dynamics == "xpbd_warm")

    # ------------------------------------------------------------------ simulation
    def references(self, params_list) -> list:
        """Kinematic references of the episodes (host NumPy, see :func:`decafsim.data.reference.build_reference`)."""
        c = self.config
        return [build_reference(p, self.head, self.hand, frames=c.frames, fps=c.fps) for p in params_list]

    def simulate(self, refs) -> np.ndarray:
        """The solve (``config.dynamics``) of up to ``batch_size`` references in one Model.

        Returns:
            deformed heads in each episode's canonical head frame [m], float32 [len(refs), T, Vh, 3].
        """
        import warp as wp

        B, m = self.batch_size, self.model
        padded, T = self._padded(refs)
        set_scene_rest(m, np.stack([r.head_canonical for r in padded]))
        state_in, state_out = m.state(), m.state()
        control = m.control()
        hand, ends = self._hand_frames(padded), hand_ends(control)
        q = wp.empty((T, state_in.q.shape[0]), dtype=wp.vec3, device=m.device)
        dt = 1.0 / self.config.fps
        for f in range(T):
            set_frame_hand(ends, hand, f)
            self.solver.step(state_in, state_out, control, dt)
            state_in, state_out = state_out, state_in
            wp.copy(q[f], state_in.q)
        out = q.numpy().reshape(T, B, m.scene_vertex_count, 3)
        return np.ascontiguousarray(out[:, : len(refs)].transpose(1, 0, 2, 3))

    def _padded(self, refs):
        """(the batch padded to ``batch_size`` with copies of its first episode, the frame count T)."""
        B = self.batch_size
        if not 1 <= len(refs) <= B:
            raise SceneError(f"{type(self).__name__}.simulate: got {len(refs)} episodes for a batch of {B}")
        T = refs[0].frame_count
        if any(r.frame_count != T for r in refs):
            raise SceneError(f"{type(self).__name__}.simulate: the episodes of one batch must have the same frame count")
        return list(refs) + [refs[0]] * (B - len(refs)), T

    def _hand_frames(self, padded) -> list:
        """The capsules of every frame in each episode's canonical frame, ``R^T (x - t)``, uploaded once:
        [a, b (vec3), radius (vec2)] wp.arrays [T, B * C] [m] (Control.set_hand on the device: per frame the
        frame-end pose becomes the frame-start pose, the first frame starts where it ends, so the loop has no
        host sync on CUDA and nothing is copied through numpy per frame).

        Raises:
            SceneError: a capsule radius <= 0 (what Control.set_hand refuses).
        """
        import warp as wp

        B, T, C = len(padded), padded[0].frame_count, self.hand.capsule_count
        Rs = np.stack([r.head_to_world_R for r in padded])  # [B, T, 3, 3]
        ts = np.stack([r.head_to_world_t for r in padded])  # [B, T, 3]
        ca = np.einsum("btji,btcj->btci", Rs, np.stack([r.capsule_a for r in padded]) - ts[:, :, None])
        cb = np.einsum("btji,btcj->btci", Rs, np.stack([r.capsule_b for r in padded]) - ts[:, :, None])
        cr = np.stack([r.capsule_radius for r in padded])
        if not np.all(cr > 0.0):
            raise SceneError(f"{type(self).__name__}.simulate: capsule_radius must be > 0 [m]; the hand shape gives "
                             f"{float(cr.min()):.4g} m (episode {int(np.argmin(cr.min(axis=(1, 2, 3))))} of the batch)")
        return [wp.array(np.ascontiguousarray(x.transpose(1, 0, 2, 3).reshape(T, B * C, x.shape[-1]), np.float32),
                         dtype=dtype, device=self.model.device) for x, dtype in ((ca, wp.vec3), (cb, wp.vec3), (cr, wp.vec2))]

    # ------------------------------------------------------------------ labels and images
    def label(self, params: EpisodeParams, ref: Reference, deformed_canonical: np.ndarray, *, meta: dict | None = None) -> EpisodeResult:
        """Labels and images of one simulated episode (world frame; see docs/dataset.md)."""
        from .labels import FrameLabeller

        c = self.config
        h = self.head
        R, t = ref.head_to_world_R, ref.head_to_world_t
        rest_c = ref.head_canonical.astype(np.float64)
        camera = episode_camera(params, ref, resolution=c.resolution)
        light = episode_light(params, camera)
        Rt = np.ascontiguousarray(np.swapaxes(R, 1, 2))  # x_world = R x + t as row vectors: x R^T (stacked BLAS matmuls)
        deformed_w = deformed_canonical.astype(np.float64) @ Rt + t[:, None]
        rest_w = rest_c @ Rt + t[:, None]
        if self._labeller is None:  # built once from fixed shapes: the same BVH topology for every episode
            self._labeller = FrameLabeller(camera, head_vertices=h.V, head_faces=h.F, hand_vertices=self.hand.v_template,
                                           hand_faces=self.hand.faces, face_landmark_indices=h.landmarks, crop_size=c.crop_size,
                                           device=self.device, frames=min(c.frames, LABEL_FRAMES))
        labeller = self._labeller
        labeller.set_albedo(params.skin_albedo, params.hand_albedo)
        T = ref.frame_count
        each = lambda x: np.broadcast_to(np.asarray(x, np.float32), (T,) + np.shape(x))  # noqa: E731  same every frame
        fp = {"head_shape": each(params.head_shape), "head_expression": each(self._expression(params)),
              "head_jaw": each(params.jaw), "head_rotation": ref.head_rotation, "head_translation": ref.head_translation,
              "hand_pose": ref.hand_pose, "hand_shape": each(ref.hand_shape), "hand_rotation": ref.hand_rotation,
              "hand_translation": ref.hand_translation, "hand_reference_depth": ref.depth[:, None]}
        labels, images = labeller.label_frames(head_vertices=deformed_w, head_rest=rest_w, hand_vertices=ref.hand_vertices,
                                               hand_joints=ref.hand_joints, head_rotation=R, light=light, camera=camera, params=fp)
        labels.update(labeller.static_labels())
        labels = {k: _schema_cast(k, v) for k, v in labels.items()}
        out_meta = {"params": params.to_dict(), "action": params.action, "expression": params.expression,
                    "target_vertex": ref.target_vertex, "sim": c.to_dict(), "device": str(self.device),
                    "content_sha256": content_digest(labels, images), **(meta or {})}
        return EpisodeResult(index=params.index, labels=labels, images=images, meta=out_meta)

    def _expression(self, params):
        names = self.head.model.expression_names
        e = np.zeros(self.head.model.expression_count, np.float32)
        key = {"open_mouth": "open_mouth", "smiling": "smile"}.get(params.expression)
        if key in names:
            e[names.index(key)] = params.expression_strength
        return e

    def run_batch(self, params_list) -> list:
        """Reference, solve, labels and images of the episodes ``params_list`` -> [EpisodeResult]."""
        return list(self.iter_batch(params_list))

    def iter_batch(self, params_list):
        """:meth:`run_batch` as a generator: each episode's result as soon as it is labelled (solved
        ``batch_size`` at a time), so a caller can write and drop it before the next is labelled."""
        for start in range(0, len(params_list), self.batch_size):
            chunk = list(params_list[start:start + self.batch_size])
            refs = self.references(chunk)
            deformed = self.simulate(refs)
            for k, (p, r, d) in enumerate(zip(chunk, refs, deformed)):
                yield self.label(p, r, d, meta=self._solve_meta(k))

    def _solve_meta(self, k: int):
        """What the last :meth:`simulate` adds to the meta of its ``k``-th episode (None: nothing)."""
        return None
