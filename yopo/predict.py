"""Run a trained YOPO network on RGB images: user images (JSON out) or a test index (predictions file).

Both paths go through :class:`Predictor`, which does what training did to an image before the
network saw it: resize to ``train.input_size`` when set (the intrinsics scaled with
:func:`yopo.geometry.camera.scale_intrinsics`), ImageNet normalisation, zero padding of a
batch to its largest image with a padding mask. The network returns per query a class, a 2D
box, R, t (metres, OpenCV camera frame of the *original* image, since only K changes under a
resize) and a metric size; :func:`yopo.postprocess.postprocess` keeps the ``top_n`` best
(query, class) pairs and drops those scored below ``score_threshold``. 2D boxes are returned in
pixels of the original image.

The model configuration comes from the checkpoint when it recorded its params (``model.pt``
written by ``yopo train`` stores them as ``extra.params_json``), otherwise from the params file
and variant given; the class count is read off the weights, so a checkpoint cannot be built
with the wrong head size.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

import cv2
import numpy as np
import torch

from .categories import CAMERA_INTRINSICS, CATEGORY_SETS, HOUSECAT, NOCS, REAL_INTRINSICS, CategorySet, intrinsics_matrix
from .io import ConfigError, DataError, expand_paths, resolve_device, safe_torch_load, write_json_atomic
from .postprocess import PostprocessOptions

__all__ = [
    "Predictor",
    "parse_intrinsics",
    "list_images",
    "predict_images",
    "predict_index",
    "draw_detections",
    "detections_to_json",
]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


# --------------------------------------------------------------------------- inputs


def parse_intrinsics(spec: str) -> np.ndarray:
    """3x3 K from ``fx,fy,cx,cy``, ``real`` / ``camera`` (the NOCS cameras) or a file.

    A file may hold a 3x3 matrix or the 4 numbers ``fx fy cx cy`` as text (whitespace or
    commas), JSON (a 3x3 list, 4 numbers or ``{"fx":..,"fy":..,"cx":..,"cy":..}``) or ``.npy``.
    """
    named = {"real": REAL_INTRINSICS, "camera": CAMERA_INTRINSICS}
    if spec.lower() in named:
        return intrinsics_matrix(*named[spec.lower()])
    path = Path(spec)
    if path.is_file():
        try:
            if path.suffix == ".npy":
                values = np.load(path, allow_pickle=False)
            elif path.suffix == ".json":
                obj = json.loads(path.read_text(encoding="utf-8"))
                values = [obj[k] for k in ("fx", "fy", "cx", "cy")] if isinstance(obj, dict) else obj
            else:
                values = [float(v) for v in path.read_text(encoding="utf-8").replace(",", " ").split()]
            arr = np.asarray(values, dtype=np.float64)
        except (ValueError, KeyError, TypeError, json.JSONDecodeError) as exc:
            raise ConfigError(f"--intrinsics {spec}: cannot read intrinsics ({exc})") from None
        where = f"--intrinsics {spec}"
    else:
        try:
            arr = np.asarray([float(v) for v in spec.split(",")], dtype=np.float64)
        except ValueError:
            raise ConfigError(
                f"--intrinsics {spec!r}: expected fx,fy,cx,cy (4 numbers), 'real', 'camera' or an existing K file"
            ) from None
        where = f"--intrinsics {spec!r}"
    if arr.size == 4:
        K = intrinsics_matrix(*arr.tolist())
    elif arr.size == 9:
        K = arr.reshape(3, 3)
    else:
        raise ConfigError(f"{where}: expected 4 numbers (fx, fy, cx, cy) or a 3x3 matrix, got {arr.size} numbers")
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
        raise ConfigError(f"{where}: not a pinhole K (fx, fy > 0, last row 0 0 1): {K.tolist()}")
    return K


def list_images(paths: Iterable[str | Path]) -> list[Path]:
    """Image files of ``paths`` (folders are searched for image suffixes, sorted); errors name the path."""
    return expand_paths(paths, lambda q: q.suffix.lower() in IMAGE_SUFFIXES, recursive=False,
                        empty=f"folder holds no images ({', '.join(IMAGE_SUFFIXES)})",
                        missing="no such image file or folder")


def read_rgb(path: str | Path) -> np.ndarray:
    """HxWx3 uint8 RGB; a missing or undecodable file raises :class:`DataError` naming it."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DataError(f"{path}: missing, unreadable or not an image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


