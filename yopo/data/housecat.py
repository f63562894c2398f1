"""Converter of HouseCat6D (CVPR'24) into the annotation index.

Layout (Junggy/HouseCat6D toolbox; ``shared/reference/nocs_protocol.md`` §5)::

    ROOT/scene01 .. scene34/            train split   (folders matching ``scene<digits>``)
    ROOT/test_scene1 .. test_scene5/    test split    (``test_scene<digits>``); val_scene* is ignored
      rgb/{:06d}.png                    1096 x 852 colour
      depth/{:06d}.png                  uint16 millimetres
      instance/{:06d}.png               instance id in channel 2
      labels/{:06d}_label.pkl           class_ids (1..10), instance_ids, bboxes [y1,x1,y2,x2],
                                        rotations (3x3), translations (m), gt_scales (metric size, m)
      intrinsics.txt                    3x3 K, **per scene**
      meta.txt                          inst_id cls_id class-name (model name)

Labels are already metric [R | t] in the OpenCV frame, so no alignment is needed. Rules: a
training instance is kept if its id is in the instance mask and it has at least
``min_depth_pixels`` valid depth pixels (the NOCS rule; the 600x440 box rejection is a CAMERA
rendering-error rule and is not applied to 1096x852 images), and the direct box is recomputed
from the mask. The test split keeps **every** labelled instance and every frame, as the
toolbox's evaluation does (its test loader hands all of ``_label.pkl`` to
``compute_independent_mAP``; the visibility test there only decides which objects its baseline
predicts): an object hidden from the mask is still a ground truth the detector misses, and
dropping it would raise the IoU mAPs. Such an instance takes the projected box, clipped to the
image, as its direct box, and is counted in the report's ``notes``. Classes 1..10 in
HouseCat6D order; symmetric: bottle, can, glass; handle visibility is 1 (as in its evaluation).
A rotation within 1e-2 of orthonormal is re-orthonormalised by SVD (counted in the report);
a worse one, a reflection (det <= 0, also a nearly orthonormal one), a NaN, an unknown class or
a label/mask mismatch is a DataError naming the file.
"""

from __future__ import annotations

import os
import re
import sys
from collections import Counter
from functools import partial
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from ..categories import HOUSECAT
from ..geometry.cuboids import projected_box
from ..io import DataError, safe_load_pickle
from .index import IndexBuilder, check_pose
from .nocs import _mask_box, _progress, load_depth, load_mask, png_header_size, summarise

IMAGE_SIZE = (1096, 852)
_SPLIT_PATTERN = {"train": re.compile(r"^scene\d+$"), "test": re.compile(r"^test_scene\d+$")}


def read_intrinsics(path: Path) -> np.ndarray:
    """3x3 K from a scene's ``intrinsics.txt`` (9 numbers)."""
    try:
        K = np.loadtxt(path, dtype=np.float64).reshape(3, 3)
    except (OSError, ValueError) as exc:
        raise DataError(f"{path}: cannot read a 3x3 intrinsics matrix ({exc})") from None
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1) > 1e-6:
        raise DataError(f"{path}: invalid intrinsics {K.tolist()}")
    return K


def read_housecat_meta(path: Path) -> dict[int, str]:
    """instance id -> model name from ``meta.txt`` (empty if the file is absent)."""
    out: dict[int, str] = {}
    if not path.is_file():
        return out
    for ln, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        p = line.split()
        if not p:
            continue
        if len(p) < 3:
            raise DataError(f"{path}:{ln}: expected 'inst_id cls_id name', got {line!r}")
        try:
            out[int(p[0])] = p[2]
        except ValueError:
            raise DataError(f"{path}:{ln}: instance id must be an integer, got {line!r}") from None
    return out


