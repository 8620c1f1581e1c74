"""Scene files: parsing, defaults, errors, and the depth profile of the hand."""

import json
from pathlib import Path

import numpy as np
import pytest

from decafsim.errors import SceneError
from decafsim.sim.scenario import DEMO_SCENARIO, depth_profile, load_scenario, scenario_from_dict

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def test_depth_profile_hits_keys_and_is_smooth():
    keys = [[0, -0.02], [25, 0.015], [49, -0.02]]
    d = depth_profile(keys, 50)
    assert d.shape == (50,)
    for f, z in keys:
        assert d[f] == pytest.approx(z, abs=1e-12), f"depth at key frame {f} is {d[f]}, expected {z}"
    # monotone up to the deepest key, monotone down after it
    assert np.all(np.diff(d[:26]) >= 0), f"depth not monotone on the way in: {np.diff(d[:26]).min()}"
    assert np.all(np.diff(d[25:]) <= 0), f"depth not monotone on the way out: {np.diff(d[25:]).max()}"
    # smoothstep: zero slope at the keys (first step much smaller than the middle step)
    assert abs(d[1] - d[0]) < 0.2 * abs(d[13] - d[12]), f"no ease-in: first step {d[1]-d[0]}, middle {d[13]-d[12]}"


def test_depth_profile_holds_outside_keys():
    d = depth_profile([[5, 0.01], [10, 0.0]], 15)
    assert np.all(d[:6] == 0.01) and np.all(d[10:] == 0.0), d


def test_demo_defaults_are_the_main_job():
    s = scenario_from_dict({}, where="t")
    assert (s.fps, s.frames) == (50.0, 50)
    assert s.hand["target"] == "left_cheek" and s.hand["finger"] == "index"
    assert s.depths().max() == pytest.approx(0.015), s.depths().max()
    assert (s.solver["substeps"], s.solver["iterations"], s.solver["schedule"]) == (10, 10, "auto")
    assert s.dt == pytest.approx(0.02)


@pytest.mark.parametrize(
    "data, needle",
    [
        ({"fsp": 50}, "unknown key 'fsp'"),
        ({"solver": {"substep": 3}}, "unknown key(s) ['substep']"),
        ({"solver": {"method": "jacobi"}}, "solver.method is now solver.schedule"),
        ({"solver": {"schedule": "newton"}}, "solver.schedule must be one of auto, sequential"),
        ({"solver": {"schedule": 3}}, "solver.schedule must be one of"),
        ({"solver": {"dynamics": "euler"}}, "solver.dynamics must be one of xpbd, xpbd_warm, implicit"),
        ({"solver": {"dynamics": "xpbd_warm"}, "head": {"volumetric": True}}, "steps the surface head only"),
        ({"solver": {"dynamics": "implicit"}, "head": {"volumetric": True}}, "steps the surface head only"),
        ({"stiffness": {"kind": "soft"}}, "stiffness.kind"),
        ({"stiffness": {"kind": "file"}}, "stiffness.path"),
        ({"hand": {"keyframes": [[0, 15.0]]}}, "metres, not millimetres"),
        ({"hand": {"keyframes": "deep"}}, "keyframes"),
        ({"hand": {"side": "middle"}}, "hand.side"),
        ({"fps": 0}, "'fps' = 0.0 is outside"),
        ({"frames": "many"}, "'frames' must be a int"),
        ([1, 2], "mapping at the top level"),
    ],
)
def test_bad_scene_is_a_scene_error(data, needle):
    with pytest.raises(SceneError) as err:
        scenario_from_dict(data, where="bad.yaml")
    assert needle in str(err.value) and "bad.yaml" in str(err.value), str(err.value)


@pytest.mark.parametrize("given, want", [("jacobi", "jacobi"), ("Block", "block"), ("AUTO", "auto")])
def test_solver_schedule_is_a_schedule_name_in_any_case(given, want):
    """solver.schedule takes a decafsim.solvers.Schedule name in any case and keeps it lower-case."""
    assert scenario_from_dict({"solver": {"schedule": given}}, where="t").solver["schedule"] == want


def test_load_yaml_and_json(tmp_path):
    y = tmp_path / "s.yaml"
    y.write_text("frames: 7\nhand: {target: forehead}\n")
    s = load_scenario(y)
    assert s.frames == 7 and s.hand["target"] == "forehead" and s.base_dir == tmp_path
    j = tmp_path / "s.json"
    j.write_text(json.dumps({"solver": {"iterations": 3}}))
    assert load_scenario(j).solver["iterations"] == 3
    assert load_scenario(j).solver["substeps"] == DEMO_SCENARIO["solver"]["substeps"]


def test_load_errors_name_the_file(tmp_path):
    with pytest.raises(SceneError, match="does not exist"):
        load_scenario(tmp_path / "missing.yaml")
    bad = tmp_path / "broken.yaml"
    bad.write_text("frames: [1, 2\n")
    with pytest.raises(SceneError, match="broken.yaml could not be parsed"):
        load_scenario(bad)
    txt = tmp_path / "scene.txt"
    txt.write_text("{}")
    with pytest.raises(SceneError, match="unknown extension"):
        load_scenario(txt)


@pytest.mark.parametrize("path", sorted(EXAMPLES.glob("*.yaml")) + sorted(EXAMPLES.glob("*.json")), ids=lambda p: p.name)
def test_examples_parse(path):
    s = load_scenario(path)
    assert s.frames >= 1 and len(s.hand["keyframes"]) >= 1
