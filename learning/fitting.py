"""Global fitting optimisation of Decaf (paper Sec. 3.3, Eq. 4-11 and 13): heads and hands of T frames.

``fit_sequence(inputs, config, head_model=..., hand_model=...)`` minimises Eq. 4,
L_opt = L_face + L_hand with

- L_face (Eq. 5) = L_2D (Eq. 6, 68 face landmarks) + L_reg (Eq. 7: shape, expression, head vertex
  velocity and acceleration);
- L_hand (Eq. 8) = L_2D (21 hand keypoints) + L_reg (shape, hand vertex velocity, acceleration)
  + lambda_touch L_touch (Eq. 9) + lambda_col L_col (Eq. 10, which contains L_regDef, Eq. 11)
  + lambda_depth L_depth (Eq. 13, with DePriNet samples),

over the head (rotation, translation, shape beta_f, expression Psi, jaw) and hand (pose, rotation,
translation, shape beta_h) parameters of every frame and the refined deformation p, with torch's
Adam. The head model runs in torch (:class:`~decafsim.learning.fitting_terms.TorchHeadModel`);
the hand (:class:`~decafsim.assets.hand_kinematics.HandKinematics`) and Eq. 9-11 run in Warp kernels
recorded on ``wp.Tape`` and bridged into autograd (:mod:`decafsim.learning.fitting_terms`).

Choices the paper leaves open (docs/fitting.md): L_2D is measured in image
coordinates divided by the image width and height (as the Decaf code normalises keypoints), 3D terms
in metres, angles in radians; L_hand's terms are functions of Phi_h and p as Eq. 8 writes them, so the head's
Phi_f is a constant in L_touch, L_col and L_depth and only L_face moves the head (the face, seen through 68
landmarks, is not dragged toward a hand at the wrong depth); every per-frame term is averaged over frames;
shape is shared by the frames of a sequence, everything else is per frame; the final head is
V_f* = F(Phi_f) + R p with p in the canonical head frame (the dataset's ``head_displacement``).

``fit_sequences`` solves B sequences of one length in one optimisation (:mod:`.fit_batch`), on the CPU or a
CUDA device (``device``).
"""

import contextlib
import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch
import warp as wp

from decafsim.errors import DecafsimError, ShapeError, TrainingError

from .fit_batch import split_params, stack_inputs, stack_params
from .fit_init import default_init
from .fit_inputs import DepthPriorSamples, FitInputs
from .fit_params import FitParams
from .fitting_terms import (TERM_SLOTS, GeometryTerms, HandFK, TemporalSmoothness, TorchHeadModel,
                            axis_angle_to_matrix_torch, fit_metrics, project_points)

__all__ = ["FitConfig", "FitInputs", "FitParams", "FitResult", "DepthPriorSamples", "fit_sequence", "fit_sequences",
           "fit_devices", "fit_metrics", "LOSS_TERMS"]

#: Names of the per-term loss history (unweighted values; the weights are in :class:`FitConfig`).
LOSS_TERMS = ("face_2d", "face_reg", "hand_2d", "hand_reg", "touch", "collision", "regdef", "depth", "total")


