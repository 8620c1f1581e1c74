"""The solvers' front door: :class:`decafsim.solvers.Schedule`, its names, the AUTO choice and its errors (CPU).

The decision tables of ``choose_xpbd`` / ``choose_volumetric`` are checked on every combination of device, scene
count, differentiability and whether the persistent kernel fits, against the table docs/solver.md documents
(written out here, independently of the code); the solvers' constructors against the same rules; every schedule
that runs on the CPU against a finite step with each feature.
"""

import itertools
from types import SimpleNamespace

import numpy as np
import pytest

from decafsim.errors import SolverError
from decafsim.sim.scene import SceneBuilder
from decafsim.solvers import Schedule, SolverBase, SolverVolumetric, SolverXPBD
from decafsim.solvers.schedule import (BLOCK_MIN_SCENES, VOLUMETRIC_BLOCK_MIN_SCENES, choose_volumetric, choose_xpbd,
                                       parse_schedule)
from shapes import box, grid, tet_block

FPS = 50.0
CPU_SCHEDULES = (Schedule.SEQUENTIAL, Schedule.COLOURED, Schedule.BLOCK, Schedule.JACOBI)
"""The schedules the CPU runs (PERSISTENT is a CUDA kernel)."""


# ------------------------------------------------------------------ names
def test_parse_schedule_takes_the_enum_and_its_names_in_any_case():
    """Every Schedule parses from itself, its name, its name in upper case and with surrounding spaces."""
    for s in Schedule:
        assert parse_schedule(s) is s
        for text in (s.value, s.value.upper(), s.value.capitalize(), f"  {s.value}\t"):
            assert parse_schedule(text) is s, text
    assert [s.value for s in Schedule] == ["auto", "sequential", "coloured", "block", "jacobi", "persistent"]


@pytest.mark.parametrize("bad", ["newton", "", "gauss_seidel", "colored", "persistent8", None, 3, 1.5, ["block"]])
def test_parse_schedule_refuses_anything_else_listing_the_names(bad):
    """An unknown name (the removed method names included) or a non-string raises SolverError naming every
    schedule and repeating the value given."""
    with pytest.raises(SolverError) as err:
        parse_schedule(bad)
    msg = str(err.value)
    for s in Schedule:
        assert s.value in msg, msg
    assert repr(bad) in msg, msg


def test_schedule_method_is_the_iteration_and_auto_has_none():
    """SEQUENTIAL, COLOURED and BLOCK are Gauss-Seidel, JACOBI and PERSISTENT Jacobi; AUTO has no method until a
    solver resolves it."""
    assert {s: s.method for s in Schedule if s is not Schedule.AUTO} == {
        Schedule.SEQUENTIAL: "gauss_seidel", Schedule.COLOURED: "gauss_seidel", Schedule.BLOCK: "gauss_seidel",
        Schedule.JACOBI: "jacobi", Schedule.PERSISTENT: "jacobi"}
    with pytest.raises(SolverError, match="AUTO"):
        _ = Schedule.AUTO.method


# ------------------------------------------------------------------ decision tables
def _xpbd_table(requested, cuda, scenes, grad, fits):
    """docs/solver.md's table for the surface solver: the schedule, or "error"."""
    S = Schedule
    if grad:
        return {S.AUTO: S.COLOURED, S.COLOURED: S.COLOURED, S.JACOBI: S.JACOBI}.get(requested, "error")
    if not cuda:
        return "error" if requested is S.PERSISTENT else (S.SEQUENTIAL if requested is S.AUTO else requested)
    if requested is S.SEQUENTIAL:
        return "error"
    if requested is S.PERSISTENT:
        return S.PERSISTENT if fits else "error"
    if requested is not S.AUTO:
        return requested
    if scenes >= 64:
        return S.BLOCK
    return S.PERSISTENT if fits else S.COLOURED


XPBD_CASES = list(itertools.product(Schedule, (False, True), (1, 63, 64), (False, True), (False, True)))


@pytest.mark.parametrize("requested, cuda, scenes, grad, fits", XPBD_CASES,
                         ids=[f"{r.value}-{'cuda' if c else 'cpu'}-x{n}-{'grad' if g else 'fwd'}-{'fits' if f else 'nofit'}"
                              for r, c, n, g, f in XPBD_CASES])
