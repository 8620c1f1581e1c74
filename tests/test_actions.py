"""Actions: seeded sampling, contact profile, kinematic references of the paper's Table 1 actions."""

import numpy as np
import pytest

from decafsim.data.actions import (
    ACTIONS,
    EXPRESSIONS,
    EpisodeParams,
    contact_profile,
    episode_seed,
    matrix_to_axis_angle,
    sample_episode,
)
from decafsim.data.reference import build_reference, capsule_distance
from decafsim.assets.head_model import axis_angle_to_matrix
from decafsim.errors import SceneError, ShapeError

FRAMES, FPS = 12, 30.0


@pytest.fixture(scope="module")
def references(assets):
    head, hand = assets
    return {a: build_reference(sample_episode(3, i), head, hand, frames=FRAMES, fps=FPS) for i, a in enumerate(ACTIONS)}


def test_episode_seed_matches_spawn():
    """episode_seed(s, i) is SeedSequence(s).spawn(n)[i], so workers agree on every episode's stream."""
    spawned = np.random.SeedSequence(7).spawn(5)
    for i in range(5):
        a = np.random.default_rng(episode_seed(7, i)).integers(0, 2**62, 4)
        b = np.random.default_rng(spawned[i]).integers(0, 2**62, 4)
        assert np.array_equal(a, b), f"episode {i}: {a} != {b}"


def test_sampling_is_deterministic_and_cycles():
    """The same (seed, index) gives the same parameters; 24 indices cover every action x expression."""
    assert sample_episode(1, 5).to_dict() == sample_episode(1, 5).to_dict()
    assert sample_episode(1, 5).to_dict() != sample_episode(2, 5).to_dict()
    combos = {(sample_episode(0, i).action, sample_episode(0, i).expression) for i in range(24)}
    assert len(combos) == len(ACTIONS) * len(EXPRESSIONS), f"only {len(combos)} combinations"
    p = sample_episode(0, 0)
    assert EpisodeParams.from_dict(p.to_dict()) == p
    neutral = sample_episode(0, 0)
    assert neutral.expression == "neutral" and neutral.expression_strength == 0.0
    t = sample_episode(0, 9).timing
    assert 0.0 <= t[0] <= t[1] < t[2] <= t[3] <= 1.0, f"timing {t}"


def test_contact_profile_closed_form():
    """b(t): 0 before, smoothstep 0.5 at mid-ramp, 1 in the hold, 0 after."""
    timing = [0.1, 0.3, 0.6, 0.9]
    b = contact_profile([0.0, 0.1, 0.2, 0.3, 0.45, 0.6, 0.75, 0.9, 1.0], timing)
    np.testing.assert_allclose(b, [0, 0, 0.5, 1, 1, 1, 0.5, 0, 0], atol=1e-12, err_msg=f"b = {b}")
    assert contact_profile([0.5], [0.2, 0.2, 0.8, 0.8])[0] == 1.0  # zero-length ramps
    with pytest.raises(SceneError, match="non-decreasing"):
        contact_profile([0.5], [0.3, 0.2, 0.5, 0.6])


def test_matrix_to_axis_angle_round_trip():
    """Axis-angle -> matrix -> axis-angle, including angles near 0 and pi."""
    rng = np.random.default_rng(0)
    for angle in [0.0, 1e-7, 0.3, 2.0, np.pi - 1e-6, np.pi - 1e-3]:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        r = axis * angle
        R = axis_angle_to_matrix(r)
        back = axis_angle_to_matrix(matrix_to_axis_angle(R))
        err = np.abs(back - R).max()
        assert err < 1e-9, f"angle {angle}: matrix error {err}"


def test_capsule_distance_closed_form():
    """Distance to a cylinder-like capsule of radius 1 cm along X: |y| - r in the middle, sphere at the ends."""
    a, b, r = np.array([[0.0, 0, 0]]), np.array([[0.1, 0, 0]]), np.array([[0.01, 0.01]])
    d = capsule_distance(np.array([[0.05, 0.03, 0], [0.05, 0.005, 0], [-0.02, 0, 0]]), a, b, r)
    np.testing.assert_allclose(d, [0.02, -0.005, 0.01], atol=1e-12)


