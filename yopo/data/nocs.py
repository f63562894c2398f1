"""Converters of the official NOCS layouts (CAMERA25, REAL275) into the annotation index.

The preparation follows SPD (mentian/object-deformnet ``preprocess/pose_data.py`` and
``shape_data.py``, see ``shared/reference/nocs_protocol.md`` §2.2) rule by rule:

* per image (``process_data``): mask = channel 2 (255 background), coord map BGR->RGB, /255,
  z <- 1 - z; keep ``meta.txt`` lines with ``cls_id != 0`` whose id is in the mask; skip the bad
  CAMERA-train mug ``b9be7cfe...``; box from the mask (x2, y2 exclusive); **reject the image** if
  any such box is wider than ``max_box_width`` (600) or taller than ``max_box_height`` (440);
  skip instances with fewer than ``min_depth_pixels`` (64) valid depth pixels; an image with
  no instance left is dropped;
* CAMERA train: pose by Umeyama similarity + RANSAC of (coord - 0.5) to the back-projected
  depth (128 iterations, 5-point samples, inlier threshold 0.1 x source diameter, early stop at
  99 % confidence, failure below 10 % inliers); an image with any failed alignment is dropped;
* REAL train: metric scale s = ||``*_norm.txt``||, pose by ``cv2.solvePnP`` between
  s (coord - 0.5) and the mask pixels (zero distortion); depth only for the 64-pixel filter;
* test splits (CAMERA val, REAL test): pose ``gt_RTs`` and ``gt_handle_visibility`` from the NOCS
  result pickles ``results/nocs_results/{val,real_test}/results_{val,test}_{scene}_{frame}.pkl``
  (``deformnet_eval.zip``), matched to each kept instance by same class and sum |box diff| <= 5 px;
  s = cbrt(det(sR)), R = sR / s;
* mug origin (``data.prepare.mug_convention``): ``spd`` (default) re-centres every mug onto
  its symmetry axis exactly as SPD's ``mug_meta.pkl`` (T <- T - s R T0, s <- s / s0, the six
  hand-coded CAMERA shifts, the rest from the model's extents), for train **and** test, so the
  model is trained and scored in one convention. We choose SPD's because the headline protocol
  (SPD/DMSR ``compute_mAP`` on SPD ``_label.pkl``) scores mugs in it, and because with the origin
  on the axis a handle-less mug really is symmetric about its own y axis. ``nocs`` keeps the
  original model origins (the NOCS ``gts`` convention);
* the broken CAMERA-val bottle mesh ``02876657/d3b53f56...`` (``broken_camera_val_mesh``):
  ``dmsr`` (default) drops the CAMERA-val images that contain it (DMSR's shorter CAMERA25
  list); ``spd`` keeps them and needs a readable mesh (SPD re-copied it from ShapeNetCore v1);
* metric size = s x 2 max|model points| per axis of the unit-diagonal model (z flipped for
  CAMERA models, mug-relabelled under ``spd``). We use the mesh vertices, SPD uses 1024
  farthest-point samples of the surface; the difference is sub-millimetre;
* depth decoding is numpy-2 safe (channels cast to uint16 before ``256 * G + R``);
* intrinsics: the REAL or CAMERA K, scaled to the colour image's size (:func:`yopo.categories.dataset_intrinsics`;
  the identity for the official 640 x 480 images, and right for a resized copy or for synthetic
  data rendered at another size, since the layout stores no K).

Choices where SPD is silent: training images get ``handle_visible = True`` (no source exists;
SPD's training labels carry none), so a training mug is asymmetric; a missing per-image file
skips the image and is counted (SPD's rule), while an unreadable or truncated file, a mask whose
size differs from the colour image, an unknown class id, a missing result pickle or an unmatched
test instance is a :class:`~yopo.io.DataError` naming the file.
"""

from __future__ import annotations

import hashlib
import logging
import os
import struct
import sys
from collections import Counter, defaultdict
from dataclasses import dataclass
from functools import partial
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Iterable

import cv2
import numpy as np

from ..categories import NOCS, NOCS_SYNSETS, dataset_intrinsics
from ..geometry.cuboids import projected_box
from ..io import DataError, safe_load_pickle
from .index import IndexBuilder, check_pose

