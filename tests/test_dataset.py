"""On-disk dataset: write -> read round trip, atomic episodes, resume, checksums, schema and version checks."""

import argparse
import json
import os

import numpy as np
import pytest

import decafsim.data.dataset as dataset
from decafsim.commands import dataset_check
from decafsim.data.dataset import EpisodeWriter, check_dataset, format as fmt
from decafsim.errors import DatasetError

SIZES = {"Vh": 12, "Fh": 8, "Vk": 7, "Fk": 5, "Kf": 68, "Kh": 21, "H": 16, "W": 20, "S": 8}


def make_episode(T, seed=0):
    """Random arrays that satisfy the schema (no rendering: the format is tested on its own)."""
    rng = np.random.default_rng(seed)
    sizes = dict(SIZES, T=T)

    def make(spec):
        dtype, shape = spec
        shape = tuple(sizes[s] if isinstance(s, str) else (3 if s is None else s) for s in shape)
        if dtype == "bool":
            return rng.random(shape) < 0.3
        if dtype == "uint8":
            return rng.integers(0, 256, shape, dtype=np.uint8)
        if dtype == "int32":
            return rng.integers(0, 7, shape).astype(np.int32)
        return rng.normal(size=shape).astype(dtype)

    labels = {k: make(v) for k, v in {**fmt.FRAME_LABELS, **fmt.STATIC_LABELS}.items()}
    labels["head_param_expression"] = make(("float32", ("T", 5)))
    labels["hand_param_pose"] = make(("float32", ("T", 45)))
    labels["face_keypoints2d"][0, 3] = np.nan  # behind the camera: legal
    labels["head_signed_distance"][0, 0] = np.inf  # beyond the search radius: legal
    images = {k: make(v) for k, v in fmt.IMAGES.items()}
    return labels, images


def write(root, ids, T=3, **kwargs):
    kwargs.setdefault("contact_sheet", False)
    with EpisodeWriter(root, generator_params={"seed": 7, "fps": 30}, **kwargs) as w:
        for i in ids:
            labels, images = make_episode(T, seed=i)
            w.write_episode(i, labels=labels, images=images, meta={"action": "poke", "seed": i})
    return w


def test_write_read_identical(tmp_path):
    """Arrays, metadata and generator parameters read back exactly as written; the checker finds nothing."""
    write(tmp_path, [3, 1], T=4)
    ds = dataset.open(tmp_path)
    assert len(ds) == 2 and ds.episode_ids == [1, 3] and ds.frame_count == 8, f"{ds}"
    assert ds.generator == {"seed": 7, "fps": 30}
    for i, eid in enumerate([1, 3]):
        ep = ds.episode(i)
        labels, images = make_episode(4, seed=eid)
        assert ep.id == eid and ep.frames == 4 and ep.meta["params"] == {"action": "poke", "seed": eid}
        assert set(ep.labels) == set(labels), f"label keys {sorted(set(ep.labels) ^ set(labels))}"
        for k, v in labels.items():
            assert ep.labels[k].dtype == v.dtype and np.array_equal(ep.labels[k], v, equal_nan=v.dtype.kind == "f"), k
        for k, v in images.items():
            assert np.array_equal(ep.images(k), v), k
        frame = ep.frame(2)
        assert np.array_equal(frame["rgb"], images["rgb"][2]) and np.array_equal(frame["head_vertices"], labels["head_vertices"][2])
        assert np.array_equal(frame["head_faces"], labels["head_faces"]), "static arrays come whole"
    assert ds.episode_by_id(3).id == 3
    assert check_dataset(tmp_path) == [], check_dataset(tmp_path)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["format"] == fmt.FORMAT_NAME and manifest["version"] == fmt.FORMAT_VERSION
    files = manifest["episodes"][0]["files"]
    assert set(files) == {"labels.npz", "images.npz", "episode.json"} and len(files["labels.npz"]["sha256"]) == 64


def test_corrupted_byte_is_reported(tmp_path):
    """Flipping one byte of an episode file is reported as a checksum problem naming the file."""
    write(tmp_path, [0])
    path = tmp_path / "episodes" / "ep_000000" / "images.npz"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    problems = check_dataset(tmp_path)
    assert any(p.file == "episodes/ep_000000/images.npz" and "sha256" in p.what for p in problems), problems
    unhashed = check_dataset(tmp_path, checksums=False)
    assert all("sha256" not in p.what for p in unhashed), unhashed


