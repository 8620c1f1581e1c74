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