@dataclass(frozen=True)
class FitConfig:
    """Settings of :func:`fit_sequence`; weights default to the paper's (Sec. 5.1, implementation details).

    Attributes:
        iterations: Adam steps. seed: seed of the DePriNet samples (the fit itself has no randomness).
        face_shape_weight, face_expression_weight, face_velocity_weight, face_acceleration_weight:
            lambda_beta, lambda_Psi, lambda_V', lambda_V'' of Eq. 7 for the face (1e-5, 1e-3, 3e-4, 3e-4).
        hand_shape_weight, hand_velocity_weight, hand_acceleration_weight: Eq. 7 for the hand (Eq. 8).
        hand_pose_weight: lambda_theta of a term the paper does not have, lambda_theta |theta_h - theta_h^0|^2 [rad^2]
            averaged over frames, theta_h^0 the start's hand pose (the inverse kinematics' on 3D keypoints, else the
            flat hand): 0 (off) by default. 45 joint angles and 6 rigid parameters per frame outnumber the 42
            coordinates of 21 keypoints, so the 2D fit alone bends the fingers to the detector's noise and moves
            the hand in depth to match (docs/capture.md, finding 6).
        touch_weight, collision_weight, depth_weight: lambda_touch 0.1, lambda_col 1.0, lambda_depth 3e-3 (Eq. 8).
        regdef_edge_weight, regdef_bend_weight, regdef_displacement_weight: factors on the three terms
            of Eq. 11 (1: the paper's sum).
        use_touch, use_collision, use_depth: switch Eq. 9 / 10 (with 11) / 13 off for the ablations; all off is
            the naive 2D fit of the paper's Fig. 3. Without L_col, p stays p0.
        contact_threshold: c > threshold makes an effective contact (0.5, Sec. 3.3).
        depth_samples: u of Eq. 13 (100).
        depth_resample_every: draw new DePriNet candidates every this many iterations, conditioned on the
            head rotation being optimised (0: once, with the initial rotation).
        lr_*: Adam learning rates per parameter group (rotations [rad], translations [m], shape and
            expression coefficients, jaw and hand pose [rad], displacement [m]). Adam moves every
            coordinate by about lr per step whatever its gradient, so the displacement's is small
            (1e-5 m): with 2e-4 m the first steps crumpled p (L_regDef 0.18 -> 7 on the test episode).
        fit_head_shape, fit_expression, fit_jaw, fit_hand_shape: which optional groups are optimised.
        winding_number: Eq. 10's inside test by the winding number (slow) instead of face normals.
        leak_distance: Eq. 10 ignores hand points farther than this from the head surface [m] (5 cm).
        refine_displacement: optimise p (False: p = p0, DefConNet's deformation used as it is, with
            L_col still pushing the hand out: the ``ours_without_refinement`` ablation).
        warmup_iterations: Adam steps before the ``iterations`` ones with Eq. 9-11 off and p fixed: the
            2D, regularisation and depth terms align head and hand first without the Warp geometry (a full
            step costs ~2.5x a warm-up step).
        deformation: "refine" (the paper's: p optimised under Eq. 10-11) or "static" (after the optimisation, p and
            the deformed head become each frame's quasi-static equilibrium under the fitted hand:
            :mod:`decafsim.learning.fit_static`; needs a head asset with a skull and a neck region).
        threads: torch's CPU threads while the fit runs (restored after it; None: leave torch's setting).
            1 by default: the fit's tensors ([T, 3, V], V ~ 5,000) are too small to share out, and on a
            shared CPU a second OpenMP thread mostly waits for a core (2.3 s/frame with 2 threads against
            0.35 s/frame with 1 on the 2-core machine of docs/fitting.md, another job running).
    """

    iterations: int = 200
    seed: int = 0
    face_shape_weight: float = 1e-5
    face_expression_weight: float = 1e-3
    face_velocity_weight: float = 3e-4
    face_acceleration_weight: float = 3e-4
    hand_shape_weight: float = 1e-5
    hand_velocity_weight: float = 3e-4
    hand_acceleration_weight: float = 3e-4
    hand_pose_weight: float = 0.0
    touch_weight: float = 0.1
    collision_weight: float = 1.0
    depth_weight: float = 3e-3
    regdef_edge_weight: float = 1.0
    regdef_bend_weight: float = 1.0
    regdef_displacement_weight: float = 1.0
    use_touch: bool = True
    use_collision: bool = True
    use_depth: bool = True
    contact_threshold: float = 0.5
    depth_samples: int = 100
    depth_resample_every: int = 50
    lr_rotation: float = 1e-2
    lr_translation: float = 2e-3
    lr_shape: float = 2e-2
    lr_expression: float = 2e-2
    lr_pose: float = 1e-2
    lr_displacement: float = 1e-5
    fit_head_shape: bool = True
    fit_expression: bool = True
    fit_jaw: bool = True
    fit_hand_shape: bool = True
    winding_number: bool = False
    leak_distance: float = 0.05
    refine_displacement: bool = True
    warmup_iterations: int = 0
    deformation: str = "refine"
    threads: int | None = 1

    def __post_init__(self):
        if (int(self.iterations) < 0 or int(self.depth_samples) < 1 or int(self.depth_resample_every) < 0
                or int(self.warmup_iterations) < 0):
            raise ValueError(f"FitConfig: iterations {self.iterations} and depth_resample_every "
                             f"{self.depth_resample_every} must be >= 0, depth_samples {self.depth_samples} >= 1")
        if self.deformation not in ("refine", "static"):
            raise ValueError(f"FitConfig: deformation must be 'refine' or 'static', got {self.deformation!r}")
        if self.threads is not None and int(self.threads) < 1:
            raise ValueError(f"FitConfig: threads {self.threads} must be >= 1 or None (torch's setting)")
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float) and not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"FitConfig: {f.name} = {v} must be finite and >= 0")

    def naive(self) -> "FitConfig":
        """The same settings without L_touch, L_col and L_depth: the naive 2D fit (paper Fig. 3)."""
        return dataclasses.replace(self, use_touch=False, use_collision=False, use_depth=False)



