"""The PyTorch dataset over one or more annotation indices, and its collate function.

Contract (used by the model and training code)::

    ds = YopoDataset(index_dirs, params, train)       # or build_dataset(names_or_dirs, params, train)
    image, target = ds[i]

* ``image``: FloatTensor (3, H, W), RGB, ImageNet-normalised ((x/255 - mean) / std), after the
  training augmentation (``train.augment``, only when ``train=True``: flip, translation, optional
  DINO multi-scale) and the optional fixed resize to ``train.input_size`` = [W, H] (applied last,
  so it wins over multi-scale); K is updated by every step (``yopo.data.transforms``).
* ``target`` dict, N = instances kept (background/distractor instances never appear):
    - ``image_id`` str; ``labels`` int64 (N,) = class_id - 1 (0-based);
    - ``boxes`` float32 (N, 4) cxcywh normalised by the returned image's W, H, clipped to the
      image; from the mask (``data.loader.box_source: direct``) or the projected 3D cuboid
      (``projected``, the box-supervision ablation);
    - ``R`` float32 (N, 3, 3) det +1, ``t`` float32 (N, 3) metres, ``size`` float32 (N, 3) metres
      (metric extents along the object axes), OpenCV camera frame, NOCS object frame;
    - ``center2d`` float32 (N, 2) = (u / W, v / H) of the projected 3D centre t with the returned
      K (u, v continuous pixel coordinates, pixel centres at integers; the inverse is u = c W);
    - ``depth`` float32 (N,) = t_z; ``K`` float32 (3, 3) of the returned image;
    - ``symmetric`` bool (N,), ``handle_visible`` bool (N,);
    - ``orig_size`` and ``size_hw`` int64 (2,) = (H, W) of the returned image;
    - ``category_set`` str ("nocs" | "housecat").
* ``collate_fn(batch) -> (images (B, 3, Hmax, Wmax), masks (B, Hmax, Wmax) bool, targets list)``;
  images are zero-padded at the bottom/right and ``masks`` is True on padding (DETR convention).
  Targets stay normalised by each image's own (unpadded) size.

Joint training (``CAMERA+Real``, the community setting of SPD/DMSR/LaPose for REAL275): several
index folders form one dataset by **concatenation** (CAMERA25 train then REAL275 train, ~275K +
~4.3K images); every image is drawn once per epoch. SPD instead samples CAMERA:Real = 3:1 per
epoch; :meth:`YopoDataset.sampler` ([3, 1]) gives such a ``WeightedRandomSampler`` for anyone who
wants SPD's mixing instead (the training engine uses the plain concatenation). All indices of one dataset must share a category set.

Decoded-image cache (``data.loader.cache_gb``, training datasets only): a training run reads every
image once per epoch, and at tiny's 320x240 the PNG decode of the 640x480 original is about 70 %
of the loader's time per image. With a budget above 0 each decoded image (and each instance mask decoded for a
border-cut box) stays in memory after its first read, until the budget is used up; later reads
decode again. The cached arrays are read-only and every transform makes a new array, so the
batches are the same with the cache as without it (a test checks this). The cache lives in the
process that reads the images, so it needs ``data.loader.num_workers: 0`` (checked by the
training settings). A one-epoch training stage (the demo's RFT) reads each image once and builds
its dataset without the cache (``cache=False``).

Augmentation randomness: each call draws from a fresh generator seeded by (``seed``, epoch
counter, index), so results do not depend on the worker that serves the item; call
:meth:`set_epoch` each epoch for new draws.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable, Sequence

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from ..io import DataError
from .index import AnnotationIndex, load_index
from .nocs import load_mask
from .transforms import AugmentConfig, Sample, augment, resize

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


def read_bgr(path: str) -> np.ndarray:
    """HxWx3 uint8 image in OpenCV (BGR) order; a missing or truncated file raises :class:`DataError`."""
    img = cv2.imread(path, cv2.IMREAD_COLOR)
    if img is None:
        raise DataError(f"{path}: missing, unreadable or truncated image")
    return img


def read_rgb(path: str) -> np.ndarray:
    """HxWx3 uint8 RGB image (see :func:`read_bgr`)."""
    return cv2.cvtColor(read_bgr(path), cv2.COLOR_BGR2RGB)


_SCALE = (1.0 / (255.0 * IMAGENET_STD)).astype(np.float64)
_OFFSET = (-IMAGENET_MEAN / IMAGENET_STD).astype(np.float64)


def normalise(image: np.ndarray, bgr: bool = False) -> torch.Tensor:
    """uint8 HxWx3 (RGB, or BGR with ``bgr``) -> float32 (3, H, W) RGB ImageNet-normalised tensor.

    One fused pass per channel (``cv2.addWeighted`` computes x / (255 std) - mean / std into
    float32), about 5x faster than the numpy expression at 640x480.
    """
    planes = cv2.split(np.ascontiguousarray(image))
    order = (2, 1, 0) if bgr else (0, 1, 2)
    out = np.empty((3,) + image.shape[:2], dtype=np.float32)
    for c, src in enumerate(order):
        cv2.addWeighted(planes[src], float(_SCALE[c]), planes[src], 0.0, float(_OFFSET[c]), dst=out[c],
                        dtype=cv2.CV_32F)
    return torch.from_numpy(out)


class DecodedCache:
    """Decoded arrays kept after their first read, up to ``max_bytes``; past the budget, reads decode again.

    Cached arrays are made read-only, so a transform that wrote into its input would fail loudly
    instead of corrupting later epochs.
    """

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = int(max_bytes)
        self.nbytes = 0
        self._arrays: dict[str, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self._arrays)

    def get(self, key: str, load: Callable[[], np.ndarray]) -> np.ndarray:
        """The array cached under ``key``, or ``load()`` (cached if it still fits the budget)."""
        arr = self._arrays.get(key)
        if arr is None:
            arr = load()
            if self.nbytes + arr.nbytes <= self.max_bytes:
                arr.setflags(write=False)
                self._arrays[key] = arr
                self.nbytes += arr.nbytes
        return arr


def _mask_to_cache(path: str) -> np.ndarray:
    """:func:`load_mask`, as uint8 where the ids fit (a quarter of int32's memory in the cache; the
    transforms only compare ids, so the boxes are the same)."""
    m = load_mask(path)
    return m.astype(np.uint8) if m.size and m.min() >= 0 and m.max() <= 255 else m


def _cxcywh_norm(b: np.ndarray, W: int, H: int) -> np.ndarray:
    b = b.copy()
    b[:, 0::2] = b[:, 0::2].clip(0, W)
    b[:, 1::2] = b[:, 1::2].clip(0, H)
    out = np.stack([(b[:, 0] + b[:, 2]) / 2 / W, (b[:, 1] + b[:, 3]) / 2 / H,
                    (b[:, 2] - b[:, 0]) / W, (b[:, 3] - b[:, 1]) / H], axis=1)
    return out.astype(np.float32)


class YopoDataset(Dataset):
    """Images and 9D targets of one or more annotation indices (see the module docstring)."""

    def __init__(self, index_dirs: Sequence[str | os.PathLike], params: dict, train: bool, cache: bool = True) -> None:
        if isinstance(index_dirs, (str, os.PathLike)):
            index_dirs = [index_dirs]
        if not index_dirs:
            raise DataError("YopoDataset: no index folder given")
        self.indices: list[AnnotationIndex] = [load_index(p) for p in index_dirs]
        sets = {ix.category_set_name for ix in self.indices}
        if len(sets) != 1:
            raise DataError(f"YopoDataset: indices mix category sets {sorted(sets)}: {[str(p) for p in index_dirs]}")
        self.category_set = sets.pop()
        self.train = bool(train)
        loader = (params.get("data") or {}).get("loader") or {}
        self.box_source = loader.get("box_source", "direct")
        if self.box_source not in ("direct", "projected"):
            raise DataError(f"data.loader.box_source: {self.box_source!r} must be direct or projected")
        self.augment_cfg = AugmentConfig.from_params(params)
        size = (params.get("train") or {}).get("input_size")
        self.input_size: tuple[int, int] | None = tuple(size) if size else None  # (W, H)
        self.seed = int(params.get("seed", 0))
        self.epoch = 0
        cache_gb = float(loader.get("cache_gb", 0.0))
        if cache_gb < 0:
            raise DataError(f"data.loader.cache_gb: {cache_gb} must be >= 0 (0: no cache)")
        # training sets only: a held-out evaluation is outside the training budget, and a second cache
        # would double the memory the key promises
        self.cache: DecodedCache | None = DecodedCache(int(cache_gb * 1e9)) if cache_gb > 0 and self.train and cache else None
        self._offsets = np.cumsum([0] + [len(ix) for ix in self.indices])

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def set_epoch(self, epoch: int) -> None:
        """New augmentation draws for ``epoch`` (deterministic given seed, epoch and item)."""
        self.epoch = int(epoch)

    def sampling_weights(self, ratios: Sequence[float]) -> torch.Tensor:
        """Per-image weights so that index k is drawn with probability proportional to ``ratios[k]``."""
        if len(ratios) != len(self.indices):
            raise DataError(f"mix weights {list(ratios)} must have one entry per index ({len(self.indices)})")
        w = [np.full(len(ix), float(r) / len(ix)) for ix, r in zip(self.indices, ratios)]
        return torch.as_tensor(np.concatenate(w), dtype=torch.double)

    def sampler(self, ratios: Sequence[float], generator: torch.Generator | None = None):
        """A ``WeightedRandomSampler`` drawing index k with probability proportional to ``ratios[k]``
        (e.g. SPD's CAMERA:Real = [3, 1]); ``len(self)`` draws per epoch, with replacement."""
        from torch.utils.data import WeightedRandomSampler

        return WeightedRandomSampler(self.sampling_weights(ratios), num_samples=len(self), replacement=True,
                                     generator=generator)

    def locate(self, i: int) -> tuple[AnnotationIndex, int]:
        """(index, position inside it) of global item ``i``."""
        if not 0 <= i < len(self):
            raise IndexError(f"item {i} out of range 0..{len(self) - 1}")
        k = int(np.searchsorted(self._offsets, i, side="right") - 1)
        return self.indices[k], i - int(self._offsets[k])

    def __getitem__(self, i: int) -> tuple[torch.Tensor, dict[str, Any]]:
        ix, j = self.locate(int(i))
        rec = ix[j]
        image = self._read_image(rec.image_path)  # channel order is irrelevant to the transforms; normalise swaps
        if image.shape[:2] != (rec.height, rec.width):
            raise DataError(f"{rec.image_path}: image is {image.shape[1]}x{image.shape[0]}, "
                            f"index {ix.path} says {rec.width}x{rec.height}")
        s = Sample(image=image, K=rec.K, category_set=rec.category_set, class_id=rec.class_id, R=rec.R, t=rec.t,
                   size=rec.size, box_direct=rec.box_direct, box_projected=rec.box_projected,
                   instance_id=rec.instance_id)
        keep = np.arange(len(rec))
        if self.train:
            rng = np.random.default_rng([self.seed, self.epoch, int(i)])
            loader = (lambda: self._read_mask(rec.mask_path)) if rec.mask_path else None
            s, keep = augment(s, self.augment_cfg, rng, mask_loader=loader)
        if self.input_size is not None:
            s = resize(s, *self.input_size)
        return normalise(s.image, bgr=True), self._target(rec.image_id, s, rec.symmetric[keep], rec.handle_visible[keep])

    def _read_image(self, path: str) -> np.ndarray:
        return read_bgr(path) if self.cache is None else self.cache.get(path, lambda: read_bgr(path))

    def _read_mask(self, path: str) -> np.ndarray:
        return load_mask(path) if self.cache is None else self.cache.get(path, lambda: _mask_to_cache(path))

    def _target(self, image_id: str, s: Sample, symmetric: np.ndarray, handle: np.ndarray) -> dict[str, Any]:
        W, H = s.width, s.height
        boxes = s.box_direct if self.box_source == "direct" else s.box_projected
        t = s.t
        uvw = t @ s.K.T
        uv = uvw[:, :2] / uvw[:, 2:3] if len(t) else np.zeros((0, 2))
        return {
            "image_id": image_id,
            "labels": torch.as_tensor(np.asarray(s.class_id, dtype=np.int64) - 1),
            "boxes": torch.from_numpy(_cxcywh_norm(np.asarray(boxes, dtype=np.float64).reshape(-1, 4), W, H)),
            "R": torch.as_tensor(s.R, dtype=torch.float32).reshape(-1, 3, 3),
            "t": torch.as_tensor(t, dtype=torch.float32).reshape(-1, 3),
            "size": torch.as_tensor(s.size, dtype=torch.float32).reshape(-1, 3),
            "center2d": torch.as_tensor(uv / np.array([W, H]), dtype=torch.float32).reshape(-1, 2),
            "depth": torch.as_tensor(t[:, 2] if len(t) else np.zeros(0), dtype=torch.float32),
            "K": torch.as_tensor(s.K, dtype=torch.float32),
            "symmetric": torch.as_tensor(np.asarray(symmetric, dtype=bool)),
            "handle_visible": torch.as_tensor(np.asarray(handle, dtype=bool)),
            "orig_size": torch.tensor([H, W], dtype=torch.int64),
            "size_hw": torch.tensor([H, W], dtype=torch.int64),
            "category_set": s.category_set,
        }


def collate_fn(batch: Sequence[tuple[torch.Tensor, dict[str, Any]]]) -> tuple[torch.Tensor, torch.Tensor, list[dict]]:
    """Pad images to the largest H, W of the batch (bottom/right, zeros); mask True on padding."""
    if not batch:
        raise ValueError("collate_fn: empty batch")
    Hm = max(img.shape[1] for img, _ in batch)
    Wm = max(img.shape[2] for img, _ in batch)
    images = torch.empty((len(batch), 3, Hm, Wm), dtype=batch[0][0].dtype)
    masks = torch.ones((len(batch), Hm, Wm), dtype=torch.bool)
    for k, (img, _) in enumerate(batch):
        _, h, w = img.shape
        images[k, :, :h, :w] = img
        images[k, :, h:, :] = 0  # zero only the padding (no full zero-fill pass)
        images[k, :, :h, w:] = 0
        masks[k, :h, :w] = False
    return images, masks, [t for _, t in batch]


def resolve_index_dir(name_or_dir: str, params: dict) -> Path:
    """A dataset name (``real275_train``) -> ``{paths.results}/index/real275_train``; a folder stays as is."""
    p = Path(name_or_dir)
    if (p / "meta.json").is_file():
        return p
    results = (params.get("paths") or {}).get("results", "results")
    cand = Path(results) / "index" / name_or_dir
    if (cand / "meta.json").is_file():
        return cand
    # a dataset name is a Snakemake target of the data rules; a folder of one's own is made by `yopo prepare`
    how = f"`snakemake -j2 {cand}`" if len(p.parts) == 1 else f"`python -m yopo prepare ... --out {p}`"
    raise DataError(f"{name_or_dir}: neither an index folder nor a prepared dataset under {Path(results) / 'index'} "
                    f"(run {how})")


def build_dataset(names_or_index_dirs: str | Sequence[str], params: dict, train: bool, cache: bool = True) -> YopoDataset:
    """:class:`YopoDataset` from names or folders; ``"camera25_train+real275_train"`` joins several.

    ``cache=False`` turns the decoded-image cache off whatever ``data.loader.cache_gb`` says (a run
    that reads each image once, such as a one-epoch stage, would only fill it).
    """
    if isinstance(names_or_index_dirs, (str, os.PathLike)):
        names_or_index_dirs = [n for n in str(names_or_index_dirs).split("+") if n]
    return YopoDataset([resolve_index_dir(str(n), params) for n in names_or_index_dirs], params, train, cache)
