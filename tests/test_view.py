"""decafsim.view without a browser: loaders, GLB, picking, cameras, port errors, the live solver, the command."""

import json
import socket
import struct

import numpy as np
import pytest

from decafsim import cli
from decafsim.errors import DatasetError
from decafsim.render import look_at
from decafsim.sim.recording import Recording
from decafsim.view.glb import mesh_glb
from decafsim.view.loaders import load_view
from decafsim.view.server import ViewerError, camera_pose, pick_vertex, start_server, stop_server

# a unit square in the z = 0 plane, two triangles facing +z
SQUARE_V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)
SQUARE_F = np.array([[0, 1, 2], [0, 2, 3]], np.int32)


def _recording(frames=3, *, fps=25.0):
    """A square whose vertex 2 moves 1 mm per frame along +z; vertex 2 is in contact from frame 1 on."""
    head = np.repeat(SQUARE_V[None], frames, axis=0).copy()
    head[:, 2, 2] = 1e-3 * np.arange(frames)
    contact = np.zeros((frames, 4), bool)
    contact[1:, 2] = True
    return Recording(fps=fps, head_faces=SQUARE_F, head_rest=SQUARE_V, head_vertices=head, head_contact=contact,
                     stiffness=np.array([0.0, 0.25, 0.5, 1.0], np.float32))


def test_run_folder_prefers_ssd_frames_and_keeps_every_field(tmp_path):
    _recording(2).save(tmp_path / "uniform_frames.npz")
    _recording(3, fps=50.0).save(tmp_path / "ssd_frames.npz")
    view = load_view(tmp_path)
    assert view.kind == "run" and view.source.endswith("ssd_frames.npz"), view.source
    assert view.frame_count == 3 and view.recording.fps == 50.0, (view.frame_count, view.recording.fps)
    mm = view.displacement_mm()
    assert np.allclose(mm[:, 2], [0.0, 1.0, 2.0], atol=1e-4), f"|displacement| of vertex 2 [mm]: {mm[:, 2]}"
    assert np.allclose(mm[:, [0, 1, 3]], 0.0), mm
    assert view.recording.head_contact[:, 2].tolist() == [False, True, True]
    assert view.has_stiffness and view.recording.stiffness.tolist() == [0.0, 0.25, 0.5, 1.0]
    one = load_view(tmp_path / "uniform_frames.npz")
    assert one.frame_count == 2, one.frame_count


def test_dataset_and_episode_folder_load_the_same_frames(small_dataset):
    root = small_dataset(episodes=3, frames=4)
    from decafsim.data.dataset import open_dataset

    ds = open_dataset(root)
    ep = ds.episode_by_id(ds.episode_ids[1])
    view = load_view(root, episode=ep.id)
    assert view.kind == "episode" and not view.has_stiffness
    assert view.frame_count == 4 and view.recording.fps == 30.0, (view.frame_count, view.recording.fps)
    assert np.array_equal(view.recording.head_vertices, ep.labels["head_vertices"])
    assert np.array_equal(view.recording.head_contact, ep.labels["head_contact"])
    assert len(view.cameras) == 4 and np.array_equal(view.cameras[3].K, ep.labels["camera_K"][3])
    assert sorted(view.images) == ["face_crop", "hand_crop", "rgb"] and view.images["rgb"].shape[0] == 4
    folder = load_view(ep.path)
    assert np.array_equal(folder.recording.head_vertices, view.recording.head_vertices)
    assert folder.recording.fps == 30.0 and len(folder.cameras) == 4


def test_bad_paths_are_one_line_errors(tmp_path):
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(DatasetError) as exc:
        load_view(tmp_path)
    assert "not a run folder" in str(exc.value) and "\n" not in str(exc.value), str(exc.value)
    with pytest.raises(DatasetError, match="no such file"):
        load_view(tmp_path / "missing")
    stage = tmp_path / "x.usda"
    stage.write_text("#usda 1.0\n")
    with pytest.raises(DatasetError, match="usd extra"):
        load_view(stage)
    seen = []
    view = load_view(stage, read_usd=lambda p: seen.append(p) or _recording(2))
    assert seen == [stage] and view.kind == "usd" and view.frame_count == 2


