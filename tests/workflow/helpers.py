"""Shared helpers of the workflow tests: a fresh copy of the repository and Snakemake runs in it."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[2]
SNAKEMAKE = str(Path(sys.executable).with_name("snakemake"))
DVC = str(Path(sys.executable).with_name("dvc"))
# What a fresh clone holds that the workflow reads (results/, data/, logs/ ... are not copied).
TRACKED = ("Snakefile", "params.yaml", "dvc.yaml", ".dvc", ".dvcignore", "workflow", "yopo", "pyproject.toml")


def fresh_clone(dest: Path) -> Path:
    """Copy the workflow's tracked inputs into ``dest`` (no results, data or .snakemake)."""
    dest.mkdir(parents=True, exist_ok=True)
    for name in TRACKED:
        src = REPO / name
        if not src.exists():
            continue
        if src.is_dir():
            shutil.copytree(src, dest / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy2(src, dest / name)
    return dest


def edit_params(root: Path, updates: dict) -> None:
    """Merge ``updates`` (nested dict) into ``root/params.yaml``."""

    def merge(a: dict, b: dict) -> dict:
        for k, v in b.items():
            a[k] = merge(a.get(k) or {}, v) if isinstance(v, dict) and isinstance(a.get(k), dict) else v
        return a

    path = root / "params.yaml"
    params = yaml.safe_load(path.read_text(encoding="utf-8"))
    path.write_text(yaml.safe_dump(merge(params, updates), sort_keys=False), encoding="utf-8")


def snakemake(root: Path, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run snakemake in ``root`` (targets first in ``args``); stdout and stderr together."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run([SNAKEMAKE, *args], cwd=root, env=env, text=True, stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, timeout=timeout)


def job_counts(output: str) -> dict[str, int]:
    """The 'Job stats' table of a snakemake (dry) run as {rule: count}."""
    counts: dict[str, int] = {}
    lines = output.splitlines()
    for i, line in enumerate(lines):
        if line.startswith("Job stats:"):
            for row in lines[i + 3:]:
                parts = row.split()
                if len(parts) != 2 or not parts[1].isdigit():
                    break
                counts[parts[0]] = int(parts[1])
            break
    return counts


# A chain short enough for CI: few images, one epoch per stage, a short time cap.
CI_PARAMS = {
    "data": {"synthetic": {"real": {"train": 4, "test": 2}, "camera": {"train": 4, "test": 0},
                           "width": 320, "height": 240}},
    "workflow": {"viz_images": 1},
    "variants": {"synthetic_demo": {"overrides": {
        "train": {"epochs": 1, "max_minutes": 1.0, "eval_max_images": 2, "checkpoint_every_steps": 1,
                  "log_every_steps": 1, "lr_drop_epochs": []},
        "finetune": {"epochs": 1, "lr_drop_epochs": []},
    }}},
}
