"""SolverVolumetric on CUDA vs CPU: paths, materials, batching, capture, determinism, Tape gradients.

Run on the GPU machine from the repository root (benchmarks/gpu/README.md); writes
``$OUT/check_volumetric_gpu.json``. Scene: a 40 x 30 x 12 mm tissue block of 864 tets on a
rigid base, a sphere (capsule with a = b) pressed 3 mm into its top over 6 frames. Per schedule
(COLOURED: Gauss-Seidel colour launches; JACOBI; PERSISTENT, JACOBI's passes in one launch, whose CPU reference
is the same kernel in one thread, as CUDA runs it by default (a thread per moving tet, its data in registers, 8 lanes
per skin point) and ``persistent-strided``, its grid-stride tet loop with one lane per skin point; BLOCK, that
kernel with a block per scene) and material the largest
|q_cuda - q_cpu| [m] (CPU: the same schedule) beside the CPU's own change for a 1e-9 m shift of the
sphere (what the press amplifies rounding to), and whether two CUDA runs are bitwise equal; a
3-scene batch on CUDA vs each scene alone (COLOURED, PERSISTENT and BLOCK); a captured frame vs eager (each); the Tape gradients
d loss / d E (per tet) and d loss / d capsule translation, CUDA vs CPU. Timings belong to
bench_volumetric.py. ``CHECK_DEVICE=cpu`` runs the script's logic here.
"""

import json
import os
import sys
import time

import numpy as np
import warp as wp

wp.config.log_level = wp.LOG_WARNING

from decafsim.solvers import SolverVolumetric  # noqa: E402
from decafsim.sim.volumetric import VolumetricBuilder, VolumetricHead  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "tests"))
from shapes import CHECK_BLOCK_YOUNGS, check_block  # noqa: E402  (tests/shapes.py)

OUT = os.environ.get("OUT", "/tmp")
GPU = os.environ.get("CHECK_DEVICE", "cuda:0")
RADIUS = 0.005  # sphere radius [m]
# The stable Neo-Hookean pair holds still on this block only at 1 ms steps or less (docs/volumetric.md,
# benchmarks/probe_volumetric_rest.py): at 5 substeps a 1e-9 m shift of the sphere changes the CPU result
# by 0.7 mm (Gauss-Seidel) to 3 mm (Jacobi), at 20 by 3e-8 m, so only there does CUDA vs CPU mean anything.
STABLE_SUBSTEPS = {"corotated": 5, "neohookean": 20}
DT = 0.02


P, T, BASE, TOP, STIFFNESS = check_block()
HEAD = VolumetricHead.from_tets(P, T, kinematic=BASE, skin_V=P[TOP], skin_F=np.zeros((0, 3), np.int64),
                                youngs_modulus=CHECK_BLOCK_YOUNGS, tet_stiffness=STIFFNESS)
CENTRES = np.array([[0.02, 0.015, 0.012 + RADIUS], [0.012, 0.01, 0.012 + RADIUS], [0.028, 0.02, 0.012 + RADIUS]])
W = np.random.default_rng(4).normal(size=(len(TOP), 3)).astype(np.float32)


def sphere_at(centres, f, frames, shift=np.zeros(3)):
    d = 0.003 * min(1.0, (f + 1) / frames)
    a = (np.asarray(centres) + shift - [0.0, 0.0, d]).astype(np.float32)
    return a, a, np.full((len(a), 2), RADIUS, np.float32)


def press(device, centres, *, schedule="coloured", material="corotated", frames=6, capture=False, substeps=5):
    """Final node positions [B * N, 3] and skin positions [B, S, 3] after the press."""
    b = VolumetricBuilder(gravity=(0.0, 0.0, -9.81))
    b.add_head(HEAD)
    b.add_hand(1, smooth=1e-4)
    if len(centres) > 1:
        b.replicate(len(centres))
    m = b.finalize(device)
    sa, sb, c = m.state(), m.state(), m.control()
    strided = schedule == "persistent-strided"
    solver = SolverVolumetric(m, substeps=substeps, iterations=5, schedule="persistent" if strided else schedule,
                              material=material, damping=5.0)
    if strided:  # the kernel variant of more moving tets than threads, and the serial skin contact
        solver._persistent_one_tet, solver._persistent_lanes = False, 1
    for f in range(frames):
        c.set_hand(*sphere_at(centres, f, frames))
        if capture and f == frames - 1:
            with wp.ScopedCapture(device=device) as cap:
                solver.step(sa, sb, c, DT)
            sb.q.zero_()
            wp.capture_launch(cap.graph)
        else:
            solver.step(sa, sb, c, DT)
        sa, sb = sb, sa
    wp.synchronize_device(device)
    return sa.q.numpy().copy(), m.skin_positions(sa).reshape(len(centres), -1, 3)


