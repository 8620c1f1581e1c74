"""SolverVolumetric's persistent Jacobi frame (Schedule.PERSISTENT, kernels/xpbd_tet_persistent.py) run in one CPU
thread, its reference: the JACOBI launches' iteration in every phase (a batched finger press with friction, the
check block under gravity in both materials), only the moving tets swept, and the settings it refuses. CUDA against
this reference: benchmarks/gpu/check_volumetric.py."""

import os
import sys

import numpy as np
import pytest
import warp as wp
from shapes import CHECK_BLOCK_YOUNGS, check_block, finger_press

from decafsim.errors import SolverError
from decafsim.sim.volumetric import VolumetricBuilder, VolumetricHead
from decafsim.solvers import Schedule, SolverVolumetric
from decafsim.solvers.volumetric.persistent import (BLOCK_MAX_THREADS, BLOCK_THREADS, PERSISTENT_MAX_THREADS,
                                                    persistent_fit, persistent_grid)

wp.config.log_level = wp.LOG_WARNING


def _head(kinematic_below):
    P, T, base, top, s = check_block()
    kinematic = base if kinematic_below is None else P[:, 2] < kinematic_below
    E0, E1 = CHECK_BLOCK_YOUNGS
    return P, T, VolumetricHead.from_tets(P, T, kinematic=kinematic, skin_V=P[top], skin_F=np.zeros((0, 3), np.int64),
                                          youngs_modulus=E0 ** (1 - s) * E1 ** s, poisson_ratio=0.45)


def test_finger_press_equals_the_jacobi_launches_in_a_batch():
    """Two scenes pressed 2 mm and slid by three-capsule fingers with friction: the one-thread persistent kernel
    (grid-stride phases, constant tet counts, warm-started rotations, the substep's capsules with cull spheres)
    ends where the JACOBI launches do, with the same skin points in contact (measured 7.5 nm apart after 3.4 mm;
    1e-7 m is ~30 float32 steps of the block's 30 mm coordinates)."""
    P, _, head = _head(None)
    solver, x, contact = finger_press(head, "persistent")
    assert solver.schedule is Schedule.PERSISTENT and solver._persistent_grid == (1, 1)
    _, x_ref, contact_ref = finger_press(head, "jacobi")
    moved = np.abs(x_ref - np.tile(P, (2, 1))).max()
    assert moved > 1.5e-3 and (contact_ref.sum(axis=1) >= 3).all(), (
        f"setup: the presses should move the block ~2 mm with several points in contact: {moved * 1e3:.3f} mm, "
        f"{contact_ref.sum(axis=1)} in contact")
    err = np.abs(x - x_ref).max()
    assert err < 1e-7, f"persistent vs jacobi finger press differ by {err * 1e9:.2f} nm (moved {moved * 1e3:.3f} mm)"
    assert np.array_equal(contact, contact_ref), f"contact flags differ: {contact.sum(axis=1)} vs {contact_ref.sum(axis=1)}"


