"""Category lists, symmetry sets and camera intrinsics of the supported datasets.

One source of truth: every other module imports these names instead of
repeating them. Class ids are 1-based in the datasets' own order; id 0 is
background / distractor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CategorySet:
    """The categories of one benchmark.

    Attributes:
        name: short name of the set ("nocs", "housecat").
        classes: class names in id order; ``classes[i]`` has id ``i + 1``.
        symmetric: names of the classes that are rotationally symmetric about
            the object y axis (always, regardless of handle visibility).
        handle_symmetric: names of the classes that are symmetric only when
            their handle is not visible (NOCS "mug").
    """

    name: str
    classes: tuple[str, ...]
    symmetric: frozenset[str]
    handle_symmetric: frozenset[str]

    @property
    def num_classes(self) -> int:
        return len(self.classes)

    def class_id(self, name: str) -> int:
        """1-based id of ``name``; raises ``KeyError`` naming the valid names."""
        try:
            return self.classes.index(name) + 1
        except ValueError:
            raise KeyError(f"unknown class {name!r} for {self.name}; valid: {', '.join(self.classes)}") from None

    def class_name(self, class_id: int) -> str:
        """Name of the 1-based ``class_id``; raises ``KeyError`` for ids out of range."""
        if not 1 <= int(class_id) <= len(self.classes):
            raise KeyError(f"class id {class_id} out of range 1..{len(self.classes)} for {self.name}")
        return self.classes[int(class_id) - 1]

    def is_symmetric(self, class_id: int, handle_visible: bool | int = True) -> bool:
        """Whether an instance counts as y-symmetric (NOCS protocol rule)."""
        name = self.class_name(class_id)
        return name in self.symmetric or (name in self.handle_symmetric and not bool(handle_visible))

    def symmetric_mask(self, class_ids: np.ndarray, handle_visible: np.ndarray | None = None) -> np.ndarray:
        """Vectorised :meth:`is_symmetric` over arrays of 1-based ids."""
        class_ids = np.asarray(class_ids, dtype=np.int64)
        if handle_visible is None:
            handle_visible = np.ones_like(class_ids)
        handle_visible = np.asarray(handle_visible).astype(bool)
        always = np.array([n in self.symmetric for n in self.classes], dtype=bool)
        handle = np.array([n in self.handle_symmetric for n in self.classes], dtype=bool)
        idx = np.clip(class_ids - 1, 0, len(self.classes) - 1)
        return always[idx] | (handle[idx] & ~handle_visible)


# NOCS order (CAMERA25, REAL275): synset_names = ['BG', 'bottle', 'bowl', 'camera', 'can', 'laptop', 'mug'].
NOCS = CategorySet(
    name="nocs",
    classes=("bottle", "bowl", "camera", "can", "laptop", "mug"),
    symmetric=frozenset({"bottle", "bowl", "can"}),
    handle_symmetric=frozenset({"mug"}),
)

# HouseCat6D ids 1..10; bottle, can and glass are symmetric in its evaluation code; no mug.
HOUSECAT = CategorySet(
    name="housecat",
    classes=("box", "bottle", "can", "cup", "remote", "teapot", "cutlery", "glass", "shoe", "tube"),
    symmetric=frozenset({"bottle", "can", "glass"}),
    handle_symmetric=frozenset(),
)

CATEGORY_SETS: dict[str, CategorySet] = {"nocs": NOCS, "housecat": HOUSECAT}

# ShapeNet synsets of the NOCS classes (CAMERA meta lines name these).
NOCS_SYNSETS: dict[str, str] = {
    "bottle": "02876657",
    "bowl": "02880940",
    "camera": "02942699",
    "can": "02946921",
    "laptop": "03642806",
    "mug": "03797390",
}

# Pinhole intrinsics (fx, fy, cx, cy) of the NOCS datasets, identical in NOCS, SPD and DMSR.
CAMERA_INTRINSICS = (577.5, 577.5, 319.5, 239.5)
REAL_INTRINSICS = (591.0125, 590.16775, 322.525, 244.11084)
NOCS_IMAGE_SIZE = (640, 480)  # (width, height)


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """3x3 pinhole matrix K (OpenCV convention) from its four parameters."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


NOCS_IMAGE_SIZE = (640, 480)  # (width, height) of every official CAMERA25 / REAL275 image


def scaled_intrinsics(params: tuple[float, float, float, float], width: int, height: int) -> np.ndarray:
    """K of a ``width`` x ``height`` image showing the same view as a 640 x 480 image with ``params``
    = (fx, fy, cx, cy).

    The image is stretched by (sx, sy) = (width / 640, height / 480) about the pixel *edges*: with
    pixel centres at integer coordinates, the continuous point x maps to sx (x + 0.5) - 0.5, so
    cx' = sx (cx + 0.5) - 0.5 and fx' = sx fx (likewise in y). At 640 x 480 this is the identity,
    bit for bit (adding and removing 0.5 is exact for the NOCS principal points).
    """
    fx, fy, cx, cy = params
    sx, sy = width / float(NOCS_IMAGE_SIZE[0]), height / float(NOCS_IMAGE_SIZE[1])
    return intrinsics_matrix(fx * sx, fy * sy, sx * (cx + 0.5) - 0.5, sy * (cy + 0.5) - 0.5)


def dataset_intrinsics(flavour: str, width: int = 640, height: int = 480) -> np.ndarray:
    """K of a ``width`` x ``height`` image of a REAL (``"real"``) or CAMERA (``"camera"``) dataset:
    :func:`scaled_intrinsics` of its 640 x 480 intrinsics. The NOCS reader and the synthetic
    generator both take K from here, so generated files read back with the K they were rendered with."""
    params = {"real": REAL_INTRINSICS, "camera": CAMERA_INTRINSICS}
    if flavour not in params:
        raise ValueError(f"unknown NOCS flavour {flavour!r} (real or camera)")
    return scaled_intrinsics(params[flavour], width, height)
