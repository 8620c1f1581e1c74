"""`decafsim usd-check`: every file decafsim writes passes; each check catches a deliberately broken file."""

import argparse
import json
import subprocess
import sys

import numpy as np
import pytest

from decafsim.commands import usd_check
from decafsim.errors import MissingDependencyError, UsdError
from decafsim.usd import _asset_validator, check_stage, write_recording
from decafsim.usd._synthetic import synthetic_recording

pytest.importorskip("pxr")
from pxr import Sdf, Usd, UsdGeom, Vt  # noqa: E402


def _run(argv):
    parser = argparse.ArgumentParser()
    usd_check.add_arguments(parser)
    return usd_check.run(parser.parse_args(argv))


needs_asset_validator = pytest.mark.skipif(
    _asset_validator.load() is None, reason=_asset_validator.unavailable_reason() or "installed")


def _single(tmp_path, name="s.usdc", **kwargs):
    rec = synthetic_recording(frame_count=4, **kwargs)
    (path,) = write_recording(rec, tmp_path / name, layout="single")
    return path, rec


def _errors(path, check=None, **kwargs):
    return [i for i in check_stage(path, **kwargs) if i.severity == "error" and (check is None or i.check == check)]


def _by_design(issues):
    """The infos NVIDIA's IndexedPrimvarChecker gives for the primvars decafsim writes unindexed on purpose."""
    return [i for i in issues if i.severity == "info" and i.check.startswith("assetValidator:IndexedPrimvarChecker")
            and i.where.split(":", 1)[1] in _asset_validator.UNINDEXED_BY_DESIGN]


@pytest.mark.parametrize(
    "name,layout,options",
    [
        ("a.usda", "split", {}),
        ("b.usdc", "single", {"color_by": "stiffness"}),
        ("c.usdc", "single", {"color_by": "contact"}),
        ("d.usdz", "single", {}),
        ("e.usd", "single", {"start_frame": 1001}),
    ],
)
def test_written_files_pass(tmp_path, name, layout, options, capsys):
    """Pass every layout and option set decafsim writes, with no error and no warning."""
    rec = synthetic_recording(frame_count=3, start_frame=1, moving_rest=layout == "split")
    paths = write_recording(rec, tmp_path / name, layout=layout, **options)
    issues = check_stage(paths[0])
    assert issues == _by_design(issues), "\n".join(map(str, issues))
    assert _run(["--strict", str(paths[0])]) == 0
    out = capsys.readouterr().out
    assert f"ok (0 errors, 0 warnings, {len(issues)} infos)" in out, out


# what each decafsim command hands write_recording (decafsim/commands/_outputs.py, generate.py, commands/tune.py)
STAGE_KINDS = {
    "demo": ({"start_frame": 1}, {"params": {"scenario": {"frames": 4}, "stiffness_kind": "ssd", "volumetric": False}}),
    "simulate": ({"start_frame": 1, "with_camera": False}, {"color_by": "stiffness", "params": {"stiffness_kind": "ssd"}}),
    "simulate-volumetric": ({"start_frame": 1, "with_camera": False}, {"params": {"volumetric": True}}),
    "generate-episode": ({"start_frame": 1, "moving_rest": True, "with_skull": False},
                         {"params": {"episode": 3, "action": "poke", "expression": None, "seed": 7}}),
    "tune-fitted": ({}, {"color_by": "stiffness"}),
    "single-usdc-contact": ({"frame_count": 6}, {"layout": "single", "color_by": "contact"}),
    "single-usdz": ({}, {"layout": "single"}),
}


@needs_asset_validator
@pytest.mark.parametrize("kind", sorted(STAGE_KINDS))
def test_nvidia_asset_validator_passes_every_stage_kind(tmp_path, kind):
    """Run NVIDIA's asset validator on each kind of stage decafsim writes: no error, no warning."""
    rec_options, write_options = STAGE_KINDS[kind]
    rec = synthetic_recording(**{"frame_count": 4, **rec_options})
    if kind == "generate-episode":
        rec.stiffness[:] = 0.0  # decafsim.usd.write_episode's fallback when the head is not the embedded one
    suffix = {"single-usdc-contact": ".usdc", "single-usdz": ".usdz"}.get(kind, ".usda")
    paths = write_recording(rec, tmp_path / f"{kind}{suffix}", **write_options)
    issues = [i for i in check_stage(paths[0], asset_validator=True) if i.check.startswith("assetValidator:")]
    listing = "\n".join(map(str, issues))
    assert not [i for i in issues if i.severity in ("error", "warning")], f"{kind}:\n{listing}"
    assert issues == _by_design(issues), f"{kind}: unexpected infos:\n{listing}"


