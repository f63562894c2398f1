"""Evaluation speed on a REAL275-sized synthetic set (2754 images x 100 predictions).

Prints the time of :func:`yopo.evaluation.nocs_metrics.evaluate_flat` (the vectorised
evaluator, inputs already validated and concatenated), of the full ``evaluate`` (with
validation), and of the plain per-image loop (:mod:`yopo.evaluation.loop`) on a subset,
extrapolated to the full size, plus their ratio. Target: <= 1 s on 2 cores.

    OMP_NUM_THREADS=1 python benchmarks/bench_eval.py [--images 2754] [--preds 100] [--loop-images 100]
"""

from __future__ import annotations

import argparse
import time

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from yopo.evaluation.loop import evaluate_loop
from yopo.evaluation.nocs_metrics import evaluate, evaluate_flat, flatten_records
from yopo.geometry.rotations import random_rotation

SIZES = np.array([(0.08, 0.22, 0.08), (0.16, 0.07, 0.16), (0.12, 0.09, 0.08), (0.07, 0.12, 0.07),
                  (0.35, 0.22, 0.30), (0.12, 0.10, 0.09)])


def synthetic_records(n_images: int, n_preds: int, seed: int = 0) -> list[dict]:
    """REAL275-like scenes: 3-8 objects per image; n_preds predictions (noisy TPs + low-score queries)."""
    rng = np.random.default_rng(seed)
    recs = []
    for i in range(n_images):
        n = int(rng.integers(3, MAX_OBJECTS + 1))
        cls = rng.integers(1, 7, n)
        R = random_rotation(rng, n)
        t = np.stack([rng.uniform(-0.3, 0.3, n), rng.uniform(-0.2, 0.2, n), rng.uniform(0.5, 1.2, n)], 1)
        size = SIZES[cls - 1] * rng.uniform(0.8, 1.2, (n, 3))
        m_tp = n
        m_junk = n_preds - m_tp
        jc = rng.integers(1, 7, m_junk)
        pc = np.concatenate([cls, jc])
        small = np.stack([np.eye(3)] * n)
        ang = np.deg2rad(rng.normal(0, 8, n))
        small[:, 0, 0] = small[:, 2, 2] = np.cos(ang)
        small[:, 0, 2], small[:, 2, 0] = np.sin(ang), -np.sin(ang)
        pR = np.concatenate([R @ small, random_rotation(rng, m_junk)])
        pt = np.concatenate([t + rng.normal(0, 0.03, (n, 3)),
                             np.stack([rng.uniform(-0.3, 0.3, m_junk), rng.uniform(-0.2, 0.2, m_junk),
                                       rng.uniform(0.5, 1.2, m_junk)], 1)])
        ps = np.concatenate([size * rng.uniform(0.8, 1.25, (n, 3)), SIZES[jc - 1] * rng.uniform(0.6, 1.4, (m_junk, 3))])
        sc = np.concatenate([rng.uniform(0.4, 1.0, n), rng.uniform(0.0, 0.3, m_junk)])
        recs.append(dict(image_id=f"scene/{i:04d}", gt_class_ids=cls, gt_R=R, gt_t=t, gt_size=size,
                         gt_handle_visibility=rng.integers(0, 2, n), pred_class_ids=pc, pred_scores=sc,
                         pred_R=pR, pred_t=pt, pred_size=ps))
    return recs


#: synthetic_records draws up to this many objects per image, each with one true-positive prediction
MAX_OBJECTS = 8


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=2754)
    ap.add_argument("--preds", type=int, default=100, help=f"predictions per image (at least {MAX_OBJECTS})")
    ap.add_argument("--loop-images", type=int, default=100,
                    help="images timed with the plain loop (extrapolated; at most --images are used)")
    ap.add_argument("--protocol", default="nocs")
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args(argv)
    for name, value, low in (("--images", a.images, 1), ("--loop-images", a.loop_images, 1),
                             ("--repeat", a.repeat, 1), ("--preds", a.preds, MAX_OBJECTS)):
        if value < low:
            ap.error(f"{name} must be >= {low}, got {value}"
                     + (f" (images hold up to {MAX_OBJECTS} objects, one prediction each)" if name == "--preds" else ""))
    recs = synthetic_records(a.images, a.preds)
    t0 = time.perf_counter()
    evaluate(recs, a.protocol)
    t_full = time.perf_counter() - t0
    from yopo.evaluation.io import validate_record
    flat = flatten_records([validate_record(r) for r in recs])
    times, cpu = [], []
    for _ in range(a.repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        m = evaluate_flat(flat, a.protocol)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    t_vec = min(times)
    n_loop = min(a.loop_images, a.images)  # the loop times n_loop images, scaled up to all of them
    sub = flatten_records([validate_record(r) for r in recs[:n_loop]])
    t0 = time.perf_counter()
    m_loop = evaluate_loop(sub, a.protocol)
    t_loop_sub = time.perf_counter() - t0
    m_vec_sub = evaluate_flat(sub, a.protocol)
    diff = max(abs(m_loop["mean"][k] - m_vec_sub["mean"][k]) for k in m_loop["mean"])
    t_loop = t_loop_sub * a.images / n_loop
    print(f"images={a.images} predictions/image={a.preds} protocol={a.protocol} "
          f"(predictions={m['num_predictions']}, gt={m['num_gt']})")
    print(f"vectorised evaluate_flat: {t_vec:.3f} s wall (best of {a.repeat}), {min(cpu):.3f} s CPU (all threads); "
          f"evaluate incl. validation: {t_full:.3f} s wall")
    import os
    print(f"machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} (timings are inflated under load)")
    print(f"plain per-image loop: {t_loop_sub:.2f} s for {n_loop} images -> {t_loop:.1f} s "
          f"{'extrapolated' if n_loop < a.images else 'for all'}; "
          f"ratio loop/vectorised = {t_loop / t_vec:.0f}x (max |mean diff| on the subset {diff:.2g})")
    print("mean:", {k: round(v, 2) for k, v in m["mean"].items()})


if __name__ == "__main__":
    main()
