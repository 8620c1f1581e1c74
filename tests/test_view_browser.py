"""decafsim view in a real headless Chromium (Debian's chromium, driven by playwright's Python wheel).

The page of a 4-frame demo run: the head is drawn and coloured, and moving the timeline changes the
picture; the live page: moving the fingertip handle dents the solver's head and changes the picture.
Without chromium or playwright the tests fail with the one line that says what to install.
"""

import time

import numpy as np
import pytest

from decafsim import cli
from decafsim.view.browser import INSTALL_HINT, HeadlessPage, chromium_path, head_drawn, scene_region
from decafsim.view.server import RecordingViewer, ViewerError, start_server, stop_server


def _changed_fraction(a, b, *, threshold=40):
    """Fraction of the scene region's pixels whose colour differs by more than ``threshold`` of 255."""
    return float((np.abs(scene_region(a).astype(np.int16) - scene_region(b).astype(np.int16)).max(axis=2) > threshold).mean())


def _boxes(rgb):
    """(the box at the page centre, left of the control panel, where the face is drawn; a box at the left edge,
    where only background is): uint8 RGB crops. The camera looks at the head from 0.6 m, panned 6 cm right."""
    H, W = rgb.shape[:2]
    return rgb[int(0.38 * H):int(0.62 * H), int(0.3 * W):int(0.4 * W)], rgb[int(0.2 * H):int(0.45 * H), int(0.01 * W):int(0.08 * W)]


def _differs(box, rgb):
    """Pixels of ``box`` more than 40 of 255 away from the page's background (its pixel at 25 % height, 0.5 % width)."""
    background = rgb[rgb.shape[0] // 4, rgb.shape[1] // 200].astype(np.int16)
    return np.abs(box.astype(np.int16) - background).max(axis=2) > 40


@pytest.fixture(scope="module")
def page():
    try:
        chromium_path()
        import playwright.sync_api  # noqa: F401
    except (ViewerError, ImportError):
        pytest.fail(INSTALL_HINT, pytrace=False)
    server = start_server("127.0.0.1", 0)  # a blank page to start the browser on
    try:
        with HeadlessPage(f"http://127.0.0.1:{server.get_port()}", width=800, height=560) as p:
            yield p
    finally:
        stop_server(server)


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("view") / "demo"
    assert cli.main(["--quiet", "demo", "--frames", "4", "--no-usd", "--out", str(out)]) == 0
    return out


def test_recording_page_draws_the_coloured_head_and_follows_the_timeline(page, demo_run, tmp_path):
    from decafsim.view.loaders import load_view

    view = load_view(demo_run)
    deepest = int(np.argmax(view.displacement_mm().max(axis=1)))
    assert deepest > 0, "the demo's deepest frame is after the first"
    server = start_server("127.0.0.1", 0)
    viewer = RecordingViewer(server, view)
    try:
        page.goto(f"http://127.0.0.1:{server.get_port()}")
        page.hide_notifications()
        first = page.wait_until(head_drawn, what="the head of frame 0")
        face, background = _boxes(first)
        face_fraction, background_fraction = _differs(face, first).mean(), _differs(background, first).mean()
        assert face_fraction > 0.9, f"only {face_fraction:.1%} of the box at the page centre (the face) is drawn"
        assert background_fraction == 0.0, f"{background_fraction:.1%} of the box at the left edge is not background"
        skin = face.reshape(-1, 3).mean(axis=0)
        assert skin[0] > skin[2] + 30, f"face pixels average {skin.round()}: not skin-coloured (red above blue)"

        viewer.slider.value = deepest  # the timeline, as a drag of its slider sets it
        assert viewer.frame == deepest and f"frame **{deepest}**" in viewer.frame_info.content
        moved = page.wait_until(lambda rgb: _changed_fraction(rgb, first) > 0.002, what=f"frame {deepest}")
        changed = _changed_fraction(moved, first)
        assert changed > 0.002, f"{changed:.3%} of the scene changed between frame 0 and frame {deepest}"
        dented = scene_region(moved).astype(np.int16)
        heat = (dented[..., 2] > dented[..., 0] + 20) & (np.abs(dented - dented[0, 0]).max(axis=2) > 40)
        assert heat.sum() > 50, f"{heat.sum()} bluish (viridis) pixels on the dent at frame {deepest}"

        viewer.color_by.value = "stiffness"
        colored = page.wait_until(lambda rgb: _changed_fraction(rgb, moved) > 0.05, what="the stiffness colouring")
        mean = _boxes(colored)[0].reshape(-1, 3).mean(axis=0)
        assert mean[2] > mean[0], f"face pixels average {mean.round()}: viridis stiffness is blue/green, not skin"
    finally:
        viewer.close()
        stop_server(server)


def test_live_page_moves_the_fingertip_and_the_face_follows(page, tmp_path):
    from decafsim.geometry.topology import vertex_normals
    from decafsim.sim.scenario import DEMO_SCENARIO, scenario_from_dict
    from decafsim.view.live import LiveSolver, LiveViewer

    solver = LiveSolver(scenario_from_dict(DEMO_SCENARIO, where="live"), device="cpu")
    server = start_server("127.0.0.1", 0)
    viewer = LiveViewer(server, solver, out=tmp_path / "takes")
    try:
        page.goto(f"http://127.0.0.1:{server.get_port()}")
        page.hide_notifications()
        before = page.wait_until(head_drawn, what="the live head")
        head = solver.head
        normal = vertex_normals(head.V, head.F)[head.named_points["left_cheek"]]
        start = solver.latest()
        start_mm = np.linalg.norm(start.head - head.V, axis=1).max() * 1e3
        assert start_mm < 0.5, f"the untouched head moved {start_mm:.3f} mm"

        viewer.handle.position = tuple(solver.tip - 0.035 * normal)  # viser's transform handle, as a drag moves it
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            frame = solver.latest()
            if np.linalg.norm(frame.head - head.V, axis=1).max() * 1e3 > 5.0 and frame.contact.sum() >= 5:
                break
            time.sleep(0.2)
        moved_mm = np.linalg.norm(frame.head - head.V, axis=1).max() * 1e3
        assert moved_mm > 5.0, f"max |displacement| {moved_mm:.2f} mm after moving the fingertip 35 mm inwards"
        assert frame.contact.sum() >= 5, f"{frame.contact.sum()} vertices in contact"
        after = page.wait_until(lambda rgb: _changed_fraction(rgb, before) > 0.002, what="the dented live head")
        changed = _changed_fraction(after, before)
        assert changed > 0.002, f"{changed:.3%} of the scene changed after pressing"
        assert viewer.shown > start.index, (viewer.shown, start.index)
    finally:
        viewer.close()
        stop_server(server)