def list_housecat_frames(root: Path, split: str) -> list[str]:
    """Frame keys ``{scene}/{:06d}`` of a split (from rgb/ and labels/ so missing files are seen)."""
    if split not in _SPLIT_PATTERN:
        raise DataError(f"split {split!r} must be train or test")
    if not root.is_dir():
        raise DataError(f"{root}: HouseCat6D root not found")
    scenes = sorted(p for p in root.iterdir() if p.is_dir() and _SPLIT_PATTERN[split].match(p.name))
    frames = set()
    for sc in scenes:
        for sub, suf in (("rgb", ".png"), ("labels", "_label.pkl")):
            d = sc / sub
            if d.is_dir():
                frames.update(f"{sc.name}/{f.name[: -len(suf)]}" for f in d.iterdir() if f.name.endswith(suf))
    if not frames:
        raise DataError(f"{root}: empty split {split!r} (no {'scene*' if split == 'train' else 'test_scene*'}/rgb frames)")
    return sorted(frames)


def _orthonormal(R: np.ndarray, where: str, notes: Counter) -> np.ndarray:
    """``R``, re-orthonormalised by SVD when within 1e-2 of orthonormal (counted in ``notes``).

    A reflection (det <= 0) is refused first: the SVD with det forced to +1 would turn a slightly
    noisy mirrored label into a proper rotation that has nothing to do with the object's pose.
    """
    if not np.isfinite(R).all():
        raise DataError(f"{where}: rotation contains NaN/inf")
    det = float(np.linalg.det(R))
    if det <= 0:
        raise DataError(f"{where}: rotation has determinant {det:.3f} (a reflection, not a rotation)")
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > 1e-3 and err <= 1e-2:
        U, _, Vt = np.linalg.svd(R)
        R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
        notes["rotation_reorthonormalised"] += 1
    return R


def process_housecat_frame(frame: str, root: Path, prep: dict[str, Any], intrinsics: dict[str, np.ndarray],
                           metas: dict[str, dict[int, str]], keep_all: bool = False) -> dict[str, Any]:
    """One frame's index entry; ``keep_all`` (the test split) keeps the instances that the
    visibility rules would drop, and a frame without any instance."""
    counts: Counter = Counter()
    notes: Counter = Counter()
    scene, fid = frame.split("/")
    sc = root / scene
    paths = {"rgb": sc / "rgb" / f"{fid}.png", "depth": sc / "depth" / f"{fid}.png",
             "instance": sc / "instance" / f"{fid}.png", "label": sc / "labels" / f"{fid}_label.pkl"}
    missing = [str(p) for p in paths.values() if not p.is_file()]
    if missing:
        return {"status": "missing_files", "frame": frame, "detail": missing[0]}
    width, height = png_header_size(paths["rgb"])
    depth = load_depth(paths["depth"])
    mask = load_mask(paths["instance"])
    for name in ("depth", "instance"):
        arr = depth if name == "depth" else mask
        if arr.shape != (height, width):
            raise DataError(f"{paths[name]}: size {arr.shape[1]}x{arr.shape[0]} differs from rgb {width}x{height}")
    label = safe_load_pickle(paths["label"])
    lp = paths["label"]
    for key in ("class_ids", "instance_ids", "rotations", "translations", "gt_scales"):
        if not isinstance(label, dict) or key not in label:
            raise DataError(f"{lp}: key {key!r} missing")
    cls = np.asarray(label["class_ids"]).reshape(-1).astype(int)
    ids = np.asarray(label["instance_ids"]).reshape(-1).astype(int)
    Rs = np.asarray(label["rotations"], dtype=np.float64).reshape(-1, 3, 3)
    ts = np.asarray(label["translations"], dtype=np.float64).reshape(-1, 3)
    sizes = np.asarray(label["gt_scales"], dtype=np.float64).reshape(-1, 3)
    if not (len(cls) == len(ids) == len(Rs) == len(ts) == len(sizes)):
        raise DataError(f"{lp}: label arrays have different lengths (class_ids {len(cls)}, instance_ids {len(ids)}, "
                        f"rotations {len(Rs)}, translations {len(ts)}, gt_scales {len(sizes)})")
    K = intrinsics[scene]
    present = set(np.unique(mask).tolist())
    instances = []
    for k in range(len(cls)):
        where = f"{lp}: instance {ids[k]}"
        if not 1 <= cls[k] <= HOUSECAT.num_classes:
            raise DataError(f"{where}: unknown class id {cls[k]} (HouseCat6D has 1..{HOUSECAT.num_classes})")
        inst_mask = mask == ids[k]
        unseen = None
        if ids[k] not in present:
            unseen = "not_in_mask"
        elif int((inst_mask & (depth > 0)).sum()) < prep["min_depth_pixels"]:
            unseen = "too_few_depth_pixels"
        if unseen is not None and not keep_all:
            counts[unseen] += 1
            continue
        R = _orthonormal(Rs[k], where, notes)
        check_pose(R, ts[k], sizes[k], where)
        try:
            box_projected = projected_box(R, ts[k], sizes[k], K) + 0.5
        except ValueError as exc:  # the whole cuboid behind the camera: the label's pose is wrong
            raise DataError(f"{where}: {exc}") from exc
        if unseen is None:
            box = np.array(_mask_box(inst_mask), dtype=np.float64)
        else:
            notes[f"test_ground_truth_kept_{unseen}"] += 1
            box = np.clip(box_projected, 0.0, [width, height, width, height])
        instances.append({
            "class_id": int(cls[k]), "instance_id": int(ids[k]),
            "model_id": metas[scene].get(int(ids[k]), HOUSECAT.class_name(int(cls[k]))),
            "R": R, "t": ts[k], "size": sizes[k], "symmetric": HOUSECAT.is_symmetric(int(cls[k])),
            "handle_visible": True, "box_direct": box, "box_projected": box_projected,
        })
    if not instances and not keep_all:
        return {"status": "no_valid_instance", "frame": frame, "counts": counts, "notes": notes}
    return {"status": "kept", "frame": frame, "width": width, "height": height, "K": K, "instances": instances,
            "counts": counts, "notes": notes, "paths": {k: str(v.relative_to(root)) for k, v in paths.items()}}


