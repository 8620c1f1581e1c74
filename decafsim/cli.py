"""The ``decafsim`` command line: one module per subcommand in ``decafsim.commands``.

Each command module defines ``NAME``, ``HELP``, ``add_arguments(parser)`` and
``run(args) -> int``. The modules import pxr and torch only inside ``run``, so
``decafsim info`` never pays for them.

Global flags (:data:`GLOBAL_FLAGS`, today ``--quiet``) are accepted before and after every
command and sub-command: ``decafsim --quiet tune fit ...``, ``decafsim tune --quiet fit ...`` and
``decafsim tune fit ... --quiet`` mean the same.

Warp starts once, before the command runs (:func:`start_warp`). It starts without its init banner
and, on a machine without an NVIDIA driver, without its CUDA-driver warning
(:mod:`decafsim._warp_runtime`). ``decafsim info`` states that case instead, and ``--device cuda``
there is a one-line error.
"""

import argparse
import importlib
import sys

from .errors import DecafsimError

# command name -> module in decafsim.commands
COMMANDS = {
    "info": "info",
    "stiffness": "stiffness",
    "demo": "demo",
    "simulate": "simulate",
    "usd-check": "usd_check",
    "tetra": "tetra",
    "tune": "tune",
    "generate": "generate",
    "dataset-check": "dataset_check",
    "train": "train",
    "evaluate": "evaluate",
    "fit": "fit",
    "view": "view",
    "benchmark": "benchmark",
}


def _command_help(name: str) -> str:
    return importlib.import_module(f"decafsim.commands.{COMMANDS[name]}").HELP


GLOBAL_FLAGS = {"--quiet": "no progress bars or status lines"}
"""Flags every command and sub-command takes, wherever they stand on the command line (all store_true)."""


def _add_global_flags(parser: argparse.ArgumentParser, *, top: bool) -> None:
    """The :data:`GLOBAL_FLAGS` on ``parser``. Below the top, a flag not given leaves the value
    parsed so far alone (``default=SUPPRESS``): argparse copies every default of a sub-parser over
    the namespace, which would reset ``decafsim --quiet info`` to not quiet."""
    for flag, help_text in GLOBAL_FLAGS.items():
        parser.add_argument(flag, action="store_true", default=False if top else argparse.SUPPRESS, help=help_text)


def _child_parsers(parser: argparse.ArgumentParser) -> list:
    """The sub-command parsers directly below ``parser`` (each once, aliases or not)."""
    children = {}
    for action in parser._actions:  # argparse has no public accessor for its sub-parsers
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                children[id(child)] = child
    return list(children.values())


def _add_global_flags_below(parser: argparse.ArgumentParser) -> None:
    for child in _child_parsers(parser):
        _add_global_flags(child, top=False)
        _add_global_flags_below(child)


def build_parser() -> argparse.ArgumentParser:
    """The ``decafsim`` parser: every command of :data:`COMMANDS`, the global flags at every level."""
    parser = argparse.ArgumentParser(prog="decafsim", description="Hand-face interaction simulation on NVIDIA Warp.")
    _add_global_flags(parser, top=True)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(f"decafsim.commands.{module_name}")
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        _add_global_flags(p, top=False)
        module.add_arguments(p)
        _add_global_flags_below(p)
        p.set_defaults(_run=module.run)
    return parser


def _device_problem(wp, device: str) -> str | None:
    """Why Warp cannot run on ``device`` (one line), or None when it can. Warp has started."""
    available = ", ".join(d.alias for d in wp.get_devices())
    if str(device).startswith("cuda") and not wp.is_cuda_available():
        # asking Warp for a CUDA device here prints native "Warp CUDA error" lines: answer first
        driver = wp.get_cuda_driver_version()
        if driver is None:
            why = "no NVIDIA CUDA driver found on this machine, so GPU execution is not available"
        else:
            why = f"the NVIDIA CUDA driver ({driver[0]}.{driver[1]}) reports no usable CUDA device"
        return f"{why}; use --device cpu (available: {available})"
    try:
        wp.get_device(device)
    except (RuntimeError, ValueError) as exc:
        return f"{exc}; available: {available}"
    return None


def start_warp(prog: str, device=None) -> bool:
    """Start Warp for the command ``prog`` and check its ``--device`` -> False after printing a one-line error.

    No init banner on stdout and no CUDA-driver warning on a machine without an NVIDIA driver
    (:mod:`decafsim._warp_runtime`; run the command inside ``hide_in_spawned_processes()`` so
    that its worker processes drop the warning as well).
    """
    import warp as wp

    from ._warp_runtime import init_warp

    wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
    init_warp(hide_cuda_driver_warning=True)
    problem = _device_problem(wp, device) if device else None
    if problem:
        print(f"{prog}: error: --device {device}: {problem}", file=sys.stderr)
        return False
    return True


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    from ._warp_runtime import hide_in_spawned_processes

    try:
        with hide_in_spawned_processes():
            if not start_warp(f"decafsim {args.command}", getattr(args, "device", None)):
                return 1
            return int(args._run(args) or 0)
    except DecafsimError as exc:
        print(f"decafsim {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except BrokenPipeError:  # `decafsim info | head`
        return 0
    except KeyboardInterrupt:
        print(f"decafsim {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