@dataclass
class FitResult:
    """What :func:`fit_sequence` returns.

    Attributes:
        params: the fitted :class:`FitParams`; initial: the parameters it started from.
        head_vertices: deformed head V_f* = F(Phi_f) + R p, world [m] [T, V, 3]; head_rest: F(Phi_f) [T, V, 3].
        hand_vertices [T, Vh, 3], hand_joints [T, 21, 3]: world [m].
        history: term -> list of per-iteration values (:data:`LOSS_TERMS`, unweighted; the iteration
            before each step, plus the final state last), float.
        final: term -> value after the last step. config: the :class:`FitConfig`.
        collision_count: hand vertices inside the head per frame after the fit, int [T].
        head_faces: int [F, 3], the head's triangles (for metrics and pictures).
    """

    params: FitParams
    initial: FitParams
    head_vertices: np.ndarray
    head_rest: np.ndarray
    hand_vertices: np.ndarray
    hand_joints: np.ndarray
    history: dict
    final: dict
    config: FitConfig
    collision_count: np.ndarray
    head_faces: np.ndarray


def _head_stiffness(head_model):
    """The stiffness map of Eq. 11 (and of the quasi-static deformation): SSD stiffness (Sec. 4.2) when the head comes
    with a skull (a :class:`decafsim.assets.head.HeadAsset`), else uniform 1."""
    from decafsim.stiffness import ssd_stiffness, uniform_stiffness

    if hasattr(head_model, "skull_V"):
        return ssd_stiffness(head_model.V, head_model.F, head_model.skull_V, head_model.skull_F, device="cpu")
    model = getattr(head_model, "model", head_model)
    return uniform_stiffness(model.faces, len(model.v_template), device="cpu")


def _depth_samples(depth_prior, inputs, head_rotation, config, generator):
    """Eq. 13 candidates from a DePriNet (conditioned on Theta with the given head rotation [T, 3]) or given samples."""
    if depth_prior is None:
        return None
    if isinstance(depth_prior, DepthPriorSamples):
        s = depth_prior
    else:
        from .data import conditioning_vector, head_rotation_in_camera
        from .networks import sample_weights

        # Theta from the observed keypoints and confidences: the convention DePriNet trained with (detector.py)
        Rc = head_rotation_in_camera(head_rotation, inputs.world_to_camera)
        cond = conditioning_vector(inputs.face_keypoints2d, inputs.face_confidence, inputs.hand_keypoints2d,
                                   inputs.hand_confidence, inputs.image_size, Rc)
        with torch.no_grad():
            joints, z = depth_prior.sample(torch.from_numpy(cond), int(config.depth_samples), generator=generator)
            s = DepthPriorSamples(joints.double().numpy(), sample_weights(z).double().numpy())
    if s.joints.shape[0] != inputs.frame_count:
        raise ShapeError(f"depth prior: samples for {s.joints.shape[0]} frames, the inputs have {inputs.frame_count}")
    return s


