"""decafsim SolverXPBD vs Newton SolverXPBD: ms per frame, projections per second, residual.

The default head (``decafsim.assets.default_head()``, SSD stiffness of Eq. 15-16, neck
pinned) at 50 fps, 10 substeps x 10 iterations, stretch + bending + collision + tracking,
one scene and batches of scenes; a pointing hand presses the subject's left cheek in a
captured cycle of frames, so collision is live in every timed frame. Newton's SolverXPBD
runs on the same mesh, edges, bending hinges, compliances, masses, substeps and
iterations in the same process, interleaved round by round with decafsim (the machine
may be shared: never compare numbers from different runs).

    python benchmarks/bench_solver.py --json benchmarks/results/bench_solver_cpu.json
    python benchmarks/bench_solver.py --export .device/bench/head.npz     # inputs for the GPU
    python benchmarks/bench_solver.py --mesh .device/bench/head.npz --device cuda \\
        --scenes 1,64,256,1024 --json out.json                           # warp + numpy only

``--mesh`` reads everything from an npz (V, F, stiffness map, pinned mask, capsule cycle),
so that path needs no trimesh / pxr / scipy. ``--schedule`` takes a comma list of the solver's
schedules (``decafsim.solvers.Schedule``: auto, sequential, coloured, block, jacobi, persistent),
each timed beside Newton. Each JSON record has: case, device, device_name, scenes, vertices,
substeps, iterations, schedule, ms_per_frame, newton_ms_per_frame, ratio (newton / decafsim) and
more (see :func:`bench_case`).
"""

import argparse
import json
import os
import platform
import statistics
import sys
import time

import numpy as np
import warp as wp

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from peer_newton import NewtonPeer, initial_velocity, stretch_residuals  # noqa: E402
from roofline import roofline  # noqa: E402

CAPSULE_KEYS = ("capsule_a", "capsule_b", "capsule_radius")


# ---------------------------------------------------------------------------------------------
# inputs: default assets (export) or an npz (GPU path, warp + numpy only)


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def poke_depths(cycle, *, depth_min=0.004, depth_max=0.010):
    """Press depth [m] of the fingertip below the rest skin, per frame of one cycle [cycle]."""
    t = np.arange(cycle) / max(cycle, 1)
    return depth_min + (depth_max - depth_min) * 0.5 * (1.0 - np.cos(2.0 * np.pi * t))


def _finger_capsules(target, direction, *, segments=((0.024, 0.0085, 0.0090), (0.026, 0.0090, 0.0095),
                                                    (0.040, 0.0095, 0.0100))):
    """Capsules of a straight index finger whose tip surface point is ``target`` (fallback hand).

    ``direction`` is the pointing direction (into the skin). Returns a [C,3], b [C,3], radius [C,2].
    """
    d = np.asarray(direction, np.float64) / np.linalg.norm(direction)
    a_list, b_list, r_list = [], [], []
    start = np.asarray(target, np.float64) - d * segments[0][1]
    for length, r0, r1 in segments:
        end = start - d * length
        a_list.append(start), b_list.append(end), r_list.append((r0, r1))
        start = end
    return np.array(a_list), np.array(b_list), np.array(r_list)


def hand_cycle(V, F, cheek_index, cycle):
    """Capsules of a pointing hand pressing vertex ``cheek_index`` along its normal, per frame.

    Uses decafsim.assets.hand (default_hand, pointing_pose, align_fingertip) when present,
    else three capsules of a straight finger. Returns dict capsule_a/b [T,C,3], radius [C,2], hand.
    """
    from decafsim.geometry.topology import vertex_normals

    p = V[cheek_index].astype(np.float64)
    n = vertex_normals(V, F)[cheek_index]
    depths = poke_depths(cycle)
    try:
        from decafsim.assets import hand as hand_mod

        model = hand_mod.default_hand()
        pose = hand_mod.pointing_pose()
        frames = []
        for d in depths:
            rot, trans = hand_mod.align_fingertip(model, pose, finger="index", target=p - n * d, direction=-n)
            hp = model.forward(pose, rotation=rot, translation=trans)
            frames.append((hp.capsule_a, hp.capsule_b, hp.capsule_radius))
        name = "decafsim.assets.hand pointing_pose"
    except (ImportError, AttributeError):
        frames = [_finger_capsules(p - n * d, -n) for d in depths]
        name = "fallback straight finger (3 capsules)"
    return {
        "capsule_a": np.stack([f[0] for f in frames]).astype(np.float32),
        "capsule_b": np.stack([f[1] for f in frames]).astype(np.float32),
        "capsule_radius": np.asarray(frames[0][2], np.float32),
        "hand": name,
    }


