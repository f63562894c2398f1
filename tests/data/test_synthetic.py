"""Synthetic NOCS-format generator: layout, encodings, mutual consistency of the maps, determinism.

Consistency is checked on the *decoded files* with the official decoders' conventions:
the mask in channel 2, the coord map reordered to RGB, /255, z flipped, depth in millimetres
(REAL uint16; CAMERA 256 * ch1 + ch2).
"""

from __future__ import annotations

import hashlib
import math
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from yopo.categories import NOCS, NOCS_SYNSETS
from yopo.geometry.cuboids import projected_corners
from yopo.geometry.rotations import rot_y, rotation_angle_deg
from yopo.io import safe_load_pickle
from yopo.data import synthetic as S

SMALL = dict(width=160, height=120)


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising ||dst - (s R src + t)||^2 (Umeyama 1991), closed form."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    E = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        E[2, 2] = -1.0
    R = U @ E @ Vt
    s = float(np.trace(np.diag(D) @ E) / ((xs ** 2).sum() / len(src)))
    return s, R, mu_d - s * R @ mu_s


def read_frame(prefix: Path, flavour: str):
    """Decode one frame's files as the NOCS/SPD loaders do."""
    mask = S.decode_mask(cv2.imread(f"{prefix}_mask.png"))
    coord = S.decode_coord(cv2.imread(f"{prefix}_coord.png"))
    depth_img = cv2.imread(f"{prefix}_depth.png", cv2.IMREAD_UNCHANGED)
    meta = [line.split() for line in Path(f"{prefix}_meta.txt").read_text().splitlines()]
    return mask, coord, depth_img, meta


def check_frame_consistency(prefix: Path, flavour: str, K: np.ndarray, instances, min_pixels: int,
                            rot_tol_deg: float = 0.5, t_tol_m: float = 1e-3) -> int:
    """Mask box inside the projected GT cuboid; Umeyama(coord map, depth) reproduces the GT pose."""
    mask, coord, depth_img, meta = read_frame(prefix, flavour)
    depth_mm = S.decode_depth(depth_img)
    assert mask.max() == 255 and len(meta) == len(instances)
    checked = 0
    H, W = mask.shape
    vv, uu = np.mgrid[0:H, 0:W]
    for inst in instances:
        sel = mask == inst.inst_id
        if inst.visible_pixels == 0:
            assert not sel.any()
            continue
        assert sel.sum() == inst.visible_pixels
        ys, xs = np.nonzero(sel)
        assert list(inst.bbox) == [ys.min(), xs.min(), ys.max() + 1, xs.max() + 1]
        uv = projected_corners(inst.R, inst.t, inst.size, K)
        tol = 2.0
        assert xs.min() >= uv[:, 0].min() - tol and xs.max() <= uv[:, 0].max() + tol
        assert ys.min() >= uv[:, 1].min() - tol and ys.max() <= uv[:, 1].max() + tol
        if inst.class_id == 0:
            assert (coord[sel] == np.array([0, 0, 1], np.float32)).all()  # distractors: no NOCS (0 before z flip)
            continue
        valid = sel & (depth_mm > 0)
        if valid.sum() < min_pixels:
            continue
        z = depth_mm[valid].astype(np.float64) / 1000.0
        X = np.stack([(uu[valid] - K[0, 2]) / K[0, 0] * z, (vv[valid] - K[1, 2]) / K[1, 1] * z, z], -1)
        s, R, t = umeyama(coord[valid].astype(np.float64) - 0.5, X)
        assert rotation_angle_deg(R, inst.R) < rot_tol_deg, (prefix, inst.inst_id)
        assert np.linalg.norm(t - inst.t) < t_tol_m, (prefix, inst.inst_id, np.linalg.norm(t - inst.t))
        assert abs(s / inst.scale - 1.0) < 0.01
        checked += 1
    return checked


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    summaries = {
        "real_test": S.generate_dataset(root, "real", "test", 6, seed=5, frames_per_scene=3, **SMALL),
        "camera_test": S.generate_dataset(root, "camera", "test", 4, seed=5, **SMALL),
        "real_train": S.generate_dataset(root, "real", "train", 2, seed=5, frames_per_scene=2, **SMALL),
    }
    return root, summaries


# ---------------------------------------------------------------------------- encodings


