"""Global fitting (paper Sec. 3.3): Warp terms (Eq. 9-11) against NumPy oracles and finite differences, the torch
head against the NumPy model, the hand bridge's gradient, fits of a synthetic episode, determinism, errors, CLI."""

import argparse
import dataclasses
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from decafsim.errors import DatasetError, DecafsimError, ShapeError, TrainingError  # noqa: E402
from decafsim.learning.fitting import (DepthPriorSamples, FitConfig, FitInputs, FitParams, fit_metrics,  # noqa: E402
                                       fit_sequence)
from decafsim.learning.fitting_terms import TERM_SLOTS, GeometryTerms, HandFK, TorchHeadModel  # noqa: E402


pytestmark = pytest.mark.usefixtures("torch_one_thread")


# ``assets`` and ``episode``: tests/conftest.py


# ------------------------------------------------------------------------------------------------ NumPy oracles
def _dihedral(P, bends):
    p1, p2, p3, p4 = (P[..., bends[:, k], :] for k in range(4))
    e = p2 - p1
    na, nb = np.cross(e, p3 - p1), np.cross(p1 - p2, p4 - p2)
    s = np.einsum("...i,...i->...", np.cross(na, nb), e) / np.linalg.norm(e, axis=-1)
    return np.arctan2(s, np.einsum("...i,...i->...", na, nb))


def _oracle(head, reg_head, reg_rest, disp, p0, hand, fc, hc, edges, s_edge, bends, s_bend, radius):
    """Float64 values of the 6 slots (TERM_SLOTS) for a sphere-like head of the given radius (inside = |x| < radius)."""
    T = len(head)
    out = np.zeros(6)
    for t in range(T):
        if fc[t].any() and hc[t].any():
            d = ((head[t][fc[t]][:, None] - hand[t][hc[t]][None]) ** 2).sum(-1)
            out[0] += d.min(1).mean() / T
            out[1] += d.min(0).mean() / T
        inside = np.linalg.norm(hand[t], axis=1) < radius
        if inside.any():
            d = ((hand[t][inside][:, None] - head[t][None]) ** 2).sum(-1)
            out[2] += d.min(1).sum() / T
    l = np.linalg.norm(reg_head[:, edges[:, 1]] - reg_head[:, edges[:, 0]], axis=-1)
    l0 = np.linalg.norm(reg_rest[:, edges[:, 1]] - reg_rest[:, edges[:, 0]], axis=-1)
    out[3] = (s_edge * (l - l0) ** 2).sum() / T
    out[4] = (s_bend * (_dihedral(reg_head, bends) - _dihedral(reg_rest, bends)) ** 2).sum() / T
    out[5] = ((disp - p0) ** 2).sum() / T
    return out


@pytest.fixture(scope="module")
def sphere_case():
    """Two frames of an icosphere head (162 vertices, r = 5 cm) and 24 hand points (6 clearly inside)."""
    import trimesh

    from decafsim.geometry.topology import bend_quads, unique_edges

    rng = np.random.default_rng(7)
    m = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    V0, F = np.asarray(m.vertices), np.asarray(m.faces)
    T, V, Vh = 2, len(V0), 24
    rest = np.stack([V0 + rng.normal(0, 2e-4, V0.shape) for _ in range(T)])
    disp = rng.normal(0, 1e-3, (T, V, 3))
    head = rest + disp
    dirs = rng.normal(size=(T, Vh, 3))
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    r = np.where(np.arange(Vh) < 6, rng.uniform(0.035, 0.042, Vh), rng.uniform(0.055, 0.07, Vh))
    hand = dirs * r[None, :, None]
    fc = rng.random((T, V)) < 0.15
    hc = rng.random((T, Vh)) < 0.4
    E, B = unique_edges(F), bend_quads(F)
    s_edge, s_bend = rng.uniform(0.2, 1.0, len(E)), rng.uniform(0.2, 1.0, len(B))
    p0 = disp + rng.normal(0, 5e-4, disp.shape)
    geom = GeometryTerms(frame_count=T, head_faces=F, head_vertex_count=V, hand_vertex_count=Vh, edges=E,
                         edge_stiffness=s_edge, bends=B, bend_stiffness=s_bend, face_contact=fc, hand_contact=hc,
                         displacement0=p0)
    args = dict(head=head, reg_head=head, reg_rest=rest, disp=disp, hand=hand)
    return geom, args, dict(p0=p0, fc=fc, hc=hc, edges=E, s_edge=s_edge, bends=B, s_bend=s_bend, radius=0.05)


def _eval(geom, a):
    xs = [torch.tensor(a[k], dtype=torch.float32, requires_grad=True) for k in ("head", "reg_head", "reg_rest", "disp", "hand")]
    return geom.apply(*xs), xs


def test_geometry_terms_match_numpy_oracle(sphere_case):
    """Eq. 9 (both Chamfer directions), Eq. 10 and the three Eq. 11 terms equal their float64 NumPy values."""
    geom, a, k = sphere_case
    got = _eval(geom, a)[0].detach().numpy().astype(np.float64)
    want = _oracle(a["head"], a["reg_head"], a["reg_rest"], a["disp"], hand=a["hand"], **k)
    assert (want > 0).all(), f"every slot should be active in this case: {dict(zip(TERM_SLOTS, want))}"
    rel = np.abs(got - want) / want
    assert rel.max() < 2e-3, {s: (g, w) for s, g, w in zip(TERM_SLOTS, got, want)}
    assert geom.collision_count.tolist() == [6, 6], f"inside hand points per frame {geom.collision_count}"
    pen = geom.penetration
    assert np.allclose(pen[:, :6], 0.05 - np.linalg.norm(a["hand"][:, :6], axis=-1), atol=1.5e-3) and (pen[:, 6:] == 0).all(), pen


