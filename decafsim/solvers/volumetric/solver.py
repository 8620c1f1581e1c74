"""XPBD solver of the volumetric head (:class:`SolverVolumetric`): tets + contact on the embedded skin.

The model, its states and the tissue mesh live in :mod:`decafsim.sim.volumetric`; the kernels in
``kernels/xpbd_volumetric.py`` (launches), ``kernels/xpbd_tet_sequential.py`` (the CPU frame),
``kernels/xpbd_tet_persistent.py`` (the CUDA frame: PERSISTENT and BLOCK, its grid in :mod:`.persistent`),
``kernels/xpbd_tet.py`` (tet constraints) and ``kernels/xpbd_embedded.py`` (the embedded skin's contact and friction).
"""

import warnings

import numpy as np
import warp as wp

from ...errors import SolverError
from ...sim.volumetric import ModelVolumetric
from ..base import SolverBase
from ..schedule import Schedule, choose_volumetric, parse_schedule
from .persistent import (BLOCK_MAX_THREADS, BLOCK_THREADS, PERSISTENT_MAX_THREADS, PERSISTENT_SKIN_LANES, moving_tets,
                         persistent_fit, persistent_grid, persistent_work)


def _bytes(x):
    """Bytes held by the wp.arrays (and their gradients) in nested dicts / lists."""
    if isinstance(x, dict):
        return sum(_bytes(v) for v in x.values())
    if isinstance(x, list):
        return sum(_bytes(v) for v in x)
    if isinstance(x, wp.array):
        return x.capacity * (2 if x.requires_grad else 1)
    return 0


_MATERIALS = {"corotated": 0, "neohookean": 1}  # kernels/xpbd_tet.py MATERIAL_*

NEOHOOKEAN_STEP_LIMIT = 2.0
"""Largest stability number, max over tets t and their nodes k of mu_t V_t^(1/3) h^2 w_k (w_k: the inverse mass the
tet projects with, the split one for Jacobi), at which SolverVolumetric does not warn for material='neohookean'. The
stable Neo-Hookean pair's multipliers hold its rest prestress and the position update multiplies it by the change of
the gradients, an explicit term (docs/volumetric.md). Measured on the 864-tet block of benchmarks/probe_volumetric_rest.py
under gravity: Gauss-Seidel held still at its 0.08 mm sag at 1.15 and 1.80 and settled 0.75 mm off it at 4.6; Jacobi
held at 0.60 and settled 0.3-0.4 mm off at 2.4 and 3.8. A 20 x 20 x 10 mm block grew a rest perturbation at 5.2 and
held at 0.35."""


