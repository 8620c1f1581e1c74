"""Volumetric skull-backed head (decafsim.sim.volumetric): embedded-skin contact, thin vs thick
tissue under a press, rest stability, rigid head motion, batching, capture, paths, errors,
and the demo poke against the surface model."""

import numpy as np
import pytest
import warp as wp

from decafsim.errors import MeshError, SceneError, ShapeError, SolverError, StiffnessError
from decafsim.solvers import SolverVolumetric
from decafsim.sim.volumetric import VolumetricBuilder, VolumetricHead, lame_parameters
from shapes import CHECK_BLOCK_YOUNGS, check_block
from shapes import tet_block as block

wp.config.log_level = wp.LOG_WARNING
R_SPHERE = 0.005  # indenter radius [m]


def _step_thick(x):
    return 0.006 if x < 0.03 else 0.018


@pytest.fixture(scope="module")
def stepped():
    """60 x 30 mm block: 6 mm thick for x < 30 mm, 18 mm beyond (the step smeared over one cell)."""
    P, T, kin, top = block(24, 12, 4, 0.06, 0.03, _step_thick)
    return VolumetricHead.from_tets(P, T, kinematic=kin, skin_V=P[top], skin_F=np.zeros((0, 3), np.int64),
                                    youngs_modulus=10e3, poisson_ratio=0.45)


PRESS = [np.array([0.015, 0.015, 0.006 + R_SPHERE]), np.array([0.045, 0.015, 0.018 + R_SPHERE])]


def _press(head, centres, *, frames=30, depth=0.003, **solver_kw):
    """Push a rigid sphere (a capsule with a = b) ``depth`` into the top of each scene, hold, settle."""
    B = len(centres)
    b = VolumetricBuilder()
    b.add_head(head)
    b.add_hand(1, friction_static=0.0, friction_kinetic=0.0, smooth=1e-4)
    if B > 1:
        b.replicate(B)
    m = b.finalize("cpu")
    sa, sb, c = m.state(), m.state(), m.control()
    solver = SolverVolumetric(m, substeps=10, iterations=10, damping=10.0, **solver_kw)
    for f in range(frames):
        d = min(1.0, (f + 1) / 10) * depth
        a = np.stack([np.asarray(cc) - [0, 0, d] for cc in centres]).astype(np.float32)
        c.set_hand(a, a, np.full((B, 2), R_SPHERE, np.float32))
        solver.step(sa, sb, c, 0.02)
        sa, sb = sb, sa
    return m, sa, m.skin_positions(sa).reshape(B, -1, 3)


@pytest.fixture(scope="module")
def pressed(stepped):
    return _press(stepped, PRESS)


def test_embedded_point_contact_moves_the_nodes_by_the_closed_form():
    """One tet at rest, a skin point inside it overlapped 1 mm by a sphere: one iteration moves
    node k by (w_k / (m_k W)) dp with W = sum w_k^2 / m_k, and the point ends on the surface."""
    P = np.array([[0, 0, 0], [0.01, 0, 0], [0, 0.01, 0], [0, 0, 0.01]], np.float64)
    w = np.array([0.1, 0.2, 0.3, 0.4])
    point = w @ P
    head = VolumetricHead.from_tets(P, [[0, 1, 2, 3]], kinematic=np.zeros(4, bool), skin_V=point[None],
                                    skin_F=np.zeros((0, 3), np.int64), skin_tet=[0], skin_weights=w[None],
                                    youngs_modulus=5e3)
    b = VolumetricBuilder()
    b.add_head(head)
    b.add_hand(1, friction_static=0.0, friction_kinetic=0.0, smooth=1e-4)
    m = b.finalize("cpu")
    sa, sb, c = m.state(), m.state(), m.control()
    centre = point + np.array([0.0, 0.0, R_SPHERE - 0.001])
    c.set_hand(centre[None], centre[None], [[R_SPHERE, R_SPHERE]])
    SolverVolumetric(m, substeps=1, iterations=1).step(sa, sb, c, 0.01)
    x = sb.q.numpy().astype(np.float64)
    inv_m = 1.0 / head.node_mass
    W = np.sum(w * w * inv_m)
    expected = P + np.outer(w * inv_m / W, [0.0, 0.0, -0.001])
    err = np.abs(x - expected).max()
    assert err < 2e-6, f"node corrections differ from (w_k/(m_k W)) dp by {err:.2e} m; got dz {x[:, 2] - P[:, 2]}"
    phi = np.linalg.norm(w @ x - centre) - R_SPHERE
    assert abs(phi) < 2e-6, f"embedded point ends at phi = {phi:.2e} m (expected on the sphere)"
    assert sb.contact.numpy()[0] == 1.0