def test_encodings_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    H, W = 12, 16
    coord = rng.uniform(0.01, 0.99, (H, W, 3)).astype(np.float32)
    coord[:3] = 0.0  # background rows
    img = S.encode_coord(coord)
    assert (img[:3] == 0).all()
    # z flip: channel 0 stores 1 - c_z; channel 2 stores c_x (OpenCV BGR order)
    assert np.abs(img[3:, :, 0].astype(float) - np.rint(255 * (1 - coord[3:, :, 2]))).max() == 0
    assert np.abs(img[3:, :, 2].astype(float) - np.rint(255 * coord[3:, :, 0])).max() == 0
    cv2.imwrite(str(tmp_path / "c.png"), img)
    back = S.decode_coord(cv2.imread(str(tmp_path / "c.png")))
    assert np.abs(back[3:] - coord[3:]).max() <= 0.5 / 255 + 1e-6

    mask = rng.integers(1, 7, (H, W)).astype(np.uint8)
    mask[0] = 255
    cv2.imwrite(str(tmp_path / "m.png"), S.encode_mask(mask))
    assert np.array_equal(cv2.imread(str(tmp_path / "m.png"))[:, :, 2], mask)

    depth = rng.uniform(0.2, 3.0, (H, W)).astype(np.float32)  # > 255 mm, so the high byte matters
    depth[0, 0] = 0.0
    mm = np.rint(depth.astype(np.float64) * 1000).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "dr.png"), S.encode_depth_real(depth))
    dr = cv2.imread(str(tmp_path / "dr.png"), cv2.IMREAD_UNCHANGED)
    assert dr.dtype == np.uint16 and dr.ndim == 2 and np.array_equal(S.decode_depth(dr), mm)
    cv2.imwrite(str(tmp_path / "dc.png"), S.encode_depth_camera(depth))
    dc = cv2.imread(str(tmp_path / "dc.png"), cv2.IMREAD_UNCHANGED)
    assert dc.dtype == np.uint8 and dc.shape == (H, W, 3) and (dc[..., 0] == 0).all()
    # the official formula, in OpenCV channel terms, with the numpy-2-safe cast first
    assert np.array_equal(dc[..., 1].astype(np.uint16) * 256 + dc[..., 2].astype(np.uint16), mm)
    assert np.array_equal(S.decode_depth(dc), mm)
    with pytest.raises(OverflowError):  # why the cast matters under numpy >= 2 (NEP 50)
        dc[..., 1] * 256


# ---------------------------------------------------------------------------- meshes and models


@pytest.mark.parametrize("kind", list(NOCS.classes) + list(S.DISTRACTOR_SYNSETS))
def test_models_closed_outward_and_plausible(kind):
    ranges = {  # metric extents (x, y, z) in metres: generous bounds around typical NOCS objects
        "bottle": ((0.04, 0.10), (0.15, 0.28), (0.04, 0.10)),
        "bowl": ((0.11, 0.19), (0.04, 0.09), (0.11, 0.19)),
        "camera": ((0.09, 0.16), (0.06, 0.11), (0.05, 0.11)),
        "can": ((0.05, 0.08), (0.09, 0.14), (0.05, 0.08)),
        "laptop": ((0.26, 0.37), (0.15, 0.30), (0.19, 0.36)),
        "mug": ((0.09, 0.15), (0.07, 0.12), (0.07, 0.10)),
    }
    sizes = []
    for i in range(6):
        m = S.build_model(0, "real", "train", kind, i)
        lo, hi = m.mesh.bbox()
        assert np.allclose(lo, -hi, atol=1e-12), "bbox must be centred at the origin"
        assert np.allclose(hi - lo, m.size)
        assert m.mesh.signed_volume() > 0  # outward faces
        assert m.scale == pytest.approx(np.linalg.norm(m.size))
        sizes.append(m.size)
        if kind in ranges:
            for ax, (a, b) in enumerate(ranges[kind]):
                assert a <= m.size[ax] <= b, (kind, i, ax, m.size)
        if kind in ("bottle", "bowl", "can"):  # solids of revolution about y
            r = np.hypot(m.mesh.vertices[:, 0], m.mesh.vertices[:, 2])
            assert m.size[0] == pytest.approx(m.size[2], rel=0.02) and r.max() <= 0.5 * m.size[0] * 1.001
        if kind == "mug":  # body on -x, handle along +x (the NOCS/SPD mug frame)
            hv = m.mesh.vertices[m.mesh.faces[m.mesh.parts == S.PART_HANDLE]].reshape(-1, 3)
            assert hv[:, 0].max() == pytest.approx(hi[0]) and hv[:, 0].min() > 0
            assert np.abs(hv[:, 2]).max() < 0.5 * m.size[2]
    assert np.std(np.array(sizes), axis=0).max() > 1e-3, "intra-class variation"


