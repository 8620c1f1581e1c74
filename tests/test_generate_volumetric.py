"""`decafsim generate --volumetric`: the skull-backed tet head in data generation (decafsim.data.volumetric_episode).

Batched = one at a time (bitwise on the CPU), the dataset passes dataset-check, the hand dents the skin, the rest
shapes keep every tet's volume positive, and the combinations that do not apply are one-line errors.
"""

import numpy as np
import pytest

from decafsim.data.actions import sample_episode
from decafsim.data.episode import SimConfig
from decafsim.errors import DatasetError, SceneError

# tiny settings: few frames, small images, a cheap solver
CFG = SimConfig(frames=4, fps=30.0, resolution=32, crop_size=16, substeps=2, iterations=2, volumetric=True)
SEED = 11


@pytest.fixture(scope="module")
def runner():
    from decafsim.data.volumetric_episode import VolumetricEpisodeRunner

    return VolumetricEpisodeRunner(SimConfig(frames=8, fps=30.0, resolution=32, crop_size=16, substeps=4, iterations=4,
                                             volumetric=True), batch_size=1, device="cpu")


@pytest.fixture(scope="module")
def one_at_a_time(tmp_path_factory):
    from decafsim.data.generate import generate

    out = tmp_path_factory.mktemp("vol") / "batch1"
    r = generate(out, episodes=2, seed=SEED, config=CFG, workers=1, device="cpu", batch_size=1, progress=False,
                 contact_sheet=False)
    assert r.written == 2 and r.frames == 2 * CFG.frames, r
    return out


def test_batch_of_two_gives_the_one_at_a_time_dataset_and_it_passes_dataset_check(one_at_a_time, tmp_path):
    """The CPU schedule (SEQUENTIAL: one thread per scene, its own nodes only) makes batching bitwise neutral: the
    same dataset digest with batch 1 and 2; the episodes have the surface schema and pass dataset-check."""
    from decafsim.data.dataset import check_dataset, open as open_dataset
    from decafsim.data.dataset.format import IMAGES, schema_problems
    from decafsim.data.generate import dataset_digest, generate

    out = tmp_path / "batch2"
    generate(out, episodes=2, seed=SEED, config=CFG, workers=1, device="cpu", batch_size=2, progress=False,
             contact_sheet=False)
    assert dataset_digest(out) == dataset_digest(one_at_a_time)
    assert check_dataset(one_at_a_time) == [], check_dataset(one_at_a_time)
    for ep in open_dataset(one_at_a_time):
        images = {k: ep.images(k) for k in IMAGES}
        assert schema_problems(dict(ep.labels.items()), images) == []
        assert ep.meta["params"]["sim"]["volumetric"] is True
        assert ep.meta["params"]["volumetric_rest"]["min_volume_ratio"] > 0.0


def test_two_worker_processes_give_the_single_process_dataset(one_at_a_time, tmp_path):
    """Spawned workers (one BLAS thread each, decafsim.data.generate.WORKER_BLAS_THREADS) compute the same rest
    shapes as this process: the rest-shape maths avoids BLAS calls, whose sums change with the thread count."""
    from decafsim.data.generate import dataset_digest, generate

    out = tmp_path / "workers2"
    generate(out, episodes=2, seed=SEED, config=CFG, workers=2, device="cpu", batch_size=1, progress=False,
             contact_sheet=False)
    assert dataset_digest(out) == dataset_digest(one_at_a_time)


def test_the_hand_dents_the_skin_and_the_rest_stays_put(runner):
    """Before contact the skin is the reference (to 1e-8 m: float32 rounding of resting tets); at the deepest
    reference penetration the skin yields > 1 mm; 80 mm and more from the contact point it stays within 0.02 mm
    (elastic tissue carries a decaying displacement, where the surface head's tracking springs cut it off)."""
    from decafsim.data.reference import capsule_distance

    ref = runner.references([sample_episode(SEED, 1)])[0]  # poke_cheek_pointing
    q = runner.simulate([ref])[0]
    disp = np.linalg.norm(q - ref.head_canonical[None], axis=2)
    pen = []
    for f in range(ref.frame_count):
        R, t = ref.head_to_world_R[f], ref.head_to_world_t[f]
        a, b = (ref.capsule_a[f] - t) @ R, (ref.capsule_b[f] - t) @ R
        pen.append(-capsule_distance(ref.head_canonical, a, b, ref.capsule_radius[f]).min())
    pen = np.array(pen)
    free = np.flatnonzero(np.maximum.accumulate(pen) < -0.002)
    assert len(free) >= 1 and disp[free].max() < 1e-8, f"displacement before contact: {disp[free].max(axis=1)} m"
    f = int(np.argmax(pen))
    assert pen[f] > 0.003, f"reference penetration {np.round(pen * 1e3, 1)} mm"
    assert disp[f].max() > 1e-3, f"deepest displacement {disp[f].max() * 1e3:.3f} mm at the contact frame"
    far = np.linalg.norm(ref.head_canonical - ref.head_canonical[ref.target_vertex], axis=1) > 0.08
    assert disp[f][far].max() < 2e-5, f"{disp[f][far].max() * 1e3:.4f} mm of displacement 80 mm from the contact"
    assert np.isfinite(q).all()


