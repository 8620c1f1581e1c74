"""Integrity of a dataset on resume and repair: `generate --resume` re-verifies what it keeps and
regenerates what fails, unlisted folders are checked against their own digests, the dataset digest
comes from the arrays, and `dataset-check --repair` rebuilds a truncated or lost manifest."""

import argparse
import hashlib
import json
import os
import re
import shutil
import zipfile

import numpy as np
import pytest

from decafsim.commands import dataset_check
from decafsim.data.dataset import EpisodeWriter, check_dataset, dataset_digest, open_dataset, repair_manifest
from decafsim.data.dataset import integrity
from decafsim.data.dataset.writer import _folder_entry, _savez
from decafsim.errors import DatasetError
from test_dataset import make_episode, write

PARAMS = {"seed": 7, "fps": 30}  # the generator parameters test_dataset.write records


# ------------------------------------------------------------------ helpers
def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


def _flip(path, offset=None):
    """XOR one byte of ``path`` (the middle one by default) with 0xFF -> the offset flipped."""
    data = bytearray(path.read_bytes())
    offset = len(data) // 2 if offset is None else offset
    data[offset] ^= 0xFF
    path.write_bytes(bytes(data))
    return offset


def _change_digit(path, key, *, within=None):
    """Change the first digit after ``"key": `` in a JSON file (d -> d+1 mod 10), after the key
    ``within`` if given (e.g. "params") -> (old, new) text."""
    text = path.read_text()
    start = text.index(f'"{within}": ') if within else 0
    m = re.compile(rf'"{key}": "?[^0-9]*?(\d)').search(text, start)
    assert m, f"no digit after {key!r} in {path}"
    i = m.start(1)
    new = str((int(text[i]) + 1) % 10)
    path.write_text(text[:i] + new + text[i + 1:])
    return text[i], new


def _unlist(root, eid):
    """Remove episode ``eid`` from the manifest, as a crash between its rename and the manifest update leaves it."""
    path = root / "manifest.json"
    m = json.loads(path.read_text())
    m["episodes"] = [e for e in m["episodes"] if e["id"] != eid]
    m["episode_count"], m["frame_count"] = len(m["episodes"]), sum(e["frames"] for e in m["episodes"])
    path.write_text(json.dumps(m, indent=1, sort_keys=True))


def _episode_files(root):
    """relative path -> bytes of every file under episodes/."""
    out = {}
    for dirpath, _, names in os.walk(root / "episodes"):
        for name in names:
            full = os.path.join(dirpath, name)
            out[os.path.relpath(full, root)] = open(full, "rb").read()
    return out


def _assert_same_files(a, b):
    A, B = _episode_files(a), _episode_files(b)
    assert sorted(A) == sorted(B), f"files {sorted(set(A) ^ set(B))} are in only one of the datasets"
    differ = [k for k in A if A[k] != B[k]]
    assert not differ, f"{len(differ)} files differ from the uninterrupted run: {differ}"


def _resume(root, generator):
    """`generate --resume` on ``root`` with the run's generator parameters (from its original manifest)."""
    from decafsim.data.episode import SimConfig
    from decafsim.data.generate import generate

    return generate(root, episodes=generator["episodes"], seed=generator["seed"], config=SimConfig(**generator["sim"]), resume=True,
                    device="cpu", hand_side=generator["hand_side"], progress=False, contact_sheet=False)


def _member_data(path, member):
    """Byte offset and length of a zip member's (compressed) data in ``path``: after its local header."""
    with zipfile.ZipFile(path) as z:
        info = z.getinfo(member)
    raw = path.read_bytes()[info.header_offset:info.header_offset + 30]
    name_len, extra_len = int.from_bytes(raw[26:28], "little"), int.from_bytes(raw[28:30], "little")
    return info.header_offset + 30 + name_len + extra_len, info.compress_size


def _verification_lines(err):
    return [line for line in err.splitlines() if "fails verification" in line]