def test_missing_file_and_missing_folder(tmp_path):
    """A deleted file and a deleted episode folder are both reported."""
    write(tmp_path, [0, 1])
    os.remove(tmp_path / "episodes" / "ep_000000" / "labels.npz")
    import shutil

    shutil.rmtree(tmp_path / "episodes" / "ep_000001")
    problems = check_dataset(tmp_path)
    assert any(p.file == "episodes/ep_000000/labels.npz" and "missing" in p.what for p in problems), problems
    assert any(p.file == "episodes/ep_000001" and "folder is missing" in p.what for p in problems), problems


def test_wrong_shape_rejected_by_writer_and_checker(tmp_path):
    """The writer refuses an array of the wrong shape (leaving nothing on disk); the checker reports one on disk."""
    labels, images = make_episode(3)
    labels["hand_contact"] = labels["hand_contact"][:, :-1]
    with EpisodeWriter(tmp_path, contact_sheet=False) as w:
        with pytest.raises(DatasetError, match="'hand_contact' has shape"):
            w.write_episode(0, labels=labels, images=images)
    assert os.listdir(tmp_path / "episodes") == [], "a refused episode must leave no folder"
    write(tmp_path / "b", [0])
    ep_dir = tmp_path / "b" / "episodes" / "ep_000000"
    with np.load(ep_dir / "labels.npz") as data:
        arrays = {k: data[k] for k in data.files}
    arrays["head_rest"] = arrays["head_rest"][:2]  # T = 2 instead of 3
    np.savez_compressed(ep_dir / "labels.npz", **arrays)
    problems = check_dataset(tmp_path / "b")
    assert any("'head_rest'" in p.what and "axis 0 is 2" in p.what for p in problems), problems
    assert any("sha256" in p.what or "size" in p.what for p in problems), "the rewrite also breaks the checksum"


def test_writer_rejects_bad_values_and_duplicates(tmp_path):
    """NaN where it is not allowed, a missing array, an unknown key and a duplicate id raise DatasetError."""
    with EpisodeWriter(tmp_path, contact_sheet=False) as w:
        labels, images = make_episode(2)
        labels["head_vertices"][1, 2, 0] = np.nan
        with pytest.raises(DatasetError, match="non-finite"):
            w.write_episode(0, labels=labels, images=images)
        labels, images = make_episode(2)
        del images["mask"]
        labels["jaw"] = np.zeros((2, 3), np.float32)
        with pytest.raises(DatasetError, match="'mask' is missing") as info:
            w.write_episode(0, labels=labels, images=images)
        assert "unknown array 'jaw'" in str(info.value), "all problems are listed at once"
        w.write_episode(0, labels=make_episode(2)[0], images=make_episode(2)[1])
        with pytest.raises(DatasetError, match="already complete"):
            w.write_episode(0, labels=make_episode(2)[0], images=make_episode(2)[1])


def test_stray_partial_and_resume(tmp_path):
    """A stray .partial folder is reported, deleted on resume; complete episodes are kept and skipped."""
    write(tmp_path, [0, 1])
    partial = tmp_path / "episodes" / "ep_000002.partial"
    partial.mkdir()
    (partial / "labels.npz").write_bytes(b"half")
    problems = check_dataset(tmp_path)
    assert [p.file for p in problems] == ["episodes/ep_000002.partial"] and "interrupted" in problems[0].what, problems
    # an episode renamed into place whose manifest update never happened
    os.rename(tmp_path / "episodes" / "ep_000001", tmp_path / "episodes" / "keep")
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    with EpisodeWriter(tmp_path, generator_params={"seed": 7, "fps": 30}, contact_sheet=False) as w:
        assert w.complete_episodes == [0], w.complete_episodes  # ep 1's folder is gone: dropped from the manifest
    os.rename(tmp_path / "episodes" / "keep", tmp_path / "episodes" / "ep_000001")
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with EpisodeWriter(tmp_path, generator_params={"seed": 7, "fps": 30}, contact_sheet=False) as w:
        assert w.complete_episodes == [0, 1] and w.has_episode(1) and not w.has_episode(2)
        assert not partial.exists(), "resume deletes stray .partial folders"
        written = [i for i in range(4) if not w.has_episode(i)]
        for i in written:
            labels, images = make_episode(3, seed=i)
            w.write_episode(i, labels=labels, images=images)
    assert written == [2, 3] and check_dataset(tmp_path) == []
    assert dataset.open(tmp_path).episode_ids == [0, 1, 2, 3]


