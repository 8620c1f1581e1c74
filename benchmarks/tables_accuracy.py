"""The accuracy tables of tables.py: the capture benchmark (its fit speed and the paper preset's table), the
solvers' rest error against the float64 minimiser, and the quasi-static press."""

from table_format import commit, count, device, nothing, ratio, select, table


def bench_capture(res, filt=None):
    """bench_capture.py: the capture fit's seconds per frame (with its errors) and the networks' inference."""
    rows = []
    for _, r in select(res, "bench_capture_", filt):
        e = r.get("errors") or {}
        if r.get("case") == "fit":
            what = (f"fit, row `{r['row']}`: {r['warmup_iterations']} warm-up + {r['iterations']} full steps, "
                    f"u = {r['depth_samples']}" + (f", {r['batch']} sequences in one batch" if r.get("batch", 1) > 1 else ""))
            s = r["fit_s_per_frame"]
        elif r.get("case") == "defconnet":
            what = f"DefConNet inference: {r['image_size']} px, T = {r['sequence_length']}, decoder {r['decoder_hidden']}"
            s = r["s_per_frame"]
        else:
            what, s = f"DePriNet inference: u = {r.get('samples')} samples", r["s_per_frame"]
        rows.append([device(r), what, count(r.get("frames")), f"{s:.4f}" if s < 0.1 else f"{s:.3f}",
                     f"{e['pve_mm']:.1f}" if "pve_mm" in e else "-", f"{e['pve_rel_mm']:.1f}" if "pve_rel_mm" in e else "-",
                     f"{r['load_average_1min']:.1f}", f"`{commit(r)}`"])
    header = ["device", "stage", ">frames", ">s/frame", ">PVE mm", ">PVE† mm", ">load average", "commit"]
    return table(header, rows) if rows else nothing("bench_capture")


def capture_paper(res, filt=None):
    """`decafsim benchmark capture --preset paper`'s table.json: every row's Table 2 / 3 / 4 numbers and fit speed."""
    rows = []
    f = lambda v, d=1: "-" if v is None else f"{v:.{d}f}"  # noqa: E731
    for _, r in select(res, "capture_paper_", filt):
        for x in r.get("rows", []):
            rows.append([device(r), f"`{x['row']}`", f(x["pve_mm"]), f(x["pve_rel_mm"]), f(x["col_dist_mm"], 2),
                         f(x["non_col_pct"]), f(x["touchness_pct"]), f(x["f_score_pct"]), f(x["defe_mm"], 3),
                         f(x["defe_plus_mm"], 2), f(x["face_contact_f1"], 2), f(x["hand_contact_f1"], 2),
                         f(x["fit_s_per_frame"], 3), count(x["frames"]), f"`{commit(r)}`"])
    header = ["device", "row", ">PVE mm", ">PVE† mm", ">Col. Dist. mm", ">Non. Col. %", ">Touchness %", ">F-Score %",
              ">DefE mm", ">+DefE mm", ">face contact F1", ">hand contact F1", ">fit s/frame", ">frames", "commit"]
    return table(header, rows) if rows else nothing("capture_paper")


ACCURACY_CASES = ("shell_soft", "shell_stiff", "sheet_soft", "sheet_stiff", "head_ssd", "head_stiff")


def bench_accuracy(res, filt=None):
    """bench_accuracy.py: per device and setting, each case's rest-state max / RMS error [% of the reference's peak]
    (the energy ratio E / E_min), and ms per frame (XPBD, implicit: the median step, and the mean step of the ramp,
    where the hand moves) or per solved pose (static), over the cases."""
    recs = [(n, r) for n, r in select(res, "bench_accuracy_", filt) if r.get("case") in ACCURACY_CASES]
    cases = [c for c in ACCURACY_CASES if any(r["case"] == c for _, r in recs)]
    groups = {}
    for _, r in recs:
        groups.setdefault((device(r), r["setting"], commit(r)), {})[r["case"]] = r
    rows = []
    for (dev, setting, com), by in groups.items():
        cells = [f"{by[c]['max_error_pct']:.3g} / {by[c]['rms_error_pct']:.2g} ({by[c]['energy_ratio']:.2f})"
                 if c in by else "—" for c in cases]
        msf = [r["ms_per_frame"] for r in by.values()]
        ramp = [r["ms_per_frame_ramp"] for r in by.values() if "ms_per_frame_ramp" in r]
        rows.append([dev, f"`{setting}`", *cells, f"{min(msf):.1f}–{max(msf):.1f}",
                     f"{min(ramp):.1f}–{max(ramp):.1f}" if ramp else "—", f"`{com}`"])
    header = ["device", "setting", *[f">{c.replace('_', ' ')}" for c in cases], ">ms", ">ms ramp", "commit"]
    return table(header, rows) if rows else nothing("bench_accuracy")