def test_a_usd_stage_written_by_decafsim_loads_its_frames(tmp_path):
    """The command's USD path end to end (decafsim.usd's writer and reader, no stand-in): the frames, faces and fps
    of a recording come back from its stage."""
    from decafsim.usd import read_recording, write_recording

    rec = _recording(3)
    write_recording(rec, tmp_path / "rec.usda")
    view = load_view(tmp_path / "rec.usda", read_usd=read_recording)
    assert view.kind == "usd" and view.frame_count == 3
    got = view.recording
    assert np.allclose(got.head_vertices, rec.head_vertices, atol=1e-7), (
        f"vertex 2 over frames: {got.head_vertices[:, 2, 2]} vs {rec.head_vertices[:, 2, 2]}")
    assert np.array_equal(got.head_faces, rec.head_faces), f"faces {got.head_faces.tolist()}"
    assert got.fps == pytest.approx(rec.fps)


def test_command_prints_one_line_for_a_folder_that_is_nothing(tmp_path, capsys):
    assert cli.main(["--quiet", "view", str(tmp_path), "--port", "0"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("decafsim view: error:") and "not a run folder" in err and "\n" not in err, err


def test_port_in_use_is_a_one_line_error():
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        with pytest.raises(ViewerError) as exc:
            start_server("127.0.0.1", port)
    assert f"port {port}" in str(exc.value) and "in use" in str(exc.value) and "\n" not in str(exc.value), str(exc.value)
    server = start_server("127.0.0.1", 0)
    try:
        assert server.get_port() > 0
    finally:
        stop_server(server)


def test_pick_vertex_returns_the_corner_nearest_the_hit():
    # straight down onto (0.9, 0.8): triangle 0 (x >= y), nearest corner (1, 1) = vertex 2
    assert pick_vertex(SQUARE_V, SQUARE_F, (0.9, 0.8, 1.0), (0, 0, -1)) == 2
    assert pick_vertex(SQUARE_V, SQUARE_F, (0.1, 0.8, 1.0), (0, 0, -2)) == 3
    assert pick_vertex(SQUARE_V, SQUARE_F, (1.5, 0.5, 1.0), (0, 0, -1)) is None  # beside the square
    assert pick_vertex(SQUARE_V, SQUARE_F, (0.5, 0.5, 1.0), (0, 0, 1)) is None  # pointing away


def test_camera_pose_inverts_look_at():
    eye, target = np.array([0.3, 0.2, 0.7]), np.array([0.0, 0.05, 0.0])
    cam = look_at(eye, target, width=800, height=600, focal_length_px=1000.0)
    position, ahead, up, fov = camera_pose(cam)
    assert np.allclose(position, eye, atol=1e-9), position
    forward = (ahead - position) / np.linalg.norm(ahead - position)
    assert np.allclose(forward, (target - eye) / np.linalg.norm(target - eye), atol=1e-9), forward
    assert abs(up @ forward) < 1e-9 and up[1] > 0, up
    assert fov == pytest.approx(2.0 * np.arctan(300.0 / 1000.0), rel=1e-12), fov


def test_glb_holds_the_mesh_and_linear_colours():
    colors = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.5, 0.5, 0.5]])
    data = mesh_glb(SQUARE_V, SQUARE_F, colors)
    magic, version, total = struct.unpack("<III", data[:12])
    assert (magic, version, total) == (0x46546C67, 2, len(data))
    json_len, _ = struct.unpack("<II", data[12:20])
    doc = json.loads(data[20:20 + json_len])
    blob = data[20 + json_len + 8:]
    acc, views = doc["accessors"], doc["bufferViews"]
    assert [a["count"] for a in acc] == [4, 4, 4, 6], acc

    def read(i, dtype, width):
        v = views[acc[i]["bufferView"]]
        return np.frombuffer(blob[v["byteOffset"]:v["byteOffset"] + v["byteLength"]], dtype).reshape(-1, width)

    assert np.array_equal(read(0, np.float32, 3), SQUARE_V)
    assert np.allclose(read(1, np.float32, 3), [0, 0, 1]), read(1, np.float32, 3)  # the square faces +z
    assert np.array_equal(read(3, np.uint16, 3), SQUARE_F)
    rgba = read(2, np.uint8, 4)
    # sRGB 0.5 is linear ((0.5 + 0.055) / 1.055) ** 2.4 = 0.2140 -> 55 of 255
    assert rgba[:, :3].tolist() == [[255, 0, 0], [0, 255, 0], [0, 0, 255], [55, 55, 55]], rgba
    assert (rgba[:, 3] == 255).all()


