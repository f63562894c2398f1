"""Cuboid visualisation: predicted (red) and GT (green) 3D boxes with their axes, as PNGs.

As in the paper's qualitative figure, every instance is drawn as the 12 edges of its posed
metric cuboid projected with the camera intrinsics, plus its object axes (x red, y green,
z blue, half the box extent long). Predictions below a score threshold are not drawn.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from .categories import NOCS, CategorySet
from .geometry.cuboids import CUBOID_EDGES, cuboid_corners, transform_points
from .io import DataError, write_bytes_atomic

PRED_COLOR = (0, 0, 255)  # BGR red: predictions (the paper's figures draw predictions in red)
GT_COLOR = (0, 200, 0)  # BGR green: ground truth
AXIS_COLORS = ((0, 0, 255), (0, 255, 0), (255, 0, 0))  # x, y, z in BGR


def index_intrinsics(records: Sequence[Mapping[str, Any]], index_dir: str | Path) -> list[dict[str, Any]]:
    """``records`` with ``K`` (3x3) of each image from the annotation index ``index_dir``.

    For result files without K (community pickles; ``yopo predict``'s ``.npz`` stores each image's
    K), the test index the predictions were made on gives each image its camera (CAMERA25,
    HouseCat6D and resized synthetic sets are not REAL's 640x480); it replaces a stored K. An
    image that the index lacks raises :class:`DataError` naming both.
    """
    from .data.index import load_index

    index = load_index(index_dir)
    Ks = dict(zip((str(im["image_id"]) for im in index.images), index.arrays["K"]))
    out = []
    for rec in records:
        K = Ks.get(str(rec["image_id"]))
        if K is None:
            raise DataError(f"{index_dir}: image {rec['image_id']!r} of the predictions is not in this index")
        out.append({**rec, "K": np.asarray(K, dtype=np.float64)})
    return out


def _project(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    uvw = points @ K.T
    return uvw[..., :2] / uvw[..., 2:3]


def draw_cuboid(image: np.ndarray, R: np.ndarray, t: np.ndarray, size: np.ndarray, K: np.ndarray,
                color: tuple[int, int, int], thickness: int = 2, axes: bool = True) -> np.ndarray:
    """Draw one posed cuboid (R, t in the OpenCV camera frame, metres) onto ``image`` in place."""
    import cv2

    uv = _drawable(transform_points(cuboid_corners(np.asarray(size, dtype=np.float64)), R, t), K)
    if uv is None:
        return image
    for a, b in CUBOID_EDGES:
        cv2.line(image, tuple(map(int, uv[a])), tuple(map(int, uv[b])), color, thickness, cv2.LINE_AA)
    if axes:
        ends = np.concatenate([np.zeros((1, 3)), np.diag(np.asarray(size, dtype=np.float64) / 2)])
        p = _drawable(ends @ np.asarray(R).T + np.asarray(t), K)
        if p is not None:
            for k in range(3):
                cv2.line(image, tuple(map(int, p[0])), tuple(map(int, p[k + 1])), AXIS_COLORS[k], thickness, cv2.LINE_AA)
    return image


def _drawable(points: np.ndarray, K: np.ndarray) -> np.ndarray | None:
    """Integer pixels of camera-frame ``points``, or None where a line through them cannot be drawn:
    a point behind or at the camera, or a projection that is not finite or beyond cv2's int range
    (an unbounded prediction far off the image, e.g. t = 1e9 m, made cv2.line raise)."""
    if np.any(points[:, 2] <= 1e-3):
        return None
    uv = _project(points, K)
    if not np.all(np.isfinite(uv)) or np.abs(uv).max() > 1e5:
        return None
    return np.round(uv).astype(np.int64)


def draw_record(image: np.ndarray, record: Mapping[str, Any], K: np.ndarray, score_threshold: float = 0.3,
                categories: CategorySet = NOCS, labels: bool = True) -> np.ndarray:
    """A copy of ``image`` with the record's GT (green) and predictions above threshold (red)."""
    import cv2

    out = np.ascontiguousarray(image.copy())
    for R, t, s in zip(record["gt_R"], record["gt_t"], record["gt_size"]):
        draw_cuboid(out, R, t, s, K, GT_COLOR)
    keep = np.asarray(record["pred_scores"]) >= score_threshold
    for c, sc, R, t, s in zip(np.asarray(record["pred_class_ids"])[keep], np.asarray(record["pred_scores"])[keep],
                              np.asarray(record["pred_R"])[keep], np.asarray(record["pred_t"])[keep],
                              np.asarray(record["pred_size"])[keep]):
        draw_cuboid(out, R, t, s, K, PRED_COLOR)
        # as for the cuboid: no label for a centre behind the camera, not finite or far off (cv2 cannot place it)
        centre = _drawable(np.asarray(t, dtype=np.float64)[None], K) if labels else None
        if centre is not None:
            u, v = centre[0]
            cv2.putText(out, f"{categories.class_name(int(c))} {sc:.2f}", (int(u) + 3, int(v) - 3),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.4, PRED_COLOR, 1, cv2.LINE_AA)
    return out


def find_image(image_root: str | Path, image_id: str) -> Path | None:
    """The colour image of ``image_id``: ``<root>/<id>_color.png`` (NOCS), ``<id>.png``/``.jpg`` or ``<id>``."""
    root = Path(image_root)
    for cand in (root / f"{image_id}_color.png", root / f"{image_id}.png", root / f"{image_id}.jpg", root / image_id):
        if cand.is_file():
            return cand
    return None


def write_png(path: str | Path, image: np.ndarray) -> None:
    """Encode ``image`` (BGR uint8) as PNG and write it atomically."""
    import cv2

    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise DataError(f"{path}: PNG encoding failed")
    write_bytes_atomic(path, buf.tobytes())


def write_examples(records: Sequence[Mapping[str, Any]], image_root: str | Path, out_dir: str | Path, count: int,
                   K: np.ndarray | None = None, categories: CategorySet = NOCS, score_threshold: float = 0.3,
                   image_ids: Sequence[str] | None = None) -> list[Path]:
    """Draw ``count`` records (evenly spread, or those named in ``image_ids``) into ``out_dir``.

    Each record is drawn with its own ``K`` when it has one (``yopo predict``'s records,
    :func:`index_intrinsics`), else with ``K``; its image is its ``image_path`` when it has one,
    else looked up under ``image_root`` (:func:`find_image`; records whose image is not found
    are skipped). Returns the written paths, ``<image_id>_cuboids.png``.
    """
    import cv2

    out_dir = Path(out_dir)
    if image_ids:
        known = {str(r["image_id"]) for r in records}
        missing = [i for i in image_ids if i not in known]
        if missing:
            raise DataError(f"image {missing[0]!r} is not in the predictions ({len(known)} images)")
        wanted = set(image_ids)
        chosen = [r for r in records if str(r["image_id"]) in wanted]
    else:
        n = len(records)
        idx = np.unique(np.linspace(0, n - 1, num=min(count, n)).round().astype(int)) if n and count > 0 else []
        chosen = [records[i] for i in idx]
    written = []
    for rec in chosen:
        rec_K = rec.get("K")
        if rec_K is None and K is None:
            raise DataError(f"image {rec['image_id']!r}: no intrinsics (the record has no K and none was given)")
        path = Path(rec["image_path"]) if rec.get("image_path") else find_image(image_root, str(rec["image_id"]))
        if path is None:
            continue
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise DataError(f"{path}: not a readable image")
        name = str(rec["image_id"]).replace("/", "_").replace("\\", "_") + "_cuboids.png"
        target = out_dir / name
        write_png(target, draw_record(img, rec, K if rec_K is None else np.asarray(rec_K), score_threshold, categories))
        written.append(target)
    return written
