"""Training-step time and peak memory.

CPU (default): the ``tiny`` variant (320x240, batch 4) — ms per optimizer step, images/s and
peak RSS, with random images and random but valid 9D targets (no dataset needed), 2 threads.
GPU (``--device cuda``, code path only where no GPU is present): the paper's R50 model
(base params) at batch 4, 640x480, bf16 autocast — images/s and ``torch.cuda.max_memory_allocated``.

    python benchmarks/bench_train.py                         # tiny on CPU, 2 threads
    python benchmarks/bench_train.py --threads 1 --steps 5
    python benchmarks/bench_train.py --batch 2 --set train.amp_cpu=true   # bf16 autocast on CPU
    python benchmarks/bench_train.py --device cuda           # R50, batch 4, one GPU

Each configuration runs 1 warm-up step plus ``--steps`` timed steps (median and mean reported)
of the real loop body (:meth:`yopo.train.engine.Trainer._train_step`: forward, SetCriterion,
backward, clipping, AdamW). On a shared machine the wall figures include the contention; the
CPU seconds per step (all threads) do not.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def random_batch(batch: int, width: int, height: int, num_classes: int, max_objects: int = 5, seed: int = 0):
    """Images + valid targets as ``yopo.data.dataset.collate_fn`` returns them."""
    import numpy as np
    import torch

    from yopo.categories import REAL_INTRINSICS, intrinsics_matrix
    from yopo.geometry.camera import scale_intrinsics
    from yopo.geometry.rotations import random_rotation

    g = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    K = torch.as_tensor(intrinsics_matrix(*REAL_INTRINSICS), dtype=torch.float32)
    K = torch.as_tensor(scale_intrinsics(K.numpy(), width / 640.0, height / 480.0), dtype=torch.float32)
    images = torch.randn(batch, 3, height, width, generator=g)
    masks = torch.zeros(batch, height, width, dtype=torch.bool)
    targets = []
    for b in range(batch):
        n = int(rng.integers(1, max_objects + 1))
        t = torch.tensor(np.stack([rng.uniform(-0.2, 0.2, n), rng.uniform(-0.15, 0.15, n), rng.uniform(0.5, 1.2, n)], 1),
                         dtype=torch.float32)
        uvw = t @ K.T
        c2d = uvw[:, :2] / uvw[:, 2:3] / torch.tensor([width, height])
        wh = torch.tensor(rng.uniform(0.08, 0.3, (n, 2)), dtype=torch.float32)
        R = torch.as_tensor(random_rotation(rng, n), dtype=torch.float32).reshape(n, 3, 3)
        targets.append({
            "labels": torch.as_tensor(rng.integers(0, num_classes, n), dtype=torch.int64),
            "boxes": torch.cat([c2d.clamp(0.1, 0.9), wh], 1), "R": R, "t": t,
            "size": torch.tensor(rng.uniform(0.05, 0.3, (n, 3)), dtype=torch.float32), "center2d": c2d,
            "depth": t[:, 2].clone(), "K": K.clone(), "symmetric": torch.zeros(n, dtype=torch.bool),
            "handle_visible": torch.ones(n, dtype=torch.bool), "size_hw": torch.tensor([height, width]),
            "orig_size": torch.tensor([height, width]), "image_id": f"bench/{b}", "category_set": "nocs"})
    return images, masks, targets


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--variant", default=None, help="default: tiny on CPU, base (R50) on CUDA")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override a params value, e.g. --set model.dn.number=20 (repeatable)")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--size", type=int, nargs=2, default=None, metavar=("W", "H"),
                    help="default: the variant's train.input_size, else 640 480")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    a = ap.parse_args(argv)
    for name, value in (("--steps", a.steps), ("--batch", a.batch), ("--threads", a.threads)):
        if value < 1:
            ap.error(f"{name} must be >= 1, got {value}")
    if a.size is not None and min(a.size) < 1:
        ap.error(f"--size {a.size[0]} {a.size[1]}: width and height must be >= 1")
    sys.path.insert(0, str(REPO))
    import torch

    try:
        dev = torch.device(a.device)
    except RuntimeError:
        ap.error(f"--device {a.device}: not a torch device (cpu, cuda or cuda:N)")
    if dev.type == "cuda" and not torch.cuda.is_available():
        ap.error(f"--device {a.device}: CUDA is not available on this machine")

    from yopo.config import load_params
    from yopo.train.engine import Trainer
    from yopo.train.settings import settings_from_params
    from yopo.train.step import YopoStep
    from yopo.model.yopo import build_model
    from yopo.train.losses import build_criterion

    torch.set_num_threads(a.threads)
    cuda = a.device.startswith("cuda")
    variant = a.variant if a.variant is not None else (None if cuda else "tiny")
    params = load_params(variant=variant, overrides=a.overrides)
    size = a.size or params["train"]["input_size"] or [640, 480]
    W, H = int(size[0]), int(size[1])
    torch.manual_seed(0)
    model = build_model(params, 6).to(dev)
    crit = build_criterion(params, 6).to(dev)
    st = settings_from_params(params)
    st.batch_size_per_gpu = st.global_batch_size = a.batch
    st.num_workers = 0
    batch = random_batch(a.batch, W, H, 6)
    data = [batch] * (a.steps + 1)

    class Fixed(torch.utils.data.Dataset):  # the Trainer needs a dataset; the timed loop feeds `data`
        def __len__(self):
            return a.batch

        def __getitem__(self, i):
            return i

    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        tr = Trainer(model, YopoStep(crit, dev), Fixed(), lambda x: x, st, tmp, dev)
        it = iter(data)
        times, cpu_times = [], []
        if cuda:
            torch.cuda.reset_peak_memory_stats()
        for k in range(a.steps + 1):
            if cuda:
                torch.cuda.synchronize()
            t0, c0 = time.perf_counter(), time.process_time()
            tr._train_step(it, 0, lr_dropped=False)  # as the loop's first step
            if cuda:
                torch.cuda.synchronize()
            if k:
                times.append(time.perf_counter() - t0)
                cpu_times.append(time.process_time() - c0)
    med = statistics.median(times)
    out = {
        "device": str(dev), "variant": variant or "base", "backbone": params["model"]["backbone"],
        "params_M": round(sum(p.numel() for p in model.parameters()) / 1e6, 3), "batch": a.batch,
        "input_size": [W, H], "threads": a.threads, "amp": tr.use_amp, "steps": len(times),
        "ms_per_step_median": round(1000 * med, 1), "ms_per_step_mean": round(1000 * statistics.mean(times), 1),
        "images_per_s": round(a.batch / med, 2),
        # CPU seconds of all threads per step: on a shared machine, CPU / threads estimates the
        # wall time the step would take on dedicated cores (exactly so for --threads 1)
        "cpu_s_per_step_median": round(statistics.median(cpu_times), 3),
        "peak_rss_MB": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }
    if cuda:
        out["peak_gpu_MB"] = round(torch.cuda.max_memory_allocated() / 2**20, 1)
        out["gpu"] = torch.cuda.get_device_name()
    print(json.dumps(out, indent=2))
    if a.json:
        from yopo.io import write_json_atomic

        write_json_atomic(a.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
