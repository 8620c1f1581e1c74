"""The quasi-static solver: the equilibrium of the energy the XPBD constraints define (paper Sec. 4.3, Eq. 17-20),
the contacts (Eq. 19) as inequality constraints, in Warp, on CPU and CUDA, batched over the model's scenes.

The energy, its gradient and Hessian are kernels/static_energy.py's; the methods kernels/static_newton.py (inexact
Newton with block-Jacobi conjugate gradients, the default) and kernels/static_vbd.py (vertex block descent, Chen et
al. 2024, kept for comparison). The minimiser it approaches is decafsim.solvers.reference's (float64, SciPy).
"""

from dataclasses import dataclass

import numpy as np
import warp as wp

from ...errors import SolverError
from ...sim.scene import Model
from ...kernels import static_check as kc
from ...kernels import static_newton as kn
from ...kernels import static_types as kt
from ...kernels import static_vbd as kv
from ..base import SolverBase
from ..schedule import Schedule
from .layout import scene_layout

__all__ = ["SolverStatic", "StaticStats", "METHODS", "blocks_per_scene", "hand_lanes_per_vertex"]

METHODS = ("newton", "vbd")
"""The solve methods: "newton" (the default, measured fastest: this package's docstring) and "vbd"."""

COLLAPSED_EDGE = 0.05
"""An edge shorter than this fraction of its rest length counts as squeezed shut (:attr:`StaticStats.shortest_edge`)."""

CUDA_BLOCK_DIM = 256
"""CUDA threads per block."""

SCENE_BLOCKS_MAX = 32
"""The most CUDA blocks one scene's solve spreads over (:func:`blocks_per_scene`): one block per SM (the Newton kernel
takes 255 registers), scene barriers between its passes (kernels/static_types.py)."""


