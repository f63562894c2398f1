"""dvc.yaml: valid for DVC, one owner per file, stages that call Snakemake targets, params that exist."""

from __future__ import annotations

import re
import subprocess

import pytest
import yaml

from helpers import DVC, REPO, fresh_clone, snakemake

DVC_YAML = yaml.safe_load((REPO / "dvc.yaml").read_text(encoding="utf-8"))
STAGES = DVC_YAML["stages"]
PARAMS = yaml.safe_load((REPO / "params.yaml").read_text(encoding="utf-8"))


def _paths(entries):
    for e in entries or []:
        yield (next(iter(e)) if isinstance(e, dict) else e), (next(iter(e.values())) if isinstance(e, dict) else {})


def _owned(stage):
    return [p for key in ("outs", "metrics", "plots") for p, _ in _paths(stage.get(key))]


def test_dvc_accepts_the_pipeline():
    r = subprocess.run([DVC, "stage", "list"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert set(STAGES) <= set(line.split()[0] for line in r.stdout.splitlines() if line.strip())


def test_every_file_has_one_owner_and_no_owned_path_is_inside_another():
    owner = {}
    for name, st in STAGES.items():
        for p in _owned(st):
            assert p not in owner, f"{p} is an out of both {owner[p]} and {name}"
            owner[p] = name
    for p in owner:
        for q in owner:
            assert p == q or not q.startswith(p.rstrip("/") + "/"), f"{q} lies inside {p}"


def test_stages_call_snakemake_with_targets_first_and_depend_on_the_code():
    for name, st in STAGES.items():
        cmd = st["cmd"].split()
        assert cmd[0] == "snakemake", name
        first_option = next(i for i, w in enumerate(cmd) if w.startswith("-"))
        assert first_option >= 2, f"{name}: targets must come before options"
        if name.startswith(("table", "synthetic", "inference")):
            assert {"Snakefile", "workflow", "yopo"} <= set(st["deps"]), name


def test_checkpoints_persist_and_metrics_are_results():
    for name, st in STAGES.items():
        for p, opts in _paths(st.get("outs")):
            if p.endswith("model.pt"):
                assert opts.get("persist") is True, (name, p)
        for p, _ in _paths(st.get("metrics")):
            assert p.startswith("results/") and p.endswith(".json"), (name, p)
        for p, opts in _paths(st.get("plots")):
            assert p.endswith("metrics/train.tsv") and opts.get("x") == "step", (name, p)


def test_stage_params_exist_in_params_yaml():
    for name, st in STAGES.items():
        for key in st.get("params", []):
            node = PARAMS
            for part in key.split("."):
                assert isinstance(node, dict) and part in node, f"{name}: params key {key} not in params.yaml"
                node = node[part]


def test_table_stages_own_the_metrics_of_their_rows():
    from yopo.evaluation.tables import TABLE_TARGETS

    metrics = {p: n for n, st in STAGES.items() for p, _ in _paths(st.get("metrics"))}
    for table, rows in TABLE_TARGETS.items():
        assert table in STAGES, f"no DVC stage for {table}"
        for _, rel in rows:
            f = f"results/{rel}"
            assert f in metrics, f"{f} (a row of {table}) is no stage's metric"
            if metrics[f] != table:  # owned by an earlier table: then a dependency of this one
                assert f in STAGES[table]["deps"], (table, f)


@pytest.mark.slow
def test_stage_outs_match_the_runs_snakemake_builds(tmp_path):
    """Each table stage owns (or depends on) exactly the training runs its Snakemake targets need."""
    clone = fresh_clone(tmp_path / "c")
    owned = {p: n for n, st in STAGES.items() for p in _owned(st)}
    for name, st in STAGES.items():
        words = st["cmd"].split()[1:]
        targets = words[: next(i for i, w in enumerate(words) if w.startswith("-"))]
        if not targets[0].startswith("tables/table"):
            continue
        r = snakemake(clone, *targets, "-n")
        assert r.returncode == 0, r.stdout[-2000:]
        runs = set(re.findall(r"output: (results/runs/\S+/model\.pt)", r.stdout))
        mine = {p for p in _owned(st) if p.endswith("model.pt")}
        deps = {p for p in st["deps"] if p.endswith("model.pt")}
        assert mine <= runs, (name, mine - runs)
        assert runs <= mine | deps, (name, sorted(runs - mine - deps))
        assert all(owned.get(p) not in (None, name) for p in deps), name