log = logging.getLogger(__name__)

# SPD shape_data.py / pose_data.py: the CAMERA-train mug with an improper model, skipped everywhere.
BAD_TRAIN_MUG = "b9be7cfe653740eb7633a2dd89cec754"
# The CAMERA-val bottle mesh that crashes SPD's obj parser (SPD#24, #3; DMSR README: delete it).
BROKEN_VAL_BOTTLE = "d3b53f56b4a7b3b3c9f016d57db96408"
# SPD shape_data.py: hand-measured shifts (unit-diagonal model frame, z flipped) of six CAMERA mugs.
MUG_SPECIAL_SHIFTS: dict[str, tuple[float, float, float]] = {
    "3a7439cfaa9af51faf1af397e14a566d": (0.115, 0.0, 0.0),
    "5b0c679eb8a2156c4314179664d18101": (0.083, 0.0, -0.044),
    "649a51c711dc7f3b32e150233fdd42e9": (0.0, 0.0, -0.017),
    "bf2b5e941b43d030138af902bc222a59": (0.0534, 0.0, 0.0),
    "ca198dc3f7dc0cacec6338171298c66b": (0.120, 0.0, 0.0),
    "f42a9784d165ad2f5e723252788c3d6e": (0.117, 0.0, -0.026),
}
MUG_CLASS_ID = NOCS.class_id("mug")
DEPTH_INVALID = 32001  # SPD load_depth: this value means "no depth"
_FILE_SUFFIXES = ("color.png", "mask.png", "coord.png", "depth.png", "meta.txt")


@dataclass(frozen=True)
class NocsSource:
    """Where one (dataset, split) lives in the official layout and how its poses are made."""

    flavour: str  # "real" | "camera"
    subdir: str  # "Real/train", "CAMERA/val", ...
    models: str  # obj_models subfolder: "real_train", "val", ...
    pose_from: str  # "pnp" | "umeyama" | "pickle"
    results: str  # results/nocs_results subfolder for test splits ("real_test" | "val")
    results_prefix: str  # "results_test" | "results_val"

    def intrinsics(self, width: int, height: int) -> np.ndarray:
        """K of a ``width`` x ``height`` image of this dataset (:func:`~yopo.categories.dataset_intrinsics`).

        The layout stores no intrinsics, so the image size is the only record of a resized copy
        (or of synthetic data rendered at another size); official images are all 640 x 480, for
        which this is the dataset's K exactly.
        """
        return dataset_intrinsics(self.flavour, width, height)


def nocs_source(dataset: str, split: str) -> NocsSource:
    """The :class:`NocsSource` of ``dataset`` (real275, camera25, synthetic_real, synthetic_camera) and split."""
    flavour = {"real275": "real", "synthetic_real": "real", "camera25": "camera", "synthetic_camera": "camera"}.get(dataset)
    if flavour is None:
        raise DataError(f"dataset {dataset!r} is not a NOCS-format dataset")
    if split not in ("train", "test"):
        raise DataError(f"split {split!r} must be train or test")
    if flavour == "real":
        return NocsSource("real", f"Real/{split}", f"real_{split}", "pnp" if split == "train" else "pickle",
                          "real_test", "results_test")
    sub = "train" if split == "train" else "val"
    return NocsSource("camera", f"CAMERA/{sub}", sub, "umeyama" if split == "train" else "pickle", "val", "results_val")


# --------------------------------------------------------------------------- file readers


def png_header_size(path: str | os.PathLike) -> tuple[int, int]:
    """(width, height) from a PNG's IHDR, after checking it is complete (ends with IEND).

    A cheap check of a colour image that the converter does not need to decode: a truncated
    or non-PNG file raises :class:`DataError` naming it.
    """
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            head = fh.read(24)
            fh.seek(0, os.SEEK_END)
            n = fh.tell()
            fh.seek(max(0, n - 12))
            tail = fh.read(12)
    except FileNotFoundError:
        raise DataError(f"{path}: file not found") from None
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        raise DataError(f"{path}: not a PNG image")
    if tail[4:8] != b"IEND":
        raise DataError(f"{path}: truncated PNG (no IEND chunk at the end)")
    w, h = struct.unpack(">II", head[16:24])
    return int(w), int(h)


