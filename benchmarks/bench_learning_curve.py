"""Learning curve of the CPU-sized model: held-out IoU25 / IoU50 / 10cm / 10deg10cm against
training minutes (issue 7, item 6; not part of the demo).

Trains the ``tiny`` variant (or ``--variant``) for a wall-clock budget (default 60 minutes of
training; the held-out evaluations are excluded from the budget) and evaluates the held-out
split every ``--eval-every-steps`` optimizer steps under the ``nocs`` protocol, then prints the
curve and checks the targets (60 min: IoU25 >= 50 and 10cm >= 60; the demo budget of 20 min:
IoU25 >= 35 and 10cm >= 50, read off the same curve at the last evaluation within 20 min).

    OMP_NUM_THREADS=2 python benchmarks/bench_learning_curve.py \\
        --train-index results/index/synthetic_camera_train results/index/synthetic_real_train \\
        --val-index results/index/synthetic_real_test --out results/bench/learning_curve_tiny

Outputs: the run folder (``metrics/eval.tsv`` is the curve, ``metrics/train.tsv`` the losses)
and ``<out>/learning_curve.json``. ``--resume`` continues an interrupted benchmark run;
``--branch-from RUN/checkpoints/step_N.pt`` starts from another run's kept checkpoint with this
command's params (a paired ablation of what follows step N: keep it with
``--set 'train.keep_checkpoint_steps=[N]'`` in the first run).
With ``train.ema.enabled`` the curve and ``model.pt`` are the EMA weights; the raw weights of the
same run (``checkpoints/last.pt``) are then evaluated too and reported as ``raw_end`` (the
targets are checked on the curve).
Exit code 0 when every target the budget reaches is met (a 60-minute run: both horizons' targets;
a 20-minute run: the 20-minute ones; a shorter run reaches none, so 0), 1 otherwise (the figures
are printed either way). A horizon reads the last evaluation at most ``HORIZON_SLACK_MIN`` past it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TARGETS = {20.0: {"iou25": 35.0, "10cm": 50.0}, 60.0: {"iou25": 50.0, "10cm": 60.0}}
#: How far past a horizon its evaluation may lie: the run's last evaluation (at its final step)
#: is logged a few seconds after the budget it ends, e.g. at 20.02 minutes of a 20-minute run.
HORIZON_SLACK_MIN = 0.5
SHOWN = ("iou25", "iou50", "10cm", "10deg10cm", "5deg5cm")


def curve_report(rows: list[dict], budget: float) -> dict:
    """Targets check: for each target horizon within ``budget``, the last evaluation at or before
    it (up to :data:`HORIZON_SLACK_MIN` after it)."""
    checks = {}
    for horizon, want in TARGETS.items():
        if horizon > budget + 1e-6:
            continue
        within = [r for r in rows if float(r["minutes"]) <= horizon + HORIZON_SLACK_MIN]
        if not within:
            checks[f"{horizon:g}min"] = {"reached": None, "targets": want, "met": False}
            continue
        r = within[-1]
        got = {k: float(r[k]) for k in want}
        checks[f"{horizon:g}min"] = {"at_minutes": float(r["minutes"]), "step": int(r["step"]), "reached": got,
                                     "targets": want, "met": all(got[k] >= v for k, v in want.items())}
    return checks


def format_check(name: str, check: dict) -> str:
    """One target line: each metric's reading against its target, e.g. ``target 20min (step 2000,
    13.7 min): iou25 17.9 of 35, 10cm 23.0 of 50 -> NOT MET``."""
    verdict = "MET" if check["met"] else "NOT MET"
    if check.get("reached") is None:
        return f"target {name}: no held-out evaluation within it -> {verdict}"
    got = ", ".join(f"{k} {check['reached'][k]:.1f} of {v:g}" for k, v in check["targets"].items())
    return f"target {name} (step {check['step']}, {check['at_minutes']:.1f} min): {got} -> {verdict}"


def raw_end_reading(params: dict, run_dir: Path, val_index: str) -> dict:
    """Held-out metrics of the raw (non-EMA) weights in ``run_dir/checkpoints/last.pt``, read as the
    in-training evaluation reads (the run's params, post-processing and protocol), plus ``step``."""
    import torch

    from yopo.model.yopo import build_model
    from yopo.train.checkpoint import load_checkpoint
    from yopo.train.distributed import DistInfo
    from yopo.train.held_out import held_out_evaluator
    from yopo.train.stage import pick_device

    ck = load_checkpoint(run_dir / "checkpoints" / "last.pt")
    model = build_model(params, int(ck["extra"]["num_classes"]))
    model.load_state_dict(ck["model"])
    model.eval()
    step = int(ck["progress"]["global_step"])
    device = pick_device(None, DistInfo())  # where run_training trained this single-process run
    evaluator = held_out_evaluator(params, val_index, device, params["train"]["batch_size_per_gpu"])
    with torch.no_grad():
        metrics = dict(evaluator(model.to(device), step, int(ck["progress"]["epoch"]) + 1))
    return {"step": step, **metrics}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--params", default=str(REPO / "params.yaml"))
    ap.add_argument("--variant", default="tiny")
    ap.add_argument("--train-index", nargs="+", required=True)
    ap.add_argument("--val-index", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--minutes", type=float, default=60.0, help="training budget (train.max_minutes)")
    ap.add_argument("--eval-every-steps", type=int, default=250)
    ap.add_argument("--eval-max-images", type=int, default=None)
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--branch-from", default=None, metavar="CKPT",
                    help="start from another run's checkpoint (its checkpoints/step_N.pt) with this command's "
                         "params: a paired ablation from that step (yopo.train.stage.run_training)")
    ap.add_argument("--keep-epochs", action="store_true",
                    help="keep the variant's epochs and lr drops (with train.budget_schedule the drops then fall at "
                         "the same fractions of the time budget); default: 1000 epochs without drops, with "
                         "train.pose_loss_scale_before_drop=1.0 (full pose weight throughout, as the shipped model "
                         "has after its drop)")
    a = ap.parse_args(argv)
    sys.path.insert(0, str(REPO))
    from yopo.config import load_params
    from yopo.io import write_json_atomic
    from yopo.train.stage import run_training
    from yopo.train.logging import read_eval_table

    overrides = [f"train.max_minutes={a.minutes}", f"train.eval_every_steps={a.eval_every_steps}", *a.overrides]
    if not a.keep_epochs:
        # enough epochs that the budget, not the epoch count, ends the run (and no lr drop); without a
        # drop the variant's pose scale before it would hold for the whole run (the settings warn)
        overrides = ["train.epochs=1000", "train.lr_drop_epochs=[]", "train.pose_loss_scale_before_drop=1.0",
                     *overrides]
    if a.eval_max_images:
        overrides.append(f"train.eval_max_images={a.eval_max_images}")
    params = load_params(a.params, variant=a.variant, overrides=overrides)
    res = run_training(params, a.train_index, a.out, val_index=a.val_index, resume=a.resume,
                       branch_from=a.branch_from)
    rows = read_eval_table(a.out)
    print(f"\nheld-out {a.val_index} (protocol {params['evaluation']['protocol']}), variant {a.variant}:")
    print("  minutes   step  " + "  ".join(f"{k:>9}" for k in SHOWN))
    for r in rows:
        print(f"  {float(r['minutes']):7.1f} {int(r['step']):6d}  " + "  ".join(f"{float(r.get(k, 'nan')):9.1f}" for k in SHOWN))
    checks = curve_report(rows, a.minutes)
    for name, c in checks.items():
        print("  " + format_check(name, c))
    if not checks:
        print(f"  no target horizon ({', '.join(f'{h:g} min' for h in TARGETS)}) within the {a.minutes:g}-minute budget")
    report = {"variant": a.variant, "minutes_budget": a.minutes, "steps": res.global_step, "epochs": res.epochs_done,
              "curve": rows, "targets": checks, "overrides": overrides}
    if params["train"]["ema"]["enabled"]:
        raw = raw_end_reading(params, Path(a.out), a.val_index)
        print(f"  raw (non-EMA) weights at step {raw['step']}: " + "  ".join(f"{k} {raw.get(k, float('nan')):.1f}" for k in SHOWN))
        report["raw_end"] = raw
    write_json_atomic(Path(a.out) / "learning_curve.json", report)
    return 0 if all(c["met"] for c in checks.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