def test_block_runs_each_scene_in_its_block_with_the_grid_kernels_bits():
    """BLOCK (one block per scene, block barriers; on the CPU one thread per scene) on the batched finger press ends
    on the bits of the whole-grid kernel and its contact flags: each scene's moving tets are its block's, in their
    order within the scene, so every node sums its tets' corrections in the same order."""
    _, _, head = _head(None)
    solver, x, contact = finger_press(head, "block")
    _, x_grid, contact_grid = finger_press(head, "persistent")
    assert solver.schedule is Schedule.BLOCK and solver._persistent_grid == (2, 1), solver._persistent_grid
    m = solver.model
    moving, start = solver._moving.numpy(), solver._moving_start.numpy()
    assert start.tolist() == [0, solver.moving_tet_count // 2, solver.moving_tet_count], start
    assert (m.tet_scene[moving[:start[1]]] == 0).all() and (m.tet_scene[moving[start[1]:]] == 1).all()
    grid_moving = SolverVolumetric(m, schedule="persistent")._moving.numpy()
    assert np.array_equal(np.sort(moving), np.sort(grid_moving)), "BLOCK sweeps other tets than the grid kernel"
    err = np.abs(x - x_grid).max()
    assert err == 0.0, f"BLOCK vs the grid kernel: {err * 1e9:.3f} nm apart"
    assert np.array_equal(contact, contact_grid) and contact.sum() >= 6, contact.sum(axis=1)


@pytest.mark.parametrize("material, substeps", [("corotated", 10), ("neohookean", 25)])
def test_gravity_sag_equals_the_jacobi_launches_and_skips_static_tets(material, substeps):
    """The check block on its two lowest node layers under gravity, no hand: the kernel's predict / tets / apply /
    finish phases give the JACOBI launches' nodes (measured: the same bits for the stable Neo-Hookean pair, 3.7 nm
    for the warm-started corotated rotations, on a ~55 um sag), sweeping only the tets with a free node."""
    P, T, head = _head(0.0041)
    out = {}
    for schedule in ("persistent", "jacobi"):
        b = VolumetricBuilder(gravity=(0.0, 0.0, -9.81))
        b.add_head(head)
        m = b.finalize("cpu")
        solver = SolverVolumetric(m, substeps=substeps, iterations=10, damping=10.0, schedule=schedule, material=material)
        sa, sb, c = m.state(), m.state(), m.control()
        for _ in range(10):
            solver.step(sa, sb, c, 0.02)
            sa, sb = sb, sa
        out[schedule] = sa.q.numpy().astype(np.float64)
        if schedule == "persistent":
            moving = (m.inv_mass.numpy()[T] > 0.0).any(axis=1)
            assert solver.moving_tet_count == moving.sum() < len(T), (solver.moving_tet_count, moving.sum(), len(T))
            at = np.bincount(T[moving].ravel(), minlength=len(P))
            assert np.array_equal(solver._tets_at.numpy(), at), "tets_at is not the moving tets' count per node"
    sag = np.abs(out["jacobi"] - P).max()
    assert 2e-5 < sag < 5e-4, f"setup: the block should sag tens of um, sagged {sag * 1e6:.2f} um"
    err = np.abs(out["persistent"] - out["jacobi"]).max()
    assert err < 2e-8, f"{material}: persistent vs jacobi sag differ by {err * 1e9:.2f} nm (sag {sag * 1e6:.2f} um)"


def test_persistent_refuses_a_differentiable_model_and_bad_block_sizes():
    """A differentiable model has no persistent path (it is forward only); the block size must be a warp multiple
    in [32, 256] (larger blocks need not launch at the kernel's registers; BLOCK's, capped at 128 registers, in
    [32, 512]); lanes per skin point a power of two up to a warp: one-line SolverErrors naming what to use."""
    _, _, head = _head(None)
    b = VolumetricBuilder()
    b.add_head(head)
    with pytest.raises(SolverError, match="not differentiable.*'coloured' or 'jacobi'"):
        SolverVolumetric(b.finalize("cpu", requires_grad=True), schedule="persistent")
    m = b.finalize("cpu")
    for bad in (16, 100, 288, 640, 2048, 64.0, True):
        with pytest.raises(SolverError, match=r"persistent_threads must be a multiple of 32 in \[32, 256\]"):
            SolverVolumetric(m, schedule="persistent", persistent_threads=bad)
    for bad in (16, 100, 544, 1024):  # BLOCK's register cap launches up to 512
        with pytest.raises(SolverError, match=r"persistent_threads must be a multiple of 32 in \[32, 512\]"):
            SolverVolumetric(m, schedule="block", persistent_threads=bad)
    assert SolverVolumetric(m, schedule="block", persistent_threads=512).schedule is Schedule.BLOCK
    for bad in (0, 3, 64, 8.0, True):
        with pytest.raises(SolverError, match=r"persistent_lanes must be a power of two in \[1, 32\]"):
            SolverVolumetric(m, schedule="persistent", persistent_lanes=bad)


@pytest.mark.parametrize("work, sms", [(23_824, 132), (23_824, 78), (1_000, 132), (6_099_000, 132), (1, 132)])
def test_persistent_grid_keeps_one_block_per_sm_and_covers_the_work(work, sms):
    """The CUDA grid (host arithmetic): at most one block per SM (all resident, the grid barriers' premise), blocks a
    warp multiple of at least 64 threads and at most PERSISTENT_MAX_THREADS, one item per thread wherever the SMs
    hold that many (the default head's 23,824 moving tets on an H100's 132 SMs: 125 blocks of 192), and an explicit
    block size kept."""
    blocks, threads = persistent_grid(work, sms)
    assert 1 <= blocks <= sms and threads % 32 == 0 and 64 <= threads <= PERSISTENT_MAX_THREADS, (blocks, threads)
    assert blocks * threads >= min(work, sms * PERSISTENT_MAX_THREADS), (work, blocks, threads)
    assert (blocks - 1) * threads < work, f"a whole block without work: {blocks} x {threads} for {work}"
    if (work, sms) == (23_824, 132):
        assert (blocks, threads) == (125, 192), (blocks, threads)
    assert persistent_grid(work, sms, 128)[1] == 128


@pytest.mark.parametrize("profile, one_tet, block", [(False, False, False), (True, False, False), (False, True, False),
                                                     (True, True, False), (False, False, True), (True, False, True)])
def test_cuda_build_fits_one_block_per_sm(profile, one_tet, block):
    """The kernel as CUDA runs it (fast math; with and without the phase timers; with the tets' data in registers or
    read per pass; a grid or a block per scene) compiles for sm_90 with NVRTC on this driverless machine, and its
    registers let a block of PERSISTENT_MAX_THREADS launch, so one block per SM is resident (a block left waiting
    would time out the grid barriers), and BLOCK's largest block of 512."""
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), os.pardir, "benchmarks", "gpu"))
    from kernel_registers import blocks_per_sm, cubin_registers

    from decafsim.kernels.xpbd_tet_persistent import persistent_kernel

    kernel = persistent_kernel(fast_math=True, profile=profile, one_tet=one_tet, block=block)
    counts = {k: v for k, v in cubin_registers(kernel.module).items() if k.endswith("_cuda_kernel_forward")}
    name = ("solve_volumetric_persistent_fastmath" + ("_profile" if profile else "") + ("_one_tet" if one_tet else "")
            + ("_block" if block else ""))
    assert len(counts) == 1 and next(iter(counts)).startswith(name), sorted(counts)
    regs = next(iter(counts.values()))
    assert blocks_per_sm(regs, PERSISTENT_MAX_THREADS) >= 1, f"{regs} registers: no block of {PERSISTENT_MAX_THREADS}"
    if block:  # the register cap launches BLOCK's largest block (its default)
        assert BLOCK_THREADS <= BLOCK_MAX_THREADS and blocks_per_sm(regs, BLOCK_MAX_THREADS) >= 1, (
            f"{regs} registers: no block of {BLOCK_MAX_THREADS}")


