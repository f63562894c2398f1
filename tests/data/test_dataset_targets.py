"""Dataset targets against hand-built indices with worked values
(per-image K and size, per-instance flags, box_source, class ids, sampling weights, padding)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from yopo.data.dataset import YopoDataset, collate_fn
from yopo.data.index import IndexBuilder

PARAMS = {"seed": 0, "data": {"loader": {"box_source": "direct"}}, "train": {"input_size": None}}
K0 = np.array([[500.0, 0, 40], [0, 510.0, 30], [0, 0, 1]])
K1 = np.array([[300.0, 0, 20], [0, 310.0, 25], [0, 0, 1]])


def _inst(cid, iid, t, box, proj, sym, handle):
    return {"class_id": cid, "instance_id": iid, "model_id": f"m{iid}", "R": np.eye(3), "t": np.array(t),
            "size": np.array([0.1, 0.2, 0.3]), "symmetric": sym, "handle_visible": handle,
            "box_direct": np.array(box, float), "box_projected": np.array(proj, float)}


def _index(tmp, name, n_images, sizes, Ks, instances):
    b = IndexBuilder(name, "test", "nocs", str(tmp))
    for k in range(n_images):
        w, h = sizes[k]
        cv2.imwrite(str(tmp / f"{name}_{k}.png"), np.zeros((h, w, 3), np.uint8))
        b.add_image(f"{name}_{k}", f"{name}_{k}.png", Ks[k], w, h, instances[k])
    return b.write(tmp / name)


@pytest.fixture()
def two_images(tmp_path):
    insts = [[_inst(6, 1, [0.0, 0.0, 1.0], [10, 20, 30, 50], [8, 18, 34, 52], False, True),
              _inst(2, 2, [0.1, 0.0, 2.0], [0, 0, 16, 12], [1, 2, 20, 14], True, False)],
             [_inst(1, 5, [0.0, 0.1, 1.0], [4, 6, 14, 26], [2, 4, 18, 30], False, False)]]
    return _index(tmp_path, "a", 2, [(80, 60), (40, 50)], [K0, K1], insts)


def test_targets_follow_each_image_and_instance_of_the_index(two_images):
    ds = YopoDataset([two_images], PARAMS, train=False)
    img0, t0 = ds[0]
    img1, t1 = ds[1]
    assert img0.shape == (3, 60, 80) and img1.shape == (3, 50, 40)
    assert torch.equal(t0["K"], torch.tensor(K0, dtype=torch.float32))
    assert torch.equal(t1["K"], torch.tensor(K1, dtype=torch.float32))  # each image its own K
    assert t1["size_hw"].tolist() == [50, 40] and t1["orig_size"].tolist() == [50, 40]
    assert t0["labels"].tolist() == [5, 1] and t1["labels"].tolist() == [0]  # class_id - 1
    assert t0["symmetric"].tolist() == [False, True] and t0["handle_visible"].tolist() == [True, False]
    assert t1["handle_visible"].tolist() == [False]
    # boxes: xyxy (10, 20, 30, 50) in an 80 x 60 image -> cxcywh / (W, H)
    assert torch.allclose(t0["boxes"][0], torch.tensor([20 / 80, 35 / 60, 20 / 80, 30 / 60]))
    assert torch.allclose(t1["boxes"][0], torch.tensor([9 / 40, 16 / 50, 10 / 40, 20 / 50]))
    # centre of t = (0.1, 0, 2) through K0: u = 500 * 0.05 + 40 = 65, v = 30 -> (65 / 80, 30 / 60)
    assert torch.allclose(t0["center2d"][1], torch.tensor([65 / 80, 30 / 60]))
    assert t0["depth"].tolist() == pytest.approx([1.0, 2.0])


def test_box_source_projected_uses_the_cuboid_box_and_clips_to_the_image(two_images):
    p = {**PARAMS, "data": {"loader": {"box_source": "projected"}}}
    _, t0 = YopoDataset([two_images], p, train=False)[0]
    assert torch.allclose(t0["boxes"][0], torch.tensor([21 / 80, 35 / 60, 26 / 80, 34 / 60]))
    # (1, 2, 20, 14) is inside; a box past the right/bottom edge is clipped to it
    assert torch.allclose(t0["boxes"][1], torch.tensor([10.5 / 80, 8 / 60, 19 / 80, 12 / 60]))
    _, d = YopoDataset([two_images], PARAMS, train=False)[0]
    assert not torch.allclose(d["boxes"], t0["boxes"])


def test_boxes_past_the_edge_are_clipped_per_axis(tmp_path):
    # a 100 x 40 image (W > H): x clipped to [0, 100], y to [0, 40]
    idx = _index(tmp_path, "w", 1, [(100, 40)], [K0],
                 [[_inst(1, 1, [0.0, 0.0, 1.0], [-10, -5, 90, 60], [0, 0, 120, 30], False, True)]])
    _, t = YopoDataset([idx], PARAMS, train=False)[0]
    assert torch.allclose(t["boxes"][0], torch.tensor([45 / 100, 20 / 40, 90 / 100, 40 / 40]))
    _, t = YopoDataset([idx], {**PARAMS, "data": {"loader": {"box_source": "projected"}}}, train=False)[0]
    assert torch.allclose(t["boxes"][0], torch.tensor([50 / 100, 15 / 40, 100 / 100, 30 / 40]))


def test_sampling_weights_are_per_image_for_indices_of_different_lengths(tmp_path, two_images):
    one = _index(tmp_path, "b", 1, [(40, 50)], [K1],
                 [[_inst(1, 5, [0.0, 0.1, 1.0], [4, 6, 14, 26], [2, 4, 18, 30], False, False)]])
    ds = YopoDataset([two_images, one], PARAMS, train=False)
    assert len(ds) == 3 and ds.locate(2)[0].dataset == "b" and ds.locate(1)[1] == 1
    w = ds.sampling_weights([3, 1])
    # index a (2 images) gets 3/4 of the draws, index b (1 image) 1/4: per image 3/2 and 1
    assert torch.allclose(w, torch.tensor([1.5, 1.5, 1.0], dtype=torch.double))


def test_collate_zeroes_every_padded_pixel():
    torch.manual_seed(0)
    a = (torch.randn(3, 2, 5), {"image_id": "a"})
    b = (torch.randn(3, 4, 3), {"image_id": "b"})
    for _ in range(20):  # torch.empty may hand back memory with old values: check several times
        junk = torch.full((2, 3, 4, 5), 7.0)
        del junk
        images, masks, _ = collate_fn([a, b])
        assert torch.equal(images[0, :, :2, :5], a[0]) and torch.equal(images[1, :, :4, :3], b[0])
        assert (images[0, :, 2:, :] == 0).all() and (images[1, :, :, 3:] == 0).all()
        assert masks[0, 2:].all() and masks[1, :, 3:].all() and not masks[0, :2].any()


def test_class_ids_outside_one_to_num_classes_are_refused(tmp_path):
    from yopo.io import DataError

    b = IndexBuilder("c", "test", "nocs", str(tmp_path))
    for cid in (0, 7):
        with pytest.raises(DataError, match=rf"class id {cid} outside 1\.\.6 of nocs"):
            b.add_image("x", "x.png", K0, 80, 60, [_inst(cid, 1, [0.0, 0.0, 1.0], [0, 0, 1, 1], [0, 0, 1, 1], False, True)])
    b.add_image("x", "x.png", K0, 80, 60, [_inst(6, 1, [0.0, 0.0, 1.0], [0, 0, 1, 1], [0, 0, 1, 1], False, True)])
    assert len(b) == 1
