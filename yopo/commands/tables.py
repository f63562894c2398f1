"""``python -m yopo tables --metrics-dir results/ --out tables/``: the paper's tables, ours vs published.

Reads the metrics files named in :data:`yopo.evaluation.tables.TABLE_TARGETS` (relative to
``--metrics-dir``: e.g. ``real275_swinl.json``, ``ablation/table3_components/<variant>.json``,
``bench/inference_r50.json``) and writes ``<table>.md``, ``.csv``, ``.tex`` and an index
``tables.md`` into ``--out``. Rows whose file is missing say "not run"; a missing ``--metrics-dir``
is an error. ``--list`` prints the row -> file mapping instead.
"""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "Render the paper's tables (Markdown, CSV, LaTeX) from metrics files, with the published numbers."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--metrics-dir", default="results", help="folder holding the metrics JSON files")
    parser.add_argument("--out", default="tables", help="output folder")
    parser.add_argument("--list", action="store_true", help="print which file fills which row and exit")


def run(args: argparse.Namespace) -> int:
    from ..evaluation.tables import TABLE_TARGETS, render_tables

    if args.list:
        for name, targets in TABLE_TARGETS.items():
            for label, rel in targets:
                print(f"{name}\t{label}\t{rel}")
        return 0
    from . import check_output
    from ..io import DataError

    # a mistyped folder would give every row "not run" and exit 0 (the rules always pass an existing one)
    if not Path(args.metrics_dir).is_dir():
        raise DataError(f"--metrics-dir {args.metrics_dir}: folder not found")
    check_output(args.out, folder=True)
    written = render_tables(args.metrics_dir, args.out)
    print(f"{args.out}: {sum(len(v) for v in written.values())} files ({', '.join(k for k in written if k != 'all')})")
    return 0