def test_rasteriser_against_closed_form_square():
    """A 2x2 m square at z = 2 facing the camera: coverage and depth are known in closed form."""
    K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
    sq = S.box((0.4, 0.3, 0.01), (0.0, 0.0, 2.0))
    ras = S.rasterize(sq.vertices[sq.faces], K, 64, 48)
    cover = (ras.tri >= 0).reshape(48, 64)
    # front face at z = 1.995: u = 100 x / 1.995 + 31.5 with |x| <= 0.2
    u = (np.arange(64) - 31.5) * 1.995 / 100
    v = (np.arange(48) - 23.5) * 1.995 / 100
    expect = (np.abs(v)[:, None] <= 0.15) & (np.abs(u)[None, :] <= 0.2)
    assert np.array_equal(cover, expect)
    assert np.allclose(1.0 / ras.inv_depth[ras.tri >= 0], 1.995)
    # back-face culling changes nothing for a closed, outward mesh
    ras2 = S.rasterize(sq.vertices[sq.faces], K, 64, 48, cull_backfaces=False)
    assert np.array_equal((ras2.tri >= 0).reshape(48, 64), cover) and np.allclose(ras2.inv_depth, ras.inv_depth)


def test_culling_does_not_change_a_scene():
    options = S.SceneOptions()
    K = S.flavour_intrinsics("real", 160, 120)
    pool = S.ModelPool(3, "real", "train", options.models_per_class)
    layout = S.sample_layout(S.scene_rng(3, "real", "train", 0), pool, options, 2, K, 160, 120)
    a = S.render_frame(layout, 1, K, 160, 120, options)
    b = S.render_frame(layout, 1, K, 160, 120, options, cull_backfaces=False)
    assert (a.mask != b.mask).mean() < 2e-3 and np.allclose(a.depth, b.depth, atol=1e-4)


# ---------------------------------------------------------------------------- camera acceptance

PARAMS_DEFAULTS = dict(frames_per_scene=2, models_per_class=16)  # params.yaml data.synthetic


def failing_cameras(layout: S.SceneLayout, K: np.ndarray, W: int, H: int) -> list[int]:
    """Frames whose camera breaks the views the generator promises: every object's bbox at least
    0.1 m in front of the camera (clear of the 0.02 m near plane), every projected bbox under 90 %
    of the image (SPD drops images with a box over 600 x 440 of 640 x 480), and the centre of at
    least one NOCS-category object inside the image."""
    bad = []
    for f, (R, t) in enumerate(layout.cameras):
        ok = False
        for o in layout.objects:
            corners = o.t_world + (o.R_world @ (0.5 * o.model.size[:, None] * S._BOX_SIGNS.T)).T
            p = corners @ R.T + t
            if (p[:, 2] <= 0.1).any():
                break
            uv = p[:, :2] / p[:, 2:3] * [K[0, 0], K[1, 1]]
            if np.ptp(uv[:, 0]) >= 0.9 * W or np.ptp(uv[:, 1]) >= 0.9 * H:
                break
        else:
            for o in layout.objects:
                c = R @ o.t_world + t
                u, v = c[0] / c[2] * K[0, 0] + K[0, 2], c[1] / c[2] * K[1, 1] + K[1, 2]
                ok |= o.model.class_id > 0 and c[2] > 0 and 0 <= u < W and 0 <= v < H
        if not ok:
            bad.append(f)
    return bad


def test_every_camera_passes_the_acceptance_test_at_the_defaults():
    # ~2 % of frames used to keep the last of 20 rejected cameras (cut-open objects, images SPD drops)
    options = S.SceneOptions(**PARAMS_DEFAULTS)
    bad = {}
    for flavour, split, n_scenes in [("real", "train", 300), ("camera", "train", 20)]:
        K = S.flavour_intrinsics(flavour)
        pool = S.ModelPool(0, flavour, split, options.models_per_class)
        for scene in range(n_scenes):
            layout = S.sample_layout(S.scene_rng(0, flavour, split, scene), pool, options,
                                     S._frames_per_scene(flavour, options), K, 640, 480)
            frames = failing_cameras(layout, K, 640, 480)
            if frames:
                bad[(flavour, scene)] = frames
    assert bad == {}