def _check_command(capsys, *argv):
    """`decafsim dataset-check ARGV` -> (exit code, stdout, stderr)."""
    parser = argparse.ArgumentParser()
    parser.add_argument("--quiet", action="store_true")
    dataset_check.add_arguments(parser)
    capsys.readouterr()
    rc = dataset_check.run(parser.parse_args([str(a) for a in argv]))
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.fixture
def generated(small_dataset, tmp_path):
    """(pristine generated dataset, a copy to damage, its generator parameters with the episode count)."""
    src = small_dataset()
    manifest = json.loads((src / "manifest.json").read_text())
    generator = dict(manifest["generator"], episodes=manifest["episode_count"])
    return src, _copy(src, tmp_path / "copy"), generator


# ------------------------------------------------------------------ resume re-verifies the listed episodes
@pytest.mark.parametrize("name", ["labels.npz", "episode.json", "images.npz"])
def test_resume_regenerates_listed_episode_with_a_flipped_byte(generated, capsys, name):
    """A flipped byte in a listed episode's file fails its manifest sha256 on --resume: the episode is
    deleted, reported in one stderr line naming it and the file, and regenerated byte for byte."""
    src, root, generator = generated
    offset = _flip(root / "episodes" / "ep_000001" / name)
    capsys.readouterr()
    result = _resume(root, generator)
    lines = _verification_lines(capsys.readouterr().err)
    assert result.regenerated == (1,) and result.written == 1 and result.skipped == generator["episodes"] - 1, \
        f"byte {offset} of ep_000001/{name} flipped: {result}"
    assert len(lines) == 1 and "episode 1 " in lines[0] and f"episodes/ep_000001/{name}" in lines[0] \
        and "sha256" in lines[0], f"stderr lines: {lines}"
    _assert_same_files(src, root)
    assert check_dataset(root) == [], check_dataset(root)


def test_resume_hashes_each_kept_file_once_and_decodes_none(generated, monkeypatch):
    """Verifying the listed episodes reads every file once (streaming sha256) and decodes no npz."""
    src, root, generator = generated
    hashed, decoded = [], []
    sha256_file, arrays_digest = integrity.sha256_file, integrity._arrays_digest
    monkeypatch.setattr(integrity, "sha256_file", lambda p, **k: hashed.append(os.path.relpath(p, root)) or sha256_file(p, **k))
    monkeypatch.setattr(integrity, "_arrays_digest", lambda p: decoded.append(p) or arrays_digest(p))
    EpisodeWriter(root, generator_params={k: v for k, v in generator.items() if k != "episodes"}).close()
    listed = sorted(_episode_files(root))
    assert sorted(hashed) == listed, f"hashed {sorted(hashed)}, the episode files are {listed}"
    assert decoded == [], f"listed episodes should not be decoded: {decoded}"


# ------------------------------------------------------------------ unlisted folders are checked against their own digests
def test_resume_regenerates_unlisted_folder_with_a_changed_digit(generated, capsys):
    """A folder the manifest missed whose episode.json had one digit changed is not registered: --resume
    reports it, deletes it and regenerates the same bytes; before that dataset-check reports the folder."""
    src, root, generator = generated
    _unlist(root, 2)
    old, new = _change_digit(root / "episodes" / "ep_000002" / "episode.json", "camera_distance")
    problems = check_dataset(root)
    assert [p.file for p in problems] == ["episodes/ep_000002"] and "not listed" in problems[0].what, problems
    capsys.readouterr()
    result = _resume(root, generator)
    lines = _verification_lines(capsys.readouterr().err)
    assert result.regenerated == (2,) and result.written == 1, f"digit {old} -> {new}: {result}"
    assert len(lines) == 1 and "episode 2 " in lines[0] and "meta_sha256" in lines[0], f"stderr lines: {lines}"
    _assert_same_files(src, root)
    assert check_dataset(root) == [], check_dataset(root)


