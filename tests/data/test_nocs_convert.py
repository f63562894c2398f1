"""NOCS converters: poses recovered against known ground truth (hand-made fixture and the synthetic generator)."""

from __future__ import annotations

import numpy as np
import pytest

from nocs_fixture import make_split
from yopo.categories import CAMERA_INTRINSICS, REAL_INTRINSICS, intrinsics_matrix
from yopo.data.index import load_index
from yopo.data.nocs import MUG_SPECIAL_SHIFTS, mug_shift, nocs_source, prepare_nocs
from yopo.geometry.rotations import is_rotation, rotation_angle_deg

CASES = [  # (flavour, split, dataset, rot tol deg, t tol cm, size tol mm)
    ("real", "train", "real275", 1.5, 1.5, 0.5),  # PnP on rounded splats
    ("camera", "train", "camera25", 0.6, 0.1, 1.5),  # Umeyama + RANSAC on mm depth
    ("real", "test", "real275", 1e-3, 1e-6, 1e-3),  # copied from the result pickles
    ("camera", "test", "camera25", 1e-3, 1e-6, 1e-3),
]


@pytest.mark.parametrize("flavour,split,dataset,rtol,ttol,stol", CASES)
def test_fixture_poses_recovered(tmp_path, flavour, split, dataset, rtol, ttol, stol):
    gt = make_split(tmp_path, flavour, split, n_frames=2)
    rep = prepare_nocs(dataset, split, tmp_path, tmp_path / "idx", {"mug_convention": "nocs"}, progress=False)
    ix = load_index(tmp_path / "idx")
    assert len(ix) == rep["images_kept"] == 2
    assert rep["instances_dropped"]["distractor"] == 2
    assert (tmp_path / "idx" / "report.json").is_file()
    for r in ix:
        objs = {o.inst_id: o for o in gt[r.image_id]}
        assert len(r) == len(objs)
        assert np.allclose(r.K, ix[0].K)
        assert is_rotation(r.R).all()
        for k in range(len(r)):
            o = objs[int(r.instance_id[k])]
            assert r.class_id[k] == o.cls_id
            assert rotation_angle_deg(r.R[k], o.R) < rtol
            assert np.linalg.norm(r.t[k] - o.t) * 100 < ttol
            assert np.abs(r.size[k] - o.s * o.extents).max() * 1000 < stol
            assert bool(r.symmetric[k]) == (o.cls_id in (1, 2, 4) or (o.cls_id == 6 and split == "test"
                                                                       and not o.handle_visible))
            # the cuboid projects onto the mask box (within splatting slack)
            assert np.abs(r.box_projected[k] - r.box_direct[k]).max() < 3.0


def test_spd_mug_relabel(tmp_path):
    gt = make_split(tmp_path, "real", "test", n_frames=3, seed=3)
    prepare_nocs("real275", "test", tmp_path, tmp_path / "nocs", {"mug_convention": "nocs"}, progress=False)
    prepare_nocs("real275", "test", tmp_path, tmp_path / "spd", {"mug_convention": "spd"}, progress=False)
    a, b = load_index(tmp_path / "nocs"), load_index(tmp_path / "spd")
    n_mugs = 0
    for ra, rb in zip(a, b):
        objs = {o.inst_id: o for o in gt[ra.image_id]}
        for k in range(len(ra)):
            o = objs[int(ra.instance_id[k])]
            if o.cls_id != 6:
                assert np.allclose(ra.t[k], rb.t[k]) and np.allclose(ra.size[k], rb.size[k])
                continue
            n_mugs += 1
            pts = np.array([[x, y, z] for x in (-.5, .5) for y in (-.5, .5) for z in (-.5, .5)]) * o.extents
            T0 = mug_shift(pts)
            assert np.allclose(rb.t[k], o.t - o.s * o.R @ T0)  # T <- T - s R T0
            assert np.allclose(rb.R[k], ra.R[k])
            assert np.allclose(rb.size[k], o.s * 2 * np.abs(pts + T0).max(0))  # metric SPD size
    assert n_mugs > 0


@pytest.fixture(scope="module")
def synthetic_root(tmp_path_factory):
    synthetic = pytest.importorskip("yopo.data.synthetic")
    root = tmp_path_factory.mktemp("synth")
    for fl, sp, n in [("real", "train", 3), ("camera", "train", 3), ("real", "test", 2), ("camera", "test", 2)]:
        synthetic.generate_dataset(root, fl, sp, n, seed=0)
    return root


def assert_index_matches_render(ix, flavour, split, rtol, ttol, width=640, height=480):
    """Every indexed instance has the generator's GT pose, size and mask box (seed 0, default options)."""
    from yopo.data.synthetic import render_scene

    assert len(ix) > 0 and ix.num_instances > 0
    for r in ix:
        folder, frame = r.image_id.split("/")[-2:]
        scene = int(folder.split("_")[1]) - 1 if flavour == "real" else int(folder)
        gt = {g.inst_id: g for g in render_scene(0, flavour, split, scene, int(frame), width=width,
                                                 height=height).instances}
        for k in range(len(r)):
            g = gt[int(r.instance_id[k])]
            assert g.class_id == r.class_id[k]
            assert rotation_angle_deg(r.R[k], g.R) < rtol
            assert np.linalg.norm(r.t[k] - g.t) * 100 < ttol
            assert np.abs(r.size[k] - g.size).max() < 2e-3
            assert np.array_equal(r.box_direct[k], np.asarray(g.bbox)[[1, 0, 3, 2]].astype(float))
            bp, bd = r.box_projected[k], r.box_direct[k]  # the mask lies inside the projected cuboid
            assert (bp[:2] <= bd[:2] + 1.0).all() and (bp[2:] >= bd[2:] - 1.0).all()
            if split == "test":
                assert bool(r.handle_visible[k]) == bool(g.handle_visible)