def test_geometry_meshes_are_built_from_the_first_evaluations_head(sphere_case):
    """The per-frame collision meshes are built at the first evaluation, from the head it is given, never over the
    zero-filled buffer (a BVH built over coincident points is one chain: on CUDA its refit then costs 11.7 ms per
    default head instead of 0.04 ms), and refit in place afterwards; the inside test stays right when the head and the
    hand move 10 cm between evaluations."""
    geom, a, _ = sphere_case
    fresh = GeometryTerms(frame_count=geom.T, head_faces=geom._indices.numpy().reshape(-1, 3), head_vertex_count=geom.V,
                          hand_vertex_count=geom.Vh, edges=geom._edges.numpy(), edge_stiffness=geom._s_edge.numpy(),
                          bends=geom._bends.numpy(), bend_stiffness=geom._s_bend.numpy(),
                          face_contact=np.zeros((geom.T, geom.V), bool), hand_contact=np.zeros((geom.T, geom.Vh), bool),
                          displacement0=np.zeros((geom.T, geom.V, 3)))
    assert fresh._meshes == [], "a mesh was built before any head was given"
    _eval(fresh, a)
    ids = [m.id for m in fresh._meshes]
    assert len(ids) == fresh.T and fresh._mesh_ids.numpy().tolist() == ids, (ids, fresh._mesh_ids.numpy())
    assert np.array_equal(fresh._meshes[0].points.numpy(), np.asarray(a["head"][0], np.float32)), "built from another head"
    moved = {**a, "head": a["head"] + [0.1, 0.0, 0.0], "hand": a["hand"] + [0.1, 0.0, 0.0]}
    _eval(fresh, moved)
    assert [m.id for m in fresh._meshes] == ids, "the meshes were rebuilt instead of refit"
    assert fresh.collision_count.tolist() == [6, 6], f"inside hand points per frame after the move {fresh.collision_count}"


@pytest.mark.parametrize("slot", range(len(TERM_SLOTS)))
def test_geometry_term_gradients_match_finite_differences(sphere_case, slot):
    """d(slot)/d(inputs) from tape.backward within 2 % (relative norm) of central differences of the float64 oracle."""
    geom, a, k = sphere_case
    loss, xs = _eval(geom, a)
    g = torch.zeros(len(TERM_SLOTS))
    g[slot] = 1.0
    loss.backward(g)
    rng = np.random.default_rng(slot)
    names = ("head", "reg_head", "reg_rest", "disp", "hand")
    h = 1e-7
    for name, x in zip(names, xs):
        got = x.grad.numpy().astype(np.float64)
        # FD along the gradient's largest entries plus a random subset of the others
        flat = np.abs(got).reshape(-1)
        pick = np.unique(np.concatenate([np.argsort(flat)[-12:], rng.choice(flat.size, 12, replace=False)]))
        fd = np.zeros(len(pick))
        for n, idx in enumerate(pick):
            vals = []
            for sgn in (1, -1):
                b = {kk: v.copy() for kk, v in a.items()}
                b[name].reshape(-1)[idx] += sgn * h
                vals.append(_oracle(b["head"], b["reg_head"], b["reg_rest"], b["disp"], hand=b["hand"], **k)[slot])
            fd[n] = (vals[0] - vals[1]) / (2 * h)
        gp = got.reshape(-1)[pick]
        scale = max(np.linalg.norm(fd), 1e-12)
        err = np.linalg.norm(gp - fd) / scale
        if np.linalg.norm(fd) < 1e-9 and np.linalg.norm(gp) < 1e-6:
            continue  # the slot does not depend on this input
        assert err < 0.02, f"{TERM_SLOTS[slot]} d/d{name}: relative error {err:.4f}; tape {gp[:4]}, FD {fd[:4]}"


def test_backward_after_a_new_evaluation_is_refused(sphere_case):
    """One tape per evaluation: backward of an older evaluation raises DecafsimError."""
    geom, a, _ = sphere_case
    first, _ = _eval(geom, a)
    second, _ = _eval(geom, a)
    with pytest.raises(DecafsimError, match="evaluated again"):
        first.sum().backward()
    second.sum().backward()


def _one_hinge_energy(points, rest, gradient=True):
    """dihedral_energy on one hinge (p1, p2, p3, p4) with stiffness 1: (energy, d energy / d points [4, 3])."""
    import warp as wp

    from decafsim.kernels import fitting as kf

    P, R = (wp.array(np.asarray(x, np.float32), dtype=wp.vec3) for x in (points, rest))
    loss, g, gr = wp.zeros(6, dtype=float), wp.zeros(4, dtype=wp.vec3), wp.zeros(4, dtype=wp.vec3)
    wp.launch(kf.dihedral_energy, 1, inputs=[wp.array(np.array([[0, 1, 2, 3]], np.int32), dtype=int),
                                             wp.array(np.ones(1, np.float32), dtype=float), 1, 4, 1.0, 4, int(gradient), 0,
                                             P, R], outputs=[loss, g, gr])
    return float(loss.numpy()[4]), g.numpy().astype(np.float64)


