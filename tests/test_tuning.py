"""Stiffness tuning (issue #7): parameterisations, batched sweeps, calibration through the tape.

Small problems: an icosphere "head" (162 vertices) with synthetic regions poked by one
capsule finger per scene (4 substeps x 4 iterations, 6 frames), and the default head for
a few frames at 2 x 2 to check that the tuning path reproduces ``run_scenario`` exactly.
"""

import argparse
import inspect
import json
import math

import numpy as np
import pytest

from decafsim.errors import DatasetError, SceneError, ShapeError, SolverError, StiffnessError
from decafsim.tuning import params as tp
from decafsim.tuning.fit import Rollout, _loss, fit_stiffness, identifiability, load_observed, observation_weights
from decafsim.tuning.sweep import TuneProblem, parse_param, run_metrics, run_sweep, simulate_batch

R = 0.08
TRUE = {"front": 0.25, "left": 4.0, "top": 1.0}  # factors on a uniform s = 0.5; top is never touched


def sphere_problem(frames=6, depth=0.012):
    """Icosphere head, regions by direction, neck pinned; poke 0 presses +Z (front), poke 1 +X (left)."""
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=2, radius=R)
    V, F = np.asarray(m.vertices), np.asarray(m.faces)
    u = V / R
    regions = tp.disjoint_regions({"front": u[:, 2] > 0.6, "left": u[:, 0] > 0.6, "top": u[:, 1] > 0.6, "neck": u[:, 1] < -0.7})
    r = 0.008
    A, B, C = [], [], []
    for d in (np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])):
        dep = -0.005 + (depth + 0.005) * np.minimum(1.0, np.arange(frames) / (frames - 2))
        tip = d[None] * (R + r - dep)[:, None]
        A.append(tip[:, None])
        B.append((tip + 0.04 * d)[:, None])
        C.append(np.full((frames, 1, 2), r))
    return TuneProblem(V=V, F=F, regions=regions, pinned=regions["neck"], base_stiffness=np.full(len(V), 0.5),
                       distance_hat=(u[:, 1] + 1.0) / 2.0, hand_a=np.array(A), hand_b=np.array(B), hand_r=np.array(C),
                       hand_smooth=1e-3, track_scale=0.01, fps=50.0, substeps=4, iterations=4)


@pytest.fixture(scope="module")
def sphere():
    pr = sphere_problem()
    params = tp.RegionParams(pr.base_stiffness, {k: pr.regions[k] for k in TRUE})
    x_true = np.log([TRUE[k] for k in params.names])
    ro = Rollout(pr)
    observed = ro.forward(params.stiffness(x_true), 1.0)
    return dict(problem=pr, params=params, x_true=x_true, rollout=ro, observed=observed)


# ----------------------------------------------------------------------------- parameterisations

def test_log_ratio_matches_the_scene_defaults():
    """A factor c is the shift log(c) / L only if L matches add_head's compliance ranges."""
    from decafsim.sim.scene import SceneBuilder

    sig = inspect.signature(SceneBuilder.add_head).parameters
    for key in ("stretch_compliance_range", "bend_compliance_range"):
        L = tp.log_ratio(sig[key].default)
        assert abs(L - tp.LOG_RATIO) < 1e-12, f"{key}: L = {L} but LOG_RATIO = {tp.LOG_RATIO}"
    # alpha(s + log c / L) = alpha(s) / c for the solver's formula exp(la_soft + (la_stiff - la_soft) s)
    la_stiff, la_soft = math.log(1e-4), math.log(1e-1)
    alpha = lambda s: math.exp(la_soft + (la_stiff - la_soft) * s)  # noqa: E731
    for s, c in ((0.3, 4.0), (0.9, 0.25), (0.1, 7.0)):
        ratio = alpha(s) / alpha(s + math.log(c) / tp.LOG_RATIO)
        assert abs(ratio - c) < 1e-9 * c, f"s={s}, c={c}: stiffness ratio {ratio}"


def test_disjoint_regions_first_wins():
    regions = {"a": np.array([1, 1, 0, 0], bool), "b": np.array([0, 1, 1, 0], bool), "c": np.array([0, 0, 0, 0], bool)}
    out = tp.disjoint_regions(regions, ["b", "a", "c"])
    assert list(out) == ["b", "a"], f"empty region kept or order lost: {list(out)}"
    assert out["b"].tolist() == [False, True, True, False] and out["a"].tolist() == [True, False, False, False]
    with pytest.raises(StiffnessError, match="unknown region"):
        tp.disjoint_regions(regions, ["a", "zz"])