def bench_accuracy_volumetric(res, filt=None):
    """bench_accuracy.py's volumetric cases: per case, solver and setting, the rest state's max / RMS node error [% of
    the corotated reference's peak] (energy ratio), the same against the reference of the solver's own energy,
    frames to rest and ms per frame."""
    rows = []
    for _, r in select(res, "bench_accuracy_", filt):
        if not str(r.get("case", "")).startswith("vol_"):
            continue
        own = (f"{r['own_max_error_pct']:.3g} / {r['own_rms_error_pct']:.2g}" if "own_max_error_pct" in r else "—")
        rows.append([device(r), f"`{r['case']}`", r.get("solver", ""), f"`{r['setting']}`",
                     f"{r['max_error_pct']:.3g} / {r['rms_error_pct']:.2g} ({r['energy_ratio']:.3g})", own,
                     f"{r['frames']} ({r['rest']})", f"{r['ms_per_frame']:.1f}", f"`{commit(r)}`"])
    header = ["device", "case", "solver", "setting", ">max / RMS % (E ratio), corotated reference",
              ">max / RMS %, own energy's reference", ">frames", ">ms per frame", "commit"]
    return table(header, rows) if rows else nothing("bench_accuracy_volumetric")


def static_blocks_sweep(name):
    """Whether a bench_static results file is a sweep over CUDA blocks per scene or hand lanes per contact vertex
    (``--scene-blocks`` / ``--hand-lanes``: ``bench_static_GPU_blocks.json``, ``bench_static_GPU_lanes.json``), not the
    solver's default."""
    return name.endswith(("_blocks.json", "_lanes.json"))


def bench_static(res, filt=None):
    """bench_static.py: the quasi-static solve of the pressed default head, one head and per head of a batch (CUDA:
    on the solver's blocks per scene; records without them ran one block per scene), and SolverImplicit's step
    through the same cycle."""
    rows = []
    for name, r in select(res, "bench_static_", filt):
        if static_blocks_sweep(name):  # bench_static_blocks's
            continue
        for run in r.get("runs", []):
            B = run["scenes"]
            rows.append([device(r), f"{r.get('friction', 0.0):g}", count(B), count(run.get("scene_blocks", 1)),
                         f"{run['step_ms_mean']:.1f}",
                         f"{run['step_ms_per_head_deepest']:.3g}",
                         f"{run['press_ms_best']:.1f}", f"{run['press_ms_per_head']:.3g}",
                         ratio(run.get("per_head_speedup_press")) if B > 1 else "-",
                         f"{run['press_iterations']} / {run['press_cg']}",
                         {True: "yes", False: "no"}.get(run.get("press_converged"), "-"),
                         f"{sum(run['step_converged'])} / {len(run['step_converged'])}" if "step_converged" in run else "-",
                         f"{run['implicit_ms_mean']:.1f} / {run['implicit_ms_max']:.1f}" if "implicit_ms" in run else "-",
                         f"{sum(run['implicit_converged'])} / {len(run['implicit_converged'])}"
                         if "implicit_converged" in run else "-",
                         f"`{commit(r)}`"])
    header = ["device", ">hand friction", ">heads", ">CUDA blocks per head", ">step ms (mean over the cycle)",
              ">step ms per head (deepest frame)",
              ">press from rest ms", ">press ms per head", ">per-head speed-up", "press Newton / CG iterations",
              "press converged", ">steps converged", ">implicit step ms (mean / max)", ">implicit steps converged",
              "commit"]
    return table(header, rows) if rows else nothing("bench_static")


