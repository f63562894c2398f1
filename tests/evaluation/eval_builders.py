"""Small builders for hand-made evaluation records."""

from __future__ import annotations

import numpy as np
from yopo.geometry.rotations import random_rotation


def roty(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rotz(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def record(gt=(), pred=(), image_id="img"):
    """gt: list of (cls, R, t, size[, handle]); pred: list of (cls, score, R, t, size)."""
    gt, pred = list(gt), list(pred)
    return {
        "image_id": image_id,
        "gt_class_ids": np.array([g[0] for g in gt], dtype=np.int64),
        "gt_R": np.array([g[1] for g in gt], dtype=float).reshape(-1, 3, 3),
        "gt_t": np.array([g[2] for g in gt], dtype=float).reshape(-1, 3),
        "gt_size": np.array([g[3] for g in gt], dtype=float).reshape(-1, 3),
        "gt_handle_visibility": np.array([g[4] if len(g) > 4 else 1 for g in gt], dtype=np.int64),
        "pred_class_ids": np.array([p[0] for p in pred], dtype=np.int64),
        "pred_scores": np.array([p[1] for p in pred], dtype=float),
        "pred_R": np.array([p[2] for p in pred], dtype=float).reshape(-1, 3, 3),
        "pred_t": np.array([p[3] for p in pred], dtype=float).reshape(-1, 3),
        "pred_size": np.array([p[4] for p in pred], dtype=float).reshape(-1, 3),
    }


def random_records(seed: int, n_images: int, n_classes: int = 6, ties: bool = True):
    """Random scenes with misses, duplicates, junk, exact copies, score ties and duplicate GTs."""
    rng = np.random.default_rng(seed)
    sizes = rng.uniform(0.06, 0.3, (n_classes, 3))
    out = []
    for i in range(n_images):
        n = int(rng.integers(0, 6))
        gt = []
        for _ in range(n):
            c = int(rng.integers(1, n_classes + 1))
            gt.append((c, random_rotation(rng), [rng.uniform(-.3, .3), rng.uniform(-.2, .2), rng.uniform(.5, 1.2)],
                       sizes[c - 1] * rng.uniform(.8, 1.2, 3), int(rng.integers(0, 2))))
        if n >= 2 and rng.random() < 0.1:
            gt[1] = gt[0]
        pred = []
        for g in gt:
            if rng.random() < 0.15:
                continue
            for d in range(1 + int(rng.random() < 0.2)):
                u = rng.random()
                if u < 0.1:
                    R, t, s = g[1], np.array(g[2]), g[3]
                else:
                    R = g[1] @ roty(rng.normal(0, 6)) @ rotz(rng.normal(0, 6))
                    t = np.array(g[2]) + rng.normal(0, 0.02, 3)
                    s = g[3] * rng.uniform(.85, 1.2, 3)
                pred.append((g[0], rng.uniform(.3, 1) * (.7 if d else 1), R, t, s))
        for _ in range(int(rng.integers(0, 6))):
            c = int(rng.integers(1, n_classes + 1))
            pred.append((c, rng.uniform(0, .3), random_rotation(rng),
                         [rng.uniform(-.3, .3), rng.uniform(-.2, .2), rng.uniform(.5, 1.2)], sizes[c - 1]))
        rec = record(gt, pred, image_id=f"img{i}")
        if ties and rng.random() < 0.2:
            rec["pred_scores"] = np.round(rec["pred_scores"], 1)
        out.append(rec)
    return out