def _fd_vjp(p, x, g_s, g_scale, eps=1e-6):
    out = np.zeros(len(x))
    for k in range(len(x)):
        d = np.zeros(len(x))
        d[k] = eps
        f = lambda xx: float(g_s @ p.stiffness(xx) + g_scale * p.scale(xx))  # noqa: E731
        out[k] = (f(x + d) - f(x - d)) / (2 * eps)
    return out


@pytest.mark.parametrize("kind", ["region", "exponent", "vertex"])
def test_params_vjp_matches_finite_differences(kind):
    rng = np.random.default_rng(1)
    pr = sphere_problem()
    n = pr.vertex_count
    if kind == "region":
        p = tp.RegionParams(rng.random(n), pr.regions)
    elif kind == "exponent":
        p = tp.ExponentParams(pr.distance_hat, exponent=3.0, scale=2.0)
    else:
        p = tp.VertexParams(rng.random(n), pr.V, pr.F, free=~pr.pinned)
    x = p.x0 + 0.3 * rng.normal(size=len(p.x0))
    g_s, g_scale = rng.normal(size=n), 0.7
    got, fd = p.vjp(x, g_s, g_scale), _fd_vjp(p, x, g_s, g_scale)
    err = np.abs(got - fd).max() / np.abs(fd).max()
    assert err < 1e-6, f"{kind}: vjp {got[:4]} vs FD {fd[:4]} (rel err {err:.2e})"


def test_vertex_prior_is_dirichlet_energy():
    """x^T K x (K = -cotmatrix) is 0 on constants, > 0 on a bump, and its gradient matches FD."""
    pr = sphere_problem()
    p = tp.VertexParams(np.full(pr.vertex_count, 0.5), pr.V, pr.F, smoothness=2.0)
    v0, g0 = p.prior(np.full(pr.vertex_count, 0.7))
    assert abs(v0) < 1e-9 and np.abs(g0).max() < 1e-9, f"constant field: prior {v0}, |grad| {np.abs(g0).max()}"
    x = np.random.default_rng(2).normal(size=pr.vertex_count)
    v, g = p.prior(x)
    assert v > 0
    d = np.random.default_rng(3).normal(size=pr.vertex_count)
    fd = (p.prior(x + 1e-6 * d)[0] - p.prior(x - 1e-6 * d)[0]) / 2e-6
    assert abs(fd - g @ d) < 1e-6 * abs(fd), f"prior grad {g @ d} vs FD {fd}"


def test_param_errors():
    n = 5
    with pytest.raises(StiffnessError, match="overlap"):
        tp.RegionParams(np.zeros(n), {"a": np.ones(n, bool), "b": np.ones(n, bool)})
    with pytest.raises(StiffnessError, match="bounds"):
        tp.RegionParams(np.zeros(n), {"a": np.ones(n, bool)}, bounds=(2.0, 3.0))
    with pytest.raises(StiffnessError, match="mask has shape"):
        tp.RegionParams(np.zeros(n), {"a": np.ones(n + 1, bool)})
    with pytest.raises(StiffnessError, match="distance_hat"):
        tp.ExponentParams(np.array([0.0, 1.5]))
    with pytest.raises(StiffnessError, match="equal"):
        tp.normalised_distance(np.full(4, 0.01))
    with pytest.raises(StiffnessError, match="alpha_stiff < alpha_soft"):
        tp.log_ratio((1.0, 0.5))


# ----------------------------------------------------------------------------- rollout and gradients

def test_tape_path_equals_the_fast_batched_path(sphere):
    """The differentiable rollout and simulate_batch (B scenes, fast path) give the same frames."""
    pr, p = sphere["problem"], sphere["params"]
    s = p.stiffness(sphere["x_true"])
    out = simulate_batch(pr, np.stack([s, s]), pokes=[0, 1])
    diff = np.abs(out["q"] - sphere["observed"]).max()
    disp = np.linalg.norm(sphere["observed"] - pr.V[None, None], axis=3).max()
    assert diff < 1e-6, f"tape path differs from the fast path by {diff:.3e} m"
    assert disp > 0.008, f"the pokes should dent the sphere, max displacement {disp * 1e3:.2f} mm"


