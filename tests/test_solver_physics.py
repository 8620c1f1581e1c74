"""Physics of SolverXPBD against closed forms (paper Sec. 4.3, Eq. 17-20), on tiny meshes (CPU)."""

import numpy as np
import pytest

from decafsim.sim.scene import SceneBuilder, _dihedral_np
from decafsim.solvers import SolverXPBD, hand_distance
from shapes import grid, sheet_over_box

FPS = 50.0


def run(model, control, frames, *, solver=None, drive=None, **kw):
    solver = solver or SolverXPBD(model, **kw)
    sa, sb = model.state(), model.state()
    for f in range(frames):
        if drive:
            drive(f, control)
        solver.step(sa, sb, control, 1.0 / FPS)
        sa, sb = sb, sa
    return sa, solver


def test_edge_returns_to_rest_length():
    """A stretched triangle returns to its rest edge lengths (Eq. 17)."""
    V = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.005, 0.0, 0.0087]])
    b = SceneBuilder()
    b.add_head(V, np.array([[0, 2, 1]]), stiffness=1.0)
    m = b.finalize("cpu")
    sa, sb, c = m.state(), m.state(), m.control()
    q = V.copy()
    q[2] += [0.0, 0.0, 0.004]  # +46 % on two edges
    sa.q.assign(q.astype(np.float32))
    solver = SolverXPBD(m, damping=20.0)
    for _ in range(25):
        solver.step(sa, sb, c, 1.0 / FPS)
        sa, sb = sb, sa
    P = sa.q.numpy()
    for i, j in [(0, 1), (1, 2), (0, 2)]:
        l0 = np.linalg.norm(V[i] - V[j])
        rel = abs(np.linalg.norm(P[i] - P[j]) - l0) / l0
        assert rel < 1e-3, f"edge ({i},{j}) length {np.linalg.norm(P[i] - P[j]):.6f} vs rest {l0:.6f} (rel {rel:.2e})"


def test_hinge_returns_to_rest_angle():
    """A folded two-triangle hinge returns to its (non-flat) rest dihedral angle (Eq. 18)."""
    a = 0.5  # rest angle [rad]
    L = 0.01
    V = np.array([[0, 0, 0], [L, 0, 0], [L / 2, 0, L], [L / 2, -L * np.sin(a), -L * np.cos(a)]], float)
    F = np.array([[0, 1, 2], [1, 0, 3]])
    b = SceneBuilder()
    b.add_head(V, F, stiffness=1.0)
    m = b.finalize("cpu")
    theta0 = float(m.elem_rest.numpy()[m.elem_idx_host[:, 2] >= 0][0, 1])
    sa, sb, c = m.state(), m.state(), m.control()
    q = V.copy()
    q[3] = [L / 2, -L * np.sin(a + 0.8), -L * np.cos(a + 0.8)]  # fold by 0.8 rad
    sa.q.assign(q.astype(np.float32))
    solver = SolverXPBD(m, damping=20.0)
    for _ in range(40):
        solver.step(sa, sb, c, 1.0 / FPS)
        sa, sb = sb, sa
    P = sa.q.numpy().astype(np.float64)
    th = _dihedral_np(P[[0]], P[[1]], P[[2]], P[[3]])[0]
    th_start = _dihedral_np(q[[0]], q[[1]], q[[2]], q[[3]])[0]
    assert abs(abs(th_start - theta0) - 0.8) < 1e-6, f"setup: folded by {th_start - theta0:.4f} rad"
    assert abs(th - theta0) < 5e-3, f"dihedral {th:.5f} rad vs rest {theta0:.5f} (start {th_start:.5f})"


def _hanging_drop(alpha, a=0.01, b=0.01, m=1.0e-4, g=9.81):
    """Static drop [m] of a mass m [kg] hanging from two pinned points (-a, 0), (a, 0) [m] on two
    springs of rest length hypot(a, b) and compliance alpha [m/N]: Newton on
    2 (l - l0) / alpha * (b + d) / l = m g."""
    l0, d = np.hypot(a, b), 0.0
    for _ in range(50):
        y = b + d
        l = np.hypot(a, y)
        f = 2.0 * (l - l0) / alpha * y / l - m * g
        df = 2.0 / alpha * (y * y / (l * l) + (l - l0) * a * a / l ** 3)
        d -= f / df
    return d


