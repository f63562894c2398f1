"""HouseCat6D converter on a hand-made scene in the toolbox layout (1096x852, per-scene K, metric labels)."""

from __future__ import annotations

import pickle

import cv2
import numpy as np
import pytest

from nocs_fixture import Obj, render
from yopo.data.housecat import prepare_housecat
from yopo.data.index import load_index
from yopo.geometry.rotations import rot_x, rot_y
from yopo.io import DataError

W, H = 1096, 852


def _mask_image(mask: np.ndarray) -> np.ndarray:
    """HxWx3 instance image: ids in channel 2, values that are no instance id in channels 0 and 1."""
    return np.stack([mask.astype(np.uint8) * 3 + 50, 255 - mask.astype(np.uint8), mask], -1).astype(np.uint8)


def _scene(root, name, K, n_frames=2, seed=0, classes=(2, 4, 9)):
    rng = np.random.default_rng(seed)
    sc = root / name
    for sub in ("rgb", "depth", "instance", "labels"):
        (sc / sub).mkdir(parents=True, exist_ok=True)
    np.savetxt(sc / "intrinsics.txt", K)
    (sc / "meta.txt").write_text("".join(f"{k + 1} {c} cls{c}-obj{k}\n" for k, c in enumerate(classes)))
    gts = []
    for f in range(n_frames):
        objs = []
        for k, c in enumerate(classes):
            e = rng.uniform(0.4, 1.0, 3)
            e /= np.linalg.norm(e)
            objs.append(Obj(k + 1, c, f"o{k}", e, float(rng.uniform(0.1, 0.2)),
                            rot_y(rng.uniform(-3, 3)) @ rot_x(rng.uniform(0.3, 0.9)),
                            np.array([-0.15 + 0.15 * k, rng.uniform(-0.05, 0.05), rng.uniform(0.7, 0.9)])))
        mask, _, depth = render(objs, K, W, H)
        cv2.imwrite(str(sc / "rgb" / f"{f:06d}.png"), rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
        cv2.imwrite(str(sc / "depth" / f"{f:06d}.png"), depth)
        # the ids only in channel 2 (the reader's; OpenCV's R), other values in channels 0 and 1,
        # so that reading another channel loses every instance
        cv2.imwrite(str(sc / "instance" / f"{f:06d}.png"), _mask_image(mask))
        lab = {"class_ids": np.array(classes), "instance_ids": np.arange(1, len(classes) + 1),
               "bboxes": np.zeros((len(classes), 4), np.int32), "rotations": np.stack([o.R for o in objs]),
               "translations": np.stack([o.t for o in objs]),
               "gt_scales": np.stack([o.s * o.extents for o in objs])}
        with open(sc / "labels" / f"{f:06d}_label.pkl", "wb") as fh:
            pickle.dump(lab, fh)
        gts.append(objs)
    return gts


def test_housecat_train_and_test(tmp_path):
    K1 = np.array([[910.0, 0, 545], [0, 910, 430], [0, 0, 1]])
    K2 = np.array([[905.0, 0, 550], [0, 906, 425], [0, 0, 1]])
    g1 = _scene(tmp_path, "scene01", K1)
    _scene(tmp_path, "scene02", K2, seed=1)
    _scene(tmp_path, "test_scene1", K2, seed=2, classes=(8, 3))
    _scene(tmp_path, "val_scene1", K2, seed=3)
    rep = prepare_housecat("train", tmp_path, tmp_path / "train", progress=False)
    assert rep["images_kept"] == 4 and rep["instances_kept"] == 12
    ix = load_index(tmp_path / "train")
    assert ix.category_set.name == "housecat"
    r = ix[0]
    assert (r.width, r.height) == (W, H) and np.array_equal(r.K, K1) and np.array_equal(ix[2].K, K2)
    assert r.image_path.endswith("scene01/rgb/000000.png") and r.mask_path.endswith("scene01/instance/000000.png")
    for k, o in enumerate(g1[0]):
        assert np.allclose(r.R[k], o.R) and np.allclose(r.t[k], o.t) and np.allclose(r.size[k], o.s * o.extents)
        assert np.abs(r.box_projected[k] - r.box_direct[k]).max() < 3
    assert list(r.symmetric) == [True, False, False]  # bottle yes, cup no, shoe no
    rep = prepare_housecat("test", tmp_path, tmp_path / "test", progress=False)
    ix = load_index(tmp_path / "test")
    assert len(ix) == 2 and all(ix[0].symmetric)  # glass and can are symmetric


def _add_unseen_instance(label_path, instance_id=7, class_id=5):
    lab = pickle.loads(label_path.read_bytes())
    for key, value in (("class_ids", class_id), ("instance_ids", instance_id), ("bboxes", np.zeros(4, np.int32)),
                       ("rotations", np.eye(3)), ("translations", np.array([0.1, 0.0, 0.8])),
                       ("gt_scales", np.array([0.1, 0.05, 0.2]))):
        lab[key] = np.concatenate([lab[key], np.asarray(value)[None]])
    label_path.write_bytes(pickle.dumps(lab))


def test_housecat_test_split_keeps_every_labelled_object(tmp_path):
    # the toolbox scores every instance of _label.pkl: one hidden from the mask is a ground truth
    # the detector misses; the training split drops it (nothing to learn from)
    K = np.array([[905.0, 0, 550], [0, 906, 425], [0, 0, 1]])
    _scene(tmp_path, "scene01", K, n_frames=1, classes=(8, 3))
    _scene(tmp_path, "test_scene1", K, n_frames=2, seed=2, classes=(8, 3))
    for name in ("scene01", "test_scene1"):
        _add_unseen_instance(tmp_path / name / "labels" / "000000_label.pkl")
    train = prepare_housecat("train", tmp_path, tmp_path / "train", progress=False)
    assert train["instances_kept"] == 2 and train["instances_dropped"] == {"not_in_mask": 1}
    test = prepare_housecat("test", tmp_path, tmp_path / "test", progress=False)
    assert test["instances_kept"] == 5 and test["instances_dropped"] == {}
    assert test["notes"]["test_ground_truth_kept_not_in_mask"] == 1
    r = load_index(tmp_path / "test")[0]
    assert list(r.class_id) == [8, 3, 5] and np.allclose(r.t[2], [0.1, 0.0, 0.8])
    assert np.array_equal(r.box_direct[2], np.clip(r.box_projected[2], 0, [W, H, W, H]))
    # a test frame whose label lists no object stays in the split (its detections are false positives)
    p = tmp_path / "test_scene1" / "labels" / "000001_label.pkl"
    lab = pickle.loads(p.read_bytes())
    p.write_bytes(pickle.dumps({k: v[:0] for k, v in lab.items()}))
    test = prepare_housecat("test", tmp_path, tmp_path / "test2", progress=False)
    assert test["images_kept"] == 2 and test["instances_kept"] == 3
    assert len(load_index(tmp_path / "test2")[1].class_id) == 0


def test_housecat_bad_input(tmp_path):
    K = np.array([[910.0, 0, 545], [0, 910, 430], [0, 0, 1]])
    _scene(tmp_path, "scene01", K, n_frames=1)
    p = tmp_path / "scene01/labels/000000_label.pkl"
    lab = pickle.loads(p.read_bytes())
    lab["class_ids"][1] = 11
    p.write_bytes(pickle.dumps(lab))
    with pytest.raises(DataError, match=r"000000_label.pkl: instance 2: unknown class id 11"):
        prepare_housecat("train", tmp_path, tmp_path / "idx", progress=False)
    lab["class_ids"][1] = 4
    lab["rotations"][0] *= 1.2
    p.write_bytes(pickle.dumps(lab))
    with pytest.raises(DataError, match=r"instance 1: rotation is not proper"):
        prepare_housecat("train", tmp_path, tmp_path / "idx", progress=False)
    assert not (tmp_path / "idx").exists()
    with pytest.raises(DataError, match="empty split 'test'"):
        prepare_housecat("test", tmp_path, tmp_path / "idx", progress=False)


def test_housecat_a_noisy_reflection_is_refused_not_repaired(tmp_path):
    # a mirrored label within the re-orthonormalisation tolerance: the SVD would return a proper
    # rotation unrelated to the object (here a 90-degree permutation), so it is an error
    K = np.array([[910.0, 0, 545], [0, 910, 430], [0, 0, 1]])
    _scene(tmp_path, "scene01", K, n_frames=1)
    p = tmp_path / "scene01/labels/000000_label.pkl"
    lab = pickle.loads(p.read_bytes())
    R = np.diag([1.0, 1.0, -1.0])
    R[0, 1] += 5e-3  # |R^T R - I| = 5e-3: inside (1e-3, 1e-2]
    lab["rotations"][1] = R
    p.write_bytes(pickle.dumps(lab))
    with pytest.raises(DataError, match=r"000000_label.pkl: instance 2: rotation has determinant -1.000 \(a reflection"):
        prepare_housecat("train", tmp_path, tmp_path / "idx", progress=False)
    assert not (tmp_path / "idx").exists()


def test_housecat_a_cuboid_reaching_behind_the_camera_gets_a_clipped_projected_box(tmp_path):
    # centre in front (t_z > 0 passes check_pose) but the near corners behind the image plane: the
    # projected box is that of the cuboid clipped at the near plane, which covers the image
    K = np.array([[910.0, 0, 545], [0, 910, 430], [0, 0, 1]])
    _scene(tmp_path, "scene01", K, n_frames=1)
    p = tmp_path / "scene01/labels/000000_label.pkl"
    lab = pickle.loads(p.read_bytes())
    lab["translations"][0] = [0.0, 0.0, 0.05]
    lab["gt_scales"][0] = [0.3, 0.3, 0.3]
    p.write_bytes(pickle.dumps(lab))
    prepare_housecat("train", tmp_path, tmp_path / "idx", progress=False)
    box = load_index(tmp_path / "idx")[0].box_projected[0]
    assert np.isfinite(box).all() and box[0] < 0 and box[1] < 0 and box[2] > W and box[3] > H
