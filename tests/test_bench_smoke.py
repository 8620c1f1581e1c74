"""Smoke test of benchmarks/bench_solver.py: a tiny run keeps the script from rotting.

Runs the npz path (what the GPU machine runs) on a 162-vertex ellipsoid head, one hand
cycle, decafsim and Newton side by side, and checks the JSON records' fields and that
every number is finite and consistent. Never asserts speed.
"""

import csv
import importlib.util
import json
import math
import os
import sys

import numpy as np
import pytest

BENCH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks")


def _load(name):
    if BENCH not in sys.path:
        sys.path.insert(0, BENCH)
    spec = importlib.util.spec_from_file_location(name, os.path.join(BENCH, f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


REQUIRED = ("case", "device", "device_name", "scenes", "vertices", "substeps", "iterations", "schedule",
            "schedule_reason", "method", "ms_per_frame", "newton_ms_per_frame", "ratio")
FINITE = ("ms_per_frame", "newton_ms_per_frame", "ratio", "projections_per_s", "constraint_evals_per_s",
          "stretch_residual_end", "newton_stretch_residual_end", "residual_trace_last", "frames_per_s",
          "scene_frames_per_s", "newton_projections_per_s", "fraction_of_streamed_roofline")


def test_roofline_bytes_match_the_layout():
    """One edge moves 40 B of its own + 2 x 32 B of vertex data when nothing is reused."""
    rl = _load("roofline")
    b = rl.bytes_per_iteration(edges=1, bends=0, vertices=0)
    assert b["streamed"] == 104, b
    b = rl.bytes_per_iteration(edges=0, bends=1, vertices=0)
    assert b["streamed"] == 40 + 4 * 32, b
    b = rl.bytes_per_iteration(edges=0, bends=0, vertices=1)
    assert (b["streamed"], b["vertex_once"], b["state_only"]) == (96, 32 + 96, 40), b
    r = rl.roofline(edges=3, bends=3, vertices=1, substeps=2, iterations=5, scenes=4, bandwidth=1.0e9)
    frame = 2 * (5 * rl.bytes_per_iteration(edges=12, bends=12, vertices=4)["streamed"] + 56 * 4)
    assert r["streamed"]["bytes_per_frame"] == frame, (r["streamed"], frame)
    assert math.isclose(r["streamed"]["ms_per_frame"], frame / 1.0e9 * 1e3), r["streamed"]


def test_inputs_npz_round_trip(tmp_path):
    """--export writes what --mesh reads back, bit for bit."""
    bench = _load("bench_solver")
    inputs = bench.synthetic_inputs(subdivisions=1)
    path = tmp_path / "head.npz"
    bench.save_inputs(str(path), inputs)
    back = bench.load_inputs(str(path))
    assert back["name"] == inputs["name"] and back["hand"] == inputs["hand"]
    for key in ("V", "F", "pinned", "stiffness", "edge_stiffness", "bend_stiffness", "capsule_a", "capsule_b",
                "capsule_radius"):
        np.testing.assert_array_equal(back[key], np.asarray(inputs[key]), err_msg=key)
    assert inputs["capsule_a"].ndim == 3 and inputs["capsule_a"].shape[0] == 2, inputs["capsule_a"].shape


def test_bench_solver_tiny_run_writes_finite_records(tmp_path):
    """bench_solver --mesh on 162 vertices, scenes 1 and 2, both variants, one cycle, the default schedule (AUTO:
    SEQUENTIAL on the CPU) and JACOBI: fields, finite, consistent."""
    pytest.importorskip("newton")
    bench = _load("bench_solver")
    mesh = tmp_path / "head.npz"
    bench.save_inputs(str(mesh), bench.synthetic_inputs(subdivisions=2))
    out = tmp_path / "bench.json"
    bench.main(["--mesh", str(mesh), "--device", "cpu", "--scenes", "1,2", "--frames", "1", "--rounds", "1",
                "--schedule", "auto,jacobi", "--json", str(out)])
    records = json.loads(out.read_text())
    assert [(r["scenes"], r["schedule"], r["variant"]) for r in records] == [
        (B, s, v) for B in (1, 2) for s in ("sequential", "jacobi") for v in ("full", "stretch_bend")], records
    assert [r["case"] for r in records[:4]] == ["mesh_x1", "mesh_stretch_bend_x1", "mesh_jacobi_x1",
                                                "mesh_stretch_bend_jacobi_x1"], [r["case"] for r in records]
    for r in records:
        missing = [k for k in REQUIRED if k not in r]
        assert not missing, f"missing fields {missing}"
        bad = {k: r.get(k) for k in FINITE if not (isinstance(r.get(k), (int, float)) and math.isfinite(r[k]))}
        assert not bad, f"non-finite or missing numbers {bad}"
        assert r["vertices"] == 162 and r["substeps"] == 10 and r["iterations"] == 10, r
        assert r["ms_per_frame"] > 0 and r["newton_ms_per_frame"] > 0, r
        assert math.isclose(r["ratio"], r["newton_ms_per_frame"] / r["ms_per_frame"], rel_tol=1e-12), r["ratio"]
        proj = r["substeps"] * r["iterations"] * r["scenes"] * (r["edges"] + r["bends"])
        assert math.isclose(r["projections_per_s"], proj / r["ms_per_frame"] * 1e3, rel_tol=1e-9), r["projections_per_s"]
        assert r["edges"] == r["newton_springs"] == 480 and r["bends"] == r["newton_bending_edges"] == 480, r
        assert r["residual_trace_len"] == 100 and 0.0 <= r["residual_trace_last"] < 1.0, r["residual_trace_last"]
        assert r["launches_per_frame"] > 0 and r["finite"] and r["newton_finite"], r
        assert not r["newton_self_contact"], "the peer must solve stretch + bending only"
        if r["variant"] == "full":
            assert r["contact_vertices"] >= 1, f"the hand should touch the cheek, {r['contact_vertices']} contacts"
            assert r["capsules"] >= 1, r["capsules"]
        else:
            assert r["contact_vertices"] == 0 and r["capsules"] == 0, (r["contact_vertices"], r["capsules"])
        assert math.isclose(r["ratio_min"], r["newton_ms_per_frame_min"] / r["ms_per_frame_min"], rel_tol=1e-12), r
        assert r["method"] == ("jacobi" if r["schedule"] == "jacobi" else "gauss_seidel") and r["schedule_reason"], r
        assert not r["persistent"] and r["gather_kind"] is None and not r["fast_math"], r


def test_plot_batched_reads_the_results_files(tmp_path):
    """plot_batched on every bench_solver results file: one bar per record, labelled by its case name without the head
    and scene count, or for the shared persistent kernel by what it ran (layout, where the contact read its tables,
    barrier, lanes); Newton's mean from the records that have one; and a PNG."""
    import glob

    plot = _load("plot_batched")
    files = sorted(glob.glob(os.path.join(BENCH, "results", "bench_solver_*.json")))
    assert files, "no bench_solver results files"
    for path in files:
        with open(path) as f:
            records = json.load(f)
        rows, newton = plot.bars(records)
        assert len(rows) == len(records), (path, len(rows), len(records))
        for (label, ms, _), r in zip(rows, records):
            assert ms == r["ms_per_frame"], (path, label)
            if r.get("gather_kind") == "shared" and r.get("shared_layout"):
                assert label.startswith(f"{r['variant']}: {r['shared_layout']}, contact ") and label.endswith(
                    f", {r['persistent_lanes']} lanes"), (path, label)
            else:
                assert label == r["case"].replace("head_", "").replace(f"_x{r['scenes']}", ""), (path, label)
        assert all(math.isfinite(n) and n > 0 for n in newton), (path, newton)
    out = tmp_path / "bars.png"
    plot.plot(records, out, target_ms=1e3 / 3000)
    with open(out, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n", "not a PNG"


def test_plot_generate_counts_the_workers_that_had_a_batch(tmp_path):
    """plot_generate: the H100 generate files give (busy workers, frames/s), a worker counting only if it had a
    batch of episodes (min(workers, ceil(episodes / batch))), sorted; and a PNG."""
    import glob

    plot = _load("plot_generate")
    files = sorted(glob.glob(os.path.join(BENCH, "results", "bench_generate_h100_w*.json")))
    pts = plot.points(files)
    want = []
    for path in files:
        with open(path) as f:
            doc = json.load(f)
        want += [(min(int(r["workers"]), -(-int(r["episodes"]) // int(r.get("batch", 1)))), float(r["frames_per_s"]))
                 for r in (doc["records"] if isinstance(doc, dict) else doc) if r.get("case") == "generate"]
    assert pts and pts == sorted(want), pts
    assert all(fps > 100.0 for _, fps in pts), pts
    out = tmp_path / "workers.png"
    plot.plot([("H100", pts)], out, target=1000)
    with open(out, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n", "not a PNG"


def test_generate_gpu_activity_sums_per_frame(monkeypatch):
    """bench_generate._gpu_activity: CUDA activity records (stand-ins; no GPU here) grouped by kernel
    name without Warp's hash suffix, summed, per frame, largest first."""
    import warp as wp

    bg = _load("bench_generate")

    class Record:
        def __init__(self, name, elapsed):
            self.name, self.elapsed = name, elapsed

    records = [Record("forward kernel raycast_ab12cd34", 1.5), Record("forward kernel raycast_ab12cd34", 0.5),
               Record("memcpy DtoH", 0.3), Record("forward kernel solve_scene_block_shared5120xyz_r80_1234abcd", 3.0)]
    monkeypatch.setattr(wp, "timing_begin", lambda cuda_filter=None: None)
    monkeypatch.setattr(wp, "timing_end", lambda: records)
    total, top = bg._gpu_activity(lambda: None, 2)
    assert total == 2.65, f"GPU busy time per frame {total} ms, expected (1.5 + 0.5 + 0.3 + 3.0) / 2 = 2.65"
    assert top == [("solve_scene_block_shared5120xyz_r80", 1.5), ("raycast", 1.0), ("memcpy DtoH", 0.15)], top


def test_ncu_regions_splits_samples_at_block_barriers_and_lists_calls_that_ran(tmp_path):
    """benchmarks/gpu/ncu_regions.py on a hand-made source page: the samples between barriers add up per
    region (10 + 30 | 60 of 100), the top instruction is the barrier wait, only the CALL that ran is listed."""
    spec = importlib.util.spec_from_file_location("ncu_regions", os.path.join(BENCH, "gpu", "ncu_regions.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    header = ["Address", "Source", "Warp Stall Sampling (All Samples)", "Instructions Executed",
              "Thread Instructions Executed", "stall_barrier", "stall_long_sb"]
    rows = [["0x0", "FADD R1, R2, R3", "10", "5", "160", "0", "10"],
            ["0x10", "CALL.REL.NOINC 0x80", "30", "4", "100", "0", "30"],
            ["0x20", "BAR.SYNC.DEFER_BLOCKING 0x0", "0", "5", "160", "0", "0"],
            ["0x30", "@!P0 BRA 0x0", "60", "5", "160", "60", "0"],
            ["0x40", "CALL.REL.NOINC 0x90", "0", "0", "0", "0", "0"]]
    path = tmp_path / "page.csv"
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["Kernel Name", "k"])
        w.writerow(header)
        w.writerows(rows)
    h, r = mod.load(str(path))
    lines = mod.summarise(h, r, top=1)
    assert lines[0] == "5 instructions, 100 stall samples", lines
    regions = [x for x in lines if x.startswith("  instructions")]
    assert len(regions) == 2 and "40 samples" in regions[0] and "60 samples" in regions[1], regions
    assert "barrier 60" in lines[lines.index("top 1 instructions:") + 1], lines
    assert lines[-2] == "CALL sites that ran: 1" and "threads        100" in lines[-1], lines


@pytest.mark.parametrize("variant, tracked, hand", [("tracking", True, False), ("stretch_bend", False, False),
                                                    ("full", True, True)])
def test_bench_variants_switch_tracking_and_the_hand(variant, tracked, hand):
    """bench_solver's variants on CPU (Jacobi, 2 x 2): tracking only in full and tracking, the hand's capsules
    only in full; two frames stay finite; an unknown variant, an unknown schedule and a CUDA-only one are refused."""
    bench = _load("bench_solver")
    inputs = bench.synthetic_inputs(subdivisions=1)
    case = bench.DecafCase(inputs, scenes=1, device="cpu", substeps=2, iterations=2, fps=50.0, schedule="jacobi",
                           variant=variant)
    m = case.model
    weights = m.default_track_weight
    assert (weights.max() > 0) == tracked, (variant, weights.max())
    assert m.capsule_count == (inputs["capsule_a"].shape[1] if hand else 0), (variant, m.capsule_count)
    case.run(2)
    q = case.s0.q.numpy()
    assert np.isfinite(q).all(), variant
    with pytest.raises(SystemExit, match="variant"):
        bench.DecafCase(inputs, scenes=1, device="cpu", substeps=2, iterations=2, fps=50.0, schedule="jacobi",
                        variant="tracked")
    with pytest.raises(SystemExit, match="schedule must be one of"):
        bench.parse_schedules("jacobi,jacobi_gather8")
    with pytest.raises(SystemExit, match="persistent.*CUDA"):
        bench.DecafCase(inputs, scenes=1, device="cpu", substeps=2, iterations=2, fps=50.0, schedule="persistent",
                        variant=variant)


def test_phase_profile_report_names_the_slowest_block_and_its_contact_vertices(monkeypatch):
    """benchmarks/gpu/phase_profile.py's table from known per-warp cycles (the CUDA counters replaced): the block
    with the largest element + gather + tracking + contact cycles heads the list, every block is as slow as its
    slowest warp, and the hand-box counts equal numpy's on the latest positions."""
    bench = _load("bench_solver")
    sys.path.insert(0, os.path.join(BENCH, "gpu"))
    import phase_profile as pp
    from decafsim.solvers.xpbd.launch import persistent_layout, vertex_incidences

    inputs = bench.synthetic_inputs(subdivisions=1)
    case = bench.DecafCase(inputs, scenes=1, device="cpu", substeps=2, iterations=2, fps=50.0, schedule="jacobi",
                           variant="full")
    m, s = case.model, case.solver
    start, code = vertex_incidences(m.elem_idx_host, m.vertex_count)
    # the persistent kernel's layout and buffers as on an 8-SM GPU (PERSISTENT is CUDA only; the frame is stubbed)
    s._layout = persistent_layout(m.elem_idx_host, start, code, m.rest_q.numpy(), m.scene_vertex_start.numpy(),
                                  sm_count=8)
    s._persistent_setup()
    (blocks, bd), *_ = s._gather_shared
    warps = (bd + 31) // 32
    cycles = np.ones((blocks, warps, 8)) * 100.0
    cycles[blocks - 1, warps - 1, 3] = 5000.0  # one warp of the last block spends long in the contact
    monkeypatch.setattr(pp, "profiled_frame", lambda c: cycles)
    text, rec = pp.report(case, 2, 0.5)
    lines = text.splitlines()
    header = next(k for k, line in enumerate(lines) if line.split()[:2] == ["block", "busy"])
    assert int(lines[header + 1].split()[0]) == blocks - 1, text
    assert rec["block_max_cycles"][blocks - 1][3] == 5000.0 and rec["block_max_cycles"][0][3] == 100.0, rec["block_max_cycles"]
    q = case.positions()
    lo, hi = s._lo.numpy()[0], s._hi.numpy()[0]
    inside = int(np.all((q >= lo) & (q <= hi), axis=1).sum())
    assert sum(rec["in_box"]) == inside and sum(rec["vertices"]) == m.vertex_count, (rec["in_box"], inside)


def test_bench_grad_tiny_run_writes_finite_records(tmp_path):
    """benchmarks/bench_grad.py on the gradient tests' sheet (1 frame, 2 x 2, 1 round): one record per differentiable
    schedule with finite positive timings and the ratio of backward to taped forward they give."""
    bg = _load("bench_grad")
    out = tmp_path / "grad.json"
    bg.main(["--cases", "sheet", "--frames", "1", "--substeps", "2", "--iterations", "2", "--rounds", "1",
             "--json", str(out)])
    records = json.loads(out.read_text())
    assert [(r["schedule"], r["method"], r["fast_schedule"]) for r in records] == [
        ("coloured", "gauss_seidel", "sequential"), ("jacobi", "jacobi", "jacobi")], records
    for r in records:
        for key in ("taped_forward_ms", "backward_ms", "fast_forward_ms"):
            assert math.isfinite(r[key]) and r[key] > 0.0, (key, r)
        assert abs(r["backward_over_forward"] - r["backward_ms"] / r["taped_forward_ms"]) < 1e-9, r
        assert r["vertices"] == 36 and r["frames"] == 1, r


def test_probe_volumetric_rest_holds_the_corotated_block_at_its_static_sag(tmp_path):
    """benchmarks/probe_volumetric_rest.py, corotated Gauss-Seidel (COLOURED), 10 substeps: the block under gravity holds
    still (the last 3 frames within 1e-3 mm) at a sag between the closed forms of a column of its height on a
    rigid base, rho g H^2 / (2 M) laterally confined with the stiffest tets' P-wave modulus M and
    rho g H^2 / (2 E) laterally free with the softest E."""
    pr = _load("probe_volumetric_rest")
    out = tmp_path / "rest.json"
    pr.main(["--materials", "corotated", "--schedules", "coloured", "--substeps", "10", "--frames", "10",
             "--tail", "3", "--json", str(out)])
    (r,) = json.loads(out.read_text())["records"]
    assert (r["schedule"], r["method"]) == ("coloured", "gauss_seidel"), r
    rho, g, H, nu = 1050.0, 9.81, 0.012, 0.45
    e_min, e_max = 4e3, 12e3
    m_max = e_max * (1 - nu) / ((1 + nu) * (1 - 2 * nu))
    lo, hi = 1e3 * rho * g * H * H / (2 * m_max), 1e3 * rho * g * H * H / (2 * e_min)
    assert r["max_mm"] - r["min_mm"] < 1e-3, f"the block does not hold still: {r['min_mm']:.4f}-{r['max_mm']:.4f} mm"
    assert lo <= r["min_mm"] <= r["max_mm"] <= hi, f"sag {r['min_mm']:.4f}-{r['max_mm']:.4f} mm outside [{lo:.4f}, {hi:.4f}]"


def test_bench_static_tiny_run_sweeps_the_press(tmp_path):
    """bench_static --mesh on 162 vertices with --fractions 0.5,1: one sweep entry per fraction, the fingertip's depth
    interpolated between the first and the deepest pose's (bench_solver.poke_depths), the full fraction the same
    solve as the press itself (same iterations), the shortest edge a ratio in (0, 1] (StaticStats.shortest_edge,
    whose oracle is tests/test_static_solver.py's)."""
    bench_solver = _load("bench_solver")
    bench = _load("bench_static")
    mesh = tmp_path / "head.npz"
    bench_solver.save_inputs(str(mesh), bench_solver.synthetic_inputs(subdivisions=2))
    out = tmp_path / "static.json"
    bench.main(["--mesh", str(mesh), "--device", "cpu", "--scenes", "1", "--rounds", "1", "--fractions", "0.5,1",
                "--json", str(out)])
    run = json.loads(out.read_text())["runs"][0]
    sweep = run["press_sweep"]
    assert [w["fraction"] for w in sweep] == [0.5, 1.0], sweep
    d = bench_solver.poke_depths(run["frames"])
    for w in sweep:
        want = 1e3 * (d[0] + (d[run["deepest_frame"]] - d[0]) * w["fraction"])
        assert math.isclose(w["fingertip_depth_mm"], want, rel_tol=1e-12), (w["fingertip_depth_mm"], want)
        assert math.isfinite(w["ms"]) and w["ms"] > 0 and w["peak_displacement_mm"] > 0, w
        assert 0.0 < w["shortest_edge_ratio"] <= 1.0 + 1e-6, w
    full = sweep[-1]
    assert (full["iterations"], full["cg"], full["converged"]) == (run["press_iterations"], run["press_cg"],
                                                                   run["press_converged"]), (full, run)


def test_plot_accuracy_draws_every_surface_record(tmp_path):
    """plot_accuracy on the bench_accuracy record: one cell per (surface case, setting) record holding its max error,
    the cases in their fixed order, the volumetric cases left out; and a PNG."""
    plot = _load("plot_accuracy")
    with open(os.path.join(BENCH, "results", "bench_accuracy_cpu.json")) as f:
        records = json.load(f)["records"]
    cases, settings, cell = plot.grid(records)
    surface = [r for r in records if r["case"] in plot.SURFACE_CASES]
    assert len(cell) == len(surface) and surface, (len(cell), len(surface))
    for r in surface:
        assert cell[(r["case"], r["setting"])] == r["max_error_pct"], r["setting"]
    assert cases == [c for c in plot.SURFACE_CASES if any(r["case"] == c for r in surface)], cases
    assert "implicit" in settings and "static" in settings, settings
    out = tmp_path / "accuracy.png"
    plot.plot(records, out)
    with open(out, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n", "not a PNG"


def test_bench_capture_times_the_fits_on_the_device_it_is_given(tmp_path, small_dataset):
    """bench_capture's fit rows on a 4-frame episode with the smoke preset's schedule, fits only, two sequences in one
    batch: both rows, the device and the batch recorded, the seconds per sequence the batch's over 2, frames/s their
    inverse per frame, finite errors; a device that is not there is refused before any work."""
    pytest.importorskip("torch")
    from decafsim.errors import DecafsimError

    bc = _load("bench_capture")
    root = small_dataset(episodes=1, frames=4, seed=3, resolution=64)
    out = tmp_path / "capture.json"
    bc.main(["--data", str(root), "--preset", "smoke", "--repeat", "1", "--batch", "2", "--no-inference", "--json", str(out)])
    records = json.loads(out.read_text())
    assert [r["row"] for r in records] == ["ours", "ours_without_depth"], records
    for r in records:
        assert r["case"] == "fit" and r["device"] == "cpu" and r["device_name"] == "CPU" and r["frames"] == 4, r
        assert r["batch"] == 2 and math.isclose(r["fit_s"], r["fit_s_each"][0] / 2, rel_tol=1e-9), r
        assert math.isclose(r["frames_per_s"], 1.0 / r["fit_s_per_frame"], rel_tol=1e-9), r
        assert all(math.isfinite(v) for v in r["errors"].values() if v is not None), r["errors"]
        assert "cpu_agreement" not in r, r
    with pytest.raises(DecafsimError, match="is not 'cpu', 'cuda' or 'cuda:K'"):
        bc.main(["--data", str(root), "--device", "tpu", "--json", str(tmp_path / "no.json")])
    assert not (tmp_path / "no.json").exists()


def test_bench_volumetric_tiny_batched_run_times_every_schedule(tmp_path):
    """bench_volumetric --mesh on the check block (two heads, so no surface head; no Newton): the persistent, Jacobi
    and block paths with the hand, the persistent path without it, each a finite time under the key its schedule
    names, the spec 'persistent:64:4' taken as a block size and lanes per skin point, and the schedule that ran
    recorded for each."""
    from shapes import check_block

    from decafsim.sim.volumetric import VolumetricHead

    bench = _load("bench_volumetric")
    P, T, base, top, _ = check_block()
    vh = VolumetricHead.from_tets(P, T, kinematic=base, skin_V=P[top], skin_F=np.zeros((0, 3), np.int64))
    cycle = bench.CYCLE
    a = np.tile(np.array([[0.02, 0.015, 0.016]], np.float32), (cycle, 1, 1))
    a[:, 0, 2] -= np.linspace(0.0, 0.002, cycle, dtype=np.float32)
    mesh = tmp_path / "block.npz"
    np.savez(mesh, nodes=P, tets=T, kinematic=base, skin_V=P[top], skin_F=np.zeros((0, 3), np.int64),
             skin_tet=vh.skin_tet, skin_weights=vh.skin_weights, youngs=8e3, poisson=0.45, density=1050.0,
             capsule_a=a, capsule_b=a.copy(), capsule_radius=np.full((cycle, 1, 2), 0.005, np.float32), smooth=1e-4)
    rec = bench.run(str(mesh), device="cpu", frames=2, substeps=2, iterations=2, material="corotated",
                    schedules=("persistent:64:4", "jacobi", "block"), newton_peer=False, nohand=("persistent",), scenes=2)
    for key in ("volumetric_persistent_t64_l4_ms_per_frame", "volumetric_jacobi_ms_per_frame",
                "volumetric_block_ms_per_frame",
                "volumetric_persistent_nohand_ms_per_frame"):
        assert math.isfinite(rec[key]) and rec[key] > 0.0, (key, rec.get(key))
    assert rec["scenes"] == 2 and "surface_ms_per_frame" not in rec, rec
    assert set(rec["volumetric_schedules"]) == {"persistent:64:4", "jacobi", "block", "persistent (no hand)"}, rec
    assert all(v.startswith(k.split(":")[0].split(" ")[0]) for k, v in rec["volumetric_schedules"].items()), rec