# --------------------------------------------------------------------------- the predictor


def _num_classes_from_state(state: Mapping[str, torch.Tensor]) -> int | None:
    for key in ("class_embed.0.weight", "class_embed.weight"):
        if key in state:
            return int(state[key].shape[0])
    return None


@dataclass
class Predictor:
    """A YOPO network ready for inference, with the preprocessing its training used.

    Build it with :meth:`from_checkpoint` (or directly from a model, for tests).
    """

    model: torch.nn.Module
    params: dict
    categories: CategorySet
    device: torch.device
    options: PostprocessOptions = field(default_factory=PostprocessOptions)  # the selection of :meth:`predict`

    @classmethod
    def from_checkpoint(
        cls,
        checkpoint: str | Path,
        params_path: str | Path | None = None,
        variant: str | None = None,
        device: str = "auto",
        top_n: int | None = None,
        score_threshold: float | None = None,
        categories: str | None = None,
        selection: str | None = None,
        nms_iou: float | None = None,
        nms_class_wise: bool | None = None,
    ) -> "Predictor":
        """Load ``checkpoint`` (``model.pt``, a training checkpoint or a bare state dict).

        The model section is the checkpoint's recorded params when present, else
        ``load_params(params_path, variant)``; ``top_n`` / ``score_threshold`` / ``selection`` /
        ``nms_iou`` / ``nms_class_wise`` default to the params' ``evaluation`` section;
        ``categories`` (``nocs`` / ``housecat``) defaults to the recorded one or to the class count
        of the weights (6 NOCS, 10 HouseCat6D).
        """
        from .config import load_params
        from .model import build_model
        from .train.checkpoint import inference_state_of

        checkpoint = Path(checkpoint)
        if not checkpoint.is_file():
            raise DataError(f"{checkpoint}: checkpoint not found")
        obj = safe_torch_load(checkpoint)
        extra = obj.get("extra") if isinstance(obj, dict) else None
        recorded = None
        if isinstance(extra, dict):  # yopo train records its params as JSON text (params_json)
            recorded = extra.get("params")
            if recorded is None and isinstance(extra.get("params_json"), str):
                recorded = json.loads(extra["params_json"])
        if isinstance(recorded, dict) and "model" in recorded:
            params = recorded
        else:
            params = load_params(params_path, variant)
        state = inference_state_of(obj, checkpoint)  # a training checkpoint's EMA weights, as model.pt's
        n = _num_classes_from_state(state)
        cat_name = categories or (extra.get("category_set") if isinstance(extra, dict) else None)
        if cat_name is None:
            cat_name = {NOCS.num_classes: NOCS.name, HOUSECAT.num_classes: HOUSECAT.name}.get(n or -1, NOCS.name)
        if cat_name not in CATEGORY_SETS:
            raise ConfigError(f"--categories {cat_name!r}: valid category sets: {', '.join(sorted(CATEGORY_SETS))}")
        cats = CATEGORY_SETS[cat_name]
        if n is not None and n != cats.num_classes:  # yopo train builds the head with the set's class count
            raise ConfigError(f"{checkpoint}: the weights predict {n} classes but category set {cat_name!r} has "
                              f"{cats.num_classes} ({', '.join(cats.classes)}); check --categories")
        model = build_model(params, num_classes=cats.num_classes)  # the weights' count, checked above
        own = model.state_dict()
        missing = sorted(set(own) - set(state))
        unexpected = sorted(set(state) - set(own))
        reshaped = sorted(k for k in set(own) & set(state) if tuple(own[k].shape) != tuple(state[k].shape))
        if missing or unexpected or reshaped:
            raise DataError(
                f"{checkpoint}: weights do not fit the network of its params (missing {len(missing)} keys "
                f"e.g. {missing[:3]}, unexpected {len(unexpected)} e.g. {unexpected[:3]}, "
                f"other shape {len(reshaped)} e.g. {reshaped[:3]})"
            )
        model.load_state_dict(state)
        dev = resolve_device(device)
        model.to(dev).eval()
        try:
            opts = PostprocessOptions.from_params(params.get("evaluation"), top_n=top_n, score_threshold=score_threshold,
                                                  mode=selection, nms_iou=nms_iou, nms_class_wise=nms_class_wise)
        except ValueError as err:
            raise ConfigError(str(err)) from None
        return cls(model=model, params=params, categories=cats, device=dev, options=opts)

    @property
    def input_size(self) -> tuple[int, int] | None:
        """(W, H) every image is resized to (``train.input_size``), or None for native size."""
        size = (self.params.get("train") or {}).get("input_size")
        return (int(size[0]), int(size[1])) if size else None

    def prepare(self, image: np.ndarray, K: np.ndarray) -> tuple[torch.Tensor, np.ndarray]:
        """Normalised (3, H', W') tensor and K' of the network input of one RGB uint8 image."""
        from .data.dataset import normalise
        from .geometry.camera import scale_intrinsics

        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise DataError(f"image must be HxWx3 uint8 RGB, got shape {image.shape} dtype {image.dtype}")
        h, w = image.shape[:2]
        size = self.input_size
        if size is not None and (w, h) != size:
            image = cv2.resize(image, size, interpolation=cv2.INTER_LINEAR)
            K = scale_intrinsics(K, size[0] / w, size[1] / h)
        return normalise(image), np.asarray(K, dtype=np.float64)

    @torch.no_grad()
    def predict(self, images: Sequence[np.ndarray], Ks: Sequence[np.ndarray]) -> list[dict[str, np.ndarray]]:
        """Detections of a batch of RGB uint8 images (any sizes) with their intrinsics.

        Returns per image (see :func:`yopo.postprocess.postprocess`): ``class_ids`` (1-based),
        ``scores``, ``boxes`` (xyxy pixels of the original image), ``R``, ``t``, ``size``.
        """
        from .postprocess import postprocess

        if len(images) != len(Ks):
            raise ValueError(f"predict: {len(images)} images but {len(Ks)} intrinsics")
        if not images:
            return []
        prepared = [self.prepare(img, K) for img, K in zip(images, Ks)]
        hm = max(x.shape[1] for x, _ in prepared)
        wm = max(x.shape[2] for x, _ in prepared)
        batch = torch.zeros((len(prepared), 3, hm, wm))
        masks = torch.ones((len(prepared), hm, wm), dtype=torch.bool)
        for k, (x, _) in enumerate(prepared):
            batch[k, :, : x.shape[1], : x.shape[2]] = x
            masks[k, : x.shape[1], : x.shape[2]] = False
        in_sizes = torch.tensor([[x.shape[1], x.shape[2]] for x, _ in prepared])
        orig_sizes = torch.tensor([[img.shape[0], img.shape[1]] for img in images])
        K_in = torch.as_tensor(np.stack([K for _, K in prepared]), dtype=torch.float32)
        out = self.model(batch.to(self.device), masks.to(self.device), intrinsics=K_in.to(self.device),
                         image_sizes=in_sizes.to(self.device))
        return postprocess(out, in_sizes, box_sizes=orig_sizes, **self.options.kwargs())


