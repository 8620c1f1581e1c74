"""The ``decafsim`` command line: one module per subcommand in ``decafsim.commands``.

Each command module defines ``NAME``, ``HELP``, ``add_arguments(parser)`` and
``run(args) -> int``. Modules are imported only when their command runs, so
``decafsim info`` never pays for pxr or torch.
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
}


def _command_help(name: str) -> str:
    return importlib.import_module(f"decafsim.commands.{COMMANDS[name]}").HELP


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="decafsim", description="Hand-face interaction simulation on NVIDIA Warp.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(f"decafsim.commands.{module_name}")
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        p.add_argument("--quiet", action="store_true", help="no progress bars or status lines")
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    import warp as wp

    wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)  # no init banner on stdout
    device = getattr(args, "device", None)
    if device:
        try:
            wp.get_device(device)
        except (RuntimeError, ValueError) as exc:
            available = ", ".join(d.alias for d in wp.get_devices())
            print(f"decafsim {args.command}: error: --device {device}: {exc}; available: {available}", file=sys.stderr)
            return 1
    try:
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
