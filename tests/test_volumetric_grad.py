"""Gradients of SolverVolumetric through wp.Tape against central finite differences (CPU, small block).

Scene: a 15 x 15 x 8 mm tissue block of 108 tets on a rigid (kinematic) base, per-tet Young's
modulus between 3 and 15 kPa, gravity, and a capsule lowered 1.5 mm into the top over K = 3
frames (the skin is the block's top nodes). The capsule lies over one top node with that
node's projection inside the segment, so exactly one skin point is in contact all along and
the loss is smooth in the parameters (a contact switching on or off, or the closest point
crossing a capsule end, is a kink at the scale of any float32 step). Loss L = sum_j w_j .
(skin_j(final) - skin_j(rest)) with fixed random w. Parameters: per-tet E (and the Lame
arrays tet_mu, tet_lambda), the capsule translation, the pin targets of the base. Friction is
off except in one test. The hand moves, so the taped rollout uses one Control per frame
(``set_hand`` overwrites the arrays that the backward pass reads again). FD rollouts use the
fast (non-differentiable) path with per-colour launches, the same launches the tape records.
"""

import numpy as np
import pytest
import warp as wp

from decafsim.errors import SceneError, ShapeError, SolverError
from decafsim.solvers import SolverVolumetric
from decafsim.sim.volumetric import VolumetricBuilder, VolumetricHead
from finite_difference import fd_slope
from shapes import tet_block as block

wp.config.log_level = wp.LOG_WARNING
K, S, I = 3, 4, 4
DT = 0.02
R = 0.004  # capsule radius [m]
DEPTH = 0.0015  # final press depth below the first frame's [m]


P, T, BASE, TOP = block(3, 3, 2, 0.015, 0.015, 0.008)
RNG = np.random.default_rng(5)
HEAD = VolumetricHead.from_tets(P, T, kinematic=BASE, skin_V=P[TOP], skin_F=np.zeros((0, 3), np.int64),
                                youngs_modulus=(3e3, 15e3), tet_stiffness=RNG.random(len(T)))
E0 = HEAD.youngs_modulus.copy()
W = RNG.normal(size=(len(TOP), 3)).astype(np.float32)
# capsule axis (1, 0.5, 0) mm centred over the top node (10, 10) mm; 0.5 mm into the skin at frame 0
CA = np.array([[0.0095, 0.00975, 0.008 + R - 0.0005]])
CB = CA + [0.001, 0.0005, 0.0]
RADII = np.full((1, 2), R)


def hand_at(k, shift):
    """Capsule end points at the end of frame k (k = -1: the start of frame 0)."""
    d = np.array([0.0, 0.0, DEPTH * (max(k, 0) + 1) / K])
    return CA + shift - d, CB + shift - d


def build(requires_grad, mu=0.0):
    b = VolumetricBuilder(gravity=(0.0, 0.0, -9.81))
    b.add_head(HEAD)
    b.add_hand(1, friction_static=mu, friction_kinetic=mu, smooth=1e-3)
    return b.finalize("cpu", requires_grad=requires_grad)


def loss_of(skin):
    return float(np.sum((np.asarray(skin, np.float64) - P[TOP]) * W))


def forward(*, E=E0, mu_lame=None, lam_lame=None, shift=np.zeros(3), pin=None, schedule="coloured",
            material="corotated", friction=0.0, final_state=False):
    """Loss of a rollout on the fast path (optionally the final state too)."""
    m = build(False, friction)
    m.set_youngs_modulus(E)
    if mu_lame is not None:
        m.tet_mu.assign(np.float32(mu_lame))
    if lam_lame is not None:
        m.tet_lambda.assign(np.float32(lam_lame))
    c = m.control()
    if pin is not None:
        c.set_pin_targets(pin, teleport=True)
    solver = SolverVolumetric(m, substeps=S, iterations=I, schedule=schedule, material=material)
    sa, sb = m.state(), m.state()
    for k in range(K):
        c.set_hand(*hand_at(k, shift), RADII)
        solver.step(sa, sb, c, DT)
        sa, sb = sb, sa
    loss = loss_of(m.skin_positions(sa))
    return (loss, sa) if final_state else loss


