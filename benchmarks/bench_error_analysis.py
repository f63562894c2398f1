"""Error analysis of a trained model on a test index: what keeps its mAP low (issue 7, item 6).

Predicts the index with the product's inference path (:class:`yopo.predict.Predictor`, the
checkpoint's recorded params), scores it under ``--protocol`` (with the readings' intervals over
``--bootstrap`` resamples of the test scenes, :mod:`yopo.evaluation.bootstrap`), then prints

1. the **false-positive breakdown** (:func:`yopo.evaluation.diagnostics.error_breakdown`):
   among the top K predictions pooled over the images (K = 0.5 / 1 / 2 / 4 x the GT count), how
   many are true positives, duplicates of an already-found object, the wrong class on an object,
   poorly localised or background (2D IoU, so detection is separated from pose);
2. the **pose errors** of each GT's best detection, per class (median |z| error in cm, image
   centre error in px of the network input, rotation error in degrees with the NOCS symmetry
   rule, relative size error);
3. the **oracle table** (:func:`~yopo.evaluation.diagnostics.substitute_ground_truth`): the
   metrics again with one or more predicted components replaced by the overlapping GT's;
4. the **depth error sources** (:func:`~yopo.evaluation.diagnostics.depth_error_sources`,
   :func:`~yopo.evaluation.diagnostics.class_mean_size_depth`): how much of the relative depth
   error the 2D box-scale and size errors explain, against the depth that apparent size gives
   with only the class-mean size.

    OMP_NUM_THREADS=2 python benchmarks/bench_error_analysis.py \\
        --checkpoint results/runs/synthetic/tiny/base/rft/model.pt --index results/index/synthetic_real_test

The selection is the checkpoint's ``evaluation`` section unless ``--selection`` / ``--nms-iou`` /
``--[no-]nms-class-wise`` say otherwise (e.g. ``--nms-iou 0.5 --nms-class-wise`` shows what NMS
leaves of the duplicates). ``--json`` also writes every figure. Runs on CPU in about a minute for the 96-image synthetic test
split; nothing is downloaded.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHOWN = ("IoU25", "IoU50", "10cm", "10deg", "10deg10cm")
ORACLES = (("z",), ("uv",), ("rot",), ("size",), ("z", "uv"), ("z", "rot"), ("z", "uv", "rot", "size"))


def _median(values) -> float | None:
    import numpy as np

    return float(np.median(values)) if len(values) else None


def analyse(records: list[dict], categories, protocol: str, focal_px: float | None, iou_threshold: float = 0.5,
            oracle_min_iou: float = 0.3, bootstrap: int = 0) -> dict:
    """All figures of the report as one dict (see the module docstring); ``bootstrap`` resamples
    of the test scenes give the model's readings their intervals (:mod:`yopo.evaluation.bootstrap`)."""
    import numpy as np

    from yopo.evaluation import evaluate
    from yopo.evaluation.diagnostics import (
        class_mean_size_depth,
        depth_error_sources,
        error_breakdown,
        pose_errors_of_detections,
        substitute_ground_truth,
    )

    def scores(recs):
        m = evaluate(recs, protocol)["mean"]
        return {k: m.get(k) for k in SHOWN}

    def cm(metres):  # None (no detection found: nothing to take the median of) stays None in the JSON
        return None if metres is None else 100 * metres

    errs = pose_errors_of_detections(records, protocol, iou_threshold, focal_px)
    per_class = {}
    for c in sorted(set(errs["class_id"].tolist())):
        sel = errs["class_id"] == c
        per_class[categories.class_name(int(c))] = {
            "n": int(sel.sum()), "z_abs_cm": cm(_median(np.abs(errs["z"][sel]))), "z_signed_cm": 100 * float(errs["z"][sel].mean()),
            "uv": _median(errs["uv"][sel]), "rot_deg": _median(errs["rot_deg"][sel]), "size_rel": _median(errs["size_rel"][sel])}
    full = evaluate(records, protocol, bootstrap_resamples=bootstrap)
    return {
        "protocol": protocol, "images": len(records), "model": {k: full["mean"].get(k) for k in SHOWN},
        "bootstrap": full.get("bootstrap"),
        "breakdown": error_breakdown(records, iou_threshold),
        "pose_errors": {"found": int(errs["found"]), "n_gt": int(errs["n_gt"]),
                        "z_abs_cm": cm(_median(np.abs(errs["z"]))),
                        "uv": _median(errs["uv"]), "rot_deg": _median(errs["rot_deg"]),
                        "size_rel": _median(errs["size_rel"]), "per_class": per_class},
        "oracle": {"+gt " + ",".join(c): scores(substitute_ground_truth(records, c, oracle_min_iou)) for c in ORACLES},
        "depth_sources": {"detections": depth_error_sources(errs), "class_mean_size": class_mean_size_depth(records)},
    }


