"""Predictions files, community result pickles, conventions and bad input."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from yopo.evaluation.io import (load_results, read_predictions, read_result_pickle, record_from_result_dict,
                                validate_records, write_predictions)
from yopo.evaluation.nocs_metrics import evaluate, evaluate_files
from yopo.io import DataError, UnsafeFileError

from eval_builders import random_records, record


def _rt(R, t, scale=None):
    n = len(R)
    M = np.zeros((n, 4, 4))
    M[:, :3, :3] = R if scale is None else R * scale[:, None, None]
    M[:, :3, 3] = t
    M[:, 3, 3] = 1
    return M


def to_result_dict(rec, srt: bool):
    d = {"gt_class_ids": rec["gt_class_ids"], "pred_class_ids": rec["pred_class_ids"],
         "pred_scores": rec["pred_scores"], "gt_handle_visibility": rec["gt_handle_visibility"]}
    for p in ("gt", "pred"):
        s = rec[f"{p}_size"]
        if srt:
            nrm = np.linalg.norm(s, axis=1)
            d[f"{p}_RTs"], d[f"{p}_scales"] = _rt(rec[f"{p}_R"], rec[f"{p}_t"], nrm), s / nrm[:, None]
        else:
            d[f"{p}_RTs"], d[f"{p}_scales"] = _rt(rec[f"{p}_R"], rec[f"{p}_t"]), s
    d["pred_bboxes"] = np.tile([[10, 20, 110, 220]], (len(rec["pred_class_ids"]), 1))
    return d


def test_predictions_roundtrip(tmp_path):
    recs = random_records(1, 12)
    recs[3]["pred_boxes"] = np.tile([[1.0, 2.0, 30.0, 40.0]], (len(recs[3]["pred_class_ids"]), 1))
    path = tmp_path / "pred.npz"
    write_predictions(path, recs)
    back = read_predictions(path)
    assert [r["image_id"] for r in back] == [r["image_id"] for r in recs]
    for a, b in zip(recs, back):
        for k in ("gt_class_ids", "gt_R", "gt_t", "gt_size", "pred_class_ids", "pred_scores", "pred_R", "pred_size"):
            np.testing.assert_array_equal(np.asarray(a[k]).reshape(np.shape(b[k])), b[k])
    assert "pred_boxes" in back[3] and "pred_boxes" not in back[0]
    assert evaluate(back, "nocs")["mean"] == evaluate(recs, "nocs")["mean"]
    assert not list(tmp_path.glob(".*tmp"))  # atomic write left no temporary file


@pytest.mark.parametrize("srt", [False, True])
def test_result_pickles_both_conventions(tmp_path, srt):
    recs = random_records(2, 15)
    for i, r in enumerate(recs):
        (tmp_path / f"results_{i:04d}.pkl").write_bytes(pickle.dumps(to_result_dict(r, srt)))
    m = evaluate_files([tmp_path], "nocs")
    ref = evaluate(recs, "nocs")
    for k, v in ref["mean"].items():
        assert m["mean"][k] == pytest.approx(v, abs=1e-9)
    assert m["num_images"] == 15


def test_metric_convention_flag_rejects_srt(tmp_path):
    rec = random_records(4, 3)[1]
    rec = next(r for r in random_records(4, 10) if len(r["gt_class_ids"]))
    d = to_result_dict(rec, srt=True)
    with pytest.raises(DataError, match=r"gt_RTs\[0\].*scale"):
        record_from_result_dict(d, "x.pkl", "img", convention="metric")
    record_from_result_dict(d, "x.pkl", "img", convention="srt")


def test_pickle_bboxes_are_converted_to_xyxy():
    rec = record([], [(3, 0.5, np.eye(3), [0, 0, 1], [.1, .1, .1])])
    d = to_result_dict(rec, False)
    d["pred_bboxes"] = np.array([[10, 20, 110, 220]])  # y1 x1 y2 x2
    out = record_from_result_dict(d, "x.pkl", "img")
    np.testing.assert_array_equal(out["pred_boxes"], [[20, 10, 220, 110]])


def good():
    return record([(3, np.eye(3), [0, 0, 1], [.1, .2, .1], 1)], [(3, .9, np.eye(3), [0, 0, 1], [.1, .2, .1])], "scene_1/0007")


@pytest.mark.parametrize("field,value,pattern", [
    ("pred_t", np.array([[0, np.nan, 1.0]]), r"image 'scene_1/0007'.*pred_t\[0\].*NaN"),
    ("pred_R", np.diag([1.0, 1.0, -1.0])[None], r"image 'scene_1/0007'.*pred_R\[0\].*not a rotation"),
    ("gt_R", (2 * np.eye(3))[None], r"gt_R\[0\].*not a rotation"),
    ("pred_class_ids", np.array([7]), r"pred_class_ids\[0\].*unknown class id 7"),
    ("gt_class_ids", np.array([0]), r"gt_class_ids\[0\].*unknown class"),
    ("pred_size", np.array([[.1, 0.0, .1]]), r"pred_size\[0\].*not positive"),
    ("pred_t", np.zeros((2, 3)), r"pred_t has 2 rows but the class ids give 1"),
    ("gt_size", np.zeros((1, 2)), r"gt_size has shape \(1, 2\), expected \(N,3\)"),
    ("gt_handle_visibility", np.array([2]), r"gt_handle_visibility\[0\] must be 0 or 1"),
])
def test_bad_input_names_image_and_field(field, value, pattern):
    rec = good()
    rec[field] = value
    with pytest.raises(DataError, match=pattern):
        evaluate([good(), rec], "nocs") if field != "gt_class_ids" else validate_records([rec])


def test_missing_field_and_image_without_predictions():
    rec = good()
    del rec["pred_scores"]
    with pytest.raises(DataError, match="field pred_scores is missing"):
        evaluate([rec])
    empty = record([(3, np.eye(3), [0, 0, 1], [.1, .2, .1], 1)], [], "empty")
    for k in ("pred_class_ids", "pred_scores", "pred_R", "pred_t", "pred_size"):
        empty[k] = np.zeros(0)  # flat empty arrays of any shape are accepted
    m = evaluate([empty])
    assert m["per_class"]["camera"]["IoU50"] == 0.0


def test_malformed_and_unsafe_pickles(tmp_path):
    bad = tmp_path / "bad.pkl"
    bad.write_bytes(b"\x80\x04not a pickle at all")
    with pytest.raises(DataError, match="bad.pkl"):
        read_result_pickle(bad)
    evil = tmp_path / "evil.pkl"
    evil.write_bytes(pickle.dumps({"gt_class_ids": print}))
    with pytest.raises(UnsafeFileError):
        read_result_pickle(evil)
    d = to_result_dict(good(), False)
    d["pred_RTs"][0, 3] = [0, 0, 1, 1]
    (tmp_path / "row.pkl").write_bytes(pickle.dumps(d))
    with pytest.raises(DataError, match=r"row.pkl.*pred_RTs\[0\] last row"):
        read_result_pickle(tmp_path / "row.pkl")
    d = to_result_dict(good(), False)
    d["pred_scales"] = np.zeros((3, 3))
    (tmp_path / "shape.pkl").write_bytes(pickle.dumps(d))
    with pytest.raises(DataError, match=r"shape.pkl.*pred_scales has shape \(3, 3\)"):
        read_result_pickle(tmp_path / "shape.pkl")
    with pytest.raises(DataError, match="file not found"):
        load_results([tmp_path / "nope.npz"])


def test_score_threshold_and_top_n():
    rec = record([(3, np.eye(3), [0, 0, 1], [.1, .2, .1], 1)],
                 [(3, .2, np.eye(3), [0, 0, 1], [.1, .2, .1]), (3, .9, np.eye(3), [0.3, 0, 1], [.1, .2, .1])])
    # the wrong (high-score) prediction comes first; dropping it by top_n=... keeps it, threshold removes the good one
    assert evaluate([rec], "strict")["per_class"]["camera"]["IoU50"] == 50.0
    assert evaluate([rec], "strict", top_n=1)["per_class"]["camera"]["IoU50"] == 0.0
    assert evaluate([rec], "strict", score_threshold=0.5)["per_class"]["camera"]["IoU50"] == 0.0


def test_predictions_file_category_set_must_match_protocol(tmp_path):
    write_predictions(tmp_path / "p.npz", random_records(1, 3))
    with pytest.raises(DataError, match="categories is 'nocs'"):
        evaluate_files([tmp_path / "p.npz"], "housecat")


@pytest.mark.parametrize("argv, option", [
    (["--top-n", "-3"], "--top-n -3"), (["--top-n", "0"], "--top-n 0"),
    (["--score-threshold", "7"], "--score-threshold 7.0"), (["--score-threshold", "nan"], "--score-threshold nan"),
    (["--viz-count", "-1"], "--viz-count -1"),
])
def test_evaluate_refuses_out_of_range_flags_before_any_work(tmp_path, capsys, argv, option):
    # the schema's ranges (evaluation.top_n >= 1, score_threshold in [0, 1]) hold for the flags too:
    # --top-n -3 used to be recorded (and mean "keep all"), a NaN threshold failed after evaluating
    from yopo.cli import main

    pred = tmp_path / "pred.npz"
    write_predictions(pred, random_records(1, 3))
    out = tmp_path / "m.json"
    assert main(["evaluate", str(pred), "--out", str(out), *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {option}: must be") and len(err.strip().splitlines()) == 1
    assert not out.exists()


@pytest.mark.parametrize("command, argv, option", [
    ("predict", ["--top-n", "0"], "--top-n 0"), ("predict", ["--score-threshold", "-0.5"], "--score-threshold -0.5"),
    ("predict", ["--nms-iou", "nan"], "--nms-iou nan"), ("predict", ["--nms-iou", "-0.5"], "--nms-iou -0.5"),
    ("predict", ["--viz-max", "-2"], "--viz-max -2"),
    ("viz", ["--score-threshold", "inf"], "--score-threshold inf"), ("viz", ["--count", "-1"], "--count -1"),
])
def test_predict_and_viz_refuse_out_of_range_flags_first(tmp_path, capsys, command, argv, option):
    # checked before the checkpoint or the predictions are even opened (both are missing here)
    from yopo.cli import main

    base = {"predict": ["predict", "--checkpoint", str(tmp_path / "no.pt"), "--index", str(tmp_path), "--out",
                        str(tmp_path / "p.npz")],
            "viz": ["viz", str(tmp_path / "no.npz"), "--image-root", str(tmp_path), "--out", str(tmp_path / "v")]}
    assert main([*base[command], *argv]) == 2
    assert capsys.readouterr().err.startswith(f"error: {option}: must be")
