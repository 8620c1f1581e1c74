"""The Decaf release reader on a tiny replica in exactly the release's layout (tests/decaf_replica.py).

The replica: subjects S1 (test split, 8 frames, cut into 3 segments) and S2 (train split, 6 frames, no cut), cameras
084 and 100, 32 x 24 videos encoded losslessly with PyAV (libx264rgb, crf 0), a FLAME-format model (protocol-2
pickle with a chumpy-like ``shapedirs``, 30 vertices, random bases) and a MANO-format one (the embedded hand's mesh,
random pose correctives), DECA's landmark file with torch tensors for the dynamic contour. Every convention is
checked against values computed here by hand: the rotation about the vertex centroid, the deformation sign, the cut
segments, a failed detection, the tip-shortened hand keypoints; and the malformed folders' one-line errors.
"""

import shutil

import numpy as np
import pytest

av = pytest.importorskip("av", reason="PyAV (pip install 'decafsim[decaf]') encodes the replica's videos")

import decafsim.data.dataset  # noqa: E402
from decafsim.data.labels import crop_image, square_crop_box  # noqa: E402
from decafsim.errors import DatasetError  # noqa: E402
from decafsim.io.decaf import DecafRelease, check_release, open_release, segments_from_cuts  # noqa: E402
from decafsim.io.decaf import video as decaf_video  # noqa: E402
from decafsim.io.mano import load_mano  # noqa: E402
from decaf_replica import CAMS, H, N_HEAD, NECK_CONTACT, NECK_DEFORM, W, write_replica, write_video  # noqa: E402


@pytest.fixture(scope="module")
def replica(tmp_path_factory):
    """(release folder, dict of what was written) — tests only read it (copy before damaging)."""
    return write_replica(tmp_path_factory.mktemp("decaf") / "DecafDataset")


@pytest.fixture(scope="module")
def release(replica, tmp_path_factory):
    return DecafRelease(replica[0], cache_dir=tmp_path_factory.mktemp("crops"), progress=False)


def _episode(rel, subject, cam, segment):
    for e in rel:
        if (e.subject, e.camera, e.segment) == (subject, cam, segment):
            return e
    raise AssertionError(f"no episode {subject}/{cam}/{segment} in {rel.episode_ids}")


def _rot(axis, angle):
    from decafsim.assets.head_model import axis_angle_to_matrix

    return axis_angle_to_matrix(np.asarray(axis, float) * angle)


def test_episodes_are_the_uncut_segments_of_each_camera_and_splits_follow_the_folders(replica, release):
    root, _ = replica
    got = [(e.split, e.subject, e.camera, e.segment, e.first, e.frames) for e in release]
    want = [("test", "S1", cam, k, first, stop - first) for cam in CAMS for k, (first, stop) in enumerate([(0, 3), (3, 6), (6, 8)])]
    want += [("train", "S2", cam, 0, 0, 6) for cam in CAMS]
    assert got == want, f"episodes {got}, expected {want}"
    assert release.episode_ids[:3] == [10840000, 10840001, 10840002], release.episode_ids
    assert len(release) == 8 and release.frame_count == 2 * 8 + 2 * 6
    train = open_release(root / "train", cache_dir=release.cache_dir)
    assert [(e.split, e.subject) for e in train] == [("train", "S2")] * 2, [repr(e) for e in train]
    opened = decafsim.data.dataset.open(root / "test")  # decafsim's dataset opener reads a release folder too
    assert isinstance(opened, DecafRelease) and {e.subject for e in opened} == {"S1"}
    assert segments_from_cuts([(2, 4)], 8) == [(0, 3), (4, 8)]  # frame 3 lies in the cut and belongs to no segment
    assert segments_from_cuts([], 5) == [(0, 5)]
    with pytest.raises(ValueError):
        segments_from_cuts([(5, 6), (2, 3)], 8)


