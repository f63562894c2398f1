"""The Snakemake DAG on a fresh clone without data: dry runs, lint, and helpful errors for bad names."""

from __future__ import annotations

import re

import pytest

from helpers import REPO, edit_params, fresh_clone, job_counts, snakemake

MY_RULE_FILES = ("common.smk", "train.smk", "evaluate.smk", "tables.smk", "bench.smk")


@pytest.fixture(scope="module")
def clone(tmp_path_factory):
    return fresh_clone(tmp_path_factory.mktemp("clone"))


def test_dry_run_prints_the_whole_chain_of_yopo_swinl_star(clone):
    r = snakemake(clone, "results/real275_swinl.json", "-n")
    assert r.returncode == 0, r.stdout[-3000:]
    jobs = job_counts(r.stdout)
    # download -> extract -> prepare -> COCO-DINO init -> joint -> RFT -> predict -> evaluate
    for rule in ("data_download", "data_extract", "data_prepare", "init_from_coco"):
        assert jobs.get(rule, 0) >= 1, (rule, jobs)
    assert jobs["train_joint"] == 1 and jobs["train_rft"] == 1 and jobs["predict"] == 1, jobs
    assert jobs["evaluate_final"] == 1, jobs
    # the joint stage trains on CAMERA25 + REAL275 from the Swin-L init, 4 GPUs via torchrun
    joint = re.search(r"rule train_joint:.*?(?=\n\n|\[)", r.stdout, re.S).group(0)
    assert "results/index/camera25_train" in joint and "results/index/real275_train" in joint
    assert "results/init/swinl_nocs_init.pth" in joint and "gpu=4" in joint
    rft = re.search(r"rule train_rft:.*?(?=\n\n|\[)", r.stdout, re.S).group(0)
    assert "results/runs/nocs/swinl/base/joint/model.pt" in rft
    assert "results/index/camera25_train" not in rft


def test_housecat6d_trains_from_an_init_with_its_ten_classes(clone):
    # the init's class heads have the K of the suite's category set: HouseCat6D (10) has its own file
    r = snakemake(clone, "results/housecat6d_swinl.json", "-n", "-p")
    assert r.returncode == 0, r.stdout[-3000:]
    joint = re.search(r"rule train_joint:.*?(?=\n\n|\[)", r.stdout, re.S).group(0)
    assert "results/index/housecat6d_train" in joint
    assert "results/init/swinl_housecat_init.pth" in joint and "swinl_nocs_init" not in joint
    assert re.search(r"yopo init .*--categories housecat .*--out results/init/swinl_housecat_init\.pth", r.stdout)


@pytest.fixture(scope="module")
def all_tables(clone):
    tables = ["table2_comparison", "table3_components", "table4_matching", "table5_box_conditioning",
              "table6_box_supervision", "table7_rgbd_housecat", "inference_time"]
    r = snakemake(clone, *[f"tables/{t}.md" for t in tables], "results/synthetic_tiny.json", "-n")
    assert r.returncode == 0, r.stdout[-3000:]
    return tables, r.stdout


def test_every_paper_table_and_the_demo_build_one_dag(all_tables):
    tables, out = all_tables
    jobs = job_counts(out)
    # table 2: R50 and Swin-L joint, Swin-L RFT; table 3: 8 joint + 2 RFT; table 4: 3 new joint runs
    # (rows 1 and 5 are table 3 rows); table 5: 6 new; table 6: 3 new; table 7: HouseCat6D; demo: 1 + 1
    assert jobs["train_joint"] == 2 + 8 + 3 + 6 + 3 + 1 + 1, jobs
    assert jobs["train_rft"] == 1 + 2 + 1, jobs
    assert jobs["bench"] == 2 and jobs["table"] == len(tables), jobs


def test_runs_with_identical_settings_are_shared(all_tables):
    _, out = all_tables
    # Table 4 row 5 is Table 3 row 6: one run, named after the first such variant
    assert "results/runs/nocs/r50/t3_r50_bc_center_aug_cw_ws/joint/model.pt" in out
    assert "t4_r50_mc_on_rot5_depth50_scale50/joint" not in out
    # an RFT row fine-tunes the joint run of the row above it; Swin-L rows run under swinl/
    assert "results/runs/nocs/r50/t3_r50_final/rft/model.pt" in out
    assert "t3_r50_final_rft/" not in out
    assert "results/runs/nocs/swinl/t3_swinl_final/rft/model.pt" in out