def tape_grads(schedule="coloured", material="corotated", friction=0.0, E=E0):
    """One taped rollout: the loss, its gradients and the final node positions."""
    m = build(True, friction)
    m.set_youngs_modulus(E)
    controls = [m.control() for _ in range(K)]
    for k, c in enumerate(controls):
        c.set_hand(*hand_at(k - 1, np.zeros(3)), RADII, teleport=True)
        c.set_hand(*hand_at(k, np.zeros(3)), RADII)
    solver = SolverVolumetric(m, substeps=S, iterations=I, schedule=schedule, material=material, tape_frames=K)
    states = [m.state() for _ in range(K + 1)]
    skin = wp.zeros(m.skin_count, dtype=wp.vec3, requires_grad=True)
    tape = wp.Tape()
    with tape:
        for k in range(K):
            solver.step(states[k], states[k + 1], controls[k], DT)
        m.skin_positions(states[K], out=skin)
    tape.backward(grads={skin: wp.array(W, dtype=wp.vec3)})
    caps = [a.grad.numpy() for c in controls for a in (c.capsule_a0, c.capsule_b0, c.capsule_a1, c.capsule_b1)]
    pins = sum(c.pin_target0.grad.numpy() + c.pin_target1.grad.numpy() for c in controls)
    radii = [a.grad.numpy() for c in controls for a in (c.capsule_radius0, c.capsule_radius1)]
    return dict(schedule=schedule, material=material, loss=loss_of(skin.numpy()), q=states[K].q.numpy().copy(),
                E=m.youngs_modulus_grad()[0], mu=m.tet_mu.grad.numpy().copy(), lam=m.tet_lambda.grad.numpy().copy(),
                order=m.tet_source.copy(), mu0=m.tet_mu.numpy().copy(), lam0=m.tet_lambda.numpy().copy(),
                translation=sum(caps).sum(axis=0), pin=pins, radii=radii, q0=states[0].q.grad.numpy().copy())


@pytest.fixture(scope="module", params=["coloured", "jacobi"])
def taped(request):
    return tape_grads(request.param)


def check(name, grad, fd, tol=0.02, *, bound=0.0):
    """|tape - FD| < tol |FD|; with ``bound`` (the largest directional derivative for a step of this size,
    |gradient| |u|) a component that cancels to under 10 % of it is held to tol of that 10 % instead: a
    float32 FD of a near-cancelled derivative scatters by more than 2 % of itself."""
    assert abs(fd) > 1e-8 or bound > 1e-7, f"{name}: finite difference {fd:.3e} too small to test"
    scale = max(abs(fd), 0.1 * bound)
    rel = abs(grad - fd) / scale
    assert rel < tol, f"{name}: tape {grad:.6e} vs central FD {fd:.6e} (error {rel:.3%} of {scale:.3e})"


def test_forward_with_requires_grad_equals_the_fast_path(taped):
    """The ping-pong forward gives the fast path's positions (COLOURED / JACOBI, and for Gauss-Seidel SEQUENTIAL)."""
    loss, state = forward(schedule=taped["schedule"], final_state=True)
    dq = float(np.abs(taped["q"] - state.q.numpy()).max())
    assert dq <= 1e-7 and abs(taped["loss"] - loss) <= 1e-6 * abs(loss), f"max |dq| {dq:.3e} m, loss {taped['loss']} vs {loss}"
    if taped["schedule"] == "coloured":
        _, seq = forward(schedule="sequential", final_state=True)
        dq = float(np.abs(taped["q"] - seq.q.numpy()).max())
        assert dq <= 1e-7, f"taped vs CPU sequential: max |dq| {dq:.3e} m"
    assert float(np.abs(taped["q"] - P).max()) > 1e-3, "setup: the press should deform the block"


def test_tape_gradients_are_finite_and_reach_every_input(taped):
    for name in ("E", "mu", "lam", "translation", "pin", "q0"):
        g = np.asarray(taped[name])
        assert np.isfinite(g).all(), f"{name}: {np.count_nonzero(~np.isfinite(g))} non-finite gradient entries"
        assert np.abs(g).max() > 0.0, f"{name}: gradient is identically zero"
    assert all(np.isfinite(r).all() for r in taped["radii"]), "capsule radius gradients not finite"
    assert np.abs(taped["pin"][~BASE]).max() == 0.0, "pin-target gradient on a free node (only kinematic nodes follow them)"


def test_grad_youngs_modulus(taped):
    """dL/dE per tet (youngs_modulus_grad) vs central FD: along the gradient and for the 3 most influential tets.

    Relative steps E (1 + eps u). The gradient's own direction is the well-conditioned one: along
    a random direction the contributions cancel to ~3 % of the gradient norm, and a float32 FD
    of what is left scatters by 1-2 %.
    """
    rel = taped["E"] * E0  # dL/dlog(E)
    eps = 0.01
    directions = [("gradient direction", rel / np.abs(rel).max())]
    for t in np.argsort(-np.abs(rel))[:3]:
        directions.append((f"tet {t}", np.eye(len(T))[t]))
    for name, u in directions:
        fd = (forward(E=E0 * (1 + eps * u), schedule=taped["schedule"]) - forward(E=E0 * (1 - eps * u), schedule=taped["schedule"])) / (2 * eps)
        check(f"E, {name} ({taped['schedule']})", float(rel @ u), fd)


