"""``python -m yopo validate``: check a params file against the schema."""

from __future__ import annotations

import argparse

from . import SET_HELP
from ..config import DEFAULT_PARAMS, load_params, variant_names

HELP = "Validate a params file (and its named variants) against the schema; non-zero exit on error."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("params", nargs="?", default=str(DEFAULT_PARAMS), help="params YAML (default: params.yaml)")
    parser.add_argument("--variant", default=None, help="also apply this named variant (a or a+b)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help=f"override a value, e.g. --set train.lr=2e-4 {SET_HELP}")


def run(args: argparse.Namespace) -> int:
    params = load_params(args.params, variant=args.variant, overrides=args.overrides)
    names = variant_names(params)
    print(f"{args.params}: valid ({len(names)} variants: {', '.join(names) or 'none'})"
          + (f"; variant {args.variant} applied" if args.variant else ""))
    return 0