def test_reference_head_matches_head_model(assets, references):
    """Reference head = HeadModel(shape, expression, jaw, rotation_t, translation_t); world = R canonical + t."""
    head, _ = assets
    ref = references["poke_cheek_open"]
    p = ref.params
    f = FRAMES // 2
    V = head.model(p.head_shape, None, p.jaw, ref.head_rotation[f], ref.head_translation[f])
    err = np.abs(V - ref.head_vertices[f]).max()
    assert err < 1e-6, f"frame {f}: reference differs from HeadModel by {err} m"
    world = ref.head_canonical.astype(np.float64) @ ref.head_to_world_R[f].T + ref.head_to_world_t[f]
    err = np.abs(world - ref.head_vertices[f]).max()
    assert err < 2e-6, f"rigid head transform error {err} m"
    assert ref.head_vertices.shape == (FRAMES, head.vertex_count, 3) and ref.head_vertices.dtype == np.float32
    moved = np.abs(ref.head_vertices[-1] - ref.head_vertices[0]).max()
    assert moved > 1e-4, f"the head does not move ({moved} m)"


def test_reference_expressions_change_the_face(assets):
    """Open mouth and smiling move the lips relative to neutral (same identity)."""
    head, hand = assets
    lips = head.regions["lips"]
    base = build_reference(sample_episode(4, 0, expression="neutral"), head, hand, frames=1, fps=FPS).head_canonical
    for expression in ("open_mouth", "smiling"):
        p = sample_episode(4, 0, expression=expression)
        V = build_reference(p, head, hand, frames=1, fps=FPS).head_canonical
        moved = np.linalg.norm(V[lips] - base[lips], axis=1).max()
        assert moved > 2e-3, f"{expression} (strength {p.expression_strength:.2f}) moves the lips only {moved * 1e3:.2f} mm"


@pytest.mark.parametrize("action", ACTIONS)
def test_reference_interpenetrates_only_while_pressing(assets, references, action):
    """The hand starts outside the skin, presses in during the hold (the reference interpenetrates), leaves."""
    head, hand = assets
    ref = references[action]
    p = ref.params
    # hand parameters reproduce the stored hand
    f = FRAMES // 2
    V = hand.forward(ref.hand_pose[f], ref.hand_shape, ref.hand_rotation[f], ref.hand_translation[f]).vertices
    err = np.abs(V - ref.hand_vertices[f]).max()
    assert err < 1e-5, f"{action}: stored hand parameters give vertices {err} m away"
    pen = np.array([-capsule_distance(ref.head_vertices[k], ref.capsule_a[k], ref.capsule_b[k], ref.capsule_radius[k]).min()
                    for k in range(FRAMES)])
    b = contact_profile(np.linspace(0, 1, FRAMES), p.timing)
    assert pen[0] < 0 and pen[-1] < 0, f"{action}: hand inside the skin at the ends: {np.round(pen * 1e3, 1)} mm"
    hold = b > 0.999
    assert hold.any(), f"{action}: no hold frame with timing {p.timing}"
    deepest = pen[hold].max()
    assert 0.6 * p.depth < deepest < 1.6 * p.depth + 1e-3, (
        f"{action}: deepest reference penetration {deepest * 1e3:.2f} mm for depth {p.depth * 1e3:.2f} mm")
    # the contact is where the action says
    region = {"pinch_chin": ("chin", "jaw"), "touch_nose_front": ("nose",), "touch_nose_side": ("nose",)}.get(
        action, ("left_cheek",) if p.side > 0 else ("right_cheek",))
    k = int(np.argmax(pen))
    d = capsule_distance(ref.head_vertices[k], ref.capsule_a[k], ref.capsule_b[k], ref.capsule_radius[k])
    inside = d < 0
    in_region = np.zeros(head.vertex_count, bool)
    for r in region:
        in_region |= head.regions[r]
    share = (inside & in_region).sum() / max(inside.sum(), 1)
    assert share > 0.5, f"{action}: only {share:.0%} of the {inside.sum()} penetrated vertices lie in {region}"