def _imread(path: str | os.PathLike, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    img = cv2.imread(str(path), flags)
    if img is None:
        raise DataError(f"{path}: unreadable or truncated image")
    return img


def decode_depth(raw: np.ndarray, path: str | os.PathLike = "<depth>") -> np.ndarray:
    """Depth in millimetres (uint16) from a NOCS ``_depth.png`` as read with IMREAD_UNCHANGED.

    REAL: one uint16 channel. CAMERA: 3 x uint8 (BGR order), depth = 256 G + R, computed in
    uint16 (numpy >= 2 raises OverflowError if the uint8 channel is multiplied by 256 first).
    SPD's invalid value 32001 becomes 0.
    """
    if raw.ndim == 2:
        depth = raw.astype(np.uint16)
    elif raw.ndim == 3 and raw.shape[2] >= 3:
        if raw.dtype != np.uint8:
            raise DataError(f"{path}: 3-channel depth must be 8-bit, got {raw.dtype}")
        depth = raw[:, :, 1].astype(np.uint16) * np.uint16(256) + raw[:, :, 2].astype(np.uint16)
    else:
        raise DataError(f"{path}: unexpected depth image shape {raw.shape}")
    depth = depth.copy()
    depth[depth == DEPTH_INVALID] = 0
    return depth


def load_depth(path: str | os.PathLike) -> np.ndarray:
    """:func:`decode_depth` of the file at ``path`` (millimetres, uint16, 0 = invalid)."""
    return decode_depth(_imread(path), path)


def load_mask(path: str | os.PathLike) -> np.ndarray:
    """Instance-id mask (int32 HxW): channel 2 of the OpenCV (BGR) image, or the only channel."""
    m = _imread(path)
    if m.ndim == 3:
        m = m[:, :, 2]
    return m.astype(np.int32)


def load_coord(path: str | os.PathLike) -> np.ndarray:
    """NOCS map (float32 HxWx3) in [0, 1]: BGR -> RGB, /255, z <- 1 - z (NOCS/SPD convention)."""
    c = _imread(path, cv2.IMREAD_COLOR)
    c = c[:, :, ::-1].astype(np.float32) / 255.0
    c[:, :, 2] = 1.0 - c[:, :, 2]
    return c


def read_meta(path: str | os.PathLike, num_classes: int = 6) -> list[tuple[int, int, str]]:
    """``meta.txt`` lines as (inst_id, cls_id, model_id); CAMERA lines have a synset before the model id.

    An unknown class id or a malformed line raises :class:`DataError` naming file and line.
    """
    path = Path(path)
    out = []
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DataError(f"{path}: file not found") from None
    for ln, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) not in (3, 4):
            raise DataError(f"{path}:{ln}: expected 'inst_id cls_id [synset] model', got {line!r}")
        try:
            inst, cls = int(parts[0]), int(parts[1])
        except ValueError:
            raise DataError(f"{path}:{ln}: instance and class ids must be integers, got {line!r}") from None
        if not 0 <= cls <= num_classes:
            raise DataError(f"{path}:{ln}: unknown class id {cls} (valid 0..{num_classes}, 0 = distractor)")
        out.append((inst, cls, parts[-1]))
    return out


def read_obj_vertices(path: str | os.PathLike) -> np.ndarray:
    """Vertices (V, 3) of a Wavefront .obj (only ``v`` lines are read)."""
    path = Path(path)
    verts = []
    try:
        with open(path, encoding="utf-8", errors="replace") as fh:
            for ln, line in enumerate(fh, 1):
                if line.startswith("v "):
                    p = line.split()
                    try:
                        verts.append((float(p[1]), float(p[2]), float(p[3])))
                    except (IndexError, ValueError):
                        raise DataError(f"{path}:{ln}: malformed vertex line {line.strip()!r}") from None
    except FileNotFoundError:
        raise DataError(f"{path}: model file not found") from None
    if not verts:
        raise DataError(f"{path}: no vertices in model")
    v = np.asarray(verts, dtype=np.float64)
    if not np.isfinite(v).all():
        raise DataError(f"{path}: non-finite vertex coordinates")
    return v


# --------------------------------------------------------------------------- models (SPD shape_data)


