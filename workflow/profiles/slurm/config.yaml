# SLURM runs through snakemake-executor-plugin-slurm (`pip install snakemake-executor-plugin-slurm`):
#   snakemake --profile workflow/profiles/slurm results/real275_swinl.json
# Every job is one sbatch submission. Resources of the rules map to sbatch options:
#   gpu=N -> --gpus=N (add gpu_model, e.g. a100, for --gpus=a100:N), threads -> --cpus-per-task,
#   mem_mb -> --mem, runtime (minutes) -> --time, slurm_partition / slurm_account -> -p / -A.
# Training jobs ask for gpu = distributed.gpus_per_node (params.yaml) on one node and launch
# torchrun with that many processes; evaluation, prediction and bench ask for one GPU; the
# rest (downloads, preparation, metrics, tables) run as CPU jobs.
executor: slurm
jobs: 20
# Upper bound of the cores of all jobs in flight; without it a job's `threads` is scaled down to 1.
cores: 512
latency-wait: 120
rerun-incomplete: true
printshellcmds: true
show-failed-logs: true
retries: 1
default-resources:
  - "slurm_partition='gpu'"        # edit: the partition of your cluster
  - "slurm_account='none'"         # edit: your account (or remove the line)
  - mem_mb=8000
  - runtime=120
  - gpu=0
# Pin a GPU model for the training jobs if your cluster needs it (sbatch --gpus=MODEL:N), or send
# the CPU-only rules elsewhere, e.g.:
# set-resources:
#   - "train_joint:gpu_model='a100'"
#   - "train_rft:gpu_model='a100'"
#   - "table:slurm_partition='cpu'"
