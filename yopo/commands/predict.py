"""``python -m yopo predict``: 9D poses of objects in RGB images with a trained checkpoint.

Two modes:

* images: ``python -m yopo predict IMG... --checkpoint C --intrinsics fx,fy,cx,cy --out preds.json
  [--viz DIR]`` (folders are expanded; one camera for all images);
* test index (the Snakemake ``predict`` rule): ``python -m yopo predict --index results/index/real275_test
  --checkpoint C --out preds.npz [--viz DIR --viz-max 4]`` writes the evaluation records
  (GT + predictions) that ``python -m yopo evaluate`` reads; its PNGs are ``yopo viz``'s
  (:func:`yopo.viz.write_examples`: evenly spread images, ``evaluation.viz_score_threshold``).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from ..io import ConfigError

HELP = "Predict 9D object poses (class, box, R, t, size) for images or a test index with a checkpoint."

# Few detections are useful on a picture; evaluation keeps them all (evaluation.score_threshold).
IMAGE_MODE_SCORE_THRESHOLD = 0.3


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("images", nargs="*", help="image files or folders (images mode)")
    parser.add_argument("--checkpoint", required=True, help="model.pt of a training run (or a training checkpoint)")
    parser.add_argument("--intrinsics", default=None,
                        help="camera of the images: fx,fy,cx,cy | real | camera (the NOCS cameras) | a K file "
                             "(3x3 or 4 numbers; text, .json or .npy); images mode only")
    parser.add_argument("--index", default=None, help="a test annotation index folder (index mode)")
    parser.add_argument("--out", required=True, help="preds.json (images mode) or predictions .npz (index mode)")
    parser.add_argument("--viz", default=None, metavar="DIR", help="write PNGs with the predicted cuboids here")
    parser.add_argument("--viz-max", type=int, default=None,
                        help="at most this many PNGs (default: all images in images mode, 4 in index mode)")
    parser.add_argument("--params", default=None, help="params file if the checkpoint recorded none (default params.yaml)")
    parser.add_argument("--variant", default=None, help="named variant for --params (a or a+b)")
    parser.add_argument("--batch-size", type=int, default=4, help="images per forward pass (default 4)")
    parser.add_argument("--device", default="auto", help="auto (CUDA if available) | cpu | cuda | cuda:N")
    parser.add_argument("--top-n", type=int, default=None, help="detections kept per image (default evaluation.top_n)")
    parser.add_argument("--score-threshold", type=float, default=None,
                        help=f"drop detections scored lower (default {IMAGE_MODE_SCORE_THRESHOLD} for images, "
                             "evaluation.score_threshold for an index)")
    parser.add_argument("--selection", default=None, choices=["pairs", "argmax"],
                        help="pairs: the best (query, class) pairs (DINO); argmax: one detection per query "
                             "(default evaluation.selection)")
    parser.add_argument("--nms-iou", type=float, default=None,
                        help="2D NMS at this IoU in (0, 1); 0 turns it off (default evaluation.nms_iou; the paper uses none)")
    parser.add_argument("--nms-class-wise", default=None, action=argparse.BooleanOptionalAction,
                        help="NMS only between detections of one class (default evaluation.nms_class_wise)")
    parser.add_argument("--categories", default=None, choices=["nocs", "housecat"],
                        help="category set of the model (default: recorded in the checkpoint or by class count)")
    parser.add_argument("--limit", type=int, default=None,
                        help="index mode: only the first N images, N >= 1 (smoke tests)")


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    from . import check_count, check_min, check_output, check_score, check_top_n
    from .. import predict as P

    if args.batch_size < 1:
        raise ConfigError(f"--batch-size {args.batch_size}: must be at least 1")
    check_top_n(args.top_n)
    check_score(args.score_threshold)
    if args.nms_iou is not None and not (math.isfinite(args.nms_iou) and 0.0 <= args.nms_iou < 1.0):
        raise ConfigError(f"--nms-iou {args.nms_iou}: must be a 2D IoU in (0, 1), or 0 for no NMS")
    check_count(args.viz_max, "--viz-max")
    check_min(args.limit, "--limit", 1)  # 0 would write an empty predictions file
    check_output(args.out)
    check_output(args.viz, "--viz", folder=True)
    if bool(args.images) == bool(args.index):
        raise ConfigError("give either image files/folders or --index DIR (not both, not neither)")
    if args.images and args.intrinsics is None:
        raise ConfigError("--intrinsics is required for images (fx,fy,cx,cy | real | camera | a K file)")
    threshold = args.score_threshold
    if threshold is None and args.images:
        threshold = IMAGE_MODE_SCORE_THRESHOLD
    predictor = P.Predictor.from_checkpoint(args.checkpoint, args.params, args.variant, args.device,
                                            args.top_n, threshold, args.categories, args.selection, args.nms_iou,
                                            args.nms_class_wise)
    opts = predictor.options
    nms = "off" if opts.nms_iou is None else (
        f"{opts.nms_iou}" + (" class-wise" if opts.nms_class_wise else " class-agnostic"))
    _log(f"predict: {args.checkpoint} on {predictor.device}, top_n={opts.top_n}, "
         f"score_threshold={opts.score_threshold}, selection={opts.mode}, nms={nms}, "
         f"input size {predictor.input_size or 'native'}")
    if args.images:
        K = P.parse_intrinsics(args.intrinsics)
        paths = P.list_images(args.images)
        results = P.predict_images(predictor, paths, K, args.batch_size, _log, args.viz, args.viz_max)
        P.write_json_predictions(args.out, results, args.checkpoint, predictor)
        total = sum(len(r["detections"]) for r in results)
        _log(f"predict: {len(results)} images, {total} detections -> {args.out}")
        return 0

    from ..evaluation.io import write_predictions

    records, index = P.predict_index(predictor, args.index, args.batch_size, args.limit, _log)
    write_predictions(args.out, [{k: v for k, v in r.items() if k != "image_path"} for r in records],
                      predictor.categories)
    if args.viz:
        from ..viz import write_examples

        Path(args.viz).mkdir(parents=True, exist_ok=True)  # the rule's directory() output, even with no PNG
        n_viz = 4 if args.viz_max is None else args.viz_max
        viz_threshold = (predictor.params.get("evaluation") or {}).get("viz_score_threshold", 0.3)
        # each record carries its image_path and K (the index's), so no image root or camera is needed
        write_examples(records, index.root, args.viz, n_viz, None, predictor.categories, viz_threshold)
    _log(f"predict: {len(records)} images of {args.index} -> {args.out}")
    return 0
