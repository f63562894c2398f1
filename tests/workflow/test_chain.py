"""The embedded default end to end, shortened for CI (few images, one epoch per stage), on a fresh clone.

    python -m pytest tests/workflow/test_chain.py -q            # the CI chain (default suite)
    python -m pytest tests/workflow/test_chain.py -m slow -q    # + the lost-model resume case

Same rules, same commands as `make demo`; only params.yaml of the clone is edited (helpers.CI_PARAMS).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from helpers import CI_PARAMS, edit_params, fresh_clone, job_counts, snakemake


def _targets():
    from yopo.evaluation.tables import TABLE_TARGETS

    out = ["results/synthetic_tiny.json", "results/synthetic_tiny_joint.json"]
    # tables/synthetic.md exists once yopo.evaluation.tables maps the synthetic table
    return out + (["tables/synthetic.md"] if "synthetic" in TABLE_TARGETS else [])


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    clone = fresh_clone(tmp_path_factory.mktemp("demo"))
    edit_params(clone, CI_PARAMS)
    r = snakemake(clone, *_targets(), "--profile", "workflow/profiles/local", "--cores", "2", timeout=1500)
    assert r.returncode == 0, r.stdout[-5000:]
    return clone, r.stdout


def test_chain_generates_prepares_trains_finetunes_predicts_and_evaluates(chain):
    clone, out = chain
    jobs = job_counts(out)
    for rule in ("data_synthetic_generate", "data_prepare", "init_from_coco", "train_joint", "train_rft",
                 "predict", "evaluate_final", "evaluate_stage"):
        assert jobs.get(rule, 0) >= 1, (rule, jobs)
    for name in ("synthetic_tiny.json", "synthetic_tiny_joint.json"):
        m = json.loads((clone / "results" / name).read_text())
        assert m["protocol"] == "nocs" and m["num_images"] == 2
        assert {"IoU50", "IoU75", "10deg10cm"} <= set(m["mean"])
    run = clone / "results/runs/synthetic/tiny/base"
    assert (run / "joint/model.pt").is_file() and (run / "rft/model.pt").is_file()
    assert (run / "joint/metrics/train.tsv").read_text().startswith("step\t")
    assert list((clone / "results/viz/synthetic/tiny/base/rft/synthetic").glob("*.png"))
    assert "predict synthetic_real_test: 2/2 images" in (clone / "logs/predict/synthetic_tiny_base_rft_synthetic.log").read_text()


def test_a_second_invocation_has_nothing_to_do(chain):
    clone, _ = chain
    r = snakemake(clone, *_targets(), "-n")
    assert r.returncode == 0 and "Nothing to be done" in r.stdout, r.stdout[-2000:]


def test_the_interpreter_path_is_no_reason_to_rerun(chain):
    # `.venv/bin/python` and `.venv/bin/python3` are one interpreter: Snakemake run by either
    # (an activated venv's `python3 -m snakemake`) must not re-run every job on a changed path
    clone, _ = chain
    other = Path(sys.executable).with_name("python3.11" if Path(sys.executable).name != "python3.11" else "python3")
    if not other.exists():
        pytest.skip(f"no second name of the interpreter next to {sys.executable}")
    r = subprocess.run([str(other), "-m", "snakemake", *_targets(), "-n"], cwd=clone, text=True,
                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT, timeout=300)
    assert r.returncode == 0 and "Nothing to be done" in r.stdout, r.stdout[-2000:]


def test_only_params_that_change_a_run_retrain_it(chain):
    # logging / evaluation frequencies, the loader's workers and cache and the number of processes
    # a run is spread over leave the model as it is (yopo.config.RESUME_FREE_PARAMS; the process
    # count is a resource of the job); a loss weight does not
    clone, _ = chain
    original = (clone / "params.yaml").read_text(encoding="utf-8")
    try:
        # in the variants the demo's runs read (they override the top-level sections)
        edit_params(clone, {"variants": {
            "synthetic_demo": {"overrides": {"train": {"log_every_steps": 7, "eval_max_images": 1}}},
            "tiny": {"overrides": {"data": {"loader": {"cache_gb": 0.5}}}}},
            "distributed": {"gpus_per_node": 2}, "workflow": {"backbones": {"tiny": {"cpu_processes": 2}}}})
        r = snakemake(clone, *_targets(), "-n")
        assert r.returncode == 0 and "Nothing to be done" in r.stdout, r.stdout[-2000:]
        edit_params(clone, {"loss": {"depth": 40.0}})
        r = snakemake(clone, *_targets(), "-n")
        jobs = job_counts(r.stdout)
        assert r.returncode == 0 and jobs.get("train_joint") == 1 and jobs.get("train_rft") == 1, r.stdout[-2000:]
        assert "data_prepare" not in jobs
    finally:
        (clone / "params.yaml").write_text(original, encoding="utf-8")


@pytest.mark.slow
def test_a_lost_final_model_is_rebuilt_by_resuming_its_checkpoint(chain):
    clone, _ = chain
    run = clone / "results/runs/synthetic/tiny/base/rft"
    before = json.loads((run / "train_summary.json").read_text())["global_step"]
    rows_before = (run / "metrics/train.tsv").read_text().splitlines()
    # as if the RFT job had been killed before writing model.pt (and so before anything downstream)
    for f in (run / "model.pt", clone / "results/predictions/synthetic/tiny/base/rft/synthetic.npz",
              clone / "results/synthetic_tiny.json"):
        f.unlink()
    r = snakemake(clone, "results/synthetic_tiny.json", "--profile", "workflow/profiles/local", "--cores", "2",
                  timeout=900)
    assert r.returncode == 0, r.stdout[-4000:]
    assert job_counts(r.stdout).get("train_rft") == 1 and "train_joint" not in job_counts(r.stdout)
    assert json.loads((run / "train_summary.json").read_text())["global_step"] == before
    assert (run / "metrics/train.tsv").read_text().splitlines() == rows_before  # no step trained twice