def mug_shift(points: np.ndarray) -> np.ndarray:
    """SPD's computed mug re-centring: shift x so that the body's axis (x centre of the cup without
    the handle, taken as wide as the cup is deep along z) passes through the origin."""
    shift_x = (points[:, 2].min() - points[:, 2].max()) / 2.0 - points[:, 0].min()
    return np.array([shift_x, 0.0, 0.0])


class ModelLibrary:
    """Unit-diagonal model extents and SPD mug meta (T0, s0) for one ``obj_models`` subset."""

    def __init__(self, root: Path, source: NocsSource, mug_convention: str) -> None:
        self.dir = Path(root) / "obj_models" / source.models
        self.flavour = source.flavour
        self.mug_convention = mug_convention
        self._cache: dict[str, tuple[np.ndarray, np.ndarray, float]] = {}
        self._real_scale: dict[str, float] = {}

    def real_scale(self, model: str) -> float:
        """Metric bbox diagonal ||``{model}.txt``|| of a REAL model (SPD ``scale_factors``)."""
        if model not in self._real_scale:
            p = self.dir / f"{model}.txt"
            try:
                dims = np.loadtxt(p, dtype=np.float64).reshape(-1)[:3]
            except (OSError, ValueError) as exc:
                raise DataError(f"{p}: cannot read metric model size ({exc})") from None
            s = float(np.linalg.norm(dims))
            if dims.size != 3 or not np.isfinite(dims).all() or np.any(dims <= 0):
                raise DataError(f"{p}: invalid metric size {dims.tolist()} (need three positive extents in metres)")
            self._real_scale[model] = s
        return self._real_scale[model]

    def _points(self, model: str, class_id: int) -> np.ndarray:
        if self.flavour == "camera":
            synset = NOCS_SYNSETS[NOCS.class_name(class_id)]
            pts = read_obj_vertices(self.dir / synset / model / "model.obj")
            return pts * np.array([1.0, 1.0, -1.0])  # SPD: flip z to the coord-map convention
        pts = read_obj_vertices(self.dir / f"{model}.obj")
        diag = float(np.linalg.norm(pts.max(0) - pts.min(0)))
        if abs(diag - 1.0) > 0.05:  # a metric mesh: normalise by the metric diagonal as SPD does
            pts = pts / self.real_scale(model)
        return pts

    def get(self, model: str, class_id: int) -> tuple[np.ndarray, np.ndarray, float]:
        """(extents (3,) of the unit-diagonal model after the mug relabel, T0 (3,), s0) for ``model``."""
        key = f"{class_id}/{model}"
        if key not in self._cache:
            pts = self._points(model, class_id)
            T0, s0 = np.zeros(3), 1.0
            if class_id == MUG_CLASS_ID and self.mug_convention == "spd":
                T0 = np.array(MUG_SPECIAL_SHIFTS[model]) if model in MUG_SPECIAL_SHIFTS else mug_shift(pts)
                shifted = pts + T0
                s0 = float(1.0 / np.linalg.norm(2.0 * np.abs(shifted).max(0)))
                pts = shifted * s0
            extents = 2.0 * np.abs(pts).max(0)
            self._cache[key] = (extents, T0, s0)
        return self._cache[key]


# --------------------------------------------------------------------------- pose estimation


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity dst ~ s R src + t (Umeyama 1991); returns (s, R, t), det R = +1."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    cs, cd = src - mu_s, dst - mu_d
    cov = cd.T @ cs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[-1] = -1.0
    R = (U * S) @ Vt
    var = cs.var(0).sum()
    s = float((D * S).sum() / var) if var > 0 else float("nan")
    t = mu_d - s * R @ mu_s
    return s, R, t


