# Local runs: `snakemake results/synthetic_tiny.json --profile workflow/profiles/local`
# (put the targets first: some options take several values). Override anything on the command
# line, e.g. `--cores 8 --resources gpu=2`.
cores: all
# A GPU training job asks for gpu=distributed.gpus_per_node; this caps how many run at once.
resources:
  - gpu=1
default-resources:
  - mem_mb=4000
  - gpu=0
# An interrupted training job is re-run (and resumes from its checkpoints/last.pt).
rerun-incomplete: true
printshellcmds: true
show-failed-logs: true
keep-going: false