def test_short_camera_distances_give_valid_views_or_name_the_setting():
    from yopo.io import ConfigError

    options = S.SceneOptions(**PARAMS_DEFAULTS, camera_distance=(0.1, 0.3))  # valid, but often unsatisfiable
    K = S.flavour_intrinsics("real")
    pool = S.ModelPool(0, "real", "train", options.models_per_class)
    outcomes = []
    for scene in range(12):
        try:
            layout = S.sample_layout(S.scene_rng(0, "real", "train", scene), pool, options, 2, K, 640, 480)
        except ConfigError as exc:
            assert "data.synthetic.camera_distance" in str(exc)
            outcomes.append("error")
            continue
        assert failing_cameras(layout, K, 640, 480) == [], scene
        outcomes.append("ok")
    assert "ok" in outcomes  # not vacuous: some scenes do fit at these distances


# ---------------------------------------------------------------------------- in-memory exactness


def test_in_memory_maps_are_exact():
    fr = S.render_scene(11, "camera", "train", 0, 3, **SMALL)
    K = fr.K
    vv, uu = np.mgrid[0:fr.mask.shape[0], 0:fr.mask.shape[1]]
    n = 0
    for inst in fr.nocs_instances():
        sel = fr.mask == inst.inst_id
        if sel.sum() < 20:
            continue
        z = fr.depth[sel].astype(np.float64)
        X = np.stack([(uu[sel] - K[0, 2]) / K[0, 0] * z, (vv[sel] - K[1, 2]) / K[1, 1] * z, z], -1)
        s, R, t = umeyama(fr.coord[sel].astype(np.float64) - 0.5, X)
        assert rotation_angle_deg(R, inst.R) < 0.01 and np.linalg.norm(t - inst.t) < 2e-5
        assert s == pytest.approx(inst.scale, rel=1e-4)
        n += 1
    assert n > 0
    assert (fr.depth_foreground[fr.mask == 255] == 0).all() and (fr.depth_foreground[fr.mask != 255] > 0).all()
    assert (fr.depth > 0).mean() > 0.5  # table and wall give REAL-style full depth


# ---------------------------------------------------------------------------- layouts on disk


def test_real_layout_and_pickles(data_root):
    root, summaries = data_root
    s = summaries["real_test"]
    assert s["num_scenes"] == 2 and s["images_written"] == 6
    for k, f in [(1, 0), (1, 2), (2, 0), (2, 2)]:
        prefix = root / "Real" / "test" / f"scene_{k}" / f"{f:04d}"
        for suffix in ("color.png", "mask.png", "coord.png", "depth.png", "meta.txt"):
            assert Path(f"{prefix}_{suffix}").is_file()
        mask, coord, depth, meta = read_frame(prefix, "real")
        assert depth.dtype == np.uint16 and depth.ndim == 2
        assert cv2.imread(f"{prefix}_color.png").shape == (120, 160, 3)
        assert [int(m[0]) for m in meta] == list(range(1, len(meta) + 1))  # line k is instance k
        for inst_id, cls_id, name in meta:
            assert name.endswith("_norm") and 0 <= int(cls_id) <= 6
            assert name.startswith(NOCS.class_name(int(cls_id)) if int(cls_id) else "distractor_")
            size = np.loadtxt(root / "obj_models" / "real_test" / f"{name}.txt")
            v = np.array([list(map(float, ln.split()[1:])) for ln in
                          (root / "obj_models" / "real_test" / f"{name}.obj").read_text().splitlines() if ln.startswith("v ")])
            assert np.allclose(v.max(0) - v.min(0), size, atol=2e-6)  # metric mesh, txt = its tight bbox
        gts = safe_load_pickle(root / "gts" / "real_test" / f"results_real_test_scene_{k}_{f:04d}.pkl")
        assert set(gts) == {"gt_RTs", "image_path"} and gts["image_path"] == f"Real/test/scene_{k}/{f:04d}"
        res = safe_load_pickle(root / "results" / "nocs_results" / "real_test" / f"results_test_scene_{k}_{f:04d}.pkl")
        for key in ("gt_class_ids", "gt_bboxes", "gt_RTs", "gt_scales", "gt_handle_visibility", "image_path",
                    "image_id", "pred_class_ids", "pred_bboxes", "pred_scores", "pred_RTs", "pred_scales"):
            assert key in res
        assert np.array_equal(res["gt_RTs"], gts["gt_RTs"])
        # the GT list = visible non-distractor instances in ascending id (NOCS load_mask order)
        visible = [int(i) for i, c, _ in meta if int(c) > 0 and (mask == int(i)).any()]
        assert res["gt_class_ids"].tolist() == [int(meta[i - 1][1]) for i in visible]
        for j, inst_id in enumerate(visible):
            ys, xs = np.nonzero(mask == inst_id)
            assert res["gt_bboxes"][j].tolist() == [ys.min(), xs.min(), ys.max() + 1, xs.max() + 1]
            sR = res["gt_RTs"][j][:3, :3]
            s = np.cbrt(np.linalg.det(sR))
            name = meta[inst_id - 1][2]
            size = np.loadtxt(root / "obj_models" / "real_test" / f"{name}.txt")
            assert s == pytest.approx(np.linalg.norm(size), rel=1e-5)
            assert np.allclose(res["gt_scales"][j], size / np.linalg.norm(size), atol=1e-6)
            assert np.allclose(res["gt_RTs"][j][3], [0, 0, 0, 1])
    # train split: images and models, no GT pickles
    assert (root / "Real" / "train" / "scene_1" / "0001_color.png").is_file()
    assert not (root / "gts" / "real_train").exists()


