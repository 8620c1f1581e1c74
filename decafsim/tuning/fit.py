"""Stiffness calibration by gradient descent through the differentiable XPBD rollout (issue #7).

Loss: the mean squared distance [mm^2] between simulated and observed head vertices over the
observed (finite, unpinned) vertex-frames,

    loss(x) = sum_{p,t,i} w_pti |q_pti(x) - o_pti|^2 / sum w   (+ params.prior(x)),

with q from :class:`Rollout` (the scene of :class:`~decafsim.tuning.sweep.TuneProblem`,
P pokes as P scenes of one differentiable Model) and x the log parameters of a
:mod:`decafsim.tuning.params` parameterisation. Gradients: Warp's wp.Tape through
``SolverXPBD`` one frame at a time (checkpointing: the forward keeps only the frame-end
states; the backward re-runs each frame under a fresh tape, seeds it with the adjoint of
the next frame's state, and hands the adjoint of its input state on), so memory is one
frame's buffers whatever the length of the rollout. The tape gives dL/d(vertex_stiffness),
dL/d(stiffness_scale) and dL/d(track_weight) (the skull-backing weights follow s); the chain
rule through the parameterisation runs on the host. Optimiser: Adam on x, projected onto
the box bounds, cosine learning-rate decay; the best iterate is returned.

Identifiability: the Gauss-Newton matrix J^T J of the residual r = sqrt(w / sum w)(q - o)
[mm] has diagonal E[(J^T z)_p^2] for random z with E[z z^T] = I (Rademacher probes): each
probe is one tape backward seeded with z. With independent observation noise sigma [mm]
per coordinate, std(x_p) >= sigma / sqrt(sum w * diag_p) (the Cramer-Rao bound, ignoring
correlations between parameters, so optimistic); a parameter is reported as constrained
when that standard deviation resolves a 10 % change of its factor.
"""

import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import DatasetError, ShapeError, SolverError
from .sweep import TRACK_WEIGHT_MIN, TuneProblem, _solver, build_model, set_frame, track_weights

__all__ = ["Rollout", "load_observed", "FitResult", "fit_stiffness", "identifiability", "fitted_map", "fitted_recording"]


def load_observed(path, problem: TuneProblem) -> np.ndarray:
    """Observed head vertices [m] float64 [T, n, 3] from an npz with ``head_vertices`` (Recording.save).

    NaN marks a vertex not observed at that frame (e.g. outside a scan).
    """
    import zipfile

    try:
        with np.load(path, allow_pickle=False) as data:
            if "head_vertices" not in data.files:
                raise DatasetError(f"{path}: no 'head_vertices' array (keys {data.files}); write it with Recording.save "
                                   "or save head vertices [frames, vertices, 3] in metres under that key")
            obs = np.asarray(data["head_vertices"], np.float64)
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise DatasetError(f"{path}: not a readable npz ({exc})") from exc
    if obs.ndim != 3 or obs.shape[1:] != (problem.vertex_count, 3):
        raise ShapeError(f"{path}: head_vertices has shape {obs.shape}, the scene's head needs [frames, {problem.vertex_count}, 3]")
    return obs