def test_the_global_head_pose_turns_about_the_vertex_centroid(replica, release):
    _, written = replica
    V = written["flame"]["v_template"]
    L = _episode(release, "S1", "084", 0).labels
    t = np.array([0.01, -0.02, 0.5])
    c = V.mean(axis=0)
    quarter = np.stack([-(V[:, 1] - c[1]), V[:, 0] - c[0], V[:, 2] - c[2]], axis=1)  # Rz(90 deg) (v - c), by hand
    want = quarter + c + t
    err = np.abs(L["head_rest"][1] - want).max()
    assert err < 1e-6, f"head_rest of the quarter turn is off by {err:.3g} m from R (v - c) + c + t"
    about_origin = np.stack([-V[:, 1], V[:, 0], V[:, 2]], axis=1) + t
    assert np.abs(L["head_rest"][1] - about_origin).max() > 0.01, "the pose must not turn about the origin"
    J0 = written["flame"]["J_regressor"][0] @ V  # decafsim's convention: R (v - J0) + J0 + t'
    R = _rot([0, 0, 1], np.pi / 2)
    mine = (V - J0) @ R.T + J0 + L["head_param_translation"][1]
    assert np.abs(mine - L["head_rest"][1]).max() < 1e-6, "head_param_translation does not reproduce head_rest about J0"
    np.testing.assert_allclose(L["head_param_rotation"][1], [0, 0, np.pi / 2], atol=1e-6)
    np.testing.assert_allclose(L["head_param_decaf_translation"][1], t, atol=1e-7)


def test_deformations_are_subtracted_in_the_canonical_frame_and_become_deformed_minus_rest(replica, release):
    L = _episode(release, "S1", "084", 0).labels
    delta = L["head_vertices"][2] - L["head_rest"][2]
    # Rx(90 deg) maps z to -y: deformed - rest = -R (0, 0, 0.002) = (0, +0.002, 0)
    np.testing.assert_allclose(delta[5], [0.0, 0.002, 0.0], atol=1e-7, err_msg="deformed head is not rest - R deforms")
    np.testing.assert_allclose(L["head_displacement"][2, 5], [0.0, 0.0, -0.002], atol=1e-7,
                               err_msg="head_displacement is not -deforms in the canonical frame")
    others = np.delete(np.arange(N_HEAD), 5)
    assert np.abs(delta[others]).max() < 1e-7, "only vertex 5 moves"
    assert np.abs(L["head_displacement"][:, NECK_DEFORM]).max() == 0.0, "FLAME_neck_idx vertices keep zero deformation"
    assert not L["head_contact"][:, NECK_CONTACT].any() and L["head_contact"][:, 4:].all(), "neck_idx contacts are zeroed"


def test_a_failed_detection_has_no_keypoints_no_confidence_and_a_black_crop(replica, release):
    _, written = replica
    ep = _episode(release, "S1", "084", 1)  # stream frames 3..5: the failed face box is local frame 1
    L = ep.labels
    assert np.isnan(L["face_keypoints2d"][1]).all() and np.isfinite(L["face_keypoints2d"][[0, 2]]).all()
    assert (L["face_keypoints_confidence"][1] == 0).all() and not L["face_keypoints_visible"][1].any()
    assert L["face_keypoints_visible"][0].all() and (L["face_keypoints_confidence"][0] >= 0.5).all()
    assert (L["face_bbox"][1] == -1).all() and (L["face_crop_box"][1] == -1).all()
    assert L["hand_keypoints_visible"][1].all(), "the hand was detected in that frame"
    crops = ep.images("face_crop")
    assert crops.shape == (3, 224, 224, 3) and crops[1].max() == 0, "a failed detection gives a black crop"
    box = square_crop_box(written[("boxes", "S1", "084")][3].astype(np.float32))  # the file holds float32
    want = crop_image(written["images"][("S1", "084")][3], box, size=224)
    assert np.array_equal(crops[0], want), f"crop differs by {np.abs(crops[0].astype(int) - want).max()} levels"


def test_video_frames_decode_lazily_and_crops_come_back_from_the_cache(replica, release, monkeypatch):
    _, written = replica
    ep = _episode(release, "S1", "100", 2)  # stream frames 6..7
    rgb = ep.images("rgb")
    assert rgb.shape == (2, H, W, 3)
    assert np.array_equal(rgb[1], written["images"][("S1", "100")][7]), "lossless video frame 7 differs"
    assert np.array_equal(rgb[[1, 0]], written["images"][("S1", "100")][[7, 6]])
    first = np.array(ep.images("hand_crop"))
    monkeypatch.setattr(decaf_video, "_decode", lambda *a, **k: (_ for _ in ()).throw(AssertionError("decoded again")))
    again = DecafRelease(release.root, cache_dir=release.cache_dir, progress=False)
    assert np.array_equal(np.array(_episode(again, "S1", "100", 2).images("hand_crop")), first)


