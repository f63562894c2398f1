"""Training losses of two or more runs against the number of training images seen.

    python benchmarks/compare_train_losses.py RUN_A RUN_B[:GLOBAL_BATCH] [--window 2000] \\
        [--columns loss loss_giou loss_depth ...]

A held-out reading of the tiny model swings by several points between near-identical runs;
the logged training losses, averaged over thousands of images, are a much finer instrument for
"does configuration B learn faster per image than A". Each run folder's ``metrics/train.tsv``
(``yopo.train.logging``) is bucketed into windows of ``--window`` images (step x global
batch) and the mean of each loss column is printed per window, with every run after the first
as a percentage of the first. The global batch comes from the run's ``train_summary.json``;
a run stopped before writing it needs ``:GLOBAL_BATCH`` after its folder.

Loss terms are the last decoder layer's unweighted values, so runs whose loss weights differ
at the same image count (a pose warm-up counted in steps, say) compare only term by term.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from yopo.io import read_json  # noqa: E402
from yopo.train.logging import means_by_images_seen, read_train_table  # noqa: E402

DEFAULT_COLUMNS = ("loss", "loss_ce", "loss_bbox", "loss_giou", "loss_center2d", "loss_depth", "loss_rot",
                   "loss_scale")


def parse_run(spec: str) -> tuple[Path, int]:
    """``DIR`` or ``DIR:GLOBAL_BATCH`` -> (folder, global batch)."""
    folder, _, batch = spec.rpartition(":") if ":" in spec else (spec, "", "")
    path = Path(folder)
    if not (path / "metrics" / "train.tsv").is_file():
        raise SystemExit(f"{path}: no metrics/train.tsv (is this a `yopo train` run folder?)")
    if batch:
        try:
            return path, int(batch)
        except ValueError:
            raise SystemExit(f"{spec}: the global batch after ':' must be an integer, got {batch!r}") from None
    summary = path / "train_summary.json"
    if not summary.is_file():
        raise SystemExit(f"{path}: no train_summary.json (a run stopped early); give the global batch as {path}:N")
    return path, int(read_json(summary)["batch"]["global"])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", help="run folders, each optionally followed by :GLOBAL_BATCH")
    ap.add_argument("--window", type=int, default=2000, help="training images per window")
    ap.add_argument("--columns", nargs="+", default=list(DEFAULT_COLUMNS))
    args = ap.parse_args(argv)
    if len(args.runs) < 2:
        ap.error("give at least two runs to compare")
    runs = [parse_run(s) for s in args.runs]
    tables = []
    for path, batch in runs:
        rows = read_train_table(path)
        missing = [c for c in args.columns if rows and c not in rows[0]]
        if missing:
            raise SystemExit(f"{path}/metrics/train.tsv: no column {missing[0]!r}; it has {sorted(rows[0])}")
        tables.append({w["images_from"]: w for w in means_by_images_seen(rows, batch, args.window, args.columns)})
    common = sorted(set.intersection(*(set(t) for t in tables)))
    if not common:
        raise SystemExit("the runs share no window of images seen; try a larger --window")
    print("runs: " + ", ".join(f"[{i}] {p} (global batch {b})" for i, (p, b) in enumerate(runs)))
    print(f"mean of each column over windows of {args.window} training images; runs [1].. as % of run [0]\n")
    print("| images | " + " | ".join(args.columns) + " |")
    print("|---|" + "---|" * len(args.columns))
    for lo in common:
        cells = []
        for c in args.columns:
            base = tables[0][lo][c]
            parts = [f"{base:.4g}" if base is not None else "-"]
            for t in tables[1:]:
                v = t[lo][c]
                if v is None or base is None:
                    parts.append("-")
                else:
                    parts.append(f"{v:.4g} ({(v / base - 1) * 100:+.0f} %)" if base else f"{v:.4g}")
            cells.append(" / ".join(parts))
        print(f"| {lo}-{lo + args.window} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
