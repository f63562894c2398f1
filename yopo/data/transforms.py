"""Exact 9D augmentation: horizontal flips, pixel translations and resizing that keep K, R, t consistent.

The paper augments with random pixel translations and horizontal flips. Every operation here
changes the image and the camera together, so that projecting the (new) labelled cuboid with
the (new) K lands exactly on the (new) pixels:

* **translation** by (dx, dy) integer pixels: content moves, the principal point moves with it
  (cx += dx, cy += dy); R, t, size are unchanged. Uncovered pixels are filled with 0; boxes are
  shifted; an instance cut by the border gets the box of its visible mask pixels (the mask is
  decoded only then); an instance with no pixel left in the image is removed.
* **horizontal flip** of a W-pixel-wide image: pixel u -> W - 1 - u, cx' = W - 1 - cx. The
  flipped image is what a camera sees of the *mirrored* scene M X, M = diag(-1, 1, 1) (camera x
  reflected). A mirrored object point is M (R p + t) = (M R M_c)(M_c p) + M t for any reflection
  M_c of the object frame, so the label becomes ``R' = M R M_c`` (a proper rotation, det +1),
  ``t' = M t``, size unchanged, and the object seen is the mirrored instance ``M_c p``.
  **Our choice of M_c per category** (:data:`CANONICAL_MIRROR`): the reflection that maps the
  category's canonical shape onto itself, so that a mirrored instance is again a valid member
  of the category in its canonical frame. In the NOCS frame (y up, front along z) bottles,
  bowls, cans, cameras and laptops are left-right symmetric, M_c = diag(-1, 1, 1) (x); a mug has
  its handle along +x (SPD re-centres mugs by shifting x), so mirroring x would put the handle
  at -x, which no canonical mug has: for mugs M_c = diag(1, 1, -1) (z), which keeps the handle at
  +x. (With M_c = M for every class the label would still be exact, but flipped mugs would teach
  the network a second, handle-at -x canonical frame.) HouseCat6D cup and teapot (handles) use z
  by the same argument; this is by analogy, not verified against the HouseCat6D meshes.
  Symmetry flags and handle visibility are unchanged by a mirror.
* **resize** to (W', H') (``train.input_size``, or DINO-style multi-scale with
  ``train.augment.multiscale`` = shorter sides and ``max_size``, drawn per image in training): K scaled about pixel centres (``yopo.geometry.camera.scale_intrinsics``);
  boxes (pixel-edge coordinates) scale by (W'/W, H'/H).

Boxes are xyxy in pixel-edge coordinates (see ``yopo.data.index``): a flip maps x to W - x.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

import cv2
import numpy as np

from ..categories import CATEGORY_SETS
from ..geometry.boxes import mask_to_box
from ..geometry.camera import MIRROR_X, flip_intrinsics, scale_intrinsics, translate_intrinsics

_MX = np.diag([-1.0, 1.0, 1.0])
_MZ = np.diag([1.0, 1.0, -1.0])
# Object-frame reflection M_c used when an image is flipped (see the module docstring).
CANONICAL_MIRROR: dict[tuple[str, str], str] = {
    ("nocs", "mug"): "z",
    ("housecat", "cup"): "z",
    ("housecat", "teapot"): "z",
}


def canonical_mirror(category_set: str, class_ids: np.ndarray) -> np.ndarray:
    """The (N, 3, 3) object-frame reflections M_c of 1-based ``class_ids`` of ``category_set``."""
    cats = CATEGORY_SETS[category_set]
    out = np.empty((len(class_ids), 3, 3))
    for i, c in enumerate(np.asarray(class_ids).reshape(-1)):
        out[i] = _MZ if CANONICAL_MIRROR.get((category_set, cats.class_name(int(c))), "x") == "z" else _MX
    return out


@dataclass
class Sample:
    """An image with its camera and per-instance 9D labels (N instances), as the transforms see it.

    image: HxWx3 uint8 (RGB or BGR: the transforms do not care); K (3, 3); R (N, 3, 3); t (N, 3) m; size (N, 3) m; boxes (N, 4) xyxy
    pixel-edge (direct and projected); mask: optional HxW instance-id map transformed with the
    image; with it (and ``instance_id``) a translation recomputes the direct box of an instance cut
    by the image border from its visible pixels, which is exact; without it the box is clipped.
    """

    image: np.ndarray
    K: np.ndarray
    category_set: str
    class_id: np.ndarray
    R: np.ndarray
    t: np.ndarray
    size: np.ndarray
    box_direct: np.ndarray
    box_projected: np.ndarray
    mask: np.ndarray | None = None
    instance_id: np.ndarray | None = None  # mask value of each instance (needed with ``mask``)

    @property
    def width(self) -> int:
        return int(self.image.shape[1])

    @property
    def height(self) -> int:
        return int(self.image.shape[0])


def hflip(s: Sample) -> Sample:
    """Mirror the image left-right; K, R, t and boxes follow exactly (module docstring)."""
    W = s.width
    Mc = canonical_mirror(s.category_set, s.class_id)
    R = np.einsum("ij,njk,nkl->nil", MIRROR_X, s.R, Mc)
    t = s.t @ MIRROR_X.T

    def flip_boxes(b: np.ndarray) -> np.ndarray:
        return np.stack([W - b[:, 2], b[:, 1], W - b[:, 0], b[:, 3]], axis=1) if len(b) else b.copy()

    return replace(
        s,
        image=cv2.flip(s.image, 1),
        mask=None if s.mask is None else cv2.flip(s.mask, 1),
        K=flip_intrinsics(s.K, W),
        R=R,
        t=t,
        box_direct=flip_boxes(s.box_direct),
        box_projected=flip_boxes(s.box_projected),
    )


def _shift(img: np.ndarray, dx: int, dy: int, fill: int = 0) -> np.ndarray:
    out = np.full_like(img, fill)
    H, W = img.shape[:2]
    xs, xd = (0, dx) if dx >= 0 else (-dx, 0)
    ys, yd = (0, dy) if dy >= 0 else (-dy, 0)
    w, h = W - abs(dx), H - abs(dy)
    if w > 0 and h > 0:
        out[yd : yd + h, xd : xd + w] = img[ys : ys + h, xs : xs + w]
    return out


def translate(s: Sample, dx: int, dy: int, mask_fill: int = 255) -> tuple[Sample, np.ndarray]:
    """Shift the image content by (dx, dy) integer pixels; cx, cy shift with it; R, t unchanged.

    Returns the new sample and a boolean (N,) array of the instances that are still visible
    (mask box not entirely outside the image); the caller drops the others. Direct boxes are
    clipped to the image; projected boxes are shifted but not clipped.
    """
    d = np.array([dx, dy, dx, dy], dtype=np.float64)
    shifted = s.box_direct + d
    bd = shifted.copy()
    bd[:, 0::2] = bd[:, 0::2].clip(0, s.width)
    bd[:, 1::2] = bd[:, 1::2].clip(0, s.height)
    visible = (bd[:, 2] > bd[:, 0]) & (bd[:, 3] > bd[:, 1])
    mask = None if s.mask is None else _shift(s.mask, dx, dy, mask_fill)
    if mask is not None and s.instance_id is not None:
        cut = visible & (np.abs(bd - shifted).max(axis=1) > 0)
        for k in np.nonzero(cut)[0]:
            b = mask_to_box(mask == s.instance_id[k])
            if b is None:
                visible[k] = False
            else:
                bd[k] = b
    out = replace(
        s,
        image=_shift(s.image, dx, dy),
        mask=mask,
        K=translate_intrinsics(s.K, dx, dy),
        box_direct=bd,
        box_projected=s.box_projected + d,
    )
    return out, visible


def cut_by_border(s: Sample, dx: int, dy: int, flip: bool) -> bool:
    """Whether flipping (if ``flip``) then shifting by (dx, dy) cuts any direct box at the image border."""
    b = s.box_direct
    if flip:
        b = np.stack([s.width - b[:, 2], b[:, 1], s.width - b[:, 0], b[:, 3]], axis=1) if len(b) else b
    b = b + np.array([dx, dy, dx, dy])
    return bool(((b[:, 0] < 0) | (b[:, 1] < 0) | (b[:, 2] > s.width) | (b[:, 3] > s.height)).any())


def resize(s: Sample, width: int, height: int) -> Sample:
    """Resize to (width, height) (bilinear; nearest for the mask); K and boxes scaled accordingly."""
    if (width, height) == (s.width, s.height):
        return s
    sx, sy = width / s.width, height / s.height
    sc = np.array([sx, sy, sx, sy])
    return replace(
        s,
        image=cv2.resize(s.image, (width, height), interpolation=cv2.INTER_LINEAR),
        mask=None if s.mask is None else cv2.resize(s.mask, (width, height), interpolation=cv2.INTER_NEAREST),
        K=scale_intrinsics(s.K, sx, sy),
        box_direct=s.box_direct * sc,
        box_projected=s.box_projected * sc,
    )


def select(s: Sample, keep: np.ndarray) -> Sample:
    """The sample restricted to the instances where ``keep`` is true."""
    return replace(s, class_id=s.class_id[keep], R=s.R[keep], t=s.t[keep], size=s.size[keep],
                   box_direct=s.box_direct[keep], box_projected=s.box_projected[keep],
                   instance_id=None if s.instance_id is None else s.instance_id[keep])


@dataclass(frozen=True)
class AugmentConfig:
    """``train.augment`` of params.yaml: enabled, hflip_prob, max_translate_px."""

    enabled: bool = True
    hflip_prob: float = 0.5
    max_translate_px: int = 32
    multiscale: tuple[int, ...] | None = None
    max_size: int = 1333
    exact_cut_boxes: bool = True

    @classmethod
    def from_params(cls, params: dict) -> "AugmentConfig":
        a = (params.get("train") or {}).get("augment") or {}
        ms = a.get("multiscale")
        return cls(bool(a.get("enabled", True)), float(a.get("hflip_prob", 0.5)), int(a.get("max_translate_px", 32)),
                   tuple(int(v) for v in ms) if ms else None, int(a.get("max_size", 1333)),
                   bool(a.get("exact_cut_boxes", True)))


def multiscale_size(width: int, height: int, short: int, max_size: int) -> tuple[int, int]:
    """DINO ``RandomResize`` target size: shorter side ``short``, longer side capped at ``max_size``."""
    lo, hi = min(width, height), max(width, height)
    if hi / lo * short > max_size:
        short = int(round(max_size * lo / hi))
    if width <= height:
        return short, int(round(short * height / width))
    return int(round(short * width / height)), short


def augment(s: Sample, cfg: AugmentConfig, rng: np.random.Generator,
            mask_loader: Callable[[], np.ndarray] | None = None) -> tuple[Sample, np.ndarray]:
    """The paper's training augmentation: a horizontal flip with ``hflip_prob``, then a translation by
    integers drawn uniformly from [-max_translate_px, max_translate_px]. Returns (sample, kept indices).

    ``mask_loader`` (returns the instance-id mask of the un-augmented image) is called only when
    the drawn translation cuts an object at the border, so its direct box can be recomputed
    exactly from the visible pixels; the common case decodes no mask.
    """
    idx = np.arange(len(s.class_id))
    if not cfg.enabled:
        return s, idx
    flip = cfg.hflip_prob > 0 and rng.random() < cfg.hflip_prob
    m = cfg.max_translate_px
    dx, dy = (int(v) for v in rng.integers(-m, m + 1, size=2)) if m > 0 else (0, 0)
    if ((dx or dy) and cfg.exact_cut_boxes and s.mask is None and mask_loader is not None
            and cut_by_border(s, dx, dy, flip)):
        s = replace(s, mask=mask_loader())
    if flip:
        s = hflip(s)
    if m > 0:
        if dx or dy:
            s, vis = translate(s, dx, dy)
            if not vis.all():
                s, idx = select(s, vis), idx[vis]
    if cfg.multiscale:
        short = int(cfg.multiscale[int(rng.integers(len(cfg.multiscale)))])
        s = resize(s, *multiscale_size(s.width, s.height, short, cfg.max_size))
    return s, idx