def default_inputs(*, cycle=10):
    """Default head, SSD stiffness, neck mask and hand cycle (needs the asset dependencies)."""
    from decafsim.assets import default_head
    from decafsim.stiffness import ssd_stiffness

    head = default_head()
    smap = ssd_stiffness(head.V, head.F, head.skull_V, head.skull_F)
    inputs = {"V": head.V, "F": head.F, "pinned": head.regions["neck"], "name": "decafsim default head",
              "stiffness": smap.stiffness, "edge_stiffness": smap.edge_stiffness,
              "bend_stiffness": smap.bend_stiffness, "edges": smap.edges, "bends": smap.bends,
              "exponent": smap.exponent, "max_distance": smap.max_distance, "distance": smap.distance}
    inputs.update(hand_cycle(head.V, head.F, head.named_points["left_cheek"], cycle))
    return inputs


def icosphere(subdivisions):
    """Unit icosphere (numpy): V float64 [10 * 4^s + 2, 3], F int64 [20 * 4^s, 3], outward."""
    t = (1.0 + 5.0 ** 0.5) / 2.0
    V = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t), (0, -1, -t), (0, 1, -t),
         (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    F = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2),
         (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5), (2, 4, 11),
         (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    V = [np.array(v, np.float64) / np.linalg.norm(v) for v in V]
    for _ in range(subdivisions):
        cache, F2 = {}, []

        def mid(i, j):
            key = (min(i, j), max(i, j))
            if key not in cache:
                m = V[i] + V[j]
                V.append(m / np.linalg.norm(m))
                cache[key] = len(V) - 1
            return cache[key]

        for a, b, c in F:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            F2 += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        F = F2
    return np.array(V), np.array(F, np.int64)


def synthetic_inputs(*, subdivisions=2, cycle=2):
    """A head-sized ellipsoid (radii 0.08, 0.11, 0.1 m) with an inner skull ellipsoid: smoke tests.

    Stiffness is the paper's SSD map (Eq. 15-16) computed by decafsim.stiffness.ssd_stiffness.
    """
    from decafsim.stiffness import ssd_stiffness

    U, F = icosphere(subdivisions)
    radii = np.array([0.08, 0.11, 0.10])
    V = (U * radii).astype(np.float32)
    Us, Fs = icosphere(max(subdivisions - 1, 1))
    thickness = 0.005 + 0.015 * np.clip(Us[:, 2], 0.0, 1.0) * np.abs(Us[:, 0])  # thicker at the cheeks
    skull = (Us * (radii - thickness[:, None])).astype(np.float32)
    smap = ssd_stiffness(V, F.astype(np.int32), skull, Fs.astype(np.int32))
    pinned = U[:, 1] < -0.8
    cheek = int(np.argmax(U @ np.array([0.6, 0.0, 0.8])))
    inputs = {"V": V, "F": F.astype(np.int32), "pinned": pinned, "name": f"synthetic ellipsoid s{subdivisions}",
              "stiffness": smap.stiffness, "edge_stiffness": smap.edge_stiffness,
              "bend_stiffness": smap.bend_stiffness, "edges": smap.edges, "bends": smap.bends,
              "exponent": smap.exponent, "max_distance": smap.max_distance, "distance": smap.distance}
    inputs.update(hand_cycle(V, F, cheek, cycle))
    return inputs


def save_inputs(path, inputs):
    """Write the benchmark inputs to an npz (read back by :func:`load_inputs`)."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    arrays = {k: np.asarray(v) for k, v in inputs.items() if k not in ("name", "hand")}
    np.savez_compressed(path, name=np.array(inputs["name"]), hand=np.array(inputs["hand"]), **arrays)


def load_inputs(path):
    """Benchmark inputs from an npz written by ``--export`` (numpy only)."""
    with np.load(path, allow_pickle=False) as z:
        out = {k: z[k] for k in z.files}
    out["name"], out["hand"] = str(out["name"]), str(out["hand"])
    out["pinned"] = out["pinned"].astype(bool)
    return out


def stiffness_map(inputs):
    """The StiffnessMap stored in the inputs (decafsim.stiffness; numpy + warp only)."""
    from decafsim.stiffness import StiffnessMap

    return StiffnessMap(
        stiffness=inputs["stiffness"].astype(np.float32), edge_stiffness=inputs["edge_stiffness"].astype(np.float32),
        bend_stiffness=inputs["bend_stiffness"].astype(np.float32), edges=inputs["edges"].astype(np.int32),
        bends=inputs["bends"].astype(np.int32), distance=inputs["distance"].astype(np.float32),
        exponent=float(inputs["exponent"]), max_distance=float(inputs["max_distance"]))


# ---------------------------------------------------------------------------------------------
# decafsim side


TRACK_WEIGHT = 0.1
"""Tracking weight (Eq. 20) of every free vertex, targets at rest: the tracking constraint is live."""


def parse_schedules(spec):
    """A comma list (or a list) of ``decafsim.solvers.Schedule`` names -> [Schedule]; SystemExit naming the valid
    ones for anything else. "auto" is the solver's own choice for the device, the batch and the features."""
    from decafsim.errors import SolverError
    from decafsim.solvers.schedule import parse_schedule

    out = []
    for name in spec.split(",") if isinstance(spec, str) else spec:
        try:
            out.append(parse_schedule(name))
        except SolverError as exc:
            raise SystemExit(f"--schedule: {exc}") from None
    return out


def persistent_options(solver):
    """What the PERSISTENT kernel runs with on ``solver`` (the solver's own rule in ``_step_persistent``): the
    contact's capsules and hand tables in shared memory where they fit, and then the dataflow form (tagged positions)
    unless the residual is recorded. None for the other schedules."""
    if not solver.persistent:
        return None
    from decafsim.kernels import xpbd_gather_shared as kgs

    m = solver.model
    shared = (m.capsule_count <= kgs.MAX_SHARED_CAPSULES and m.hand_count <= kgs.MAX_SHARED_HANDS
              and m.scene_count <= kgs.MAX_SHARED_HANDS)
    return {"shared_capsules": shared, "dataflow": shared and not solver.record_residual}


VARIANTS = ("full", "stretch_bend", "tracking")


class DecafCase:
    """decafsim SolverXPBD on ``scenes`` copies of the inputs, one cycle of frames captured as a graph.

    ``variant="full"``: stretch + bending + collision + tracking; per frame of the hand cycle
    the graph copies the hand's frame-end capsules to the frame start and the next cycle pose
    to the frame end (device-to-device), then calls ``solver.step``.
    ``variant="tracking"``: stretch_bend's problem with the tracking constraint on (no hand): with the
    other two it attributes a frame's time to tracking and to the hand.
    ``variant="stretch_bend"``: no hand, no tracking, and the peer's seeded random initial
    velocity field (:func:`peer_newton.initial_velocity`): the same problem Newton solves.
    """

    def __init__(self, inputs, *, scenes, device, substeps, iterations, fps, schedule="auto", variant="full",
                 warm_start=False):
        from decafsim.errors import SolverError
        from decafsim.sim.scene import SceneBuilder
        from decafsim.solvers import SolverXPBD

        self.device = wp.get_device(device)
        (self.requested,) = parse_schedules([schedule])
        self.variant = variant
        if variant not in VARIANTS:
            raise SystemExit(f"variant {variant!r}: expected one of {', '.join(VARIANTS)}")
        full = variant == "full"
        t0 = time.perf_counter()
        cyc_a, cyc_b, radius = (inputs[k] for k in CAPSULE_KEYS)
        T, C = cyc_a.shape[:2]
        b = SceneBuilder()
        b.add_head(inputs["V"], inputs["F"], stiffness=stiffness_map(inputs), pinned=inputs["pinned"],
                   track_weight=TRACK_WEIGHT if variant in ("full", "tracking") else None)
        if full:
            b.add_hand(capsule_count=C)
        b.replicate(scenes)
        self.model = model = b.finalize(device=self.device)
        self.build_s = time.perf_counter() - t0
        self.scenes, self.cycle, self.dt = scenes, (T if full else 2), 1.0 / fps
        self.s0, self.s1 = model.state(), model.state()
        self.ctrl = model.control()
        try:
            self.solver = SolverXPBD(model, schedule=self.requested, substeps=substeps, iterations=iterations,
                                     warm_start=warm_start)
        except SolverError as exc:  # e.g. persistent on the CPU, sequential on CUDA
            raise SystemExit(f"--schedule {self.requested.value}: {exc}") from None
        t0 = time.perf_counter()
        if full:
            self.ctrl.set_hand(cyc_a[0], cyc_b[0], radius, teleport=True)
            tile = lambda c: np.tile(c[:, None], (1, scenes, 1, 1)).reshape(-1, 3)  # noqa: E731 [T*B*C, 3]
            self.cyc_a = wp.array(tile(cyc_a), dtype=wp.vec3, device=self.device)
            self.cyc_b = wp.array(tile(cyc_b), dtype=wp.vec3, device=self.device)
            self.bc = scenes * C
            # press in from 5 mm above the skin to the cycle's first depth, eagerly (compiles too)
            p0a, p0b = cyc_a[0], cyc_b[0]
            out = cyc_a[0] - cyc_a[T // 2]  # outward: the cycle starts at its shallowest depth
            lift = out / max(np.linalg.norm(out.mean(0)), 1e-9) * 0.009
            for k in range(6):
                s = 1.0 - _smoothstep((k + 1) / 6.0)
                self.ctrl.set_hand(p0a + lift * s, p0b + lift * s)
                self._step()
        else:
            self.s0.qd.assign(initial_velocity(model.vertex_count, np.tile(inputs["pinned"], scenes)))
            self._step()
            self._step()
        wp.synchronize_device(self.device)
        self.warmup_s = time.perf_counter() - t0
        self._cycle()  # one eager cycle: the graph's inputs are now in place
        with wp.ScopedCapture(device=self.device) as capture:
            self._cycle()
        self.graph = capture.graph
        wp.synchronize_device(self.device)

    def _step(self):
        self.solver.step(self.s0, self.s1, self.ctrl, self.dt)
        self.s0, self.s1 = self.s1, self.s0

    def _cycle(self):
        c = self.ctrl
        for k in range(self.cycle):
            if self.variant != "full":
                self._step()
                continue
            c.advance_hand(self.cyc_a[k * self.bc:(k + 1) * self.bc], self.cyc_b[k * self.bc:(k + 1) * self.bc])
            self._step()

    def run(self, frames):
        """Replay whole captured cycles (at least ``frames`` frames); returns ms per frame."""
        reps = max(1, -(-int(frames) // self.cycle))
        wp.synchronize_device(self.device)
        t0 = time.perf_counter()
        for _ in range(reps):
            wp.capture_launch(self.graph)
        wp.synchronize_device(self.device)
        return (time.perf_counter() - t0) * 1e3 / (reps * self.cycle)

    def positions(self):
        """Latest positions [m], float32 [N, 3] (even cycles: the graph ends where it began)."""
        return self.s0.q.numpy()

    def stretch_residual(self):
        """(max, 99th percentile) over edges of |len - l0| / l0 on the latest positions (as the peer)."""
        if not hasattr(self, "_edges"):
            from decafsim.geometry.topology import unique_edges

            self._edges = unique_edges(self.model.faces)  # the stretch constraints of Eq. 17
        return stretch_residuals(self.positions(), self.model.rest_q.numpy(), self._edges)

    def contact_stats(self):
        """Vertices in contact during the last step and the deepest penetration [m] into the hand."""
        contact = int(np.count_nonzero(self.s0.contact.numpy() > 0.0))
        try:
            from decafsim.solvers import hand_distance

            d = hand_distance(self.model, self.ctrl, self.positions())
            pen = float(max(0.0, -np.min(d)))
        except (ImportError, TypeError, AttributeError):
            pen = float("nan")
        return contact, pen

    def residual_trace(self):
        """Per-iteration stretch residual max|C|/l0 of one eager frame (a second solver of the schedule that runs, not
        timed; PERSISTENT records it with a grid barrier per iteration instead of the tagged positions, and
        warm-started, whose kernel runs only the tagged form, by the JACOBI launches of the same iteration)."""
        from decafsim.solvers import Schedule, SolverXPBD

        schedule = self.solver.schedule
        if schedule is Schedule.PERSISTENT and self.solver.warm_start:
            schedule = Schedule.JACOBI
        solver = SolverXPBD(self.model, schedule=schedule, substeps=self.solver.substeps,
                            iterations=self.solver.iterations, record_residual=True, warm_start=self.solver.warm_start)
        s0, s1 = self.model.state(), self.model.state()
        s0.assign(self.s0)
        solver.step(s0, s1, self.ctrl, self.dt)
        res = np.asarray(getattr(solver, "residual").numpy() if hasattr(solver.residual, "numpy") else solver.residual)
        return res.reshape(-1)

    def launch_profile(self):
        """Kernel launches and copies of one eager frame, per kernel name (host wall time on CPU)."""
        counts, seconds = {}, {}
        real_launch, real_copy = wp.launch, wp.copy
        sync = self.device.is_cuda

        def launch(kernel, *args, **kwargs):
            name = getattr(kernel, "key", str(kernel))
            t0 = time.perf_counter()
            out = real_launch(kernel, *args, **kwargs)
            if sync:
                wp.synchronize_device(self.device)
            counts[name] = counts.get(name, 0) + 1
            seconds[name] = seconds.get(name, 0.0) + time.perf_counter() - t0
            return out

        def copy(*args, **kwargs):
            counts["wp.copy"] = counts.get("wp.copy", 0) + 1
            return real_copy(*args, **kwargs)

        wp.launch, wp.copy = launch, copy
        try:
            self._step()
            self._step()  # two steps: states end where they began
        finally:
            wp.launch, wp.copy = real_launch, real_copy
        wp.synchronize_device(self.device)
        prof = {k: {"per_frame": counts[k] / 2, "ms_per_frame": seconds.get(k, 0.0) * 1e3 / 2} for k in counts}
        if sync:  # GPU time of each kernel (CUDA events), without the host's launch and sync cost
            wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
            self._step()
            self._step()
            wp.synchronize_device(self.device)
            self.gpu_kernel_raw = {}
            for r in wp.timing_end():
                self.gpu_kernel_raw[r.name] = self.gpu_kernel_raw.get(r.name, 0.0) + r.elapsed / 2
                name = r.name.split(" ")[-1]  # "forward kernel solve_elements_1a2b3c4d": the key plus a hash
                for k in prof:
                    if name == k or name.rsplit("_", 1)[0] == k:
                        prof[k]["gpu_ms_per_frame"] = prof[k].get("gpu_ms_per_frame", 0.0) + r.elapsed / 2
                        break
        return prof


def _compliance(s, log_range):
    """alpha = alpha_stiff^s alpha_soft^(1 - s) (decafsim.sim.scene's log-linear SSD map)."""
    lo, hi = np.log(log_range[0]), np.log(log_range[1])
    return float(np.exp(lo * s + hi * (1.0 - s)))


def newton_peer(inputs, *, scenes, device, substeps, iterations, fps, mass=1.0e-4,
                stretch_range=(1.0e-4, 1.0e-1), bend_range=(1.0e1, 1.0e4)):
    """Newton SolverXPBD with decafsim's compliances per edge / hinge (ke = 1 / alpha) and masses."""
    s = inputs["stiffness"].astype(np.float64)

    def spring_ke(i, j):
        return 1.0 / _compliance(0.5 * (s[i] + s[j]), stretch_range)

    def edge_ke(*quad):
        return 1.0 / _compliance(float(np.mean([s[v] for v in quad if v >= 0])), bend_range)

    return NewtonPeer(inputs["V"], inputs["F"], scenes=scenes, substeps=substeps, iterations=iterations, fps=fps,
                      device=device, spring_ke=spring_ke, edge_ke=edge_ke,
                      particle_mass=np.full(len(inputs["V"]), mass), pinned=inputs["pinned"])


# ---------------------------------------------------------------------------------------------
# device probes, one case, main


@wp.kernel
def _noop(x: wp.array[float]):
    i = wp.tid()
    x[i] = x[i] + 1.0


def device_probes(device, *, copy_mib=1024, launches=2000):
    """Copy bandwidth [B/s, read + write] and time per dependent launch in a graph [s]."""
    dev = wp.get_device(device)
    n = copy_mib * (1 << 20) // 4 if dev.is_cuda else (64 << 20) // 4
    a, b = wp.zeros(n, dtype=float, device=dev), wp.zeros(n, dtype=float, device=dev)
    wp.copy(b, a)
    wp.synchronize_device(dev)
    t0 = time.perf_counter()
    for _ in range(10):
        wp.copy(b, a)
    wp.synchronize_device(dev)
    bw = 2 * 4 * n * 10 / (time.perf_counter() - t0)
    x = wp.zeros(1024, dtype=float, device=dev)
    wp.launch(_noop, dim=1024, inputs=[x], device=dev)
    with wp.ScopedCapture(device=dev) as cap:
        for _ in range(launches):
            wp.launch(_noop, dim=1024, inputs=[x], device=dev)
    wp.capture_launch(cap.graph)
    wp.synchronize_device(dev)
    t0 = time.perf_counter()
    wp.capture_launch(cap.graph)
    wp.synchronize_device(dev)
    return {"copy_bytes_per_s": bw, "seconds_per_graph_launch": (time.perf_counter() - t0) / launches}


def device_consistency(inputs, device, *, substeps=10, iterations=10, fps=50.0, schedule="auto"):
    """Same full scene (1 scene, warm-up + 2 hand cycles) with ``schedule`` on ``device`` and on the CPU with the
    CPU's path of the same iteration (SEQUENTIAL for Gauss-Seidel, JACOBI for Jacobi).

    Returns max |q_cpu - q_device| [m] and the largest displacement from rest [m] for scale.
    """
    gpu = DecafCase(inputs, scenes=1, device=device, substeps=substeps, iterations=iterations, fps=fps, schedule=schedule)
    reference = "jacobi" if gpu.solver.method == "jacobi" else "sequential"
    cpu = DecafCase(inputs, scenes=1, device="cpu", substeps=substeps, iterations=iterations, fps=fps, schedule=reference)
    qs = {}
    for case in (cpu, gpu):
        case.run(case.cycle)
        qs[case.device.is_cpu] = case.positions().astype(np.float64)
    rest = cpu.model.rest_q.numpy().astype(np.float64)
    diff = np.abs(qs[True] - qs[False]).max()
    return {"case": f"consistency_cpu_vs_{device}", "frames": 6 + 2 * cpu.cycle, "max_abs_diff_m": float(diff),
            "schedule": gpu.solver.schedule.value, "cpu_schedule": reference,
            "max_displacement_m": float(np.linalg.norm(qs[True] - rest, axis=1).max())}


def _commit():
    """decafsim commit measured: $DECAFSIM_COMMIT, else ``git rev-parse HEAD``, else "unknown"."""
    if os.environ.get("DECAFSIM_COMMIT"):
        return os.environ["DECAFSIM_COMMIT"]
    import subprocess

    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                              cwd=os.path.dirname(os.path.abspath(__file__))).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _schedule_suffix(case):
    """Case-name suffix of the schedule that ran (the names earlier records use for the same paths): "" SEQUENTIAL,
    "_colours" COLOURED, "_blockN[rM][s3]" BLOCK (N threads per scene, M registers, positions in shared memory),
    "_jacobi" JACOBI, "_jacobi_gatherL" PERSISTENT (L threads per vertex)."""
    from decafsim.solvers import Schedule
    from decafsim.solvers.xpbd.launch import PERSISTENT_LANES

    s = case.solver
    warm = "_warm" if s.warm_start else ""
    if s.schedule is Schedule.BLOCK:
        return (f"_block{s.block_dim}" + (f"r{s.block_registers}" if s.block_registers else "")
                + ("s3" if s.block_shared else "") + warm)
    return {Schedule.SEQUENTIAL: "", Schedule.COLOURED: "_colours", Schedule.JACOBI: "_jacobi",
            Schedule.PERSISTENT: f"_jacobi_gather{PERSISTENT_LANES}"}[s.schedule] + warm


def _median(x):
    return float(statistics.median(x)) if x else float("nan")


def _record(case, inputs, d_ms, *, frames, rounds, profile, bandwidth, launch_s):
    from decafsim.solvers import Schedule
    from decafsim.solvers.xpbd.launch import PERSISTENT_LANES

    m, dev, B = case.model, case.device, case.scenes
    S, I = case.solver.substeps, case.solver.iterations
    V1, E1, B1 = m.scene_vertex_count, m.edge_count // B, m.bend_count // B
    full = case.variant == "full"
    track = case.variant in ("full", "tracking")
    ms = _median(d_ms)
    elem_proj = S * I * B * (E1 + B1)
    all_proj = S * I * B * (E1 + B1 + (V1 if full else 0) + (V1 if track else 0))
    contact, pen = case.contact_stats() if full else (0, 0.0)
    r_max, r_p99 = case.stretch_residual()
    s = case.solver
    persistent = persistent_options(s)
    rec = {
        "case": (f"{'head' if 'default' in inputs['name'] else 'mesh'}{'' if full else '_' + case.variant}"
                 f"{_schedule_suffix(case)}_x{B}"),
        "variant": case.variant, "constraints": {"full": "stretch+bending+collision+tracking",
                                                 "tracking": "stretch+bending+tracking"}.get(case.variant, "stretch+bending"),
        "mesh": inputs["name"], "hand": inputs["hand"] if full else "none (seeded random initial velocity)",
        "device": str(dev), "device_name": dev.name, "host": platform.node(),
        "warp_version": wp.__version__, "schedule": s.schedule.value, "schedule_requested": case.requested.value,
        "schedule_reason": s.schedule_reason, "method": s.method, "warm_start": s.warm_start, "block_dim": s.block_dim,
        "block_registers": s.block_registers, "block_shared": s.block_shared, "persistent": s.persistent,
        "persistent_lanes": PERSISTENT_LANES if persistent else 0,
        "gather_kind": "shared" if persistent else None, "shared_layout": "element" if persistent else None,
        "gather_shared_tile": s._gather_shared[2] if persistent else None,
        "shared_capsules": persistent["shared_capsules"] if persistent else None,
        "dataflow": persistent["dataflow"] if persistent else None,
        "fast_math": dev.is_cuda and s.schedule in (Schedule.BLOCK, Schedule.PERSISTENT),
        "gather_shared_grid": list(s._gather_shared[0]) if persistent else None,
        "gather_shared_registers": s._gather_shared[1] if persistent else None,
        "decafsim_commit": _commit(),
        "scenes": B, "vertices": V1, "edges": E1, "bends": B1, "colours": m.colour_count,
        "capsules": m.scene_capsule_count, "substeps": S, "iterations": I, "fps": 1.0 / case.dt,
        "frames_per_round": max(1, -(-frames // case.cycle)) * case.cycle, "rounds": rounds,
        "ms_per_frame": ms, "ms_per_frame_min": min(d_ms), "ms_per_frame_samples": d_ms,
        "frames_per_s": 1e3 / ms, "scene_frames_per_s": B * 1e3 / ms,
        "projections_per_s": elem_proj / ms * 1e3,
        "constraint_evals_per_s": all_proj / ms * 1e3,
        "stretch_residual_end": r_max, "stretch_residual_p99_end": r_p99,
        "contact_vertices": contact, "max_penetration_m": pen,
        "build_s": case.build_s, "warmup_s": case.warmup_s,
        "finite": bool(np.isfinite(case.positions()).all()),
    }
    try:
        trace = case.residual_trace()
        rec["residual_trace_first"] = float(trace[0]) if trace.size else float("nan")
        rec["residual_trace_last"] = float(trace[-1]) if trace.size else float("nan")
        rec["residual_trace_len"] = int(trace.size)
    except (AttributeError, TypeError, ValueError) as exc:
        rec["residual_trace_error"] = repr(exc)
    if profile:
        prof = case.launch_profile()
        rec["launches_per_frame"] = sum(v["per_frame"] for k, v in prof.items() if k != "wp.copy")
        rec["launch_profile"] = prof
        if getattr(case, "gpu_kernel_raw", None) is not None:
            rec["gpu_kernel_raw_ms_per_frame"] = case.gpu_kernel_raw
        if any("gpu_ms_per_frame" in v for v in prof.values()):  # busy GPU time; the rest of a frame is gaps
            rec["gpu_kernel_ms_per_frame"] = sum(v.get("gpu_ms_per_frame", 0.0) for v in prof.values())
            top = sorted(prof.items(), key=lambda kv: -kv[1].get("gpu_ms_per_frame", 0.0))[:4]
            print(f"  {rec['case']}: GPU kernel time {rec['gpu_kernel_ms_per_frame']:.3f} ms/frame in "
                  f"{rec['launches_per_frame']:.0f} launches; top: " + ", ".join(
                      f"{k} x{v['per_frame']:.0f} {v.get('gpu_ms_per_frame', 0.0):.3f} ms" for k, v in top), flush=True)
    rl = roofline(edges=E1, bends=B1, vertices=V1, substeps=S, iterations=I, scenes=B,
                  bandwidth=bandwidth or 3.35e12, launches_per_frame=rec.get("launches_per_frame"),
                  seconds_per_launch=launch_s, contact=full, track=track)
    rec["roofline"] = rl
    rec["fraction_of_streamed_roofline"] = rl["streamed"]["ms_per_frame"] / ms
    return rec


def bench_case(inputs, *, scenes, device, substeps=10, iterations=10, fps=50.0, frames=10, rounds=5,
               schedule="auto", newton=True, profile=True, bandwidth=None, launch_s=None,
               variants=("full", "stretch_bend"), warm_start=False):
    """One scene count: each decafsim schedule (a comma list or a list) x variant and Newton, interleaved ``rounds``
    times.

    Returns one JSON record per variant (ms are medians over rounds; ``*_samples`` hold
    every round); each carries the same Newton timing and its ratio newton / decafsim.
    """
    dev = wp.get_device(device)
    cases = [DecafCase(inputs, scenes=scenes, device=dev, substeps=substeps, iterations=iterations, fps=fps,
                       schedule=sch, variant=v, warm_start=warm_start) for sch in parse_schedules(schedule) for v in variants]
    peer = newton_peer(inputs, scenes=scenes, device=dev, substeps=substeps, iterations=iterations,
                       fps=fps) if newton else None
    d_ms, n_ms = [[] for _ in cases], []
    for _ in range(rounds):
        for k, case in enumerate(cases):
            d_ms[k].append(case.run(frames))
        if peer is not None:
            n_ms.append(peer.run(frames))
    nms = _median(n_ms) if peer is not None else float("nan")
    records = []
    for case, samples in zip(cases, d_ms):
        rec = _record(case, inputs, samples, frames=frames, rounds=rounds, profile=profile, bandwidth=bandwidth,
                      launch_s=launch_s)
        rec.update({
            "newton_ms_per_frame": nms, "newton_ms_per_frame_samples": n_ms,
            "newton_frames_per_s": 1e3 / nms, "newton_scene_frames_per_s": scenes * 1e3 / nms,
            "ratio": nms / rec["ms_per_frame"],
            "newton_ms_per_frame_min": min(n_ms) if n_ms else float("nan"),
            "ratio_min": (min(n_ms) if n_ms else float("nan")) / rec["ms_per_frame_min"],
        })
        if peer is not None:
            rec.update(peer.info())
            rec["newton_projections_per_s"] = substeps * iterations * scenes * (
                rec["newton_springs"] + rec["newton_bending_edges"]) / nms * 1e3
            rec["newton_stretch_residual_end"], rec["newton_stretch_residual_p99_end"] = peer.stretch_residual()
            rec["newton_finite"] = bool(np.isfinite(peer.positions()).all())
        records.append(rec)
    return records


def _print(rec):
    print(f"{rec['case']:>24s} {rec['device']:>7s} B={rec['scenes']:<5d} V={rec['vertices']} "
          f"{rec['ms_per_frame']:9.3f} ms/frame ({rec['scene_frames_per_s']:10.1f} scene-frames/s, "
          f"{rec['projections_per_s'] / 1e6:8.1f} M proj/s, residual max {rec['stretch_residual_end']:.2e} "
          f"p99 {rec['stretch_residual_p99_end']:.2e}, contacts {rec['contact_vertices']}) | Newton "
          f"{rec['newton_ms_per_frame']:9.3f} ms/frame (p99 {rec.get('newton_stretch_residual_p99_end', float('nan')):.2e})"
          f" -> ratio {rec['ratio']:.2f}x (best-of-rounds {rec['ratio_min']:.2f}x)", flush=True)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--mesh", help="inputs npz from --export (warp + numpy path); default: default assets")
    p.add_argument("--synthetic", type=int, metavar="SUBDIV", help="use an icosphere ellipsoid head instead")
    p.add_argument("--export", metavar="NPZ", help="write the inputs to NPZ and exit")
    p.add_argument("--device", default="cpu")
    p.add_argument("--scenes", default=None, help="comma list; default 1 on CPU, 1,64,256,1024 on CUDA")
    p.add_argument("--substeps", type=int, default=10)
    p.add_argument("--iterations", type=int, default=10)
    p.add_argument("--fps", type=float, default=50.0)
    p.add_argument("--frames", type=int, default=10, help="frames per timed round (whole hand cycles)")
    p.add_argument("--rounds", type=int, default=5, help="interleaved decafsim / Newton rounds")
    p.add_argument("--schedule", default="auto",
                   help="comma list of the solver's schedules (decafsim.solvers.Schedule): auto (the solver's choice), "
                        "sequential (CPU Gauss-Seidel), coloured (a launch per colour), block (CUDA: one block per scene), "
                        "jacobi (two launches per iteration), persistent (CUDA: Jacobi in one launch per frame)")
    p.add_argument("--variants", default="full,stretch_bend",
                   help="full (stretch+bending+collision+tracking, hand cycle), stretch_bend (Newton's problem) and/or "
                        "tracking (stretch_bend with the tracking constraint)")
    p.add_argument("--warm-start", action="store_true",
                   help="SolverXPBD(warm_start=True): multipliers kept across substeps and frames")
    p.add_argument("--no-newton", action="store_true")
    p.add_argument("--no-profile", action="store_true")
    p.add_argument("--probe", action="store_true", help="measure copy bandwidth and graph launch time first")
    p.add_argument("--json", help="write the list of records here")
    p.add_argument("--check-cpu", metavar="JSON", help="on CUDA: compare 1 scene against the CPU path, write JSON")
    a = p.parse_args(argv)
    if hasattr(wp.config, "log_level"):
        wp.config.log_level = wp.LOG_WARNING
    wp.config.quiet = True
    wp.init()
    if a.mesh:
        inputs = load_inputs(a.mesh)
    elif a.synthetic is not None:
        inputs = synthetic_inputs(subdivisions=a.synthetic)
    else:
        inputs = default_inputs()
    if a.export:
        save_inputs(a.export, inputs)
        print(f"wrote {a.export}: {len(inputs['V'])} vertices, {len(inputs['F'])} faces, hand: {inputs['hand']}")
        return []
    dev = wp.get_device(a.device)
    scenes = [int(s) for s in (a.scenes or ("1,64,256,1024" if dev.is_cuda else "1")).split(",")]
    probes = device_probes(dev) if a.probe else {}
    if probes:
        print(f"probe {dev}: copy {probes['copy_bytes_per_s'] / 1e9:.0f} GB/s, "
              f"{probes['seconds_per_graph_launch'] * 1e6:.2f} us per graph launch", flush=True)
    records = []
    for B in scenes:
        for rec in bench_case(inputs, scenes=B, device=dev, substeps=a.substeps, iterations=a.iterations, fps=a.fps,
                              frames=a.frames, rounds=a.rounds, schedule=a.schedule, newton=not a.no_newton,
                              profile=not a.no_profile, launch_s=probes.get("seconds_per_graph_launch"),
                              variants=a.variants.split(","), warm_start=a.warm_start):
            rec.update({f"probe_{k}": v for k, v in probes.items()})
            records.append(rec)
            _print(rec)
        if a.json:  # rewrite after every case: a killed run keeps what it measured
            os.makedirs(os.path.dirname(os.path.abspath(a.json)), exist_ok=True)
            with open(a.json, "w") as f:
                json.dump(records, f, indent=1)
    if a.check_cpu and dev.is_cuda:
        check = device_consistency(inputs, dev, substeps=a.substeps, iterations=a.iterations, fps=a.fps,
                                   schedule=a.schedule.split(",")[0])
        print(f"CPU {check['cpu_schedule']} vs {dev} {check['schedule']} after {check['frames']} frames: max |dq| "
              f"{check['max_abs_diff_m']:.3e} m (largest displacement {check['max_displacement_m']:.3e} m)")
        with open(a.check_cpu, "w") as f:
            json.dump(check, f, indent=1)
    return records


if __name__ == "__main__":
    main()
