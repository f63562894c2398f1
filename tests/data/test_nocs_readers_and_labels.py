"""NOCS reader and converter rules against worked values (mutation-testing round 4).

Each test pins one rule of ``yopo.data.nocs`` (SPD's ``pose_data.py`` / ``shape_data.py`` and the
NOCS file formats, ``shared/reference/nocs_protocol.md`` §1-2) on a tiny hand-made input whose
answer is known in closed form: the meta and obj readers, the SPD mug re-centring, metric and
unit-diagonal model sizes, Umeyama / RANSAC, the per-image skip rules at their boundaries, the
matching of test instances to the NOCS result pickles and the report's examples.

Frames are written by :func:`_flat_frame`: flat rectangles (or any boolean region) in a 640 x 480
REAL test frame, whose pose comes from the result pickle, so the mask, the depth and the pickle
can each be set exactly.
"""

from __future__ import annotations

import pickle
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest

from nocs_fixture import Obj, write_frame
from yopo.categories import NOCS_SYNSETS, REAL_INTRINSICS, intrinsics_matrix
from yopo.data.index import IndexBuilder
from yopo.data.nocs import (
    ModelLibrary,
    _default_prepare,
    mug_shift,
    nocs_source,
    prepare_nocs,
    process_frame,
    read_meta,
    read_obj_vertices,
    similarity_ransac,
    summarise,
    umeyama,
)
from yopo.geometry.rotations import random_rotation, rot_x, rot_y
from yopo.io import DataError

W, H = 640, 480
UNIT_CUBE = np.ones(3) / np.sqrt(3.0)  # unit-diagonal cube extents


def _cuboid_obj(ext) -> str:
    """The 8 corners of a centred cuboid as obj ``v`` lines, at full float precision."""
    return "".join(f"v {float(a * ext[0] / 2)!r} {float(b * ext[1] / 2)!r} {float(c * ext[2] / 2)!r}\n"
                   for a in (1, -1) for b in (1, -1) for c in (1, -1))


def _rect(x1, y1, x2, y2):
    r = np.zeros((H, W), bool)
    r[y1:y2, x1:x2] = True
    return r


def _box_yxyx(region):
    ys, xs = np.nonzero(region)
    return np.array([ys.min(), xs.min(), ys.max() + 1, xs.max() + 1])


def _flat_frame(root: Path, objs: list[dict], gt: list[dict] | None = None, frame: str = "0000",
                handle_visibility: bool = True) -> str:
    """Write one REAL test frame: obj dicts {inst, cls, model, region (HxW bool), depth (HxW bool,
    default region), s, t}; the pickle lists ``gt`` (default: one entry per obj, its mask box,
    s I | t) with keys {cls, box (yxyx), s, t, hv}. Returns the frame key."""
    d = root / "Real/test/scene_1"
    d.mkdir(parents=True, exist_ok=True)
    mask = np.full((H, W), 255, np.uint8)
    depth = np.zeros((H, W), np.uint16)
    for o in objs:
        mask[o["region"]] = o["inst"]
        depth[o.get("depth", o["region"])] = 800
    base = d / frame
    cv2.imwrite(f"{base}_color.png", np.zeros((H, W, 3), np.uint8))
    cv2.imwrite(f"{base}_mask.png", np.stack([mask] * 3, -1))
    cv2.imwrite(f"{base}_coord.png", np.zeros((H, W, 3), np.uint8))
    cv2.imwrite(f"{base}_depth.png", depth)
    Path(f"{base}_meta.txt").write_text("".join(f"{o['inst']} {o['cls']} {o['model']}\n" for o in objs))
    md = root / "obj_models/real_test"
    md.mkdir(parents=True, exist_ok=True)
    for o in objs:
        (md / f"{o['model']}.obj").write_text(_cuboid_obj(UNIT_CUBE))
        np.savetxt(md / f"{o['model']}.txt", UNIT_CUBE * o.get("s", 0.2))
    if gt is None:
        gt = [{"cls": o["cls"], "box": _box_yxyx(o["region"]), "s": o.get("s", 0.2),
               "t": o.get("t", (0.0, 0.0, 1.0)), "hv": 1} for o in objs]
    RTs = []
    for g in gt:
        M = np.eye(4)
        M[:3, :3] = g["s"] * np.asarray(g.get("R", np.eye(3)))
        M[:3, 3] = g["t"]
        RTs.append(M)
    pk = {"gt_class_ids": np.array([g["cls"] for g in gt]), "gt_bboxes": np.stack([g["box"] for g in gt]),
          "gt_RTs": np.stack(RTs)}
    if handle_visibility:
        pk["gt_handle_visibility"] = np.array([g.get("hv", 1) for g in gt])
    rd = root / "results/nocs_results/real_test"
    rd.mkdir(parents=True, exist_ok=True)
    (rd / f"results_test_scene_1_{frame}.pkl").write_bytes(pickle.dumps(pk))
    return f"Real/test/scene_1/{frame}"


