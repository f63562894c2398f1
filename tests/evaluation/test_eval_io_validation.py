"""Record validation and result-file reading at their edges (mutation-testing round, yopo/evaluation/io.py)."""

from __future__ import annotations

import numpy as np
import pytest

from yopo.evaluation.io import validate_record
from yopo.io import DataError


def _rec(**over):
    rec = {"image_id": "Real/test/scene_1/0000",
           "gt_class_ids": np.array([6]), "gt_R": np.eye(3)[None], "gt_t": np.array([[0.0, 0.0, 1.0]]),
           "gt_size": np.array([[0.1, 0.1, 0.1]]),
           "pred_class_ids": np.array([6]), "pred_scores": np.array([0.9]), "pred_R": np.eye(3)[None],
           "pred_t": np.array([[0.0, 0.0, 1.0]]), "pred_size": np.array([[0.1, 0.1, 0.1]])}
    rec.update(over)
    return rec


def test_handle_visibility_defaults_to_visible():
    """Without gt_handle_visibility every handle counts as visible (1), as in NOCS' evaluation."""
    out = validate_record(_rec())
    assert out["gt_handle_visibility"].tolist() == [1] and out["gt_handle_visibility"].dtype == np.int64
    out = validate_record(_rec(gt_handle_visibility=None))
    assert out["gt_handle_visibility"].tolist() == [1]


@pytest.mark.parametrize("field,value", [("pred_scores", np.float64(0.9)), ("gt_class_ids", np.int64(6)),
                                         ("pred_class_ids", 6)])
def test_a_scalar_where_a_column_is_expected_is_a_data_error(field, value):
    """A 0-d value (one instance written without its list) is a DataError naming the field and shape,
    not a TypeError from deep inside the checks."""
    with pytest.raises(DataError, match=rf"field {field} has shape \(\), expected \(N\)"):
        validate_record(_rec(**{field: value}))


@pytest.mark.parametrize("value", [-1, 0.5, 2])
def test_handle_visibility_must_be_zero_or_one(value):
    with pytest.raises(DataError, match=r"field gt_handle_visibility\[0\] must be 0 or 1"):
        validate_record(_rec(gt_handle_visibility=np.array([value])))


def _two_images():
    empty = {k: np.zeros((0,) + v.shape[1:]) for k, v in _rec().items() if k.startswith("pred_")}
    return [_rec(pred_boxes=np.array([[1.0, 2.0, 30.0, 40.0]])),
            _rec(image_id="Real/test/scene_1/0001", pred_boxes=np.zeros((0, 4)), **empty)]


def test_pred_boxes_round_trip_also_for_an_image_without_predictions(tmp_path):
    from yopo.evaluation.io import read_predictions, write_predictions

    write_predictions(tmp_path / "p.npz", _two_images())
    back = read_predictions(tmp_path / "p.npz")
    assert back[0]["pred_boxes"].tolist() == [[1.0, 2.0, 30.0, 40.0]]
    assert "pred_boxes" in back[1] and back[1]["pred_boxes"].shape == (0, 4)


@pytest.mark.parametrize("key", ["gt_offsets", "pred_offsets"])
def test_offsets_that_do_not_match_the_images_are_refused(tmp_path, key):
    """A predictions file whose gt_offsets or pred_offsets lack an entry is a DataError, not records
    silently cut at the wrong rows."""
    from yopo.evaluation.io import read_predictions, write_predictions

    write_predictions(tmp_path / "p.npz", _two_images())
    with np.load(tmp_path / "p.npz") as z:
        data = {k: z[k] for k in z.files}
    data[key] = data[key][:-1]
    np.savez(tmp_path / "bad.npz", **data)
    with pytest.raises(DataError, match="gt_offsets/pred_offsets do not match image_ids"):
        read_predictions(tmp_path / "bad.npz")


def test_a_results_folder_skips_the_nocs_metrics_pickle(tmp_path):
    """NOCS' reference code writes mAP_Acc.pkl (its metrics, not a result) next to the per-image result
    pickles: a folder argument lists the results only, sorted, in subfolders too."""
    from yopo.evaluation.io import result_files

    (tmp_path / "sub").mkdir()
    for name in ("b.pkl", "a.npz", "mAP_Acc.pkl", "notes.txt", "sub/c.pkl", "sub/mAP_Acc.pkl"):
        (tmp_path / name).write_bytes(b"")
    assert [p.relative_to(tmp_path).as_posix() for p in result_files([tmp_path])] == ["a.npz", "b.pkl", "sub/c.pkl"]