def test_camera_layout_and_pickles(data_root):
    root, summaries = data_root
    assert summaries["camera_test"]["num_scenes"] == 1
    folder = root / "CAMERA" / "val" / "00000"
    valid_synsets = set(NOCS_SYNSETS.values()) | set(S.DISTRACTOR_SYNSETS.values())
    for f in range(4):
        prefix = folder / f"{f:04d}"
        mask, coord, depth, meta = read_frame(prefix, "camera")
        assert depth.dtype == np.uint8 and depth.shape == (120, 160, 3) and (depth[..., 0] == 0).all()
        assert (S.decode_depth(depth)[mask == 255] == 0).all()  # CAMERA depth: foreground only
        for inst_id, cls_id, synset, model_id in meta:
            assert synset in valid_synsets and len(model_id) == 32
            if int(cls_id):
                assert synset == NOCS_SYNSETS[NOCS.class_name(int(cls_id))]
            bbox = np.loadtxt(root / "obj_models" / "val" / synset / model_id / "bbox.txt")
            assert bbox.shape == (2, 3) and np.allclose(bbox[0], -bbox[1], atol=2e-6)
            assert np.linalg.norm(bbox[0] - bbox[1]) == pytest.approx(1.0, abs=1e-5)  # unit diagonal
        gts = safe_load_pickle(root / "gts" / "val" / f"results_val_00000_{f:04d}.pkl")
        for key in ("gt_class_ids", "gt_bboxes", "gt_scales", "gt_RTs", "obj_list", "image_id", "image_path",
                    "handle_visibility"):
            assert key in gts
        res = safe_load_pickle(root / "results" / "nocs_results" / "val" / f"results_val_00000_{f:04d}.pkl")
        assert np.array_equal(res["gt_RTs"], gts["gt_RTs"]) and gts["gt_bboxes"].dtype == np.int32
        ids = [int(i) for i, c, _, _ in meta if int(c) > 0 and (mask == int(i)).any()]
        for j, inst_id in enumerate(ids):
            synset, model_id = meta[inst_id - 1][2:]
            bbox = np.loadtxt(root / "obj_models" / "val" / synset / model_id / "bbox.txt")
            assert np.allclose(gts["gt_scales"][j], bbox[0] - bbox[1], atol=1e-5)  # NOCS gt_scales
    assert not (folder / "0004_color.png").exists()