def prepare_housecat(split: str, root: str | os.PathLike, out: str | os.PathLike,
                     prepare_params: dict[str, Any] | None = None, workers: int = 1,
                     progress: bool = True) -> dict[str, Any]:
    """Convert HouseCat6D ``split`` under ``root`` into the index folder ``out``; returns the report."""
    root = Path(root)
    prep = {"min_depth_pixels": 64} | dict(prepare_params or {})
    frames = list_housecat_frames(root, split)
    scenes = sorted({f.split("/")[0] for f in frames})
    intrinsics = {s: read_intrinsics(root / s / "intrinsics.txt") for s in scenes}
    metas = {s: read_housecat_meta(root / s / "meta.txt") for s in scenes}
    fn = partial(process_housecat_frame, root=root, prep=prep, intrinsics=intrinsics, metas=metas,
                 keep_all=split == "test")
    builder = IndexBuilder("housecat6d", split, "housecat", str(root), {"min_depth_pixels": prep["min_depth_pixels"]})
    desc = f"prepare housecat6d/{split}"
    if workers > 1:
        with get_context("fork" if sys.platform != "darwin" else "spawn").Pool(workers) as pool:
            it = pool.imap(fn, frames, chunksize=8)
            report = summarise(_progress(it, len(frames), desc) if progress else it, builder, add=_add_image)
    else:
        it = map(fn, frames)
        report = summarise(_progress(it, len(frames), desc) if progress else it, builder, add=_add_image)
    report["settings"] = builder.settings
    if len(builder) == 0:
        raise DataError(f"{root}: no image kept out of {report['images_found']} (dropped: {report['images_dropped']})")
    builder.write(out, report)
    return report


def _add_image(builder: IndexBuilder, r: dict[str, Any]) -> None:
    p = r["paths"]
    builder.add_image(r["frame"], p["rgb"], r["K"], r["width"], r["height"], r["instances"],
                      mask=p["instance"], depth=p["depth"])
