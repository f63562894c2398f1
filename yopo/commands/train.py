"""``python -m yopo train``: train (or fine-tune) one stage into a run folder.

Examples::

    # joint CAMERA25 + REAL275 training (paper: 12 epochs, global batch 16) on 4 GPUs
    python -m yopo train --nproc-per-node 4 --params params.yaml \\
        --train-index results/index/camera25_train results/index/real275_train \\
        --val-index results/index/real275_test --init results/init/r50_nocs_init.pth \\
        --out results/train/nocs_r50/joint --resume

    # RFT: 12 more epochs on REAL275 from the joint model (finetune.* replaces train.*)
    python -m yopo train --finetune --init results/train/nocs_r50/joint/model.pt \\
        --train-index results/index/real275_train --out results/train/nocs_r50/rft --resume

    # the CPU-sized configuration on the embedded synthetic data
    python -m yopo train --variant tiny --train-index results/index/synthetic_camera_train \\
        results/index/synthetic_real_train --val-index results/index/synthetic_real_test \\
        --out results/train/synthetic_tiny/joint --resume

Outputs in ``--out``: ``model.pt`` (inference weights), ``checkpoints/last.pt`` (resumable state),
``metrics/train.tsv``, ``metrics/eval.tsv``, ``metrics.json`` and ``train_summary.json``.
Multi-GPU runs are started by ``torchrun`` (its environment selects DDP), or by ``--nproc-per-node
N``, which starts torchrun itself (``--standalone``, one node); a plain call is one process.
``--resume`` continues from ``checkpoints/last.pt`` when there is one and starts fresh otherwise;
without it an existing checkpoint is an error. ``--branch-from CKPT`` starts a
new run folder from another run's checkpoint with other params (a paired ablation: both share every
step up to it), e.g. from the lr drop of a run trained with ``train.keep_checkpoint_steps``.
"""

from __future__ import annotations

import argparse
import os
import shlex

from . import SET_HELP
from ..config import DEFAULT_PARAMS

HELP = "Train or fine-tune YOPO (one stage) into a run folder; resumable, DDP via torchrun."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--params", default=str(DEFAULT_PARAMS),
                        help="params YAML (default: params.yaml of the repository, as the other commands)")
    parser.add_argument("--variant", default=None, help="named variant(s) of params.yaml to apply (a or a+b)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help=f"override a value, e.g. --set train.epochs=1 {SET_HELP}")
    parser.add_argument("--train-index", nargs="+", required=True, metavar="DIR",
                        help="index folder(s) (or names under results/index) joined for training")
    parser.add_argument("--val-index", default=None, metavar="DIR",
                        help="held-out index folder evaluated every train.eval_every_epochs epochs")
    parser.add_argument("--out", required=True, metavar="RUN_DIR", help="run folder")
    parser.add_argument("--init", default=None, metavar="CKPT",
                        help="initial weights: `yopo init` output, or the joint model.pt for --finetune")
    parser.add_argument("--resume", action="store_true",
                        help="continue from RUN_DIR/checkpoints/last.pt if present (else start fresh)")
    parser.add_argument("--restart-if-changed", action="store_true",
                        help="with --resume: if the checkpoint was written with other params, move the run to "
                             "RUN_DIR/superseded/<time>/ and train from the start (else such a resume is refused)")
    parser.add_argument("--branch-from", default=None, metavar="CKPT",
                        help="start from another run's checkpoint (e.g. its checkpoints/step_N.pt, "
                             "train.keep_checkpoint_steps) with these params, for a paired ablation from that step")
    parser.add_argument("--finetune", action="store_true", help="RFT: use the finetune.* schedule (needs --init)")
    parser.add_argument("--device", default="auto", help="auto (CUDA when available), cpu, cuda or cuda:N")
    parser.add_argument("--nproc-per-node", type=int, default=1, metavar="N",
                        help="train in N processes on this machine, started through torchrun (one per GPU, or "
                             "DDP on Gloo on CPU); default 1: this process. Inside a torchrun worker it is ignored")


def run(args: argparse.Namespace) -> int:
    from ..config import load_params
    from ..train.distributed import cleanup_distributed, launched_by_torchrun, torchrun_command
    from ..train.stage import run_training

    params = load_params(args.params, variant=args.variant, overrides=args.overrides)  # errors once, here
    if args.nproc_per_node != 1 and not launched_by_torchrun():
        # become torchrun (same pid, so a scheduler's signals reach it); the workers get the same
        # arguments and, started by torchrun, train
        cmd = torchrun_command(args.nproc_per_node, args._argv)
        print("launching: " + shlex.join(cmd), flush=True)
        os.execv(cmd[0], cmd)
    try:
        result = run_training(params, args.train_index, args.out, val_index=args.val_index, init=args.init,
                              resume=args.resume, finetune=args.finetune, device=args.device,
                              restart_if_changed=args.restart_if_changed, branch_from=args.branch_from)
    finally:
        cleanup_distributed()
    note = " (stopped by train.max_minutes)" if result.stopped_by_budget else ""
    print(f"done: {result.global_step} steps, {result.epochs_done:.2f} epochs in {result.minutes:.1f} min{note}; "
          f"weights {result.model_path}")
    return 0