def test_unlisted_complete_episode_is_registered(tmp_path):
    """A complete folder missing from the manifest (crash after the rename) is reported, then registered on resume."""
    write(tmp_path, [0, 1])
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    manifest["episodes"] = manifest["episodes"][:1]
    manifest["frame_count"] = 3
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    problems = check_dataset(tmp_path)
    assert [p.file for p in problems] == ["episodes/ep_000001"] and "not listed" in problems[0].what, problems
    EpisodeWriter(tmp_path, contact_sheet=False).close()
    assert check_dataset(tmp_path) == [] and len(dataset.open(tmp_path)) == 2


def test_failed_episode_leaves_nothing(tmp_path):
    """An exception inside an episode block writes nothing and leaves no .partial folder."""
    with EpisodeWriter(tmp_path, contact_sheet=False) as w:
        labels, images = make_episode(2)
        with pytest.raises(RuntimeError, match="solver blew up"):
            with w.episode(5, static={k: labels[k] for k in fmt.STATIC_LABELS}) as ep:
                ep.add_frame({k: v[0] for k, v in labels.items() if k not in fmt.STATIC_LABELS}, {k: v[0] for k, v in images.items()})
                raise RuntimeError("solver blew up")
        assert not w.has_episode(5) and os.listdir(tmp_path / "episodes") == []
        with w.episode(5, static={k: labels[k] for k in fmt.STATIC_LABELS}, meta={"n": 2}) as ep:
            for t in range(2):
                ep.add_frame({k: v[t] for k, v in labels.items() if k not in fmt.STATIC_LABELS}, {k: v[t] for k, v in images.items()})
        b = w.episode(6)
        b.add_frame({"a": 1}, {})
        with pytest.raises(DatasetError, match="keys differ"):
            b.add_frame({"b": 1}, {})
        with pytest.raises(DatasetError, match="no frames"):
            w.episode(7).commit()
    ep = dataset.open(tmp_path).episode(0)
    assert ep.frames == 2 and np.array_equal(ep.labels["hand_vertices"], labels["hand_vertices"])


def test_reader_refuses_unknown_version_and_format(tmp_path):
    """The reader and the writer refuse a manifest of another version or format with a clear DatasetError."""
    write(tmp_path, [0])
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    (tmp_path / "manifest.json").write_text(json.dumps(dict(manifest, version=99)))
    with pytest.raises(DatasetError, match="format version 99 is not supported"):
        dataset.open(tmp_path)
    with pytest.raises(DatasetError, match="version 99"):
        EpisodeWriter(tmp_path)
    assert "version 99" in check_dataset(tmp_path)[0].what
    (tmp_path / "manifest.json").write_text(json.dumps(dict(manifest, format="something-else")))
    with pytest.raises(DatasetError, match="not a decafsim dataset"):
        dataset.open(tmp_path)
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(DatasetError, match="unreadable manifest"):
        dataset.open(tmp_path)
    with pytest.raises(DatasetError, match="no manifest"):
        dataset.open(tmp_path / "nowhere")


def test_writer_lock_and_params_mismatch(tmp_path):
    """A second writer on the same folder and a resume with other generator parameters are refused."""
    with EpisodeWriter(tmp_path, generator_params={"seed": 1}, contact_sheet=False):
        with pytest.raises(DatasetError, match="another EpisodeWriter"):
            EpisodeWriter(tmp_path)
    with pytest.raises(DatasetError, match="generator parameters"):
        EpisodeWriter(tmp_path, generator_params={"seed": 2})


def test_dataset_check_command(tmp_path, capsys):
    """`decafsim dataset-check` exits 0 on a sound dataset and 1, listing the problems, on a broken one."""
    parser = argparse.ArgumentParser()
    parser.add_argument("--quiet", action="store_true")
    dataset_check.add_arguments(parser)
    write(tmp_path, [0])
    assert dataset_check.NAME == "dataset-check"
    assert dataset_check.run(parser.parse_args([str(tmp_path)])) == 0
    assert "OK (1 episodes, 3 frames)" in capsys.readouterr().out
    (tmp_path / "episodes" / "ep_000001.partial").mkdir()
    assert dataset_check.run(parser.parse_args([str(tmp_path)])) == 1
    assert "ep_000001.partial" in capsys.readouterr().out
    assert dataset_check.run(parser.parse_args([str(tmp_path), "--json"])) == 1
    assert json.loads(capsys.readouterr().out)[0]["file"] == "episodes/ep_000001.partial"


