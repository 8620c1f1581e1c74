"""The main job on the embedded assets: a finger pokes the head, XPBD with SSD stiffness resolves it.

These run the real pipeline (default head, SSD stiffness, default hand, solver) for a few
frames and check physics, not pictures: the kinematic reference interpenetrates and the
simulated head does not; thin tissue over bone (forehead) yields less than thick tissue
(cheek) under the same poke (paper Fig. 6); the head returns to rest after the hand leaves.
"""

import numpy as np
import pytest

from decafsim.sim.scenario import scenario_from_dict
from decafsim.sim.simulation import CONTACT_DISTANCE, load_scene_head, run_scenario


@pytest.fixture(scope="module")
def head():
    return load_scene_head(scenario_from_dict({}, where="test"))


def _poke(head, target, depth, *, frames=14, stiffness="ssd", extra=None):
    data = {
        "frames": frames,
        "stiffness": {"kind": stiffness},
        "hand": {"target": target, "keyframes": [[0, -0.01], [frames - 4, depth], [frames - 1, depth]]},
    }
    data.update(extra or {})
    return run_scenario(scenario_from_dict(data, where="test"), progress=False, head=head)


@pytest.fixture(scope="module")
def cheek(head):
    return _poke(head, "left_cheek", 0.012)


@pytest.fixture(scope="module")
def forehead(head):
    return _poke(head, "forehead", 0.012)


def test_collision_is_resolved(cheek):
    m = cheek.metrics
    assert m["max_penetration_before_mm"] > 3.0, f"the reference should interpenetrate: {m['max_penetration_before_mm']:.2f} mm"
    assert m["max_penetration_after_mm"] <= 0.1, f"simulated head penetrates the hand by {m['max_penetration_after_mm']:.3f} mm"
    assert np.all(np.isfinite(cheek.recording.head_vertices))


def test_poke_dents_the_cheek_by_the_poke_depth(cheek, head):
    vid = head.named_points["left_cheek"]
    d = np.linalg.norm(cheek.recording.displacement()[-1], axis=1)
    assert 0.009 < d[vid] < 0.015, f"cheek point moved {d[vid] * 1e3:.2f} mm under a 12 mm poke"
    # the dent is local: the right cheek and the forehead stay put
    far = head.regions["right_cheek"] | head.regions["forehead"]
    assert d[far].max() < 1e-3, f"far regions moved {d[far].max() * 1e3:.2f} mm"
    # and it spreads beyond the finger's footprint (tissue, not just contact projection)
    contact = cheek.recording.head_contact[-1]
    moved = d > 1e-3
    assert moved.sum() > 1.5 * contact.sum(), f"{moved.sum()} vertices moved > 1 mm, {contact.sum()} in contact"


def test_contact_labels_follow_the_rule(cheek):
    from decafsim.solvers import hand_distance  # noqa: F401  (the rule uses the solver's distance)

    rec = cheek.recording
    assert rec.head_contact[0].sum() == 0, "contact before the finger arrives"
    assert rec.head_contact[-1].sum() > 3, f"only {rec.head_contact[-1].sum()} contact vertices at the deepest frame"
    assert CONTACT_DISTANCE == pytest.approx(0.005)


def _inward_depth(result, head, name):
    """How far the named skin point moved along its inward normal [m] at the last frame."""
    from decafsim.geometry.topology import vertex_normals

    vid = head.named_points[name]
    n = vertex_normals(head.V, head.F)[vid]
    return float(-(result.recording.head_vertices[-1][vid] - head.V[vid]) @ n)


def test_forehead_yields_less_than_cheek_under_the_same_poke(cheek, forehead, head):
    """Paper Fig. 6: thin tissue over bone cannot be pushed in further than the bone (skull_collision)."""
    dc = _inward_depth(cheek, head, "left_cheek")
    df = _inward_depth(forehead, head, "forehead")
    depth = head.tissue_depth()[head.named_points["forehead"]]
    assert df < 0.6 * dc, f"forehead pressed in {df * 1e3:.2f} mm, cheek {dc * 1e3:.2f} mm under the same 12 mm poke"
    assert df < depth, f"forehead skin pressed in {df * 1e3:.2f} mm, more than its tissue depth {depth * 1e3:.2f} mm"