@pytest.mark.parametrize("schedule", ["sequential", "coloured", "block", "jacobi"])
def test_stretch_compliance_gives_the_static_elongation(schedule):
    """XPBD's compliance is a true inverse stiffness (Eq. 17): a 0.1 g vertex hanging from two pinned
    vertices settles where 2 (l - l0) / alpha cos(theta) = m g, alpha = exp((1 - s) log alpha_soft +
    s log alpha_stiff) / stiffness_scale, for every schedule the CPU runs. (Jacobi's averaging is mass
    splitting: with the multipliers accumulated in full and the moves averaged, it settled 80 %
    lower, as if alpha were ~2x larger.)"""
    a, b, m, g = 0.01, 0.01, 1.0e-4, 9.81
    V = np.array([[-a, 0.0, 0.0], [a, 0.0, 0.0], [0.0, -b, 0.0]])
    for s, scale in ((1.0, 1.0), (0.5, 1.0), (0.0, 1.0), (0.0, 4.0)):
        bld = SceneBuilder(gravity=(0.0, -g, 0.0))
        bld.add_head(V, np.array([[0, 2, 1]]), stiffness=s, pinned=np.array([True, True, False]), mass=m,
                     stretch_compliance_range=(2.0, 20.0))
        model = bld.finalize("cpu")
        model.stiffness_scale.assign(np.float32([scale]))
        solver = SolverXPBD(model, damping=20.0, schedule=schedule)
        state, _ = run(model, model.control(), 100, solver=solver)
        alpha = np.exp(np.log(20.0) + (np.log(2.0) - np.log(20.0)) * s) / scale
        drop, want = -(state.q.numpy()[2, 1] - V[2, 1]), _hanging_drop(alpha, a, b, m, g)
        assert abs(drop / want - 1.0) < 3e-3, (f"{schedule}, s {s}, scale {scale} (alpha {alpha:.3f} m/N): drop "
                                               f"{drop * 1e3:.4f} mm, closed form {want * 1e3:.4f} mm")


