"""Steps per minute of the real training loop by loader worker count (CPU contention).

    OMP_NUM_THREADS=2 python benchmarks/bench_loader_contention.py \\
        [--train-index I/synthetic_camera_train I/synthetic_real_train] [--workers 2 0] \\
        [--seconds 45] [--rounds 3] [--variant tiny]

On a machine with few cores, ``DataLoader`` worker processes run on the same cores as the
training process's compute threads. This benchmark measures what that costs: it runs
``python -m yopo train`` for ``--seconds`` of training time per ``data.loader.num_workers``
setting, alternating the settings for ``--rounds`` rounds (this host's speed drifts by tens of
percent within minutes, so only settings measured side by side compare), and prints ms per
optimizer step per run, the mean per setting and each round's ratio to the first setting.
Loading is per-sample seeded (``yopo.train.distributed.SeededSampleDataset``), so every setting
trains on the same batches: only the speed differs.

Without ``--train-index`` it first generates a small REAL-like synthetic train index in a
temporary folder (``--images``). Each run is a fresh process with ``OMP_NUM_THREADS`` as given
here (default 2).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))


def one_run(train_index: list[str], workers: int, seconds: float, variant: str, threads: int,
            out: Path, overrides: list[str]) -> dict:
    """Train for ``seconds`` with ``workers`` loader workers; steps and ms per step."""
    cmd = [sys.executable, "-m", "yopo", "train", "--variant", variant, "--train-index", *train_index,
           "--out", str(out), "--set", f"train.max_minutes={seconds / 60.0}", "--set", "train.eval_every_epochs=0",
           "--set", f"data.loader.num_workers={workers}"]
    for o in overrides:
        cmd += ["--set", o]
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"training run failed (workers={workers}, rc {proc.returncode}):\n{proc.stderr[-3000:]}")
    summary = json.loads((out / "train_summary.json").read_text())
    steps, minutes = int(summary["global_step"]), float(summary["minutes"])
    return {"workers": workers, "steps": steps, "train_seconds": round(60.0 * minutes, 1),
            "ms_per_step": round(60000.0 * minutes / max(steps, 1), 1)}


def run_dir(tmp: str | Path, round_index: int, position: int, workers: int) -> Path:
    """The output folder of one run: by round and by the setting's position in ``--workers``."""
    return Path(tmp) / f"run_{round_index}_{position}_w{workers}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train-index", nargs="+", default=None, metavar="DIR",
                    help="prepared train index folder(s); default: generate --images REAL-like images")
    ap.add_argument("--images", type=int, default=300,
                    help="images to generate without --train-index (150 steps per epoch at batch 2: "
                         "the loader is rebuilt each epoch, as in training)")
    ap.add_argument("--workers", type=int, nargs="+", default=[2, 0], help="num_workers settings to compare")
    ap.add_argument("--seconds", type=float, default=45.0, help="training seconds per run")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--variant", default="tiny")
    ap.add_argument("--threads", type=int, default=int(os.environ.get("OMP_NUM_THREADS", "2")))
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json", default=None, help="also write the summary here")
    args = ap.parse_args()
    if args.rounds < 1 or args.seconds <= 0 or args.images < 1 or min(args.workers) < 0:
        ap.error(f"need --rounds >= 1 (got {args.rounds}), --seconds > 0 (got {args.seconds}), "
                 f"--images >= 1 (got {args.images}) and --workers >= 0 (got {args.workers})")
    with tempfile.TemporaryDirectory(prefix="yopo_bench_contention_") as tmp:
        index = args.train_index
        if index is None:
            from bench_loader import make_train_index  # the same generated index as the loader benchmark

            from yopo.config import load_params

            params = load_params(str(REPO / "params.yaml"))
            index = [str(make_train_index(tmp, args.images, params["data"]["prepare"]))]
        runs = []
        for r in range(args.rounds):
            for i, w in enumerate(args.workers):
                t0 = time.perf_counter()
                # named by position too: a setting listed twice (--workers 0 0) gets its own folder
                res = one_run(index, w, args.seconds, args.variant, args.threads, run_dir(tmp, r, i, w),
                              args.overrides)
                res["round"] = r + 1
                runs.append(res)
                print(f"round {r + 1}/{args.rounds} workers {w}: {res['steps']} steps in {res['train_seconds']} s "
                      f"= {res['ms_per_step']} ms/step ({time.perf_counter() - t0:.0f} s with start-up)",
                      file=sys.stderr, flush=True)
    first = args.workers[0]
    by_w = {w: [x["ms_per_step"] for x in runs if x["workers"] == w] for w in args.workers}
    summary = {
        "variant": args.variant, "threads": args.threads, "cpus": os.cpu_count(), "seconds_per_run": args.seconds,
        "rounds": args.rounds, "runs": runs,
        "mean_ms_per_step": {str(w): round(statistics.mean(v), 1) for w, v in by_w.items()},
        # > 1: the setting takes more steps per minute than the first one, in that round
        "speedup_vs_first_per_round": {str(w): [round(a / b, 3) for a, b in zip(by_w[first], v)]
                                       for w, v in by_w.items() if w != first},
    }
    print(json.dumps(summary, indent=2))
    if args.json:
        from yopo.io import write_json_atomic

        write_json_atomic(args.json, summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
