"""CLI commands evaluate / tables / viz, the table renderer and the row -> file mapping."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from yopo.cli import main
from yopo.config import DEFAULT_PARAMS
from yopo.evaluation import paper_numbers as P
from yopo.evaluation.io import write_predictions
from yopo.evaluation.tables import TABLE_TARGETS, build_tables, render_tables

from eval_builders import random_records

KEYS = ["IoU25", "IoU50", "IoU75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm", "10deg10cm", "10deg", "10cm"]


def test_evaluate_cli_writes_metrics_json(tmp_path, capsys):
    write_predictions(tmp_path / "pred.npz", random_records(5, 10))
    out = tmp_path / "m" / "metrics.json"
    assert main(["evaluate", str(tmp_path / "pred.npz"), "--protocol", "strict", "--out", str(out)]) == 0
    m = json.loads(out.read_text())
    assert m["protocol"] == "strict" and m["num_images"] == 10
    assert list(m["mean"]) == KEYS and set(m["per_class"]) == {"bottle", "bowl", "camera", "can", "laptop", "mug"}
    assert "protocol=strict" in capsys.readouterr().out


def test_evaluate_cli_bad_input_exit_code_2(tmp_path, capsys):
    recs = random_records(5, 3)
    np.savez(tmp_path / "junk.npz", a=np.zeros(3))
    assert main(["evaluate", str(tmp_path / "junk.npz"), "--out", str(tmp_path / "m.json")]) == 2
    assert "junk.npz" in capsys.readouterr().err
    assert not (tmp_path / "m.json").exists()
    del recs


def test_viz_cli_draws_cuboids(tmp_path):
    cv2 = pytest.importorskip("cv2")
    recs = random_records(6, 3)
    rec = next(r for r in recs if len(r["gt_class_ids"]))
    (tmp_path / "img" / "scene").mkdir(parents=True)
    rec["image_id"] = "scene/0001"
    cv2.imwrite(str(tmp_path / "img" / "scene" / "0001_color.png"), np.zeros((480, 640, 3), np.uint8))
    write_predictions(tmp_path / "p.npz", [rec])
    assert main(["viz", str(tmp_path / "p.npz"), "--image-root", str(tmp_path / "img"), "--out", str(tmp_path / "v"),
                 "--score-threshold", "0"]) == 0
    img = cv2.imread(str(tmp_path / "v" / "scene_0001_cuboids.png"))
    assert img is not None and img.shape == (480, 640, 3)
    green = (img[:, :, 1] > 150) & (img[:, :, 2] < 100)
    red = (img[:, :, 2] > 150) & (img[:, :, 1] < 100)
    assert green.sum() > 50 and red.sum() > 50  # GT green and predictions red were drawn


def test_tables_render_ours_paper_delta_and_not_run(tmp_path):
    metrics = {"protocol": "nocs", "num_images": 2754, "mean": dict.fromkeys(KEYS, 50.0), "per_class": {}}
    written = render_tables({"real275_swinl.json": metrics}, tmp_path)
    md = (tmp_path / "table2_comparison.md").read_text()
    assert "| REAL275 YOPO Swin-L* | ours | nocs | 50.0 | 50.0 | 50.0 | 50.0 | 50.0 |" in md
    assert "| REAL275 YOPO Swin-L* | Δ ours−paper |  | -29.6 | +30.4 | -34.4 | -16.0 | -4.1 |" in md
    assert "| REAL275 YOPO R50 | ours | - | not run |" in md
    assert "real275_r50_joint.json" in md
    csv_text = (tmp_path / "table7_rgbd_housecat.csv").read_text()
    assert "REAL275,RGB | YOPO (Ours),ours,nocs,real275_swinl.json" in csv_text
    tex = (tmp_path / "table3_components.tex").read_text()
    assert r"\begin{tabular}" in tex and "n/r" in tex
    assert all(p.exists() for paths in written.values() for p in paths)


def test_tables_cli_from_folder(tmp_path):
    (tmp_path / "res" / "ablation" / "table4_matching").mkdir(parents=True)
    m = {"protocol": "strict", "num_images": 1, "mean": dict.fromkeys(KEYS, 10.0), "per_class": {}}
    (tmp_path / "res" / "ablation" / "table4_matching" / "t4_r50_mc_on_rot5_depth50_scale5.json").write_text(json.dumps(m))
    assert main(["tables", "--metrics-dir", str(tmp_path / "res"), "--out", str(tmp_path / "t")]) == 0
    md = (tmp_path / "t" / "table4_matching.md").read_text()
    # a file evaluated under another protocol than the paper table is flagged
    assert "strict (paper table: nocs)" in md


def test_table_targets_cover_params_variants():
    variants = yaml.safe_load(DEFAULT_PARAMS.read_text())["variants"]
    names = {"table3": "table3_components", "table4": "table4_matching", "table5": "table5_box_conditioning",
             "table6": "table6_box_supervision"}
    for short, full in names.items():
        in_params = {k for k, v in variants.items() if isinstance(v, dict) and v.get("table") in (short, full)}
        in_targets = {label for label, _ in TABLE_TARGETS[full]}
        assert in_params == in_targets, (full, in_params ^ in_targets)
    # every paper row has a target and vice versa
    assert {label for label, _ in TABLE_TARGETS["table3_components"]} == set(P.TABLE3)


def test_paper_numbers_spot_checks():
    assert P.TABLE2["REAL275"]["YOPO Swin-L*"]["IoU50"] == 79.6
    assert P.TABLE2["CAMERA25"]["YOPO Swin-L"]["10deg10cm"] == 38.7
    assert P.TABLE7["HouseCat6D"]["RGB | YOPO (Ours)"]["IoU25"] == 71.3
    assert P.INFERENCE_MS["Swin-L"]["total_ms"] == 124.5
    assert len(build_tables({})) == 8  # Tables 2-7, inference time, the synthetic default


def test_evaluate_draws_examples_next_to_metrics(tmp_path):
    cv2 = pytest.importorskip("cv2")
    recs = [r for r in random_records(8, 6) if len(r["gt_class_ids"])][:2]
    for i, r in enumerate(recs):
        r["image_id"] = f"s/{i:04d}"
    (tmp_path / "img" / "s").mkdir(parents=True)
    for i in range(2):
        cv2.imwrite(str(tmp_path / "img" / "s" / f"{i:04d}_color.png"), np.zeros((480, 640, 3), np.uint8))
    write_predictions(tmp_path / "p.npz", recs)
    out = tmp_path / "res" / "metrics.json"
    assert main(["evaluate", str(tmp_path / "p.npz"), "--out", str(out), "--image-root", str(tmp_path / "img")]) == 0
    assert sorted(p.name for p in (tmp_path / "res" / "metrics_viz").iterdir()) == ["s_0000_cuboids.png", "s_0001_cuboids.png"]
