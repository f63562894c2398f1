"""Bad input: errors name the file and the problem, or the community's skip rule applies and is counted."""

from __future__ import annotations

import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

from nocs_fixture import Obj, make_split, write_frame
from yopo.data.index import load_index
from yopo.data.nocs import BAD_TRAIN_MUG, BROKEN_VAL_BOTTLE, decode_depth, prepare_nocs
from yopo.geometry.rotations import rot_x
from yopo.io import DataError


def _no_leftovers(parent: Path, name: str = "idx") -> None:
    assert not (parent / name).exists()
    assert not [p for p in parent.iterdir() if p.name.startswith(f".{name}.")], "temporary folder left behind"


def _frame(root: Path, split="train", sub="Real/train/scene_1", f="0000") -> Path:
    return root / sub / f


@pytest.fixture
def real_train(tmp_path):
    make_split(tmp_path, "real", "train", n_frames=2, seed=1)
    return tmp_path


def test_missing_file_is_skipped_and_counted(real_train):
    Path(f"{_frame(real_train)}_coord.png").unlink()
    rep = prepare_nocs("real275", "train", real_train, real_train / "idx", progress=False)
    assert rep["images_dropped"] == {"missing_files": 1} and rep["images_kept"] == 1
    assert "0000_coord.png" in rep["examples"]["missing_files"][0]
    assert load_index(real_train / "idx").report()["images_found"] == 2


@pytest.mark.parametrize("suffix", ["color.png", "mask.png", "depth.png"])
def test_truncated_image_names_the_file(real_train, suffix):
    p = Path(f"{_frame(real_train)}_{suffix}")
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError, match=rf"0000_{suffix}.*(truncated|unreadable)"):
        prepare_nocs("real275", "train", real_train, real_train / "idx", progress=False)
    _no_leftovers(real_train)


def test_mask_size_mismatch(real_train):
    p = Path(f"{_frame(real_train)}_mask.png")
    cv2.imwrite(str(p), cv2.imread(str(p))[:400])
    with pytest.raises(DataError, match=r"0000_mask.png: size 640x400 differs"):
        prepare_nocs("real275", "train", real_train, real_train / "idx", progress=False)
    _no_leftovers(real_train)


def test_mask_id_without_meta_line_is_counted(real_train):
    p = Path(f"{_frame(real_train)}_meta.txt")
    lines = p.read_text().splitlines()
    p.write_text("\n".join(lines[1:]) + "\n")  # instance 1 visible in the mask, no meta line
    rep = prepare_nocs("real275", "train", real_train, real_train / "idx", progress=False)
    assert rep["instances_dropped"]["mask_id_without_meta_line"] == 1


def test_unknown_class_id(real_train):
    p = Path(f"{_frame(real_train)}_meta.txt")
    p.write_text(p.read_text().replace("\n", "\n9 7 alien_norm\n", 1))
    with pytest.raises(DataError, match=r"0000_meta.txt:2: unknown class id 7"):
        prepare_nocs("real275", "train", real_train, real_train / "idx", progress=False)
    _no_leftovers(real_train)


@pytest.mark.parametrize("bad", ["nan", "aniso", "reflect"])
def test_bad_test_pose(tmp_path, bad):
    make_split(tmp_path, "real", "test", n_frames=1)
    pk = tmp_path / "results/nocs_results/real_test/results_test_scene_1_0000.pkl"
    d = pickle.loads(pk.read_bytes())
    if bad == "nan":
        d["gt_RTs"][0, 0, 0] = np.nan
    elif bad == "aniso":
        d["gt_RTs"][0, :3, 0] *= 1.5
    else:
        d["gt_RTs"][0, :3, 0] *= -1
    pk.write_bytes(pickle.dumps(d))
    with pytest.raises(DataError, match=r"results_test_scene_1_0000.pkl: gt_RTs\[0\]"):
        prepare_nocs("real275", "test", tmp_path, tmp_path / "idx", progress=False)
    _no_leftovers(tmp_path)


def test_missing_result_pickle(tmp_path):
    make_split(tmp_path, "camera", "test", n_frames=1)
    (tmp_path / "results/nocs_results/val/results_val_00000_0000.pkl").unlink()
    with pytest.raises(DataError, match=r"results_val_00000_0000.pkl: NOCS result pickle not found"):
        prepare_nocs("camera25", "test", tmp_path, tmp_path / "idx", progress=False)