def _hinge(phi):
    """A unit hinge on the x axis whose wings make the signed dihedral angle phi [rad] (hinge convention of Eq. 11)."""
    p3 = np.array([0.5, 1.0, 0.0])
    p4 = np.array([0.5, -np.cos(phi), -np.sin(phi)])  # phi = 0: flat, the two wings on opposite sides
    return np.stack([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], p3, p4])


def test_bending_energy_wraps_and_its_series_branch_is_exact():
    """Eq. 11's bending term: (phi - phi0)^2 with the difference taken on the circle, the same value on both sides
    of the small-angle series' 0.1 rad switch, and an analytic gradient equal to central differences."""
    angle = lambda P: float(_dihedral(np.asarray(P, np.float64)[None], np.array([[0, 1, 2, 3]]))[0, 0])  # noqa: E731
    for phi in (0.3, -1.2, 2.9):
        assert abs(angle(_hinge(phi)) - phi) < 1e-12, (phi, angle(_hinge(phi)))
    # across +-pi: 3.1 and -3.1 rad are 2 pi - 6.2 = 0.0832 rad apart, not 6.2
    e, _ = _one_hinge_energy(_hinge(-3.1), _hinge(3.1))
    want = (2 * np.pi - 6.2) ** 2
    assert abs(e - want) < 1e-5 * want + 1e-9, (e, want)
    # the series below 0.1 rad and atan2 above it agree with the float64 difference of the float32 points, to
    # float32 rounding of the angles (~1e-7 rad)
    for d in (1e-4, 0.0999, 0.1001, 0.5):
        P, R = _hinge(0.4 + d), _hinge(0.4)
        e, _ = _one_hinge_energy(P, R)
        want = abs(angle(P.astype(np.float32)) - angle(R.astype(np.float32)))
        assert abs(np.sqrt(e) - want) < 3e-7 + 1e-6 * want, (d, np.sqrt(e), want)
    # gradient of (phi - phi0)^2 w.r.t. the 4 deformed points against central differences in float64
    rng = np.random.default_rng(1)
    P, R = _hinge(0.7) + rng.normal(0, 0.05, (4, 3)), _hinge(0.5)
    _, g = _one_hinge_energy(P, R)
    h, fd = 1e-6, np.zeros((4, 3))
    for i in range(4):
        for c in range(3):
            Q1, Q2 = P.copy(), P.copy()
            Q1[i, c] += h
            Q2[i, c] -= h
            fd[i, c] = ((angle(Q1) - angle(R)) ** 2 - (angle(Q2) - angle(R)) ** 2) / (2 * h)
    err = np.abs(g - fd).max() / np.abs(fd).max()
    assert err < 1e-4, f"analytic gradient {g.round(5).tolist()} vs differences {fd.round(5).tolist()}: relative {err:.2e}"


def test_temporal_smoothness_equals_the_differences():
    """Eq. 7's velocity and acceleration terms as one quadratic form equal the direct sums, and so does its gradient."""
    from decafsim.learning.fitting_terms import TemporalSmoothness

    rng = np.random.default_rng(2)
    for T in (1, 2, 3, 6):
        x = torch.tensor(rng.normal(size=(T, 7, 3)), requires_grad=True)
        v = (x[1:] - x[:-1]).pow(2).sum((1, 2)).mean() if T > 1 else x.new_zeros(())
        a = (x[2:] - 2 * x[1:-1] + x[:-2]).pow(2).sum((1, 2)).mean() if T > 2 else x.new_zeros(())
        want = 3e-4 * v + 5e-2 * a
        (gw,) = torch.autograd.grad(want, x) if T > 1 else (torch.zeros_like(x),)
        got = TemporalSmoothness(T, 3e-4, 5e-2)(x)
        (gg,) = torch.autograd.grad(got, x) if T > 1 else (torch.zeros_like(x),)
        got_v, want_v = float(got.detach()), float(want.detach())
        assert abs(got_v - want_v) <= 1e-12 * max(1.0, abs(want_v)), (T, got_v, want_v)
        assert torch.allclose(gg, gw, rtol=1e-10, atol=1e-14), (T, (gg - gw).abs().max())


def test_fit_runs_on_its_threads_and_restores_torch_s(episode, assets):
    """FitConfig.threads sets torch's threads during the fit only; 0 is refused."""
    _, ep = episode
    head, hand = assets
    inputs = FitInputs.from_episode(ep)
    torch.set_num_threads(2)
    try:
        seen = []
        orig = TorchHeadModel.vertices

        def spy(self, *a, **k):
            seen.append(torch.get_num_threads())
            return orig(self, *a, **k)

        TorchHeadModel.vertices = spy
        try:
            fit_sequence(inputs, FitConfig(iterations=1), head_model=head, hand_model=hand,
                         init=inputs.ground_truth["params"], progress=False)
        finally:
            TorchHeadModel.vertices = orig
        assert seen and set(seen) == {1} and torch.get_num_threads() == 2, (seen, torch.get_num_threads())
    finally:
        torch.set_num_threads(1)
    with pytest.raises(ValueError, match="threads 0 must be >= 1"):
        FitConfig(threads=0)


# ------------------------------------------------------------------------------------------------ models
def test_torch_head_equals_numpy_head_model(assets):
    """TorchHeadModel = HeadModel.__call__ per frame to 1e-6 m with random shape, expression, jaw and pose."""
    model = assets[0].model
    rng = np.random.default_rng(0)
    T = 3
    shape, expr = rng.normal(0, 1, model.shape_count), rng.normal(0, 1, (T, model.expression_count))
    jaw, rot, trans = rng.normal(0, 0.1, (T, 3)), rng.normal(0, 0.3, (T, 3)), rng.normal(0, 0.05, (T, 3))
    rot[0] = 0.0  # the small-angle branch
    got = TorchHeadModel(model).vertices(*(torch.tensor(x) for x in (shape, expr, jaw, rot, trans))).numpy()
    want = np.stack([model(shape, expr[t], jaw[t], rot[t], trans[t]) for t in range(T)])
    err = np.abs(got - want).max()
    assert err < 1e-6, f"torch vs numpy head: max |dx| = {err:.3g} m"