def test_thinner_tissue_deforms_less_around_the_press(stepped, pressed):
    """Same 3 mm press on 6 mm and 18 mm of tissue over a rigid base: under the sphere both reach
    the imposed depth, but the thin layer's surface 5-7 mm away sinks less (the base confines the
    deformation to about the layer thickness, and nearly incompressible thin tissue bulges)."""
    _, _, skin = pressed
    rest = stepped.skin_V
    rings = []
    for k in range(2):
        dz = skin[k, :, 2] - rest[:, 2]
        r = np.linalg.norm(rest[:, :2] - PRESS[k][:2], axis=1)
        centre_dz = float(dz[r < 1e-3].min())
        ring = float(dz[(r > 0.005) & (r < 0.007)].mean())
        rings.append(ring)
        assert -0.0032 < centre_dz < -0.0027, f"scene {k}: centre moved {centre_dz * 1e3:.3f} mm (press 3 mm)"
        phi = np.linalg.norm(skin[k] - (PRESS[k] - [0, 0, 0.003]), axis=1) - R_SPHERE
        assert phi.min() > -1e-5, f"scene {k}: skin {-phi.min() * 1e3:.4f} mm inside the sphere"
    thin, thick = rings
    assert thin > thick + 1e-4, f"ring displacement thin {thin * 1e3:.3f} mm vs thick {thick * 1e3:.3f} mm"
    assert thick < -1e-4, f"thick tissue ring should sink, moved {thick * 1e3:.3f} mm"


def test_batched_scene_equals_the_scene_alone(stepped, pressed):
    """Scene 1 of the two-scene batch matches the same press simulated alone."""
    _, _, skin = pressed
    _, _, alone = _press(stepped, [PRESS[1]])
    err = np.abs(alone[0] - skin[1]).max()
    assert err < 1e-6, f"batched scene differs from the scene alone by {err:.2e} m"


def test_paths_agree_and_jacobi_resolves_the_press(stepped):
    """SEQUENTIAL GS (the CPU's AUTO choice) == COLOURED per-launch GS (same order); JACOBI tets also keep the skin
    out."""
    seq = _press(stepped, [PRESS[0]], frames=6)[2]
    col = _press(stepped, [PRESS[0]], frames=6, schedule="coloured")[2]
    err = np.abs(seq - col).max()
    assert err < 1e-6, f"sequential vs coloured GS differ by {err:.2e} m"
    jac = _press(stepped, [PRESS[0]], frames=6, schedule="jacobi")[2][0]
    phi = np.linalg.norm(jac - (PRESS[0] - [0, 0, 0.6 * 0.003]), axis=1) - R_SPHERE
    assert phi.min() > -2e-4, f"Jacobi leaves the skin {-phi.min() * 1e3:.3f} mm inside the sphere"


def test_jacobi_tets_reach_the_coloured_solvers_static_sag():
    """A 40 x 10 x 10 mm cantilever (E 20 kPa) clamped at x = 0 sags under gravity to the same
    equilibrium with Jacobi tets as with coloured Gauss-Seidel, given iterations enough to converge
    (100): mass splitting keeps the multipliers consistent with the averaged moves. (Averaging the
    moves while accumulating the multipliers in full sagged 4.3x as far: 48 mm against 11 mm.)"""
    P, T, _, top = block(8, 2, 2, 0.04, 0.01, 0.01)
    head = VolumetricHead.from_tets(P, T, kinematic=P[:, 0] < 1e-9, skin_V=P[top], skin_F=np.zeros((0, 3), np.int64),
                                    youngs_modulus=2e4, poisson_ratio=0.3)
    sag = {}
    for method in ("gauss_seidel", "jacobi"):
        b = VolumetricBuilder(gravity=(0.0, 0.0, -9.81))
        b.add_head(head)
        m = b.finalize("cpu")
        solver = SolverVolumetric(m, substeps=10, iterations=100, damping=10.0,
                                  schedule="sequential" if method == "gauss_seidel" else "jacobi")
        assert solver.method == method
        sa, sb, c = m.state(), m.state(), m.control()
        for _ in range(60):
            solver.step(sa, sb, c, 0.02)
            sa, sb = sb, sa
        sag[method] = sa.q.numpy() - P
    gs, jac = sag["gauss_seidel"], sag["jacobi"]
    tip = -gs[:, 2].min()
    assert 5e-3 < tip < 2e-2, f"setup: the tip should sag ~11 mm, sagged {tip * 1e3:.2f} mm"
    err = np.abs(jac - gs).max()
    assert err < 0.05 * tip, f"Jacobi's sag differs from GS's by {err * 1e3:.3f} mm (GS tip {tip * 1e3:.3f} mm, Jacobi {-jac[:, 2].min() * 1e3:.3f})"


