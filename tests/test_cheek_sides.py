"""Cheek sides: drawn per episode, or alternating per 24 episodes so that 48 cover Table 1 on both sides."""

import dataclasses
import json
import os

import pytest

from decafsim.data.actions import ACTIONS, EXPRESSIONS, alternate_side, sample_episode
from decafsim.data.episode import SimConfig
from decafsim.errors import SceneError


def _key(p):
    return p.action, p.expression, p.side


@pytest.mark.parametrize("start", [0, 24, 240])
def test_alternate_sides_cover_every_combination_in_48_episodes(start):
    keys = [_key(sample_episode(7, i, side=alternate_side(i))) for i in range(start, start + 48)]
    want = {(a, e, s) for a in ACTIONS for e in EXPRESSIONS for s in (-1, 1)}
    assert len(set(keys)) == 48 and set(keys) == want, f"{len(set(keys))} distinct of 48: missing {sorted(want - set(keys))}"


def test_alternate_side_pattern():
    assert [alternate_side(i) for i in (0, 23, 24, 47, 48, 71, 72)] == [1, 1, -1, -1, 1, 1, -1]


def test_forcing_the_side_changes_nothing_else():
    for i in range(30):
        drawn = dataclasses.asdict(sample_episode(3, i))
        for side in (-1, 1):
            forced = dataclasses.asdict(sample_episode(3, i, side=side))
            assert forced.pop("side") == side
            assert {k: v for k, v in drawn.items() if k != "side"} == forced, f"episode {i}, side {side}"


def test_bad_side_and_setting_are_one_line_errors():
    with pytest.raises(SceneError, match="side is 0"):
        sample_episode(0, 0, side=0)
    with pytest.raises(SceneError, match="cheek_sides must be one of"):
        SimConfig(cheek_sides="left")


def test_recorded_only_when_alternate():
    assert "cheek_sides" not in SimConfig().to_dict()  # generator parameters of existing runs are unchanged
    assert SimConfig(cheek_sides="alternate").to_dict()["cheek_sides"] == "alternate"


def test_generate_records_and_applies_alternate_sides(tmp_path):
    from decafsim.data.generate import generate

    cfg = SimConfig(frames=2, fps=30.0, resolution=32, crop_size=16, substeps=1, iterations=1, cheek_sides="alternate")
    out = tmp_path / "ds"
    generate(out, episodes=1, seed=5, config=cfg, progress=False, contact_sheet=False)
    with open(os.path.join(out, "manifest.json")) as f:
        manifest = json.load(f)
    assert manifest["generator"]["sim"]["cheek_sides"] == "alternate"
    import decafsim.data.dataset

    ep = decafsim.data.dataset.open(out).episode(0)
    params = ep.meta["params"]["params"]  # the sampled EpisodeParams
    assert params["side"] == 1, f"episode 0 side {params['side']}, alternate_side(0) = 1"
    drawn = sample_episode(5, 0)
    assert params["depth"] == drawn.depth and params["action"] == drawn.action


def test_cli_passes_cheek_sides():
    from decafsim.cli import build_parser

    args = build_parser().parse_args(["generate", "--out", "x", "--episodes", "1", "--cheek-sides", "alternate"])
    assert args.cheek_sides == "alternate"


def test_paper_style_split_covers_table_1_with_48_test_episodes(tmp_path):
    from decafsim.learning.benchmark import PRESETS
    from decafsim.learning.benchmark_data import make_split

    preset = dataclasses.replace(PRESETS["smoke"], name="coverage", full_coverage=True, train_episodes=1, test_episodes=48,
                                 max_test_episodes=48, frames=1, resolution=32, crop_size=16, sim_substeps=1,
                                 sim_iterations=1)
    split = make_split(tmp_path / "bench", preset, progress=False)
    cov = split.coverage
    assert cov["covered"] == cov["combinations"] == 48 and not cov["missing"], cov
    assert len(split.test_episodes) == 48, f"{len(split.test_episodes)} test episodes"


def test_split_generated_in_worker_processes_is_the_one_process_split(tmp_path, monkeypatch):
    """The benchmark's split with 2 generator processes (the right-hand episodes; the left ones in the driver) writes
    the same episodes, arrays and split as one process."""
    import decafsim.data.generate as gen
    from decafsim.data.generate import dataset_digest
    from decafsim.learning.benchmark import PRESETS
    from decafsim.learning.benchmark_data import make_split

    calls, generate = [], gen.generate
    monkeypatch.setattr(gen, "generate", lambda *a, **kw: calls.append(kw["workers"]) or generate(*a, **kw))
    preset = dataclasses.replace(PRESETS["smoke"], name="workers", train_episodes=4, test_episodes=2, frames=2,
                                 resolution=32, crop_size=16, sim_substeps=1, sim_iterations=1)
    splits = {w: make_split(tmp_path / f"w{w}", preset, progress=False, workers=w) for w in (1, 2)}
    # (train, test) per run: one process each; then 2 for the 2 right-hand training episodes, 1 for the one test one
    assert calls == [1, 1, 2, 1], f"generator processes per call: {calls}"
    for side in ("train", "test"):
        digests = {w: dataset_digest(tmp_path / f"w{w}" / "data" / side) for w in splits}
        assert digests[1] == digests[2], f"{side}: {digests}"
    same = {k: [getattr(s, k) for s in splits.values()] for k in ("train_episodes", "test_episodes", "test_ids",
                                                                  "coverage")}
    assert all(a == b for a, b in same.values()), same
    sides = splits[2].coverage["train_hand_sides"]
    assert sides == {"right": 2, "left": 2}, f"{sides}: the two workers must have had right-hand episodes to write"