def test_hand_bridge_gradient_matches_finite_differences(assets):
    """HandFK (Warp FK + LBS on a tape) vs central differences of HandModel.forward64 (float64), within 2 %."""
    from decafsim.assets.hand import pointing_pose
    from decafsim.assets.hand_kinematics import HandKinematics

    hand = assets[1]
    rng = np.random.default_rng(1)
    T = 2
    pose = np.stack([pointing_pose() + rng.normal(0, 0.1, 45) for _ in range(T)])
    beta, rot, trans = rng.normal(0, 0.5, hand.shape_count), rng.normal(0, 0.4, (T, 3)), rng.normal(0, 0.05, (T, 3))
    cv, cj = rng.normal(size=(T, hand.vertex_count, 3)), rng.normal(size=(T, 21, 3))
    kin = HandKinematics(hand, batch_size=T, requires_grad=True)
    xs = [torch.tensor(x, dtype=torch.float32, requires_grad=True) for x in (pose, beta, rot, trans)]
    V, J = HandFK.apply(kin, xs[0], xs[1][None].expand(T, -1), xs[2], xs[3])
    assert np.abs(V.detach().numpy() - np.stack([hand.forward64(pose[t], beta, rot[t], trans[t])[0] for t in range(T)])).max() < 1e-5
    ((V * torch.tensor(cv, dtype=torch.float32)).sum() + (J * torch.tensor(cj, dtype=torch.float32)).sum()).backward()

    def f64(p, b, r, tr):
        out = 0.0
        for t in range(T):
            v, j = hand.forward64(p[t], b, r[t], tr[t])[:2]
            out += (v * cv[t]).sum() + (j * cj[t]).sum()
        return out

    base = [pose, beta, rot, trans]
    h = 1e-6
    for n, name in enumerate(("pose", "shape", "rotation", "translation")):
        got = xs[n].grad.numpy().reshape(-1).astype(np.float64)
        idx = rng.choice(got.size, min(got.size, 8), replace=False)
        fd = []
        for i in idx:
            vals = []
            for s in (1, -1):
                args = [x.copy() for x in base]
                args[n].reshape(-1)[i] += s * h
                vals.append(f64(*args))
            fd.append((vals[0] - vals[1]) / (2 * h))
        fd = np.array(fd)
        err = np.linalg.norm(got[idx] - fd) / np.linalg.norm(fd)
        assert err < 0.02, f"d/d{name}: relative error {err:.4f}, tape {got[idx][:3]}, FD {fd[:3]}"


# ------------------------------------------------------------------------------------------------ fits
_NO_SMOOTH = dict(face_velocity_weight=0.0, face_acceleration_weight=0.0, hand_velocity_weight=0.0,
                  hand_acceleration_weight=0.0)  # the 4-frame episode spans a whole action: cm per frame


def _ray(inputs, d):
    E = inputs.world_to_camera[0]
    cam = -E[:3, :3].T @ E[:3, 3]
    ray = inputs.ground_truth["hand_joints"][:, 0].astype(np.float64).mean(0) - cam
    return d * ray / np.linalg.norm(ray)


def test_fit_reprojection_drops_and_is_deterministic(episode, assets):
    """GT keypoints, a perturbed start: reprojection error from > 10 px to < 2 px (face and hand); bitwise repeatable."""
    _, ep = episode
    inputs = FitInputs.from_episode(ep, occluded_confidence=1.0)
    init = inputs.ground_truth["params"].perturbed(seed=0, rotation=0.1, translation=0.02, pose=0.05)
    head, hand = assets
    cfg = FitConfig(iterations=150, **_NO_SMOOTH)
    start = fit_metrics(fit_sequence(inputs, dataclasses.replace(cfg, iterations=0), head_model=head, hand_model=hand,
                                     init=init, progress=False), inputs)
    res = fit_sequence(inputs, cfg, head_model=head, hand_model=hand, init=init, progress=False)
    m = fit_metrics(res, inputs)
    for side in ("face", "hand"):
        a, b = start[f"{side}_reprojection_px"], m[f"{side}_reprojection_px"]
        assert a > 10.0 and b < 2.0, f"{side} reprojection {a:.2f} px -> {b:.2f} px"
    h = res.history
    assert h["face_2d"][-1] < 0.1 * h["face_2d"][0] and h["hand_2d"][-1] < 0.1 * h["hand_2d"][0], (
        f"L_2D face {h['face_2d'][0]:.3g} -> {h['face_2d'][-1]:.3g}, hand {h['hand_2d'][0]:.3g} -> {h['hand_2d'][-1]:.3g}")
    short = dataclasses.replace(cfg, iterations=12)
    r1 = fit_sequence(inputs, short, head_model=head, hand_model=hand, init=init, progress=False)
    r2 = fit_sequence(inputs, short, head_model=head, hand_model=hand, init=init, progress=False)
    for f in dataclasses.fields(FitParams):
        assert np.array_equal(getattr(r1.params, f.name), getattr(r2.params, f.name)), f"{f.name} differs between runs"
    assert r1.history == r2.history and np.array_equal(r1.hand_vertices, r2.hand_vertices)


