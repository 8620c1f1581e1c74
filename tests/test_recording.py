"""Recording: validation and the npz round trip the demo and simulate write."""

import numpy as np
import pytest

from decafsim.errors import DatasetError, ShapeError
from decafsim.sim.recording import Camera, Recording


def _recording(T=4, n=5, with_hand=True):
    rng = np.random.default_rng(3)
    rest = rng.normal(size=(n, 3)).astype(np.float32)
    return Recording(
        fps=50.0,
        head_faces=np.array([[0, 1, 2], [2, 3, 4]], np.int32),
        head_rest=rest,
        head_vertices=(rest[None] + rng.normal(scale=1e-3, size=(T, n, 3))).astype(np.float32),
        head_contact=rng.random((T, n)) > 0.5,
        stiffness=rng.random(n).astype(np.float32),
        hand_faces=np.array([[0, 1, 2]], np.int32) if with_hand else None,
        hand_vertices=rng.normal(size=(T, 3, 3)).astype(np.float32) if with_hand else None,
        camera=Camera(np.diag([1000.0, 1000.0, 1.0]), np.eye(4), 640, 480),
        start_frame=1,
        params={"solver": {"substeps": 10}, "seed": 7},
    )


def test_save_load_round_trip_is_exact(tmp_path):
    rec = _recording()
    path = tmp_path / "r.npz"
    rec.save(path)
    back = Recording.load(path)
    for name in ("head_vertices", "head_rest", "head_contact", "head_faces", "stiffness", "hand_vertices", "hand_faces"):
        a, b = getattr(rec, name), getattr(back, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), f"{name} differs after the round trip"
    assert back.params == rec.params and back.fps == rec.fps and back.start_frame == 1
    assert np.array_equal(back.camera.K, rec.camera.K) and (back.camera.width, back.camera.height) == (640, 480)
    with np.load(path) as data:
        assert np.allclose(data["displacement"], rec.head_vertices - rec.head_rest, atol=0), "displacement key is wrong"
    assert not list(tmp_path.glob("*.partial*")), "temporary file left behind"


def test_displacement_is_offset_from_rest():
    rec = _recording(with_hand=False)
    d = rec.displacement()
    assert d.shape == (4, 5, 3) and np.allclose(rec.head_rest + d, rec.head_vertices)


def test_shape_errors_name_the_field():
    rec = _recording()
    with pytest.raises(ShapeError, match="head_contact"):
        Recording(fps=50, head_faces=rec.head_faces, head_rest=rec.head_rest, head_vertices=rec.head_vertices,
                  head_contact=np.zeros((3, 5)), stiffness=rec.stiffness)
    with pytest.raises(ShapeError, match="stiffness"):
        Recording(fps=50, head_faces=rec.head_faces, head_rest=rec.head_rest, head_vertices=rec.head_vertices,
                  head_contact=rec.head_contact, stiffness=np.zeros(4))


def test_load_rejects_other_files(tmp_path):
    bad = tmp_path / "x.npz"
    np.savez(bad, a=np.zeros(3))
    with pytest.raises(DatasetError, match="missing"):
        Recording.load(bad)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(DatasetError, match="junk.npz"):
        Recording.load(junk)
