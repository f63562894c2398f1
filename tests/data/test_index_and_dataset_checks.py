"""The annotation index and the torch dataset: validation and contract rules (mutation-testing round 4).

Index: the model-id table, the label checks at their boundaries (shear, near-orthonormal, t_z = 0),
what :func:`load_index` refuses (format version, category set, inconsistent arrays) and the
refusal to replace a folder that is not an index. Dataset: the settings it validates, the
sampler, per-item augmentation seeds, the decoded-image cache budget and the image reader.
Indices are built by hand with :class:`IndexBuilder` over tiny images.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from yopo.data.dataset import IMAGENET_MEAN, IMAGENET_STD, DecodedCache, YopoDataset
from yopo.data.index import IndexBuilder, check_pose, load_index
from yopo.io import DataError

PARAMS = {"seed": 0, "data": {"loader": {"box_source": "direct"}}, "train": {"input_size": None}}
K = np.array([[100.0, 0, 20], [0, 100.0, 15], [0, 0, 1]])


def _inst(cid=1, model="m1", **kw):
    d = {"class_id": cid, "instance_id": 1, "model_id": model, "R": np.eye(3), "t": np.array([0.0, 0.0, 1.0]),
         "size": np.array([0.1, 0.1, 0.1]), "symmetric": False, "handle_visible": True,
         "box_direct": np.array([5.0, 5, 20, 20]), "box_projected": np.array([4.5, 4.5, 20.5, 20.5])}
    d.update(kw)
    return d


def _index(root: Path, name: str, n: int = 2, category_set: str = "nocs", image=None, w: int = 40, h: int = 30):
    """An index of ``n`` images (one instance each) over ``w`` x ``h`` PNGs written under ``root``."""
    b = IndexBuilder(name, "train", category_set, str(root))
    for k in range(n):
        img = np.full((h, w, 3), 10 * k, np.uint8) if image is None else image
        cv2.imwrite(str(root / f"{name}_{k}.png"), img)
        b.add_image(f"{name}_{k}", f"{name}_{k}.png", K, w, h, [_inst(instance_id=k + 1)])
    return b.write(root / name)


# --------------------------------------------------------------------------- index


def test_model_ids_round_trip_in_first_seen_order_whatever_their_names(tmp_path):
    # model_idx points into meta["models"]; the table is in first-seen order, not sorted by name
    b = IndexBuilder("real275", "test", "nocs", str(tmp_path))
    b.add_image("a", "a.png", K, 40, 30, [_inst(model="zeta"), _inst(model="alpha"), _inst(model="zeta")])
    b.add_image("b", "b.png", K, 40, 30, [_inst(model="mid")])
    b.write(tmp_path / "idx")
    ix = load_index(tmp_path / "idx")
    assert ix[0].model_id == ["zeta", "alpha", "zeta"] and ix[1].model_id == ["mid"]
    assert ix.models == ["zeta", "alpha", "mid"]


@pytest.mark.parametrize("R,t,msg", [
    (np.array([[1.0, 0.5, 0], [0, 1, 0], [0, 0, 1]]), [0, 0, 1.0], "not proper orthonormal"),  # shear, det +1
    (1.01 * np.eye(3), [0, 0, 1.0], "not proper orthonormal"),  # |R^T R - I| = 0.02 > 1e-3
    (np.eye(3), [0.1, 0, 0.0], r"behind the camera \(t_z=0.0000 m\)"),  # t_z = 0 is not in front
])
def test_check_pose_boundaries(R, t, msg):
    with pytest.raises(DataError, match=msg):
        check_pose(R, np.asarray(t, float), np.array([0.1, 0.1, 0.1]), "x/0000: instance 1")
    check_pose(np.eye(3) + 2e-4 * np.eye(3), np.array([0, 0, 1e-3]), np.array([0.1, 0.1, 0.1]), "ok")


def test_an_unknown_category_set_is_refused_by_the_builder(tmp_path):
    with pytest.raises(ValueError, match="unknown category set 'ycb'"):
        IndexBuilder("x", "train", "ycb", str(tmp_path))


def _edit_meta(idx: Path, **kw) -> None:
    meta = json.loads((idx / "meta.json").read_text())
    meta.update(kw)
    (idx / "meta.json").write_text(json.dumps(meta))


def test_load_index_refuses_another_format_version_and_an_unknown_category_set(tmp_path):
    idx = _index(tmp_path, "a")
    _edit_meta(idx, format_version=2)
    with pytest.raises(DataError, match=r"meta.json: format_version 2, expected 1"):
        load_index(idx)
    _edit_meta(idx, format_version=1, category_set="ycb")
    with pytest.raises(DataError, match=r"meta.json: unknown category_set 'ycb'"):
        load_index(idx)


def test_load_index_refuses_offsets_that_do_not_cover_the_instance_arrays(tmp_path):
    idx = _index(tmp_path, "a")
    with np.load(idx / "arrays.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["class_id"] = arrays["class_id"][:1]  # 2 images, offsets end at 2, but 1 class id
    np.savez(idx / "arrays.npz", **arrays)
    with pytest.raises(DataError, match="disagree"):
        load_index(idx)


def test_writing_an_index_over_a_folder_that_is_not_one_is_refused(tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    b = IndexBuilder("real275", "test", "nocs", str(tmp_path))
    b.add_image("a", "a.png", K, 40, 30, [])
    with pytest.raises(DataError, match=r"mine: exists and is not an annotation index"):
        b.write(out)
    assert (out / "notes.txt").read_text() == "keep me"


# --------------------------------------------------------------------------- dataset


def test_a_single_index_folder_may_be_a_path(tmp_path):
    idx = _index(tmp_path, "a")
    assert len(YopoDataset(idx, PARAMS, train=False)) == 2
    assert len(YopoDataset(str(idx), PARAMS, train=False)) == 2


def test_an_unknown_box_source_is_refused(tmp_path):
    idx = _index(tmp_path, "a")
    with pytest.raises(DataError, match=r"data.loader.box_source: 'mask' must be direct or projected"):
        YopoDataset([idx], {**PARAMS, "data": {"loader": {"box_source": "mask"}}}, train=False)


def test_indices_of_different_category_sets_are_not_joined(tmp_path):
    a = _index(tmp_path, "a", category_set="nocs")
    b = _index(tmp_path, "b", category_set="housecat")
    with pytest.raises(DataError, match=r"indices mix category sets \['housecat', 'nocs'\]"):
        YopoDataset([a, b], PARAMS, train=False)


def test_mix_weights_need_one_ratio_per_index(tmp_path):
    ds = YopoDataset([_index(tmp_path, "a"), _index(tmp_path, "b", n=1)], PARAMS, train=False)
    with pytest.raises(DataError, match=r"mix weights \[3\] must have one entry per index \(2\)"):
        ds.sampling_weights([3])


def test_the_sampler_draws_len_items_with_replacement_by_index_ratio(tmp_path):
    # ratio 0 for the second index: every draw comes from the first; 3 draws from its 2 images
    ds = YopoDataset([_index(tmp_path, "a"), _index(tmp_path, "b", n=1)], PARAMS, train=False)
    draws = list(ds.sampler([1, 0], generator=torch.Generator().manual_seed(0)))
    assert len(draws) == len(ds) == 3 and set(draws) <= {0, 1}


def test_augmentation_draws_differ_between_items_of_the_same_position_in_two_indices(tmp_path):
    # the seed is (seed, epoch, global item): the same index joined twice gives item 0 and item 2
    # (both image 0) their own flip / translation draws
    idx = _index(tmp_path, "a")
    p = {**PARAMS, "train": {"input_size": None, "augment": {"enabled": True, "hflip_prob": 0.5,
                                                              "max_translate_px": 8}}}
    ds = YopoDataset([idx, idx], p, train=True)
    same = []
    for epoch in range(4):
        ds.set_epoch(epoch)
        same.append(torch.equal(ds[0][1]["K"], ds[2][1]["K"]))
    assert not all(same)


def test_the_cache_keeps_arrays_that_fill_the_budget_exactly():
    cache = DecodedCache(max_bytes=200)
    for key in ("a", "b"):
        cache.get(key, lambda: np.zeros((10, 10), np.uint8))
    assert len(cache) == 2 and cache.nbytes == 200


def test_a_grey_png_is_read_as_three_equal_channels(tmp_path):
    grey = np.tile(np.arange(40, dtype=np.uint8) * 6, (30, 1))
    idx = _index(tmp_path, "g", n=1, image=grey)
    img, _ = YopoDataset([idx], PARAMS, train=False)[0]
    assert img.shape == (3, 30, 40)
    ref = (grey[None].astype(np.float32) / 255 - IMAGENET_MEAN[:, None, None]) / IMAGENET_STD[:, None, None]
    assert np.abs(img.numpy() - ref).max() < 1e-5


def test_an_image_of_another_size_than_the_index_says_is_refused(tmp_path):
    idx = _index(tmp_path, "a", n=1)
    cv2.imwrite(str(tmp_path / "a_0.png"), np.zeros((20, 40, 3), np.uint8))
    with pytest.raises(DataError, match=r"a_0.png: image is 40x20, index .* says 40x30"):
        YopoDataset([idx], PARAMS, train=False)[0]
