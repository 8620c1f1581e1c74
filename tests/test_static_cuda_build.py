"""The quasi-static solve's CUDA build and its blocks per scene, without a GPU.

Warp's NVRTC compiles kernels/static_newton.py and kernels/static_vbd.py for sm_90 on this driverless machine (the
scene barriers and reductions of kernels/static_types.py are CUDA-only code); the cubin's register count says
whether a block of the solver's 256 threads is resident on an SM, which a scene spread over several blocks needs
(a block left waiting would time out). The Newton kernel's generated source must hold the hand terms shared by a
warp's lanes (kernels/static_hand_lanes.py: the group ballot and broadcasts). Whether several blocks and lanes reach
the one-block, one-lane equilibrium is checked on a GPU (benchmarks/gpu/check_static.py).
"""

import glob
import os
import sys
import tempfile

import numpy as np
import pytest

from decafsim.errors import SolverError
from decafsim.sim.scene import SceneBuilder
from decafsim.solvers import SolverStatic
from decafsim.solvers.static.solver import CUDA_BLOCK_DIM, SCENE_BLOCKS_MAX, blocks_per_scene
from shapes import grid

sys.path.insert(0, os.path.join(os.path.dirname(__file__), os.pardir, "benchmarks", "gpu"))
from kernel_registers import blocks_per_sm, register_counts  # noqa: E402


@pytest.mark.parametrize("variant", ["newton", "vbd"])
def test_static_kernels_compile_for_sm90_with_a_block_per_sm(variant):
    """sm_90 cubin of each solve kernel: at most 255 registers, a block of 256 threads resident per SM; the Newton
    kernel's source calls the group hand terms, whose native ballot and broadcasts are compiled into it."""
    import warp as wp

    from decafsim.kernels import static_newton as kn
    from decafsim.kernels import static_vbd as kv

    kernel = {"newton": kn.solve_newton, "vbd": kv.solve_vbd}[variant]
    with tempfile.TemporaryDirectory() as out:
        wp.compile_aot_module(kernel.module, arch=90, module_dir=out, use_ptx=False)  # the wheel ships NVRTC
        counts = {}
        for f in glob.glob(os.path.join(out, "*.cubin")):
            counts.update(register_counts(f))
        source = "".join(open(f).read() for f in glob.glob(os.path.join(out, "*.cu")))
    counts = {k: v for k, v in counts.items() if k.endswith("_cuda_kernel_forward")}
    assert len(counts) == 1, sorted(counts)
    regs = next(iter(counts.values()))
    assert regs <= 255 and blocks_per_sm(regs, CUDA_BLOCK_DIM) >= 1, (
        f"{regs} registers: {blocks_per_sm(regs, CUDA_BLOCK_DIM)} blocks of {CUDA_BLOCK_DIM} threads per SM")
    shared = {name: source.count(name) for name in ("group_vertex_contact_", "group_contact_curvature_",
                                                     "group_estimate_multipliers_", "__ballot_sync", "__shfl_sync")}
    if variant == "newton":
        assert all(shared.values()), f"the Newton kernel's CUDA source lacks the group hand terms: {shared}"
    else:
        assert not shared["group_vertex_contact_"], f"VBD evaluates each vertex's hand on one thread: {shared}"


def test_blocks_per_scene_keeps_every_scenes_blocks_resident():
    """Up to SCENE_BLOCKS_MAX blocks while every scene's fit one per SM (132 SMs: an H100), a block per scene once
    fewer than two fit; a request is kept if its blocks fit and refused if not."""
    sms = 132
    got = {b: blocks_per_scene(b, sms) for b in (1, 4, 5, 66, 67, 132, 1024)}
    assert got == {1: SCENE_BLOCKS_MAX, 4: SCENE_BLOCKS_MAX, 5: 26, 66: 2, 67: 1, 132: 1, 1024: 1}, got
    assert all(b * g <= sms or g == 1 for b, g in got.items()), got
    assert blocks_per_scene(1, sms, 128) == 128 and blocks_per_scene(1024, sms, 1) == 1
    for requested, scenes in ((64, 3), (133, 1)):
        with pytest.raises(SolverError, match=f"scene_blocks={requested} for {scenes} scene"):
            blocks_per_scene(scenes, sms, requested)
    for bad in (0, -2, 2.5):
        with pytest.raises(SolverError, match="scene_blocks must be an integer >= 1"):
            blocks_per_scene(1, sms, bad)


def test_scene_blocks_is_one_thread_per_scene_on_the_cpu():
    V, F = grid(4, 4, 0.003)
    bld = SceneBuilder()
    bld.add_head(V, F, pinned=np.arange(len(V)) < 4)
    model = bld.finalize("cpu")
    assert SolverStatic(model).scene_blocks == 1 and SolverStatic(model, scene_blocks=1).scene_blocks == 1
    with pytest.raises(SolverError, match="scene_blocks applies to CUDA"):
        SolverStatic(model, scene_blocks=4)
    with pytest.raises(SolverError, match="measured for the newton method only"):
        SolverStatic(model, method="vbd", scene_blocks=2)
    assert SolverStatic(model, method="vbd").scene_blocks == 1