# --------------------------------------------------------------------------- batching drivers


def _batches(n: int, batch_size: int) -> Iterator[range]:
    for start in range(0, n, batch_size):
        yield range(start, min(n, start + batch_size))


class _Progress:
    """A line every few seconds (images, rate, ETA): readable in Snakemake logs and on terminals."""

    def __init__(self, total: int, what: str, log: Callable[[str], None], every_s: float = 5.0) -> None:
        self.total, self.what, self.log, self.every_s = total, what, log, every_s
        self.start = self.last = time.perf_counter()
        self.done = 0

    def update(self, n: int) -> None:
        self.done += n
        now = time.perf_counter()
        if now - self.last >= self.every_s or self.done == self.total:
            self.last = now
            rate = self.done / max(now - self.start, 1e-9)
            eta = (self.total - self.done) / rate if rate > 0 else math.inf
            self.log(f"{self.what}: {self.done}/{self.total} images, {rate:.2f} img/s, ETA {eta:.0f} s")


def predict_images(
    predictor: Predictor,
    paths: Sequence[Path],
    K: np.ndarray,
    batch_size: int = 4,
    log: Callable[[str], None] = print,
    viz_dir: str | Path | None = None,
    viz_max: int | None = None,
) -> list[dict[str, Any]]:
    """Detections for image files sharing one camera; one JSON-ready dict per image.

    With ``viz_dir``, the first ``viz_max`` images (all when None) are also drawn there as
    ``<stem>_pred.png`` with their predicted cuboids.
    """
    results = []
    progress = _Progress(len(paths), "predict", log)
    n_viz = len(paths) if viz_max is None else viz_max
    for idx in _batches(len(paths), batch_size):
        imgs = [read_rgb(paths[i]) for i in idx]
        dets = predictor.predict(imgs, [K] * len(imgs))
        for i, img, det in zip(idx, imgs, dets):
            results.append({"image": str(paths[i]), "width": img.shape[1], "height": img.shape[0],
                            "K": np.asarray(K).tolist(), "detections": detections_to_json(det, predictor.categories)})
            if viz_dir is not None and i < n_viz:
                canvas = draw_detections(img, det, K, predictor.categories, min_score=predictor.options.score_threshold)
                write_viz(viz_dir, f"{paths[i].stem}_pred.png", canvas)
        progress.update(len(idx))
    return results