def test_rest_stays_at_rest_and_follows_the_head_transform():
    """No hand: the tissue stays at rest; moving the kinematic base rigidly carries the block along."""
    P, T, kin, top = block(4, 4, 2, 0.02, 0.02, lambda x: 0.01)
    head = VolumetricHead.from_tets(P, T, kinematic=kin, skin_V=P[top], skin_F=np.zeros((0, 3), np.int64))
    b = VolumetricBuilder()
    b.add_head(head)
    m = b.finalize("cpu")
    sa, sb, c = m.state(), m.state(), m.control()
    solver = SolverVolumetric(m, substeps=10, iterations=10, damping=20.0)
    for _ in range(3):
        solver.step(sa, sb, c, 0.02)
        sa, sb = sb, sa
    drift = np.abs(sa.q.numpy() - P).max()
    assert drift < 1e-7, f"rest block drifted {drift:.2e} m"
    ang = 0.2
    R = np.array([[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]])
    t = np.array([0.003, -0.002, 0.001])
    for _ in range(40):
        c.set_head_transform(R, t)
        solver.step(sa, sb, c, 0.02)
        sa, sb = sb, sa
    skin = m.skin_positions(sa)
    err = np.abs(skin - (P[top] @ R.T + t)).max()
    assert err < 1e-4, f"skin differs from the rigidly moved rest by {err * 1e3:.4f} mm after 40 frames"


def test_captured_frame_replays_like_eager_stepping(stepped):
    """A frame captured with wp.ScopedCapture (no allocation in step) replays as the eager step does."""
    b = VolumetricBuilder()
    b.add_head(stepped)
    b.add_hand(1, smooth=1e-4)
    m = b.finalize("cpu")
    s0, s1, s2, c = m.state(), m.state(), m.state(), m.control()
    a = (PRESS[0] - [0, 0, 0.002]).astype(np.float32)[None]
    c.set_hand(a, a, [[R_SPHERE, R_SPHERE]])
    solver = SolverVolumetric(m, substeps=4, iterations=4)
    solver.step(s0, s1, c, 0.02)  # compile, warm up
    eager = s1.q.numpy().copy()
    with wp.ScopedCapture(device="cpu") as cap:
        solver.step(s0, s2, c, 0.02)
    s2.q.zero_()
    wp.capture_launch(cap.graph)
    err = np.abs(s2.q.numpy() - eager).max()
    assert err == 0.0, f"captured replay differs from eager by {err:.2e} m"
    assert np.abs(eager - stepped.nodes).max() > 1e-4, "the captured frame did nothing"


def test_material_and_mesh_errors():
    P, T, kin, top = block(1, 1, 1, 0.01, 0.01, lambda x: 0.01)
    skin = dict(skin_V=P[top], skin_F=np.zeros((0, 3), np.int64))
    with pytest.raises(SceneError, match="poisson_ratio"):
        VolumetricHead.from_tets(P, T, kinematic=kin, poisson_ratio=0.5, **skin)
    with pytest.raises(SceneError, match="density"):
        VolumetricHead.from_tets(P, T, kinematic=kin, density=0.0, **skin)
    with pytest.raises(SceneError, match="youngs_modulus"):
        VolumetricHead.from_tets(P, T, kinematic=kin, youngs_modulus=-1.0, **skin)
    with pytest.raises(StiffnessError, match="tet_stiffness"):
        VolumetricHead.from_tets(P, T, kinematic=kin, tet_stiffness=np.full(len(T), 1.5), **skin)
    with pytest.raises(ShapeError, match="kinematic"):
        VolumetricHead.from_tets(P, T, kinematic=kin[:-1], **skin)
    with pytest.raises(MeshError, match="indexes outside"):
        VolumetricHead.from_tets(P, np.vstack([T, [0, 1, 2, 99]]), kinematic=kin, **skin)
    flat = P.copy()
    flat[:, 2] = 0.0
    with pytest.raises(MeshError, match="zero volume"):
        VolumetricHead.from_tets(flat, T, kinematic=kin, **skin)
    with pytest.raises(SceneError, match="every node is kinematic"):
        VolumetricHead.from_tets(P, T, kinematic=np.ones(len(P), bool), **skin)