def _process(root: Path, frame: str, **prep):
    source = nocs_source("real275", "test")
    p = _default_prepare(prep)
    return process_frame(frame, root, source, p, ModelLibrary(root, source, p["mug_convention"]), seed=0)


# --------------------------------------------------------------------------- readers


def test_meta_lines_have_three_or_four_fields(tmp_path):
    # REAL: inst cls model; CAMERA: inst cls synset model. Any other count is a malformed line, not a
    # model id taken from whatever the last field is.
    p = tmp_path / "0000_meta.txt"
    p.write_text("1 2 bowl_norm\n2 6 03797390 abc123\n")
    assert read_meta(p) == [(1, 2, "bowl_norm"), (2, 6, "abc123")]
    p.write_text("1 2 bowl_norm\n2 6 03797390 abc123 extra\n")
    with pytest.raises(DataError, match=r"0000_meta.txt:2: expected 'inst_id cls_id \[synset\] model'"):
        read_meta(p)


def test_obj_reader_reads_only_vertex_lines(tmp_path):
    # ShapeNet meshes carry normals (vn) and texture coordinates (vt): neither is a vertex
    p = tmp_path / "model.obj"
    p.write_text("# mesh\nv 0.1 0.2 0.3\nvn 5.0 5.0 5.0\nvt 0.5 0.25\nv -0.1 -0.2 -0.3\nf 1 2 1\n")
    np.testing.assert_array_equal(read_obj_vertices(p), [[0.1, 0.2, 0.3], [-0.1, -0.2, -0.3]])


# --------------------------------------------------------------------------- models


def test_mug_shift_puts_the_body_axis_on_the_origin():
    # body as deep as it is wide: z in [-0.2, 0.2] -> body x in [-0.3, 0.1], axis at x = -0.1; handle to +0.5
    pts = np.array([[x, y, z] for x in (-0.3, 0.5) for y in (-0.25, 0.25) for z in (-0.2, 0.2)])
    np.testing.assert_allclose(mug_shift(pts), [0.1, 0.0, 0.0], atol=1e-12)


def test_a_special_camera_mug_takes_its_hand_measured_shift_in_the_z_flipped_frame(tmp_path):
    # SPD shape_data.py: model 5b0c679e... is shifted by (0.083, 0, -0.044) in the model frame with z
    # flipped (model points * [1, 1, -1]); size = 2 max|pts + T0|, then renormalised to a unit diagonal
    model = "5b0c679eb8a2156c4314179664d18101"
    md = tmp_path / "obj_models/val" / NOCS_SYNSETS["mug"] / model
    md.mkdir(parents=True)
    file_pts = np.array([[x, y, z] for x in (-0.3, 0.3) for y in (-0.2, 0.2) for z in (-0.1, 0.3)])
    (md / "model.obj").write_text("".join(f"v {x} {y} {z}\n" for x, y, z in file_pts))
    lib = ModelLibrary(tmp_path, nocs_source("camera25", "test"), "spd")
    extents, T0, s0 = lib.get(model, 6)
    np.testing.assert_array_equal(T0, [0.083, 0.0, -0.044])
    # flipped z in [-0.3, 0.1]; + T0: x in [-0.217, 0.383], z in [-0.344, 0.056]
    E = 2 * np.array([0.383, 0.2, 0.344])
    assert s0 == pytest.approx(1 / np.linalg.norm(E), rel=1e-12)
    np.testing.assert_allclose(extents, E / np.linalg.norm(E), rtol=1e-12)