def test_choose_xpbd_follows_the_documented_table(requested, cuda, scenes, grad, fits):
    """choose_xpbd on every combination of requested schedule, device, scene count (1, 63, 64), requires_grad and
    whether the persistent kernel fits: the documented schedule with a non-empty reason, or a SolverError that says
    why; the (costly) fit is computed only where PERSISTENT is considered."""
    calls = []

    def fit():
        calls.append(1)
        return fits, "WHY-FIT" if fits else "WHY-NOT"

    want = _xpbd_table(requested, cuda, scenes, grad, fits)
    kw = dict(device_is_cuda=cuda, scene_count=scenes, requires_grad=grad, persistent_fit=fit)
    if want == "error":
        with pytest.raises(SolverError) as err:
            choose_xpbd(requested, **kw)
        msg = str(err.value)
        assert requested.value in msg, msg
        if grad:
            assert "requires_grad" in msg and "coloured" in msg and "jacobi" in msg, msg
        elif requested is Schedule.PERSISTENT and not cuda:
            assert "CUDA" in msg and "'jacobi'" in msg, msg
        elif requested is Schedule.SEQUENTIAL:
            assert "CPU" in msg and "'block'" in msg, msg
        else:
            assert "WHY-NOT" in msg, msg
    else:
        got, reason = choose_xpbd(requested, **kw)
        assert got is want, (got, want)
        assert isinstance(reason, str) and reason.strip(), reason
        if requested is Schedule.AUTO and cuda and not grad and scenes < BLOCK_MIN_SCENES:
            assert ("WHY-FIT" if fits else "WHY-NOT") in reason, reason
    considered = cuda and not grad and (requested is Schedule.PERSISTENT
                                        or (requested is Schedule.AUTO and scenes < BLOCK_MIN_SCENES))
    assert len(calls) == int(considered), f"persistent_fit called {len(calls)} times"


@pytest.mark.parametrize("requested, cuda, scenes, grad, fits", XPBD_CASES,
                         ids=[f"{r.value}-{'cuda' if c else 'cpu'}-x{n}-{'grad' if g else 'fwd'}-{'fits' if f else 'nofit'}"
                              for r, c, n, g, f in XPBD_CASES])
def test_choose_xpbd_with_warm_start_follows_the_same_table(requested, cuda, scenes, grad, fits):
    """With warm-started multipliers every schedule runs (PERSISTENT where its fit, which then also asks for the
    dataflow form, admits it): the same choice or the same refusal as without, the reason saying "warm start"."""
    def fit():
        return fits, "WHY-FIT" if fits else "WHY-NOT"

    want = _xpbd_table(requested, cuda, scenes, grad, fits)
    kw = dict(device_is_cuda=cuda, scene_count=scenes, requires_grad=grad, persistent_fit=fit)
    if want == "error":
        for warm in (False, True):
            with pytest.raises(SolverError):
                choose_xpbd(requested, **kw, warm_start=warm)
    else:
        got, reason = choose_xpbd(requested, **kw, warm_start=True)
        assert got is want and reason.endswith(", warm start"), (got, want, reason)
        assert reason == choose_xpbd(requested, **kw)[1] + ", warm start", reason


def test_block_starts_at_64_scenes():
    """BLOCK_MIN_SCENES is the 64 the table's 63 / 64 scene counts straddle."""
    assert BLOCK_MIN_SCENES == 64


def _volumetric_table(requested, cuda, grad, fits=True, scenes=1):
    S = Schedule
    if grad:
        return {S.AUTO: S.COLOURED, S.COLOURED: S.COLOURED, S.JACOBI: S.JACOBI}.get(requested, "error")
    if requested is S.SEQUENTIAL and cuda:
        return "error"
    if requested is S.AUTO:
        if not cuda:
            return S.SEQUENTIAL
        return S.PERSISTENT if fits or scenes < VOLUMETRIC_BLOCK_MIN_SCENES else S.BLOCK
    return requested


VOLUMETRIC_CASES = [(r, c, g, f, n) for r, c, g, f in itertools.product(Schedule, (False, True), (False, True),
                                                                          (False, True))
                    for n in ((1, VOLUMETRIC_BLOCK_MIN_SCENES - 1, VOLUMETRIC_BLOCK_MIN_SCENES)
                              if r is Schedule.AUTO and c and not g else (1,))]