@pytest.mark.parametrize("key, within", [("seed", "params"), ("seed", "generator"), ("content_sha256", None),
                                         ("meta_sha256", None), ("frames", None)])
def test_unlisted_folder_with_a_changed_digit_is_not_registered(tmp_path, key, within):
    """One digit changed anywhere in an unlisted folder's episode.json (an episode or generator
    parameter, either digest, the frame count): the writer deletes the folder instead of registering
    it and says why."""
    write(tmp_path, [0, 1])
    _unlist(tmp_path, 1)
    old, new = _change_digit(tmp_path / "episodes" / "ep_000001" / "episode.json", key, within=within)
    lines = []
    with EpisodeWriter(tmp_path, generator_params=PARAMS, report=lines.append) as w:
        assert w.complete_episodes == [0] and [eid for eid, _ in w.discarded] == [1], \
            f"{key}: {old} -> {new}; kept {w.complete_episodes}, discarded {w.discarded}"
    assert not (tmp_path / "episodes" / "ep_000001").exists(), "the failed folder should be deleted"
    assert len(lines) == 1 and "episode 1 fails verification (not in the manifest and episode.json does not match its own " \
        "meta_sha256" in lines[0], lines


def test_unlisted_folder_with_changed_arrays_is_not_registered(tmp_path):
    """An unlisted folder whose labels.npz holds other (valid) arrays than its content_sha256 records
    is deleted, the reason naming both digests; an intact one next to it is registered."""
    write(tmp_path, [0, 1, 2])
    for eid in (1, 2):
        _unlist(tmp_path, eid)
    ep = tmp_path / "episodes" / "ep_000001"
    labels = dict(np.load(ep / "labels.npz"))
    labels["hand_vertices"][0, 0, 0] += np.float32(1e-3)
    _savez(str(ep / "labels.npz"), labels, True)
    lines = []
    with EpisodeWriter(tmp_path, generator_params=PARAMS, report=lines.append) as w:
        assert w.complete_episodes == [0, 2] and [eid for eid, _ in w.discarded] == [1], (w.complete_episodes, w.discarded)
    assert len(lines) == 1 and "content sha256" in lines[0] and "records" in lines[0], lines
    assert check_dataset(tmp_path) == [], check_dataset(tmp_path)


def test_unlisted_folder_of_another_run_is_an_error(tmp_path):
    """An intact unlisted folder that records other generator parameters is neither registered nor
    deleted: opening the writer fails naming both parameter sets."""
    other, tmp_path = tmp_path / "other", tmp_path / "ds"
    write(tmp_path, [0])
    with EpisodeWriter(other, generator_params={"seed": 8, "fps": 30}, contact_sheet=False) as w:
        w.write_episode(1, labels=make_episode(3, seed=1)[0], images=make_episode(3, seed=1)[1])
    os.rename(other / "episodes" / "ep_000001", tmp_path / "episodes" / "ep_000001")
    with pytest.raises(DatasetError, match=r"ep_000001: written with generator parameters \{'fps': 30, 'seed': 8\}"):
        EpisodeWriter(tmp_path, generator_params=PARAMS)
    assert (tmp_path / "episodes" / "ep_000001" / "labels.npz").is_file(), "another run's folder must be left alone"
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    manifest["episodes"].append(_folder_entry(1, str(tmp_path / "episodes" / "ep_000001")))
    manifest["frame_count"] += 3
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    problems = [(p.file, p.what) for p in check_dataset(tmp_path)]
    assert len(problems) == 1 and problems[0][0] == "episodes/ep_000001/episode.json" \
        and "another run's episode" in problems[0][1], f"registered by hand, dataset-check should report it: {problems}"