def test_rendered_episode_end_to_end(tmp_path, device):
    """FrameLabeller frames -> EpisodeWriter (with contact sheet) -> check_dataset clean -> identical arrays read back."""
    trimesh = pytest.importorskip("trimesh")
    pytest.importorskip("PIL")
    from decafsim.data.labels import FrameLabeller
    from decafsim.render import look_at, random_light

    head = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    hand = trimesh.creation.icosphere(subdivisions=2, radius=0.02)
    head_V, hand_V = np.asarray(head.vertices, np.float32), np.asarray(hand.vertices, np.float32)
    cam = look_at((0.0, 0.0, 0.6), (0.0, 0.0, 0.0), width=48, height=40, focal_length_px=60.0)
    lab = FrameLabeller(cam, head_vertices=head_V, head_faces=head.faces, hand_vertices=hand_V, hand_faces=hand.faces,
                        face_landmark_indices=np.arange(68), crop_size=24, device=device)
    rng = np.random.default_rng(0)
    frames = []
    with EpisodeWriter(tmp_path, generator_params={"kind": "spheres"}) as w:
        with w.episode(0, static=lab.static_labels(), meta={"seed": 0}) as ep:
            for t in range(3):
                offset = np.array([0.0, 0.0, 0.13 - 0.003 * t], np.float32)
                frame = lab.label(head_vertices=head_V, head_rest=head_V, hand_vertices=hand_V + offset,
                                  hand_joints=np.tile(offset, (21, 1)), head_rotation=np.zeros(3), light=random_light(rng),
                                  params={"hand_pose": np.zeros(45)})
                frames.append(frame)
                ep.add_frame(*frame)
    assert check_dataset(tmp_path) == [], check_dataset(tmp_path)
    episode = dataset.open(tmp_path).episode(0)
    assert os.path.isfile(os.path.join(episode.path, "contact_sheet.png"))
    for t, (labels, images) in enumerate(frames):
        got = episode.frame(t)
        for k, v in {**labels, **images}.items():
            assert np.array_equal(got[k], v, equal_nan=np.asarray(v).dtype.kind == "f"), f"frame {t} '{k}' differs"
    contact = episode.labels["head_contact"].sum(axis=1)
    assert contact[0] == 0 and contact[-1] > 0, f"head contact counts per frame {contact.tolist()}: the hand approaches"


def test_worker_written_folders_and_deferred_manifest(tmp_path):
    """Workers write complete folders (write_episode_folder) and the writer registers their entries;
    manifest=False defers the manifest to flush()/close(); conflicts are errors."""
    from decafsim.data.dataset.writer import write_episode_folder

    with EpisodeWriter(tmp_path, generator_params={"seed": 7}, contact_sheet=False) as w:
        entries = [write_episode_folder(w.episodes_dir, i, labels=make_episode(3, seed=i)[0], images=make_episode(3, seed=i)[1],
                                        meta={"seed": i}, contact_sheet=False) for i in (4, 2)]
        assert [e["id"] for e in entries] == [4, 2] and all(e["frames"] == 3 for e in entries), f"{entries}"
        w.add_episodes(entries)
        assert dataset.open(tmp_path).episode_ids == [2, 4], "add_episodes should rewrite the manifest"
        with pytest.raises(DatasetError, match="registered twice"):
            w.add_episodes(entries[:1])
        with pytest.raises(DatasetError, match="already a complete episode"):
            write_episode_folder(w.episodes_dir, 2, labels=make_episode(3)[0], images=make_episode(3)[1], contact_sheet=False)
        with pytest.raises(DatasetError, match="missing"):
            w.add_episodes([dict(entries[0], id=9, folder="episodes/ep_000009")])
        labels, images = make_episode(3, seed=5)
        w.write_episode(5, labels=labels, images=images, manifest=False)
        assert dataset.open(tmp_path).episode_ids == [2, 4], "manifest=False must not rewrite the manifest yet"
    assert dataset.open(tmp_path).episode_ids == [2, 4, 5], "close() should write the deferred manifest"
    assert check_dataset(tmp_path) == [], f"{check_dataset(tmp_path)}"