def format_report(rep: dict) -> str:
    """Markdown tables of :func:`analyse`'s figures."""
    f = lambda v, d=1: "-" if v is None else f"{v:.{d}f}"  # noqa: E731
    lines = [f"{rep['images']} images, protocol {rep['protocol']}", "",
             "| | " + " | ".join(SHOWN) + " |", "|---|" + "---|" * len(SHOWN),
             "| model | " + " | ".join(f(rep["model"][k]) for k in SHOWN) + " |"]
    lines += ["| " + name + " | " + " | ".join(f(v[k]) for k in SHOWN) + " |" for name, v in rep["oracle"].items()]
    if rep.get("bootstrap"):
        from yopo.evaluation.bootstrap import format_intervals

        lines += ["", "model " + format_intervals({"mean": rep["model"], "bootstrap": rep["bootstrap"],
                                                   "num_images": rep["images"]}, SHOWN)]
    b = rep["breakdown"]
    lines += ["", f"false positives by 2D IoU >= {b['iou_threshold']} ({b['n_gt']} GT objects, {b['n_pred']} predictions, "
              f"recall at any score {100 * b['recall']:.1f} %):", "",
              "| top K | min score | tp | dup | wrong_class | loc | background |", "|---|---|---|---|---|---|---|"]
    lines += [f"| {r['k']} ({r['factor']:g} x GT) | {f(r['min_score'], 3)} | {r['tp']} | {r['dup']} | {r['wrong_class']} | "
              f"{r['loc']} | {r['background']} |" for r in b["top"]]
    p = rep["pose_errors"]
    lines += ["", f"pose errors of each GT's best detection ({p['found']} of {p['n_gt']} GTs found; medians):", "",
              "| class | n | abs z (cm) | mean signed z (cm) | centre (px) | rotation (deg) | size (rel) |",
              "|---|---|---|---|---|---|---|"]
    lines += [f"| {c} | {v['n']} | {f(v['z_abs_cm'])} | {f(v['z_signed_cm'])} | {f(v['uv'])} | {f(v['rot_deg'], 0)} | "
              f"{f(v['size_rel'], 3)} |" for c, v in p["per_class"].items()]
    lines += [f"| all | {p['found']} | {f(p['z_abs_cm'])} | | {f(p['uv'])} | {f(p['rot_deg'], 0)} | {f(p['size_rel'], 3)} |"]
    d, c = rep["depth_sources"]["detections"], rep["depth_sources"]["class_mean_size"]
    pct = lambda v: "-" if v is None else f"{100 * v:.1f} %"  # noqa: E731
    lines += ["", "depth error sources (the same detections; medians of absolute values):", "",
              f"- relative depth error {pct(d['rel_z'])}, 2D box-scale error {pct(d['box_scale'])}, "
              f"size-scale error {pct(d['size_scale'])}",
              f"- variance of the relative depth error explained by the box-scale error: {pct(d['r2_box'])}; "
              f"by box and size together: {pct(d['r2_box_size'])}",
              f"- depth within {100 * d['threshold_m']:g} cm: {pct(d['within'])} of the found GTs; "
              f"apparent size read exactly with the class-mean size: {pct(c['within'])} of all {c['n']} GTs "
              f"(median error {f(None if c['median_m'] is None else 100 * c['median_m'])} cm)"]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, help="model.pt (or a training checkpoint) of a yopo train run")
    ap.add_argument("--index", required=True, help="test index folder (results/index/<name>)")
    ap.add_argument("--params", default=None, help="params.yaml for a checkpoint without recorded params")
    ap.add_argument("--variant", default=None, help="variant of --params (e.g. tiny), same use")
    ap.add_argument("--protocol", default="nocs")
    ap.add_argument("--max-images", type=int, default=None)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: OMP_NUM_THREADS / torch's)")
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    ap.add_argument("--bootstrap", type=int, default=1000, metavar="N",
                    help="resampled sets of the test scenes for the intervals of the model's readings; 0: none")
    ap.add_argument("--selection", default=None, choices=["pairs", "argmax"],
                    help="detection selection (default: the checkpoint's evaluation.selection)")
    ap.add_argument("--nms-iou", type=float, default=None,
                    help="2D NMS at this IoU; 0 turns it off (default: the checkpoint's evaluation.nms_iou)")
    ap.add_argument("--nms-class-wise", default=None, action=argparse.BooleanOptionalAction,
                    help="NMS only within a class (default: the checkpoint's evaluation.nms_class_wise)")
    ap.add_argument("--top-n", type=int, default=None,
                    help="(query, class) pairs kept per image, before any NMS as in DINO's PostProcess (default: "
                         "the checkpoint's evaluation.top_n); under nocs, fewer drop the missed GTs from the pose "
                         "APs (docs/tiny_model.md)")
    ap.add_argument("--score-threshold", type=float, default=None,
                    help="drop detections scored lower (default: the checkpoint's evaluation.score_threshold)")
    a = ap.parse_args(argv)
    if a.bootstrap < 0:
        ap.error(f"--bootstrap must be >= 0, got {a.bootstrap}")
    sys.path.insert(0, str(REPO))
    import torch

    from yopo.io import write_json_atomic
    from yopo.predict import Predictor, predict_index

    if a.threads:
        torch.set_num_threads(a.threads)
    predictor = Predictor.from_checkpoint(a.checkpoint, a.params, a.variant, device="cpu", selection=a.selection,
                                          nms_iou=a.nms_iou, nms_class_wise=a.nms_class_wise, top_n=a.top_n,
                                          score_threshold=a.score_threshold)
    records, index = predict_index(predictor, a.index, limit=a.max_images, log=lambda s: print(s, file=sys.stderr))
    for i, rec in enumerate(records):
        rec["gt_boxes"] = index[i].box_direct
    # centre errors in pixels of the network input (the resolution the model sees)
    size = predictor.input_size
    K0 = records[0]["K"] if records else None
    focal = None if K0 is None else float(K0[0][0]) * (size[0] / index[0].width if size else 1.0)
    rep = analyse(records, predictor.categories, a.protocol, focal, bootstrap=a.bootstrap)
    print(format_report(rep))
    if a.json:
        write_json_atomic(a.json, json.loads(json.dumps(rep, default=float)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