def test_profile_frame_steps_the_frame_and_refuses_other_schedules():
    """profile_frame runs the profiling kernel's frame (on the CPU its cycle counters read 0): the same nodes as a
    plain step, [blocks, PROFILE_SLOTS] cycles; another schedule is refused in one line."""
    from decafsim.kernels.xpbd_tet_persistent import PROFILE_SLOTS

    _, _, head = _head(0.0041)
    b = VolumetricBuilder(gravity=(0.0, 0.0, -9.81))
    b.add_head(head)
    m = b.finalize("cpu")
    solver = SolverVolumetric(m, substeps=4, iterations=4, schedule="persistent")
    sa, sb, sc, c = m.state(), m.state(), m.state(), m.control()
    cycles = solver.profile_frame(sa, sb, c, 0.02)
    solver.step(sa, sc, c, 0.02)
    assert cycles.shape == (1, PROFILE_SLOTS) and not cycles.any(), cycles
    assert np.array_equal(sb.q.numpy(), sc.q.numpy()), "the profiling frame moved the nodes differently"
    with pytest.raises(SolverError, match="profile_frame times the persistent kernel"):
        SolverVolumetric(m, schedule="jacobi").profile_frame(sa, sb, c, 0.02)


def test_auto_fit_counts_the_largest_phase_of_every_scene():
    """AUTO's persistent test (persistent_fit): the check block's largest phase is its 864 moving tets per scene
    (more than its 252 nodes and its skin points), so one scene fits 4 SMs x 256 threads and five scenes do not, and
    the reason names the counts."""
    _, T, head = _head(None)
    for scenes, fits in ((1, True), (5, False)):
        b = VolumetricBuilder()
        b.add_head(head)
        if scenes > 1:
            b.replicate(scenes)
        model = b.finalize("cpu")
        got, why = persistent_fit(model, 4)
        assert got is fits and f"{scenes * len(T):,} items" in why and "4 SMs" in why, (scenes, got, why)
        assert persistent_fit(model, 4, 64)[0] is False, "64-thread blocks on 4 SMs hold 256 items, not 864"


def test_a_timed_out_barrier_is_reported_once_by_the_next_check():
    """The flag a timed-out grid barrier leaves (sync[2], set by the kernel's blocks; a CPU thread never waits, so it
    is set here by hand) survives later frames, makes check() raise a one-line SolverError naming the cause and the
    schedule to use, and is cleared by that report."""
    _, _, head = _head(None)
    b = VolumetricBuilder()
    b.add_head(head)
    m = b.finalize("cpu")
    solver = SolverVolumetric(m, substeps=2, iterations=2, schedule="persistent", check_finite=False)
    sa, sb, c = m.state(), m.state(), m.control()
    solver._sync.assign(np.array([0, 0, 1], np.int32))
    solver.step(sa, sb, c, 0.02)  # a later frame zeroes only its own arrivals and flag
    with pytest.raises(SolverError, match="grid barrier timed out.*schedule='jacobi'"):
        solver.check(sb)
    solver.check(sb)  # reported once