def test_empty_split(tmp_path):
    (tmp_path / "Real/train/scene_1").mkdir(parents=True)
    with pytest.raises(DataError, match=r"Real/train: empty split"):
        prepare_nocs("real275", "train", tmp_path, tmp_path / "idx", progress=False)
    with pytest.raises(DataError, match=r"CAMERA/val: split folder not found"):
        prepare_nocs("camera25", "test", tmp_path, tmp_path / "idx", progress=False)


def test_all_images_dropped_writes_nothing(real_train):
    for f in ("0000", "0001"):
        Path(f"{_frame(real_train, f=f)}_depth.png").unlink()
    with pytest.raises(DataError, match=r"no image kept out of 2.*missing_files"):
        prepare_nocs("real275", "train", real_train, real_train / "idx", progress=False)
    _no_leftovers(real_train)


def _obj(inst, cls, model, ext=(0.6, 0.6, 0.53), s=0.2, t=(0.0, 0.0, 0.8)):
    e = np.array(ext) / np.linalg.norm(ext)
    return Obj(inst, cls, model, e, s, rot_x(0.5), np.array(t))


def test_spd_skip_rules(tmp_path):
    # image 0: huge object (box > 600 px wide) -> image rejected
    write_frame(tmp_path, "camera", "train", "00000", "0000", [_obj(1, 1, "aa", s=1.5, t=(0, 0, 0.6))])
    # image 1: the bad training mug + a tiny object (< 64 depth pixels) + a good one
    write_frame(tmp_path, "camera", "train", "00000", "0001",
                [_obj(1, 6, BAD_TRAIN_MUG, t=(-0.15, 0, 0.8)), _obj(2, 2, "bb", s=0.01, t=(0.1, 0, 0.8)),
                 _obj(3, 4, "cc", t=(0.18, 0, 0.9))])
    rep = prepare_nocs("camera25", "train", tmp_path, tmp_path / "idx", progress=False)
    assert rep["images_dropped"] == {"box_too_large": 1}
    assert rep["instances_dropped"]["bad_training_mug_model"] == 1
    assert rep["instances_dropped"]["too_few_depth_pixels"] == 1
    ix = load_index(tmp_path / "idx")
    assert len(ix) == 1 and list(ix[0].class_id) == [4]


@pytest.mark.parametrize("mode,kept", [("dmsr", 1), ("spd", 2)])
def test_broken_val_bottle(tmp_path, mode, kept):
    write_frame(tmp_path, "camera", "test", "00000", "0000", [_obj(1, 1, BROKEN_VAL_BOTTLE)])
    write_frame(tmp_path, "camera", "test", "00000", "0001", [_obj(1, 2, "bowl1")])
    rep = prepare_nocs("camera25", "test", tmp_path, tmp_path / "idx", {"broken_camera_val_mesh": mode},
                       progress=False)
    assert rep["images_kept"] == kept
    if mode == "dmsr":
        assert rep["images_dropped"] == {"broken_val_bottle_mesh": 1}


def test_mask_background_zero_is_patched(tmp_path):
    write_frame(tmp_path, "real", "test", "scene_1", "0000", [_obj(1, 2, "bowl_norm")], distractor=False)
    p = tmp_path / "Real/test/scene_1/0000_mask.png"
    m = cv2.imread(str(p))
    m[m == 255] = 0
    cv2.imwrite(str(p), m)
    rep = prepare_nocs("real275", "test", tmp_path, tmp_path / "idx", progress=False)
    assert rep["notes"]["mask_background_0"] == 1 and rep["instances_kept"] == 1


def test_depth_decoding_is_numpy2_safe():
    raw = np.zeros((2, 2, 3), np.uint8)
    raw[..., 1] = 200  # G: 200 * 256 overflows uint8 arithmetic
    raw[..., 2] = 17
    d = decode_depth(raw)
    assert d.dtype == np.uint16 and (d == 200 * 256 + 17).all()
    raw16 = np.array([[32001, 1234]], np.uint16)
    assert decode_depth(raw16).tolist() == [[0, 1234]]  # SPD's invalid value
