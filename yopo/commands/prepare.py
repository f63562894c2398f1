"""``python -m yopo prepare``: convert an extracted dataset split into an annotation index folder."""

from __future__ import annotations

import argparse
import json

from . import SET_HELP
from ..config import DEFAULT_PARAMS, load_params
from ..data import prepare_dataset

HELP = "Convert a dataset split (official NOCS / HouseCat6D layout) into an annotation index with report.json."

DATASETS = ("real275", "camera25", "housecat6d", "synthetic_real", "synthetic_camera")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", required=True, choices=DATASETS)
    parser.add_argument("--split", required=True, choices=("train", "test"))
    parser.add_argument("--root", required=True, help="extracted dataset root (data/<dataset>)")
    parser.add_argument("--out", required=True,
                        help="index folder to write (results/index/<dataset>_<split>); an existing index there "
                             "is replaced, any other existing path refused")
    parser.add_argument("--params", default=str(DEFAULT_PARAMS), help="params YAML (data.prepare section)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help=f"override a params value, e.g. --set data.prepare.mug_convention=nocs {SET_HELP}")
    parser.add_argument("--workers", type=int, default=1, help="worker processes (>= 1; 1: this process)")
    parser.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    from . import check_min
    from ..data.index import check_index_out

    check_min(args.workers, "--workers", 1)
    check_index_out(args.out)  # before the conversion: a folder that is not an index is never replaced
    params = load_params(args.params, overrides=args.overrides)
    report = prepare_dataset(args.dataset, args.split, args.root, args.out, params, workers=args.workers,
                             progress=not args.no_progress)
    print(json.dumps({k: report[k] for k in ("dataset", "split", "images_found", "images_kept", "instances_kept",
                                             "images_dropped", "instances_dropped")}))
    return 0
