"""The annotation index: round trip, validation on write, errors on load, atomic replacement."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from yopo.data.index import IndexBuilder, load_index
from yopo.geometry.rotations import random_rotation
from yopo.io import DataError


def _inst(rng, cid=1, **kw):
    d = {"class_id": cid, "instance_id": 3, "model_id": f"m{cid}", "R": random_rotation(rng),
         "t": np.array([0.1, -0.05, 0.8]), "size": np.array([0.1, 0.2, 0.1]), "symmetric": cid in (1, 2, 4),
         "handle_visible": True, "box_direct": np.array([10.0, 20, 50, 90]), "box_projected": np.array([9.5, 19, 51, 91])}
    d.update(kw)
    return d


def test_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    b = IndexBuilder("synthetic_real", "train", "nocs", str(tmp_path / "data"), {"x": 1})
    recs = []
    for i in range(50):
        insts = [_inst(rng, int(c)) for c in rng.integers(1, 7, size=i % 4)]
        K = np.array([[500.0 + i, 0, 320], [0, 500, 240], [0, 0, 1]])
        b.add_image(f"img{i}", f"Real/train/scene_1/{i:04d}_color.png", K, 640, 480, insts, mask=f"m{i}.png")
        recs.append((K, insts))
    b.write(tmp_path / "idx", {"images_kept": 50})
    ix = load_index(tmp_path / "idx")
    assert len(ix) == 50 and ix.category_set.name == "nocs" and ix.report() == {"images_kept": 50}
    for i, (K, insts) in enumerate(recs):
        r = ix[i]
        assert r.image_id == f"img{i}" and np.array_equal(r.K, K) and (r.width, r.height) == (640, 480)
        assert r.image_path == str((tmp_path / "data").resolve() / f"Real/train/scene_1/{i:04d}_color.png")
        assert len(r) == len(insts)
        for k, inst in enumerate(insts):
            for key in ("R", "t", "size", "box_direct", "box_projected"):
                assert np.array_equal(getattr(r, key)[k], inst[key])
            assert r.class_id[k] == inst["class_id"] and r.model_id[k] == inst["model_id"]
            assert r.instances[k].symmetric == inst["symmetric"]
    assert ix[-1].image_id == "img49"
    with pytest.raises(IndexError):
        ix[50]
    moved = load_index(tmp_path / "idx", root="/elsewhere")
    assert moved[0].image_path == "/elsewhere/Real/train/scene_1/0000_color.png"


@pytest.mark.parametrize("bad,msg", [
    ({"class_id": 7}, "class id 7 outside 1..6"),
    ({"R": np.diag([1.0, 1, -1])}, "not proper orthonormal"),
    ({"R": np.full((3, 3), np.nan)}, "NaN"),
    ({"t": np.array([0, 0, -1.0])}, "behind the camera"),
    ({"size": np.array([0.1, 0, 0.1])}, "non-positive metric size"),
])
def test_invalid_labels_rejected(tmp_path, bad, msg):
    b = IndexBuilder("real275", "test", "nocs", str(tmp_path))
    with pytest.raises(DataError, match=msg):
        b.add_image("x/0000", "x.png", np.eye(3), 640, 480, [_inst(np.random.default_rng(1), **bad)])


def test_empty_and_broken(tmp_path):
    b = IndexBuilder("real275", "test", "nocs", str(tmp_path))
    with pytest.raises(DataError, match="empty index"):
        b.write(tmp_path / "idx")
    assert not (tmp_path / "idx").exists()
    with pytest.raises(DataError, match="not an annotation index"):
        load_index(tmp_path / "nothing")
    b.add_image("a", "a.png", np.eye(3), 640, 480, [])
    b.write(tmp_path / "idx")
    (tmp_path / "idx" / "images.jsonl").write_text('{"image_id": "a", "image": "a.png"}\n' * 2)
    with pytest.raises(DataError, match="disagree"):
        load_index(tmp_path / "idx")


def test_rewrite_replaces_atomically(tmp_path):
    for n in (3, 5):
        b = IndexBuilder("real275", "test", "nocs", str(tmp_path))
        for i in range(n):
            b.add_image(str(i), f"{i}.png", np.eye(3), 640, 480, [])
        b.write(tmp_path / "idx")
    assert len(load_index(tmp_path / "idx")) == 5
    assert sorted(p.name for p in tmp_path.iterdir()) == ["idx"]


@pytest.mark.slow
def test_load_speed_300k(tmp_path):
    """A 300K-image index loads in seconds (format check, not a timing test of the machine)."""
    n, m = 300_000, 900_000
    # write the arrays directly (the builder's per-image Python path is exercised above)
    idx = tmp_path / "big"
    idx.mkdir()
    rng = np.random.default_rng(0)
    offsets = np.sort(rng.integers(0, m, n - 1))
    np.savez(idx / "arrays.npz", K=np.tile(np.eye(3), (n, 1, 1)), width=np.full(n, 640, np.int32),
             height=np.full(n, 480, np.int32), offsets=np.concatenate([[0], offsets, [m]]).astype(np.int64),
             class_id=np.ones(m, np.int32), instance_id=np.ones(m, np.int32), model_idx=np.zeros(m, np.int32),
             R=np.tile(np.eye(3), (m, 1, 1)), t=np.tile([0, 0, 1.0], (m, 1)), size=np.full((m, 3), 0.1),
             symmetric=np.zeros(m, bool), handle_visible=np.ones(m, bool), box_direct=np.zeros((m, 4)),
             box_projected=np.zeros((m, 4)))
    with open(idx / "images.jsonl", "w") as fh:
        for i in range(n):
            fh.write(json.dumps({"image_id": f"CAMERA/train/{i // 10:05d}/{i % 10:04d}",
                                 "image": f"CAMERA/train/{i // 10:05d}/{i % 10:04d}_color.png"}) + "\n")
    (idx / "meta.json").write_text(json.dumps({"format_version": 1, "dataset": "camera25", "split": "train",
                                               "category_set": "nocs", "root": ".", "models": ["m"]}))
    t0 = time.perf_counter()
    ix = load_index(idx)
    dt = time.perf_counter() - t0
    assert len(ix) == n and ix.num_instances == m and len(ix[n - 1]) == m - offsets[-1]
    assert dt < 20.0, f"loading a 300K index took {dt:.1f}s"
