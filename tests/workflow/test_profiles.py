"""The local and SLURM profiles: keys Snakemake 9 and snakemake-executor-plugin-slurm understand."""

from __future__ import annotations

import ast

import yaml

from helpers import REPO

PROFILES = REPO / "workflow" / "profiles"


def _resources(entries):
    out = {}
    for e in entries:
        key, _, value = e.partition("=")
        out[key] = ast.literal_eval(value)  # Snakemake evaluates these: strings must be quoted
    return out


def test_local_profile():
    p = yaml.safe_load((PROFILES / "local" / "config.yaml").read_text())
    assert p["rerun-incomplete"] is True and p["cores"] == "all"
    assert _resources(p["resources"])["gpu"] >= 1
    assert _resources(p["default-resources"])["gpu"] == 0


def test_slurm_profile_maps_gpus_and_resumes():
    p = yaml.safe_load((PROFILES / "slurm" / "config.yaml").read_text())
    assert p["executor"] == "slurm" and p["rerun-incomplete"] is True
    assert isinstance(p["jobs"], int) and p["cores"] >= 64  # else every job's threads would be scaled to 1
    res = _resources(p["default-resources"])
    assert isinstance(res["slurm_partition"], str) and res["gpu"] == 0 and res["runtime"] > 0