def predict_index(
    predictor: Predictor,
    index_dir: str | Path,
    batch_size: int = 2,
    limit: int | None = None,
    log: Callable[[str], None] = print,
) -> tuple[list[dict[str, Any]], Any]:
    """Evaluation records (``yopo.evaluation.io`` format: GT from the index + predictions) of a test index.

    Returns ``(records, index)``; images are read at their native size with the index's K.
    """
    from .data.index import load_index

    index_dir = Path(index_dir)
    if not (index_dir / "meta.json").is_file():
        # a Snakemake target only for the rules' own index folders (results/index/<name>)
        how = (f"`snakemake {index_dir} -j2` (workflow/rules/data.smk downloads and prepares the dataset)"
               if index_dir.parent.as_posix().endswith("results/index") else "`python -m yopo prepare --out DIR`")
        raise DataError(f"{index_dir}: annotation index not found; build it with {how}")
    index = load_index(index_dir)
    if index.category_set.name != predictor.categories.name:
        raise DataError(
            f"{index_dir}: index uses category set {index.category_set.name!r} but the model predicts "
            f"{predictor.categories.name!r} classes"
        )
    n = len(index) if limit is None else min(limit, len(index))
    records: list[dict[str, Any]] = []
    progress = _Progress(n, f"predict {index_dir.name}", log)
    for idx in _batches(n, batch_size):
        recs = [index[i] for i in idx]
        imgs = [read_rgb(r.image_path) for r in recs]
        dets = predictor.predict(imgs, [r.K for r in recs])
        for r, det in zip(recs, dets):
            records.append({
                "image_id": r.image_id,
                "image_path": r.image_path,
                "K": r.K,
                "gt_class_ids": np.asarray(r.class_id, dtype=np.int64),
                "gt_R": np.asarray(r.R, dtype=np.float64).reshape(-1, 3, 3),
                "gt_t": np.asarray(r.t, dtype=np.float64).reshape(-1, 3),
                "gt_size": np.asarray(r.size, dtype=np.float64).reshape(-1, 3),
                "gt_handle_visibility": np.asarray(r.handle_visible, dtype=np.int64),
                "pred_class_ids": det["class_ids"],
                "pred_scores": det["scores"],
                "pred_R": det["R"],
                "pred_t": det["t"],
                "pred_size": det["size"],
                "pred_boxes": det["boxes"],
            })
        progress.update(len(idx))
    return records, index