def test_rest_extension_keeps_every_tet_positive_over_50_head_shapes(runner):
    """50 episodes' skins (identities, expressions, jaws of sample_episode; 16 of them open-mouthed, whose skin
    folds under the chin): every tet keeps a positive volume (the untangling's aim is UNTANGLE_RATIO), the skin is
    embedded exactly in the moved tets, and a mirrored skin (every tet inverted) is a one-line SceneError."""
    from decafsim.data.reference import build_reference
    from decafsim.sim.volumetric_rest import UNTANGLE_RATIO

    ext = runner.extension
    rng = np.random.default_rng(5)
    ratios, opened = [], 0
    for i in rng.choice(240, size=50, replace=False):
        p = sample_episode(int(rng.integers(1 << 30)), int(i))
        opened += p.expression == "open_mouth"
        V = build_reference(p, runner.head, runner.hand, frames=1, fps=30.0).head_canonical
        rest = ext.rest(V)
        ratios.append(rest.min_volume_ratio)
        corners = rest.nodes[ext.tets[rest.skin_tet]]
        err = np.abs(np.einsum("sk,skd->sd", rest.skin_weights, corners) - V).max()
        assert err < 1e-9, f"episode {i}: the embedded rest skin is {err} m off the skin"
    assert opened >= 10, opened
    assert min(ratios) > 0.0 and min(ratios) >= 0.5 * UNTANGLE_RATIO, f"smallest tet volume ratio {min(ratios):.4f}"
    mirrored = runner.head.V * np.array([-1.0, 1.0, 1.0])
    with pytest.raises(SceneError, match="inverts tet") as exc:
        ext.rest(mirrored, name="the mirrored head")
    assert "\n" not in str(exc.value) and "the mirrored head" in str(exc.value)


def test_set_volumetric_rest_matches_a_model_built_on_that_shape(runner):
    """What set_volumetric_rest writes for a scene (Dm^-1, volumes, lumped masses, skin embedding) equals the
    ModelVolumetric built from a VolumetricHead on that rest shape."""
    from decafsim.sim.volumetric import VolumetricBuilder, VolumetricHead
    from decafsim.sim.volumetric_rest import set_volumetric_rest

    ref = runner.references([sample_episode(SEED, 9)])[0]  # open mouth: untangled
    rest = runner.extension.rest(ref.head_canonical)
    set_volumetric_rest(runner.model, [rest])
    h = runner.volumetric_head
    own = VolumetricHead.from_tets(rest.nodes.astype(np.float32), h.tets, kinematic=h.kinematic, skin_V=ref.head_canonical,
                                   skin_F=h.skin_F, skin_tet=rest.skin_tet, skin_weights=rest.skin_weights,
                                   youngs_modulus=h.youngs_modulus)
    b = VolumetricBuilder()
    b.add_head(own)
    want = b.finalize(device="cpu")
    m = runner.model
    for name, tol in (("rest_q", 0.0), ("dm_inv", 1e-3), ("rest_volume", 1e-15), ("inv_mass", 1e-3), ("split_inv_mass", 1e-3),
                      ("skin_nodes", 0), ("skin_weights", 0.0), ("tet_mu", 0.0)):
        got, exp = getattr(m, name).numpy(), getattr(want, name).numpy()
        err = np.abs(got.astype(np.float64) - exp).max()
        assert err <= tol * max(np.abs(exp).max(), 1.0), f"{name}: max |diff| {err}"
    with pytest.raises(SceneError, match="rest shapes for 1 scenes"):
        set_volumetric_rest(m, [rest, rest])


def test_combinations_that_do_not_apply_are_one_line_errors(one_at_a_time, tmp_path, capsys):
    """--volumetric with --head-model: a one-line error before anything runs; resuming a volumetric dataset
    as a surface one is refused (the generator parameters record volumetric); surface runs keep their
    generator parameters (no volumetric key)."""
    from decafsim.commands import generate as cmd
    from decafsim.data.generate import generate, generator_params

    flame = tmp_path / "generic_model.pkl"
    flame.write_bytes(b"not read")
    rc = cmd.main(["--out", str(tmp_path / "x"), "--episodes", "1", "--volumetric", "--head-model", str(flame), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and "--volumetric" in err and "--head-model" in err and "\n" not in err, err
    assert not (tmp_path / "x").exists()
    surface = SimConfig(**{k: v for k, v in CFG.to_dict().items() if k != "volumetric"})
    with pytest.raises(DatasetError):
        generate(one_at_a_time, episodes=2, seed=SEED, config=surface, resume=True, progress=False)
    assert "volumetric" not in generator_params(SEED, surface)["sim"]
    assert generator_params(SEED, CFG)["sim"]["volumetric"] is True
    with pytest.raises(SceneError, match="volumetric must be True or False"):
        SimConfig(volumetric="yes")


def test_bench_generate_volumetric_cpu_dry_run(tmp_path):
    """benchmarks/bench_generate.py --volumetric with tiny settings: one generate record and one stages record,
    both saying head volumetric."""
    import importlib.util
    import json
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_generate.py"
    spec = importlib.util.spec_from_file_location("bench_generate", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    out = tmp_path / "bench.json"
    assert bench.main(["--volumetric", "--workers", "1", "--episodes", "1", "--frames", "2", "--resolution", "16",
                       "--solver", "1x1", "--stages", "--json", str(out)]) == 0
    records = json.loads(out.read_text())["records"]
    assert [r["case"] for r in records] == ["generate", "stages"] and all(r["head"] == "volumetric" for r in records)
    assert all(r["frames_per_s"] > 0 for r in records)