@pytest.fixture(scope="module")
def live_solver():
    from decafsim.sim.scenario import DEMO_SCENARIO, scenario_from_dict
    from decafsim.view.live import LiveSolver

    return LiveSolver(scenario_from_dict(DEMO_SCENARIO, where="live"), device="cpu")


def test_live_solver_dents_the_cheek_under_the_moved_fingertip(live_solver, tmp_path):
    from decafsim.geometry.topology import vertex_normals

    solver = live_solver
    head = solver.head
    cheek = head.named_points["left_cheek"]
    normal = vertex_normals(head.V, head.F)[cheek]
    frame = solver.step()
    rest_mm = np.linalg.norm(frame.head - head.V, axis=1).max() * 1e3
    assert rest_mm < 0.5 and not frame.contact.any(), f"finger 20 mm in front: {rest_mm:.3f} mm, {frame.contact.sum()} contacts"
    # 35 mm along the inward normal: the tip goes 15 mm below the undeformed skin, as the demo's deepest frame
    solver.set_transform(np.eye(3), -0.035 * normal)
    solver.start_recording()
    for _ in range(12):
        frame = solver.step()
    disp = np.linalg.norm(frame.head - head.V, axis=1) * 1e3
    assert disp.max() > 5.0, f"max |displacement| {disp.max():.2f} mm after pressing 15 mm deep"
    assert disp[cheek] > 3.0, f"the cheek vertex moved {disp[cheek]:.2f} mm"
    assert frame.contact[cheek] and frame.contact.sum() >= 5, f"{frame.contact.sum()} vertices in contact"
    assert np.allclose(frame.hand, solver._pose0.vertices - 0.035 * normal, atol=1e-6)
    rec = solver.stop_recording()
    assert rec.frame_count == 12 and np.array_equal(rec.head_vertices[-1], frame.head)

    from decafsim.commands.view import write_live_run

    paths = write_live_run(rec, tmp_path / "take")
    back = load_view(tmp_path / "take")
    assert back.source.endswith("live_frames.npz") and np.array_equal(back.recording.head_vertices, rec.head_vertices)
    summary = json.loads((tmp_path / "take" / "summary.json").read_text())
    peak_mm = float(np.linalg.norm(rec.head_vertices - head.V, axis=2).max() * 1e3)  # over every recorded frame
    assert summary["frames"] == 12 and summary["max_displacement_mm"] == pytest.approx(peak_mm, rel=1e-5), summary
    with np.load(paths["frames"]) as data:  # what `decafsim tune fit --observed` reads
        assert data["head_vertices"].shape == (12, len(head.V), 3)


def test_live_settings_reach_the_model(live_solver):
    from decafsim import stiffness as st

    solver = live_solver
    solver.update(exponent=8.0, max_distance=0.03, stiffness_scale=2.5, stretch_compliance=(1e-5, 1e-2), substeps=3, iterations=2)
    solver.step()
    expected = st.ssd_stiffness(solver.head.V, solver.head.F, solver.head.skull_V, solver.head.skull_F, exponent=8.0,
                                max_distance=0.03, device="cpu").stiffness
    assert np.array_equal(solver.model.vertex_stiffness.numpy(), expected), "SSD map of b = 8, clamp 30 mm"
    assert solver.model.stiffness_scale.numpy().tolist() == [2.5]
    logs = solver.model.elem_log_alpha.numpy()
    assert np.allclose(logs[:, 0], np.log(1e-5)) and np.allclose(logs[:, 1], np.log(1e-2)), logs[:2]
    assert np.array_equal(logs[:, 2:], solver._logs[:, 2:]), "bending compliance unchanged"
    assert (solver.solver.substeps, solver.solver.iterations) == (3, 2)
    with pytest.raises(ViewerError, match="compliance"):
        solver._apply(solver.settings.__class__(stretch_compliance=(1e-2, 1e-5)))