@pytest.mark.parametrize("which", ["mu", "lam"])
def test_grad_lame_arrays(taped, which):
    """tet_mu.grad and tet_lambda.grad separately (one array perturbed, the other held) vs finite differences.

    Directions without cancellation, so the derivative is well above the rollout's float32 scatter: the gradient
    itself and the gradient restricted to two random halves of the tets (g.u = sum of g_i^2 > 0 in each). A random
    direction is ill-conditioned here: at nu = 0.45 the Jacobi lambda derivative along one cancels to ~1 % of
    |g| |u|, about the size of the scatter. The slope comes from a fit over 9 steps of up to 25 %; the bound is 2 % plus four
    standard errors of that fit (tests/finite_difference.py), and the fit itself must resolve the slope to 2 %.
    """
    base = taped[f"{which}0"].astype(np.float64)
    g = taped[which] * base  # dL/dlog(parameter)
    halves = np.random.default_rng(8 if which == "mu" else 9).random((2, len(T))) < 0.5
    for name, u in [("gradient", g), ("first half", g * halves[0]), ("second half", g * halves[1])]:
        u = u / np.abs(u).max()
        key = "mu_lame" if which == "mu" else "lam_lame"
        slope, err = fd_slope(lambda x: forward(**{key: base * (1 + x * u)}, schedule=taped["schedule"]), eps=0.25)  # noqa: B023
        label = f"{which} ({taped['schedule']}, {name})"
        assert err < 0.02 * abs(slope), f"{label}: FD slope {slope:.4e} +- {err:.1e}: not resolved above round-off"
        assert abs(float(g @ u) - slope) < 0.02 * abs(slope) + 4 * err, (
            f"{label}: tape {float(g @ u):.6e} vs FD {slope:.6e} +- {err:.1e}")


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_grad_capsule_translation(taped, axis):
    """dL/d(hand translation) (every capsule end point of every frame moved together) vs central FD."""
    eps = 5e-5
    d = np.zeros(3)
    d[axis] = eps
    fd = (forward(shift=d, schedule=taped["schedule"]) - forward(shift=-d, schedule=taped["schedule"])) / (2 * eps)
    check(f"translation[{axis}] ({taped['schedule']})", float(taped["translation"][axis]), fd,
          bound=float(np.linalg.norm(taped["translation"])))


def test_grad_pin_targets(taped):
    """dL/d(pin targets) for a rigid translation of the base (the head moving) vs central FD.

    Rigid: a non-rigid pin perturbation strains tets at rest, where the corotated C_D = ||F - R||
    is a cone (its XPBD step is not differentiable there, docs/volumetric.md); FD then agrees
    only for steps < ~1e-6 m, below float32's resolution of this loss.
    """
    v = np.where(BASE[:, None], [0.3, -0.5, 0.8], 0.0)
    eps = 3e-5
    fd = (forward(pin=P + eps * v, schedule=taped["schedule"]) - forward(pin=P - eps * v, schedule=taped["schedule"])) / (2 * eps)
    check(f"pin targets ({taped['schedule']})", float(np.sum(taped["pin"] * v)), fd)


def test_grad_stable_neohookean_material():
    """The stable Neo-Hookean pair (soft E, inside its stability limit): dL/dE and dL/d(translation) vs FD."""
    E = E0 / 15.0  # 0.2-1 kPa: stable at h = 5 ms on 5 mm tets (docs/volumetric.md)
    g = tape_grads(material="neohookean", E=E)
    u = np.random.default_rng(12).normal(size=len(T))
    eps = 0.01
    fd = (forward(E=E * (1 + eps * u), material="neohookean") - forward(E=E * (1 - eps * u), material="neohookean")) / (2 * eps)
    check("E (neohookean)", float(g["E"] @ (E * u)), fd)
    d = np.array([0.0, 0.0, 5e-5])
    fd = (forward(E=E, shift=d, material="neohookean") - forward(E=E, shift=-d, material="neohookean")) / (2 * d[2])
    check("translation[2] (neohookean)", float(g["translation"][2]), fd)


