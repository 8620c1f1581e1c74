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
every substep. Paths (same wp.func projections, same physics):

* CPU, Gauss-Seidel, not differentiable: one thread per scene walks every constraint in
  colour order (kernels/xpbd_sequential.py): one launch per frame.
* CUDA, or differentiable: one launch per colour (graph-coloured Gauss-Seidel), or Jacobi
  (one launch for all elements with split masses, then averaging). With ``model.requires_grad`` every pass
  writes a fresh pre-allocated buffer (ping-pong), so a wp.Tape sees pure kernels.

Limitations: the hand is kinematic (no reaction on it); the mesh collider is static; no
velocity clamp; tracking targets are constant over a frame.
"""

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import warp as wp

from .errors import SolverError
from .scene import COLOUR_LANES
from .shared_layout import block_halo, element_layout, incidence_layout
from .kernels import xpbd_block as kb
from .kernels import xpbd_integrate as ki
from .kernels import xpbd_frame as kf
from .kernels import xpbd_misc as km
from .kernels import xpbd_planes as kp
from .kernels import xpbd_gather as kg
from .kernels import xpbd_gather_shared as kgs
from .kernels import xpbd_sequential as ks
from .kernels import xpbd_solve as kv

__all__ = ["SolverXPBD", "hand_distance"]

_METHODS = ("gauss_seidel", "jacobi")

CUDA_BLOCK_DIM = COLOUR_LANES
"""Threads per scene (256) of the one-block-per-scene Gauss-Seidel kernel that CUDA uses by default
(``block_dim=None``) for models of at least :data:`CUDA_BLOCK_MIN_SCENES` scenes: the lanes the
model's colours are balanced for (``decafsim.scene.COLOUR_LANES``), so the two cannot drift apart. Checked on an
H200 (benchmarks/gpu/check_solver.py): equal to the CPU sequential kernel within 3.7e-9 m and
deterministic; 1024 threads do not launch there (the kernel's registers)."""

CUDA_BLOCK_MIN_SCENES = 64
"""Fewer scenes than this use one launch per colour on CUDA: one block cannot hide the latency of
one head (H200, 5k-vertex head, 10 x 10: 32.9 ms per frame vs 22.0 for the colour launches) while
from 64 scenes on the block kernel is as fast or faster (64: 37.9 vs 39.1 ms; 256: 55.9 vs 93.4)."""

CUDA_SHARED_BLOCK_REGISTERS = 80
"""Register cap of the default CUDA block kernel (positions in shared memory) when a model has more
than two scenes per SM: 3 blocks of 256 threads then fit an SM (registers and 3 x 60 KB of shared
memory for a 5k head) instead of 2. H100, 1,024 heads, 10 x 10, full: 91.5 ms per frame capped vs
100.3 uncapped (benchmarks/README.md); with fewer scenes the cap would only add spills."""

CUDA_SHARED_BLOCK_REGISTERS_TWO = 128
"""The block kernel's cap for one to two scenes per SM: 2 blocks of 256 threads per SM. Uncapped, the kernel
takes 153 registers since the contact planes (thirteenth session), one block per SM, so 256 heads ran in
two waves: 31.3 ms per frame on an H100 against 20.2 in the seventh session (benchmarks/README.md)."""


def block_register_cap(scene_count: int, sm_count: int):
    """The default block kernel's register cap for ``scene_count`` scenes on ``sm_count`` SMs: None up to one
    scene per SM, :data:`CUDA_SHARED_BLOCK_REGISTERS_TWO` up to two, :data:`CUDA_SHARED_BLOCK_REGISTERS` above."""
    if scene_count > 2 * sm_count:
        return CUDA_SHARED_BLOCK_REGISTERS
    if scene_count > sm_count:
        return CUDA_SHARED_BLOCK_REGISTERS_TWO
    return None


def block_launch_registers(block_dim: int, registers):
    """The block kernel's register cap for blocks of ``block_dim`` threads: ``registers`` (None: uncapped), lowered
    to :func:`register_cap` of ``block_dim`` where a block would not launch otherwise (the uncapped kernel takes
    ~140-150 registers, too many for 512 threads per SM). An explicit cap above that raises :class:`SolverError`."""
    cap = register_cap(block_dim)
    if cap >= 255 or (registers is not None and registers <= cap):
        return registers
    if registers is not None:
        raise SolverError(f"block_registers {registers} with block_dim {block_dim}: a block launches with at most "
                          f"{cap} registers per thread")
    return cap


def vertex_incidences(elem_idx: np.ndarray, vertex_count: int):
    """The elements at each vertex, for the vertex-gathered Jacobi kernel (kernels/xpbd_gather.py).

    ``elem_idx`` [M, 4] int (-1: no hinge). Returns (start [N + 1], code [incidences]) with vertex
    i's incidences at code[start[i]:start[i + 1]], each element index * 4 + the vertex's slot in the
    element (0..3), in element order (the order in which the Jacobi atomics add them on CPU).
    """
    e = np.asarray(elem_idx, np.int64).reshape(-1, 4)
    c, r = np.nonzero(e >= 0)  # row-major: element order, then slot
    v = e[c, r]
    order = np.argsort(v, kind="stable")
    start = np.zeros(int(vertex_count) + 1, np.int64)
    np.add.at(start, v + 1, 1)
    return np.cumsum(start).astype(np.int32), (c * 4 + r)[order].astype(np.int32)


def register_cap(threads_per_sm: int) -> int:
    """Most registers per thread at which ``threads_per_sm`` threads fit one H100 / H200 SM.

    An SM's 65,536 registers sit in 4 sub-partitions of 16,384, each holding whole warps, and a warp
    takes its registers in units of 256 (8 per thread): a warp of R registers takes
    ceil(32 R / 256) * 256 of them, and ceil(warps / 4) warps share a sub-partition. This is what the
    driver enforces (measured on an H100: a 104-register cap launches at most 512 threads per block,
    96 at most 640, 64 at most 1,024); 65,536 / threads alone overestimates it.
    """
    per_partition = -(-(-(-int(threads_per_sm) // 32)) // 4)
    return 16384 // per_partition // 256 * 256 // 32


def gather_grid(lanes, *, sm_count: int, vertices: int, threads=None):
    """(blocks, threads per block, register cap or None) of the vertex-gathered kernel on CUDA.

    ``lanes`` threads per vertex (a power of two <= 32). ``threads`` None: one block per SM, as
    small as gives every vertex its group (a multiple of 32, <= 1024), so every SM does the same
    work; else that many threads per block and as many blocks as give every vertex its group, up
    to 8 per SM. All blocks must be resident at once for the grid barrier: the kernel is capped at
    :func:`register_cap` of the threads an SM holds (at least 64; fewer blocks then, and groups
    stride over the vertices). The cap is None where it would be >= 255.
    """
    if lanes not in (1, 2, 4, 8, 16, 32):
        raise SolverError(f"persistent_lanes must be a power of two in [1, 32], got {lanes!r}")
    work = int(vertices) * lanes
    if threads is None:
        per_sm = -(-work // int(sm_count))
        threads = min(1024, max(32, -(-per_sm // 32) * 32))
    if not 32 <= int(threads) <= 1024 or int(threads) % 32:
        raise SolverError(f"persistent: threads per block must be a multiple of 32 in [32, 1024] (whole warps: the "
                          f"register cap counts them), got {threads!r}")
    threads = int(threads)
    need = -(-work // threads)
    per_sm = max(1, -(-need // int(sm_count)))
    while per_sm > 1 and (per_sm > 8 or per_sm * threads > 2048 or register_cap(per_sm * threads) < 64):
        per_sm -= 1
    cap = register_cap(per_sm * threads)
    return min(need, per_sm * int(sm_count)), threads, None if cap >= 255 else cap


def incidence_blocks(inc_start, lanes: int, *, sm_count: int, threads=None):
    """Blocks of the shared-memory persistent kernel (kernels/xpbd_gather_shared.py) on CUDA, or None.

    ``inc_start`` [N + 1]: the vertices' incidence ranges (:func:`vertex_incidences`). Each block
    takes consecutive vertices while their incidences fit its threads (one each) and their groups
    of ``lanes`` threads fit too. ``threads`` None: the smallest multiple of 32 (>= 64) whose blocks
    number at most ``sm_count`` (one per SM: they must all be resident for the grid barrier).
    Returns (threads per block, block_vertex [blocks + 1] int32: block b owns vertices
    block_vertex[b]:block_vertex[b + 1]), or None where no block size <= 1,024 gives that few
    blocks (or one vertex alone has more incidences than the block has threads).
    """
    start = np.asarray(inc_start, np.int64)
    counts = np.diff(start)
    sizes = [int(threads)] if threads else range(max(64, -(-int(counts.max(initial=1)) // 32) * 32), 1025, 32)
    for T in sizes:
        if counts.max(initial=0) > T or T % lanes:
            continue
        cuts, v0, n = [0], 0, len(counts)
        while v0 < n:  # the longest run of vertices from v0 whose incidences and lanes fit T threads
            v1 = int(np.searchsorted(start, start[v0] + T, side="right")) - 1
            v1 = max(v0 + 1, min(v1, v0 + T // lanes, n))
            cuts.append(v1)
            v0 = v1
            if len(cuts) - 1 > sm_count:
                break
        if len(cuts) - 1 <= sm_count:
            return T, np.asarray(cuts, np.int32)
    return None


def persistent_layout(elem_idx, inc_start, inc_code, points, scene_vertex_start, lanes: int, *, sm_count: int,
                      threads):
    """The block layout of the CUDA shared-memory persistent kernel (kernels/xpbd_gather_shared.py), or None.

    :func:`decafsim.shared_layout.element_layout` (one thread per element of compact vertex patches)
    where it fits one block per SM, else :func:`decafsim.shared_layout.incidence_layout` (one thread per
    incidence of consecutive vertices, :func:`incidence_blocks`); None: neither fits and the
    vertex-gathered kernel runs (kernels/xpbd_gather.py: groups of ``lanes`` threads stride over the
    vertices, the state in global memory, on the :func:`gather_grid`). All give the same sums in the
    same order. ``threads``: the user's ``persistent=N``, or None (any size).
    """
    layout = element_layout(elem_idx, inc_start, inc_code, points, scene_vertex_start, lanes, sm_count=sm_count,
                            threads=threads)
    if layout is None:
        blocks = incidence_blocks(inc_start, lanes, sm_count=sm_count, threads=threads)
        layout = None if blocks is None else incidence_layout(inc_start, inc_code, *blocks)
    return layout


class SolverXPBD:
    """XPBD solver for a :class:`decafsim.scene.Model`.

    Args:
        model: the finalized scene.
        substeps: substeps per frame (>= 1). iterations: passes per substep (>= 1).
        method: "gauss_seidel" (graph-coloured, default) or "jacobi".
        damping: velocity damping [1/s]: v *= max(0, 1 - damping h) each substep.
        record_residual: keep max|C|/l0 of the stretch constraints after every iteration
            (see :attr:`residual`).
        jacobi_averaging: Jacobi as mass splitting (True, stable): each element projects with
            its vertices' inverse masses times their element counts and each vertex's summed
            correction is divided by its count, which reaches the same XPBD equilibrium as
            Gauss-Seidel (compliance exact); False is plain atomic-add Jacobi (for comparison).
        check_finite: after each step read one flag and raise :class:`SolverError` on NaN/inf
            (skipped while capturing; call :meth:`check` after a replay).
        tape_frames: differentiable models only: steps one wp.Tape may hold. Buffers for that
            many frames are allocated up front and reused round-robin (frame k uses slot
            k % tape_frames), so a taped rollout must not exceed it.
        cpu_sequential: on CPU (not differentiable, Gauss-Seidel) solve with one thread per
            scene in one launch per frame; False uses the per-colour launches of the GPU path
            (same order, same result; for verification).
        block_dim: CUDA, Gauss-Seidel, not differentiable: threads of the one block per scene
            that runs a whole frame in one launch (kernels/xpbd_block.py, the same order and
            result as the CPU sequential kernel), e.g. 256; 0 the per-colour launches; None
            (default) is :data:`CUDA_BLOCK_DIM` for models of at least :data:`CUDA_BLOCK_MIN_SCENES`
            scenes, else 0. On CPU only 0 and 1 are valid (1: tests). Built with CUDA's fast math
            (approximate division, square root and exponential, denormals flushed: 1.9e-9 m from the CPU
            on the press check; 1,024 heads 4-6 % faster on an H100 / H200, benchmarks/README.md).
        block_registers: with the block kernel, at most this many registers per thread (CUDA
            ``__maxnreg__``, 32 to 255; None: the compiler's ~140, or the most at which one block of
            ``block_dim`` threads launches, :func:`block_launch_registers`: 128 at 512). Fewer registers fit more
            scenes per SM (at 256 threads: 2 uncapped, 4 at 64) at the cost of spills; the same
            result. On an H200 64 registers made 1,024 heads 13-19 % slower (benchmarks/README.md).
        block_shared: with the block kernel, keep each scene's positions and inverse masses in the
            block's shared memory for the whole frame (16 B per vertex, up to the device's shared
            memory per block: ~14,000 vertices on an H100); "xyz": positions only (12 B per vertex);
            the same result bitwise. None (default): "xyz" on CUDA whenever the largest scene fits,
            capped by :func:`block_register_cap` above one scene per SM (unless
            ``block_registers`` is given); True or "xyz": always (an error if it does not fit).
            After construction ``block_shared`` is the tile's vertex capacity (0: global memory),
            ``block_shared_masses`` whether it holds the inverse masses, ``block_registers`` the cap.
        persistent: Jacobi, not differentiable: one launch per frame instead of ~2 per iteration.
            On CUDA, where the mesh fits one block per SM (:func:`persistent_layout`; the default head in
            128 blocks of 192 threads on 132 SMs), each block evaluates one element of a compact vertex
            patch per thread, sums each vertex's corrections in shared memory and waits only for its
            neighbours' version-tagged positions, no grid barrier (kernels/xpbd_gather_shared.py,
            kernels/tagged_positions.py); else, with one software grid barrier per iteration, groups of
            ``persistent_lanes`` threads gather each vertex's corrections (kernels/xpbd_gather.py, the
            :func:`gather_grid`). True: the block size is chosen, N: N threads per block (a multiple of
            32). No atomics: deterministic on CUDA too. On CPU the Jacobi launches run instead: the
            gather kernel there (one thread and one lane; bitwise the launches, tested) took 292 ms per
            frame for the default head, the launches 78. Off by default (benchmarks/README.md: one head
            on an H100 0.28 ms per frame, 3,600 frames/s, with hand and tracking vs Newton's 1.58). The
            CUDA kernel is built with fast math (approximate division, square root and exponential: 3.7e-9 m
            from the CPU on the press check, 3.0e-8 m on a head-sized sheet, deterministic; IEEE: 0.34 ms)
            and starts the frame itself (input state, compliances, hand boxes: one launch per frame).
        persistent_lanes: threads per vertex for the contact, friction and sums of the persistent
            kernel, a power of two <= 32 (default 4: with the contact planes the fastest measured on an H100
            for the default head, 0.45 ms per frame against 0.48 for 8 lanes; 2 lanes 0.46).
    """

    def __new__(cls, model, **kwargs):
        # a volumetric model (SceneBuilder.add_head(volumetric=True)) gets its own solver
        from .volumetric import ModelVolumetric, SolverVolumetric

        if isinstance(model, ModelVolumetric):
            allowed = {"substeps", "iterations", "method", "damping", "check_finite", "cpu_sequential", "material",
                       "tape_frames"}
            return SolverVolumetric(model, **{k: v for k, v in kwargs.items() if k in allowed})
        return super().__new__(cls)

    def __init__(self, model, *, substeps=10, iterations=10, method="gauss_seidel", damping=0.0,
                 record_residual=False, jacobi_averaging=True, check_finite=True, tape_frames=1,
                 cpu_sequential=True, block_dim=None, persistent=False, block_registers=None,
                 block_shared=None, persistent_lanes=None):
        if method not in _METHODS:
            raise SolverError(f"method must be one of {_METHODS}, got {method!r}")
        if int(substeps) < 1 or int(iterations) < 1:
            raise SolverError(f"substeps and iterations must be >= 1, got {substeps}, {iterations}")
        if not damping >= 0.0:
            raise SolverError(f"damping must be >= 0 [1/s], got {damping}")
        self.model = model
        self.substeps = int(substeps)
        self.iterations = int(iterations)
        self.method = method
        self.damping = float(damping)
        self.record_residual = bool(record_residual)
        self.jacobi_averaging = bool(jacobi_averaging)
        # the pass kernels: with adjoints for a taped model (only this method's passes, mesh colliders only if the
        # model has some: kernels.xpbd_solve.taped), else their forward-only copies (kernels.forward_only)
        if model.requires_grad:
            meshes = model.mesh is not None
            self._kv, self._ki, self._kp = kv.taped(method, meshes), ki.taped(meshes), kp.TAPED
        else:
            self._kv, self._ki, self._kp = kv.FORWARD, ki.FORWARD, kp.FORWARD
        self.check_finite = bool(check_finite)
        self.frame = 0
        fast_gs = not model.requires_grad and method == "gauss_seidel"
        self.sequential = cpu_sequential and model.device.is_cpu and fast_gs and not block_dim
        if block_dim is None:
            block_dim = CUDA_BLOCK_DIM if model.device.is_cuda and model.scene_count >= CUDA_BLOCK_MIN_SCENES else 0
        if model.device.is_cpu and block_dim not in (0, 1):
            raise SolverError(f"block_dim must be 0 or 1 on CPU (one thread per block), got {block_dim}")
        self.block_dim = int(block_dim) if fast_gs else 0
        if block_registers is not None and not (self.block_dim and 32 <= int(block_registers) <= 255):
            raise SolverError(f"block_registers needs the block kernel (block_dim > 0, Gauss-Seidel) and a count in "
                              f"[32, 255], got {block_registers!r} with block_dim {self.block_dim}")
        self.block_registers = None if block_registers is None else int(block_registers)
        if block_shared not in (None, True, False, "xyz"):
            raise SolverError(f"block_shared must be None, True, False or 'xyz', got {block_shared!r}")
        self.block_shared, self.block_shared_masses, self.block_registers = self._shared_layout(block_shared, self.block_registers)
        if self.block_dim and model.device.is_cuda:
            self.block_registers = block_launch_registers(self.block_dim, self.block_registers)
        if persistent and (method != "jacobi" or model.requires_grad):
            raise SolverError("persistent=True needs method='jacobi' and a model without requires_grad")
        self.persistent = bool(persistent)
        self._persistent_threads = None if persistent is True or not persistent else int(persistent)
        self._sync = wp.zeros(2, dtype=wp.int32, device=model.device)  # grid barrier: arrivals, timed-out flag
        self._grid = (1, 1)  # CPU: one thread
        if persistent_lanes is not None and not self.persistent:
            raise SolverError(f"persistent_lanes needs persistent=True, got persistent={persistent!r}")
        self.persistent_lanes = 4 if persistent_lanes is None else persistent_lanes
        self._gather_regs = None
        self._gather_kind = None
        self._shared_layout_kind = None
        # the shared kernel's options (kernels/xpbd_gather_shared.py; the benchmarks turn them off to compare):
        # each substep's capsules and the hand tables in shared memory, the acquire / release grid barrier, the
        # blocks exchanging tagged positions instead of meeting at grid barriers (kernels/tagged_positions.py);
        # this kernel and the block kernel built with CUDA's fast math (approximate division, square root, exp)
        self._shared_capsules = True
        self._acq_rel_barrier = True
        self._dataflow = True
        self._fast_math = True
        if self.persistent:
            self._gather_setup(self._persistent_threads)
        else:
            self.persistent_lanes = 0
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
        self._residual = z(self.substeps * self.iterations)
        self._flag = z(1, wp.int32)
        # Jacobi with averaging is mass splitting (Tonge et al. 2012): each element sees w_i n_i (n_i elements at
        # vertex i) and the vertex's summed correction is divided by n_i, so multipliers and positions reach the
        # XPBD solution of GS (compliance exact); plain atomic-add Jacobi: w_i and 1
        split = method == "jacobi" and self.jacobi_averaging
        self._elem_inv_mass = model.split_inv_mass if split else model.inv_mass
        self._vertex_inv_count = model.inv_count if split else wp.array(np.ones(N, np.float32), dtype=float, device=dev)
        self._colours = [(model.colour_offsets[k], model.colour_offsets[k + 1] - model.colour_offsets[k])
                         for k in range(model.colour_count)]
        self._slots = []
        if model.requires_grad:
            self._alloc_tape(int(tape_frames))
        self._compile_modules()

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

    def _gather_setup(self, bd):
        """Grid, incidence lists and scratch of the vertex-gathered kernel (``bd`` threads per block or None)."""
        model, lanes = self.model, self.persistent_lanes
        if model.device.is_cuda:
            blocks, bd, self._gather_regs = gather_grid(lanes, sm_count=model.device.sm_count,
                                                        vertices=max(model.vertex_count, 1), threads=bd)
            self._grid = (blocks, bd)
        else:
            gather_grid(lanes, sm_count=1, vertices=1, threads=bd)  # validates on CPU too
            lanes = 1  # one thread walks every lane
        start, code = vertex_incidences(model.elem_idx_host, model.vertex_count)
        self._gather_lanes = lanes
        self._gather_slots = max(1, -(-int(np.diff(start).max(initial=1)) // lanes))
        # on CPU the gather kernel (one thread, each element evaluated at each of its vertices) is ~4x
        # slower than the Jacobi launches and gives their bits: run those ("launches"; the tests set
        # "memory" to check the kernel's logic on CPU)
        self._gather_kind = "launches"
        if model.device.is_cuda:
            layout = persistent_layout(model.elem_idx_host, start, code, model.rest_q.numpy(),
                                       model.scene_vertex_start.numpy(), lanes, sm_count=model.device.sm_count,
                                       threads=self._persistent_threads)
            self._gather_kind = "memory"
            if layout is not None:
                self._set_shared_layout(layout)
        self._inc_start = wp.array(start, dtype=wp.int32, device=model.device)
        self._inc_code = wp.array(code if len(code) else np.zeros(1, np.int32), dtype=wp.int32, device=model.device)
        self._inc_elem = wp.array(model.elem_idx_host[code >> 2] if len(code) else np.zeros((1, 4), np.int32),
                                  dtype=wp.vec4i, device=model.device)
        self._q_alt = wp.zeros(model.vertex_count, dtype=wp.vec3, device=model.device)
        self._lam_pair = wp.zeros(max(len(code), 1), dtype=wp.vec2, device=model.device)
        self._capsule_now2 = wp.zeros(2 * 3 * max(model.capsule_count, 1), dtype=wp.vec4, device=model.device)

    def _set_shared_layout(self, layout):
        """Run the shared kernel with this :class:`decafsim.shared_layout.SharedLayout` (device arrays,
        allocated here, never in a step)."""
        cap = register_cap(layout.threads)
        arr = lambda x, t=wp.int32: wp.array(x, dtype=t, device=self.model.device)  # noqa: E731
        halo = block_halo(layout, self.model.elem_idx_host)
        self._gather_shared = ((layout.blocks, layout.threads), cap if cap < 255 else None, layout.tile,
                               [arr(layout.elem_start), arr(layout.elem), arr(layout.elem_slot, wp.vec4i),
                                arr(layout.vertex_start), arr(layout.vertex), arr(layout.vertex_slot),
                                arr(halo.halo_start), arr(halo.halo if len(halo.halo) else np.zeros(1, np.int32)),
                                arr(halo.elem_local, wp.vec4i)])
        self._halo_capacity = halo.capacity
        # the dataflow form's positions, two versions of (x, y, z) words with their version, and each block's
        # last version (kernels/tagged_positions.py): zero, i.e. consistent, until the first frame
        self._tagged = wp.zeros(8 * max(self.model.vertex_count, 1), dtype=wp.uint64, device=self.model.device)
        self._block_version = wp.zeros(layout.blocks, dtype=wp.int32, device=self.model.device)
        self._shared_layout_kind = layout.kind
        self._gather_kind = "shared"

    def _use_incidence_layout(self):
        """Run the shared kernel with the eleventh session's :func:`decafsim.shared_layout.incidence_layout`
        (for the benchmarks); False where it does not fit or not on CUDA."""
        m = self.model
        start, code = vertex_incidences(m.elem_idx_host, m.vertex_count)
        blocks = incidence_blocks(start, self._gather_lanes, sm_count=m.device.sm_count, threads=self._persistent_threads)
        if blocks is None or not m.device.is_cuda:
            return False
        self._set_shared_layout(incidence_layout(start, code, *blocks))
        return True

    def _shared_layout(self, block_shared, block_registers):
        """(vertices per block in the block kernel's shared tile, whether it holds inverse masses too,
        registers per thread); (0, True, ...): positions stay in global memory (the prebuilt
        :data:`kernels.xpbd_block.solve_scene_block`). Reads only ``self.model`` and ``self.block_dim``."""
        m = self.model
        explicit = block_shared is not None
        if not explicit and not (m.device.is_cuda and self.block_dim > 0) or explicit and not block_shared:
            return 0, True, block_registers
        masses = block_shared is True  # the default and "xyz": positions only
        if not self.block_dim:
            raise SolverError(f"block_shared needs the block kernel (block_dim > 0, Gauss-Seidel), got block_dim "
                              f"{self.block_dim}")
        capacity = kb.shared_capacity_for(int(np.diff(m.scene_vertex_start.numpy()).max()))
        limit = m.device.max_shared_memory_per_block if m.device.is_cuda else 256 * 1024
        per_vertex = 16 if masses else 12
        fits = per_vertex * capacity + 4096 <= limit  # + Warp's per-thread tile bookkeeping
        if not fits and explicit:
            raise SolverError(f"block_shared: {capacity} vertices need {per_vertex * capacity} B of shared memory per block, the "
                              f"device allows {limit} B")
        if not fits:
            return 0, True, block_registers
        if not explicit and block_registers is None:
            block_registers = block_register_cap(m.scene_count, m.device.sm_count)
        return capacity, masses, block_registers

    # ------------------------------------------------------------------ buffers
    def _alloc_tape(self, frames):
        m, dev = self.model, self.model.device
        N, M, H = m.vertex_count, max(m.element_count, 1), max(m.hand_count, 1)
        v3 = lambda: wp.zeros(N, dtype=wp.vec3, device=dev, requires_grad=True)  # noqa: E731
        f1 = lambda n: wp.zeros(n, dtype=float, device=dev, requires_grad=True)  # noqa: E731
        f2 = lambda n: wp.zeros(n, dtype=wp.vec2, device=dev, requires_grad=True)  # noqa: E731
        touched = np.zeros((max(m.colour_count, 1), N), np.int32)
        for k, (off, cnt) in enumerate(self._colours):
            e = m.elem_idx_host[off:off + cnt]
            touched[k, e[e >= 0]] = 1
        self._touched = [wp.array(touched[k], dtype=wp.int32, device=dev) for k in range(m.colour_count)]
        self._lam_zero = f2(M)
        gs = self.method == "gauss_seidel"
        for _ in range(frames):
            slot = dict(compliance=f2(M), lo=wp.zeros(H, dtype=wp.vec3, device=dev), hi=wp.zeros(H, dtype=wp.vec3, device=dev), sub=[])
            for _ in range(self.substeps):
                sub = dict(x_prev=v3(), q0=v3(), acc0=f1(N), src0=wp.zeros(N, dtype=wp.int32, device=dev), lt0=f1(N),
                           q_end=v3(), qd_end=v3(), it=[], plane=wp.zeros(N, dtype=wp.vec4, device=dev, requires_grad=True),
                           mode=wp.zeros(N, dtype=wp.int32, device=dev))
                for _ in range(self.iterations):
                    sub["it"].append(dict(
                        q_col=[v3() for _ in self._colours] if gs else [],
                        delta=v3() if not gs else None,
                        lam=f2(M), q_v=v3(), acc=f1(N), src=wp.zeros(N, dtype=wp.int32, device=dev), lt=f1(N)))
                slot["sub"].append(sub)
            self._slots.append(slot)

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
        if not dt > 0.0:
            raise SolverError(f"dt must be > 0 [s], got {dt}")
        if state_in is state_out or state_in.q.ptr == state_out.q.ptr:
            raise SolverError("step needs two distinct States (double buffering): step(state_a, state_b, ...)")
        dt = float(dt)
        m = self.model
        if self.record_residual:
            wp.launch(km.fill_float, dim=len(self._residual), inputs=[0.0], outputs=[self._residual], device=m.device,
                      record_tape=False)
        if m.requires_grad:
            self._step_tape(state_in, state_out, control, dt)
        else:
            self._step_fast(state_in, state_out, control, dt)
        self.frame += 1
        if self.check_finite and not m.device.is_capturing:
            self.check(state_in, state_out, control, dt)

    def _step_fast(self, state_in, state_out, control, dt, diagnose=None):
        m, dev = self.model, self.model.device
        S, I = self.substeps, self.iterations
        h = dt / S
        inv_h2 = 1.0 / (h * h)
        N = m.vertex_count
        q, qd = state_out.q, state_out.qd
        persistent = self.persistent and self._gather_kind != "launches" and not diagnose
        shared = persistent and self._gather_kind == "shared"
        contact = shared and self._shared_capsules and (m.capsule_count <= kgs.MAX_SHARED_CAPSULES and m.hand_count
                                                        <= kgs.MAX_SHARED_HANDS and m.scene_count <= kgs.MAX_SHARED_HANDS)
        if not shared:  # the shared kernel starts the frame itself: one launch per frame
            wp.launch(kf.begin_frame, dim=N, device=dev, inputs=[state_in.q, state_in.qd], outputs=[q, qd, state_out.contact])
        if not contact:
            self._frame_setup(control, self._compliance, self._lo, self._hi, elements=not shared)
        if diagnose:
            diagnose("setup", -1, -1, None)
        if persistent:
            (blocks, bd), extra, tagged = self._grid, [], []
            if not (contact and self._dataflow and not self.record_residual):  # else no grid barrier counts arrivals
                self._sync.zero_()  # (the timed-out flag is cleared by check() when it reports it)
            if shared:
                (blocks, bd), regs, tile, extra = self._gather_shared
                kernel = kgs.shared_kernel(bd, tile, regs, contact, self._acq_rel_barrier,
                                           dataflow=self._halo_capacity if self._dataflow else 0,
                                           fast_math=self._fast_math)
                tagged = [self._tagged, self._block_version, state_in.q, state_in.qd, m.elem_scene, m.vertex_stiffness,
                          m.stiffness_scale, m.elem_log_alpha]
            else:
                kernel = kg.gather_kernel(self._gather_regs)
            wp.launch(kernel, dim=blocks * bd, block_dim=bd, device=dev,
                      inputs=[blocks * bd, blocks, self._gather_lanes, self._gather_slots, S, I, h,
                              max(0.0, 1.0 - self.damping * h), m.gravity, m.pinned,
                              m.hand_mu_static, m.hand_mu_kinetic, float(m.mesh_mu_static), float(m.mesh_mu_kinetic),
                              m.element_count, N, m.elem_idx, m.elem_rest, self._compliance, self._inc_start, self._inc_code,
                              self._inc_elem] + extra + [
                              self._vertex_inv_count, self._elem_inv_mass]
                      + self._vertex_model(inv_h2, 1.0)[:-1] + [int(self.record_residual), m.hand_count,
                                                                 m.capsule_count, control.pin_target0, control.pin_target1]
                      + self._vertex_control(control, self._lo, self._hi),
                      outputs=[q, qd, state_out.contact, self._q_alt, self._x_prev, self._lam_pair, self._acc, self._src,
                               self._lam_track, self._residual, self._capsule_now2, self._sync, self._plane, self._plane_mode]
                      + tagged)
            return
        if (self.sequential or self.block_dim) and not diagnose:
            mm = self._vertex_model(inv_h2, 1.0)
            bd = self.block_dim
            if bd:
                kernel = kb.block_kernel(self.block_shared, self.block_registers, self.block_shared_masses,
                                         fast_math=self._fast_math and dev.is_cuda)
                dim, extra, scratch = m.scene_count * bd, [bd], [self._capsule_now, self._plane, self._plane_mode]
                elements = [m.colour_start, m.scene_elem_idx, m.scene_elem_rest]
            else:
                kernel, dim, extra = ks.solve_scene_sequential, m.scene_count, []
                scratch = [self._capsule_now, self._qw, self._elem_k, self._plane, self._plane_mode]
                elements = [m.seg_start, m.elem_idx, m.elem_rest]
            wp.launch(kernel, dim=dim, device=dev, block_dim=max(bd, 1) if bd else 256,
                      inputs=extra + [S, I, h, max(0.0, 1.0 - self.damping * h), m.gravity, m.pinned, m.hand_mu_static,
                              m.hand_mu_kinetic, float(m.mesh_mu_static), float(m.mesh_mu_kinetic),
                              m.colour_count, m.scene_count] + elements + [self._compliance,
                              m.scene_vertex_start] + mm[:-1] + [int(self.record_residual), control.pin_target0, control.pin_target1]
                      + self._vertex_control(control, self._lo, self._hi),
                      outputs=[q, qd, state_out.contact, self._x_prev, self._lam, self._acc, self._src, self._lam_track, self._residual]
                      + scratch)
            return
        for s in range(S):
            s0, s1 = s / S, (s + 1) / S
            self._predict(control, h, s1, q, qd, self._x_prev, q, self._acc, self._src, self._lam_track)
            if diagnose:
                diagnose("integration", s, -1, None)
            vtx = (q, self._acc, self._src, self._lam_track) * 2
            if m.element_count:
                wp.launch(km.fill_vec2, dim=len(self._lam), outputs=[self._lam], device=dev)
            if self.method == "jacobi" and s == 0:
                wp.launch(km.fill_vec3, dim=N, outputs=[self._delta], device=dev)
            self._capsules_now(control, s1)
            self._planes(control, self._lo, self._hi, s1, q, self._plane, self._plane_mode, cull=True)
            planes = (self._plane, self._plane_mode)
            for it in range(I):
                if self.method == "gauss_seidel":
                    for k in range(m.colour_count):
                        self._elements(k, inv_h2, self._compliance, q, self._lam, q, self._lam)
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
                    self._jacobi(control, self._lo, self._hi, inv_h2, s1, self._compliance, q, self._lam, self._delta,
                                 self._lam, True, *vtx[1:], planes, cull=True)
                if diagnose:
                    diagnose("vertices", s, it, None)
                self._record(s * I + it, q)
            self._finish(control, h, s0, s1, self._x_prev, q, self._acc, self._src, q, qd, state_out.contact)
            if diagnose:
                diagnose("friction", s, -1, None)

    def _step_tape(self, state_in, state_out, control, dt):
        m = self.model
        S, I = self.substeps, self.iterations
        h = dt / S
        inv_h2 = 1.0 / (h * h)
        slot = self._slots[(self.frame) % len(self._slots)]
        self._frame_setup(control, slot["compliance"], slot["lo"], slot["hi"])
        comp, lo, hi = slot["compliance"], slot["lo"], slot["hi"]
        q, qd = state_in.q, state_in.qd
        for s in range(S):
            s0, s1 = s / S, (s + 1) / S
            b = slot["sub"][s]
            self._predict(control, h, s1, q, qd, b["x_prev"], b["q0"], b["acc0"], b["src0"], b["lt0"])
            q, lam, acc, src, lt = b["q0"], self._lam_zero, b["acc0"], b["src0"], b["lt0"]
            self._planes(control, lo, hi, s1, q, b["plane"], b["mode"])
            planes = (b["plane"], b["mode"])
            for it in range(I):
                r = b["it"][it]
                if self.method == "gauss_seidel":
                    for k in range(m.colour_count):
                        q_next = r["q_col"][k]
                        wp.launch(km.copy_untouched, dim=m.vertex_count, device=m.device,
                                  inputs=[self._touched[k], q], outputs=[q_next])
                        self._elements(k, inv_h2, comp, q, lam, q_next, r["lam"])
                        q = q_next
                    self._vertices(control, lo, hi, inv_h2, s1, q, acc, src, lt, r["q_v"], r["acc"], r["src"], r["lt"], planes)
                else:
                    r["delta"].zero_()
                    self._jacobi(control, lo, hi, inv_h2, s1, comp, q, lam, r["delta"], r["lam"], False,
                                 acc, src, lt, r["q_v"], r["acc"], r["src"], r["lt"], planes)
                lam = r["lam"]
                q, acc, src, lt = r["q_v"], r["acc"], r["src"], r["lt"]
                self._record(s * I + it, q)
            last = s == S - 1
            q_end = state_out.q if last else b["q_end"]
            qd_end = state_out.qd if last else b["qd_end"]
            if s == 0:
                wp.launch(km.fill_float, dim=m.vertex_count, inputs=[0.0], outputs=[state_out.contact], device=m.device,
                          record_tape=False)  # contact flags: labels, not differentiated
            self._finish(control, h, s0, s1, b["x_prev"], q, acc, src, q_end, qd_end, state_out.contact)
            q, qd = q_end, qd_end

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
                              f"blocks were not all resident at once; the frame is wrong): use persistent=False")
        if int(self._flag.numpy()[0]) == 0:
            return
        raise SolverError(self._diagnose(state_in, state_out, control, dt))

    def _diagnose(self, state_in, state_out, control, dt):
        frame = self.frame - 1
        qin = state_in.q.numpy()
        if not np.isfinite(qin).all() or not np.isfinite(state_in.qd.numpy()).all():
            v = int(np.flatnonzero(~np.isfinite(qin).all(axis=1))[0]) if not np.isfinite(qin).all() else -1
            return f"non-finite input state at frame {frame} (vertex {v}): the state passed to step() already holds NaN/inf"
        m = self.model
        found = {}
        prev = {"bad": np.zeros(m.vertex_count, bool)}
        zero_w = wp.zeros(m.vertex_count, dtype=float, device=m.device)

        def diagnose(phase, s, it, k):
            if found:
                return
            q = state_out.q.numpy()
            bad = ~np.isfinite(q).all(axis=1)
            if phase == "setup":
                comp = self._compliance.numpy()
                if not np.isfinite(comp).all():
                    c, j = (int(x[0]) for x in np.nonzero(~np.isfinite(comp)))
                    kind = "stretch" if j == 0 else "bend"
                    found.update(s=-1, it=-1, kind=f"{kind} compliance (vertex_stiffness or stiffness_scale)", v=int(m.elem_idx_host[c, 0]))
                return
            if not bad.any():
                return
            new = np.flatnonzero(bad & ~prev["bad"])
            v = int(new[0]) if new.size else int(np.flatnonzero(bad)[0])
            if phase == "integration":
                kind = "integration (velocity or pin target)"
            elif phase == "elements":
                e = m.elem_idx_host
                if k is not None:
                    off, cnt = self._colours[k]
                    e = e[off:off + cnt]
                rows = np.flatnonzero((np.isin(e, new) & (e >= 0)).any(axis=1))
                kind = "stretch"
                if len(rows):
                    off = self._colours[k][0] if k is not None else 0
                    rest = m.elem_rest.numpy()[off + rows]
                    comp = self._compliance.numpy()[off + rows]
                    bad_s = ~np.isfinite(rest[:, 0]) | ~np.isfinite(comp[:, 0])
                    bad_b = (~np.isfinite(rest[:, 1]) | ~np.isfinite(comp[:, 1])) & (e[rows, 2] >= 0)
                    if not bad_s.any() and (bad_b.any() or (e[rows, 2] >= 0).all()):
                        kind = "bend"
            elif phase == "vertices":
                # re-run this vertex pass without tracking: still bad -> collision
                wp.copy(state_out.q, self._diag_q)
                wp.copy(self._acc, self._diag_acc)
                self._vertices(control, self._lo, self._hi, 1.0 / (dt / self.substeps) ** 2, (s + 1) / self.substeps,
                               *((state_out.q, self._acc, self._src, self._lam_track) * 2), (self._plane, self._plane_mode),
                               track_weight=zero_w)
                still = not np.isfinite(state_out.q.numpy()).all()
                kind = "contact" if still else "tracking"
            else:
                kind = "friction"
            found.update(s=s, it=it, kind=kind, v=v)

        def snap(phase, s, it, k):
            diagnose(phase, s, it, k)
            if not found:
                prev["bad"] = ~np.isfinite(state_out.q.numpy()).all(axis=1)
                wp.copy(self._diag_q, state_out.q)
                wp.copy(self._diag_acc, self._acc)

        self._diag_q = wp.zeros_like(state_out.q, requires_grad=False)
        self._diag_acc = wp.zeros_like(self._acc, requires_grad=False)
        self._step_fast(state_in, state_out, control, dt, diagnose=snap)
        if not found:
            return f"non-finite values at frame {frame}, but a diagnostic re-run stayed finite (non-deterministic input?)"
        where = f"frame {frame}, substep {found['s']}" + (f", iteration {found['it']}" if found["it"] >= 0 else "")
        return (f"non-finite position at {where}, constraint kind '{found['kind']}' (vertex {found['v']}); "
                "check that kind's inputs (rest state, stiffness, targets, hand capsules) for NaN/inf, or reduce dt")


def hand_distance(model, control, positions) -> np.ndarray:
    """Signed distance [m] of each vertex to its scene's hands (negative inside), shape [N].

    Uses the frame-end hand pose (capsule_a1/b1, radius1) and the same smooth union as the
    solver; vertices of scenes without a hand get +inf. ``positions``: vec3 [N] wp.array or
    numpy [N, 3] [m]. Mesh colliders are not included.
    """
    volumetric = hasattr(model, "skin_scene")  # decafsim.volumetric.ModelVolumetric: distances of the skin
    N = model.skin_count if volumetric else model.vertex_count
    vertex_scene = model.skin_scene if volumetric else model.vertex_scene
    if isinstance(positions, wp.array):
        q = positions
    else:
        P = np.asarray(positions, np.float32)
        if P.shape != (N, 3):
            from .errors import ShapeError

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
