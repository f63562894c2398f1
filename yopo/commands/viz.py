"""``python -m yopo viz INPUTS --image-root DIR --out DIR``: draw predicted (red) / GT (green) cuboids.

INPUTS are predictions ``.npz`` files or community result pickles (as for ``evaluate``);
``--image-id`` picks images (repeatable), otherwise ``--count`` images evenly spread are
drawn. Images are looked up as ``<image-root>/<image_id>_color.png`` (NOCS layout),
``<image_id>.png``/``.jpg`` or ``<image_id>``.
"""

from __future__ import annotations

import argparse

HELP = "Draw predicted (red) and GT (green) 3D cuboids with axes on images (PNG)."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("inputs", nargs="+", help="predictions .npz / result .pkl files or folders")
    parser.add_argument("--image-root", required=True, help="folder the image ids are relative to")
    parser.add_argument("--out", required=True, help="output folder for the PNGs")
    parser.add_argument("--count", type=int, default=4, help="images drawn when no --image-id is given")
    parser.add_argument("--image-id", action="append", default=None, help="draw this image (repeatable)")
    parser.add_argument("--intrinsics", default="real", help="real | camera | fx,fy,cx,cy")
    parser.add_argument("--score-threshold", type=float, default=0.3, help="predictions drawn from this score")
    parser.add_argument("--categories", choices=["nocs", "housecat"], default="nocs")


def run(args: argparse.Namespace) -> int:
    from . import check_count, check_score
    from ..categories import CATEGORY_SETS

    check_score(args.score_threshold)
    check_count(args.count, "--count")
    from ..io import DataError
    from ..evaluation.io import load_results
    from ..viz import parse_intrinsics, write_examples

    cats = CATEGORY_SETS[args.categories]
    records = load_results(args.inputs, categories=cats)
    known = {str(r["image_id"]) for r in records}
    for image_id in args.image_id or []:
        if image_id not in known:
            raise DataError(f"{', '.join(map(str, args.inputs))}: image {image_id!r} is not in the predictions")
    written = write_examples(records, args.image_root, args.out, args.count, parse_intrinsics(args.intrinsics),
                             cats, args.score_threshold, args.image_id)
    for p in written:
        print(p)
    if not written:
        print(f"no image found under {args.image_root} for the selected records")
        return 1
    return 0
