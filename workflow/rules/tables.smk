# Paper tables: tables/<table>.md (+ .csv, .tex) from the result JSONs of its rows, the paper's
# numbers beside ours. The row -> file mapping is yopo.evaluation.tables.TABLE_TARGETS.
# `yopo tables` renders every table it can from a metrics folder; the job runs in a shadow
# folder that holds only this table's inputs, and only this table's files are kept.


rule table:
    conda:
        "../envs/yopo.yaml"
    input:
        table_inputs,
    output:
        md="tables/{table}.md",
        csv="tables/{table}.csv",
        tex="tables/{table}.tex",
    log:
        "logs/tables/{table}.log",
    benchmark:
        "benchmarks/tables/{table}.tsv"
    params:
        root=workflow.basedir,
    shadow:
        "minimal"
    threads: 1
    resources:
        gpu=0,
        mem_mb=1000,
        runtime=10,
    shell:
        "PYTHONPATH={params.root} $YOPO_PYTHON -m yopo tables --metrics-dir results --out tables > {log} 2>&1"
        " && cat {output.md}"


# Any other tables/*.md path: stop with the list of valid targets (see common.smk).
rule unknown_table:
    conda:
        "../envs/yopo.yaml"
    input:
        unknown_target("table"),
    output:
        "tables/{name}.md",
    log:
        "logs/unknown/tables_{name}.log",
    wildcard_constraints:
        name=UNKNOWN_TABLE,
    benchmark:
        "benchmarks/unknown/tables_{name}.tsv"
    localrule: True
    threads: 1
    resources:
        gpu=0,
        mem_mb=100,
    shell:
        "false"