@pytest.mark.parametrize("requested, cuda, grad, fits, scenes", VOLUMETRIC_CASES,
                         ids=[f"{r.value}-{'cuda' if c else 'cpu'}-{'grad' if g else 'fwd'}-{'fits' if f else 'loops'}-{n}"
                              for r, c, g, f, n in VOLUMETRIC_CASES])
def test_choose_volumetric_follows_the_documented_table(requested, cuda, grad, fits, scenes):
    """choose_volumetric on every requested schedule, device, requires_grad and persistent fit: for AUTO SEQUENTIAL on
    the CPU, on CUDA PERSISTENT where its grid holds one item per thread or there are fewer than
    VOLUMETRIC_BLOCK_MIN_SCENES heads (it loops), BLOCK from that many heads on, COLOURED differentiable; SEQUENTIAL
    refused on CUDA and for a differentiable model, PERSISTENT and BLOCK for a differentiable one (on the CPU they
    run their one-thread references). The fit is asked only
    for AUTO on CUDA, and its reason reaches the choice's."""
    calls = []

    def persistent_fit():
        calls.append(1)
        return fits, "WHY-FIT" if fits else "WHY-NOT"

    kw = dict(device_is_cuda=cuda, requires_grad=grad, persistent_fit=persistent_fit, scene_count=scenes)
    want = _volumetric_table(requested, cuda, grad, fits, scenes)
    if want == "error":
        with pytest.raises(SolverError) as err:
            choose_volumetric(requested, **kw)
        msg = str(err.value)
        assert requested.value in msg, msg
        if grad:
            assert "requires_grad" in msg, msg
        else:
            assert "CPU" in msg, msg
    else:
        got, reason = choose_volumetric(requested, **kw)
        assert got is want and isinstance(reason, str) and reason.strip(), (got, want, reason)
        if requested is Schedule.AUTO and cuda and not grad:
            assert ("WHY-FIT" if fits else "WHY-NOT") in reason, reason
    assert len(calls) == int(requested is Schedule.AUTO and cuda and not grad), f"persistent_fit called {len(calls)} times"


# ------------------------------------------------------------------ the persistent kernel's fit (CPU)
def test_auto_falls_back_to_coloured_where_the_persistent_layout_does_not_fit():
    """A 72 x 72 sheet (5,184 vertices, as many as the default head): persistent_layout gives one block per SM in at
    most 132 blocks on an H100's 132 SMs, and None on 4 SMs; through the solver's fit check AUTO then picks
    PERSISTENT for one CUDA scene on 132 SMs and COLOURED on 4, saying why (the host arithmetic, no GPU)."""
    from decafsim.solvers.xpbd.launch import PERSISTENT_LANES, persistent_layout, vertex_incidences

    V, F = grid(72, 72, 0.005)
    b = SceneBuilder()
    b.add_head(V, F, stiffness=0.4)
    m = b.finalize("cpu")
    start, code = vertex_incidences(m.elem_idx_host, m.vertex_count)
    args = (m.elem_idx_host, start, code, m.rest_q.numpy(), m.scene_vertex_start.numpy())
    lay = persistent_layout(*args, sm_count=132)
    assert lay is not None and lay.blocks <= 132, lay and lay.blocks
    assert lay.threads % 32 == 0 and lay.threads % PERSISTENT_LANES == 0 and lay.threads <= 1024, lay.threads
    assert sorted(lay.vertex.tolist()) == list(range(m.vertex_count)), "every vertex in one block"
    assert persistent_layout(*args, sm_count=4) is None, "5,184 vertices do not fit 4 blocks"

    def fit_on(sm_count, warm_start=False, record_residual=False, capsules=2):
        model = SimpleNamespace(elem_idx_host=m.elem_idx_host, vertex_count=m.vertex_count, rest_q=m.rest_q,
                                scene_vertex_start=m.scene_vertex_start, scene_count=m.scene_count,
                                capsule_count=capsules, hand_count=1, device=SimpleNamespace(sm_count=sm_count))
        fake = SimpleNamespace(model=model, _layout=None, warm_start=warm_start, record_residual=record_residual)
        fake._shared_contact = lambda: SolverXPBD._shared_contact(fake)
        fake._dataflow_fits = lambda: SolverXPBD._dataflow_fits(fake)
        return fake, lambda: SolverXPBD._persistent_fit(fake)

    fake, fit = fit_on(132)
    got, reason = choose_xpbd(Schedule.AUTO, device_is_cuda=True, scene_count=1, requires_grad=False, persistent_fit=fit)
    assert got is Schedule.PERSISTENT and "132 SMs" in reason, (got, reason)
    assert fake._layout is not None and fake._layout.blocks == lay.blocks, "the layout is kept for the setup"
    fake, fit = fit_on(4)
    got, reason = choose_xpbd(Schedule.AUTO, device_is_cuda=True, scene_count=1, requires_grad=False, persistent_fit=fit)
    assert got is Schedule.COLOURED and "4 SMs" in reason and "5184 vertices" in reason, (got, reason)
    with pytest.raises(SolverError, match="does not fit"):
        choose_xpbd(Schedule.PERSISTENT, device_is_cuda=True, scene_count=1, requires_grad=False, persistent_fit=fit)
    # warm-started: PERSISTENT in its dataflow form only (no recorded residual, the contact tables in shared memory)
    for record, capsules, want in ((False, 2, Schedule.PERSISTENT), (True, 2, Schedule.COLOURED),
                                   (False, 65, Schedule.COLOURED)):
        fake, fit = fit_on(132, warm_start=True, record_residual=record, capsules=capsules)
        got, reason = choose_xpbd(Schedule.AUTO, device_is_cuda=True, scene_count=1, requires_grad=False,
                                  persistent_fit=fit, warm_start=True)
        assert got is want and ("dataflow form" in reason) == (want is Schedule.COLOURED), (record, capsules, reason)


