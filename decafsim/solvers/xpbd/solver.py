"""XPBD soft-tissue solver of the paper's Sec. 4.3 (Eq. 17-20) on Warp, CPU and CUDA, batched.

XPBD: Macklin, Mueller, Chentanez 2016, "XPBD: Position-Based Simulation of Compliant
Constrained Dynamics" (MIG); PBD and friction: Mueller et al. 2007 (JVCIR 18(2)); Jacobi
averaging: Macklin et al. 2014 ("Unified particle physics", TOG 33(4)), done as mass splitting
(Tonge, Benevolenski, Voroshilov 2012, "Mass splitting for jitter-free parallel rigid body
simulation", TOG 31(4)) so that the multipliers stay consistent with the averaged moves.

Per frame of length dt the solver runs ``substeps`` substeps of h = dt / substeps; each
predicts positions (pinned vertices go to their kinematic targets), runs ``iterations``
passes over stretch + bending elements (Eq. 17, 18) and then tracking (Eq. 20) and collision
(Eq. 19) per vertex, applies friction once, and sets v = (p - x) / h. XPBD multipliers reset
every substep, unless ``warm_start`` keeps them (solvers/xpbd/warm.py, tape.py). The
:class:`~decafsim.solvers.schedule.Schedule` says how (same wp.func projections, same physics): SEQUENTIAL
(kernels/xpbd_sequential.py), BLOCK (kernels/xpbd_block.py) and PERSISTENT (kernels/xpbd_gather_shared.py) run a
frame in one launch; COLOURED and JACOBI launch per pass, and with ``model.requires_grad`` every pass writes a
fresh pre-allocated buffer (ping-pong, solvers/xpbd/tape.py), so a wp.Tape sees pure kernels.

Limitations: the hand is kinematic (no reaction on it); the mesh collider is static; no
velocity clamp; tracking targets are constant over a frame.
"""

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import warp as wp

from ...errors import SolverError
from ...sim.scene import Model
from .shared_layout import block_halo
from ...kernels import xpbd_block as kb
from ...kernels import xpbd_integrate as ki
from ...kernels import xpbd_frame as kf
from ...kernels import xpbd_misc as km
from ...kernels import xpbd_planes as kp
from ...kernels import xpbd_gather_shared as kgs
from ...kernels import xpbd_sequential as ks
from ...kernels import xpbd_solve as kv
from ..base import SolverBase
from ..schedule import Schedule, choose_xpbd
from .diagnose import diagnose_nonfinite
from .tape import alloc_tape, step_tape
from .warm import warm_frame_start, warm_substep_start
from .launch import CUDA_BLOCK_DIM, PERSISTENT_LANES, block_register_cap, persistent_layout, register_cap, vertex_incidences

__all__ = ["SolverXPBD", "hand_distance"]

WARM_START_GAIN = 64.0
"""``warm_start_gain`` by default: how much of the multipliers' forces the warm start applies at a vertex, s = 1 / (1 +
w D / gain) with D the vertex's sum of |grad C|^2 / alpha~ (1 when D is small; the full move, gain infinite, is
backward Euler's own start and diverged at 10 x 10 on stiff tissue; 256 diverged on the stiffest head, 1,024 on the
stiff shell: docs/solver.md)."""