@pytest.mark.parametrize("kind", ["region", "exponent"])
def test_rollout_gradient_matches_central_fd(sphere, kind):
    """Checkpointed tape gradient of the loss w.r.t. the log parameters vs central FD of full rollouts.

    The exponent moves s across the tracking-weight clamp max(s, 0.05) on the lower sphere
    (a kink of the loss), so its FD step is smaller.
    """
    pr, ro = sphere["problem"], sphere["rollout"]
    obs, w = observation_weights(pr, sphere["observed"], pr.frames)
    p = sphere["params"] if kind == "region" else tp.ExponentParams(pr.distance_hat, exponent=2.0, scale=1.5)
    x = p.x0.copy()
    q = ro.forward(p.stiffness(x), p.scale(x))
    loss, adj = _loss(q, obs, w)
    g = p.vjp(x, *ro.backward(adj))
    eps = 0.02 if kind == "region" else 0.003
    for k in range(len(x)):
        d = np.zeros(len(x))
        d[k] = eps
        lp = _loss(ro.forward(p.stiffness(x + d), p.scale(x + d)), obs, w)[0]
        lm = _loss(ro.forward(p.stiffness(x - d), p.scale(x - d)), obs, w)[0]
        fd = (lp - lm) / (2 * eps)
        if abs(fd) < 1e-3 * np.abs(g).max():
            continue  # too small to compare at this step (e.g. the untouched region)
        rel = abs(g[k] - fd) / abs(fd)
        assert rel < 0.03, f"{kind} {p.names[k]}: tape {g[k]:.6e} vs FD {fd:.6e} (rel {rel:.2%}), loss {loss:.4g}"


def test_recovers_region_stiffness_from_uniform_start(sphere):
    """Observed with factors 0.25 / 4 on the poked regions; a uniform start recovers both within 10 %.

    80 iterations: with the substep contact planes (kernels/xpbd_planes.py) the vertex under each fingertip
    stays on it and the sphere dents around the finger; with the former per-iteration SDF it slid off the tip
    and the coarse sphere let the finger through between vertices (no vertex within 3.4 mm of the finger at
    the deepest frames), which made the stiff region's loss steeper (40 iterations then sufficed, and at
    0.1 mm of noise the stiff region's std was 10.0 % of its factor against the 10 % that counts as
    constrained; 0.05 mm halves it, the untouched region stays at ~23 %)."""
    pr, p = sphere["problem"], sphere["params"]
    res = fit_stiffness(pr, sphere["observed"], p, iterations=80, lr=0.15, lr_final=0.01, progress=False,
                        rollout=sphere["rollout"], probes=8, noise_mm=0.05)
    assert res.history[0]["loss"] > 100 * res.loss, f"loss only fell {res.history[0]['loss']:.3g} -> {res.loss:.3g} mm^2"
    for name in ("front", "left"):
        err = res.values[name] / TRUE[name] - 1.0
        assert abs(err) < 0.10, f"{name}: fitted {res.values[name]:.4f}, true {TRUE[name]} ({err:+.1%}); all {res.values}"
    ident = res.identifiability["parameters"]
    assert ident["front"]["constrained"] and ident["left"]["constrained"], f"poked regions: {ident}"
    assert not ident["top"]["constrained"], f"the untouched region should be reported unconstrained: {ident['top']}"
    assert ident["top"]["relative"] < 0.2, f"top relative sensitivity {ident['top']['relative']:.3f}"


def test_identifiability_probe_estimate_is_unbiased(sphere):
    """diag(J^T J) from 24 probes vs J from central FD of the residual (the touched regions)."""
    pr, p, ro = sphere["problem"], sphere["params"], sphere["rollout"]
    x = np.log([0.5, 2.0, 1.0])
    obs, w = observation_weights(pr, sphere["observed"], pr.frames)
    root = np.sqrt(w / w.sum())[..., None] * 1e3
    est = identifiability(pr, sphere["observed"], p, x, rollout=ro, probes=24)["parameters"]
    for k, name in enumerate(p.names[:2]):
        d = np.zeros(3)
        d[k] = 0.01
        J = root * (ro.forward(p.stiffness(x + d), 1.0) - ro.forward(p.stiffness(x - d), 1.0)) / 0.02
        exact = float(np.sum(J.astype(np.float64) ** 2))
        ratio = est[name]["gn_diag"] / exact
        assert 0.5 < ratio < 1.5, f"{name}: probe diag {est[name]['gn_diag']:.4g} vs FD {exact:.4g} (ratio {ratio:.2f})"