# ------------------------------------------------------------------ the solvers' constructors
def _surface(*, requires_grad=False, hand=False, mesh=False, track=False, scenes=1):
    V, F = grid(6, 6, 0.004)
    pin = np.arange(len(V)) < 6
    b = SceneBuilder(gravity=(0.0, -9.81, 0.0))
    b.add_head(V + [0.0, 0.002, 0.0], F, stiffness=0.6, pinned=pin, track_weight=0.05 if track else None)
    if hand:
        b.add_hand(2)
    if mesh:
        bx, bf = box((-0.002, -0.02, -0.002), (0.022, 0.0, 0.022))
        b.add_mesh_collider(bx, bf, thickness=2e-4)
    if scenes > 1:
        b.replicate(scenes)
    return b.finalize("cpu", requires_grad=requires_grad)


def _volumetric(requires_grad=False):
    from decafsim.sim.volumetric import VolumetricBuilder, VolumetricHead

    P, T, base, top = tet_block(2, 2, 1, 0.01, 0.01, 0.005)
    head = VolumetricHead.from_tets(P, T, kinematic=base, skin_V=P[top], skin_F=np.zeros((0, 3), np.int64))
    b = VolumetricBuilder(gravity=(0.0, 0.0, -9.81))
    b.add_head(head)
    return b.finalize("cpu", requires_grad=requires_grad)


def test_solver_xpbd_schedule_on_cpu():
    """SolverXPBD(model) runs SEQUENTIAL on the CPU and COLOURED for a differentiable model, each with a reason;
    an explicit schedule (enum or name) runs as given, with the iteration it implies; PERSISTENT on the CPU and the
    one-launch paths of a differentiable model are refused."""
    m = _surface()
    s = SolverXPBD(m)
    assert s.schedule is Schedule.SEQUENTIAL and s.method == "gauss_seidel" and s.schedule_reason.strip(), s.schedule_reason
    assert isinstance(s, SolverBase)
    for name in CPU_SCHEDULES:
        for given in (name, name.value, name.value.upper()):
            s = SolverXPBD(m, schedule=given, substeps=2, iterations=2)
            assert s.schedule is name and s.method == name.method and s.schedule_reason, (given, s.schedule)
    assert SolverXPBD(m, schedule="block").block_dim == 1, "the block kernel on CPU: one thread per block"
    with pytest.raises(SolverError, match="'jacobi'"):
        SolverXPBD(m, schedule="persistent")
    with pytest.raises(SolverError, match="schedule must be one of"):
        SolverXPBD(m, schedule="gauss_seidel")
    g = _surface(requires_grad=True)
    s = SolverXPBD(g, substeps=2, iterations=2)
    assert s.schedule is Schedule.COLOURED and s.method == "gauss_seidel" and s.schedule_reason, s.schedule_reason
    assert SolverXPBD(g, schedule="jacobi", substeps=2, iterations=2).schedule is Schedule.JACOBI
    for name in ("sequential", "block", "persistent"):
        with pytest.raises(SolverError, match="requires_grad"):
            SolverXPBD(g, schedule=name)


