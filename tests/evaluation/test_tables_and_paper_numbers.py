"""Mutation-testing round 4: the table builder (yopo.evaluation.tables), the paper's numbers
(yopo.evaluation.paper_numbers) and the per-image loop evaluator (yopo.evaluation.loop): behaviour
that no other test pinned. Each test names the behaviour it pins."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest

from yopo.evaluation import paper_numbers as P
from yopo.evaluation.io import validate_records
from yopo.evaluation.loop import evaluate_loop
from yopo.evaluation.nocs_metrics import METRIC_NAMES, evaluate_flat, flatten_records
from yopo.evaluation.tables import INFERENCE_KEYS, TABLE_TARGETS, build_tables, to_latex
from yopo.io import DataError

from eval_builders import record, roty

KEYS = ["IoU25", "IoU50", "IoU75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm", "10deg10cm", "10deg", "10cm"]


def _table(tables, name):
    return next(t for t in tables if t.name == name)


def _rows(table, source):
    return {(r.section, r.label): r for r in table.rows if r.source == source}


# --------------------------------------------------------------------------- tables: which rows, which values


def test_table2_shows_every_baseline_with_a_number_and_skips_all_dash_rows():
    # a baseline row appears where the paper prints at least one number for that dataset
    t2 = _table(build_tables({}), "table2_comparison")
    paper = _rows(t2, "paper")
    for ds in ("CAMERA25", "REAL275"):
        has_file = {label.split(" | ", 1)[1] for label, _ in TABLE_TARGETS["table2_comparison"] if label.startswith(ds)}
        expected = {(ds, label) for label, vals in P.TABLE2[ds].items()
                    if label in has_file or any(v is not None for v in vals.values())}
        assert {k for k in paper if k[0] == ds} == expected, ds
    assert ("REAL275", "CenterSnap-RGB (ICRA 2022)") in paper  # partly "-" in the paper
    assert ("CAMERA25", "LaPose (ECCV 2024)") not in paper  # all "-" on CAMERA25
    assert paper[("REAL275", "GIVEPose (CVPR 2025)")].cells == P.TABLE2["REAL275"]["GIVEPose (CVPR 2025)"]
    assert len(paper) == 8 + 13


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf"), True])
def test_a_non_finite_or_boolean_metric_is_an_error(bad):
    # metrics given as a mapping (read_json already refuses NaN in a file); True is an int in Python:
    # none of them is a metric value, and none may become a cell ("nan", "1.0")
    mean = {**dict.fromkeys(KEYS, 1.0), "IoU75": bad}
    with pytest.raises(DataError, match=r"real275_swinl\.json: mean: IoU75 = .* is not a finite number or null"):
        build_tables({"real275_swinl.json": {"protocol": "nocs", "mean": mean}})


def test_a_boolean_metric_in_a_file_is_an_error(tmp_path):
    mean = {**dict.fromkeys(KEYS, 1.0), "10cm": False}
    (tmp_path / "real275_swinl.json").write_text(json.dumps({"protocol": "nocs", "mean": mean}))
    with pytest.raises(DataError, match=r"real275_swinl\.json: mean: 10cm = False is not a finite number or null"):
        build_tables(tmp_path)


def test_housecat_rows_expect_the_housecat_protocol():
    mean = {k: 1.0 for k in KEYS}
    t7 = _table(build_tables({"housecat6d_swinl.json": {"protocol": "housecat", "mean": mean},
                              "real275_swinl.json": {"protocol": "housecat", "mean": mean}}), "table7_rgbd_housecat")
    ours = _rows(t7, "ours")
    assert ours[("HouseCat6D", "RGB | YOPO (Ours)")].protocol == "housecat"
    assert ours[("REAL275", "RGB | YOPO (Ours)")].protocol == "housecat (paper table: nocs)"
    t7 = _table(build_tables({"housecat6d_swinl.json": {"protocol": "nocs", "mean": mean}}), "table7_rgbd_housecat")
    assert _rows(t7, "ours")[("HouseCat6D", "RGB | YOPO (Ours)")].protocol == "nocs (paper table: housecat)"


def test_inference_rows_ours_and_delta_ours_minus_paper():
    bench = {"device": "cpu", "total_ms": 59.7, "fps": 1000 / 59.7, "backbone_ms": 7.4, "transformer_ms": 40.0,
             "pose_head_ms": None}
    t = _table(build_tables({"bench/inference_r50.json": bench}), "inference_time")
    rows = {(r.label, r.source): r for r in t.rows}
    assert rows[("R50", "ours")].protocol == "cpu" and rows[("R50", "ours")].cells["total_ms"] == 59.7
    delta = rows[("R50", "delta")].cells
    assert delta["total_ms"] == pytest.approx(10.0) and delta["transformer_ms"] == pytest.approx(40.0 - 33.1)
    assert delta["fps"] == pytest.approx(1000 / 59.7 - 1000 / 49.7) and delta["pose_head_ms"] is None
    assert delta["backbone_ms"] == pytest.approx(0.0)
    assert rows[("Swin-L", "ours")].cells == dict.fromkeys(INFERENCE_KEYS, "not run")


def test_ablation_targets_are_ablation_table_variant_json():
    # the module docstring's (and the workflow's) layout: ablation/<table>/<variant>.json
    for name in ("table3_components", "table4_matching", "table5_box_conditioning", "table6_box_supervision"):
        assert TABLE_TARGETS[name], name
        for variant, rel in TABLE_TARGETS[name]:
            assert rel == f"ablation/{name}/{variant}.json"


# --------------------------------------------------------------------------- LaTeX output


def _tex_body_lines(tex):
    return [x for x in tex.splitlines() if x.endswith(r" \\")]


def test_latex_rows_have_one_cell_per_column_and_escape_underscores():
    mean = {k: float(i) for i, k in enumerate(KEYS)}
    tables = build_tables({"ablation/table3_components/t3_r50_baseline.json": {"protocol": "nocs", "mean": mean}})
    for t in tables:
        tex = to_latex(t)
        spec = re.search(r"\\begin\{tabular\}\{([lcr]+)\}", tex).group(1)
        for line in _tex_body_lines(tex):
            cells = re.split(r"(?<!\\)&", line[:-3])
            assert len(cells) == len(spec) == 3 + len(t.metrics), (t.name, line)
            assert re.search(r"(?<!\\)_", re.sub(r"\$[^$]*\$", "", line)) is None, line  # no bare "_" outside math
    t3 = to_latex(_table(tables, "table3_components"))
    assert r"REAL275 t3\_r50\_baseline" in t3


# --------------------------------------------------------------------------- the paper's numbers

# The rows of the paper's LaTeX tables (arXiv source, shared/seeds), copied verbatim as printed, in order
# (bold/underline marks dropped). Table 2: CAMERA25 five values, then REAL275 five values.
PAPER_TABLE2 = """
- & - & - & - & - & - & - & 34.0 & 14.2 & 4.8
32.4 & 5.1 & 29.7 & 60.8 & 19.2 & 23.4 & 3.0 & 39.5 & 29.2 & 9.6
- & - & - & - & - & 31.5 & - & - & - & 30.1
32.1 & 5.4 & 30.1 & 74.0 & 23.4 & 25.4 & 1.9 & 38.9 & 37.0 & 9.8
39.2 & 6.7 & 36.0 & 80.4 & 29.8 & 36.8 & 5.2 & 49.7 & 49.6 & 24.5
34.6 & 6.5 & 32.3 & 81.4 & 27.4 & 28.3 & 6.1 & 37.3 & 59.5 & 23.6
- & - & - & - & - & 17.5 & 2.6 & 44.4 & - & 30.5
35.2 & 6.7 & 33.6 & 80.1 & 28.2 & 31.5 & 6.3 & 41.0 & 56.3 & 25.7
41.4 & 6.1 & 40.5 & 60.8 & 24.6 & 28.1 & 3.6 & 45.8 & 27.5 & 13.4
- & - & - & - & - & 20.1 & - & 45.9 & - & 34.2
41.4 & 7.9 & 36.3 & 78.2 & 30.1 & 67.1 & 16.6 & 75.6 & 54.0 & 40.7
46.6 & 11.8 & 43.1 & 88.7 & 38.7 & 71.6 & 16.4 & 77.8 & 69.6 & 52.8
- & - & - & - & - & 79.6 & 19.6 & 84.4 & 66.0 & 54.1
"""
PAPER_TABLE3 = """
51.2 & 10.9 & 58.0 & 46.8 & 26.1
59.8 & 10.9 & 65.7 & 33.3 & 21.8
59.1 & 11.0 & 66.2 & 55.7 & 34.1
55.7 & 10.6 & 59.7 & 59.2 & 33.5
66.6 & 11.8 & 76.7 & 54.9 & 42.4
64.2 & 16.7 & 70.0 & 54.1 & 37.4
67.1 & 16.6 & 75.6 & 54.0 & 40.7
71.1 & 17.7 & 77.6 & 60.5 & 46.6
71.6 & 16.4 & 77.8 & 69.6 & 52.8
79.6 & 19.6 & 84.4 & 66.0 & 54.1
"""
PAPER_TABLE4 = """
55.7 & 10.6 & 59.7 & 59.2 & 33.5
55.8 & 8.9 & 64.0 & 56.7 & 37.8
67.3 & 15.1 & 71.9 & 50.0 & 35.0
62.2 & 13.7 & 67.6 & 60.5 & 40.5
64.2 & 16.7 & 70.0 & 54.1 & 37.4
"""
PAPER_TABLE5 = """
66.0 & 12.5 & 74.4 & 52.1 & 39.5
64.2 & 16.7 & 70.0 & 54.1 & 37.4
64.3 & 14.0 & 74.8 & 47.7 & 36.3
65.0 & 11.9 & 75.0 & 52.1 & 39.2
67.1 & 16.6 & 75.6 & 54.0 & 40.7
70.9 & 13.8 & 79.0 & 48.4 & 39.1
65.4 & 14.2 & 73.6 & 49.2 & 36.0
67.6 & 12.6 & 75.8 & 59.6 & 47.2
"""
PAPER_TABLE6 = """
64.2 & 16.7 & 70.0 & 54.1 & 37.4
62.1 & 15.2 & 67.2 & 57.4 & 38.7
69.3 & 14.7 & 76.9 & 65.6 & 49.3
67.1 & 15.8 & 78.0 & 67.9 & 53.3
"""
# Table 7, REAL275 (IoU50, IoU75, 5deg5cm, 10deg5cm, 10deg10cm) then HouseCat6D (IoU25, IoU50, ...)
PAPER_TABLE7 = """
78.0 & 30.1 & 10.0 & 25.2 & -
- & 64.4 & 42.9 & 73.3 & -
83.7 & 79.5 & 61.7 & 83.1 & -
84.1 & 81.2 & 64.8 & 88.2 & -
31.5 & 6.3 & 4.4 & 9.6 & 25.7
20.1 & - & - & - & 34.2
79.6 & 19.6 & 5.9 & 26.7 & 54.1
50.0 & 21.2 & - & - & -
74.9 & 50.7 & 4.6 & 22.7 & -
81.8 & 62.5 & 12.0 & 35.8 & -
89.1 & 77.0 & 24.5 & 54.8 & -
71.3 & 34.8 & 5.3 & 22.1 & 33.3
"""


def _parse(text):
    return [[None if c.strip() == "-" else float(c) for c in line.split("&")] for line in text.strip().splitlines()]


def test_paper_numbers_are_the_papers_tables_cell_by_cell():
    # the column orders as printed: the values below are read through them
    assert P.T2_METRICS == ("IoU50", "IoU75", "10cm", "10deg", "10deg10cm")
    assert P.T7_REAL_METRICS == ("IoU50", "IoU75", "5deg5cm", "10deg5cm", "10deg10cm")
    assert P.T7_HOUSECAT_METRICS == ("IoU25", "IoU50", "5deg5cm", "10deg5cm", "10deg10cm")
    ours7 = P.TABLE7["REAL275"]["RGB | YOPO (Ours)"]
    assert (ours7["5deg5cm"], ours7["10deg5cm"]) == (5.9, 26.7)  # "trails on stricter metrics (10deg5cm)"
    assert P.TABLE7["HouseCat6D"]["RGB | YOPO (Ours)"]["5deg5cm"] == 5.3  # text: "5.3 on 5deg5cm"
    rows = _parse(PAPER_TABLE2)
    assert len(rows) == len(P.TABLE2["CAMERA25"]) == len(P.TABLE2["REAL275"])
    for (label, cam), real, row in zip(P.TABLE2["CAMERA25"].items(), P.TABLE2["REAL275"].values(), rows):
        assert [cam[m] for m in P.T2_METRICS] + [real[m] for m in P.T2_METRICS] == row, label
    for table, text in ((P.TABLE3, PAPER_TABLE3), (P.TABLE4, PAPER_TABLE4), (P.TABLE5, PAPER_TABLE5),
                        (P.TABLE6, PAPER_TABLE6)):
        rows = _parse(text)
        assert len(rows) == len(table)
        for (variant, vals), row in zip(table.items(), rows):
            assert list(vals) == list(P.T2_METRICS) and [vals[m] for m in P.T2_METRICS] == row, variant
    rows = _parse(PAPER_TABLE7)
    t7 = [([vals[m] for m in P.T7_REAL_METRICS], label) for label, vals in P.TABLE7["REAL275"].items()]
    t7 += [([vals[m] for m in P.T7_HOUSECAT_METRICS], label) for label, vals in P.TABLE7["HouseCat6D"].items()]
    assert len(rows) == len(t7)
    for (vals, label), row in zip(t7, rows):
        assert vals == row, label


def test_paper_numbers_agree_across_the_papers_tables():
    # one run printed in several tables carries the same numbers everywhere (the paper's own cross-references)
    r50, swin, swin_star = (P.TABLE2["REAL275"][k] for k in ("YOPO R50", "YOPO Swin-L", "YOPO Swin-L*"))
    assert P.TABLE3["t3_r50_final"] == r50 == P.TABLE5["t5_r50_bc_center_z"]
    assert P.TABLE3["t3_swinl_final"] == swin and P.TABLE3["t3_swinl_final_rft"] == swin_star
    ws = P.TABLE3["t3_r50_bc_center_aug_cw_ws"]
    assert ws == P.TABLE4["t4_r50_mc_on_rot5_depth50_scale50"] == P.TABLE5["t5_r50_bc_center"] == P.TABLE6["t6_r50_direct"]
    assert P.TABLE3["t3_r50_bc_center_aug_cw"] == P.TABLE4["t4_r50_mc_off_rot5_depth5_scale5"]
    for t7, t2 in (("RGB | YOPO (Ours)", "YOPO Swin-L*"), ("RGB | MonoDiff9D", "MonoDiff9D (ICRA 2025)"),
                   ("RGB | GIVEPose", "GIVEPose (CVPR 2025)")):
        for m in ("IoU50", "IoU75", "10deg10cm"):
            assert P.TABLE7["REAL275"][t7][m] == P.TABLE2["REAL275"][t2][m], (t7, m)


def test_inference_times_are_the_papers():
    # "~20 FPS (49.7 ms/img) with ResNet-50 and ~8 FPS (124.5 ms/img) with Swin-Large"; pose head ~9.1 ms;
    # R50: feature extraction 7.4 ms, transformer 33.1 ms (67 %); Swin-L: 49.1 ms (39 %), 66.1 ms (53 %)
    r50, swin = P.INFERENCE_MS["R50"], P.INFERENCE_MS["Swin-L"]
    assert (r50["total_ms"], r50["backbone_ms"], r50["transformer_ms"], r50["pose_head_ms"]) == (49.7, 7.4, 33.1, 9.1)
    assert (swin["total_ms"], swin["backbone_ms"], swin["transformer_ms"], swin["pose_head_ms"]) == (124.5, 49.1, 66.1, 9.1)
    assert round(r50["fps"]) == 20 and round(swin["fps"]) == 8
    assert round(100 * r50["transformer_ms"] / r50["total_ms"]) == 67
    assert round(100 * swin["backbone_ms"] / swin["total_ms"]) == 39
    assert round(100 * swin["transformer_ms"] / swin["total_ms"]) == 53


# --------------------------------------------------------------------------- the loop evaluator


def test_loop_classes_without_ground_truth_are_undefined_and_left_out_of_the_mean():
    # one perfect bottle, a false-positive camera (no camera GT), nothing of the other classes
    R, t, s = roty(10), [0.0, 0.0, 1.0], [0.1, 0.2, 0.1]
    recs = [record(gt=[(1, R, t, s)], pred=[(1, 0.9, R, t, s), (3, 0.8, R, [0.3, 0.0, 1.0], s)], image_id="a"),
            record(gt=[], pred=[], image_id="b")]
    flat = flatten_records(validate_records(recs))
    out = evaluate_loop(flat, "nocs")
    assert out["per_class"]["bottle"] == dict.fromkeys(METRIC_NAMES, 100.0)
    for name in ("bowl", "camera", "can", "laptop", "mug"):
        assert out["per_class"][name] == dict.fromkeys(METRIC_NAMES, None), name
    assert out["mean"] == dict.fromkeys(METRIC_NAMES, 100.0) and out["num_images"] == 2
    assert out["per_class"] == evaluate_flat(flat, "nocs")["per_class"]


def test_loop_with_no_ground_truth_at_all_has_an_undefined_mean():
    R = np.eye(3)
    flat = flatten_records(validate_records([record(gt=[], pred=[(2, 0.5, R, [0, 0, 1.0], [0.1, 0.1, 0.1])])]))
    out = evaluate_loop(flat, "strict")
    assert out["mean"] == dict.fromkeys(METRIC_NAMES, None)
    assert all(v is None or not math.isnan(v) for c in out["per_class"].values() for v in c.values())