@needs_asset_validator
def test_nvidia_asset_validator_catches_points_only_time_sampled(tmp_path):
    """Report NormalsValidChecker errors for a mesh whose points have no default-time value (the old writer's stage)."""
    path, rec = _single(tmp_path)
    stage = Usd.Stage.Open(str(path))
    for prim in ("/World/Head", "/World/Hand"):
        UsdGeom.Mesh(stage.GetPrimAtPath(prim)).GetPointsAttr().ClearDefault()
    stage.Save()
    errs = [e for e in _errors(path) if e.check.startswith("assetValidator:NormalsValidChecker")]
    assert {e.where.split(":")[-1] for e in errs} == {"/World/Head", "/World/Hand"}, errs
    assert f"normals have {rec.vertex_count} elements but expected 0" in errs[0].message, errs[0]
    assert _errors(path, asset_validator=False) == [], "decafsim's own checks accept points sampled only"


@needs_asset_validator
@pytest.mark.parametrize("name,options,rule", [("t.usda", {}, "UsdAsciiPerformanceChecker"),
                                                ("n.usdc", {"normals": False}, "NormalsExistChecker")])
def test_documented_nvidia_failures(tmp_path, name, options, rule):
    """Fail only the documented NVIDIA rule for a single text .usda (debugging layout) and for normals=False."""
    rec = synthetic_recording(frame_count=5)
    (path,) = write_recording(rec, tmp_path / name, layout="single", **options)
    errs = _errors(path)
    assert errs and {e.check.split("(")[0] for e in errs} == {f"assetValidator:{rule}"}, "\n".join(map(str, errs))
    assert _errors(path, asset_validator=False) == []


@needs_asset_validator
def test_indexing_hint_stays_a_warning_on_foreign_stages(tmp_path):
    """Keep NVIDIA's IndexedPrimvarChecker warnings as warnings on a stage decafsim did not write."""
    path, _ = _single(tmp_path)
    stage = Usd.Stage.Open(str(path))
    stage.GetPrimAtPath("/World").RemoveProperty("decafsim:version")
    stage.Save()
    hints = [i for i in check_stage(path) if i.check.startswith("assetValidator:IndexedPrimvarChecker")]
    assert hints and all(i.severity == "warning" for i in hints), hints
    assert not any("on purpose" in i.message for i in hints), hints


def test_without_the_nvidia_validator(tmp_path, monkeypatch, capsys):
    """Say in one stderr line that NVIDIA's validator was not run and how to install it; still check the file."""
    path, _ = _single(tmp_path)
    monkeypatch.setitem(_asset_validator._STATE, "tried", True)
    monkeypatch.setitem(_asset_validator._STATE, "module", None)
    monkeypatch.setitem(_asset_validator._STATE, "reason", "it is not installed")
    assert _run([str(path), str(path)]) == 0
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert len(lines) == 1 and "NVIDIA's asset validator was not run" in lines[0], captured.err
    assert "pip install 'omniverse-asset-validator==1.18.0'" in lines[0], lines[0]
    assert captured.out.count("ok (0 errors, 0 warnings, 0 infos)") == 2, captured.out
    assert _run(["--no-validators", str(path)]) == 0 and capsys.readouterr().err == ""
    assert not [i for i in check_stage(path) if i.check.startswith("assetValidator:")]
    with pytest.raises(MissingDependencyError, match="omniverse-asset-validator"):
        check_stage(path, asset_validator=True)


