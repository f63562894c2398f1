"""``python -m yopo viz INPUTS --image-root DIR --out DIR``: draw predicted (red) / GT (green) cuboids.

INPUTS are predictions ``.npz`` files or community result pickles (as for ``evaluate``);
``--image-id`` picks images (repeatable), otherwise ``--count`` images evenly spread are
drawn. Images are looked up as ``<image-root>/<image_id>_color.png`` (NOCS layout),
``<image_id>.png``/``.jpg`` or ``<image_id>``. Each image is drawn with its own camera: the K that
``yopo predict --index`` stores per image in its ``.npz``, else the K of ``--index`` (the test index
the predictions were made on: for community pickles, which store no camera), else ``--intrinsics``
(default ``real``, the 640x480 REAL camera).
"""

from __future__ import annotations

import argparse

HELP = "Draw predicted (red) and GT (green) 3D cuboids with axes on images (PNG)."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("inputs", nargs="+", help="predictions .npz / result .pkl files or folders")
    parser.add_argument("--image-root", required=True, help="folder the image ids are relative to")
    parser.add_argument("--out", required=True, help="output folder for the PNGs")
    parser.add_argument("--count", type=int, default=4, help="images drawn when no --image-id is given (>= 1)")
    parser.add_argument("--image-id", action="append", default=None, help="draw this image (repeatable)")
    parser.add_argument("--index", default=None, metavar="DIR",
                        help="annotation index of the predictions' images: each is drawn with its K (for files without K)")
    parser.add_argument("--intrinsics", default="real",
                        help="for records with no K and without --index: real | camera | fx,fy,cx,cy | a K file (default real)")
    parser.add_argument("--score-threshold", type=float, default=0.3, help="predictions drawn from this score")
    parser.add_argument("--categories", choices=["nocs", "housecat"], default="nocs")


def run(args: argparse.Namespace) -> int:
    from . import check_min, check_output, check_score
    from ..categories import CATEGORY_SETS

    check_score(args.score_threshold)
    check_min(args.count, "--count", 1)  # 0 would draw nothing and report it as images not found
    check_output(args.out, folder=True)
    from ..io import DataError
    from ..evaluation.io import load_results
    from ..predict import parse_intrinsics
    from ..viz import index_intrinsics, write_examples

    K = parse_intrinsics(args.intrinsics)  # checked before the predictions are read
    cats = CATEGORY_SETS[args.categories]
    records = load_results(args.inputs, categories=cats)
    known = {str(r["image_id"]) for r in records}
    for image_id in args.image_id or []:
        if image_id not in known:
            raise DataError(f"{', '.join(map(str, args.inputs))}: image {image_id!r} is not in the predictions")
    if args.index:
        records = index_intrinsics(records, args.index)
    written = write_examples(records, args.image_root, args.out, args.count, K, cats, args.score_threshold,
                             args.image_id)
    if not written:
        raise DataError(f"--image-root {args.image_root}: no image of the selected records found "
                        "(<image_id>_color.png, <image_id>.png/.jpg or <image_id>)")
    for p in written:
        print(p)
    return 0