def test_hand_follows_the_head(assets):
    """With and without head motion, the hand sits at the same place relative to the head."""
    head, hand = assets
    p = sample_episode(5, 1)
    still = EpisodeParams.from_dict({**p.to_dict(), "head_rotation_amplitude": [0.0] * 3, "head_translation_amplitude": [0.0] * 3,
                                     "head_rotation0": [0.0] * 3, "head_translation0": [0.0] * 3})
    a = build_reference(p, head, hand, frames=6, fps=FPS)
    b = build_reference(still, head, hand, frames=6, fps=FPS)
    for f in range(6):
        canon = (a.hand_vertices[f].astype(np.float64) - a.head_to_world_t[f]) @ a.head_to_world_R[f]
        err = np.abs(canon - b.hand_vertices[f]).max()
        assert err < 2e-6, f"frame {f}: hand relative to the head differs by {err} m"


def test_rub_slides_along_the_skin(references):
    """rub_cheek moves the hand tangentially during the hold by about the sampled amplitude."""
    ref = references["rub_cheek"]
    p = ref.params
    b = contact_profile(np.linspace(0, 1, FRAMES), p.timing)
    tips = (ref.hand_joints[:, 8].astype(np.float64) - ref.head_to_world_t) @ np.eye(3)
    tips = np.einsum("tji,tj->ti", ref.head_to_world_R, ref.hand_joints[:, 8] - ref.head_to_world_t)
    hold = tips[b > 0.999]
    spread = np.linalg.norm(hold.max(axis=0) - hold.min(axis=0))
    assert spread > 0.5 * p.rub_amplitude, f"rub moves {spread * 1e3:.2f} mm in the hold, amplitude {p.rub_amplitude * 1e3:.1f} mm"