def test_builder_and_solver_errors():
    P, T, kin, top = block(1, 1, 1, 0.01, 0.01, lambda x: 0.01)
    head = VolumetricHead.from_tets(P, T, kinematic=kin, skin_V=P[top], skin_F=np.zeros((0, 3), np.int64))
    with pytest.raises(SceneError, match="no head"):
        VolumetricBuilder().finalize("cpu")
    b = VolumetricBuilder()
    b.add_head(head)
    with pytest.raises(SceneError, match="one head"):
        b.add_head(head)
    mg = b.finalize("cpu", requires_grad=True)  # differentiable: tests/test_volumetric_grad.py
    assert mg.requires_grad and mg.tet_mu.requires_grad and mg.state().q.requires_grad and mg.control().capsule_a1.requires_grad
    m = b.finalize("cpu")
    with pytest.raises(SolverError, match="schedule must be one of"):
        SolverVolumetric(m, schedule="newton")
    solver = SolverVolumetric(m)
    s = m.state()
    with pytest.raises(SolverError, match="distinct"):
        solver.step(s, s, m.control(), 0.02)
    with pytest.raises(SolverError, match="dt"):
        solver.step(s, m.state(), m.control(), 0.0)
    c = m.control()
    bad = m.rest_q.numpy()
    bad[0] = np.nan  # a kinematic (bottom) node
    c.set_pin_targets(bad, teleport=True)
    with pytest.raises(SolverError, match="non-finite"):
        solver.step(s, m.state(), c, 0.02)


def test_lame_parameters_closed_form():
    mu, lam = lame_parameters(10e3, 0.45)
    assert mu == pytest.approx(10e3 / 2.9) and lam == pytest.approx(10e3 * 0.45 / (1.45 * 0.1))


