# Inference on a test index (predictions file + a few PNGs with the predicted cuboids), then the
# NOCS / HouseCat6D metrics (yopo evaluate) written to the JSON the user asked for:
#   results/<dataset>_<backbone>.json          the test set's final model (REAL275: joint + RFT)
#   results/<dataset>_<backbone>_<stage>.json  a given stage (joint | rft)
#   results/ablation/<table>/<variant>.json    a named variant's run (its `stage`, default joint) on its
#                                              `test_set` (default workflow.ablation_test_set: REAL275)


rule predict:
    conda:
        "../envs/yopo.yaml"
    input:
        model="results/runs/{suite}/{backbone}/{variant}/{stage}/model.pt",
        index=lambda wc: index_dir(test_set(wc.dataset)["index"]),
    output:
        predictions="results/predictions/{suite}/{backbone}/{variant}/{stage}/{dataset}.npz",
        viz=directory("results/viz/{suite}/{backbone}/{variant}/{stage}/{dataset}"),
    log:
        "logs/predict/{suite}_{backbone}_{variant}_{stage}_{dataset}.log",
    benchmark:
        "benchmarks/predict/{suite}_{backbone}_{variant}_{stage}_{dataset}.tsv"
    params:
        variant=lambda wc: run_variant(wc.suite, wc.backbone, wc.variant),
        top_n=config["evaluation"]["top_n"],
        score_threshold=config["evaluation"]["score_threshold"],
        selection=config["evaluation"]["selection"],
        nms=nms_flags(),
        viz_images=WF["viz_images"],
        batch_size=lambda wc: 1 if WF["backbones"][wc.backbone]["gpu"] else 2,
    threads: 4
    resources:
        gpu=one_gpu,
        mem_mb=mem_mb,
        runtime=120,
    shell:
        "OMP_NUM_THREADS={threads} $YOPO_PYTHON -m yopo predict --index {input.index} --checkpoint {input.model}"
        " --params params.yaml --variant {params.variant} --top-n {params.top_n}"
        " --score-threshold {params.score_threshold} --selection {params.selection} {params.nms}"
        " --batch-size {params.batch_size}"
        " --out {output.predictions} --viz {output.viz} --viz-max {params.viz_images} 2>&1 | tee {log}"


rule evaluate_final:
    conda:
        "../envs/yopo.yaml"
    input:
        final_predictions,
    output:
        "results/{dataset}_{backbone}.json",
    log:
        "logs/evaluate/{dataset}_{backbone}.log",
    benchmark:
        "benchmarks/evaluate/{dataset}_{backbone}.tsv"
    params:
        protocol=lambda wc: protocol_of(wc.dataset),
    threads: 1
    resources:
        gpu=0,
        mem_mb=4000,
        runtime=60,
    shell:
        "$YOPO_PYTHON -m yopo evaluate {input} --protocol {params.protocol} --out {output} 2>&1 | tee {log}"


rule evaluate_stage:
    conda:
        "../envs/yopo.yaml"
    input:
        stage_predictions,
    output:
        "results/{dataset}_{backbone}_{stage}.json",
    log:
        "logs/evaluate/{dataset}_{backbone}_{stage}.log",
    benchmark:
        "benchmarks/evaluate/{dataset}_{backbone}_{stage}.tsv"
    params:
        protocol=lambda wc: protocol_of(wc.dataset),
    threads: 1
    resources:
        gpu=0,
        mem_mb=4000,
        runtime=60,
    shell:
        "$YOPO_PYTHON -m yopo evaluate {input} --protocol {params.protocol} --out {output} 2>&1 | tee {log}"


rule evaluate_ablation:
    conda:
        "../envs/yopo.yaml"
    input:
        ablation_predictions,
    output:
        "results/ablation/{table}/{variant}.json",
    log:
        "logs/evaluate/ablation_{table}_{variant}.log",
    benchmark:
        "benchmarks/evaluate/ablation_{table}_{variant}.tsv"
    params:
        protocol=lambda wc: protocol_of(ablation_test_set(wc.variant)),
    threads: 1
    resources:
        gpu=0,
        mem_mb=4000,
        runtime=60,
    shell:
        "$YOPO_PYTHON -m yopo evaluate {input} --protocol {params.protocol} --out {output} 2>&1 | tee {log}"


# Any other results/*.json path: stop with the list of valid targets (see common.smk).
rule unknown_result:
    conda:
        "../envs/yopo.yaml"
    input:
        unknown_target("result"),
    output:
        "results/{name}.json",
    log:
        "logs/unknown/{name}.log",
    wildcard_constraints:
        name=UNKNOWN_RESULT,
    benchmark:
        "benchmarks/unknown/{name}.tsv"
    localrule: True
    threads: 1
    resources:
        gpu=0,
        mem_mb=100,
    shell:
        "false"