def test_a_metric_real_mesh_is_normalised_by_its_metric_diagonal(tmp_path):
    # a REAL *_norm.obj is normally unit-diagonal; one stored in metres is divided by ||*_norm.txt||
    md = tmp_path / "obj_models/real_train"
    md.mkdir(parents=True)
    dims = np.array([0.1, 0.2, 0.05])
    (md / "can_x_norm.obj").write_text(_cuboid_obj(dims))
    np.savetxt(md / "can_x_norm.txt", dims)
    lib = ModelLibrary(tmp_path, nocs_source("real275", "train"), "spd")
    extents, T0, s0 = lib.get("can_x_norm", 4)
    np.testing.assert_allclose(extents, dims / np.linalg.norm(dims), rtol=1e-9)
    assert np.linalg.norm(extents) == pytest.approx(1.0)
    assert lib.real_scale("can_x_norm") == pytest.approx(np.linalg.norm(dims))


def test_a_metric_size_file_needs_three_extents(tmp_path):
    md = tmp_path / "obj_models/real_train"
    md.mkdir(parents=True)
    (md / "can_x_norm.txt").write_text("0.1 0.2\n")
    lib = ModelLibrary(tmp_path, nocs_source("real275", "train"), "spd")
    with pytest.raises(DataError, match=r"can_x_norm.txt: invalid metric size \[0.1, 0.2\]"):
        lib.real_scale("can_x_norm")


# --------------------------------------------------------------------------- pose estimation


def test_umeyama_recovers_a_similarity_exactly_and_never_returns_a_reflection():
    rng = np.random.default_rng(0)
    src = rng.uniform(-0.5, 0.5, (40, 3))
    R = random_rotation(rng)
    s, t = 0.3, np.array([0.1, -0.2, 0.9])
    s_hat, R_hat, t_hat = umeyama(src, s * src @ R.T + t)
    assert s_hat == pytest.approx(s, rel=1e-12)
    np.testing.assert_allclose(R_hat, R, atol=1e-12)
    np.testing.assert_allclose(t_hat, t, atol=1e-12)
    # mirrored data: the best *proper* rotation (det +1), as the docstring promises
    _, R_m, _ = umeyama(src, (s * src @ R.T) * np.array([1.0, 1.0, -1.0]) + t)
    assert np.linalg.det(R_m) == pytest.approx(1.0)
    np.testing.assert_allclose(R_m.T @ R_m, np.eye(3), atol=1e-12)


def _perturbed_similarity(frac_of_threshold: float):
    """src, dst with dst = s R src + t exactly for 97 points and at a residual of ``frac_of_threshold``
    x the inlier threshold (s x 0.1 x source diameter) in a random direction for the last 3."""
    rng = np.random.default_rng(3)
    src = rng.uniform(-0.5, 0.5, (100, 3))
    R, s, t = rot_y(0.4) @ rot_x(0.3), 2.0, np.array([0.05, 0.0, 0.8])
    dst = s * src @ R.T + t
    thr = s * 0.1 * 2.0 * np.linalg.norm(src - src.mean(0), axis=1).max()
    d = rng.normal(size=(3, 3))
    dst[97:] += frac_of_threshold * thr * d / np.linalg.norm(d, axis=1, keepdims=True)
    return src, dst, (s, R, t)


def test_ransac_inliers_are_within_s_times_a_tenth_of_the_source_diameter():
    # residuals at 0.8 x the threshold are inliers: the refit uses every point (= plain Umeyama of all)
    src, dst, (s, R, t) = _perturbed_similarity(0.8)
    s_r, R_r, t_r = similarity_ransac(src, dst, np.random.default_rng(0))
    s_a, R_a, t_a = umeyama(src, dst)
    assert s_r == pytest.approx(s_a, rel=1e-12)
    np.testing.assert_allclose(t_r, t_a, atol=1e-12)
    assert np.abs(t_a - t).max() > 1e-4  # and the all-point fit is measurably not the exact pose
    # residuals at 3 x the threshold are outliers: the refit on the 97 exact points is exact
    src, dst, (s, R, t) = _perturbed_similarity(3.0)
    s_r, R_r, t_r = similarity_ransac(src, dst, np.random.default_rng(0))
    assert s_r == pytest.approx(s, rel=1e-9)
    np.testing.assert_allclose(t_r, t, atol=1e-9)


def test_ransac_reports_failure_when_no_fit_reaches_ten_percent_inliers():
    rng = np.random.default_rng(5)
    src = rng.uniform(-0.5, 0.5, (200, 3))
    dst = rng.uniform(-3.0, 3.0, (200, 3)) + np.array([0, 0, 10.0])  # unrelated to src
    assert similarity_ransac(src, dst, np.random.default_rng(0)) is None