def test_check_reports_registered_episodes_that_fail_their_own_digests(tmp_path):
    """An episode registered with a changed digit in episode.json, or with changed arrays, and the
    manifest's sha256 made to match (what an unchecked registration did): dataset-check reports it."""
    write(tmp_path, [0, 1])
    _change_digit(tmp_path / "episodes" / "ep_000000" / "episode.json", "seed", within="params")
    ep1 = tmp_path / "episodes" / "ep_000001"
    labels = dict(np.load(ep1 / "labels.npz"))
    labels["head_vertices"][1, 2, 0] += np.float32(1e-3)
    _savez(str(ep1 / "labels.npz"), labels, True)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    for entry in manifest["episodes"]:
        for name, info in entry["files"].items():
            full = tmp_path / entry["folder"] / name
            info.update(sha256=integrity.sha256_file(full), bytes=full.stat().st_size)
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    problems = {(p.file, p.what.split(" (")[0].split(" have ")[0]) for p in check_dataset(tmp_path)}
    want = {("episodes/ep_000000/episode.json", "does not match its own meta_sha256"),
            ("episodes/ep_000001/labels.npz", "the arrays of labels.npz and images.npz")}
    assert problems == want, f"problems {problems}, expected {want}"


# ------------------------------------------------------------------ the dataset digest comes from the arrays
def test_dataset_digest_is_of_the_arrays(generated, tmp_path):
    """dataset_digest: equal for an intact copy and for one stored without deflate (other file bytes,
    same arrays); different for a copy with one changed value though every stored checksum string is
    unchanged; a flipped byte in a member's data is a DatasetError naming the file."""
    src, damaged, _ = generated
    d = dataset_digest(src)
    metas = [json.loads((src / "episodes" / f"ep_{i:06d}" / "episode.json").read_text()) for i in range(3)]
    stored = hashlib.sha256("".join(f"{m['id']}:{m['params']['content_sha256']};" for m in metas).encode()).hexdigest()
    assert d == stored, "for intact episodes the digest equals the combination of their content_sha256"
    assert dataset_digest(_copy(src, tmp_path / "intact")) == d
    plain = _copy(src, tmp_path / "stored")
    for name in ("labels.npz", "images.npz"):
        path = plain / "episodes" / "ep_000000" / name
        before = path.read_bytes()
        _savez(str(path), dict(np.load(path)), False)
        assert path.read_bytes() != before, f"{name} stored without deflate should have other bytes"
    assert dataset_digest(plain) == d, "the digest must not depend on the npz containers"
    path = damaged / "episodes" / "ep_000002" / "labels.npz"
    labels = dict(np.load(path))
    labels["head_vertices"][0, 0, 1] += np.float32(1e-4)
    _savez(str(path), labels, True)
    assert dataset_digest(damaged) != d, "one changed value must change the digest"
    flipped = _copy(src, tmp_path / "flipped")
    path = flipped / "episodes" / "ep_000001" / "labels.npz"
    start, size = _member_data(path, "head_vertices.npy")
    _flip(path, start + size // 2)
    with pytest.raises(DatasetError, match=r"ep_000001: labels.npz cannot be read"):
        dataset_digest(flipped)


# ------------------------------------------------------------------ a truncated or lost manifest is rebuilt
def test_truncated_manifest_fails_in_one_line_then_repair_rebuilds_it(generated, capsys):
    """A manifest cut to half its bytes: dataset-check exits 1 with one stderr line naming --repair and
    --resume refuses the same way; dataset-check --repair rebuilds the same episode entries and
    generator parameters from the folders, checks clean, and --resume then keeps every episode."""
    src, root, generator = generated
    original = json.loads((src / "manifest.json").read_text())
    data = (root / "manifest.json").read_bytes()
    (root / "manifest.json").write_bytes(data[:len(data) // 2])
    rc, out, err = _check_command(capsys, root)
    assert rc == 1 and out == "" and len(err.splitlines()) == 1, f"rc {rc}, stdout {out!r}, stderr {err!r}"
    assert "unreadable manifest" in err and f"decafsim dataset-check --repair {root}" in err, err
    with pytest.raises(DatasetError, match="unreadable manifest .*dataset-check --repair"):
        _resume(root, generator)
    rc, out, err = _check_command(capsys, root, "--repair")
    n, frames = original["episode_count"], original["frame_count"]
    assert rc == 0 and f"manifest rebuilt with {n} episodes ({frames} frames)" in out and f"OK ({n} episodes" in out, \
        f"rc {rc}, stdout {out!r}, stderr {err!r}"
    repaired = json.loads((root / "manifest.json").read_text())
    assert repaired["episodes"] == original["episodes"], "the rebuilt entries differ from the original ones"
    assert repaired["generator"] == original["generator"], (repaired["generator"], original["generator"])
    result = _resume(root, generator)
    assert result.written == 0 and result.skipped == n and result.regenerated == (), result


def test_repair_of_a_lost_manifest_leaves_out_a_corrupt_folder(tmp_path):
    """No manifest, a stray .partial folder and one episode whose labels.npz fails to decode: repair
    deletes the .partial, lists the intact episodes with the generator parameters their episode.json
    records, and leaves the corrupt folder out, saying why."""
    write(tmp_path, [0, 1, 2])
    original = json.loads((tmp_path / "manifest.json").read_text())
    os.remove(tmp_path / "manifest.json")
    (tmp_path / "episodes" / "ep_000003.partial").mkdir()
    path = tmp_path / "episodes" / "ep_000001" / "labels.npz"
    start, size = _member_data(path, "hand_faces.npy")
    _flip(path, start + size // 2)
    with pytest.raises(DatasetError, match="no manifest beside the episodes/ folder; rebuild it .*--repair"):
        open_dataset(tmp_path)
    (problem,) = check_dataset(tmp_path)
    assert problem.file == "manifest.json" and "--repair" in problem.fix, problem
    lines = repair_manifest(tmp_path)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert [e["id"] for e in manifest["episodes"]] == [0, 2] and manifest["generator"] == PARAMS, manifest["generator"]
    assert manifest["episodes"] == [e for e in original["episodes"] if e["id"] != 1]
    assert any(line.startswith("episodes/ep_000003.partial:") and "deleted" in line for line in lines), lines
    assert any(line.startswith("episodes/ep_000001: labels.npz cannot be read") and "left out" in line for line in lines), lines
    assert not (tmp_path / "episodes" / "ep_000003.partial").exists()
    problems = check_dataset(tmp_path)
    assert [p.file for p in problems] == ["episodes/ep_000001"] and "not listed" in problems[0].what, problems


def test_repair_refuses_episodes_of_different_runs_and_foreign_manifests(tmp_path):
    """Intact episodes recording different generator parameters cannot share a rebuilt manifest; a
    manifest that parses but is of another version is not overwritten."""
    write(tmp_path, [0])
    with EpisodeWriter(tmp_path / "other", generator_params={"seed": 8}, contact_sheet=False) as w:
        w.write_episode(1, labels=make_episode(3, seed=1)[0], images=make_episode(3, seed=1)[1])
    os.rename(tmp_path / "other" / "episodes" / "ep_000001", tmp_path / "episodes" / "ep_000001")
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    os.remove(tmp_path / "manifest.json")
    with pytest.raises(DatasetError, match="episodes 0 and 1 record different generator parameters"):
        repair_manifest(tmp_path)
    assert not (tmp_path / "manifest.json").exists(), "a refused repair writes nothing"
    (tmp_path / "manifest.json").write_text(json.dumps(dict(manifest, version=99)))
    with pytest.raises(DatasetError, match="format version 99"):
        repair_manifest(tmp_path)
    assert json.loads((tmp_path / "manifest.json").read_text())["version"] == 99
    with pytest.raises(DatasetError, match="no episodes/ folder"):
        repair_manifest(tmp_path / "other" / "nothing")
