"""Synthetic generator throughput at 640x480 on one core (target: >= 10 images/s end to end).

    OMP_NUM_THREADS=1 python benchmarks/bench_synth.py [--images 60] [--flavour real camera]

Reports, per flavour, images/s for rendering alone (in memory) and for the whole
generator (rendering + PNG encoding + writing + test-split GT pickles), in a
temporary folder that is removed afterwards. Each rate is given by wall clock and
by process CPU time: on a shared machine the wall-clock rate is depressed by the
other processes, while the CPU-time rate is what one dedicated core delivers
(minus disk waits, which the wall-clock rate includes).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, before numpy/cv2 start their thread pools

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import cv2  # noqa: E402

from yopo.data import synthetic as S  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", type=int, default=60, help="images per flavour (default 60)")
    ap.add_argument("--flavour", nargs="+", default=["real", "camera"], choices=S.FLAVOURS)
    ap.add_argument("--split", default="test", choices=S.SPLITS, help="test also writes the GT pickles")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    try:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # pin to one core where allowed
    except (AttributeError, OSError):
        pass
    results = {"machine": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
               "omp_num_threads": os.environ.get("OMP_NUM_THREADS"), "width": args.width, "height": args.height}
    S.render_scene(args.seed, "real", "train", 0, 0, width=args.width, height=args.height)  # warm caches
    for flavour in args.flavour:
        frames = S._frames_per_scene(flavour, S.SceneOptions())
        t0, c0 = time.perf_counter(), time.process_time()
        pool = S.ModelPool(args.seed + 1, flavour, args.split, S.SceneOptions().models_per_class)
        K = S.flavour_intrinsics(flavour, args.width, args.height)
        opts = S.SceneOptions()
        # rendering only: scenes, layouts and frames (noise included) as generate_dataset draws them
        for plan in S.plan_scenes(flavour, args.images, opts):
            rng = S.scene_rng(args.seed + 1, flavour, args.split, plan.index)
            layout = S.sample_layout(rng, pool, opts, frames, K, args.width, args.height)
            for _ in S.render_frames(layout, rng, K, args.width, args.height, opts, args.seed + 1, plan.index,
                                     plan.frames):
                pass
        render_wall, render_cpu = time.perf_counter() - t0, time.process_time() - c0
        with tempfile.TemporaryDirectory(prefix="bench_synth_") as tmp:
            t0, c0 = time.perf_counter(), time.process_time()
            summary = S.generate_dataset(tmp, flavour, args.split, args.images, seed=args.seed + 2,
                                         width=args.width, height=args.height)
            total, total_cpu = time.perf_counter() - t0, time.process_time() - c0
            mb = sum(p.stat().st_size for p in Path(tmp).rglob("*") if p.is_file()) / 2**20
        n = args.images
        results[flavour] = {"render_only_images_per_s_wall": round(n / render_wall, 2),
                            "render_only_images_per_s_cpu": round(n / render_cpu, 2),
                            "end_to_end_images_per_s_wall": round(n / total, 2),
                            "end_to_end_images_per_s_cpu": round(n / total_cpu, 2),
                            "images": n, "MiB_written": round(mb, 1),
                            "visible_instances": summary["visible_instances_written"]}
        print(f"{flavour:6s}: render {n / render_wall:6.1f} img/s wall ({n / render_cpu:6.1f} by CPU time), "
              f"end-to-end {n / total:6.1f} img/s wall ({n / total_cpu:6.1f} by CPU time), {mb:.0f} MiB",
              file=sys.stderr)
        try:
            load = os.getloadavg()[0]
        except OSError:
            load = float("nan")
        results[flavour]["load_average_1min"] = round(load, 2)
    print(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