# --------------------------------------------------------------------------- per-image rules


def test_box_limits_are_inclusive_600_wide_and_440_high(tmp_path):
    # SPD rejects an image when a box is wider than 600 or taller than 440 px (x2, y2 exclusive)
    f = _flat_frame(tmp_path, [{"inst": 1, "cls": 2, "model": "bowl_a_norm", "region": _rect(20, 20, 620, 460)}])
    r = _process(tmp_path, f)
    assert r["status"] == "kept" and r["instances"][0]["box_direct"].tolist() == [20, 20, 620, 460]
    f = _flat_frame(tmp_path, [{"inst": 1, "cls": 2, "model": "bowl_a_norm", "region": _rect(20, 200, 621, 210)}],
                    frame="0001")
    r = _process(tmp_path, f)
    assert r["status"] == "box_too_large" and r["detail"] == "instance 1 box 601x10"
    f = _flat_frame(tmp_path, [{"inst": 1, "cls": 2, "model": "bowl_a_norm", "region": _rect(300, 19, 310, 460)}],
                    frame="0002")
    r = _process(tmp_path, f)
    assert r["status"] == "box_too_large" and r["detail"] == "instance 1 box 10x441"


def test_sixty_four_valid_depth_pixels_keep_an_instance_and_only_pixels_with_depth_count(tmp_path):
    region_a = _rect(100, 100, 120, 110)  # 200 mask pixels, 64 of them with depth
    depth_a = np.zeros_like(region_a)
    depth_a[100:108, 100:108] = True
    region_b = _rect(300, 100, 320, 110)  # 200 mask pixels, 63 with depth
    depth_b = np.zeros_like(region_b)
    depth_b[100:107, 300:309] = True
    f = _flat_frame(tmp_path, [{"inst": 1, "cls": 2, "model": "bowl_a_norm", "region": region_a, "depth": depth_a},
                               {"inst": 2, "cls": 4, "model": "can_a_norm", "region": region_b, "depth": depth_b,
                                "t": (0.1, 0, 1.0)}])
    r = _process(tmp_path, f)
    assert r["status"] == "kept"
    assert [i["instance_id"] for i in r["instances"]] == [1]
    assert r["counts"] == Counter({"too_few_depth_pixels": 1})


def test_projected_box_is_the_projected_cuboid_shifted_to_pixel_edges(tmp_path):
    # a cube of diagonal s = 0.2 m (half side h = 0.1 / sqrt 3) at (0, 0, 1), R = I, REAL K:
    # u in cx -+ fx h / (1 - h), v in cy -+ fy h / (1 - h), then + 0.5 (pixel-edge convention)
    f = _flat_frame(tmp_path, [{"inst": 1, "cls": 2, "model": "bowl_a_norm", "region": _rect(290, 210, 356, 278)}])
    r = _process(tmp_path, f)
    fx, fy, cx, cy = REAL_INTRINSICS
    h = 0.1 / np.sqrt(3.0)
    e = h / (1 - h)
    np.testing.assert_allclose(r["instances"][0]["box_projected"],
                               [cx - fx * e + 0.5, cy - fy * e + 0.5, cx + fx * e + 0.5, cy + fy * e + 0.5],
                               rtol=0, atol=1e-9)
    np.testing.assert_array_equal(r["K"], intrinsics_matrix(*REAL_INTRINSICS))


def test_a_training_mug_has_a_visible_handle_and_is_not_symmetric(tmp_path):
    # training labels carry no handle visibility (SPD's neither): a training mug counts as asymmetric
    obj = Obj(1, 6, "mug_a_norm", UNIT_CUBE, 0.2, rot_x(0.5), np.array([0.0, 0.0, 0.8]))
    write_frame(tmp_path, "real", "train", "scene_1", "0000", [obj], distractor=False)
    source = nocs_source("real275", "train")
    p = _default_prepare({"mug_convention": "nocs"})
    r = process_frame("Real/train/scene_1/0000", tmp_path, source, p, ModelLibrary(tmp_path, source, "nocs"), 0)
    (inst,) = r["instances"]
    assert inst["handle_visible"] is True and inst["symmetric"] is False


# --------------------------------------------------------------------------- test GT from the result pickles