class Rollout:
    """Differentiable rollout of a problem's P pokes (P scenes sharing one stiffness).

    Args:
        problem: the scene. frames: frames to simulate (default all). device: Warp device.
    """

    def __init__(self, problem: TuneProblem, *, frames=None, device=None):
        import warp as wp

        self.wp = wp
        self.problem = problem
        self.frames = problem.frames if frames is None else int(frames)
        if not 1 <= self.frames <= problem.frames:
            raise SolverError(f"frames must be in [1, {problem.frames}], got {frames}")
        P, n = problem.poke_count, problem.vertex_count
        self.pokes = np.arange(P)
        self.model = build_model(problem, P, device=device, requires_grad=True)
        self.control = self.model.control()
        self.solver = _solver(problem, self.model, tape_frames=1)
        self.states = [self.model.state() for _ in range(self.frames + 1)]
        self._in, self._out = self.model.state(), self.model.state()
        self.shape = (P, n)
        self.forward_s = 0.0
        self.backward_s = 0.0

    def forward(self, stiffness, scale=1.0) -> np.ndarray:
        """Simulate with per-vertex s [n] and stiffness scale; positions [m] float32 [P, T, n, 3]."""
        wp, pr = self.wp, self.problem
        t0 = time.perf_counter()
        P, n = self.shape
        s = np.asarray(stiffness, np.float64)
        self.model.vertex_stiffness.assign(np.tile(s, P).astype(np.float32))
        self.model.stiffness_scale.assign(np.full(P, scale, np.float32))
        self.control.track_weight.assign(np.tile(track_weights(s, pr.track_scale), P).astype(np.float32))
        self._s = s
        q = np.empty((P, self.frames, n, 3), np.float32)
        for f in range(self.frames):
            set_frame(self.control, pr, f, self.pokes)
            self.solver.step(self.states[f], self.states[f + 1], self.control, pr.dt)
            q[:, f] = self.states[f + 1].q.numpy().reshape(P, n, 3)
        wp.synchronize_device(self.model.device)
        self.forward_s += time.perf_counter() - t0
        return q

    def backward(self, adjoint) -> tuple:
        """Vector-Jacobian product of the last :meth:`forward`.

        Args:
            adjoint: dL/dq [P, T, n, 3] (float, per frame-end position [m]).
        Returns:
            (dL/ds [n], dL/dscale) with the tracking weights' dependence on s included.
        """
        wp, pr, m, c = self.wp, self.problem, self.model, self.control
        t0 = time.perf_counter()
        P, n = self.shape
        adj = np.asarray(adjoint, np.float32)
        if adj.shape != (P, self.frames, n, 3):
            raise ShapeError(f"adjoint must have shape {(P, self.frames, n, 3)}, got {adj.shape}")
        a_q = np.zeros((P * n, 3), np.float32)
        a_qd = np.zeros((P * n, 3), np.float32)
        warm = self.solver.warm_start  # the multipliers are part of the state the frames hand on
        a_lam = np.zeros((m.element_count if warm else 0, 2), np.float32)
        a_lt = np.zeros(P * n if warm else 0, np.float32)
        g_s = np.zeros(P * n)
        g_tw = np.zeros(P * n)
        g_scale = 0.0
        for arr in (m.vertex_stiffness, m.stiffness_scale, c.track_weight):
            arr.grad.zero_()
        check, self.solver.check_finite = self.solver.check_finite, False  # the forward checked these frames
        try:
            for f in reversed(range(self.frames)):
                set_frame(c, pr, f, self.pokes)
                self._in.assign(self.states[f])
                self._in.q.grad.zero_()
                self._in.qd.grad.zero_()
                if warm:
                    self._in.multipliers.grad.zero_()
                    self._in.track_multipliers.grad.zero_()
                tape = wp.Tape()
                with tape:
                    self.solver.step(self._in, self._out, c, pr.dt)
                seeds = {self._out.q: wp.array(a_q + adj[:, f].reshape(-1, 3), dtype=wp.vec3, device=m.device),
                         self._out.qd: wp.array(a_qd, dtype=wp.vec3, device=m.device)}
                if warm:
                    seeds[self._out.multipliers] = wp.array(a_lam, dtype=wp.vec2, device=m.device)
                    seeds[self._out.track_multipliers] = wp.array(a_lt, dtype=float, device=m.device)
                tape.backward(grads=seeds)
                a_q = self._in.q.grad.numpy().copy()
                a_qd = self._in.qd.grad.numpy().copy()
                if warm:
                    a_lam = self._in.multipliers.grad.numpy().copy()
                    a_lt = self._in.track_multipliers.grad.numpy().copy()
                g_s += m.vertex_stiffness.grad.numpy()
                g_tw += c.track_weight.grad.numpy()
                g_scale += float(m.stiffness_scale.grad.numpy().sum())
                tape.zero()
        finally:
            self.solver.check_finite = check
        g_s = g_s.reshape(P, n).sum(axis=0)
        g_tw = g_tw.reshape(P, n).sum(axis=0)
        g_s += g_tw * pr.track_scale * (self._s > TRACK_WEIGHT_MIN)
        self.backward_s += time.perf_counter() - t0
        return g_s, g_scale


def observation_weights(problem: TuneProblem, observed, frames) -> tuple:
    """(observed [P, T, n, 3] with NaN -> 0, weights [P, T, n]: 1 on finite, unpinned vertex-frames)."""
    o = np.asarray(observed, np.float64)
    if o.ndim == 3:
        o = o[None]
    P = problem.poke_count
    if o.ndim != 4 or o.shape[0] != P or o.shape[2:] != (problem.vertex_count, 3):
        raise ShapeError(f"observed must have shape [frames, {problem.vertex_count}, 3] (one poke) or "
                         f"[{P}, frames, {problem.vertex_count}, 3], got {np.shape(observed)}")
    if o.shape[1] < frames:
        raise ShapeError(f"observed has {o.shape[1]} frames, the fit uses {frames}; pass frames <= {o.shape[1]}")
    o = o[:, :frames]
    w = np.isfinite(o).all(axis=3) & ~problem.pinned[None, None]
    if not w.any():
        raise DatasetError("no finite observation on an unpinned vertex: nothing to fit")
    return np.where(w[..., None], o, 0.0), w.astype(np.float64)