@pytest.mark.parametrize("key,flavour,split", [("real_test", "real", "test"), ("camera_test", "camera", "test")])
def test_files_reproduce_the_gt_pose(data_root, key, flavour, split):
    root, _ = data_root
    K = S.flavour_intrinsics(flavour, 160, 120)
    checked = 0
    frames = [(0, f) for f in range(3)] + [(1, f) for f in range(3)] if flavour == "real" else [(0, f) for f in range(4)]
    for scene, f in frames:
        fr = S.render_scene(5, flavour, split, scene, f, frames_per_scene=3, **SMALL)
        folder = f"scene_{scene + 1}" if flavour == "real" else f"{scene:05d}"
        prefix = root / S._IMAGE_ROOT[(flavour, split)] / folder / f"{f:04d}"
        res = safe_load_pickle(root / S._NOCS_RESULTS_ROOT[(flavour, split)] /
                               (f"results_test_{folder}_{f:04d}.pkl" if flavour == "real" else f"results_val_{folder}_{f:04d}.pkl"))
        vis = fr.nocs_instances()
        assert np.allclose(res["gt_RTs"], np.array([i.sRT for i in vis]).reshape(-1, 4, 4))
        assert res["gt_handle_visibility"].tolist() == [i.handle_visible for i in vis]
        checked += check_frame_consistency(prefix, flavour, K, fr.instances, min_pixels=60)
    assert checked >= 3


def test_full_resolution_consistency(tmp_path):
    """The one 640x480 check: REAL intrinsics at native size, GT pose from the written files."""
    S.generate_dataset(tmp_path, "real", "test", 1, seed=21, frames_per_scene=1)
    fr = S.render_scene(21, "real", "test", 0, 0, frames_per_scene=1)
    K = S.flavour_intrinsics("real")
    assert np.allclose(K, np.array([[591.0125, 0, 322.525], [0, 590.16775, 244.11084], [0, 0, 1]]))
    n = check_frame_consistency(tmp_path / "Real" / "test" / "scene_1" / "0000", "real", K, fr.instances, min_pixels=200)
    assert n >= 1


# ---------------------------------------------------------------------------- mug handles


def _single_mug_layout(yaw: float, elevation_deg: float) -> tuple[S.SceneLayout, np.ndarray]:
    mug = S.build_model(0, "real", "test", "mug", 2)
    obj = S.PlacedObject(1, mug, rot_y(yaw), np.array([0.0, 0.5 * mug.size[1], 0.0]))
    el = math.radians(elevation_deg)
    eye = 0.45 * np.array([0.0, math.sin(el), math.cos(el)])  # camera on +z looking at the mug
    K = S.flavour_intrinsics("real", 160, 120)
    layout = S.SceneLayout([obj], [S.look_at(eye, np.array([0.0, 0.05, 0.0]))], np.ones(3) * 0.5, np.ones(3) * 0.4,
                           0, 10.0, np.ones(3) * 0.7, np.array([0.0, 0.0, 1.0]), -0.5, np.array([0.0, 1.0, 0.0]),
                           0.4, 0.6, 0.0)
    return layout, K


def test_handle_visibility_from_the_render():
    # R_y(yaw) e_x: yaw = 0 handle along +x (side view, fully visible); yaw = +90 deg handle along -z (away).
    side, K = _single_mug_layout(0.0, 15.0)
    away, _ = _single_mug_layout(0.5 * math.pi, 15.0)
    towards, _ = _single_mug_layout(-0.5 * math.pi, 15.0)
    opts = S.SceneOptions()
    g_side = S.render_frame(side, 0, K, 160, 120, opts).instances[0]
    g_away = S.render_frame(away, 0, K, 160, 120, opts).instances[0]
    g_towards = S.render_frame(towards, 0, K, 160, 120, opts).instances[0]
    assert g_side.handle_visible == 1 and g_side.handle_visible_fraction > 0.9
    assert g_towards.handle_visible == 1 and g_towards.handle_visible_fraction > 0.9
    assert g_away.handle_visible == 0 and g_away.handle_visible_fraction < opts.handle_visible_min_fraction
    # other classes default to 1 as NOCS does when no visibility is recorded
    fr = S.render_scene(2, "real", "test", 0, 0, **SMALL)
    assert all(i.handle_visible == 1 for i in fr.instances if i.class_id != NOCS.class_id("mug"))