def test_a_result_box_within_five_pixels_in_total_matches(tmp_path):
    # SPD annotate_test_data: same class and sum |box diff| <= 5 px
    region = _rect(100, 120, 160, 200)
    box = _box_yxyx(region)
    for frame, diff, ok in (("0000", [2, 0, -3, 0], True), ("0001", [2, 0, -3, 1], False)):
        f = _flat_frame(tmp_path, [{"inst": 1, "cls": 2, "model": "bowl_a_norm", "region": region}],
                        gt=[{"cls": 2, "box": box + np.array(diff), "s": 0.2, "t": (0.0, 0.0, 1.0)}], frame=frame)
        if ok:
            assert _process(tmp_path, f)["status"] == "kept"
        else:
            with pytest.raises(DataError, match=r"results_test_scene_1_0001.pkl: no GT entry of class 2 within 5 px"):
                _process(tmp_path, f)


def test_a_result_entry_of_another_class_is_not_matched_even_at_the_same_box(tmp_path):
    region = _rect(100, 120, 160, 200)
    box = _box_yxyx(region)
    f = _flat_frame(tmp_path, [{"inst": 1, "cls": 2, "model": "bowl_a_norm", "region": region}],
                    gt=[{"cls": 4, "box": box, "s": 0.3, "t": (0.5, 0.0, 2.0)},
                        {"cls": 2, "box": box, "s": 0.2, "t": (0.0, 0.1, 1.0)}])
    (inst,) = _process(tmp_path, f)["instances"]
    np.testing.assert_allclose(inst["t"], [0.0, 0.1, 1.0])
    np.testing.assert_allclose(inst["size"], 0.2 * UNIT_CUBE)


def test_one_result_entry_matched_by_two_instances_is_an_error(tmp_path):
    # two interleaved instances (even / odd columns of one rectangle) have boxes within 1 px of each
    # other: both would take the pickle's single entry, so one object's label would be copied to another
    even, odd = _rect(100, 120, 160, 200), _rect(100, 120, 160, 200)
    even[:, 101::2] = False
    odd[:, 100::2] = False
    f = _flat_frame(tmp_path, [{"inst": 1, "cls": 2, "model": "bowl_a_norm", "region": even},
                               {"inst": 2, "cls": 2, "model": "bowl_b_norm", "region": odd}],
                    gt=[{"cls": 2, "box": _box_yxyx(even), "s": 0.2, "t": (0.0, 0.0, 1.0)}])
    with pytest.raises(DataError, match=r"results_test_scene_1_0000.pkl: GT entry 0 matched twice \(instance 2\)"):
        _process(tmp_path, f)


def test_a_pickle_without_handle_visibility_makes_every_mug_handle_visible(tmp_path):
    # NOCS: gt_handle_visibility defaults to ones; a mug with a visible handle is not symmetric
    f = _flat_frame(tmp_path, [{"inst": 1, "cls": 6, "model": "mug_a_norm", "region": _rect(100, 120, 160, 200)}],
                    handle_visibility=False)
    r = _process(tmp_path, f, mug_convention="nocs")
    (inst,) = r["instances"]
    assert inst["handle_visible"] is True and inst["symmetric"] is False
    assert r["notes"] == Counter({"handle_visibility_missing": 1})


def test_result_pickles_next_to_the_dataset_root_are_found(tmp_path):
    # the layout may be ROOT/{Real,obj_models} with results/ one level up (ROOT/../results/nocs_results)
    root = tmp_path / "NOCS"
    f = _flat_frame(root, [{"inst": 1, "cls": 2, "model": "bowl_a_norm", "region": _rect(100, 120, 160, 200)}])
    (root / "results").rename(tmp_path / "results")
    rep = prepare_nocs("real275", "test", root, tmp_path / "idx", progress=False)
    assert rep["images_kept"] == 1 and rep["instances_kept"] == 1
    assert f == "Real/test/scene_1/0000"


def test_the_report_keeps_at_most_n_examples_per_reason(tmp_path):
    results = [{"status": "missing_files", "frame": f"Real/test/scene_1/{i:04d}", "detail": f"x{i}"}
               for i in range(12)]
    rep = summarise(results, IndexBuilder("real275", "test", "nocs", str(tmp_path)), n_examples=10)
    assert rep["images_found"] == 12 and rep["images_dropped"] == {"missing_files": 12}
    assert rep["examples"]["missing_files"] == [f"Real/test/scene_1/{i:04d} (x{i})" for i in range(10)]