def test_solver_volumetric_schedule_on_cpu():
    """SolverVolumetric(model) runs SEQUENTIAL on the CPU, COLOURED for a differentiable model; COLOURED and JACOBI
    on request, and PERSISTENT and BLOCK (their one-thread references, Jacobi); a differentiable model refuses
    SEQUENTIAL, PERSISTENT and BLOCK."""
    m = _volumetric()
    s = SolverVolumetric(m, substeps=2, iterations=2)
    assert s.schedule is Schedule.SEQUENTIAL and s.method == "gauss_seidel" and s.schedule_reason, s.schedule_reason
    assert isinstance(s, SolverBase)
    for name in (Schedule.SEQUENTIAL, Schedule.COLOURED, Schedule.JACOBI, Schedule.PERSISTENT):
        s = SolverVolumetric(m, schedule=name.value, substeps=2, iterations=2)
        assert s.schedule is name and s.method == name.method, (name, s.schedule)
    s = SolverVolumetric(m, schedule="block", substeps=2, iterations=2)
    assert s.schedule is Schedule.BLOCK and s.method == "jacobi" and s._persistent_grid == (m.scene_count, 1), s.method
    g = _volumetric(requires_grad=True)
    assert SolverVolumetric(g, substeps=2, iterations=2).schedule is Schedule.COLOURED
    assert SolverVolumetric(g, schedule="jacobi", substeps=2, iterations=2).schedule is Schedule.JACOBI
    for name in ("sequential", "persistent", "block"):
        with pytest.raises(SolverError, match="requires_grad"):
            SolverVolumetric(g, schedule=name)


def test_each_solver_refuses_the_other_model_naming_the_right_solver():
    """SolverXPBD given a volumetric model names SolverVolumetric, SolverVolumetric given a surface Model names
    SolverXPBD, and anything else is refused with its type."""
    with pytest.raises(SolverError, match=r"SolverXPBD takes a Model, got ModelVolumetric.*SolverVolumetric"):
        SolverXPBD(_volumetric())
    with pytest.raises(SolverError, match=r"SolverVolumetric takes a ModelVolumetric, got Model.*SolverXPBD"):
        SolverVolumetric(_surface())
    for solver in (SolverXPBD, SolverVolumetric):
        with pytest.raises(SolverError, match="got str"):
            solver("model")


@pytest.mark.parametrize("kw", [dict(method="jacobi"), dict(cpu_sequential=False), dict(block_dim=1),
                                dict(persistent=True), dict(persistent_lanes=4), dict(block_registers=64),
                                dict(block_shared=True), dict(jacobi_averaging=False)],
                         ids=lambda kw: next(iter(kw)))
def test_removed_path_keywords_are_gone(kw):
    """The old path keywords are not accepted any more (schedule= replaces them): a TypeError naming the keyword."""
    m = _surface()
    with pytest.raises(TypeError, match=next(iter(kw))):
        SolverXPBD(m, **kw)
    if next(iter(kw)) in ("method", "cpu_sequential"):
        with pytest.raises(TypeError, match=next(iter(kw))):
            SolverVolumetric(_volumetric(), **kw)


# ------------------------------------------------------------------ every CPU schedule steps every feature
FEATURES = {
    "plain": {},
    "hand": dict(hand=True),
    "mesh": dict(mesh=True),
    "tracking": dict(track=True),
    "residual": dict(record_residual=True),
    "damping": dict(damping=5.0),
    "all": dict(hand=True, mesh=True, track=True, record_residual=True, damping=5.0, scenes=2),
}


def _finger(depth):
    tip = np.array([0.01, 0.002 - depth, 0.01])
    a = np.array([tip + [0, 0.005, 0], tip + [0.003, 0.015, 0.003]])
    b = np.array([tip + [0.003, 0.015, 0.003], tip + [0.008, 0.03, 0.01]])
    return a, b, np.array([[0.004, 0.0045], [0.0045, 0.005]])


