# Inference-time breakdown of the paper (Inference Time & Bottleneck Analysis): backbone,
# transformer and pose head in ms per image, total ms per image and FPS, for R50 and Swin-L.
# tables/inference_time.md renders them beside the paper's figures (rule table).
# The timing does not depend on the weights, so the network is built from params (random
# initialisation) and no training run is needed. Paper (RTX A6000): R50 49.7 ms (backbone 7.4,
# transformer 33.1, pose head 9.1), Swin-L 124.5 ms (49.1, 66.1, 9.1).


rule bench:
    conda:
        "../envs/yopo.yaml"
    output:
        "results/bench/inference_{backbone}.json",
    log:
        "logs/bench/{backbone}.log",
    benchmark:
        "benchmarks/bench/{backbone}.tsv"
    params:
        variant=lambda wc: run_variant("nocs", wc.backbone, "base"),
        images=WF["bench"]["images"],
        warmup=WF["bench"]["warmup"],
        width=WF["bench"]["input_size"][0],
        height=WF["bench"]["input_size"][1],
        batch_size=WF["bench"]["batch_size"],
        # the timed network is built from the model section and its post-processing from
        # evaluation: a change of either re-times it
        config=lambda wc: bench_config(wc.backbone),
    threads: 4
    resources:
        gpu=one_gpu,
        mem_mb=mem_mb,
        runtime=30,
    shell:
        "OMP_NUM_THREADS={threads} $YOPO_PYTHON -m yopo bench --params params.yaml --variant {params.variant}"
        " --images {params.images} --warmup {params.warmup} --input-size {params.width} {params.height}"
        " --batch-size {params.batch_size} --label {wildcards.backbone} --out {output} 2>&1 | tee {log}"
