"""Loader throughput: PNG decode + exact 9D augmentation + normalisation + collate at 640x480.

    python benchmarks/bench_loader.py [--images 64] [--workers 2] [--batch-size 4] [--epochs 3]

Builds a small synthetic REAL-like train index in a temporary folder (yopo.data.synthetic +
yopo.data.nocs), then iterates a torch DataLoader over YopoDataset(train=True) with the
params.yaml augmentation and prints images/s (first epoch excluded as warm-up). As in training
(``yopo.train.engine.Trainer._loader``), the loader is built afresh each epoch without persistent
workers, so every epoch's figure includes the start-up of its workers and each epoch's workers
see that epoch's augmentation draws (``set_epoch``). Target: >= 150 images/s with 2 workers on
2 cores.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import cv2  # noqa: E402
import torch  # noqa: E402
from torch.utils.data import DataLoader  # noqa: E402

from yopo.config import load_params  # noqa: E402
from yopo.data.dataset import YopoDataset, collate_fn  # noqa: E402
from yopo.data.nocs import prepare_nocs  # noqa: E402
from yopo.data.synthetic import generate_dataset  # noqa: E402


def _worker_init(_: int) -> None:
    torch.set_num_threads(1)


def epoch_loader(ds, epoch: int, batch_size: int, workers: int, collate=collate_fn) -> DataLoader:
    """The loader of one epoch, built as training builds it (``yopo.train.engine.Trainer._loader``):
    afresh, without persistent workers, after ``ds.set_epoch(epoch)`` so that its workers copy
    this epoch's dataset (persistent workers would keep repeating the first epoch's draws)."""
    ds.set_epoch(epoch)
    return DataLoader(ds, batch_size=batch_size, shuffle=True, num_workers=workers, collate_fn=collate,
                      worker_init_fn=_worker_init if workers else None, persistent_workers=False, drop_last=False)


def make_train_index(folder: str | Path, images: int, prepare_params: dict) -> Path:
    """Generate ``images`` REAL-like synthetic train images under ``folder`` and prepare their index."""
    root = Path(folder) / "synthetic_real"
    generate_dataset(root, "real", "train", images, seed=0)
    index = Path(folder) / "index"
    prepare_nocs("synthetic_real", "train", root, index, prepare_params, progress=False)
    return index


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=64)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--input-size", type=int, nargs=2, default=None, metavar=("W", "H"))
    ap.add_argument("--clip-cut-boxes", action="store_true",
                    help="train.augment.exact_cut_boxes=false (no mask decode for objects cut by the border)")
    ap.add_argument("--index", default=None, help="use this prepared train index instead of generating one")
    args = ap.parse_args()
    for name, value, low in (("--images", args.images, 1), ("--workers", args.workers, 0),
                             ("--batch-size", args.batch_size, 1), ("--epochs", args.epochs, 1)):
        if value < low:
            ap.error(f"{name} must be >= {low}, got {value}")
    # One OpenCV thread per process, set here, before any OpenCV call: forked workers inherit it.
    # Setting it in a worker instead deadlocks that worker once the parent has started OpenCV's
    # thread pool (the synthetic generation below does).
    cv2.setNumThreads(1)
    params = load_params()
    params["train"]["input_size"] = args.input_size
    if args.clip_cut_boxes:
        params["train"]["augment"]["exact_cut_boxes"] = False
    with tempfile.TemporaryDirectory(prefix="yopo_bench_loader_") as tmp:
        t0 = time.perf_counter()
        index = args.index
        if index is None:
            index = make_train_index(tmp, args.images, params["data"]["prepare"])
        setup = time.perf_counter() - t0
        print(f"setup {setup:.1f} s", file=sys.stderr)
        ds = YopoDataset([index], params, train=True)
        # CPU time per image in this process (decode + augment + normalise, plus collate): the
        # figure that does not depend on how many other processes share the cores.
        n_cpu = min(len(ds), 32)
        c0 = time.process_time()
        items = [ds[i] for i in range(n_cpu)]
        for k in range(0, n_cpu, args.batch_size):
            collate_fn(items[k : k + args.batch_size])
        cpu_ms = (time.process_time() - c0) / n_cpu * 1000
        cores = max(args.workers, 1)  # workers 0: the main process loads, on one core
        print(f"CPU time per image: {cpu_ms:.1f} ms -> {cores * 1000 / cpu_ms:.0f} images/s on "
              f"{cores} dedicated core{'s' if cores > 1 else ''}", file=sys.stderr)
        rates = []
        for epoch in range(args.epochs):
            n, t = 0, time.perf_counter()
            # a fresh loader per epoch (timed with its worker start-up, which training pays too)
            for images, masks, targets in epoch_loader(ds, epoch, args.batch_size, args.workers):
                n += images.shape[0]
            dt = time.perf_counter() - t
            rates.append(n / dt)
            print(f"epoch {epoch}: {n} images in {dt:.2f} s = {n / dt:.1f} images/s", file=sys.stderr)
        steady = rates[1:] or rates
        out = {"images": len(ds), "workers": args.workers, "batch_size": args.batch_size,
               "image_size": [int(images.shape[-1]), int(images.shape[-2])], "setup_s": round(setup, 1),
               "images_per_s": round(sum(steady) / len(steady), 1), "per_epoch": [round(r, 1) for r in rates],
               "exact_cut_boxes": params["train"]["augment"]["exact_cut_boxes"],
               "cpu_ms_per_image": round(cpu_ms, 2),
               "cpu_bound_images_per_s": round(cores * 1000 / cpu_ms, 1),
               "load_average_1min": round(os.getloadavg()[0], 2), "cpus": os.cpu_count(),
               "target_images_per_s": 150}
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