def test_grad_capsule_translation_with_friction():
    """Coulomb friction on (mu = 0.5): the contact sticks throughout, so the derivative exists and matches FD."""
    g = tape_grads(friction=0.5)
    eps = 5e-5
    for axis in (0, 2):
        d = np.zeros(3)
        d[axis] = eps
        fd = (forward(shift=d, friction=0.5) - forward(shift=-d, friction=0.5)) / (2 * eps)
        check(f"translation[{axis}] with friction", float(g["translation"][axis]), fd)


def test_batched_taped_scenes_give_each_scene_its_gradient():
    """Two replicas, loss weights w and w / 2: each scene's forward and dL/dE equal the scene alone's (scaled)."""
    taped = tape_grads()
    b = VolumetricBuilder(gravity=(0.0, 0.0, -9.81))
    b.add_head(HEAD)
    b.add_hand(1, friction_static=0.0, friction_kinetic=0.0, smooth=1e-3)
    b.replicate(2)
    m = b.finalize("cpu", requires_grad=True)
    m.set_youngs_modulus(E0)
    controls = [m.control() for _ in range(K)]
    for k, c in enumerate(controls):
        c.set_hand(*hand_at(k - 1, np.zeros(3)), RADII, teleport=True)
        c.set_hand(*hand_at(k, np.zeros(3)), RADII)
    solver = SolverVolumetric(m, substeps=S, iterations=I, tape_frames=K)
    states = [m.state() for _ in range(K + 1)]
    skin = wp.zeros(m.skin_count, dtype=wp.vec3, requires_grad=True)
    tape = wp.Tape()
    with tape:
        for k in range(K):
            solver.step(states[k], states[k + 1], controls[k], DT)
        m.skin_positions(states[K], out=skin)
    tape.backward(grads={skin: wp.array(np.concatenate([W, 0.5 * W]), dtype=wp.vec3)})
    q = states[K].q.numpy().reshape(2, -1, 3)
    gE = m.youngs_modulus_grad()
    scale = np.abs(taped["E"]).max()
    dq = max(float(np.abs(q[b] - taped["q"]).max()) for b in (0, 1))
    d0 = float(np.abs(gE[0] - taped["E"]).max()) / scale
    d1 = float(np.abs(gE[1] - 0.5 * taped["E"]).max()) / scale
    assert dq <= 1e-7 and d0 <= 1e-5 and d1 <= 1e-5, f"max |dq| {dq:.2e} m, dL/dE rel. error scene 0 {d0:.2e}, scene 1 {d1:.2e}"


@pytest.mark.parametrize("schedule", ["coloured", "jacobi"])
def test_taped_steps_allocate_nothing(schedule, warp_arrays_made):
    """Every buffer of the taped path exists before step(): no wp.array is constructed during taped steps."""
    m = build(True)
    c = m.control()
    c.set_hand(*hand_at(0, np.zeros(3)), RADII)
    solver = SolverVolumetric(m, substeps=2, iterations=2, schedule=schedule, tape_frames=2)
    states = [m.state() for _ in range(3)]
    before = warp_arrays_made()
    with wp.Tape():
        solver.step(states[0], states[1], c, DT)
        solver.step(states[1], states[2], c, DT)
    made = warp_arrays_made() - before
    assert made == 0, f"{made} wp.arrays constructed during two taped steps ({schedule})"
    assert solver.tape_bytes > 0


def test_gradient_api_errors():
    m = build(False)
    with pytest.raises(SolverError, match="requires_grad"):
        m.youngs_modulus_grad()
    with pytest.raises(ShapeError, match="youngs_modulus"):
        m.set_youngs_modulus(np.ones(5))
    with pytest.raises(SceneError, match="> 0"):
        m.set_youngs_modulus(-1.0)
    with pytest.raises(SceneError, match="poisson_ratio"):
        m.set_youngs_modulus(1e4, poisson_ratio=0.5)
    with pytest.raises(SolverError, match="tape_frames"):
        SolverVolumetric(build(True), tape_frames=0)


def test_volumetric_solver_keeps_tape_frames_slots_and_the_surface_solver_refuses_the_model():
    """A K-frame tape needs K slots: SolverVolumetric(tape_frames=3) allocates 3; SolverXPBD, which
    SceneBuilder.add_head(volumetric=True) users might reach for, refuses the model naming SolverVolumetric."""
    from decafsim.solvers import SolverXPBD

    s = SolverVolumetric(build(True), substeps=2, iterations=2, tape_frames=3)
    assert len(s._slots) == 3, len(s._slots)
    with pytest.raises(SolverError, match="SolverVolumetric"):
        SolverXPBD(build(True), substeps=2, iterations=2, tape_frames=3)
