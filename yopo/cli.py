"""``python -m yopo <command>``: a thin dispatcher over the command modules in ``yopo.commands``.

Each command module exposes ``HELP``, ``add_arguments(parser)`` and ``run(args) -> int``;
it parses arguments and calls the library, nothing more. A :class:`yopo.io.YopoError`
becomes a one-line message on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import Sequence

from .io import YopoError

# Order as shown by --help; the module of command ``x`` is ``yopo.commands.x``.
COMMANDS: tuple[str, ...] = (
    "validate",
    "synth",
    "download",
    "prepare",
    "init",
    "train",
    "predict",
    "evaluate",
    "tables",
    "viz",
    "bench",
)


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with one sub-parser per available command."""
    parser = argparse.ArgumentParser(prog="python -m yopo", description="YOPO: You Only Pose Once pipeline tools.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"yopo.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"yopo.commands.{name}":
                continue  # command not part of this installation
            raise
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    args._argv = list(sys.argv[1:] if argv is None else argv)  # a command may re-launch itself (train)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 1
    try:
        return int(args._run(args) or 0)
    except YopoError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