def _press_scene(*, stiffness=0.5, hands=1):
    V, F = grid(9, 9, 0.005)
    pin = np.zeros(len(V), bool)
    ij = np.arange(len(V))
    pin[(ij // 9 == 0) | (ij // 9 == 8) | (ij % 9 == 0) | (ij % 9 == 8)] = True
    b = SceneBuilder()
    b.add_head(V, F, stiffness=stiffness, pinned=pin)
    b.add_hand(3, smooth=1e-3)
    return b, V, pin


def _finger(depth):
    """Three capsules (a bent finger) whose tip is ``depth`` [m] below the sheet at its centre."""
    tip = np.array([0.02, -depth, 0.02])
    a = np.array([tip + [0, 0.006, 0], tip + [0, 0.02, 0.004], tip + [0, 0.035, 0.012]])
    bb = np.array([tip + [0, 0.02, 0.004], tip + [0, 0.035, 0.012], tip + [0, 0.05, 0.025]])
    r = np.array([[0.005, 0.0055], [0.0055, 0.006], [0.006, 0.0065]])
    return a, bb, r


def test_vertex_pushed_into_sdf_ends_outside():
    """A finger pressed 5 mm into a pinned sheet: no vertex ends inside the hand (<= 0.1 mm), Eq. 19."""
    b, V, pin = _press_scene()
    m = b.finalize("cpu")
    c = m.control()
    worst = []

    def drive(f, ctl):
        a, bb, r = _finger(0.005 * min(f, 8) / 8)
        ctl.set_hand(a, bb, r)

    solver = SolverXPBD(m)
    sa, sb = m.state(), m.state()
    for f in range(12):
        drive(f, c)
        solver.step(sa, sb, c, 1.0 / FPS)
        sa, sb = sb, sa
        worst.append(hand_distance(m, c, sa.q).min())
    disp = np.linalg.norm(sa.q.numpy() - V, axis=1).max()
    assert min(worst) >= -1e-4, f"penetration {-min(worst) * 1e3:.4f} mm > 0.1 mm (per frame: {np.round(worst, 6)})"
    assert disp > 4e-3, f"the sheet should be pushed ~5 mm, max displacement {disp * 1e3:.3f} mm"
    assert sa.contact.numpy().sum() >= 1, "contact flags should mark the touched vertices"
    assert sa.contact.numpy()[pin].sum() == 0, "pinned vertices never touch the finger here"


def _friction_scene(mu_s, mu_k):
    """A small triangle resting on top of a horizontal cylinder (radius 1 m, axis X) under gravity."""
    z = 0.005
    V = np.array([[0.0, 1.0, 0.0], [0.01, 1.0, 0.0], [0.005, np.sqrt(1 - z * z), z]])
    b = SceneBuilder(gravity=(0.0, -9.81, 0.0))
    b.add_head(V, np.array([[0, 2, 1]]), stiffness=1.0)
    b.add_hand(1, friction_static=mu_s, friction_kinetic=mu_k, smooth=1e-3)
    return b.finalize("cpu"), V


def _slide(accel, frames, mu=0.5, substeps=10, *, mu_s=None, mu_k=None, warm_start=False):
    m, V = _friction_scene(mu if mu_s is None else mu_s, mu if mu_k is None else mu_k)
    c = m.control()
    dt = 1.0 / FPS

    def drive(f, ctl):
        x = 0.5 * accel * (f * dt) ** 2
        ctl.set_hand([[x - 5.0, 0.0, 0.0]], [[x + 5.0, 0.0, 0.0]], [[1.0, 1.0]])

    s, _ = run(m, c, frames, drive=drive, substeps=substeps, iterations=5, warm_start=warm_start)
    return (s.q.numpy()[:, 0] - V[:, 0]).mean(), 0.5 * accel * ((frames - 1) * dt) ** 2


@pytest.mark.parametrize("warm_start", [False, True])
def test_static_friction_holds_on_slowly_moving_surface(warm_start):
    """Hand accelerating at 0.2 m/s^2 < mu_s g / substeps: the resting triangle sticks and moves with it (with the
    multipliers warm-started too: the normal push their scale holds back still counts in the friction cone)."""
    moved, hand = _slide(0.2, 25, warm_start=warm_start)
    assert hand > 0.02, hand
    assert abs(moved - hand) < 1e-3 * hand, f"stuck triangle moved {moved * 1e3:.4f} mm, hand {hand * 1e3:.4f} mm"


@pytest.mark.parametrize("warm_start", [False, True])
def test_kinetic_friction_slides_by_expected_amount(warm_start):
    """Hand accelerating at 20 m/s^2 >> mu g: the triangle slides, pulled at mu_k g.

    Derivation: at rest on the support, each substep predicts a normal penetration g h^2,
    which the contact removes, so acc = g h^2; kinetic friction moves the vertex by mu_k acc
    along the hand's motion, i.e. its velocity grows by mu_k g h per substep. After n
    substeps of sliding x = mu_k g h^2 n (n + 1) / 2 (-> mu_k g T^2 / 2).
    """
    frames, S, mu, g = 20, 10, 0.5, 9.81
    moved, hand = _slide(20.0, frames, mu=mu, substeps=S, warm_start=warm_start)
    h = 1.0 / FPS / S
    n = (frames - 1) * S  # the hand teleports in frame 0 and moves from frame 1 on
    expected = mu * g * h * h * n * (n + 1) / 2
    assert moved < 0.5 * hand, f"the triangle should slip: moved {moved:.4f} m, hand {hand:.4f} m"
    assert abs(moved - expected) < 0.01 * expected, f"slid {moved * 1e3:.3f} mm, expected {expected * 1e3:.3f} mm"


@pytest.mark.parametrize("warm_start", [False, True])
def test_static_and_kinetic_coefficients_act_separately(warm_start):
    """mu_s decides stick or slip, mu_k how far a slipping vertex slides.

    Stick: the hand's velocity jumps by a T once per frame (T = 1/50 s), a tangential offset of
    a T h per substep against a normal correction g h^2, so the triangle sticks while
    a < mu_s g / S (S substeps): 0.3 m/s^2 sticks with mu_s = 0.6 (bound 0.59) and slips with
    mu_s = 0.1 (bound 0.098), whatever mu_k. Slide: at 20 m/s^2 the distance follows mu_k
    (the closed form of the kinetic test), not mu_s.
    """
    stuck, hand = _slide(0.3, 25, mu_s=0.6, mu_k=0.1, warm_start=warm_start)
    assert abs(stuck - hand) < 1e-3 * hand, f"mu_s 0.6, mu_k 0.1: moved {stuck * 1e3:.4f} mm, hand {hand * 1e3:.4f} mm (should stick)"
    slipped, _ = _slide(0.3, 25, mu_s=0.1, mu_k=0.1, warm_start=warm_start)
    assert hand - slipped > 5e-3 * hand, f"mu_s 0.1: moved {slipped * 1e3:.4f} mm of the hand's {hand * 1e3:.4f} mm (should slip)"
    frames, S, g = 20, 10, 9.81
    h = 1.0 / FPS / S
    n = (frames - 1) * S
    for mu_s, mu_k in ((0.9, 0.2), (0.2, 0.15)):
        moved, hand = _slide(20.0, frames, mu_s=mu_s, mu_k=mu_k, substeps=S, warm_start=warm_start)
        expected = mu_k * g * h * h * n * (n + 1) / 2
        assert abs(moved - expected) < 0.01 * expected, \
            f"mu_s {mu_s}, mu_k {mu_k}: slid {moved * 1e3:.3f} mm, expected {expected * 1e3:.3f} mm (mu_k g T^2 / 2)"


def test_tracking_weights_are_per_vertex():
    """Eq. 20 per vertex: weight-0 vertices ignore their targets, weighted ones reach them.

    Two unconnected 5 x 5 sheets (no pins, no gravity), targets 3 mm above rest for all: with
    weight 1 on the first sheet and 0 on the second, the first reaches its targets and the
    second does not move (beyond float32 rounding of its rest state, < 10 nm); with weights 0
    everywhere nothing moves.
    """
    G, Fg = grid(5, 5, 0.005)
    V = np.concatenate([G, G + [0.05, 0.0, 0.0]])
    F = np.concatenate([Fg, Fg + len(G)])
    lift = np.array([0.0, 0.003, 0.0])

    def settle(weights):
        b = SceneBuilder()
        b.add_head(V, F, stiffness=0.5, track_weight=0.0)
        m = b.finalize("cpu")
        c = m.control()
        c.set_track_targets(V + lift, weights)
        s, _ = run(m, c, 30, damping=10.0)
        return s.q.numpy() - V

    first = np.arange(len(V)) < len(G)
    d = settle(first.astype(float))
    err = np.abs(d[first] - lift).max()
    assert err < 1e-4, f"tracked sheet {err * 1e3:.4f} mm from its targets"
    moved = np.abs(d[~first]).max()
    assert moved < 1e-8, f"weight-0 sheet moved {moved * 1e9:.2f} nm"
    moved = np.abs(settle(np.zeros(len(V)))).max()
    assert moved < 1e-8, f"weights 0 everywhere: the sheets moved {moved * 1e9:.2f} nm"


def rotated_track_sheet():
    """A free 5 x 5 sheet (5 mm edges) tracked at weight 1 to its rest shape turned 0.3 rad and moved a few mm:
    (model, control with the targets set, targets [25, 3])."""
    V, F = grid(5, 5, 0.005)
    b = SceneBuilder()
    b.add_head(V, F, stiffness=0.5, track_weight=1.0)
    m = b.finalize("cpu")
    c = m.control()
    R = np.array([[np.cos(0.3), 0, np.sin(0.3)], [0, 1, 0], [-np.sin(0.3), 0, np.cos(0.3)]])
    target = V @ R.T + [0.001, 0.003, -0.002]
    c.set_track_targets(target)
    return m, c, target


def test_tracking_converges_to_target():
    """Tracking (Eq. 20) pulls a free sheet to rigidly moved targets."""
    m, c, target = rotated_track_sheet()
    s, _ = run(m, c, 30, damping=10.0)
    err = np.linalg.norm(s.q.numpy() - target, axis=1).max()
    assert err < 1e-4, f"max distance to target {err * 1e3:.4f} mm"


def test_pinned_vertices_follow_head_rigid_motion():
    """Pinned vertices are kinematic: after a step they sit exactly at R rest + t."""
    b, V, pin = _press_scene()
    m = b.finalize("cpu")
    c = m.control()
    R = np.array([[np.cos(0.2), -np.sin(0.2), 0], [np.sin(0.2), np.cos(0.2), 0], [0, 0, 1]])
    t = np.array([0.01, -0.02, 0.005])
    c.set_head_transform(R, t)
    s, _ = run(m, c, 1)
    err = np.abs(s.q.numpy()[pin] - (V[pin] @ R.T + t)).max()
    assert err < 1e-6, f"pinned vertices off their rigid target by {err:.2e} m"
    free = ~pin
    assert np.abs(s.q.numpy()[free] - V[free]).max() > 1e-3, "free vertices should be dragged along"


def _sag(stiffness):
    V, F = grid(9, 5, 0.005)
    pin = np.zeros(len(V), bool)
    pin[:5] = pin[-5:] = True
    b = SceneBuilder(gravity=(0.0, -9.81, 0.0))
    b.add_head(V, F, stiffness=stiffness, pinned=pin)
    m = b.finalize("cpu")
    s, _ = run(m, m.control(), 30, damping=15.0)
    P = s.q.numpy()
    return -(P[:, 1] - V[:, 1]).min()


def test_stiffer_tissue_deforms_less():
    """Same load (gravity on a sheet pinned at two ends): stiffness 0.9 sags less than 0.2."""
    soft, stiff = _sag(0.2), _sag(0.9)
    assert stiff < 0.5 * soft, f"sag stiff {stiff * 1e3:.4f} mm vs soft {soft * 1e3:.4f} mm"


@pytest.mark.parametrize("schedule", ["sequential", "coloured", "block", "jacobi"])
def test_mesh_collider_stops_falling_sheet(schedule):
    """A sheet thrown onto a static box mesh (wp.Mesh queries) ends on its top face, not inside (every schedule the
    CPU runs)."""
    pytest.importorskip("warp")
    V, F, bx, bf = sheet_over_box(0.003)
    b = SceneBuilder()
    b.add_head(V, F, stiffness=1.0)
    b.add_mesh_collider(bx, bf)
    m = b.finalize("cpu")
    sa, sb, c = m.state(), m.state(), m.control()
    sa.qd.assign(np.tile(np.float32([0, -0.4, 0]), (len(V), 1)))
    solver = SolverXPBD(m, schedule=schedule)
    for _ in range(3):
        solver.step(sa, sb, c, 1.0 / FPS)
        sa, sb = sb, sa
    y = sa.q.numpy()[:, 1]
    assert y.min() > -1e-4, f"lowest vertex at y = {y.min() * 1e3:.4f} mm, inside the box"
    assert y.max() < 1e-3, f"sheet should have landed on the box top, highest y = {y.max() * 1e3:.3f} mm"


@pytest.mark.parametrize("schedule", ["sequential", "jacobi"])
def test_mesh_collider_cull_is_exact(schedule):
    """Skipping collider queries for vertices within their rest clearance changes nothing (bitwise)."""
    V, F, bx, bf = sheet_over_box(0.006)  # 6 mm above the box: clearance ~6 mm
    runs = []
    for cull in (True, False):
        b = SceneBuilder()
        b.add_head(V, F, stiffness=1.0)
        b.add_mesh_collider(bx, bf, thickness=5e-4)
        m = b.finalize("cpu")
        clearance = m.mesh_clearance.numpy()
        if cull:
            assert 0.004 < clearance.min() < 0.006, f"rest clearance {clearance.min() * 1e3:.3f} mm, expected ~5.4 mm"
        else:
            m.mesh_clearance.zero_()  # query every vertex every iteration
        sa, sb, c = m.state(), m.state(), m.control()
        sa.qd.assign(np.tile(np.float32([0, -0.5, 0]), (len(V), 1)))
        solver = SolverXPBD(m, schedule=schedule)
        for _ in range(4):
            solver.step(sa, sb, c, 1.0 / FPS)
            sa, sb = sb, sa
        runs.append(sa.q.numpy())
    assert runs[0][:, 1].min() > 4e-4, f"sheet inside the box: y = {runs[0][:, 1].min() * 1e3:.3f} mm"
    assert np.array_equal(runs[0], runs[1]), f"cull changed the result by {np.abs(runs[0] - runs[1]).max():.3e} m"