def test_mugs_turned_away_point_their_handle_away_from_the_cameras():
    options = S.SceneOptions(handle_hidden_prob=1.0, min_objects=6, max_objects=6)
    K = S.flavour_intrinsics("real", 160, 120)
    n = 0
    for scene in range(6):
        pool = S.ModelPool(0, "real", "train", options.models_per_class)
        layout = S.sample_layout(S.scene_rng(0, "real", "train", scene), pool, options, 3, K, 160, 120)
        for o in layout.objects:
            if o.model.class_id == NOCS.class_id("mug"):
                # the handle axis R_world e_x points against the horizontal direction towards the cameras
                assert o.R_world[:, 0] @ layout.wall_normal < -0.98
                n += 1
        for R_cw, t_cw in layout.cameras:  # cameras stand on the wall normal's side of the objects
            eye = -R_cw.T @ t_cw
            assert eye @ layout.wall_normal > layout.wall_offset
    assert n > 0


def test_hidden_handles_occur_in_generated_scenes():
    hidden = total = 0
    for scene in range(16):
        fr = S.render_scene(1, "real", "test", scene, 0, **SMALL)
        for i in fr.nocs_instances():
            if i.class_id == NOCS.class_id("mug"):
                total += 1
                hidden += i.handle_visible == 0
    assert total >= 4 and 0 < hidden < total  # sometimes hidden, labelled from the render


# ---------------------------------------------------------------------------- determinism and atomicity


def _digest_tree(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and not p.name.startswith("synthetic_")}


def test_deterministic_from_the_seed(tmp_path):
    a = S.generate_dataset(tmp_path / "a", "camera", "test", 2, seed=9, **SMALL)
    S.generate_dataset(tmp_path / "b", "camera", "test", 2, seed=9, **SMALL)
    S.generate_dataset(tmp_path / "c", "camera", "test", 2, seed=10, **SMALL)
    da, db, dc = _digest_tree(tmp_path / "a"), _digest_tree(tmp_path / "b"), _digest_tree(tmp_path / "c")
    assert da == db and len(da) > 10
    assert da["CAMERA/val/00000/0000_color.png"] != dc.get("CAMERA/val/00000/0000_color.png")
    # the in-memory API renders what was written
    fr = S.render_scene(9, "camera", "test", 0, 1, **SMALL)
    assert np.array_equal(cv2.imread(str(tmp_path / "a/CAMERA/val/00000/0001_color.png"))[..., ::-1], fr.color)
    assert a["images_written"] == 2


def test_colour_noise_does_not_depend_on_earlier_renders():
    # The noise window used to start within the current noise tile, which grows after any image over
    # ~333K pixels: a fresh process is the only way to see a render as generate_dataset's first one.
    code = ("import sys; from yopo.data import synthetic as S\n"
            "a = S.render_scene(0, 'real', 'train', 1, 0, width=160, height=120).color\n"
            "S.render_scene(0, 'real', 'train', 0, 0, width=800, height=600)\n"
            "b = S.render_scene(0, 'real', 'train', 1, 0, width=160, height=120).color\n"
            "assert a.any() and (a == b).all(), int((a != b).any(-1).sum())\n")
    root = str(Path(__file__).resolve().parents[2])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1"}
    run = subprocess.run([sys.executable, "-c", code], cwd=root, env=env, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-2000:]


def test_depth_noise_reaches_real_depth_files_only(tmp_path):
    # documented behaviour (SceneOptions.depth_noise_mm): CAMERA depth is rendered, as in CAMERA25
    for noise in (0.0, 5.0):
        for flavour in ("real", "camera"):
            S.generate_dataset(tmp_path / f"n{noise}", flavour, "train", 1, seed=2, depth_noise_mm=noise, **SMALL)
    real = [cv2.imread(str(tmp_path / f"n{n}/Real/train/scene_1/0000_depth.png"), -1) for n in (0.0, 5.0)]
    cam = [(tmp_path / f"n{n}/CAMERA/train/00000/0000_depth.png").read_bytes() for n in (0.0, 5.0)]
    diff_mm = real[1].astype(float) - real[0].astype(float)
    assert 3.0 < diff_mm[real[0] > 0].std() < 7.0
    assert cam[0] == cam[1]


def test_frames_per_scene_does_not_rewrite_camera_scenes(tmp_path):
    # CAMERA folders hold 10 frames whatever frames_per_scene is, so their stamp must not depend on it
    S.generate_dataset(tmp_path, "camera", "train", 3, seed=1, frames_per_scene=2, **SMALL)
    before = _digest_tree(tmp_path)
    again = S.generate_dataset(tmp_path, "camera", "train", 3, seed=1, frames_per_scene=5, **SMALL)
    assert again["images_skipped"] == 3 and _digest_tree(tmp_path) == before


