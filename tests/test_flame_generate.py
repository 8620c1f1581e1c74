"""decafsim generate --head-model FLAME.pkl --hand-model MANO_RIGHT.pkl: synthetic episodes in the user's topologies;
decafsim fit on a Decaf release with its FLAME and MANO files.

The model files are written in FLAME's and MANO's pickle formats (chumpy-like arrays) on decimated copies of
decafsim's head (~2,000 vertices, 300 + 100 random smooth bases) and hand (~750 vertices), other topologies than
decafsim's own (tests/flame_models.py). Checked: the dataset's vertex counts and faces are the files',
dataset-check passes, the stiffness the episodes use is step 1's map of the FLAME file, the manifest records the
files, and the undeformed head of a neutral episode is R (v - J0) + J0 + t of the file's template and first 12
identity bases, computed here by hand.
"""

import hashlib
import json

import numpy as np
import pytest

from decafsim.assets import default_hand, default_head
from decafsim.data.episode import SimConfig
from flame_models import write_models

pytest.importorskip("fast_simplification", reason="decimates the fake FLAME / MANO meshes")

CFG = SimConfig(frames=3, fps=30.0, resolution=32, crop_size=16, substeps=2, iterations=2)
ARGS = ["--episodes", "2", "--seed", "5", "--frames", "3", "--resolution", "32", "--crop-size", "16", "--substeps", "2",
        "--iterations", "2", "--no-contact-sheet", "--quiet"]


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    return write_models(tmp_path_factory.mktemp("models"))


@pytest.fixture(scope="module")
def dataset(models, tmp_path_factory):
    from decafsim.commands.generate import main

    flame, mano = models
    out = tmp_path_factory.mktemp("gen") / "flame"
    assert main(["--out", str(out), *ARGS, "--head-model", str(flame), "--hand-model", str(mano)]) == 0
    return out


def test_episodes_are_in_the_topologies_of_the_model_files(models, dataset):
    """Head and hand vertex counts, faces, landmarks and contacts follow the FLAME and MANO files."""
    from decafsim.data.dataset import open as open_dataset
    from decafsim.io.flame import read_flame
    from decafsim.io.mano import read_mano

    flame, mano = (read_flame(p) for p in models)
    nh, nk = len(flame["v_template"]), len(mano["v_template"])
    assert nh != default_head().vertex_count and nk != default_hand().vertex_count, "fakes must differ from decafsim's own"
    episodes = list(open_dataset(dataset))
    assert len(episodes) == 2
    touched = 0
    for ep in episodes:
        L = ep.labels
        assert np.array_equal(L["head_faces"], flame["f"].astype(np.int32)), f"episode {ep.id}: head faces are not FLAME's"
        assert np.array_equal(L["hand_faces"], mano["f"].astype(np.int32)), f"episode {ep.id}: hand faces are not MANO's"
        for name, count in (("head_vertices", nh), ("head_rest", nh), ("head_contact", nh), ("head_signed_distance", nh),
                            ("hand_vertices", nk), ("hand_contact", nk), ("hand_signed_distance", nk)):
            assert L[name].shape[:2] == (CFG.frames, count), f"episode {ep.id}: {name} {L[name].shape}, want {count} vertices"
        lm = L["face_landmark_indices"]
        assert lm.shape == (68,) and 0 <= lm.min() and lm.max() < nh
        face = np.abs(L["face_joints3d"] - L["head_vertices"][:, lm]).max()
        assert face < 1e-6, f"episode {ep.id}: face joints are {face:.3g} m off the FLAME vertices they name"
        touched += int(L["head_contact"].any())
    assert touched >= 1, "no episode has a head contact"


def test_dataset_check_passes_and_the_manifest_names_the_files(models, dataset, capsys):
    from decafsim import cli

    rc = cli.main(["dataset-check", str(dataset)])
    out = capsys.readouterr()
    assert rc == 0, f"dataset-check exit {rc}: {out.out} {out.err}"
    generator = json.loads((dataset / "manifest.json").read_text())["generator"]
    for key, path in zip(("head_model", "hand_model"), models):
        want = hashlib.sha256(path.read_bytes()).hexdigest()
        assert generator["models"][key] == {"path": str(path), "sha256": want}, generator