@dataclass
class FitResult:
    """What :func:`fit_stiffness` found.

    Attributes:
        names: parameter names. x: best log parameters [p]. values: {name: factor / exponent}.
        stiffness: per-vertex s [n] of the best x (may leave [0, 1]). scale: stiffness_scale.
        loss: best data loss [mm^2]. history: per iteration {"loss", "prior", "grad_norm", "x"}.
        identifiability: see :func:`identifiability` (None if not computed).
        seconds: wall time; forward_s / backward_s: time in the rollout's forward / backward.
    """

    names: list
    x: np.ndarray
    values: dict
    stiffness: np.ndarray
    scale: float
    loss: float
    history: list = field(default_factory=list)
    identifiability: dict | None = None
    seconds: float = 0.0
    forward_s: float = 0.0
    backward_s: float = 0.0


def _loss(q, obs, w):
    r = q.astype(np.float64) - obs
    total = w.sum()
    loss = 1e6 * float(np.sum(w[..., None] * r * r)) / total
    return loss, (2e6 / total) * w[..., None] * r


def fit_stiffness(problem: TuneProblem, observed, params, *, iterations=40, lr=0.1, lr_final=0.01, frames=None,
                  device=None, progress=True, rollout=None, probes=0, noise_mm=0.1, seed=0) -> FitResult:
    """Fit ``params`` so the simulated head matches ``observed`` (Adam on the log parameters).

    Args:
        problem: the scene. observed: head vertices [m] [T, n, 3] (or [P, T, n, 3]); NaN = unobserved.
        params: a parameterisation of :mod:`decafsim.tuning.params` (its x0 is the start).
        iterations: Adam steps. lr, lr_final: step size in log units, cosine-decayed from lr to lr_final.
        frames: frames of the rollout (default: all the problem's and the observation's).
        probes: > 0 computes :func:`identifiability` at the result with that many probes.
        noise_mm: observation noise sigma [mm] for the identifiability report.
    """
    from tqdm import tqdm

    t_start = time.perf_counter()
    o = np.asarray(observed)
    T = min(problem.frames, o.shape[-3]) if frames is None else int(frames)
    obs, w = observation_weights(problem, observed, T)
    ro = rollout or Rollout(problem, frames=T, device=device)
    x = params.clip(params.x0)
    mom, vel = np.zeros_like(x), np.zeros_like(x)
    b1, b2, eps = 0.9, 0.999, 1e-8
    best = (math.inf, x.copy(), math.inf)
    history = []
    bar = tqdm(range(iterations), desc="fit", unit="it", disable=not progress, leave=False)
    for it in bar:
        s, sc = params.stiffness(x), params.scale(x)
        q = ro.forward(s, sc)
        loss, adj = _loss(q, obs, w)
        if not math.isfinite(loss):
            raise SolverError(f"fit: the loss became {loss} at iteration {it} (x = {x.tolist()}); lower lr or tighten the bounds")
        g_s, g_scale = ro.backward(adj)
        g = params.vjp(x, g_s, g_scale)
        pv, pg = params.prior(x)
        g = g + pg
        history.append({"loss": loss, "prior": pv, "grad_norm": float(np.linalg.norm(g)), "x": x.tolist()})
        if loss + pv < best[0]:
            best = (loss + pv, x.copy(), loss)
        bar.set_postfix(loss=f"{loss:.4g} mm2")
        step_lr = lr_final + 0.5 * (lr - lr_final) * (1.0 + math.cos(math.pi * it / max(iterations - 1, 1)))
        mom = b1 * mom + (1 - b1) * g
        vel = b2 * vel + (1 - b2) * g * g
        mhat = mom / (1 - b1 ** (it + 1))
        vhat = vel / (1 - b2 ** (it + 1))
        x = params.clip(x - step_lr * mhat / (np.sqrt(vhat) + eps))
    # the last update is evaluated too
    s, sc = params.stiffness(x), params.scale(x)
    loss, _ = _loss(ro.forward(s, sc), obs, w)
    pv, _ = params.prior(x)
    history.append({"loss": loss, "prior": pv, "grad_norm": float("nan"), "x": x.tolist()})
    if loss + pv < best[0]:
        best = (loss + pv, x.copy(), loss)
    xb = best[1]
    result = FitResult(names=list(params.names), x=xb, values=params.values(xb), stiffness=params.stiffness(xb),
                       scale=params.scale(xb), loss=best[2], history=history)
    if probes:
        result.identifiability = identifiability(problem, observed, params, xb, rollout=ro, frames=T, probes=probes,
                                                 noise_mm=noise_mm, seed=seed)
    result.seconds = time.perf_counter() - t_start
    result.forward_s, result.backward_s = ro.forward_s, ro.backward_s
    return result


