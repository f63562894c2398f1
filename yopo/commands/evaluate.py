"""``python -m yopo evaluate FILES_OR_FOLDER... --protocol nocs --out metrics.json``.

Evaluates our predictions files (``.npz``, :mod:`yopo.evaluation.io`) and/or the community's
per-image result pickles (NOCS / object-deformnet / DMSR ``.pkl``; folders are searched
recursively) under one of the protocols ``nocs`` (object-deformnet ``compute_mAP``, the
paper's headline), ``strict`` (LaPose/GIVEPose) or ``housecat``. Protocol, ``top_n`` and
``score_threshold`` default to the ``evaluation:`` section of the params file; the flags
override it. The metrics JSON records its protocol. With ``--image-root`` a few images
(``evaluation.viz_examples``) are drawn with predicted (red) and GT (green) cuboids into
``<out stem>_viz/`` next to the metrics (or ``--viz-dir``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "Evaluate predictions / community result pickles (NOCS protocols) and write metrics.json."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("inputs", nargs="+", help="predictions .npz / result .pkl files or folders")
    parser.add_argument("--out", required=True, help="metrics JSON to write (atomically)")
    parser.add_argument("--protocol", choices=["nocs", "strict", "housecat"], default=None,
                        help="evaluation code to reproduce (default: params evaluation.protocol)")
    parser.add_argument("--convention", choices=["auto", "srt", "metric"], default=None,
                        help="RT convention of result pickles (default: params evaluation.convention)")
    parser.add_argument("--top-n", type=int, default=None, help="predictions kept per image (default: params)")
    parser.add_argument("--score-threshold", type=float, default=None, help="drop predictions below (default: params)")
    parser.add_argument("--params", default=None, help="params YAML (default: params.yaml of the repository)")
    parser.add_argument("--viz-dir", default=None, help="draw a few images here (default with --image-root: <out>_viz/)")
    parser.add_argument("--image-root", default=None, help="folder the image ids are relative to (enables drawing)")
    parser.add_argument("--viz-count", type=int, default=None, help="images drawn (default: params evaluation.viz_examples)")
    parser.add_argument("--intrinsics", default="real", help="real | camera | fx,fy,cx,cy (for --viz-dir)")


def run(args: argparse.Namespace) -> int:
    from . import check_count, check_score, check_top_n
    from ..config import DEFAULT_PARAMS, load_params
    from ..evaluation.io import load_results, result_files
    from ..evaluation.nocs_metrics import evaluate, get_protocol, write_metrics

    check_top_n(args.top_n)
    check_score(args.score_threshold)
    check_count(args.viz_count, "--viz-count")

    params = load_params(args.params or DEFAULT_PARAMS)["evaluation"]
    proto = get_protocol(args.protocol or params["protocol"])
    convention = args.convention or params.get("convention", "auto")
    top_n = args.top_n if args.top_n is not None else params.get("top_n")
    thr = args.score_threshold if args.score_threshold is not None else params.get("score_threshold")
    files = result_files(args.inputs)
    records = load_results(files, convention=convention, categories=proto.categories)
    metrics = evaluate(records, proto, score_threshold=thr, top_n=top_n)
    metrics["source_files"] = [str(f) for f in files[:5]] + ([f"... {len(files)} files in all"] if len(files) > 5 else [])
    write_metrics(metrics, args.out)
    m = metrics["mean"]
    print(f"{args.out}: protocol={proto.name} images={metrics['num_images']} "
          + " ".join(f"{k}={v:.1f}" for k, v in m.items() if v is not None))
    viz_dir = args.viz_dir or (str(Path(args.out).with_name(Path(args.out).stem + "_viz")) if args.image_root else None)
    if viz_dir:
        from ..viz import parse_intrinsics, write_examples

        count = args.viz_count if args.viz_count is not None else params.get("viz_examples", 4)
        written = write_examples(records, args.image_root or ".", Path(viz_dir), count,
                                 parse_intrinsics(args.intrinsics), proto.categories,
                                 params.get("viz_score_threshold", 0.3))
        print(f"{viz_dir}: {len(written)} visualisations")
    return 0