def similarity_ransac(
    src: np.ndarray,
    dst: np.ndarray,
    rng: np.random.Generator,
    iterations: int = 128,
    inlier_fraction: float = 0.1,
    confidence: float = 0.99,
    min_inlier_ratio: float = 0.1,
) -> tuple[float, np.ndarray, np.ndarray] | None:
    """NOCS/SPD ``estimateSimilarityTransform``: RANSAC over 5-point Umeyama fits, then a refit on the
    best inlier set. Inlier: residual < s x ``inlier_fraction`` x source diameter. None on failure."""
    n = len(src)
    if n < 5:
        return None
    diameter = 2.0 * np.linalg.norm(src - src.mean(0), axis=1).max()
    thr = diameter * inlier_fraction
    best_ratio, best_idx = 0.0, np.arange(n)
    for i in range(iterations):
        idx = rng.integers(0, n, size=5)
        s, R, t = umeyama(src[idx], dst[idx])
        if not np.isfinite(s):
            continue
        res = np.linalg.norm(dst - (s * src @ R.T + t), axis=1)
        inl = np.nonzero(res < s * thr)[0]
        ratio = len(inl) / n
        if ratio > best_ratio:
            best_ratio, best_idx = ratio, inl
        if 1.0 - (1.0 - best_ratio**5) ** i > confidence:
            break
    if best_ratio < min_inlier_ratio:
        return None
    s, R, t = umeyama(src[best_idx], dst[best_idx])
    if not (np.isfinite(s) and s > 0 and np.isfinite(R).all() and np.isfinite(t).all()):
        return None
    return s, R, t


