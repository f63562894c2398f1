"""Synthetic generator, round-4 mutation tests: what the generated data means.

Pins facts the NOCS readers rely on and that tests/data/test_synthetic.py does not check: the
split and flavour both seed a scene, REAL test models are other objects than the train ones, the
CAMERA intrinsics and folder size, image ids across CAMERA folders, ``obj_list`` aligned with the
GT lists, the CAMERA model files' z flip and face winding, the inclusive object/distractor
counts, objects standing on the table, distinct models per scene, the mask-id budget, the
completeness check of a re-run, and the handle label of a mug whose handle is out of frame.
"""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from yopo.data import synthetic as S
from yopo.geometry.rotations import rot_y
from yopo.io import ConfigError, safe_load_pickle

TINY = dict(width=96, height=64)


def _read_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    lines = path.read_text().splitlines()
    v = np.array([[float(x) for x in ln.split()[1:]] for ln in lines if ln.startswith("v ")])
    f = np.array([[int(x) for x in ln.split()[1:]] for ln in lines if ln.startswith("f ")]) - 1
    return v, f


@pytest.fixture(scope="module")
def camera_val(tmp_path_factory):
    """11 CAMERA val images: folder 00000 with 10 frames, folder 00001 with 1 (as CAMERA25 lists them)."""
    root = tmp_path_factory.mktemp("camval")
    summary = S.generate_dataset(root, "camera", "test", 11, seed=0, **TINY)
    return root, summary


# ---------------------------------------------------------------------------- seeds and splits


def test_every_flavour_and_split_has_its_own_scene_generator():
    # REAL test scenes must not replay the train scenes' arrangement and cameras (a split leak)
    first = {(f, s): tuple(S.scene_rng(3, f, s, 0).integers(0, 2**63, 4).tolist()) for f in S.FLAVOURS for s in S.SPLITS}
    assert len(set(first.values())) == 4
    assert tuple(S.scene_rng(3, "real", "test", 0).integers(0, 2**63, 4).tolist()) == first[("real", "test")]
    assert S.scene_rng(3, "real", "test", 1).integers(0, 2**63) != first[("real", "test")][0]


def test_real_test_models_are_other_objects_than_the_train_models():
    # the official REAL train and test objects are different physical objects with different names
    assert S.model_name("real", "train", "mug", 3) == "mug_synth_0003_norm"
    assert S.model_name("real", "test", "mug", 3) == "mug_synth_1003_norm"
    assert S.model_name("real", "test", "box", 0) == "distractor_box_synth_1000_norm"
    for kind in ("mug", "laptop"):
        train, test = S.build_model(0, "real", "train", kind, 0), S.build_model(0, "real", "test", kind, 0)
        assert train.name != test.name
        assert np.abs(train.size - test.size).max() > 1e-4  # another shape, not a renamed copy
        assert np.array_equal(S.build_model(0, "real", "test", kind, 0).size, test.size)  # deterministic


# ---------------------------------------------------------------------------- intrinsics and layout


def test_camera_flavour_uses_the_official_camera_intrinsics():
    K = S.flavour_intrinsics("camera")
    assert np.array_equal(K, np.array([[577.5, 0.0, 319.5], [0.0, 577.5, 239.5], [0.0, 0.0, 1.0]]))
    # at another size the reader's rule: fx' = sx fx, cx' = sx (cx + 0.5) - 0.5
    assert np.allclose(S.flavour_intrinsics("camera", 320, 240), [[288.75, 0, 159.5], [0, 288.75, 119.5], [0, 0, 1]])
    assert S.render_scene(0, "camera", "train", 0, 0, **TINY).K[0, 0] == pytest.approx(577.5 * 96 / 640)