def test_observation_errors(sphere, tmp_path):
    pr = sphere["problem"]
    with pytest.raises(ShapeError, match="observed must have shape"):
        observation_weights(pr, np.zeros((3, 7, 3)), 3)
    with pytest.raises(ShapeError, match="frames"):
        observation_weights(pr, np.zeros((2, 2, pr.vertex_count, 3)), 6)
    with pytest.raises(DatasetError, match="no finite observation"):
        observation_weights(pr, np.full((2, 6, pr.vertex_count, 3), np.nan), 6)
    np.savez(tmp_path / "x.npz", other=np.zeros(3))
    with pytest.raises(DatasetError, match="no 'head_vertices'"):
        load_observed(tmp_path / "x.npz", pr)
    np.savez(tmp_path / "y.npz", head_vertices=np.zeros((2, 5, 3)))
    with pytest.raises(ShapeError, match="head_vertices has shape"):
        load_observed(tmp_path / "y.npz", pr)
    (tmp_path / "z.npz").write_text("not a zip")
    with pytest.raises(DatasetError, match="not a readable npz"):
        load_observed(tmp_path / "z.npz", pr)
    with pytest.raises(SolverError, match="frames must be in"):
        Rollout(pr, frames=99)


# ----------------------------------------------------------------------------- sweeps

def test_parse_param():
    assert parse_param("exponent=1,2,4") == ("exponent", [1.0, 2.0, 4.0])
    for bad in ("exponent", "scale=a,b", "scale=0,1", "scale="):
        with pytest.raises(SceneError):
            parse_param(bad)


def test_sweep_batched_rows_equal_single_runs_and_order_stiffness():
    """Each batched run equals the same run alone; a softer poked region dents more."""
    pr = sphere_problem()
    rows = run_sweep(pr, {"front": [0.25, 1.0, 4.0], "scale": [1.0, 2.0]}, batch=4, progress=False)
    assert len(rows) == 6 and [r["front"] for r in rows[:2]] == [0.25, 0.25]
    s = pr.base_stiffness + pr.regions["front"] * math.log(4.0) / tp.LOG_RATIO
    alone = simulate_batch(pr, s[None], scales=[2.0])
    ref = run_metrics(pr, alone["q"][0], alone["phi_min"][0])
    row = rows[5]
    assert abs(row["front_mean_mm"] - ref["front_mean_mm"]) < 1e-6, f"batched {row['front_mean_mm']} vs alone {ref['front_mean_mm']}"
    means = [r["front_mean_mm"] for r in rows if r["scale"] == 1.0]
    assert means[0] > means[1] > means[2], f"front mean |u| should fall with stiffness: {means}"
    assert all(r["max_penetration_mm"] < 0.5 for r in rows), [r["max_penetration_mm"] for r in rows]
    with pytest.raises(SceneError, match="cannot sweep"):
        run_sweep(pr, {"nonsense": [1.0]}, progress=False)


# ----------------------------------------------------------------------------- scene files and the command

SCENE = {"frames": 4, "hand": {"target": "left_cheek", "keyframes": [[0, -0.004], [3, 0.008]]},
         "solver": {"substeps": 2, "iterations": 2}, "stiffness": {"kind": "ssd", "exponent": 4},
         "output": {"usd": False}}


def _cli(argv):
    from decafsim.commands import tune

    p = argparse.ArgumentParser()
    p.add_argument("--quiet", action="store_true")
    tune.add_arguments(p)
    return tune.run(p.parse_args(argv))


@pytest.fixture(scope="module")
def scene_run(tmp_path_factory):
    """A 4-frame default-head poke written as `decafsim simulate` writes it."""
    from decafsim.sim.scenario import load_scenario
    from decafsim.sim.simulation import run_scenario

    d = tmp_path_factory.mktemp("tune")
    (d / "scene.json").write_text(json.dumps(SCENE))
    result = run_scenario(load_scenario(d / "scene.json"), progress=False)
    result.recording.save(d / "obs.npz")
    return d, result


def test_problem_from_scenario_reproduces_simulate(scene_run):
    """TuneProblem.from_scenario + Rollout give run_scenario's frames: the observed run has loss 0."""
    from decafsim.sim.scenario import load_scenario

    d, result = scene_run
    pr = TuneProblem.from_scenario(load_scenario(d / "scene.json"))
    q = Rollout(pr).forward(pr.base_stiffness, 1.0)[0]
    diff = np.abs(q - result.recording.head_vertices).max()
    assert diff < 1e-7, f"tuning rollout differs from run_scenario by {diff:.3e} m"
    m = run_metrics(pr, q, np.zeros(pr.frames))
    assert abs(m["max_displacement_mm"] - result.metrics["max_displacement_mm"]) < 1e-4
    assert m["left_cheek_max_mm"] > 5.0 and m["forehead_max_mm"] < 0.5, m