class SolverVolumetric(SolverBase):
    """XPBD for a :class:`ModelVolumetric`: stable Neo-Hookean tets + hand contact on the embedded skin.

    Per frame ``substeps`` substeps of h = dt / substeps; each predicts the nodes (kinematic
    ones go to their targets), resets the multipliers, runs ``iterations`` times [all tets
    (coloured Gauss-Seidel, or Jacobi with averaging as mass splitting), then the embedded skin contacts
    (Jacobi with averaging)], applies friction once, then one more contact pass (friction slides
    skin points along the finger, where it curves some back inside), and sets
    v = (x - x_prev) / h (times max(0, 1 - damping h)). References: Macklin, Mueller, Chentanez 2016 (XPBD); Macklin &
    Mueller 2021 (stable Neo-Hookean constraints); Mueller et al. 2007 (friction).

    Args:
        model: the finalized :class:`~decafsim.sim.volumetric.ModelVolumetric`.
        schedule: :class:`~decafsim.solvers.schedule.Schedule` or its name: AUTO (default) is SEQUENTIAL
            on the CPU (one thread per scene walks the tets in colour order; Gauss-Seidel); on CUDA
            PERSISTENT (JACOBI's passes in one launch per frame, kernels/xpbd_tet_persistent.py) where its
            grid holds one moving tet per thread (one default head on an H100), from
            VOLUMETRIC_BLOCK_MIN_SCENES heads on BLOCK (PERSISTENT's phases with one block per scene and block
            barriers; also for processes sharing a GPU), between them PERSISTENT looping over its items; JACOBI
            (launches: all tets at once, mass splitting) on request; COLOURED (one launch per colour) for a
            differentiable model. ``solver.schedule`` says which runs.
        persistent_threads: PERSISTENT's threads per block on CUDA (a multiple of 32 up to
            PERSISTENT_MAX_THREADS; default :func:`persistent_grid`'s choice); AUTO's fit counts with it. BLOCK's
            (up to BLOCK_MAX_THREADS, default BLOCK_THREADS). Ignored by the other schedules and on the CPU (one
            thread).
        persistent_lanes: PERSISTENT's threads per skin point in its contact and friction phases on CUDA (a power
            of two up to 32; default PERSISTENT_SKIN_LANES); 1 on the CPU.
        substeps, iterations, damping, check_finite: :class:`~decafsim.solvers.base.SolverBase`.
        material: "corotated" (default: C_D = ||F - R||, C_H = det F - 1, linear elasticity for
            small strain, unconditionally rest-stable) or "neohookean" (the stable Neo-Hookean
            pair of Macklin & Mueller 2021; its multipliers carry the rest prestress, which makes
            it stable only while roughly mu h^2 / (rho l^2) is small: soft tissue, coarse tets or
            small substeps; docs/volumetric.md gives the measured limit).
        tape_frames: differentiable models (``finalize(requires_grad=True)``) only: frames one
            wp.Tape may hold. Every pass of every substep of that many frames writes its own
            pre-allocated buffer (ping-pong, as :class:`decafsim.solvers.SolverXPBD`); frame k
            uses slot k % tape_frames, so a taped rollout must not exceed it. ``tape_bytes``:
            what these buffers and their gradients hold.

    Differentiable (requires_grad): ``tape.backward`` gives d(loss)/d ``model.tet_mu`` /
    ``tet_lambda`` (:meth:`ModelVolumetric.youngs_modulus_grad`), the capsules and radii, the
    pin targets and the initial state. Contact gradients hold away from contacts switching;
    friction's stick/slip switch is a kink (tests run with friction 0).

    Limitations: no mesh colliders; tracking targets of the Control are ignored (the skull
    holds the tissue); the hand is kinematic.
    """

    model_kind = ModelVolumetric

    def __init__(self, model, *, schedule=Schedule.AUTO, substeps=10, iterations=10, material="corotated", damping=0.0,
                 check_finite=True, tape_frames=1, persistent_threads=None, persistent_lanes=PERSISTENT_SKIN_LANES):
        if material not in _MATERIALS:
            raise SolverError(f"material must be one of {tuple(_MATERIALS)}, got {material!r}")
        largest = BLOCK_MAX_THREADS if parse_schedule(schedule) is Schedule.BLOCK else PERSISTENT_MAX_THREADS
        if persistent_threads is not None and not (isinstance(persistent_threads, int) and 32 <= persistent_threads
                                                   <= largest and persistent_threads % 32 == 0):
            raise SolverError(f"persistent_threads must be a multiple of 32 in [32, {largest}], got "
                              f"{persistent_threads!r}")
        if not (isinstance(persistent_lanes, int) and not isinstance(persistent_lanes, bool)
                and persistent_lanes in (1, 2, 4, 8, 16, 32)):
            raise SolverError(f"persistent_lanes must be a power of two in [1, 32], got {persistent_lanes!r}")
        self._persistent_threads = persistent_threads  # AUTO's persistent fit reads it
        super().__init__(model, schedule=schedule, substeps=substeps, iterations=iterations, damping=damping,
                         check_finite=check_finite, tape_frames=tape_frames)
        self.material = material
        self._material = _MATERIALS[material]
        # Jacobi tets are mass splitting (each tet sees w_k times the tets at node k; apply_delta divides by them)
        self._tet_inv_mass = model.split_inv_mass if self.method == "jacobi" else model.inv_mass
        self.sequential = self.schedule is Schedule.SEQUENTIAL
        dev, N, S = model.device, model.node_count, model.skin_count
        self._x_prev = wp.zeros(N, dtype=wp.vec3, device=dev)
        self._delta = wp.zeros(N, dtype=wp.vec3, device=dev)
        self._count = wp.zeros(N, dtype=float, device=dev)
        self._lam = wp.zeros(model.tet_count, dtype=wp.vec2, device=dev)
        self._acc = wp.zeros(S, dtype=float, device=dev)
        self._src = wp.zeros(S, dtype=wp.int32, device=dev)
        H = max(model.hand_count, 1)
        self._lo = wp.zeros(H, dtype=wp.vec3, device=dev)
        self._hi = wp.zeros(H, dtype=wp.vec3, device=dev)
        self._flag = wp.zeros(1, dtype=wp.int32, device=dev)
        self._colours = [(model.colour_offsets[k], model.colour_offsets[k + 1] - model.colour_offsets[k])
                         for k in range(model.colour_count)]
        # BLOCK is the persistent kernel with one block per scene
        self.persistent = self.schedule in (Schedule.PERSISTENT, Schedule.BLOCK)
        if self.sequential:
            self._alloc_sequential()
        if self.persistent:
            self._alloc_persistent(persistent_threads, persistent_lanes)
        # the launches' Gauss-Seidel skin contact: the skin points in colours that share no node
        self._skin_gs = self.method == "gauss_seidel" and not self.sequential and model.hand_count > 0
        if self._skin_gs:
            self._alloc_skin_colours()
        self._slots = []
        self.tape_bytes = 0
        if model.requires_grad:
            self._alloc_tape(int(tape_frames))
        self._checked_dt = None
        if material == "neohookean":
            # max over tets t and their nodes k of mu_t V_t^(1/3) w_k [1/s^2] with the inverse masses the tets project
            # with (Jacobi: split); times h^2: NEOHOOKEAN_STEP_LIMIT's number
            per_tet = model.tet_mu.numpy().astype(np.float64) * np.cbrt(model.rest_volume.numpy().astype(np.float64))
            w = self._tet_inv_mass.numpy().astype(np.float64)
            self._neohookean_rate = float((per_tet[:, None] * w[model.tets.numpy()]).max(initial=0.0))

    @property
    def method(self) -> str:
        """The iteration of the running schedule: "gauss_seidel" or "jacobi" (BLOCK runs the persistent kernel's
        Jacobi phases, one block per scene)."""
        return "jacobi" if self.schedule is Schedule.BLOCK else self.schedule.method

    def _choose_schedule(self, requested):
        return choose_volumetric(requested, device_is_cuda=self.model.device.is_cuda,
                                 requires_grad=self.model.requires_grad, persistent_fit=self._persistent_fit,
                                 scene_count=self.model.scene_count)

    def _persistent_fit(self):
        return persistent_fit(self.model, int(self.model.device.sm_count), self._persistent_threads)

    def _alloc_sequential(self):
        """The CPU frame kernel's tet order (the colour order without the tets of four static nodes) and scratch."""
        m, dev = self.model, self.model.device
        moving = (m.inv_mass.numpy()[m.tets_host] > 0.0).any(axis=1)
        order = np.flatnonzero(moving).astype(np.int32)  # segments are contiguous: the colour order is kept
        seg = np.concatenate([[0], np.cumsum(moving)])[m.seg_start.numpy()].astype(np.int32)
        self.moving_tet_count = D = len(order)
        self._order = wp.array(order, dtype=wp.int32, device=dev)
        self._seq_seg = wp.array(seg, dtype=wp.int32, device=dev)
        self._pk = [wp.zeros(D, dtype=dt, device=dev) for dt in (wp.vec4i, wp.vec4, wp.mat33, wp.vec4, wp.vec2, wp.quat)]
        self._pk.append(wp.zeros(1, dtype=wp.int32, device=dev))
        self._pk.append(wp.zeros(3 * max(m.capsule_count, 1), dtype=wp.vec4, device=dev))  # kernels.xpbd_contact.NOW_STRIDE
        from ...kernels.xpbd_tet_sequential import GROUP_FIELDS, LANES

        sizes = np.diff(seg)
        groups = max(int((sizes // LANES).sum()), 1)
        self._pk.append(wp.zeros(groups * GROUP_FIELDS * LANES, dtype=float, device=dev))
        self._pk.append(wp.zeros(groups * 4 * LANES, dtype=wp.int32, device=dev))
        self._lanes = 1  # corotated tets LANES at a time (SIMD groups); 0: one by one

    def _alloc_persistent(self, block_threads, lanes):
        """The persistent kernel's moving tets (a free node), each node's count of them, its scratch and its grid:
        on CUDA at most one block per SM of ``block_threads`` (default: enough that a block's threads take one moving
        tet each, a multiple of 32 in [64, PERSISTENT_MAX_THREADS]); on the CPU one thread. BLOCK: one block of
        ``block_threads`` (default BLOCK_THREADS) per scene, the moving tets grouped by scene (in their order within
        it, so each node sums its tets' corrections in the order of the whole-grid kernel); on the CPU one thread per
        scene."""
        m, dev = self.model, self.model.device
        moving = moving_tets(m)
        self.moving_tet_count = M = len(moving)
        self._block = self.schedule is Schedule.BLOCK
        starts = [0, M]
        if self._block:
            scene = m.tet_scene[moving]
            moving = moving[np.argsort(scene, kind="stable")]
            starts = np.searchsorted(np.sort(scene), np.arange(m.scene_count + 1))
        self._moving = wp.array(moving, dtype=wp.int32, device=dev)
        self._moving_start = wp.array(np.asarray(starts, np.int32), dtype=wp.int32, device=dev)
        at = np.bincount(m.tets_host[moving].ravel(), minlength=m.node_count).astype(np.float32)
        self._tets_at = wp.array(at, dtype=float, device=dev)
        self._plam = wp.zeros(max(M, 1), dtype=wp.vec2, device=dev)
        self._prot = wp.zeros(max(M, 1), dtype=wp.quat, device=dev)
        self._capsule_now = wp.zeros(3 * max(m.capsule_count, 1), dtype=wp.vec4, device=dev)  # xpbd_contact.NOW_STRIDE
        self._delta_tets = wp.zeros(m.node_count, dtype=wp.vec3, device=dev)  # the tet pass's sums (delta: the skin's)
        # grid barrier: arrivals and this launch's timed-out flag (zeroed per frame), the flag kept for check()
        self._sync = wp.zeros(3, dtype=wp.int32, device=dev)
        self._sync_frame = self._sync[0:2]
        self._profile_out = wp.zeros(1, dtype=wp.int64, device=dev)  # profile_frame's per-block cycles
        work = persistent_work(m)
        if self._block:
            self._persistent_grid = (m.scene_count, (block_threads or BLOCK_THREADS) if dev.is_cuda else 1)
        else:
            self._persistent_grid = persistent_grid(work, int(dev.sm_count), block_threads) if dev.is_cuda else (1, 1)
        self._persistent_lanes = lanes if dev.is_cuda else 1
        # a thread per moving tet: each tet's data stays in registers (the CPU's one thread loops over them)
        self._persistent_one_tet = (M <= self._persistent_grid[0] * self._persistent_grid[1] and dev.is_cuda
                                    and not self._block)

    def _alloc_skin_colours(self):
        """Skin points coloured so that no two of a colour share a node of nonzero weight (greedy, all scenes at
        once: replicas colour alike), their colour-major order, and per colour the nodes it writes."""
        from ...geometry.coloring import color_constraints, color_order

        m, dev = self.model, self.model.device
        nodes, w = m.skin_nodes.numpy(), m.skin_weights.numpy()
        lead = nodes[np.arange(len(nodes)), np.argmax(np.abs(w), axis=1)]
        idx = np.where(w != 0.0, nodes, lead[:, None])  # a zero weight's node moves with no point: no conflict
        order, offsets = color_order(color_constraints(idx, m.node_count))
        self._skin_order = wp.array(order.astype(np.int32), dtype=wp.int32, device=dev)
        self._skin_colours = [(int(offsets[k]), int(offsets[k + 1] - offsets[k])) for k in range(len(offsets) - 1)]
        self._skin_touched = []
        for off, cnt in self._skin_colours:
            t = np.zeros(m.node_count, np.int32)
            sel = order[off:off + cnt]
            t[idx[sel].ravel()] = 1
            self._skin_touched.append(wp.array(t, dtype=wp.int32, device=dev))

    def _skin_pass(self, contact, q, acc, src, buffers=None):
        """COLOURED's skin contact on ``q``, Gauss-Seidel by skin colour (kernels/xpbd_volumetric.py's
        ``contact_skin_colour``): in place, or on the tape out of place into ``buffers`` (``q_col``: the nodes
        after each colour; ``acc`` / ``src``). Returns the pass's (q, acc, src). JACOBI keeps the averaged Jacobi
        pass (``contact_skin``)."""
        from ...kernels import xpbd_misc as km
        from ...kernels import xpbd_volumetric as kv

        dev = self.model.device
        # every point is in one colour and reads only its own acc / src: all colours read the pass's input arrays
        acc_out, src_out = (acc, src) if buffers is None else (buffers["acc"], buffers["src"])
        for k, (off, cnt) in enumerate(self._skin_colours):
            q_out = q if buffers is None else buffers["q_col"][k]
            if buffers is not None:
                wp.launch(km.copy_untouched, dim=self.model.node_count, device=dev, inputs=[self._skin_touched[k], q],
                          outputs=[q_out])
            wp.launch(kv.contact_skin_colour, dim=cnt, device=dev, inputs=[off, self._skin_order] + contact
                      + [q, acc, src], outputs=[q_out, acc_out, src_out])
            q = q_out
        return q, acc_out, src_out

    def _begin_frame(self, state_in, state_out, caps):
        """The frame kernels' start: the input state copied to the output state, the hands' swept boxes."""
        from ...kernels import xpbd_frame as kf
        from ...kernels import xpbd_volumetric as kv

        m, dev = self.model, self.model.device
        wp.launch(kv.begin_nodes, dim=m.node_count, device=dev, inputs=[state_in.q, state_in.qd],
                  outputs=[state_out.q, state_out.qd])
        if m.hand_count:
            wp.launch(kf.hand_bounds, dim=m.hand_count, device=dev,
                      inputs=[m.hand_capsule_start, m.hand_capsule_count, m.hand_smooth, m.hand_thickness] + caps,
                      outputs=[self._lo, self._hi])

    def _step_sequential(self, state_in, state_out, control, dt):
        """The CPU frame kernel (kernels/xpbd_tet_sequential.py): one launch for all substeps of all scenes."""
        from ...kernels import xpbd_tet_sequential as ks

        m, dev = self.model, self.model.device
        h = dt / self.substeps
        caps = self._capsules(control)
        self._begin_frame(state_in, state_out, caps)
        wp.launch(ks.solve_volumetric_frame, dim=m.scene_count, device=dev,
                  inputs=[self._material, self.substeps, self.iterations, h, 1.0 / (h * h), max(0.0, 1.0 - self.damping * h), m.gravity,
                          m.scene_count, m.colour_count, self._seq_seg, self._order, m.tets, m.dm_inv, m.rest_volume,
                          m.tet_mu, m.tet_lambda, m.inv_mass, m.kinematic, m.scene_node_start, m.scene_skin_start,
                          m.skin_nodes, m.skin_weights] + self._hand_model() + [m.hand_mu_static, m.hand_mu_kinetic,
                          control.pin_target0, control.pin_target1, self._lo, self._hi] + caps,
                  outputs=[state_out.q, state_out.qd, state_out.contact, self._x_prev, self._acc, self._src, self._delta,
                           self._count] + self._pk + [self._lanes])

    def profile_frame(self, state_in, state_out, control, dt):
        """PERSISTENT only: step one frame with the kernel's phase timers (eager, not for capture) and return each
        block's cycles per phase, int64 [blocks, kernels.xpbd_tet_persistent.PROFILE_SLOTS] (zeros on the CPU)."""
        from ...kernels.xpbd_tet_persistent import PROFILE_SLOTS

        if not self.persistent:
            raise SolverError(f"profile_frame times the persistent kernel's phases; this solver runs {self.schedule.value!r}")
        blocks = self._persistent_grid[0]
        plain = self._profile_out
        self._profile_out = wp.zeros(blocks * PROFILE_SLOTS, dtype=wp.int64, device=self.model.device)
        try:
            self.step(state_in, state_out, control, dt)
            return self._profile_out.numpy().reshape(blocks, PROFILE_SLOTS)
        finally:
            self._profile_out = plain

    def _step_persistent(self, state_in, state_out, control, dt):
        """The persistent frame kernel (kernels/xpbd_tet_persistent.py): the JACOBI passes in one launch (BLOCK: a
        block per scene)."""
        from ...kernels import xpbd_misc as km
        from ...kernels import xpbd_tet_persistent as kp

        m, dev = self.model, self.model.device
        h = dt / self.substeps
        caps = self._capsules(control)
        self._begin_frame(state_in, state_out, caps)
        wp.launch(km.fill_float, dim=m.skin_count, device=dev, inputs=[0.0], outputs=[state_out.contact])
        self._sync_frame.zero_()  # arrivals and this launch's flag; sync[2] keeps any timeout until check()
        blocks, threads = self._persistent_grid
        profile = self._profile_out.shape[0] > 1
        kernel = kp.persistent_kernel(dev.is_cuda, profile, self._persistent_one_tet, self._block)
        # the threads that share a phase's items: the grid's, or (BLOCK) a block's
        sharing = threads if self._block else blocks * threads
        wp.launch(kernel, dim=blocks * threads, block_dim=threads, device=dev,
                  inputs=[self._material, self.substeps, self.iterations, h, 1.0 / (h * h),
                          max(0.0, 1.0 - self.damping * h), m.gravity, sharing, blocks, self._persistent_lanes,
                          self._sync, self._moving, self._moving_start, m.scene_node_start, m.scene_skin_start,
                          m.tets, m.dm_inv, m.rest_volume, m.tet_mu, m.tet_lambda, m.split_inv_mass, self._tets_at,
                          m.inv_mass, m.kinematic, m.skin_scene, m.skin_nodes, m.skin_weights,
                          m.hand_count, m.capsule_count, m.scene_hand_start, m.scene_hand_count, m.hand_capsule_start,
                          m.hand_capsule_count, m.hand_smooth, m.hand_thickness, m.hand_mu_static, m.hand_mu_kinetic,
                          control.pin_target0, control.pin_target1, self._lo, self._hi] + caps,
                  outputs=[state_out.q, state_out.qd, state_out.contact, self._x_prev, self._plam, self._prot,
                           self._delta_tets, self._delta, self._count, self._acc, self._src, self._capsule_now,
                           self._profile_out])

    def _alloc_tape(self, frames):
        """Buffers of the differentiable path: per frame slot, substep, iteration (and colour)."""
        m, dev = self.model, self.model.device
        N, S, T, H = m.node_count, m.skin_count, m.tet_count, max(m.hand_count, 1)
        z = lambda n, dt=wp.vec3, rg=True: wp.zeros(n, dtype=dt, device=dev, requires_grad=rg)  # noqa: E731
        touched = np.zeros((m.colour_count, N), np.int32)
        for k, (off, cnt) in enumerate(self._colours):
            touched[k, m.tets_host[off:off + cnt].ravel()] = 1
        self._touched = [wp.array(touched[k], dtype=wp.int32, device=dev) for k in range(m.colour_count)]
        self._lam_zero, self._acc_zero = z(T, wp.vec2), z(S, float)
        self._src_none = wp.array(np.full(S, -1, np.int32), dtype=wp.int32, device=dev)  # SOURCE_NONE
        gs, hands = self.method == "gauss_seidel", m.hand_count > 0
        # nodes / skin points of one Jacobi or contact pass: summed corrections and their counts
        jac = lambda n, rows: dict(delta=z(n), count=z(n, float, False), q=z(n), **rows)  # noqa: E731
        # a contact pass's skin arrays, and with Gauss-Seidel skin colours (COLOURED) its nodes after each colour
        skin_rows = lambda: dict(acc=z(S, float), src=z(S, wp.int32, False),  # noqa: E731
                                 q_col=[z(N) for _ in self._skin_colours] if self._skin_gs else [])
        for _ in range(frames):
            slot = dict(lo=z(H, rg=False), hi=z(H, rg=False), sub=[])
            for _ in range(self.substeps):
                sub = dict(x_prev=z(N), q0=z(N), q_end=z(N), qd_end=z(N), fric=jac(N, {}), it=[],
                           post=jac(N, skin_rows()) if hands else None)
                for _ in range(self.iterations):
                    sub["it"].append(dict(
                        lam=z(T, wp.vec2), q_col=[z(N) for _ in self._colours] if gs else [],
                        jacobi=None if gs else jac(N, {}),
                        contact=(skin_rows() if self._skin_gs else jac(N, skin_rows())) if hands else None))
                slot["sub"].append(sub)
            self._slots.append(slot)
        self.tape_bytes = _bytes(self._slots)

    def _hand_model(self):
        m = self.model
        return [m.scene_hand_start, m.scene_hand_count, m.hand_capsule_start, m.hand_capsule_count, m.hand_smooth,
                m.hand_thickness]

    def _capsules(self, c):
        return [c.capsule_a0, c.capsule_b0, c.capsule_a1, c.capsule_b1, c.capsule_radius0, c.capsule_radius1]

    def step(self, state_in, state_out, control, dt):
        """Advance one frame of ``dt`` [s] from ``state_in`` to ``state_out`` (distinct states).

        Allocates nothing (capturable with wp.ScopedCapture); ``state_in`` is not modified.
        With a differentiable model the launches are pure (fresh buffers per pass) and a
        ``wp.Tape`` around the steps reverses them.
        Raises :class:`SolverError` for dt <= 0, aliased states, or (``check_finite``) a
        non-finite node position after the frame.
        """
        dt = self._check_step(state_in, state_out, dt)
        if self.material == "neohookean" and dt != self._checked_dt:
            self._warn_neohookean_step(dt)
        if self.model.requires_grad:
            self._step_tape(state_in, state_out, control, dt)
        elif self.sequential:
            self._step_sequential(state_in, state_out, control, dt)
        elif self.persistent:
            self._step_persistent(state_in, state_out, control, dt)
        else:
            self._step_fast(state_in, state_out, control, dt)
        self.frame += 1
        if self.check_finite and not self.model.device.is_capturing:
            self.check(state_out)

    def _warn_neohookean_step(self, dt):
        """Warn (once per frame length) where the substep is past the stable Neo-Hookean pair's step limit."""
        self._checked_dt = dt
        h = dt / self.substeps
        number = self._neohookean_rate * h * h
        if number > NEOHOOKEAN_STEP_LIMIT:
            need = int(np.ceil(dt * np.sqrt(self._neohookean_rate / NEOHOOKEAN_STEP_LIMIT)))
            mass = "m_node (split)" if self.method == "jacobi" else "m_node"
            warnings.warn(f"SolverVolumetric: material='neohookean' at a {1e3 * h:.2f} ms substep: its stability number "
                          f"max mu V^(1/3) h^2 / {mass} is {number:.2f} > {NEOHOOKEAN_STEP_LIMIT} (the lightest nodes "
                          f"may jitter or settle off rest, docs/volumetric.md); use substeps >= {need} for dt = {dt} s, "
                          f"or material='corotated'", stacklevel=3)

    def _step_fast(self, state_in, state_out, control, dt):
        from ...kernels import xpbd_frame as kf
        from ...kernels import xpbd_misc as km
        from ...kernels import xpbd_volumetric as kv

        m, dev = self.model, self.model.device
        S, I = self.substeps, self.iterations
        h = dt / S
        inv_h2 = 1.0 / (h * h)
        q, qd = state_out.q, state_out.qd
        N, SK, T = m.node_count, m.skin_count, m.tet_count
        wp.launch(kv.begin_nodes, dim=N, device=dev, inputs=[state_in.q, state_in.qd], outputs=[q, qd])
        wp.launch(km.fill_float, dim=SK, device=dev, inputs=[0.0], outputs=[state_out.contact])
        caps = self._capsules(control)
        if m.hand_count:
            wp.launch(kf.hand_bounds, dim=m.hand_count, device=dev,
                      inputs=[m.hand_capsule_start, m.hand_capsule_count, m.hand_smooth, m.hand_thickness] + caps,
                      outputs=[self._lo, self._hi])
        damp = max(0.0, 1.0 - self.damping * h)
        for sub in range(S):
            s0, s1 = sub / S, (sub + 1) / S
            wp.launch(kv.predict_nodes, dim=N, device=dev,
                      inputs=[m.inv_mass, m.kinematic, m.gravity, h, s1, control.pin_target0, control.pin_target1, q, qd],
                      outputs=[self._x_prev, q])
            wp.launch(kv.clear_skin, dim=SK, device=dev, outputs=[self._acc, self._src])
            wp.launch(kv.clear_tets, dim=T, device=dev, outputs=[self._lam])
            tet_model = [m.tets, m.dm_inv, m.rest_volume, m.tet_mu, m.tet_lambda, self._tet_inv_mass, inv_h2]
            contact = [m.skin_scene, m.skin_nodes, m.skin_weights, m.inv_mass] + self._hand_model() + [self._lo, self._hi] + caps + [s1]
            for _ in range(I):
                if self.method == "gauss_seidel":
                    for off, cnt in self._colours:
                        wp.launch(kv.solve_tets_colour, dim=cnt, device=dev, inputs=[off, self._material] + tet_model
                                  + [q, self._lam], outputs=[q, self._lam])
                else:
                    wp.launch(kv.solve_tets_jacobi, dim=T, device=dev, inputs=[self._material] + tet_model + [q, self._lam],
                              outputs=[self._lam, self._delta, self._count])
                    wp.launch(kv.apply_delta, dim=N, device=dev, inputs=[1, q, self._delta, self._count], outputs=[q])
                if self._skin_gs:
                    self._skin_pass(contact, q, self._acc, self._src)
                elif m.hand_count:
                    wp.launch(kv.contact_skin, dim=SK, device=dev, inputs=contact + [q, self._acc, self._src],
                              outputs=[self._delta, self._count, self._acc, self._src])
                    wp.launch(kv.apply_delta, dim=N, device=dev, inputs=[1, q, self._delta, self._count], outputs=[q])
            if m.hand_count:
                wp.launch(kv.friction_skin, dim=SK, device=dev,
                          inputs=[m.skin_nodes, m.skin_weights, m.inv_mass, m.hand_capsule_start, m.hand_capsule_count,
                                  m.hand_smooth, m.hand_mu_static, m.hand_mu_kinetic] + caps + [s0, s1],
                          outputs=[self._x_prev, q, self._acc, self._src, self._delta, self._count, state_out.contact])
                # friction moves skin points along the finger, where it curves some back inside: one more
                # contact pass after it (applied by finish_nodes) leaves the skin outside the hand
                wp.launch(kv.apply_delta, dim=N, device=dev, inputs=[1, q, self._delta, self._count], outputs=[q])
                if self._skin_gs:
                    self._skin_pass(contact, q, self._acc, self._src)
                else:
                    wp.launch(kv.contact_skin, dim=SK, device=dev, inputs=contact + [q, self._acc, self._src],
                              outputs=[self._delta, self._count, self._acc, self._src])
            wp.launch(kv.finish_nodes, dim=N, device=dev, inputs=[h, damp, 1, self._x_prev, q, self._delta, self._count],
                      outputs=[q, qd])

    def _step_tape(self, state_in, state_out, control, dt):
        """The fast path's passes out of place: every launch writes a buffer of this frame's slot."""
        from ...kernels import xpbd_frame as kf
        from ...kernels import xpbd_misc as km
        from ...kernels import xpbd_volumetric as kv

        m, dev = self.model, self.model.device
        S, I = self.substeps, self.iterations
        h = dt / S
        inv_h2 = 1.0 / (h * h)
        N, SK, T = m.node_count, m.skin_count, m.tet_count
        slot = self._slots[self.frame % len(self._slots)]
        lo, hi = slot["lo"], slot["hi"]
        caps = self._capsules(control)
        # not differentiated: contact flags, the hand's bounding boxes (C > 0 outside them), zeroing
        wp.launch(km.fill_float, dim=SK, device=dev, inputs=[0.0], outputs=[state_out.contact], record_tape=False)
        if m.hand_count:
            wp.launch(kf.hand_bounds, dim=m.hand_count, device=dev, record_tape=False,
                      inputs=[m.hand_capsule_start, m.hand_capsule_count, m.hand_smooth, m.hand_thickness] + caps,
                      outputs=[lo, hi])

        def zero(p):
            wp.launch(km.fill_vec3, dim=N, device=dev, outputs=[p["delta"]], record_tape=False)
            wp.launch(km.fill_float, dim=N, device=dev, inputs=[0.0], outputs=[p["count"]], record_tape=False)

        damp = max(0.0, 1.0 - self.damping * h)
        tet_model = [m.tets, m.dm_inv, m.rest_volume, m.tet_mu, m.tet_lambda, self._tet_inv_mass, inv_h2]
        q, qd = state_in.q, state_in.qd
        for sub in range(S):
            s0, s1 = sub / S, (sub + 1) / S
            b = slot["sub"][sub]
            wp.launch(kv.predict_nodes, dim=N, device=dev,
                      inputs=[m.inv_mass, m.kinematic, m.gravity, h, s1, control.pin_target0, control.pin_target1, q, qd],
                      outputs=[b["x_prev"], b["q0"]])
            q, lam, acc, src = b["q0"], self._lam_zero, self._acc_zero, self._src_none
            contact = [m.skin_scene, m.skin_nodes, m.skin_weights, m.inv_mass] + self._hand_model() + [lo, hi] + caps + [s1]
            for it in range(I):
                r = b["it"][it]
                if self.method == "gauss_seidel":
                    for k, (off, cnt) in enumerate(self._colours):
                        q_next = r["q_col"][k]
                        wp.launch(km.copy_untouched, dim=N, device=dev, inputs=[self._touched[k], q], outputs=[q_next])
                        wp.launch(kv.solve_tets_colour, dim=cnt, device=dev, inputs=[off, self._material] + tet_model + [q, lam],
                                  outputs=[q_next, r["lam"]])
                        q = q_next
                else:
                    p = r["jacobi"]
                    zero(p)
                    wp.launch(kv.solve_tets_jacobi, dim=T, device=dev, inputs=[self._material] + tet_model + [q, lam],
                              outputs=[r["lam"], p["delta"], p["count"]])
                    wp.launch(kv.apply_delta, dim=N, device=dev, inputs=[0, q, p["delta"], p["count"]], outputs=[p["q"]])
                    q = p["q"]
                lam = r["lam"]
                if self._skin_gs:
                    q, acc, src = self._skin_pass(contact, q, acc, src, buffers=r["contact"])
                elif m.hand_count:
                    p = r["contact"]
                    zero(p)
                    wp.launch(kv.contact_skin, dim=SK, device=dev, inputs=contact + [q, acc, src],
                              outputs=[p["delta"], p["count"], p["acc"], p["src"]])
                    wp.launch(kv.apply_delta, dim=N, device=dev, inputs=[0, q, p["delta"], p["count"]], outputs=[p["q"]])
                    q, acc, src = p["q"], p["acc"], p["src"]
            last = sub == S - 1
            q_end, qd_end = (state_out.q, state_out.qd) if last else (b["q_end"], b["qd_end"])
            f = b["fric"]
            zero(f)
            if m.hand_count:
                wp.launch(kv.friction_skin, dim=SK, device=dev,
                          inputs=[m.skin_nodes, m.skin_weights, m.inv_mass, m.hand_capsule_start, m.hand_capsule_count,
                                  m.hand_smooth, m.hand_mu_static, m.hand_mu_kinetic] + caps + [s0, s1],
                          outputs=[b["x_prev"], q, acc, src, f["delta"], f["count"], state_out.contact])
                # the contact pass after friction (as the fast path)
                wp.launch(kv.apply_delta, dim=N, device=dev, inputs=[0, q, f["delta"], f["count"]], outputs=[f["q"]])
                q, f = f["q"], b["post"]
                zero(f)
                if self._skin_gs:  # in colours into f's node buffers; f's delta / count stay zero for finish_nodes
                    q, acc, src = self._skin_pass(contact, q, acc, src, buffers=f)
                else:
                    wp.launch(kv.contact_skin, dim=SK, device=dev, inputs=contact + [q, acc, src],
                              outputs=[f["delta"], f["count"], f["acc"], f["src"]])
            wp.launch(kv.finish_nodes, dim=N, device=dev, inputs=[h, damp, 0, b["x_prev"], q, f["delta"], f["count"]],
                      outputs=[q_end, qd_end])
            q, qd = q_end, qd_end

    def check(self, state):
        """Raise :class:`SolverError` if any node position of ``state`` is NaN/inf (naming the first node), or if a
        PERSISTENT frame since the last check had a grid barrier time out (its blocks not all resident). Steps with
        ``check_finite`` call it after every eager frame; replays of a captured graph need an explicit call."""
        from ...kernels import xpbd_frame as kf

        if self.persistent and int(self._sync.numpy()[2]):
            self._sync.zero_()  # reported once
            raise SolverError("the persistent kernel's grid barrier timed out (its blocks were not all resident: "
                              "another kernel held the GPU's SMs); run schedule='jacobi'")
        self._flag.zero_()
        wp.launch(kf.flag_nonfinite_vec3, dim=self.model.node_count, device=self.model.device, inputs=[state.q],
                  outputs=[self._flag], record_tape=False)
        if int(self._flag.numpy()[0]):
            q = state.q.numpy()
            v = int(np.flatnonzero(~np.isfinite(q).all(axis=1))[0])
            raise SolverError(f"non-finite node position after frame {self.frame - 1} (node {v}, scene "
                              f"{v // self.model.scene_node_count}); check the hand capsules, pin targets and material "
                              "(E, nu) for NaN/inf, or reduce dt")