def test_touch_collision_depth_beat_the_naive_fit(episode, assets):
    """Hand 4 cm too far along the camera ray, 1 px keypoint noise (Fig. 3 / Table 2): with L_touch + L_col the hand
    relative to the face, the contact-set distance and the penetration end closer to the truth than the 2D-only fit;
    adding L_depth with depth candidates around the truth (an oracle DePriNet) brings the hand closer still.

    Only the hand and p move for L_touch and L_col (L_hand(Phi_h, p), Eq. 8), so the relative errors gain least:
    full / naive over keypoint-noise and start seeds 1-4 was 0.95, 0.95, 0.98, 0.76 for the hand-relative error and
    0.76, 0.82, 0.81, 0.99 for the contact distance, and penetration fell 4-6x (the episode's simulation differs in
    float rounding between CPUs, by ~0.03 in these ratios). The bounds are for seed 1 with that margin: closer for
    the hand, 0.85x for the contact distance, 0.3x for penetration, not tuned constants."""
    _, ep = episode
    inputs = FitInputs.from_episode(ep, occluded_confidence=1.0, keypoint_noise_px=1.0, seed=1)
    gt = inputs.ground_truth
    init = gt["params"].perturbed(seed=1, rotation=0.05, translation=0.005, pose=0.05, hand_translation=_ray(inputs, 0.04))
    head, hand = assets
    cfg = FitConfig(iterations=150, **_NO_SMOOTH)
    run = lambda c, prior=None: fit_metrics(fit_sequence(inputs, c, head_model=head, hand_model=hand, init=init,  # noqa: E731
                                                         depth_prior=prior, progress=False), inputs)
    naive, full = run(cfg.naive()), run(cfg)
    keys = ("hand_relative_error_mm", "contact_distance_mm", "penetration_max_mm", "face_reprojection_px",
            "hand_reprojection_px")
    msg = {k: (round(naive[k], 2), round(full[k], 2)) for k in keys}
    assert full["hand_relative_error_mm"] < naive["hand_relative_error_mm"], msg
    assert full["contact_distance_mm"] < 0.85 * naive["contact_distance_mm"], msg
    assert full["penetration_max_mm"] < 0.3 * naive["penetration_max_mm"], msg
    assert full["hand_reprojection_px"] < 2.0 and full["face_reprojection_px"] < 2.0, msg
    # Eq. 13 with candidates J* = canonical truth + 3 mm noise (u = 8, weights from Eq. 14 stand-ins)
    from decafsim.learning import canonical_hand_joints

    rng = np.random.default_rng(2)
    Jc = canonical_hand_joints(gt["hand_joints"], gt["head_rest"], gt["params"].head_rotation).astype(np.float64)
    samples = DepthPriorSamples(Jc[:, None] + rng.normal(0, 0.003, (len(Jc), 8, 21, 3)), rng.uniform(0, 1, (len(Jc), 8)))
    depth = run(cfg, samples)
    msg["depth"] = round(depth["hand_relative_error_mm"], 2)
    assert depth["hand_relative_error_mm"] < full["hand_relative_error_mm"], msg


def test_deprinet_prior_runs_in_the_fit(episode, assets):
    """A (small, untrained) DePriNet is sampled for Eq. 13: a finite depth term, re-sampled when asked."""
    from decafsim.learning import DePriNet

    _, ep = episode
    inputs = FitInputs.from_episode(ep, frames=[1, 2])
    torch.manual_seed(0)
    net = DePriNet(hidden=16).eval()
    runs = [fit_sequence(inputs, FitConfig(iterations=2, depth_samples=5, depth_resample_every=k), head_model=assets[0],
                         hand_model=assets[1], init=inputs.ground_truth["params"], depth_prior=net, progress=False)
            for k in (0, 1)]
    once, every = runs[0].history["depth"], runs[1].history["depth"]
    assert np.isfinite(once + every).all() and once[0] > 0, (once, every)
    # the same first draw; re-sampling every iteration (Theta with the current rotation) changes the candidates
    assert once[0] == every[0] and once[1] != every[1], (once, every)


