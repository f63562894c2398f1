"""The annotation index: one folder per (dataset, split), fast to load for 300K images.

Layout of an index folder (format version 1)::

    INDEX_DIR/
      meta.json       dataset, split, category set, root (relative to INDEX_DIR), counts,
                      model-id table, preparation settings
      images.jsonl    one JSON object per image, in index order:
                      {"image_id", "image", "mask", "depth"} (paths relative to the root)
      arrays.npz      flat numeric arrays (uncompressed, so loading is one read per array):
                        image level (N = images):   K (N,3,3) f8, width (N,) i4, height (N,) i4,
                                                    offsets (N+1,) i8 into the instance arrays
                        instance level (M):         class_id i4 (1-based), instance_id i4 (mask value),
                                                    model_idx i4 (into meta["models"]), R (M,3,3) f8,
                                                    t (M,3) f8 metres, size (M,3) f8 metres,
                                                    symmetric b1, handle_visible b1,
                                                    box_direct (M,4) f8 xyxy, box_projected (M,4) f8 xyxy
      report.json     kept / dropped counts and reasons (written by the converters)

Boxes are xyxy in pixel-edge coordinates: the left edge of pixel column 0 is x = 0, so the mask
box of SPD/NOCS (x2, y2 exclusive) is used as is, and the projected box is the tight box of the
8 projected cuboid corners (continuous pixel coordinates, pixel centres at integers) plus 0.5,
not clipped to the image. A horizontal flip maps an edge coordinate x to W - x.
Poses are in the OpenCV camera frame: x_cam = R x_obj + t, R proper (det +1), the object
frame the NOCS canonical frame (y up), ``size`` the metric extents along the object axes.

The whole folder is written to a temporary sibling and renamed into place, so a reader never
sees a half-written index. :func:`load_index` checks every invariant it relies on.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from ..categories import CATEGORY_SETS, CategorySet
from ..io import DataError, atomic_directory, atomic_write, read_json, write_json_atomic

FORMAT_VERSION = 1

_INSTANCE_FIELDS = (
    "class_id",
    "instance_id",
    "model_idx",
    "R",
    "t",
    "size",
    "symmetric",
    "handle_visible",
    "box_direct",
    "box_projected",
)


@dataclass
class Instance:
    """One annotated object of an image (see the module docstring for frames and units)."""

    class_id: int
    instance_id: int
    model_id: str
    R: np.ndarray
    t: np.ndarray
    size: np.ndarray
    symmetric: bool
    handle_visible: bool
    box_direct: np.ndarray
    box_projected: np.ndarray


@dataclass
class ImageRecord:
    """One image of the index with its instances as parallel arrays (length N)."""

    image_id: str
    image_path: str
    mask_path: str | None
    depth_path: str | None
    K: np.ndarray
    width: int
    height: int
    category_set: str
    class_id: np.ndarray
    instance_id: np.ndarray
    model_id: list[str]
    R: np.ndarray
    t: np.ndarray
    size: np.ndarray
    symmetric: np.ndarray
    handle_visible: np.ndarray
    box_direct: np.ndarray
    box_projected: np.ndarray

    def __len__(self) -> int:
        return int(len(self.class_id))

    @property
    def instances(self) -> list[Instance]:
        """The instances as a list of :class:`Instance` (convenient, slower than the arrays)."""
        return [
            Instance(
                int(self.class_id[i]), int(self.instance_id[i]), self.model_id[i], self.R[i], self.t[i],
                self.size[i], bool(self.symmetric[i]), bool(self.handle_visible[i]), self.box_direct[i],
                self.box_projected[i],
            )
            for i in range(len(self))
        ]


@dataclass
class IndexBuilder:
    """Accumulates images and instances, then writes an index folder atomically."""

    dataset: str
    split: str
    category_set: str
    root: str
    settings: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.category_set not in CATEGORY_SETS:
            raise ValueError(f"unknown category set {self.category_set!r}")
        self._images: list[dict[str, Any]] = []
        self._K: list[np.ndarray] = []
        self._wh: list[tuple[int, int]] = []
        self._counts: list[int] = []
        self._inst: dict[str, list[Any]] = {k: [] for k in _INSTANCE_FIELDS}
        self._models: dict[str, int] = {}

    def __len__(self) -> int:
        return len(self._images)

    @property
    def num_instances(self) -> int:
        return int(sum(self._counts))

    def add_image(
        self,
        image_id: str,
        image: str,
        K: np.ndarray,
        width: int,
        height: int,
        instances: Sequence[dict[str, Any]],
        mask: str | None = None,
        depth: str | None = None,
    ) -> None:
        """Add one image; ``instances`` are dicts with the :class:`Instance` fields (``model_id`` a str).

        Paths are relative to the index root. Each instance is checked here (rotation proper,
        finite, positive size and depth) so an invalid label can never reach the file.
        """
        cats = CATEGORY_SETS[self.category_set]
        K = np.asarray(K, dtype=np.float64).reshape(3, 3)
        for inst in instances:
            where = f"{image_id}: instance {inst.get('instance_id')}"
            cid = int(inst["class_id"])
            if not 1 <= cid <= cats.num_classes:
                raise DataError(f"{where}: class id {cid} outside 1..{cats.num_classes} of {cats.name}")
            R = np.asarray(inst["R"], dtype=np.float64)
            t = np.asarray(inst["t"], dtype=np.float64)
            size = np.asarray(inst["size"], dtype=np.float64)
            check_pose(R, t, size, where)
            for k in _INSTANCE_FIELDS:
                if k == "model_idx":
                    self._inst[k].append(self._models.setdefault(str(inst["model_id"]), len(self._models)))
                elif k in ("R", "t", "size"):
                    self._inst[k].append({"R": R, "t": t, "size": size}[k])
                else:
                    self._inst[k].append(inst[k])
        self._images.append({"image_id": image_id, "image": image, "mask": mask, "depth": depth})
        self._K.append(K)
        self._wh.append((int(width), int(height)))
        self._counts.append(len(instances))

    def write(self, out_dir: str | os.PathLike, report: dict[str, Any] | None = None) -> Path:
        """Write the index folder (and ``report.json``) to ``out_dir`` atomically; return its path.

        An existing index there is replaced as a whole; any other existing path is refused
        (:func:`check_index_out`).
        """
        out_dir = Path(out_dir)
        if not self._images:
            raise DataError(f"{out_dir}: refusing to write an empty index ({self.dataset} {self.split})")
        check_index_out(out_dir)
        with atomic_directory(out_dir) as tmp:
            M = self.num_instances
            arrays = {
                "K": np.stack(self._K).astype(np.float64),
                "width": np.array([w for w, _ in self._wh], dtype=np.int32),
                "height": np.array([h for _, h in self._wh], dtype=np.int32),
                "offsets": np.concatenate([[0], np.cumsum(self._counts)]).astype(np.int64),
                "class_id": np.array(self._inst["class_id"], dtype=np.int32).reshape(M),
                "instance_id": np.array(self._inst["instance_id"], dtype=np.int32).reshape(M),
                "model_idx": np.array(self._inst["model_idx"], dtype=np.int32).reshape(M),
                "R": np.array(self._inst["R"], dtype=np.float64).reshape(M, 3, 3),
                "t": np.array(self._inst["t"], dtype=np.float64).reshape(M, 3),
                "size": np.array(self._inst["size"], dtype=np.float64).reshape(M, 3),
                "symmetric": np.array(self._inst["symmetric"], dtype=bool).reshape(M),
                "handle_visible": np.array(self._inst["handle_visible"], dtype=bool).reshape(M),
                "box_direct": np.array(self._inst["box_direct"], dtype=np.float64).reshape(M, 4),
                "box_projected": np.array(self._inst["box_projected"], dtype=np.float64).reshape(M, 4),
            }
            with atomic_write(tmp / "arrays.npz", "wb") as fh:
                np.savez(fh, **arrays)
            with atomic_write(tmp / "images.jsonl", "w") as fh:
                for rec in self._images:
                    fh.write(json.dumps(rec, separators=(",", ":")) + "\n")
            root_rel = os.path.relpath(Path(self.root).resolve(), out_dir.resolve())
            meta = {
                "format_version": FORMAT_VERSION,
                "dataset": self.dataset,
                "split": self.split,
                "category_set": self.category_set,
                "classes": list(CATEGORY_SETS[self.category_set].classes),
                "root": root_rel,
                "num_images": len(self._images),
                "num_instances": M,
                "models": sorted(self._models, key=self._models.__getitem__),
                "settings": self.settings,
            }
            write_json_atomic(tmp / "meta.json", meta)
            if report is not None:
                write_json_atomic(tmp / "report.json", report)
        return out_dir


def check_index_out(out_dir: str | os.PathLike) -> None:
    """Refuse an existing ``out_dir`` that is not an annotation index (no ``meta.json``): writing
    an index replaces the folder as a whole, so a user's folder or file there would be deleted."""
    out_dir = Path(out_dir)
    if (out_dir.exists() or out_dir.is_symlink()) and not (out_dir / "meta.json").is_file():
        raise DataError(f"{out_dir}: exists and is not an annotation index (no meta.json); refusing to replace it")


