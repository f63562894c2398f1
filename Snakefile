# YOPO: the paper's whole study as one Snakemake DAG.
#   snakemake -j4 results/real275_swinl.json       (Swin-L, joint training then REAL275 fine-tuning)
#   snakemake -j2 results/synthetic_tiny.json      (the embedded CPU default)
# Rules live in workflow/rules/*.smk; every knob in params.yaml (validated against the schema).
from snakemake.utils import min_version, validate

min_version("8.0")


configfile: "params.yaml"


validate(config, "workflow/schemas/params.schema.yaml")


include: "workflow/rules/common.smk"
include: "workflow/rules/data.smk"
include: "workflow/rules/init.smk"
include: "workflow/rules/train.smk"
include: "workflow/rules/evaluate.smk"
include: "workflow/rules/tables.smk"
include: "workflow/rules/bench.smk"


# The default target must be a rule of this file (Snakemake restores the default after includes).
rule all:
    default_target: True
    input:
        "results/synthetic_tiny.json",
        "tables/synthetic.md",