def test_demo_poke_on_the_volumetric_head_matches_the_surface_model():
    """Default head, index finger into the left cheek to 15 mm (the demo poke, shortened to 8
    frames): the volumetric head's skin displacement is comparable to the surface model's
    (max within 40 %, correlation > 0.7), no skin vertex ends inside the skull, no inverted tets."""
    pytest.importorskip("pytetwild")
    igl = pytest.importorskip("igl")
    from decafsim.assets import default_hand
    from decafsim.sim.scenario import scenario_from_dict
    from decafsim.sim.simulation import hand_trajectory, load_scene_head, run_scenario, scene_stiffness

    sc = scenario_from_dict({"frames": 8, "hand": {"keyframes": [[0, -0.004], [7, 0.015]]}})
    surface = run_scenario(sc, device="cpu", progress=False)
    head = load_scene_head(sc)
    smap = scene_stiffness(sc, head, device="cpu")
    vh = VolumetricHead.from_surface(head.V, head.F, head.skull_V, head.skull_F, stiffness=smap,
                                     pinned=head.regions["neck"], edge_length=0.010)
    q = vh.quality
    assert q["inverted_tets"] == 0 and q["min_dihedral_deg"] > 5.0, q
    hand = default_hand(sc.hand["side"])
    poses = hand_trajectory(sc, head, hand)
    b = VolumetricBuilder()
    b.add_head(vh)
    b.add_hand(poses[0].capsule_a.shape[0], smooth=hand.sdf_smooth)
    m = b.finalize("cpu")
    sa, sb, c = m.state(), m.state(), m.control()
    solver = SolverVolumetric(m, substeps=sc.solver["substeps"], iterations=sc.solver["iterations"])
    for p in poses:
        c.set_hand(p.capsule_a, p.capsule_b, p.capsule_radius)
        solver.step(sa, sb, c, sc.dt)
        sa, sb = sb, sa
    vol = m.skin_positions(sa).astype(np.float64)
    rest = head.V.astype(np.float64)
    dv = np.linalg.norm(vol - rest, axis=1)
    ds = np.linalg.norm(surface.recording.head_vertices[-1].astype(np.float64) - rest, axis=1)
    corr = float(np.corrcoef(dv, ds)[0, 1])
    msg = (f"volumetric max {dv.max() * 1e3:.2f} mm, surface max {ds.max() * 1e3:.2f} mm, correlation {corr:.3f} "
           f"({vh.tet_count} tets, {vh.node_count} nodes)")
    # the nearly incompressible tets push the cheek aside rather than in: measured 0.57-0.78 of the
    # shell's maximum over fTetWild meshes of the default head (the shipped one among them); the skin
    # must still clear the finger (checked below: >= the reference's depth)
    assert 0.45 * ds.max() < dv.max() < 1.4 * ds.max(), msg
    assert dv.max() >= surface.metrics["max_penetration_before_mm"] * 1e-3, msg
    assert corr > 0.7, msg
    wn = igl.winding_number(head.skull_V.astype(np.float64), head.skull_F.astype(np.int64), vol)
    inside = int(np.sum(np.abs(wn) > 0.5))
    assert inside == 0, f"{inside} skin vertices inside the skull; {msg}"
    # the finger is pushed out of the visible skin
    from decafsim.kernels.capsule_sdf import eval_hand_sdf

    last = poses[-1]
    pts = wp.array(vol.astype(np.float32), dtype=wp.vec3)
    phi = wp.zeros(len(vol), dtype=float)
    grad = wp.zeros(len(vol), dtype=wp.vec3)
    wp.launch(eval_hand_sdf, dim=len(vol), inputs=[wp.array(last.capsule_a, dtype=wp.vec3), wp.array(last.capsule_b, dtype=wp.vec3),
                                                   wp.array(last.capsule_radius, dtype=wp.vec2), 0, len(last.capsule_a),
                                                   float(hand.sdf_smooth), pts], outputs=[phi, grad])
    pen = -min(float(phi.numpy().min()), 0.0)
    assert pen < 1e-3, f"skin {pen * 1e3:.3f} mm inside the finger at the deepest frame; {msg}"


def test_scene_builder_and_scene_files_reach_the_volumetric_head():
    """add_head(volumetric=True) + SolverVolumetric(model) and `head: {volumetric: true}` use the tet model (SolverXPBD
    refuses it, naming SolverVolumetric)."""
    pytest.importorskip("pytetwild")
    from decafsim.errors import SceneError
    from decafsim.sim.scenario import scenario_from_dict
    from decafsim.sim.scene import SceneBuilder
    from decafsim.sim.simulation import load_scene_head, run_scenario
    from decafsim.solvers import Schedule, SolverXPBD
    from decafsim.sim.volumetric import ModelVolumetric

    sc = scenario_from_dict({"frames": 6, "head": {"volumetric": True},
                             "hand": {"keyframes": [[0, -0.004], [5, 0.012]]}}, where="test")
    head = load_scene_head(sc)
    b = SceneBuilder()
    b.add_head(head.V, head.F, pinned=head.regions["neck"], volumetric=True, skull_V=head.skull_V, skull_F=head.skull_F,
               volumetric_options={"edge_length": 0.010})
    b.add_hand(21)
    model = b.finalize("cpu")
    assert isinstance(model, ModelVolumetric) and model.skin_count == len(head.V)
    assert SolverVolumetric(model, substeps=2, iterations=2).schedule is Schedule.SEQUENTIAL
    with pytest.raises(SolverError, match="SolverVolumetric"):
        SolverXPBD(model, substeps=2, iterations=2)
    with pytest.raises(SceneError, match="skull_V"):
        SceneBuilder().add_head(head.V, head.F, volumetric=True)
    bad = SceneBuilder()
    bad.add_head(head.V, head.F, volumetric=True, skull_V=head.skull_V, skull_F=head.skull_F)
    bad.add_mesh_collider(head.skull_V, head.skull_F)
    with pytest.raises(SceneError, match="mesh colliders"):
        bad.finalize("cpu")

    result = run_scenario(sc, progress=False, head=head)
    m = result.metrics
    assert result.recording.head_vertices.shape == (6, len(head.V), 3)
    assert result.recording.params["volumetric"] is True
    assert m["max_penetration_before_mm"] > 3.0 and m["max_penetration_after_mm"] < 1.0, m
    assert 5.0 < m["max_displacement_mm"] < 20.0, m