# --------------------------------------------------------------------------- outputs


def detections_to_json(det: Mapping[str, np.ndarray], categories: CategorySet) -> list[dict[str, Any]]:
    """One image's detections as a list of plain dicts (class name and id, score, box, R, t, size)."""
    out = []
    for k in range(len(det["class_ids"])):
        cid = int(det["class_ids"][k])
        out.append({
            "class_id": cid,
            "class": categories.class_name(cid),
            "score": round(float(det["scores"][k]), 6),
            "box_xyxy": [round(float(v), 2) for v in det["boxes"][k]],
            "R": np.asarray(det["R"][k]).round(6).tolist(),
            "t": [round(float(v), 6) for v in det["t"][k]],
            "size": [round(float(v), 6) for v in det["size"][k]],
        })
    return out


def draw_detections(
    image: np.ndarray,
    det: Mapping[str, np.ndarray],
    K: np.ndarray,
    categories: CategorySet,
    min_score: float = 0.3,
    gt: Mapping[str, np.ndarray] | None = None,
) -> np.ndarray:
    """BGR uint8 copy of an RGB image with predicted cuboids (red, labelled) and optional GT (green)."""
    from .viz import GT_COLOR, PRED_COLOR, draw_cuboid

    canvas = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    if gt is not None:
        for R, t, s in zip(gt["R"], gt["t"], gt["size"]):
            draw_cuboid(canvas, R, t, s, K, GT_COLOR, axes=False)
    for k in np.flatnonzero(np.asarray(det["scores"]) >= min_score):
        draw_cuboid(canvas, det["R"][k], det["t"][k], det["size"][k], K, PRED_COLOR, axes=False)
        x1, y1 = (int(v) for v in np.asarray(det["boxes"][k][:2]).clip(0))
        label = f"{categories.class_name(int(det['class_ids'][k]))} {float(det['scores'][k]):.2f}"
        cv2.putText(canvas, label, (x1, max(12, y1 - 4)), cv2.FONT_HERSHEY_SIMPLEX, 0.45, PRED_COLOR, 1, cv2.LINE_AA)
    return canvas


def write_viz(out_dir: str | Path, name: str, canvas: np.ndarray) -> Path:
    """Write one PNG atomically (temporary file, then rename)."""
    from .io import write_bytes_atomic

    ok, buf = cv2.imencode(".png", canvas)
    if not ok:
        raise DataError(f"{out_dir}/{name}: PNG encoding failed")
    path = Path(out_dir) / name
    write_bytes_atomic(path, buf.tobytes())
    return path


def write_json_predictions(path: str | Path, results: list[dict[str, Any]], checkpoint: str | Path,
                           predictor: Predictor) -> None:
    """``preds.json``: the checkpoint, the selection settings and per image its detections."""
    write_json_atomic(path, {
        "checkpoint": str(checkpoint),
        "categories": predictor.categories.name,
        "top_n": predictor.options.top_n,
        "score_threshold": predictor.options.score_threshold,
        "selection": predictor.options.mode,
        "nms_iou": predictor.options.nms_iou,
        "nms_class_wise": predictor.options.nms_class_wise,
        "frames": "R, t: object -> OpenCV camera (x right, y down, z forward), metres; size: metric extents",
        "images": results,
    })