@needs_asset_validator
def test_nvidia_validator_import_is_quiet(tmp_path):
    """Print nothing while importing NVIDIA's validator, and leave the root logger as it was."""
    path, _ = _single(tmp_path)
    probe = ("import logging\nfrom decafsim.usd import _asset_validator\nassert _asset_validator.load() is not None\n"
             "logging.getLogger('probe').info('probe-info')\nroot = logging.getLogger()\n"
             "print('root', len(root.handlers), logging.getLevelName(root.level))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert (out.stdout, out.stderr) == ("root 0 WARNING\n", ""), (out.stdout, out.stderr)
    cli = subprocess.run([sys.executable, "-m", "decafsim.cli", "usd-check", str(path)], capture_output=True, text=True,
                         timeout=120)
    assert cli.returncode == 0, cli.stdout + cli.stderr
    assert "INFO" not in cli.stdout + cli.stderr and cli.stderr == "", (cli.stdout, cli.stderr)
    assert cli.stdout.splitlines()[-1].endswith("ok (0 errors, 0 warnings, 2 infos)"), cli.stdout


def test_topology_error(tmp_path, capsys):
    """Catch an out-of-range face vertex index and name the prim and time."""
    path, rec = _single(tmp_path)
    stage = Usd.Stage.Open(str(path))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Head"))
    idx = np.asarray(mesh.GetFaceVertexIndicesAttr().Get()).copy()
    idx[5] = rec.vertex_count + 3
    mesh.GetFaceVertexIndicesAttr().Set(Vt.IntArray.FromNumpy(idx))
    stage.Save()
    errs = _errors(path, "topology")
    assert len(errs) == 1 and "/World/Head" in errs[0].where and str(rec.vertex_count + 3) in errs[0].message, errs
    assert _run([str(path)]) == 1
    assert "[topology]" in capsys.readouterr().out


def test_primvar_length_error(tmp_path):
    """Catch a contact primvar one element short at one frame."""
    path, rec = _single(tmp_path)
    stage = Usd.Stage.Open(str(path))
    pv = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/World/Head")).GetPrimvar("contact")
    pv.Set(Vt.FloatArray.FromNumpy(np.zeros(rec.vertex_count - 1, np.float32)), 2.0)
    stage.Save()
    errs = _errors(path, "primvar-length")
    assert len(errs) == 1, errs
    assert "primvars:contact at time 2" in errs[0].where and f"expected {rec.vertex_count}" in errs[0].message, errs[0]


def test_uniform_and_face_varying_lengths(tmp_path):
    """Check uniform primvars against the face count and faceVarying ones against the corners."""
    path, rec = _single(tmp_path)
    stage = Usd.Stage.Open(str(path))
    api = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/World/Head"))
    nf = len(rec.head_faces)
    api.CreatePrimvar("region", Sdf.ValueTypeNames.IntArray, UsdGeom.Tokens.uniform).Set(Vt.IntArray(nf))
    api.CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying).Set(Vt.Vec2fArray(3 * nf - 1))
    stage.Save()
    errs = _errors(path, "primvar-length")
    assert len(errs) == 1 and "primvars:st" in errs[0].where and f"expected {3 * nf}" in errs[0].message, errs


def test_points_and_curves(tmp_path):
    """Check Points primvars against the points; leave a curve's varying primvar alone."""
    path = tmp_path / "pc.usda"
    stage = Usd.Stage.CreateNew(str(path))
    pts = UsdGeom.Points.Define(stage, "/Pts")
    pts.CreatePointsAttr([(0, 0, 0), (1, 0, 0), (0, 1, 0)])
    pts.CreateExtentAttr([(0, 0, 0), (1, 1, 0)])
    UsdGeom.PrimvarsAPI(pts).CreatePrimvar("mass", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.varying).Set([1.0, 2.0])
    crv = UsdGeom.BasisCurves.Define(stage, "/Crv")
    crv.CreatePointsAttr([(0, 0, 0), (1, 0, 0), (2, 0, 0), (3, 1, 0)])
    crv.CreateCurveVertexCountsAttr([4])
    crv.CreateTypeAttr(UsdGeom.Tokens.cubic)
    crv.CreateExtentAttr([(0, 0, 0), (3, 1, 0)])
    UsdGeom.PrimvarsAPI(crv).CreatePrimvar("w", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.varying).Set([1.0, 2.0])
    stage.GetRootLayer().Save()
    errs = _errors(path, validators=False)
    assert len(errs) == 1 and errs[0].check == "primvar-length" and "/Pts.primvars:mass" in errs[0].where, errs
    assert "has 2 values, expected 3" in errs[0].message, errs[0]


def test_extent_errors(tmp_path):
    """Catch an extent that misses the points at one sample, a missing extent and a NaN point."""
    path, rec = _single(tmp_path)
    stage = Usd.Stage.Open(str(path))
    head = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Head"))
    ext = np.asarray(head.GetExtentAttr().Get(1.0)) * 0.5
    head.GetExtentAttr().Set(Vt.Vec3fArray.FromNumpy(ext.astype(np.float32)), 1.0)
    hand = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Hand"))
    hand.GetExtentAttr().Clear()
    skull = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Skull"))
    pts = np.asarray(skull.GetPointsAttr().Get()).copy()
    pts[4, 2] = np.nan
    skull.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(pts))
    stage.Save()
    errs = {e.where.split(":")[-1].split(" ")[0]: e for e in _errors(path, "extent")}
    assert set(errs) == {"/World/Head", "/World/Hand", "/World/Skull"}, errs
    assert "at time 1" in errs["/World/Head"].where and "does not contain point" in errs["/World/Head"].message
    assert "extent is not" in errs["/World/Hand"].message
    assert "point 4" in errs["/World/Skull"].message and "not finite" in errs["/World/Skull"].message


