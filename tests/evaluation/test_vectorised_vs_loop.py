"""The vectorised evaluator equals the plain per-image loop (ties, duplicates, junk, all protocols)."""

from __future__ import annotations

import pytest

from yopo.categories import HOUSECAT, NOCS
from yopo.evaluation.io import validate_records
from yopo.evaluation.loop import evaluate_loop
from yopo.evaluation.nocs_metrics import evaluate_flat, flatten_records

from eval_builders import random_records


@pytest.mark.parametrize("protocol,seed", [("nocs", 0), ("strict", 1), ("housecat", 2), ("nocs", 3)])
def test_vectorised_equals_loop(protocol, seed):
    cats = HOUSECAT if protocol == "housecat" else NOCS
    flat = flatten_records(validate_records(random_records(seed, 40, cats.num_classes), cats))
    a = evaluate_flat(flat, protocol)
    b = evaluate_loop(flat, protocol)
    for cls, vals in b["per_class"].items():
        for k, v in vals.items():
            if v is None:
                assert a["per_class"][cls][k] is None
            else:
                assert a["per_class"][cls][k] == pytest.approx(v, abs=1e-9), (cls, k)


def test_exact_ties_take_the_reference_path(monkeypatch):
    """Duplicate GTs (equal IoUs) and equal scores go through the literal reference loop."""
    import numpy as np

    from yopo.evaluation import nocs_metrics as nm

    calls = {"iou": 0, "pose": 0}
    real_iou, real_pose = nm._greedy_iou_sequential, nm._greedy_pose_sequential

    def count_iou(*a):
        calls["iou"] += 1
        return real_iou(*a)

    def count_pose(*a):
        calls["pose"] += 1
        return real_pose(*a)

    monkeypatch.setattr(nm, "_greedy_iou_sequential", count_iou)
    monkeypatch.setattr(nm, "_greedy_pose_sequential", count_pose)
    recs = random_records(7, 30)
    g = next(r for r in recs if len(r["gt_class_ids"]) >= 1)
    for k in ("class_ids", "R", "t", "size", "handle_visibility"):
        g[f"gt_{k}"] = np.concatenate([g[f"gt_{k}"], g[f"gt_{k}"][:1]])  # an exact duplicate GT
    g["pred_scores"] = np.full(len(g["pred_scores"]), 0.5)  # and all scores tied
    flat = flatten_records(validate_records(recs))
    a, b = nm.evaluate_flat(flat, "strict"), evaluate_loop(flat, "strict")
    assert calls["iou"] >= 1
    for cls, vals in b["per_class"].items():
        for k, v in vals.items():
            assert (a["per_class"][cls][k] is None) if v is None else a["per_class"][cls][k] == pytest.approx(v, abs=1e-9)


def test_small_blocks_give_the_same_answer(monkeypatch):
    from yopo.evaluation import nocs_metrics as nm

    flat = flatten_records(validate_records(random_records(9, 40)))
    ref = nm.evaluate_flat(flat, "nocs")
    real = nm._match_groups
    monkeypatch.setattr(nm, "_match_groups", lambda *a, **k: real(*a, **{**k, "block_slots": 3}))
    assert nm.evaluate_flat(flat, "nocs")["per_class"] == ref["per_class"]