def test_tune_fit_command_writes_outputs(scene_run):
    from decafsim.stiffness import StiffnessMap

    d, result = scene_run
    out = d / "fit"
    rc = _cli(["--quiet", "fit", str(d / "scene.json"), "--observed", str(d / "obs.npz"), "--regions", "left_cheek,forehead",
               "--iterations", "2", "--probes", "2", "--out", str(out)])
    assert rc == 0
    summary = json.loads((out / "fit.json").read_text())
    assert summary["loss_mm2"] < 1e-9, f"fit from the true map should have loss 0, got {summary['loss_mm2']}"
    assert summary["values"] == {"left_cheek": 1.0, "forehead": 1.0}, summary["values"]
    ident = summary["identifiability"]["parameters"]
    assert ident["left_cheek"]["relative"] == 1.0 and ident["forehead"]["relative"] < 0.05, ident
    smap = StiffnessMap.load(out / "stiffness.npz")
    assert np.allclose(smap.stiffness, result.recording.stiffness, atol=1e-6)
    for name in ("loss.png", "stiffness.png", "fit.npz", "fitted_frames.npz", "fitted.usda", "fitted.usdc"):
        assert (out / name).is_file(), f"missing {name}"
    from decafsim.usd import read_primvars

    pv = read_primvars(out / "fitted.usda")
    assert "stiffness" in pv, f"no stiffness primvar: {sorted(pv)}"
    assert np.allclose(pv["stiffness"], smap.stiffness, atol=1e-6)


def test_tune_sweep_command(scene_run):
    d, result = scene_run
    out = d / "sweep"
    rc = _cli(["--quiet", "sweep", str(d / "scene.json"), "--param", "exponent=2,4", "--param", "scale=1", "--out", str(out)])
    assert rc == 0
    doc = json.loads((out / "sweep.json").read_text())
    runs = doc["runs"]
    assert [(r["exponent"], r["scale"]) for r in runs] == [(2.0, 1.0), (4.0, 1.0)]
    # exponent 4, scale 1 is the scene itself
    assert abs(runs[1]["max_displacement_mm"] - result.metrics["max_displacement_mm"]) < 1e-4, runs[1]
    csv_lines = (out / "sweep.csv").read_text().splitlines()
    assert len(csv_lines) == 3 and csv_lines[0].startswith("run,exponent,scale")
    assert (out / "metrics.png").stat().st_size > 1000 and (out / "heatmaps.png").stat().st_size > 1000


def test_tune_command_errors(scene_run):
    d, _ = scene_run
    base = ["--quiet", "fit", str(d / "scene.json"), "--observed", str(d / "obs.npz"), "--out", str(d / "bad")]
    with pytest.raises(StiffnessError, match="unknown region"):
        _cli(base + ["--regions", "ear"])
    with pytest.raises(StiffnessError, match="--bounds"):
        _cli(base + ["--bounds", "1"])
    with pytest.raises(StiffnessError, match="--start-value"):
        _cli(base + ["--start", "uniform", "--start-value", "2"])
    with pytest.raises(SceneError, match="at least one --param"):
        _cli(["sweep", str(d / "scene.json"), "--out", str(d / "bad")])
    with pytest.raises(SystemExit) as exit_info:  # argparse: the sub-command is required, a usage error
        _cli([])
    assert exit_info.value.code == 2, exit_info.value.code


@pytest.mark.parametrize("kind", ["exponent", "vertex"])
def test_tune_fit_command_other_params(scene_run, kind):
    """The exponent and per-vertex parameterisations run end to end; the scene's own map has loss 0."""
    d, _ = scene_run
    out = d / f"fit_{kind}"
    rc = _cli(["--quiet", "fit", str(d / "scene.json"), "--observed", str(d / "obs.npz"), "--params", kind,
               "--iterations", "1", "--probes", "0", "--no-usd", "--out", str(out)])
    assert rc == 0
    summary = json.loads((out / "fit.json").read_text())
    assert summary["loss_mm2"] < 1e-6, f"{kind}: loss at the scene's own stiffness {summary['loss_mm2']}"
    if kind == "exponent":
        assert abs(summary["values"]["exponent"] - 4.0) < 1e-6 and abs(summary["values"]["scale"] - 1.0) < 1e-6
    assert (out / "stiffness.npz").is_file() and not (out / "fitted.usda").exists()