def test_camera_folders_hold_ten_frames_and_image_ids_run_on(camera_val):
    root, summary = camera_val
    assert summary["num_scenes"] == 2
    assert sorted(p.name for p in (root / "CAMERA/val/00000").glob("*_color.png")) == [f"{i:04d}_color.png" for i in range(10)]
    assert sorted(p.name for p in (root / "CAMERA/val/00001").glob("*_color.png")) == ["0000_color.png"]
    for folder, frame, image_id in (("00000", 0, 0), ("00000", 9, 9), ("00001", 0, 10)):
        name = f"results_val_{folder}_{frame:04d}.pkl"
        gts = safe_load_pickle(root / "gts/val" / name)
        res = safe_load_pickle(root / "results/nocs_results/val" / name)
        assert gts["image_id"] == res["image_id"] == image_id  # unique over the split, not per folder
        assert gts["image_path"] == f"CAMERA/val/{folder}/{frame:04d}"


def test_obj_list_lists_the_models_of_the_gt_instances_in_order(camera_val):
    root, _ = camera_val
    excluded = 0
    for frame, fr in enumerate(S.render_scene_frames(0, "camera", "test", 0, **TINY)):
        prefix = root / "CAMERA/val/00000" / f"{frame:04d}"
        meta = [ln.split() for ln in Path(f"{prefix}_meta.txt").read_text().splitlines()]
        gts = safe_load_pickle(root / "gts/val" / f"results_val_00000_{frame:04d}.pkl")
        visible = [i.inst_id for i in fr.nocs_instances()]
        assert gts["gt_class_ids"].tolist() == [int(meta[i - 1][1]) for i in visible]
        assert gts["obj_list"] == [f"obj_models/val/{meta[i - 1][2]}/{meta[i - 1][3]}/model.obj" for i in visible]
        excluded += len(meta) - len(visible)
    assert excluded > 0  # not vacuous: distractors or hidden objects are in meta but not in the GT lists


def test_camera_model_files_store_the_unit_mesh_with_z_negated_and_outward_faces(tmp_path):
    model = S.build_model(0, "camera", "test", "mug", 1)
    obj, bbox_txt = S.write_model(tmp_path, "camera", "test", model)
    assert obj == tmp_path / "obj_models/val" / model.synset / model.name / "model.obj"
    v, f = _read_obj(obj)
    # ShapeNet models are stored relative to the NOCS map with z negated; SPD multiplies by [1, 1, -1]
    assert np.allclose(v, model.mesh.vertices / model.scale * [1.0, 1.0, -1.0], atol=1e-6)
    assert S.Mesh(v, f, np.zeros(len(f), np.int8)).signed_volume() > 0  # mirrored, yet faces still outward
    back = v * [1.0, 1.0, -1.0]
    assert np.allclose(back.max(0) - back.min(0), model.size / model.scale, atol=1e-6)
    assert np.allclose(np.loadtxt(bbox_txt), [v.max(0), v.min(0)], atol=1e-6)


def test_object_and_distractor_counts_are_inclusive_and_objects_stand_on_the_table():
    options = S.SceneOptions(min_objects=1, max_objects=2, max_distractors=1, models_per_class=1, frames_per_scene=1)
    K = S.flavour_intrinsics("real", 96, 64)
    pool = S.ModelPool(0, "real", "train", options.models_per_class)
    n_nocs, n_dis = Counter(), Counter()
    for scene in range(12):
        layout = S.sample_layout(S.scene_rng(0, "real", "train", scene), pool, options, 1, K, 96, 64)
        n_nocs[sum(o.model.class_id > 0 for o in layout.objects)] += 1
        n_dis[sum(o.model.class_id == 0 for o in layout.objects)] += 1
        for o in layout.objects:
            world = o.model.mesh.vertices @ o.R_world.T + o.t_world
            assert world[:, 1].min() == pytest.approx(0.0, abs=1e-9)  # the model's base on the table (y = 0)
    assert set(n_nocs) == {1, 2} and set(n_dis) == {0, 1}  # both ends of each inclusive range occur


