# COCO-DINO initialisation (paper: YOPO starts from DINO trained on COCO).
#   resources/weights/<file>           a declared checkpoint of yopo.model.checkpoints.SOURCES,
#                                      downloaded resumably and checksummed (rule fetch_coco_dino;
#                                      the official IDEA files have no direct URL: put them there by
#                                      hand from the DINO README's Google Drive folder, the rule then
#                                      only verifies them)
#   results/init/<backbone>_<categories>_init.pth
#                                      YOPO's init: every transferable weight of COCO DINO, class
#                                      heads + label encoder re-initialised for the K classes of the
#                                      category set (nocs: 6, housecat: 10; a suite's `categories`), tgt_embed
#                                      reduced 900 -> num_queries (first rows); .json = the report of
#                                      keys loaded / reduced / re-initialised / new / ignored.
#                                      The tiny (CPU) backbone starts from scratch (model.init.source).
# Only argument choosing here: the work is done by `python -m yopo init`.
# Input functions (init_weights, init_args, init_model_config) live in common.smk.


wildcard_constraints:
    weightfile="|".join(re.escape(f) for f in sorted(_WEIGHT_FILES)),


rule fetch_coco_dino:
    conda:
        "../envs/yopo.yaml"
    output:
        protected(f"{config['paths']['resources']}/weights/{{weightfile}}"),
    log:
        "logs/init/fetch_{weightfile}.log",
    benchmark:
        "benchmarks/init/fetch_{weightfile}.tsv"
    params:
        source=lambda wc: _WEIGHT_FILES[wc.weightfile],
    threads: 1
    resources:
        gpu=0,
        mem_mb=1000,
        runtime=120,
    shell:
        "$YOPO_PYTHON -m yopo init --fetch {params.source} --dest {output} 2>&1 | tee {log}"


rule init_from_coco:
    conda:
        "../envs/yopo.yaml"
    input:
        weights=init_weights,
    output:
        ckpt="results/init/{backbone}_{categories}_init.pth",
        report="results/init/{backbone}_{categories}_init.json",
    log:
        "logs/init/{backbone}_{categories}.log",
    benchmark:
        "benchmarks/init/{backbone}_{categories}.tsv"
    params:
        variant=lambda wc: init_variant(wc.backbone),
        args=init_args,
        config=init_model_config,  # a change of the model section re-runs the init
    threads: 2
    resources:
        gpu=0,
        mem_mb=lambda wc: 16000 if init_source(wc.backbone) != "scratch" else 2000,
        runtime=30,
    shell:
        "OMP_NUM_THREADS={threads} $YOPO_PYTHON -m yopo init --params params.yaml --variant {params.variant}"
        " --categories {wildcards.categories} {params.args} --out {output.ckpt} 2>&1 | tee {log}"
