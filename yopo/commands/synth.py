"""``python -m yopo synth``: write a synthetic dataset in the official NOCS layout."""

from __future__ import annotations

import argparse
import json

from . import SET_HELP
from ..config import DEFAULT_PARAMS, load_params, validate_params, without_keys
from ..data.synthetic import FLAVOURS, SPLITS, generate_dataset, options_from_params

HELP = ("Generate a synthetic NOCS-format dataset (REAL-like or CAMERA-like flavour: images, masks, "
        "NOCS maps, depth, meta, object models, test GT pickles).")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="output root (gets Real/ or CAMERA/, obj_models/, gts/, results/)")
    parser.add_argument("--flavour", required=True, choices=FLAVOURS,
                        help="real: Real/{train,test}/scene_k, REAL intrinsics, uint16 depth; "
                             "camera: CAMERA/{train,val}/XXXXX, CAMERA intrinsics, RG-encoded depth")
    parser.add_argument("--split", default="train", choices=SPLITS,
                        help="train or test (CAMERA test is written as val); test also writes GT pickles")
    parser.add_argument("--num", type=int, default=None,
                        help="number of images (default: params data.synthetic.<flavour>.<split>)")
    parser.add_argument("--seed", type=int, default=None, help="seed (default: params data.synthetic.seed)")
    parser.add_argument("--width", type=int, default=None, help="image width (default: params data.synthetic.width)")
    parser.add_argument("--height", type=int, default=None, help="image height (default: params data.synthetic.height)")
    parser.add_argument("--params", default=str(DEFAULT_PARAMS), help="params YAML (default: params.yaml)")
    parser.add_argument("--variant", default=None, help="named params variant to apply")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help=f"override a params value, e.g. --set data.synthetic.max_objects=3 {SET_HELP}")
    parser.add_argument("--jobs", type=int, default=1,
                        help="render scenes in this many processes (same output as 1; default 1)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")


def _check_flags(params: dict, args: argparse.Namespace) -> None:
    """The schema's checks of the settings ``--num/--seed/--width/--height`` replace, as errors naming the
    flag and the setting (``--seed -1: data.synthetic.seed: -1 is less than the minimum of 0``)."""
    flags = {"--num": (args.flavour, args.split, args.num), "--seed": ("seed", args.seed),
             "--width": ("width", args.width), "--height": ("height", args.height)}
    for flag, (*keys, value) in flags.items():
        if value is None:
            continue
        candidate = without_keys(params, ["_variant"])  # a copy, without load_params' bookkeeping key
        section = candidate["data"]["synthetic"]
        for key in keys[:-1]:
            section = section[key]
        section[keys[-1]] = value
        validate_params(candidate, f"{flag} {value}")


def run(args: argparse.Namespace) -> int:
    params = load_params(args.params, variant=args.variant, overrides=args.overrides)
    _check_flags(params, args)
    syn = params["data"]["synthetic"]
    num = args.num if args.num is not None else syn[args.flavour][args.split]
    summary = generate_dataset(
        args.out, args.flavour, args.split, num,
        seed=syn["seed"] if args.seed is None else args.seed,
        width=syn["width"] if args.width is None else args.width,
        height=syn["height"] if args.height is None else args.height,
        progress=not args.quiet,
        jobs=args.jobs,
        **options_from_params(syn),
    )
    brief = {k: summary[k] for k in ("flavour", "split", "num_images", "num_scenes", "images_written",
                                     "images_skipped", "images_per_second", "mugs_handle_hidden")}
    print(json.dumps(brief))
    return 0
