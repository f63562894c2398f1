"""``python -m yopo bench``: the paper's inference-time breakdown (backbone, transformer, pose head).

    python -m yopo bench --variant swinl --device cuda --out results/bench/inference_swinl.json

The JSON has ``total_ms, fps, backbone_ms, transformer_ms, pose_head_ms`` (what ``yopo tables``
puts in tables/inference_time.md), the device, and the full breakdown under ``ms_per_image``.
The summary line on stderr gives the end-to-end figures of the un-hooked run, then the parts of
the hooked run beside that run's forward time (``forward_hooked`` = parts + ``other``).
"""

from __future__ import annotations

import argparse
import json
import sys

from ..io import ConfigError, write_json_atomic

HELP = "Time YOPO inference (ms per image, FPS) split into backbone, transformer and pose head."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--params", default=None, help="params file (default params.yaml)")
    parser.add_argument("--variant", default=None, help="named variant, e.g. swinl or tiny (a or a+b)")
    parser.add_argument("--images", type=int, default=100, help="timed images (default 100)")
    parser.add_argument("--warmup", type=int, default=10, help="untimed warm-up passes (default 10)")
    parser.add_argument("--input-size", type=int, nargs=2, default=[640, 480], metavar=("W", "H"),
                        help="input width and height (default 640 480, the NOCS images)")
    parser.add_argument("--batch-size", type=int, default=1, help="images per forward (default 1, as the paper)")
    parser.add_argument("--device", default="auto", help="auto | cpu | cuda | cuda:N")
    parser.add_argument("--num-classes", type=int, default=6, help="class count of the heads (6 NOCS, 10 HouseCat6D)")
    parser.add_argument("--amp", action="store_true", help="bf16 autocast on CUDA")
    parser.add_argument("--label", default=None, help="name of this row in the summary table")
    parser.add_argument("--out", default=None, help="bench JSON to write (default: print it)")


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    from . import check_min, check_output
    from .. import bench

    from ..config import load_params

    params = load_params(args.params, args.variant)
    if args.images < 1 or args.warmup < 0:
        raise ConfigError(f"--images {args.images} must be >= 1 and --warmup {args.warmup} >= 0")
    if min(args.input_size) < 1:
        raise ConfigError(f"--input-size {args.input_size[0]} {args.input_size[1]}: width and height must be >= 1")
    check_min(args.num_classes, "--num-classes", 1)
    check_output(args.out)
    res = bench.benchmark_model(params, args.images, args.warmup, args.input_size, args.batch_size, args.device,
                                args.num_classes, args.amp, args.label, _log)
    ms = res["ms_per_image"]
    # two runs: end to end without hooks (total, forward and post-processing, each its own median),
    # and the hooked run the parts come from (they add up to its forward time, not to the total)
    _log(f"bench {res['label']} on {res['device']}: {ms['total']:.1f} ms/img ({res['fps']:.1f} FPS) end to end "
         f"(un-hooked run: forward {ms['forward']:.1f}, post-processing {ms['postprocess']:.1f}); "
         f"hooked run, forward {ms['forward_hooked']:.1f} ms = backbone {ms['backbone']:.1f} + transformer "
         f"{ms['transformer']:.1f} + pose head {ms['pose_head']:.1f} + other {ms['other']:.1f}")
    if args.out:
        write_json_atomic(args.out, res)
    else:
        print(json.dumps(res, indent=2))
    return 0