def fit_sequence(inputs: FitInputs, config: FitConfig | None = None, *, head_model, hand_model, init=None,
                 depth_prior=None, progress: bool = True, device="cpu") -> FitResult:
    """Solve Eq. 4 for T frames (see the module docstring).

    Args:
        inputs: :class:`FitInputs`. config: :class:`FitConfig` (default settings when None).
        head_model: :class:`decafsim.assets.head_model.HeadModel`, or a
            :class:`decafsim.assets.head.HeadAsset` (its model; its skull gives the SSD stiffness of Eq. 11,
            otherwise s_edge = s_bend = 1).
        hand_model: :class:`decafsim.assets.hand.HandModel` (the side of the observed hand).
        init: :class:`FitParams` to start from (e.g. ``inputs.ground_truth["params"].perturbed(...)``); None
            starts from :func:`~decafsim.learning.fit_init.default_init` (the observations alone).
        depth_prior: a DePriNet (``decafsim.learning.DePriNet``), :class:`DepthPriorSamples` or None (no Eq. 13).
        progress: print a line every 10 % of the iterations.
        device: where the optimisation runs: "cpu", "cuda" or "cuda:K" (torch's tensors and Warp's kernels
            alike; the start, DePriNet's draws and the quasi-static deformation stay on the CPU). A CUDA fit
            equals the CPU's to float32 rounding, amplified by Adam's normalised steps (``benchmarks/gpu``'s
            ``fit`` stage measures the difference).

    Raises:
        ShapeError: inputs or init of the wrong shape, no frames. TrainingError: a non-finite loss.
        DecafsimError: an unknown device, or CUDA that torch or Warp cannot reach.
    """
    return fit_sequences([inputs], config, head_model=head_model, hand_model=hand_model, inits=[init],
                         depth_prior=depth_prior, progress=progress, device=device)[0]


def fit_sequences(sequences: list, config: FitConfig | None = None, *, head_model, hand_model, inits=None,
                  depth_prior=None, progress: bool = True, device="cpu") -> list:
    """Solve Eq. 4 for B sequences of T frames each in one optimisation, as :func:`fit_sequence` solves one.

    The objective is the sum of the sequences' objectives and they share no parameter (:mod:`.fit_batch`), so each
    sequence ends where its own fit ends, up to float rounding; one optimiser step's launches are paid once for the
    batch, which is what a GPU needs (``bench_capture.py --batch``). The head and hand models are the same for every
    sequence. Returns one :class:`FitResult` per sequence; with B > 1 their ``history`` and ``final`` are the
    batch's, summed over the sequences.

    Args:
        sequences: B :class:`FitInputs` of the same frame count, image size and landmark vertices. inits: None, or
            B :class:`FitParams` / None (None: :func:`~decafsim.learning.fit_init.default_init`). depth_prior: a
            DePriNet (each sequence draws its candidates with its own generator, seeded ``config.seed``) or None;
            :class:`DepthPriorSamples` only for one sequence. The rest as :func:`fit_sequence`.

    Raises:
        ShapeError: as :func:`fit_sequence`, or sequences that cannot share a batch.
    """
    config = config or FitConfig()
    devices = fit_devices(device)
    sequences = list(sequences)
    inits = [None] * len(sequences) if inits is None else list(inits)
    if len(inits) != len(sequences):
        raise ShapeError(f"fit_sequences: {len(inits)} inits for {len(sequences)} sequences")
    if len(sequences) > 1 and isinstance(depth_prior, DepthPriorSamples):
        raise ShapeError("fit_sequences: DepthPriorSamples hold one sequence's candidates; give a DePriNet for a batch")
    if config.deformation == "static":  # refused before any work: the solve needs the skull and the neck
        from .fit_static import check_head

        check_head(head_model)
    previous = torch.get_num_threads()
    if config.threads is not None:
        torch.set_num_threads(int(config.threads))
    stiffness = _head_stiffness(head_model)  # once per call: Eq. 11 and the quasi-static deformation read it
    try:
        with wp.ScopedStream(wp.stream_from_torch(devices[0])) if devices[0].type == "cuda" else contextlib.nullcontext():
            results = _fit(sequences, config, head_model=head_model, hand_model=hand_model, inits=inits,
                           depth_prior=depth_prior, progress=progress, devices=devices, stiffness=stiffness)
    finally:
        torch.set_num_threads(previous)
    if config.deformation == "static":
        from .fit_static import static_deformation

        results = [static_deformation(r, head_model, hand_model, stiffness=stiffness, progress=progress)
                   for r in results]
    return results


