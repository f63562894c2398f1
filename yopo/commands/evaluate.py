"""``python -m yopo evaluate FILES_OR_FOLDER... --protocol nocs --out metrics.json``.

Evaluates our predictions files (``.npz``, :mod:`yopo.evaluation.io`) and/or the community's
per-image result pickles (NOCS / object-deformnet / DMSR ``.pkl``; folders are searched
recursively) under one of the protocols ``nocs`` (object-deformnet ``compute_mAP``, the
paper's headline), ``strict`` (LaPose/GIVEPose) or ``housecat``. Protocol, ``top_n`` and
``score_threshold`` default to the ``evaluation:`` section of the params file; the flags
override it. The metrics JSON records its protocol and (``evaluation.bootstrap``,
``--bootstrap``) the spread, bias and intervals of its means over resampled test scenes
(:mod:`yopo.evaluation.bootstrap`). With ``--image-root`` a few images
(``evaluation.viz_examples``) are drawn with predicted (red) and GT (green) cuboids into
``<out stem>_viz/`` next to the metrics (or ``--viz-dir``), each with its own K: the one
``yopo predict`` stores per image, else that of ``--index`` (the test index the predictions were
made on), else ``--intrinsics``.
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
    parser.add_argument("--bootstrap", type=int, default=None, metavar="N",
                        help="resampled sets of the test scenes for the intervals of the means; 0: none "
                             "(default: params evaluation.bootstrap.resamples)")
    parser.add_argument("--params", default=None, help="params YAML (default: params.yaml of the repository)")
    parser.add_argument("--viz-dir", default=None,
                        help="draw a few images here (needs --image-root; default with it: <out stem>_viz/ next to --out)")
    parser.add_argument("--image-root", default=None, help="folder the image ids are relative to (enables drawing)")
    parser.add_argument("--viz-count", type=int, default=None, help="images drawn (default: params evaluation.viz_examples)")
    parser.add_argument("--index", default=None, metavar="DIR",
                        help="annotation index of the images: each is drawn with its K (for files without K)")
    parser.add_argument("--intrinsics", default="real",
                        help="for records with no K and without --index: real | camera | fx,fy,cx,cy | a K file (default real)")


def run(args: argparse.Namespace) -> int:
    from . import check_count, check_output, check_score, check_top_n
    from ..config import DEFAULT_PARAMS, load_params
    from ..evaluation.bootstrap import format_intervals
    from ..evaluation.io import load_results, result_files
    from ..evaluation.nocs_metrics import evaluate, get_protocol, write_metrics
    from ..io import ConfigError, DataError

    check_top_n(args.top_n)
    check_score(args.score_threshold)
    check_count(args.viz_count, "--viz-count")
    check_count(args.bootstrap, "--bootstrap")
    if args.viz_dir and not args.image_root:  # the images would be looked up under the working folder
        raise ConfigError(f"--viz-dir {args.viz_dir}: needs --image-root (the folder the image ids are relative to)")
    viz_dir = args.viz_dir or (str(Path(args.out).with_name(Path(args.out).stem + "_viz")) if args.image_root else None)
    check_output(args.out)
    check_output(viz_dir, "--viz-dir", folder=True)
    K = None
    if viz_dir:
        from ..predict import parse_intrinsics

        K = parse_intrinsics(args.intrinsics)  # before any work: a bad value must not follow written metrics

    params = load_params(args.params or DEFAULT_PARAMS)["evaluation"]
    proto = get_protocol(args.protocol or params["protocol"])
    convention = args.convention or params.get("convention", "auto")
    top_n = args.top_n if args.top_n is not None else params.get("top_n")
    thr = args.score_threshold if args.score_threshold is not None else params.get("score_threshold")
    files = result_files(args.inputs)
    records = load_results(files, convention=convention, categories=proto.categories)
    if not records:
        raise DataError(f"{', '.join(map(str, files))}: no images to evaluate")
    if viz_dir and args.index:  # read before the metrics are written: a bad index leaves no output
        from ..viz import index_intrinsics

        drawn = index_intrinsics(records, args.index)
    else:
        drawn = records
    boot = params.get("bootstrap") or {}
    resamples = args.bootstrap if args.bootstrap is not None else boot.get("resamples", 0)
    metrics = evaluate(records, proto, score_threshold=thr, top_n=top_n, bootstrap_resamples=resamples,
                       bootstrap_level=boot.get("level", 0.9), bootstrap_seed=boot.get("seed", 0))
    metrics["source_files"] = [str(f) for f in files[:5]] + ([f"... {len(files)} files in all"] if len(files) > 5 else [])
    write_metrics(metrics, args.out)
    m = metrics["mean"]
    print(f"{args.out}: protocol={proto.name} images={metrics['num_images']} "
          + " ".join(f"{k}={v:.1f}" for k, v in m.items() if v is not None))
    if "bootstrap" in metrics:
        print(format_intervals(metrics))
    if viz_dir:
        from ..viz import write_examples

        count = args.viz_count if args.viz_count is not None else params.get("viz_examples", 4)
        written = write_examples(drawn, args.image_root, Path(viz_dir), count, K, proto.categories,
                                 params.get("viz_score_threshold", 0.3))
        print(f"{viz_dir}: {len(written)} visualisations")
    return 0
