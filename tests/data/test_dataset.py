"""The torch dataset: the target contract, joint indices, augmentation determinism, collate."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from nocs_fixture import make_split
from yopo.data.dataset import IMAGENET_MEAN, IMAGENET_STD, YopoDataset, build_dataset, collate_fn
from yopo.data.nocs import prepare_nocs

PARAMS = {"seed": 1, "paths": {"results": "results"},
          "data": {"loader": {"box_source": "direct"}},
          "train": {"input_size": None, "augment": {"enabled": True, "hflip_prob": 0.5, "max_translate_px": 32}}}


@pytest.fixture(scope="module")
def indices(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    make_split(root, "real", "test", n_frames=2, seed=4)
    make_split(root, "camera", "train", n_frames=2, seed=5)
    prepare_nocs("real275", "test", root, root / "real_test", progress=False)
    prepare_nocs("camera25", "train", root, root / "camera_train", progress=False)
    return root


def test_target_contract(indices):
    ds = YopoDataset([indices / "real_test"], PARAMS, train=False)
    assert len(ds) == 2
    img, t = ds[0]
    assert img.dtype == torch.float32 and img.shape == (3, 480, 640)
    rgb = img.permute(1, 2, 0).numpy() * IMAGENET_STD + IMAGENET_MEAN
    assert rgb.min() >= -1e-5 and rgb.max() <= 1 + 1e-5
    n = len(t["labels"])
    assert n == 3 and t["labels"].dtype == torch.int64 and (t["labels"] >= 0).all() and (t["labels"] <= 5).all()
    for key, shape, dtype in [("boxes", (n, 4), torch.float32), ("R", (n, 3, 3), torch.float32),
                              ("t", (n, 3), torch.float32), ("size", (n, 3), torch.float32),
                              ("center2d", (n, 2), torch.float32), ("depth", (n,), torch.float32),
                              ("K", (3, 3), torch.float32), ("symmetric", (n,), torch.bool),
                              ("handle_visible", (n,), torch.bool)]:
        assert t[key].shape == shape and t[key].dtype == dtype, key
    assert t["orig_size"].tolist() == [480, 640] == t["size_hw"].tolist()
    assert torch.allclose(torch.det(t["R"]), torch.ones(n), atol=1e-5)
    uv = (t["t"] @ t["K"].T)
    uv = uv[:, :2] / uv[:, 2:]
    assert torch.allclose(t["center2d"] * torch.tensor([640.0, 480.0]), uv, atol=1e-3)
    assert torch.allclose(t["depth"], t["t"][:, 2])
    assert ((t["boxes"] >= 0) & (t["boxes"] <= 1)).all()
    rec = ds.indices[0][0]
    b = rec.box_direct[0]
    assert np.allclose(t["boxes"][0].numpy(), [(b[0] + b[2]) / 1280, (b[1] + b[3]) / 960, (b[2] - b[0]) / 640,
                                               (b[3] - b[1]) / 480], atol=1e-6)


def test_projected_boxes_and_resize(indices):
    p = copy.deepcopy(PARAMS)
    p["data"]["loader"]["box_source"] = "projected"
    p["train"]["input_size"] = [320, 240]
    ds = YopoDataset([indices / "real_test"], p, train=False)
    img, t = ds[1]
    assert img.shape == (3, 240, 320) and t["size_hw"].tolist() == [240, 320]
    assert np.isclose(float(t["K"][0, 0]), 591.0125 / 2, atol=1e-4)
    rec = ds.indices[0][1]
    b = rec.box_projected[0] / 2
    assert np.allclose(t["boxes"][0].numpy()[:2], [(b[0] + b[2]) / 640, (b[1] + b[3]) / 480], atol=1e-5)
    uv = (t["t"] @ t["K"].T)
    uv = uv[:, :2] / uv[:, 2:]
    assert torch.allclose(t["center2d"] * torch.tensor([320.0, 240.0]), uv, atol=1e-3)


def test_joint_dataset_and_augmentation(indices):
    ds = build_dataset([str(indices / "camera_train"), str(indices / "real_test")], PARAMS, train=True)
    assert len(ds) == 4 and ds.category_set == "nocs"
    assert ds.locate(2)[0].dataset == "real275"
    a1, t1 = ds[3]
    a2, t2 = ds[3]
    assert torch.equal(a1, a2) and torch.equal(t1["K"], t2["K"])  # deterministic per (seed, epoch, item)
    cxs = set()
    for epoch in range(6):
        ds.set_epoch(epoch)
        cxs.add(float(ds[3][1]["K"][0, 2]))
    assert len(cxs) > 1  # new draws each epoch
    for i in range(4):
        _, t = ds[i]
        uv = (t["t"] @ t["K"].T)
        uv = uv[:, :2] / uv[:, 2:]
        W, H = t["size_hw"][1].item(), t["size_hw"][0].item()
        assert torch.allclose(t["center2d"] * torch.tensor([W, H], dtype=torch.float32), uv, atol=1e-3)
        assert torch.allclose(torch.det(t["R"]), torch.ones(len(t["R"])), atol=1e-5)
    w = ds.sampling_weights([3, 1])
    assert w.shape == (4,) and torch.isclose(w[:2].sum() / w[2:].sum(), torch.tensor(3.0, dtype=torch.double))


def test_collate_pads_and_masks():
    a = (torch.ones(3, 4, 6), {"image_id": "a"})
    b = (torch.full((3, 5, 3), 2.0), {"image_id": "b"})
    images, masks, targets = collate_fn([a, b])
    assert images.shape == (2, 3, 5, 6) and masks.shape == (2, 5, 6) and masks.dtype == torch.bool
    assert not masks[0, :4, :6].any() and masks[0, 4].all()
    assert not masks[1, :5, :3].any() and masks[1, :, 3:].all()
    assert (images[1, :, :, 3:] == 0).all() and [t["image_id"] for t in targets] == ["a", "b"]


def test_build_dataset_names_resolve(indices, tmp_path):
    p = copy.deepcopy(PARAMS)
    p["paths"]["results"] = str(tmp_path)
    (tmp_path / "index").mkdir()
    (tmp_path / "index" / "real275_test").symlink_to(indices / "real_test")
    ds = build_dataset("real275_test", p, train=False)
    assert len(ds) == 2
    from yopo.io import DataError

    with pytest.raises(DataError, match="nope_train"):
        build_dataset("real275_test+nope_train", p, train=False)


def test_image_is_rgb_imagenet_normalised(indices):
    import cv2

    ds = YopoDataset([indices / "real_test"], PARAMS, train=False)
    img, _ = ds[0]
    rgb = cv2.cvtColor(cv2.imread(ds.indices[0][0].image_path), cv2.COLOR_BGR2RGB).astype(np.float32) / 255
    ref = (rgb - IMAGENET_MEAN) / IMAGENET_STD
    assert np.abs(img.numpy() - ref.transpose(2, 0, 1)).max() < 1e-5


def test_decoded_cache_budget_and_read_only():
    from yopo.data.dataset import DecodedCache

    loads = []

    def load(key):
        def f():
            loads.append(key)
            return np.zeros((10, 10), np.uint8)
        return f

    cache = DecodedCache(max_bytes=250)  # two 100-byte arrays fit, a third does not
    for key in ("a", "b", "c", "a", "b", "c"):
        cache.get(key, load(key))
    assert loads == ["a", "b", "c", "c"] and len(cache) == 2 and cache.nbytes == 200
    with pytest.raises(ValueError):
        cache.get("a", load("a"))[0, 0] = 1  # a transform may not write into a cached image


def test_image_cache_gives_the_same_samples_and_stops_decoding(indices, monkeypatch):
    import cv2

    p = copy.deepcopy(PARAMS)
    p["train"]["augment"]["max_translate_px"] = 200  # cut boxes are common: instance masks get decoded too
    p["train"]["input_size"] = [320, 240]
    cached_p = copy.deepcopy(p)
    cached_p["data"]["loader"]["cache_gb"] = 1.0
    names = [str(indices / "camera_train"), str(indices / "real_test")]
    plain, cached = build_dataset(names, p, train=True), build_dataset(names, cached_p, train=True)
    assert plain.cache is None
    reads = []
    real_imread = cv2.imread
    monkeypatch.setattr(cv2, "imread", lambda *a, **k: reads.append(str(a[0])) or real_imread(*a, **k))
    cached_reads = []
    for epoch in range(4):
        plain.set_epoch(epoch)
        cached.set_epoch(epoch)
        for i in range(len(plain)):
            a, ta = plain[i]
            n_before = len(reads)
            b, tb = cached[i]
            cached_reads += reads[n_before:]
            assert torch.equal(a, b), (epoch, i)
            for key in ("labels", "boxes", "R", "t", "K", "center2d", "depth"):
                assert torch.equal(ta[key], tb[key]), (epoch, i, key)
    images = {ds_ix[j].image_path for ds_ix in cached.indices for j in range(len(ds_ix))}
    masks = set(cached_reads) - images
    assert images <= set(cached_reads) and masks                    # images and some cut-box masks were read
    assert len(cached_reads) == len(set(cached_reads))              # each file once: later reads hit the cache
    assert len(cached.cache) == len(images) + len(masks)
    assert len(reads) - len(cached_reads) > len(cached_reads)       # the plain dataset decodes every epoch
    # no augmentation, no resize: the read-only cached image itself goes to normalise
    raw_p = copy.deepcopy(cached_p)
    raw_p["train"]["input_size"] = None
    raw_p["train"]["augment"]["enabled"] = False
    raw_plain = build_dataset(names, {**raw_p, "data": PARAMS["data"]}, train=True)
    raw_cached = build_dataset(names, raw_p, train=True)
    for _ in range(2):
        for i in range(len(raw_plain)):
            assert torch.equal(raw_plain[i][0], raw_cached[i][0])
    assert len(raw_cached.cache) == len(raw_cached)
    assert build_dataset(names, cached_p, train=False).cache is None  # held-out sets are not cached


def test_a_missing_index_names_the_command_that_makes_it(tmp_path):
    # a dataset name is a target of the data rules; a folder of one's own is made by `yopo prepare`
    from yopo.data.dataset import resolve_index_dir
    from yopo.io import DataError

    params = {"paths": {"results": str(tmp_path / "results")}}
    with pytest.raises(DataError, match=r"real275_train: .*\(run `snakemake -j2 .*results/index/real275_train`\)"):
        resolve_index_dir("real275_train", params)
    with pytest.raises(DataError, match=r"mine/idx: .*\(run `python -m yopo prepare \.\.\. --out mine/idx`\)"):
        resolve_index_dir("mine/idx", params)
