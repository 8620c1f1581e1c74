"""The CUDA builds of the persistent Jacobi kernel (warp shuffles, grid barrier, tagged positions) and the block
kernel, without a GPU.

Warp's NVRTC compiles the modules for sm_90 on this driverless machine; the cubin's register count says whether
the blocks that :func:`decafsim.solvers.xpbd.launch.persistent_layout` lays out for the default head are all
resident at once, which the persistent kernel needs (a block left waiting would time out), and whether the block
kernel's register caps give the blocks per SM they are chosen for.
"""

import os
import sys
import tempfile

import numpy as np
import pytest
import warp as wp

sys.path.insert(0, os.path.join(os.path.dirname(__file__), os.pardir, "benchmarks", "gpu"))
from kernel_registers import blocks_per_sm, cubin_registers as _cubin_registers  # noqa: E402


def test_blocks_per_sm_follows_the_drivers_limits():
    # measured on an H100 (cuFuncGetAttribute MAX_THREADS_PER_BLOCK): 104 registers -> 512 threads, 96 -> 640, 64 -> 1,024
    got = [blocks_per_sm(104, 512), blocks_per_sm(104, 608), blocks_per_sm(96, 640), blocks_per_sm(64, 1024)]
    assert got == [1, 0, 1, 1], got


@pytest.mark.parametrize("threads, tile, contact, dataflow, profile, warm, name", [
    (192, 544, True, 128, False, False, "solve_frame_shared_t192_s544_c_dataflow128"),
    (192, 544, True, 0, False, False, "solve_frame_shared_t192_s544_c"),
    (192, 544, False, 0, False, False, "solve_frame_shared_t192_s544"),
    (192, 544, True, 128, True, False, "solve_frame_shared_t192_s544_c_profile_dataflow128"),
    (192, 544, True, 128, False, True, "solve_frame_shared_t192_s544_c_dataflow128_warm")])
def test_shared_kernel_compiles_for_sm90_within_its_blocks_cap(threads, tile, contact, dataflow, profile, warm, name):
    """kernels/xpbd_gather_shared.py as the solver builds it for the default head on an H100 (the element layout's
    128 blocks of 192 threads, a tile of 544 incidences, 4 lanes, uncapped at register_cap's share; the acquire /
    release grid barrier and CUDA's fast math): the dataflow form (tagged positions, kernels/tagged_positions.py)
    with the contact's capsules and hand tables in shared memory, the grid-barrier form the solver runs while it
    records the residual, the form reading the contact tables from global memory (a model with more capsules,
    hands or scenes), the dataflow form with per-warp cycle counters (benchmarks/gpu/phase_profile.py) and the
    dataflow form with warm-started multipliers; its registers must let the block launch."""
    from decafsim.kernels.xpbd_gather_shared import shared_kernel
    from decafsim.solvers.xpbd.launch import register_cap

    cap = register_cap(threads)
    kernel = shared_kernel(threads, tile, cap if cap < 255 else None, contact, profile=profile, dataflow=dataflow,
                           warm_start=warm)
    counts = {k: v for k, v in _cubin_registers(kernel.module).items() if k.endswith("_cuda_kernel_forward")}
    assert len(counts) == 1 and next(iter(counts)).startswith(name), sorted(counts)
    regs = next(iter(counts.values()))
    assert regs <= cap and blocks_per_sm(regs, threads) >= 1, (
        f"{regs} registers (cap {cap}): {blocks_per_sm(regs, threads)} blocks per SM")


def test_block_kernel_caps_fit_the_blocks_per_sm_they_are_chosen_for():
    """decafsim.solvers.xpbd.launch.block_register_cap: the default block kernel (positions in shared memory) uncapped fits one
    block of 256 threads per SM (so above one scene per SM it is capped), the two caps 2 and 3 (sm_90 build, with
    CUDA's fast math as the solver builds it on CUDA, and without)."""
    from decafsim.kernels import xpbd_block as kb
    from decafsim.solvers.xpbd.launch import block_register_cap

    for fast_math in (True, False):
        got = {}
        for scenes in (132, 264, 1024):
            cap = block_register_cap(scenes, 132)
            kernel = kb.block_kernel(kb.shared_capacity_for(4980), cap, fast_math=fast_math)
            counts = {k: v for k, v in _cubin_registers(kernel.module).items() if k.endswith("_cuda_kernel_forward")}
            assert len(counts) == 1 and ("_fastmath" in next(iter(counts))) == fast_math, sorted(counts)
            got[scenes] = blocks_per_sm(next(iter(counts.values())), 256)
        assert got[264] >= 2 and got[1024] >= 3 and got[132] >= 1, (
            f"blocks of 256 threads per SM by scene count (fast math {fast_math}): {got}")