def test_time_codes_per_second_mismatch(tmp_path, capsys):
    """Catch a sublayer whose timeCodesPerSecond differs from the root's (USD would retime it)."""
    rec = synthetic_recording(frame_count=3, fps=60.0)
    root, data = write_recording(rec, tmp_path / "m.usda")
    layer = Sdf.Layer.FindOrOpen(str(data))
    layer.timeCodesPerSecond = 24.0
    layer.Save()
    errs = _errors(root, "time-codes-per-second")
    assert len(errs) == 1 and errs[0].where.endswith("m.usdc") and "is 24 but the root layer" in errs[0].message, errs
    assert _run(["--json", str(root)]) == 1
    report = json.loads(capsys.readouterr().out)
    assert any(i["check"] == "time-codes-per-second" for i in report[str(root)]), report


def test_non_integer_time_code(tmp_path):
    """Catch a time sample at a fractional frame."""
    path, rec = _single(tmp_path)
    stage = Usd.Stage.Open(str(path))
    pv = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/World/Head")).GetPrimvar("contact")
    pv.Set(Vt.FloatArray.FromNumpy(np.zeros(rec.vertex_count, np.float32)), 1.5)
    stage.Save()
    errs = _errors(path, "integer-time-codes")
    assert len(errs) == 1 and "primvars:contact" in errs[0].where and "first 1.5" in errs[0].message, errs


def test_samples_outside_range_warn_and_strict_fails(tmp_path):
    """Warn about samples outside [startTimeCode, endTimeCode]; --strict turns the warning into exit 1."""
    path, _ = _single(tmp_path)
    layer = Sdf.Layer.FindOrOpen(str(path))
    layer.endTimeCode = 2.0
    layer.Save()
    issues = [i for i in check_stage(path) if i.severity != "info"]
    assert issues and all(i.severity == "warning" and i.check == "integer-time-codes" for i in issues), issues
    assert _run([str(path)]) == 0
    assert _run(["--strict", str(path)]) == 1


def test_validator_errors_are_reported(tmp_path, capsys):
    """Report OpenUSD validator errors (missing metersPerUnit and defaultPrim) with where they are."""
    path, _ = _single(tmp_path)
    layer = Sdf.Layer.FindOrOpen(str(path))
    layer.pseudoRoot.ClearInfo("metersPerUnit")
    layer.ClearDefaultPrim()
    layer.Save()
    names = {e.check for e in _errors(path)}
    assert "usdGeomValidators:StageMetadataChecker.MissingMetersPerUnitMetadata" in names, names
    assert "usdValidation:StageMetadataChecker.MissingDefaultPrim" in names, names
    assert _errors(path, validators=False) == []
    assert _run([str(path)]) == 1
    assert "MissingMetersPerUnitMetadata" in capsys.readouterr().out


def test_composition_error_without_validators(tmp_path):
    """Report a missing sublayer through decafsim's own composition check when validators are off."""
    rec = synthetic_recording(frame_count=2)
    root, data = write_recording(rec, tmp_path / "c.usda")
    data.unlink()
    errs = _errors(root, "composition", validators=False)
    assert len(errs) == 1 and "c.usdc" in errs[0].message, errs
    assert any("CompositionError" in e.check for e in _errors(root)), _errors(root)


def test_missing_and_corrupt_files(tmp_path, capsys):
    """Exit 1 with the file named for a missing or corrupt file; check_stage raises UsdError."""
    good, _ = _single(tmp_path, name="good.usdc")
    (tmp_path / "bad.usdc").write_bytes(b"PXR-USDC" + b"\0" * 10)
    assert _run([str(good), str(tmp_path / "bad.usdc"), str(tmp_path / "gone.usda")]) == 1
    out = capsys.readouterr().out
    assert "good.usdc: ok" in out, out
    assert "bad.usdc: error: [open]" in out and "gone.usda: error: [open]" in out and "does not exist" in out, out
    with pytest.raises(UsdError, match=r"bad\.usdc could not be opened"):
        check_stage(tmp_path / "bad.usdc")


def test_command_module_contract():
    """Expose NAME, HELP, add_arguments and run for the CLI registry."""
    assert usd_check.NAME == "usd-check" and "validate" in usd_check.HELP
    parser = argparse.ArgumentParser()
    usd_check.add_arguments(parser)
    args = parser.parse_args(["x.usda", "--strict", "--no-validators"])
    assert args.files == ["x.usda"] and args.strict and args.no_validators
