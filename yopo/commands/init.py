"""``python -m yopo init``: fetch COCO-DINO weights, or write YOPO's init checkpoint."""

from __future__ import annotations

import argparse
from pathlib import Path

from . import SET_HELP, check_output
from ..categories import CATEGORY_SETS
from ..config import DEFAULT_PARAMS, load_params
from ..io import ConfigError, YopoError

HELP = ("Download a declared COCO-DINO checkpoint (--fetch), or write the YOPO init checkpoint "
        "(COCO-DINO -> K classes, Q queries, or --from-scratch) and its JSON report.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--fetch", metavar="SOURCE", help="download this declared source (see --list) to --dest and exit")
    parser.add_argument("--dest", help="destination file of --fetch")
    parser.add_argument("--url", help="with --fetch: download from this URL instead (checksum still enforced)")
    parser.add_argument("--list", action="store_true", help="list the declared weight sources and exit")
    parser.add_argument("--source", default="auto",
                        help="declared source of --weights, 'scratch', or 'auto' (from model.backbone / num_feature_levels)")
    parser.add_argument("--weights", help="the downloaded COCO-DINO checkpoint")
    parser.add_argument("--from-scratch", action="store_true", help="same as --source scratch")
    parser.add_argument("--out", help="init checkpoint to write (the report goes next to it, .json)")
    parser.add_argument("--params", default=str(DEFAULT_PARAMS), help="params YAML")
    parser.add_argument("--variant", default=None, help="named variant of the params")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help=f"override a params value {SET_HELP}")
    parser.add_argument("--categories", choices=sorted(CATEGORY_SETS), default="nocs",
                        help="category set giving K when model.num_classes is null (the names of "
                             "yopo.categories and of workflow.suites.<s>.categories)")


def run(args: argparse.Namespace) -> int:
    from ..model import checkpoints as ck

    if args.list:
        for s in ck.SOURCES.values():
            print(f"{s.name:22s} {s.filename:42s} {s.layout:13s} sha256={s.sha256 or 'unknown'} "
                  f"{'url' if s.urls else 'manual: ' + str(s.manual)}")
        return 0
    if args.fetch:
        if not args.dest:
            raise YopoError("--fetch needs --dest")
        if args.fetch not in ck.SOURCES:
            raise YopoError(f"unknown source {args.fetch!r}; see --list")
        ck.download(args.fetch, args.dest, url=args.url)
        return 0
    if not args.out:
        raise YopoError("--out is required (or use --fetch / --list)")
    if ck.report_path_for(args.out) == Path(args.out):  # X.json: the report would overwrite the checkpoint
        raise ConfigError(f"--out {args.out}: the report goes to <out>.json, so the checkpoint cannot be a .json "
                          "file (use e.g. .pth)")
    check_output(args.out)
    params = load_params(args.params, variant=args.variant, overrides=args.overrides)
    model_p = params["model"]
    source = "scratch" if args.from_scratch else args.source
    if source == "auto":
        source = ck.default_source(model_p["backbone"], int(model_p["num_feature_levels"]))
    if source != "scratch":
        ck.require_weights(source, args.weights)  # fail before building a large model
    import torch  # here, not at the top: `python -m yopo --help` starts without torch

    torch.manual_seed(int(params.get("seed", 0)))
    from ..model import build_model

    k = model_p.get("num_classes") or CATEGORY_SETS[args.categories].num_classes
    model = build_model(params, num_classes=int(k))
    path, rep, report = ck.make_init(model, args.out, source, args.weights, seed=int(params.get("seed", 0)))
    c = report.to_json()["counts"]
    print(f"{path}: init from {source} (loaded {c['loaded']}, reduced {c['reduced']}, re-initialised "
          f"{c['reinitialised']}, new {c['new']}, ignored {c['ignored']}); report {rep}")
    return 0
