"""Datasets: the synthetic NOCS-format generator, converters of the official layouts,
the annotation index, and the PyTorch dataset with exact 9D augmentation.

Entry points: :func:`load_index` (read an index folder), :func:`prepare_dataset` (convert a split),
:class:`YopoDataset` / :func:`build_dataset` / :func:`collate_fn` (training batches).
"""

from __future__ import annotations

import os
from typing import Any

from .index import AnnotationIndex, ImageRecord, Instance, load_index

NOCS_DATASETS = ("real275", "camera25", "synthetic_real", "synthetic_camera")


def prepare_dataset(dataset: str, split: str, root: str | os.PathLike, out: str | os.PathLike, params: dict[str, Any],
                    workers: int = 1, progress: bool = True) -> dict[str, Any]:
    """Convert ``dataset``/``split`` under ``root`` into the index folder ``out``; returns the report."""
    prep = (params.get("data") or {}).get("prepare") or {}
    seed = int(prep.get("seed", 42))  # data.prepare.seed: RANSAC's draws, not the training seed
    if dataset in NOCS_DATASETS:
        from .nocs import prepare_nocs

        return prepare_nocs(dataset, split, root, out, prep, seed=seed, workers=workers, progress=progress)
    if dataset == "housecat6d":
        from .housecat import prepare_housecat

        return prepare_housecat(split, root, out, prep, workers=workers, progress=progress)
    from ..io import DataError

    raise DataError(f"unknown dataset {dataset!r}; known: {', '.join(NOCS_DATASETS + ('housecat6d',))}")


def __getattr__(name: str) -> Any:  # lazy: torch is imported only when the dataset is used
    if name in ("YopoDataset", "build_dataset", "collate_fn"):
        from . import dataset

        return getattr(dataset, name)
    raise AttributeError(name)


__all__ = ["AnnotationIndex", "ImageRecord", "Instance", "load_index", "prepare_dataset", "YopoDataset",
           "build_dataset", "collate_fn"]