def test_no_skin_vertex_is_pushed_into_the_skull(forehead, head):
    igl = pytest.importorskip("igl")
    q = forehead.recording.head_vertices[-1].astype(np.float64)
    S, _, _, _ = igl.signed_distance(q, head.skull_V.astype(np.float64), head.skull_F.astype(np.int64))
    assert S.min() > 0.0, f"{int((S <= 0).sum())} skin vertices inside the skull, deepest {-S.min() * 1e3:.2f} mm (vertex {int(np.argmin(S))})"


def test_jacobi_dents_the_cheek_like_gauss_seidel(cheek, head):
    """The same poke with schedule="jacobi" (10 x 10) gives Gauss-Seidel's dent to within 1.2 mm and at least
    60 % of its area moved by > 1 mm (measured 0.74 mm and 75 %). Before Jacobi became mass splitting it
    was too soft: 4.6 mm off and a dent of 30 % of the area."""
    jac = _poke(head, "left_cheek", 0.012, extra={"solver": {"schedule": "jacobi"}})
    dg, dj = cheek.recording.displacement()[-1], jac.recording.displacement()[-1]
    err = np.linalg.norm(dj - dg, axis=1).max()
    area_g, area_j = int((np.linalg.norm(dg, axis=1) > 1e-3).sum()), int((np.linalg.norm(dj, axis=1) > 1e-3).sum())
    assert err < 1.2e-3, f"Jacobi's dent differs from GS's by up to {err * 1e3:.2f} mm"
    assert area_j >= 0.6 * area_g, f"Jacobi moved {area_j} vertices by > 1 mm, GS {area_g}"
    assert jac.metrics["max_penetration_after_mm"] <= 0.1, f"Jacobi leaves {jac.metrics['max_penetration_after_mm']:.3f} mm"


def test_head_returns_to_rest_after_the_hand_leaves(head):
    r = _poke(head, "left_cheek", 0.01, frames=30, extra={"hand": {"target": "left_cheek",
                                                                      "keyframes": [[0, -0.01], [8, 0.01], [14, -0.02]]}})
    d = np.linalg.norm(r.recording.displacement(), axis=2)
    assert d.max() > 5e-3, f"the poke did not dent the cheek ({d.max() * 1e3:.2f} mm)"
    assert d[-1].max() < 0.5e-3, f"{d[-1].max() * 1e3:.3f} mm left 16 frames after the hand left"


@pytest.mark.parametrize("dynamics", ["xpbd_warm", "implicit"])
def test_resting_dynamics_poke_the_cheek_as_xpbd_does(head, cheek, dynamics):
    """solver.dynamics xpbd_warm (SolverXPBD with warm-started multipliers) and implicit (SolverImplicit, the hand's
    friction on): the same poke resolves the collision and dents the cheek point by the poke depth, within 1 mm of
    the restarting XPBD's dent (the difference is its rest bias)."""
    poke = _poke(head, "left_cheek", 0.012, extra={"solver": {"dynamics": dynamics}})
    m = poke.metrics
    assert m["max_penetration_after_mm"] <= 0.1, f"{dynamics}: the head penetrates the hand by {m['max_penetration_after_mm']:.3f} mm"
    vid = head.named_points["left_cheek"]
    d = np.linalg.norm(poke.recording.displacement()[-1], axis=1)[vid]
    d_xpbd = np.linalg.norm(cheek.recording.displacement()[-1], axis=1)[vid]
    assert 0.009 < d < 0.015, f"{dynamics}: cheek point moved {d * 1e3:.2f} mm under a 12 mm poke"
    assert abs(d - d_xpbd) < 1.0e-3, f"{dynamics} dent {d * 1e3:.3f} mm against XPBD's {d_xpbd * 1e3:.3f} mm"