def taped(device, material="corotated", frames=3):
    """Loss sum(W . skin) after a taped rollout, d loss / d E [per tet] and d loss / d translation [3]."""
    b = VolumetricBuilder(gravity=(0.0, 0.0, -9.81))
    b.add_head(HEAD)
    b.add_hand(1, friction_static=0.0, friction_kinetic=0.0, smooth=1e-3)
    m = b.finalize(device, requires_grad=True)
    controls = [m.control() for _ in range(frames)]
    for k, c in enumerate(controls):
        c.set_hand(*sphere_at(CENTRES[:1], k - 1, frames), teleport=True)
        c.set_hand(*sphere_at(CENTRES[:1], k, frames))
    solver = SolverVolumetric(m, substeps=4, iterations=4, material=material, tape_frames=frames)
    states = [m.state() for _ in range(frames + 1)]
    skin = wp.zeros(m.skin_count, dtype=wp.vec3, device=device, requires_grad=True)
    tape = wp.Tape()
    with tape:
        for k in range(frames):
            solver.step(states[k], states[k + 1], controls[k], DT)
        m.skin_positions(states[frames], out=skin)
    tape.backward(grads={skin: wp.array(W, dtype=wp.vec3, device=device)})
    translation = sum(a.grad.numpy() for c in controls for a in (c.capsule_a0, c.capsule_b0, c.capsule_a1, c.capsule_b1))
    return float(np.sum(skin.numpy() * W)), m.youngs_modulus_grad()[0], translation.sum(axis=0)


def rel(a, b):
    return float(np.abs(np.asarray(a) - np.asarray(b)).max() / max(np.abs(np.asarray(b)).max(), 1e-30))


def main():
    t0 = time.perf_counter()
    wp.init()
    R = {"device": wp.get_device(GPU).name, "tets": int(len(T)), "nodes": int(len(P)), "paths": {}}
    for schedule in ("coloured", "jacobi", "persistent", "persistent-strided", "block"):
        for material in ("corotated", "neohookean"):
            n = STABLE_SUBSTEPS[material]
            cpu, skin_cpu = press("cpu", CENTRES[:1], schedule=schedule, material=material, substeps=n)
            shifted, _ = press("cpu", CENTRES[:1] + 1e-9, schedule=schedule, material=material, substeps=n)
            gpu, skin_gpu = press(GPU, CENTRES[:1], schedule=schedule, material=material, substeps=n)
            again, _ = press(GPU, CENTRES[:1], schedule=schedule, material=material, substeps=n)
            phi = np.linalg.norm(skin_gpu[0] - sphere_at(CENTRES[:1], 5, 6)[0][0], axis=1) - RADIUS
            R["paths"][f"{schedule}/{material}"] = {
                "substeps": n, "cpu_change_for_1e-9_m_sphere_shift_m": float(np.abs(shifted - cpu).max()),
                "max_abs_diff_m": float(np.abs(gpu - cpu).max()), "bitwise_deterministic": bool(np.array_equal(gpu, again)),
                "max_displacement_m": float(np.abs(skin_gpu[0] - P[TOP]).max()), "min_sphere_distance_m": float(phi.min())}
            print(schedule, material, R["paths"][f"{schedule}/{material}"], flush=True)
    for schedule, tag in (("coloured", ""), ("persistent", "_persistent"), ("block", "_block")):
        _, batch = press(GPU, CENTRES, schedule=schedule)
        R[f"batch_vs_alone{tag}_m"] = max(float(np.abs(batch[k] - press(GPU, CENTRES[k:k + 1], schedule=schedule)[1][0]).max())
                                          for k in range(3))
        eager, _ = press(GPU, CENTRES[:1], schedule=schedule)
        captured, _ = press(GPU, CENTRES[:1], capture=True, schedule=schedule)
        R[f"capture_vs_eager{tag}_m"] = float(np.abs(captured - eager).max())
        print(schedule, "batch", R[f"batch_vs_alone{tag}_m"], "capture", R[f"capture_vs_eager{tag}_m"], flush=True)
    lc, ec, tc = taped("cpu")
    lg, eg, tg = taped(GPU)
    R["grad"] = {"loss_cpu": lc, "loss_gpu": lg, "dE_rel_diff": rel(eg, ec), "dtranslation_rel_diff": rel(tg, tc),
                 "dtranslation_cpu": tc.tolist(), "dtranslation_gpu": tg.tolist(), "dE_norm_cpu": float(np.linalg.norm(ec))}
    print("grad", R["grad"], flush=True)
    R["seconds"] = round(time.perf_counter() - t0, 1)
    with open(os.path.join(OUT, "check_volumetric_gpu.json"), "w") as f:
        json.dump(R, f, indent=1)


if __name__ == "__main__":
    main()
