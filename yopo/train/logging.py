"""Training progress and metrics that people and DVC can read.

Files under the run folder (all rewritten atomically, so a reader never sees a torn row):

``metrics/train.tsv``
    one row every ``train.log_every_steps`` optimizer steps, at the last step, and at the step
    where the time budget stops a run (:meth:`TrainLogger.flush_window`): ``step, epoch, minutes,
    lr, lr_backbone, loss`` (the weighted total), ``cpu_minutes``, the unweighted loss terms the
    step function returns and keeps for the logs (for YOPO the final decoder layer's terms whose
    weight is not 0: :class:`yopo.train.step.YopoStep` and its ``log_filter``), ``grad_norm``
    (before clipping) and ``images_per_s``; the losses and ``grad_norm`` are means over the steps
    since the previous row, the lr is the last step's.
``metrics/eval.tsv``
    one row per held-out evaluation: ``step, epoch, minutes, cpu_minutes``, the evaluation metrics
    (e.g. ``iou25, iou50, 5deg5cm, 10cm, 10deg10cm`` as mAP in percent) and ``eval_images``.
``metrics.json``
    the latest values (train loss, last evaluation, step, epoch, minutes): ``dvc metrics show``.

``dvc plots show metrics/train.tsv -x step -y loss`` draws the loss curve (any column works
with ``-y``); a ``plots:`` entry in dvc.yaml makes it part of ``dvc plots show`` /
``dvc plots diff``. dvclive, when installed and enabled (``train.dvclive: true``), logs the same
values under ``<run>/dvclive`` with ``Live(dvcyaml=False)`` so it never rewrites dvc.yaml, at
dvclive step = the optimizer step (also after a resume, which first drops the rows logged after the
checkpoint from dvclive's tables, as from ``metrics/*.tsv``).

On a terminal the progress is a tqdm bar; otherwise (Snakemake log files, SLURM) it is a
plain line every ``log_every_steps`` with the loss terms, learning rate, images/s and ETA.
"""

from __future__ import annotations

import csv
import io
import math
import sys
import time
from pathlib import Path
from typing import Any, Mapping, Sequence, TextIO

from ..io import read_json, write_json_atomic, write_text_atomic

LEADING_TRAIN_COLUMNS = ("step", "epoch", "minutes", "lr", "lr_backbone", "loss")
LEADING_EVAL_COLUMNS = ("step", "epoch", "minutes")