SYNTHETIC_CASES = [  # (dataset, split, flavour, rot tol deg, t tol cm)
    ("synthetic_real", "train", "real", 0.3, 0.2), ("synthetic_camera", "train", "camera", 0.3, 0.1),
    ("synthetic_real", "test", "real", 1e-3, 1e-6), ("synthetic_camera", "test", "camera", 1e-3, 1e-6)]


@pytest.mark.parametrize("dataset,split,flavour,rtol,ttol", SYNTHETIC_CASES)
def test_synthetic_poses_recovered(synthetic_root, tmp_path, dataset, split, flavour, rtol, ttol):
    prepare_nocs(dataset, split, synthetic_root, tmp_path / "idx", {"mug_convention": "nocs"}, progress=False)
    assert_index_matches_render(load_index(tmp_path / "idx"), flavour, split, rtol, ttol)


@pytest.fixture(scope="module")
def synthetic_small_root(tmp_path_factory):
    synthetic = pytest.importorskip("yopo.data.synthetic")
    root = tmp_path_factory.mktemp("synth320")
    for fl, sp, n in [("real", "train", 3), ("camera", "train", 3), ("real", "test", 2), ("camera", "test", 2)]:
        synthetic.generate_dataset(root, fl, sp, n, seed=0, width=320, height=240)
    return root


@pytest.mark.parametrize("dataset,split,flavour,rtol,ttol", SYNTHETIC_CASES)
def test_synthetic_poses_recovered_at_another_image_size(synthetic_small_root, tmp_path, dataset, split, flavour,
                                                         rtol, ttol):
    # The files carry no K: the reader must derive it from the image size as the generator rendered with it,
    # or PnP / Umeyama / projected boxes use the 640 x 480 K on a 320 x 240 image.
    from yopo.data.synthetic import flavour_intrinsics

    prepare_nocs(dataset, split, synthetic_small_root, tmp_path / "idx", {"mug_convention": "nocs"}, progress=False)
    ix = load_index(tmp_path / "idx")
    for r in ix:
        assert (r.width, r.height) == (320, 240)
        assert np.array_equal(r.K, flavour_intrinsics(flavour, 320, 240))
    assert_index_matches_render(ix, flavour, split, rtol, ttol, width=320, height=240)
    # official data (always 640 x 480) keeps the dataset K exactly
    src = nocs_source(dataset, split)
    dataset_K = intrinsics_matrix(*(REAL_INTRINSICS if src.flavour == "real" else CAMERA_INTRINSICS))
    assert np.array_equal(src.intrinsics(640, 480), dataset_K)


def test_spd_special_mug_shifts():
    # SPD preprocess/shape_data.py, special_cases (mentian/object-deformnet): six CAMERA mugs re-centred by hand
    assert MUG_SPECIAL_SHIFTS == {
        "3a7439cfaa9af51faf1af397e14a566d": (0.115, 0.0, 0.0),
        "5b0c679eb8a2156c4314179664d18101": (0.083, 0.0, -0.044),
        "649a51c711dc7f3b32e150233fdd42e9": (0.0, 0.0, -0.017),
        "bf2b5e941b43d030138af902bc222a59": (0.0534, 0.0, 0.0),
        "ca198dc3f7dc0cacec6338171298c66b": (0.120, 0.0, 0.0),
        "f42a9784d165ad2f5e723252788c3d6e": (0.117, 0.0, -0.026),
    }


def test_parallel_prepare_is_identical(tmp_path):
    make_split(tmp_path, "camera", "train", n_frames=3, seed=7)  # Umeyama + RANSAC: per-frame seeded RNG
    prepare_nocs("camera25", "train", tmp_path, tmp_path / "w1", progress=False, workers=1)
    prepare_nocs("camera25", "train", tmp_path, tmp_path / "w2", progress=False, workers=2)
    a, b = load_index(tmp_path / "w1"), load_index(tmp_path / "w2")
    assert a.images == b.images
    assert all(np.array_equal(a.arrays[k], b.arrays[k]) for k in a.arrays)


def test_the_ransac_seed_is_data_prepare_seed_not_the_training_seed(tmp_path):
    # a new training seed must not re-align CAMERA25: preparation reads data.prepare.seed only
    from yopo.data import prepare_dataset

    make_split(tmp_path, "camera", "train", n_frames=2, seed=7)
    reports = {}
    for name, params in (("a", {"seed": 1, "data": {"prepare": {"seed": 5}}}),
                         ("b", {"seed": 2, "data": {"prepare": {"seed": 5}}}),
                         ("c", {"seed": 1, "data": {"prepare": {"seed": 6}}})):
        reports[name] = prepare_dataset("camera25", "train", tmp_path, tmp_path / name, params, progress=False)
    assert reports["a"]["settings"]["seed"] == reports["b"]["settings"]["seed"] == 5
    assert reports["c"]["settings"]["seed"] == 6
    a, b = load_index(tmp_path / "a"), load_index(tmp_path / "b")
    assert all(np.array_equal(a.arrays[k], b.arrays[k]) for k in a.arrays)