# ------------------------------------------------------------------------------------------------ errors
def test_errors(episode, assets):
    """ShapeError for wrong shapes / no frames / a foreign init, ValueError for bad settings, TrainingError for NaN."""
    _, ep = episode
    head, hand = assets
    inputs = FitInputs.from_episode(ep)
    bad = dataclasses.replace(inputs, face_keypoints2d=inputs.face_keypoints2d[:, :60])
    with pytest.raises(ShapeError, match=r"face_keypoints2d has shape \[4, 60, 2\], expected \[4, 68, 2\]"):
        fit_sequence(bad, FitConfig(iterations=1), head_model=head, hand_model=hand, progress=False)
    empty = dataclasses.replace(inputs, face_keypoints2d=inputs.face_keypoints2d[:0])
    with pytest.raises(ShapeError, match="no frames"):
        fit_sequence(empty, FitConfig(iterations=1), head_model=head, hand_model=hand, progress=False)
    with pytest.raises(ShapeError, match=r"image_size \(0, 256\) must be"):
        fit_sequence(dataclasses.replace(inputs, image_size=(0, 256)), FitConfig(iterations=1), head_model=head,
                     hand_model=hand, progress=False)
    with pytest.raises(ShapeError, match="no frames selected"):
        FitInputs.from_episode(ep, frames=[])
    short = FitInputs.from_episode(ep, frames=[0, 1])
    with pytest.raises(ShapeError, match="init has 4 frames"):
        fit_sequence(short, FitConfig(iterations=1), head_model=head, hand_model=hand, init=inputs.ground_truth["params"],
                     progress=False)
    with pytest.raises(ShapeError, match="head_jaw has shape"):
        FitParams(**{**{f.name: getattr(inputs.ground_truth["params"], f.name) for f in dataclasses.fields(FitParams)},
                     "head_jaw": np.zeros((4, 2))})
    with pytest.raises(ShapeError, match="DepthPriorSamples"):
        DepthPriorSamples(np.zeros((4, 3, 20, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="iterations"):
        FitConfig(iterations=-1)
    with pytest.raises(ValueError, match="touch_weight"):
        FitConfig(touch_weight=float("nan"))
    zeroK = dataclasses.replace(inputs, camera_K=np.zeros_like(inputs.camera_K))
    with pytest.raises(TrainingError, match="non-finite loss at iteration 0"):
        fit_sequence(zeroK, FitConfig(iterations=1), head_model=head, hand_model=hand, init=inputs.ground_truth["params"],
                     progress=False)


# ------------------------------------------------------------------------------------------------ command
def test_fit_command_writes_json_and_png(episode, tmp_path):
    """`decafsim fit EPISODE_DIR --out DIR` (called through the command module): fit.json with the metrics, fit.png."""
    from decafsim.commands import fit as cmd

    root, ep = episode
    p = argparse.ArgumentParser()
    p.add_argument("--quiet", action="store_true")
    cmd.add_arguments(p)
    out = tmp_path / "fit"
    args = p.parse_args([str(ep.path), "--out", str(out), "--iterations", "8", "--quiet"])
    assert cmd.run(args) == 0
    doc = json.loads((out / "fit.json").read_text())
    for k in ("face_reprojection_px", "hand_reprojection_px", "head_vertex_error_mm", "hand_joint_error_mm",
              "hand_relative_error_mm", "defe_mm", "penetration_max_mm", "contact_distance_mm"):
        assert doc["metrics"][k] is not None, k
    assert len(doc["history"]["total"]) == 9 and doc["episode"] == ep.id
    assert doc["metrics"]["face_reprojection_px"] < doc["metrics_start"]["face_reprojection_px"], doc["metrics"]
    assert (out / "fit.png").stat().st_size > 10_000
    assert cmd.run(p.parse_args([str(root), "--out", str(out), "--iterations", "-1", "--quiet"])) == 2
    with pytest.raises(DatasetError, match="no episode with id 7"):
        cmd.run(p.parse_args([str(root), "--episode", "7", "--out", str(out), "--quiet"]))
    assert doc["device"] == "cpu", doc["device"]
    bad = tmp_path / "bad_device"
    with pytest.raises(DecafsimError, match=r"^fit: device 'gpu' is not 'cpu', 'cuda' or 'cuda:K'$"):
        cmd.run(p.parse_args([str(ep.path), "--out", str(bad), "--device", "gpu", "--quiet"]))
    assert not bad.exists(), "a refused device left files behind"


def test_fit_devices_refuse_what_is_not_there():
    """fit_devices names the torch and Warp devices of a fit, and refuses in one line a name that is not a device and
    CUDA that torch or Warp cannot reach (on a machine without a GPU)."""
    import warp as wp

    from decafsim.learning.fitting import fit_devices

    t, w = fit_devices("cpu")
    assert t == torch.device("cpu") and w == wp.get_device("cpu"), (t, w)
    for name in ("gpu", "cuda:x", "cuda0", ""):
        with pytest.raises(DecafsimError, match="is not 'cpu', 'cuda' or 'cuda:K'"):
            fit_devices(name)
    if not torch.cuda.is_available():
        with pytest.raises(DecafsimError, match="torch sees no CUDA device"):
            fit_devices("cuda")
    else:
        with pytest.raises(DecafsimError, match="CUDA devices"):
            fit_devices(f"cuda:{torch.cuda.device_count()}")


def test_fit_command_with_network_checkpoints(episode, tmp_path):
    """--defconnet replaces p0 / c_f / c_h by the network's outputs (here an untrained one), --deprinet adds Eq. 13;
    a DePriNet given to --defconnet is refused with CheckpointError."""
    from decafsim.commands import fit as cmd
    from decafsim.errors import CheckpointError
    from decafsim.learning import DefConNet, DePriNet, TrainConfig, save_checkpoint

    root, ep = episode
    V, Vh = ep.labels["head_vertices"].shape[1], ep.labels["hand_vertices"].shape[1]
    info = {"face_vertex_count": V, "hand_vertex_count": Vh, "crop_size": 32, "image_size": 32}
    torch.manual_seed(0)
    dc, dp = tmp_path / "defconnet.pt", tmp_path / "deprinet.pt"
    save_checkpoint(dc, DefConNet(V, Vh, hidden=8), TrainConfig(network="defconnet", decoder_hidden=8, image_size=32, sequence_length=1),
                    info, epoch=0, metrics={})
    save_checkpoint(dp, DePriNet(hidden=16), TrainConfig(network="deprinet", cvae_hidden=16), info, epoch=0, metrics={})
    pred = cmd.defconnet_predictions(dc, root, ep, [0, 2])
    assert pred["displacement"].shape == (2, V, 3) and pred["face_contact"].shape == (2, V)
    assert ((pred["hand_contact"] > 0) & (pred["hand_contact"] < 1)).all(), "contacts are probabilities"
    # a T = 3 checkpoint: windows of 3 frames ending at each fitted frame; frame 0's window repeats frame 0,
    # so at frame 0 it must give what the network gives for three copies of frame 0's crops
    dc3 = tmp_path / "defconnet3.pt"
    net3 = DefConNet(V, Vh, hidden=8, sequence_length=3)
    save_checkpoint(dc3, net3, TrainConfig(network="defconnet", decoder_hidden=8, image_size=32, sequence_length=3),
                    info, epoch=0, metrics={})
    pred3 = cmd.defconnet_predictions(dc3, root, ep, [0, 2])
    assert pred3["displacement"].shape == (2, V, 3), pred3["displacement"].shape
    from decafsim.learning import FrameDataset
    it0 = FrameDataset(root, image_size=32)[0]
    with torch.no_grad():
        net3.eval()
        ref = net3(it0["face_image"][None, None].repeat(1, 3, 1, 1, 1), it0["hand_image"][None, None].repeat(1, 3, 1, 1, 1))
    err = np.abs(pred3["displacement"][0] - ref["displacement"][0].double().numpy()).max()
    assert err < 1e-6, f"T = 3 prediction at frame 0 differs from the repeated-frame window by {err:.3e} m"
    p = argparse.ArgumentParser()
    p.add_argument("--quiet", action="store_true")
    cmd.add_arguments(p)
    out = tmp_path / "fit"
    args = p.parse_args([str(root), "--out", str(out), "--iterations", "2", "--frames", "1", "2", "--defconnet", str(dc),
                         "--deprinet", str(dp), "--no-plot", "--quiet"])
    assert cmd.run(args) == 0
    doc = json.loads((out / "fit.json").read_text())
    assert doc["frames"] == [1, 2] and doc["history"]["depth"][0] > 0 and not (out / "fit.png").exists(), doc["history"]
    with pytest.raises(CheckpointError, match="needs a DefConNet"):
        cmd.run(p.parse_args([str(root), "--out", str(out), "--defconnet", str(dp), "--quiet"]))


def test_default_init_from_keypoints(episode, assets):
    """Without an init: the head depth from the landmark spread and the hand pose by IK on wrist-relative 3D
    keypoints (the paper's optional MediaPipe step) start near the truth; then the 2D fit reduces the 2D error."""
    from decafsim.learning.fit_init import default_init

    _, ep = episode
    head, hand = assets
    inputs = FitInputs.from_episode(ep, occluded_confidence=1.0, keypoints3d_noise_m=0.0)
    p = default_init(inputs, head.model, hand)
    gt = inputs.ground_truth
    E = inputs.world_to_camera
    depth = lambda X: (np.einsum("tij,tj->ti", E[:, :3, :3], X) + E[:, :3, 3])[:, 2]  # noqa: E731
    rest = np.stack([head.model(p.head_shape, p.head_expression[t], p.head_jaw[t], p.head_rotation[t],
                                p.head_translation[t]) for t in range(len(E))]).astype(np.float64)
    z_fit, z_true = depth(rest.mean(1)), depth(gt["head_rest"].astype(np.float64).mean(1))
    assert np.all(np.abs(z_fit / z_true - 1.0) < 0.15), f"head depth {z_fit} m vs true {z_true} m"
    J = np.stack([hand.forward64(p.hand_pose[t], None, p.hand_rotation[t], None)[1] for t in range(len(E))])
    Jt = gt["hand_joints"].astype(np.float64)
    err = np.linalg.norm((J - J[:, :1]) - (Jt - Jt[:, :1]), axis=-1).mean() * 1e3
    assert err < 8.0, f"IK: wrist-relative keypoint error {err:.2f} mm"
    # the 2D terms alone: with the episode's contacts L_touch trades the hand's 2D error against contact, and the p
    # that L_col refines moves the face's landmarks
    res = fit_sequence(inputs, FitConfig(iterations=60, **_NO_SMOOTH).naive(), head_model=head, hand_model=hand,
                       progress=False)
    h = res.history
    coarse = fit_sequence(inputs, FitConfig(iterations=0, **_NO_SMOOTH), head_model=head, hand_model=hand, progress=False,
                          init=default_init(inputs, head.model, hand, pose_iterations=0)).history
    # the head's pose is solved from the landmarks: its 2D error starts below a fifth of the coarse start's (a head
    # facing the camera) and the fit keeps it there; the hand's falls
    assert h["face_2d"][0] < 0.2 * coarse["face_2d"][0], (h["face_2d"][0], coarse["face_2d"][0])
    assert h["face_2d"][-1] < 1.5 * h["face_2d"][0] and h["hand_2d"][-1] < 0.5 * h["hand_2d"][0], (
        h["face_2d"][::10], h["hand_2d"][::10])


def test_static_deformation_is_the_fitted_hands_equilibrium(episode, assets):
    """FitConfig(deformation="static"): the deformed head is each frame's quasi-static equilibrium under the fitted
    hand: F(Phi_f) + R_f p_f (the FitResult convention) to float32 rounding, the fitted hand's capsules outside it
    (within 0.1 mm: the solve's contact tolerance), no deformation in a frame the hand does not reach, and the
    skin dented where it does; a head without a skull is refused before the fit runs."""
    from decafsim.data.reference import capsule_distance
    from decafsim.learning.fit_static import _capsules
    from decafsim.learning.fitting_terms import axis_angle_to_matrix_torch

    _, ep = episode
    head, hand = assets
    inputs = FitInputs.from_episode(ep)
    res = fit_sequence(inputs, FitConfig(iterations=2, deformation="static"), head_model=head, hand_model=hand,
                       init=inputs.ground_truth["params"], progress=False)
    R = axis_angle_to_matrix_torch(torch.from_numpy(res.params.head_rotation)).numpy()
    rebuilt = res.head_rest + np.einsum("tij,tvj->tvi", R, res.params.displacement)
    assert np.abs(rebuilt - res.head_vertices).max() < 1e-6, np.abs(rebuilt - res.head_vertices).max()
    a, b, r = _capsules(hand, res.params)
    clear = [float(capsule_distance(res.head_vertices[f], a[f], b[f], r[f]).min()) for f in range(len(a))]
    assert min(clear) > -1e-4, f"the fitted hand is inside the solved head by {-min(clear) * 1e3:.3f} mm"
    reach = [float(capsule_distance(res.head_rest[f], a[f], b[f], r[f]).min()) for f in range(len(a))]
    peak = np.linalg.norm(res.params.displacement, axis=2).max(axis=1)
    far = [f for f in range(len(a)) if reach[f] > 0.005]
    near = [f for f in range(len(a)) if reach[f] < -5e-5]  # 50 um into the rest head: far above float rounding
    assert far and near, f"the episode should have frames with and without contact: {np.round(reach, 4)}"
    assert peak[far].max() < 1e-5, f"deformation without contact: {peak[far]} m"
    assert (peak[near] > 0.5 * -np.array(reach)[near]).all(), (peak[near], reach)
    with pytest.raises(ShapeError, match="needs a head asset with a skull"):
        fit_sequence(inputs, FitConfig(iterations=1, deformation="static"), head_model=head.model,
                     hand_model=hand, progress=False)
    with pytest.raises(ValueError, match="deformation must be 'refine' or 'static'"):
        FitConfig(deformation="physics")


def test_a_batch_of_sequences_fits_each_as_it_fits_alone(episode, assets):
    """fit_sequences: two sequences (the episode's keypoints as detected, and with 2 px of noise) in one batch.

    - Its objective at the start is the sum of the two fits' objectives (within 1e-6: float64 sums of float32 terms).
    - After 20 warm-up steps every vertex is where its own fit puts it within 1e-3 mm (rounding: ~5e-5 mm measured).
    - Full steps also move p, and Adam moves each coordinate by ~lr_displacement whatever its gradient's size, so a
      coordinate whose gradient is at rounding level takes a step of either sign in the two fits: the head may then
      differ by 2 lr_displacement per full step (0.2 mm for 10; 0.06 mm measured), its undeformed part F(Phi) and the
      hand stay within 0.01 mm (2e-3 mm measured). With a DePriNet (each sequence draws its own candidates) within
      0.1 mm: with the depth term this fit moves 0.06 mm when its keypoints move 1e-4 px (0.014 mm measured).
    - Sequences that cannot share a batch are refused."""
    from decafsim.learning.fitting import fit_sequences
    from decafsim.learning.networks import DePriNet

    _, ep = episode
    head, hand = assets
    seqs = [FitInputs.from_episode(ep), FitInputs.from_episode(ep, keypoint_noise_px=2.0, seed=1)]
    torch.manual_seed(0)
    prior = DePriNet(hidden=32).eval()
    for depth_prior, full in ((None, 0), (None, 10), (prior, 10)):
        cfg = FitConfig(iterations=full, warmup_iterations=20, depth_samples=8, use_depth=depth_prior is not None)
        alone = [fit_sequence(s, cfg, head_model=head, hand_model=hand, depth_prior=depth_prior, progress=False)
                 for s in seqs]
        batch = fit_sequences(seqs, cfg, head_model=head, hand_model=hand, depth_prior=depth_prior, progress=False)
        start = sum(r.history["total"][0] for r in alone)
        assert abs(batch[0].history["total"][0] / start - 1) < 1e-6, (batch[0].history["total"][0], start)
        rest = 0.01 if depth_prior is None else 0.1
        bound = {"head_vertices": 1e-3 + 2 * cfg.lr_displacement * 1e3 * full + (rest if full else 0.0),
                 "head_rest": rest, "hand_vertices": rest}
        for b, (one, many) in enumerate(zip(alone, batch)):
            for name, limit in bound.items():
                gap = np.abs(getattr(one, name) - getattr(many, name)).max() * 1e3
                assert gap < limit, (f"prior {depth_prior is not None}, {full} full steps, sequence {b}: {name} "
                                     f"{gap:.4f} mm from its own fit (bound {limit:.4f} mm)")
            assert np.array_equal(one.collision_count, many.collision_count), (one.collision_count, many.collision_count)
    assert np.abs(batch[0].params.hand_translation - batch[1].params.hand_translation).max() > 1e-4, "the sequences merged"
    short = FitInputs.from_episode(ep, frames=[0, 1])
    with pytest.raises(ShapeError, match="sequence 1 .* has 2 frames, sequence 0 4"):
        fit_sequences([seqs[0], short], FitConfig(iterations=1), head_model=head, hand_model=hand, progress=False)
    with pytest.raises(ShapeError, match="DepthPriorSamples hold one sequence"):
        fit_sequences(seqs, FitConfig(iterations=1), head_model=head, hand_model=hand, progress=False,
                      depth_prior=DepthPriorSamples(np.zeros((4, 2, 21, 3)), np.ones((4, 2))))
    with pytest.raises(ShapeError, match="1 inits for 2 sequences"):
        fit_sequences(seqs, FitConfig(iterations=1), head_model=head, hand_model=hand, inits=[None], progress=False)
