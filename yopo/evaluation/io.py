"""Evaluation inputs: our predictions file and the community's per-image result pickles.

Record (one dict per test image; the unit the evaluator consumes)
-----------------------------------------------------------------
====================== ========== ==========================================================
key                    shape      meaning
====================== ========== ==========================================================
image_id               str        e.g. ``Real/test/scene_1/0000``
gt_class_ids           (N,)       1-based class ids of the category set (NOCS: 1..6)
gt_R                   (N,3,3)    rotation, object -> OpenCV camera frame (det +1)
gt_t                   (N,3)      translation in metres
gt_size                (N,3)      metric box extents in metres (object x, y, z)
gt_handle_visibility   (N,)       1 = handle visible (mugs only matter); optional, default 1
pred_class_ids         (M,)       1-based class ids
pred_scores            (M,)       confidence
pred_R, pred_t, pred_size         as for GT
pred_boxes             (M,4)      optional 2D boxes, xyxy pixels (only for visualisation)
====================== ========== ==========================================================

An image with no predictions (M = 0) or no GT (N = 0) is valid. :func:`validate_record`
checks shapes, finiteness, rotations (orthonormal, det +1 within ``ROTATION_ATOL``),
positive sizes, known classes and handle flags in {0, 1}; any violation raises
:class:`yopo.io.DataError` naming the source, the image and the field.

Predictions file (``*.npz``, written by :func:`write_predictions`, atomic)
---------------------------------------------------------------------------
A numpy ``.npz`` (no pickled objects, loaded with ``allow_pickle=False``) holding the records
concatenated: ``format`` = ``"yopo-predictions"``, ``version`` = 1, ``categories`` (name of the
category set), ``image_ids`` (n,), ``gt_offsets``/``pred_offsets`` (n+1,) row offsets per
image, and the per-instance arrays ``gt_class_ids, gt_R, gt_t, gt_size,
gt_handle_visibility, pred_class_ids, pred_scores, pred_R, pred_t, pred_size`` and optional
``pred_boxes``, and optional ``K`` (n, 3, 3), each image's camera matrix (written when every
record has one, as ``yopo predict --index`` records do; ``yopo viz`` draws with it).

Community result pickles (NOCS ``detect_eval.py``, object-deformnet, DMSR)
---------------------------------------------------------------------------
One dict per file (or a list of dicts) with ``gt_class_ids, gt_RTs (N,4,4), gt_scales,
gt_handle_visibility`` (optional: ones, as NOCS does), ``pred_class_ids, pred_scores,
pred_RTs, pred_scales`` and optional ``pred_bboxes`` ([y1, x1, y2, x2]). RT matrices are
either ``[sR | t]`` with normalised scales (NOCS/SPD convention) or ``[R | t]`` with metric
sizes; both are converted by ``R = A / cbrt(det A)``, ``size = scales * cbrt(det A)``, which
is exact for either (the box ``A @ (+-scales/2) + t`` is unchanged). ``convention="metric"``
additionally insists on ``cbrt(det A) == 1`` and ``"srt"`` accepts any positive scale;
``"auto"`` (default) accepts both and reports which one it saw. Files are read with
:func:`yopo.io.safe_load_pickle` (numpy arrays and builtin containers only).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from ..categories import CATEGORY_SETS, NOCS, CategorySet
from ..io import DataError, atomic_write, expand_paths, safe_load_pickle

FORMAT_NAME = "yopo-predictions"
FORMAT_VERSION = 1
#: Largest deviation from orthonormality / det 1 accepted for a rotation (float32 inputs).
ROTATION_ATOL = 1e-3

GT_FIELDS = ("gt_class_ids", "gt_R", "gt_t", "gt_size", "gt_handle_visibility")
PRED_FIELDS = ("pred_class_ids", "pred_scores", "pred_R", "pred_t", "pred_size")
_SHAPES = {"R": (3, 3), "t": (3,), "size": (3,), "class_ids": (), "scores": (), "handle_visibility": (),
           "boxes": (4,)}
RESULT_PICKLE_KEYS = ("gt_class_ids", "gt_RTs", "gt_scales", "pred_class_ids", "pred_scores", "pred_RTs", "pred_scales")


def _where(source: str | None, image_id: Any, index: int | None) -> str:
    parts = []
    if source:
        parts.append(str(source))
    parts.append(f"image {image_id!r}" if image_id is not None else f"record {index}")
    return ": ".join(parts)


def _array(rec: Mapping[str, Any], key: str, n: int | None, where: str, dtype=np.float64,
           check_values: bool = True) -> np.ndarray:
    """``rec[key]`` as an array of shape (n,) + per-instance shape; empty inputs of any shape give n=0."""
    inner = _SHAPES[key.split("_", 1)[1]]
    try:
        a = np.asarray(rec[key])
    except KeyError:
        raise DataError(f"{where}: field {key} is missing") from None
    if a.dtype.kind not in "biuf":
        raise DataError(f"{where}: field {key} is not numeric (dtype {a.dtype})")
    if a.size == 0:
        a = a.reshape((0,) + inner)
    if a.shape[1:] != inner or a.ndim != 1 + len(inner):
        raise DataError(f"{where}: field {key} has shape {a.shape}, expected (N,{','.join(map(str, inner))})".replace(",)", ")"))
    if n is not None and len(a) != n:
        raise DataError(f"{where}: field {key} has {len(a)} rows but the class ids give {n}")
    if check_values and not np.all(np.isfinite(a)):
        bad = np.flatnonzero(~np.isfinite(a.reshape(len(a), -1)).all(axis=1))
        raise DataError(f"{where}: field {key}[{bad[0]}] contains NaN or inf")
    return a.astype(dtype) if dtype is not None else a


def _intrinsics(value: Any, where: str) -> np.ndarray:
    """A record's optional camera matrix ``K`` (3, 3): finite, positive focal lengths, last row 0 0 1."""
    K = np.asarray(value, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0 or not np.array_equal(
            K[2], [0.0, 0.0, 1.0]):
        raise DataError(f"{where}: field K must be a finite 3x3 camera matrix with positive focal lengths and last "
                        f"row 0 0 1, got {K.tolist() if K.size <= 9 else K.shape}")
    return K


def validate_record(rec: Mapping[str, Any], categories: CategorySet = NOCS, index: int | None = None,
                    source: str | None = None, check_values: bool = True) -> dict[str, Any]:
    """Check one record and return it with arrays of canonical shapes/dtypes (see module doc).

    ``check_values=False`` checks only structure (keys, shapes, dtypes); :func:`validate_records`
    then checks the values of all records at once.
    """
    if not isinstance(rec, Mapping):
        raise DataError(f"{_where(source, None, index)}: a record must be a dict, got {type(rec).__name__}")
    image_id = rec.get("image_id", None if index is None else str(index))
    where = _where(source, image_id, index)
    out: dict[str, Any] = {"image_id": str(image_id)}
    for prefix in ("gt", "pred"):
        ids = _array(rec, f"{prefix}_class_ids", None, where, np.float64, check_values)
        n = len(ids)
        out[f"{prefix}_class_ids"] = ids
        for f in ("R", "t", "size"):
            out[f"{prefix}_{f}"] = _array(rec, f"{prefix}_{f}", n, where, np.float64, check_values)
    n_gt, n_pred = len(out["gt_class_ids"]), len(out["pred_class_ids"])
    if rec.get("gt_handle_visibility") is None:
        out["gt_handle_visibility"] = np.ones(n_gt)
    else:
        out["gt_handle_visibility"] = _array(rec, "gt_handle_visibility", n_gt, where, np.float64, check_values)
    out["pred_scores"] = _array(rec, "pred_scores", n_pred, where, None, check_values)
    if out["pred_scores"].dtype.kind != "f":
        out["pred_scores"] = out["pred_scores"].astype(np.float64)
    if rec.get("pred_boxes") is not None:
        out["pred_boxes"] = _array(rec, "pred_boxes", n_pred, where, np.float64, check_values)
    if rec.get("K") is not None:
        out["K"] = _intrinsics(rec["K"], where)
    if check_values:
        _check_values([out], categories, [where])
    for prefix in ("gt", "pred"):
        out[f"{prefix}_class_ids"] = out[f"{prefix}_class_ids"].astype(np.int64)
    out["gt_handle_visibility"] = out["gt_handle_visibility"].astype(np.int64)
    return out


def _check_values(recs: Sequence[Mapping[str, Any]], categories: CategorySet, wheres: Sequence[str]) -> None:
    """Value checks over all records at once; the first violation names its image and row."""
    def first_bad(key: str, bad_rows: np.ndarray) -> tuple[int, int]:
        counts = np.array([len(r[key]) for r in recs])
        offsets = np.concatenate([[0], np.cumsum(counts)])
        row = int(np.flatnonzero(bad_rows)[0])
        k = int(np.searchsorted(offsets, row, side="right") - 1)
        return k, int(row - offsets[k])

    def cat(key: str) -> np.ndarray:
        width = int(np.prod(_SHAPES[key.split("_", 1)[1]]))
        return np.concatenate([np.asarray(r[key], dtype=np.float64).reshape(len(r[key]), width) for r in recs]
                              + [np.zeros((0, width))])

    fields = ["class_ids", "R", "t", "size"]
    for prefix in ("gt", "pred"):
        for f in fields + (["scores"] if prefix == "pred" else ["handle_visibility"]):
            key = f"{prefix}_{f}"
            a = cat(key)
            bad = ~np.isfinite(a).all(axis=1)
            if bad.any():
                k, i = first_bad(key, bad)
                raise DataError(f"{wheres[k]}: field {key}[{i}] contains NaN or inf")
        ids = cat(f"{prefix}_class_ids")[:, 0]
        bad = (ids != np.round(ids)) | (ids < 1) | (ids > categories.num_classes)
        if bad.any():
            k, i = first_bad(f"{prefix}_class_ids", bad)
            raise DataError(f"{wheres[k]}: field {prefix}_class_ids[{i}] is an unknown class id {ids[bad][0]:g} "
                            f"(valid 1..{categories.num_classes}: {', '.join(categories.classes)})")
        R = cat(f"{prefix}_R").reshape(-1, 3, 3)
        if len(R):
            c0, c1, c2 = R[:, :, 0], R[:, :, 1], R[:, :, 2]
            gram = np.stack([(c0 * c0).sum(1) - 1, (c1 * c1).sum(1) - 1, (c2 * c2).sum(1) - 1,
                             (c0 * c1).sum(1), (c0 * c2).sum(1), (c1 * c2).sum(1)], axis=1)
            ortho = np.abs(gram).max(axis=1)  # max |R^T R - I|
            det = (c0 * np.cross(c1, c2)).sum(1)
            bad = (ortho > ROTATION_ATOL) | (np.abs(det - 1) > ROTATION_ATOL)
            if bad.any():
                k, i = first_bad(f"{prefix}_R", bad)
                j = int(np.flatnonzero(bad)[0])
                raise DataError(f"{wheres[k]}: field {prefix}_R[{i}] is not a rotation matrix "
                                f"(det={det[j]:.6g}, max|R^T R - I|={ortho[j]:.3g}, tolerance {ROTATION_ATOL})")
        size = cat(f"{prefix}_size")
        bad = (size <= 0).any(axis=1)
        if bad.any():
            k, i = first_bad(f"{prefix}_size", bad)
            raise DataError(f"{wheres[k]}: field {prefix}_size[{i}] = {size[bad][0].tolist()} is not positive")
    h = cat("gt_handle_visibility")[:, 0]
    bad = (h != 0) & (h != 1)
    if bad.any():
        k, i = first_bad("gt_handle_visibility", bad)
        raise DataError(f"{wheres[k]}: field gt_handle_visibility[{i}] must be 0 or 1, got {h[bad][0]:g}")


def validate_records(records: Iterable[Mapping[str, Any]], categories: CategorySet = NOCS,
                     source: str | None = None) -> list[dict[str, Any]]:
    """:func:`validate_record` for many records, with the value checks vectorised over all of them."""
    recs = [validate_record(r, categories, index=i, source=source, check_values=False) for i, r in enumerate(records)]
    _check_values(recs, categories, [_where(source, r["image_id"], i) for i, r in enumerate(recs)])
    return recs


# --------------------------------------------------------------------------- our predictions file


def write_predictions(path: str | os.PathLike, records: Sequence[Mapping[str, Any]],
                      categories: CategorySet = NOCS) -> None:
    """Validate ``records`` and write them to ``path`` (.npz) atomically."""
    recs = validate_records(records, categories, source=str(path))
    arrays: dict[str, np.ndarray] = {
        "format": np.array(FORMAT_NAME), "version": np.array(FORMAT_VERSION),
        "categories": np.array(categories.name),
        "image_ids": np.array([r["image_id"] for r in recs], dtype=str),
        "gt_offsets": np.concatenate([[0], np.cumsum([len(r["gt_class_ids"]) for r in recs])]).astype(np.int64),
        "pred_offsets": np.concatenate([[0], np.cumsum([len(r["pred_class_ids"]) for r in recs])]).astype(np.int64),
    }
    for key in GT_FIELDS + PRED_FIELDS:
        inner = _SHAPES[key.split("_", 1)[1]]
        arrays[key] = np.concatenate([r[key].reshape((-1,) + inner) for r in recs]) if recs else np.zeros((0,) + inner)
    have_boxes = [r.get("pred_boxes") is not None for r in recs]
    if any(have_boxes):
        arrays["pred_boxes"] = np.concatenate([
            r["pred_boxes"] if r.get("pred_boxes") is not None else np.full((len(r["pred_class_ids"]), 4), np.nan)
            for r in recs])
    if recs and all("K" in r for r in recs):
        # each image's camera, so that drawing the file later needs no --intrinsics (any dataset, any size)
        arrays["K"] = np.stack([r["K"] for r in recs])
    with atomic_write(path, "wb") as fh:
        np.savez_compressed(fh, **arrays)


def read_predictions(path: str | os.PathLike, categories: CategorySet | None = None) -> list[dict[str, Any]]:
    """Read a predictions file written by :func:`write_predictions` (validated again)."""
    path = Path(path)
    try:
        z = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise DataError(f"{path}: file not found") from None
    except Exception as exc:
        raise DataError(f"{path}: not a readable predictions file ({type(exc).__name__}: {exc})") from None
    with z:
        if "format" not in z.files or str(z["format"]) != FORMAT_NAME:
            raise DataError(f"{path}: field format missing or not {FORMAT_NAME!r}")
        if int(z["version"]) != FORMAT_VERSION:
            raise DataError(f"{path}: field version is {int(z['version'])}, this reader knows {FORMAT_VERSION}")
        file_cats = str(z["categories"]) if "categories" in z.files else NOCS.name
        if categories is not None and file_cats != categories.name:
            raise DataError(f"{path}: field categories is {file_cats!r} but {categories.name!r} classes were asked for "
                            "(evaluate --protocol or viz --categories of the other category set?)")
        cats = categories or CATEGORY_SETS.get(file_cats, NOCS)
        data = {k: z[k] for k in z.files}
    ids, go, po = data["image_ids"], data["gt_offsets"], data["pred_offsets"]
    if len(go) != len(ids) + 1 or len(po) != len(ids) + 1:
        raise DataError(f"{path}: fields gt_offsets/pred_offsets do not match image_ids ({len(ids)} images)")
    records = []
    for i, image_id in enumerate(ids):
        rec: dict[str, Any] = {"image_id": str(image_id)}
        for key in GT_FIELDS:
            rec[key] = data[key][go[i]:go[i + 1]]
        for key in PRED_FIELDS:
            rec[key] = data[key][po[i]:po[i + 1]]
        if "pred_boxes" in data:
            b = data["pred_boxes"][po[i]:po[i + 1]]
            if not np.isnan(b).all() or len(b) == 0:
                rec["pred_boxes"] = b
        if "K" in data:
            if data["K"].shape != (len(ids), 3, 3):
                raise DataError(f"{path}: field K has shape {data['K'].shape}, expected ({len(ids)}, 3, 3)")
            rec["K"] = data["K"][i]
        records.append(rec)
    return validate_records(records, cats, source=str(path))


# --------------------------------------------------------------------------- community result pickles


def _split_rt(rt: np.ndarray, scales: np.ndarray, key: str, convention: str, where: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(R, t, metric size, s) from RT (N,4,4) and scales (N,3)."""
    if len(rt) and not np.array_equal(rt[:, 3, :], np.broadcast_to([0.0, 0.0, 0.0, 1.0], (len(rt), 4))):
        i = int(np.flatnonzero(~np.all(rt[:, 3, :] == [0, 0, 0, 1], axis=1))[0])
        raise DataError(f"{where}: field {key}[{i}] last row is {rt[i, 3].tolist()}, expected [0, 0, 0, 1]")
    A = rt[:, :3, :3]
    det = np.linalg.det(A) if len(A) else np.zeros(0)
    if np.any(det <= 0):
        i = int(np.flatnonzero(det <= 0)[0])
        raise DataError(f"{where}: field {key}[{i}] has det {det[i]:.6g} <= 0 (not a scaled rotation)")
    s = np.cbrt(det)
    if convention == "metric" and np.any(np.abs(s - 1) > ROTATION_ATOL):
        i = int(np.flatnonzero(np.abs(s - 1) > ROTATION_ATOL)[0])
        raise DataError(f"{where}: field {key}[{i}] carries a scale {s[i]:.6g}; "
                        "these RTs look like [sR|t] (use --convention srt or auto)")
    R = A / s[:, None, None] if len(A) else A
    return R, rt[:, :3, 3], scales * s[:, None], s


def record_from_result_dict(d: Mapping[str, Any], source: str, image_id: str | None = None,
                            convention: str = "auto", categories: CategorySet = NOCS) -> dict[str, Any]:
    """Convert one community result dict to a validated record (see module doc)."""
    if convention not in ("auto", "srt", "metric"):
        raise DataError(f"convention must be auto, srt or metric, got {convention!r}")
    if not isinstance(d, Mapping):
        raise DataError(f"{source}: expected a result dict, got {type(d).__name__}")
    iid = image_id or str(d.get("image_id") if d.get("image_id") is not None else d.get("image_path", source))
    where = f"{source}: image {iid!r}"
    missing = [k for k in RESULT_PICKLE_KEYS if k not in d]
    if missing:
        raise DataError(f"{where}: field {missing[0]} is missing (result pickles need {', '.join(RESULT_PICKLE_KEYS)})")
    rec: dict[str, Any] = {"image_id": iid}
    for prefix in ("gt", "pred"):
        ids = np.asarray(d[f"{prefix}_class_ids"]).reshape(-1)
        n = len(ids)
        rt = np.asarray(d[f"{prefix}_RTs"], dtype=np.float64)
        sc = np.asarray(d[f"{prefix}_scales"], dtype=np.float64)
        if rt.size == 0:
            rt = rt.reshape(0, 4, 4)
        if sc.size == 0:
            sc = sc.reshape(0, 3)
        if rt.shape != (n, 4, 4):
            raise DataError(f"{where}: field {prefix}_RTs has shape {rt.shape}, expected ({n},4,4)")
        if sc.shape != (n, 3):
            raise DataError(f"{where}: field {prefix}_scales has shape {sc.shape}, expected ({n},3)")
        if not (np.all(np.isfinite(rt)) and np.all(np.isfinite(sc))):
            raise DataError(f"{where}: field {prefix}_RTs or {prefix}_scales contains NaN or inf")
        R, t, size, _ = _split_rt(rt, sc, f"{prefix}_RTs", convention, where)
        rec[f"{prefix}_class_ids"] = ids
        rec[f"{prefix}_R"], rec[f"{prefix}_t"], rec[f"{prefix}_size"] = R, t, size
    rec["pred_scores"] = np.asarray(d["pred_scores"]).reshape(-1)
    if d.get("gt_handle_visibility") is not None:
        rec["gt_handle_visibility"] = np.asarray(d["gt_handle_visibility"]).reshape(-1)
    if d.get("pred_bboxes") is not None:
        b = np.asarray(d["pred_bboxes"], dtype=np.float64)
        if b.size == 0:
            b = b.reshape(0, 4)
        if b.ndim == 2 and b.shape[1] == 4:
            rec["pred_boxes"] = b[:, [1, 0, 3, 2]]  # [y1, x1, y2, x2] -> xyxy
        else:
            raise DataError(f"{where}: field pred_bboxes has shape {b.shape}, expected (M,4)")
    return validate_record(rec, categories, source=source)


def read_result_pickle(path: str | os.PathLike, convention: str = "auto",
                       categories: CategorySet = NOCS) -> list[dict[str, Any]]:
    """Records of one community result pickle (a dict, or a list of dicts)."""
    path = Path(path)
    obj = safe_load_pickle(path)
    items = obj if isinstance(obj, list) else [obj]
    if not isinstance(obj, (list, dict)):
        raise DataError(f"{path}: expected a result dict or a list of them, got {type(obj).__name__}")
    out = []
    for k, d in enumerate(items):
        iid = None
        if not (isinstance(d, Mapping) and (d.get("image_id") is not None or d.get("image_path") is not None)):
            iid = path.stem if len(items) == 1 else f"{path.stem}#{k}"
        out.append(record_from_result_dict(d, str(path), iid, convention, categories))
    return out


def result_files(paths: Iterable[str | os.PathLike]) -> list[Path]:
    """Expand files and folders (recursively: ``*.npz`` and ``*.pkl``, sorted) into a file list."""
    # mAP_Acc.pkl: the metrics file the NOCS reference code writes next to its result files
    return expand_paths(paths, lambda q: q.suffix in (".npz", ".pkl") and q.name != "mAP_Acc.pkl", recursive=True,
                        empty="folder contains no .npz or .pkl result files", missing="file not found")


def load_results(paths: Iterable[str | os.PathLike], convention: str = "auto",
                 categories: CategorySet = NOCS) -> list[dict[str, Any]]:
    """All records from our ``.npz`` files and community ``.pkl`` files/folders, in order."""
    records: list[dict[str, Any]] = []
    seen: dict[str, Path] = {}
    for f in result_files(paths):
        new = read_predictions(f, categories) if f.suffix == ".npz" else read_result_pickle(f, convention, categories)
        for rec in new:
            image_id = str(rec["image_id"])
            if image_id in seen:
                raise DataError(f"{f}: image {image_id!r} appears twice (also in {seen[image_id]})")
            seen[image_id] = f
        records.extend(new)
    return records


__all__ = [
    "FORMAT_NAME", "FORMAT_VERSION", "ROTATION_ATOL", "validate_record", "validate_records", "write_predictions", "read_predictions",
    "record_from_result_dict", "read_result_pickle", "result_files", "load_results",
]