def bench_static_blocks(res, filt=None):
    """bench_static.py --scene-blocks / --hand-lanes: one head's press from rest (the hand's friction) on each number
    of CUDA blocks per scene and of lanes per contact vertex's hand (``bench_static_GPU_blocks.json``,
    ``bench_static_GPU_lanes.json``; records without lanes ran one)."""
    rows = []
    for name, r in select(res, "bench_static_", filt):
        if not static_blocks_sweep(name):
            continue
        for run in r.get("runs", []):
            form = " (a thread block cluster)" if run.get("cluster") else ""
            rows.append([device(r), count(run.get("scene_blocks", 1)) + form, count(run.get("hand_lanes", 1)),
                         f"{run['press_ms_best']:.1f}",
                         f"{run['step_ms_mean']:.2f}", f"{run['implicit_ms_mean']:.2f}",
                         f"{run['press_iterations']} / {run['press_cg']}", f"`{commit(r)}`"])
    header = ["device", ">CUDA blocks per head", ">hand lanes per contact vertex", ">press from rest ms",
              ">step ms (mean over the cycle)",
              ">implicit step ms (mean)", "press Newton / CG iterations", "commit"]
    return table(header, rows) if rows else nothing("bench_static --scene-blocks")


def bench_static_sweep(res, filt=None):
    """bench_static.py's press from rest to fractions of the deepest pose (``press_sweep``), one head."""
    rows = []
    for _, r in select(res, "bench_static_", filt):
        for run in r.get("runs", []):
            if run["scenes"] != 1:
                continue
            for w in run.get("press_sweep", []):
                rows.append([device(r), f"{r.get('friction', 0.0):g}", f"{w['fraction']:.2f}", f"{w['fingertip_depth_mm']:.1f}",
                             f"{w['peak_displacement_mm']:.2f}", f"{w['shortest_edge_ratio']:.3f}", f"{w['ms']:.1f}",
                             f"{w['iterations']} / {w['cg']}", "yes" if w["converged"] else "no", f"`{commit(r)}`"])
    header = ["device", ">hand friction", ">fraction of the press", ">fingertip depth mm", ">peak displacement mm",
              ">shortest edge / rest", ">press from rest ms", "Newton / CG iterations", "converged", "commit"]
    return table(header, rows) if rows else nothing("bench_static press_sweep")


def probe_capture_start(res, filt=None):
    """probe_capture_start.py: the fit's face and hand PVE and their depth error (the mean over episodes of |the
    centroid's offset along the viewing axis|), with the identity known or fitted."""
    rows = []
    for name in sorted(n for n in res if n.startswith("probe_capture_start_") and (not filt or filt in n)):
        r = res[name]  # one file: its summary and the per-episode records it was made from
        recs = r.get("records", [])
        for key, s in r.get("summary", {}).items():
            row, shapes = key.split("/")
            mine = [x for x in recs if x["row"] == row and x["shapes"] == shapes]
            mean = lambda k: sum(abs(x[k]) for x in mine) / max(len(mine), 1)  # noqa: E731
            label = shapes if "+3d" not in shapes else f"known, 3D hand keypoints ({r['hand_world_error_m'] * 1e3:g} mm)"
            if shapes.endswith("+pose"):
                label += f", hand pose term {r['hand_pose_weight']:g}"
            if r.get("deprinet") and row != "benchmark":
                label += ", DePriNet"
            rows.append([device(r), f"`{row}`", label, count(len(mine)), f"{s['face_pve_mm']:.1f}",
                         f"{mean('face_offset_z_mm'):.1f}", f"{s['hand_pve_mm']:.1f}", f"{mean('hand_offset_z_mm'):.1f}",
                         f"{mean('hand_keypoints_in_image'):.1f}", f"`{commit(r)}`"])
    header = ["device", "row", "identity", ">episodes", ">face PVE mm", ">face depth error mm", ">hand PVE mm",
              ">hand depth error mm", ">hand keypoints in the image (of 21)", "commit"]
    return table(header, rows) if rows else nothing("probe_capture_start")
