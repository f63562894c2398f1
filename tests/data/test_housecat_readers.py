"""HouseCat6D converter rules on tiny hand-made scenes (mutation-testing round 4).

Pinned here: the intrinsics and meta.txt readers, model ids from meta.txt (class name when the
instance has no line), frames seen from labels/ as well as rgb/, the rotation repair window
(1e-3, 1e-2], the valid-depth rule, the user's ``min_depth_pixels``, label arrays of one length
and the instance-mask size check. Frames are 80 x 48 with one or two flat rectangles.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

from yopo.data.housecat import prepare_housecat, process_housecat_frame, read_housecat_meta, read_intrinsics
from yopo.io import DataError

W, H = 80, 48
K = np.array([[100.0, 0.0, 40.0], [0.0, 100.0, 24.0], [0.0, 0.0, 1.0]])


def _scene(root: Path, name: str = "scene01", frames: int = 1, depth_rows: int = 10, meta: str | None = None,
           rotation: np.ndarray | None = None) -> Path:
    """A scene with ``frames`` frames of two instances: id 1 (bottle, 10 x 10 px) and id 2 (cup,
    20 x 10 px); instance 2 has depth on its first ``depth_rows`` rows only (10 px per row)."""
    sc = root / name
    for sub in ("rgb", "depth", "instance", "labels"):
        (sc / sub).mkdir(parents=True, exist_ok=True)
    np.savetxt(sc / "intrinsics.txt", K)
    (sc / "meta.txt").write_text("1 2 bottle-green\n2 4 cup-white\n" if meta is None else meta)
    mask = np.zeros((H, W), np.uint8)
    mask[10:20, 10:20] = 1
    mask[10:30, 50:60] = 2
    depth = np.zeros((H, W), np.uint16)
    depth[10:20, 10:20] = 900
    depth[10:10 + depth_rows, 50:60] = 900
    for f in range(frames):
        cv2.imwrite(str(sc / "rgb" / f"{f:06d}.png"), np.zeros((H, W, 3), np.uint8))
        cv2.imwrite(str(sc / "depth" / f"{f:06d}.png"), depth)
        cv2.imwrite(str(sc / "instance" / f"{f:06d}.png"), np.stack([mask, mask, mask], -1))
        lab = {"class_ids": np.array([2, 4]), "instance_ids": np.array([1, 2]),
               "rotations": np.stack([np.eye(3) if rotation is None else rotation, np.eye(3)]),
               "translations": np.array([[-0.15, -0.04, 0.9], [0.1, 0.0, 0.9]]),
               "gt_scales": np.array([[0.05, 0.1, 0.05], [0.08, 0.1, 0.08]])}
        (sc / "labels" / f"{f:06d}_label.pkl").write_bytes(pickle.dumps(lab))
    return sc


def _process(root: Path, frame: str = "scene01/000000", **prep):
    scene = frame.split("/")[0]
    return process_housecat_frame(frame, root, {"min_depth_pixels": 64, **prep},
                                  {scene: read_intrinsics(root / scene / "intrinsics.txt")},
                                  {scene: read_housecat_meta(root / scene / "meta.txt")})


def test_intrinsics_need_a_last_row_of_zero_zero_one(tmp_path):
    p = tmp_path / "intrinsics.txt"
    np.savetxt(p, K)
    np.testing.assert_array_equal(read_intrinsics(p), K)
    bad = K.copy()
    bad[2, 2] = 0.0
    np.savetxt(p, bad)
    with pytest.raises(DataError, match=r"intrinsics.txt: invalid intrinsics"):
        read_intrinsics(p)


def test_a_meta_line_needs_id_class_and_name(tmp_path):
    p = tmp_path / "meta.txt"
    p.write_text("1 2 bottle-green\n2 4\n")
    with pytest.raises(DataError, match=r"meta.txt:2: expected 'inst_id cls_id name'"):
        read_housecat_meta(p)


def test_model_ids_come_from_meta_txt_or_else_the_class_name(tmp_path):
    _scene(tmp_path, meta="1 2 bottle-green\n")  # instance 2 (a cup) has no meta line
    r = _process(tmp_path)
    assert [i["model_id"] for i in r["instances"]] == ["bottle-green", "cup"]


def test_a_frame_with_a_label_but_no_colour_image_is_counted_as_missing(tmp_path):
    sc = _scene(tmp_path, frames=2)
    (sc / "rgb" / "000001.png").unlink()
    rep = prepare_housecat("train", tmp_path, tmp_path / "idx", progress=False)
    assert rep["images_found"] == 2 and rep["images_kept"] == 1
    assert rep["images_dropped"] == {"missing_files": 1}
    assert rep["examples"]["missing_files"] == [f"scene01/000001 ({sc / 'rgb' / '000001.png'})"]


def test_a_rotation_within_one_percent_of_orthonormal_is_repaired_and_counted(tmp_path):
    R = np.eye(3)
    R[0, 1] = 5e-3  # |R^T R - I| = 5e-3: inside (1e-3, 1e-2]
    _scene(tmp_path, rotation=R)
    r = _process(tmp_path)
    R_fixed = r["instances"][0]["R"]
    np.testing.assert_allclose(R_fixed.T @ R_fixed, np.eye(3), atol=1e-12)
    assert np.linalg.det(R_fixed) == pytest.approx(1.0) and np.abs(R_fixed - R).max() < 5e-3
    assert r["notes"]["rotation_reorthonormalised"] == 1


def test_a_rotation_two_percent_off_is_refused(tmp_path):
    _scene(tmp_path, rotation=1.01 * np.eye(3))  # |R^T R - I| = 0.0201 > 1e-2
    with pytest.raises(DataError, match=r"000000_label.pkl: instance 1: rotation is not proper orthonormal"):
        _process(tmp_path)


def test_only_mask_pixels_with_depth_count_towards_min_depth_pixels(tmp_path):
    # instance 2 has 200 mask pixels but depth on 6 rows (60 px) < 64: dropped from training
    _scene(tmp_path, depth_rows=6)
    r = _process(tmp_path)
    assert [i["instance_id"] for i in r["instances"]] == [1] and r["counts"]["too_few_depth_pixels"] == 1
    _scene(tmp_path, name="scene02", depth_rows=7)  # 70 px: kept
    assert [i["instance_id"] for i in _process(tmp_path, "scene02/000000")["instances"]] == [1, 2]


def test_min_depth_pixels_of_the_prepare_params_is_used(tmp_path):
    _scene(tmp_path, depth_rows=7)  # instance 1: 100 valid pixels, instance 2: 70
    rep = prepare_housecat("train", tmp_path, tmp_path / "idx", {"min_depth_pixels": 80}, progress=False)
    assert rep["instances_kept"] == 1 and rep["instances_dropped"] == {"too_few_depth_pixels": 1}
    assert rep["settings"] == {"min_depth_pixels": 80}


def test_label_arrays_of_different_lengths_are_an_error(tmp_path):
    sc = _scene(tmp_path)
    p = sc / "labels" / "000000_label.pkl"
    lab = pickle.loads(p.read_bytes())
    lab["translations"] = np.concatenate([lab["translations"], [[0.0, 0.0, 1.0]]])
    p.write_bytes(pickle.dumps(lab))
    with pytest.raises(DataError, match=r"000000_label.pkl: label arrays have different lengths .*translations 3"):
        _process(tmp_path)


def test_an_instance_mask_of_another_size_than_the_colour_image_is_an_error(tmp_path):
    sc = _scene(tmp_path)
    p = sc / "instance" / "000000.png"
    cv2.imwrite(str(p), cv2.imread(str(p))[:40])
    with pytest.raises(DataError, match=r"instance/000000.png: size 80x40 differs from rgb 80x48"):
        _process(tmp_path)
