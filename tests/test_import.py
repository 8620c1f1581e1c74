"""`import decafsim` is light: warp + numpy only, no pxr / torch / pytetwild / pyvista / trimesh."""

import json
import subprocess
import sys

HEAVY = ["pxr", "torch", "pytetwild", "pyvista", "trimesh", "igl", "matplotlib", "scipy", "ray", "PIL"]


def _probe(code: str) -> dict:
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def test_import_pulls_in_no_heavy_package():
    """Import decafsim and its lazy namespaces and check sys.modules for heavy packages."""
    code = (
        "import json, sys, decafsim, decafsim.assets, decafsim.cli, decafsim.io, decafsim.usd, decafsim.data.dataset, "
        "decafsim.render, decafsim.data.labels, decafsim.sim.scenario, decafsim.sim.simulation, decafsim.sim.scene, decafsim.solvers, "
        "decafsim.solvers.xpbd, decafsim.solvers.volumetric, decafsim.solvers.schedule, decafsim.solvers.xpbd.launch, "
        "decafsim.solvers.xpbd.diagnose, decafsim.solvers.xpbd.shared_layout, "
        "decafsim.stiffness, decafsim.sim.recording, decafsim.geometry.tetra, decafsim.sim.volumetric, "
        "decafsim.data.episode, decafsim.data.generate, decafsim.commands.train, decafsim.commands.fit; "
        f"print(json.dumps([m for m in {HEAVY!r} if m in sys.modules]))"
    )
    loaded = _probe(code)
    assert loaded == [], f"import decafsim loaded heavy packages: {loaded}"


def test_missing_extra_names_the_extra():
    """An optional import that fails raises MissingDependencyError naming the extra."""
    from decafsim._optional import require
    from decafsim.errors import DecafsimError, MissingDependencyError

    try:
        require("pxr_not_a_module.Usd")
    except MissingDependencyError as exc:
        assert isinstance(exc, DecafsimError) and "decafsim[" in str(exc), str(exc)
    else:
        raise AssertionError("require() of a missing module did not raise")