def _run_features(schedule, features, *, requires_grad=False, frames=2):
    """(model, solver, final state, contacts summed over the frames) of a short run with ``features``."""
    f = dict(features)
    solver_kw = {k: f.pop(k) for k in ("record_residual", "damping") if k in f}
    m = _surface(requires_grad=requires_grad, **f)
    solver = SolverXPBD(m, schedule=schedule, substeps=3, iterations=3, tape_frames=frames if requires_grad else 1,
                        **solver_kw)
    # a taped rollout keeps every frame's state; the fast path double-buffers
    states = [m.state() for _ in range(frames + 1)] if requires_grad else [m.state(), m.state()]
    if m.mesh is not None:
        states[0].qd.assign(np.tile(np.float32([0.02, -0.1, 0.0]), (m.vertex_count, 1)))  # thrown onto the box
    c = m.control()
    if m.hand_count:
        c.set_hand(*_finger(0.0), teleport=True)
    touched = 0.0
    for k in range(frames):
        if m.hand_count:
            c.set_hand(*_finger(0.005 * (k + 1)))  # into the sagging sheet
        a, b = (states[k], states[k + 1]) if requires_grad else (states[k % 2], states[(k + 1) % 2])
        solver.step(a, b, c, 1.0 / FPS)
        touched += float(b.contact.numpy().sum())
    return m, solver, b, touched


@pytest.mark.parametrize("feature", list(FEATURES))
@pytest.mark.parametrize("schedule", [s.value for s in CPU_SCHEDULES])
def test_every_cpu_schedule_steps_every_feature_finitely(schedule, feature):
    """Each schedule the CPU runs with the hand, a mesh collider, tracking, the recorded residual, damping, and all of
    them on two scenes: finite positions and velocities; the hand touches, the sheet falls onto the box and stays out
    of it; the residual is recorded per substep and iteration."""
    m, solver, out, touched = _run_features(schedule, FEATURES[feature])
    q, qd = out.q.numpy(), out.qd.numpy()
    assert solver.schedule.value == schedule
    assert np.isfinite(q).all() and np.isfinite(qd).all(), f"{schedule}/{feature}: non-finite state"
    if m.hand_count or m.mesh is not None:
        assert touched > 0, f"{schedule}/{feature}: the hand or the box should touch the sheet"
    if m.mesh is not None:  # the box: x, z in [-2, 22] mm, y in [-20, 0] mm
        depth = np.min([q[:, 0] + 0.002, 0.022 - q[:, 0], q[:, 2] + 0.002, 0.022 - q[:, 2], -q[:, 1], q[:, 1] + 0.02], axis=0)
        assert depth.max() < 1e-4, f"{schedule}/{feature}: vertex {depth.argmax()} {depth.max() * 1e3:.3f} mm inside the box"
    if solver.record_residual:
        r = solver.residual
        assert r.shape == (3, 3) and np.isfinite(r).all() and (r >= 0).all(), r


@pytest.mark.parametrize("schedule", ["coloured", "jacobi"])
def test_differentiable_schedules_step_every_feature_finitely(schedule):
    """The two differentiable schedules on a requires_grad model with every feature (two taped frames): finite."""
    _, solver, out, touched = _run_features(schedule, FEATURES["all"], requires_grad=True)
    assert solver.schedule.value == schedule
    assert np.isfinite(out.q.numpy()).all() and np.isfinite(out.qd.numpy()).all()
    assert touched > 0 and np.isfinite(solver.residual).all()


def test_gauss_seidel_schedules_agree_with_every_feature():
    """SEQUENTIAL, COLOURED and BLOCK walk the same colours in the same order: with every feature on two scenes they
    end within 1e-7 m of each other (BLOCK equals SEQUENTIAL bitwise)."""
    runs = {s: _run_features(s, FEATURES["all"])[2].q.numpy() for s in ("sequential", "coloured", "block")}
    assert np.array_equal(runs["sequential"], runs["block"]), \
        f"block vs sequential: {np.abs(runs['sequential'] - runs['block']).max():.3e} m"
    diff = np.abs(runs["sequential"] - runs["coloured"]).max()
    assert diff < 1e-7, f"coloured vs sequential: {diff:.3e} m"