@pytest.mark.parametrize("target, expected", [
    ("results/real276_swinl.json", "did you mean results/real275_swinl.json"),
    ("tables/table9.md", "tables/table2_comparison.md"),
])
def test_unknown_targets_list_the_valid_ones(clone, target, expected):
    r = snakemake(clone, target, "-n")
    assert r.returncode != 0
    assert f"unknown target '{target}'" in r.stdout, r.stdout[-2000:]
    assert expected in r.stdout and "results/ablation/table4_matching/" in r.stdout


def test_housecat_has_no_rft_stage(clone):
    r = snakemake(clone, "results/housecat6d_swinl_rft.json", "-n")
    assert r.returncode != 0 and "has no fine-tuning stage" in r.stdout, r.stdout[-2000:]


def test_config_overrides_are_refused_with_the_key(clone):
    r = snakemake(clone, "results/synthetic_tiny.json", "-n", "--config", "seed=7")
    assert r.returncode != 0 and "differs from params.yaml in seed" in r.stdout, r.stdout[-2000:]


def test_a_moved_results_tree_is_refused_with_the_key(tmp_path):
    # the rules and dvc.yaml name results/ literally: another paths.results would split the files
    clone = fresh_clone(tmp_path)
    edit_params(clone, {"paths": {"results": "elsewhere"}})
    r = snakemake(clone, "results/synthetic_tiny.json", "-n")
    assert r.returncode != 0 and "paths.results: 'elsewhere'" in r.stdout, r.stdout[-2000:]


def test_a_key_given_twice_in_params_yaml_stops_the_workflow_with_its_line(tmp_path):
    # YAML keeps the last of two equal keys silently; the commands refuse it, so the workflow does too
    clone = fresh_clone(tmp_path)
    text = (clone / "params.yaml").read_text(encoding="utf-8")
    (clone / "params.yaml").write_text(text.replace("  lr_drop_epochs: [11]", "  lr_drop_epochs: [11]\n  lr_drop_epochs: [10]", 1),
                                       encoding="utf-8")
    r = snakemake(clone, "results/synthetic_tiny.json", "-n")
    assert r.returncode != 0 and "train.lr_drop_epochs: duplicate key 'lr_drop_epochs'" in r.stdout, r.stdout[-2000:]


def test_cpu_processes_train_in_as_many_processes(tmp_path):
    clone = fresh_clone(tmp_path)
    def train_command(out: str) -> tuple[int, str]:
        line = next(x for x in out.splitlines() if "OMP_NUM_THREADS=" in x and " -m yopo train " in x)
        return int(re.search(r"OMP_NUM_THREADS=(\d+)", line).group(1)), line

    r = snakemake(clone, "results/synthetic_tiny_joint.json", "-n", "-p", "--cores", "2")
    assert r.returncode == 0, r.stdout[-3000:]
    threads, line = train_command(r.stdout)
    assert threads == 2 and "-m yopo train --nproc-per-node 1 " in line, line
    edit_params(clone, {"workflow": {"backbones": {"tiny": {"cpu_processes": 2}}}})
    r = snakemake(clone, "results/synthetic_tiny_joint.json", "-n", "-p", "--cores", "2")
    assert r.returncode == 0, r.stdout[-3000:]
    threads, line = train_command(r.stdout)
    # two Gloo processes share the job's cores
    assert threads == 1 and "-m yopo train --nproc-per-node 2 " in line, line


@pytest.fixture(scope="module")
def lint():
    return snakemake(REPO, "--lint").stdout


def test_lint_is_clean_for_the_workflow_rules(lint):
    blocks = re.split(r"\n(?=Lints for )", lint)
    mine = [b for b in blocks if b.startswith("Lints for") and any(f"rules/{f}" in b.split("\n")[0] for f in MY_RULE_FILES)]
    assert not mine, "\n".join(mine)[:4000]


def test_lint_is_clean_for_the_whole_workflow(lint):
    assert "Lints for" not in lint, re.findall(r"Lints for [^\n]*\n\s*\*[^\n]*", lint)