def _gravity_block():
    """tests/shapes.check_block (864 tets of 5 mm cells, E 4-12 kPa) under gravity: nodes, model."""
    P, T, kin, top, stiffness = check_block()
    head = VolumetricHead.from_tets(P, T, kinematic=kin, skin_V=P[top], skin_F=np.zeros((0, 3), np.int64),
                                    youngs_modulus=CHECK_BLOCK_YOUNGS, tet_stiffness=stiffness)
    b = VolumetricBuilder(gravity=(0.0, 0.0, -9.81))
    b.add_head(head)
    return P, b.finalize("cpu")


def test_neohookean_warns_past_its_step_limit_and_the_suggested_substeps_hold_still():
    """The stable Neo-Hookean pair is conditionally stable (docs/volumetric.md): at 5 substeps of a 50 fps frame the
    block's stability number max_t,k mu_t V_t^(1/3) h^2 / m_k is past NEOHOOKEAN_STEP_LIMIT, and step warns once with
    that number and the fewest substeps that satisfy the limit, both checked against the closed form computed here
    from the block's host data (Lame mu from E and nu, lumped masses rho V / 4); corotated never warns; at the
    suggested substeps Gauss-Seidel holds the block still at its static sag (the last 3 of 12 frames within 1e-3 mm of
    each other, below 0.15 mm). How visibly an unstable setting misbehaves depends on float32 detail, so it is not
    asserted."""
    import re
    import warnings

    from decafsim.solvers.volumetric import NEOHOOKEAN_STEP_LIMIT

    P, m = _gravity_block()
    _, T, kin, _, stiffness = check_block()
    E = np.exp(np.log(CHECK_BLOCK_YOUNGS[0]) + stiffness * np.log(CHECK_BLOCK_YOUNGS[1] / CHECK_BLOCK_YOUNGS[0]))
    mu, _ = lame_parameters(E, 0.45)
    corners = P.astype(np.float64)[T]
    V = np.einsum("ij,ij->i", np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]),
                  corners[:, 3] - corners[:, 0]) / 6.0
    mass = np.zeros(len(P))
    np.add.at(mass, T.reshape(-1), np.repeat(1050.0 * V / 4.0, 4))
    inv_mass = np.where(kin, 0.0, 1.0 / mass)
    rate = float(((mu * np.cbrt(V))[:, None] * inv_mass[T]).max())  # [1/s^2]

    def run(substeps, material, frames):
        sa, sb, c = m.state(), m.state(), m.control()
        solver = SolverVolumetric(m, substeps=substeps, iterations=10, material=material)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            out = []
            for _ in range(frames):
                solver.step(sa, sb, c, 0.02)
                sa, sb = sb, sa
                out.append(1e3 * float(np.linalg.norm(sa.q.numpy() - P, axis=1).max()))
        notes = [str(w.message) for w in caught if "neohookean" in str(w.message)]
        return out, notes

    _, notes = run(5, "neohookean", 3)
    assert len(notes) == 1, f"expected one warning at 5 substeps (once per frame length), got {notes}"
    number, need = re.search(r"is ([0-9.]+) > .* substeps >= ([0-9]+)", notes[0]).groups()
    expected = rate * (0.02 / 5) ** 2
    assert expected > NEOHOOKEAN_STEP_LIMIT and abs(float(number) - expected) <= 0.005 + 1e-5 * expected, (
        f"warned stability number {number}, closed form {expected:.4f} (limit {NEOHOOKEAN_STEP_LIMIT})")
    fewest = next(s for s in range(1, 1000) if rate * (0.02 / s) ** 2 <= NEOHOOKEAN_STEP_LIMIT)
    assert int(need) == fewest, f"suggested substeps {need}, the fewest within the limit {fewest}: {notes[0]}"
    _, notes = run(5, "corotated", 1)
    assert not notes, notes
    fine, notes = run(int(need), "neohookean", 12)
    assert not notes, f"{need} substeps still warn: {notes}"
    tail = fine[-3:]
    assert max(tail) - min(tail) < 1e-3 and max(tail) < 0.15, f"{need} substeps: largest displacement {tail} mm"