def test_hand_keypoints_are_mano_joints_with_tips_shortened_to_0_7(replica, release):
    _, written = replica
    L = _episode(release, "S2", "084", 0).labels
    hand = load_mano(release.layout.mano_path)
    p = written["params"]["S2"][3]["right_hand"]
    V, K = hand.forward64(p["hand_pose"], p["betas"], p["global_orient"], p["transl"])[:2]
    np.testing.assert_allclose(L["hand_vertices"][3], V, atol=1e-6)
    for tip in (4, 8, 12, 16, 20):
        want = K[tip - 1] + 0.7 * (K[tip] - K[tip - 1])
        np.testing.assert_allclose(L["hand_joints3d"][3, tip], want, atol=1e-6, err_msg=f"tip {tip}")
    np.testing.assert_allclose(L["hand_joints3d"][3, [0, 1, 5, 9]], K[[0, 1, 5, 9]], atol=1e-6)
    f, b = written["lmk_faces"], written["lmk_bary"]
    tri = written["flame"]["f"].astype(int)[f]
    assert np.array_equal(L["face_landmark_indices"], tri[np.arange(68), b.argmax(1)])
    want = np.einsum("lk,lkc->lc", b, L["head_vertices"][3][tri])
    np.testing.assert_allclose(L["face_joints3d"][3], want, atol=1e-6)


def test_frame_windows_never_span_a_cut(replica, release, monkeypatch):
    pytest.importorskip("torch")
    from decafsim.learning.data import FrameDataset, manifest_digest

    monkeypatch.setenv("DECAFSIM_CACHE", str(release.cache_dir.parent / "env-cache"))
    root, written = replica
    ds = FrameDataset(root / "test", sequence_length=3, image_size=32)
    assert len(ds) == 16 and ds.face_vertex_count == N_HEAD and ds.hand_vertex_count == 1500
    item = next(ds[i] for i in range(len(ds)) if int(ds[i]["episode"]) == 10840001 and int(ds[i]["frame"]) == 0)
    assert item["window"].tolist() == [0, 0, 0], "the first frame of a segment repeats itself, not the frames before the cut"
    assert np.allclose(item["face_image"][0].numpy(), item["face_image"][2].numpy())
    assert len(manifest_digest(root / "test")) == 64


def _broken(replica, tmp_path, damage):
    root = tmp_path / "DecafDataset"
    shutil.copytree(replica[0], root)
    damage(root)
    with pytest.raises(DatasetError) as info:
        DecafRelease(root, check_videos=True)
    msg = str(info.value)
    assert "\n" not in msg, f"the error is not one line: {msg!r}"
    return msg


def test_a_malformed_folder_gets_a_one_line_error_naming_the_file(replica, tmp_path):
    msg = _broken(replica, tmp_path / "a", lambda r: (r / "test/head_keys/S1/100.npy").unlink())
    assert "test/head_keys/S1/100.npy" in msg and "missing" in msg, msg
    short = replica[1]["images"][("S2", "084")][:5]
    msg = _broken(replica, tmp_path / "b", lambda r: write_video(r / "train/videos/S2/084.mp4", short))
    assert "train/videos/S2/084.mp4" in msg and "5 frames" in msg and "6" in msg, msg
    msg = _broken(replica, tmp_path / "c", lambda r: (r / "train/params/S2/params_smoothed.pkl").write_bytes(b"\x80\x04\x95garbage"))
    assert "train/params/S2/params_smoothed.pkl" in msg and "pickle" in msg, msg
    msg = _broken(replica, tmp_path / "d", lambda r: (r / "assets/generic_model.pkl").unlink())
    assert "assets/generic_model.pkl" in msg and "flame.is.tue.mpg.de" in msg, msg


def test_dataset_check_accepts_a_release_and_lists_the_problems_of_a_broken_one(replica, tmp_path, capsys):
    from decafsim import cli

    assert check_release(replica[0]) == []
    assert cli.main(["dataset-check", str(replica[0])]) == 0
    out = capsys.readouterr().out
    assert "OK" in out and "8 episodes" in out, out
    root = tmp_path / "DecafDataset"
    shutil.copytree(replica[0], root)
    (root / "test/right_hand_bbs/S1/084.npy").unlink()
    np.save(root / "test/contacts/S1/contacts_rh.npy", np.zeros((7, 1500), np.float32))
    assert cli.main(["dataset-check", str(root)]) == 1
    out = capsys.readouterr().out
    assert "test/right_hand_bbs/S1/084.npy" in out and "test/contacts/S1/contacts_rh.npy" in out and "2 problem(s)" in out, out