@pytest.mark.parametrize("deflater", ["isal", "zlib"])
def test_compressed_members_deflate_only_where_it_pays(tmp_path, monkeypatch, deflater):
    """compress=True deflates images, masks and integer labels; float coordinates [..., 3] too with
    ISA-L, stored with zlib (too slow for their ~8 %); all read back exactly with numpy alone."""
    import zipfile

    from decafsim.data import _deflate

    if deflater == "zlib":
        monkeypatch.setattr(_deflate, "ISAL", None)
    assert (_deflate.ISAL is not None) == (deflater == "isal"), "isal (the data extra) is not installed"
    labels, images = make_episode(4, seed=1)
    images["mask"][:] = 0  # a compressible member
    with EpisodeWriter(tmp_path, generator_params={"seed": 7}, contact_sheet=False, compress=True) as w:
        folder = w.write_episode(0, labels=labels, images=images)
    methods = {}
    for name in (fmt.LABELS_FILE, fmt.IMAGES_FILE):
        with zipfile.ZipFile(os.path.join(folder, name)) as z:
            methods.update({i.filename[:-4]: (i.compress_type, i.compress_size, i.file_size) for i in z.infolist()})
    want = zipfile.ZIP_DEFLATED if deflater == "isal" else zipfile.ZIP_STORED
    assert methods["head_vertices"][0] == want, f"head_vertices {methods['head_vertices']}"
    assert methods["head_contact"][0] == zipfile.ZIP_DEFLATED and methods["mask"][0] == zipfile.ZIP_DEFLATED, \
        f"contact {methods['head_contact']}, mask {methods['mask']}"
    assert methods["mask"][1] < 0.1 * methods["mask"][2], f"an all-zero mask should deflate: {methods['mask']}"
    ep = dataset.open(tmp_path).episode(0)
    assert np.array_equal(ep.labels["head_vertices"], labels["head_vertices"].astype(np.float32))
    assert np.array_equal(ep.images("mask"), images["mask"]) and np.array_equal(ep.images("rgb"), images["rgb"])
    assert check_dataset(tmp_path) == [], f"{check_dataset(tmp_path)}"


@pytest.mark.parametrize("deflater", ["isal", "zlib"])
def test_members_are_the_chosen_deflate_stream(tmp_path, monkeypatch, deflater):
    """A member's bytes are exactly the chosen raw deflate stream of its .npy: ISA-L level 1 when isal is
    installed; else zlib level 1 with the RLE strategy for single-channel image stacks (depth, mask).
    numpy reads either back exactly. (Which zlib strategy is smaller depends on the data; on rendered
    depth RLE is, see writer._run_length.)"""
    import zipfile
    import zlib

    from isal import isal_zlib

    from decafsim.data import _deflate

    if deflater == "zlib":
        monkeypatch.setattr(_deflate, "ISAL", None)
    labels, images = make_episode(4, seed=2)
    T, H, W = images["depth"].shape
    assert H >= 16 and W >= 16, (H, W)
    depth = np.zeros((T, H, W), np.float32)
    y, x = np.mgrid[0:H, 0:W]
    depth[:, H // 4:H // 2, :] = (0.5 + 1e-3 * np.hypot(y - H / 3, x - W / 2))[H // 4:H // 2]  # a bump, empty background
    images["depth"] = depth
    with EpisodeWriter(tmp_path, generator_params={"seed": 7}, contact_sheet=False, compress=True) as w:
        folder = w.write_episode(0, labels=labels, images=images)
    with zipfile.ZipFile(os.path.join(folder, fmt.IMAGES_FILE)) as z:
        info = z.getinfo("depth.npy")
        raw = z.read("depth.npy")
    sizes = {}
    for name, c in (("zlib", zlib.compressobj(1, zlib.DEFLATED, -15, 8, zlib.Z_DEFAULT_STRATEGY)),
                    ("zlib_rle", zlib.compressobj(1, zlib.DEFLATED, -15, 8, zlib.Z_RLE)),
                    ("isal", isal_zlib.compressobj(1, isal_zlib.DEFLATED, -15))):
        head = len(raw) - depth.nbytes  # fed as numpy's write_array feeds it: the .npy header, then the data
        sizes[name] = len(c.compress(raw[:head]) + c.compress(raw[head:]) + c.flush())
    assert len(set(sizes.values())) == 3, f"the test image does not tell the deflaters apart: {sizes}"
    want = sizes["isal" if deflater == "isal" else "zlib_rle"]
    assert info.compress_type == zipfile.ZIP_DEFLATED and info.compress_size == want, \
        f"depth member: {info.compress_size} B deflated; {deflater} should give {want} B (all: {sizes})"
    assert np.array_equal(dataset.open(tmp_path).episode(0).images("depth"), depth)
