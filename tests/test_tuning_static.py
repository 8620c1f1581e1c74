"""Stiffness fitted through the quasi-static rollout (decafsim.tuning.static_fit): its gradient against finite
differences, and a fit that does not depend on the solver's settings (the same observation, two settings, the same
stiffness within 2 %)."""

import numpy as np
import pytest

from decafsim.tuning import params as tp
from decafsim.tuning.fit import _loss, fit_stiffness, observation_weights
from decafsim.tuning.static_fit import StaticRollout
from finite_difference import fd_slope
from test_tuning import TRUE, sphere_problem


@pytest.fixture(scope="module")
def static_sphere():
    """The tuning tests' icosphere head (poked front and left, 6 frames), observed at rest under each frame's pose with
    the factors TRUE, solved tightly (rtol 1e-6)."""
    pr = sphere_problem()
    params = tp.RegionParams(pr.base_stiffness, {k: pr.regions[k] for k in TRUE})
    x_true = np.log([TRUE[k] for k in params.names])
    observed = StaticRollout(pr, rtol=1e-6, tol=1e-9).forward(params.stiffness(x_true), 1.0)
    return dict(problem=pr, params=params, x_true=x_true, observed=observed)


def test_static_rollout_gradient_matches_finite_differences(static_sphere):
    """dL/dx of the region factors by the adjoint against a cubic least-squares slope of the loss over 9 steps of
    +-6 % (tight solves: rtol 1e-6), at a start off the truth; 2 % plus four standard errors."""
    pr, p = static_sphere["problem"], static_sphere["params"]
    ro = StaticRollout(pr, rtol=1e-6, tol=1e-9)
    obs, w = observation_weights(pr, static_sphere["observed"], pr.frames)
    x0 = static_sphere["x_true"] + np.array([0.3, -0.4, 0.2])
    loss, adj = _loss(ro.forward(p.stiffness(x0), p.scale(x0)), obs, w)
    g = p.vjp(x0, *ro.backward(adj))
    for k, name in enumerate(p.names):
        if name == "top":
            continue  # never touched: no gradient to compare
        e = np.zeros_like(x0)
        e[k] = 1.0
        slope, se = fd_slope(lambda eps: _loss(ro.forward(p.stiffness(x0 + eps * e), 1.0), obs, w)[0], eps=0.06, points=9)
        assert abs(g[k] - slope) <= 0.02 * abs(slope) + 4 * se, (
            f"{name}: adjoint {g[k]:.6e} vs finite differences {slope:.6e} +- {se:.1e} mm^2 (loss {loss:.4g})")
        assert 4 * se < 0.02 * abs(slope), f"{name}: the finite differences do not resolve 2 % ({slope:.3e} +- {se:.1e})"


def test_fitted_stiffness_does_not_depend_on_the_solver_settings(static_sphere):
    """The same observation fitted from a uniform start with two settings of the static solve (one load increment at
    rtol 1e-4; two increments at rtol 1e-3): the poked regions' factors agree within 2 % and each is within 2 % of the
    truth (the dynamic XPBD fit's factors move with its substeps: docs/tuning.md)."""
    pr, p = static_sphere["problem"], static_sphere["params"]
    fits = {}
    for label, kw in (("1 increment, rtol 1e-4", dict(increments=1, rtol=1e-4)),
                      ("2 increments, rtol 1e-3", dict(increments=2, rtol=1e-3))):
        res = fit_stiffness(pr, static_sphere["observed"], p, iterations=100, lr=0.3, lr_final=0.01, progress=False,
                            rollout=StaticRollout(pr, **kw))
        assert res.history[0]["loss"] > 100 * res.loss, f"{label}: loss {res.history[0]['loss']:.3g} -> {res.loss:.3g}"
        fits[label] = res.values
    (la, a), (lb, b) = fits.items()
    for name in ("front", "left"):
        assert abs(a[name] / b[name] - 1.0) < 0.02, f"{name}: {a[name]:.4f} ({la}) vs {b[name]:.4f} ({lb})"
        for label, v in fits.items():
            assert abs(v[name] / TRUE[name] - 1.0) < 0.02, f"{name} ({label}): {v[name]:.4f}, true {TRUE[name]}"


def test_tune_fit_command_with_the_static_solver(tmp_path):
    """`decafsim tune fit --solver static` on the default head (4 frames, skull collider): observed at rest with the
    scene's own map, the fit from that map has loss ~0 and keeps the factors at 1; fit.json names the solver."""
    import json

    from decafsim.sim.scenario import load_scenario
    from decafsim.tuning.sweep import TuneProblem
    from test_tuning import SCENE, _cli

    (tmp_path / "scene.json").write_text(json.dumps(SCENE))
    pr = TuneProblem.from_scenario(load_scenario(tmp_path / "scene.json"))
    q = StaticRollout(pr).forward(pr.base_stiffness, 1.0)[0]
    np.savez(tmp_path / "obs.npz", head_vertices=q)
    out = tmp_path / "fit"
    rc = _cli(["--quiet", "fit", str(tmp_path / "scene.json"), "--observed", str(tmp_path / "obs.npz"), "--regions",
               "left_cheek,forehead", "--iterations", "1", "--probes", "0", "--no-usd", "--solver", "static",
               "--out", str(out)])
    assert rc == 0
    summary = json.loads((out / "fit.json").read_text())
    assert summary["solver"] == "static", summary
    assert summary["loss_mm2"] < 1e-9, f"the fit from the observing map should have loss 0, got {summary['loss_mm2']}"
    assert summary["values"] == {"left_cheek": 1.0, "forehead": 1.0}, summary["values"]
    from decafsim.sim.recording import Recording

    fitted = Recording.load(out / "fitted_frames.npz")  # the static fit's own equilibria, not a dynamic run
    diff = float(np.abs(fitted.head_vertices - q).max())
    assert diff < 1e-7, f"fitted_frames.npz differs from the static equilibria by {diff:.3e} m"
