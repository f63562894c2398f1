"""Forward latency and peak memory of plain DINO (R50 or Swin-L, 4-scale, 91 classes, 900 queries).

Default: R50-4scale, 480x640, batch 1, eval, 2 threads, 1 warm-up + median of 5, random weights
and image; run once per deformable-attention core ("gather" = ours, "grid_sample" = the
reference's pure-PyTorch formulation), each in a fresh subprocess so that its peak RSS is its own.

    python benchmarks/bench_dino.py                       # CPU, both cores, R50
    python benchmarks/bench_dino.py --backbone swinl --runs 3
    python benchmarks/bench_dino.py --device cuda --runs 20 --warmup 5   # ms per image on a GPU

Reference figure (shared/reference/dino.md, IDEA-Research/DINO's own pure-PyTorch path on a
2-core CPU, torch 2.14.1): 4.59 s (backbone 0.77, encoder 3.02, decoder 0.65). The ratio to it
is printed for the ``gather`` run only, and only at the reference's setup (CPU, R50, 4 levels,
fp32, 480x640, batch 1, 2 threads); otherwise the script says why there is none.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
#: The stages timed, as dotted module paths of DINO (for yopo.bench.part_timer).
STAGES = {"backbone": ("backbone",), "encoder": ("transformer.encoder",), "decoder": ("transformer.decoder",)}
#: The setup of the official reference figure (--reference-s): only a gather run at it gets a ratio.
REFERENCE_SETUP = {"device": "cpu", "backbone": "r50", "height": 480, "width": 640, "batch": 1, "threads": 2,
                   "levels": 4, "dtype": "fp32"}


def run_one(args: argparse.Namespace) -> dict:
    import torch

    sys.path.insert(0, str(REPO))
    from yopo.bench import part_timer
    from yopo.model.dino import DINO

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    dev = torch.device(args.device)
    model = DINO(backbone=args.backbone, num_feature_levels=args.levels, attn_impl=args.impl).eval().to(dev)
    if args.dtype == "bf16":
        model = model.to(torch.bfloat16)
    dtype = next(model.parameters()).dtype
    h, w = args.height, args.width
    images = torch.randn(args.batch, 3, h, w, device=dev, dtype=dtype)
    masks = torch.zeros(args.batch, h, w, dtype=torch.bool, device=dev)
    stages: dict[str, list[float]] = {k: [] for k in STAGES}

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize()

    times, cpu_times = [], []
    # the stage hooks (yopo.bench's, synchronising on CUDA) stay on for the end-to-end times too
    with torch.inference_mode(), part_timer(model, dev, STAGES) as timer:
        for i in range(args.warmup + args.runs):
            timer.reset()
            sync()
            t0, c0 = time.perf_counter(), time.process_time()
            model(images, masks)
            sync()
            if i >= args.warmup:
                times.append(time.perf_counter() - t0)
                cpu_times.append(time.process_time() - c0)
                for k in stages:
                    if k not in timer.missing:
                        stages[k].append(timer.totals[k])
    res = {
        "impl": args.impl, "backbone": args.backbone, "levels": args.levels, "size": [h, w], "batch": args.batch,
        "device": args.device, "dtype": str(dtype).replace("torch.", ""), "threads": args.threads,
        "runs_s": [round(t, 4) for t in times], "median_s": statistics.median(times),
        "min_s": min(times), "cpu_median_s": statistics.median(cpu_times),
        "stages_median_s": {k: round(statistics.median(v), 4) for k, v in stages.items() if v},
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "torch": torch.__version__,
    }
    if dev.type == "cuda":
        res["peak_cuda_mb"] = torch.cuda.max_memory_allocated() / 2**20
        res["gpu"] = torch.cuda.get_device_name()
    return res


def reference_ratio(results: list[dict], args: argparse.Namespace) -> str:
    """The line comparing ours (the ``gather`` run) with the official reference, or why there is none."""
    differ = [f"--{k}={getattr(args, k)} (reference {v})" for k, v in REFERENCE_SETUP.items() if getattr(args, k) != v]
    ours = next((r for r in results if r["impl"] == "gather"), None)
    if ours is None:
        return "no ratio to the official reference: it compares the gather implementation, which was not run"
    if differ:
        return "no ratio to the official reference: its setup differs in " + ", ".join(differ)
    return (f"ratio ours (gather)/official-reference ({args.reference_s} s): "
            f"{ours['median_s'] / args.reference_s:.2f} (target <= 0.70)")


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _non_negative(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--backbone", default="r50", choices=["r50", "swinl"])
    p.add_argument("--levels", type=int, default=4, choices=[4, 5])
    p.add_argument("--height", type=_positive, default=480)
    p.add_argument("--width", type=_positive, default=640)
    p.add_argument("--batch", type=_positive, default=1)
    p.add_argument("--threads", type=_positive, default=2)
    p.add_argument("--warmup", type=_non_negative, default=1)
    p.add_argument("--runs", type=_positive, default=5)
    p.add_argument("--device", default="cpu")
    p.add_argument("--dtype", default="fp32", choices=["fp32", "bf16"])
    p.add_argument("--impl", default="both", choices=["both", "gather", "grid_sample"])
    p.add_argument("--reference-s", type=float, default=4.59, help="official pure-PyTorch latency to compare with")
    p.add_argument("--json", help="also write the results here")
    p.add_argument("--_child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args._child:
        print(json.dumps(run_one(args)))
        return 0
    impls = ["gather", "grid_sample"] if args.impl == "both" else [args.impl]
    results = []
    for impl in impls:
        cmd = [sys.executable, __file__, "--_child", "--impl", impl] + [
            f"--{k}={getattr(args, k)}" for k in ("backbone", "levels", "height", "width", "batch", "threads", "warmup", "runs", "device", "dtype")
        ]
        env = dict(os.environ, OMP_NUM_THREADS=str(args.threads))
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
        if proc.returncode != 0:
            raise SystemExit(f"{impl} run failed (rc {proc.returncode}):\n{proc.stderr[-3000:]}")
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        results.append(r)
        ms = r["median_s"] * 1000 / r["batch"]
        print(f"{impl:12s} {r['backbone']}-{r['levels']}scale {r['size'][0]}x{r['size'][1]} bs{r['batch']} {r['device']} {r['dtype']} "
              f"{r['threads']} threads: median {r['median_s']:.3f} s ({ms:.1f} ms/img), min {r['min_s']:.3f} s, CPU time {r['cpu_median_s']:.3f} s, "
              f"runs {r['runs_s']}, stages {r['stages_median_s']}, "
              f"peak RSS {r['peak_rss_mb']:.0f} MB" + (f", peak CUDA {r['peak_cuda_mb']:.0f} MB on {r['gpu']}" if "gpu" in r else ""))
    print(reference_ratio(results, args))
    if len(results) == 2:
        print(f"ratio gather/grid_sample (same process setup, same machine): {results[0]['median_s'] / results[1]['median_s']:.2f}")
    print("note: timings on a shared machine are noisy; compare only figures from the same run")
    if args.json:
        sys.path.insert(0, str(REPO))
        from yopo.io import write_json_atomic

        write_json_atomic(args.json, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
