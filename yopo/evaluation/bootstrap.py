"""How far a reading would move with another draw of test scenes: bootstrap intervals.

A held-out reading is a mean of per-class APs over one finite set of images. Another set of as
many images from the same distribution reads differently, by several points of mAP on the
96-image synthetic test split, and the AP of a small set reads high on average (measured; VOC
AP's precision envelope is a running maximum, which a noisier curve lifts). Both decide whether a
difference between two runs means anything (docs/tiny_model.md, "How precise a reading is").

The bootstrap (Davison and Hinkley, *Bootstrap Methods and their Application*, 1997) estimates
both from the one set: draw as many scenes as the set holds, with replacement, recompute every
metric, repeat. Scenes, not images, are the units drawn, because the frames of one scene share
their objects and so their errors (:func:`scene_groups`); a set whose image ids name no scene
folder is drawn by image. The recomputation is exact and cheap because the protocols' greedy
matching never crosses images (it runs per image and class): each image's match flags
(:class:`~yopo.evaluation.nocs_metrics.Matches`) hold in any multiset of images, and only the
APs are recomputed. A class without GT in a resample is left out of that resample's mean, as
the evaluator leaves it out of a reading's.

Reported per metric: the standard deviation of the resampled readings, their mean minus the
reading (the bias estimate: positive where small sets read high) and the *basic* interval
``[2 r - q_hi, 2 r - q_lo]`` (``r`` the reading, ``q`` the resamples' quantiles; Davison and
Hinkley, ch. 5), clipped to the APs' range [0, 100]. Unlike the plain percentile interval it
moves against the bias, and it contains the reading of ten times the images more often (92 against
57 % for IoU25 in the measurement of docs/tiny_model.md; too rarely for 10cm, 72 %). The interval
describes the test sample only: a second training run (another seed) moves a reading by its own
amount on top.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from ..categories import CategorySet
from .nocs_metrics import METRIC_NAMES, Matches, class_average_precisions, class_mean


def scene_groups(image_ids: Sequence[str | None]) -> np.ndarray:
    """One group index per image: its scene, the folder in its id (``Real/test/scene_1/0000`` ->
    ``Real/test/scene_1``; CAMERA25's and HouseCat6D's ids name their scene folder the same way).
    An id without a folder (or none) is a group of its own."""
    keys = [(i, None) if not iid or "/" not in str(iid) else (None, str(iid).rsplit("/", 1)[0])
            for i, iid in enumerate(image_ids)]
    index: dict[Any, int] = {}
    return np.array([index.setdefault(k, len(index)) for k in keys], dtype=np.int64)


def check_bootstrap(resamples: int, level: float) -> None:
    """Refuse a resample count below 1 or a level outside (0, 1), naming the value."""
    if isinstance(resamples, bool) or int(resamples) != resamples or resamples < 1:
        raise ValueError(f"bootstrap resamples: {resamples!r} is not a positive integer")
    if not 0 < level < 1:
        raise ValueError(f"bootstrap level: {level!r} is not in (0, 1)")


def bootstrap_intervals(matches: Matches, categories: CategorySet, resamples: int = 1000, level: float = 0.9,
                        seed: int = 0, groups: np.ndarray | None = None) -> dict[str, Any]:
    """Bootstrap spread, bias and basic intervals of the reported (class-mean) metrics.

    Args:
        matches: the evaluator's matching of the whole set (:func:`~yopo.evaluation.nocs_metrics.match_flat`).
        categories: the protocol's category set.
        resamples: number of resampled sets (each of as many groups as the set has).
        level: the interval's coverage, in (0, 1).
        seed: seed of the draws (the same seed gives the same figures).
        groups: a label of the group (scene) of each image, in the order of the records
            (:func:`scene_groups`); ``None``: every image is its own group.

    Returns:
        ``{"resamples", "level", "seed", "units", "groups", "mean": {metric: {"low", "high",
        "std", "bias"}}}`` in percent, ``units`` "scenes" or "images" and ``groups`` their number
        (``None`` figures for a metric without a reading or defined in no resample).
    """
    check_bootstrap(resamples, level)
    n = int(matches.num_images)
    if groups is None:
        groups = np.arange(n)
    groups = np.asarray(groups)
    if groups.shape != (n,):
        raise ValueError(f"bootstrap groups: {groups.shape[0] if groups.ndim else 0} entries for {n} images")
    _, groups = np.unique(groups, return_inverse=True)  # any labels -> 0 .. n_groups - 1
    n_groups = int(groups.max()) + 1 if n else 0
    reading, _ = class_mean(class_average_precisions(matches, categories))
    rng = np.random.default_rng(seed)
    draws: dict[str, list[float]] = {k: [] for k in METRIC_NAMES}
    for _ in range(int(resamples)):
        drawn = np.bincount(rng.integers(0, n_groups, n_groups), minlength=n_groups) if n_groups else groups
        mean, _ = class_mean(class_average_precisions(matches, categories, drawn[groups]))
        for k, v in mean.items():
            if v is not None:
                draws[k].append(v)
    out: dict[str, dict[str, float | None]] = {}
    for k, vals in draws.items():
        r = reading[k]
        if r is None or not vals:
            out[k] = {"low": None, "high": None, "std": None, "bias": None}
            continue
        a = np.asarray(vals)
        q_lo, q_hi = np.quantile(a, [(1 - level) / 2, (1 + level) / 2])
        out[k] = {"low": float(max(2 * r - q_hi, 0.0)), "high": float(min(2 * r - q_lo, 100.0)), "std": float(a.std()),
                  "bias": float(a.mean() - r)}
    units = "scenes" if n_groups < n else "images"
    return {"resamples": int(resamples), "level": float(level), "seed": int(seed), "units": units,
            "groups": n_groups, "mean": out}


def format_intervals(metrics: dict[str, Any], names: tuple[str, ...] = ("IoU25", "IoU50", "10cm", "10deg10cm")) -> str:
    """One line: each named mean with its interval and spread, e.g. ``IoU25 37.1 [29.7, 42.2] sd 3.9``."""
    b = metrics["bootstrap"]
    parts = []
    for k in names:
        v, iv = metrics["mean"].get(k), b["mean"].get(k) or {}
        if v is not None and iv.get("low") is not None:
            parts.append(f"{k} {v:.1f} [{iv['low']:.1f}, {iv['high']:.1f}] sd {iv['std']:.1f}")
    return (f"{100 * b['level']:g} % intervals ({b['resamples']} resamples of the {b['groups']} {b['units']}): "
            + ", ".join(parts))


__all__ = ["bootstrap_intervals", "check_bootstrap", "format_intervals", "scene_groups"]