def check_pose(R: np.ndarray, t: np.ndarray, size: np.ndarray, where: str, atol: float = 1e-3) -> None:
    """Raise :class:`DataError` naming ``where`` unless R is a proper rotation and t, size are valid."""
    if R.shape != (3, 3) or t.shape != (3,) or size.shape != (3,):
        raise DataError(f"{where}: pose shapes R{R.shape} t{t.shape} size{size.shape}, expected (3,3) (3,) (3,)")
    if not (np.isfinite(R).all() and np.isfinite(t).all() and np.isfinite(size).all()):
        raise DataError(f"{where}: pose or size contains NaN/inf (R={R.tolist()}, t={t.tolist()}, size={size.tolist()})")
    det = float(np.linalg.det(R))
    if abs(det - 1.0) > atol or np.abs(R.T @ R - np.eye(3)).max() > atol:
        raise DataError(f"{where}: rotation is not proper orthonormal (det={det:.6f})")
    if (size <= 0).any():
        raise DataError(f"{where}: non-positive metric size {size.tolist()}")
    if t[2] <= 0:
        raise DataError(f"{where}: object behind the camera (t_z={t[2]:.4f} m)")


class AnnotationIndex:
    """A loaded index folder: ``len(index)``, ``index[i] -> ImageRecord``, ``index.category_set``."""

    def __init__(self, path: str | os.PathLike, root: str | os.PathLike | None = None) -> None:
        self.path = Path(path)
        meta_path = self.path / "meta.json"
        if not meta_path.is_file():
            raise DataError(f"{self.path}: not an annotation index (no meta.json); run `python -m yopo prepare`")
        self.meta: dict[str, Any] = read_json(meta_path)
        if self.meta.get("format_version") != FORMAT_VERSION:
            raise DataError(f"{meta_path}: format_version {self.meta.get('format_version')!r}, expected {FORMAT_VERSION}")
        self.category_set_name: str = self.meta["category_set"]
        if self.category_set_name not in CATEGORY_SETS:
            raise DataError(f"{meta_path}: unknown category_set {self.category_set_name!r}")
        self.root = Path(root) if root is not None else (self.path / self.meta["root"]).resolve()
        try:
            with np.load(self.path / "arrays.npz", allow_pickle=False) as z:
                self.arrays = {k: z[k] for k in z.files}
        except FileNotFoundError:
            raise DataError(f"{self.path / 'arrays.npz'}: file not found") from None
        except Exception as exc:
            raise DataError(f"{self.path / 'arrays.npz'}: unreadable ({type(exc).__name__}: {exc})") from None
        with open(self.path / "images.jsonl", encoding="utf-8") as fh:
            self.images = [json.loads(line) for line in fh if line.strip()]
        n = len(self.images)
        off = self.arrays["offsets"]
        if len(self.arrays["K"]) != n or len(off) != n + 1 or off[-1] != len(self.arrays["class_id"]):
            raise DataError(f"{self.path}: images.jsonl ({n} lines) and arrays.npz disagree; re-run prepare")
        self.models: list[str] = self.meta["models"]

    @property
    def category_set(self) -> CategorySet:
        return CATEGORY_SETS[self.category_set_name]

    @property
    def dataset(self) -> str:
        return self.meta["dataset"]

    @property
    def split(self) -> str:
        return self.meta["split"]

    @property
    def num_instances(self) -> int:
        return int(self.arrays["offsets"][-1])

    def __len__(self) -> int:
        return len(self.images)

    def __iter__(self) -> Iterator[ImageRecord]:
        for i in range(len(self)):
            yield self[i]

    def _path(self, rel: str | None) -> str | None:
        return None if rel is None else str(self.root / rel)

    def __getitem__(self, i: int) -> ImageRecord:
        if not -len(self) <= i < len(self):
            raise IndexError(f"image {i} out of range for index {self.path} of {len(self)} images")
        i = i % len(self)
        a = self.arrays
        s, e = int(a["offsets"][i]), int(a["offsets"][i + 1])
        img = self.images[i]
        return ImageRecord(
            image_id=img["image_id"],
            image_path=self._path(img["image"]),
            mask_path=self._path(img.get("mask")),
            depth_path=self._path(img.get("depth")),
            K=a["K"][i].copy(),
            width=int(a["width"][i]),
            height=int(a["height"][i]),
            category_set=self.category_set_name,
            class_id=a["class_id"][s:e].copy(),
            instance_id=a["instance_id"][s:e].copy(),
            model_id=[self.models[j] for j in a["model_idx"][s:e]],
            R=a["R"][s:e].copy(),
            t=a["t"][s:e].copy(),
            size=a["size"][s:e].copy(),
            symmetric=a["symmetric"][s:e].copy(),
            handle_visible=a["handle_visible"][s:e].copy(),
            box_direct=a["box_direct"][s:e].copy(),
            box_projected=a["box_projected"][s:e].copy(),
        )

    def report(self) -> dict[str, Any] | None:
        """The preparation report next to the index, or None if absent."""
        p = self.path / "report.json"
        return read_json(p) if p.is_file() else None


def load_index(path: str | os.PathLike, root: str | os.PathLike | None = None) -> AnnotationIndex:
    """Load an index folder written by ``python -m yopo prepare``.

    ``root`` overrides the dataset root recorded in ``meta.json`` (relative to the index), e.g.
    after moving the extracted data. Raises :class:`DataError` naming the file on any problem.
    """
    return AnnotationIndex(path, root)