def _fmt(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        if math.isnan(value) or math.isinf(value):
            return str(value)
        return f"{value:.6g}"
    return str(value)


class TsvTable:
    """An append-only table kept in memory and rewritten atomically on :meth:`flush`.

    Columns are the leading ones followed by every other key in order of first appearance;
    a row missing a column leaves it empty. ``truncate_after(step)`` drops rows logged after a
    checkpoint, so a resumed run continues the table without duplicate steps.
    """

    def __init__(self, path: str | Path, leading: Sequence[str]) -> None:
        self.path = Path(path)
        self.columns: list[str] = list(leading)
        self.rows: list[dict[str, Any]] = []
        if self.path.is_file():
            with open(self.path, encoding="utf-8", newline="") as fh:
                reader = csv.DictReader(fh, delimiter="\t")
                for name in reader.fieldnames or []:
                    if name not in self.columns:
                        self.columns.append(name)
                self.rows = [dict(r) for r in reader]

    def truncate_after(self, step: int) -> None:
        self.rows = [r for r in self.rows if r.get("step") not in (None, "") and int(float(r["step"])) <= step]

    def append(self, row: Mapping[str, Any]) -> None:
        for key in row:
            if key not in self.columns:
                self.columns.append(key)
        self.rows.append(dict(row))

    def flush(self) -> None:
        buf = io.StringIO()
        buf.write("\t".join(self.columns) + "\n")
        for r in self.rows:
            buf.write("\t".join(_fmt(r.get(c)) if not isinstance(r.get(c), str) else r[c] for c in self.columns) + "\n")
        write_text_atomic(self.path, buf.getvalue())


def format_duration(seconds: float) -> str:
    if not math.isfinite(seconds) or seconds < 0:
        return "?"
    seconds = int(round(seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class TrainLogger:
    """Progress display plus the metric files of one run (only rank 0 writes; others are silent).

    Args:
        run_dir: the run folder.
        total_steps: optimizer steps planned for the whole run (for the ETA).
        log_every: print / record a row every this many steps.
        enabled: False on ranks other than 0.
        stream: where plain lines go (default stdout).
        use_tqdm: None = a bar when ``stream`` is a terminal.
        dvclive: log to dvclive too (ignored with a note when dvclive is not installed).
    """

    def __init__(self, run_dir: str | Path, total_steps: int, log_every: int = 20, enabled: bool = True,
                 stream: TextIO | None = None, use_tqdm: bool | None = None, dvclive: bool = False,
                 start_step: int = 0, elapsed_before: float = 0.0, clock: Any = None, cpu_clock: Any = None,
                 budget_seconds: float | None = None) -> None:
        self.run_dir = Path(run_dir)
        self.total_steps = int(total_steps)
        self.log_every = max(1, int(log_every))
        self.enabled = enabled
        self.stream = stream or sys.stdout
        self.elapsed_before = float(elapsed_before)
        self.clock = clock  # seconds of training so far (the trainer's clock, evaluation excluded)
        self.cpu_clock = cpu_clock
        self.budget_seconds = budget_seconds  # a time budget caps the ETA
        self.t0 = time.perf_counter()
        self.start_step = int(start_step)
        self._window_t = self._seconds()
        self._window_images = 0
        self._window_sums: dict[str, float] = {}
        self._window_n = 0
        self._window_last: tuple[int, int, int, float, float | None] | None = None  # the window's last step
        self.last_row: dict[str, Any] = {}
        self.last_eval: dict[str, Any] = {}
        self._bar = None
        self._live = None
        if not enabled:
            return
        self.train_table = TsvTable(self.run_dir / "metrics" / "train.tsv", LEADING_TRAIN_COLUMNS)
        self.eval_table = TsvTable(self.run_dir / "metrics" / "eval.tsv", LEADING_EVAL_COLUMNS)
        self.train_table.truncate_after(start_step)
        self.eval_table.truncate_after(start_step)
        if self.eval_table.rows:
            self.last_eval = dict(self.eval_table.rows[-1])
        if self.train_table.rows:  # metrics.json keeps its train section until the next row
            self.last_row = {k: _num(v) for k, v in self.train_table.rows[-1].items()}
        is_tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        if use_tqdm if use_tqdm is not None else is_tty:
            try:
                from tqdm import tqdm

                self._bar = tqdm(total=self.total_steps, initial=start_step, unit="step", dynamic_ncols=True,
                                 file=self.stream)
            except ImportError:  # pragma: no cover - tqdm is a dependency
                self._bar = None
        if dvclive:
            try:
                from dvclive import Live

                if start_step > 0:  # before Live reads them: dvclive appends to its tables on resume
                    truncate_dvclive_after(self.run_dir / "dvclive", start_step)
                # dvcyaml=False: never rewrite the project's dvc.yaml (pipeline_conventions pitfall 8).
                self._live = Live(dir=str(self.run_dir / "dvclive"), dvcyaml=False, save_dvc_exp=False, resume=start_step > 0)
            except ImportError:
                self.info("dvclive is not installed; metrics go to metrics/*.tsv only")

    # ------------------------------------------------------------------ helpers
    def _seconds(self) -> float:
        """Training wall-clock seconds including time before a resume (evaluation excluded when
        the trainer passes its clock, so that images/s and the ETA measure training alone)."""
        if self.clock is not None:
            return float(self.clock())
        return self.elapsed_before + time.perf_counter() - self.t0

    @property
    def minutes(self) -> float:
        """Training wall-clock minutes including time before a resume (evaluation excluded
        when the trainer passes its clock)."""
        return self._seconds() / 60.0

    @property
    def cpu_minutes(self) -> float | None:
        """CPU minutes of this process's training (all threads; evaluation excluded when the trainer
        passes ``cpu_clock``): on a shared machine this, not wall time, measures the work done."""
        return self.cpu_clock() / 60.0 if self.cpu_clock is not None else None

    def info(self, message: str) -> None:
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.write(message)
        else:
            print(message, file=self.stream, flush=True)

    # ------------------------------------------------------------------ per step
    def step(self, step: int, epoch: int, num_epochs: int, losses: Mapping[str, float], lr: float,
             lr_backbone: float | None, images: int, grad_norm: float | None = None) -> None:
        """Record one optimizer step (``step`` counts from 1); every ``log_every`` steps print and write."""
        if not self.enabled:
            return
        self._window_images += images
        self._window_n += 1
        for k, v in losses.items():
            self._window_sums[k] = self._window_sums.get(k, 0.0) + float(v)
        if grad_norm is not None:
            self._window_sums["grad_norm"] = self._window_sums.get("grad_norm", 0.0) + float(grad_norm)
        self._window_last = (step, epoch, num_epochs, lr, lr_backbone)
        if self._bar is not None:
            self._bar.update(1)
        if step % self.log_every and step != self.total_steps:
            return
        self._write_row(step, epoch, num_epochs, lr, lr_backbone)

    def flush_window(self) -> None:
        """Write the row of the steps recorded since the last row (a run stopped by its time budget
        between two ``log_every`` steps), at the last recorded step; nothing when that step already
        has its row."""
        if not self.enabled or self._window_n == 0 or self._window_last is None:
            return
        self._write_row(*self._window_last)

    def _write_row(self, step: int, epoch: int, num_epochs: int, lr: float, lr_backbone: float | None) -> None:
        """The row (file, summary, dvclive, printed line) of the current window, which it then empties."""
        now = self._seconds()
        dt = max(now - self._window_t, 1e-9)
        ips = self._window_images / dt
        means = {k: v / self._window_n for k, v in self._window_sums.items()}
        sec_per_step = dt / self._window_n
        eta = sec_per_step * max(self.total_steps - step, 0)
        if self.budget_seconds is not None:
            eta = min(eta, max(self.budget_seconds - self.minutes * 60.0, 0.0))
        row: dict[str, Any] = {"step": step, "epoch": epoch + 1, "minutes": round(self.minutes, 3), "lr": lr,
                               "lr_backbone": lr_backbone, "loss": means.pop("loss", float("nan"))}
        cpu = self.cpu_minutes
        if cpu is not None:
            row["cpu_minutes"] = round(cpu, 3)
        row.update(means)
        row["images_per_s"] = round(ips, 3)
        self.train_table.append(row)
        self.train_table.flush()
        self.last_row = row
        self._write_summary(step, epoch)
        if self._live is not None:
            # the optimizer step, not dvclive's own counter (one per row, restarted or continued on
            # resume): its step axis then matches train.tsv's
            self._live.step = step
            for k, v in row.items():
                if k not in ("step", "epoch") and v is not None:
                    self._live.log_metric(f"train/{k}", v)
            self._live.next_step()
        terms = " ".join(f"{k}={v:.4g}" for k, v in means.items() if k != "grad_norm")
        msg = (f"epoch {epoch + 1}/{num_epochs} step {step}/{self.total_steps} loss={row['loss']:.4g} {terms} "
               f"lr={lr:.3g} {ips:.2f} img/s eta {format_duration(eta)}")
        if self._bar is not None:
            self._bar.set_postfix_str(f"loss={row['loss']:.4g} lr={lr:.2g} {ips:.1f} img/s", refresh=False)
        else:
            print(msg, file=self.stream, flush=True)
        self._window_t = now
        self._window_images = 0
        self._window_n = 0
        self._window_sums = {}

    # ------------------------------------------------------------------ evaluation
    def evaluation(self, step: int, epoch: int, metrics: Mapping[str, Any]) -> None:
        """Record one held-out evaluation (metrics already in their reported units)."""
        if not self.enabled:
            return
        row: dict[str, Any] = {"step": step, "epoch": epoch + 1, "minutes": round(self.minutes, 3)}
        cpu = self.cpu_minutes
        if cpu is not None:
            row["cpu_minutes"] = round(cpu, 3)
        row.update({k: v for k, v in metrics.items() if v is None or isinstance(v, (int, float)) and not isinstance(v, bool)})
        self.eval_table.append(row)
        self.eval_table.flush()
        self.last_eval = row
        self._write_summary(step, epoch)
        if self._live is not None:
            self._live.step = step  # as for the train rows
            for k, v in row.items():
                if k not in ("step", "epoch") and v is not None:
                    self._live.log_metric(f"eval/{k}", v)
        shown = " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()
                         if k not in ("step", "epoch"))
        self.info(f"[eval] step {step} epoch {epoch + 1}: {shown}")

    def _write_summary(self, step: int, epoch: int) -> None:
        train = {k: v for k, v in self.last_row.items() if k not in ("step", "epoch", "minutes")}
        summary = {"step": step, "epoch": epoch + 1, "minutes": round(self.minutes, 3),
                   "train": {k: v for k, v in train.items() if isinstance(v, (int, float)) and math.isfinite(v)},
                   # a metric without a defined value (NaN: no ground truth of a kind) is null, so a
                   # degenerate held-out split cannot stop the training at a strict-JSON write
                   "eval": {k: defined_or_none(_num(v)) for k, v in self.last_eval.items() if k not in ("step", "epoch")}}
        write_json_atomic(self.run_dir / "metrics.json", summary)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        if self._live is not None:
            self._live.end()
            self._live = None


def truncate_dvclive_after(live_dir: str | Path, step: int) -> list[Path]:
    """Drop the rows after ``step`` from dvclive's metric tables (``<live_dir>/plots/metrics/**/*.tsv``).

    dvclive's ``Live(resume=True)`` appends to those tables, so the steps that a killed run logged
    after its last checkpoint would appear twice, out of order, once the resumed run logs them
    again. :class:`TsvTable` does the same for ``metrics/*.tsv``. Tables without a ``step`` column
    are left alone. Returns the tables rewritten (each atomically).
    """
    rewritten = []
    for path in sorted((Path(live_dir) / "plots" / "metrics").rglob("*.tsv")):
        with open(path, encoding="utf-8", newline="") as fh:
            lines = fh.read().splitlines(keepends=True)
        if not lines:
            continue
        header = lines[0].rstrip("\r\n").split("\t")
        if "step" not in header:
            continue
        col = header.index("step")
        kept = [lines[0]]
        for line in lines[1:]:
            cells = line.rstrip("\r\n").split("\t")
            try:
                if float(cells[col]) > step:
                    continue
            except (IndexError, ValueError):  # a torn or foreign row: keep it as it is
                pass
            kept.append(line)
        if len(kept) < len(lines):
            write_text_atomic(path, "".join(kept))
            rewritten.append(path)
    return rewritten


def defined_or_none(v: Any) -> Any:
    """None for an undefined metric: NaN or infinity, or the empty cell it leaves in a table."""
    if isinstance(v, str):
        return None if v == "" else v
    return None if isinstance(v, float) and not math.isfinite(v) else v


def _num(v: Any) -> Any:
    if isinstance(v, str):
        try:
            f = float(v)
        except ValueError:
            return v
        return int(f) if f.is_integer() and "." not in v else f
    return v


def _read_metrics_table(run_dir: str | Path, name: str) -> list[dict[str, Any]]:
    path = Path(run_dir) / "metrics" / name
    if not path.is_file():
        return []
    with open(path, encoding="utf-8", newline="") as fh:
        return [{k: _num(v) for k, v in r.items()} for r in csv.DictReader(fh, delimiter="\t")]


def read_eval_table(run_dir: str | Path) -> list[dict[str, Any]]:
    """The rows of ``<run>/metrics/eval.tsv`` with numbers parsed (empty list if absent)."""
    return _read_metrics_table(run_dir, "eval.tsv")


def read_summary(run_dir: str | Path) -> dict[str, Any]:
    """``<run>/metrics.json``."""
    return read_json(Path(run_dir) / "metrics.json")


def read_train_table(run_dir: str | Path) -> list[dict[str, Any]]:
    """The rows of ``<run>/metrics/train.tsv`` with numbers parsed (empty list if absent)."""
    return _read_metrics_table(run_dir, "train.tsv")


def means_by_images_seen(rows: Sequence[Mapping[str, Any]], images_per_step: int, window: int,
                         columns: Sequence[str]) -> list[dict[str, Any]]:
    """Means of ``columns`` of train-table rows over windows of ``window`` training images.

    Runs at different batch sizes log at different steps; counting images (``step`` x
    ``images_per_step``, the global batch) puts them on one axis. Window ``k`` holds the rows with
    ``k * window < images <= (k + 1) * window``. Each row is already the mean over its logging
    interval, so a window's mean weights every interval alike. Returns one dict per non-empty
    window: ``images_from``, ``images_to``, ``rows`` and the mean of each column (None where no
    row of the window has a value for it).
    """
    if images_per_step < 1 or window < 1:
        raise ValueError(f"images_per_step ({images_per_step}) and window ({window}) must be >= 1")
    buckets: dict[int, list[Mapping[str, Any]]] = {}
    for r in rows:
        images = int(r["step"]) * images_per_step
        buckets.setdefault((images - 1) // window, []).append(r)
    out = []
    for k in sorted(buckets):
        sel = buckets[k]
        entry: dict[str, Any] = {"images_from": k * window, "images_to": (k + 1) * window, "rows": len(sel)}
        for c in columns:
            vals = [float(r[c]) for r in sel if isinstance(r.get(c), (int, float))]
            entry[c] = sum(vals) / len(vals) if vals else None
        out.append(entry)
    return out