def identifiability(problem: TuneProblem, observed, params, x, *, rollout=None, frames=None, probes=8, noise_mm=0.1,
                    seed=0, device=None) -> dict:
    """Which parameters the observation constrains, at log parameters ``x``.

    Returns {name: {"gradient": dL/dx_p [mm^2], "gn_diag": diag(J^T J)_p [mm^2] (estimated from
    ``probes`` Rademacher probes, relative error ~ sqrt(2 / probes) at worst), "loss_change_10pct":
    the Gauss-Newton loss increase [mm^2] of a 10 % change of the factor, "std_log": the
    Cramer-Rao standard deviation of x_p at noise ``noise_mm``, "std_percent": the same as a
    percentage of the factor, "relative": sqrt(gn_diag) / max, "constrained": std_log <= log 1.1}}.
    """
    o = np.asarray(observed)
    T = min(problem.frames, o.shape[-3]) if frames is None else int(frames)
    obs, w = observation_weights(problem, observed, T)
    ro = rollout or Rollout(problem, frames=T, device=device)
    q = ro.forward(params.stiffness(x), params.scale(x))
    loss, adj = _loss(q, obs, w)
    grad = params.vjp(x, *ro.backward(adj)) + params.prior(x)[1]
    rng = np.random.default_rng(seed)
    total = w.sum()
    root = np.sqrt(w / total)[..., None] * 1e3  # dr/dq [1/m -> mm]
    acc = np.zeros(len(params.names))
    for _ in range(int(probes)):
        z = rng.choice([-1.0, 1.0], size=q.shape)
        g = params.vjp(x, *ro.backward(root * z))
        acc += g * g
    diag = acc / max(int(probes), 1)
    lg = math.log(1.1)
    std = noise_mm / np.sqrt(np.maximum(diag * total, 1e-300))
    top = float(np.sqrt(diag.max())) if diag.max() > 0 else 1.0
    out = {}
    for k, name in enumerate(params.names):
        out[name] = {"gradient": float(grad[k]), "gn_diag": float(diag[k]), "loss_change_10pct": float(diag[k] * lg * lg),
                     "std_log": float(std[k]), "std_percent": float(100.0 * math.expm1(min(std[k], 20.0))),
                     "relative": float(math.sqrt(diag[k]) / top), "constrained": bool(std[k] <= lg)}
    return {"loss": loss, "noise_mm": float(noise_mm), "probes": int(probes), "observations": int(total), "parameters": out}


def fitted_map(problem: TuneProblem, result: FitResult):
    """The fit as a :class:`decafsim.stiffness.StiffnessMap` (s clipped to [0, 1]) and the clipped-vertex count."""
    from ..stiffness import StiffnessMap

    s = np.asarray(result.stiffness, np.float64)
    clipped = int(np.count_nonzero((s < 0.0) | (s > 1.0)))
    exponent = float(result.values.get("exponent", problem.exponent))
    return StiffnessMap.from_vertex_stiffness(np.clip(s, 0.0, 1.0).astype(np.float32), problem.F, exponent=exponent), clipped


def fitted_recording(problem: TuneProblem, result: FitResult, *, frames=None, device=None, rollout=None):
    """A :class:`decafsim.sim.recording.Recording` of the fitted run (poke 0), stiffness = the clipped fit: the dynamic
    XPBD run, or with a :class:`~decafsim.tuning.static_fit.StaticRollout` as ``rollout`` its equilibria (the model
    the fit used)."""
    from .. import __version__
    from ..sim.recording import Recording
    from .static_fit import StaticRollout
    from .sweep import simulate_batch

    if isinstance(rollout, StaticRollout):
        q = rollout.forward(result.stiffness, result.scale)
        out = {"q": q[:, :frames] if frames else q, "contact": rollout.contact[:, :frames] if frames else rollout.contact}
    else:
        out = simulate_batch(problem, result.stiffness[None], scales=[result.scale], frames=frames, device=device)
    T = out["q"].shape[1]
    hv = None if problem.hand_vertices is None else np.asarray(problem.hand_vertices)[0, :T]
    return Recording(
        fps=problem.fps, head_faces=problem.F, head_rest=problem.V.astype(np.float32), head_vertices=out["q"][0],
        head_contact=out["contact"][0], stiffness=np.clip(result.stiffness, 0.0, 1.0).astype(np.float32),
        hand_faces=problem.hand_faces if hv is not None else None, hand_vertices=hv,
        skull_vertices=problem.skull_V, skull_faces=problem.skull_F,
        params={"fit": {k: v for k, v in result.values.items()} if len(result.names) <= 64 else {"parameters": len(result.names)},
                "fit_loss_mm2": result.loss, "stiffness_scale": result.scale, "decafsim_version": __version__, **problem.params},
    )
