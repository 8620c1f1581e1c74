"""The decafsim console script: registry, help, info, global flags, errors -> exit codes, Warp's CUDA warning."""

import argparse
import importlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import warp as wp

from decafsim import cli
from decafsim._warp_runtime import CUDA_DRIVER_WARNING, ENV, hide_in_spawned_processes
from decafsim.commands.info import NO_CUDA_DRIVER
from decafsim.errors import SceneError


def test_every_registered_command_module_is_complete():
    for name, module_name in cli.COMMANDS.items():
        mod = importlib.import_module(f"decafsim.commands.{module_name}")
        assert mod.NAME == name, f"decafsim.commands.{module_name}.NAME is {mod.NAME!r}, registered as {name!r}"
        assert mod.HELP and callable(mod.add_arguments) and callable(mod.run), f"{module_name} lacks HELP/add_arguments/run"


def test_help_lists_commands(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    missing = [name for name in cli.COMMANDS if name not in out]
    assert not missing, f"commands missing from --help: {missing}"


def test_info_json_reports_versions_and_devices():
    out = subprocess.run([sys.executable, "-m", "decafsim.cli", "info", "--json"], capture_output=True, text=True, check=True)
    info = json.loads(out.stdout)
    assert info["versions"]["decafsim"] and info["versions"]["warp-lang"].startswith("1.19"), info["versions"]
    assert any(d["alias"] == "cpu" for d in info["devices"]), info["devices"]
    assert info["kernel_cache"], info
    assert set(info["cuda"]) == {"driver", "device_count"} and info["cuda"]["device_count"] == wp.get_cuda_device_count(), info


def test_decafsim_error_becomes_exit_1(monkeypatch, capsys):
    def boom(args):
        raise SceneError("scene file x.yaml: unknown key 'fsp'")

    parser = cli.build_parser()
    args = parser.parse_args(["info"])
    monkeypatch.setattr(cli, "build_parser", lambda: _Fixed(parser, args, boom))
    assert cli.main(["info"]) == 1
    assert "unknown key 'fsp'" in capsys.readouterr().err


class _Fixed:
    def __init__(self, parser, args, run):
        self.parser, self.args = parser, args
        self.args._run = run

    def parse_args(self, argv):
        return self.args

    def print_help(self):
        self.parser.print_help()


def test_unknown_device_is_a_clear_error():
    out = subprocess.run([sys.executable, "-m", "decafsim.cli", "demo", "--device", "cuda:7", "--frames", "2", "--out", "x"],
                         capture_output=True, text=True)
    assert out.returncode == 1, out
    assert "--device cuda:7" in out.stderr and "available: cpu" in out.stderr, out.stderr
    assert "Traceback" not in out.stderr and not (Path.cwd() / "x").exists(), out.stderr


# ---------------------------------------------------------------------------------- global flags
def _parsers(parser, path=("decafsim",)):
    """(command path, parser) of the top parser and every command and sub-command below it."""
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, child in action.choices.items():
                yield from _parsers(child, (*path, name))


def test_every_command_and_sub_command_takes_the_global_flags():
    """Find each global flag on the top parser and on every command and sub-command parser."""
    paths = list(_parsers(cli.build_parser()))
    assert ("decafsim", "tune", "fit") in [p for p, _ in paths], [p for p, _ in paths]
    missing = [f"`{' '.join(path)}` {flag}" for path, parser in paths for flag in cli.GLOBAL_FLAGS
               if flag not in parser._option_string_actions]
    assert not missing, f"global flags not accepted: {missing}"


FIT = ["fit", "s.yaml", "--observed", "o.npz", "--out", "d"]


@pytest.mark.parametrize("argv", [
    ["--quiet", "tune", *FIT], ["tune", "--quiet", *FIT], ["tune", "fit", "--quiet", *FIT[1:]], ["tune", *FIT, "--quiet"],
    ["--quiet", "info"], ["info", "--quiet"], ["--quiet", "tune", "--quiet", *FIT, "--quiet"],
    ["simulate", "--quiet", "s.yaml"], ["--quiet", "generate", "--out", "d", "--episodes", "2"],
], ids=lambda argv: " ".join(argv))
def test_quiet_is_taken_before_and_after_every_command(argv):
    """Parse --quiet before the command, between command and sub-command, and after the sub-command."""
    args = cli.build_parser().parse_args(argv)
    assert args.quiet is True, f"decafsim {' '.join(argv)} -> quiet={args.quiet}"


@pytest.mark.parametrize("argv", [["info"], ["tune", *FIT], ["simulate", "s.yaml"]], ids=lambda argv: " ".join(argv))
def test_quiet_defaults_to_false(argv):
    """Leave quiet False when no --quiet is given anywhere."""
    assert cli.build_parser().parse_args(argv).quiet is False


def test_tune_without_a_sub_command_is_a_usage_error(capsys):
    """Reject ``decafsim tune`` with argparse's usage error naming the sub-commands."""
    with pytest.raises(SystemExit) as exc:
        cli.build_parser().parse_args(["tune", "--quiet"])
    assert exc.value.code == 2 and "{sweep,fit}" in capsys.readouterr().err


# ---------------------------------------------------------------------------------- Warp's CUDA-driver warning
_NOISY_INIT = f"""
import os, sys
import warp
from decafsim._warp_runtime import init_warp

def noisy_init():  # what Warp's native library and Python code may print during wp.init()
    os.write(2, {CUDA_DRIVER_WARNING + chr(10)!r}.encode())
    os.write(2, b"Warp CUDA error: another problem" + bytes([10]))
    print("a Python-level warning", file=sys.stderr)

warp.init = noisy_init
print("== hide", file=sys.stderr, flush=True)
init_warp(hide_cuda_driver_warning=True)
print("== default", file=sys.stderr, flush=True)
init_warp()
"""


@pytest.mark.parametrize("env", ["", "1"])
def test_init_warp_drops_only_the_cuda_driver_line(env):
    """Drop Warp's CUDA-driver line from what wp.init() prints, keep every other line in order; by default only under ENV=1."""
    environ = {k: v for k, v in os.environ.items() if k != ENV} | ({ENV: env} if env else {})
    out = subprocess.run([sys.executable, "-c", _NOISY_INIT], capture_output=True, text=True, env=environ, check=True)
    hidden, default = out.stderr.split("== hide\n")[1].split("== default\n")
    assert hidden == "Warp CUDA error: another problem\na Python-level warning\n", out.stderr
    assert default == (hidden if env == "1" else CUDA_DRIVER_WARNING + "\n" + hidden), out.stderr


def test_hide_in_spawned_processes_restores_the_environment(monkeypatch):
    """Set ENV=1 inside the block only, restoring an earlier value or its absence."""
    monkeypatch.delenv(ENV, raising=False)
    with hide_in_spawned_processes():
        assert os.environ[ENV] == "1"
    assert ENV not in os.environ
    monkeypatch.setenv(ENV, "0")
    with pytest.raises(KeyboardInterrupt), hide_in_spawned_processes():
        raise KeyboardInterrupt
    assert os.environ[ENV] == "0"


def _run_all(commands, cwd):
    """Run each argv of ``commands`` as ``python -m decafsim.cli ...`` at once -> [(argv, rc, stdout + stderr)]."""
    procs = [(argv, subprocess.Popen([sys.executable, "-m", "decafsim.cli", *argv], cwd=cwd, text=True,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE)) for argv in commands]
    results = []
    for argv, proc in procs:
        out, err = proc.communicate(timeout=120)
        results.append((argv, proc.returncode, out, err))
    return results


CHEAP_COMMANDS = [
    ["--quiet", "info"], ["info", "--json", "--quiet"], ["simulate", "missing.yaml", "--quiet"],
    ["dataset-check", "missing", "--quiet"], ["usd-check", "missing.usda", "--quiet"],
    ["tune", "fit", "missing.yaml", "--observed", "o.npz", "--out", "fit", "--quiet"],
    ["generate", "--out", "gen", "--episodes", "2", "--frames", "2", "--resolution", "16", "--crop-size", "8",  # 2 spawned
     "--substeps", "1", "--iterations", "1", "--workers", "2", "--no-contact-sheet", "--quiet"],  # workers start Warp too
]


def test_no_command_prints_warps_cuda_driver_warning(tmp_path):
    """Keep Warp's CUDA-driver warning out of every command's output; info states the case once instead."""
    driver = wp.get_cuda_driver_version()
    if driver is None:  # the warning is real here, so its absence below means something
        plain = subprocess.run([sys.executable, "-c", "import warp; warp.init()"], capture_output=True, text=True, check=False)
        assert CUDA_DRIVER_WARNING in plain.stderr, f"Warp no longer prints the expected line: {plain.stderr!r}"
    for argv, rc, out, err in _run_all(CHEAP_COMMANDS, tmp_path):
        where = f"decafsim {' '.join(argv)} (exit {rc})"
        assert "Warp CUDA" not in out + err and "Traceback" not in err, f"{where}:\n{out}{err}"
        if argv[-1] == "info":
            assert out.count(NO_CUDA_DRIVER) == (1 if driver is None else 0), f"{where}:\n{out}"
            assert rc == 0 and not err, f"{where}: {err}"
        elif "--json" in argv:
            assert (json.loads(out)["cuda"]["driver"] is None) == (driver is None), out
        elif argv[0] == "generate":
            assert rc == 0 and not out and not err, f"{where}:\n{out}{err}"
            assert (tmp_path / "gen" / "episodes" / "ep_000001").is_dir(), f"{where}: no episode 1 written"
        else:
            assert rc == 1 and "error" in out + err, f"{where}: expected the missing file's error:\n{out}{err}"


@pytest.mark.skipif(wp.is_cuda_available(), reason="a CUDA device is present: --device cuda is valid here")
def test_device_cuda_without_cuda_is_a_one_line_error(tmp_path):
    """Reject --device cuda on a machine without CUDA with one line on stderr, exit 1 and no output written."""
    commands = [["demo", "--device", "cuda", "--frames", "2", "--out", "demo"],
                ["stiffness", "--device", "cuda", "--out", "map.npz", "--quiet"],
                ["--quiet", "tune", "fit", "s.yaml", "--observed", "o.npz", "--out", "fit", "--device", "cuda:0"]]
    results = _run_all(commands, tmp_path)
    gen = subprocess.run([sys.executable, "-m", "decafsim.commands.generate", "--device", "cuda", "--out", "gen",
                          "--episodes", "1"], cwd=tmp_path, capture_output=True, text=True, check=False)
    results.append((["(python -m decafsim.commands.generate)"], gen.returncode, gen.stdout, gen.stderr))
    why = "no NVIDIA CUDA driver found" if wp.get_cuda_driver_version() is None else "no usable CUDA device"
    for argv, rc, out, err in results:
        where = f"decafsim {' '.join(argv)} (exit {rc})"
        assert rc == 1 and not out, f"{where}:\n{out}{err}"
        assert len(err.strip().splitlines()) == 1 and why in err and "--device cuda" in err, f"{where}:\n{err}"
        assert "Warp CUDA" not in err and "use --device cpu" in err, f"{where}:\n{err}"
    assert not list(tmp_path.iterdir()), f"files written: {list(tmp_path.iterdir())}"