def blocks_per_scene(scene_count: int, sm_count: int, requested=None) -> int:
    """CUDA blocks per scene: ``requested``, or as many as leave every scene's blocks resident at once (one block per
    SM), at most :data:`SCENE_BLOCKS_MAX`; 1 where fewer than two fit (batches: a block per scene). Raises
    :class:`SolverError` for a request that cannot be resident at once."""
    if requested is not None:
        g = int(requested)
        if g < 1 or g != requested:
            raise SolverError(f"scene_blocks must be an integer >= 1, got {requested!r}")
        if g > 1 and g * scene_count > sm_count:
            raise SolverError(f"scene_blocks={g} for {scene_count} scene(s) needs {g * scene_count} co-resident "
                              f"blocks; the device has {sm_count} SMs (one block each): use at most "
                              f"{max(sm_count // scene_count, 1)}")
        return g
    g = min(SCENE_BLOCKS_MAX, sm_count // max(scene_count, 1))
    return g if g >= 2 else 1


HAND_LANES_MAX = 32
"""The most lanes (a warp) that evaluate one contact vertex's hand together (kernels/static_hand_lanes.py)."""


def hand_lanes_per_vertex(scene_blocks: int, requested=None) -> int:
    """Lanes of a warp per contact vertex's hand evaluation in the Newton solve on CUDA: ``requested`` (a power of
    two in [1, :data:`HAND_LANES_MAX`]), or :data:`HAND_LANES_MAX` where a scene spans several blocks (about one
    vertex per thread: the thread of a vertex the hand presses would keep the scene's others waiting at the pass's
    barrier) and 1 for a block per scene (batches: every thread has many vertices to share the wait). Raises
    :class:`SolverError` for another value."""
    if requested is None:
        return HAND_LANES_MAX if scene_blocks > 1 else 1
    g = int(requested) if isinstance(requested, (int, np.integer)) else 0
    if not 1 <= g <= HAND_LANES_MAX or g & (g - 1):
        raise SolverError(f"hand_lanes must be a power of two in [1, {HAND_LANES_MAX}], got {requested!r}")
    return g

_BAD_NAMES = {kt.BAD_STATE: "state.q", kt.BAD_PIN: "control.pin_target0/pin_target1",
              kt.BAD_TRACK_TARGET: "control.track_target", kt.BAD_TRACK_WEIGHT: "control.track_weight",
              kt.BAD_HAND: "the hand capsules (control.capsule_a0/b0/a1/b1, radius0/1)",
              kt.BAD_STIFFNESS: "model.vertex_stiffness / stiffness_scale", kt.BAD_RESULT: "the result"}
_BAD_WHAT = {kt.BAD_STATE: "is not finite at vertex", kt.BAD_PIN: "is not finite at pinned vertex",
             kt.BAD_TRACK_TARGET: "is not finite at vertex", kt.BAD_TRACK_WEIGHT: "is negative or not finite at vertex",
             kt.BAD_HAND: "is not finite (or a radius <= 0) at capsule", kt.BAD_STIFFNESS: "is outside [0, 1] (or the "
             "scale <= 0) at vertex", kt.BAD_RESULT: "is not finite at vertex"}


@dataclass
class StaticStats:
    """Per-scene statistics of one solve (numpy, [scene_count]).

    Attributes:
        iterations: Newton iterations (VBD: sweeps) over all increments and stages.
        inner: conjugate-gradient iterations (VBD: 0). stages: augmented-Lagrangian stages.
        step: the last accepted step [m] (VBD: the last sweep's largest move). violation: the deepest penetration
            of a collider [m]. gradient: max |dE/dx| of a free vertex at the last evaluation [N].
        converged: bool, both below their tolerances within max_iterations.
        shortest_edge: the scene's smallest edge length over its rest length at the result (inf without edges):
            near 0 where the press squeezed an edge shut, which no smooth minimiser resolves (docs/solver.md).
    """

    iterations: np.ndarray
    inner: np.ndarray
    stages: np.ndarray
    step: np.ndarray
    violation: np.ndarray
    gradient: np.ndarray
    converged: np.ndarray
    shortest_edge: np.ndarray

    @property
    def all_converged(self) -> bool:
        return bool(np.all(self.converged))


class SolverStatic(SolverBase):
    """Quasi-static solver for a surface :class:`decafsim.sim.scene.Model`: each solve minimises

    E(x) = sum_e C_s^2 / (2 alpha_s) + C_b^2 / (2 alpha_b) + sum_i w_i / (2 c_i) |x_i - t_i|^2 - m_i g . x_i

    (stretch Eq. 17, bending Eq. 18, tracking Eq. 20, gravity; the XPBD solver's constraints and compliances)
    over the free vertices, the pinned ones at ``control.pin_target1``, subject to every free vertex lying at
    least each hand's thickness outside its smooth capsule union and the mesh collider's thickness outside it
    (Eq. 19; frictionless unless ``friction``: then the hands' lagged Coulomb friction over each load increment).
    Contacts are augmented-Lagrangian constraints
    (multipliers per vertex and collider, kept between solves as a warm start; :meth:`reset` clears them).

    Args:
        model: the finalized scene (any scene count: scene b is solved by its own thread block).
        method: "newton" (default) or "vbd" (:data:`METHODS`).
        tol, rtol: an iteration has converged when its step is at most max(tol [m], rtol x the largest
            displacement from the rest pose) (Newton: the accepted full step of a stage; VBD: the largest move of a
            sweep).
        tol_contact: the same for the contacts: a stage ends when the multiplier update moves no contact by more
            than max(tol_contact [m], rtol x the largest displacement) (default: ``tol``).
        max_iterations: Newton iterations (VBD: sweeps) per solve, all increments and stages together.
        increments: load increments per solve: the hand (capsules swept from the frame-start to the frame-end pose,
            as the XPBD substeps do) and the pins at fractions 1 / increments, ..., 1; a deep press solved from
            the rest pose needs several (else vertices start on the wrong side of a finger).
        max_stages: augmented-Lagrangian stages per increment. cg_max: conjugate-gradient iterations per Newton
            step. eta_max: their largest relative residual. line_search: halvings of a step.
        rho_scale: the contact penalty per vertex in units of its stiffness (k_track + sum k_s + sum k_b / l0^2).
        sweep_omega: VBD only: Chebyshev's spectral radius estimate (0: no acceleration).
        friction: Newton only: the hands' Coulomb friction (the model's kinetic coefficient of each hand), lagged per
            augmented-Lagrangian stage and smoothed below the slip ``friction_slip`` [m] as IPC's (Li et al. 2020):
            a contact vertex moves with the finger's surface over each load increment until the tangential force
            reaches mu x its normal force, then slides (kernels/static_energy.py's ``friction_term``). The mesh
            collider stays frictionless. The equilibrium then depends on the path (``increments``, the frame-start
            pose); :func:`decafsim.solvers.static.equilibrium_vjp` differentiates the frictionless one.
        strict: raise :class:`SolverError` when a scene does not converge within ``max_iterations``.
        check_finite: raise :class:`SolverError` on non-finite inputs or results (naming them).
        block_dim: CUDA threads per block (a multiple of 32; the CPU runs one thread per scene).
        scene_blocks: Newton only, CUDA blocks per scene (default :func:`blocks_per_scene`: up to
            :data:`SCENE_BLOCKS_MAX` while every scene's blocks fit one per SM, else 1; VBD runs 1); the result does not
            depend on it beyond the rounding of the sums. The blocks of a scene wait for each other, so nothing else may
            occupy the device's SMs while it solves (a wait of ~1 s raises :class:`SolverError`); the CPU runs one
            thread per scene.
        hand_lanes: Newton on CUDA only, the lanes of a warp (a power of two <= 32) that evaluate one contact vertex's
            hand together in the assembly's and the line search's vertex passes: each lane takes every
            ``hand_lanes``-th capsule of the smooth union (kernels/static_hand_lanes.py), so a vertex the hand presses
            (up to 9 union evaluations per pass) no longer keeps the scene's other threads waiting at the pass's
            barrier. Default :func:`hand_lanes_per_vertex`: 32 where a scene spans several blocks, else 1; the result
            does not depend on it beyond the rounding of the soft-min sums. The CPU and VBD run 1.

    ``solve`` and ``step`` allocate no ``wp.array`` (all buffers are made here); the solve is one launch (plus
    the input checks), so it captures into a CUDA graph (with ``check=False``).

    Measured (2-core CPU shared with other work, the default head as ``decafsim.sim.simulation.run_scenario`` builds
    it: SSD stiffness, skull collider, tracking; the demo's finger into the left cheek, 15 mm at its deepest): one
    solve of a frame's press step (the finger ~1.4-5 mm deeper than at the last equilibrium) 15 Newton iterations,
    ~300 CG, ~100-150 ms; the whole press from 1.5 mm in front of the skin in ``increments=4``: 57 iterations,
    1,225 CG, 1.0-1.7 s while an XPBD frame took 70-98 ms (27.8 ms on a quiet machine: ~0.3-0.5 s there),
    within 0.05 % of the reference's peak. On CUDA (H100, benchmarks/bench_static.py; the Newton kernel takes 255
    registers: one block of 256 threads per SM) one head's press from rest with the hand's friction takes 33.1 ms on
    one block and 5.9 ms on its default 32 with one lane per vertex's hand (``hand_lanes=1``; frictionless,
    unconverged: 15.4 ms), 1,024 heads 0.46 ms per head (docs/solver.md).

    Limitations: no tape (gradients of the equilibrium by its adjoint: :func:`decafsim.solvers.static.equilibrium_vjp`);
    without friction a deep press centred on a vertex buckles (the vertex slides off the fingertip and collapses an
    edge; a zero-area triangle has no hinge term: docs/solver.md) and the solve ends unconverged there
    (``StaticStats.shortest_edge`` shows it; ``friction=True`` holds the vertex); quasi-static (no inertia or
    damping; no friction on the mesh collider, the hands' only with ``friction``); a vertex deeper than the mesh
    collider's ``max_distance`` inside it is not found; the energy is not convex, so a deep press from rest needs
    ``increments`` (or a path of solves) to reach the minimum the simulation reaches; float32 positions
    bound the accuracy (the merit's decrease becomes unresolvable near ~1e-8 m steps: the solve then stops).
    """

    model_kind = Model

    def __init__(self, model, *, method="newton", tol=1.0e-7, rtol=1.0e-3, tol_contact=None, max_iterations=200,
                 increments=1, max_stages=10, cg_max=100, eta_max=0.1, line_search=20, rho_scale=10.0,
                 sweep_omega=0.0, friction=False, friction_slip=1.0e-5, strict=False, check_finite=True,
                 block_dim=None, scene_blocks=None, hand_lanes=None):
        if method not in METHODS:
            raise SolverError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
        if friction and method != "newton":
            raise SolverError(f"friction is solved by the newton method only, got method {method!r}")
        if not (np.isfinite(friction_slip) and friction_slip > 0.0):
            raise SolverError(f"friction_slip must be finite and > 0 [m], got {friction_slip}")
        if not (np.isfinite(rtol) and rtol >= 0.0):
            raise SolverError(f"rtol must be finite and >= 0, got {rtol}")
        for name, value in (("tol", tol), ("rho_scale", rho_scale)):
            if not (np.isfinite(value) and value > 0.0):
                raise SolverError(f"{name} must be finite and > 0, got {value}")
        if not 0.0 < eta_max < 1.0 or not 0.0 <= sweep_omega < 1.0:
            raise SolverError(f"eta_max must lie in (0, 1) and sweep_omega in [0, 1), got {eta_max}, {sweep_omega}")
        for name, value in (("max_stages", max_stages), ("cg_max", cg_max), ("line_search", line_search)):
            if int(value) < 1:
                raise SolverError(f"{name} must be >= 1, got {value}")
        if method == "vbd" and scene_blocks not in (None, 1):
            raise SolverError(f"scene_blocks > 1 is measured for the newton method only; vbd runs one block per "
                              f"scene, got {scene_blocks}")
        if not model.device.is_cuda and scene_blocks not in (None, 1):
            raise SolverError(f"scene_blocks applies to CUDA (the CPU runs one thread per scene), got {scene_blocks}")
        self.scene_blocks = (blocks_per_scene(model.scene_count, model.device.sm_count, scene_blocks)
                             if model.device.is_cuda and method == "newton" else 1)
        if hand_lanes is not None:
            hand_lanes_per_vertex(1, hand_lanes)  # the value's check before the method's and device's
        if method == "vbd" and hand_lanes not in (None, 1):
            raise SolverError(f"hand_lanes > 1 is measured for the newton method only; vbd evaluates a vertex's hand "
                              f"on one thread, got {hand_lanes}")
        if not model.device.is_cuda and hand_lanes not in (None, 1):
            raise SolverError(f"hand_lanes applies to CUDA (the CPU runs one thread per scene), got {hand_lanes}")
        self.hand_lanes = (hand_lanes_per_vertex(self.scene_blocks, hand_lanes)
                           if model.device.is_cuda and method == "newton" else 1)
        super().__init__(model, substeps=increments, iterations=max_iterations, check_finite=check_finite)
        self._method = method
        self.tol, self.rtol = float(tol), float(rtol)
        self.tol_contact = float(tol if tol_contact is None else tol_contact)
        self.max_iterations, self.increments = self.iterations, self.substeps
        self.max_stages, self.cg_max, self.line_search = int(max_stages), int(cg_max), int(line_search)
        self.eta_max, self.rho_scale, self.sweep_omega = float(eta_max), float(rho_scale), float(sweep_omega)
        self.strict = bool(strict)
        self.friction, self.friction_slip = bool(friction), float(friction_slip)
        dev = model.device
        bd = int(block_dim or CUDA_BLOCK_DIM) if dev.is_cuda else 1
        if dev.is_cuda and (bd < 32 or bd % 32):
            raise SolverError(f"block_dim must be a positive multiple of 32 on CUDA, got {block_dim}")
        self.block_dim = bd
        self.layout = scene_layout(model)
        self._sm = self._model_struct()
        self._sc = kt.StaticControl()
        self._sc.inertia = 0.0  # the quasi-static energy; decafsim.solvers.implicit sets 1 / h^2 per step
        self._sc.inertia_target = wp.zeros(1, dtype=wp.vec3, device=model.device)
        self._wk = self._work_struct()
        bad_init = np.full((model.scene_count, 1 + kt.BAD_KINDS), np.iinfo(np.int32).max, np.int32)
        bad_init[:, 0] = 0
        self._bad_init = wp.array(bad_init, dtype=wp.int32, device=dev)
        pinned = dev.is_cuda  # host copies read back without a temporary array per solve
        self._bad_host = wp.empty(bad_init.shape, dtype=wp.int32, device="cpu", pinned=pinned)
        self._stat_host = wp.empty((model.scene_count, kt.STAT_COUNT), dtype=float, device="cpu", pinned=pinned)
        self._energy = wp.zeros(model.scene_count, dtype=wp.float64, device=dev)
        self._energy_host = wp.empty(model.scene_count, dtype=wp.float64, device="cpu", pinned=pinned)
        self._edge = wp.zeros(model.scene_count, dtype=float, device=dev)
        self._edge_host = wp.empty(model.scene_count, dtype=float, device="cpu", pinned=pinned)
        self._sync_host = wp.empty(2 * model.scene_count, dtype=wp.int32, device="cpu", pinned=pinned)
        self.last_stats = None

    # ------------------------------------------------------------------ construction
    def _choose_schedule(self, requested):
        if requested not in (Schedule.AUTO, Schedule.SEQUENTIAL, Schedule.BLOCK):
            raise SolverError(f"SolverStatic runs one scene per thread (CPU) or block (CUDA); schedule "
                              f"{requested.value!r} does not apply")
        if self.model.device.is_cuda:
            g = self.scene_blocks
            if g > 1:
                return Schedule.BLOCK, f"CUDA: {g} blocks per scene run the whole solve, one launch"
            return Schedule.BLOCK, "CUDA: one block per scene runs the whole solve, one launch"
        return Schedule.SEQUENTIAL, "CPU: one thread per scene runs the whole solve, one launch"

    @property
    def method(self) -> str:
        """The solve method: "newton" or "vbd"."""
        return self._method

    def _model_struct(self):
        m, lay, dev = self.model, self.layout, self.model.device
        i32 = lambda a: wp.array(np.asarray(a, np.int32), dtype=wp.int32, device=dev)  # noqa: E731
        sm = kt.StaticModel()
        sm.scene_vertex_count = m.scene_vertex_count
        sm.scene_element_count = len(lay.elem_base)
        sm.hands_per_scene = max(m.hand_count // m.scene_count, 1)
        sm.gravity = m.gravity
        sm.rest = m.rest_q
        for name in ("elem_idx", "elem_rest", "elem_scene", "elem_log_alpha", "vertex_stiffness", "stiffness_scale",
                     "inv_mass", "pinned", "track_compliance", "scene_hand_start", "scene_hand_count",
                     "hand_capsule_start", "hand_capsule_count", "hand_smooth", "hand_thickness", "mesh_rest",
                     "mesh_clearance"):
            setattr(sm, name, getattr(m, name))
        if m.element_count == 0:  # structs need arrays: one harmless dummy element
            sm.elem_idx = wp.array(np.zeros((1, 4), np.int32), dtype=wp.vec4i, device=dev)
        for name in ("elem_base", "elem_stride", "inc_start", "inc_code", "vcolour_start", "vcolour_vertex"):
            setattr(sm, name, i32(getattr(lay, name)))
        one = np.zeros((1, 4), np.int32)  # (a model without elements: structs need arrays)
        sm.elem_v = wp.array(lay.elem_v if len(lay.elem_v) else one, dtype=wp.vec4i, device=dev)
        sm.has_mesh = int(m.mesh is not None)
        sm.mesh = m.mesh_id
        sm.mesh_thickness = float(m.mesh_thickness)
        sm.mesh_max_dist = float(m.mesh_max_dist)
        sm.friction = int(self.friction)
        sm.friction_slip = self.friction_slip
        sm.hand_mu = m.hand_mu_kinetic
        return sm

    def _work_struct(self):
        m, dev = self.model, self.model.device
        N, M, B = m.vertex_count, max(m.element_count, 1), m.scene_count
        wk = kt.StaticWork()
        for name in ("x_base", "x_prev", "d", "r", "z", "p", "ap", "grad"):
            setattr(wk, name, wp.zeros(N, dtype=wp.vec3, device=dev))
        wk.v_hess = wp.zeros(N, dtype=wp.mat33, device=dev)
        wk.m_inv = wp.zeros(N, dtype=wp.mat33, device=dev)
        for name in ("rho", "v_al", "lam_mesh"):
            setattr(wk, name, wp.zeros(N, dtype=float, device=dev))
        wk.lam = wp.zeros(N * self._sm.hands_per_scene, dtype=float, device=dev)
        wk.elem_k = wp.zeros(M, dtype=wp.vec2, device=dev)
        wk.elem_e64 = wp.zeros(M, dtype=wp.float64, device=dev)
        wk.elem_e64_trial = wp.zeros(M, dtype=wp.float64, device=dev)
        wk.elem_k3 = wp.zeros(M, dtype=wp.mat33, device=dev)
        wk.elem_f = wp.zeros(4 * M, dtype=wp.vec3, device=dev)
        wk.elem_u = wp.zeros(4 * M, dtype=wp.vec3, device=dev)
        wk.elem_hv = wp.zeros(M, dtype=wp.vec4, device=dev)
        wk.hand_lo = wp.zeros(max(m.hand_count, 1), dtype=wp.vec3, device=dev)
        wk.hand_hi = wp.zeros(max(m.hand_count, 1), dtype=wp.vec3, device=dev)
        wk.hand_lip = wp.zeros(max(m.hand_count, 1), dtype=float, device=dev)
        wk.hand_ref = wp.zeros(N * self._sm.hands_per_scene, dtype=wp.vec4, device=dev)
        nf = N * self._sm.hands_per_scene if self.friction else 1
        wk.fric_nl = wp.zeros(nf, dtype=wp.vec4, device=dev)
        wk.fric_m = wp.zeros(nf, dtype=wp.vec3, device=dev)
        wk.stat = wp.zeros((B, kt.STAT_COUNT), dtype=float, device=dev)
        wk.trace = wp.zeros((self.iterations, 6), dtype=float, device=dev)
        wk.bad = wp.zeros((B, 1 + kt.BAD_KINDS), dtype=wp.int32, device=dev)
        wk.group = self.scene_blocks
        wk.hand_lanes = self.hand_lanes
        wk.sync = wp.zeros(2 * B, dtype=wp.int32, device=dev)
        wk.red = wp.zeros(B * 2 * self.scene_blocks * 4, dtype=wp.float64, device=dev)
        return wk

    # ------------------------------------------------------------------ solving
    def reset(self):
        """Clear the contact multipliers kept from the last solve (the next solve starts without a warm start)."""
        self._wk.lam.zero_()
        self._wk.lam_mesh.zero_()
        self._wk.fric_nl.zero_()

    def _bind_control(self, control):
        sc = self._sc
        sc.a0, sc.b0, sc.a1, sc.b1 = control.capsule_a0, control.capsule_b0, control.capsule_a1, control.capsule_b1
        sc.r0, sc.r1 = control.capsule_radius0, control.capsule_radius1
        sc.pin_target0, sc.pin_target1 = control.pin_target0, control.pin_target1
        sc.track_target, sc.track_weight = control.track_target, control.track_weight
        return sc

    def solve(self, state, control, *, check=True) -> StaticStats | None:
        """The equilibrium for ``control`` into ``state.q`` [m] (in place: ``state.q`` is the start; ``qd`` is
        zeroed), every scene at once. Returns the :class:`StaticStats` (``check`` False, or while capturing:
        None, nothing read back). Raises :class:`SolverError` for non-finite inputs or results (with
        ``check_finite``) and, with ``strict``, for a scene that did not converge."""
        m, dev = self.model, self.model.device
        sm, sc, wk = self._sm, self._bind_control(control), self._wk
        wp.copy(wk.bad, self._bad_init)
        wk.stat.zero_()
        if self.scene_blocks > 1:  # the scene barriers' counters and timeout flags
            wk.sync.zero_()
        state.qd.zero_()
        wp.launch(kc.flag_vertex_inputs, dim=m.vertex_count, inputs=[sm, sc, state.q], outputs=[wk.bad], device=dev)
        if m.capsule_count:
            wp.launch(kc.flag_capsule_inputs, dim=m.capsule_count, inputs=[sc, m.scene_capsule_count],
                      outputs=[wk.bad], device=dev)
        common = [sm, sc, wk, self.block_dim, self.increments, self.max_iterations]
        threads = m.scene_count * self.block_dim * self.scene_blocks
        if self._method == "newton":
            wp.launch(kn.solve_newton, dim=threads, block_dim=self.block_dim, device=dev,
                      inputs=common + [self.max_stages, self.cg_max, self.line_search, self.tol, self.rtol,
                                       self.tol_contact, self.eta_max, self.layout.cap, self.rho_scale],
                      outputs=[state.q])
        else:
            wp.launch(kv.solve_vbd, dim=threads, block_dim=self.block_dim, device=dev,
                      inputs=common + [self.max_stages, self.tol, self.rtol, self.tol_contact, self.sweep_omega,
                                       self.layout.cap, self.rho_scale], outputs=[state.q])
        wp.launch(kc.flag_result, dim=m.vertex_count, inputs=[m.scene_vertex_count, state.q], outputs=[wk.bad],
                  device=dev)
        wp.launch(kc.contact_flags, dim=m.vertex_count, inputs=[sm, wk], outputs=[state.contact], device=dev)
        self._edge.fill_(np.inf)
        if m.element_count:
            wp.launch(kc.shortest_edge, dim=m.element_count, inputs=[sm, state.q], outputs=[self._edge], device=dev)
        if not check or dev.is_capturing:
            return None
        return self.read_stats()

    def read_stats(self) -> StaticStats:
        """The last solve's :class:`StaticStats` (reads them back), raising as :meth:`solve` describes."""
        wp.copy(self._bad_host, self._wk.bad)
        wp.copy(self._stat_host, self._wk.stat)
        wp.copy(self._edge_host, self._edge)
        if self.scene_blocks > 1:
            wp.copy(self._sync_host, self._wk.sync)
        wp.synchronize_device(self.model.device)
        late = np.flatnonzero(self._sync_host.numpy()[1::2]) if self.scene_blocks > 1 else ()
        if len(late):
            raise SolverError(f"SolverStatic.solve: the {self.scene_blocks} blocks of scene {int(late[0])} were not "
                              f"resident at once (another kernel or process shares the GPU's SMs?); pass "
                              f"scene_blocks=1")
        bad = self._bad_host.numpy()
        if self.check_finite and bad[:, 0].any():
            b = int(np.flatnonzero(bad[:, 0])[0])
            kind = next(k for k in range(kt.BAD_KINDS) if bad[b, 0] >> k & 1)
            where = int(bad[b, 1 + kind])
            at = f" {where}" if where != np.iinfo(np.int32).max else " (a non-finite gradient)"
            raise SolverError(f"SolverStatic.solve: {_BAD_NAMES[kind]} {_BAD_WHAT[kind]}{at} of scene {b}; "
                              f"fix the input (no solve ran for that scene)")
        st = self._stat_host.numpy()
        col = lambda k, t=np.float64: st[:, k].astype(t)  # noqa: E731
        stats = StaticStats(iterations=col(kt.STAT_ITERATIONS, np.int64), inner=col(kt.STAT_INNER, np.int64),
                            stages=col(kt.STAT_OUTER, np.int64), step=col(kt.STAT_STEP),
                            violation=col(kt.STAT_VIOLATION), gradient=col(kt.STAT_GRADIENT),
                            converged=st[:, kt.STAT_CONVERGED] > 0.5,
                            shortest_edge=self._edge_host.numpy().astype(np.float64))
        self.last_stats = stats
        if self.strict and not stats.all_converged:
            b = int(np.flatnonzero(~stats.converged)[0])
            edge = float(stats.shortest_edge[b])
            hint = "raise max_iterations or increments"
            if edge < COLLAPSED_EDGE:
                hint = (f"an edge is squeezed to {edge:.3f} of its rest length: the press has collapsed the mesh "
                        f"there, which no setting resolves (docs/solver.md, the static press sweep)")
            raise SolverError(f"SolverStatic.solve: scene {b} did not converge in {self.max_iterations} iterations "
                              f"({self._method}: last step {stats.step[b]:.2e} m, tol {self.tol:.1e} m; penetration "
                              f"{stats.violation[b]:.2e} m, tol {self.tol_contact:.1e} m): {hint}")
        return stats

    @property
    def trace(self) -> np.ndarray:
        """Scene 0's Newton iterations of the last solve, float [iterations, 6]: max |gradient| [N], conjugate-gradient
        iterations, accepted step [m], line-search result (1 full step, 0 shortened, -1 none), elastic energy [J],
        augmented-Lagrangian stage (for tuning; the VBD method records none)."""
        n = int(self.last_stats.iterations[0]) if self.last_stats is not None else 0
        return self._wk.trace.numpy()[:min(n, self.max_iterations)].copy()

    def energy(self, state, control) -> np.ndarray:
        """E(state.q) [J] per scene, float64 [scene_count]: stretch, bending, tracking and gravity (no contact: the
        contacts are constraints) from the float32 terms the solve differentiates, each scene's sum in float64."""
        m, dev = self.model, self.model.device
        sc = self._bind_control(control)
        self._energy.zero_()
        if m.element_count:
            wp.launch(kc.energy_elements, dim=m.element_count, inputs=[self._sm, state.q], outputs=[self._energy],
                      device=dev)
        wp.launch(kc.energy_vertices, dim=m.vertex_count, inputs=[self._sm, sc, state.q], outputs=[self._energy],
                  device=dev)
        wp.copy(self._energy_host, self._energy)
        wp.synchronize_device(dev)
        return self._energy_host.numpy().astype(np.float64)

    def step(self, state_in, state_out, control, dt):
        """The equilibrium for this frame's control (``dt`` is not used; the hand at its frame-end pose, reached in
        ``increments`` from its frame-start pose), from ``state_in`` into ``state_out`` (distinct States)."""
        self._check_step(state_in, state_out, dt)
        wp.copy(state_out.q, state_in.q)
        self.solve(state_out, control, check=self.check_finite or self.strict)
        self.frame += 1