def test_scene_frames_match_single_renders_and_empty_request(tmp_path):
    frames = S.render_scene_frames(6, "real", "train", 1, frames_per_scene=3, **SMALL)
    assert len(frames) == 3
    for f, fr in enumerate(frames):
        single = S.render_scene(6, "real", "train", 1, f, frames_per_scene=3, **SMALL)
        assert np.array_equal(fr.color, single.color) and np.array_equal(fr.mask, single.mask)
    summary = S.generate_dataset(tmp_path, "real", "train", 0, **SMALL)
    assert summary["num_images"] == 0 and summary["num_scenes"] == 0


@pytest.mark.slow  # spawns worker processes (each imports torch through yopo.geometry)
def test_parallel_generation_is_byte_identical(tmp_path):
    S.generate_dataset(tmp_path / "d", "camera", "test", 12, seed=9, jobs=2, **SMALL)  # 2 scenes, 2 processes
    S.generate_dataset(tmp_path / "e", "camera", "test", 12, seed=9, **SMALL)
    assert _digest_tree(tmp_path / "d") == _digest_tree(tmp_path / "e") and len(_digest_tree(tmp_path / "d")) > 60


def test_rerun_skips_and_repairs(tmp_path):
    kw = dict(seed=4, frames_per_scene=2, **SMALL)
    S.generate_dataset(tmp_path, "real", "test", 4, **kw)
    before = _digest_tree(tmp_path)
    again = S.generate_dataset(tmp_path, "real", "test", 4, **kw)
    assert again["images_skipped"] == 4 and again["images_written"] == 0
    (tmp_path / "Real/test/scene_2/0001_mask.png").unlink()
    (tmp_path / "gts/real_test/results_real_test_scene_1_0000.pkl").unlink()
    repaired = S.generate_dataset(tmp_path, "real", "test", 4, **kw)
    assert repaired["images_written"] == 4 and _digest_tree(tmp_path) == before
    changed = S.generate_dataset(tmp_path, "real", "test", 4, **{**kw, "max_objects": 2})
    assert changed["images_written"] == 4  # different options: scenes rewritten, not skipped


def test_interrupted_scene_leaves_nothing_complete(tmp_path, monkeypatch):
    calls = {"n": 0}
    original = S._write_frame_files

    def failing(folder, frame_idx, frame, flavour, level):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return original(folder, frame_idx, frame, flavour, level)

    monkeypatch.setattr(S, "_write_frame_files", failing)
    with pytest.raises(KeyboardInterrupt):
        S.generate_dataset(tmp_path, "real", "test", 3, seed=1, frames_per_scene=3, **SMALL)
    scene_root = tmp_path / "Real" / "test"
    assert list(scene_root.iterdir()) == []  # no scene folder, no temporary leftovers
    assert not (tmp_path / "gts").exists()
    monkeypatch.setattr(S, "_write_frame_files", original)
    done = S.generate_dataset(tmp_path, "real", "test", 3, seed=1, frames_per_scene=3, **SMALL)
    assert done["images_written"] == 3 and len(list((scene_root / "scene_1").glob("*_color.png"))) == 3


def test_bad_arguments_name_the_value(tmp_path):
    from yopo.io import ConfigError

    with pytest.raises(ConfigError, match="flavour"):
        S.generate_dataset(tmp_path, "blender", "test", 1)
    with pytest.raises(ConfigError, match="split"):
        S.generate_dataset(tmp_path, "real", "val", 1)
    with pytest.raises(ConfigError, match="min_objects"):
        S.generate_dataset(tmp_path, "real", "test", 1, min_objects=5, max_objects=2)


def test_cli_synth(tmp_path, capsys):
    from yopo.cli import main

    rc = main(["synth", "--out", str(tmp_path), "--num", "2", "--seed", "3", "--flavour", "camera",
               "--split", "train", "--width", "96", "--height", "64", "--quiet"])
    assert rc == 0
    assert (tmp_path / "CAMERA" / "train" / "00000" / "0001_depth.png").is_file()
    assert '"images_written": 2' in capsys.readouterr().out
    assert main(["synth", "--out", str(tmp_path), "--num", "1", "--flavour", "real",
                 "--set", "data.synthetic.max_objects=99", "--quiet"]) == 2