def test_the_episodes_use_the_flame_stiffness_of_step_1(models, dataset):
    """The runner's map is decafsim stiffness --head-model's map of the same file."""
    import decafsim.data.generate as g
    from decafsim.io import UserModels, flame_stiffness

    flame, mano = models
    runner = g._runner(CFG, 1, "cpu", "right", UserModels.from_paths(flame, mano))  # memoised by the generate run
    want = flame_stiffness(flame, device="cpu")
    assert np.array_equal(runner.stiffness.stiffness, want.stiffness)
    assert np.array_equal(runner.stiffness.edge_stiffness, want.edge_stiffness)


def test_the_undeformed_head_is_the_flame_template_posed_by_hand(models, dataset):
    """Episode 0 (neutral, jaw closed): head_rest[t] = R(r_t) (v - J0) + J0 + t_t with v = template + the first 12
    identity bases x the episode's coefficients and J0 = the file's root joint regressor x template."""
    from decafsim.data.dataset import open as open_dataset
    from decafsim.io.flame import read_flame
    from decafsim.assets.head_model import axis_angle_to_matrix

    data = read_flame(models[0])
    ep = next(e for e in open_dataset(dataset) if e.id == 0)
    L = ep.labels
    assert np.all(L["head_param_jaw"] == 0.0) and np.all(L["head_param_expression"] == 0.0), "episode 0 should be neutral"
    beta = L["head_param_shape"][0].astype(np.float64)
    assert beta.shape == (12,) and np.abs(beta).max() > 0.1
    v = data["v_template"] + np.einsum("vck,k->vc", np.asarray(data["shapedirs"], np.float64)[:, :, :12], beta)
    J0 = data["J_regressor"][0] @ data["v_template"]
    for t in range(CFG.frames):
        R = axis_angle_to_matrix(L["head_param_rotation"][t])
        want = (v - J0) @ R.T + J0 + L["head_param_translation"][t]
        err = np.abs(L["head_rest"][t] - want).max()
        assert err < 2e-6, f"frame {t}: head_rest is {err:.3g} m from the FLAME template posed by hand"


def test_errors_say_what_to_do(models, tmp_path, capsys):
    """A left --hand with a right MANO file, and --skull without --head-model, fail with one line."""
    from decafsim.commands.generate import main

    flame, mano = models
    assert main(["--out", str(tmp_path / "a"), *ARGS, "--hand", "left", "--hand-model", str(mano)]) == 1
    err = capsys.readouterr().err.strip()
    assert "right MANO hand" in err and "--hand right" in err and len(err.splitlines()) == 1, err
    assert main(["--out", str(tmp_path / "b"), *ARGS, "--skull", str(flame)]) == 1
    err = capsys.readouterr().err.strip()
    assert "--head-model" in err and len(err.splitlines()) == 1, err


def test_fit_on_a_release_uses_its_flame_and_mano(tmp_path_factory, tmp_path):
    """decafsim fit on a Decaf release folder (tests/decaf_replica.py) fits the release's FLAME (identity
    components 0..99, expression 300..349) and MANO, not decafsim's head."""
    pytest.importorskip("av", reason="the release replica needs PyAV (decafsim[decaf])")
    from decaf_replica import mano_arrays, write_replica

    from decafsim import cli
    from decafsim.io.decaf import episode_models, open_release

    root, written = write_replica(tmp_path_factory.mktemp("decaf") / "DecafDataset")
    out = tmp_path / "fit"
    assert cli.main(["--quiet", "fit", str(root / "test"), "--out", str(out), "--iterations", "2", "--no-plot",
                     "--init", "keypoints"]) == 0
    doc = json.loads((out / "fit.json").read_text())
    assert np.shape(doc["params"]["head_shape"]) == (100,), np.shape(doc["params"]["head_shape"])
    assert np.shape(doc["params"]["head_expression"])[1:] == (50,), np.shape(doc["params"]["head_expression"])
    episode = open_release(root / "test", cache_dir=tmp_path / "crops", progress=False).episode(0)
    models = episode_models(episode, "right")
    head, hand = models.head, models.hand
    assert models.topology == "flame" and models.scored.all() and models.no_deformation.sum() == 2, models
    flame = written["flame"]
    dirs = np.asarray(flame["shapedirs"].x, np.float64)
    rng = np.random.default_rng(1)
    beta, psi = rng.normal(size=100), rng.normal(size=50)
    want = flame["v_template"] + dirs[:, :, :100] @ beta + dirs[:, :, 300:350] @ psi
    err = np.abs(head(beta, psi) - want).max()
    assert err < 1e-6, f"the fit's FLAME at rest is {err:.3g} m from v_template + identity 0..99 + expression 300..349"
    assert hand.vertex_count == len(mano_arrays(np.random.default_rng(0))["v_template"])
