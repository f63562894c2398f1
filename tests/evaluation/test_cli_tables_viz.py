"""CLI commands evaluate / tables / viz, the table renderer and the row -> file mapping."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import yaml

from yopo.cli import main
from yopo.config import DEFAULT_PARAMS
from yopo.evaluation import paper_numbers as P
from yopo.evaluation.io import write_predictions
from yopo.evaluation.tables import SCALE_WEIGHT_NOTE, TABLE_TARGETS, build_tables, render_tables, to_markdown
from yopo.io import DataError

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


def test_evaluate_cli_bootstrap_from_params_and_flag(tmp_path, capsys):
    write_predictions(tmp_path / "pred.npz", random_records(6, 12))
    out = tmp_path / "metrics.json"
    assert main(["evaluate", str(tmp_path / "pred.npz"), "--out", str(out)]) == 0
    b = json.loads(out.read_text())["bootstrap"]  # params evaluation.bootstrap: 1000 resamples, 90 %
    assert (b["resamples"], b["level"], b["units"], b["groups"]) == (1000, 0.9, "images", 12)
    assert set(b["mean"]) == set(KEYS) and {"low", "high", "std", "bias"} == set(b["mean"]["IoU25"])
    assert "90 % intervals (1000 resamples of the 12 images): IoU25 " in capsys.readouterr().out
    assert main(["evaluate", str(tmp_path / "pred.npz"), "--out", str(out), "--bootstrap", "25"]) == 0
    assert json.loads(out.read_text())["bootstrap"]["resamples"] == 25
    capsys.readouterr()
    assert main(["evaluate", str(tmp_path / "pred.npz"), "--out", str(out), "--bootstrap", "0"]) == 0
    assert "bootstrap" not in json.loads(out.read_text()) and "intervals" not in capsys.readouterr().out
    out.unlink()
    assert main(["evaluate", str(tmp_path / "pred.npz"), "--out", str(out), "--bootstrap", "-1"]) == 2
    assert "--bootstrap" in capsys.readouterr().err and not out.exists()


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
    assert r"REAL275 RGB-D \textbar{} NOCS" in (tmp_path / "table7_rgbd_housecat.tex").read_text()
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


def _markdown_cells(line: str) -> list[str]:
    """The cells of a GFM table row: split at every "|" that is not escaped."""
    return [c.strip().replace(r"\|", "|") for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]]


def test_markdown_cells_stay_under_their_headers():
    # Table 7's row labels hold a "|" ("RGB-D | NOCS"): unescaped, it shifted every number one column right
    mean = {k: float(i) for i, k in enumerate(KEYS)}
    tables = build_tables({"real275_swinl.json": {"protocol": "nocs", "mean": mean},
                           "housecat6d_swinl.json": {"protocol": "housecat", "mean": mean}})
    for t in tables:
        lines = [x for x in to_markdown(t).splitlines() if x.startswith("| ")]
        head = _markdown_cells(lines[0])
        assert len(lines) == 1 + len(t.rows), t.name
        for line in lines[1:]:
            assert len(_markdown_cells(line)) == len(head), (t.name, line)
    t7 = next(t for t in tables if t.name == "table7_rgbd_housecat")
    rows = {tuple(_markdown_cells(x)[:2]): dict(zip(_markdown_cells(to_markdown(t7).splitlines()[2]),
                                                    _markdown_cells(x)))
            for x in to_markdown(t7).splitlines()[4:] if x.startswith("| ")}
    assert rows[("REAL275 RGB-D | NOCS", "paper")]["IoU50"] == "78.0"  # paper Table 7, NOCS on REAL275
    ours = rows[("HouseCat6D RGB | YOPO (Ours)", "ours")]
    assert ours["IoU25"] == f"{mean['IoU25']:.1f}" and ours["10deg10cm"] == f"{mean['10deg10cm']:.1f}"


@pytest.mark.parametrize("content, expected", [
    ({"protocol": "nocs", "mean": {"IoU50": 1.0}}, "no IoU75"),  # a metrics file of another format
    ({"protocol": "nocs", "mean": {**dict.fromkeys(KEYS, 1.0), "IoU50": "80"}}, "IoU50 = '80'"),
    ([1, 2], "expected a JSON object, found list"),
])
def test_a_bad_metrics_file_is_an_error_naming_it_not_a_blank_cell(tmp_path, content, expected):
    (tmp_path / "real275_swinl.json").write_text(json.dumps(content))
    with pytest.raises(DataError, match=re.escape(expected)) as err:
        build_tables(tmp_path)
    assert "real275_swinl.json" in str(err.value)
    (tmp_path / "real275_swinl.json").write_bytes(b"\xff")
    with pytest.raises(DataError, match="real275_swinl.json: not UTF-8"):
        build_tables(tmp_path)


def test_an_undefined_metric_stays_a_blank_cell():
    mean = {**dict.fromkeys(KEYS, 1.0), "10deg": None}  # written as null (no ground truth of the kind)
    t2 = build_tables({"real275_swinl.json": {"protocol": "nocs", "mean": mean}})[0]
    ours = next(r for r in t2.rows if r.file == "real275_swinl.json" and r.source == "ours")
    assert ours.cells["10deg"] is None and ours.cells["IoU50"] == 1.0


def test_the_scale_weight_note_says_what_params_yaml_trains():
    # the note's facts, from params.yaml: the main runs at the text's lambda_scale 5, the rows of Tables 3
    # and 5 that print the final model's numbers at the ablation tables' 50
    from yopo.config import load_params

    assert load_params(DEFAULT_PARAMS)["loss"]["scale"] == 5.0
    for v in ("t3_r50_final", "t3_r50_final_rft", "t3_swinl_final", "t3_swinl_final_rft", "t5_r50_bc_center_z"):
        assert load_params(DEFAULT_PARAMS, variant=v)["loss"]["scale"] == 50.0, v
    assert P.TABLE3["t3_r50_final"] == P.TABLE2["REAL275"]["YOPO R50"] == P.TABLE5["t5_r50_bc_center_z"]
    notes = {t.name: t.notes for t in build_tables({})}
    for name in ("table2_comparison", "table3_components", "table5_box_conditioning", "table7_rgbd_housecat"):
        assert SCALE_WEIGHT_NOTE in notes[name], name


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


@pytest.mark.parametrize("t", [(1e9, 0.0, 0.5), (np.nan, 0.0, 1.0), (0.0, 0.0, -1.0)])
def test_a_cuboid_that_cannot_be_drawn_is_skipped(t):
    # an unbounded prediction far off the image (t = 1e9 m) made cv2.line raise; NaN or behind the camera too
    pytest.importorskip("cv2")
    from yopo.predict import parse_intrinsics
    from yopo.viz import draw_cuboid

    img = np.zeros((480, 640, 3), np.uint8)
    draw_cuboid(img, np.eye(3), np.array(t), np.array([0.1, 0.1, 0.1]), parse_intrinsics("real"), (0, 0, 255))
    assert not img.any()
    draw_cuboid(img, np.eye(3), np.array([0.0, 0.0, 1.0]), np.array([0.1, 0.1, 0.1]), parse_intrinsics("real"),
                (0, 0, 255))
    assert img.any()  # a drawable one is drawn