def fit_devices(device):
    """(torch.device, Warp device) of a fit on ``device`` ("cpu", "cuda", "cuda:K"); one-line DecafsimError when
    the name is not a device or CUDA is out of reach of torch or Warp."""
    name = str(device)
    if name != "cpu" and not (name == "cuda" or (name.startswith("cuda:") and name[5:].isdigit())):
        raise DecafsimError(f"fit: device {name!r} is not 'cpu', 'cuda' or 'cuda:K'")
    if name == "cpu":
        return torch.device("cpu"), wp.get_device("cpu")
    if not torch.cuda.is_available():
        raise DecafsimError(f"fit: device {name!r} asked for, but torch sees no CUDA device (a CPU build of torch?)")
    t = torch.device(name)
    index = torch.cuda.current_device() if t.index is None else t.index
    if index >= torch.cuda.device_count() or not wp.is_cuda_available() or index >= wp.get_cuda_device_count():
        raise DecafsimError(f"fit: device {name!r} asked for; torch sees {torch.cuda.device_count()} CUDA devices, "
                            f"Warp {wp.get_cuda_device_count() if wp.is_cuda_available() else 0}")
    return torch.device("cuda", index), wp.get_device(f"cuda:{index}")


def _check_init(init, T, V, model, hand_model):
    if init.frame_count != T or init.displacement.shape != (T, V, 3):
        raise ShapeError(f"fit_sequence: init has {init.frame_count} frames and displacement {list(init.displacement.shape)}, "
                         f"the inputs {T} frames of a {V}-vertex head")
    if init.head_expression.shape[1] > model.expression_count or init.head_shape.shape[0] > model.shape_count:
        raise ShapeError(f"fit_sequence: init has {init.head_expression.shape[1]} expression / {init.head_shape.shape[0]} "
                         f"shape coefficients, the head model {model.expression_count} / {model.shape_count}")
    if init.hand_shape.shape[0] > max(hand_model.shape_count, 0):
        raise ShapeError(f"fit_sequence: init has {init.hand_shape.shape[0]} hand shape coefficients, the hand model "
                         f"{hand_model.shape_count}")