class SolverXPBD(SolverBase):
    """XPBD solver for a surface :class:`decafsim.sim.scene.Model` (a volumetric head: :class:`SolverVolumetric`).

    Args:
        model: the finalized scene.
        schedule: :class:`~decafsim.solvers.schedule.Schedule` or its name; AUTO (default) picks
            SEQUENTIAL on the CPU, PERSISTENT for up to 63 CUDA scenes whose mesh fits one block
            per SM (else COLOURED), BLOCK from 64 CUDA scenes on, COLOURED for a differentiable
            model (docs/solver.md). ``solver.schedule`` / ``solver.schedule_reason`` tell which ran.
        substeps, iterations, damping, check_finite, tape_frames: :class:`~decafsim.solvers.base.SolverBase`.
            tape_frames: buffers for that many frames are allocated up front and reused round-robin
            (frame k uses slot k % tape_frames), so a taped rollout must not exceed it.
        warm_start: keep the multipliers from substep to substep and frame to frame (in the State) instead of
            restarting them at zero, so the rest state is the energy's equilibrium at any substep count
            (kernels/xpbd_warm.py says how), on every schedule, the taped passes too (AUTO as without it;
            PERSISTENT only in its dataflow form, else COLOURED; COLOURED taped).
            warm_start_gain: :data:`WARM_START_GAIN`.
        record_residual: keep max|C|/l0 of the stretch constraints after every iteration
            (see :attr:`residual`).

    Paths, as measured (benchmarks/README.md): BLOCK runs one block of :data:`CUDA_BLOCK_DIM` threads per
    scene in the same order as SEQUENTIAL (3.7e-9 m from the CPU), its positions in shared memory when the
    largest scene fits (``block_shared``: the tile's vertex capacity, 0 in global memory) and its registers
    capped where several scenes share an SM (``block_registers``). PERSISTENT evaluates one element of a
    compact vertex patch per thread, sums each vertex's corrections in shared memory and exchanges
    version-tagged positions with its neighbours' blocks (kernels/tagged_positions.py): no atomics,
    deterministic. Both are built with CUDA's fast math (approximate division, square root and exponential:
    3.7e-9 m from the CPU on the press check).
    """

    model_kind = Model

    def __init__(self, model, *, schedule=Schedule.AUTO, substeps=10, iterations=10, damping=0.0,
                 record_residual=False, check_finite=True, tape_frames=1, warm_start=False,
                 warm_start_gain=WARM_START_GAIN):
        self._layout = None  # the persistent kernel's block layout, computed once where PERSISTENT is considered
        self.warm_start, self.warm_start_gain = bool(warm_start), float(warm_start_gain)  # (read by the schedule choice)
        self.record_residual = bool(record_residual)
        super().__init__(model, schedule=schedule, substeps=substeps, iterations=iterations, damping=damping,
                         check_finite=check_finite, tape_frames=tape_frames)
        if not (self.warm_start_gain > 0.0 and np.isfinite(self.warm_start_gain)):
            raise SolverError(f"warm_start_gain must be finite and > 0, got {warm_start_gain}")
        # the pass kernels: with adjoints for a taped model (only this method's passes, mesh colliders only if the
        # model has some: kernels.xpbd_solve.taped), else their forward-only copies (kernels.forward_only)
        if model.requires_grad:
            meshes = model.mesh is not None
            self._kv, self._ki, self._kp = kv.taped(self.method, meshes, self.warm_start), ki.taped(meshes), kp.TAPED
        else:
            self._kv, self._ki, self._kp = kv.FORWARD, ki.FORWARD, kp.FORWARD
        self.sequential = self.schedule is Schedule.SEQUENTIAL
        self.persistent = self.schedule is Schedule.PERSISTENT
        self.block_dim = 0
        if self.schedule is Schedule.BLOCK:
            self.block_dim = CUDA_BLOCK_DIM if model.device.is_cuda else 1  # CPU: one thread per block (tests)
        self.block_shared, self.block_registers = self._block_tile()
        self._sync = wp.zeros(2, dtype=wp.int32, device=model.device)  # grid barrier: arrivals, timed-out flag
        if self.persistent:
            self._persistent_setup()
        dev, N, M = model.device, model.vertex_count, max(model.element_count, 1)
        H = max(model.hand_count, 1)
        z = lambda n, dt=float, rg=False: wp.zeros(n, dtype=dt, device=dev, requires_grad=rg)  # noqa: E731
        self._x_prev, self._delta = z(N, wp.vec3), z(N, wp.vec3)
        self._acc, self._lam_track, self._src = z(N), z(N), z(N, wp.int32)
        self._lam, self._compliance = z(M, wp.vec2), z(M, wp.vec2)
        self._lo, self._hi = z(H, wp.vec3), z(H, wp.vec3)
        self._plane, self._plane_mode = z(N, wp.vec4), z(N, wp.int32)  # each substep's contact planes (kernels/xpbd_planes.py)
        self._capsule_now = z(3 * max(model.capsule_count, 1), wp.vec4)  # kernels.xpbd_contact.NOW_STRIDE
        if self.sequential:  # scratch of the CPU frame kernel: (q, inv_mass) and (rest, compliance / h^2)
            self._qw, self._elem_k = z(N, wp.vec4), z(M, wp.vec4)
        if self.sequential or self.block_dim or self.warm_start:  # the warm start's scratch: scale, held push, move
            self._warm_scale, self._warm_held = z(N), z(N)
            self._warm_move = self._delta if self.sequential or self.block_dim else z(N, wp.vec3)
        self._residual = z(self.substeps * self.iterations)
        self._flag = z(1, wp.int32)
        # Jacobi is mass splitting (Tonge et al. 2012): each element sees w_i n_i (n_i elements at vertex i) and the
        # vertex's summed correction is divided by n_i, so multipliers and positions reach the XPBD solution of GS
        jacobi = self.method == "jacobi"
        self._elem_inv_mass = model.split_inv_mass if jacobi else model.inv_mass
        self._vertex_inv_count = model.inv_count if jacobi else wp.array(np.ones(N, np.float32), dtype=float, device=dev)
        self._colours = [(model.colour_offsets[k], model.colour_offsets[k + 1] - model.colour_offsets[k])
                         for k in range(model.colour_count)]
        self._slots = []
        if model.requires_grad:
            alloc_tape(self, int(tape_frames))
        self._compile_modules()

    def _choose_schedule(self, requested):
        m = self.model
        return choose_xpbd(requested, device_is_cuda=m.device.is_cuda, scene_count=m.scene_count,
                           requires_grad=m.requires_grad, persistent_fit=self._persistent_fit, warm_start=self.warm_start)

    def _persistent_fit(self):
        """(fits, why) for the persistent kernel's blocks on this device (the layout kept for the setup)."""
        m = self.model
        start, code = vertex_incidences(m.elem_idx_host, m.vertex_count)
        self._layout = persistent_layout(m.elem_idx_host, start, code, m.rest_q.numpy(), m.scene_vertex_start.numpy(),
                                         sm_count=m.device.sm_count)
        if self._layout is None:
            return False, (f"{m.vertex_count} vertices in {m.scene_count} scene(s) need more blocks than the "
                           f"{m.device.sm_count} SMs hold at once")
        if self.warm_start and not self._dataflow_fits():
            return False, ("its warm start runs in the dataflow form only: no record_residual, at most "
                           f"{kgs.MAX_SHARED_CAPSULES} capsules and {kgs.MAX_SHARED_HANDS} hands and scenes")
        return True, f"{self._layout.blocks} blocks of {self._layout.threads} threads on {m.device.sm_count} SMs"

    def _shared_contact(self) -> bool:
        """Whether the contact's capsules and hand tables fit the persistent kernel's shared memory."""
        m = self.model
        return (m.capsule_count <= kgs.MAX_SHARED_CAPSULES and m.hand_count <= kgs.MAX_SHARED_HANDS
                and m.scene_count <= kgs.MAX_SHARED_HANDS)

    def _dataflow_fits(self) -> bool:
        """Whether the persistent kernel runs its dataflow form (tagged positions, no grid barrier): the contact
        tables in shared memory and no recorded residual."""
        return self._shared_contact() and not self.record_residual

    def _compile_modules(self):
        """For a taped model on CPU, compile (or load from the kernel cache) the pass modules on two cores at once.

        Warp otherwise compiles each module at its first launch, one after the other. Each thread builds its own
        precompiled header (~2.5 s here), so the worker gets the smaller share. Cold, on the 2-core CPU
        (benchmarks/bench_cold_start.py): this thread the taped solve passes (~4.1 s), the frame's start (~0.7 s)
        and the contact planes (~1.9 s); the worker its header, the integration (~2.8 s) and the utilities (~0.9 s).
        A module left out compiles at its first launch as before.
        """
        m = self.model
        if not (m.requires_grad and m.device.is_cpu and (os.cpu_count() or 1) > 1):
            return
        mine = [self._kv.stretch_residual.module, kf.begin_frame.module]
        if m.hand_count:
            mine.append(self._kp.contact_planes.module)
        worker = [self._ki.predict.module, km.fill_float.module]
        with ThreadPoolExecutor(max_workers=1) as pool:
            others = pool.submit(wp.force_load, device=m.device, modules=worker, max_workers=0)
            wp.force_load(device=m.device, modules=mine, max_workers=0)
            others.result()

    def _persistent_setup(self):
        """Incidence lists, block layout and scratch of the persistent kernel (device arrays, allocated here, never in a
        step)."""
        m = self.model
        lanes = PERSISTENT_LANES
        start, code = vertex_incidences(m.elem_idx_host, m.vertex_count)
        self._gather_slots = max(1, -(-int(np.diff(start).max(initial=1)) // lanes))
        layout = self._layout
        cap = register_cap(layout.threads)
        arr = lambda x, t=wp.int32: wp.array(x, dtype=t, device=m.device)  # noqa: E731
        halo = block_halo(layout, m.elem_idx_host)
        self._gather_shared = ((layout.blocks, layout.threads), cap if cap < 255 else None, layout.tile,
                               [arr(layout.elem_start), arr(layout.elem), arr(layout.elem_slot, wp.vec4i),
                                arr(layout.vertex_start), arr(layout.vertex), arr(layout.vertex_slot),
                                arr(halo.halo_start), arr(halo.halo if len(halo.halo) else np.zeros(1, np.int32)),
                                arr(halo.elem_local, wp.vec4i)])
        self._halo_capacity = halo.capacity
        # the dataflow form's positions, two versions of (x, y, z) words with their version, and each block's
        # last version (kernels/tagged_positions.py): zero, i.e. consistent, until the first frame
        self._tagged = wp.zeros(8 * max(m.vertex_count, 1), dtype=wp.uint64, device=m.device)
        self._block_version = wp.zeros(layout.blocks, dtype=wp.int32, device=m.device)
        self._q_alt = wp.zeros(m.vertex_count, dtype=wp.vec3, device=m.device)
        self._capsule_now2 = wp.zeros(2 * 3 * max(m.capsule_count, 1), dtype=wp.vec4, device=m.device)

    def _block_tile(self):
        """(vertices per block in the BLOCK kernel's shared position tile, registers per thread or None): positions in
        shared memory on CUDA whenever the largest scene fits (0: global memory, the prebuilt
        :data:`kernels.xpbd_block.solve_scene_block`), the registers capped by :func:`block_register_cap`."""
        m = self.model
        if not (m.device.is_cuda and self.block_dim):
            return 0, None
        capacity = kb.shared_capacity_for(int(np.diff(m.scene_vertex_start.numpy()).max()))
        if 12 * capacity + 4096 > m.device.max_shared_memory_per_block:  # + Warp's per-thread tile bookkeeping
            return 0, None
        return capacity, block_register_cap(m.scene_count, m.device.sm_count)

    # ------------------------------------------------------------------ launch helpers
    def _vertex_model(self, inv_h2, s):
        m = self.model
        return [m.inv_mass, m.vertex_scene, m.track_compliance, m.scene_hand_start, m.scene_hand_count,
                m.hand_capsule_start, m.hand_capsule_count, m.hand_smooth, m.hand_thickness,
                m.mesh_id, float(m.mesh_thickness), float(m.mesh_max_dist), m.mesh_rest, m.mesh_clearance, inv_h2, s]

    def _vertex_control(self, control, lo, hi, track_weight=None):
        return [control.track_weight if track_weight is None else track_weight, control.track_target, lo, hi,
                control.capsule_a0, control.capsule_b0, control.capsule_a1, control.capsule_b1,
                control.capsule_radius0, control.capsule_radius1]

    def _capsules(self, c):
        return [c.capsule_a0, c.capsule_b0, c.capsule_a1, c.capsule_b1, c.capsule_radius0, c.capsule_radius1]

    def _frame_setup(self, control, compliance, lo, hi, elements=True):
        """The frame's element compliances (``elements``) and the hands' boxes over the frame."""
        m, dev = self.model, self.model.device
        if m.element_count and elements:
            wp.launch(kf.element_compliance, dim=m.element_count, device=dev,
                      inputs=[m.elem_idx, m.elem_scene, m.vertex_stiffness, m.stiffness_scale, m.elem_log_alpha],
                      outputs=[compliance])
        if m.hand_count:
            wp.launch(kf.hand_bounds, dim=m.hand_count, device=dev,
                      inputs=[m.hand_capsule_start, m.hand_capsule_count, m.hand_smooth, m.hand_thickness] + self._capsules(control),
                      outputs=[lo, hi], record_tape=False)  # culling boxes: no adjoint needed

    def _predict(self, control, h, s1, q_in, qd_in, x_prev, q_out, acc, src, lt):
        m = self.model
        wp.launch(self._ki.predict, dim=m.vertex_count, device=m.device,
                  inputs=[m.inv_mass, m.pinned, m.gravity, h, s1, control.pin_target0, control.pin_target1, q_in, qd_in],
                  outputs=[x_prev, q_out, acc, src, lt])

    def _finish(self, control, h, s0, s1, x_prev, q_in, acc, src, q_out, qd_out, contact):
        m = self.model
        damp = max(0.0, 1.0 - self.damping * h)
        wp.launch(self._ki.finish, dim=m.vertex_count, device=m.device,
                  inputs=[m.hand_capsule_start, m.hand_capsule_count, m.hand_smooth, m.hand_mu_static, m.hand_mu_kinetic,
                          m.mesh_id, float(m.mesh_thickness), float(m.mesh_max_dist), float(m.mesh_mu_static),
                          float(m.mesh_mu_kinetic), h, damp, s0, s1] + self._capsules(control) + [x_prev, q_in, acc, src],
                  outputs=[q_out, qd_out, contact])

    def _elements(self, k, inv_h2, compliance, q_in, lam_in, q_out, lam_out):
        m = self.model
        off, cnt = self._colours[k]
        wp.launch(self._kv.solve_elements, dim=cnt, device=m.device,
                  inputs=[off, m.elem_idx, m.elem_rest, compliance, m.inv_mass, inv_h2, q_in, lam_in],
                  outputs=[q_out, lam_out])

    def _jacobi(self, control, lo, hi, inv_h2, s, compliance, q_in, lam_in, delta, lam_out, clear,
                acc_in, src_in, lt_in, q_out, acc_out, src_out, lt_out, planes, cull=False):
        """One Jacobi iteration: all elements (atomic deltas), then apply + per-vertex constraints.

        ``cull``: this substep's capsules are in ``_capsule_now`` (:meth:`_capsules_now`)."""
        m = self.model
        if m.element_count:
            wp.launch(self._kv.solve_elements_jacobi, dim=m.element_count, device=m.device,
                      inputs=[m.elem_idx, m.elem_rest, compliance, self._elem_inv_mass, inv_h2, q_in, lam_in], outputs=[delta, lam_out])
        wp.launch(self._kv.solve_vertices_jacobi, dim=m.vertex_count, device=m.device,
                  inputs=[self._vertex_inv_count, int(clear)] + self._vertex_model(inv_h2, s)
                  + [int(cull), self._capsule_now] + self._vertex_control(control, lo, hi) + [q_in, delta, acc_in, src_in, lt_in]
                  + list(planes), outputs=[q_out, acc_out, src_out, lt_out])

    def _vertices(self, control, lo, hi, inv_h2, s, q_in, acc_in, src_in, lt_in, q_out, acc_out, src_out, lt_out, planes,
                  track_weight=None, cull=False):
        m = self.model
        wp.launch(self._kv.solve_vertices, dim=m.vertex_count, device=m.device,
                  inputs=self._vertex_model(inv_h2, s) + [int(cull), self._capsule_now] + self._vertex_control(control, lo, hi, track_weight)
                  + [q_in, acc_in, src_in, lt_in] + list(planes), outputs=[q_out, acc_out, src_out, lt_out])

    def _planes(self, control, lo, hi, s, q, plane, mode, cull=False):
        """Each vertex's contact plane for the substep at fraction ``s`` from the predicted positions ``q``
        (kernels/xpbd_planes.py); ``cull``: from ``_capsule_now`` (:meth:`_capsules_now`, untaped)."""
        m = self.model
        wp.launch(self._kp.contact_planes, dim=m.vertex_count, device=m.device,
                  inputs=[int(cull), m.inv_mass, m.vertex_scene, m.scene_hand_start, m.scene_hand_count, m.hand_capsule_start,
                          m.hand_capsule_count, m.hand_smooth, m.hand_thickness, self._capsule_now, lo, hi]
                  + self._capsules(control) + [s, q], outputs=[plane, mode])

    def _capsules_now(self, control, s):
        """The capsules at frame fraction ``s`` and their cull spheres into ``_capsule_now`` (untaped passes)."""
        m = self.model
        if m.hand_count:
            wp.launch(km.capsules_now, dim=m.hand_count, device=m.device,
                      inputs=[m.hand_capsule_start, m.hand_capsule_count, m.hand_smooth, m.hand_thickness, s] + self._capsules(control),
                      outputs=[self._capsule_now], record_tape=False)

    def _record(self, slot, q):
        m = self.model
        if self.record_residual and m.element_count:
            wp.launch(self._kv.stretch_residual, dim=m.element_count, device=m.device,
                      inputs=[m.elem_idx, m.elem_rest, slot, q], outputs=[self._residual], record_tape=False)

    # ------------------------------------------------------------------ stepping
    def step(self, state_in, state_out, control, dt):
        """Advance one frame of ``dt`` [s] from ``state_in`` to ``state_out`` (distinct States).

        Allocates nothing; capturable with wp.ScopedCapture. ``state_in`` is not modified.
        After the step ``state_out.contact`` [N] is 1 for vertices that touched a collider.
        Raises :class:`SolverError` if the frame produced a non-finite value (naming the
        frame, substep and constraint kind) when ``check_finite`` and not capturing.
        """
        dt = self._check_step(state_in, state_out, dt)
        m = self.model
        if self.record_residual:
            wp.launch(km.fill_float, dim=len(self._residual), inputs=[0.0], outputs=[self._residual], device=m.device,
                      record_tape=False)
        if m.requires_grad:
            step_tape(self, state_in, state_out, control, dt)
        else:
            self._step_fast(state_in, state_out, control, dt)
        self.frame += 1
        if self.check_finite and not m.device.is_capturing:
            self.check(state_in, state_out, control, dt)

    def _step_persistent(self, state_in, state_out, control, dt):
        """PERSISTENT: the whole frame in one launch, the frame's start included (kernels/xpbd_gather_shared.py)."""
        m, dev = self.model, self.model.device
        S, I = self.substeps, self.iterations
        h = dt / S
        N = m.vertex_count
        # the contact's capsules and hand tables in shared memory where they fit, else read from global memory
        contact = self._shared_contact()
        if not contact:
            self._frame_setup(control, self._compliance, self._lo, self._hi, elements=False)
        dataflow = self._dataflow_fits()  # tagged positions, no grid barrier (else it counts arrivals)
        if not dataflow:
            self._sync.zero_()  # (the timed-out flag is cleared by check() when it reports it)
        (blocks, bd), regs, tile, extra = self._gather_shared
        warm = self.warm_start  # (_persistent_fit admits it only where the dataflow form runs)
        lam, lam_track = self._lam, self._lam_track
        if warm:  # the input state's multipliers, read and updated in the output state's
            lam, lam_track = state_out.multipliers, state_out.track_multipliers
            if state_out is not state_in:
                wp.copy(lam, state_in.multipliers)
                wp.copy(lam_track, state_in.track_multipliers)
        kernel = kgs.shared_kernel(bd, tile, regs, contact, dataflow=self._halo_capacity if dataflow else 0,
                                   warm_start=warm)
        tagged = [self._tagged, self._block_version, state_in.q, state_in.qd, m.elem_scene, m.vertex_stiffness,
                  m.stiffness_scale, m.elem_log_alpha]
        wp.launch(kernel, dim=blocks * bd, block_dim=bd, device=dev,
                  inputs=[blocks * bd, blocks, PERSISTENT_LANES, self._gather_slots, S, I, h,
                          max(0.0, 1.0 - self.damping * h), m.gravity, m.pinned,
                          m.hand_mu_static, m.hand_mu_kinetic, float(m.mesh_mu_static), float(m.mesh_mu_kinetic),
                          m.element_count, N, m.elem_idx, m.elem_rest] + extra + [self._vertex_inv_count, self._elem_inv_mass]
                  + self._vertex_model(1.0 / (h * h), 1.0)[:-1] + [int(self.record_residual), m.hand_count,
                                                                    m.capsule_count, self.warm_start_gain,
                                                                    control.pin_target0, control.pin_target1]
                  + self._vertex_control(control, self._lo, self._hi),
                  outputs=[state_out.q, state_out.qd, state_out.contact, self._q_alt, self._acc, self._src, lam_track, lam,
                           self._residual, self._capsule_now2, self._sync, self._plane] + tagged)

    def _step_one_launch(self, state_in, state_out, control, dt):
        """SEQUENTIAL (one thread per scene) or BLOCK (one block per scene): the frame in one launch."""
        m, dev = self.model, self.model.device
        S, I = self.substeps, self.iterations
        h = dt / S
        wp.launch(kf.begin_frame, dim=m.vertex_count, device=dev, inputs=[state_in.q, state_in.qd],
                  outputs=[state_out.q, state_out.qd, state_out.contact])
        lam, lam_track = self._lam, self._lam_track
        if self.warm_start:  # the input state's multipliers, updated in place in the output state's
            lam, lam_track = state_out.multipliers, state_out.track_multipliers
            wp.copy(lam, state_in.multipliers)
            wp.copy(lam_track, state_in.track_multipliers)
        self._frame_setup(control, self._compliance, self._lo, self._hi)
        mm = self._vertex_model(1.0 / (h * h), 1.0)
        bd = self.block_dim
        if bd:
            kernel = kb.block_kernel(self.block_shared, self.block_registers, fast_math=dev.is_cuda,
                                     warm_start=self.warm_start)
            dim, extra = m.scene_count * bd, [bd]
            scratch = [self._capsule_now, self._plane, self._plane_mode, self._delta, self._warm_scale, self._warm_held]
            elements = [m.colour_start, m.scene_elem_idx, m.scene_elem_rest]
        else:
            kernel, dim, extra = ks.solve_scene_sequential, m.scene_count, []
            scratch = [self._capsule_now, self._qw, self._elem_k, self._plane, self._plane_mode, self._delta,
                       self._warm_scale, self._warm_held]
            elements = [m.seg_start, m.elem_idx, m.elem_rest]
        wp.launch(kernel, dim=dim, device=dev, block_dim=bd if bd else 256,
                  inputs=extra + [S, I, h, max(0.0, 1.0 - self.damping * h), m.gravity, m.pinned, m.hand_mu_static,
                                  m.hand_mu_kinetic, float(m.mesh_mu_static), float(m.mesh_mu_kinetic),
                                  m.colour_count, m.scene_count] + elements + [self._compliance, m.scene_vertex_start]
                  + mm[:-1] + [int(self.record_residual)] + ([] if bd else [int(self.warm_start)]) + [self.warm_start_gain]
                  + [control.pin_target0, control.pin_target1]
                  + self._vertex_control(control, self._lo, self._hi),
                  outputs=[state_out.q, state_out.qd, state_out.contact, self._x_prev, lam, self._acc, self._src,
                           lam_track, self._residual] + scratch)

    def _step_fast(self, state_in, state_out, control, dt, diagnose=None):
        """The forward paths; ``diagnose`` (the NaN search of :meth:`check`): the per-pass launches with a callback."""
        if not diagnose and self.persistent:
            return self._step_persistent(state_in, state_out, control, dt)
        if not diagnose and (self.sequential or self.block_dim):
            return self._step_one_launch(state_in, state_out, control, dt)
        m, dev = self.model, self.model.device
        S, I = self.substeps, self.iterations
        h = dt / S
        inv_h2 = 1.0 / (h * h)
        N = m.vertex_count
        q, qd = state_out.q, state_out.qd
        wp.launch(kf.begin_frame, dim=N, device=dev, inputs=[state_in.q, state_in.qd], outputs=[q, qd, state_out.contact])
        lam, lam_track = self._lam, self._lam_track
        warm = self.warm_start and not diagnose  # (the NaN search re-runs the frame with the multipliers restarted)
        if warm:  # the input state's multipliers, updated in place in the output state's
            lam, lam_track = state_out.multipliers, state_out.track_multipliers
            wp.copy(lam, state_in.multipliers)
            wp.copy(lam_track, state_in.track_multipliers)
        self._frame_setup(control, self._compliance, self._lo, self._hi)
        if warm:
            warm_frame_start(self, control, q, inv_h2, self._compliance, self._warm_scale, self._warm_scale)
        if diagnose:
            diagnose("setup", -1, -1, None)
        for s in range(S):
            s0, s1 = s / S, (s + 1) / S
            # warm: the prediction's reset of the tracking multipliers goes to scratch (_warm_held, written below)
            self._predict(control, h, s1, q, qd, self._x_prev, q, self._acc, self._src,
                          self._warm_held if warm else lam_track)
            if diagnose:
                diagnose("integration", s, -1, None)
            vtx = (q, self._acc, self._src, lam_track) * 2
            if m.element_count and not warm:
                wp.launch(km.fill_vec2, dim=len(lam), outputs=[lam], device=dev)
            if self.method == "jacobi" and s == 0:
                wp.launch(km.fill_vec3, dim=N, outputs=[self._delta], device=dev)
            self._capsules_now(control, s1)
            self._planes(control, self._lo, self._hi, s1, q, self._plane, self._plane_mode, cull=True)
            planes = (self._plane, self._plane_mode)
            if warm:
                warm_substep_start(self, control, h, s1, self._x_prev, lam, lam_track, self._warm_scale, planes,
                                   self._warm_move, q, self._acc, self._src, q, self._acc, self._src, self._warm_held,
                                   lo=self._lo, hi=self._hi, cull=True)
            for it in range(I):
                if self.method == "gauss_seidel":
                    for k in range(m.colour_count):
                        self._elements(k, inv_h2, self._compliance, q, lam, q, lam)
                        if diagnose:
                            diagnose("elements", s, it, k)
                    self._vertices(control, self._lo, self._hi, inv_h2, s1, *vtx, planes, cull=True)
                elif diagnose:  # unfused, to tell element from vertex failures
                    if m.element_count:
                        wp.launch(self._kv.solve_elements_jacobi, dim=m.element_count, device=dev,
                                  inputs=[m.elem_idx, m.elem_rest, self._compliance, self._elem_inv_mass, inv_h2, q, self._lam],
                                  outputs=[self._delta, self._lam])
                    wp.launch(self._kv.apply_delta, dim=N, device=dev, inputs=[self._vertex_inv_count,
                              q, self._delta], outputs=[q])
                    wp.launch(km.fill_vec3, dim=N, outputs=[self._delta], device=dev)
                    diagnose("elements", s, it, None)
                    self._vertices(control, self._lo, self._hi, inv_h2, s1, *vtx, planes, cull=True)
                else:
                    self._jacobi(control, self._lo, self._hi, inv_h2, s1, self._compliance, q, lam, self._delta,
                                 lam, True, *vtx[1:], planes, cull=True)
                if diagnose:
                    diagnose("vertices", s, it, None)
                self._record(s * I + it, q)
            self._finish(control, h, s0, s1, self._x_prev, q, self._acc, self._src, q, qd, state_out.contact)
            if diagnose:
                diagnose("friction", s, -1, None)

    # ------------------------------------------------------------------ statistics and checks
    @property
    def residual(self) -> np.ndarray:
        """max|C|/l0 of the stretch constraints after each iteration of the last step, [substeps, iterations]."""
        if not self.record_residual:
            raise SolverError("residual is recorded only with SolverXPBD(..., record_residual=True)")
        return self._residual.numpy().reshape(self.substeps, self.iterations).copy()

    def check(self, state_in, state_out, control, dt):
        """Raise :class:`SolverError` if ``state_out`` holds NaN/inf, naming frame, substep and kind.

        On failure the frame is re-run from ``state_in`` with a check after every pass to
        find the first constraint kind that produced a non-finite value.
        """
        m = self.model
        self._flag.zero_()
        for x in (state_out.q, state_out.qd):
            wp.launch(kf.flag_nonfinite_vec3, dim=m.vertex_count, inputs=[x], outputs=[self._flag], device=m.device,
                      record_tape=False)
        if self.persistent and int(self._sync.numpy()[1]):
            self._sync.zero_()  # reported once; the dataflow kernel does not clear it per frame
            raise SolverError(f"frame {self.frame - 1}: the persistent Jacobi kernel timed out waiting for another block (its "
                              f"blocks were not all resident at once; the frame is wrong): use schedule='jacobi' or 'coloured'")
        if int(self._flag.numpy()[0]) == 0:
            return
        raise SolverError(diagnose_nonfinite(self, state_in, state_out, control, dt))


def hand_distance(model, control, positions) -> np.ndarray:
    """Signed distance [m] of each vertex to its scene's hands (negative inside), shape [N].

    Uses the frame-end hand pose (capsule_a1/b1, radius1) and the same smooth union as the
    solver; vertices of scenes without a hand get +inf. ``positions``: vec3 [N] wp.array or
    numpy [N, 3] [m]. Mesh colliders are not included.
    """
    volumetric = hasattr(model, "skin_scene")  # decafsim.sim.volumetric.ModelVolumetric: distances of the skin
    N = model.skin_count if volumetric else model.vertex_count
    vertex_scene = model.skin_scene if volumetric else model.vertex_scene
    if isinstance(positions, wp.array):
        q = positions
    else:
        P = np.asarray(positions, np.float32)
        if P.shape != (N, 3):
            from ...errors import ShapeError

            raise ShapeError(f"positions must have shape [{N}, 3], got {P.shape}")
        q = wp.array(P, dtype=wp.vec3, device=model.device)
    phi = wp.zeros(N, dtype=float, device=model.device)
    if model.hand_count:
        wp.launch(km.eval_hand_distance, dim=N, device=model.device,
                  inputs=[vertex_scene, model.scene_hand_start, model.scene_hand_count, model.hand_capsule_start,
                          model.hand_capsule_count, model.hand_smooth, control.capsule_a0, control.capsule_b0,
                          control.capsule_a1, control.capsule_b1, control.capsule_radius0, control.capsule_radius1, 1.0, q],
                  outputs=[phi])
    out = phi.numpy().astype(np.float64)
    out[out >= 1.0e9] = np.inf
    return out
