# Training: the joint stage (paper: 12 epochs on CAMERA25 + REAL275 from COCO-DINO weights),
# the REAL275 fine-tuning stage RFT (YOPO*: 12 more epochs on REAL275 from the joint model) and
# HouseCat6D training (suite housecat6d). What a suite trains on is params.yaml `workflow.suites`.
#
# Resumption: `yopo train --resume` continues from <run>/checkpoints/last.pt when it exists, and
# only model.pt (written last, atomically) is a declared output: the curves (metrics/train.tsv)
# and checkpoints are not, so Snakemake never deletes them before a re-run. A killed run therefore leaves
# its checkpoints in place and the same command (with --rerun-incomplete, set in both profiles)
# picks up where it stopped. A params.yaml edit that changes what a run computes re-runs the job too;
# `--restart-if-changed` then moves the old run to <run>/superseded/<time>/ and trains the edited
# configuration from the start (resuming the old run's checkpoint would mix two configurations).
# GPU backbones train in distributed.gpus_per_node processes (`yopo train --nproc-per-node` starts
# torchrun), CPU backbones (tiny) in workflow.backbones.<b>.cpu_processes (1: no torchrun). The process
# and thread counts are resources, not params: how a run is spread over the hardware is no rerun
# trigger (the global batch, train.global_batch_size, is, through the training params).


rule train_joint:
    conda:
        "../envs/yopo.yaml"
    input:
        train=lambda wc: train_indices(wc, "joint"),
        val=lambda wc: index_dir(suite_of(wc.suite)["val"]),
        init=init_file,
    output:
        "results/runs/{suite}/{backbone}/{variant}/joint/model.pt",
    log:
        "logs/train/{suite}_{backbone}_{variant}_joint.log",
    benchmark:
        "benchmarks/train/{suite}_{backbone}_{variant}_joint.tsv"
    params:
        variant=lambda wc: run_variant(wc.suite, wc.backbone, wc.variant),
        run=lambda wc: run_dir(wc.suite, wc.backbone, wc.variant, "joint"),
        config=lambda wc: train_config(wc, "joint"),
    threads: train_threads
    resources:
        gpu=gpus,
        train_processes=processes,
        omp_threads=omp_threads,
        mem_mb=mem_mb,
        runtime=runtime_min,
    shell:
        "OMP_NUM_THREADS={resources.omp_threads} $YOPO_PYTHON -m yopo train --nproc-per-node {resources.train_processes}"
        " --params params.yaml --variant {params.variant}"
        " --train-index {input.train} --val-index {input.val} --init {input.init}"
        " --out {params.run} --resume --restart-if-changed 2>&1 | tee -a {log}"


rule train_rft:
    conda:
        "../envs/yopo.yaml"
    input:
        train=lambda wc: train_indices(wc, "rft"),
        val=lambda wc: index_dir(suite_of(wc.suite)["val"]),
        init="results/runs/{suite}/{backbone}/{variant}/joint/model.pt",
    output:
        "results/runs/{suite}/{backbone}/{variant}/rft/model.pt",
    log:
        "logs/train/{suite}_{backbone}_{variant}_rft.log",
    benchmark:
        "benchmarks/train/{suite}_{backbone}_{variant}_rft.tsv"
    params:
        variant=lambda wc: run_variant(wc.suite, wc.backbone, wc.variant),
        run=lambda wc: run_dir(wc.suite, wc.backbone, wc.variant, "rft"),
        config=lambda wc: train_config(wc, "rft"),
    threads: train_threads
    resources:
        gpu=gpus,
        train_processes=processes,
        omp_threads=omp_threads,
        mem_mb=mem_mb,
        runtime=runtime_min,
    shell:
        "OMP_NUM_THREADS={resources.omp_threads} $YOPO_PYTHON -m yopo train --nproc-per-node {resources.train_processes}"
        " --params params.yaml --variant {params.variant}"
        " --train-index {input.train} --val-index {input.val} --init {input.init} --finetune"
        " --out {params.run} --resume --restart-if-changed 2>&1 | tee -a {log}"