def test_a_scene_uses_distinct_models_of_a_category_while_the_pool_has_any():
    options = S.SceneOptions(min_objects=6, max_objects=6, max_distractors=0, models_per_class=2, frames_per_scene=1)
    K = S.flavour_intrinsics("real", 96, 64)
    pool = S.ModelPool(0, "real", "train", options.models_per_class)
    repeated = 0
    for scene in range(4):
        layout = S.sample_layout(S.scene_rng(0, "real", "train", scene), pool, options, 1, K, 96, 64)
        kinds = Counter(o.model.class_name for o in layout.objects)
        for kind, n in kinds.items():
            names = {o.model.name for o in layout.objects if o.model.class_name == kind}
            assert len(names) == min(n, options.models_per_class), (scene, kind)
            repeated += n > 1
    assert repeated > 0  # not vacuous: some category occurs more than once in a scene


def test_object_count_limits_keep_the_mask_ids_nocs_can_read():
    # NOCS process_data asserts fewer than 20 mask values (ids 1..N and background 255)
    assert S.SceneOptions(max_objects=12, max_distractors=6).max_distractors == 6
    with pytest.raises(ConfigError, match="max_distractors.*<= 18"):
        S.SceneOptions(max_objects=12, max_distractors=7)
    with pytest.raises(ConfigError, match="max_objects.*at most 12"):
        S.SceneOptions(max_objects=13, max_distractors=0)


# ---------------------------------------------------------------------------- re-runs


@pytest.mark.parametrize("lose", ["depth", "model"])
def test_a_scene_missing_a_file_is_rendered_again(tmp_path, lose):
    kw = dict(seed=3, frames_per_scene=1, **TINY)
    S.generate_dataset(tmp_path, "real", "test", 1, **kw)
    meta = (tmp_path / "Real/test/scene_1/0000_meta.txt").read_text().split()
    victim = (tmp_path / "Real/test/scene_1/0000_depth.png" if lose == "depth"
              else tmp_path / "obj_models/real_test" / f"{meta[2]}.obj")
    before = victim.read_bytes()
    victim.unlink()
    again = S.generate_dataset(tmp_path, "real", "test", 1, **kw)
    assert again["images_written"] == 1 and again["images_skipped"] == 0
    assert victim.read_bytes() == before


# ---------------------------------------------------------------------------- mug handles


def test_a_mug_whose_handle_is_outside_the_image_has_no_visible_handle():
    # NOCS treats a mug without a visible handle as symmetric; a handle out of frame is not visible
    mug = S.build_model(0, "real", "test", "mug", 2)
    W, H = 160, 120
    K = S.flavour_intrinsics("real", W, H)
    eye = np.array([0.0, 0.45 * math.sin(math.radians(15.0)), 0.45 * math.cos(math.radians(15.0))])
    R_cw, t_cw = S.look_at(eye, np.array([0.0, 0.05, 0.0]))
    # move the mug right until its handle (+x_obj, yaw 0) lies 1.5 cm beyond the image's last column
    # while most of the body (on -x_obj) stays in the image
    depth = (R_cw @ np.array([0.0, 0.5 * mug.size[1], 0.0]) + t_cw)[2]
    handle_x = mug.mesh.vertices[mug.mesh.faces[mug.mesh.parts == S.PART_HANDLE]][..., 0].min()
    x = (W - 1 - K[0, 2]) / K[0, 0] * depth + 0.015 - handle_x
    obj = S.PlacedObject(1, mug, rot_y(0.0), np.array([x, 0.5 * mug.size[1], 0.0]))
    layout = S.SceneLayout([obj], [(R_cw, t_cw)], np.ones(3) * 0.5, np.ones(3) * 0.4, 0, 10.0, np.ones(3) * 0.7,
                           np.array([0.0, 0.0, 1.0]), -0.5, np.array([0.0, 1.0, 0.0]), 0.4, 0.6, 0.0)
    g = S.render_frame(layout, 0, K, W, H, S.SceneOptions()).instances[0]
    assert g.visible_pixels > 50 and g.bbox[3] == W  # the body is in the image, up to its right edge
    assert g.handle_visible == 0 and g.handle_visible_fraction == 0.0
