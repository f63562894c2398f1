"""The data rules on a fresh clone with archives already in place: what an edit of a sources file re-runs."""

from __future__ import annotations

import os
import re

from helpers import fresh_clone, job_counts, snakemake

OLD, MID, NEW = 1_600_000_000, 1_650_000_000, 1_700_000_000  # mtimes, oldest to newest


def _place(path, mtime: float, text: str = "x") -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not path.exists():
        path.write_text(text)
    os.utime(path, (mtime, mtime))


def test_editing_sources_yaml_reruns_no_download_but_a_new_synthetic_manifest_does(tmp_path):
    # Filling in a sha256 makes workflow/sources.yaml newer than every archive. Re-running the
    # download would first delete the archive (~100 GB for NOCS; a hand-placed HouseCat6D archive
    # has no URL and would be lost), so it must not be scheduled. A synthetic manifest is rewritten
    # together with its archives: there a newer manifest does re-run download and extract.
    clone = fresh_clone(tmp_path / "clone")
    targets = []
    for group, archive in (("nocs", "real_test.zip"), ("housecat6d", "test_scene1.zip"),
                           ("synthetic_real", "real_test.zip")):
        _place(clone / f"data/raw/{group}/{archive}", MID)
        marker = clone / f"data/{group}/.extracted/{archive}.json"
        _place(marker, MID, "{}")
        targets.append(str(marker.relative_to(clone)))
    for split in ("train", "test"):  # the synthetic manifest's own inputs, older than it
        (clone / f"data/synthetic_src/real_{split}").mkdir(parents=True)
        os.utime(clone / f"data/synthetic_src/real_{split}", (OLD, OLD))
    _place(clone / "data/synthetic_remote/real/manifest.yaml", NEW, "synthetic_real: {archives: {}}\n")
    os.utime(clone / "workflow/sources.yaml", (NEW, NEW))
    r = snakemake(clone, *targets, "-n", "-j1")
    assert r.returncode == 0, r.stdout[-3000:]
    jobs = job_counts(r.stdout)
    assert jobs.get("data_download") == 1 and jobs.get("data_extract") == 1, (jobs, r.stdout[-3000:])
    groups = re.findall(r"wildcards: group=(\w+)", r.stdout)
    assert groups and set(groups) == {"synthetic_real"}, r.stdout[-3000:]
    assert "data_synthetic_pack" not in jobs, jobs