def test_pinch_closes_thumb_and_index(references):
    """pinch_chin: the thumb-index tip gap shrinks while pressing."""
    ref = references["pinch_chin"]
    gap = np.linalg.norm(ref.hand_joints[:, 8] - ref.hand_joints[:, 4], axis=1)
    assert gap[FRAMES // 2] < gap[0] - 0.01, f"tip gap {np.round(gap * 1e3, 1)} mm does not close"


def test_errors(assets):
    """Documented errors: unknown action / expression / side, bad frames or fps, wrong hand side, bad seeds."""
    head, hand = assets
    with pytest.raises(SceneError, match="unknown action"):
        sample_episode(0, 0, action="slap")
    with pytest.raises(SceneError, match="unknown expression"):
        sample_episode(0, 0, expression="angry")
    with pytest.raises(SceneError, match="hand_side"):
        sample_episode(0, 0, hand_side="middle")
    with pytest.raises(SceneError, match=">= 0"):
        episode_seed(-1, 0)
    p = sample_episode(0, 0)
    with pytest.raises(SceneError, match="frames"):
        build_reference(p, head, hand, frames=0, fps=FPS)
    with pytest.raises(SceneError, match="fps"):
        build_reference(p, head, hand, frames=3, fps=0.0)
    left = sample_episode(0, 0, hand_side="left")
    with pytest.raises(SceneError, match="left hand"):
        build_reference(left, head, hand, frames=3, fps=FPS)
    with pytest.raises(SceneError, match="missing"):
        EpisodeParams.from_dict({"seed": 0})


def test_left_hand_reference(assets):
    """A left-hand episode uses the mirrored pose and still presses into the target."""
    from decafsim.assets import default_hand

    head, _ = assets
    left = default_hand("left")
    p = sample_episode(2, 1, hand_side="left")
    ref = build_reference(p, head, left, frames=FRAMES, fps=FPS)
    pen = max(-capsule_distance(ref.head_vertices[k], ref.capsule_a[k], ref.capsule_b[k], ref.capsule_radius[k]).min()
              for k in range(FRAMES))
    assert 0.6 * p.depth < pen < 1.6 * p.depth + 1e-3, f"left hand penetration {pen * 1e3:.2f} mm for depth {p.depth * 1e3:.2f} mm"


def _forward64_per_frame(m, pose, shape, rotation, translation):
    """Oracle: HandModel.forward64 as it was before the batched rewrite (one einsum per frame)."""
    from decafsim.assets.hand import KEYPOINT_SOURCE

    pose, beta, rot, trans = m.check_parameters(pose, shape, rotation, translation)
    J = m.joints_rest + np.einsum("jck,k->jc", m.joint_shapedirs, beta)
    T = m.v_template + np.einsum("vck,k->vc", m.shapedirs, beta)
    R_local = axis_angle_to_matrix(np.concatenate([rot[None], pose.reshape(15, 3)]))
    if m.posedirs is not None:
        T = T + np.einsum("vce,e->vc", m.posedirs, (R_local[1:] - np.eye(3)).reshape(-1))
    R, t = np.zeros((16, 3, 3)), np.zeros((16, 3))
    for j in range(16):
        p = m.parents[j]
        R[j], t[j] = (R_local[j], J[j]) if p < 0 else (R[p] @ R_local[j], t[p] + R[p] @ (J[j] - J[p]))
    V = np.einsum("vj,jab,vb->va", m.weights, R, T) + m.weights @ (t - np.einsum("jab,jb->ja", R, J)) + trans
    kp = np.array([t[s] + trans if s >= 0 else V[m.tip_vertex_ids[-1 - s]] for s in KEYPOINT_SOURCE])
    r = m.capsule_radius + np.einsum("cek,k->ce", m.capsule_radius_shapedirs, beta)
    a, b = kp[m.capsule_joint_pairs[:, 0]], kp[m.capsule_joint_pairs[:, 1]].copy()
    tip = (m.capsule_joint_pairs[:, 1] > 0) & (m.capsule_joint_pairs[:, 1] % 4 == 0)
    b[tip] -= (b[tip] - a[tip]) / np.linalg.norm(b[tip] - a[tip], axis=1, keepdims=True) * r[tip, 1:]
    return V, kp, a, b, r


def test_batched_hand_forward_is_bitwise_the_per_frame_einsum(assets):
    """forward64_batch over T frames and forward64 equal the per-frame einsum oracle bit for bit (both
    hands, and a MANO-like model with dense weights and pose correctives)."""
    from dataclasses import replace

    from decafsim.assets import default_hand
    from decafsim.errors import ShapeError

    rng = np.random.default_rng(7)
    right = assets[1]
    dense = replace(right, weights=rng.dirichlet(np.ones(16), size=right.vertex_count).astype(np.float32),
                    posedirs=rng.normal(0.0, 1e-3, (right.vertex_count, 3, 135)).astype(np.float32), source="synthetic")
    names = ("vertices", "joints", "capsule_a", "capsule_b", "capsule_radius")
    for m in (right, default_hand("left"), dense):
        T = 6
        P, rot, tr = rng.normal(0.0, 0.5, (T, 45)), rng.normal(0.0, 1.0, (T, 3)), rng.normal(0.0, 0.1, (T, 3))
        P[0], rot[0] = 0.0, 0.0  # the rest pose, identity rotation
        beta = rng.normal(0.0, 1.0, 7)
        batch = m.forward64_batch(P, beta, rot, tr)
        for f in range(T):
            want = _forward64_per_frame(m, P[f], beta, rot[f], tr[f])
            single = m.forward64(P[f], beta, rot[f], tr[f])
            for name, w, b, s in zip(names, want, batch, single):
                assert b[f].tobytes() == w.tobytes() and s.tobytes() == w.tobytes(), (
                    f"{m.source}/{m.side} frame {f} {name}: max |batch - oracle| {np.abs(b[f] - w).max():.3g}, "
                    f"|single - oracle| {np.abs(s - w).max():.3g}")
    for f in range(3):  # build_reference takes the wrist from the zero pose: it does not depend on the pose
        wrist = right.forward64(rng.normal(0.0, 0.5, 45), beta, rng.normal(size=3))[1][0]
        assert wrist.tobytes() == right.forward64(None, beta)[1][0].tobytes(), f"wrist {wrist} moved with the pose"
    P = np.zeros((3, 45))
    P[2, 4] = np.nan
    with pytest.raises(ShapeError, match="frame 2"):
        right.forward64_batch(P)
    with pytest.raises(ShapeError, match=r"\[3, 3\]"):
        right.forward64_batch(np.zeros((3, 45)), rotations=np.zeros((2, 3)))


def test_posed_heads_are_bitwise_the_per_frame_head_model(assets):
    """build_reference poses the head for all frames at once; each frame equals HeadModel(...) called alone."""
    model = assets[0].model
    rng = np.random.default_rng(8)
    shape, expr = rng.normal(0.0, 0.6, model.shape_count), rng.uniform(0.0, 1.0, model.expression_count)
    jaw = np.array([0.12, 0.0, 0.0])
    rot, trans = rng.normal(0.0, 0.2, (5, 3)), rng.normal(0.0, 0.01, (5, 3))
    got = model.pose_frames(shape, expr, jaw, rot, trans)
    for f in range(5):
        want = model(shape, expr, jaw, rot[f], trans[f])
        assert got[f].dtype == want.dtype and got[f].tobytes() == want.tobytes(), \
            f"frame {f}: max |batched - HeadModel| {np.abs(got[f] - want).max():.3g} m"
    only_rot = model.pose_frames(shape, None, None, rot)
    for f in range(5):
        want = model(shape, None, None, rot[f])
        assert only_rot[f].tobytes() == want.tobytes(), f"frame {f} (rotations only): {np.abs(only_rot[f] - want).max():.3g} m"
    with pytest.raises(ShapeError, match="pose_frames"):
        model.pose_frames(shape)


def test_pruned_depth_calibration_equals_the_full_bisection(assets):
    """_calibrate_depth skips vertices that cannot be the deepest (Lipschitz bound); the offset is bitwise that
    of the bisection over all vertices, and capsule_distance of a subset is the subset of capsule_distance."""
    from decafsim.data.reference import _calibrate_depth, _frame, _place, _rest_rig
    from decafsim.geometry.topology import vertex_normals

    head, hand = assets
    Vc = head.V.astype(np.float64)
    N = vertex_normals(Vc, head.F)

    def full(pose, shape, R_hand, c, wrist, vid, approach, depth):  # oracle: the bisection before pruning
        _, _, A, B, Rad = hand.forward64(pose, shape, *_place(R_hand, c, wrist, Vc[vid]))
        P = Vc[np.linalg.norm(Vc - Vc[vid], axis=1) < 0.12]
        pen = lambda s: -capsule_distance(P - s * approach, A, B, Rad).min()  # noqa: E731
        lo, hi = -0.05, depth
        if pen(hi) <= depth:
            return hi
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            lo, hi = (lo, mid) if pen(mid) > depth else (mid, hi)
        return 0.5 * (lo + hi)

    rng = np.random.default_rng(9)
    checked = 0
    for action in ("push_cheek_palm", "poke_cheek_pointing", "punch_cheek", "rub_cheek"):
        shape = rng.normal(0.0, 0.7, 10)
        pose, c, a_loc, up_loc = _rest_rig(hand, action, shape, "right")
        vid = int(head.named_points["left_cheek"])
        approach = -N[vid] / np.linalg.norm(N[vid])
        R_hand = _frame(approach, [0.0, 1.0, 0.0]) @ _frame(a_loc, up_loc).T
        wrist = hand.forward64(pose, shape)[1][0]
        for depth in (0.002, 0.008, 0.016):
            want = full(pose, shape, R_hand, c, wrist, vid, approach, depth)
            got = _calibrate_depth(hand, pose, shape, R_hand, c, wrist, Vc, vid, approach, depth)
            assert got == want, f"{action} depth {depth}: pruned offset {got!r} vs full bisection {want!r}"
            checked += want != depth
    assert checked >= 4, f"only {checked} cases ran the bisection (the others returned the depth unchanged)"
    _, _, A, B, Rad = hand.forward64(pose, shape)
    P = rng.normal(0.0, 0.05, (300, 3))
    sub = rng.choice(300, 40, replace=False)
    assert capsule_distance(P[sub], A, B, Rad).tobytes() == capsule_distance(P, A, B, Rad)[sub].tobytes()