def _fit(sequences, config, *, head_model, hand_model, inits, depth_prior, progress, devices, stiffness):
    model = getattr(head_model, "model", head_model)
    V, Vh = model.vertex_count, hand_model.vertex_count
    for x in sequences:
        x.validate(head_vertex_count=V, hand_vertex_count=Vh)
    inputs = stack_inputs(sequences)  # B sequences of T frames: N = B T frames, sequence b at rows b T .. b T + T - 1
    B, T = len(sequences), sequences[0].frame_count
    N = B * T
    inits = [(i if i is not None else default_init(x, model, hand_model)).copy() for x, i in zip(sequences, inits)]
    known = {}  # "head_shape" / "hand_shape" -> True where every sequence gives the subject's identity (held fixed)
    for name in ("head_shape", "hand_shape"):
        given = [getattr(x, name) is not None for x in sequences]
        if any(given) and not all(given):
            raise ShapeError(f"fit_sequences: {sum(given)} of {len(given)} sequences give a known {name}; give it for all or none")
        known[name] = all(given)
        for i, x in zip(inits, sequences):
            if known[name]:
                setattr(i, name, np.asarray(getattr(x, name), np.float64).copy())
    for i in inits:
        _check_init(i, T, V, model, hand_model)
    init = stack_params(inits)
    gens = [torch.Generator().manual_seed(int(config.seed)) for _ in sequences]

    def draw(rotation):  # Eq. 13 candidates of every sequence, with its own generator, for head rotations [N, 3]
        s = [_depth_samples(depth_prior, x, rotation[b * T:(b + 1) * T], config, gens[b]) for b, x in enumerate(sequences)]
        return s[0] if B == 1 else DepthPriorSamples(np.concatenate([x.joints for x in s]),
                                                     np.concatenate([x.weights for x in s]))

    samples = draw(init["head_rotation"]) if config.use_depth and depth_prior is not None else None
    from_net = samples is not None and not isinstance(depth_prior, DepthPriorSamples)
    resample = int(config.depth_resample_every) if from_net else 0

    from decafsim.assets.hand_kinematics import HandKinematics

    f64, (dev, wdev) = torch.float64, devices
    th = TorchHeadModel(model, dtype=torch.float32, device=dev)  # float32 as the Warp terms: half the memory traffic
    kin = HandKinematics(hand_model, batch_size=N, device=wdev, requires_grad=True)
    edges, s_edge, bends, s_bend = stiffness.edges, stiffness.edge_stiffness, stiffness.bends, stiffness.bend_stiffness
    thr = float(config.contact_threshold)
    geom = GeometryTerms(frame_count=N, frame_weight=1.0 / T, head_faces=model.faces, head_vertex_count=V, hand_vertex_count=Vh,
                         edges=edges, edge_stiffness=s_edge, bends=bends, bend_stiffness=s_bend,
                         face_contact=np.asarray(inputs.face_contact) > thr, hand_contact=np.asarray(inputs.hand_contact) > thr,
                         displacement0=inputs.displacement0, leak_distance=config.leak_distance,
                         winding_number=config.winding_number, device=wdev)

    # observations (torch, float64)
    W, H = (float(s) for s in inputs.image_size)
    scale = torch.tensor([W, H], dtype=f64, device=dev)
    obs = {}
    for side, kp, conf in (("face", inputs.face_keypoints2d, inputs.face_confidence),
                           ("hand", inputs.hand_keypoints2d, inputs.hand_confidence)):
        kp = np.asarray(kp, np.float64)
        ok = np.isfinite(kp).all(-1)
        obs[side] = (torch.from_numpy(np.where(ok[..., None], kp, 0.0)).to(dev),
                     torch.from_numpy(np.where(ok, conf, 0.0)).to(dev))
    K = torch.from_numpy(np.asarray(inputs.camera_K, np.float64)).to(dev)
    E = torch.from_numpy(np.asarray(inputs.world_to_camera, np.float64)).to(dev)
    lmk = torch.from_numpy(np.asarray(inputs.face_landmark_indices, np.int64)).to(dev)

    # parameters
    P = lambda x, grad=True, dt=f64: torch.tensor(x, dtype=dt, requires_grad=grad, device=dev)  # noqa: E731
    fit_p = bool(config.use_collision and config.refine_displacement)
    prm = {  # shapes [S] for one sequence, [B, S] for several; the rest one row per frame [N, ...]
        "head_rotation": P(init["head_rotation"]), "head_translation": P(init["head_translation"]),
        "head_shape": P(init["head_shape"], config.fit_head_shape and not known["head_shape"]),
        "head_expression": P(init["head_expression"], config.fit_expression), "head_jaw": P(init["head_jaw"], config.fit_jaw),
        "hand_pose": P(init["hand_pose"], dt=torch.float32), "hand_rotation": P(init["hand_rotation"], dt=torch.float32),
        "hand_translation": P(init["hand_translation"], dt=torch.float32),
        "hand_shape": P(init["hand_shape"], config.fit_hand_shape and not known["hand_shape"], torch.float32),
        # p coordinate-major [N, 3, V], as the head model's vertices (TorchHeadModel)
        "displacement": P(np.ascontiguousarray(np.swapaxes(init["displacement"] if fit_p else inputs.displacement0, 1, 2)),
                          fit_p, torch.float32),
    }
    pose0 = prm["hand_pose"].detach().clone()  # theta_h^0 of hand_pose_weight
    per_frame = lambda shared: shared if B == 1 else shared.repeat_interleave(T, 0)  # noqa: E731  [B, S] -> [N, S]
    # a mean over the N frames is 1 / B of the sum of the sequences' means over their own T frames
    seq_sum = (lambda x: x) if B == 1 else (lambda x: B * x)  # noqa: E731
    lr = {"head_rotation": config.lr_rotation, "hand_rotation": config.lr_rotation,
          "head_translation": config.lr_translation, "hand_translation": config.lr_translation,
          "head_shape": config.lr_shape, "hand_shape": config.lr_shape, "head_expression": config.lr_expression,
          "head_jaw": config.lr_pose, "hand_pose": config.lr_pose, "displacement": config.lr_displacement}
    groups = [{"params": [v], "lr": lr[k]} for k, v in prm.items() if v.requires_grad and v.numel()]
    opt = torch.optim.Adam(groups) if groups else None
    prior = {}
    if samples is not None:
        prior["joints"], prior["weights"] = torch.from_numpy(samples.joints).to(dev), torch.from_numpy(samples.weights).to(dev)

    # velocity and acceleration terms of Eq. 7: lambda_V' |V_t+1 - V_t|^2 + lambda_V'' |V_t+1 - 2 V_t + V_t-1|^2
    face_smooth = TemporalSmoothness(T, config.face_velocity_weight, config.face_acceleration_weight, device=dev,
                                     sequences=B)
    hand_smooth = TemporalSmoothness(T, config.hand_velocity_weight, config.hand_acceleration_weight, device=dev,
                                     sequences=B)

    def reproj(points, side):  # Eq. 6 in normalised image coordinates, mean over keypoints and frames
        kp, w = obs[side]
        uv, _ = project_points(points, K, E)
        return seq_sum((w * ((uv - kp) / scale).pow(2).sum(-1)).mean())

    geometric = bool(config.use_touch or config.use_collision)
    warm = int(config.warmup_iterations)

    def evaluate(with_geometry):
        c = config
        # the head coordinate-major [T, 3, V] (TorchHeadModel), float32 as the Warp terms: half the memory traffic
        rest = th.vertices(per_frame(prm["head_shape"]), prm["head_expression"], prm["head_jaw"], prm["head_rotation"],
                           prm["head_translation"], channels_first=True)
        R = axis_angle_to_matrix_torch(prm["head_rotation"])
        Rf, p = R.float(), prm["displacement"]
        hshape = prm["hand_shape"][None].expand(N, -1) if B == 1 else per_frame(prm["hand_shape"])
        hv, hj = HandFK.apply(kin, prm["hand_pose"], hshape, prm["hand_rotation"], prm["hand_translation"])
        if with_geometry:
            head = torch.baddbmm(rest, Rf, p)  # F(Phi_f) + R p
            landmarks = head[:, :, lmk]
            # L_hand(Phi_h, p) (Eq. 8) holds the face's Phi_f constant: Eq. 9-11 move the hand and p, not the head
            # (L_face, Eq. 5, alone does); Eq. 11 regularises the update of p
            rest_c = rest.detach()
            hand_side = torch.baddbmm(rest_c, Rf.detach(), p).transpose(1, 2)
            terms = geom.apply(hand_side, hand_side, rest_c.transpose(1, 2), p.transpose(1, 2), hv).double()
        else:  # Eq. 9-11 not evaluated (warm-up, or off): NaN in the history, 0 in the objective; the deformed
            # head is needed at the landmarks only
            head = None
            landmarks = torch.baddbmm(rest[:, :, lmk], Rf, p[:, :, lmk])
            terms = R.new_full((len(TERM_SLOTS),), math.nan)
        landmarks, hj = landmarks.transpose(1, 2).double(), hj.double()
        val = {
            "face_2d": reproj(landmarks, "face"),
            "face_reg": (c.face_shape_weight * prm["head_shape"].pow(2).sum()
                         + c.face_expression_weight * seq_sum(prm["head_expression"].pow(2).sum(-1).mean())
                         + face_smooth(rest).double()),
            "hand_2d": reproj(hj, "hand"),
            "hand_reg": (c.hand_shape_weight * prm["hand_shape"].double().pow(2).sum() + hand_smooth(hv).double()
                         + (c.hand_pose_weight * seq_sum((prm["hand_pose"] - pose0).double().pow(2).sum(-1).mean())
                            if c.hand_pose_weight else 0.0)),
            "touch": terms[0] + terms[1],
            "collision": terms[2],
            "regdef": c.regdef_edge_weight * terms[3] + c.regdef_bend_weight * terms[4]
                      + c.regdef_displacement_weight * terms[5],
        }
        if samples is not None:  # Eq. 13: camera depth of the hand joints vs T(J*_i) = R J* + c
            # z of the candidates only: e_z . (R J* + c) + t_z = (R^T e_z) . J* + e_z . c + t_z, e_z the camera's
            # third row (a [T, u, 21] contraction instead of rotating and projecting [T, u, 21, 3] points)
            cen, Rc = rest.detach().mean(2).double(), R.detach()  # the face frame: a constant of L_hand (Eq. 8)
            ez = E[:, 2, :3]
            zc = torch.einsum("tukc,tc->tuk", prior["joints"], (Rc.transpose(1, 2) @ ez[:, :, None])[..., 0]) + (
                (ez * cen).sum(-1) + E[:, 2, 3])[:, None, None]
            _, zh = project_points(hj, K, E)
            val["depth"] = seq_sum((prior["weights"] * (zh[:, None, :] - zc).pow(2).sum(-1)).sum(-1).mean())
        else:
            val["depth"] = R.new_zeros(())
        total = (val["face_2d"] + val["face_reg"] + val["hand_2d"] + val["hand_reg"]
                 + (c.touch_weight * val["touch"] if c.use_touch and with_geometry else 0.0)
                 + (c.collision_weight * (val["collision"] + val["regdef"]) if c.use_collision and with_geometry else 0.0)
                 + (c.depth_weight * val["depth"] if samples is not None else 0.0))
        val["total"] = total
        return total, val, (None if head is None else head.transpose(1, 2), rest.transpose(1, 2), hv, hj)

    history = {k: [] for k in LOSS_TERMS}
    n = warm + int(config.iterations)
    for it in range(n + 1):
        if resample and it and it % resample == 0:  # Theta with the head rotation being optimised (Sec. 3.3)
            s2 = draw(prm["head_rotation"].detach().cpu().numpy())
            prior["joints"], prior["weights"] = torch.from_numpy(s2.joints).to(dev), torch.from_numpy(s2.weights).to(dev)
        if opt is not None and it < n:
            opt.zero_grad(set_to_none=True)
        with torch.set_grad_enabled(it < n and opt is not None):
            # the Warp geometry only where it is in the objective, and once at the end for the record
            total, val, out = evaluate(it == n or opt is None or (geometric and it >= warm))
        # every term in one transfer (one synchronisation per step on a GPU)
        values = dict(zip(LOSS_TERMS, torch.stack([val[k].detach().double() for k in LOSS_TERMS]).tolist()))
        if not math.isfinite(values["total"]):
            raise TrainingError(f"fit_sequence ({inputs.source}): non-finite loss at iteration {it} ({values}); lower "
                                f"the learning rates or give a better init")
        for k in LOSS_TERMS:
            history[k].append(values[k])
        if it == n or opt is None:
            break
        total.backward()
        if it < warm:
            prm["displacement"].grad = None  # p stays fixed in the warm-up (Adam skips it)
        opt.step()
        if progress and n >= 10 and (it + 1) % max(n // 10, 1) == 0:
            v = {k: history[k][-1] for k in LOSS_TERMS}
            print(f"fit: iteration {it + 1}/{n}, loss {v['total']:.6g}, 2D face {v['face_2d']:.3g} hand {v['hand_2d']:.3g}, "
                  f"touch {v['touch']:.3g}, col {v['collision']:.3g}")
    head, rest, hv, hj = (x.detach().cpu().numpy().astype(np.float32) for x in out)
    host = lambda x: x.detach().double().cpu().numpy()  # noqa: E731
    fitted = split_params({**{k: host(prm[k]).copy() for k in prm if k != "displacement"},
                           "displacement": np.ascontiguousarray(np.swapaxes(host(prm["displacement"]), 1, 2))}, B, T)
    collisions = geom.collision_count
    rows = lambda a, b: a[b * T:(b + 1) * T]  # noqa: E731
    return [FitResult(params=fitted[b], initial=inits[b], head_vertices=rows(head, b), head_rest=rows(rest, b),
                      hand_vertices=rows(hv, b), hand_joints=rows(hj, b), history={k: list(v) for k, v in history.items()},
                      final={k: v[-1] for k, v in history.items()}, config=config, collision_count=rows(collisions, b),
                      head_faces=np.asarray(model.faces)) for b in range(B)]