def _arg_matches(arg_type, value):
    """Whether ``value`` is what a kernel parameter of ``arg_type`` takes (the checks Warp's launch makes)."""
    if wp.types.is_array(arg_type):
        return isinstance(value, wp.array) and value.dtype == arg_type.dtype and value.ndim == arg_type.ndim
    if isinstance(arg_type, type) and isinstance(value, arg_type):
        return True
    if arg_type in (int, wp.int32, wp.uint64):
        return isinstance(value, (int, np.integer)) and not isinstance(value, bool)
    if arg_type in (float, wp.float32):
        return isinstance(value, (int, float, np.integer, np.floating))
    length = getattr(arg_type, "_length_", None)
    return length is not None and len(value) == length


@pytest.mark.parametrize("record_residual, warm", [(False, False), (True, False), (False, True)])
def test_shared_kernel_launch_arguments_match_its_signature(monkeypatch, record_residual, warm):
    """The solver's launch of the shared-memory persistent kernel passes, in order, one value of the
    right type per parameter (a mismatch is an error only at launch, on a GPU). The step runs on CPU
    with the kernel layout an H100 would get (the solver set up as PERSISTENT would be on CUDA) and
    ``wp.launch`` recorded instead of executed. Warm-started, the kernel reads and writes the output state's
    multipliers (the input state's copied there first) with the solver's gain."""
    from decafsim.sim.scene import SceneBuilder
    from decafsim.solvers import SolverXPBD
    from decafsim.solvers.xpbd.launch import persistent_layout, vertex_incidences
    from shapes import grid

    V, F = grid(24, 24, 0.002)
    b = SceneBuilder()
    b.add_head(V, F, stiffness=0.5, pinned=np.arange(len(V)) < 24, track_weight=0.1)
    b.add_hand(2)
    m = b.finalize("cpu")
    solver = SolverXPBD(m, schedule="jacobi", record_residual=record_residual, warm_start=warm)  # PERSISTENT: CUDA only
    start, code = vertex_incidences(m.elem_idx_host, m.vertex_count)
    solver._layout = persistent_layout(m.elem_idx_host, start, code, m.rest_q.numpy(), m.scene_vertex_start.numpy(),
                                       sm_count=132)
    assert solver._layout is not None, "setup: the sheet should fit the shared kernel's layout"
    solver._persistent_setup()
    solver.persistent = True
    launches = []
    monkeypatch.setattr(wp, "launch", lambda kernel, dim=None, inputs=(), outputs=(), **kw: launches.append(
        (kernel, list(inputs) + list(outputs))))
    c = m.control()
    c.set_hand([[0.02, 0.01, 0.02], [0.02, 0.02, 0.02]], [[0.02, 0.02, 0.02], [0.02, 0.03, 0.02]], [[0.005, 0.005]] * 2)
    solver.check_finite = False
    state_in, state_out = m.state(), m.state()
    state_in.multipliers.fill_(wp.vec2(0.5, -0.25))
    solver.step(state_in, state_out, c, 0.02)
    shared = [(k, v) for k, v in launches if k.key.startswith("solve_frame_shared")]
    assert len(shared) == 1, f"one shared-kernel launch per frame, got {[k.key for k, _ in launches]}"
    kernel, values = shared[0]
    args = kernel.adj.args
    assert len(values) == len(args), f"{len(values)} values for {len(args)} parameters of {kernel.key}"
    bad = [(a.label, a.type, type(v).__name__ if not isinstance(v, wp.array) else f"array {v.dtype.__name__}")
           for a, v in zip(args, values) if not _arg_matches(a.type, v)]
    assert not bad, f"{kernel.key}: mismatched parameters {bad[:6]}"
    names = [a.label for a in args]
    got = dict(zip(names, values))
    assert got["elem_inv_mass"] is m.split_inv_mass and got["inv_mass"] is m.inv_mass, \
        "the elements take the split inverse masses, the vertices their own"
    assert kernel.key.endswith("_warm") == warm and ("_dataflow" in kernel.key) != record_residual, kernel.key
    if warm:
        assert got["lam_io"] is state_out.multipliers and got["lam_track"] is state_out.track_multipliers
        assert got["warm_gain"] == solver.warm_start_gain
        assert np.array_equal(state_out.multipliers.numpy(), state_in.multipliers.numpy()), \
            "the input state's multipliers are the kernel's start"
    else:
        assert got["lam_io"] is solver._lam and got["lam_track"] is solver._lam_track


def test_forward_only_pass_kernels_build_for_sm90_without_adjoints():
    """The forward-only copies the solver launches for models without requires_grad (kernels.forward_only)
    compile for sm_90 with NVRTC, and only their forward entry points exist."""
    from decafsim.kernels import xpbd_integrate, xpbd_planes, xpbd_solve

    for ns in (xpbd_solve.FORWARD, xpbd_integrate.FORWARD, xpbd_planes.FORWARD):
        kernels = vars(ns)
        module = next(iter(kernels.values())).module
        assert all(k.module is module for k in kernels.values()), "one module per forward namespace"
        names = set(_cubin_registers(module))
        for name in kernels:
            assert any(n.startswith(name) and n.endswith("_cuda_kernel_forward") for n in names), (name, sorted(names))
        assert not any(n.endswith("_cuda_kernel_backward") for n in names), sorted(names)