def pnp_pose(obj_pts: np.ndarray, img_pts: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """SPD REAL-train pose: ``cv2.solvePnP`` (iterative, zero distortion); None on failure."""
    ok, rvec, tvec = cv2.solvePnP(obj_pts.astype(np.float64).reshape(-1, 1, 3),
                                  img_pts.astype(np.float64).reshape(-1, 1, 2), K, np.zeros((4, 1)))
    if not ok:
        return None
    R, _ = cv2.Rodrigues(rvec)
    t = tvec.reshape(3)
    if not (np.isfinite(R).all() and np.isfinite(t).all()) or t[2] <= 0:
        return None
    return R, t


# --------------------------------------------------------------------------- per-image processing


def list_frames(root: Path, source: NocsSource) -> list[str]:
    """Frame prefixes ``{subdir}/{scene}/{XXXX}`` (relative to root) in sorted order.

    A frame is any prefix with at least one of the five per-image files, so that a frame with a
    missing file is seen (and counted) rather than silently ignored.
    """
    base = root / source.subdir
    if not base.is_dir():
        raise DataError(f"{base}: split folder not found (expected the official layout, {source.subdir}/<scene>/XXXX_*)")
    frames = set()
    for scene in sorted(p for p in base.iterdir() if p.is_dir()):
        for f in scene.iterdir():
            name = f.name
            for suf in _FILE_SUFFIXES:
                if name.endswith("_" + suf):
                    frames.add(f"{source.subdir}/{scene.name}/{name[: -len(suf) - 1]}")
    if not frames:
        raise DataError(f"{base}: empty split (no XXXX_color.png / _meta.txt frames under any scene folder)")
    return sorted(frames)


def _mask_box(inst_mask: np.ndarray) -> tuple[int, int, int, int]:
    xs = np.nonzero(inst_mask.any(0))[0]
    ys = np.nonzero(inst_mask.any(1))[0]
    return int(xs[0]), int(ys[0]), int(xs[-1]) + 1, int(ys[-1]) + 1


def _frame_rng(frame: str, seed: int) -> np.random.Generator:
    h = hashlib.sha256(f"{seed}:{frame}".encode()).digest()
    return np.random.default_rng(int.from_bytes(h[:8], "little"))


def _results_pickle(root: Path, source: NocsSource, frame: str) -> Path:
    scene, fid = frame.split("/")[-2], frame.split("/")[-1]
    name = f"{source.results_prefix}_{scene}_{fid}.pkl"
    candidates = [root / "results" / "nocs_results" / source.results / name,
                  root.parent / "results" / "nocs_results" / source.results / name]
    for c in candidates:
        if c.is_file():
            return c
    raise DataError(f"{candidates[0]}: NOCS result pickle not found (test GT and mug handle visibility come from "
                    "results/nocs_results of SPD's deformnet_eval.zip)")


def process_frame(frame: str, root: Path, source: NocsSource, prep: dict[str, Any],
                  models: ModelLibrary, seed: int) -> dict[str, Any]:
    """Convert one frame. Returns {"status": "kept"|<drop reason>, "instances": [...], "counts": Counter, ...}."""
    counts: Counter = Counter()
    notes: Counter = Counter()
    base = root / frame
    paths = {suf: Path(f"{base}_{suf}") for suf in _FILE_SUFFIXES}
    missing = [str(p) for p in paths.values() if not p.is_file()]
    if missing:
        return {"status": "missing_files", "frame": frame, "detail": missing[0]}
    width, height = png_header_size(paths["color.png"])
    depth = load_depth(paths["depth.png"])
    mask = load_mask(paths["mask.png"])
    coord = load_coord(paths["coord.png"]) if source.pose_from != "pickle" else None
    for name, arr in (("mask.png", mask), ("depth.png", depth), ("coord.png", coord)):
        if arr is not None and arr.shape[:2] != (height, width):
            raise DataError(f"{paths[name]}: size {arr.shape[1]}x{arr.shape[0]} differs from the colour image "
                            f"{width}x{height}")
    meta = read_meta(paths["meta.txt"])
    ids = set(np.unique(mask).tolist())
    meta_ids = {m[0] for m in meta}
    if 255 in ids:
        ids.discard(255)
    elif 0 in ids and 0 not in meta_ids:  # SPD#6: some real_test masks use 0 as background
        ids.discard(0)
        notes["mask_background_0"] += 1
    for extra in sorted(ids - meta_ids):
        counts["mask_id_without_meta_line"] += 1
    kept = []
    for inst_id, cls_id, model in meta:
        if cls_id == 0:
            counts["distractor"] += 1
            continue
        if inst_id not in ids:
            counts["meta_line_not_visible"] += 1
            continue
        if model == BAD_TRAIN_MUG:
            counts["bad_training_mug_model"] += 1
            continue
        inst_mask = mask == inst_id
        box = _mask_box(inst_mask)
        if box[2] - box[0] > prep["max_box_width"] or box[3] - box[1] > prep["max_box_height"]:
            return {"status": "box_too_large", "frame": frame,
                    "detail": f"instance {inst_id} box {box[2] - box[0]}x{box[3] - box[1]}"}
        valid = inst_mask & (depth > 0)
        if int(valid.sum()) < prep["min_depth_pixels"]:
            counts["too_few_depth_pixels"] += 1
            continue
        kept.append({"instance_id": inst_id, "class_id": cls_id, "model_id": model, "mask": inst_mask,
                     "valid": valid, "box": box})
    if not kept:
        return {"status": "no_valid_instance", "frame": frame, "counts": counts, "notes": notes}
    if source.flavour == "camera" and source.pose_from == "pickle" and prep["broken_camera_val_mesh"] == "dmsr":
        if any(k["model_id"] == BROKEN_VAL_BOTTLE for k in kept):
            return {"status": "broken_val_bottle_mesh", "frame": frame, "counts": counts, "notes": notes}

    # The size of the colour image decides K, for PnP, the Umeyama back-projection, the projected box and the
    # index alike (the dataset K alone would mislabel a resized copy or a smaller synthetic render).
    K = source.intrinsics(width, height)
    if source.pose_from == "pickle":
        pkl_path = _results_pickle(root, source, frame)
        poses = _test_poses(pkl_path, kept, notes)
    else:
        poses = []
        rng = _frame_rng(frame, seed)
        for k in kept:
            if source.pose_from == "umeyama":
                vs, us = np.nonzero(k["valid"])
                z = depth[vs, us].astype(np.float64) / 1000.0
                dst = np.stack(((us - K[0, 2]) * z / K[0, 0], (vs - K[1, 2]) * z / K[1, 1], z), axis=1)
                src = coord[vs, us].astype(np.float64) - 0.5
                res = similarity_ransac(src, dst, rng, prep["ransac_iterations"], prep["ransac_inlier_fraction"])
                if res is None:
                    return {"status": "alignment_failed", "frame": frame,
                            "detail": f"instance {k['instance_id']}: Umeyama/RANSAC below 10 % inliers",
                            "counts": counts, "notes": notes}
                poses.append(res)
            else:
                s = models.real_scale(k["model_id"])
                vs, us = np.nonzero(k["mask"])
                obj = s * (coord[vs, us].astype(np.float64) - 0.5)
                img = np.stack((us, vs), axis=1).astype(np.float64)
                res = pnp_pose(obj, img, K)
                if res is None:
                    return {"status": "alignment_failed", "frame": frame,
                            "detail": f"instance {k['instance_id']}: PnP failed or put the object behind the camera",
                            "counts": counts, "notes": notes}
                poses.append((s, res[0], res[1]))
    instances = []
    for k, pose in zip(kept, poses):
        s, R, t = pose[:3]
        hv = pose[3] if len(pose) > 3 else True  # training images: no handle-visibility source
        extents, T0, s0 = models.get(k["model_id"], k["class_id"])
        if k["class_id"] == MUG_CLASS_ID and prep["mug_convention"] == "spd":
            t = t - s * R @ T0
            s = s / s0
        size = s * extents
        where = f"{base}: instance {k['instance_id']}"
        check_pose(np.asarray(R, float), np.asarray(t, float), size, where)
        try:
            box_projected = projected_box(R, t, size, K) + 0.5
        except ValueError as exc:  # the whole cuboid behind the camera: the label's pose is wrong
            pose_file = pkl_path if source.pose_from == "pickle" else paths["coord.png"]
            raise DataError(f"{where} (pose from {pose_file}): {exc}") from exc
        instances.append({
            "class_id": k["class_id"], "instance_id": k["instance_id"], "model_id": k["model_id"],
            "R": R, "t": t, "size": size,
            "symmetric": NOCS.is_symmetric(k["class_id"], hv), "handle_visible": bool(hv),
            "box_direct": np.array(k["box"], dtype=np.float64),
            # pixel-edge convention like the mask box: continuous projection + 0.5 (see yopo.data.index)
            "box_projected": box_projected,
        })
    return {"status": "kept", "frame": frame, "width": width, "height": height, "K": K,
            "instances": instances, "counts": counts, "notes": notes}


def _test_poses(pkl_path: Path, kept: list[dict], notes: Counter) -> list[tuple[float, np.ndarray, np.ndarray, bool]]:
    """SPD ``annotate_test_data``: match kept instances to the pickle's GT by class and box, copy sRT and
    handle visibility; s = cbrt(det(sR)), R = sR / s."""
    data = safe_load_pickle(pkl_path)
    if not isinstance(data, dict):
        raise DataError(f"{pkl_path}: expected a dict, got {type(data).__name__}")
    for key in ("gt_class_ids", "gt_bboxes", "gt_RTs"):
        if key not in data:
            raise DataError(f"{pkl_path}: key {key!r} missing (is this a gts/ pickle? use results/nocs_results)")
    cls = np.asarray(data["gt_class_ids"]).reshape(-1)
    boxes = np.asarray(data["gt_bboxes"]).reshape(-1, 4)
    RTs = np.asarray(data["gt_RTs"], dtype=np.float64).reshape(-1, 4, 4)
    if "gt_handle_visibility" in data:
        hvis = np.asarray(data["gt_handle_visibility"]).reshape(-1)
    else:
        hvis = np.ones(len(cls))
        notes["handle_visibility_missing"] += 1
    used: list[int] = []
    out = []
    for k in kept:
        x1, y1, x2, y2 = k["box"]
        yxyx = np.array([y1, x1, y2, x2])
        match = -1
        for j in range(len(cls)):
            if int(cls[j]) != k["class_id"] or np.abs(yxyx - boxes[j]).sum() > 5:
                continue
            match = j
            break
        if match < 0:
            raise DataError(f"{pkl_path}: no GT entry of class {k['class_id']} within 5 px of the mask box "
                            f"{[int(v) for v in yxyx]} (instance {k['instance_id']})")
        if match in used:
            raise DataError(f"{pkl_path}: GT entry {match} matched twice (instance {k['instance_id']})")
        used.append(match)
        sR = RTs[match, :3, :3]
        det = float(np.linalg.det(sR)) if np.isfinite(sR).all() else float("nan")
        if not np.isfinite(det) or det <= 0:
            raise DataError(f"{pkl_path}: gt_RTs[{match}] has det(sR) = {det} (NaN or not a proper scaled rotation)")
        s = float(np.cbrt(det))
        R = sR / s
        if abs(np.linalg.det(R) - 1) > 1e-3 or np.abs(R.T @ R - np.eye(3)).max() > 1e-3:
            raise DataError(f"{pkl_path}: gt_RTs[{match}] is not s x a rotation (anisotropic or sheared)")
        out.append((s, R, RTs[match, :3, 3].copy(), bool(hvis[match])))
    return out


# --------------------------------------------------------------------------- driver


def _default_prepare(prep: dict[str, Any] | None) -> dict[str, Any]:
    d = {"max_box_width": 600, "max_box_height": 440, "min_depth_pixels": 64, "mug_convention": "spd",
         "broken_camera_val_mesh": "dmsr", "ransac_iterations": 128, "ransac_inlier_fraction": 0.1}
    d.update(prep or {})
    return d


def _add_nocs_image(builder: IndexBuilder, r: dict[str, Any]) -> None:
    builder.add_image(r["frame"], r["frame"] + "_color.png", r["K"], r["width"], r["height"], r["instances"],
                      mask=r["frame"] + "_mask.png", depth=r["frame"] + "_depth.png")


def summarise(results: Iterable[dict[str, Any]], builder: IndexBuilder, n_examples: int = 10,
              add: Any = _add_nocs_image) -> dict[str, Any]:
    """Feed per-frame results into ``builder`` (via ``add(builder, result)``) and build the report
    (counts and example frames per reason)."""
    dropped_images: Counter = Counter()
    dropped_inst: Counter = Counter()
    notes: Counter = Counter()
    examples: dict[str, list[str]] = defaultdict(list)
    found = 0
    for r in results:
        found += 1
        dropped_inst.update(r.get("counts", {}))
        notes.update(r.get("notes", {}))
        if r["status"] != "kept":
            dropped_images[r["status"]] += 1
            if len(examples[r["status"]]) < n_examples:
                examples[r["status"]].append(r["frame"] + (f" ({r['detail']})" if r.get("detail") else ""))
            continue
        add(builder, r)
    return {
        "dataset": builder.dataset,
        "split": builder.split,
        "images_found": found,
        "images_kept": len(builder),
        "instances_kept": builder.num_instances,
        "images_dropped": dict(sorted(dropped_images.items())),
        "instances_dropped": dict(sorted(dropped_inst.items())),
        "notes": dict(sorted(notes.items())),
        "examples": dict(examples),
    }


def _progress(it: Iterable, total: int, desc: str) -> Iterable:
    try:
        from tqdm import tqdm

        return tqdm(it, total=total, desc=desc, file=sys.stderr, mininterval=5.0, unit="img")
    except ImportError:  # pragma: no cover
        return it


def prepare_nocs(dataset: str, split: str, root: str | os.PathLike, out: str | os.PathLike,
                 prepare_params: dict[str, Any] | None = None, seed: int = 0, workers: int = 1,
                 progress: bool = True) -> dict[str, Any]:
    """Convert ``dataset`` (real275 | camera25 | synthetic_real | synthetic_camera) ``split`` under ``root``
    into an index folder ``out`` (written atomically, with ``report.json``). Returns the report."""
    root = Path(root)
    prep = _default_prepare(prepare_params)
    source = nocs_source(dataset, split)
    frames = list_frames(root, source)
    models = ModelLibrary(root, source, prep["mug_convention"])
    settings = {k: prep[k] for k in sorted(prep)} | {"seed": seed, "pose_from": source.pose_from,
                                                      "source": source.subdir}
    builder = IndexBuilder(dataset, split, "nocs", str(root), settings)
    fn = partial(process_frame, root=root, source=source, prep=prep, models=models, seed=seed)
    desc = f"prepare {dataset}/{split}"
    if workers > 1:
        with get_context("spawn" if sys.platform == "darwin" else "fork").Pool(workers) as pool:
            it = pool.imap(fn, frames, chunksize=16)
            report = summarise(_progress(it, len(frames), desc) if progress else it, builder)
    else:
        it = map(fn, frames)
        report = summarise(_progress(it, len(frames), desc) if progress else it, builder)
    report["settings"] = settings
    if len(builder) == 0:
        raise DataError(f"{root / source.subdir}: no image kept out of {report['images_found']} "
                        f"(dropped: {report['images_dropped']}); nothing written to {out}")
    builder.write(out, report)
    return report
